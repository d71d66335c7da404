"""``make demo``: the whole feedvib pipeline on the embedded virtual rig, end to end.

Nothing here is special to the demo: every stage is the ``feedvib`` command a user would type,
run in-process, against the virtual rig — a virtual PLC speaking real ADS on loopback, with
the virtual camera served as MJPEG over HTTP::

    1 calibrate   render board views with the virtual camera, calibrate them (+ mm per px)
    2 record      random moves over ADS, deflection tracked on the MJPEG camera stream, then
                  random moves over ADS with the PLC's deflection sensor (the fit input)
    3 fit         grey-box surrogate with confidence intervals from the ADS recording
    4 train       the residual PPO-LSTM on the surrogate with the defaults, randomised over
                  its uncertainty and ±20 % of the modes' frequencies (600,000 steps, a few
                  minutes)
    5 eval        the policy vs. unshaped, ZV, ZVD, the recommended shaper and the optimal
                  move, over ADS
    6 robustness  the same on the simulated rig with the true frequency ±20 % off the model

It ends by printing where the report is. ``python -m feedvib.demo --quick`` runs the same
pipeline with tiny budgets (the smoke test does that); ``--rig FILE`` (``make demo
RIG=FILE``) runs it on another axis described by a rig file instead of the reference rig.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from feedvib.config import RigConfig, load_rig, reference_rig, to_toml
from feedvib.errors import FeedvibError, OutputError

ADS_PORT = 49040
"""TCP port of the demo's virtual PLC (loopback only); the next two ports are used too
(0: a free port for each of the three)."""
MJPEG_PORT = 8118
"""HTTP port of the demo's virtual camera stream (loopback only; 0: a free one)."""
CAMERA_RECORD_S = 15.0  # at most; a third of the fit recording
"""Length of the camera recording over ADS, s (it shows the camera path; the fit uses the
recording of the PLC's sensor)."""
PLC_RT_PRIORITY = 30
"""The virtual PLC's task runs under SCHED_FIFO where the process may (like a real PLC's);
the control loops of record and eval ask for a lower priority."""


@dataclass(frozen=True)
class Budget:
    """How much work each stage does."""

    calibration_views: int = 15
    record_s: float = 60.0
    train_steps: int | None = None
    """``feedvib train --steps``; None: the default, as a user who types the README's command
    gets it."""
    train_envs: int | None = None
    """``feedvib train --n-envs``; None: the default."""
    train_settings: tuple[str, ...] = ()
    """``feedvib train --set`` items; the full demo passes none: the defaults are the recipe."""
    eval_moves: int = 20
    """Moves per method over ADS (20: one failed move is 5 %)."""
    eval_methods: str = "rl,unshaped,zv,zvd,best-shaper,optimal"
    sim_moves: int = 20
    detune: str | None = "0.2"


FULL = Budget()
QUICK = Budget(calibration_views=5, record_s=12.0, train_steps=256, train_envs=4,
               train_settings=("log_std_anneal_steps=256", "feedforward_grid=8",
                               "feedforward_choice_moves=8"),
               eval_moves=1, eval_methods="rl,optimal", sim_moves=1, detune=None)


class DemoError(FeedvibError):
    """A stage of the demo failed (its own error line was printed above)."""


def demo_rig(ads_port: int = ADS_PORT, axis: RigConfig | None = None) -> RigConfig:
    """The axis the demo's virtual PLCs simulate, reached over ADS on loopback.

    :param ads_port: the first PLC's TCP port (0: a free one).
    :param axis: the axis to simulate (a user's rig file); None: the reference rig. Its
        ``[ads]`` address is replaced by loopback and its deflection source by the PLC's
        sensor, because the demo serves the axis itself.
    """
    rig = axis or reference_rig()
    ads = dataclasses.replace(rig.ads, ip=f"127.0.0.1:{ads_port}",
                              deflection_source=rig.ads.symbols.deflection)
    return rig.replace(name="virtual-rig" if axis is None else f"virtual-{rig.name}", ads=ads)


def _nth_port(first_port: int, n: int) -> int:
    """The port of the demo's ``n``-th PLC: ``first_port + n``, or 0 (a free one) for 0."""
    return first_port + n if first_port else 0


