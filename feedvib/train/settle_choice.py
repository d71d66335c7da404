"""``feedforward=auto``: which plan a residual policy corrects, chosen by simulating the model.

Three ways to stay calm when the true frequencies are off the model's:

* the robust optimal move (:class:`~feedvib.control.robust_optimal.RobustOptimalPlanner`),
  open loop, calm over ± the detune by construction; it costs time on slow, lightly damped
  axes (1.30–1.37× the optimal move on the family's 4.1 and 4.5 Hz axes);
* the time-optimal move on the model followed by the settle regulator
  (:mod:`feedvib.control.settle`), which damps what the move left ringing; as fast as the
  optimal move where the model is right, but only as good as the feedback loop's delay lets
  it be (it destabilised the family's 13–23 Hz axes);
* a shaper's trapezoid (:mod:`feedvib.control.shaped_plan`), open loop; the way out where
  the band runs past the control rate's Nyquist frequency, no regulator settles and the
  robust move has to leave every sampled plant calm (family axis 175, 24.6 Hz: ZV 0.77 s
  on the model, the robust move 0.82 s).

:func:`choose_feedforward` plays each candidate (the robust move, the optimal move with
each regulator gain of :data:`DAMPING_CANDIDATES` × :data:`BANDWIDTH_CANDIDATES_PER_S`,
without and, where the sampling allows it, with the lead over each share
:data:`~feedvib.control.settle.LEAD_FRACTIONS` of the loop's delay, and the
trapezoids of :data:`~feedvib.control.shaped_plan.SHAPED_PLAN_KINDS`) on
the same seeded moves of the model with its mode frequencies scaled over
:func:`choice_shifts` and keeps, among the candidates that settle at least
:data:`SUCCESS_FLOOR` of the moves at every shift and are about as fast as the fastest of
them on the model itself, the one with the shortest median settling averaged over the
shifts. The robust move is the fallback.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from feedvib.config import RandomizeParams, RigConfig
from feedvib.control.feedforward import MovePlanner
from feedvib.control.settle import LEAD_FRACTIONS, SettleGains, lead_is_usable
from feedvib.control.shaped_plan import SHAPED_PLAN_KINDS

DAMPING_CANDIDATES = (0.05, 0.1, 0.2, 0.3, 0.4)
"""Damping ratios the regulator may add (0.1–0.4 worked on the family's 4–10 Hz axes; 0.5
and more went unstable on a 5.6 Hz axis with an 8 ms velocity loop; 0.05 is the one that
stays stable at +20 % on a 10.4 + 30.8 Hz axis with a 4 ms velocity loop, where 0.1 and more
do not, and it is chosen nowhere else on 16 family axes and the reference rig)."""
BANDWIDTH_CANDIDATES_PER_S = (4.0, 8.0)
"""Position gains tried, 1/s (without one the damping left up to 7 mm of position error)."""
SUCCESS_FLOOR = 0.98
"""A candidate must settle this share of the moves at every frequency shift."""
NOMINAL_SLACK_STEPS = 1
"""Candidates within a control step of the fastest nominal median always count as equally
fast there (on the 4.1 Hz family axis ζ 0.3 settled the ±20 % moves in 1.1–1.3 s where ζ 0.2,
one step faster at nominal, took 1.4–1.6 s)."""
DEFAULT_SLACK = 0.10
"""The fraction of the fastest nominal median within which candidates count as equally fast
unless the caller says otherwise (``TrainConfig.feedforward_choice_slack``). It was 0.03,
where a regulator that settles every shift won wherever it is a step faster on the model;
with the frequencies 20 % off it then takes 1.4–2.8× the fastest nominal median, where the
robust move takes 1.03–1.13×. On the choice tables of 48 family axes and the reference rig,
0.10 takes the robust move on 9 more of them (21 in all): there the policy is 5–8 % slower
at nominal (the mean over the 49 tables 1.001 → 1.014×, the worst 1.08×) and 1.05–1.08×
instead of 1.23–2.62× at −20 %. On the true plants of family axes 1, 42 and 54 it then ran at
1.06–1.08× the limit, faster than every shaper (1.09–1.14×), and at 1.03–1.16× with the
frequencies 20 % off, leaving 0.02–0.03 mm of residual vibration there; axes 1 and 42 had run
at 1.00×, at 1.43–2.26× off the model and with 0.10–0.18 mm left."""
CHOICE_MOVES = 64
"""Moves simulated per candidate and shift."""


@dataclass(frozen=True)
class CandidateResult:
    """One candidate's moves on the model at each shift."""

    kind: str
    """The plan: ``robust``, ``optimal`` or a shaper (:data:`SHAPED_PLAN_KINDS`)."""
    settle_damping: float
    """Damping the regulator adds (0: no regulator)."""
    settle_bandwidth_per_s: float
    """The regulator's position gain, 1/s."""
    settle_lead: bool
    """The regulator predicts the deflection over the loop's delay."""
    settle_lead_fraction: float
    """With a lead: the share of the loop's delay it predicts over."""
    shifts: tuple[float, ...]
    """Mode frequency factors the moves ran at."""
    success_rate: tuple[float, ...]
    """Share of the moves settled, per shift (NaN: not played, another shift failed)."""
    median_settling_s: tuple[float, ...]
    """Median settling time per shift, s (inf when half did not settle)."""
    settle_adapt: bool = False
    """The regulator acts for the frequency each move's plan showed
    (:attr:`~feedvib.control.settle.SettleGains.frequency_scales`)."""

    @property
    def label(self) -> str:
        return plan_label(self.kind, self.settle_damping, self.settle_bandwidth_per_s,
                          self.settle_lead, self.settle_lead_fraction, self.settle_adapt)

    @property
    def eligible(self) -> bool:
        # NaN (a shift not played after another failed) compares False.
        return all(rate >= SUCCESS_FLOOR for rate in self.success_rate)

    @property
    def nominal_settling_s(self) -> float:
        return self.median_settling_s[self.shifts.index(1.0)]


