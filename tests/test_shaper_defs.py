"""The shaper registry against published impulse tables and the shapers' defining properties."""

from __future__ import annotations

import math

import numpy as np
import pytest

from feedvib.control.shapers import (
    EI_VIBRATION_TOL,
    SHAPER_DEFS,
    BandSpec,
    convolve_shapers,
    design_shaper,
    lp_shaper,
    multi_mode_shaper,
    residual_vibration_ratio,
    si_shaper,
)
from feedvib.errors import ConfigError

V = EI_VIBRATION_TOL

# Undamped impulse tables, times in periods of the mode. Sources:
# ZV, ZVD, ZVDD: Singer & Seering (1990), J. Dyn. Sys. Meas. Control 112:76–82, eq. for n-fold
#   ZV (binomial amplitudes).
# MZV: Singhose, Seering & Singer (1990), "Shaping inputs to reduce vibration: a vector
#   diagram approach", ICRA, table 1 (0.2929, 0.4142, 0.2929 at 0, 3T/8, 3T/4).
# EI (V = 5 %): Singhose, Seering & Singer (1994), J. Mech. Des. 116:654–659: 0.2625, 0.475,
#   0.2625 at 0, T/2, T.
# Three-hump EI (V = 5 %): Singhose, Seering & Singer (1997), "Vibration reduction using
#   multi-hump input shapers", J. Dyn. Sys. Meas. Control 119:320–326, table 1:
#   0.1124, 0.2375, 0.3002, 0.2375, 0.1124.
# UM-ZV: Singhose, Seering & Singer (1997), "Time-optimal negative input shapers", J. Dyn.
#   Sys. Meas. Control 119:198–205: 1, −1, 1 at 0, T/6, T/3.
PUBLISHED = {
    "zv": ([0.5, 0.5], [0.0, 0.5]),
    "zvd": ([0.25, 0.5, 0.25], [0.0, 0.5, 1.0]),
    "zvdd": ([0.125, 0.375, 0.375, 0.125], [0.0, 0.5, 1.0, 1.5]),
    "mzv": ([0.2929, 0.4142, 0.2929], [0.0, 0.375, 0.75]),
    "ei": ([0.2625, 0.475, 0.2625], [0.0, 0.5, 1.0]),
    "3hump-ei": ([0.1124, 0.2375, 0.3002, 0.2375, 0.1124], [0.0, 0.5, 1.0, 1.5, 2.0]),
    "um-zv": ([1.0, -1.0, 1.0], [0.0, 1 / 6, 1 / 3]),
}


@pytest.mark.parametrize("kind", sorted(PUBLISHED))
def test_undamped_published_tables(kind):
    amps, periods = PUBLISHED[kind]
    s = design_shaper(kind, 8.0, 0.0)
    np.testing.assert_allclose(s.amplitudes, amps, atol=1e-3)  # tables give 4 digits
    np.testing.assert_allclose(np.array(s.times_s) * 8.0, periods, atol=1e-3)


def test_um_zv_damped_times_match_the_published_fit():
    # Singhose, Seering & Singer (1997), "Time-optimal negative input shapers", the fits
    # t₂/T = 0.16658 + 0.29277ζ + 0.07544ζ² + 0.21335ζ³,
    # t₃/T = 0.33323 + 0.0035ζ + 0.17311ζ² + 0.24445ζ³ (T the undamped period), good to ~1e-4
    # for ζ ≤ 0.2; ours are solved exactly.
    for zeta in (0.0, 0.05, 0.1, 0.2):
        s = design_shaper("um-zv", 1.0, zeta)
        t2 = 0.16658 + 0.29277 * zeta + 0.07544 * zeta**2 + 0.21335 * zeta**3
        t3 = 0.33323 + 0.0035 * zeta + 0.17311 * zeta**2 + 0.24445 * zeta**3
        np.testing.assert_allclose(s.times_s[1:], [t2, t3], atol=1e-3)
        assert residual_vibration_ratio(s, 1.0, zeta) < 1e-10


def _humps(kind: str, zeta: float) -> np.ndarray:
    """Local maxima of V(f) strictly inside the shaper's insensitive region."""
    s = design_shaper(kind, 10.0, zeta)
    f = np.linspace(6.0, 14.0, 16001)
    v = residual_vibration_ratio(s, f, zeta)
    inner = (v[1:-1] > v[:-2]) & (v[1:-1] > v[2:]) & (v[1:-1] < 0.5)
    return v[1:-1][inner]


