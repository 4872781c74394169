"""The DTC catalogue and fault memory (ecu.dtc): codes, ISO 14229-1 status bits, debounce, confirmation, operation
cycles, clearing, freeze frames and events. The monitoring cycle is the ECU period, 10 ms."""

from __future__ import annotations

import math

import pytest

from ecu.dtc import (
    ALL_DTCS,
    CATALOGUE,
    CDTC,
    FTB_MEANINGS,
    PDTC,
    SNAPSHOT_SIGNALS,
    STATUS_AVAILABILITY_MASK,
    TF,
    TFSLC,
    TFTOC,
    TNCSLC,
    TNCTOC,
    Debounce,
    DtcEventKind,
    DtcKey,
    DtcManager,
    DtcRef,
    FaultClass,
    catalogue_markdown,
    dtc_display,
    lookup,
    status_markdown,
)

DT = 0.01  #: the ECU period [s]
STUCK1 = DtcKey(FaultClass.STUCK, 1)


class Clock:
    """Reports one result per period for one DTC, the time advancing by the period."""

    def __init__(self, dtcs: DtcManager, ref: DtcRef = STUCK1, t: float = 0.0) -> None:
        self.dtcs, self.ref, self.t = dtcs, ref, t

    def run(self, failed: bool, periods: int, snapshot: dict[str, float] | None = None) -> None:
        for _ in range(periods):
            self.t += DT
            self.dtcs.report(self.ref, failed, self.t, snapshot)


# --- the catalogue -------------------------------------------------------------------------------------------

def test_the_catalogue_has_one_dtc_per_fault_class_and_channel() -> None:
    keys = [e.key for e in CATALOGUE]
    assert len(set(keys)) == len(keys) == 32
    assert len({e.code for e in CATALOGUE}) == len({e.name for e in CATALOGUE}) == 32
    per_class = {f: sorted((e.channel for e in CATALOGUE if e.fault is f), key=lambda c: -1 if c is None else c)
                 for f in FaultClass}
    for bus_level in (FaultClass.SENSOR_TIMEOUT, FaultClass.E2E_INVALID, FaultClass.DEMAND_LOST):
        assert per_class[bus_level] == [None]
    for sensor in (FaultClass.IMPLAUSIBLE, FaultClass.STUCK, FaultClass.BIAS, FaultClass.DRIFT,
                   FaultClass.ZERO_OFFSET):
        assert per_class[sensor] == [0, 1, 2, 3, 4]
    assert per_class[FaultClass.COMMAND_TIMEOUT] == [1, 2, 3, 4]
    for e in CATALOGUE:
        assert 0 <= e.code < 1 << 24 and e.code >> 22 == 0b01, e  # a chassis (C) code
        assert e.ftb in FTB_MEANINGS


@pytest.mark.parametrize(("fault", "channel", "code", "display", "name"), [
    (FaultClass.STUCK, 1, 0x50112A, "C1011-2A", "wheel1_stuck"),
    (FaultClass.BIAS, 0, 0x501028, "C1010-28", "master_bias"),
    (FaultClass.IMPLAUSIBLE, 4, 0x501464, "C1014-64", "wheel4_implausible"),
    (FaultClass.DRIFT, 2, 0x501262, "C1012-62", "wheel2_drift"),
    (FaultClass.ZERO_OFFSET, 3, 0x505328, "C1053-28", "wheel3_zero_offset"),
    (FaultClass.SENSOR_TIMEOUT, None, 0x502087, "C1020-87", "sensor_timeout"),
    (FaultClass.E2E_INVALID, None, 0x502083, "C1020-83", "e2e_invalid"),
    (FaultClass.DEMAND_LOST, None, 0x503008, "C1030-08", "demand_lost"),
    (FaultClass.COMMAND_TIMEOUT, 2, 0x504287, "C1042-87", "valve2_command_timeout"),
])
def test_lookup_by_key_code_and_name_agree(fault: FaultClass, channel: int | None, code: int, display: str,
                                           name: str) -> None:
    e = lookup(DtcKey(fault, channel))
    assert (e.code, e.display, e.name) == (code, display, name)
    assert lookup(code) is e and lookup(name) is e and lookup((fault, channel)) is e  # type: ignore[arg-type]


@pytest.mark.parametrize(("code", "text"), [(0x50112A, "C1011-2A"), (0x000000, "P0000-00"), (0xC10087, "U0100-87"),
                                            (0x9234AB, "B1234-AB"), (0x7FFFFF, "C3FFF-FF")])
