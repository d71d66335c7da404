"""The command lead (``timing.command_lead_s``): on a PLC with the command cycle a command takes
effect that many cycles after the state it answers. ``SimAxis`` times its commands so, as
``PyadsAxis`` does; a residual policy reads its plan that much earlier
(``FeedforwardPolicy.set_command_lead``, called by the runner), and the residual vibration
starts once the last command has taken effect and ended."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from inner_policies import ZeroCorrection

from feedvib.ads.safety import SafeAxis
from feedvib.ads.sim_axis import SimAxis
from feedvib.config import RandomizeParams, reference_rig
from feedvib.control.feedforward import FeedforwardPolicy, MovePlanner, planner_for
from feedvib.errors import ConfigError
from feedvib.evaluate.deflection import StateDeflection
from feedvib.evaluate.records import plan_moves
from feedvib.evaluate.runner import Runner
from feedvib.metrics import rest_index

RIG = reference_rig().replace(randomize=RandomizeParams())
LEAD = RIG.timing.command_lead_cycles
STEP = RIG.timing.cycles_per_step
#: The plan plus the settle regulator with its lead, as feedforward=auto picks it here.
SETTINGS = {"feedforward": "optimal", "settle_damping": 0.1, "settle_bandwidth_per_s": 4.0,
            "settle_lead": True}


class UnawareOfTheLead(FeedforwardPolicy):
    """The same policy, reading its plan as if every command applied at once."""

    def set_command_lead(self, lead_cycles: int) -> None:
        pass


def test_sim_axis_takes_each_command_the_lead_after_the_state_it_answers() -> None:
    assert 0 < LEAD < STEP  # the default: half a control step
    axis = SimAxis(RIG, position_mm=250.0, deflection=True)
    assert axis.command_lead_cycles == LEAD
    assert SimAxis(RIG, command_cycle=False).command_lead_cycles == 0
    axis.enable()
    reads, commands = [], [40.0, 80.0, -20.0, 0.0, 60.0]
    for velocity in commands:
        reads.append(axis.read_state().plc_cycle)
        axis.command(velocity)
        axis.advance_cycles(STEP)
    rows = axis.read_state().samples
    applied = dict(zip(rows[:, 0].astype(int).tolist(), rows[:, 4].tolist(), strict=True))
    for k, (read, velocity) in enumerate(zip(reads, commands, strict=True)):
        before = 0.0 if k == 0 else commands[k - 1]
        # The previous command up to the due cycle, this one from it for a whole step.
        assert applied[read + LEAD - 1] == before
        for cycle in range(read + LEAD, min(read + LEAD + STEP, max(applied) + 1)):
            assert applied[cycle] == velocity


def test_a_planner_for_the_lead_reads_its_deflection_that_much_earlier() -> None:
    distance = 120.0
    planner = MovePlanner(RIG)
    led = planner.with_command_lead(LEAD)
    assert led.command_lead_cycles == LEAD and planner.with_command_lead(0) is planner
    # The same as a sensor that lags by the lead more (closed form of the table's shift).
    later = RIG.replace(sensors=dataclasses.replace(
        RIG.sensors, camera_latency_s=RIG.sensors.camera_latency_s
        + LEAD * RIG.timing.plc_cycle_s))
    lagging = MovePlanner(later)
    assert lagging.sensor_lag_cycles == planner.sensor_lag_cycles + LEAD
    np.testing.assert_allclose(led.plan(distance).sensed_deflection_mm,
                               lagging.plan(distance).sensed_deflection_mm, atol=1e-12)
    # Positions between the step boundaries: start and end are where the plan is at rest.
    error = led.plan(distance).position_error_mm
    assert error[0] == pytest.approx(-distance)
    planned = planner.plan(distance).position_error_mm
    # A state read half a step before each boundary: between the plan's two boundaries.
    assert np.all((error[1:] >= planned[:-1] - 1e-9) & (error[1:] <= planned[1:] + 1e-9))
    # The sensor shows the plan's end 22 cycles after it: one step more in the table.
    assert len(led.plan(distance).sensed_deflection_mm) == len(planned) + 2
    with pytest.raises(ConfigError, match="within one control step"):
        planner.with_command_lead(STEP)


def test_the_settle_lead_predicts_over_the_command_lead_too() -> None:
    planner = planner_for(RIG, SETTINGS)
    led = planner.with_command_lead(LEAD)
    assert led.settle.lead_s == pytest.approx(planner.settle.lead_s
                                              + LEAD * RIG.timing.plc_cycle_s)
    assert led.settle.deflection_gain_per_s == planner.settle.deflection_gain_per_s


def _median_settling_s(policy: FeedforwardPolicy, command_cycle: bool) -> float:
    moves = plan_moves(RIG, 6, seed=4)
    axis = SimAxis(RIG, position_mm=moves[0].start_mm, deflection=True, seed=4,
                   command_cycle=command_cycle)
    with SafeAxis(axis, RIG) as safe:
        result = Runner(safe, RIG, StateDeflection(), clock=axis.clock).run({"rl": policy},
                                                                          moves)
    records = result.records["rl"]
    assert all(r.fault is None for r in records)
    return float(np.median([r.settling_time_s for r in records]))


def test_a_residual_policy_told_the_lead_settles_as_fast_as_without_one() -> None:
    """On the model itself the plan ends at rest; over the lead, a regulator that compares
    the deflection with the plan's at the wrong time reads a braking transient the plan
    predicted as ringing, and pushes the carriage off its target. The regulator starts at
    the plan's end here: its quiet steps after it would hide most of the misreading."""
    def planner() -> MovePlanner:
        made = planner_for(RIG, SETTINGS)
        return made.with_settle(dataclasses.replace(made.settle, quiet_steps=0))

    at_once = _median_settling_s(FeedforwardPolicy(ZeroCorrection(), planner()),
                                 command_cycle=False)
    told = _median_settling_s(FeedforwardPolicy(ZeroCorrection(), planner()), command_cycle=True)
    unaware = _median_settling_s(UnawareOfTheLead(ZeroCorrection(), planner()),
                                 command_cycle=True)
    step_s = RIG.timing.control_step_s
    assert told <= at_once + 1.5 * step_s
    assert unaware >= told + 3 * step_s


