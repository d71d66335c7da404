"""``feedvib eval`` end to end: a tiny trained policy, the report, ADS, and bad input."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from feedvib.cli import main
from feedvib.config import reference_rig, to_toml
from feedvib.evaluate.inference import LstmPolicy
from feedvib.evaluate.session import EvalOptions, run_eval
from feedvib.recording.reader import load_recording
from feedvib.rig.plc import VirtualPlc

PLC_RT_PRIORITY = 30
REF = reference_rig()
CFG = REF.replace(task=dataclasses.replace(REF.task, horizon_steps=50, max_move_mm=100.0))


@pytest.fixture(scope="module")
def policy_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny RecurrentPPO trained for a few hundred steps on the env: exercises the rl path."""
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.train.fast_recurrent import FastRecurrentPPO
    from feedvib.train.weights import save_policy_file

    run = tmp_path_factory.mktemp("runs") / "tiny"
    run.mkdir()
    env = FeedDriveVecEnv(CFG, n_envs=4, seed=0)
    model = FastRecurrentPPO("MlpLstmPolicy", env, n_steps=32, batch_size=64, n_epochs=1,
                             seed=0, device="cpu",
                             policy_kwargs={"lstm_hidden_size": 16, "net_arch": [16]})
    model.learn(128)
    model.save(run / "model.zip")
    # What `feedvib train` writes next to it, and the only file eval reads.
    save_policy_file(model, run / "model.zip", CFG, None)
    return run


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "short.toml"
    path.write_text(to_toml(CFG))
    return path


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(["eval", *args])
        raise SystemExit(0)
    out = capsys.readouterr()
    return int(exc.value.code or 0), out.out, out.err


def test_rl_keeps_its_lstm_state_within_a_move_and_resets_it_between_moves(
        policy_run: Path, tmp_path: Path) -> None:
    path = tmp_path / "rl.mcap"
    result = run_eval(EvalOptions(rig=CFG, methods=("rl",), policy=policy_run, n_moves=3,
                                  recording=path))
    assert len(result.nominal.records["rl"]) == 3
    policy = load_recording(path).policy
    obs = np.stack(policy["observation"].to_numpy()).astype(np.float32)
    logged = np.array([a[0] for a in policy["action"]])
    horizon = CFG.task.horizon_steps
    assert len(obs) == 3 * horizon
    # Stock SB3 predict, state carried step to step and reset at each move's first step,
    # gives the actions the fast path sent (the test's own zip: safe to unpickle).
    from sb3_contrib import RecurrentPPO

    model = RecurrentPPO.load(policy_run / "model.zip", device="cpu")
    state = None
    for k, o in enumerate(obs):
        action, state = model.predict(o[None], state=state,
                                      episode_start=np.array([k % horizon == 0]),
                                      deterministic=True)
        assert float(action[0, 0]) == pytest.approx(logged[k], abs=1e-5)
    # The critic's value is logged too.
    assert np.isfinite(policy["value"].to_numpy(dtype=float)).all()
    # Without the resets the actions would differ: the state matters.
    fast = LstmPolicy.load(policy_run)
    unreset = [fast.predict(o[None], episode_start=np.array([k == 0]))[0][0, 0]
               for k, o in enumerate(obs)]
    assert np.max(np.abs(np.array(unreset) - logged)) > 1e-4


