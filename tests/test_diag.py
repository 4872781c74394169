"""The ECU's diagnostics from the outside: udsoncan's client over can-isotp, on the bus the ECU already uses.

In lockstep (:mod:`hil.run.diaglink`: the rig and the ECU node in simulated time, a tester node on their bus,
every answer the same on every run) and against real processes on the local bus (broker, plant with a sensor
fault, ECU, each its own `hil` command; the tester is this test process). Judged by what udsoncan decodes:
identification, DTCs and their ISO status bits before and after a stuck wheel-1 sensor, the freeze frame, the
clear and what it gives back, NRCs, sessions and S3, writes, ECUReset, the calibration routine.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import isotp
import pytest
import udsoncan
from support import ended_well_but_for_timing
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection
from udsoncan.exceptions import NegativeResponseException

from ecu.dtc import lookup
from hil.nodes.diag import ERROR_EVENTS
from hil.run.diaglink import LockstepIsoTpConnection, LockstepRig, client_config
from hil.run.faults import Fault, FaultSchedule
from hil.scenarios import scenario

STUCK1 = lookup("wheel1_stuck").code
TF, TFTOC, PDTC, CDTC, TNCSLC, TFSLC, TNCTOC = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40
FAILED_MASK = TF | TFTOC | PDTC | CDTC | TFSLC


def stuck_rig(at: float = 1.003) -> LockstepRig:
    return LockstepRig(scenario("tracking"), "smc-lpd", faults=FaultSchedule.of(Fault(kind="sensor_stuck", at=at,
                                                                                          channel=1)))


@pytest.fixture
def rig() -> Iterator[LockstepRig]:
    r = stuck_rig()
    yield r
    r.close()


def client(rig: LockstepRig, functional: bool = False) -> Client:
    return Client(LockstepIsoTpConnection(rig, functional=functional), config=client_config())


def failed(c: Client) -> dict[int, int]:
    return {d.id: d.status.get_byte_as_int() for d in c.get_dtc_by_status_mask(FAILED_MASK).service_data.dtcs}


def test_identification_and_live_values(rig: LockstepRig) -> None:
    rig.advance(0.8)
    with client(rig) as c:
        values = c.read_data_by_identifier([0xF187, 0xF18C, 0xF195]).service_data.values
        assert values == {0xF187: "BHIL-ECU-0001   ", 0xF18C: "EMU-000000000001", 0xF195: "brake-hil 0.1.0 "}
        live = c.read_data_by_identifier([0x0101, 0x0102, 0x0110, 0x0111]).service_data.values
        ecu = rig.ecu
        # the ECU's own readings, to the DID's 1 kPa plus what the pressures moved (at most 1 MPa/s) in the
        # one period between the answer's first frame and its last
        assert live[0x0101]["MasterPressure"] == pytest.approx(ecu.pm / 1e6, abs=0.012)
        for ch in range(3):
            assert live[0x0102][f"WheelPressure{ch + 1}"] == pytest.approx(ecu.pw[ch] / 1e6, abs=0.012)
        assert live[0x0102]["WheelPressure4"] is None  # a three-channel ECU: not available
        assert live[0x0110]["ActiveController"] == 4 and live[0x0111]["EcuState"] == 1  # smc-lpd, run
        zeros = c.read_data_by_identifier(0x0120).service_data.values[0x0120]
        learnt = rig.ecu.zero.offsets
        assert [zeros[k] for k in ("master", "wheel1", "wheel2", "wheel3")] == pytest.approx(
            [o / 1e6 for o in learnt], abs=0.00006)
        cal = c.read_data_by_identifier(0x0201).service_data.values[0x0201]
        assert cal["slope"] == pytest.approx(ecu.tables[0].slope_mA_per_MPa, rel=1e-6)


def test_dtc_before_and_after_a_stuck_wheel_sensor_then_clear(rig: LockstepRig) -> None:
    rig.advance(0.9)
    with client(rig) as c:
        assert failed(c) == {}  # healthy so far: nothing failed since the (power-on) clear
        rig.advance(1.0)  # the wheel-1 sensor is stuck from 1.003 s
        statuses = failed(c)
        assert set(statuses) == {STUCK1}, {hex(k): hex(v) for k, v in statuses.items()}
        assert statuses[STUCK1] & (TF | TFTOC | PDTC | CDTC | TFSLC) == TF | TFTOC | PDTC | CDTC | TFSLC
        assert rig.ecu.faults & 64 and rig.ecu.commands[0].current == 0.0  # bit 6; channel 1 off
        ident = c.get_dtc_snapshot_identification().service_data.dtcs
        assert [(d.id, d.snapshots) for d in ident] == [(STUCK1, [1])]
        (dtc,) = c.get_dtc_snapshot_by_dtc_number(STUCK1, record_number=1).service_data.dtcs
        frame = {s.did: s.data for s in dtc.snapshots}
        found = next(e for e in rig.ecu.events if e[1] == "SENSOR_FAULT")
        # frozen at the first failure: the monitors' finding plus the DTC debounce (5 periods)
        assert found[0] < frame[0x0100]["time"] / 1000.0 <= found[0] + 0.06
        assert 0.3 < frame[0x0101]["MasterPressure"] < 2.0  # the master was rising through ~1.2 MPa then
        stuck_at = next(r["reading"] for r in rig.injections.records if r.get("action") == "started")
        # held where it stuck (less the zero the ECU learnt, within the sensor's +-5 kPa offset)
        assert frame[0x0102]["WheelPressure1"] == pytest.approx(stuck_at, abs=0.006)
        assert frame[0x0104]["AmbientTemperature"] == pytest.approx(20.0, abs=0.1)
        c.clear_dtc(0xFFFFFF)
        assert failed(c) == {}
        rig.advance(0.011)
        assert not rig.ecu.faults & 64  # the channel is given back (EcuFaults of the next period)...
        rig.advance(0.5)
        assert set(failed(c)) == {STUCK1}  # ... and the fault, still there, found again


def test_negative_responses(rig: LockstepRig) -> None:
    rig.advance(0.5)
    config = client_config()
    config["data_identifiers"][0x9999] = udsoncan.DidCodec(">B")  # the client knows it, the ECU does not
    with Client(LockstepIsoTpConnection(rig), config=config) as c:
        with pytest.raises(NegativeResponseException) as e:
            c.read_data_by_identifier(0x9999)
        assert e.value.response.code == 0x31  # requestOutOfRange
        with pytest.raises(NegativeResponseException) as e:
            c.write_data_by_identifier(0x0210, {"lam": 4.0})  # a gain, in the default session
        assert e.value.response.code == 0x7F  # serviceNotSupportedInActiveSession
        with pytest.raises(NegativeResponseException) as e:
            c.start_routine(0x0301)
        assert e.value.response.code == 0x7E  # subFunctionNotSupportedInActiveSession
        conn = c.conn
        conn.send(bytes([0x85, 0x01]))  # ControlDTCSetting: not offered
        assert conn.wait_frame(timeout=0.1) == bytes([0x7F, 0x85, 0x11])
        conn.send(bytes([0x22, 0xF1]))  # a DID cut short
        assert conn.wait_frame(timeout=0.1) == bytes([0x7F, 0x22, 0x13])


def test_functional_requests_answer_and_suppress_nrcs(rig: LockstepRig) -> None:
    rig.advance(0.5)
    conn = LockstepIsoTpConnection(rig, functional=True).open()
    conn.send(bytes([0x3E, 0x00]))
    assert conn.wait_frame(timeout=0.1) == bytes([0x7E, 0x00])  # TesterPresent to 0x7DF, answered on 0x748
    conn.send(bytes([0x22, 0x99, 0x99]))
    assert conn.wait_frame(timeout=0.2) is None  # NRC 0x31 to a functional request: not sent


def test_a_gain_the_law_divides_by_cannot_be_written_zero(rig: LockstepRig) -> None:
    """`write gain_lam 0` was accepted, and the ECU process died at its next step (eq 27 divides by lam)."""
    rig.advance(0.5)
    with client(rig) as c:
        c.change_session(3)
        with pytest.raises(NegativeResponseException) as e:
            c.write_data_by_identifier(0x0210, {"lam": 0.0})
        assert e.value.response.code == 0x31
        assert all(law.params["lam"] > 0 for law in rig.ecu.ctrls)
    rig.advance(0.5)  # and it goes on controlling
    assert rig.ecu.state == 1


def test_extended_session_writes_and_s3(rig: LockstepRig) -> None:
    rig.advance(0.5)
    with client(rig) as c:
        c.change_session(3)
        c.write_data_by_identifier(0x0210, {"lam": 4.0})
        assert all(law.params["lam"] == 4.0 for law in rig.ecu.ctrls)
        c.write_data_by_identifier(0x0202, {"slope": 45.0, "offset": 80.0})
        assert rig.ecu.tables[1].slope_mA_per_MPa == pytest.approx(45.0, rel=1e-6)
        assert rig.ecu.tables[1].offset == pytest.approx(0.080, rel=1e-6)
        with pytest.raises(NegativeResponseException) as e:
            c.write_data_by_identifier(0x0202, {"slope": -1.0, "offset": 80.0})
        assert e.value.response.code == 0x31
        assert c.read_data_by_identifier(0xF186).service_data.values[0xF186]["session"] == 3
        rig.advance(5.1)  # no request for longer than S3 (5 s): back to the default session
        assert c.read_data_by_identifier(0xF186).service_data.values[0xF186]["session"] == 1
        with pytest.raises(NegativeResponseException):
            c.write_data_by_identifier(0x0210, {"lam": 3.0})


def test_ecu_reset_starts_again_and_keeps_the_fault_memory(rig: LockstepRig) -> None:
    rig.advance(1.9)
    with client(rig) as c:
        assert STUCK1 in failed(c)
        c.ecu_reset(1)
        events = [e for e in rig.ecu.events if e[1] == "RESET"]
        assert events and "ECUReset" in events[-1][3]
        rig.advance(0.05)
        statuses = failed(c)
        # a new operation cycle: testFailedThisOperationCycle cleared until the monitor fails again; confirmed kept
        assert statuses[STUCK1] & CDTC and statuses[STUCK1] & TFSLC
        assert c.read_data_by_identifier(0x0111).service_data.values[0x0111]["EcuState"] in (0, 1)


def test_the_calibration_routine_from_a_tester() -> None:
    rig = LockstepRig(scenario("calibration"), "ol-lpd")
    try:
        rig.advance(0.3)
        with client(rig) as c:
            c.change_session(3)
            c.start_routine(0x0301)
            for _ in range(60):  # up to 30 s of the sweep, the session kept alive
                rig.advance(0.5)
                c.tester_present()
                res = c.get_routine_result(0x0301).service_data.routine_status_record
                if res[0] != 1:  # no longer running
                    break
            assert res[0] == 2, f"routine state {res[0]}: {[e for e in rig.ecu.events if e[1] == 'CALIBRATION']}"
            import struct

            lines = struct.unpack(">8f", res[1:33])
            # eq (21) of valve 1: 43.52 mA/MPa + 85.63 mA (docs/model.md); hil calibrate measures 43.46 + 85.79
            assert lines[0] == pytest.approx(43.5, rel=0.01) and lines[1] == pytest.approx(85.7, abs=1.0)
            assert all(math.isnan(v) for v in lines[2:])  # a one-channel rig
            assert rig.ecu.tables[0].slope_mA_per_MPa == pytest.approx(lines[0], rel=1e-5)
    finally:
        rig.close()


def _start(c: Client) -> int | None:
    """The calibration routine started: None, or the NRC it got."""
    try:
        c.start_routine(0x0301)
    except NegativeResponseException as e:
        return int(e.response.code)
    return None


@pytest.mark.parametrize("fault", [None, "corrupt_crc", "drop"])
def test_the_calibration_is_refused_while_braking(fault: str | None) -> None:
    """A braking demand refuses the routine (NRC 0x22), and the ECU says why in an event. Demand frames that
    fail E2E, or a few lost ones, are still a rig braking: refused too (a review found both let it start)."""
    rig = LockstepRig(scenario("tracking"), "smc-lpd")
    demand_id = rig.codec.frame_id("BrakePressureDemand")
    send = rig.plant.bus.send
    sent: list[int] = []

    def faulty(msg: can.Message, timeout: float | None = None) -> None:  # from 1.5 s of the rig's run
        if msg.arbitration_id == demand_id and rig.t >= 1.5:
            sent.append(1)
            if fault == "drop" and len(sent) <= 20:  # twenty frames lost, 0.2 s
                return
            if fault == "corrupt_crc":  # every one from here with its CRC broken
                msg.data[-1] ^= 0xFF
        send(msg, timeout)

    rig.plant.bus.send = faulty  # type: ignore[method-assign]
    try:
        rig.advance(1.56)
        assert rig.ecu.demand[0] > 0.5e6 and (fault is None or len(sent) >= 5)  # braking
        with client(rig) as c:
            c.change_session(3)
            if fault is not None:  # the ECU sees the fault: no usable demand for periods, and it went safe
                assert rig.ecu._demand_empty_periods >= 2 and rig.ecu.state == 2
            for _ in range(ERROR_EVENTS + 2):  # a tester retrying: refused every time, the events capped
                assert _start(c) == 0x22
            why = [e[3] for e in rig.ecu.events if e[1] == "CALIBRATION"]
            assert len(why) == ERROR_EVENTS and rig.ecu.diag.refused_starts == ERROR_EVENTS + 2
            assert why[0].startswith("routine refused (NRC 0x22): a braking demand stands (") and "channel 1" in why[0]
            assert why[-1].endswith("(further refusals are only counted)")
            assert not any(e[1] == "CALIBRATION" and "started" in e[3] for e in rig.ecu.events)
    finally:
        rig.close()


def test_the_calibration_is_taken_once_the_demand_has_stopped_for_a_second() -> None:
    """A demand that stopped coming (the rig gone mid-brake) refused every start until the ECU was reset."""
    rig = LockstepRig(scenario("tracking"), "smc-lpd")
    try:
        rig.advance(2.0)
        rig.plant.step = lambda _t: None  # type: ignore[method-assign]  # the rig stops mid-brake
        with client(rig) as c:
            c.change_session(3)
            rig.advance(0.8)  # only the ECU runs on, its last demand still standing
            assert rig.ecu.demand[0] > 0.5e6 and rig.ecu.state == 2  # safe: demand lost
            c.tester_present()
            assert _start(c) == 0x22  # 0.8 s: a rig that may come back
            rig.advance(0.3)
            c.tester_present()
            assert _start(c) is None
            assert c.get_routine_result(0x0301).service_data.routine_status_record[0] == 1  # running
    finally:
        rig.close()


def test_the_routine_fits_only_the_channels_of_its_mask() -> None:
    """A valve masked out of the routine (known bad: here its drops fall as the current rises) does not fail it
    for the others; before, every channel was fitted and the bad one's line failed the routine."""
    from hil.run.calibrate import SweepPoint

    rig = LockstepRig(scenario("tracking-4ch"), "smc-lpd")
    try:
        diag = rig.ecu.diag
        good, bad = ((230.0, 3.5), (180.0, 2.0), (130.0, 0.5)), ((230.0, 0.5), (180.0, 2.0), (130.0, 3.5))
        points = [SweepPoint(g[0], 1.0, [True] * 4, [g[1], b[1], g[1], g[1]], 6.0, [0.0] * 4)
                  for g, b in zip(good, bad)]

        class Done:  # what the finished sweep leaves: its points, no error
            error = None
            _tx_counter: dict[str, int] = {}

        Done.points = points  # type: ignore[attr-defined]
        for mask, state in ((0b1101, "COMPLETED"), (0b0011, "FAILED")):  # channel 2 out of the mask, then in
            diag.calibration, diag._mask = Done(), mask
            diag._finish_calibration(rig.t, stopped=False)
            assert diag._routine.state.name == state, [e for e in rig.ecu.events if e[1] == "CALIBRATION"]
            if state == "COMPLETED":  # channel 2's results not given, and its table left as it was
                results = diag._routine.results
                assert all(math.isnan(v) for v in results[2:4]) and not any(math.isnan(v) for v in results[4:8])
        assert "channel 2: the fitted line -33.33333 mA/MPa" in rig.ecu.events[-2][3]
    finally:
        rig.close()


