"""``train(config)`` and ``feedvib train`` on the real feed-drive env, with tiny budgets.

Learning quality is benchmarked in ``benchmarks/bench_learning.py``; these tests check that
a run produces everything it promises, resumes, survives Ctrl-C, and rejects bad input.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from feedvib.cli import main
from feedvib.config import RandomizeParams, reference_rig
from feedvib.control.feedforward import feedforward_observation_size
from feedvib.errors import InputError
from feedvib.evaluate.inference import LstmPolicy
from feedvib.policy_file import find_policy_file, read_policy_file
from feedvib.train.callbacks import latest_checkpoint, read_csv
from feedvib.train.config import TrainConfig, load_train_config
from feedvib.train.ppo_lstm import train, train_from_options

TINY = dict(n_envs=4, n_steps=150, batch_size=300, n_epochs=1, lstm_hidden_size=16,
            net_arch=[16], eval_every_steps=600, eval_episodes=6, checkpoint_every_steps=600,
            plot_moves=1, feedforward_grid=8, feedforward_choice_moves=8)


def _png(path: Path) -> bool:
    return path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_folder_holds_everything_and_resume_extends_it(tmp_path: Path) -> None:
    from feedvib.train.fast_recurrent import FastRecurrentPPO

    run = tmp_path / "run"
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    config = TrainConfig(run_dir=str(run), total_steps=1200, seed=3, **TINY)
    events: list[dict] = []
    result = train(config, rig=rig, progress=events.append)
    assert result.steps == 1200 and not result.interrupted
    for name in ("config.json", "model.zip", "best_model.zip", "eval.csv", "training.csv",
                 "policy.json", "policy.safetensors", "best_policy.json",
                 "best_policy.safetensors"):
        assert (run / name).exists(), name
    assert result.policy_path == run / "policy.json"
    assert _png(run / "training.png") and _png(run / "eval_traces.png")
    assert list((run / "tb").rglob("events.out.tfevents.*"))
    assert latest_checkpoint(run).name == "step_0000001200.zip"
    saved = json.loads((run / "config.json").read_text())
    assert saved["rig"]["randomize"]["freq_hz"] == [8.0, 16.0]
    # feedforward=auto (the default) is resolved and kept: the plan, the settle gains.
    loaded = load_train_config(run / "config.json")
    assert loaded.feedforward in ("optimal", "robust")
    assert loaded == dataclasses.replace(config, feedforward=loaded.feedforward,
                                         settle_damping=loaded.settle_damping,
                                         settle_bandwidth_per_s=loaded.settle_bandwidth_per_s,
                                         settle_lead=loaded.settle_lead)
    choice = json.loads((run / "feedforward_choice.json").read_text())
    assert choice["chosen"] == result.feedforward
    assert result.feedforward.startswith(loaded.feedforward)
    assert (loaded.settle_damping > 0) == ("settle" in result.feedforward)
    assert len(choice["candidates"]) >= 9
    evals = read_csv(run / "eval.csv")
    # A residual policy (the default) is also judged at step 0: its plan alone.
    np.testing.assert_array_equal(evals["steps"], [0, 600, 1200])
    assert np.all((evals["success_rate"] >= 0) & (evals["success_rate"] <= 1))
    assert result.success_rate == evals["success_rate"][-1]
    # The progress hook (what the CLI's bar draws): start at 0 (with the step-0 judgement),
    # steps in between, end at the run's last step with the last evaluation's numbers (the
    # ones eval.csv holds).
    assert [e["event"] for e in events[:1] + events[-1:]] == ["start", "end"]
    assert events[0]["steps"] == 0 and events[0]["success_rate"] == evals["success_rate"][0]
    steps = [e["steps"] for e in events]
    assert steps == sorted(steps) and all(e["total_steps"] == 1200 for e in events)
    assert any(0 < e["steps"] < 1200 for e in events if e["event"] == "step")
    assert events[-1]["steps"] == 1200 and events[-1]["steps_per_s"] > 0
    assert events[-1]["success_rate"] == evals["success_rate"][-1]
    assert events[-1]["mean_settling_s"] == pytest.approx(evals["mean_settling_s"][-1],
                                                          rel=1e-12, nan_ok=True)
    stats = read_csv(run / "training.csv")
    assert stats["steps"][-1] == 1200
    # Every episode lasts the horizon; returns count the steps outside the goal.
    assert np.all((stats["episode_reward"] <= 0) & (stats["episode_reward"] >= -150))
    assert np.all(stats["mean_abs_command_mm_s"] <= 400.0)

    model = FastRecurrentPPO.load(run / "model.zip", device="cpu")
    action, state = model.predict(np.zeros((2, feedforward_observation_size(reference_rig())),
                                           np.float32), deterministic=True)
    assert action.shape == (2, 1) and state[0].shape == (1, 2, 16)
    # The weights-only file of the final model acts like it (float32 paths: atol 1e-5) and
    # records the rig and the settings of the run.
    policy = read_policy_file(run / "policy.json")
    assert policy.meta["train"] == loaded.to_dict() and policy.meta["rig"] == saved["rig"]
    assert policy.meta["source"]["num_timesteps"] == 1200
    fast = LstmPolicy(policy)
    rng = np.random.default_rng(0)
    observations = rng.uniform(-1, 1, (20, feedforward_observation_size(reference_rig())))
    observations = observations.astype(np.float32)  # the network's input: task + plan
    state = None
    for k, obs in enumerate(observations):
        start = np.array([k == 0])
        expected, state = model.predict(obs[None], state=state, episode_start=start,
                                        deterministic=True)
        np.testing.assert_allclose(fast.predict(obs[None], episode_start=start)[0], expected,
                                   rtol=0, atol=1e-5)

    # Resume with more steps: continues from the checkpoint, appends to eval.csv; a run
    # folder from before the weights-only format gets its best model's file on the way.
    (run / "best_policy.json").unlink()
    more = train_from_options(run, steps=1800, resume=True, progress=False)
    assert read_policy_file(run / "best_policy.json").meta["source"]["model_file"] == \
        "best_model.zip"
    assert more.steps == 1800
    assert read_csv(run / "eval.csv")["steps"].tolist() == [0, 600, 1200, 1800]
    assert load_train_config(run / "config.json").total_steps == 1200  # the record stays


def test_same_seed_same_run(tmp_path: Path) -> None:
    first = [TrainConfig(run_dir=str(tmp_path / f"r{i}"), total_steps=600, seed=5,
                         **{**TINY, "plot_moves": 0}) for i in range(2)]
    results = [train(c, progress=False) for c in first]
    from feedvib.train.fast_recurrent import FastRecurrentPPO

    params = [FastRecurrentPPO.load(Path(r.run_dir) / "model.zip").policy.state_dict()
              for r in results]
    for key in params[0]:
        assert np.array_equal(params[0][key].numpy(), params[1][key].numpy()), key


@pytest.mark.parametrize("algo", ["ppo", "sac", "ddpg"])
def test_frame_stacked_baselines_train(tmp_path: Path, algo: str) -> None:
    config = TrainConfig(run_dir=str(tmp_path / algo), algo=algo, total_steps=600,
                         learning_starts=150, buffer_size=2000, frame_stack=4,
                         **{**TINY, "eval_every_steps": 600})
    result = train(config, progress=False)
    assert result.steps >= 600 and _png(tmp_path / algo / "eval_traces.png")
    assert read_csv(tmp_path / algo / "eval.csv")["steps"].tolist() == [result.steps]
    # Not deployable: no weights-only file, and eval says why.
    assert result.policy_path is None and not (tmp_path / algo / "policy.json").exists()
    with pytest.raises(InputError, match="does not deploy"):
        find_policy_file(tmp_path / algo)


def test_ctrl_c_saves_a_resumable_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "feedvib.cli", "train", "-o", str(run), "--steps", "10000000",
         "--n-envs", "4", "--set", "feedforward_grid=8", "--set", "feedforward_choice_moves=8"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 90
        # training.csv appears after the first 150×4 steps: training is under way.
        while not (run / "training.csv").exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "training did not start"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "--resume" in stderr
    checkpoint = latest_checkpoint(run)
    assert checkpoint is not None
    steps = int(checkpoint.stem.split("_")[1])
    assert steps >= 600
    assert not (run / "model.zip").exists()
    resumed = train_from_options(run, steps=steps + 600, resume=True, progress=False)
    assert resumed.steps == steps + 600 and (run / "model.zip").exists()


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    with pytest.raises(SystemExit) as exc:
        main(["train", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def test_bad_input_exits_2_with_one_line(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "run")
    assert "does not exist" in _cli(capsys, "--surrogate", str(tmp_path / "none.json"),
                                    "-o", out)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert "not JSON" in _cli(capsys, "--surrogate", str(bad), "-o", out)
    wrong = tmp_path / "wrong.json"
    wrong.write_text('{"kind": "something else"}')
    _cli(capsys, "--surrogate", str(wrong), "-o", out)
    assert "--steps" in _cli(capsys, "--steps", "0", "-o", out)
    assert "--n-envs" in _cli(capsys, "--n-envs", "0", "-o", out)
    assert "config.json" in _cli(capsys, "--resume", "-o", out)
    rig = tmp_path / "rig.toml"
    rig.write_text("[axis]\ntau_v_s = -1.0\n")
    assert "tau_v_s" in _cli(capsys, "--rig", str(rig), "-o", out)
    assert "gamma must be a number" in _cli(capsys, "--set", "gamma=abc", "-o", out)
    assert "settle_adapt must be true or false, got 'yes'" in _cli(
        capsys, "--set", "settle_adapt=yes", "-o", out)
    assert "unknown training setting 'lr'" in _cli(capsys, "--set", "lr=0.1", "-o", out)
    assert "KEY=VALUE" in _cli(capsys, "--set", "gamma", "-o", out)
    assert "mode_freq_margin" in _cli(capsys, "--set", "mode_freq_margin=2", "-o", out)
    assert not (tmp_path / "run").exists()


def test_existing_run_is_not_overwritten(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": TrainConfig().to_dict(),
                                                 "rig": reference_rig().to_dict()}))
    assert "--resume" in _cli(capsys, "-o", str(run), "--steps", "100")
    # Resuming a run without checkpoints says so.
    assert "checkpoint" in _cli(capsys, "-o", str(run), "--resume")


def test_cli_settings_reach_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--set`` fields land in config.json; the frequency margin widens the trained rig."""
    run = tmp_path / "run"
    sets = [f"{k}={json.dumps(v)}" for k, v in {**TINY, "plot_moves": 0,
                                                   "mode_freq_margin": 0.3,
                                                   "shaping_fade_start_steps": 300}.items()]
    main(["train", "-o", str(run), "--steps", "600", "--json",
          *[arg for item in sets for arg in ("--set", item)]])
    printed = json.loads(capsys.readouterr().out)
    assert printed["steps"] == 600
    # The deployed evaluation is the one best_returns.json keeps.
    kept = json.loads((run / "best_returns.json").read_text())
    assert printed["deployed_steps"] == kept["steps"]
    assert len(kept["returns"]) == TINY["eval_episodes"]
    assert printed["deployed_plan_alone"] == (kept["steps"] == 0)
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["mode_freq_margin"] == 0.3 and saved["train"]["lstm_hidden_size"] == 16
    np.testing.assert_allclose(saved["rig"]["randomize"]["freq_hz"], [8.4, 15.6])