def test_dtc_display_follows_j2012(code: int, text: str) -> None:
    assert dtc_display(code) == text


@pytest.mark.parametrize("ref", [DtcKey(FaultClass.COMMAND_TIMEOUT, 0), DtcKey(FaultClass.STUCK, None),
                                 DtcKey(FaultClass.SENSOR_TIMEOUT, 1), 0x123456, "wheel5_stuck"])
def test_lookup_of_an_unknown_dtc_says_what_exists(ref: object) -> None:
    with pytest.raises(KeyError, match="wheel1_stuck"):
        lookup(ref)  # type: ignore[arg-type]


def test_the_markdown_tables_are_the_data() -> None:
    lines = catalogue_markdown().splitlines()
    assert len(lines) == 2 + len(CATALOGUE)
    assert "| C1011-2A | 0x50112A | `wheel1_stuck` | stuck | 1 | 2A signal stuck in range |" in lines[2 + 9]
    assert "62 signal compare failure (nearest)" in catalogue_markdown()
    status = status_markdown()
    assert "| 7 | 0x80 | warningIndicatorRequested | no (always 0) |" in status
    assert STATUS_AVAILABILITY_MASK == 0x7F


# --- debounce ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("debounce", "fail", "heal"), [(Debounce(), 5, 20), (Debounce(1, 1, 3), 3, 6),
                                                         (Debounce(4, 2, 10), 3, 10)])
def test_a_dtc_fails_after_exactly_n_failed_periods_and_heals_after_exactly_m(debounce: Debounce, fail: int,
                                                                              heal: int) -> None:
    assert (debounce.fail_periods, debounce.heal_periods) == (fail, heal)
    dtcs = DtcManager(debounce=debounce)
    c = Clock(dtcs)
    c.run(True, fail - 1)
    assert dtcs.status(STUCK1) == TNCSLC | TNCTOC  # not yet: pre-failed is not a completed test
    c.run(True, 1)
    assert dtcs.status(STUCK1) & TF
    c.run(True, 7)  # still failing: the counter stays at its limit
    c.run(False, heal - 1)
    assert dtcs.status(STUCK1) & TF
    c.run(False, 1)
    assert not dtcs.status(STUCK1) & TF
    # from the healed state it takes the full fail count again (the counter jumps up to 0 first)
    c.run(True, fail - 1)
    assert not dtcs.status(STUCK1) & TF
    c.run(True, 1)
    assert dtcs.status(STUCK1) & TF


def test_a_test_completes_at_its_first_qualified_pass() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(False, 9)
    assert dtcs.status(STUCK1) == 0x50
    c.run(False, 1)  # 10 passed periods from a fresh start: counter at -10
    assert dtcs.status(STUCK1) == 0x00
    assert dtcs.record(STUCK1).fdc == -128


def test_intermittent_faults_half_the_time_fail_and_a_third_of_the_time_do_not() -> None:
    dtcs = DtcManager()
    half = Clock(dtcs, "wheel1_stuck")
    for _ in range(16):
        half.run(True, 1)
        half.run(False, 1)
    assert dtcs.status("wheel1_stuck") & TF
    third = Clock(dtcs, "wheel2_stuck")
    for _ in range(100):
        third.run(True, 1)
        third.run(False, 2)
    assert not dtcs.status("wheel2_stuck") & TF
    assert dtcs.record("wheel2_stuck").fdc == 0  # +2 -1 -1: back to 0 each time


def test_not_reporting_is_not_testing() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 4)
    c.t += 10.0  # the monitor did not run for 10 s: the counter held
    c.run(True, 1)
    assert dtcs.status(STUCK1) & TF
    assert dtcs.record(STUCK1).fdc == 127


# --- status bits, confirmation, operation cycles -------------------------------------------------------------

def test_status_bits_through_failure_confirmation_and_healing() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 5)
    t_fail = c.t
    assert dtcs.status(STUCK1) == TF | TFTOC | PDTC | TFSLC == 0x27
    c.run(True, 49)  # 0.49 s after the failure: not yet confirmed
    assert c.t - t_fail == pytest.approx(0.49)
    assert dtcs.status(STUCK1) == 0x27
    c.run(True, 1)  # 0.5 s
    assert dtcs.status(STUCK1) == 0x2F
    c.run(False, 20)
    assert dtcs.status(STUCK1) == TFTOC | PDTC | CDTC | TFSLC == 0x2E
    assert dtcs.status("wheel2_stuck") == 0x50  # the others untouched


