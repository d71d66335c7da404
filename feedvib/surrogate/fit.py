"""``feedvib fit``: recordings → surrogate file (+ validation report).

:func:`fit_data` is the whole fitting stage on arrays (what tests and benchmarks call);
:func:`fit_recordings` reads the MCAP files first and writes the outputs.

Example::

    result = fit_recordings(["recordings/run.mcap"], "surrogate.json", report_dir="fit-report")
    result.surrogate.modes[0]["freq_hz"].value
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.errors import ConfigError, InputError, OutputError
from feedvib.surrogate import report, spectral
from feedvib.surrogate.data import FitData, from_recording, holdout_mask
from feedvib.surrogate.greybox import GreyBoxFit, fit_greybox, simulate
from feedvib.surrogate.model import (
    AXIS_PARAMETERS,
    MODE_PARAMETERS,
    SECOND_ORDER_PARAMETERS,
    Estimate,
    SensorEstimate,
    Surrogate,
)
from feedvib.surrogate.validation import FitResult, nrmse_channels


def parse_modes(value: str | int) -> int | str:
    """``auto`` or a positive number of modes (the ``--modes`` option).

    :raises ConfigError: anything else.
    """
    if isinstance(value, int) or str(value).strip().isdigit():
        n = int(value)
        if 1 <= n <= 6:
            return n
    elif str(value).strip().lower() == "auto":
        return "auto"
    raise ConfigError(f"--modes must be 'auto' or a number of modes 1…6, got {value!r}")


def parse_loop_order(value: str | int) -> int | str:
    """``--loop-order``: 1, 2 or ``auto``."""
    text = str(value).strip().lower()
    if text in ("1", "2"):
        return int(text)
    if text == "auto":
        return "auto"
    raise ConfigError(f"--loop-order must be 1, 2 or 'auto', got {value!r}")


def fit_data(data: list[FitData], modes: int | str = "auto", holdout: float = 0.2,
             model: str = "greybox", sources: list[dict[str, Any]] | None = None,
             seed: int = 0, neural_epochs: int = 40, loop_order: int | str = "auto") -> FitResult:
    """Identify a surrogate from recordings given as arrays.

    :param data: the recordings (validated here).
    :param modes: number of modes or ``"auto"``.
    :param loop_order: velocity-loop order of the drive model: 1, 2, or ``"auto"`` (second
        order when the data ask for it, :func:`~feedvib.surrogate.greybox_drive.fit_loop_order`).
    :param holdout: fraction of each recording held out for validation (0 = validate on
        the fitting data).
    :param model: ``greybox``, or ``neural`` to also fit and compare the neural model.
    :param sources: descriptions of the source files for the model file.
    :param seed: seed of the neural model's initialisation and batches.
    :param neural_epochs: training epochs of the neural model.
    :raises InputError: unusable data (the message says what recording is needed).
    """
    if not 0.0 <= holdout < 0.9:
        raise ConfigError(f"--holdout must be in [0, 0.9), got {holdout}")
    if model not in ("greybox", "neural"):
        raise ConfigError(f"--model must be 'greybox' or 'neural', got {model!r}")
    modes = parse_modes(modes)
    loop_order = parse_loop_order(loop_order)
    if not data:
        raise InputError("no recordings given: the fit needs at least one recording")
    for d in data:
        d.validate()
    dts = {round(d.dt_s, 9) for d in data}
    if len(dts) > 1:
        raise InputError(f"the recordings have different PLC cycles ({sorted(dts)} s); fit "
                         f"recordings of one axis set-up together")
    t0 = time.perf_counter()
    masks = [holdout_mask(len(d.time_s), d.dt_s, holdout) for d in data]
    train = [~m for m in masks]
    fit = fit_greybox(data, train, n_modes=modes, loop_order=loop_order)
    fit_time = time.perf_counter() - t0
    evaluation = masks if holdout > 0 else train
    sims = [simulate(fit, d, m) for d, m in zip(data, evaluation, strict=True)]
    validation = {
        "on": "held-out" if holdout > 0 else "fitting data",
        "holdout": holdout,
        "greybox": nrmse_channels(data, sims),
    }
    neural = None
    if model == "neural":
        from feedvib.surrogate import neural as neural_mod

        neural = neural_mod.fit_neural(data, train, epochs=neural_epochs, seed=seed)
        validation["neural"] = neural_mod.evaluate(neural, data, evaluation)
    surrogate = to_surrogate(fit, data, validation, sources or [], fit_time, model)
    return FitResult(surrogate, fit, data, masks, sims, validation, neural)


def to_surrogate(fit: GreyBoxFit, data: list[FitData], validation: dict[str, Any],
                 sources: list[dict[str, Any]], fit_time_s: float, model: str) -> Surrogate:
    """The model file's content from a grey-box fit."""
    est = {k: Estimate(v[0], v[1], v[2]) for k, v in fit.estimates().items()}
    axis = {name: est[name] for name in AXIS_PARAMETERS + SECOND_ORDER_PARAMETERS
            if name in est}
    modes = tuple({name: est[f"modes[{i}].{name}"] for name in MODE_PARAMETERS}
                  for i in range(len(fit.modes)))
    sensor = SensorEstimate(
        latency_s=est["latency_s"], noise_mm=fit.sensor_noise_mm,
        drop_prob=float(np.mean([d.drop_fraction for d in data])),
        frame_rate_hz=float(1.0 / np.mean([d.frame_period_s for d in data])))
    # The modes are searched in the fastest-sampled recording (fit_greybox): its band is the
    # one the surrogate vouches for; a mode above it may exist unseen.
    bands = [spectral.observable_band(d) for d in data]
    quality = {
        "band": max(bands, key=lambda b: b.nyquist_hz).to_dict(),
        "recording_bands": [b.to_dict() for b in bands],
        "nrmse_pct": validation,
        "n_modes": len(fit.modes),
        "mode_selection": fit.selection,
        "residual_std": {"velocity_mm_s": fit.sigma_velocity_mm_s,
                         "deflection_mm": fit.sigma_deflection_mm},
        "deflection_timing_jitter_s": fit.timing_jitter_s,
        "deflection_offset_mm": est["offset_mm"].to_dict(),
        "command_delay_cycles": fit.command_delay_cycles,
        "fit_time_s": fit_time_s,
        "initial_estimate": fit.initial,
        "solver": fit.stats,
        "recorded_latency_s": [d.info.get("recorded_latency_s") for d in data],
    }
    return Surrogate(axis=axis, modes=modes, sensor=sensor, model=model, fit=quality,
                     sources=tuple(sources))


