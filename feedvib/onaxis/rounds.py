"""``feedvib train --ads``: learning on the axis, record → fit → train in rounds.

A surrogate-trained policy meets an axis that differs from its model. Axis time is what users
count, so the axis is used for what only it can give — data — and the learning happens in
simulation between short stints on it. Each **round** ``k``:

1. **stint** — the current policy (round 0: the ``--init`` run's weights-only policy; later:
   the policy of round ``k − 1``) runs a batch of seeded moves (:func:`plan_moves`, seed
   ``seed + k``) on the axis through the safety envelope of ``feedvib eval --ads``
   (:class:`~feedvib.ads.safety.SafeAxis`, the runner's NaN guard and positioning between
   moves, the PLC's watchdog and clamp; the axis stops on any fault, Ctrl-C or lost link). The
   stint is also the policy's evaluation, with ``eval``'s metrics
   (:func:`~feedvib.evaluate.session.summarize_records`). Every PLC cycle goes from the PLC's
   sample buffer into ``round-k/axis.mcap`` (:class:`FullRateRunner`), which ``feedvib fit``
   reads like a ``feedvib record --ads`` recording;
2. **fit** — the surrogate from every stint so far (``round-k/surrogate.json``);
3. **train** — :func:`~feedvib.train.ppo_lstm.train` on that surrogate, starting from the
   current policy's weights (``init``: nothing of a run folder is unpickled), into
   ``round-k/run``; its weights-only policy is the next round's.

The loop ends after ``rounds`` trainings with one more stint that evaluates the last policy,
or earlier when the next stint would not fit into the ``minutes`` of axis time. Every stint
adds a row to ``rounds.csv`` (axis seconds, success, median settling, its ratio to the optimal
move on the axis's true plant where that is known) and redraws ``rounds.png``.

``resume`` continues after the last complete step: a round's row is written when its stint's
recording is closed and updated when its training is done; a stint cut short (Ctrl-C, a dead
PLC, a stalled link) leaves its recording as ``round-k/axis.interrupted-N.mcap``
(``feedvib recover`` repairs one whose process was killed) and is run again.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

from feedvib.errors import ConfigError, DeviceError, InputError, OutputError
from feedvib.evaluate.records import MoveRecord, plan_moves
from feedvib.onaxis.options import ROUND_SETTINGS, OnAxisOptions, OnAxisResult, Progress
from feedvib.onaxis.stint import limit_settling_s, run_stint

STATE_FILE = "on_axis.json"
ROUNDS_FILE = "rounds.csv"
PLOT_FILE = "rounds.png"
ROUND_COLUMNS = ("round", "policy", "moves", "axis_s", "axis_total_s", "success_rate",
                 "settling_median_s", "settling_ratio_to_limit", "faults", "trained",
                 "train_steps", "train_success_rate", "fitted_freq_hz")


# --- rounds ----------------------------------------------------------------------------------


def round_dir(output: Path, k: int) -> Path:
    return output / f"round-{k:02d}"


def read_rounds(output: Path) -> list[dict[str, Any]]:
    """The rows of ``rounds.csv`` (numbers as floats, ``trained`` as bool); [] if none."""
    path = output / ROUNDS_FILE
    if not path.is_file():
        return []
    rows = []
    with path.open(newline="", encoding="utf-8") as fh:
        for raw in csv.DictReader(fh):
            row: dict[str, Any] = dict(raw)
            for key in ROUND_COLUMNS:
                if key in ("policy", "fitted_freq_hz"):
                    continue
                if key == "trained":
                    row[key] = raw[key] == "True"
                else:
                    row[key] = float(raw[key]) if raw[key] not in ("", None) else math.nan
            row["round"] = int(row["round"])
            rows.append(row)
    return rows


def write_rounds(output: Path, rows: list[dict[str, Any]]) -> None:
    """``rounds.csv`` (written whole, then renamed: a kill leaves the old or the new one)."""
    path = output / ROUNDS_FILE
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(ROUND_COLUMNS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in ROUND_COLUMNS})
    tmp.replace(path)


def plot_rounds(rows: list[dict[str, Any]], path: Path) -> None:
    """Success and settling (÷ the limit where known) against axis minutes."""
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    minutes = [r["axis_total_s"] / 60.0 for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    top.plot(minutes, [100 * r["success_rate"] for r in rows], "o-")
    top.axhline(98, color="grey", ls="--", lw=0.8)
    top.set_ylabel("success, %")
    ratio = [r["settling_ratio_to_limit"] for r in rows]
    if all(math.isfinite(x) for x in ratio):
        bottom.plot(minutes, ratio, "o-")
        bottom.axhline(1.15, color="grey", ls="--", lw=0.8)
        bottom.set_ylabel("median settling ÷ optimal")
    else:
        bottom.plot(minutes, [r["settling_median_s"] for r in rows], "o-")
        bottom.set_ylabel("median settling, s")
    bottom.set_xlabel("axis time, min")
    for r, x, y in zip(rows, minutes, [100 * r["success_rate"] for r in rows], strict=True):
        top.annotate(str(r["round"]), (x, y), textcoords="offset points", xytext=(3, 3))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _policy_of_round(options: OnAxisOptions, k: int) -> Path:
    return options.init if k == 0 else round_dir(options.output, k - 1) / "run"


def _start(options: OnAxisOptions) -> OnAxisOptions:
    """Check the options, write or read ``on_axis.json``; on resume the saved seed, moves per
    round and initial policy apply (so that the rounds go on as they began)."""
    from feedvib.policy_file import find_policy_file

    if options.rounds < 0 or options.moves_per_round < 1 or options.steps_per_round < 1:
        raise ConfigError("--rounds must be ≥ 0, --moves and --steps ≥ 1")
    if options.minutes is not None and not options.minutes > 0:
        raise ConfigError(f"--minutes must be positive, got {options.minutes}")
    state_path = options.output / STATE_FILE
    if options.resume:
        try:
            saved = json.loads(state_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{options.output} holds no `train --ads` run to resume "
                             f"({STATE_FILE} is missing)") from None
        except ValueError as exc:
            raise InputError(f"{state_path} is not readable ({exc})") from None
        return dataclasses.replace(options, init=Path(saved["init"]), seed=int(saved["seed"]),
                                   moves_per_round=int(saved["moves_per_round"]))
    if state_path.exists():
        raise OutputError(f"{options.output} holds a `train --ads` run already; pass --resume "
                          "to continue it or choose another -o folder")
    find_policy_file(options.init)  # a clear error before the axis moves
    options.output.mkdir(parents=True, exist_ok=True)
    state_path.write_text(json.dumps({
        "init": str(options.init), "seed": options.seed,
        "moves_per_round": options.moves_per_round, "target": options.target,
        "net_id": options.net_id, "rig": options.rig.to_dict()}, indent=2) + "\n",
        encoding="utf-8")
    return options


def _set_aside(path: Path) -> None:
    """Keep a cut-off stint's recording next to the rounds, out of the fit's way."""
    if not path.exists():
        return
    n = 0
    while (aside := path.with_name(f"axis.interrupted-{n}.mcap")).exists():
        n += 1
    path.replace(aside)


def train_on_axis(options: OnAxisOptions, progress: Progress | None = None) -> OnAxisResult:
    """Record → fit → train in rounds (see the module docstring).

    :param progress: live progress (see :data:`Progress`); an exception raised in it (e.g.
        ``KeyboardInterrupt``) stops the axis and leaves the run resumable.
    :raises ConfigError: bad options; :raises InputError: no usable initial policy or
        nothing to resume; :raises OutputError: the folder holds a run and not ``resume``;
        :raises DeviceError: the PLC is not reachable or the link was lost (resumable).
    """
    from feedvib.evaluate.inference import load_deployed_policy
    from feedvib.evaluate.session import summarize_records

    report = progress or (lambda info: None)
    options = _start(options)
    out = options.output
    rows = read_rounds(out)
    budget_s = None if options.minutes is None else 60.0 * options.minutes
    stopped = "rounds"
    while True:
        k = len(rows)
        if rows and not rows[-1]["trained"]:
            last = rows[-1]
            if last["round"] >= options.rounds or _over_budget(rows, budget_s):
                stopped = "rounds" if last["round"] >= options.rounds else "minutes"
                break
            _fit_and_train(options, last, rows, report)
            continue
        # The stint of round k with the policy the previous round trained.
        directory = round_dir(out, k)
        recording = directory / "axis.mcap"
        _set_aside(recording)
        policy_path = _policy_of_round(options, k)
        policy = load_deployed_policy(policy_path)
        moves = plan_moves(options.rig, options.moves_per_round, options.seed + k)
        used_s = rows[-1]["axis_total_s"] if rows else 0.0
        done: list[MoveRecord] = []

        def on_move(record: MoveRecord, k: int = k, used_s: float = used_s,
                    done: list[MoveRecord] = done) -> None:
            done.append(record)
            report({"event": "move", "round": k, "move": len(done),
                    "moves": options.moves_per_round, "success": record.success,
                    "settling_s": record.settling_time_s,
                    "success_rate": sum(r.success for r in done) / len(done),
                    "axis_total_s": used_s + sum(r.time_s[-1] if len(r.time_s) else 0.0
                                                 for r in done)})

        stint = run_stint(options, policy, moves, recording, on_move)
        if stint.aborted is not None:
            _set_aside(recording)
            raise DeviceError(f"round {k}: the stint on the axis ended early ({stint.aborted}); "
                              f"the axis is stopped; continue with --resume once the PLC "
                              f"answers again")
        summary = summarize_records(stint.records)
        limit_s = (limit_settling_s(options.truth, options.moves_per_round, options.seed + k)
                   if options.truth is not None else math.nan)
        median = float(summary.get("settling_median_s", math.nan))
        row = {"round": k, "policy": str(policy_path), "moves": len(stint.records),
               "axis_s": stint.axis_s, "axis_total_s": used_s + stint.axis_s,
               "success_rate": float(summary["success_rate"]), "settling_median_s": median,
               "settling_ratio_to_limit": median / limit_s if math.isfinite(limit_s) and
               limit_s > 0 else math.nan,
               "faults": int(summary["faults"]), "trained": False, "train_steps": math.nan,
               "train_success_rate": math.nan, "fitted_freq_hz": ""}
        rows.append(row)
        write_rounds(out, rows)
        plot_rounds(rows, out / PLOT_FILE)
        report({"event": "round", **row})
    report({"event": "done", "stopped": stopped})
    return OnAxisResult(out, rows, stopped, Path(rows[-1]["policy"]) if rows else None)


def _over_budget(rows: list[dict[str, Any]], budget_s: float | None) -> bool:
    """Would one more stint (as long as the last) pass the axis time budget?"""
    if budget_s is None or not rows:
        return False
    return rows[-1]["axis_total_s"] + rows[-1]["axis_s"] > budget_s


def _fit_and_train(options: OnAxisOptions, row: dict[str, Any], rows: list[dict[str, Any]],
                   report: Progress) -> None:
    """Refit the surrogate from every stint so far and train the next policy from this
    round's; mark the row trained."""
    from feedvib.policy_file import load_policy
    from feedvib.surrogate.fit import fit_recordings
    from feedvib.train.config import train_config_from_dict
    from feedvib.train.ppo_lstm import init_settings, train

    k = row["round"]
    directory = round_dir(options.output, k)
    recordings = [round_dir(options.output, i) / "axis.mcap" for i in range(k + 1)]
    report({"event": "fit", "round": k, "recordings": len(recordings)})
    surrogate_path = directory / "surrogate.json"
    fitted = fit_recordings(recordings, surrogate_path, force=True, seed=options.seed)
    freqs = ";".join(f"{m['freq_hz'].value:.3f}" for m in fitted.surrogate.modes)
    run_dir = directory / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # a training cut short: start it again from the same policy
    start_policy = _policy_of_round(options, k)
    fields = init_settings(load_policy(start_policy).meta)
    fields.update(ROUND_SETTINGS)
    fields.update(options.settings)
    fields.update(run_dir=str(run_dir), surrogate_path=str(surrogate_path),
                  rig_path=None, seed=options.seed + k, total_steps=options.steps_per_round)
    config = train_config_from_dict(fields)
    started = time.perf_counter()
    result = train(config, rig=options.rig, progress=report, init=start_policy)
    if result.interrupted:
        raise KeyboardInterrupt
    row.update(trained=True, train_steps=result.steps, train_success_rate=result.success_rate,
               fitted_freq_hz=freqs, train_wall_s=time.perf_counter() - started)
    write_rounds(options.output, rows)