def test_a_dtc_healed_before_the_confirmation_time_stays_pending() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 5 + 30)
    c.run(False, 1)  # one pass: still failed (hysteresis), and the 0.5 s keep running
    c.run(False, 19)  # healed at 0.34 s + 0.2 s, but testFailed held only until then
    assert dtcs.status(STUCK1) == 0x26
    c.run(False, 100)
    assert dtcs.status(STUCK1) == 0x26  # never confirmed


def test_tick_confirms_a_dtc_whose_monitor_stopped_reporting() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 5)  # failed at 0.05 s; the channel goes to its safe state and its monitor stops
    dtcs.tick(0.54)
    assert not dtcs.status(STUCK1) & CDTC
    dtcs.tick(0.55)
    assert dtcs.status(STUCK1) & CDTC


def test_operation_cycles_clear_and_set_their_bits_and_pending_ages_out() -> None:
    dtcs = DtcManager(confirm_time=math.inf)
    c = Clock(dtcs)
    c.run(True, 5)
    c.run(False, 20)
    assert dtcs.status(STUCK1) == TFTOC | PDTC | TFSLC
    dtcs.new_operation_cycle()
    assert dtcs.status(STUCK1) == PDTC | TFSLC | TNCTOC  # failed last cycle: still pending
    dtcs.new_operation_cycle()  # a cycle without the test completing keeps pending
    assert dtcs.status(STUCK1) == PDTC | TFSLC | TNCTOC
    c.run(False, 10)  # completed, passed
    assert dtcs.status(STUCK1) == PDTC | TFSLC
    dtcs.new_operation_cycle()
    assert dtcs.status(STUCK1) == TFSLC | TNCTOC  # a completed cycle without failure: pending cleared
    assert dtcs.status("wheel3_bias") == TNCSLC | TNCTOC


def test_a_dtc_confirms_at_its_second_failing_operation_cycle() -> None:
    dtcs = DtcManager(confirm_time=math.inf)
    c = Clock(dtcs)
    c.run(True, 5)
    c.run(False, 20)
    dtcs.new_operation_cycle()
    c.run(True, 4)
    assert not dtcs.status(STUCK1) & CDTC
    c.run(True, 1)
    assert dtcs.status(STUCK1) == TF | TFTOC | PDTC | CDTC | TFSLC
    # a DTC that passed a whole cycle in between is not confirmed by its next failure
    other = Clock(dtcs, "wheel2_stuck", c.t)
    other.run(True, 5)
    other.run(False, 20)
    dtcs.new_operation_cycle()
    other.run(False, 10)
    dtcs.new_operation_cycle()
    other.run(True, 5)
    assert dtcs.status("wheel2_stuck") == TF | TFTOC | PDTC | TFSLC


def test_a_new_operation_cycle_restarts_the_debounce_but_keeps_test_failed() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 5)
    dtcs.new_operation_cycle()
    assert dtcs.status(STUCK1) == TF | PDTC | TFSLC | TNCTOC
    assert dtcs.record(STUCK1).fdc == 0
    c.run(False, 9)
    assert dtcs.status(STUCK1) & TF
    c.run(False, 1)  # from 0, ten passes heal it
    assert dtcs.status(STUCK1) == PDTC | TFSLC


def test_occurrences_count_failures() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    for n in range(1, 4):
        c.run(True, 5)
        c.run(True, 10)
        assert dtcs.record(STUCK1).occurrences == n
        c.run(False, 20)


# --- clearing ------------------------------------------------------------------------------------------------

def test_clear_all_resets_status_snapshot_debounce_and_occurrences() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 60, {"MasterPressure": 1e6})
    Clock(dtcs, "sensor_timeout").run(True, 5)
    assert dtcs.clear(ALL_DTCS, 1.0) == 32
    for r in dtcs.records():
        assert (r.status, r.freeze_frame, r.occurrences, r.fdc) == (0x50, None, 0, 0), r
    c.run(True, 4)  # the counter starts again from 0: four failures do not fail it
    assert dtcs.status(STUCK1) == 0x50