def test_trains_on_a_surrogate_with_its_uncertainty(tmp_path: Path) -> None:
    from feedvib.surrogate.model import Surrogate

    path = Surrogate.from_rig(reference_rig(), rel_halfwidth=0.2).save(tmp_path / "s.json")
    run = tmp_path / "run"
    result = train(TrainConfig(run_dir=str(run), surrogate_path=str(path), total_steps=600,
                               **{**TINY, "plot_moves": 0}), progress=False)
    assert result.steps == 600 and (run / "model.zip").exists()
    rig = json.loads((run / "config.json").read_text())["rig"]
    # Domain randomisation over the surrogate's 95 % intervals: 12 Hz ± 20 %.
    np.testing.assert_allclose(rig["randomize"]["mode_freq_hz"], [[9.6, 14.4]])


def test_plan_rig_plans_on_the_model_while_the_episodes_run_on_another_plant(
        tmp_path: Path) -> None:
    """Learning on an axis: the episodes run on its plant (here 20 % softer), the plan is the
    model's. The step-0 evaluation (a zero correction: the plan alone) equals the model's plan
    played on the axis's plant by the evaluation's own code path, and differs from the plan
    solved on the axis itself; the weights-only file records the model it plans on."""
    import dataclasses

    from feedvib.control.feedforward import FeedforwardPolicy, distance_grid_mm, planner_for
    from feedvib.errors import ConfigError
    from feedvib.train.evaluation import evaluate_policy_batch

    model_rig = reference_rig()
    axis = model_rig.replace(modes=(dataclasses.replace(model_rig.modes[0], freq_hz=9.6),))
    settings = {**TINY, "plot_moves": 0, "feedforward": "optimal", "mode_freq_margin": 0.0,
                "nominal_share": 1.0, "eval_episodes": 8}

    class NoCorrection:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros((len(obs), 1), np.float32), state

    step0 = {}
    for name, plan_rig in (("model", model_rig), ("axis", None)):
        run = tmp_path / name
        config = TrainConfig(run_dir=str(run), total_steps=600, seed=1, **settings)
        train(config, rig=axis, progress=False, plan_rig=plan_rig)
        step0[name] = read_csv(run / "eval.csv")["mean_return"][0]
    # Training and its evaluations run with the axis's command delay (command_lead).
    lead = axis.timing.command_lead_cycles
    assert lead > 0
    planner = planner_for(model_rig, config.to_dict(),
                          distance_grid_mm(model_rig, config.feedforward_grid))
    expected = evaluate_policy_batch(
        FeedforwardPolicy(NoCorrection(), planner.with_command_lead(lead), 8), axis, 8,
        config.eval_seed, distance_grid_mm=planner.grid_mm, nominal_share=1.0,
        command_lead_cycles=lead)
    assert step0["model"] == pytest.approx(expected.mean_return, abs=1e-9)
    assert step0["model"] != pytest.approx(step0["axis"], abs=0.5)
    recorded = read_policy_file(tmp_path / "model" / "best_policy.json").meta["rig"]
    assert recorded["modes"][0]["freq_hz"] == pytest.approx(12.0)
    with pytest.raises(ConfigError, match="plan_rig"):
        train(config, resume=True, plan_rig=model_rig)