def test_eval_sim_cli_writes_report_and_json(policy_run: Path, rig_file: Path,
                                             tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    report = tmp_path / "report"
    code, out, err = _run(capsys, "--sim", "--rig", str(rig_file), "--policy", str(policy_run),
                          "--methods", "rl,zvd,optimal", "--moves", "2", "--detune", "+0.2",
                          "--report", str(report), "--json")
    assert code == 0, err
    data = json.loads(out)
    assert [t["label"] for t in data["tables"]] == ["nominal", "+20%"]
    assert set(data["tables"][0]["methods"]) == {"rl", "zvd", "optimal"}
    assert data["tables"][0]["methods"]["optimal"]["success_rate"] == 1.0
    for name in ("report.md", "results.json", "moves.csv", "settling.png", "robustness.png",
                 "traces_rl.png", "traces_zvd.png", "traces_optimal.png", "eval.mcap"):
        assert (report / name).is_file(), name
    image = cv2.imread(str(report / "traces_optimal.png"))
    assert image is not None and image.shape[0] > 300
    md = (report / "report.md").read_text()
    assert "| optimal |" in md and "robustness.png" in md
    # The ratio column is named after what it divides by (the limit when the truth is known).
    for table in data["tables"]:
        assert table["reference"] in ("limit", "optimal")
        assert f"| method | ok | t50 s | t90 s | ×{table['reference']} |" in md
    # Every condition names its best classical method: the fastest settling ≥ 98 %.
    assert "policy vs best classical — nominal:" in md and "+20%:" in md
    for table in data["tables"]:
        rows = table["methods"]
        ok = {m: r["settling_median_s"] for m, r in rows.items()
              if m in ("zvd", "optimal") and r["success_rate"] >= 0.98}
        assert table["best_classical"]["best"] == (min(ok, key=ok.get) if ok else None)
    assert json.loads((report / "results.json").read_text())["n_moves"] == 2


@pytest.mark.realtime
def test_eval_over_ads_on_the_virtual_plc(rig_file: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    ads = dataclasses.replace(CFG.ads, deflection_source="MAIN.fDeflection")
    # A slack watchdog (the session's ADS timeout is half of it): a loaded test machine's
    # stall past the reference 100 ms would end the run as a lost link; the eval path is
    # under test here, not the watchdog.
    limits = dataclasses.replace(CFG.limits, watchdog_s=0.5)
    rig = tmp_path / "plc.toml"
    # The PLC task real time (SCHED_FIFO where allowed), as on a real PLC: on a busy machine
    # an in-process server at normal priority answers too late for a 20 ms step.
    with VirtualPlc(CFG.replace(ads=ads, limits=limits), port=0,
                    rt_priority=PLC_RT_PRIORITY) as plc:
        rig.write_text(to_toml(plc.client_config()))  # ads.ip: the port it bound
        code, out, err = _run(capsys, "--rig", str(rig), "--methods", "optimal",
                              "--moves", "2", "--json", "--recording",
                              str(tmp_path / "ads.mcap"))
        slip_cycles = plc.program.command_slip_cycles
    assert code == 0, err
    stats = json.loads(out)["tables"][0]["methods"]["optimal"]
    # Whether the open-loop optimum settles on a loaded machine depends on how evenly the
    # commands arrive (±ms of jitter per step); that it ran, on time, to the target does not.
    # (The no-missed-steps target at 50 Hz is benchmarks/bench_eval.py's, on a quiet machine;
    # the test machine runs other test suites at the same time.) A missed deadline keeps the
    # command in force one step longer, which can move the open-loop end point by up to
    # v_max · step; the bound grants exactly that per missed step. A command that takes over
    # off the step grid (its write arrived late, or the schedule was anchored anew) leaves the
    # previous one in force that many PLC cycles too long or short, off by at most 2 · v_max
    # per cycle; the bound grants that per cycle the PLC counted (none on a quiet machine,
    # where the bound is the plain 0.5 mm).
    assert stats["faults"] == 0 and stats["steps"] == 2 * 51
    per_missed_mm = CFG.limits.velocity_mm_s * CFG.timing.control_step_s
    per_slip_mm = 2.0 * CFG.limits.velocity_mm_s * CFG.timing.plc_cycle_s
    bound_mm = (0.5 + per_missed_mm * stats["missed_steps"] + per_slip_mm * slip_cycles)
    assert stats["final_error_abs_max_mm"] < bound_mm, (stats, slip_cycles)
    rec = load_recording(tmp_path / "ads.mcap")
    # Real time: the PLC's 1 ms cycle advances ~20 per control step.
    cycles = np.diff(rec.axis["plc_cycle"].to_numpy())
    assert 15 <= np.median(cycles) <= 25


@pytest.mark.parametrize(("args", "message"), [
    (["--sim", "--policy", "no/such/run"], "does not exist"),
    (["--sim", "--methods", "zvd,banana"], "unknown method 'banana'"),
    (["--sim", "--methods", "zvd", "--detune", "0.2,abc"], "'abc' is not a number"),
    (["--sim", "--methods", "zvd", "--detune", "1.5"], "within ±0.9"),
    (["--sim", "--methods", "rl,zvd"], "needs --policy"),
    (["--methods", "zvd"], "name the axis"),
    (["--ads", "1.2.3"], "not an AMS Net ID"),
    (["--ads", "127.0.0.1.1.1", "--methods", "zvd", "--detune", "0.1"], "simulated target"),
    (["--sim", "--methods", "zvd", "--surrogate", "missing.json"], "does not exist"),
    (["--ads", "127.0.0.1.1.1", "--methods", "zvd"], "--deflection-symbol MAIN.fDeflection"),
    (["--ads", "127.0.0.1.1.1", "--methods", "zvd", "--deflection-symbol", "no good"],
     "ads.deflection_source"),
])
def test_bad_input_exits_2_with_one_line(args: list[str], message: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err


def test_unreachable_plc_and_bad_policy_file_exit_2(tmp_path: Path, unserved_address: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    ads = dataclasses.replace(CFG.ads, ip=unserved_address, connect_timeout_s=0.3,
                              deflection_source="MAIN.fDeflection")
    rig = tmp_path / "away.toml"
    rig.write_text(to_toml(CFG.replace(ads=ads)))
    code, _, err = _run(capsys, "--rig", str(rig), "--methods", "zvd", "--moves", "1")
    assert code == 2 and "no ADS answer" in err and len(err.strip().splitlines()) == 1
    junk = tmp_path / "model.zip"
    junk.write_bytes(b"not a zip")
    code, _, err = _run(capsys, "--sim", "--policy", str(junk), "--methods", "rl")
    assert code == 2 and "--weights-only" in err and len(err.strip().splitlines()) == 1


def test_help_has_an_example(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "--help")
    assert code == 0 and "Examples:\n    feedvib eval " in out


@pytest.fixture(scope="module")
def residual_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A residual policy as `feedvib train` writes it, trained for a handful of steps: its
    correction is still ≈ 0, so it plays the plan."""
    from feedvib.train.config import TrainConfig
    from feedvib.train.ppo_lstm import train

    run = tmp_path_factory.mktemp("runs") / "residual"
    train(TrainConfig(run_dir=str(run), total_steps=200, n_envs=4, n_steps=50, batch_size=100,
                      n_epochs=1, lstm_hidden_size=16, net_arch=[16], eval_every_steps=200,
                      eval_episodes=4, checkpoint_every_steps=200, plot_moves=0,
                      feedforward_grid=4, feedforward_choice_moves=8),
          rig=CFG.replace(randomize=dataclasses.replace(CFG.randomize)), progress=False)
    return run


def test_a_residual_policy_plays_its_plan_in_eval(residual_run: Path, rig_file: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from feedvib.control.feedforward import FeedforwardPolicy
    from feedvib.evaluate.inference import load_deployed_policy
    from feedvib.task import make_observation

    policy = load_deployed_policy(residual_run)
    assert isinstance(policy, FeedforwardPolicy)
    # Its first action is the plan's first command plus the network's correction.
    distance = 60.0
    obs = make_observation(-distance, 0.0, np.zeros(5), 400.0, 0.6, 0.0)
    action, _ = policy.predict(obs[None], episode_start=np.array([True]))
    correction, _ = policy.inner.predict(policy.last_input, episode_start=np.array([True]))
    first = policy.planner.plan(distance).commands_mm_s[0] / CFG.limits.velocity_mm_s
    assert float(action[0, 0]) == pytest.approx(first + float(correction[0, 0]), abs=1e-6)
    code, out, err = _run(capsys, "--sim", "--rig", str(rig_file), "--policy",
                          str(residual_run), "--methods", "rl,optimal", "--moves", "3", "--json")
    assert code == 0, err
    rows = json.loads(out)["tables"][0]["methods"]
    assert rows["rl"]["n_moves"] == 3 and rows["rl"]["faults"] == 0


@pytest.mark.realtime
def test_a_residual_policy_over_ads(residual_run: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    """Plans solved ahead of the loop, corrections on time, every step over real ADS."""
    ads = dataclasses.replace(CFG.ads, deflection_source="MAIN.fDeflection")
    limits = dataclasses.replace(CFG.limits, watchdog_s=0.5)  # as above: the path is tested
    rig = tmp_path / "plc.toml"
    with VirtualPlc(CFG.replace(ads=ads, limits=limits), port=0,
                    rt_priority=PLC_RT_PRIORITY) as plc:
        rig.write_text(to_toml(plc.client_config()))
        code, out, err = _run(capsys, "--rig", str(rig), "--policy", str(residual_run),
                              "--methods", "rl", "--moves", "2", "--json")
    assert code == 0, err
    stats = json.loads(out)["tables"][0]["methods"]["rl"]
    assert stats["faults"] == 0 and stats["steps"] == 2 * 51
