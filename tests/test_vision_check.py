"""Signal analysis of tracked traces against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.errors import InputError
from feedvib.vision.check import fit_sinusoid, frame_stats, noise_floor_um


@settings(max_examples=12, deadline=None)
@given(st.floats(0.01, 5.0), st.floats(2.0, 40.0), st.floats(-3.0, 3.0), st.floats(-1.0, 1.0),
       st.integers(0, 2**16))
def test_sine_fit_recovers_a_known_sinusoid(amp: float, freq: float, phase: float,
                                            offset: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 2.0, 240))  # uneven, like frames with drops
    y = amp * np.sin(2 * np.pi * freq * t + phase) + offset
    fit = fit_sinusoid(t, y)
    assert fit.amplitude_mm == pytest.approx(amp, rel=1e-6)
    assert fit.freq_hz == pytest.approx(freq, rel=1e-6)
    assert fit.offset_mm == pytest.approx(offset, abs=1e-6 * max(1.0, amp))
    assert np.cos(fit.phase_rad - phase) == pytest.approx(1.0, abs=1e-6)


def test_sine_fit_skips_lost_samples_and_needs_enough() -> None:
    t = np.arange(200) / 120.0
    y = 0.3 * np.sin(2 * np.pi * 7.0 * t)
    y[::7] = np.nan
    assert fit_sinusoid(t, y).amplitude_mm == pytest.approx(0.3, rel=1e-6)
    with pytest.raises(InputError):
        fit_sinusoid(t[:5], y[:5])


def test_frame_stats_counts_gaps() -> None:
    t = np.arange(100) / 120.0
    kept = np.delete(t, [10, 11, 50])  # three frames lost, two in a row
    fps, dropped = frame_stats(kept)
    assert fps == pytest.approx(120.0)
    assert dropped == 3


def test_noise_floor_ignores_a_slow_drift() -> None:
    rng = np.random.default_rng(0)
    y = 0.002 * rng.standard_normal(5000) + np.linspace(0, 0.1, 5000)  # 2 µm noise + drift
    assert noise_floor_um(y) == pytest.approx(2.0, rel=0.05)
