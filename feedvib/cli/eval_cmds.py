"""``feedvib eval``: every method on the axis, measured side by side, with a report."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from feedvib.cli._common import console, emit_json, json_option, load_rig_option, rig_option

if TYPE_CHECKING:
    from feedvib.evaluate.session import EvalOptions, EvalResult


@click.command("eval")
@click.option("--ads", "net_id", metavar="NETID",
              help="Run on the PLC with this AMS Net ID (real time; see the rig's [ads]).")
@click.option("--sim", "sim", is_flag=True,
              help="Run on the simulated rig (the --rig file or the reference rig), as fast "
                   "as possible.")
@rig_option
@click.option("--policy", type=click.Path(path_type=Path),
              help="Run folder of `feedvib train` (or its policy.json); needed for rl.")
@click.option("--methods", default="rl,unshaped,zv,zvd,ei,optimal", show_default=True,
              help="Comma-separated methods: rl, unshaped, trapezoid, a shaper on the "
                   "trapezoid (zv, zvd, zvdd, mzv, ei, 2hump-ei, 3hump-ei, um-zv, si), "
                   "best-shaper (the one `feedvib shaper --recommend` picks), a shaper on the "
                   "velocity step (zv-step, zvd-step, mzv-step, ei-step), optimal, "
                   "optimal-robust.")
@click.option("--moves", "n_moves", type=click.IntRange(min=1), default=50, show_default=True,
              help="Random moves per method (the same, seeded, for every method).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the moves.")
@click.option("--surrogate", type=click.Path(dir_okay=False, path_type=Path),
              help="Fitted surrogate: the model the shapers and optimal move are designed "
                   "from (default: the rig file).")
@click.option("--detune", metavar="LIST",
              help="Also run with the true frequency shifted, e.g. 0.1,0.2,0.3 (= ±10/20/30 "
                   "%; +0.2 for one side only). Simulated targets only.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Write the report folder here (tables, traces, plots, eval.mcap).")
@click.option("--recording", type=click.Path(dir_okay=False, path_type=Path),
              help="MCAP log of every move (default REPORT/eval.mcap).")
@click.option("--force", is_flag=True, help="Overwrite an existing recording.")
@click.option("--deflection-symbol", metavar="SYM",
              help="On a PLC: read the deflection from this ADS symbol, e.g. MAIN.fDeflection "
                   "(default: the rig's ads.deflection_source).")
@click.option("--on-fault", type=click.Choice(["continue", "abort"]), default="continue",
              show_default=True, help="After a faulted move: go on, or end the run.")
@json_option
def eval_cmd(net_id: str | None, sim: bool, rig_path: Path | None, policy: Path | None,
             methods: str, n_moves: int, seed: int, surrogate: Path | None,
             detune: str | None, report_dir: Path | None, recording: Path | None, force: bool,
             deflection_symbol: str | None, on_fault: str, as_json: bool) -> None:
    """Run the trained policy, the input shapers and the optimal move on the same moves.

    \b
    Examples:
      feedvib eval --sim --policy runs/demo --moves 50 --report report/
      feedvib eval --sim --methods zv,zvd,optimal --moves 20 --detune 0.2
    """
    from feedvib.evaluate.session import resolve_options

    options = resolve_options(load_rig_option(rig_path), sim=sim, net_id=net_id,
                              rig_given=rig_path is not None, methods=methods, policy=policy,
                              surrogate=surrogate, n_moves=n_moves, seed=seed, detune=detune,
                              report_dir=report_dir, recording=recording, force=force,
                              on_fault=on_fault, deflection_symbol=deflection_symbol)
    result = run_and_report(options, report_dir, quiet=as_json)
    if as_json:
        emit_json(result.to_dict())


def summary_tables(result: EvalResult) -> list[Any]:
    """Rich tables of every plant, for the terminal."""
    from rich.table import Table as RichTable

    from feedvib.evaluate.report import column_titles, table_rows, table_title

    out = []
    for table in result.tables:
        rich = RichTable(title=table_title(result, table), title_justify="left")
        rich.add_column("method", style="bold")
        for title in column_titles(table):
            rich.add_column(title, justify="right")
        for row in table_rows(table):
            rich.add_row(*row)
        out.append(rich)
    return out


def run_and_report(options: EvalOptions, report_dir: Path | None,
                   quiet: bool = False) -> EvalResult:
    """Run the evaluation with a progress bar, write the report, print the tables.

    :param options: what to run.
    :param report_dir: report folder, or None for none.
    :param quiet: no tables on the terminal (``--json``).
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from feedvib.evaluate.records import MoveRecord
    from feedvib.evaluate.report import (
        best_classical_line,
        summary_line,
        timing_line,
        write_report,
    )
    from feedvib.evaluate.session import LIMIT, run_eval

    plants = 1 + (len(options.detune) if options.target == "sim" else 0)
    total = plants * len(options.methods) * options.n_moves
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("eval", total=total)

        def progress(label: str, method: str, index: int, record: MoveRecord) -> None:
            if method == LIMIT:
                return
            state = "fault" if record.fault else ("ok" if record.success else "not settled")
            bar.update(task, advance=1, description=f"{label} {method} move {index}: {state}")

        result = run_eval(options, progress)
    if report_dir is not None:
        result.report = write_report(result, report_dir)
    if not quiet:
        for table, rich in zip(result.tables, summary_tables(result), strict=True):
            console.print(rich)
            console.print(best_classical_line(table))
        console.print(timing_line(result))
        console.print(summary_line(result))
        for fault in result.faults():
            console.print(f"[red]fault[/red] {fault['table']} {fault['method']} move "
                          f"{fault['move']}: {fault['fault']}")
        if result.aborted:
            console.print(f"[red]run ended early:[/red] {result.aborted}")
        if result.recording:
            console.print(f"recording: {result.recording}")
        if result.report:
            console.print(f"report: {result.report}")
    return result