@dataclass
class FeedforwardChoice:
    """What :func:`choose_feedforward` picked, and what every candidate did."""

    chosen: CandidateResult
    """The candidate picked."""
    planner: MovePlanner
    """Its planner, every grid distance solved."""
    candidates: list[CandidateResult]
    """Every candidate, in the order simulated."""
    planning_s: float
    """Wall time spent solving plans, s."""
    choosing_s: float
    """Wall time of the whole choice, s (planning included)."""
    reused: bool = False
    """Taken from an earlier, identical choice in the same process (the times are then 0)."""


def plan_label(kind: str, damping: float, bandwidth_per_s: float, lead: bool,
               lead_fraction: float = 1.0, adapt: bool = False) -> str:
    """A plan and its regulator in words: ``robust``, ``optimal + settle ζ 0.2, 4/s, lead``,
    ``optimal + settle ζ 0.2, 4/s, lead × 0.5, adaptive``."""
    if damping <= 0:
        return kind
    suffix = ""
    if lead:
        suffix = ", lead" if lead_fraction == 1.0 else f", lead × {lead_fraction:g}"
    if adapt:
        suffix += ", adaptive"
    return f"{kind} + settle ζ {damping:g}, {bandwidth_per_s:g}/s{suffix}"


def choice_shifts(detune: float) -> tuple[float, ...]:
    """The frequency factors candidates are judged at: 1, 1 ± detune/2 and 1 ± detune."""
    return (1 - detune, 1 - detune / 2, 1.0, 1 + detune / 2, 1 + detune)