@pytest.mark.parametrize("kind, n_humps", [("ei", 1), ("2hump-ei", 2), ("3hump-ei", 3)])
def test_multi_hump_ei_humps_are_at_the_tolerance(kind, n_humps):
    # The defining property (Singhose et al. 1997): n humps of height exactly V, undamped.
    humps = _humps(kind, 0.0)
    assert len(humps) == n_humps
    np.testing.assert_allclose(humps, V, atol=1e-4)
    # Damped (ζ = 0.05), the decay weighting (Klipper's approximation) keeps the humps at
    # or below the tolerance, i.e. on the safe side, but not far below (≥ 60 % of it).
    damped = _humps(kind, 0.05)
    assert len(damped) == n_humps
    assert damped.max() <= V + 1e-3 and damped.min() >= 0.6 * V


def test_two_hump_ei_closed_form_value():
    # X = (V²(√(1−V²)+1))^⅓, A₁ = (3X²+2X+3V²)/(16X): 0.1598 for V = 5 % (Singhose et al. 1997).
    s = design_shaper("2hump-ei", 8.0, 0.0)
    np.testing.assert_allclose(s.amplitudes, [0.1598, 0.3402, 0.3402, 0.1598], atol=1e-3)


def test_more_humps_buy_insensitivity():
    # The band where V ≤ 5 % widens ZV < ZVD < EI < 2-hump < 3-hump (Vaughan, Yano & Singhose
    # 2008). Undamped ZV and ZVD have V = |cos(πr/2)| and cos²(πr/2) (r = f/f₀), so their
    # widths are 2(1 − 2/π·acos(V)) and 2(1 − 2/π·acos(√V)).
    f = np.linspace(0.3, 1.7, 14001)
    widths = {}
    for kind in ("zv", "zvd", "ei", "2hump-ei", "3hump-ei"):
        ok = residual_vibration_ratio(design_shaper(kind, 1.0, 0.0), f, 0.0) <= V
        widths[kind] = f[ok].max() - f[ok].min()
    assert list(widths.values()) == sorted(widths.values())
    closed = [2 * (1 - 2 / math.pi * math.acos(V)), 2 * (1 - 2 / math.pi * math.acos(V**0.5))]
    np.testing.assert_allclose([widths["zv"], widths["zvd"]], closed, atol=2e-4)  # grid 1e-4


@pytest.mark.parametrize("insensitivity", [0.3, 0.6])
def test_si_meets_its_band_and_is_no_longer_than_the_ei_family(insensitivity):
    s = si_shaper(10.0, 0.02, insensitivity, V)
    f = np.linspace(10 * (1 - insensitivity / 2), 10 * (1 + insensitivity / 2), 2001)
    # Between the LP's 31 sampled frequencies V may exceed V_tol by a fraction of itself.
    assert residual_vibration_ratio(s, f, 0.02).max() <= V * 1.02
    assert min(s.amplitudes) >= 0
    # The EI shapers meeting this band are feasible for the LP, so SI is never longer.
    longest = {0.3: "ei", 0.6: "2hump-ei"}[insensitivity]
    assert s.duration_s <= design_shaper(longest, 10.0, 0.02).duration_s + 0.1 / 48 + 1e-12


def test_simultaneous_multi_mode_is_zero_at_both_and_shorter_than_convolved():
    modes = [(6.0, 0.008), (17.0, 0.02)]
    both = multi_mode_shaper(modes, how="simultaneous")
    convolved = multi_mode_shaper(modes, "zv")
    for f, z in modes:
        assert residual_vibration_ratio(both, f, z) < 1e-9
        assert residual_vibration_ratio(convolved, f, z) < 1e-9
    assert both.duration_s < convolved.duration_s
    assert convolved.duration_s == pytest.approx(0.5 / 6.0 / math.sqrt(1 - 0.008**2)
                                                 + 0.5 / 17.0 / math.sqrt(1 - 0.02**2))


def test_convolution_merges_coincident_impulses():
    zv = design_shaper("zv", 10.0, 0.0)
    np.testing.assert_allclose(convolve_shapers(zv, zv).amplitudes,
                               design_shaper("zvd", 10.0, 0.0).amplitudes)


def test_registry_functions_are_pure_and_named():
    for name, d in SHAPER_DEFS.items():
        assert d.name == name and d.summary
        if name != "si":
            assert d.impulses(10.0, 0.03) == d.impulses(10.0, 0.03)


@pytest.mark.parametrize("bad", [
    dict(specs=[]),
    dict(specs=[BandSpec(10.0, 0.0, 2.5, 0.05)]),
    dict(specs=[BandSpec(10.0, 0.0, 1.9, 0.001)], max_periods=1.0),
])
def test_lp_shaper_bad_specs(bad):
    with pytest.raises(ConfigError):
        lp_shaper(**bad)