def _feedvib(*args: str, own_process: bool = False) -> None:
    """Run one ``feedvib`` command; raise :class:`DemoError` if it fails.

    :param own_process: run it as its own process, as a user would type it: for the
        commands that talk over ADS to a virtual PLC served by this process. In-process
        they shared one interpreter with the PLC's 1 ms task, which then stalled 51–66
        times a demo (1,248–1,658 cycles lost); the evaluation over ADS in its own process
        left it no stall in 426 s.
    """
    if own_process:
        sys.stdout.flush()  # the demo's lines before the command's own
        code = subprocess.run([sys.executable, "-m", "feedvib.cli", *args]).returncode
    else:
        from feedvib.cli import main

        try:
            main(list(args))
            code = 0
        except SystemExit as exc:
            code = 0 if exc.code is None else exc.code
    if code != 0:
        raise DemoError(f"`feedvib {' '.join(args)}` failed (exit {code})")


def _plane_image(path: Path) -> tuple[float, int]:
    """A frame of the rig's markers at rest: the measurement-plane scale reference."""
    import cv2

    from feedvib.vision.markers import MarkerLayout
    from feedvib.vision.virtual_camera import VirtualCamera

    layout = MarkerLayout()
    cv2.imwrite(str(path), VirtualCamera(layout=layout, seed=7).render(0.0, 0.0))
    return layout.marker_mm, layout.reference_id


