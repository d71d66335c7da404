"""The virtual PLC: the ADS contract of docs/design.md §5 served on loopback.

:class:`VirtualPlc` is an ADS server (built on ``pyads.testserver``) that exposes the
variables of :class:`~feedvib.plc.program.PlcProgram` (the PLC task, physics without I/O)
under the rig's symbol names and runs the task in real time, plus, optionally, the virtual
camera as an MJPEG stream (:mod:`feedvib.rig.mjpeg`), triggered by the PLC: every frame
carries the PLC cycle it shows (``X-PLC-Cycle`` part header). :func:`serve` is
``feedvib rig serve``.
"""

from __future__ import annotations

import dataclasses
import logging
import struct
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import DeviceError
from feedvib.plant.params import PlantBatchParams
from feedvib.plc.program import PlcInputs, PlcOutputs, PlcProgram
from feedvib.plc.settings import SETTINGS, setting_symbol
from feedvib.plc.symbols import CONTRACT, SAMPLES_PLC_TYPE
from feedvib.realtime import enter_realtime, lock_memory, realtime, realtime_process

log = logging.getLogger(__name__)

_ADS_TYPES = {"LREAL": ("ADST_REAL64", "<d", 0.0), "BOOL": ("ADST_BIT", "<?", False),
              "UDINT": ("ADST_UINT32", "<I", 0)}
_ADSERR_DEVICE_ERROR = 0x700
_ADSERR_SYMBOL_NOT_FOUND = 0x710
MAX_CATCH_UP_CYCLES = 10
"""A task this many cycles behind the wall clock or fewer catches up (a late wake-up); one
further behind resumes from now, the cycles lost to the stall never run (like a TwinCAT task
whose cycle was exceeded, which starts its next cycle late instead of running two)."""
DEFAULT_ADS_TCP_PORT = 48898
"""TCP port of an ADS router; clients reach the virtual PLC with the default settings."""


def _guarded_handler(lock: threading.Lock) -> Any:
    """A ``pyads.testserver`` handler that answers errors instead of dying.

    The stock handler raises inside the connection thread on an unknown symbol, which kills
    the connection silently (the client waits for its timeout). Here every request is served
    under ``lock`` (so a sum-read sees one PLC cycle, never half of two) and any failure comes
    back as an ADS error code naming the cause.
    """
    from pyads.testserver import AdvancedHandler
    from pyads.testserver.handler import AmsResponseData

    class GuardedHandler(AdvancedHandler):
        def handle_request(self, request: Any) -> Any:
            with lock:
                try:
                    return super().handle_request(request)
                except KeyError as err:
                    code = _ADSERR_SYMBOL_NOT_FOUND
                    log.info("ADS request for an unknown symbol: %s", err)
                except Exception:  # noqa: BLE001 - answer, never wedge the connection
                    code = _ADSERR_DEVICE_ERROR
                    log.exception("ADS request failed")
            state = struct.unpack("<H", request.ams_header.state_flags)[0] | 0x0001
            error = struct.pack("<I", code)
            return AmsResponseData(struct.pack("<H", state), error, error + struct.pack("<I", 0))

    return GuardedHandler()


