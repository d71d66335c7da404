"""The slack benchmark's arithmetic on scripted choice tables, and its command line."""

from __future__ import annotations

import pytest

from benchmarks.bench_choice_slack import parse_rigs, picks, summarise
from feedvib.train.settle_choice import CandidateResult

SHIFTS = (0.8, 0.9, 1.0, 1.1, 1.2)


def _candidate(kind: str, medians: tuple[float, ...], damping: float = 0.0,
               success: float = 1.0) -> CandidateResult:
    return CandidateResult(kind, damping, 4.0 if damping else 0.0, False, 1.0, SHIFTS,
                           (success,) * 5, medians)


# Family axis 42's two leading candidates on its fit (the choice's own table).
ROBUST = _candidate("robust", (0.82,) * 5)
REGULATOR = _candidate("optimal", (1.76, 1.16, 0.76, 1.00, 1.14), damping=0.05)


def test_parse_rigs_takes_indices_ranges_and_the_reference() -> None:
    assert parse_rigs("0-2,5,reference") == [0, 1, 2, 5, "reference"]
    with pytest.raises(ValueError):
        parse_rigs("zero")


def test_picks_divide_by_the_fastest_eligible_nominal_median() -> None:
    failing = _candidate("zv", (0.5,) * 5, success=0.5)  # faster, not eligible
    picked = picks([ROBUST, REGULATOR, failing], 0.02, (0.03, 0.1))
    assert picked[0.03]["label"] == REGULATOR.label and not picked[0.03]["robust"]
    assert picked[0.03]["nominal"] == pytest.approx(1.0)
    assert picked[0.03]["low"] == pytest.approx(1.76 / 0.76)
    assert picked[0.1]["robust"]
    assert picked[0.1]["nominal"] == pytest.approx(0.82 / 0.76)
    assert picked[0.1]["high"] == pytest.approx(0.82 / 0.76)
    summary = summarise([picked, picks([ROBUST], 0.02, (0.03, 0.1))], (0.03, 0.1))
    assert summary["0.03"]["robust_picked"] == 1 and summary["0.1"]["robust_picked"] == 2
    assert summary["0.1"]["nominal_worst"] == pytest.approx(0.82 / 0.76, abs=1e-3)
    assert summary["0.03"]["low_shift_mean"] == pytest.approx((1.76 / 0.76 + 1) / 2, abs=1e-3)
