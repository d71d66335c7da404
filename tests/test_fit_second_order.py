"""The fit's velocity-loop order against rigs with known true loops: a second-order loop is
recognised and its two lags recovered; a first-order one stays first order."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedvib.config import ModeParams, reference_rig
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.params import nominal_params
from feedvib.surrogate.data import simulate_recording
from feedvib.surrogate.fit import fit_data
from feedvib.surrogate.greybox_model import DriveEstimate, simulate_velocity
from feedvib.surrogate.model import Surrogate


def second_order_rig(tau_v_s: float, tau_accel_s: float):
    cfg = reference_rig()
    # Not validated: a rig file refuses loops damped below 0.71, the simulator does not.
    return dataclasses.replace(cfg, axis=dataclasses.replace(cfg.axis, tau_v_s=tau_v_s,
                                                             tau_accel_s=tau_accel_s),
                               modes=(ModeParams(7.0, 0.02, 1.0),))


def test_second_order_drive_simulation_equals_the_plant():
    cfg = second_order_rig(0.006, 0.003)
    plant = BatchPlant(nominal_params(cfg, 1), 0.001, 1)
    plant.reset(100.0)
    rng = np.random.default_rng(4)
    command = np.repeat(rng.choice([-400, -50, -0.05, 0.0, 0.1, 30, 400], size=50), 25)
    v = [0.0]
    for u in command:
        plant.step(np.array([u]))
        v.append(float(plant.velocity_mm_s[0]))
    ax = cfg.axis
    tr = DriveEstimate(ax.tau_v_s, ax.accel_limit_mm_s2, ax.coulomb_mm_s2, ax.viscous_1_s,
                       ax.tau_accel_s)
    sim = simulate_velocity(tr, np.zeros(1), command[None, :], 0.001)[0]
    np.testing.assert_allclose(sim, v, atol=1e-9)


@pytest.mark.parametrize(("tau_v_s", "tau_accel_s"), [(0.008, 0.004), (0.005, 0.0015)])
def test_second_order_loop_is_recognised_and_its_lags_recovered(tau_v_s, tau_accel_s):
    # ζ_v = ½√(τ/τ_a) = 0.71 and 0.91.
    cfg = second_order_rig(tau_v_s, tau_accel_s)
    data = simulate_recording(nominal_params(cfg, 1), cfg.sensors, 40.0,
                              np.random.default_rng(8))
    result = fit_data(data, modes="auto", holdout=0.2)
    s = result.surrogate
    assert result.greybox.selection["loop_order"]["chosen"] == 2
    assert s.axis["tau_v_s"].value == pytest.approx(tau_v_s, rel=0.05)
    assert s.axis["tau_accel_s"].value == pytest.approx(tau_accel_s, rel=0.05)
    assert s.modes[0]["freq_hz"].value == pytest.approx(7.0, rel=0.005)
    assert result.validation["greybox"]["velocity"] >= 95.0
    # The rig it gives for training has the same second-order loop.
    rig = s.to_rig_config()
    assert rig.axis.tau_accel_s == pytest.approx(tau_accel_s, rel=0.05)
    assert nominal_params(rig).second_order
    # And the file keeps it.
    again = Surrogate.from_dict(s.to_dict())
    assert again.axis["tau_accel_s"].value == s.axis["tau_accel_s"].value


def test_first_order_loop_stays_first_order():
    cfg = reference_rig()
    data = simulate_recording(nominal_params(cfg, 1), cfg.sensors, 40.0,
                              np.random.default_rng(8))
    result = fit_data(data, modes="auto", holdout=0.2)
    loop = result.greybox.selection["loop_order"]
    assert loop["chosen"] == 1
    assert loop["rss_reduction"] < 0.3
    assert "tau_accel_s" not in result.surrogate.axis
    assert result.surrogate.to_rig_config().axis.tau_accel_s == 0.0
    assert result.surrogate.axis["tau_v_s"].value == pytest.approx(cfg.axis.tau_v_s, rel=0.05)


def test_order_one_keeps_a_first_order_model_of_a_second_order_drive():
    cfg = second_order_rig(0.008, 0.004)
    data = simulate_recording(nominal_params(cfg, 1), cfg.sensors, 20.0,
                              np.random.default_rng(2))
    result = fit_data(data, modes=1, holdout=0.0, loop_order=1)
    assert result.greybox.selection["loop_order"] == {"chosen": 1, "requested": 1}
    assert "tau_accel_s" not in result.surrogate.axis


def test_loop_order_option_is_checked():
    from feedvib.errors import ConfigError
    from feedvib.surrogate.fit import parse_loop_order

    assert [parse_loop_order(v) for v in ("1", 2, "AUTO")] == [1, 2, "auto"]
    with pytest.raises(ConfigError, match="--loop-order must be 1, 2 or 'auto'"):
        parse_loop_order("3")


def test_a_loop_damped_below_what_a_rig_file_accepts_is_not_taken():
    # ζ_v 0.5: identified, but the safety envelope does not cover it; the report says why.
    cfg = second_order_rig(0.005, 0.005)
    data = simulate_recording(nominal_params(cfg, 1), cfg.sensors, 20.0,
                              np.random.default_rng(3))
    result = fit_data(data, modes=1, holdout=0.0, loop_order=2)
    loop = result.greybox.selection["loop_order"]
    assert loop["chosen"] == 1
    assert "damped below 0.71" in loop["rejected"]
    assert loop["tau_accel_s"] == pytest.approx(0.005, rel=0.05)


def test_a_recorded_second_order_loop_is_fitted_with_its_lags(tmp_path):
    """Through feedvib's own recorder and reader (every PLC cycle in the MCAP file): the
    recorders log with each sample the command of the cycle that ends there, which the
    reader turns into FitData's "acts over the next cycle". Left to the fit as a delay of −1,
    the loop's lag, read by the first-order fit as a delay ≥ 0, hid it: τ and τ_a came out
    10–35 % short on the family's second-order axes."""
    from feedvib.recording import RecordingWriter, load_recording
    from feedvib.recording.programs import make_program
    from feedvib.recording.recorder import record_sim
    from feedvib.surrogate.data import from_recording

    cfg = second_order_rig(0.0094, 0.00265)
    cfg = dataclasses.replace(cfg, axis=dataclasses.replace(cfg.axis, accel_limit_mm_s2=18780.0))
    path = tmp_path / "second-order.mcap"
    with RecordingWriter(path, cfg) as writer:
        record_sim(cfg, make_program("moves", cfg, np.random.default_rng(3)), 30.0, writer,
                   seed=3)
    result = fit_data([from_recording(load_recording(path), path.name)], modes="auto",
                      holdout=0.2)
    s = result.surrogate
    assert result.greybox.selection["loop_order"]["chosen"] == 2
    assert result.greybox.command_delay_cycles == 0
    assert s.axis["tau_v_s"].value == pytest.approx(0.0094, rel=0.01)
    assert s.axis["tau_accel_s"].value == pytest.approx(0.00265, rel=0.01)
    # The deflection's latency, rounded to the PLC cycle by the recorder.
    assert s.sensor.latency_s.value == pytest.approx(
        round(cfg.sensors.camera_latency_s, 3), abs=2e-4)
