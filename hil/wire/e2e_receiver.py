"""The receiving side of E2E protection: per-frame check status and the NODATA/INIT/VALID/INVALID machine.

After AUTOSAR E2E profile 11 (check) and the E2E state machine: every reception cycle of a protected
message yields one status; a sliding window of statuses moves the state machine; a frame's data may reach
a control law only if its own status is OK or OKSOMELOST *and* the machine is VALID after it. Pure: the
caller says when a cycle passed without a frame (``check(None)``); no clock is read here.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass
from enum import StrEnum

from hil.wire.e2e import COUNTER_MAX, E2E_LENGTHS, FRAME_LENGTH, crc_continue, crc_ok, data_id_register


class Status(StrEnum):
    OK = "OK"
    REPEATED = "REPEATED"
    OKSOMELOST = "OKSOMELOST"
    WRONGSEQUENCE = "WRONGSEQUENCE"
    ERROR = "ERROR"
    NONEWDATA = "NONEWDATA"


class SmState(StrEnum):
    NODATA = "NODATA"
    INIT = "INIT"
    VALID = "VALID"
    INVALID = "INVALID"


@dataclass(frozen=True)
class E2EConfig:
    """Check and state-machine parameters (names after the AUTOSAR configuration items)."""

    max_delta_counter: int = 3  #: a counter jump up to this is OKSOMELOST, beyond it WRONGSEQUENCE
    window_size: int = 3
    min_ok_init: int = 2
    max_error_init: int = 0
    min_ok_valid: int = 1
    max_error_valid: int = 1
    min_ok_invalid: int = 2
    max_error_invalid: int = 0


_GOOD = (Status.OK, Status.OKSOMELOST)
_BAD = (Status.ERROR, Status.WRONGSEQUENCE)


class E2EReceiver:
    """Tracks one protected message: its last counter, the status window and the state machine."""

    def __init__(self, frame_id: int, config: E2EConfig | None = None, length: int = FRAME_LENGTH) -> None:
        self.frame_id = frame_id
        self.length = length  #: the message's length in the DBC (8, or a CAN FD length); any other is ERROR
        self.config = config or E2EConfig()
        self.counts: Counter[str] = Counter()
        self.transitions: Counter[str] = Counter()  #: "FROM->TO" of the state machine, e.g. "VALID->INVALID"
        self.resets = 0
        self._register = data_id_register(frame_id) if 0 <= frame_id <= 0xFFFF and length in E2E_LENGTHS else -1
        self.reset()

    def reset(self) -> None:
        """Back to NODATA (a restarted sender or receiver); the counts are kept."""
        previous: SmState = getattr(self, "state", SmState.NODATA)
        if previous != SmState.NODATA:
            self.transitions[f"{previous.value}->{SmState.NODATA.value}"] += 1
            self.resets += 1
        self.state: SmState = SmState.NODATA
        self.last_counter: int | None = None
        self.window: deque[Status] = deque(maxlen=self.config.window_size)
        self._good = 0  # how many of the window's statuses are in _GOOD, and in _BAD (kept as it slides)
        self._bad = 0
        self.status = Status.NONEWDATA

    def _classify(self, payload: bytes | bytearray | None) -> Status:
        if payload is None:
            return Status.NONEWDATA
        if len(payload) != self.length:
            return Status.ERROR
        if self._register >= 0:  # the CRC from the data ID's register, computed once (hil.wire.e2e.crc_ok)
            if payload[-1] != crc_continue(self._register, payload[:-1]):
                return Status.ERROR
        elif not crc_ok(self.frame_id, payload):
            return Status.ERROR
        counter = payload[-2] >> 4  # hil.wire.e2e.counter_of; the length is one of the E2E lengths here
        if counter > COUNTER_MAX:
            return Status.ERROR
        last, self.last_counter = self.last_counter, counter
        if last is None:
            return Status.OK
        delta = (counter - last) % (COUNTER_MAX + 1)
        if delta == 0:
            return Status.REPEATED
        if delta == 1:
            return Status.OK
        if delta <= self.config.max_delta_counter:
            return Status.OKSOMELOST
        return Status.WRONGSEQUENCE

    def check(self, payload: bytes | bytearray | None) -> bool:
        """One reception cycle (a frame, or None when none came); True if this frame's data may be used."""
        before = self.state
        used = self._step(payload)
        if self.state != before:
            self.transitions[f"{before.value}->{self.state.value}"] += 1
        return used

    def summary(self) -> dict[str, object]:
        """Counts of every status and transition so far, and the state now (JSON-ready)."""
        return {
            "state": self.state.value,
            "counts": {s.value: self.counts.get(s.value, 0) for s in Status},
            "transitions": dict(sorted(self.transitions.items())),
        }

    def _step(self, payload: bytes | bytearray | None) -> bool:
        st = self._classify(payload)
        self.status = st
        self.counts[st.value] += 1
        cfg = self.config
        if self.state == SmState.NODATA:
            if st in (Status.NONEWDATA, Status.ERROR):
                return False
            self.state = SmState.INIT
        window = self.window
        if window.maxlen and len(window) == window.maxlen:  # the oldest status leaves the window
            old = window[0]
            if old in _GOOD:
                self._good -= 1
            elif old in _BAD:
                self._bad -= 1
        window.append(st)
        if st in _GOOD:
            self._good += 1
        elif st in _BAD:
            self._bad += 1
        ok = self._good
        err = self._bad
        if self.state == SmState.INIT:
            if err > cfg.max_error_init:
                self.state = SmState.INVALID
            elif ok >= cfg.min_ok_init:
                self.state = SmState.VALID
        elif self.state == SmState.VALID:
            if err > cfg.max_error_valid or ok < cfg.min_ok_valid:
                self.state = SmState.INVALID
        elif self.state == SmState.INVALID:
            if err <= cfg.max_error_invalid and ok >= cfg.min_ok_invalid:
                self.state = SmState.VALID
        return st in _GOOD and self.state == SmState.VALID
