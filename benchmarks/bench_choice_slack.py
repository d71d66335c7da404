"""What the plan choice's slack trades: speed on the model against speed with it 20 % off.

``feedforward=auto`` (:mod:`feedvib.train.settle_choice`) keeps, among the candidates that
settle every frequency shift on the model, those within the slack of the fastest there, and
of those the one with the shortest median averaged over the shifts. The pick is a pure
function of the candidates' table, so this benchmark makes the table once per rig, as
``feedvib train`` would (the family's rig, its 60 s recording fitted, the default
:class:`~feedvib.train.config.TrainConfig`), and picks from it at every slack asked for.

Per slack, over the rigs: how often the robust move is picked, and the picked candidate's
median settling on the model ÷ the fastest eligible candidate's nominal median, nominal and
at the frequency shifts 0.8 and 1.2; per rig, every slack's pick. The stock alternative is
the old default, 0.03. There is no pass/fail target: the result is a measurement (the
README's "The choice's slack" quotes a run over ``--rigs 0-15,40-71,reference``).

Options (``python -m benchmarks.bench_choice_slack --help``): ``--rigs 0-15,reference``
(family indices and ranges, ``reference`` for the reference rig; the default),
``--slacks 0.03,0.05,0.1,0.15``, ``--workers 2``. About a minute per rig on one core.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from feedvib.jsonsafe import to_jsonable
from feedvib.train.settle_choice import (
    CandidateResult,
    fastest_candidate,
    never_settled_if_nan,
    pick_candidate,
)

DEFAULT_RIGS = "0-15,reference"
DEFAULT_SLACKS = "0.03,0.05,0.1,0.15"


def parse_rigs(text: str) -> list[int | str]:
    """``"0-3,7,reference"`` → ``[0, 1, 2, 3, 7, "reference"]``.

    :raises ValueError: a part that is neither an index, a range nor ``reference``.
    """
    rigs: list[int | str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if part == "reference":
            rigs.append(part)
        elif "-" in part:
            first, last = (int(x) for x in part.split("-", 1))
            rigs.extend(range(first, last + 1))
        else:
            rigs.append(int(part))
    return rigs


def candidate_table(rig_name: int | str) -> dict[str, Any]:
    """The choice's candidates for one rig's fitted model (or the reference rig itself)."""
    from benchmarks.bench_policy_family import draw_rig, fit_surrogate
    from feedvib.config import RandomizeParams, reference_rig
    from feedvib.control.feedforward import distance_grid_mm
    from feedvib.train.config import TrainConfig
    from feedvib.train.settle_choice import choose_feedforward

    if rig_name == "reference":
        model = reference_rig().replace(randomize=RandomizeParams())
    else:
        model = fit_surrogate(draw_rig(int(rig_name)), int(rig_name))
    config = TrainConfig()
    choice = choose_feedforward(model, config.feedforward_detune,
                                distance_grid_mm(model, config.feedforward_grid),
                                n_moves=config.feedforward_choice_moves,
                                seed=config.eval_seed, slack=config.feedforward_choice_slack)
    return {"rig": rig_name, "step_s": model.timing.control_step_s,
            "choosing_s": round(choice.choosing_s, 1),
            "candidates": choice.candidates}


def picks(candidates: Sequence[CandidateResult], step_s: float,
          slacks: Sequence[float]) -> dict[float, dict[str, Any]]:
    """Per slack: the picked candidate's label and its medians ÷ the fastest eligible nominal
    median (``nominal``, and at the lowest and highest shift).

    :param candidates: one rig's candidates (the fallback first, as the choice orders them).
    :param step_s: the control step, s.
    :param slacks: the slacks to pick at.
    """
    fastest = never_settled_if_nan(candidates[fastest_candidate(candidates)].nominal_settling_s)
    out: dict[float, dict[str, Any]] = {}
    for slack in slacks:
        chosen = candidates[pick_candidate(candidates, slack, step_s)]
        shifts = chosen.shifts
        ratio = {label: never_settled_if_nan(chosen.median_settling_s[shifts.index(shift)])
                 / fastest
                 for label, shift in (("nominal", 1.0), ("low", min(shifts)),
                                      ("high", max(shifts)))}
        out[slack] = {"label": chosen.label, "robust": chosen.kind == "robust", **ratio}
    return out


def summarise(per_rig: Sequence[dict[float, dict[str, Any]]],
              slacks: Sequence[float]) -> dict[str, dict[str, float]]:
    """Per slack, over the rigs: robust picks, and the mean (and worst nominal) ratios."""
    summary = {}
    for slack in slacks:
        rows = [rig[slack] for rig in per_rig]
        nominal = np.array([r["nominal"] for r in rows])
        summary[f"{slack:g}"] = {
            "rigs": len(rows),
            "robust_picked": sum(r["robust"] for r in rows),
            "nominal_mean": round(float(nominal.mean()), 3),
            "nominal_worst": round(float(nominal.max()), 3),
            "low_shift_mean": round(float(np.mean([r["low"] for r in rows])), 3),
            "high_shift_mean": round(float(np.mean([r["high"] for r in rows])), 3),
        }
    return summary


def _rigs_option(text: str) -> str:
    try:
        parse_rigs(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected family indices, ranges and 'reference', e.g. 0-15,reference"
        ) from None
    return text


def _slacks_option(text: str) -> str:
    try:
        values = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        values = []
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected slacks ≥ 0, e.g. 0.03,0.1")
    return text


def options() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rigs", type=_rigs_option,
                        help=f"family indices and ranges, and 'reference' "
                             f"(default {DEFAULT_RIGS})")
    parser.add_argument("--slacks", type=_slacks_option,
                        help=f"comma-separated slacks (default {DEFAULT_SLACKS})")
    parser.add_argument("--workers", type=int, help="processes at once (default 2)")
    return parser


def run(rigs: str = DEFAULT_RIGS, slacks: str = DEFAULT_SLACKS,
        workers: int = 2) -> dict[str, Any]:
    """Make every rig's table, then pick from it at every slack.

    :param rigs: as ``--rigs``.
    :param slacks: as ``--slacks``.
    :param workers: processes making tables at once.
    """
    names = parse_rigs(rigs)
    chosen_slacks = [float(s) for s in slacks.split(",") if s.strip()]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        tables = list(pool.map(candidate_table, names))
    per_rig = [picks(t["candidates"], t["step_s"], chosen_slacks) for t in tables]
    return to_jsonable({
        "slacks": chosen_slacks,
        "summary": summarise(per_rig, chosen_slacks),
        "rigs": [{"rig": t["rig"], "choosing_s": t["choosing_s"],
                  "picks": {f"{s:g}": p for s, p in picked.items()},
                  "candidates": [dataclasses.asdict(c) for c in t["candidates"]]}
                 for t, picked in zip(tables, per_rig, strict=True)],
    })


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("choice_slack")
