"""Input shapers against their published formulas, the closed-form V and the plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import reference_rig
from feedvib.control.moves import (
    MIN_MATCHED_GAIN,
    REALISATIONS,
    discrete_shaper,
    model_plant,
    shaped_move,
    simulate_commands,
    unshaped_commands,
)
from feedvib.control.shapers import (
    EI_VIBRATION_TOL,
    SHAPER_TYPES,
    design_shaper,
    residual_vibration_curve,
    residual_vibration_ratio,
)
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.params import nominal_params

freqs = st.floats(0.5, 200.0)
# Closed-form positive shapers (SI is numerical and slow, UM-ZV has a negative impulse).
POSITIVE_CLOSED_FORM = tuple(k for k in SHAPER_TYPES if k not in ("si", "um-zv"))
dampings = st.floats(0.0, 0.3)


def test_zv_published_values():
    # ZV of Singer & Seering (1990), as in Klipper's get_zv_shaper: A = 1/(1+K), K/(1+K)
    # with K = exp(−ζπ/√(1−ζ²)), t₂ = half the damped period. At 40 Hz, ζ = 0.1 by hand:
    # K = 0.72925 → A = [0.578, 0.422], t₂ = 0.5/(40·0.99499) s = 12.56 ms.
    s = design_shaper("zv", 40.0, 0.1)
    np.testing.assert_allclose(s.amplitudes, [0.578, 0.422], atol=5e-4)
    np.testing.assert_allclose(s.times_s, [0.0, 0.01256], atol=5e-6)


def test_undamped_closed_forms():
    period = 1.0 / 10.0
    zvd = design_shaper("zvd", 10.0, 0.0)
    np.testing.assert_allclose(zvd.amplitudes, [0.25, 0.5, 0.25])
    np.testing.assert_allclose(zvd.times_s, [0.0, period / 2, period])
    mzv = design_shaper("mzv", 10.0, 0.0)
    a1 = 1 - 1 / math.sqrt(2)
    np.testing.assert_allclose(mzv.amplitudes, [a1, math.sqrt(2) - 1, a1])
    np.testing.assert_allclose(mzv.times_s, [0.0, 0.375 * period, 0.75 * period])
    ei = design_shaper("ei", 10.0, 0.0)
    v = EI_VIBRATION_TOL
    np.testing.assert_allclose(ei.amplitudes, [(1 + v) / 4, (1 - v) / 2, (1 + v) / 4])
    # EI tolerates exactly V at its design frequency and has zeros on both sides.
    assert residual_vibration_ratio(ei, 10.0, 0.0) == pytest.approx(v, abs=1e-12)
    f, curve = residual_vibration_curve(ei, 0.0, np.linspace(7.0, 13.0, 601))
    assert curve[f < 10].min() < 1e-3 and curve[f > 10].min() < 1e-3


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(POSITIVE_CLOSED_FORM), freq=freqs, damping=dampings)
def test_amplitudes_sum_to_one_and_positive(kind, freq, damping):
    s = design_shaper(kind, freq, damping)
    assert sum(s.amplitudes) == pytest.approx(1.0, abs=1e-12)
    assert min(s.amplitudes) > 0
    assert s.times_s[0] == 0 and list(s.times_s) == sorted(s.times_s)


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(("zv", "zvd", "mzv")), freq=freqs, damping=dampings)
def test_zero_vibration_at_design_point(kind, freq, damping):
    s = design_shaper(kind, freq, damping)
    assert residual_vibration_ratio(s, freq, damping) < 1e-12
    # A single impulse leaves all of it.
    assert residual_vibration_ratio(design_shaper(kind, freq, damping), freq * 3.7,
                                    damping) <= 1.0 + 1e-12


@pytest.mark.parametrize("damping", [0.0, 0.02, 0.1])
@pytest.mark.parametrize("error", [-0.1, 0.1])
def test_zvd_more_robust_than_zv(damping, error):
    zv, zvd = design_shaper("zv", 12.0, damping), design_shaper("zvd", 12.0, damping)
    true_freq = 12.0 * (1 + error)
    v_zv = residual_vibration_ratio(zv, true_freq, damping)
    v_zvd = residual_vibration_ratio(zvd, true_freq, damping)
    assert v_zvd < v_zv
    assert v_zv > 0.1 and v_zvd < 0.05  # the textbook ±10 % numbers: ≈ 16 % vs ≈ 2.4 %


@pytest.mark.parametrize("bad", [
    dict(kind="zv", freq_hz=-3.0, damping=0.1),
    dict(kind="zv", freq_hz=0.0, damping=0.1),
    dict(kind="zvd", freq_hz=10.0, damping=1.0),
    dict(kind="zvd", freq_hz=10.0, damping=-0.01),
    dict(kind="zvddd", freq_hz=10.0, damping=0.1),
    dict(kind="ei", freq_hz=math.nan, damping=0.1),
])
def test_bad_design_inputs(bad):
    with pytest.raises(ConfigError):
        design_shaper(**bad)


def _linear_rig(accel=1e9, coulomb=0.0):
    cfg = reference_rig()
    return cfg.replace(axis=dataclasses.replace(cfg.axis, accel_limit_mm_s2=accel,
                                                coulomb_mm_s2=coulomb))


def _mode_amplitude_mm(state: np.ndarray, freq_hz: float) -> float:
    return float(np.hypot(state[2], state[3] / (2 * np.pi * freq_hz)))


@pytest.mark.parametrize("damping", [0.0, 0.05])
@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_ideal_shaper_leaves_no_vibration_on_the_plant(kind, damping):
    # Damped frequency 12.5 Hz: impulses at whole 40 ms, i.e. exactly on the 1 ms PLC grid,
    # so a command stepped every cycle IS the continuous-time shaped command.
    freq = 12.5 / math.sqrt(1 - damping**2)
    cfg = _linear_rig()
    cfg = cfg.replace(modes=(dataclasses.replace(cfg.modes[0], freq_hz=freq, damping=damping),))
    s = design_shaper(kind, freq, damping)
    plant = BatchPlant(nominal_params(cfg, 2), cfg.timing.plc_cycle_s, 1, (-1e9, 1e9))
    plant.reset(0.0)
    cycles = 900  # the lag (τ = 8 ms) has decayed to e^{−70} by the end
    unshaped = np.zeros(cycles)
    unshaped[:200] = 100.0  # 100 mm/s for 200 ms
    shaped = np.zeros(cycles)
    for a, t in zip(s.amplitudes, s.times_s, strict=True):
        m = round(t / cfg.timing.plc_cycle_s)
        assert abs(m * cfg.timing.plc_cycle_s - t) < 1e-12
        shaped[m:m + 200] += a * 100.0
    for k in range(cycles):
        plant.step(np.array([unshaped[k], shaped[k]]))
    free = _mode_amplitude_mm(plant.state[0], freq)
    residual = _mode_amplitude_mm(plant.state[1], freq)
    assert free > 0.05
    assert residual < 1e-9 * free


def test_matched_realisation_cancels_exactly():
    """At the 20 ms control step only ``matched`` keeps the zero (linear plant)."""
    cfg = _linear_rig()
    plant = model_plant(cfg)
    mode = cfg.modes[0]
    for kind in ("zv", "zvd", "mzv"):
        s = design_shaper(kind, mode.freq_hz, mode.damping)
        amplitude = {}
        for realisation in REALISATIONS:
            cmd = shaped_move(cfg, 123.0, s, realisation, plant)
            amplitude[realisation] = _mode_amplitude_mm(
                simulate_commands(plant, cmd)[0, -1], mode.freq_hz)
        assert amplitude["matched"] < 1e-9
        assert amplitude["split"] > 1e-3 and amplitude["average"] > 1e-3


@settings(max_examples=25, deadline=None)
@given(kind=st.sampled_from(POSITIVE_CLOSED_FORM), freq=st.floats(2.0, 40.0),
       damping=st.floats(0.0, 0.2), realisation=st.sampled_from(REALISATIONS))
def test_discrete_taps_keep_the_distance(kind, freq, damping, realisation):
    taps = discrete_shaper(design_shaper(kind, freq, damping), 0.02, realisation)
    assert taps.sum() == pytest.approx(1.0, abs=1e-12)
    assert taps.min() >= -1e-12  # never a command beyond the velocity limit


@settings(max_examples=40, deadline=None)
@given(freq=st.floats(2.0, 24.0), damping=st.floats(0.0, 0.1))
def test_negative_impulse_taps_stay_bounded(freq, damping):
    """UM-ZV's impulses (1, −1, 1) last a third of a period: above ~16 Hz they fit in one
    20 ms step, where matched pairs cancel to nothing and normalising them divided by ~0."""
    shaper = design_shaper("um-zv", freq, damping)
    taps = discrete_shaper(shaper, 0.02)
    assert np.isfinite(taps).all()
    assert taps.sum() == pytest.approx(1.0, abs=1e-9)
    assert np.abs(taps).sum() <= 2 * np.abs(shaper.amplitudes).sum() / MIN_MATCHED_GAIN


def test_negative_impulse_taps_fall_back_only_when_short():
    short = design_shaper("um-zv", 19.5, 0.03)  # 17 ms long: inside one step
    np.testing.assert_allclose(discrete_shaper(short, 0.02),
                               discrete_shaper(short, 0.02, "split"))
    long = design_shaper("um-zv", 8.0, 0.03)  # 42 ms: matched, not split
    assert not np.allclose(discrete_shaper(long, 0.02), discrete_shaper(long, 0.02, "split"))


@settings(max_examples=40, deadline=None)
@given(distance=st.floats(-480.0, 480.0).filter(lambda d: abs(d) > 1e-3))
def test_unshaped_commands_cover_the_distance(distance):
    cmd = unshaped_commands(distance, 400.0, 0.02)
    assert cmd.sum() * 0.02 == pytest.approx(distance, rel=1e-12, abs=1e-9)
    assert np.all(np.abs(cmd) <= 400.0) and np.all(np.sign(cmd) == np.sign(distance))


@pytest.mark.parametrize("kind", ["zv", "mzv"])
@pytest.mark.parametrize("distance", [20.0, -137.0, 400.0])
def test_moves_end_exactly_at_the_target_on_the_saturating_model(kind, distance):
    cfg = reference_rig()
    plant = model_plant(cfg)
    s = design_shaper(kind, 12.0, 0.02)
    states = simulate_commands(plant, shaped_move(cfg, distance, s, plant=plant))[0]
    assert states[-1, 0] == pytest.approx(distance, abs=1e-6)