class VirtualPlc:
    """The virtual PLC: an ADS server on loopback running :class:`PlcProgram` in real time.

    Usable in-process (a context manager) and as ``feedvib rig serve``::

        with VirtualPlc(reference_rig(), port=48900) as plc:
            axis = PyadsAxis(plc.client_config()).open()

    :param config: the rig; its ``[ads.symbols]`` names the variables served.
    :param port: TCP port (the ADS router port 48898 by default); 0 binds a free one, which
        :attr:`port` (and :attr:`address`, :meth:`client_config`) hold after :meth:`start`.
    :param host: address to bind; loopback unless told otherwise.
    :param params: plant parameters (default nominal).
    :param position_mm: start position (default: middle of the soft limits).
    :param seed: seed of the sensor noise.
    :param mjpeg_port: also serve the virtual camera as MJPEG on this port (None: no camera;
        0: a free port, which :attr:`mjpeg_port` holds after :meth:`start`).
    :param rt_priority: run the PLC task and the ADS connections under SCHED_FIFO at this
        priority, as a real PLC runs real time (needs root or CAP_SYS_NICE; else normal).
    :param sample_buffer: serve the optional sample ring buffer (``ads.symbols.samples``);
        False serves a PLC without it (the client then logs only each step's own sample).
    :param command_cycle: serve the optional command cycle (``ads.symbols.command_cycle``);
        False serves a PLC without it, which applies every command on arrival.
    :param plc_settings: serve these values of the shipped program's configuration
        variables (``{"fTauV": 0.008}``) instead of the rig's, as a misconfigured PLC would;
        None for a variable serves a program without it (an older one).
    """

    def __init__(self, config: RigConfig, port: int = DEFAULT_ADS_TCP_PORT,
                 host: str = "127.0.0.1", params: PlantBatchParams | None = None,
                 position_mm: float | None = None, seed: int = 0,
                 mjpeg_port: int | None = None, rt_priority: int | None = None,
                 sample_buffer: bool = True, command_cycle: bool = True,
                 plc_settings: dict[str, float | None] | None = None) -> None:
        self.config = config
        unknown = set(plc_settings or {}) - {spec.variable for spec in SETTINGS}
        if unknown:
            raise ValueError(f"no such PLC setting: {', '.join(sorted(unknown))}")
        self.plc_settings: dict[str, float | None] = {
            spec.variable: spec.rig_value(config) for spec in SETTINGS}
        """The configuration variables served (``feedvib.plc.settings``): the rig's own
        values unless ``plc_settings`` says otherwise (the task itself always runs on the
        rig's values)."""
        self.plc_settings.update(plc_settings or {})
        self.sample_buffer = bool(sample_buffer)
        self.command_cycle = bool(command_cycle)
        self.rt_priority = rt_priority
        self.host, self.port = host, int(port)
        self.program = PlcProgram(config, params, position_mm, seed)
        self.mjpeg_port = mjpeg_port
        self.lock = threading.Lock()
        self.received_commands: deque[float] = deque(maxlen=100_000)
        """Every velocity command written over ADS, as received (before the PLC's clamp)."""
        self.overruns = 0
        """Wake-ups that found the task more than :data:`MAX_CATCH_UP_CYCLES` behind the wall
        clock (a host stall); the PLC's time paused for each instead of running a burst."""
        self.paused_cycles = 0
        """PLC cycles the host stalls took from the task and that were never run."""
        self.task_error: BaseException | None = None
        self.task_failed = threading.Event()
        self._vars: dict[str, Any] = {}
        self._server: Any = None
        self._task: threading.Thread | None = None
        self._ads_thread: threading.Thread | None = None
        self._running = False
        self._mjpeg: Any = None
        self._camera_rng = np.random.default_rng(seed + 1)

    # -- life cycle -----------------------------------------------------------------------------

    @property
    def address(self) -> str:
        """``host:port`` — what a client puts in ``ads.ip``."""
        return f"{self.host}:{self.port}"

    @property
    def mjpeg_url(self) -> str | None:
        return self._mjpeg.url if self._mjpeg is not None else None

    def info(self) -> dict[str, Any]:
        """Where to reach this PLC (ADS address, AMS Net ID and port, MJPEG URL or None) and
        the true plant it simulates (for checking what identification finds)."""
        p = self.program.plant.params
        plant = {"tau_v_s": float(p.tau_v_s[0]), "tau_accel_s": float(p.tau_accel_s[0]),
                 "accel_limit_mm_s2": float(p.accel_limit_mm_s2[0]),
                 "modes": [{"freq_hz": float(f), "damping": float(z), "gain": float(g)}
                           for f, z, g in zip(p.freq_hz[0], p.damping[0], p.gain[0],
                                              strict=True) if g != 0.0]}
        return {"ads": self.address, "net_id": self.config.ads.net_id,
                "ams_port": self.config.ads.port, "mjpeg": self.mjpeg_url, "plant": plant}

    def timing_line(self) -> str:
        """How well the task kept real time so far, in one line: the host's stalls (cycles
        that never ran), and the scheduled commands that came late or took over off the step
        grid (what would make an open-loop move end elsewhere)."""
        p = self.program
        return (f"virtual PLC: {p.outputs.cycle} cycles, {self.overruns} stalls of the task "
                f"({self.paused_cycles} cycles lost), {p.late_commands} commands late, "
                f"{p.command_slip_cycles} cycles of commands off the step grid")

    def client_config(self) -> RigConfig:
        """The rig config with ``ads.ip`` pointing at this server."""
        return self.config.replace(ads=dataclasses.replace(self.config.ads, ip=self.address))

    def start(self) -> VirtualPlc:
        """Create every variable, bind, and start the PLC task (and the camera stream)."""
        from pyads.testserver import AdsTestServer

        if self.rt_priority is not None:
            lock_memory()  # a real-time task must not wait for a page to come back from disk
        handler = _guarded_handler(self.lock)
        self._create_variables(handler)  # all of them before any client connects
        server = None
        try:
            server = AdsTestServer(handler=handler, ip_address=self.host, port=self.port,
                                   logging=False)
            # The stock server binds with SO_REUSEADDR and listens only in its thread, where a
            # busy port would fail silently: listen here, so that a busy port is an error.
            server.server.listen(5)
            # Port 0 asked the system for a free port: report the one it gave.
            self.port = int(server.server.getsockname()[1])
            server.port = self.port
        except OSError as err:
            if server is not None:
                server.server.close()
            raise DeviceError(f"cannot serve ADS on {self.address}: {err.strerror}; choose "
                              f"another --port") from None
        # The stock server keeps every request forever; a long serve must not grow.
        server.request_history = deque(maxlen=64)
        self._server = server
        self._running = True
        self._task = threading.Thread(target=self._run_task, name="virtual-plc-task",
                                      daemon=True)
        self._task.start()
        # The server's accept loop runs in our own thread so that it (and the connection
        # threads it spawns, which inherit its scheduling) can get the real-time priority.
        self._ads_thread = threading.Thread(target=self._serve_ads, args=(server,),
                                            name="virtual-plc-ads", daemon=True)
        self._ads_thread.start()
        if self.mjpeg_port is not None:
            self._start_camera()
        log.info("virtual PLC serving ADS on %s", self.address)
        return self

    def stop(self) -> None:
        """Stop the task, drop every client connection and release the ports."""
        self._running = False
        if self._mjpeg is not None:
            self._mjpeg.stop()
            self._mjpeg = None
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._ads_thread is not None:
            self._ads_thread.join(timeout=2.0)
            self._ads_thread = None
        if self._task is not None:
            self._task.join(timeout=2.0)
            self._task = None

    def __enter__(self) -> VirtualPlc:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- variables ------------------------------------------------------------------------------

    def _create_variables(self, handler: Any) -> None:
        from pyads import constants
        from pyads.testserver import PLCVariable

        received = self.received_commands

        class CommandVariable(PLCVariable):
            """fSetVelo: remembers every value written, for the envelope's tests."""

            def write(self, value: bytes, request: Any = None) -> None:
                super().write(value, request)
                if len(value) == 8:
                    received.append(struct.unpack("<d", value)[0])

        symbols = self.config.ads.symbols
        names = {spec.field: (getattr(symbols, spec.field), spec.plc_type) for spec in CONTRACT}
        source = self.config.ads.deflection_source
        if source != "camera" and source != symbols.deflection:
            names["deflection_source"] = (source, "LREAL")  # a sensor wired elsewhere
        for fld, (name, plc_type) in names.items():
            ads_type_name, _, initial = _ADS_TYPES[plc_type]
            cls = CommandVariable if fld == "set_velo" else PLCVariable
            var = cls(name, initial, getattr(constants, ads_type_name), plc_type)
            handler.add_variable(var)
            self._vars[fld] = var
        if self.command_cycle:
            var = PLCVariable(symbols.command_cycle, 0, constants.ADST_UINT32, "UDINT")
            handler.add_variable(var)
            self._vars["command_cycle"] = var
        for spec in SETTINGS:
            # TIME travels as whole milliseconds in a UDINT, as on TwinCAT.
            value = self.plc_settings[spec.variable]
            if value is None:
                continue
            time_ms = spec.plc_type == "TIME"
            handler.add_variable(PLCVariable(
                setting_symbol(symbols.set_velo, spec.variable),
                int(value) if time_ms else float(value),
                constants.ADST_UINT32 if time_ms else constants.ADST_REAL64, spec.plc_type))
        if self.sample_buffer:
            var = PLCVariable(symbols.samples, self.program.samples.tobytes(),
                              constants.ADST_REAL64, SAMPLES_PLC_TYPE)
            handler.add_variable(var)
            self._vars["samples"] = var
        self._write_outputs()

    def _written_inputs(self) -> PlcInputs:
        """The PC→PLC variables as the clients last wrote them."""
        inp, v = self.program.inputs, self._vars
        return PlcInputs(set_velo_mm_s=_decode(v["set_velo"], "<d", inp.set_velo_mm_s),
                         enable=_decode(v["enable"], "<?", inp.enable),
                         heartbeat=_decode(v["heartbeat"], "<I", inp.heartbeat),
                         command_cycle=_decode(v["command_cycle"], "<I", inp.command_cycle)
                         if "command_cycle" in v else 0)

    def _read_inputs(self) -> None:
        self.program.inputs = self._written_inputs()

    def _write_outputs(self) -> None:
        out, v = self.program.outputs, self._vars
        v["act_pos"].value = struct.pack("<d", out.position_mm)
        v["act_velo"].value = struct.pack("<d", out.velocity_mm_s)
        v["cycle"].value = struct.pack("<I", out.cycle)
        v["deflection"].value = struct.pack("<d", out.deflection_mm)
        if "deflection_source" in v:
            v["deflection_source"].value = v["deflection"].value
        v["error"].value = struct.pack("<?", out.error)
        v["error_id"].value = struct.pack("<I", out.error_id)
        if "samples" in v:
            v["samples"].value = self.program.samples.tobytes()

    # -- the real-time task -----------------------------------------------------------------------

    def _serve_ads(self, server: Any) -> None:
        enter_realtime(self.rt_priority)
        try:
            server.run()
        except OSError:
            # stop() closed the socket before the accept loop began (a PLC stopped at once):
            # there is nothing left to serve.
            if self._running:
                raise

    def _run_task(self) -> None:
        enter_realtime(self.rt_priority)
        dt = self.program.dt_s
        t0 = time.perf_counter()
        done = 0
        try:
            while self._running:
                due = int((time.perf_counter() - t0) / dt)
                behind = due - done
                if behind > MAX_CATCH_UP_CYCLES:
                    # The host stalled the task (GIL, scheduler, a page-in): pause the PLC's
                    # time rather than catch up. A burst of cycles that all see the inputs of
                    # one moment is a stretch of PLC time without a new heartbeat: past the
                    # watchdog's 100 cycles it halted an axis whose PC had fed it on time,
                    # and a long burst under the lock delays the ADS answers past the timeout.
                    self.overruns += 1
                    self.paused_cycles += behind - 1
                    t0 += (behind - 1) * dt
                    due = done + 1
                while done < due and self._running:
                    with self.lock:
                        self._read_inputs()
                        self.program.cycle()
                        self._write_outputs()
                    done += 1
                    if done < due:
                        time.sleep(0)  # catching up: let a waiting ADS request have the GIL
                time.sleep(max(0.0, t0 + (done + 1) * dt - time.perf_counter()))
        except BaseException as err:  # noqa: BLE001 - a dead task must look like a dead PLC
            self.task_error = err
            self.task_failed.set()
            log.exception("virtual PLC task failed; stopping the server")
            if self._server is not None:
                self._server.close()

    # -- the camera -------------------------------------------------------------------------------

    def _start_camera(self) -> None:
        from feedvib.rig.mjpeg import MjpegServer, StampedFrame
        from feedvib.vision.virtual_camera import VirtualCamera

        camera = VirtualCamera()
        dt = self.program.dt_s
        last = [-1]

        def render() -> StampedFrame:
            # The camera is triggered by the PLC: each frame shows the state at the end of
            # one PLC cycle and carries that cycle (X-PLC-Cycle), so a viewer puts it on the
            # PLC time base exactly, however late the frame reaches it. One frame per cycle
            # at most: a task that is behind (a stalled machine) does not get two.
            while True:
                with self.lock:
                    cycle = self.program.outputs.cycle
                    position = self.program.true_position_mm
                    deflection = self.program.true_deflection_mm
                if cycle != last[0] or not self._running:
                    break
                time.sleep(0.2 * dt)
            last[0] = cycle
            image = camera.render(position, deflection, self._camera_rng)
            return StampedFrame(image, time_s=cycle * dt, plc_cycle=cycle)

        server = MjpegServer(render, self.config.sensors.camera_fps, self.host,
                             int(self.mjpeg_port))
        # The camera's threads (render, HTTP, one per viewer, all born here) run real time
        # one step below the task: a normal-priority thread holding the interpreter lock
        # while preempted would stall the task and the ADS answers (feedvib.realtime).
        below = None if self.rt_priority is None else max(1, self.rt_priority - 1)
        with realtime(below):
            self._mjpeg = server.start()
        self.mjpeg_port = self._mjpeg.port

    # -- for tests and tools ------------------------------------------------------------------------

    def snapshot(self) -> tuple[PlcInputs, PlcOutputs, float, float]:
        """What the clients wrote last, and the outputs, true position and true deflection of
        the last cycle (taken together, under the PLC's lock)."""
        with self.lock:
            p = self.program
            return (self._written_inputs(), dataclasses.replace(p.outputs),
                    p.true_position_mm, p.true_deflection_mm)


