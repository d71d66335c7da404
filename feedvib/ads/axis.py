""":class:`PyadsAxis`: the :class:`~feedvib.ads.axis_io.AxisIO` of an axis behind a TwinCAT
(or virtual) PLC, over ADS with pyads.

When it connects it checks what the PLC offers: every symbol of the contract with its type
(:mod:`feedvib.plc.symbols`), the optional sample buffer and command cycle, and the PLC's own
copy of the limits (:mod:`feedvib.plc.settings`).

A lost link is reported, never papered over: the failing call raises
:class:`~feedvib.errors.DeviceError` after at most one ADS timeout (one control step), and
the PLC's own watchdog stops the axis. :meth:`PyadsAxis.open` and :meth:`PyadsAxis.reconnect`
retry with exponential back-off; a move is not silently resumed after a reconnect.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from typing import Any

import numpy as np

from feedvib.ads.axis_io import AxisBase, AxisState, sample_rows
from feedvib.ads.cycles import CommandSchedule, CycleCounter
from feedvib.config import RigConfig, validate_net_id
from feedvib.errors import ConfigError, DeviceError
from feedvib.plc.settings import SETTINGS, setting_problems, setting_symbol
from feedvib.plc.symbols import (
    COMMAND_CYCLE_PLC_TYPE,
    SAMPLE_COLUMNS,
    SAMPLE_SLOTS,
    SAMPLES_PLC_TYPE,
    SPECS,
    read_fields,
    uses_ads_deflection,
)
from feedvib.realtime import realtime

log = logging.getLogger(__name__)


# --- pyads client ----------------------------------------------------------------------------

_LOCAL_ADDRESS_SET: str | None = None
_ROUTERERR_PORTALREADYINUSE = 1286


def _pyads() -> Any:
    """Import pyads and silence the ADS library's own stderr log (feedvib reports errors)."""
    import ctypes

    import pyads
    import pyads.pyads_ex

    try:
        # AdsLib logs every dropped frame to stderr; a level above ERROR (3) turns it off.
        ctypes.c_size_t.in_dll(pyads.pyads_ex._adsDLL, "_ZN6Logger8logLevelE").value = 4
    except (AttributeError, ValueError):  # Windows TcAdsDll has no such logger
        pass
    return pyads


def _linux_setup(pyads: Any, local_net_id: str | None) -> None:
    """Give the process's ADS router its local AMS Net ID (Linux, once per process).

    On Linux pyads carries its own router: the local Net ID must match the route that was set
    up on the PLC (see ``plc/README.md``). Routes *to* the PLC are added by ``Connection.open``.
    """
    global _LOCAL_ADDRESS_SET
    if not sys.platform.startswith("linux") or local_net_id is None:
        return
    if _LOCAL_ADDRESS_SET == local_net_id:
        return
    pyads.open_port()
    pyads.set_local_address(local_net_id)
    _LOCAL_ADDRESS_SET = local_net_id


