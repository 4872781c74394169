"""The ECU node's diagnostics: DTCs from every monitor, UDS (ISO 14229-1) over ISO-TP (ISO 15765-2) on its bus.

:class:`EcuDiagnostics` belongs to one :class:`hil.nodes.ecu.EcuNode` and runs at the end of each of its
periods. It

* reports every monitor's result of the period to the DTC manager (:mod:`ecu.dtc`: debounce, ISO status bits,
  freeze frames): bus-level faults from the node's EcuFaults (sensor timeout, PlantPressures invalid, demand
  lost), per sensor the range check (``implausible``), the model-based monitors (:mod:`ecu.monitor`: stuck,
  bias, drift; a finding is latched, so it reports failed every period until a reset or a clear), the zeros
  learnt at standstill (``zero_offset``) and per channel the plant's CommandTimeoutN (``command_timeout``);
* carries UDS through can-isotp's transport logic (``isotp.TransportLayerLogic``, driven by the node's period,
  no thread): requests on DiagRequest (0x740, physical) and DiagFunctionalRequest (0x7DF, functional), responses
  on DiagResponse (0x748), 11-bit normal addressing, frames padded to 8 bytes, block size 0, STmin 0. The
  service layer is :class:`ecu.uds.UdsServer`; this class is its backend: it reads the node's live values, writes
  gains and calibration tables into the running laws, resets the node and runs the calibration routine.

Clearing DTCs (0x14) re-enables what the cleared faults held off: the monitors start again and find a fault
that is still there. ECUReset (0x11) restarts the node as at power-on, keeping what a production ECU keeps in
non-volatile memory (the learnt sensor zeros, the DTCs and their freeze frames, the calibration tables).
The calibration routine (0x31, RID 0x0301) runs :class:`hil.run.calibrate.CalibrateNode`'s sweep on the node's
bus in place of the control laws, against the rig's calibration scenario; when it completes the measured
tables go into the laws and are reported as the routine's results.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import can
import isotp

from ecu.calibration import CalibrationTable, line_problem
from ecu.dtc import DtcEventKind, DtcKey, DtcManager, FaultClass, lookup
from ecu.uds import Identification, RoutineState, RoutineStatus, UdsServer

__all__ = ["IDENTIFICATION", "EcuDiagnostics"]

#: what the emulated ECU says it is (DIDs F187, F18C, F195)
IDENTIFICATION = Identification(spare_part_number="BHIL-ECU-0001", serial_number="EMU-000000000001",
                                software_version="brake-hil 0.1.0")

# block size 32: a tester sends at most 32 consecutive frames before the ECU's next flow control (one per
# period), so the receive queue stays bounded whatever the request's length (4095 bytes: 586 frames, 19 periods)
_ISOTP_PARAMS = {"stmin": 0, "blocksize": 32, "tx_data_length": 8, "tx_data_min_length": 8, "tx_padding": 0xAA,
                 "rx_flowcontrol_timeout": 1000, "rx_consecutive_frame_timeout": 1000, "max_frame_size": 4095}
RX_QUEUE = 64  #: diagnostic frames kept between two periods, per request ID (block size 32 needs 33)
ERROR_EVENTS = 20  #: transport errors (and refused calibration starts) logged as events; the rest are counted
DEMAND_STANDS_S = 1.0
"""How long after its last BrakePressureDemand frame (any E2E status) a non-zero demand still refuses the
calibration routine: frames that fail E2E, or a few lost ones, are a rig still braking; a second of none is
a rig gone."""


def _reader(q: deque[isotp.CanMessage]) -> Any:
    """can-isotp's rxfn over a queue the node's drain fills (never blocks)."""

    def rxfn(_timeout: float) -> isotp.CanMessage | None:
        return q.popleft() if q else None

    return rxfn


class EcuDiagnostics:
    """DTCs and the UDS server of one ECU node (an :class:`hil.nodes.ecu.EcuNode`, typed loosely here: the
    node imports this module); :meth:`step` once per period, after the node's own step."""

    def __init__(self, node: Any, identification: Identification = IDENTIFICATION) -> None:
        self.node = node
        codec = node.codec
        self.ids = {name: codec.frame_id(name) for name in ("DiagRequest", "DiagResponse", "DiagFunctionalRequest")}
        self.dtcs = DtcManager()
        self._ident = identification
        self.server = UdsServer(self, self.dtcs)
        self._queues: dict[int, deque[isotp.CanMessage]] = {
            self.ids["DiagRequest"]: deque(), self.ids["DiagFunctionalRequest"]: deque()}
        self._tp: dict[bool, isotp.TransportLayerLogic] = {}
        for functional, rx in ((False, "DiagRequest"), (True, "DiagFunctionalRequest")):
            q = self._queues[self.ids[rx]]
            addr = isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=self.ids[rx], txid=self.ids["DiagResponse"])
            self._tp[functional] = isotp.TransportLayerLogic(
                rxfn=_reader(q), txfn=self._tx, address=addr,
                error_handler=self._tp_error, params=dict(_ISOTP_PARAMS))
        for fid in self._queues:
            node.raw_handlers[fid] = self._rx
        self._reset_kind: int | None = None
        self._found_snap: dict[tuple[str, int], dict[str, float]] = {}
        self.calibration: Any = None  # the CalibrateNode while the routine runs
        self._routine = RoutineStatus(RoutineState.NOT_STARTED)
        self.requests = 0
        self.responses = 0
        self.transport_errors = 0
        self.rx_dropped = 0  #: diagnostic frames dropped: the receive queue was full
        self.busy_dropped = 0  #: requests dropped: the previous response was still being sent
        self.refused_starts = 0  #: calibration starts refused (NRC 0x22) while a braking demand stood

    # -- transport

    def _rx(self, msg: can.Message) -> None:
        q = self._queues[msg.arbitration_id]
        if len(q) >= RX_QUEUE:  # a tester ignoring flow control: its frames are counted, not kept
            self.rx_dropped += 1
            return
        q.append(isotp.CanMessage(arbitration_id=msg.arbitration_id, dlc=msg.dlc, data=bytes(msg.data),
                                  extended_id=False))

    def _tx(self, m: isotp.CanMessage) -> None:
        node = self.node
        msg = can.Message(timestamp=node.epoch + node.t, arbitration_id=m.arbitration_id, data=bytes(m.data),
                          is_extended_id=False, check=False)
        try:
            node.bus.send(msg)
            node.stats["tx"] += 1
        except can.CanError:
            node.stats["tx_errors"] += 1

    def _tp_error(self, err: Exception) -> None:
        self.transport_errors += 1
        if self.transport_errors <= ERROR_EVENTS:  # a flood of bad frames must not push the faults out of the log
            more = " (further transport errors are only counted)" if self.transport_errors == ERROR_EVENTS else ""
            self.node.event(self.node.t, "ISOTP_ERROR", "diagnostics", f"{type(err).__name__}: {err}{more}")

    def step(self, t: float) -> None:
        """This period's diagnostics: DTC reports, then the requests that arrived, then the S3 timer. While the
        calibration routine has the valves, the ECU's monitors do not run, so nothing is reported."""
        if self.calibration is None:
            self._report(t)
        out = self._tp[False]
        for functional in (False, True):
            tp = self._tp[functional]
            tp.process(do_tx=False)
            while tp.available():
                request = tp.recv()
                if request is None:
                    break
                if out.transmitting() or not out.tx_queue.empty():
                    # one request at a time (ISO 14229-1): a tester that does not wait for its answer, or never
                    # sends the flow control a long answer needs, gets nothing more until that answer is out
                    self.busy_dropped += 1
                    continue
                self.requests += 1
                response = self.server.handle(bytes(request), t, functional=functional)
                if response is not None:
                    out.send(response)
                    self.responses += 1
        out.process(do_rx=False)
        self.server.tick(t)
        for e in self.server.drain_events():
            self.node.event(t, "UDS", e.kind, e.text)
        if self._reset_kind is not None:
            kind, self._reset_kind = self._reset_kind, None
            for tp in self._tp.values():  # the response went out above; nothing from before the reset after it
                tp.reset()
            for q in self._queues.values():
                q.clear()
            self.node.power_on_reset(t, f"ECUReset 0x{kind:02X}")

    def _report(self, t: float) -> None:
        node = self.node
        mgr = self.dtcs
        snap = self.snapshot()
        running = node.state != 0
        if running:
            f = node.faults
            mgr.report(DtcKey(FaultClass.SENSOR_TIMEOUT, None), bool(f & 1), t, snap)
            mgr.report(DtcKey(FaultClass.E2E_INVALID, None), bool(f & 2), t, snap)
            mgr.report(DtcKey(FaultClass.DEMAND_LOST, None), bool(f & 16), t, snap)
            for ch in range(node.n):
                flag = node.plant_flags.get(f"CommandTimeout{ch + 1}")
                if flag is not None:
                    mgr.report(DtcKey(FaultClass.COMMAND_TIMEOUT, ch + 1), bool(flag), t, snap)
        if node._fresh_for_diag():
            mgr.report(DtcKey(FaultClass.IMPLAUSIBLE, 0), node.master_bad_now, t, snap)
            for ch in range(node.n):
                mgr.report(DtcKey(FaultClass.IMPLAUSIBLE, ch + 1), node.channel_bad_now(ch), t, snap)
        mon = node.monitor
        if mon is not None:
            # a finding holds its channel off at once: the freeze frame shows the period it was found in (the
            # current still on), not the one the DTC's debounce ends in
            for key in mon.found:
                self._found_snap.setdefault(key, snap)
            for key in list(self._found_snap):
                if key not in mon.found:
                    del self._found_snap[key]
            seen = set(mon.results)
            for (cls, sensor), failed in mon.results.items():
                found = (cls, sensor) in mon.found
                mgr.report(DtcKey(FaultClass(cls), sensor), failed or found, t,
                           self._found_snap.get((cls, sensor), snap))
            for cls, sensor in mon.found - seen:
                mgr.report(DtcKey(FaultClass(cls), sensor), True, t, self._found_snap[(cls, sensor)])
        z = node.zero
        if z.state == "learnt":
            for j, bad in enumerate(z.refused):
                mgr.report(DtcKey(FaultClass.ZERO_OFFSET, j), bool(bad), t, snap)
        mgr.tick(t)
        for e in mgr.drain_events():
            node.event(t, "DTC", e.name, f"{e.kind.value} (status 0x{e.status:02X})")
            if e.kind is DtcEventKind.CLEARED:
                key = lookup(e.code).key
                if key.channel is not None:
                    node.forget_fault(t, key.fault.value, key.channel)

    def snapshot(self) -> dict[str, float]:
        """The freeze-frame values of this period (ecu.dtc.SNAPSHOT_SIGNALS), SI."""
        node = self.node
        snap = {"MasterPressure": node.pm, "AmbientTemperature": node.temperature}
        for ch in range(4):
            on = ch < node.n
            snap[f"WheelPressure{ch + 1}"] = node.pw[ch] if on else math.nan
            snap[f"CoilCurrent{ch + 1}"] = node.coil_current[ch] if on else math.nan
        return snap

    def set_gain(self, name: str, value: float) -> int | None:
        """Set parameter ``name`` of every channel's law; 0x31 (out of range) if the law has no such parameter or
        the value is one ``--param`` refuses too (:func:`ecu.base.param_problem`: not finite, negative, a zero
        the law divides by): a diagnostic write must never stop the ECU."""
        from ecu.base import param_problem

        node = self.node
        law = node.ctrls[0]
        if name not in law.params or not math.isfinite(value) \
                or param_problem(name, float(value), law.defaults[name]) is not None:
            return 0x31
        for c in node.ctrls:
            c.params[name] = float(value)
            c.reset()
        node.laws_changed()  # a law may now read its wheel pressures coarse, or no longer (a Python caller's names)
        node.event(node.t, "GAIN", "ecu", f"{name} = {value:g} (written over UDS)")
        return None

    def set_table(self, ch: int, table: CalibrationTable, source: str) -> None:
        """Give channel ``ch``'s law (and the monitors' prior) a new eq (21) table."""
        node = self.node
        tables = list(node.tables)
        tables[ch] = table
        node.tables = tables
        ctrl = node.ctrls[ch]
        ctrl.table = table  # type: ignore[attr-defined]
        forget = getattr(ctrl, "forget_line", None)
        if forget is not None:
            forget()
        ctrl.reset()
        if node.monitor is not None:
            node.monitor.reset_line(ch, table)
        node.table_source = source
        node.event(node.t, "TABLE", f"channel {ch + 1}", f"{table.slope_mA_per_MPa:.2f} mA/MPa + "
                   f"{table.offset * 1e3:.2f} mA ({source})")

    # -- the backend of ecu.uds.UdsServer (SI values)

    def identification(self) -> Identification:
        return self._ident

    def read(self, did: str) -> Sequence[float]:
        node = self.node
        nan = math.nan
        wheels = [node.pw[ch] if ch < node.n else nan for ch in range(4)]
        if did == "master_pressure":
            return (node.pm,)
        if did == "wheel_pressures":
            return wheels
        if did == "coil_currents":
            return [node.coil_current[ch] if ch < node.n else nan for ch in range(4)]
        if did == "temperature":
            return (node.temperature,)
        if did == "active_controller":
            return (node.controller_raw,)
        if did == "ecu_state":
            return (node.state,)
        if did == "ecu_faults":
            return (node.faults & 0x7F,)
        if did == "sensor_zeros":
            z = node.zero
            offs = [0.0 if (z.state != "learnt" or z.refused[j]) else z.offsets[j] for j in range(len(z.offsets))]
            return [*offs, *[nan] * (5 - len(offs))]
        if did.startswith("calibration"):
            ch = int(did[len("calibration"):]) - 1
            table = node.tables[ch] if ch < node.n else None
            return (nan, nan) if table is None else (table.slope, table.offset)
        if did.startswith("gain_"):
            name = did[len("gain_"):]
            return (node.ctrls[0].params.get(name, nan),)
        raise KeyError(did)

    def write(self, did: str, values: Sequence[float]) -> int | None:
        node = self.node
        if did.startswith("calibration"):
            ch = int(did[len("calibration"):]) - 1
            slope, offset = values
            if ch >= node.n or node.tables[ch] is None:
                return 0x31  # no such channel, or a law without a table
            if line_problem(slope, offset) is not None:  # the rule of a table file's lines (hil.tables)
                return 0x31
            self.set_table(ch, CalibrationTable.from_line(slope, offset), "written over UDS")
            return None
        if did.startswith("gain_"):
            name = did[len("gain_"):]
            (value,) = values
            return self.set_gain(name, value)
        return 0x31

    def start_routine(self, routine: str, options: Sequence[float]) -> int | None:
        if routine != "calibrate_valves":
            return 0x31
        node = self.node
        # a braking demand stands: not now. Its frames count while they come, E2E-failing ones too; a demand
        # whose frames stopped DEMAND_STANDS_S ago (a rig gone mid-brake, a valve rig that sends none) no longer
        # does: it would refuse every calibration until a reset
        last = node.last_arrival("BrakePressureDemand")
        live = last is not None and node.epoch + node.t - last < DEMAND_STANDS_S
        braking = [f"{node.demand[ch] / 1e6:.3f} MPa on channel {ch + 1}" for ch in range(node.n) if node.demand[ch]]
        if live and braking:
            self.refused_starts += 1
            if self.refused_starts <= ERROR_EVENTS:  # a tester retrying must not push the faults out of the log
                more = " (further refusals are only counted)" if self.refused_starts == ERROR_EVENTS else ""
                node.event(node.t, "CALIBRATION", "ecu", f"routine refused (NRC 0x22): a braking demand stands "
                           f"({', '.join(braking)}); calibrate with every PressureDemand at 0{more}")
            return 0x22
        mask = int(options[0]) if options else (1 << node.n) - 1
        if mask == 0 or mask >> node.n:
            return 0x31
        from hil.run.calibrate import CalibrateNode

        cal = CalibrateNode(node.bus, node.codec, node.n, epoch=node.epoch)
        cal.raw_handlers = node.raw_handlers  # the tester keeps talking to the ECU while it calibrates
        cal._tx_counter = dict(node._tx_counter)  # type: ignore[attr-defined]  # the plant sees one sender
        self.calibration = cal
        self._mask = mask
        self._routine = RoutineStatus(RoutineState.RUNNING, (math.nan,) * 8)
        node.event(node.t, "CALIBRATION", "ecu", f"routine started (channel mask 0x{mask:02X})")
        return None

    def stop_routine(self, routine: str) -> int | None:
        if routine != "calibrate_valves" or self.calibration is None:
            return 0x24
        self._finish_calibration(self.node.t, stopped=True)
        return None

    def routine_status(self, routine: str) -> RoutineStatus:
        return self._routine

    def request_reset(self, kind: int) -> None:
        self._reset_kind = kind

    def run_calibration(self, t: float) -> None:
        """One period of the calibration sweep, in place of the control laws."""
        cal = self.calibration
        if cal is None:
            return
        if not cal.step(t):
            self._finish_calibration(t, stopped=False)

    def _finish_calibration(self, t: float, stopped: bool) -> None:
        from hil.run.calibrate import fit_channel

        cal, self.calibration = self.calibration, None
        node = self.node
        node._tx_counter.update(cal._tx_counter)
        if stopped or cal.error is not None:
            why = "stopped by the tester" if stopped else str(cal.error)
            self._routine = RoutineStatus(RoutineState.STOPPED if stopped else RoutineState.FAILED, (math.nan,) * 8)
            node.event(t, "CALIBRATION", "ecu", f"routine ended without a table: {why}")
        else:
            try:  # the channels of the mask only: masking out a valve known to be bad is what the mask is for
                fits = {ch: fit_channel(cal.points, ch) for ch in range(node.n) if self._mask >> ch & 1}
            except Exception as err:  # too few usable points: the routine failed, the laws keep their tables
                self._routine = RoutineStatus(RoutineState.FAILED, (math.nan,) * 8)
                node.event(t, "CALIBRATION", "ecu", f"routine failed: {err}")
            else:
                results: list[float] = []
                for ch in range(4):
                    if ch < node.n and self._mask >> ch & 1:
                        table = fits[ch]["table"]
                        if node.tables[ch] is not None:
                            self.set_table(ch, table, "calibrated by routine 0x0301")
                        results += [table.slope, table.offset]
                    else:
                        results += [math.nan, math.nan]
                self._routine = RoutineStatus(RoutineState.COMPLETED, tuple(results))
                node.event(t, "CALIBRATION", "ecu", "routine completed: " + ", ".join(
                    f"channel {ch + 1} {results[2 * ch] * 1e9:.2f} mA/MPa + {results[2 * ch + 1] * 1e3:.2f} mA"
                    for ch in range(node.n) if not math.isnan(results[2 * ch])))
        node.power_on_reset(t, "after the calibration routine")

    def report(self) -> dict[str, Any]:
        """For the node's summary: every DTC that has failed since the last clear, with its status."""
        return {"requests": self.requests, "responses": self.responses, "transport_errors": self.transport_errors,
                "rx_dropped": self.rx_dropped, "busy_dropped": self.busy_dropped,
                "refused_calibration_starts": self.refused_starts,
                "session": self.server.session,
                "dtcs": [{"code": f"{r.entry.display}", "name": r.entry.name, "status": f"0x{r.status:02X}"}
                         for r in self.dtcs.records() if r.status & 0x2C]}
