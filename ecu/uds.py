"""The ECU's UDS server (ISO 14229-1:2013): requests in as bytes, responses out as bytes, no transport, no clock.

Wiring (the node's side): can-isotp carries the requests on 0x740 (physical) and 0x7DF (functional) and the
responses on 0x748. Per received request call ``server.handle(payload, now, functional=(id == 0x7DF))`` and send
what it returns (``None``: send nothing); call ``server.tick(now)`` once per ECU period (the S3 server timer);
drain :meth:`UdsServer.drain_events` and ``dtcs.drain_events()`` into the event log. ``now`` is the node's time
[s], the same clock the DTC reports use. After an ECUReset response was sent, perform the reset the backend's
``request_reset`` asked for (the server has already started a new operation cycle and gone to the default
session: do not start another cycle for it).

Services (session: D default, E extended):

=====  =================================  =====================================================================
 SID   service                            sub-functions / notes
=====  =================================  =====================================================================
 0x10  DiagnosticSessionControl (D, E)    0x01 default, 0x03 extended; 0x02 programming -> NRC 0x12 (there is no
                                          boot loader). Response: P2server_max 50 ms, P2*server_max 5000 ms in
                                          10 ms units. Leaving the extended session stops a running routine.
 0x11  ECUReset (D, E)                    0x01 hardReset, 0x03 softReset: response, new operation cycle, default
                                          session, then the backend's reset.
 0x3E  TesterPresent (D, E)               0x00 (0x80: no response); restarts S3 as every request does.
 0x22  ReadDataByIdentifier (D, E)        one or more DIDs of :data:`DIDS`; unsupported DIDs are left out of the
                                          answer, NRC 0x31 if none is supported (ISO 14229-1 10.2.2).
 0x2E  WriteDataByIdentifier (E)          the DIDs of :data:`DIDS` with write sessions; in the default session
                                          NRC 0x7F (serviceNotSupportedInActiveSession): the service exists only
                                          in the extended session. Read-only DID: 0x31; NaN/inf or the backend's
                                          range check: 0x31.
 0x19  ReadDTCInformation (D, E)          0x01, 0x02, 0x03, 0x04 (records 0x01 and 0xFF), 0x0A.
 0x14  ClearDiagnosticInformation (D, E)  0xFFFFFF or one DTC's code; any other group 0x31.
 0x31  RoutineControl (D, E)              :data:`ROUTINES`; 0x01 start and 0x02 stop in the extended session
                                          only (NRC 0x7E in the default one), 0x03 results in both. Start of a
                                          running routine, stop of one not running, results of one never
                                          started: 0x24; the backend may refuse a start with 0x22.
=====  =================================  =====================================================================

NRC order (ISO 14229-1:2013 7.5): 0x11 unknown service, 0x7F service not in this session, 0x13 a request too
short for its sub-function, 0x12 unknown sub-function, 0x7E sub-function not in this session, then the
service's own checks, length (0x13) first, then 0x31 / 0x24 / 0x22. A positive response over the ISO-TP limit
(4095 bytes) becomes 0x14. The suppressPosRspMsgIndicationBit (bit 7 of the sub-function of 0x10, 0x11, 0x3E,
0x31) suppresses positive responses only. For a functional request NRCs 0x11, 0x12, 0x31, 0x7E and 0x7F are
not sent (ISO 14229-1 7.5.3).

Data: every DID is a :class:`Did` of :data:`DIDS` (number, name, fields with their encoding, scaling and unit,
sessions), the routines :data:`ROUTINES`; :func:`did_markdown` and :func:`routine_markdown` render them for
the docs and a client's codecs can be built from the same fields. The backend (:class:`UdsBackend`) speaks SI
only: this module does every byte. The freeze frame of a DTC (snapshot record 0x01) is the DIDs of
:data:`SNAPSHOT_DIDS` frozen at its first failure, encoded as the live DIDs are.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol

import numpy as np

from core.errors import ConfigError
from core.units import MA, MPA, MS
from ecu.dtc import STATUS_AVAILABILITY_MASK, DtcManager, DtcRecord

__all__ = [
    "DEFAULT", "DIDS", "EXTENDED", "GAINS", "ISOTP_MAX", "PROGRAMMING", "ROUTINES", "SNAPSHOT_DIDS", "Did",
    "Field", "Identification", "Nrc", "Routine", "RoutineState", "RoutineStatus", "UdsBackend", "UdsEvent",
    "UdsServer", "did_markdown", "routine_markdown",
]

DEFAULT, PROGRAMMING, EXTENDED = 0x01, 0x02, 0x03
SESSION_NAMES = {DEFAULT: "default", PROGRAMMING: "programming", EXTENDED: "extended"}
BOTH, EXT = frozenset({DEFAULT, EXTENDED}), frozenset({EXTENDED})
P2_SERVER_MAX = 0.050  #: [s]
P2_STAR_SERVER_MAX = 5.0  #: [s]
S3_SERVER = 5.0  #: [s] without a request before a non-default session falls back to the default one
ISOTP_MAX = 4095  #: largest ISO-TP (classic CAN) payload [bytes]


class Nrc(IntEnum):
    """The negative response codes this server sends (ISO 14229-1 A.1)."""

    SERVICE_NOT_SUPPORTED = 0x11
    SUB_FUNCTION_NOT_SUPPORTED = 0x12
    INCORRECT_MESSAGE_LENGTH = 0x13
    RESPONSE_TOO_LONG = 0x14
    CONDITIONS_NOT_CORRECT = 0x22
    REQUEST_SEQUENCE_ERROR = 0x24
    REQUEST_OUT_OF_RANGE = 0x31
    SUB_FUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7E
    SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7F


#: NRCs never sent to a functional request (ISO 14229-1:2013 7.5.3)
FUNCTIONAL_SUPPRESSED = frozenset({0x11, 0x12, 0x31, 0x7E, 0x7F})


@dataclass(frozen=True)
class Field:
    """One value inside a DID: big-endian ``dtype`` (numpy: ``>u1 >i2 >u2 >u4 >f4 >f8``); an integer's raw
    count is the value in ``unit`` divided by ``scale``, and ``si`` is SI per ``unit`` (1e6 for MPa). Integers
    saturate; their not-available code (NaN) is the most negative value of a signed type and the largest of an
    unsigned one, so the valid range of an int16 is -32767..32767."""

    name: str
    dtype: str
    scale: float = 1.0
    unit: str = ""
    si: float = 1.0

    @property
    def size(self) -> int:
        return int(np.dtype(self.dtype).itemsize)

    @property
    def is_float(self) -> bool:
        return bool(np.dtype(self.dtype).kind == "f")

    def _limits(self) -> tuple[int, int, int]:
        """(lowest valid, highest valid, not available) raw values of an integer field."""
        info = np.iinfo(np.dtype(self.dtype))
        lo, hi = int(info.min), int(info.max)
        return (lo + 1, hi, lo) if lo < 0 else (lo, hi - 1, hi)

    def encode(self, value: float) -> bytes:
        """SI value -> bytes."""
        if self.is_float:
            return np.array(value / self.si, dtype=self.dtype).tobytes()
        lo, hi, na = self._limits()
        if math.isnan(value):
            raw = na
        else:
            scaled = value / self.si / self.scale
            raw = lo if scaled < lo else hi if scaled > hi else round(scaled)
        signed = np.dtype(self.dtype).kind == "i"
        return raw.to_bytes(self.size, "big", signed=signed)

    def decode(self, data: bytes) -> float:
        """Bytes -> SI value (NaN for the not-available code)."""
        if self.is_float:
            return float(np.frombuffer(data, dtype=self.dtype)[0]) * self.si
        raw = int.from_bytes(data, "big", signed=np.dtype(self.dtype).kind == "i")
        return math.nan if raw == self._limits()[2] else raw * self.scale * self.si

    def describe(self) -> str:
        kind = {"u": "uint", "i": "int", "f": "float"}[np.dtype(self.dtype).kind] + str(8 * self.size)
        scaling = "" if self.is_float or self.scale == 1 else f" x {self.scale:g}"
        return f"{self.name}: {kind}{scaling}{' ' + self.unit if self.unit else ''}"


BACKEND, SERVER, IDENT = "backend", "server", "identification"


@dataclass(frozen=True)
class Did:
    """A data identifier: its fields in order (or an ASCII string of ``ascii`` bytes, padded with spaces),
    where its value comes from (the backend, the server itself, the identification) and its sessions."""

    did: int
    name: str
    text: str
    fields: tuple[Field, ...] = ()
    ascii: int = 0
    source: str = BACKEND
    read: frozenset[int] = BOTH
    write: frozenset[int] = frozenset()

    @property
    def size(self) -> int:
        return self.ascii or sum(f.size for f in self.fields)

    def encode(self, values: Sequence[float]) -> bytes:
        if len(values) != len(self.fields):
            raise ValueError(f"DID 0x{self.did:04X} {self.name} has {len(self.fields)} values, got {len(values)}")
        return b"".join(f.encode(float(v)) for f, v in zip(self.fields, values))

    def decode(self, data: bytes) -> tuple[float, ...]:
        out, at = [], 0
        for f in self.fields:
            out.append(f.decode(data[at:at + f.size]))
            at += f.size
        return tuple(out)


def _p(name: str, scale: float = 0.001) -> Field:
    return Field(name, ">i2", scale, "MPa", MPA)


def _i(name: str) -> Field:
    return Field(name, ">i2", 0.1, "mA", MA)


#: controller parameters writable one per DID (0x0210 + index), float64 in the law's own units (as ``--param``)
GAINS: tuple[str, ...] = ("lam", "k", "eta", "phi", "i0", "d_gain", "ff_ref", "lead_s", "kp", "ki", "g", "i_on")
_CH = range(1, 5)

DIDS: tuple[Did, ...] = (
    Did(0xF186, "active_session", "active diagnostic session: 0x01 default, 0x03 extended",
        (Field("session", ">u1"),), source=SERVER),
    Did(0xF187, "spare_part_number", "vehicle manufacturer spare part number", ascii=16, source=IDENT),
    Did(0xF18C, "serial_number", "ECU serial number", ascii=16, source=IDENT),
    Did(0xF190, "vin", "vehicle identification number (supported when the backend gives one)", ascii=17,
        source=IDENT),
    Did(0xF195, "software_version", "system supplier ECU software version", ascii=16, source=IDENT),
    Did(0x0100, "ecu_time", "the ECU's time", (Field("time", ">u4", 1.0, "ms", MS),), source=SERVER),
    Did(0x0101, "master_pressure", "master pressure as the ECU reads it", (_p("MasterPressure"),)),
    Did(0x0102, "wheel_pressures", "wheel pressures 1..4", tuple(_p(f"WheelPressure{n}") for n in _CH)),
    Did(0x0103, "coil_currents", "coil currents 1..4 the plant reports", tuple(_i(f"CoilCurrent{n}") for n in _CH)),
    Did(0x0104, "temperature", "ambient temperature", (Field("AmbientTemperature", ">i2", 0.1, "degC"),)),
    Did(0x0110, "active_controller", "controller in charge, as DBC ActiveController (0 none, 1 pwm, 2 ol-lpd, "
        "3 smc, 4 smc-lpd, 5 smc-lpd-printed, 6 smc-lpd-adaptive)", (Field("ActiveController", ">u1"),)),
    Did(0x0111, "ecu_state", "ECU state as DBC EcuState (0 init, 1 run, 2 safe)", (Field("EcuState", ">u1"),)),
    Did(0x0112, "ecu_faults", "fault flags as DBC EcuFaults", (Field("EcuFaults", ">u1"),)),
    Did(0x0120, "sensor_zeros", "zeros learnt at standstill: master, wheels 1..4 (0 when refused or not learnt)",
        (_p("master", 0.0001), *(_p(f"wheel{n}", 0.0001) for n in _CH))),
    *(Did(0x0200 + n, f"calibration{n}", f"calibration table of channel {n}, eq (21)'s line",
          (Field("slope", ">f4", 1.0, "mA/MPa", MA / MPA), Field("offset", ">f4", 1.0, "mA", MA)), write=EXT)
      for n in _CH),
    *(Did(0x0210 + k, f"gain_{name}", f"controller parameter {name} (NaN when the active law has none)",
          (Field(name, ">f8"),), write=EXT) for k, name in enumerate(GAINS)),
)
_BY_DID = {d.did: d for d in DIDS}
#: the DIDs of snapshot record 0x01, in order (fields named as :data:`ecu.dtc.SNAPSHOT_SIGNALS`, time first)
SNAPSHOT_DIDS: tuple[int, ...] = (0x0100, 0x0101, 0x0102, 0x0103, 0x0104)


class RoutineState(IntEnum):
    """First byte of every routine status record."""

    NOT_STARTED = 0
    RUNNING = 1
    COMPLETED = 2
    STOPPED = 3
    FAILED = 4


@dataclass(frozen=True)
class RoutineStatus:
    """What the backend says about a routine: its state and its result values (SI, NaN where none yet)."""

    state: RoutineState
    results: tuple[float, ...] = ()


@dataclass(frozen=True)
class Routine:
    """A routine identifier: the optional option record of a start, and the results of 0x03."""

    rid: int
    name: str
    text: str
    options: tuple[Field, ...] = ()
    results: tuple[Field, ...] = ()


ROUTINES: tuple[Routine, ...] = (
    Routine(0x0301, "calibrate_valves", "measure eq (21)'s line of each valve over the bus against the rig's "
            "calibration scenario; option: channel mask (bit 0 channel 1; none sent: every channel); "
            "results: slope and offset per channel (NaN where not measured)",
            (Field("channel_mask", ">u1"),),
            tuple(f for n in _CH for f in (Field(f"slope{n}", ">f4", 1.0, "mA/MPa", MA / MPA),
                                           Field(f"offset{n}", ">f4", 1.0, "mA", MA)))),
)


@dataclass(frozen=True)
class Identification:
    """The identification strings (ASCII; padded with spaces to their DID's length)."""

    spare_part_number: str
    serial_number: str
    software_version: str
    vin: str | None = None


class UdsBackend(Protocol):
    """What the server needs from the ECU node; every value in SI (Pa, A, degC, A/Pa), in a DID's field order.

    A backend never sees bytes. ``write``, ``start_routine`` and ``stop_routine`` return None (done) or an
    NRC (0x31 a value out of range, 0x22 conditions not correct, e.g. the ECU not idle for a calibration).
    ``request_reset`` must only schedule the reset: the node performs it after sending the response."""

    def identification(self) -> Identification: ...

    def read(self, did: str) -> Sequence[float]:
        """The live values of a DID of :data:`DIDS` with source ``backend`` (NaN where unknown)."""
        ...

    def write(self, did: str, values: Sequence[float]) -> int | None: ...

    def start_routine(self, routine: str, options: Sequence[float]) -> int | None:
        """``options`` is empty when the tester sent no option record."""
        ...

    def stop_routine(self, routine: str) -> int | None: ...

    def routine_status(self, routine: str) -> RoutineStatus: ...

    def request_reset(self, kind: int) -> None:
        """``kind``: 0x01 hardReset, 0x03 softReset."""
        ...


@dataclass(frozen=True)
class UdsEvent:
    """Something the node should log: a session change, a reset, a clear, a write, a routine."""

    t: float
    kind: str
    text: str


class _Negative(Exception):
    def __init__(self, nrc: int) -> None:
        super().__init__(f"NRC 0x{nrc:02X}")
        self.nrc = nrc


@dataclass(frozen=True)
class _Service:
    handler: str
    sessions: frozenset[int]
    subfunctions: dict[int, frozenset[int]] | None = None  #: sub-function -> sessions; None: no sub-function
    spr: bool = False  #: bit 7 of the sub-function is the suppressPosRspMsgIndicationBit


_SERVICES: dict[int, _Service] = {
    0x10: _Service("_session_control", BOTH, {DEFAULT: BOTH, EXTENDED: BOTH}, True),
    0x11: _Service("_ecu_reset", BOTH, {0x01: BOTH, 0x03: BOTH}, True),
    0x3E: _Service("_tester_present", BOTH, {0x00: BOTH}, True),
    0x22: _Service("_read_did", BOTH),
    0x2E: _Service("_write_did", EXT),
    0x19: _Service("_read_dtc", BOTH, {s: BOTH for s in (0x01, 0x02, 0x03, 0x04, 0x0A)}),
    0x14: _Service("_clear_dtc", BOTH),
    0x31: _Service("_routine_control", BOTH, {0x01: EXT, 0x02: EXT, 0x03: BOTH}, True),
}
EVENT_HISTORY = 1000


class UdsServer:
    """The diagnostic server of one ECU (module docstring): ``handle`` a request, ``tick`` the S3 timer.

    Parameters: ``backend`` the node (:class:`UdsBackend`); ``dtcs`` its fault memory; ``s3`` [s] the S3 server
    timeout. Identification strings longer than their DID or not ASCII raise :class:`ConfigError`.
    """

    def __init__(self, backend: UdsBackend, dtcs: DtcManager, s3: float = S3_SERVER) -> None:
        self.backend = backend
        self.dtcs = dtcs
        self.s3 = s3
        self.session = DEFAULT
        self._last = -math.inf
        self._events: deque[UdsEvent] = deque(maxlen=EVENT_HISTORY)
        ident = backend.identification()
        self._ident: dict[str, bytes] = {}
        for d in DIDS:
            if d.source == IDENT and (text := getattr(ident, d.name)) is not None:
                if not text.isascii() or len(text) > d.ascii:
                    raise ConfigError(f"identification {d.name}={text!r}: give at most {d.ascii} ASCII characters")
                self._ident[d.name] = text.ljust(d.ascii).encode("ascii")
        self.dids = {d.did: d for d in DIDS if d.source != IDENT or d.name in self._ident}
        self.routines = {r.rid: r for r in ROUTINES}

    # --- the node's interface ------------------------------------------------------------------------------
    def handle(self, request: bytes, now: float, functional: bool = False) -> bytes | None:
        """One request -> its response, or None (suppressed positive response, suppressed functional NRC,
        empty request). ``now`` [s]."""
        self.tick(now)
        if not request:
            return None
        sid = request[0]
        self._last = now
        suppress = False
        try:
            service = _SERVICES.get(sid)
            if service is None:
                raise _Negative(Nrc.SERVICE_NOT_SUPPORTED)
            if self.session not in service.sessions:
                raise _Negative(Nrc.SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION)
            sub = -1
            if service.subfunctions is not None:
                if len(request) < 2:
                    raise _Negative(Nrc.INCORRECT_MESSAGE_LENGTH)
                sub = request[1] & (0x7F if service.spr else 0xFF)
                suppress = service.spr and bool(request[1] & 0x80)
                sessions = service.subfunctions.get(sub)
                if sessions is None:
                    raise _Negative(Nrc.SUB_FUNCTION_NOT_SUPPORTED)
                if self.session not in sessions:
                    raise _Negative(Nrc.SUB_FUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION)
            response: bytes = getattr(self, service.handler)(request, sub, now)
            if len(response) > ISOTP_MAX:
                raise _Negative(Nrc.RESPONSE_TOO_LONG)
        except _Negative as neg:
            if functional and neg.nrc in FUNCTIONAL_SUPPRESSED:
                return None
            return bytes((0x7F, sid, neg.nrc))
        return None if suppress else response

    def tick(self, now: float) -> None:
        """The S3 server timer: a non-default session with no request for ``s3`` seconds ends."""
        if self.session != DEFAULT and now - self._last >= self.s3:
            self._to_default(now, f"S3 timeout ({self.s3:g} s without a request)")

    def drain_events(self) -> list[UdsEvent]:
        """What happened since the last call, oldest first."""
        out = list(self._events)
        self._events.clear()
        return out

    # --- helpers -------------------------------------------------------------------------------------------
    def _event(self, now: float, kind: str, text: str) -> None:
        self._events.append(UdsEvent(now, kind, text))

    def _to_default(self, now: float, why: str) -> None:
        if self.session != DEFAULT:
            self._event(now, "session", f"{why}: {SESSION_NAMES[self.session]} session -> default session")
            self.session = DEFAULT
        for r in ROUTINES:  # a calibration a vanished tester started must not keep driving the valves
            if self.backend.routine_status(r.name).state == RoutineState.RUNNING:
                self.backend.stop_routine(r.name)
                self._event(now, "routine", f"routine 0x{r.rid:04X} {r.name} stopped on leaving the session")

    @staticmethod
    def _length(request: bytes, n: int) -> None:
        if len(request) != n:
            raise _Negative(Nrc.INCORRECT_MESSAGE_LENGTH)

    def _value(self, d: Did, now: float) -> bytes:
        if d.source == IDENT:
            return self._ident[d.name]
        if d.source == SERVER:
            return d.encode((self.session,) if d.name == "active_session" else (now,))
        return d.encode(self.backend.read(d.name))

    # --- services ------------------------------------------------------------------------------------------
    def _session_control(self, request: bytes, sub: int, now: float) -> bytes:
        self._length(request, 2)
        if sub == DEFAULT:
            self._to_default(now, "DiagnosticSessionControl")
        elif self.session != sub:
            self._event(now, "session", f"DiagnosticSessionControl: {SESSION_NAMES[self.session]} session -> "
                                        f"{SESSION_NAMES[sub]} session")
            self.session = sub
        timing = round(P2_SERVER_MAX * 1000).to_bytes(2, "big") + round(P2_STAR_SERVER_MAX * 100).to_bytes(2, "big")
        return bytes((0x50, sub)) + timing

    def _ecu_reset(self, request: bytes, sub: int, now: float) -> bytes:
        self._length(request, 2)
        self._to_default(now, "ECUReset")
        self.dtcs.new_operation_cycle()
        self.backend.request_reset(sub)
        self._event(now, "reset", f"ECUReset 0x{sub:02X} ({'hardReset' if sub == 1 else 'softReset'}) requested")
        return bytes((0x51, sub))

    def _tester_present(self, request: bytes, sub: int, now: float) -> bytes:
        self._length(request, 2)
        return b"\x7e\x00"

    def _read_did(self, request: bytes, sub: int, now: float) -> bytes:
        if len(request) < 3 or len(request) % 2 == 0:
            raise _Negative(Nrc.INCORRECT_MESSAGE_LENGTH)
        wanted = [int.from_bytes(request[i:i + 2], "big") for i in range(1, len(request), 2)]
        found = [self.dids[w] for w in wanted if w in self.dids and self.session in self.dids[w].read]
        if not found:
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE)
        return b"\x62" + b"".join(d.did.to_bytes(2, "big") + self._value(d, now) for d in found)

    def _write_did(self, request: bytes, sub: int, now: float) -> bytes:
        if len(request) < 4:
            raise _Negative(Nrc.INCORRECT_MESSAGE_LENGTH)
        d = self.dids.get(int.from_bytes(request[1:3], "big"))
        if d is None or self.session not in d.write:
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE)
        self._length(request, 3 + d.size)
        values = d.decode(request[3:])
        if not all(math.isfinite(v) for v in values):
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE)
        nrc = self.backend.write(d.name, values)
        if nrc is not None:
            raise _Negative(nrc)
        self._event(now, "write", f"DID 0x{d.did:04X} {d.name} written: {', '.join(f'{v:g}' for v in values)}")
        return b"\x6e" + request[1:3]

    @staticmethod
    def _dtc_and_status(r: DtcRecord) -> bytes:
        return r.entry.code.to_bytes(3, "big") + bytes((r.status & STATUS_AVAILABILITY_MASK,))

    def _read_dtc(self, request: bytes, sub: int, now: float) -> bytes:
        self._length(request, {0x01: 3, 0x02: 3, 0x03: 2, 0x04: 6, 0x0A: 2}[sub])
        head = bytes((0x59, sub))
        avail = bytes((STATUS_AVAILABILITY_MASK,))
        if sub == 0x01:  # DTCFormatIdentifier 0x01: ISO 14229-1 DTC format
            count = len(self.dtcs.by_status_mask(request[2]))
            return head + avail + b"\x01" + count.to_bytes(2, "big")
        if sub in (0x02, 0x0A):
            records = self.dtcs.by_status_mask(request[2]) if sub == 0x02 else self.dtcs.records()
            return head + avail + b"".join(self._dtc_and_status(r) for r in records)
        if sub == 0x03:
            return head + b"".join(r.entry.code.to_bytes(3, "big") + b"\x01"
                                   for r in self.dtcs.records() if r.freeze_frame is not None)
        code, number = int.from_bytes(request[2:5], "big"), request[5]
        try:
            r = self.dtcs.record(code)
        except KeyError:
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE) from None
        if number not in (0x01, 0xFF):
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE)
        out = head + self._dtc_and_status(r)
        frame = r.freeze_frame
        if frame is not None:
            out += bytes((0x01, len(SNAPSHOT_DIDS)))
            for did in SNAPSHOT_DIDS:
                d = _BY_DID[did]
                values = [frame.t] if d.source == SERVER else [frame.values[f.name] for f in d.fields]
                out += did.to_bytes(2, "big") + d.encode(values)
        return out

    def _clear_dtc(self, request: bytes, sub: int, now: float) -> bytes:
        self._length(request, 4)
        group = int.from_bytes(request[1:4], "big")
        if not self.dtcs.codes_in_group(group):
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE)
        n = self.dtcs.clear(group, now)
        self._event(now, "clear", f"ClearDiagnosticInformation 0x{group:06X}: {n} DTC(s)")
        return b"\x54"

    def _routine_control(self, request: bytes, sub: int, now: float) -> bytes:
        if len(request) < 4:
            raise _Negative(Nrc.INCORRECT_MESSAGE_LENGTH)
        routine = self.routines.get(int.from_bytes(request[2:4], "big"))
        if routine is None:
            raise _Negative(Nrc.REQUEST_OUT_OF_RANGE)
        option = request[4:]
        option_size = sum(f.size for f in routine.options)
        if len(option) not in ((0, option_size) if sub == 0x01 else (0,)):
            raise _Negative(Nrc.INCORRECT_MESSAGE_LENGTH)
        state = self.backend.routine_status(routine.name).state
        if (sub == 0x01 and state == RoutineState.RUNNING or sub == 0x02 and state != RoutineState.RUNNING
                or sub == 0x03 and state == RoutineState.NOT_STARTED):
            raise _Negative(Nrc.REQUEST_SEQUENCE_ERROR)
        nrc = None
        if sub == 0x01:
            options: list[float] = []
            at = 0
            for f in routine.options if option else ():
                options.append(f.decode(option[at:at + f.size]))
                at += f.size
            nrc = self.backend.start_routine(routine.name, options)
        elif sub == 0x02:
            nrc = self.backend.stop_routine(routine.name)
        if nrc is not None:
            raise _Negative(nrc)
        if sub != 0x03:
            verb = "started" if sub == 0x01 else "stopped"
            self._event(now, "routine", f"routine 0x{routine.rid:04X} {routine.name} {verb}")
        status = self.backend.routine_status(routine.name)
        out = bytes((0x71, sub)) + request[2:4] + bytes((int(status.state),))
        if sub == 0x03:
            results = list(status.results) + [math.nan] * (len(routine.results) - len(status.results))
            out += b"".join(f.encode(float(v)) for f, v in zip(routine.results, results))
        return out