def test_the_residual_starts_once_the_last_command_has_ended() -> None:
    commands = np.array([100.0, 300.0, 300.0, 50.0, 0.0, 0.0])
    assert rest_index(commands) == 4
    assert rest_index(commands, command_lag_steps=0.5) == 5
    assert rest_index(commands, command_lag_steps=1.0) == 5
    assert rest_index(np.zeros(4), command_lag_steps=0.5) == 0


def test_training_runs_its_episodes_and_its_plan_with_the_rigs_command_delay() -> None:
    """``make_train_env`` (training and its evaluations) plays the plan with the commands
    taking effect ``LEAD`` cycles late, as deployed: its observations equal an env built with
    that delay and differ from one that applies commands at once; ``command_lead=False``
    gives the latter."""
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.envs.feedforward import FeedforwardVecEnv
    from feedvib.train.build import command_lead_cycles, make_planner, make_train_env
    from feedvib.train.config import TrainConfig

    def observations(env) -> np.ndarray:
        seen = [env.reset()]
        for _ in range(12):
            seen.append(env.step(np.zeros((4, 1), np.float32))[0])
        env.close()
        return np.array(seen)

    def by_hand(lead: int, planner) -> np.ndarray:
        env = FeedDriveVecEnv(RIG, n_envs=4, seed=5, distance_grid_mm=planner.grid_mm,
                              nominal_share=0.9, command_lead_cycles=lead)
        return observations(FeedforwardVecEnv(env, planner.with_command_lead(lead)))

    settings = {**SETTINGS, "settle_damping": 0.0, "settle_bandwidth_per_s": 0.0,
                "settle_lead": False, "n_envs": 4, "seed": 5, "feedforward_grid": 4,
                "shaping_position_weight": 0.0, "shaping_precision_weight": 0.0,
                "shaping_vibration_weight": 0.0, "arrival_vibration_weight": 0.0}
    for delayed in (True, False):
        config = TrainConfig(command_lead=delayed, **settings)
        planner = make_planner(config, RIG)
        lead = command_lead_cycles(config, RIG)
        assert lead == (LEAD if delayed else 0) and planner.command_lead_cycles == lead
        trained = observations(make_train_env(config, RIG, planner))
        np.testing.assert_allclose(trained, by_hand(lead, planner), atol=1e-6)
        other = by_hand(0 if delayed else LEAD, planner)
        assert np.max(np.abs(trained - other)) > 1e-3