def fit_recordings(paths: list[str | Path], output: str | Path, modes: str | int = "auto",
                   holdout: float = 0.2, model: str = "greybox",
                   report_dir: str | Path | None = None, force: bool = False,
                   seed: int = 0, loop_order: int | str = "auto") -> FitResult:
    """Read recordings, fit, write the surrogate file (and the report).

    :param paths: MCAP recordings of one axis.
    :param output: surrogate JSON file to write.
    :param report_dir: folder for the validation PNGs (none if None).
    :param force: overwrite an existing output file.
    :raises InputError: a recording is unusable; :raises OutputError: output exists.
    """
    from feedvib.recording.reader import load_recording

    output = Path(output)
    if output.exists() and not force:
        raise OutputError(f"{output} exists; pass --force to overwrite it")
    data, sources = [], []
    for path in paths:
        path = Path(path)
        rec = load_recording(path, require=("/axis/state",))
        data.append(from_recording(rec, name=path.name))
        sources.append({"path": str(path), "sha256": _sha256(path),
                        "duration_s": data[-1].duration_s if len(data[-1].time_s) > 1 else 0.0})
    result = fit_data(data, modes=modes, holdout=holdout, model=model, sources=sources,
                      seed=seed, loop_order=loop_order)
    if result.neural is not None:
        weights = output.with_suffix(".neural.pt")
        result.neural.save(weights)
        result.surrogate = _with_neural(result.surrogate, weights.name)
        result.paths["neural"] = str(weights)
    result.paths["surrogate"] = str(result.surrogate.save(output, force=True))
    if report_dir is not None:
        result.paths.update(report.write_report(result, Path(report_dir)))
    return result


def _with_neural(surrogate: Surrogate, name: str) -> Surrogate:
    import dataclasses

    return dataclasses.replace(surrogate, neural=name)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
