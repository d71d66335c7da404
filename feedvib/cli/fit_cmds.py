"""``feedvib fit``: identify a surrogate plant (with its uncertainty) from recordings."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from feedvib.cli._common import console, emit_json, json_option

if TYPE_CHECKING:
    from rich.table import Table

    from feedvib.surrogate.validation import FitResult


@click.command()
@click.argument("recordings", nargs=-1, required=True,
                type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              default=Path("surrogate.json"), show_default=True, help="Surrogate file to write.")
@click.option("--modes", default="auto", show_default=True,
              help="Number of vibration modes, or 'auto' (up to 3, by BIC; heavily damped "
                   "or unsupported modes are rejected).")
@click.option("--holdout", type=float, default=0.2, show_default=True,
              help="Fraction of every recording held out for validation (0 = none).")
@click.option("--model", type=click.Choice(["greybox", "neural"]), default="greybox",
              show_default=True, help="'neural' also fits a small network and compares it.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the frequency-response and residual PNGs.")
@click.option("--force", is_flag=True, help="Overwrite an existing surrogate file.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the neural fit.")
@click.option("--loop-order", default="auto", show_default=True,
              help="Velocity-loop order of the drive: 1, 2 or 'auto' (second order when it "
                   "removes ≥ 30 % of the velocity residual).")
@json_option
def fit(recordings: tuple[Path, ...], output: Path, modes: str, holdout: float, model: str,
        report_dir: Path | None, force: bool, seed: int, loop_order: str,
        as_json: bool) -> None:
    """Fit the drive, the vibration modes and the deflection sensor to RECORDINGS.

    Recordings logged every PLC cycle (--sim, or over ADS from a PLC with the sample buffer)
    and once per control step (a PLC without it; placed by its PLC cycle) are both accepted.
    Modes are seen up to half the deflection's sample rate; a warning says when that rate (the
    camera's, the sensor's or the control step's) leaves higher modes unseen.

    \b
    Example:
      feedvib fit recordings/run.mcap -o surrogate.json --report fit-report
    """
    from feedvib.surrogate.fit import fit_recordings
    from feedvib.surrogate.report import band_warnings

    with console.status("fitting…"):
        result = fit_recordings(list(recordings), output, modes=modes, holdout=holdout,
                                model=model, report_dir=report_dir, force=force, seed=seed,
                                loop_order=loop_order)
    if as_json:
        emit_json(result.summary())
    else:
        console.print(summary_table(result))
        console.print(f"wrote {', '.join(result.paths.values())}")
    # On stderr in both modes: a mode the recording could not show is a fact about the model.
    for line in band_warnings(result):
        console.print(f"[yellow]warning:[/] {line}", soft_wrap=True, highlight=False)


def loop_order_note(loop: dict[str, Any]) -> str:
    """The fit summary's word on the velocity loop's order (the fit's ``loop_order`` report).

    A first-order drive fitted exactly (the virtual rig's) leaves a velocity residual near
    0, so the second order's relative gain is a huge negative number: it "fits no better".
    """
    if loop.get("rejected"):
        return str(loop["rejected"])
    if "rss_reduction" not in loop:
        return ""
    reduction = float(loop["rss_reduction"])
    if not reduction > 0:
        return "second order fits no better"
    return f"second order removes {100 * reduction:.0f} % of the velocity residual"


def summary_table(result: FitResult) -> Table:
    """One-screen summary: every parameter with its 95 % interval, then the validation."""
    from rich.table import Table

    s = result.surrogate
    table = Table(title=f"feedvib fit: {len(s.modes)} mode(s), "
                        f"{', '.join(d.name for d in result.data)}", title_justify="left")
    for col in ("parameter", "estimate", "95 % interval"):
        table.add_column(col, justify="right" if col != "parameter" else "left")

    def row(name: str, est: Any, scale: float = 1.0, unit: str = "") -> None:
        lo, hi = est.ci95
        table.add_row(name, f"{est.value * scale:.5g} {unit}",
                      f"[{lo * scale:.5g}, {hi * scale:.5g}]")

    loop = result.greybox.selection.get("loop_order", {})
    table.add_row("velocity loop", f"order {loop.get('chosen', 1)}", loop_order_note(loop))
    row("drive lag τ", s.axis["tau_v_s"], 1000.0, "ms")
    if "tau_accel_s" in s.axis:  # a second-order velocity loop
        row("acceleration lag τ_a", s.axis["tau_accel_s"], 1000.0, "ms")
    row("acceleration limit", s.axis["accel_limit_mm_s2"], 1.0, "mm/s²")
    row("Coulomb friction", s.axis["coulomb_mm_s2"], 1.0, "mm/s²")
    row("viscous friction", s.axis["viscous_1_s"], 1.0, "1/s")
    for i, m in enumerate(s.modes):
        row(f"mode {i + 1} frequency", m["freq_hz"], 1.0, "Hz")
        row(f"mode {i + 1} damping", m["damping"])
        row(f"mode {i + 1} gain", m["gain"])
    row("deflection latency", s.sensor.latency_s, 1000.0, "ms")
    table.add_row("deflection noise", f"{s.sensor.noise_mm * 1000:.3g} µm", "")
    table.add_row("dropped frames", f"{100 * s.sensor.drop_prob:.2g} %", "")
    band = s.band
    if band is not None:
        table.add_row("modes searched in", f"{band['low_hz']:.3g}–{band['high_hz']:.3g} Hz",
                      f"blind above {band['blind_above_hz']:.3g} Hz ({band['limited_by']})")
    v = result.validation
    for model in ("greybox", "neural"):
        if model in v:
            table.add_row(f"NRMSE fit ({model}, {v['on']})",
                          f"v {v[model]['velocity']:.1f} %  y {v[model]['deflection']:.1f} %", "")
    return table
