"""``feedvib shaper`` and ``feedvib sim move|compare``: shapers and baselines on the sim rig."""

from __future__ import annotations

import math
from pathlib import Path

import click

from feedvib.cli._common import console, emit_json, json_option, load_rig_option, rig_option


@click.command()
@click.option("--type", "kind", default="zv", show_default=True,
              help="Shaper type: zv, zvd, mzv or ei.")
@click.option("--freq", "freq_hz", type=float, required=True, help="Mode frequency, Hz.")
@click.option("--damping", type=float, default=0.0, show_default=True,
              help="Mode damping ratio, 0 ≤ ζ < 1.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the residual-vibration curve around the design frequency (PNG).")
@json_option
def shaper(kind: str, freq_hz: float, damping: float, plot_path: Path | None,
           as_json: bool) -> None:
    """Design an input shaper and print its impulses.

    \b
    Example:
      feedvib shaper --type zvd --freq 12 --damping 0.02 --plot zvd.png
    """
    from feedvib.control.shapers import design_shaper

    s = design_shaper(kind, freq_hz, damping)
    if plot_path is not None:
        from feedvib.evaluate.compare import plot_shaper_curve

        plot_shaper_curve(s, plot_path)
    if as_json:
        emit_json(s.to_dict())
        return
    console.print(f"{s.kind.upper()} shaper for {freq_hz:g} Hz, ζ = {damping:g}:")
    for a, t in zip(s.amplitudes, s.times_s, strict=True):
        console.print(f"  A = {a:.5f} at t = {1000 * t:8.3f} ms")


@click.group()
def sim() -> None:
    """Moves of the baseline methods on the simulated rig.

    \b
    Example:
      feedvib sim compare --moves 20
    """


@sim.command()
@click.option("--distance", "distance_mm", type=float, required=True,
              help="Signed move distance, mm.")
@click.option("--method", default="optimal", show_default=True,
              help="unshaped, zv, zvd, mzv, ei or optimal.")
@click.option("--seed", type=int, default=0, show_default=True, help="Sensor noise seed.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write position, command and deflection over time (PNG).")
@rig_option
@json_option
def move(distance_mm: float, method: str, seed: int, plot_path: Path | None,
         rig_path: Path | None, as_json: bool) -> None:
    """Run one move on the simulated rig and print the §7 metrics.

    \b
    Example:
      feedvib sim move --distance 100 --method zv --plot zv.png
    """
    from feedvib.evaluate.compare import plot_move, simulate_move

    result = simulate_move(load_rig_option(rig_path), method, distance_mm, seed=seed)
    if plot_path is not None:
        plot_move(result, plot_path)
    metrics = result.metrics.to_dict()
    if as_json:
        emit_json({"method": result.method, **metrics,
                   "command_mm_s": result.trajectory.command_mm_s})
        return
    for key, value in metrics.items():
        console.print(f"{key:>22}: {value:.4g}" if isinstance(value, float)
                      and not isinstance(value, bool) else f"{key:>22}: {value}")


@sim.command()
@click.option("--moves", "n_moves", type=int, default=20, show_default=True,
              help="Number of random moves.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of moves and noise.")
@rig_option
@json_option
def compare(n_moves: int, seed: int, rig_path: Path | None, as_json: bool) -> None:
    """The §7 table of every method over the same random moves, relative to the optimum.

    \b
    Example:
      feedvib sim compare --moves 20 --seed 1 --json
    """
    from rich import box
    from rich.progress import Progress
    from rich.table import Table

    from feedvib.evaluate.compare import compare_methods

    config = load_rig_option(rig_path)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("simulating", total=None)
        result = compare_methods(config, n_moves, seed,
                                 progress=lambda done, total: bar.update(
                                     task, completed=done, total=total))
    if as_json:
        emit_json(result.to_dict())
        return
    table = Table(title=f"{n_moves} moves on rig {config.name!r}; ÷opt = settling time ÷ "
                        "the optimal move's; residual and peak: |deflection| in mm",
                  box=box.SIMPLE_HEAD)
    for name in ("method", "ok", "settle med s", "p90 s", "÷opt med", "÷opt max",
                 "resid mean", "resid max", "peak max", "|err| max mm"):
        table.add_column(name, justify="right")
    fmt = lambda x: "—" if not math.isfinite(x) else f"{x:.3f}"  # noqa: E731
    for method, row in result.table().items():
        table.add_row(method, f"{100 * row['success_rate']:.0f} %", fmt(row["settling_median_s"]),
                      fmt(row["settling_p90_s"]), fmt(row["settling_ratio_median"]),
                      fmt(row["settling_ratio_max"]), fmt(row["residual_mean_mm"]),
                      fmt(row["residual_max_mm"]), fmt(row["peak_deflection_max_mm"]),
                      fmt(row["final_error_abs_max_mm"]))
    console.print(table)
