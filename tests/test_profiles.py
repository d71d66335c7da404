"""Shaped trapezoids: the profile, the shaper's closed-form V on a linear plant, the accel search."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from feedvib.config import reference_rig
from feedvib.control.moves import discrete_shaper, model_plant, simulate_commands
from feedvib.control.policies import ProfileShaperPolicy, make_policy
from feedvib.control.profiles import (
    check_on_model,
    choose_accel,
    probe_distances,
    profile_move,
    scurve_commands,
    trapezoid_commands,
)
from feedvib.control.shapers import design_shaper, residual_vibration_ratio
from feedvib.errors import ConfigError

F_HZ, ZETA = 6.0, 0.008  # the slow, lightly damped axis of issue 15


def _rig(freq_hz=F_HZ, damping=ZETA, linear=False):
    cfg = reference_rig()
    cfg = cfg.replace(modes=(dataclasses.replace(cfg.modes[0], freq_hz=freq_hz,
                                                 damping=damping),))
    if linear:  # no acceleration limit, no friction: the drive is a pure first-order lag
        cfg = cfg.replace(axis=dataclasses.replace(cfg.axis, accel_limit_mm_s2=1e9,
                                                   coulomb_mm_s2=0.0, viscous_1_s=0.0))
    return cfg


def _mode_amplitude_mm(cfg, commands, freq_hz):
    state = simulate_commands(model_plant(cfg), commands, tail_steps=60)[0, -1]
    return float(np.hypot(state[2], state[3] / (2 * np.pi * freq_hz)))


@pytest.mark.parametrize("distance, v, a", [(150.0, 400.0, 3000.0), (-20.0, 400.0, 3000.0),
                                            (400.0, 300.0, 10000.0)])
def test_trapezoid_commands_closed_form(distance, v, a):
    dt = 0.02
    cmd = trapezoid_commands(distance, v, a, dt)
    assert cmd.sum() * dt == pytest.approx(distance, rel=1e-12)
    peak = min(v, math.sqrt(a * abs(distance)))  # a triangle when too short to cruise
    assert np.abs(cmd).max() <= peak + 1e-9
    assert len(cmd) == math.ceil((abs(distance) / peak + peak / a) / dt - 1e-9)
    # Average velocity over a step changes by at most a·Δ between steps.
    assert np.abs(np.diff(np.concatenate([[0], cmd, [0]]))).max() <= a * dt + 1e-9


def test_scurve_is_the_trapezoid_averaged():
    trap = trapezoid_commands(100.0, 400.0, 3000.0, 0.02)
    s = scurve_commands(100.0, 400.0, 3000.0, 0.02, 3)
    assert s.sum() == pytest.approx(trap.sum())
    # The acceleration keeps its peak a·Δ per step, but its changes (the jerk, the second
    # difference) are spread over three steps: at most a·Δ/3 per step, the trapezoid's more.
    def jerk(x):
        return np.abs(np.diff(np.pad(x, 2), 2)).max()

    assert np.abs(np.diff(s)).max() == pytest.approx(np.abs(np.diff(trap)).max(), rel=1e-9)
    assert jerk(s) <= 3000.0 * 0.02 / 3 + 1e-9 < jerk(trap)
    with pytest.raises(ConfigError):
        scurve_commands(100.0, 400.0, 3000.0, 0.02, 0)
    with pytest.raises(ConfigError):
        trapezoid_commands(100.0, 400.0, -1.0, 0.02)


@pytest.mark.parametrize("kind", ["zv", "zvd", "ei", "2hump-ei"])
def test_shaped_trapezoid_residual_is_v_times_unshaped_on_a_linear_plant(kind):
    """The shaper scales the trapezoid's residual vibration by V(f) (closed form).

    On a linear plant the mode's residual after the shaped move is V(f) × that after the
    unshaped one. The matched taps realise the continuous shaper at the 20 ms step exactly at
    the design point (V = 0 for ZV/ZVD/2-hump: the check is then |ratio| ≤ 0.003) and, off
    it, to within 10 % of V (measured ≤ 5 %: their phase is matched at the design only).
    """
    shaper = design_shaper(kind, F_HZ, ZETA)
    taps = discrete_shaper(shaper, 0.02, "matched")
    base = trapezoid_commands(150.0, 400.0, 3000.0, 0.02)
    for f in (F_HZ, 0.9 * F_HZ, 1.1 * F_HZ):
        cfg = _rig(f, ZETA, linear=True)
        unshaped = _mode_amplitude_mm(cfg, base, f)
        ratio = _mode_amplitude_mm(cfg, np.convolve(base, taps), f) / unshaped
        assert unshaped > 0.2  # 0.5–2 mm: far beyond the 0.05 mm tolerance
        assert ratio == pytest.approx(float(residual_vibration_ratio(shaper, f, ZETA)),
                                      rel=0.1, abs=0.003)


def test_shaped_trapezoid_settles_on_the_nominal_model_below_tolerance():
    # The linear plant at the design point: the residual is zero to round-off, far below
    # the task's 0.05 mm.
    cfg = _rig(linear=True)
    taps = discrete_shaper(design_shaper("zvd", F_HZ, ZETA), 0.02)
    cmd = profile_move(cfg, 150.0, 3000.0, taps)
    assert _mode_amplitude_mm(cfg, cmd, F_HZ) < 1e-6 * cfg.task.vibration_tol_mm


@pytest.mark.parametrize("kind", ["zv", "zvd", "mzv", "um-zv"])
def test_accel_search_settles_without_saturation_on_the_saturating_model(kind):
    cfg = _rig()
    plant = model_plant(cfg)
    taps = discrete_shaper(design_shaper(kind, F_HZ, ZETA), 0.02)
    accel = choose_accel(cfg, taps, plant)
    assert 0 < accel <= cfg.axis.accel_limit_mm_s2
    for d in probe_distances(cfg):
        cmd = profile_move(cfg, d, accel, taps, plant)
        check = check_on_model(cfg, cmd, d, plant)
        assert check.saturation < 1.0 and math.isfinite(check.settling_time_s)
        assert np.abs(cmd).max() <= cfg.limits.velocity_mm_s + 1e-9  # also with −1 impulses
        assert simulate_commands(plant, cmd)[0, -1, 0] == pytest.approx(d, abs=1e-6)
    # Unshaped, the same trapezoid rings for seconds on this mode.
    unshaped = check_on_model(cfg, profile_move(cfg, 150.0, accel, np.ones(1), plant), 150.0,
                              plant)
    assert not math.isfinite(unshaped.settling_time_s)


def test_shaped_trapezoids_settle_where_shaped_steps_do_not():
    """Issue 15: on the 6 Hz, ζ = 0.008 axis shaped STEPS missed nearly every move."""
    from feedvib.envs import FeedDriveEnv
    from feedvib.envs.rollout import rollout
    from feedvib.metrics import trajectory_metrics

    cfg = _rig()
    env = FeedDriveEnv(cfg, randomize=False)
    settled = {}
    for method in ("zv", "zvd", "zv-step"):
        policy = make_policy(method, cfg)
        ok = 0
        for start, target in ((100.0, 250.0), (400.0, 60.0), (200.0, 230.0)):
            t = rollout(env, policy, seed=1, options={"start_mm": start, "target_mm": target})
            ok += trajectory_metrics(t).success
        settled[method] = ok
    assert settled["zv"] == 3 and settled["zvd"] == 3
    assert settled["zv-step"] < 3
    assert isinstance(make_policy("zvd", cfg), ProfileShaperPolicy)


@pytest.mark.parametrize("kind", ["zv", "ei", "trapezoid"])
def test_the_secant_trim_lands_where_the_bracketing_one_does(kind, monkeypatch):
    """The trim's two paths (secant steps first, Brent on a bracket when they fail) give
    the same move within 1e-6 mm/s, and both end within 1e-9 mm of the target."""
    from feedvib.control import moves

    cfg = _rig()
    policy = ProfileShaperPolicy(cfg, kind)
    accel, taps = policy.accel_mm_s2, policy.taps
    plant = model_plant(cfg)
    calls = {"n": 0}
    simulate = moves.simulate_commands

    def counted(*args, **kwargs):
        calls["n"] += 1
        return simulate(*args, **kwargs)

    monkeypatch.setattr(moves, "simulate_commands", counted)
    for distance in (3.0, -57.0, 350.0):
        calls["n"] = 0
        secant = profile_move(cfg, distance, accel, taps, plant)
        secant_sims = calls["n"]
        with monkeypatch.context() as only_brent:
            only_brent.setattr(moves, "SECANT_STEPS", 0)
            calls["n"] = 0
            brent = profile_move(cfg, distance, accel, taps, plant)
            brent_sims = calls["n"]
        assert len(secant) == len(brent)
        np.testing.assert_allclose(secant, brent, rtol=0, atol=1e-6)
        for commands in (secant, brent):
            assert simulate(plant, commands)[0, -1, 0] == pytest.approx(distance, abs=1e-9)
        assert secant_sims < brent_sims
