"""Point-to-point moves as velocity-command sequences at the control step.

The env (and the PLC) holds each command for one control step (default 20 ms). A move is an
array ``commands_mm_s`` of length N, after which the command is 0.

* :func:`unshaped_commands`: the velocity step at the limit, one step fractional so that
  ``Σ cmd·Δ`` is the distance (the first, see there).
* :func:`discrete_shaper`: a shaper's impulses realised as taps at the control step, and
  :func:`shape_commands` to convolve a sequence with them.
* :func:`unshaped_move` / :func:`shaped_move`: the same, trimmed on the plant MODEL so that
  the model ends exactly at the target despite friction and the acceleration limit.

These shape the velocity STEP: the methods ``zv-step``, ``zvd-step``, … and the optimal
planner's regime seeds. The methods ``zv``, ``zvd``, … shape an acceleration-limited
trapezoid instead (:mod:`feedvib.control.profiles`), with the same taps.

Realising a shaper at the control step
--------------------------------------
Impulse times are rarely multiples of Δ = 20 ms (a 12 Hz ZV's second impulse is at 41.7 ms).
Three realisations (``realisation=``):

``split``
    impulse at (k+α)Δ → (1−α)·A at step k, α·A at step k+1 (linear delay interpolation).
``average``
    convolve at the 1 ms PLC cycle (delays rounded to a cycle), then average each step's
    cycles: the same as ``split`` up to the 1 ms rounding.
``matched`` (default)
    each impulse's pair of taps is chosen so that it excites the DESIGN mode exactly as the
    impulse would: with the mode's pole p = −ζω + iω_d and z = e^{pΔ},
    ``w₀ + w₁ z⁻¹ = e^{−pαΔ}``, i.e. ``w₀ = e^{ζωαΔ} sin((1−α)θ)/sin θ``,
    ``w₁ = e^{ζω(α−1)Δ} sin(αθ)/sin θ`` with θ = ω_dΔ; the taps are then normalised to sum 1.
    The discrete shaper's transfer function then vanishes at the mode's discrete pole, so
    the zero-vibration property holds exactly for any command sequence in the linear (lag)
    regime. Taps are positive for θ < π (mode below the control step's Nyquist frequency,
    25 Hz at 20 ms); above that (θ ≥ 0.95π) it falls back to ``split``, and so it does
    when the pairs keep less than :data:`MIN_MATCHED_GAIN` of the shaper's DC gain (a
    shaper with negative impulses, UM-ZV, lasting less than about a step).

Measured (``tests/test_shapers.py::test_matched_realisation_cancels_exactly`` checks the
first row), mean residual mode amplitude in mm on the model after moves of 20, 55,
100, 230 and 400 mm, design = true mode (12 Hz, ζ = 0.02):

=====================  ==========  ==========  ==========
plant                  matched     split       average
=====================  ==========  ==========  ==========
linear (no a_max, no   ZV 6e-12    ZV 0.14     ZV 0.15
friction)              ZVD 4e-12   ZVD 0.016   ZVD 0.049
                       MZV 4e-12   MZV 0.26    MZV 0.27
reference (saturates)  ZV 0.11     ZV 0.19     ZV 0.19
                       ZVD 0.23    ZVD 0.23    ZVD 0.27
                       MZV 0.014   MZV 0.25    MZV 0.27
=====================  ==========  ==========  ==========

``matched`` is therefore the default. On the reference drive the velocity steps of a shaped
move saturate the acceleration limit, which no linear shaper accounts for; that nonlinearity,
not the discretisation, is what is left (MZV's smaller steps saturate least).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import scipy.optimize

from feedvib.config import RigConfig
from feedvib.control.shapers import Shaper
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import OUT_DEFLECTION
from feedvib.plant.params import PlantBatchParams, nominal_params

REALISATIONS = ("matched", "split", "average")
"""Ways to realise a shaper's impulses at the control step."""


def unshaped_commands(distance_mm: float, velocity_mm_s: float, step_s: float) -> np.ndarray:
    """The velocity step at the limit: one fractional step, then full-speed steps.

    The fractional step comes FIRST: on a drive that saturates its acceleration, a small
    last step is never felt (the axis is still braking at a_max from full speed when it
    ends), so the final position would not depend on it; a fractional first step changes
    the distance continuously and monotonically, which :func:`trim_to_distance` relies on.

    :param distance_mm: signed move distance, mm.
    :param velocity_mm_s: the velocity limit (> 0), mm/s.
    :param step_s: control step, s.
    :returns: (N,) commands with ``Σ commands · step_s == distance_mm``.
    """
    if not (velocity_mm_s > 0 and step_s > 0):
        raise ConfigError("velocity limit and control step must be positive")
    per_step = velocity_mm_s * step_s
    full = int(math.floor(abs(distance_mm) / per_step))
    rest = abs(distance_mm) - full * per_step
    has_rest = rest > 1e-12 * per_step
    commands = np.full(full + has_rest, velocity_mm_s)
    if has_rest:
        commands[0] = rest / step_s
    return math.copysign(1.0, distance_mm) * commands


