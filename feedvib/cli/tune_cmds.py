"""``feedvib tune`` (Optuna search over the PPO-LSTM settings) and ``feedvib export-policy``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from feedvib.cli._common import console, emit_json, json_option, rig_option


def _print_trial(trial: Any) -> None:
    value = "-" if trial.value is None else f"{trial.value:.4g}"
    reason = trial.user_attrs.get("fail_reason")
    console.print(f"trial {trial.number}: {trial.state.name.lower()}, value {value}, "
                  f"success {trial.user_attrs.get('success_rate', float('nan')):.0%}"
                  + (f" ({reason})" if reason else ""))


@click.command()
@rig_option
@click.option("--surrogate", "surrogate_path", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="Fitted surrogate file to train on instead of the rig.")
@click.option("--trials", default=20, show_default=True, help="Trials this worker runs.")
@click.option("--steps-per-trial", default=50_000, show_default=True,
              help="Environment steps each trial trains for.")
@click.option("--storage", default=None, metavar="URL",
              help="Shared study storage: postgresql://user@host:port/db, sqlite:///f.db or a "
                   ".journal file (default: RUN/study.journal).")
@click.option("--study", "study_name", default=None,
              help="Study to create or join (default: the run folder's name).")
@click.option("--seed", default=0, show_default=True, help="Seed of trial 0 (trial k: seed+k).")
@click.option("--n-envs", default=None, type=int,
              help="Rigs simulated in parallel (default: feedvib train's).")
@click.option("--eval-every", "eval_every_steps", default=None, type=int,
              help="Steps between evaluations (default: a quarter of the budget).")
@click.option("--eval-episodes", default=32, show_default=True, help="Held-out moves per eval.")
@click.option("--metric", type=click.Choice(["success", "return"]), default="success",
              show_default=True, help="Objective: success rate or mean return.")
@click.option("--set", "settings", multiple=True, metavar="KEY=VALUE",
              help="A training setting every trial keeps (a TrainConfig field the study does "
                   "not tune), e.g. --set feedforward=robust.")
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True,
              help="Run folder for best_params.json, the plot, best_model.zip, best_policy.json.")
@json_option
def tune(rig_path: Path | None, surrogate_path: Path | None, trials: int, steps_per_trial: int,
         storage: str | None, study_name: str | None, seed: int, n_envs: int | None,
         eval_every_steps: int | None, eval_episodes: int, metric: str,
         settings: tuple[str, ...], out_dir: Path, as_json: bool) -> None:
    """Search PPO-LSTM hyperparameters with Optuna (TPE sampler, median pruner).

    Several workers (processes or machines) fill one study when given the same --storage
    URL and --study name.

    \b
    Examples:
      feedvib tune --trials 20 --steps-per-trial 50000 -o runs/tune
      feedvib tune --storage postgresql://optuna@db/optuna --study a -o runs/tune
      feedvib tune --set feedforward=robust --trials 10 -o runs/tune-robust
    """
    from feedvib.train.config import parse_settings
    from feedvib.train.tune import TuneConfig, run_study

    config = TuneConfig(out_dir=out_dir, n_trials=trials, steps_per_trial=steps_per_trial,
                        settings=parse_settings(settings), rig=rig_path, surrogate=surrogate_path, storage=storage,
                        study_name=study_name, seed=seed, n_envs=n_envs,
                        eval_every_steps=eval_every_steps, eval_episodes=eval_episodes,
                        metric=metric)
    result = run_study(config, on_trial=None if as_json else _print_trial)
    if as_json:
        emit_json(result.to_dict())
    else:
        console.print(f"study {result.study_name!r} ({result.storage}): {result.n_trials} trials, "
                      f"{result.n_complete} complete, {result.n_pruned} pruned; best trial "
                      f"{result.best_trial} value {result.best_value}; "
                      f"wrote {result.paths.get('best_params')}")


@click.command("export-policy")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("-o", "--out", "onnx_path", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="ONNX file to write.")
@click.option("--opset", default=17, show_default=True, help="ONNX opset.")
@click.option("--check-episodes", default=2, show_default=True,
              help="Feed-drive episodes to compare onnxruntime with the numpy policy over "
                   "(0: no check).")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Rig TOML of the check episodes (default: the rig the policy file records, "
                   "else the reference rig); with --distil, the plant the two policies are "
                   "compared on.")
@click.option("--weights-only", is_flag=True,
              help="Convert the run's SB3 model.zip/best_model.zip to the weights-only "
                   "policy.json/best_policy.json that eval and export read. Unpickles the "
                   "zips: only for run folders you trust.")
@click.option("--distil", is_flag=True,
              help="Export a frame-stacked MLP student instead, taught by DAgger to imitate the "
                   "LSTM on the policy's training env: only Gemm and an activation, for "
                   "TwinCAT's real-time runtime (TF3810); also written weights-only.")
@click.option("--frames", default=12, show_default=True,
              help="--distil: observations in the student's window (K).")
@click.option("--rounds", default=6, show_default=True, help="--distil: DAgger rounds.")
@click.option("--seed", default=0, show_default=True, help="--distil: random seed.")
@click.option("--moves", default=50, show_default=True,
              help="--distil: seeded moves on which student and teacher are compared (0: none).")
@click.option("--student-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="--distil: folder of the student's policy.json (default: the -o path "
                   "without .onnx); `feedvib eval --policy DIR` runs it.")
@json_option
def export_policy(run: Path, onnx_path: Path | None, opset: int, check_episodes: int,
                  rig_path: Path | None, weights_only: bool, distil: bool, frames: int,
                  rounds: int, seed: int, moves: int, student_dir: Path | None,
                  as_json: bool) -> None:
    """Export a trained LSTM policy to ONNX: (obs, h, c, episode_start) -> (action, h, c).

    RUN is a run folder (best_policy.json or policy.json inside) or a policy.json. Old run
    folders hold only SB3 zips: convert them first with --weights-only (which may be given
    together with -o). With --distil the ONNX file is a feed-forward student instead:
    obs_stack (1, K x obs) -> action, the last K observations oldest first.

    \b
    Example:
      feedvib export-policy runs/ppo-lstm -o policy.onnx
      feedvib export-policy runs/ppo-lstm --distil --frames 12 -o student.onnx
    """
    from feedvib.errors import ConfigError

    if onnx_path is None and not weights_only:
        raise ConfigError("give -o FILE.onnx to export, or --weights-only to convert the run's "
                          "SB3 zips to policy.json")
    if distil:
        if onnx_path is None:
            raise ConfigError("--distil needs -o FILE.onnx for the student")
        _distil(run, onnx_path, student_dir, frames, rounds, seed, moves, opset, weights_only,
                rig_path, as_json)
        return
    converted: list[Path] = []
    if weights_only:
        from feedvib.train.weights import convert_run

        converted = convert_run(run)
    if onnx_path is None:
        if as_json:
            emit_json({"policy_paths": [str(p) for p in converted]})
        else:
            console.print("wrote " + ", ".join(str(p) for p in converted))
        return
    from feedvib.train.export import export_policy as export

    if converted and run.is_file():  # a converted .zip: export the file written next to it
        run = converted[0]
    result = export(run, onnx_path, opset=opset, check_episodes=check_episodes, config=rig_path)
    if as_json:
        emit_json({**result.to_dict(), "converted": [str(p) for p in converted]})
    else:
        console.print(f"wrote {result.onnx_path} from {result.policy_path} (opset {result.opset},"
                      f" LSTM {result.lstm_layers}×{result.lstm_hidden}); max |onnx − numpy| "
                      f"{result.max_abs_diff:.2g} over {result.checked_steps} steps")


def _distil(run: Path, onnx_path: Path, student_dir: Path | None, frames: int, rounds: int,
            seed: int, moves: int, opset: int, weights_only: bool, rig_path: Path | None,
            as_json: bool) -> None:
    """``export-policy --distil``: the student, its checks and its comparison."""
    from feedvib.train.distil import DistilConfig, distil_policy

    config = DistilConfig(frames=frames, rounds=rounds, seed=seed).validate()
    if weights_only:
        from feedvib.train.weights import convert_run

        converted = convert_run(run)
        if run.is_file() and converted:
            run = converted[0]

    def show(report: dict[str, Any]) -> None:
        console.print(f"round {report['round']}/{report['rounds']}: teacher share "
                      f"{report['beta']:.2f}, {report['samples']:,} labels, loss "
                      f"{report['loss']:.3g}")

    result = distil_policy(run, onnx_path, student_dir=student_dir, config=config,
                           n_moves=moves, opset=opset, progress=None if as_json else show,
                           truth=rig_path)
    if as_json:
        emit_json(result.to_dict())
        return
    console.print(f"wrote {result.onnx_path} ({', '.join(result.onnx_ops)}; K = "
                  f"{result.frames}) and {result.student_path} from {result.teacher_path}; "
                  f"max |onnx − torch| {result.max_abs_diff:.2g} over {result.checked_steps} "
                  "steps")
    if result.n_moves:
        for name in ("teacher", "student"):
            row = getattr(result, name)
            console.print(f"{name}: {row['success_rate']:.0%} settled of {result.n_moves} "
                          f"moves, median settling {row['settling_median_s']:.3g} s")
