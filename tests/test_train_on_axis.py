"""``feedvib train --ads``: rounds of record → fit → train, and what faults leave behind.

The loop itself (refit, training from the previous policy, resume) runs on a simulated axis,
as fast as the CPU allows; the faults — Ctrl-C, a PLC whose ADS server dies, a stalled link —
on the virtual PLC over real ADS on loopback (free ports), in real time. Each must leave the
axis stopped, the recording readable and the run resumable.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from feedvib.cli import main
from feedvib.config import reference_rig, to_toml
from feedvib.errors import DeviceError, InputError
from feedvib.evaluate.inference import LstmPolicy
from feedvib.onaxis.options import ROUND_SETTINGS, OnAxisOptions
from feedvib.onaxis.rounds import read_rounds, train_on_axis
from feedvib.policy_file import read_policy_file
from feedvib.recording.reader import load_recording
from feedvib.rig.plc import VirtualPlc

REF = reference_rig()
CFG = REF.replace(task=dataclasses.replace(REF.task, horizon_steps=60, max_move_mm=120.0))
# Tiny training rounds: the loop is under test here, not what it learns.
TINY = dict(n_envs=4, n_steps=32, batch_size=64, n_epochs=1, eval_every_steps=10_000,
            eval_episodes=4, plot_moves=0, checkpoint_every_steps=100_000)
PLC_RT_PRIORITY = 30


def _tiny_model(hidden: int = 16, seed: int = 0) -> object:
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.train.fast_recurrent import FastRecurrentPPO

    env = FeedDriveVecEnv(CFG, n_envs=4, seed=0)
    model = FastRecurrentPPO("MlpLstmPolicy", env, n_steps=32, batch_size=64, n_epochs=1,
                             seed=seed, device="cpu",
                             policy_kwargs={"lstm_hidden_size": hidden, "net_arch": [hidden]})
    model.learn(128)
    return model


@pytest.fixture(scope="module")
def init_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny policy that commands the axis alone, as its weights-only file only."""
    from feedvib.train.weights import save_policy_file

    run = tmp_path_factory.mktemp("runs") / "init"
    run.mkdir()
    model = _tiny_model()
    save_policy_file(model, run / "model.zip", CFG, None)
    (run / "model.zip").unlink(missing_ok=True)  # nothing to unpickle: the file is all
    return run


def test_init_loads_the_weights_only_file_into_a_fresh_network(init_run: Path) -> None:
    from feedvib.train.weights import load_policy_weights

    source = read_policy_file(init_run / "policy.json")
    model = _tiny_model(seed=1)  # another seed's training: other weights until loaded
    obs = np.random.default_rng(0).uniform(-1, 1, (40, 9)).astype(np.float32)

    def actions(policy: object) -> np.ndarray:
        state, out = None, []
        for k, o in enumerate(obs):
            a, state = policy.predict(o[None], state=state, episode_start=np.array([k == 0]),
                                      deterministic=True)
            out.append(float(np.asarray(a).reshape(-1)[0]))
        return np.array(out)

    reference = actions(LstmPolicy(source))
    model.policy.log_std.data.fill_(0.3)
    with_other = actions(model)
    load_policy_weights(model.policy, source)
    # numpy (LstmPolicy) against torch (SB3) over a 40-step sequence: float32 rounding only.
    np.testing.assert_allclose(actions(model), reference, rtol=0, atol=1e-5)
    assert np.max(np.abs(with_other - reference)) > 1e-3  # the load changed something
    np.testing.assert_allclose(model.policy.log_std.detach().numpy(), source.meta["log_std"],
                               rtol=0, atol=1e-7)
    with pytest.raises(InputError, match="another architecture"):
        load_policy_weights(_tiny_model(hidden=8).policy, source)


