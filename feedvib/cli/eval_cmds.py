"""``feedvib eval``: every method on the axis, measured side by side, with a report."""

from __future__ import annotations

from pathlib import Path

import click

from feedvib.cli._common import console, emit_json, json_option, load_rig_option, rig_option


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
    from feedvib.evaluate.report import run_and_report
    from feedvib.evaluate.session import resolve_options

    options = resolve_options(load_rig_option(rig_path), sim=sim, net_id=net_id,
                              rig_given=rig_path is not None, methods=methods, policy=policy,
                              surrogate=surrogate, n_moves=n_moves, seed=seed, detune=detune,
                              report_dir=report_dir, recording=recording, force=force,
                              on_fault=on_fault, deflection_symbol=deflection_symbol)
    result = run_and_report(options, report_dir, console, quiet=as_json)
    if as_json:
        emit_json(result.to_dict())
