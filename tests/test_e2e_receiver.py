"""E2E receiver: status per frame, state machine, and no bad frame ever reaching a consumer."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from hil.wire.e2e import protect
from hil.wire.e2e_receiver import E2EReceiver, SmState, Status

FID = 0x100


def frame(counter: int, data: int = 0) -> bytes:
    p = bytearray(data.to_bytes(6, "little") + b"\x00\x00")
    protect(FID, p, counter)
    return bytes(p)


def test_sequence_statuses() -> None:
    rx = E2EReceiver(FID)
    assert rx.check(None) is False and rx.state == SmState.NODATA
    assert rx.check(frame(0)) is False and rx.state == SmState.INIT  # one OK is not enough to trust
    assert rx.check(frame(1)) is True and rx.state == SmState.VALID
    rx.check(frame(1))
    assert rx.status == Status.REPEATED
    rx.check(frame(3))
    assert rx.status == Status.OKSOMELOST
    rx.check(frame(10))
    assert rx.status == Status.WRONGSEQUENCE
    bad = bytearray(frame(11))
    bad[0] ^= 0x01
    assert rx.check(bytes(bad)) is False
    assert rx.status == Status.ERROR and rx.state == SmState.INVALID
    assert rx.check(None) is False and rx.status == Status.NONEWDATA
    # recovery needs two good frames in the window and no error left in it
    for c in (12, 13, 14, 0):
        used = rx.check(frame(c))
    assert used and rx.state == SmState.VALID
    assert rx.counts["ERROR"] == 1 and rx.counts["WRONGSEQUENCE"] == 1 and rx.counts["OK"] >= 5


def test_counter_wraps_at_14() -> None:
    rx = E2EReceiver(FID)
    for c in (13, 14, 0, 1):
        rx.check(frame(c))
        assert rx.status == Status.OK


def test_wrong_length_is_error() -> None:
    rx = E2EReceiver(FID)
    assert rx.check(frame(0)[:7]) is False and rx.status == Status.ERROR


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.none(), st.binary(min_size=0, max_size=12),
                          st.tuples(st.integers(0, 15), st.integers(0, 2**48 - 1), st.booleans())),
                max_size=60))
def test_random_traffic_never_crashes_and_bad_frames_never_pass(events: list) -> None:  # type: ignore[type-arg]
    rx = E2EReceiver(FID)
    for ev in events:
        if isinstance(ev, tuple):
            counter, data, corrupt = ev
            p = bytearray(frame(min(counter, 14), data))
            if counter == 15:
                p[6] |= 0xF0  # counter 15 is never sent
                p[7] ^= 0xFF
            if corrupt:
                p[7] ^= 0x5A
            ev = bytes(p)
        used = rx.check(ev)
        if used:
            assert rx.status in (Status.OK, Status.OKSOMELOST) and rx.state == SmState.VALID
            assert ev is not None and len(ev) == 8
            from hil.wire.e2e import crc_ok

            assert crc_ok(FID, ev)
