"""Plans told the room ahead: the observation does not say where a move starts, so a plan
assumes its target 1 mm inside a soft limit, where the safety envelope slows the arrival;
the runner and ``run_moves`` know the start and tell every policy that plans
(``set_move_rooms``), so a move far from a limit gets the plan solved with its start known."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedvib.ads.safety import SafeAxis
from feedvib.ads.sim_axis import SimAxis
from feedvib.config import RandomizeParams, reference_rig
from feedvib.control.feedforward import MovePlanner
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.policies import OptimalPolicy
from feedvib.evaluate.batch import PlannedCommands, run_moves
from feedvib.evaluate.deflection import StateDeflection
from feedvib.evaluate.records import Move
from feedvib.evaluate.runner import Runner
from feedvib.plant.params import nominal_params
from feedvib.safety import LIMIT_MARGIN_MM, room_ahead_mm

REF = reference_rig()
#: Braking at 5,600 mm/s² with 12 ms of camera latency: the envelope binds the worst case.
SLOW = REF.replace(axis=dataclasses.replace(REF.axis, accel_limit_mm_s2=5600.0),
                   sensors=dataclasses.replace(REF.sensors, camera_latency_s=0.012))


def test_the_room_ahead_is_the_room_to_the_limit_less_the_margin_never_the_worst_case() -> None:
    lim = SLOW.limits
    assert room_ahead_mm(lim, 200.0, 100.0) == pytest.approx(lim.soft_max_mm - 200.0 - 1.0)
    assert room_ahead_mm(lim, 200.0, -100.0) == pytest.approx(200.0 - lim.soft_min_mm - 1.0)
    # A target 0.5 mm inside the limit: the worst case a plan assumes anyway.
    near = lim.soft_max_mm - 0.5 - 100.0
    assert room_ahead_mm(lim, near, 100.0) == pytest.approx(100.0 + LIMIT_MARGIN_MM)


@pytest.mark.parametrize("distance_mm", [90.0, 150.0, -120.0])
def test_a_plan_told_the_room_is_the_move_solved_with_its_start_known(distance_mm) -> None:
    start = 250.0 - distance_mm / 2
    room = room_ahead_mm(SLOW.limits, start, distance_mm)
    planner = MovePlanner(SLOW)
    told = planner.plan(distance_mm, room)
    known = OptimalPlanner(SLOW).solve(abs(distance_mm), room_mm=room)
    assert told.n_steps == known.n_steps
    np.testing.assert_allclose(told.commands_mm_s, known.commands_mm_s, atol=1e-9)
    # Planned for a target next to a limit the arrival is slower, by steps.
    assert planner.plan(distance_mm).n_steps >= told.n_steps + 2


def _moves(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    start = rng.uniform(150.0, 350.0, n)
    return start, start + rng.choice([-1.0, 1.0], n) * rng.uniform(60.0, 140.0, n)


def test_run_moves_tells_a_planning_policy_where_each_move_starts() -> None:
    """On the exact model the optimal move told its room settles as the physical limit does
    (the plan solved with the start known), move for move; not told, it is later."""
    start, target = _moves(12)
    params = nominal_params(SLOW, len(start))
    lead = SLOW.timing.command_lead_cycles
    limit_planner = OptimalPlanner(SLOW)
    limit = run_moves(PlannedCommands([limit_planner.solve(t - s, start_mm=s).commands_mm_s
                                       for s, t in zip(start, target, strict=True)],
                                      SLOW.limits.velocity_mm_s),
                      SLOW, start, target, params, command_lead_cycles=lead)
    told = run_moves(OptimalPolicy(SLOW), SLOW, start, target, params, command_lead_cycles=lead)
    blind = OptimalPolicy(SLOW)
    blind.set_move_rooms = None  # as before the runner told the room
    unaware = run_moves(blind, SLOW, start, target, params, command_lead_cycles=lead)
    settle = {name: np.array([m.settling_time_s for m in moves]) for name, moves in
              (("limit", limit), ("told", told), ("unaware", unaware))}
    assert np.isfinite(settle["limit"]).all()
    np.testing.assert_allclose(settle["told"], settle["limit"], atol=1e-9)
    assert np.count_nonzero(settle["unaware"] > settle["told"] + 0.03) >= 6


class RoomRecorder(OptimalPolicy):
    """The optimal move, keeping every room it is told and every plan it solves."""

    def __init__(self, config) -> None:
        super().__init__(config)
        self.told: list[float] = []
        self.solved: list[tuple[float, float | None]] = []

    def set_move_rooms(self, room_mm) -> None:
        super().set_move_rooms(room_mm)
        self.told.append(float(np.asarray(room_mm).reshape(-1)[0]))

    def _plan(self, distance_mm, room_mm=None):
        self.solved.append((distance_mm, room_mm))
        return super()._plan(distance_mm, room_mm)


def test_the_runner_tells_the_room_ahead_when_planning_and_when_the_move_starts() -> None:
    """Each move's room reaches the policy before its plan is made ahead and again before
    the move starts, the same value, so the move plays the plan made ahead (no solve in the
    real-time loop), and it is the room from the planned start."""
    cfg = SLOW.replace(task=dataclasses.replace(SLOW.task, horizon_steps=60))
    moves = [Move(0, 200.0, 300.0), Move(1, 300.0, 190.0)]
    policy = RoomRecorder(cfg)
    axis = SimAxis(cfg, position_mm=200.0, deflection=True)
    with SafeAxis(axis, cfg) as safe:
        result = Runner(safe, cfg, StateDeflection(), clock=axis.clock).run(
            {"optimal": policy}, moves)
    assert all(r.fault is None for r in result.records["optimal"])
    rooms = [room_ahead_mm(cfg.limits, m.start_mm, m.distance_mm) for m in moves]
    assert policy.told == pytest.approx([rooms[0], rooms[1], rooms[0], rooms[1]])
    # Two plans solved, both ahead of the moves, each with its move's room.
    assert [room for _, room in policy.solved] == pytest.approx(rooms)


def test_the_choice_of_plan_judges_the_plans_told_their_room() -> None:
    """``simulate_plans`` (the choice of plan) plays each move's plan for the room ahead of
    its start, as deployed: on the slow-braking axis its moves settle sooner than the same
    moves planned for a target next to a limit."""
    from feedvib.control.feedforward import distance_grid_mm
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.envs.feedforward import FeedforwardVecEnv
    from feedvib.train.settle_choice import simulate_plans

    planner = MovePlanner(SLOW, distance_grid_mm(SLOW, 8))
    _, told = simulate_plans(SLOW, planner, (1.0,), n_moves=8, seed=3)

    def unaware_median() -> float:
        env = FeedforwardVecEnv(FeedDriveVecEnv(SLOW.replace(randomize=RandomizeParams()), 8,
                                                seed=3, distance_grid_mm=planner.grid_mm,
                                                randomize=False,
                                                command_lead_cycles=SLOW.timing.command_lead_cycles),
                                planner.with_command_lead(SLOW.timing.command_lead_cycles))
        env.reset()
        for _ in range(SLOW.task.horizon_steps):
            _, _, _, infos = env.step(np.zeros((8, 1), np.float32))
        return float(np.median([info["settling_time_s"] for info in infos]))

    assert told[0] < unaware_median() - 0.03
