"""Diagnostic trouble codes: the ECU's catalogue, its ISO 14229-1 status bits, debounce and freeze frames.

The catalogue (:data:`CATALOGUE`) is data: one DTC per fault class and channel, 3-byte codes in the SAE J2012 /
ISO 15031-6 style (a 2-byte chassis code ``C1xxx``, manufacturer controlled, plus a failure type byte with its
J2012 meaning). ``docs/diagnostics.md`` is generated from it (:func:`catalogue_markdown`, :func:`status_markdown`).

Base codes: C1010 the master pressure sensor and C1011..C1014 wheel pressure sensors 1..4 (their signal faults),
C1050..C1054 the same sensors' zero points (the zero learnt at standstill), C1020 the pressure sensor frame
(PlantPressures), C1030 the pressure demand frame (BrakePressureDemand), C1041..C1044 inlet valves 1..4 (their
command as the plant receives it). Failure type bytes (:data:`FTB_MEANINGS`, meanings from the SAE J2012-DA
list): 0x87 missing message, 0x83 value of signal protection calculation incorrect (the E2E CRC/counter check),
0x08 bus signal / message failures (demand missing or invalid), 0x64 signal plausibility failure, 0x2A signal
stuck in range, 0x28 signal bias level out of range / zero adjustment failure (bias, and the zero point). J2012
has no drift type: drift uses 0x62 signal compare failure, the nearest (the monitor compares the sensor with the
model), marked as such in the table. U-codes would be the alternative for the frame faults; they are C-codes
here because what fails for the brake is its pressure signal or demand, and the FTB says it was the message.

A DTC is named by a :data:`DtcRef`: its :class:`DtcKey` ``(fault class, channel)``, its 24-bit code or its short
name (``"wheel1_stuck"``). Channels: 0 the master pressure sensor, 1..4 the wheels (sensor, inlet valve, wheel
cylinder of that brake); bus-level faults (sensor timeout, E2E invalid, demand lost) have channel ``None``.

:class:`DtcManager` keeps the status byte of every DTC (ISO 14229-1:2013 annex D.2):

* **Reporting.** Each monitor reports its test result once per monitoring cycle (the ECU's 10 ms period) with
  :meth:`DtcManager.report`; a monitor that does not report has not tested this cycle (its DTC keeps its state).
* **Debounce** (AUTOSAR Dem counter-based): an internal counter steps +2 on a failed report and -1 on a passed
  one, limits +-10; a failed report while the counter is negative first jumps it to 0. testFailed sets at +10 and
  clears at -10. So from any passed state a DTC fails after exactly 5 consecutive failed periods (50 ms: a
  single-period flicker of a monitor at its threshold never enters fault memory, while every monitor of the ECU
  has already filtered its own signal), and heals after exactly 20 consecutive passed periods from the failed
  state (200 ms: a fault present in more than a third of the periods, an intermittent contact, stays failed
  instead of toggling; one present half the time reaches +10 within 17 periods). A test completes (the
  testNotCompleted bits clear) when the counter reaches either limit: 10 passed periods from a fresh start.
  :attr:`DtcRecord.fdc` gives the counter on AUTOSAR's -128..127 fault detection counter scale.
* **Confirmation:** confirmedDTC sets when testFailed has held continuously for ``confirm_time`` (0.5 s, 50
  periods, counted from the first qualified failure of the operation cycle) or when the DTC fails in an operation
  cycle that began with pendingDTC set (the second failing cycle, as ISO 14229-1 D.2 describes for a two-trip
  confirmation). 0.5 s keeps a bus glitch the rig heals at once in pending only, and confirms a sensor that
  stays faulty within one HIL run. :meth:`DtcManager.tick` confirms DTCs whose monitor stopped reporting (a
  channel in its safe state); call it once per period after the reports.
* **pendingDTC** sets with testFailed and clears at the start of an operation cycle after a cycle in which the
  test completed and never failed (ISO 14229-1 D.2, bit 2); a cycle in which the test did not complete keeps it.
* **Operation cycles:** :meth:`DtcManager.new_operation_cycle` (power-on, ECUReset) clears
  testFailedThisOperationCycle, sets testNotCompletedThisOperationCycle and resets the debounce counter
  (AUTOSAR); testFailed keeps its value until the test passes or a clear.
* **Clear:** :meth:`DtcManager.clear` sets the status back to 0x50 (testNotCompletedSinceLastClear |
  testNotCompletedThisOperationCycle) and deletes the freeze frame, debounce counter and occurrence counter.
* **Occurrence counter:** the number of testFailed rising edges since the last clear (saturating at 255).
* **Aging** is not implemented: confirmedDTC stays until a clear.

Status availability mask :data:`STATUS_AVAILABILITY_MASK` = 0x7F: every bit but warningIndicatorRequested,
because the ECU drives no warning lamp (no frame of the DBC carries one), so that bit is always 0.

**Freeze frame** (snapshot record 0x01): captured at the first testFailed rising edge since the last clear, from
the ``snapshot`` passed with that report: the values named by :data:`SNAPSHOT_SIGNALS` (the DBC signal names,
SI: Pa, A, degC; master, all four wheels and coil currents, so one snapshot per period serves every DTC) plus
the report's time [s]. A missing value is stored as NaN. The UDS layer (:mod:`ecu.uds`) encodes it as DIDs.

**Events** (:class:`DtcEvent`: failed, confirmed, healed, cleared) are recorded in order; the node drains them
with :meth:`DtcManager.drain_events` once per period (they include clears a tester made through UDS) and writes
them to its event log.

Pure: no clock (time comes in as seconds), no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

__all__ = [
    "ALL_DTCS", "CATALOGUE", "CDTC", "FTB_MEANINGS", "PDTC", "SNAPSHOT_SIGNALS", "STATUS_AVAILABILITY_MASK",
    "STATUS_BITS", "TF", "TFSLC", "TFTOC", "TNCSLC", "TNCTOC", "WIR", "Debounce", "DtcEntry", "DtcEvent",
    "DtcEventKind", "DtcKey", "DtcManager", "DtcRecord", "DtcRef", "FaultClass", "FreezeFrame", "catalogue_markdown",
    "dtc_display", "lookup", "status_markdown",
]

# ISO 14229-1:2013 D.2 status bits
TF, TFTOC, PDTC, CDTC, TNCSLC, TFSLC, TNCTOC, WIR = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x80
#: (bit, ISO name, supported here)
STATUS_BITS: tuple[tuple[int, str, bool], ...] = (
    (TF, "testFailed", True),
    (TFTOC, "testFailedThisOperationCycle", True),
    (PDTC, "pendingDTC", True),
    (CDTC, "confirmedDTC", True),
    (TNCSLC, "testNotCompletedSinceLastClear", True),
    (TFSLC, "testFailedSinceLastClear", True),
    (TNCTOC, "testNotCompletedThisOperationCycle", True),
    (WIR, "warningIndicatorRequested", False),  # the ECU drives no warning lamp
)
STATUS_AVAILABILITY_MASK = sum(bit for bit, _, supported in STATUS_BITS if supported)  #: 0x7F
STATUS_AFTER_CLEAR = TNCSLC | TNCTOC  #: 0x50
ALL_DTCS = 0xFFFFFF  #: groupOfDTC "all groups" (ISO 14229-1 D.1)


class FaultClass(Enum):
    """What a monitor of the ECU detects."""

    SENSOR_TIMEOUT = "sensor_timeout"  #: PlantPressures missing
    E2E_INVALID = "e2e_invalid"  #: PlantPressures' E2E state machine INVALID (CRC or counter)
    DEMAND_LOST = "demand_lost"  #: BrakePressureDemand missing or invalid
    IMPLAUSIBLE = "implausible"  #: range check of a pressure
    STUCK = "stuck"  #: a sensor holding its value while the model says the pressure moves
    BIAS = "bias"  #: a sensor offset from the model's prediction
    DRIFT = "drift"  #: a sensor whose offset from the model grows
    COMMAND_TIMEOUT = "command_timeout"  #: the plant's CommandTimeoutN: it had no valid ValveCommand
    ZERO_OFFSET = "zero_offset"  #: the zero learnt at standstill out of bounds (refused)


class DtcKey(NamedTuple):
    """(fault class, channel): channel 0 the master sensor, 1..4 a wheel, None for a bus-level fault."""

    fault: FaultClass
    channel: int | None


#: how a DTC is named in calls: its key, its 24-bit code or its short name
DtcRef = DtcKey | int | str

#: SAE J2012-DA / ISO 15031-6 failure type bytes used here, with their standard meaning
FTB_MEANINGS: dict[int, str] = {
    0x08: "bus signal / message failures",
    0x28: "signal bias level out of range / zero adjustment failure",
    0x2A: "signal stuck in range",
    0x62: "signal compare failure",
    0x64: "signal plausibility failure",
    0x83: "value of signal protection calculation incorrect",
    0x87: "missing message",
}


@dataclass(frozen=True)
class DtcEntry:
    """One DTC of the catalogue."""

    code: int  #: 24 bits: chassis code (2 bytes) << 8 | failure type byte
    name: str  #: short name, e.g. ``wheel1_stuck``
    fault: FaultClass
    channel: int | None
    text: str  #: what it means, for a workshop
    #: True where the FTB's standard meaning says exactly what the monitor finds; False where it is the nearest
    ftb_exact: bool = True

    @property
    def key(self) -> DtcKey:
        return DtcKey(self.fault, self.channel)

    @property
    def ftb(self) -> int:
        return self.code & 0xFF

    @property
    def display(self) -> str:
        return dtc_display(self.code)


def dtc_display(code: int) -> str:
    """A 24-bit DTC as SAE J2012 writes it: ``0x50112A`` -> ``C1011-2A``."""
    hi = code >> 8
    return f"{'PCBU'[hi >> 14]}{(hi >> 12) & 0x3}{hi & 0xFFF:03X}-{code & 0xFF:02X}"


def _c(base: int) -> int:
    """SAE J2012 chassis code ``C<base as 4 hex digits>`` as its 2 bytes (C = 0b01 in the top two bits)."""
    return 0x4000 | base


_SENSOR = {0: "master pressure sensor", **{n: f"wheel pressure sensor {n}" for n in range(1, 5)}}
_SENSOR_NAME = {0: "master", **{n: f"wheel{n}" for n in range(1, 5)}}


def _catalogue() -> tuple[DtcEntry, ...]:
    out = [
        DtcEntry(_c(0x1020) << 8 | 0x87, "sensor_timeout", FaultClass.SENSOR_TIMEOUT, None,
                 "pressure sensor frame (PlantPressures) missing: no frame within the receiver's timeout"),
        DtcEntry(_c(0x1020) << 8 | 0x83, "e2e_invalid", FaultClass.E2E_INVALID, None,
                 "pressure sensor frame (PlantPressures) invalid: E2E check (CRC-8 or alive counter) failed"),
        DtcEntry(_c(0x1030) << 8 | 0x08, "demand_lost", FaultClass.DEMAND_LOST, None,
                 "pressure demand frame (BrakePressureDemand) missing or invalid"),
    ]
    sensor_faults = (
        (FaultClass.IMPLAUSIBLE, 0x64, "implausible", True, "value outside its plausible range"),
        (FaultClass.STUCK, 0x2A, "stuck", True, "reading stuck while the pressure is moving"),
        (FaultClass.BIAS, 0x28, "bias", True, "reading offset from the model's prediction"),
        (FaultClass.DRIFT, 0x62, "drift", False, "reading drifting away from the model's prediction"),
    )
    for fault, ftb, short, exact, what in sensor_faults:
        out += [DtcEntry(_c(0x1010 + ch) << 8 | ftb, f"{_SENSOR_NAME[ch]}_{short}", fault, ch,
                         f"{_SENSOR[ch]}: {what}", exact) for ch in range(5)]
    out += [DtcEntry(_c(0x1050 + ch) << 8 | 0x28, f"{_SENSOR_NAME[ch]}_zero_offset", FaultClass.ZERO_OFFSET, ch,
                     f"{_SENSOR[ch]} zero point: the zero learnt at standstill is out of bounds (refused)")
            for ch in range(5)]
    out += [DtcEntry(_c(0x1040 + ch) << 8 | 0x87, f"valve{ch}_command_timeout", FaultClass.COMMAND_TIMEOUT, ch,
                     f"inlet valve {ch} command: the plant reports no valid ValveCommand (CommandTimeout{ch})")
            for ch in range(1, 5)]
    return tuple(out)


CATALOGUE: tuple[DtcEntry, ...] = _catalogue()
_BY_KEY = {e.key: e for e in CATALOGUE}
_BY_CODE = {e.code: e for e in CATALOGUE}
_BY_NAME = {e.name: e for e in CATALOGUE}


def lookup(ref: DtcRef, catalogue: Iterable[DtcEntry] = CATALOGUE) -> DtcEntry:
    """The entry of a DTC by key ``(fault class, channel)``, 24-bit code or short name; KeyError if unknown."""
    entries = tuple(catalogue)
    if entries == CATALOGUE:
        by_key, by_code, by_name = _BY_KEY, _BY_CODE, _BY_NAME
    else:
        by_key, by_code = {e.key: e for e in entries}, {e.code: e for e in entries}
        by_name = {e.name: e for e in entries}
    found = (by_name.get(ref) if isinstance(ref, str) else by_key.get(ref) if isinstance(ref, tuple)
             else by_code.get(ref))
    if found is None:
        raise KeyError(f"no DTC {ref!r} in the catalogue (a name such as 'wheel1_stuck', a 24-bit code, or "
                       f"DtcKey(FaultClass, channel): channel 0..4 for sensor faults, 1..4 for command timeouts, "
                       f"None for bus-level faults)")
    return found


def catalogue_markdown(catalogue: Iterable[DtcEntry] = CATALOGUE) -> str:
    """The catalogue as a markdown table (for ``docs/diagnostics.md``)."""
    rows = ["| DTC | code | name | fault class | channel | failure type (SAE J2012) | meaning |",
            "|---|---|---|---|---|---|---|"]
    for e in catalogue:
        ftb = f"{e.ftb:02X} {FTB_MEANINGS.get(e.ftb, '?')}" + ("" if e.ftb_exact else " (nearest)")
        ch = "bus" if e.channel is None else "master" if e.channel == 0 else str(e.channel)
        rows.append(f"| {e.display} | 0x{e.code:06X} | `{e.name}` | {e.fault.value} | {ch} | {ftb} | {e.text} |")
    return "\n".join(rows) + "\n"


def status_markdown() -> str:
    """The status bits and which of them the ECU supports, as a markdown table."""
    rows = ["| bit | mask | ISO 14229-1 name | supported |", "|---|---|---|---|"]
    rows += [f"| {bit.bit_length() - 1} | 0x{bit:02X} | {name} | {'yes' if ok else 'no (always 0)'} |"
             for bit, name, ok in STATUS_BITS]
    return "\n".join(rows) + "\n"


#: the freeze frame's values: DBC signal names, SI units (Pa, A, degC); the time of the report is stored too
SNAPSHOT_SIGNALS: tuple[str, ...] = (
    "MasterPressure", *(f"WheelPressure{n}" for n in range(1, 5)), *(f"CoilCurrent{n}" for n in range(1, 5)),
    "AmbientTemperature",
)


@dataclass(frozen=True)
class FreezeFrame:
    """Snapshot record 0x01: the values at a DTC's first failure since the last clear (SI; NaN if unknown)."""

    t: float  #: time of the failing report [s]
    values: Mapping[str, float]  #: every name of :data:`SNAPSHOT_SIGNALS`

    @classmethod
    def capture(cls, t: float, snapshot: Mapping[str, float] | None) -> FreezeFrame:
        got = snapshot or {}
        return cls(t, {name: float(got.get(name, math.nan)) for name in SNAPSHOT_SIGNALS})