class PyadsAxis(AxisBase):
    """The axis behind a TwinCAT (or virtual) PLC, over ADS with pyads.

    :param config: the rig (``[ads]``: address, symbol names, deflection source; ``[timing]``:
        the control step, which is also the ADS timeout).
    :param net_id: AMS Net ID of the PLC, overriding ``ads.net_id``.
    :param ip: IP address (or ``host:port``) of the PLC, overriding ``ads.ip``.
    :param ams_port: ADS port of the PLC runtime, overriding ``ads.port``.
    :param timeout_s: ADS timeout per request; default one control step, so that a lost link
        surfaces within two steps while a loaded PC does not time out spuriously.
    :param rt_priority: open the connection under SCHED_FIFO at this priority, so that the ADS
        library's receive thread (started by the connection) answers a real-time loop at once
        on a busy PC (see :mod:`feedvib.realtime`).
    """

    def __init__(self, config: RigConfig, net_id: str | None = None, ip: str | None = None,
                 ams_port: int | None = None, timeout_s: float | None = None,
                 rt_priority: int | None = None) -> None:
        ads = config.ads
        self.config = config
        self.net_id = validate_net_id(net_id if net_id is not None else ads.net_id, "--ads")
        self.ip = ip or ads.ip
        self.ams_port = ams_port or ads.port
        step = config.timing.control_step_s
        self.timeout_ms = max(1, round(1000.0 * (timeout_s if timeout_s else step)))
        self.rt_priority = rt_priority
        symbols = ads.symbols
        deflection = uses_ads_deflection(ads.deflection_source, symbols)
        self._read_fields = read_fields(with_deflection=deflection is not None)
        self._names = {f: getattr(symbols, f) for f in SPECS}
        if deflection is not None:
            self._names["deflection"] = deflection
        self._read_names = [self._names[f] for f in self._read_fields]
        self._samples_name = symbols.samples
        self.has_sample_buffer = False
        """Whether the PLC offers the optional sample buffer (found by :meth:`open`)."""
        self._command_cycle_name = symbols.command_cycle
        self.has_command_cycle = False
        """Whether the PLC offers the optional command cycle (found by :meth:`open`): then
        every command is scheduled on a grid of whole control steps (:attr:`schedule`)."""
        self.schedule = CommandSchedule(config.timing.cycles_per_step,
                                        config.timing.command_lead_cycles)
        """The command cycles, when the PLC has them (its ``anchors`` count new anchors)."""
        self._conn: Any = None
        self._heartbeat = 0
        self._enabled = False
        self._command_mm_s = 0.0
        self._last: AxisState | None = None
        # Kept across reconnects: the PLC's counter runs on while the link is down.
        self._cycles = CycleCounter()

    @property
    def command_lead_cycles(self) -> int:
        """The schedule's lead on a PLC with the command cycle, else 0 (found by :meth:`open`)."""
        return self.schedule.lead_cycles if self.has_command_cycle else 0

    @property
    def read_lag_s(self) -> float | None:
        """See :attr:`~feedvib.ads.axis_io.AxisBase.read_lag_s`."""
        if not self.has_command_cycle or self._last is None:
            return None
        lag = self.schedule.lag_cycles(self._last.plc_cycle)
        return None if lag is None else lag * self.config.timing.plc_cycle_s

    @property
    def address(self) -> str:
        """``NETID:PORT at IP`` for messages."""
        return f"PLC {self.net_id}:{self.ams_port} at {self.ip}"

    # -- connection ---------------------------------------------------------------------------

    def open(self) -> PyadsAxis:
        """Connect (retrying with back-off for ``ads.connect_timeout_s``) and check the symbols.

        :raises DeviceError: the PLC does not answer.
        :raises ConfigError: a symbol is missing on the PLC or has the wrong type.
        """
        pyads = _pyads()
        _linux_setup(pyads, self.config.ads.local_net_id)
        deadline = time.monotonic() + self.config.ads.connect_timeout_s
        delay_s = 0.05
        connected = False
        while True:
            try:
                self._connect(pyads)
                connected = True
                self._check_symbols(pyads)
                self._check_settings(pyads)
                self.has_sample_buffer = self._find_optional(
                    pyads, self._samples_name, "samples", SAMPLES_PLC_TYPE)
                self.has_command_cycle = self._find_optional(
                    pyads, self._command_cycle_name, "command_cycle", COMMAND_CYCLE_PLC_TYPE)
                self.schedule.reset()
                self._last = self._raw_read()
                # Reading the PC→PLC symbols once caches their symbol info (pyads shares one
                # cache for reads and writes), so that every command is a single sum-write;
                # and our heartbeat continues the PLC's value, so the first step counts as a
                # change.
                names = self._names
                written = self._conn.read_list_by_name(
                    [names["set_velo"], names["heartbeat"], names["enable"]]
                    + ([self._command_cycle_name] if self.has_command_cycle else []))
                self._heartbeat = int(written[names["heartbeat"]])
                return self
            except (pyads.ADSError, RuntimeError, OSError, DeviceError) as err:
                # Transient: the PLC is not up yet, or a round trip of the checks timed out on
                # a stalled PC (a reconnect after a lost link must not give up at once).
                self._drop()
                if getattr(err, "err_code", None) == _ROUTERERR_PORTALREADYINUSE:
                    raise DeviceError(
                        f"this process already has an ADS route to AMS Net ID {self.net_id} "
                        f"through another address than {self.ip}; close that connection "
                        f"first") from None
                if time.monotonic() + delay_s > deadline:
                    if connected:
                        raise DeviceError(f"{self.address} stopped answering while connecting "
                                          f"({_ads_text(err)})") from None
                    raise DeviceError(
                        f"no ADS answer from {self.address} ({_ads_text(err)}); check that the "
                        f"PLC runs, the address and the route") from None
                time.sleep(delay_s)
                delay_s = min(2 * delay_s, 0.5)
            except BaseException:
                self._drop()  # never leave a half-open link (and its route) behind
                raise

    def _connect(self, pyads: Any) -> None:
        self._lost_because = None
        conn = pyads.Connection(self.net_id, self.ams_port, self.ip)
        self._conn = conn
        with realtime(self.rt_priority):
            conn.open()  # starts the ADS library's receive thread, which inherits the policy
        conn.set_timeout(self.timeout_ms)
        conn.read_state()  # the first real round trip: proves the PLC answers

    def _drop(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001 - closing a dead link
                pass

    def reconnect(self) -> None:
        """Drop the link and open it again with back-off; the drive stays disabled."""
        self._drop()
        self._enabled = False
        self.open()

    def close(self) -> None:
        """Close the ADS connection (idempotent)."""
        self._drop()

    def _check_symbols(self, pyads: Any) -> None:
        for fld, name in self._names.items():
            if fld == "deflection" and "deflection" not in self._read_fields:
                continue
            try:
                plc_type = self._plc_type(pyads, name)
            except pyads.ADSError as err:
                raise DeviceError(f"{self.address}: reading symbol {name!r} failed: "
                                  f"{_ads_text(err)}") from None
            if plc_type is None:
                raise ConfigError(
                    f"{self.address} has no symbol {name!r} (ads.symbols.{fld}); fix the "
                    f"name in the rig file's [ads.symbols] or the PLC program")
            want = SPECS[fld].plc_type
            if plc_type != want:
                raise ConfigError(
                    f"{self.address}: symbol {name!r} (ads.symbols.{fld}) is {plc_type} on the "
                    f"PLC, the contract needs {want}")

    def _plc_type(self, pyads: Any, name: str) -> str | None:
        """The PLC type of symbol ``name``, upper case without spaces; None if the PLC has no
        such symbol (other ADS errors are raised)."""
        try:
            return str(self._conn.get_symbol(name).symbol_type).upper().replace(" ", "")
        except pyads.ADSError as err:
            if getattr(err, "err_code", None) in (0x710, 0x701):  # symbol not found
                return None
            raise

    def _check_settings(self, pyads: Any) -> None:
        """Refuse a PLC whose own limits are looser than the rig file's
        (:mod:`feedvib.plc.settings`); a program without those variables is not checked.

        :raises ConfigError: one line naming every unsafe variable.
        """
        present = {}
        for spec in SETTINGS:
            name = setting_symbol(self._names["set_velo"], spec.variable)
            if self._plc_type(pyads, name) is not None:
                present[spec.variable] = name
        if not present:
            log.warning("%s has none of the shipped program's limit variables (e.g. %s): "
                        "feedvib cannot check that the PLC's own limits match the rig file",
                        self.address, setting_symbol(self._names["set_velo"], "fTauV"))
            return
        if self.config.axis.tau_accel_s > 0 and "fTauAccel" not in present:
            log.warning("%s: the PLC program has no %s: its braking envelope predates the "
                        "drive's acceleration and can let a second-order axis past a soft "
                        "limit (0.45 mm in simulation); update it from plc/ (plc/README.md)",
                        self.address, setting_symbol(self._names["set_velo"], "fTauAccel"))
        values = self._conn.read_list_by_name(list(present.values()))
        problems = setting_problems({v: values[n] for v, n in present.items()}, self.config)
        if problems:
            raise ConfigError(f"{self.address}: the PLC's own limits are looser than the rig "
                              f"file's: {'; '.join(problems)}; set them in the PLC program's "
                              f"VAR PERSISTENT (plc/README.md, step 7)")

    def _find_optional(self, pyads: Any, name: str, field: str, plc_type: str) -> bool:
        """Whether the PLC has the optional symbol ``name`` (``ads.symbols.<field>``), of the
        contract's type; without it feedvib does without (see feedvib.plc.symbols)."""
        found = self._plc_type(pyads, name)
        if found is None:
            return False
        if found != plc_type.replace(" ", ""):
            raise ConfigError(
                f"{self.address}: symbol {name!r} (ads.symbols.{field}) is {found} on the PLC, "
                f"the contract needs {plc_type}; fix it or rename the symbol")
        return True

    # -- AxisIO -------------------------------------------------------------------------------

    def _require(self) -> Any:
        if self._conn is None:
            lost = getattr(self, "_lost_because", None)
            if lost is not None:  # say why, not just that the link is gone
                raise DeviceError(f"the ADS link to {self.address} was lost earlier ({lost}); "
                                  f"the PLC watchdog stops the axis")
            raise DeviceError(f"not connected to {self.address}; open the axis first")
        return self._conn

    def _raw_read(self) -> AxisState:
        conn = self._require()
        names = self._read_names + [self._samples_name] if self.has_sample_buffer else \
            self._read_names
        values = conn.read_list_by_name(names)
        out: dict[str, Any] = {}
        for fld, name in zip(self._read_fields, self._read_names, strict=True):
            value = values.get(name)
            if isinstance(value, str) or value is None:  # pyads puts the ADS error text here
                raise DeviceError(f"{self.address}: reading {name!r} failed: {value}")
            out[fld] = value
        cycle = self._cycles.unwrap(int(out["cycle"]))
        return AxisState(
            position_mm=float(out["act_pos"]), velocity_mm_s=float(out["act_velo"]),
            plc_cycle=cycle, deflection_mm=float(out.get("deflection", math.nan)),
            error=bool(out["error"]), error_id=int(out["error_id"]),
            command_mm_s=self._command_mm_s, enabled=self._enabled,
            samples=self._samples(values.get(self._samples_name), cycle)
            if self.has_sample_buffer else None)

    def _samples(self, raw: Any, cycle: int) -> np.ndarray:
        if not isinstance(raw, list | tuple) or len(raw) != SAMPLE_SLOTS * len(SAMPLE_COLUMNS):
            raise DeviceError(f"{self.address}: reading {self._samples_name!r} failed: {raw}")
        return sample_rows(np.asarray(raw, dtype=np.float64), near_cycle=cycle)

    def read_state(self) -> AxisState:
        """One sum-read (a single ADS round trip) of every PLC→PC symbol.

        :raises DeviceError: the link is lost (after at most one ADS timeout).
        """
        try:
            self._last = self._raw_read()
        except DeviceError:
            raise
        except Exception as err:  # noqa: BLE001 - pyads.ADSError and ctypes errors alike
            raise self._lost(err) from None
        return self._last

    def _write(self, velocity_mm_s: float, enabled: bool, scheduled: bool = False) -> None:
        """One sum-write; ``scheduled`` puts the command on the step grid, else (stop,
        enable) it applies at once."""
        conn = self._require()
        self._heartbeat = (self._heartbeat + 1) & 0xFFFFFFFF
        names = self._names
        values: dict[str, Any] = {names["set_velo"]: float(velocity_mm_s),
                                  names["heartbeat"]: self._heartbeat,
                                  names["enable"]: bool(enabled)}
        if self.has_command_cycle:
            if scheduled:
                assert self._last is not None, "open() reads the state first"
                values[self._command_cycle_name] = self.schedule.next(self._last.plc_cycle)
            else:
                self.schedule.reset()
                values[self._command_cycle_name] = 0
        try:
            result = conn.write_list_by_name(values)
        except Exception as err:  # noqa: BLE001
            raise self._lost(err) from None
        bad = {k: v for k, v in result.items() if v != "no error"}
        if bad:
            name, text = next(iter(bad.items()))
            raise DeviceError(f"{self.address}: writing {name!r} failed: {text}")
        self._command_mm_s = float(velocity_mm_s)
        self._enabled = bool(enabled)

    def command(self, velocity_mm_s: float) -> None:
        """Write the velocity, the next heartbeat and the enable flag in one sum-write.

        The value is sent as given: clamping is :class:`~feedvib.ads.safety.SafeAxis`'s job
        (and the PLC's). On a PLC with the command cycle it applies on the step grid
        (:class:`~feedvib.ads.cycles.CommandSchedule`).
        """
        self._write(velocity_mm_s, self._enabled, scheduled=True)

    def enable(self) -> None:
        """Enable the drive; a latched PLC fault is cleared first by a disabled cycle."""
        state = self.read_state()
        if state.error:
            self._write(0.0, False)
            deadline = time.monotonic() + 0.5
            while self.read_state().error:
                if time.monotonic() > deadline:
                    raise DeviceError(
                        f"{self.address} keeps reporting fault {state.error_id} while disabled")
                time.sleep(0.002)
        self._write(0.0, True)

    def stop(self) -> None:
        """Command zero velocity and disable (one sum-write)."""
        if self._conn is not None:
            self._write(0.0, False)

    def _lost(self, err: BaseException) -> DeviceError:
        self._drop()
        self._enabled = False
        self._lost_because = _ads_text(err)
        return DeviceError(f"lost the ADS link to {self.address} ({self._lost_because}); the "
                           f"PLC watchdog stops the axis")


def session_timeout_s(config: RigConfig) -> float:
    """ADS timeout for a long real-time session (recording, evaluation), s.

    Half the PLC's watchdog (50 ms on the reference rig) and at least one control step: a
    round trip stalled by a loaded or virtualised PC (measured: up to 45 ms while the
    hypervisor took 30–40 % of the CPUs away) is then a late step rather than a lost link and
    a failed move, while a PLC that really is gone is still reported before its own watchdog
    has stopped the axis.
    """
    return max(config.timing.control_step_s, 0.5 * config.limits.watchdog_s)


def _ads_text(err: BaseException) -> str:
    text = str(err).strip()
    return text.removeprefix("ADSError: ").rstrip(".") or type(err).__name__
