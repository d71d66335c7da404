"""``benchmarks/bench_plc_clock.py``: its disturbances are seeded and in range, and a short run
keeps every move on the PLC's time."""

from __future__ import annotations

from benchmarks import bench_plc_clock as bench


def test_disturbances_are_seeded_and_within_their_ranges() -> None:
    drawn = bench.disturbance(3, 60.0)
    assert drawn == bench.disturbance(3, 60.0) and drawn != bench.disturbance(4, 60.0)
    assert abs(drawn["rate"] - 1.0) <= bench.DRIFT_PPM * 1e-6
    low, high = bench.PAUSE_CYCLES
    assert drawn["pauses"] and all(0.0 < t < 60.0 and low <= c <= high
                                   for t, c in drawn["pauses"])


def test_a_short_run_keeps_every_move_on_the_plcs_time() -> None:
    result = bench.run(n_seeds=1, n_moves=6)
    assert result["passed"] and result["plc_time_moves_off"] == 0
    assert result["moves"] == 2 * 6  # ZV and ZVD
    for row in result["rows"]:
        assert row["plc_time"]["new_anchors"] == 0 and row["plc_time"]["worst_mm"] <= 1e-3
