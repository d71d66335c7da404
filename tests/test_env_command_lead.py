"""The env's command lead: a command takes effect a given number of PLC cycles after the state
it answers, as on a PLC with the command cycle, and a feedback loop judged with it loses the
stability the instant command lent it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedvib.config import ModeParams, RandomizeParams, reference_rig
from feedvib.control.feedforward import MovePlanner
from feedvib.control.settle import SettleGains
from feedvib.envs.core import FeedDriveBatch
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.params import nominal_params
from feedvib.train.settle_choice import simulate_plans

SECOND_ORDER = reference_rig().replace(
    axis=dataclasses.replace(reference_rig().axis, tau_accel_s=0.002))


def _moves(batch: FeedDriveBatch, n_steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random actions for ``n_steps`` steps: the commands applied (after the envelope) and
    the plant's full state after each step."""
    rng = np.random.default_rng(seed)
    batch.reset(np.random.default_rng(1), start_mm=np.full(batch.batch_size, 100.0),
                target_mm=np.full(batch.batch_size, 300.0))
    commands, states = [], []
    for action in rng.uniform(-0.6, 0.9, size=(n_steps, batch.batch_size)):
        commands.append(batch.step(action, np.random.default_rng(2)).command_mm_s.copy())
        states.append(batch.plant.state.copy())
    return np.array(commands), np.array(states)


@pytest.mark.parametrize("config", [reference_rig(), SECOND_ORDER], ids=["first", "second"])
@pytest.mark.parametrize("lead", [5, 10, 13])
def test_the_step_plays_the_last_command_until_the_lead_has_passed(config, lead) -> None:
    calm = config.replace(randomize=RandomizeParams())
    batch = FeedDriveBatch(calm, 3, randomize=False, command_lead_cycles=lead)
    commands, states = _moves(batch, 30, seed=lead)
    # The same commands cycle by cycle on a one-cycle plant: the last one for `lead` cycles,
    # then the new one.
    k = calm.timing.cycles_per_step
    plant = BatchPlant(nominal_params(calm, 3), calm.timing.plc_cycle_s, 1)
    plant.reset(100.0)
    previous = np.zeros(3)
    for command, state in zip(commands, states, strict=True):
        for cycle in range(k):
            plant.step(previous if cycle < lead else command)
        previous = command
        np.testing.assert_allclose(plant.state, state, atol=1e-8, rtol=1e-9)


def test_no_lead_is_the_plant_stepped_whole() -> None:
    calm = reference_rig().replace(randomize=RandomizeParams())
    _, with_zero = _moves(FeedDriveBatch(calm, 2, randomize=False, command_lead_cycles=0), 20, 4)
    batch = FeedDriveBatch(calm, 2, randomize=False)
    assert batch.plant.cycles_per_step == calm.timing.cycles_per_step
    _, default = _moves(batch, 20, 4)
    np.testing.assert_array_equal(with_zero, default)


@pytest.mark.parametrize("lead", [-1, 20, 25])
def test_a_lead_of_a_step_or_more_is_refused(lead) -> None:
    with pytest.raises(ConfigError, match="command_lead_cycles"):
        FeedDriveBatch(reference_rig(), 1, command_lead_cycles=lead)


def test_with_the_lead_a_plan_still_ends_at_rest_and_the_regulator_is_less_stable() -> None:
    """A 4.15 Hz axis: the time-optimal plan, read as the deployed policy reads it, settles
    the model with or without the lead; the regulator ζ 0.3, 8/s (too slow a mode for the
    lead's prediction) settled every move at +20 % with instant commands and not with the
    half-step delay of the PLC's command cycle (family axis 35: 44 % of 64 moves)."""
    base = reference_rig()
    rig = base.replace(modes=(ModeParams(4.15, 0.0245, 1.0),),
                       axis=dataclasses.replace(base.axis, tau_v_s=0.0094,
                                                accel_limit_mm_s2=18780.0),
                       randomize=RandomizeParams())
    grid = np.geomspace(20.0, 400.0, 8)
    plan_only = MovePlanner(rig, grid)
    for lead in (0, 10):
        success, median = simulate_plans(rig, plan_only, (1.0,), 16, command_lead_cycles=lead)
        assert success == (1.0,), lead
    regulated = plan_only.with_settle(SettleGains.for_model(rig, 0.3, 8.0))
    instant, _ = simulate_plans(rig, regulated, (1.2,), 16, command_lead_cycles=0)
    delayed, _ = simulate_plans(rig, regulated, (1.2,), 16, command_lead_cycles=10)
    assert instant[0] >= 0.98 and delayed[0] <= 0.75, (instant, delayed)
    # The rig's own lead (half a step) is the default.
    assert rig.timing.command_lead_cycles == 10
    assert simulate_plans(rig, regulated, (1.2,), 16) == simulate_plans(
        rig, regulated, (1.2,), 16, command_lead_cycles=10)