def test_help_names_the_defaults_that_apply(capsys: pytest.CaptureFixture[str]) -> None:
    """The help's bracketed defaults are the settings' own (it once said 300000 steps
    while a run trained 600000)."""
    from feedvib.onaxis.options import OnAxisOptions

    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
        raise SystemExit(0)  # main returns where the help ends without an exit
    assert not exc.value.code
    text = " ".join(capsys.readouterr().out.split())
    defaults = TrainConfig()
    assert f"[{defaults.total_steps};" in text
    assert f"per round, {OnAxisOptions.steps_per_round}]" in text
    assert f"[{defaults.n_envs}]" in text


def test_the_summary_says_which_evaluation_is_deployed(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    """The summary names the evaluation ``best_policy.json`` is from: a residual run's step-0
    evaluation is the plan alone when its correction starts at exactly 0, and a network when
    it starts from a random head (``zero_init_correction=false``)."""
    for zero in (True, False):
        run = tmp_path / f"zero-{zero}"
        sets = {**TINY, "plot_moves": 0, "feedforward": "optimal",
                "zero_init_correction": zero, "best_gain_z": 1e6}
        main(["train", "-o", str(run), "--steps", "600",
              *[arg for k, v in sets.items() for arg in ("--set", f"{k}={json.dumps(v)}")]])
        printed = capsys.readouterr()
        steps = json.loads((run / "best_returns.json").read_text())["steps"]
        expected = ("the plan alone" if zero and steps == 0
                    else f"the network of the evaluation at {steps:,} steps")
        assert f"deployed (best_policy.json): {expected}" in printed.out + printed.err
