"""The lockstep sync frames: how separate processes share simulated time over a real bus.

Three harness frames, outside the DBC like the soak's sequence frames (the system under test never sees them):

* ``LockstepTick`` (0x7F2), from the rig after all its frames of plant tick ``k``: "tick k is done";
* ``LockstepStep`` (0x7F3), from the ECU after all its frames of control step ``j``: "step j is done";
* ``LockstepRecorded`` (0x7F4), from a recorder that asks the rig to wait for it: "everything up to the start
  of step j is written" (index ``j``); with the HELLO flag, sent every 0.1 s until the rig's HELLO comes: "a
  recorder is on the bus" (a rig started with ``wait_recorder`` sends no HELLO before it, so the ECU cannot
  start before the recorder listens). This is the recorder's flow control: a passive reader that falls behind
  loses frames at a full socket queue (measured in the UML guest: 113 frames in a 2 s run), one that the rig
  waits for cannot.

Payload, 8 bytes: ``uint32 index`` (little endian), ``uint8 flags`` (1 = HELLO: the rig is on the bus and waits
for the ECU's step 0, index 0; 2 = END: tick ``index`` was the run's last), then three bytes: zero, except in a
HELLO, where they carry the sender's DBC fingerprint (:func:`fingerprint`: the ECU and the recorder refuse a rig
whose DBC is not theirs, a waiting rig a recorder whose DBC is not its own). A frame with another length,
unknown flags or non-zero padding is malformed: the receiver stops with a clear error rather than guess a time.

Pure: no I/O.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from hil.errors import BusError

__all__ = ["END", "HELLO", "RECORDED_ID", "STEP_ID", "SYNC_IDS", "TICK_ID", "Sync", "decode", "encode",
           "fingerprint"]

TICK_ID = 0x7F2
STEP_ID = 0x7F3
RECORDED_ID = 0x7F4
SYNC_IDS = frozenset({TICK_ID, STEP_ID, RECORDED_ID})
HELLO = 1
END = 2
_FMT = struct.Struct("<IB3x")


def fingerprint(dbc_text: bytes) -> int:
    """24 bits that tell two DBCs apart: the low three bytes of the CRC-32 of the file's bytes."""
    import zlib

    return zlib.crc32(dbc_text) & 0xFFFFFF


@dataclass(frozen=True)
class Sync:
    frame_id: int
    index: int
    flags: int
    fingerprint: int = 0

    @property
    def hello(self) -> bool:
        return bool(self.flags & HELLO)

    @property
    def end(self) -> bool:
        return bool(self.flags & END)


def encode(index: int, flags: int = 0, fingerprint: int = 0) -> bytes:
    return _FMT.pack(index & 0xFFFFFFFF, flags) if not flags & HELLO else (
        (index & 0xFFFFFFFF).to_bytes(4, "little") + bytes([flags]) + (fingerprint & 0xFFFFFF).to_bytes(3, "little"))


def decode(frame_id: int, data: bytes) -> Sync:
    """The sync frame's content; :class:`BusError` naming what is wrong if it is malformed."""
    data = bytes(data)
    hello = len(data) == 8 and frame_id in (TICK_ID, RECORDED_ID) and data[4] == HELLO
    if len(data) != 8 or (any(data[5:]) and not hello):
        raise BusError(f"malformed lockstep sync frame {frame_id:#x}#{data.hex().upper()}: "
                       "8 bytes with zero padding expected; is another program using IDs 0x7F2..0x7F4?")
    index, flags = _FMT.unpack(data)
    if flags & ~(HELLO | END) or (flags & HELLO and frame_id == STEP_ID):
        raise BusError(f"lockstep sync frame {frame_id:#x} with unknown flags {flags:#x}")
    return Sync(frame_id, index, flags, int.from_bytes(data[5:], "little") if hello else 0)
