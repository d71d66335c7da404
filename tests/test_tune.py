"""``feedvib tune`` with its embedded journal storage: real (tiny) training runs per trial.

The shared PostgreSQL study with two worker processes is in ``test_tune_postgres.py``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.image
import optuna
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from optuna.storages.journal import JournalFileBackend, JournalStorage

from feedvib.cli import main
from feedvib.train.config import TrainConfig
from feedvib.train.search_space import NET_ARCHS, TUNED_SETTINGS, sample_hyperparameters

#: The feed-forward choice on 8 distances and 8 moves (not 32 and 64) for every trial.
SMALL_CHOICE = ["--set", "feedforward_grid=8", "--set", "feedforward_choice_moves=8"]
#: Tiny trials: 8 rigs, one evaluation per 600 steps on 8 held-out moves.
TINY = ["--steps-per-trial", "1200", "--n-envs", "8", "--eval-every", "600",
        "--eval-episodes", "8", *SMALL_CHOICE]


def _journal(path: Path) -> JournalStorage:
    return JournalStorage(JournalFileBackend(str(path)))


def test_local_study_outputs_and_resume(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    run = tmp_path / "tune-a"
    main(["tune", "--trials", "2", *TINY, "--metric", "return", "-o", str(run), "--json"])
    first = json.loads(capsys.readouterr().out)
    assert first["study_name"] == "tune-a" and first["n_trials"] == 2
    assert first["n_complete"] + first["n_pruned"] == 2

    # The journal in the run folder is a real Optuna storage holding those trials.
    study = optuna.load_study(study_name="tune-a", storage=_journal(run / "study.journal"))
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert first["best_value"] == max(t.value for t in complete)
    best = max(complete, key=lambda t: t.value)
    assert first["best_params"] == best.params
    # The settings reproduce the trial as a TrainConfig, and its run folder is a training run.
    best_config = TrainConfig(**first["best_train_config"]).validate()
    # --set reaches every trial and is part of the settings that reproduce it.
    assert (best_config.feedforward_grid, best_config.feedforward_choice_moves) == (8, 8)
    assert (Path(first["best_run_dir"]) / "config.json").is_file()

    saved = json.loads((run / "best_params.json").read_text())
    assert saved["best_params"] == first["best_params"]
    image = matplotlib.image.imread(run / "optimization_history.png")
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert len((run / "trials.csv").read_text().strip().splitlines()) == 1 + 2

    # The same command again joins the study (load_if_exists) and adds a trial.
    main(["tune", "--trials", "1", *TINY, "--metric", "return", "-o", str(run), "--json"])
    second = json.loads(capsys.readouterr().out)
    assert second["n_trials"] == 3
    numbers = [t.number for t in optuna.load_study(
        study_name="tune-a", storage=_journal(run / "study.journal")).trials]
    assert numbers == [0, 1, 2]

    # The tuning folder is a run folder for export-policy (best_policy.json).
    main(["export-policy", str(run), "-o", str(tmp_path / "p.onnx"), "--check-episodes", "1",
          "--json"])
    exported = json.loads(capsys.readouterr().out)
    assert exported["policy_path"].endswith("best_policy.json")
    assert exported["max_abs_diff"] <= 1e-5
    # So is each trial's folder (policy.json, naming the rig of the check).
    main(["export-policy", first["best_run_dir"], "-o", str(tmp_path / "t.onnx"),
          "--check-episodes", "1", "--json"])
    exported = json.loads(capsys.readouterr().out)
    assert exported["policy_path"].endswith("/policy.json") and exported["checked_steps"] == 150


def test_median_pruner_stops_a_trial_below_earlier_ones(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    run = tmp_path / "tune-p"
    run.mkdir()
    # Three earlier trials whose moves held the goal from the first step at every evaluation
    # (mean return 0, more than any real move reaches): a new trial is below their median
    # and must be pruned at its first evaluation. (A success rate would not do: the default
    # residual policy starts at the optimal move and may settle every move at once.)
    study = optuna.create_study(study_name="tune-p", direction="maximize",
                                storage=_journal(run / "study.journal"))
    study.set_user_attr("metric", "return")
    for _ in range(3):
        study.add_trial(optuna.trial.create_trial(
            value=0.0, intermediate_values={600: 0.0, 1200: 0.0, 1800: 0.0, 2400: 0.0}))
    main(["tune", "--trials", "1", "--steps-per-trial", "2400", "--n-envs", "8",
          "--eval-every", "600", "--eval-episodes", "8", *SMALL_CHOICE, "--metric", "return",
          "-o", str(run), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["n_pruned"] == 1
    trial = optuna.load_study(study_name="tune-p",
                              storage=_journal(run / "study.journal")).trials[-1]
    assert trial.state == optuna.trial.TrialState.PRUNED
    # Pruned at its first evaluation: training stopped early, far short of the budget.
    assert trial.user_attrs["steps"] < 2400
    assert list(trial.intermediate_values) == [trial.user_attrs["steps"]]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_envs=st.integers(1, 64))
def test_sampled_settings_are_valid_train_configs(seed: int, n_envs: int) -> None:
    study = optuna.create_study(direction="maximize",
                                sampler=optuna.samplers.RandomSampler(seed=seed))
    trial = study.ask()
    settings_ = sample_hyperparameters(trial, n_envs)
    assert set(settings_) == TUNED_SETTINGS  # what --set refuses is what the study samples
    config = TrainConfig(n_envs=n_envs, **settings_).validate()
    assert config.batch_size <= config.n_steps * n_envs
    assert config.net_arch == NET_ARCHS[trial.params["net_arch"]]
    assert 3e-5 <= config.learning_rate <= 3e-3


def test_bad_input_exits_2_with_one_line(tmp_path: Path, cli_error_line) -> None:
    out = ["-o", str(tmp_path / "t")]
    assert "--trials" in cli_error_line(["tune", "--trials", "0", *out])
    assert "--steps-per-trial" in cli_error_line(["tune", "--steps-per-trial", "0", *out])
    assert "not a file" in cli_error_line(["tune", "--rig", str(tmp_path / "no.toml"),
                                                *out])
    assert "neither a database URL" in cli_error_line(["tune", "--storage", "nonsense",
                                                            *out])
    assert "unsupported database" in cli_error_line(["tune", "--storage",
                                                          "redis://localhost/0", *out])
    assert "the study tunes it" in cli_error_line(["tune", "--set", "gamma=0.9", *out])
    assert "--steps-per-trial" in cli_error_line(["tune", "--set", "total_steps=9", *out])
    assert "unknown training setting 'banana'" in cli_error_line(["tune", "--set", "banana=1",
                                                                  *out])
    assert "must be a number" in cli_error_line(["tune", "--set", "feedforward_grid=x", *out])
    # Nothing listens on port 1 of the loopback: the connection is refused at once.
    err = cli_error_line(["tune", "--storage",
                               "postgresql://feedvib:secret@127.0.0.1:1/optuna", *out])
    assert "cannot reach the study storage" in err
    assert "secret" not in err  # the password is not printed


def test_ctrl_c_ends_the_worker_cleanly_with_outputs(tmp_path: Path) -> None:
    run = tmp_path / "tune-i"
    argv = [sys.executable, "-m", "feedvib.cli", "tune", "--trials", "3",
            "--steps-per-trial", "200000", "--n-envs", "8", *SMALL_CHOICE, "-o", str(run)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        running = False
        while not running and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
            if (run / "study.journal").is_file():
                try:
                    study = optuna.load_study(study_name="tune-i",
                                              storage=_journal(run / "study.journal"))
                except KeyError:
                    continue  # the journal exists, the worker has not recorded the study yet
                running = any(t.state == optuna.trial.TrialState.RUNNING for t in study.trials)
        assert running, "the worker never started a trial"
        time.sleep(1.0)  # inside model.learn
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert "Traceback" not in err and err.strip().endswith("aborted"), err
    saved = json.loads((run / "best_params.json").read_text())
    assert saved["interrupted"] is True and saved["n_failed"] == 1
    trial = optuna.load_study(study_name="tune-i", storage=_journal(run / "study.journal")
                              ).trials[0]
    assert trial.user_attrs["fail_reason"] == "interrupted (Ctrl-C)"
