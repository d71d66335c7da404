"""What an evaluation plays and keeps: the seeded chain of moves (:func:`plan_moves`), every
move of every method with its trajectory and §7 metrics (:class:`MoveRecord`,
:class:`RunResult`), and the loop timing over them (:func:`loop_timing`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from feedvib.ads.loop import LoopStats
from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.metrics import MoveMetrics


@dataclass(frozen=True)
class Move:
    """One point-to-point move of the evaluation."""

    index: int
    start_mm: float
    target_mm: float

    @property
    def distance_mm(self) -> float:
        return self.target_mm - self.start_mm


def plan_moves(config: RigConfig, n_moves: int, seed: int = 0, margin_mm: float = 1.0
               ) -> list[Move]:
    """A seeded chain of random moves inside the soft limits; each starts where the last ended.

    Distances are drawn like the env's (``task.min_move_mm``…``max_move_mm``, capped by the
    stroke), the direction at random unless only one fits. Chaining keeps the positioning
    between moves short on a real axis.

    :param config: the rig (soft limits, task).
    :param n_moves: number of moves (≥ 1).
    :param seed: seed of the draw; the same seed gives the same moves.
    """
    if n_moves < 1:
        raise ConfigError(f"the evaluation needs at least one move, got {n_moves}")
    rng = np.random.default_rng(seed)
    lim, task = config.limits, config.task
    lo, hi = lim.soft_min_mm + margin_mm, lim.soft_max_mm - margin_mm
    longest = min(task.max_move_mm, hi - lo)
    shortest = min(task.min_move_mm, longest)
    position = float(rng.uniform(lo, hi))
    moves = []
    for i in range(n_moves):
        distance = float(rng.uniform(shortest, longest))
        up = bool(rng.random() < 0.5)
        if up and position + distance > hi:
            up = False
        elif not up and position - distance < lo:
            up = True
        target = position + distance if up else position - distance
        target = float(min(max(target, lo), hi))  # neither direction fits: go to the end
        if abs(target - position) < shortest:  # only possible when the stroke is short
            target = hi if position - lo < hi - position else lo
        moves.append(Move(i, position, target))
        position = target
    return moves


@dataclass
class MoveRecord:
    """Everything about one move of one method (arrays sampled at the control step)."""

    method: str
    move: Move
    time_s: np.ndarray
    """(T+1,) time since the move start (PLC cycles × cycle time), s."""
    position_mm: np.ndarray
    """(T+1,) encoder position, mm."""
    velocity_mm_s: np.ndarray
    """(T+1,) drive velocity, mm/s."""
    deflection_mm: np.ndarray
    """(T+1,) deflection as measured (held over short marker losses), mm."""
    command_mm_s: np.ndarray
    """(T,) command sent after the safety envelope, mm/s."""
    action: np.ndarray
    """(T,) the policy's action in [−1, 1]."""
    inference_s: np.ndarray
    """(T,) time spent in the policy per step, s."""
    metrics: MoveMetrics | None = None
    """The §7 judgement (None when the move faulted before any step)."""
    fault: str | None = None
    """Why the move was aborted (None: it ran to the horizon)."""
    loop: LoopStats | None = None
    """Timing of the move's control loop."""

    @property
    def success(self) -> bool:
        return self.fault is None and self.metrics is not None and self.metrics.success

    @property
    def settling_time_s(self) -> float:
        if not self.success or self.metrics is None:
            return math.inf
        return self.metrics.settling_time_s


@dataclass
class RunResult:
    """All moves of all methods of one run against one axis."""

    records: dict[str, list[MoveRecord]] = field(default_factory=dict)
    """Per method, its moves in order."""
    aborted: str | None = None
    """Why the run ended early (None: every move ran)."""
    cycles: int = 0
    """PLC cycle counter at the end of the run."""

    def faults(self) -> list[tuple[str, int, str]]:
        """``(method, move index, fault)`` of every faulted move."""
        return [(m, r.move.index, r.fault) for m, recs in self.records.items() for r in recs
                if r.fault is not None]


def loop_timing(records: Iterable[MoveRecord]) -> dict[str, float]:
    """Inference and loop timing over many moves (ms): p50/p99 inference, jitter, late steps,
    and the steps where the loop moved to the PLC's clock (:mod:`feedvib.ads.loop`)."""
    records = list(records)
    inf = np.concatenate([r.inference_s for r in records if r.inference_s.size] or
                         [np.zeros(0)]) * 1000.0
    stats = [r.loop for r in records if r.loop is not None]
    pct = (lambda q: float(np.percentile(inf, q))) if inf.size else (lambda q: math.nan)
    return {
        "inference_p50_ms": pct(50),
        "inference_p99_ms": pct(99),
        "inference_max_ms": float(inf.max()) if inf.size else math.nan,
        "jitter_p50_ms": float(np.median([s.jitter_p50_ms for s in stats])) if stats
        else math.nan,
        "jitter_p99_ms": float(max(s.jitter_p99_ms for s in stats)) if stats else math.nan,
        "late_steps": int(sum(s.late_steps for s in stats)),
        "missed_steps": int(sum(s.missed_steps for s in stats)),
        "retimed_steps": int(sum(s.retimed_steps for s in stats)),
        "plc_waits": int(sum(s.plc_waits for s in stats)),
        "steps": int(sum(s.steps for s in stats)),
        "realtime_priority": bool(stats) and all(s.realtime_priority for s in stats),
    }