# --- real processes ---------------------------------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.slow
def test_udsoncan_against_real_processes_on_the_local_bus(tmp_path: Path) -> None:
    from test_separation import Parts

    faults = tmp_path / "stuck.toml"
    faults.write_text('[[fault]]\nkind = "sensor_stuck"\nat = 1.5\nchannel = 1\n')
    parts = Parts(tmp_path)
    try:
        ch = parts.bus()
        bus = ["--bus", "local", "-c", ch]
        parts.start("plant", "plant", *bus, "--scenario", "tracking", "--duration", "20", "--faults", str(faults))
        parts.start("ecu", "ecu", *bus, "--channels", "3")
        with can.Bus(interface="hil-local", channel=ch) as tester:
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:  # the ECU is up when its EcuStatusA is on the bus
                msg = tester.recv(0.5)
                if msg is not None and msg.arbitration_id == 0x210:
                    break
            else:
                pytest.fail(f"no EcuStatusA within 20 s: {parts.err('ecu')}")
            stack = isotp.CanStack(tester, address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=0x740,
                                                                 rxid=0x748),
                                   params={"tx_data_length": 8, "tx_data_min_length": 8, "tx_padding": 0xAA})
            with Client(PythonIsoTpConnection(stack), config=client_config()) as c:
                version = c.read_data_by_identifier(0xF195).service_data.values[0xF195]
                assert version.strip() == "brake-hil 0.1.0"
                before = failed(c)
                deadline = time.monotonic() + 8.0
                after: dict[int, Any] = {}
                while time.monotonic() < deadline:
                    after = failed(c)
                    if STUCK1 in after and after[STUCK1] & CDTC:
                        break
                    time.sleep(0.2)
                assert STUCK1 in after and after[STUCK1] & CDTC, (before, after, parts.err("ecu"))
                (dtc,) = c.get_dtc_snapshot_by_dtc_number(STUCK1, record_number=1).service_data.dtcs
                frame = {s.did: s.data for s in dtc.snapshots}
                assert frame[0x0102]["WheelPressure1"] > 0.3
                with pytest.raises(NegativeResponseException) as e:
                    c.write_data_by_identifier(0x0210, {"lam": 4.0})
                assert e.value.response.code == 0x7F
                c.clear_dtc(0xFFFFFF)
                assert STUCK1 not in failed(c)
        assert before == {}
        for name in ("ecu", "plant"):
            assert parts.procs[name].poll() is None, f"{name} died: {parts.err(name)}"
        rc, _ = parts.stop("ecu")
        assert ended_well_but_for_timing(rc, parts.err("ecu")), parts.err("ecu")
        assert "Traceback" not in parts.err("ecu") + parts.err("plant")
    finally:
        parts.close()