def _decode(var: Any, fmt: str, previous: Any) -> Any:
    """The value a client wrote; a write of the wrong size keeps the previous value."""
    if len(var.value) != struct.calcsize(fmt):
        return previous
    return struct.unpack(fmt, var.value)[0]


def serve(config: RigConfig, port: int = DEFAULT_ADS_TCP_PORT, host: str = "127.0.0.1",
          mjpeg_port: int | None = None, seed: int = 0, duration_s: float | None = None,
          on_ready: Any = None, rt_priority: int | None = None,
          randomize: bool = False, sample_buffer: bool = True,
          command_cycle: bool = True) -> None:
    """Run the virtual PLC until Ctrl-C, SIGTERM or ``duration_s`` (``feedvib rig serve``).

    :param on_ready: called with the started :class:`VirtualPlc` (the CLI prints addresses).
    :param randomize: draw the plant from the rig's ``[randomize]`` ranges (with ``seed``)
        instead of its nominal parameters: an axis whose dynamics the tools must find out.
    :param sample_buffer: serve the sample buffer (False: a PLC without it, whose recordings
        hold one sample per control step).
    :param command_cycle: serve the command cycle (False: a PLC that applies every command
        on arrival).
    """
    params = None
    if randomize:
        from feedvib.plant.params import sample_params

        params = sample_params(config, np.random.default_rng(seed), 1)
    import signal

    def _terminate(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    with VirtualPlc(config, port=port, host=host, params=params, mjpeg_port=mjpeg_port,
                    seed=seed, rt_priority=rt_priority, sample_buffer=sample_buffer,
                    command_cycle=command_cycle) as plc, \
            realtime_process(None):
        # (Short switch interval, and the objects of the start-up frozen out of garbage
        # collection, so a collection never holds the interpreter lock for long.)
        try:
            # Ready is said inside the try: a Ctrl-C right after it ends serve cleanly too.
            if on_ready is not None:
                on_ready(plc)
            # Block without polling: a main thread that wakes up to poll takes the GIL from
            # the real-time task at random moments.
            if plc.task_failed.wait(timeout=duration_s):
                raise DeviceError(f"the virtual PLC task failed: {plc.task_error}")
        except KeyboardInterrupt:
            pass
