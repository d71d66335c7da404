"""``feedvib train``: train a policy on a rig file or a fitted surrogate."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from feedvib.cli._common import console, emit_json, json_option, rig_option
from feedvib.train.config import ALGOS, ON_AXIS_ROUND_STEPS, TrainConfig

_DEFAULTS = TrainConfig()


@click.command("train")
@rig_option
@click.option("--surrogate", "surrogate_path", type=click.Path(path_type=Path), default=None,
              help="Surrogate file from `feedvib fit` (its uncertainty is randomised over).")
@click.option("--steps", type=int, default=None,
              help=f"Env steps to train for [{_DEFAULTS.total_steps}; --ads: per round, "
                   f"{ON_AXIS_ROUND_STEPS}].")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("-o", "--output", "run_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="Run folder (models, checkpoints, eval.csv, tb/, plots).")
@click.option("--resume", is_flag=True, help="Continue the run in -o from its last checkpoint.")
@click.option("--algo", type=click.Choice(ALGOS), default="ppo-lstm", show_default=True,
              help="ppo-lstm (recurrent) or a frame-stacked SB3 baseline.")
@click.option("--n-envs", type=int, default=None,
              help=f"Rigs simulated in parallel [{_DEFAULTS.n_envs}].")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
              help="Any other training setting (a TrainConfig field), e.g. --set gamma=0.99.")
@click.option("--init", "init", type=click.Path(path_type=Path), default=None,
              help="Start from this run's weights-only policy (its settings apply).")
@click.option("--ads", "net_id", default=None, metavar="NETID",
              help="Learn on the axis of this PLC (needs --rig and --init): rounds of moves "
                   "on the axis, refit, training in simulation.")
@click.option("--rounds", type=int, default=3, show_default=True,
              help="--ads: refit-and-train rounds (one more stint evaluates the last).")
@click.option("--minutes", type=float, default=None, help="--ads: axis time budget, min.")
@click.option("--moves", type=int, default=10, show_default=True,
              help="--ads: moves per stint on the axis.")
@click.option("--limit-rig", "limit_rig", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="--ads: the axis's true plant where known (a virtual PLC's "
              "rig file): settling ÷ the optimal move on it.")
@json_option
def train(rig_path: Path | None, surrogate_path: Path | None, steps: int | None, seed: int,
          run_dir: Path, resume: bool, algo: str, n_envs: int | None,
          settings: tuple[str, ...], init: Path | None, net_id: str | None, rounds: int,
          minutes: float | None, moves: int, limit_rig: Path | None, as_json: bool) -> None:
    """Train a PPO-LSTM policy (or a baseline) for vibration-free moves.

    With --ads it learns on the axis: each round runs the policy on seeded moves through
    the safety envelope (logged to an MCAP file), refits the surrogate from every round's
    recording and trains on it in simulation from the policy (rounds.csv, rounds.png).
    The rounds randomise the frequencies by ±5 %, not ±20 % (--set overrides).

    \b
    Example:
      feedvib train --rig rigs/my-axis.toml --steps 300000 -o runs/my-axis
      feedvib train --surrogate surrogate.json --init runs/my-axis -o runs/tuned
      feedvib train --ads 5.12.34.56.1.1 --rig axis.toml --init runs/A -o runs/B
    """
    from feedvib.cli.live import RichProgress
    from feedvib.train.config import parse_settings

    if net_id is not None:
        _train_on_axis(net_id, rig_path, init, run_dir, resume, rounds, minutes, moves,
                       steps, seed, parse_settings(settings), limit_rig, as_json)
        return
    from feedvib.train.ppo_lstm import train_from_options

    result = train_from_options(run_dir, rig_path=rig_path, surrogate_path=surrogate_path,
                                steps=steps, seed=seed, resume=resume, algo=algo,
                                n_envs=n_envs, progress=None if as_json else RichProgress(),
                                settings=parse_settings(settings), init=init)
    if as_json:
        emit_json(result.to_dict())
    else:
        console.print(f"{'interrupted' if result.interrupted else 'trained'} {result.steps} "
                      f"steps ({result.steps_per_s:.0f} steps/s): success "
                      f"{100 * result.success_rate:.1f} %, mean settling "
                      f"{result.mean_settling_s:.2f} s, final error "
                      f"{result.final_error_abs_mean_mm:.2f} mm -> "
                      f"{result.policy_path or result.model_path}")
        if result.planning_s > 0:
            # Robust plans take about a second each: say where the time before the bar went.
            console.print(f"feed-forward: {result.feedforward} (plans solved and chosen in "
                          f"{result.planning_s:.1f} s)")
        if result.feedforward_trade:
            console.print(f"  chosen for calm off the model: {result.feedforward_trade}")
        if result.deployed_steps is not None:
            what = ("the plan alone (the evaluation at step 0; no network correction)"
                    if result.deployed_plan_alone else
                    f"the network of the evaluation at {result.deployed_steps:,} steps")
            console.print(f"deployed (best_policy.json): {what}")
    if result.interrupted:
        console.print(f"resume with: feedvib train -o {run_dir} --resume")
        sys.exit(130)


def _train_on_axis(net_id: str, rig_path: Path | None, init: Path | None, run_dir: Path,
                   resume: bool, rounds: int, minutes: float | None, moves: int,
                   steps: int | None, seed: int, settings: dict, limit_rig: Path | None,
                   as_json: bool) -> None:
    from feedvib.cli.live import OnAxisProgress
    from feedvib.onaxis.options import resolve_on_axis_options
    from feedvib.onaxis.rounds import train_on_axis

    options = resolve_on_axis_options(net_id, rig_path, init, run_dir, resume=resume,
                                      rounds=rounds, minutes=minutes, moves=moves, steps=steps,
                                      seed=seed, settings=settings, limit_rig=limit_rig)
    try:
        result = train_on_axis(options, progress=None if as_json else OnAxisProgress())
    except KeyboardInterrupt:
        console.print(f"interrupted; the axis is stopped. Resume with: feedvib train --ads "
                      f"{net_id} --rig {rig_path} -o {run_dir} --resume")
        sys.exit(130)
    if as_json:
        emit_json(result.to_dict())
    else:
        last, best = result.rows[-1], result.best
        console.print(f"{len(result.rows)} stints, {last['axis_total_s'] / 60:.1f} axis min "
                      f"({result.stopped}): success {100 * last['success_rate']:.0f} %, median "
                      f"settling {last['settling_median_s']:.2f} s -> {result.policy}")
        if best is not None and best is not last:
            console.print(f"best on the axis: round {best['round']} (success "
                          f"{100 * best['success_rate']:.0f} %, median settling "
                          f"{best['settling_median_s']:.2f} s) -> {best['policy']}")
