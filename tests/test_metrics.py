"""§7 metrics on hand-made trajectories with known answers, and their invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import TaskParams
from feedvib.errors import InputError
from feedvib.metrics import (
    REST_COMMAND_FRACTION,
    MoveMetrics,
    goal_trace,
    motion_rest_index,
    move_metrics,
    rest_index,
    settling_index,
    summarize,
)

TASK = TaskParams(deflection_history=2, vibration_tol_mm=0.05, position_tol_frac=0.01,
                  position_tol_min_mm=0.1)


def test_hand_made_move():
    # 100 mm move sampled every 0.1 s: tolerance 1 mm; arrives at index 3, rings until 5.
    t = np.arange(10) * 0.1
    pos = np.array([0, 40, 80, 99.5, 100.2, 100.0, 100.0, 100.0, 100.0, 100.0])
    defl = np.array([0, -0.5, 0.3, 0.2, -0.1, 0.06, 0.01, -0.02, 0.0, 0.0])
    m = move_metrics(t, pos, defl, 0.0, 100.0, TASK)
    # Goal needs the last 2 samples calm: index 6 has |0.06| in its window, index 7 is first.
    assert m.settling_time_s == pytest.approx(0.7)
    assert m.arrival_vibration_mm == pytest.approx(0.2)  # from index 3 on
    assert math.isnan(m.residual_vibration_mm)  # no commands given: unknown
    assert m.peak_deflection_mm == pytest.approx(0.5)
    assert m.final_error_mm == pytest.approx(0.0)
    assert m.success


def test_residual_counts_from_the_commanded_rest():
    # Commands 0…3 move (0.4 mm/s is below 0.5 % of the 100 mm/s peak: rest), so the motion is
    # at rest from sample 4 on; the braking peak 0.5 at sample 3 is not residual, 0.3 is.
    t = np.arange(8) * 0.02
    pos = np.array([0, 2, 4, 5, 5, 5, 5, 5.0])
    defl = np.array([0, 0.2, -0.4, 0.5, -0.3, 0.2, -0.1, 0.0])
    commands = np.array([100.0, 100.0, 50.0, 10.0, 0.4, 0.0, 0.0])
    m = move_metrics(t, pos, defl, 0.0, 5.0, TASK, commands)
    assert m.residual_vibration_mm == pytest.approx(0.3)
    assert m.residual_rms_mm == pytest.approx(math.sqrt((0.09 + 0.04 + 0.01) / 4))
    assert m.arrival_vibration_mm == pytest.approx(0.5)  # in position from sample 3


def test_residual_waits_for_the_carriage_to_follow_the_commands_to_rest():
    # The commands rest from sample 3 on, but the lagging drive still carries the carriage
    # 0.3 mm (15 mm/s, above 0.5 % of the 100 mm/s peak) over the step to sample 4: that
    # sample's 0.45 mm is the braking, the residual starts at sample 5.
    t = np.arange(8) * 0.02
    pos = np.array([0, 2, 4, 5, 5.3, 5.3, 5.3, 5.3])
    defl = np.array([0, 0.2, -0.4, 0.5, -0.45, 0.2, -0.1, 0.0])
    commands = np.array([100.0, 100.0, 50.0, 0.0, 0.0, 0.0, 0.0])
    assert motion_rest_index(t, pos, commands) == 5
    m = move_metrics(t, pos, defl, 0.0, 5.3, TASK, commands)
    assert m.residual_vibration_mm == pytest.approx(0.2)
    assert m.residual_rms_mm == pytest.approx(math.sqrt((0.04 + 0.01) / 3))


@given(st.lists(st.floats(-400, 400), min_size=1, max_size=30),
       st.lists(st.floats(-1, 1), min_size=31, max_size=31), st.floats(0, 1.0))
def test_the_motion_rests_no_earlier_than_the_commands(commands, steps_mm, lag_steps):
    commands = np.array(commands)
    position = np.cumsum(steps_mm)[:len(commands) + 1]
    t = np.arange(len(position)) * 0.02
    first = motion_rest_index(t, position, commands, lag_steps)
    assert min(rest_index(commands, lag_steps), len(position) - 1) <= first <= len(position) - 1
    if first < len(position) - 1 and first > 0:
        peak = np.abs(commands).max()
        assert abs(position[first] - position[first - 1]) <= REST_COMMAND_FRACTION * peak * 0.02 \
            + 1e-12


def test_a_command_that_never_rests_leaves_the_last_sample():
    t = np.arange(4) * 0.02
    m = move_metrics(t, [0, 1, 2, 3.0], [0, 0.1, -0.2, 0.07], 0.0, 3.0, TASK,
                     np.array([50.0, 50.0, 50.0]))
    assert m.residual_vibration_mm == pytest.approx(0.07)


def test_goal_lost_again_counts_from_the_last_entry():
    t = np.arange(8) * 0.02
    pos = np.full(8, 50.0)
    defl = np.array([0, 0, 0, 0.1, 0, 0, 0, 0])  # a knock at index 3
    m = move_metrics(t, pos, defl, 0.0, 50.0, TASK)
    assert m.settling_time_s == pytest.approx(5 * 0.02)


def test_never_settled():
    t = np.arange(5) * 0.1
    pos = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    m = move_metrics(t, pos, np.zeros(5), 0.0, 100.0, TASK)
    assert math.isinf(m.settling_time_s) and not m.success
    assert math.isnan(m.residual_vibration_mm)
    assert m.final_error_mm == pytest.approx(-60.0)


def test_minimum_position_tolerance_for_short_moves():
    # 5 mm move: 1 % would be 0.05 mm, the minimum 0.1 mm applies.
    t = np.arange(3) * 0.1
    m = move_metrics(t, [0.0, 4.95, 4.92], [0.0, 0.0, 0.0], 0.0, 5.0, TASK)
    assert m.settling_time_s == pytest.approx(0.1)


def test_bad_arrays_are_refused():
    with pytest.raises(InputError):
        move_metrics(np.arange(3), np.zeros(4), np.zeros(3), 0.0, 1.0, TASK)
    with pytest.raises(InputError):
        move_metrics(np.arange(2), [0.0, np.nan], [0.0, 0.0], 0.0, 1.0, TASK)
    with pytest.raises(InputError):
        summarize([])


def test_summarize_known_values():
    def mm(settle, residual, peak, err):
        return MoveMetrics(10.0, settle, residual, peak, err, math.isfinite(settle))

    s = summarize([mm(0.5, 0.01, 1.0, 0.1), mm(1.0, 0.03, 2.0, -0.3), mm(math.inf, 0.2, 3.0, 1.0),
                   mm(1.5, math.nan, 0.5, 0.0)])
    assert s["n_moves"] == 4 and s["success_rate"] == pytest.approx(0.75)
    assert s["settling_median_s"] == pytest.approx(1.0)
    assert s["settling_p90_s"] == pytest.approx(1.4)
    assert s["settling_median_all_s"] == pytest.approx(1.25)
    assert s["residual_mean_mm"] == pytest.approx(0.08)
    assert s["residual_max_mm"] == pytest.approx(0.2)
    assert s["peak_deflection_max_mm"] == pytest.approx(3.0)
    assert s["final_error_abs_max_mm"] == pytest.approx(1.0)


trajectories = st.integers(2, 40).flatmap(lambda n: st.tuples(
    st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n),
    st.lists(st.floats(-0.2, 0.2), min_size=n, max_size=n)))


@settings(max_examples=50, deadline=None)
@given(samples=trajectories, extra=st.integers(1, 30))
def test_longer_settled_tail_keeps_the_settling_time(samples, extra):
    errors, deflections = samples
    target = 100.0
    t = np.arange(len(errors)) * 0.02
    pos = target + np.asarray(errors)
    m = move_metrics(t, pos, deflections, 0.0, target, TASK)
    # Append samples that sit still at the target: a settled move stays settled at the same
    # time, an unsettled one settles at the latest where the calm tail begins.
    t2 = np.arange(len(errors) + extra) * 0.02
    pos2 = np.concatenate([pos, np.full(extra, target)])
    defl2 = np.concatenate([deflections, np.zeros(extra)])
    m2 = move_metrics(t2, pos2, defl2, 0.0, target, TASK)
    if m.success:
        assert m2.settling_time_s == pytest.approx(m.settling_time_s)
    elif extra >= TASK.deflection_history:
        assert m2.success and m2.settling_time_s <= t2[len(errors) + TASK.deflection_history - 1]
    assert m2.settling_time_s >= 0


@settings(max_examples=60, deadline=None)
@given(goal=st.lists(st.booleans(), min_size=1, max_size=30))
def test_settling_index_definition(goal):
    index = settling_index(np.array(goal))
    if not goal[-1]:
        assert index is None
    else:
        assert all(goal[index:]) and (index == 0 or not goal[index - 1])


def test_goal_trace_matches_task_goal():
    pos = np.array([0.0, 99.0, 100.0, 100.0])
    defl = np.array([0.0, 0.0, 0.06, 0.0])
    np.testing.assert_array_equal(goal_trace(pos, defl, 0.0, 100.0, TASK),
                                  [False, True, False, False])