def _split_taps(shaper: Shaper, step_s: float) -> np.ndarray:
    n = int(math.floor(shaper.duration_s / step_s + 1e-9)) + 2
    taps = np.zeros(n)
    for amp, t in zip(shaper.amplitudes, shaper.times_s, strict=True):
        k = int(math.floor(t / step_s + 1e-9))
        alpha = max(t / step_s - k, 0.0)
        taps[k] += (1.0 - alpha) * amp
        taps[k + 1] += alpha * amp
    return np.trim_zeros(taps, "b")


def _average_taps(shaper: Shaper, step_s: float, cycle_s: float) -> np.ndarray:
    k = round(step_s / cycle_s)
    # A command held for one step, as K cycles, shaped at the cycle and averaged per step.
    n_cycles = int(round(shaper.duration_s / cycle_s)) + k
    shaped = np.zeros(n_cycles + k)
    for amp, t in zip(shaper.amplitudes, shaper.times_s, strict=True):
        m = int(round(t / cycle_s))
        shaped[m:m + k] += amp
    n_steps = int(math.ceil(len(shaped) / k))
    shaped = np.pad(shaped, (0, n_steps * k - len(shaped)))
    return np.trim_zeros(shaped.reshape(n_steps, k).mean(axis=1), "b")


MIN_MATCHED_GAIN = 0.5
"""The matched pairs must keep at least this share of the shaper's DC gain (its impulses'
sum); below it the taps, normalised to sum 1, would amplify the command more than twice, and
the shaper is realised ``split`` instead."""


def _matched_taps(shaper: Shaper, step_s: float, freq_hz: float, damping: float) -> np.ndarray:
    omega = 2.0 * math.pi * freq_hz
    sigma = damping * omega
    theta = omega * math.sqrt(1.0 - damping * damping) * step_s
    if theta >= 0.95 * math.pi:
        # Mode near or above the step's Nyquist frequency: the pair is ill-conditioned.
        return _split_taps(shaper, step_s)
    n = int(math.floor(shaper.duration_s / step_s + 1e-9)) + 2
    taps = np.zeros(n)
    for amp, t in zip(shaper.amplitudes, shaper.times_s, strict=True):
        k = int(math.floor(t / step_s + 1e-9))
        alpha = min(max(t / step_s - k, 0.0), 1.0)
        # Weights relative to the decay at step k, so that amplitudes stay O(1).
        w0 = math.exp(sigma * alpha * step_s) * math.sin((1.0 - alpha) * theta) / math.sin(theta)
        w1 = math.exp(sigma * (alpha - 1.0) * step_s) * math.sin(alpha * theta) / math.sin(theta)
        taps[k] += amp * w0
        taps[k + 1] += amp * w1
    if abs(taps.sum()) < MIN_MATCHED_GAIN * abs(sum(shaper.amplitudes)):
        # A shaper with negative impulses shorter than about a step (UM-ZV above ~16 Hz at
        # 20 ms): the pairs nearly cancel, and normalising would blow the taps up.
        return _split_taps(shaper, step_s)
    return np.trim_zeros(taps / taps.sum(), "b")


def discrete_shaper(shaper: Shaper, step_s: float, realisation: str = "matched",
                    cycle_s: float = 0.001) -> np.ndarray:
    """Taps (sum 1) at the control step that realise a shaper (see the module docstring).

    :param shaper: the continuous-time shaper; ``matched`` uses its design frequency/damping.
    :param step_s: control step, s.
    :param realisation: ``matched``, ``split`` or ``average``.
    :param cycle_s: PLC cycle for ``average``, s.
    """
    if realisation == "split":
        return _split_taps(shaper, step_s)
    if realisation == "average":
        return _average_taps(shaper, step_s, cycle_s)
    if realisation == "matched":
        if not (math.isfinite(shaper.freq_hz) and math.isfinite(shaper.damping)):
            raise ConfigError("the matched realisation needs the shaper's design frequency")
        return _matched_taps(shaper, step_s, shaper.freq_hz, shaper.damping)
    raise ConfigError(f"unknown realisation {realisation!r}; choose one of "
                      f"{', '.join(REALISATIONS)}")


