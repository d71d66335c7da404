"""``feedvib train``: train a policy on a rig file or a fitted surrogate."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from feedvib.cli._common import console, emit_json, json_option, rig_option
from feedvib.train.config import ALGOS


@click.command("train")
@rig_option
@click.option("--surrogate", "surrogate_path", type=click.Path(path_type=Path), default=None,
              help="Surrogate file from `feedvib fit` (its uncertainty is randomised over).")
@click.option("--steps", type=int, default=None, help="Env steps to train for [300000].")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("-o", "--output", "run_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="Run folder (models, checkpoints, eval.csv, tb/, plots).")
@click.option("--resume", is_flag=True, help="Continue the run in -o from its last checkpoint.")
@click.option("--algo", type=click.Choice(ALGOS), default="ppo-lstm", show_default=True,
              help="ppo-lstm (recurrent) or a frame-stacked SB3 baseline.")
@click.option("--n-envs", type=int, default=None, help="Rigs simulated in parallel [32].")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
              help="Any other training setting (a TrainConfig field), e.g. --set gamma=0.99.")
@json_option
def train(rig_path: Path | None, surrogate_path: Path | None, steps: int | None, seed: int,
          run_dir: Path, resume: bool, algo: str, n_envs: int | None,
          settings: tuple[str, ...], as_json: bool) -> None:
    """Train a PPO-LSTM policy (or a baseline) for vibration-free moves.

    \b
    Example:
      feedvib train --rig rigs/my-axis.toml --steps 300000 -o runs/my-axis
    """
    from feedvib.cli.live import RichProgress
    from feedvib.train.config import parse_settings
    from feedvib.train.ppo_lstm import train_from_options

    result = train_from_options(run_dir, rig_path=rig_path, surrogate_path=surrogate_path,
                                steps=steps, seed=seed, resume=resume, algo=algo,
                                n_envs=n_envs, progress=None if as_json else RichProgress(),
                                settings=parse_settings(settings))
    if as_json:
        emit_json(result.to_dict())
    else:
        console.print(f"{'interrupted' if result.interrupted else 'trained'} {result.steps} "
                      f"steps ({result.steps_per_s:.0f} steps/s): success "
                      f"{100 * result.success_rate:.1f} %, mean settling "
                      f"{result.mean_settling_s:.2f} s -> "
                      f"{result.policy_path or result.model_path}")
    if result.interrupted:
        console.print(f"resume with: feedvib train -o {run_dir} --resume")
        sys.exit(130)