def test_train_init_from_the_cli_starts_at_the_runs_weights(init_run: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    # A learning rate of 1e-12 leaves the weights where they started: at the init's, not at a
    # fresh network's (which differ by ~0.1).
    args = ["train", "--init", str(init_run), "--steps", "128", "-o", str(tmp_path / "run"),
            "--set", "learning_rate=1e-12"]
    for key, value in TINY.items():
        args += ["--set", f"{key}={value}"]
    with pytest.raises(SystemExit) as exc:
        main(args)
        raise SystemExit(0)
    assert exc.value.code in (0, None), capsys.readouterr().err
    start = read_policy_file(init_run / "policy.json")
    end = read_policy_file(tmp_path / "run" / "policy.json")
    assert end.meta["train"]["feedforward"] == "none"  # the init's kind, not the default
    assert set(end.tensors) == set(start.tensors)
    for name, tensor in start.tensors.items():
        np.testing.assert_allclose(end.tensors[name], tensor, rtol=0, atol=1e-6, err_msg=name)


def _options(init: Path, output: Path, rig=CFG, **kw) -> OnAxisOptions:
    base = dict(rig=rig, init=init, output=output, rounds=1, moves_per_round=3,
                steps_per_round=256, settings=dict(TINY))
    base.update(kw)
    return OnAxisOptions(**base)


def test_rounds_refit_train_from_the_last_policy_and_resume(init_run: Path,
                                                            tmp_path: Path) -> None:
    # The axis is a simulated plant 20 % stiffer than the rig file says.
    truth = CFG.replace(modes=(dataclasses.replace(CFG.modes[0], freq_hz=14.4),))
    out = tmp_path / "oa"
    events: list[dict] = []
    result = train_on_axis(_options(init_run, out, target="sim", truth=truth), events.append)
    rows = read_rounds(out)
    assert [r["round"] for r in rows] == [0, 1] and result.stopped == "rounds"
    assert rows[0]["trained"] and not rows[1]["trained"]
    assert result.to_dict()["best_policy"] in (rows[0]["policy"], rows[1]["policy"])
    assert rows[0]["policy"] == str(init_run)
    assert rows[1]["policy"] == str(out / "round-00" / "run")
    assert (out / "round-00" / "run" / "policy.json").is_file()
    # The round trained with the rounds' own settings over the initial policy's.
    trained = json.loads((out / "round-00" / "run" / "config.json").read_text())
    assert trained["train"]["mode_freq_margin"] == ROUND_SETTINGS["mode_freq_margin"]
    assert (out / "rounds.png").read_bytes()[:4] == b"\x89PNG"
    assert [e["move"] for e in events if e["event"] == "move"] == [1, 2, 3, 1, 2, 3]
    # The fit found the axis's true frequency, not the rig file's 12 Hz.
    fitted = float(rows[0]["fitted_freq_hz"])
    assert fitted == pytest.approx(14.4, rel=0.03)
    # The stint's log holds every PLC cycle (what `feedvib fit` needs above 25 Hz) and the
    # axis seconds are its cycles.
    rec = load_recording(out / "round-00" / "axis.mcap")
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert set(np.diff(cycles).tolist()) == {1}
    assert rows[0]["axis_s"] == pytest.approx((cycles[-1] - cycles[0]) * 1e-3, abs=0.05)
    assert (rec.events["kind"] == "move_start").sum() == 3
    # The ratio is to the optimal move solved on the truth (positive where moves settled).
    ratio = rows[0]["settling_ratio_to_limit"]
    assert np.isnan(ratio) or ratio > 0.5
    # --resume with one more round: trains round 1 (both recordings refit), then evaluates.
    train_on_axis(_options(init_run, out, target="sim", truth=truth, rounds=2, resume=True))
    rows = read_rounds(out)
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert rows[1]["trained"] and rows[2]["policy"] == str(out / "round-01" / "run")
    assert rows[2]["axis_total_s"] == pytest.approx(
        sum(r["axis_s"] for r in rows), rel=1e-9)


def test_the_minutes_budget_ends_the_loop_before_a_stint_that_would_not_fit(
        init_run: Path, tmp_path: Path) -> None:
    # One stint of 3 moves takes ~10 s of axis time: a 0.25 min budget allows one only.
    result = train_on_axis(_options(init_run, tmp_path / "oa", target="sim", rounds=3,
                                    minutes=0.25))
    assert result.stopped == "minutes" and len(result.rows) == 1
    assert not result.rows[0]["trained"]


# --- over ADS, with faults ---------------------------------------------------------------------


def _plc_rig() -> object:
    ads = dataclasses.replace(CFG.ads, deflection_source="MAIN.fDeflection",
                              connect_timeout_s=0.3)
    # A slack watchdog (the session's ADS timeout is half of it): a loaded test machine's
    # stall past the reference 100 ms would be a lost link; the faults here are forced.
    return CFG.replace(ads=ads, limits=dataclasses.replace(CFG.limits, watchdog_s=0.5))


def _stopped(plc: VirtualPlc) -> bool:
    """The axis is at rest and nothing drives it: disabled with zero command, or halted by
    the PLC (a latched fault ramps it to zero whatever the PC last wrote)."""
    time.sleep(0.3)  # a halted axis ramps down (400 mm/s at 10,000 mm/s² takes 40 ms)
    inputs, outputs, _, _ = plc.snapshot()
    disabled = not inputs.enable and inputs.set_velo_mm_s == 0.0
    return abs(outputs.velocity_mm_s) < 1.0 and (disabled or outputs.error)


def _resume_on_a_new_plc(init_run: Path, out: Path, tmp_path: Path) -> None:
    with VirtualPlc(_plc_rig(), port=0, rt_priority=PLC_RT_PRIORITY) as plc:
        rig = plc.client_config()
        train_on_axis(_options(init_run, out, rig=rig, rounds=0, resume=True))
        assert _stopped(plc)
    rows = read_rounds(out)
    assert len(rows) == 1 and rows[0]["moves"] == 3
    aside = out / "round-00" / "axis.interrupted-0.mcap"
    assert aside.is_file()
    rec = load_recording(aside)  # the cut-off stint's log is readable
    assert (rec.events["kind"] == "move_start").sum() >= 1 and len(rec.axis) > 100


@pytest.mark.realtime
def test_ctrl_c_stops_the_axis_and_the_run_resumes(init_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "oa"

    def hook(info: dict) -> None:
        if info["event"] == "move" and info["move"] == 2:
            raise KeyboardInterrupt

    with VirtualPlc(_plc_rig(), port=0, rt_priority=PLC_RT_PRIORITY) as plc:
        with pytest.raises(KeyboardInterrupt):
            train_on_axis(_options(init_run, out, rig=plc.client_config(), rounds=0), hook)
        inputs, _, _, _ = plc.snapshot()
        assert not inputs.enable and inputs.set_velo_mm_s == 0.0
        assert _stopped(plc)
    assert read_rounds(out) == []
    _resume_on_a_new_plc(init_run, out, tmp_path)


@pytest.mark.realtime
def test_a_plc_whose_ads_server_dies_leaves_the_axis_halted_and_resumable(
        init_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "oa"
    plc = VirtualPlc(_plc_rig(), port=0, rt_priority=PLC_RT_PRIORITY).start()
    try:
        def hook(info: dict) -> None:
            if info["event"] == "move" and info["move"] == 1:
                plc._server.close()  # the PLC's ADS side dies; its task (watchdog) runs on

        with pytest.raises(DeviceError, match="--resume"):
            train_on_axis(_options(init_run, out, rig=plc.client_config(), rounds=0), hook)
        assert _stopped(plc)
        assert plc.snapshot()[1].error_id == 1  # the watchdog halted it
    finally:
        plc.stop()
    _resume_on_a_new_plc(init_run, out, tmp_path)


@pytest.mark.realtime
def test_a_stalled_link_leaves_the_axis_halted_and_resumable(init_run: Path,
                                                             tmp_path: Path) -> None:
    out = tmp_path / "oa"
    stalled = threading.Event()
    with VirtualPlc(_plc_rig(), port=0, rt_priority=PLC_RT_PRIORITY) as plc:
        handler = plc._server.handler
        serve = handler.handle_request

        def slow(request: object) -> object:  # the link answers nothing while stalled
            while stalled.is_set():
                time.sleep(0.01)
            return serve(request)

        handler.handle_request = slow

        def hook(info: dict) -> None:
            if info["event"] == "move" and info["move"] == 1:
                stalled.set()

        with pytest.raises(DeviceError, match="--resume"):
            train_on_axis(_options(init_run, out, rig=plc.client_config(), rounds=0), hook)
        outputs = plc.snapshot()[1]
        assert outputs.error and outputs.error_id == 1  # the PLC's watchdog halted it
        assert _stopped(plc)
        stalled.clear()
        # The link answers again: the same PLC, acknowledged by the disable of a new session.
        train_on_axis(_options(init_run, out, rig=plc.client_config(), rounds=0, resume=True))
        assert _stopped(plc)
    rows = read_rounds(out)
    assert len(rows) == 1 and rows[0]["moves"] == 3
    assert (out / "round-00" / "axis.interrupted-0.mcap").is_file()


@pytest.mark.realtime
def test_cli_runs_a_stint_over_ads_and_prints_json(init_run: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import json

    rig = tmp_path / "plc.toml"
    with VirtualPlc(_plc_rig(), port=0, rt_priority=PLC_RT_PRIORITY) as plc:
        rig.write_text(to_toml(plc.client_config()))  # ads.ip: the port it bound
        with pytest.raises(SystemExit) as exc:
            main(["train", "--ads", CFG.ads.net_id, "--rig", str(rig), "--init", str(init_run),
                  "--rounds", "0", "--moves", "2", "-o", str(tmp_path / "oa"), "--json"])
            raise SystemExit(0)
        out = capsys.readouterr()
        assert exc.value.code in (0, None), out.err
        assert _stopped(plc)
    data = json.loads(out.out)
    assert data["stopped"] == "rounds" and len(data["rounds"]) == 1
    assert data["rounds"][0]["moves"] == 2 and data["rounds"][0]["faults"] == 0
    # The stint's recording is what `feedvib fit` reads: every PLC cycle, real time.
    rec = load_recording(tmp_path / "oa" / "round-00" / "axis.mcap")
    steps = np.diff(rec.axis["plc_cycle"].to_numpy())
    assert steps.min() == 1 and np.median(steps) == 1


# --- bad input -------------------------------------------------------------------------------


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main(["train", *args])
        raise SystemExit(0)
    return int(exc.value.code or 0), capsys.readouterr().err


@pytest.mark.parametrize(("args", "message"), [
    (["--ads", "127.0.0.1.1.1", "--init", "RUN"], "--ads needs --rig FILE"),
    (["--ads", "127.0.0.1.1.1", "--rig", "RIG"], "--ads needs --init RUN"),
    (["--ads", "1.2.3", "--rig", "RIG", "--init", "RUN"], "not an AMS Net ID"),
    (["--ads", "127.0.0.1.1.1", "--rig", "RIG", "--init", "EMPTY"], "EMPTY"),
    (["--ads", "127.0.0.1.1.1", "--rig", "RIG", "--init", "RUN", "--resume"],
     "no `train --ads` run to resume"),
    (["--ads", "127.0.0.1.1.1", "--rig", "RIG", "--init", "RUN", "--set",
      "total_steps=5"], "--steps per round"),
])
def test_bad_input_is_one_line_and_exit_2(args: list[str], message: str, init_run: Path,
                                          tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(to_toml(_plc_rig()))
    (tmp_path / "empty").mkdir()
    names = {"RUN": str(init_run), "RIG": str(rig), "EMPTY": str(tmp_path / "empty")}
    message = message.replace("EMPTY", str(tmp_path / "empty"))
    code, err = _cli(capsys, *[names.get(a, a) for a in args], "-o", str(tmp_path / "oa"))
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err


def test_the_best_stint_settles_the_most_moves_then_the_fastest(tmp_path: Path) -> None:
    """Training in simulation can make the policy worse on the axis: the result names the
    stint that did best, not only the last."""
    from feedvib.onaxis.options import OnAxisResult

    rows = [{"round": k, "policy": f"p{k}", "success_rate": ok, "settling_median_s": s}
            for k, (ok, s) in enumerate([(1.0, 0.82), (1.0, 0.75), (0.9, 0.50),
                                         (1.0, math.nan), (1.0, 0.96)])]
    result = OnAxisResult(tmp_path, rows, "rounds", Path("p4"))
    assert result.best is rows[1]
    assert result.to_dict()["best_round"] == 1 and result.to_dict()["best_policy"] == "p1"
    assert OnAxisResult(tmp_path, [], "rounds", None).best is None