def shape_commands(commands_mm_s: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """Convolve a command sequence with discrete shaper taps (full convolution)."""
    return np.convolve(np.asarray(commands_mm_s, dtype=np.float64), taps)


# --- exact distance on the model -----------------------------------------------------------


def model_params(config: RigConfig) -> PlantBatchParams:
    """The model plant a policy plans on: the rig file's nominal parameters, one rig."""
    return nominal_params(config, 1, n_modes=len(config.modes))


def model_plant(config: RigConfig, params: PlantBatchParams | None = None) -> BatchPlant:
    """A one-rig plant to plan on: the rig's nominal model unless ``params`` is given.

    The stroke is unlimited: planning is relative to the start.
    """
    plant = BatchPlant.from_config(config, params if params is not None else model_params(config))
    plant.stroke_mm = (-math.inf, math.inf)
    return plant


def simulate_commands(plant: BatchPlant, commands_mm_s: np.ndarray, tail_steps: int = 15,
                      start_mm: float = 0.0) -> np.ndarray:
    """Run a command sequence on every rig of a plant, from rest at ``start_mm``.

    :param plant: the plant (its state is overwritten).
    :param commands_mm_s: (N,) commands, one per control step (no safety envelope).
    :param tail_steps: zero-command steps appended so that the axis comes to rest.
    :returns: (B, N+tail+1, n) plant states at the step boundaries.
    """
    commands = np.concatenate([np.asarray(commands_mm_s, dtype=np.float64).reshape(-1),
                               np.zeros(tail_steps)])
    plant.reset(start_mm)
    states = [plant.state.copy()]
    for cmd in commands:
        plant.step(np.full(plant.batch_size, cmd))
        states.append(plant.state.copy())
    return np.stack(states, axis=1)


def cycle_deflections_mm(plant: BatchPlant, commands_mm_s: np.ndarray) -> np.ndarray:
    """(B, N·K + 1) every rig's deflection at each PLC cycle of a command sequence, one
    command held per control step from rest at 0 (column 0: the start).

    :param plant: the plant (its state is overwritten).
    :param commands_mm_s: (N,) commands, one per control step (no safety envelope).
    """
    plant.reset(0.0)
    cycles = np.arange(1, plant.cycles_per_step + 1)
    deflection = [np.zeros((plant.batch_size, 1))]
    for cmd in commands_mm_s:
        deflection.append(plant.step(np.full(plant.batch_size, cmd), cycles)[:, :, OUT_DEFLECTION])
    return np.concatenate(deflection, axis=1)


SECANT_STEPS = 4
"""Secant steps :func:`trim_to_distance` tries before it brackets the distance."""


def trim_to_distance(build: Callable[[float], np.ndarray], distance_mm: float,
                     plant: BatchPlant, tol_mm: float = 1e-9) -> np.ndarray:
    """Commands ``build(d')`` with ``d'`` adjusted until the model's final position is exact.

    Friction and the acceleration limit make the displacement differ from ``Σ cmd·Δ`` (by
    up to a few mm for a move at 400 mm/s); it is continuous and monotone in the nominal
    distance and, between the steps where the profile's shape changes, linear in it. So
    secant steps from ``d' = d`` (slope 1 at first) usually land within ``tol_mm`` in 2–3
    simulations of the model; when they do not, a bracketing root finder (Brent) takes
    over (8–10 simulations).

    :param build: nominal distance (> 0) → command sequence.
    :param distance_mm: the signed distance the model must travel.
    :param plant: the one-rig model (see :func:`model_plant`).
    :param tol_mm: the final position error allowed, mm.
    :raises ConfigError: no nominal distance reaches it (a broken model).
    """
    if distance_mm == 0:
        return np.zeros(0)
    sign = math.copysign(1.0, distance_mm)
    d = abs(distance_mm)

    def error(nominal: float) -> float:
        return sign * float(simulate_commands(plant, build(sign * nominal))[0, -1, 0]) - d

    low, high = 0.5 * d, 1.5 * d + 20.0
    nominal, miss, slope = d, error(d), 1.0
    for _ in range(SECANT_STEPS):
        step = -miss / slope
        if abs(miss) <= tol_mm or not (math.isfinite(step) and low < nominal + step < high):
            break
        following = error(nominal + step)
        slope = (following - miss) / step
        nominal, miss = nominal + step, following
        if not slope > 0:  # monotone: a flat or falling secant means a kink, bracket it
            break
    if abs(miss) <= tol_mm:
        return build(sign * nominal)
    if not error(low) < 0 < error(high):
        raise ConfigError(f"could not plan a move of {distance_mm} mm on the model: the "
                          "displacement does not bracket it; check the rig's axis parameters")
    nominal = scipy.optimize.brentq(error, low, high, xtol=tol_mm, rtol=1e-15)
    return build(sign * nominal)


def unshaped_move(config: RigConfig, distance_mm: float, plant: BatchPlant | None = None
                  ) -> np.ndarray:
    """The velocity step at the limit, ending exactly at the target on the model.

    :param config: the rig (model, velocity limit, control step).
    :param distance_mm: signed distance, mm.
    :param plant: the model to trim on (default: :func:`model_plant` of the rig).
    """
    v, dt = config.limits.velocity_mm_s, config.timing.control_step_s
    plant = plant if plant is not None else model_plant(config)
    return trim_to_distance(lambda d: unshaped_commands(d, v, dt), distance_mm, plant)


def shaped_move(config: RigConfig, distance_mm: float, shaper: Shaper,
                realisation: str = "matched", plant: BatchPlant | None = None
                ) -> np.ndarray:
    """The unshaped move convolved with a shaper's taps, ending exactly at the target.

    Shaper amplitudes sum to 1 and are positive, so the shaped command stays within the
    velocity limit and keeps the distance.
    """
    v, dt = config.limits.velocity_mm_s, config.timing.control_step_s
    taps = discrete_shaper(shaper, dt, realisation, config.timing.plc_cycle_s)

    def build(d: float) -> np.ndarray:
        return shape_commands(unshaped_commands(d, v, dt), taps)

    plant = plant if plant is not None else model_plant(config)
    return trim_to_distance(build, distance_mm, plant)