def test_udsoncan_sees_the_status_availability_mask(rig: LockstepRig) -> None:
    rig.advance(0.2)
    with client(rig) as c:
        resp = c.get_number_of_dtc_by_status_mask(0xFF)
        assert resp.service_data.status_availability.get_byte_as_int() == 0x7F
        assert resp.service_data.dtc_format == udsoncan.Dtc.Format.ISO14229_1


def test_a_gain_that_makes_the_readings_coarse_gets_the_period_mean() -> None:
    """set_gain of reading_lsb_MPa (not a UDS DID; a Python caller's) turns the law's coarse rule on: the node
    then sums each period's wheel readings for it, as it does for a law built coarse."""
    r = LockstepRig(scenario("tracking"), "smc-lpd", dbc="dbc/brake_hil_fd.dbc")  # 0.25 kPa readings: not coarse
    try:
        law = r.ecu.ctrls[0]
        seen: list[float | None] = []
        step = law.step
        law.step = lambda meas: (seen.append(meas.pw_mean), step(meas))[1]  # type: ignore[method-assign]
        r.advance(1.0)
        assert seen and all(m is None for m in seen)
        assert r.ecu.diag is not None and r.ecu.diag.set_gain("reading_lsb_MPa", 0.02) is None
        assert law._coarse  # type: ignore[attr-defined]
        seen.clear()
        r.advance(0.5)
        assert len(seen) >= 40 and all(m is not None and math.isfinite(m) for m in seen[1:])
        assert r.ecu.diag.set_gain("reading_lsb_MPa", 0.0) is None and not law._coarse  # type: ignore[attr-defined]
        assert r.ecu._mean_sums is None
        r.advance(0.5)
        # coarse again: until a period has brought readings there is no mean, not the one from before
        assert r.ecu.diag.set_gain("reading_lsb_MPa", 0.02) is None
        assert r.ecu._pw_mean(0) is None
    finally:
        r.close()