def test_clear_one_dtc_leaves_the_others_and_an_unknown_group_is_refused() -> None:
    dtcs = DtcManager()
    Clock(dtcs, "wheel1_stuck").run(True, 5)
    Clock(dtcs, "wheel2_stuck").run(True, 5)
    assert dtcs.codes_in_group(0x50112A) == (0x50112A,)
    assert dtcs.clear(0x50112A) == 1
    assert dtcs.status("wheel1_stuck") == 0x50 and dtcs.status("wheel2_stuck") == 0x27
    assert dtcs.codes_in_group(0x501100) == ()
    with pytest.raises(KeyError, match="0x501100"):
        dtcs.clear(0x501100)


# --- freeze frames -------------------------------------------------------------------------------------------

def snap(k: float) -> dict[str, float]:
    return {"MasterPressure": 1e6 * k, **{f"WheelPressure{n}": 0.1e6 * n * k for n in range(1, 5)},
            **{f"CoilCurrent{n}": 0.01 * n * k for n in range(1, 5)}, "AmbientTemperature": 20.0 + k}


def test_the_freeze_frame_is_taken_once_at_the_first_failure_with_that_moments_values() -> None:
    dtcs = DtcManager()
    t = 0.0
    for k in range(1, 8):  # a different snapshot every period; the DTC fails at the 5th
        t += DT
        dtcs.report(STUCK1, True, t, snap(k))
        assert (dtcs.record(STUCK1).freeze_frame is None) == (k < 5)
    frame = dtcs.record(STUCK1).freeze_frame
    assert frame is not None
    assert frame.t == pytest.approx(0.05)
    assert dict(frame.values) == snap(5)
    assert tuple(frame.values) == SNAPSHOT_SIGNALS
    for _ in range(20):
        t += DT
        dtcs.report(STUCK1, False, t, snap(9))
    for _ in range(5):  # fails again: the first failure's frame is kept
        t += DT
        dtcs.report(STUCK1, True, t, snap(11))
    assert dtcs.record(STUCK1).freeze_frame == frame
    dtcs.clear()
    for _ in range(5):  # after a clear, the next failure is a first one again
        t += DT
        dtcs.report(STUCK1, True, t, snap(13))
    again = dtcs.record(STUCK1).freeze_frame
    assert again is not None and again.values["AmbientTemperature"] == 33.0 and again.t == pytest.approx(t)


def test_a_freeze_frame_without_values_holds_nan() -> None:
    dtcs = DtcManager()
    Clock(dtcs, "demand_lost").run(True, 5, {"MasterPressure": 2e6, "Unrelated": 1.0})
    frame = dtcs.record("demand_lost").freeze_frame
    assert frame is not None and frame.values["MasterPressure"] == 2e6 and "Unrelated" not in frame.values
    assert all(math.isnan(frame.values[k]) for k in SNAPSHOT_SIGNALS if k != "MasterPressure")
    Clock(dtcs, "sensor_timeout").run(True, 5, None)
    none = dtcs.record("sensor_timeout").freeze_frame
    assert none is not None and all(math.isnan(v) for v in none.values.values())


# --- events --------------------------------------------------------------------------------------------------

def test_events_record_each_transition_in_order_and_drain() -> None:
    dtcs = DtcManager()
    c = Clock(dtcs)
    c.run(True, 55)
    c.run(False, 20)
    dtcs.clear(ALL_DTCS, 2.0)
    events = dtcs.drain_events()
    assert [(e.kind, e.name) for e in events] == [
        (DtcEventKind.FAILED, "wheel1_stuck"), (DtcEventKind.CONFIRMED, "wheel1_stuck"),
        (DtcEventKind.HEALED, "wheel1_stuck"), (DtcEventKind.CLEARED, "wheel1_stuck")]
    assert [e.t for e in events] == pytest.approx([0.05, 0.55, 0.75, 2.0])
    assert [e.status for e in events] == [0x27, 0x2F, 0x2E, 0x50]
    assert events[0].text == "DTC C1011-2A wheel1_stuck failed (status 0x27)"
    assert dtcs.drain_events() == []
    dtcs.clear()
    assert dtcs.drain_events() == []  # nothing had failed: a clear changes nothing worth logging


def test_bad_debounce_parameters_and_duplicate_codes_are_refused() -> None:
    with pytest.raises(ValueError, match="debounce"):
        Debounce(step_up=0)
    with pytest.raises(ValueError, match="unique"):
        DtcManager(catalogue=CATALOGUE + CATALOGUE[:1])
