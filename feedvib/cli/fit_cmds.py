"""``feedvib fit``: identify a surrogate plant (with its uncertainty) from recordings."""

from __future__ import annotations

from pathlib import Path

import click

from feedvib.cli._common import console, emit_json, json_option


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
@json_option
def fit(recordings: tuple[Path, ...], output: Path, modes: str, holdout: float, model: str,
        report_dir: Path | None, force: bool, seed: int, as_json: bool) -> None:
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
    from feedvib.surrogate.report import band_warnings, summary_table

    with console.status("fitting…"):
        result = fit_recordings(list(recordings), output, modes=modes, holdout=holdout,
                                model=model, report_dir=report_dir, force=force, seed=seed)
    if as_json:
        emit_json(result.summary())
    else:
        console.print(summary_table(result))
        console.print(f"wrote {', '.join(result.paths.values())}")
    # On stderr in both modes: a mode the recording could not show is a fact about the model.
    for line in band_warnings(result):
        console.print(f"[yellow]warning:[/] {line}", soft_wrap=True, highlight=False)
