"""The best classical bar: which method it names, and how the policy is set against it."""

from __future__ import annotations

import math

import pytest

from feedvib.evaluate.compare import best_classical, versus_best_classical


def _row(success: float, median: float) -> dict[str, float]:
    return {"success_rate": success, "settling_median_s": median}


def test_fastest_classical_that_settles_98_percent():
    table = {
        "rl": _row(1.0, 0.30),       # the policy is not classical
        "limit": _row(1.0, 0.35),    # nor is the optimum on the TRUE plant
        "zv": _row(0.95, 0.40),      # fast, but misses moves
        "zvd": _row(1.0, 0.55),
        "optimal": _row(0.98, 0.50),
        "zvd-step": _row(1.0, math.nan),
    }
    assert best_classical(table) == ("optimal", 0.50)
    assert best_classical(table, min_success=0.9) == ("zv", 0.40)
    assert best_classical({"rl": _row(1.0, 0.3), "zv": _row(0.5, 0.4)}) is None


@pytest.mark.parametrize("rl_median, word", [(0.45, "beats"), (0.66, "trails")])
def test_policy_ratio_to_the_bar(rl_median, word):
    table = {"rl": _row(1.0, rl_median), "zvd": _row(1.0, 0.60), "unshaped": _row(0.0, math.nan)}
    v = versus_best_classical(table)
    assert v["best"] == "zvd" and v["ratio"] == pytest.approx(rl_median / 0.60)
    assert word in v["text"] and "zvd" in v["text"]
    percent = round(100 * abs(1 - rl_median / 0.60))
    assert f"{percent} %" in v["text"]


def test_no_bar_and_no_policy():
    assert versus_best_classical({"zv": _row(1.0, 0.5)})["text"].endswith("zv, median 0.500 s")
    v = versus_best_classical({"rl": _row(1.0, 0.4), "zv": _row(0.1, 0.5)})
    assert v["best"] is None and "no classical method" in v["text"]
    v = versus_best_classical({"rl": _row(0.0, math.nan), "zv": _row(1.0, 0.5)})
    assert math.isnan(v["ratio"]) and "settles no move" in v["text"]