def _sessions(s: frozenset[int]) -> str:
    return ", ".join(SESSION_NAMES[x] for x in sorted(s)) or "-"


def did_markdown(dids: Sequence[Did] = DIDS) -> str:
    """The DID table as markdown (for ``docs/diagnostics.md``)."""
    rows = ["| DID | name | bytes | encoding (big-endian) | read | write | meaning |", "|---|---|---|---|---|---|---|"]
    for d in dids:
        enc = f"ASCII, {d.ascii} characters, space-padded" if d.ascii else "; ".join(f.describe() for f in d.fields)
        rows.append(f"| 0x{d.did:04X} | `{d.name}` | {d.size} | {enc} | {_sessions(d.read)} | {_sessions(d.write)} "
                    f"| {d.text} |")
    return "\n".join(rows) + "\n"


def routine_markdown(routines: Sequence[Routine] = ROUTINES) -> str:
    """The routine table as markdown: start option record and results (after the status byte)."""
    rows = ["| RID | name | start option | results (after the state byte) | meaning |", "|---|---|---|---|---|"]
    for r in routines:
        rows.append(f"| 0x{r.rid:04X} | `{r.name}` | {'; '.join(f.describe() for f in r.options) or '-'} | "
                    f"{'; '.join(f.describe() for f in r.results) or '-'} | {r.text} |")
    return "\n".join(rows) + "\n"
