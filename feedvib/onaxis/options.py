"""What ``feedvib train --ads`` is asked to do, checked before anything moves, and what it
did."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.evaluate.runner import RunnerSettings
from feedvib.train.config import ON_AXIS_ROUND_STEPS

Progress = Callable[[dict[str, Any]], None]
"""Called with dicts: ``event`` ``move`` (round, move, moves, success, settling_s,
axis_total_s), ``round`` (the row), ``fit`` (round, recordings), ``done``; and the training's
own dicts (``start``, ``step``, ``end``, see :class:`~feedvib.train.callbacks.ProgressHook`)."""


ROUND_SETTINGS: dict[str, Any] = {"mode_freq_margin": 0.05, "feedforward_detune": 0.05}
"""Training settings of every round over the initial policy's own (``--set`` overrides them).

A round's surrogate is fitted from this axis's own stints (within 0.1 % of its modes), so the
rounds randomise the frequencies by ±5 % instead of the ±20 % that a surrogate-only policy needs
against a model nothing has checked, and a robust plan (``feedforward=robust``) is planned for
the same ±5 %. Measured with ``benchmarks/bench_on_axis.py`` (single runs; settling ÷ the
optimal move on the true plant, rounds 1–4; the README has every row): with the robust plan,
±5 % gave 1.33 (9 of 10 settled), 1.18, 1.20, 1.16 and the initial policy's ±20 % 1.17, 1.31,
1.25, 1.34; with the time-optimal plan, ±5 % gave 1.24, 1.13, 1.15, 1.19 and ±20 % 1.26, 1.15,
1.25, 1.20. Those ran with every command applied on arrival; with the PLC's command cycle the
robust initial plan gave 1.11 (round 0, the surrogate alone), 1.14, 1.15 (9 of 10), 1.20,
1.08 (9 of 10); with the optimal move and the settle regulator that ``feedforward=auto`` now
picks for that model, 2.03, 1.23, 1.00, 1.22, 1.20 (every move settled). A policy for an
axis whose structure drifts (payload, tool) keeps ±20 % with
``--set mode_freq_margin=0.2 feedforward_detune=0.2``."""


@dataclass(frozen=True)
class OnAxisOptions:
    """What ``feedvib train --ads`` was asked to do."""

    rig: RigConfig
    """The axis: limits, symbols, timing, task, how to reach the PLC (``[ads]``)."""
    init: Path
    """Run folder (or ``policy.json``) of the policy to start from (weights-only file)."""
    output: Path
    """Folder of the rounds (recordings, surrogates, runs, ``rounds.csv``)."""
    net_id: str | None = None
    """AMS Net ID of the PLC (default: the rig's ``ads.net_id``)."""
    rounds: int = 3
    """Refits and trainings; one more stint evaluates the last policy."""
    minutes: float | None = None
    """Axis time budget, minutes (None: no limit but ``rounds``)."""
    moves_per_round: int = 10
    """Moves per stint on the axis."""
    steps_per_round: int = ON_AXIS_ROUND_STEPS
    """Simulated training steps per round."""
    seed: int = 0
    resume: bool = False
    settings: dict[str, Any] = field(default_factory=dict)
    """Training settings over the initial policy's own and :data:`ROUND_SETTINGS`
    (``--set KEY=VALUE``)."""
    truth: RigConfig | None = None
    """The axis's true plant, when known (a virtual PLC's rig): settling ÷ the optimal move
    solved on it (in simulation, no axis time)."""
    target: Literal["ads", "sim"] = "ads"
    """``sim``: the stints run on a simulated axis of ``truth`` (tests, dry runs)."""
    runner: RunnerSettings = field(default_factory=RunnerSettings)


@dataclass
class OnAxisResult:
    """What a ``train --ads`` run did (all rounds so far, also those of earlier calls)."""

    output: Path
    rows: list[dict[str, Any]]
    stopped: str
    """Why the loop ended: ``rounds``, ``minutes``."""
    policy: Path | None
    """The last evaluated policy (run folder or policy file)."""

    @property
    def best(self) -> dict[str, Any] | None:
        """The stint whose policy did best on the axis: the highest success rate, then the
        shortest median settling time (None before the first stint). Training in simulation
        can make a policy worse on the axis, so the last one is not always the one to keep."""
        def key(row: dict[str, Any]) -> tuple[float, float]:
            settle = row["settling_median_s"]
            return (-row["success_rate"], math.inf if math.isnan(settle) else settle)

        return min(self.rows, key=key) if self.rows else None

    def to_dict(self) -> dict[str, Any]:
        best = self.best
        return {"output": str(self.output), "rounds": self.rows, "stopped": self.stopped,
                "policy": str(self.policy) if self.policy else None,
                "best_round": best["round"] if best else None,
                "best_policy": best["policy"] if best else None}



def resolve_on_axis_options(net_id: str, rig_path: Path | None, init: Path | None,
                            output: Path, *, resume: bool = False, rounds: int = 3,
                            minutes: float | None = None, moves: int = 10,
                            steps: int | None = None, seed: int = 0,
                            settings: dict[str, Any] | None = None,
                            limit_rig: Path | None = None) -> OnAxisOptions:
    """:class:`OnAxisOptions` from the command line, checked before anything moves.

    :raises ConfigError: no rig file, a bad Net ID, no ``--init`` (a new run), bad numbers.
    :raises InputError: the initial run has no weights-only policy.
    """
    from feedvib.config import load_rig, validate_net_id
    from feedvib.policy_file import find_policy_file

    validate_net_id(net_id, "--ads")
    if rig_path is None:
        raise ConfigError("--ads needs --rig FILE: the axis's limits, symbols and PLC address "
                          "come from the rig file")
    if init is None and not resume:
        raise ConfigError("--ads needs --init RUN: the surrogate-trained run to start from")
    if init is not None and not resume:
        find_policy_file(init)
    if "total_steps" in (settings or {}):
        raise ConfigError("--ads trains --steps per round; set that instead of total_steps")
    truth = load_rig(limit_rig) if limit_rig is not None else None
    return OnAxisOptions(rig=load_rig(rig_path), init=init or Path(), output=output,
                         net_id=net_id, rounds=rounds, minutes=minutes, moves_per_round=moves,
                         steps_per_round=steps or OnAxisOptions.steps_per_round, seed=seed,
                         resume=resume, settings=dict(settings or {}), truth=truth)