def simulate_plans(rig: RigConfig, planner: MovePlanner, shifts: tuple[float, ...],
                   n_moves: int = CHOICE_MOVES, seed: int = 0, stop_below: float = 0.0,
                   command_lead_cycles: int | None = None
                   ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Play ``planner``'s plans (and its regulator) with no correction on ``n_moves`` seeded
    moves of ``rig``'s nominal plant with the mode frequencies scaled by each shift.

    The commands take effect as on a PLC with the command cycle, ``command_lead_cycles``
    after the state they answer, and the plans are read that much earlier, as the deployed
    policy reads them (docs/design.md §4, "The command lead"). Without the delay the
    regulator's loop looks more stable than it is: on family axis 35 (4.15 Hz) ζ 0.3, 8/s
    settled every move at +20 % in 1.5 s in the training env, and half of them in 2.7 s on
    the simulated PLC.

    :param rig: the model.
    :param planner: the plans (on the model), with or without settle gains.
    :param shifts: frequency factors.
    :param n_moves: moves per shift (the same moves at every shift).
    :param seed: the moves' seed.
    :param stop_below: stop at the first shift that settles less than this share (the widest
        shifts are played first, where a candidate fails if it fails at all); the shifts not
        played get NaN.
    :param command_lead_cycles: PLC cycles from a state to its command taking effect (None:
        the rig's ``timing.command_lead_cycles``; 0: at once, as the training env).
    :return: the share of moves settled and the median settling time (s; inf when half did
        not settle), per shift in the order given.
    """
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.envs.feedforward import FeedforwardVecEnv

    success = dict.fromkeys(shifts, math.nan)
    median = dict.fromkeys(shifts, math.nan)
    calm = rig.replace(randomize=RandomizeParams())
    lead = rig.timing.command_lead_cycles if command_lead_cycles is None else command_lead_cycles
    planner = planner.with_command_lead(lead)
    for shift in sorted(shifts, key=lambda factor: -abs(factor - 1)):
        shifted = calm.replace(modes=tuple(dataclasses.replace(m, freq_hz=m.freq_hz * shift)
                                           for m in calm.modes))
        env = FeedforwardVecEnv(FeedDriveVecEnv(shifted, n_moves, seed=seed,
                                                distance_grid_mm=planner.grid_mm,
                                                randomize=False, command_lead_cycles=lead),
                                planner, tell_rooms=True)
        env.reset()
        zero = np.zeros((n_moves, 1), dtype=np.float32)
        infos: list[dict] = []
        for _ in range(rig.task.horizon_steps):
            _, _, _, infos = env.step(zero)
        env.close()
        settled = np.array([bool(info["is_success"]) for info in infos])
        times = np.array([float(info["settling_time_s"]) for info in infos])
        success[shift] = float(settled.mean())
        median[shift] = float(np.median(np.where(settled, times, np.inf)))
        if success[shift] < stop_below:
            break
    return tuple(success[s] for s in shifts), tuple(median[s] for s in shifts)


def choose_feedforward(rig: RigConfig, detune: float, grid_mm: np.ndarray,
                       n_moves: int = CHOICE_MOVES, seed: int = 0,
                       log: Callable[[str], None] | None = None,
                       slack: float = DEFAULT_SLACK, residual_mm: float | None = None
                       ) -> FeedforwardChoice:
    """The plan (and settle gains) a policy trained for ``rig`` should correct.

    :param rig: the model (the rig or surrogate the policy is trained for).
    :param detune: the frequency half-band to stay calm over (the robust move's, and the
        widest shift the candidates are judged at).
    :param grid_mm: the training distance grid; every plan on it is solved.
    :param n_moves: moves per candidate and shift.
    :param seed: the moves' seed.
    :param log: called with one line per candidate (None: quiet).
    :param slack: candidates within this fraction of the fastest nominal median (or
        :data:`NOMINAL_SLACK_STEPS` control steps, if more) count as fast.
    :param residual_mm: the robust move's allowed vibration at its sampled plants, mm (None:
        the planner's default).
    """
    started = time.perf_counter()
    shifts = choice_shifts(detune)
    robust = MovePlanner(rig, grid_mm, kind="robust", detune=detune, residual_mm=residual_mm)
    robust.plan_all(grid_mm)
    optimal = MovePlanner(rig, grid_mm, kind="optimal")
    optimal.plan_all(grid_mm)
    results: list[tuple[CandidateResult, MovePlanner]] = []

    def run(planner: MovePlanner, damping: float, bandwidth: float, lead: bool,
            lead_fraction: float = 1.0, adapt: bool = False) -> None:
        success, median = simulate_plans(rig, planner, shifts, n_moves, seed, SUCCESS_FLOOR)
        result = CandidateResult(planner.kind, damping, bandwidth, lead, lead_fraction,
                                 shifts, success, median, adapt)
        results.append((result, planner))
        if log is not None:
            cells = ", ".join(f"{s:.2f}: {r:.0%} {t:.2f} s" for s, r, t in
                              zip(result.shifts, result.success_rate,
                                  result.median_settling_s, strict=True))
            log(f"  {result.label}: {cells}")

    run(robust, 0.0, 0.0, False)
    leads = [(False, 1.0)]
    if lead_is_usable(rig):
        leads += [(True, fraction) for fraction in LEAD_FRACTIONS]
    for adapt, (lead, fraction), damping, bandwidth in itertools.product(
            (False, True), leads, DAMPING_CANDIDATES, BANDWIDTH_CANDIDATES_PER_S):
        gains = SettleGains.for_model(rig, damping, bandwidth, lead, fraction, adapt)
        if adapt and not gains.frequency_scales:
            continue  # no scale but the model's keeps the lead conditioned
        run(optimal.with_settle(gains), damping, bandwidth, lead, fraction, adapt)
    # Planned as the moves need them: a trapezoid that fails at the first shift played
    # is not planned for the whole grid.
    shaped = [MovePlanner(rig, grid_mm, kind=kind) for kind in SHAPED_PLAN_KINDS]
    for trapezoid in shaped:
        run(trapezoid, 0.0, 0.0, False)
    candidates = [r for r, _ in results]
    chosen, planner = results[pick_candidate(candidates, slack, rig.timing.control_step_s)]
    planner.plan_all(grid_mm)
    return FeedforwardChoice(chosen, planner, candidates,
                             robust.solve_s + optimal.solve_s + sum(p.solve_s for p in shaped),
                             time.perf_counter() - started)


def pick_candidate(candidates: Sequence[CandidateResult], slack: float, step_s: float) -> int:
    """Index of the candidate :func:`choose_feedforward` takes: among the eligible ones (all
    of them when none is) whose nominal median is within ``max(step_s, slack × fastest)``
    of the fastest eligible nominal median, the one with the shortest median settling
    averaged over the shifts (the first of equals).

    :param candidates: the candidates' results, the fallback first.
    :param slack: the fraction of the fastest nominal median that still counts as fast.
    :param step_s: the control step, s (:data:`NOMINAL_SLACK_STEPS` of them always count).
    :raises ValueError: no candidates.
    """
    if not candidates:
        raise ValueError("no feed-forward candidates to pick from")
    pool = _judged(candidates)
    # A move that blew up on the model (NaN) never settled: it counts as infinitely slow.
    nominal = [never_settled_if_nan(c.nominal_settling_s) for c in candidates]
    fastest = nominal[fastest_candidate(candidates)]
    near = fastest + max(NOMINAL_SLACK_STEPS * step_s, slack * fastest)
    return min((i for i in pool if nominal[i] <= near),
               key=lambda i: never_settled_if_nan(
                   float(np.mean(candidates[i].median_settling_s))))


def fastest_candidate(candidates: Sequence[CandidateResult]) -> int:
    """Index of the fastest nominal median among the eligible candidates (all of them when
    none is): the one :func:`pick_candidate`'s slack is measured from.

    :raises ValueError: no candidates.
    """
    if not candidates:
        raise ValueError("no feed-forward candidates to pick from")
    return min(_judged(candidates),
               key=lambda i: never_settled_if_nan(candidates[i].nominal_settling_s))


def _judged(candidates: Sequence[CandidateResult]) -> list[int]:
    """The eligible candidates' indices, or every index when none is eligible."""
    return [i for i, c in enumerate(candidates) if c.eligible] or list(range(len(candidates)))


def choice_trade(candidates: Sequence[CandidateResult], chosen: CandidateResult) -> str:
    """What the pick traded, in words, against the fastest eligible candidate on the model:
    ``"7 % slower on the model than optimal + settle ζ 0.1, 4/s, lead, 1.52× faster on
    average with its frequencies × 0.8–1.2"``; empty when the chosen one is that candidate
    (or none is eligible).

    :param candidates: every candidate of the choice.
    :param chosen: the one :func:`pick_candidate` took.
    """
    if not any(c.eligible for c in candidates):
        return ""
    fastest = candidates[fastest_candidate(candidates)]
    if fastest.label == chosen.label:  # labels name candidates uniquely
        return ""
    slower = chosen.nominal_settling_s / fastest.nominal_settling_s - 1
    gain = (float(np.mean(fastest.median_settling_s))
            / float(np.mean(chosen.median_settling_s)))
    return (f"{100 * slower:.0f} % slower on the model than {fastest.label}, {gain:.2f}× "
            f"faster on average with its frequencies × {min(chosen.shifts):g}–"
            f"{max(chosen.shifts):g}")


def never_settled_if_nan(settling_s: float) -> float:
    """A settling time with NaN (a move that blew up on the model) as never settling: inf."""
    return math.inf if math.isnan(settling_s) else float(settling_s)