@dataclass(frozen=True)
class Debounce:
    """Counter-based debounce (AUTOSAR Dem style); the defaults give fail after 5 periods, heal after 20."""

    step_up: int = 2  #: counter step of a failed report
    step_down: int = 1  #: counter step of a passed report
    limit: int = 10  #: testFailed at +limit, passed (healed) at -limit

    def __post_init__(self) -> None:
        if min(self.step_up, self.step_down, self.limit) < 1:
            raise ValueError("debounce steps and limit must be whole numbers >= 1")

    @property
    def fail_periods(self) -> int:
        """Consecutive failed reports from a passed state (counter <= 0) to testFailed."""
        return -(-self.limit // self.step_up)

    @property
    def heal_periods(self) -> int:
        """Consecutive passed reports from the failed state (+limit) to healed."""
        return -(-2 * self.limit // self.step_down)


class DtcEventKind(Enum):
    FAILED = "failed"  #: testFailed 0 -> 1
    CONFIRMED = "confirmed"  #: confirmedDTC 0 -> 1
    HEALED = "healed"  #: testFailed 1 -> 0
    CLEARED = "cleared"  #: cleared by ClearDiagnosticInformation (only DTCs that had failed since the last clear)


@dataclass(frozen=True)
class DtcEvent:
    """A transition of one DTC, for the node's event log."""

    kind: DtcEventKind
    code: int
    name: str
    t: float | None  #: [s]; None for a clear made without a time
    status: int  #: status byte after the transition

    @property
    def text(self) -> str:
        return f"DTC {dtc_display(self.code)} {self.name} {self.kind.value} (status 0x{self.status:02X})"


@dataclass
class DtcRecord:
    """The fault memory of one DTC."""

    entry: DtcEntry
    status: int = STATUS_AFTER_CLEAR
    counter: int = 0  #: debounce counter, -limit..+limit
    occurrences: int = 0
    freeze_frame: FreezeFrame | None = None
    fail_since: float | None = None  #: first qualified failure of this cycle while testFailed held [s]
    pending_at_cycle_start: bool = False
    limit: int = field(default=10, repr=False)

    @property
    def fdc(self) -> int:
        """The debounce counter on AUTOSAR's fault detection counter scale, -128..127."""
        scale = 127 if self.counter > 0 else 128
        return round(self.counter * scale / self.limit)


EVENT_HISTORY = 1000  #: events kept for a node that does not drain them (oldest dropped first)


class DtcManager:
    """Status, debounce, confirmation, freeze frame and events of every DTC of a catalogue (module docstring).

    Parameters: ``catalogue`` the DTCs (default :data:`CATALOGUE`); ``debounce`` the counter rule;
    ``confirm_time`` [s] how long testFailed holds before confirmedDTC (``math.inf``: only at the second
    failing operation cycle).
    """

    def __init__(self, catalogue: Iterable[DtcEntry] = CATALOGUE, debounce: Debounce = Debounce(),
                 confirm_time: float = 0.5) -> None:
        self.catalogue = tuple(catalogue)
        if len({e.code for e in self.catalogue}) != len(self.catalogue):
            raise ValueError("DTC codes must be unique")
        self.debounce = debounce
        self.confirm_time = confirm_time
        self._records = {e.code: DtcRecord(e, limit=debounce.limit) for e in self.catalogue}
        self._by_ref: dict[DtcRef, DtcRecord] = {}
        self._events: deque[DtcEvent] = deque(maxlen=EVENT_HISTORY)

    # --- queries -------------------------------------------------------------------------------------------
    def entry(self, ref: DtcRef) -> DtcEntry:
        return lookup(ref, self.catalogue)

    def record(self, ref: DtcRef) -> DtcRecord:
        r = self._by_ref.get(ref)
        if r is None:  # resolved once per reference: a report per DTC and period must stay cheap
            r = self._records[self.entry(ref).code]
            self._by_ref[ref] = r
        return r

    def status(self, ref: DtcRef) -> int:
        return self.record(ref).status

    def records(self) -> list[DtcRecord]:
        """Every DTC's record, in catalogue order."""
        return list(self._records.values())

    def by_status_mask(self, mask: int) -> list[DtcRecord]:
        """The DTCs whose status has any bit of ``mask`` (and of the availability mask) set."""
        mask &= STATUS_AVAILABILITY_MASK
        return [r for r in self._records.values() if r.status & mask]

    def codes_in_group(self, group: int) -> tuple[int, ...]:
        """The DTCs a groupOfDTC names: all for :data:`ALL_DTCS`, one for its own code, none otherwise."""
        if group == ALL_DTCS:
            return tuple(self._records)
        return (group,) if group in self._records else ()

    def drain_events(self) -> list[DtcEvent]:
        """The transitions since the last call, oldest first (the node logs them)."""
        out = list(self._events)
        self._events.clear()
        return out

    # --- monitors ------------------------------------------------------------------------------------------
    def report(self, ref: DtcRef, failed: bool, t: float, snapshot: Mapping[str, float] | None = None) -> None:
        """One monitoring cycle's test result of one DTC at time ``t`` [s]; ``snapshot`` (SI values named by
        :data:`SNAPSHOT_SIGNALS`) is stored as the freeze frame if this report is the first failure since the
        last clear."""
        r = self.record(ref)
        d = self.debounce
        if not failed and r.counter == -d.limit and not r.status & (TF | TNCSLC | TNCTOC):
            return  # passed again, nothing left to change (the common case, every period)
        if failed:
            r.counter = min(max(r.counter, 0) + d.step_up, d.limit)
            if r.counter >= d.limit:
                self._failed(r, t, snapshot)
        else:
            r.counter = max(r.counter - d.step_down, -d.limit)
            if r.counter <= -d.limit:
                r.status &= ~(TNCSLC | TNCTOC)
                if r.status & TF:
                    r.status &= ~TF
                    r.fail_since = None
                    self._event(DtcEventKind.HEALED, r, t)
        self._confirm_by_time(r, t)

    def _failed(self, r: DtcRecord, t: float, snapshot: Mapping[str, float] | None) -> None:
        rising = not r.status & TF
        first_this_cycle = not r.status & TFTOC
        r.status = (r.status | TF | TFTOC | PDTC | TFSLC) & ~(TNCSLC | TNCTOC)
        if rising:
            r.occurrences = min(r.occurrences + 1, 255)
            if r.freeze_frame is None:
                r.freeze_frame = FreezeFrame.capture(t, snapshot)
            self._event(DtcEventKind.FAILED, r, t)
        if r.fail_since is None:
            r.fail_since = t
        if first_this_cycle and r.pending_at_cycle_start:
            self._confirm(r, t)

    def _confirm_by_time(self, r: DtcRecord, t: float) -> None:
        if r.status & TF and r.fail_since is not None and t - r.fail_since >= self.confirm_time - 1e-9:
            self._confirm(r, t)

    def _confirm(self, r: DtcRecord, t: float) -> None:
        if not r.status & CDTC:
            r.status |= CDTC
            self._event(DtcEventKind.CONFIRMED, r, t)

    def tick(self, t: float) -> None:
        """Once per period after the reports: confirms by time the DTCs whose monitors did not report."""
        for r in self._records.values():
            self._confirm_by_time(r, t)

    # --- cycles and clearing -------------------------------------------------------------------------------
    def new_operation_cycle(self) -> None:
        """Start an operation cycle (power-on, ECUReset): pendingDTC clears where the last cycle completed the
        test without a failure; testFailedThisOperationCycle clears, testNotCompletedThisOperationCycle sets;
        the debounce counter starts again at 0."""
        for r in self._records.values():
            if not r.status & (TFTOC | TNCTOC):
                r.status &= ~PDTC
            r.status = (r.status & ~TFTOC) | TNCTOC
            r.counter = 0
            r.fail_since = None
            r.pending_at_cycle_start = bool(r.status & PDTC)

    def clear(self, group: int = ALL_DTCS, t: float | None = None) -> int:
        """ClearDiagnosticInformation of a groupOfDTC (:data:`ALL_DTCS` or one DTC's code): status 0x50,
        freeze frame, debounce and occurrence counters deleted. Returns how many DTCs it cleared; KeyError for a
        group that names no DTC."""
        codes = self.codes_in_group(group)
        if not codes:
            raise KeyError(f"groupOfDTC 0x{group:06X} names no DTC (0xFFFFFF for all, or one DTC's code)")
        for code in codes:
            r = self._records[code]
            had = bool(r.status & (TF | TFTOC | PDTC | CDTC | TFSLC)) or r.freeze_frame is not None
            self._records[code] = DtcRecord(r.entry, limit=self.debounce.limit)
            self._by_ref.clear()  # the references resolve to the new records
            if had:
                self._event(DtcEventKind.CLEARED, self._records[code], t)
        return len(codes)

    def _event(self, kind: DtcEventKind, r: DtcRecord, t: float | None) -> None:
        self._events.append(DtcEvent(kind, r.entry.code, r.entry.name, t, r.status))