def run_demo(workdir: str | Path = "demo-out", budget: Budget = FULL, ads_port: int = ADS_PORT,
             mjpeg_port: int = MJPEG_PORT, force: bool = True,
             say: Callable[[str], None] | None = None, rig: RigConfig | None = None) -> Path:
    """Run every stage; return the path of the evaluation report (``report.md``).

    :param workdir: folder for everything the pipeline writes (cleared first with ``force``).
    :param budget: how much work each stage does (:data:`FULL` or :data:`QUICK`).
    :param ads_port: TCP port of the first virtual PLC, the next two serve the later ADS
        stages; 0: free ports (the rig files written name the ports bound).
    :param mjpeg_port: HTTP port of the virtual camera (0: a free one).
    :param force: replace an existing ``workdir``.
    :param say: progress lines (default: the rich console).
    :param rig: the rig the virtual PLCs simulate (default :func:`demo_rig`); its ``ads.ip``
        is replaced by the address each PLC binds.
    :raises DemoError: a stage failed.
    """
    from feedvib.cli._common import console

    say = say or (lambda text: console.print(f"[bold cyan]demo[/bold cyan] {text}"))
    work = Path(workdir)
    if work.exists():
        if not force:
            raise OutputError(f"{work} exists; remove it or pass --force")
        shutil.rmtree(work)
    work.mkdir(parents=True)
    rig = rig or demo_rig(ads_port)
    rig_file = work / "virtual-rig.toml"
    b = budget
    started = time.perf_counter()
    times: dict[str, float] = {}

    def stage(name: str, text: str) -> Callable[[], None]:
        say(f"{len(times) + 1}/6 {name}: {text}")
        t0 = time.perf_counter()

        def done() -> None:
            times[name] = time.perf_counter() - t0

        return done

    done = stage("calibrate", f"{b.calibration_views} rendered board views")
    _feedvib("camera", "render-calibration", "--out", str(work / "calib"),
             "--views", str(b.calibration_views), "--seed", "1")
    marker_mm, marker_id = _plane_image(work / "plane.png")
    _feedvib("calibrate", "--source", str(work / "calib"), "--out", str(work / "camera.yaml"),
             "--plane-image", str(work / "plane.png"), "--plane-marker-mm", str(marker_mm),
             "--plane-marker-id", str(marker_id), "--force")
    done()

    from feedvib.rig.plc import VirtualPlc

    # One virtual PLC per ADS stage: it burns a core in real time, which training needs.
    camera_s = min(b.record_s / 3.0, CAMERA_RECORD_S)
    record = ["record", "--ads", rig.ads.net_id, "--rig", str(rig_file), "--program", "moves",
              "--duration", str(camera_s), "-o", str(work / "recording-camera.mcap"), "--force"]
    with VirtualPlc(rig, port=ads_port, mjpeg_port=mjpeg_port,
                    rt_priority=PLC_RT_PRIORITY) as plc:
        rig = plc.client_config()  # ads.ip: the port it bound
        rig_file.write_text(to_toml(rig))
        done = stage("record", f"{camera_s:g} s over ADS ({plc.address}) with the camera "
                     f"{plc.mjpeg_url}, then {b.record_s:g} s with the PLC's deflection "
                     f"sensor for the fit")
        try:
            _feedvib(*record, "--camera", str(plc.mjpeg_url),
                     "--calibration", str(work / "camera.yaml"), own_process=True)
        except DemoError:
            # Rendering, JPEG coding and tracking 120 frames/s share the CPU with the
            # real-time ADS loop; on a machine too busy for both, the link times out.
            say("the camera recording failed (see above); continuing with the PLC's sensor")
    # The fit input: the deflection sensor the policy is evaluated with (the rig file's
    # deflection source), read in the axis' sum-read. The virtual camera's frames carry
    # stamps that jitter by several ms when the machine is loaded (rendering runs late),
    # which the fit measures (deflection_timing_jitter_s) but which biases the mode gain low
    # (a 60 s run: 10 ms, gain 0.69 for 1.0). A fresh server on another port: pyads keeps
    # one connection per address per process.
    recording = work / "recording.mcap"
    sensor_file = work / "virtual-rig-b.toml"
    with VirtualPlc(rig, port=_nth_port(ads_port, 1), rt_priority=PLC_RT_PRIORITY) as plc:
        sensor_file.write_text(to_toml(plc.client_config()))
        _feedvib("record", "--ads", rig.ads.net_id, "--rig", str(sensor_file), "--program",
                 "moves", "--duration", str(b.record_s), "-o", str(recording), "--force",
                 "--deflection-symbol", rig.ads.symbols.deflection, own_process=True)
    done()

    done = stage("fit", "grey-box surrogate with 95 % intervals, from the ADS recording")
    # The fit places the ADS samples (one per control step) by their PLC cycle and finds the
    # number of modes itself: the demo does not tell it that the virtual rig has one.
    _feedvib("fit", str(recording), "-o", str(work / "surrogate.json"), "--report",
             str(work / "fit-report"), "--modes", "auto", "--force")
    done()

    steps = "the default number of" if b.train_steps is None else str(b.train_steps)
    done = stage("train", f"PPO-LSTM for {steps} steps on the surrogate")
    _feedvib("train", "--rig", str(rig_file), "--surrogate", str(work / "surrogate.json"),
             *(("--steps", str(b.train_steps)) if b.train_steps is not None else ()),
             *(("--n-envs", str(b.train_envs)) if b.train_envs is not None else ()),
             *[arg for item in b.train_settings for arg in ("--set", item)],
             "-o", str(work / "run"))
    done()

    eval_file = work / "virtual-rig-eval.toml"
    with VirtualPlc(rig, port=_nth_port(ads_port, 2), rt_priority=PLC_RT_PRIORITY) as plc:
        eval_file.write_text(to_toml(plc.client_config()))
        done = stage("eval", f"{b.eval_moves} moves per method over ADS ({plc.address}), "
                     "real time")
        _feedvib("eval", "--ads", rig.ads.net_id, "--rig", str(eval_file),
                 "--policy", str(work / "run"), "--surrogate", str(work / "surrogate.json"),
                 "--methods", b.eval_methods, "--moves", str(b.eval_moves),
                 "--report", str(work / "report"), own_process=True)
        say(plc.timing_line())
        done()

    done = stage("robustness", f"{b.sim_moves} moves on the simulated rig, detune {b.detune}")
    args = ["eval", "--sim", "--rig", str(rig_file), "--policy", str(work / "run"),
            "--surrogate", str(work / "surrogate.json"), "--methods", b.eval_methods,
            "--moves", str(b.sim_moves), "--report", str(work / "report-sim")]
    if b.detune:
        args += ["--detune", b.detune]
    _feedvib(*args)
    done()

    total = time.perf_counter() - started
    report = work / "report" / "report.md"
    say("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
        + f"; total {total:.0f} s")
    say(f"report: {report}  (robustness on the simulated rig: "
        f"{work / 'report-sim' / 'report.md'})")
    return report


def main(argv: list[str] | None = None) -> None:
    """``python -m feedvib.demo [--quick] [--workdir DIR] [--rig FILE]``."""
    parser = argparse.ArgumentParser(prog="python -m feedvib.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny budgets (a smoke test)")
    parser.add_argument("--workdir", default="demo-out", help="output folder (replaced)")
    parser.add_argument("--rig", metavar="FILE", default=None,
                        help="the axis to simulate, a rig TOML file (default: the embedded "
                             "reference rig); e.g. --rig my-axis.toml")
    args = parser.parse_args(argv)
    try:
        axis = None if args.rig is None else load_rig(args.rig)
        run_demo(args.workdir, QUICK if args.quick else FULL, rig=demo_rig(ADS_PORT, axis))
    except FeedvibError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
