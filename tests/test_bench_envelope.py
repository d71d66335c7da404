"""The envelope benchmark: its comparison finds the earlier envelope's overshoot."""

from __future__ import annotations

from benchmarks.bench_envelope import drive, worst_excursion_mm


def test_the_earlier_envelope_overshoots_a_fast_loop_and_this_one_does_not() -> None:
    fast = drive(0.004, None, 20_000.0)
    assert worst_excursion_mm(fast, 20, 300, 80, seed=1, earlier=True) > 0.01
    assert worst_excursion_mm(fast, 20, 300, 80, seed=1) <= 1e-6


def test_at_the_plc_s_cycle_the_acceleration_matters() -> None:
    lagging = drive(0.012, 0.71, 20_000.0)
    assert worst_excursion_mm(lagging, 1, 200, 25, seed=1, earlier=True) > 0.01
    assert worst_excursion_mm(lagging, 1, 200, 25, seed=1) <= 1e-6
