"""The ECU's UDS server (ecu.uds) judged by udsoncan's own client: identification, live DIDs, sessions and S3,
ECUReset, writes, routines, DTCs with freeze frames, clearing, and every NRC, over a connection that hands the
client's bytes straight to UdsServer.handle. The client's DID codecs (hil.run.diaglink.TableCodec, which
`hil diag` uses too) are built with ``struct`` from the DID table's fields, so the table, not the server's
encoder, is what the bytes are checked against; a few responses are also pinned byte for byte."""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

import pytest
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import BaseConnection
from udsoncan.exceptions import NegativeResponseException, TimeoutException

from core.errors import ConfigError
from ecu.dtc import SNAPSHOT_SIGNALS, DtcManager
from ecu.uds import (
    DEFAULT,
    DIDS,
    EXTENDED,
    ROUTINES,
    SNAPSHOT_DIDS,
    Identification,
    RoutineState,
    RoutineStatus,
    UdsServer,
    did_markdown,
    routine_markdown,
)
from hil.run.diaglink import client_config as diaglink_config

IDENT = Identification("BH-4711-ECU", "SN-000123", "0.1.0")
STUCK1 = 0x50112A
UNKNOWN_DID = 0x0399


class FakeBackend:
    """A node's side of the server, in SI; it remembers what it was asked."""

    def __init__(self, ident: Identification = IDENT) -> None:
        self.ident = ident
        self.values: dict[str, list[float]] = {
            "master_pressure": [2.5e6],
            "wheel_pressures": [1.0e6, 2.0006e6, -0.1e6, math.nan],
            "coil_currents": [0.25, 0.3105, 0.0, 1.9999],
            "temperature": [-3.0],
            "active_controller": [4.0], "ecu_state": [1.0], "ecu_faults": [33.0],
            "sensor_zeros": [1234.0, -4900.0, 0.0, 20e3, math.nan],
            **{f"calibration{n}": [43.46e-9, 0.08579] for n in range(1, 5)},
            **{d.name: [math.nan] for d in DIDS if d.name.startswith("gain_")},
            "gain_lam": [200.0], "gain_k": [0.02],
        }
        self.writes: list[tuple[str, tuple[float, ...]]] = []
        self.resets: list[int] = []
        self.idle = True
        self.routine = RoutineStatus(RoutineState.NOT_STARTED)
        self.starts: list[list[float]] = []

    def identification(self) -> Identification:
        return self.ident

    def read(self, did: str) -> Sequence[float]:
        return self.values[did]

    def write(self, did: str, values: Sequence[float]) -> int | None:
        if did.startswith("gain_") and not 0 <= values[0] <= 1e6:
            return 0x31
        self.writes.append((did, tuple(values)))
        self.values[did] = list(values)
        return None

    def start_routine(self, routine: str, options: Sequence[float]) -> int | None:
        if not self.idle:
            return 0x22
        self.starts.append(list(options))
        self.routine = RoutineStatus(RoutineState.RUNNING)
        return None

    def stop_routine(self, routine: str) -> int | None:
        self.routine = RoutineStatus(RoutineState.STOPPED)
        return None

    def routine_status(self, routine: str) -> RoutineStatus:
        return self.routine

    def request_reset(self, kind: int) -> None:
        self.resets.append(kind)


class DirectConnection(BaseConnection):
    """udsoncan connection whose other end is UdsServer.handle, at the time ``now`` the test sets."""

    def __init__(self, server: UdsServer) -> None:
        super().__init__("direct")
        self.server = server
        self.now = 0.0
        self.functional = False
        self.rx: deque[bytes] = deque()
        self.opened = False

    def open(self) -> DirectConnection:
        self.opened = True
        return self

    def close(self) -> None:
        self.opened = False

    def is_open(self) -> bool:
        return self.opened

    def empty_rxqueue(self) -> None:
        self.rx.clear()

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        response = self.server.handle(payload, self.now, self.functional)
        if response is not None:
            self.rx.append(response)

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        if not self.rx:
            raise TimeoutException("the server sent nothing")
        return self.rx.popleft()


def client_config() -> dict[str, Any]:
    """The project's tester configuration (hil.run.diaglink: one struct-built codec per DID of the table),
    plus a DID the client knows and the server does not."""
    config = diaglink_config(request_timeout=1.0)
    config["data_identifiers"][UNKNOWN_DID] = udsoncan.DidCodec(">B")
    return config


class Rig:
    def __init__(self, ident: Identification = IDENT) -> None:
        self.backend = FakeBackend(ident)
        self.dtcs = DtcManager()
        self.server = UdsServer(self.backend, self.dtcs)
        self.conn = DirectConnection(self.server)
        self.client = Client(self.conn, config=client_config())  # type: ignore[arg-type]

    def raw(self, request: bytes, functional: bool = False) -> bytes | None:
        return self.server.handle(request, self.conn.now, functional)

    def fail(self, ref: str, periods: int, t0: float = 0.0, snapshot: dict[str, float] | None = None) -> float:
        t = t0
        for _ in range(periods):
            t += 0.01
            self.dtcs.report(ref, True, t, snapshot)
        return t


@pytest.fixture()
def rig() -> Iterator[Rig]:
    r = Rig()
    with r.client:
        yield r


def nrc_of(call: Any) -> int:
    with pytest.raises(NegativeResponseException) as err:
        call()
    return int(err.value.response.code)


# --- identification and live values -------------------------------------------------------------------------

def test_identification_reads_through_udsoncan(rig: Rig) -> None:
    values = rig.client.read_data_by_identifier([0xF195, 0xF187, 0xF18C]).service_data.values
    assert values == {0xF195: "0.1.0".ljust(16), 0xF187: "BH-4711-ECU".ljust(16), 0xF18C: "SN-000123".ljust(16)}
    assert nrc_of(lambda: rig.client.read_data_by_identifier(0xF190)) == 0x31  # no VIN given: not supported
    assert rig.raw(b"\x22\xf1\x95") == b"\x62\xf1\x95" + b"0.1.0" + b" " * 11


def test_a_vin_is_supported_when_the_backend_gives_one_and_bad_strings_are_refused() -> None:
    r = Rig(Identification("A", "B", "C", vin="WVWZZZ1JZXW000001"))
    with r.client:
        assert r.client.read_data_by_identifier(0xF190).service_data.values[0xF190] == "WVWZZZ1JZXW000001"
    with pytest.raises(ConfigError, match="at most 16"):
        Rig(Identification("X" * 17, "B", "C"))
    with pytest.raises(ConfigError, match="ASCII"):
        Rig(Identification("A", "B", "versión"))


@pytest.mark.parametrize(("did", "expected"), [
    (0x0101, {"MasterPressure": 2.5}),
    (0x0102, {"WheelPressure1": 1.0, "WheelPressure2": 2.001, "WheelPressure3": -0.1, "WheelPressure4": None}),
    (0x0103, {"CoilCurrent1": 250.0, "CoilCurrent2": 310.5, "CoilCurrent3": 0.0, "CoilCurrent4": 1999.9}),
    (0x0104, {"AmbientTemperature": -3.0}),
    (0x0110, {"ActiveController": 4}), (0x0111, {"EcuState": 1}), (0x0112, {"EcuFaults": 33}),
    (0x0120, {"master": 0.0012, "wheel1": -0.0049, "wheel2": 0.0, "wheel3": 0.02, "wheel4": None}),
    (0x0202, {"slope": 43.46, "offset": 85.79}),
    (0x0210, {"lam": 200.0}), (0x0211, {"k": 0.02}),
])
def test_live_values_decode_to_the_backends_values_in_the_tables_units(rig: Rig, did: int,
                                                                         expected: dict[str, float | None]) -> None:
    got = rig.client.read_data_by_identifier(did).service_data.values[did]
    assert got.keys() == expected.keys()
    for name, want in expected.items():
        if want is None:
            assert got[name] is None, name
        else:
            assert got[name] == pytest.approx(want, rel=1e-6, abs=1e-9), name


def test_a_gain_the_active_law_lacks_reads_nan_and_many_dids_come_in_one_response(rig: Rig) -> None:
    values = rig.client.read_data_by_identifier([0x0212, 0x0101, 0xF186, 0x0100]).service_data.values
    assert math.isnan(values[0x0212]["eta"])
    assert values[0x0101] == {"MasterPressure": pytest.approx(2.5)}
    assert values[0xF186] == {"session": 1}
    assert values[0x0100] == {"time": 0}
    rig.conn.now = 12.3456
    assert rig.client.read_data_by_identifier(0x0100).service_data.values[0x0100] == {"time": 12346}


@pytest.mark.parametrize(("pa", "raw"), [(2.5e6, b"\x09\xc4"), (40e6, b"\x7f\xff"), (-40e6, b"\x80\x01"),
                                         (math.nan, b"\x80\x00"), (-0.1e6, b"\xff\x9c"), (0.0004e6, b"\x00\x00")])
def test_pressures_are_int16_kpa_saturated_with_a_not_available_code(rig: Rig, pa: float, raw: bytes) -> None:
    rig.backend.values["master_pressure"] = [pa]
    assert rig.raw(b"\x22\x01\x01") == b"\x62\x01\x01" + raw


def test_unsupported_dids_are_left_out_when_another_is_supported(rig: Rig) -> None:
    assert rig.raw(b"\x22\x12\x34\x01\x11\xab\xcd") == b"\x62\x01\x11\x01"


# --- sessions, S3, TesterPresent, ECUReset -------------------------------------------------------------------

def test_session_control_carries_p2_and_p2_star_as_udsoncan_parses_them(rig: Rig) -> None:
    assert rig.raw(b"\x10\x03") == b"\x50\x03\x00\x32\x01\xf4"
    response = rig.client.change_session(EXTENDED)
    assert response.service_data.session_echo == EXTENDED
    assert response.service_data.p2_server_max == pytest.approx(0.050)
    assert response.service_data.p2_star_server_max == pytest.approx(5.0)
    assert rig.server.session == EXTENDED
    assert rig.client.read_data_by_identifier(0xF186).service_data.values[0xF186] == {"session": 3}
    rig.client.change_session(DEFAULT)
    assert rig.server.session == DEFAULT
    assert nrc_of(lambda: rig.client.change_session(0x02)) == 0x12  # programming: no boot loader


def test_s3_expiry_falls_back_to_the_default_session_and_says_so(rig: Rig) -> None:
    rig.client.change_session(EXTENDED)
    rig.server.drain_events()
    rig.server.tick(4.99)
    assert rig.server.session == EXTENDED
    rig.server.tick(5.0)
    assert rig.server.session == DEFAULT
    (event,) = rig.server.drain_events()
    assert (event.t, event.kind) == (5.0, "session")
    assert event.text == "S3 timeout (5 s without a request): extended session -> default session"


def test_tester_present_keeps_the_session_physically_and_functionally(rig: Rig) -> None:
    rig.client.change_session(EXTENDED)
    rig.conn.now = 4.0
    assert rig.client.tester_present().service_data is not None
    rig.server.tick(8.99)
    assert rig.server.session == EXTENDED
    assert rig.server.handle(b"\x3e\x80", 8.99, functional=True) is None  # suppressed, but a request
    rig.server.tick(13.98)
    assert rig.server.session == EXTENDED
    rig.server.tick(13.99)
    assert rig.server.session == DEFAULT
    assert rig.raw(b"\x3e\x00") == b"\x7e\x00"


def test_a_request_after_s3_finds_the_default_session_even_without_a_tick(rig: Rig) -> None:
    rig.client.change_session(EXTENDED)
    rig.conn.now = 6.0
    assert nrc_of(lambda: rig.client.write_data_by_identifier(0x0211, {"k": 0.03})) == 0x7F


@pytest.mark.parametrize("kind", [1, 3])
def test_ecu_reset_answers_then_requests_the_reset_in_a_new_cycle_and_the_default_session(rig: Rig,
                                                                                          kind: int) -> None:
    rig.fail("wheel1_stuck", 5)
    assert rig.dtcs.status("wheel1_stuck") == 0x27
    rig.client.change_session(EXTENDED)
    response = rig.client.ecu_reset(kind)
    assert response.service_data.reset_type_echo == kind
    assert rig.backend.resets == [kind]
    assert rig.server.session == DEFAULT
    assert rig.dtcs.status("wheel1_stuck") == 0x65  # TFTOC cleared, TNCTOC set: a new operation cycle
    assert rig.raw(bytes((0x11, 0x80 | kind))) is None and rig.backend.resets == [kind, kind]
    assert nrc_of(lambda: rig.client.ecu_reset(2)) == 0x12


# --- WriteDataByIdentifier -----------------------------------------------------------------------------------

def test_writes_in_the_extended_session_reach_the_backend_in_si(rig: Rig) -> None:
    rig.client.change_session(EXTENDED)
    rig.client.write_data_by_identifier(0x0202, {"slope": 45.5, "offset": 80.25})
    rig.client.write_data_by_identifier(0x0211, {"k": 0.03})
    (cal, slope_offset), (gain, k) = rig.backend.writes
    assert cal == "calibration2" and slope_offset == pytest.approx((45.5e-9, 0.08025), rel=1e-7)
    assert (gain, k) == ("gain_k", (0.03,))  # float64: the value as --param takes it
    assert rig.client.read_data_by_identifier(0x0202).service_data.values[0x0202] == {
        "slope": pytest.approx(45.5), "offset": pytest.approx(80.25)}
    assert [e.kind for e in rig.server.drain_events()] == ["session", "write", "write"]


def test_write_nrcs(rig: Rig) -> None:
    assert nrc_of(lambda: rig.client.write_data_by_identifier(0x0211, {"k": 0.03})) == 0x7F  # default session
    rig.client.change_session(EXTENDED)
    assert nrc_of(lambda: rig.client.write_data_by_identifier(0x0211, {"k": -1.0})) == 0x31  # backend's range
    assert nrc_of(lambda: rig.client.write_data_by_identifier(0x0211, {"k": math.inf})) == 0x31
    assert nrc_of(lambda: rig.client.write_data_by_identifier(0x0101, {"MasterPressure": 1.0})) == 0x31  # read-only
    assert rig.raw(b"\x2e\x12\x34\x00") == b"\x7f\x2e\x31"
    assert rig.raw(b"\x2e\x02\x11" + bytes(9)) == b"\x7f\x2e\x13"  # 8 bytes of data, not 9
    assert rig.raw(b"\x2e\x02\x11") == b"\x7f\x2e\x13"
    assert rig.backend.writes == []


# --- RoutineControl ------------------------------------------------------------------------------------------

def test_the_calibration_routine_starts_stops_and_reports_in_the_extended_session(rig: Rig) -> None:
    (cal,) = ROUTINES
    assert nrc_of(lambda: rig.client.start_routine(cal.rid)) == 0x7E  # start: extended only
    assert nrc_of(lambda: rig.client.get_routine_result(cal.rid)) == 0x24  # never started
    rig.client.change_session(EXTENDED)
    response = rig.client.start_routine(cal.rid, b"\x03")
    assert (response.service_data.routine_id_echo, response.service_data.routine_status_record) == (0x0301, b"\x01")
    assert rig.backend.starts == [[3.0]]
    assert nrc_of(lambda: rig.client.start_routine(cal.rid)) == 0x24  # already running
    assert rig.client.stop_routine(cal.rid).service_data.routine_status_record == b"\x03"
    assert nrc_of(lambda: rig.client.stop_routine(cal.rid)) == 0x24  # not running
    rig.backend.idle = False
    assert nrc_of(lambda: rig.client.start_routine(cal.rid)) == 0x22
    rig.backend.idle = True
    rig.client.start_routine(cal.rid)
    assert rig.backend.starts[-1] == []  # no option record: every channel
    rig.backend.routine = RoutineStatus(RoutineState.COMPLETED, (43.5e-9, 0.0856, 44.25e-9, 0.0901))
    record = rig.client.get_routine_result(cal.rid).service_data.routine_status_record
    assert record[0] == RoutineState.COMPLETED and len(record) == 1 + 32
    values = struct.unpack(">8f", record[1:])
    assert values[:4] == pytest.approx((43.5, 85.6, 44.25, 90.1), rel=1e-6)
    assert all(math.isnan(v) for v in values[4:])
    assert nrc_of(lambda: rig.client.start_routine(0x0302)) == 0x31
    assert nrc_of(lambda: rig.client.start_routine(cal.rid, b"\x01\x02")) == 0x13


def test_leaving_the_extended_session_stops_a_running_routine(rig: Rig) -> None:
    rig.client.change_session(EXTENDED)
    rig.client.start_routine(0x0301)
    rig.server.tick(5.0)
    assert rig.backend.routine.state == RoutineState.STOPPED
    assert [e.kind for e in rig.server.drain_events()][-2:] == ["session", "routine"]


# --- DTCs ----------------------------------------------------------------------------------------------------

def snap() -> dict[str, float]:
    return {"MasterPressure": 3.2e6, "WheelPressure1": 2.95e6, "WheelPressure2": 1.5e6, "WheelPressure3": 0.0,
            "CoilCurrent1": 0.1234, "CoilCurrent2": 0.2, "CoilCurrent3": 0.0, "AmbientTemperature": 23.46}


def test_dtcs_by_status_mask_before_and_after_failures(rig: Rig) -> None:
    supported = rig.client.get_supported_dtc().service_data
    assert len(supported.dtcs) == 32 and {d.status.get_byte_as_int() for d in supported.dtcs} == {0x50}
    assert supported.status_availability.get_byte_as_int() == 0x7F
    count = rig.client.get_number_of_dtc_by_status_mask(0x01).service_data
    assert (count.dtc_count, count.dtc_format) == (0, 0x01)
    assert rig.client.get_dtc_by_status_mask(0x2F).service_data.dtcs == []
    rig.fail("wheel1_stuck", 60, snapshot=snap())
    rig.fail("sensor_timeout", 5)
    found = rig.client.get_dtc_by_status_mask(0x01).service_data.dtcs
    assert {d.id: d.status.get_byte_as_int() for d in found} == {STUCK1: 0x2F, 0x502087: 0x27}
    stuck = next(d for d in found if d.id == STUCK1)
    assert stuck.status.test_failed and stuck.status.confirmed and stuck.status.pending
    assert not stuck.status.test_not_completed_this_operation_cycle
    assert rig.client.get_number_of_dtc_by_status_mask(0x08).service_data.dtc_count == 1
    assert rig.raw(b"\x19\x01\x08") == b"\x59\x01\x7f\x01\x00\x01"
    assert rig.raw(b"\x19\x02\x08") == b"\x59\x02\x7f\x50\x11\x2a\x2f"


def test_the_freeze_frame_reads_back_through_udsoncan(rig: Rig) -> None:
    rig.fail("wheel1_stuck", 5, snapshot=snap())
    rig.fail("wheel1_stuck", 20, t0=0.05, snapshot={"MasterPressure": 9e6})  # later values are not frozen
    ident = rig.client.get_dtc_snapshot_identification().service_data.dtcs
    assert [(d.id, d.snapshots) for d in ident] == [(STUCK1, [1])]
    for record in (0x01, 0xFF):
        (dtc,) = rig.client.get_dtc_snapshot_by_dtc_number(STUCK1, record_number=record).service_data.dtcs
        assert dtc.status.get_byte_as_int() == 0x27
        assert [(s.record_number, s.did) for s in dtc.snapshots] == [(1, did) for did in SNAPSHOT_DIDS]
        data = {s.did: s.data for s in dtc.snapshots}
        assert data[0x0100] == {"time": 50}
        assert data[0x0101] == {"MasterPressure": pytest.approx(3.2)}
        assert data[0x0102] == {"WheelPressure1": pytest.approx(2.95), "WheelPressure2": pytest.approx(1.5),
                                "WheelPressure3": 0.0, "WheelPressure4": None}
        assert data[0x0103] == {"CoilCurrent1": pytest.approx(123.4), "CoilCurrent2": pytest.approx(200.0),
                                "CoilCurrent3": 0.0, "CoilCurrent4": None}
        assert data[0x0104] == {"AmbientTemperature": pytest.approx(23.5)}  # 0.1 degC resolution
    (plain,) = rig.client.get_dtc_snapshot_by_dtc_number(0x501228, record_number=1).service_data.dtcs
    assert plain.status.get_byte_as_int() == 0x50 and plain.snapshots == []  # no failure: DTC and status only
    assert nrc_of(lambda: rig.client.get_dtc_snapshot_by_dtc_number(0x123456, 1)) == 0x31
    assert nrc_of(lambda: rig.client.get_dtc_snapshot_by_dtc_number(STUCK1, 2)) == 0x31


def test_clear_one_dtc_then_all(rig: Rig) -> None:
    rig.fail("wheel1_stuck", 5, snapshot=snap())
    rig.fail("wheel2_bias", 5)
    rig.client.clear_dtc(STUCK1)
    assert [d.id for d in rig.client.get_dtc_by_status_mask(0x01).service_data.dtcs] == [0x501228]
    assert rig.client.get_dtc_snapshot_identification().service_data.dtcs[0].id == 0x501228
    assert nrc_of(lambda: rig.client.clear_dtc(0x501100)) == 0x31
    rig.client.clear_dtc()
    assert rig.client.get_dtc_by_status_mask(0xFF).service_data.dtc_count == 32  # all back to 0x50
    assert rig.client.get_number_of_dtc_by_status_mask(0x2F).service_data.dtc_count == 0
    assert rig.client.get_dtc_snapshot_identification().service_data.dtcs == []
    assert [e.text for e in rig.server.drain_events()] == [
        "ClearDiagnosticInformation 0x50112A: 1 DTC(s)", "ClearDiagnosticInformation 0xFFFFFF: 32 DTC(s)"]


# --- negative responses --------------------------------------------------------------------------------------

@pytest.mark.parametrize(("request_", "extended", "nrc"), [
    (b"\x85\x01", False, 0x11),  # ControlDTCSetting: not implemented
    (b"\x10", False, 0x13),
    (b"\x10\x03\x00", False, 0x13),
    (b"\x10\x05", False, 0x12),
    (b"\x11\x02", False, 0x12),
    (b"\x3e\x01", False, 0x12),
    (b"\x3e\x00\x00", False, 0x13),
    (b"\x22\xf1", False, 0x13),
    (b"\x22\xf1\x95\x01", False, 0x13),
    (b"\x22\x12\x34", False, 0x31),
    (b"\x22" + b"\xf1\x87" * 300, False, 0x14),  # 5401 bytes: beyond ISO-TP's 4095
    (b"\x2e\x02\x11" + bytes(8), False, 0x7F),
    (b"\x19\x07\xff", False, 0x12),
    (b"\x19\x82\xff", False, 0x12),  # 0x19 has no suppress bit
    (b"\x19\x02", False, 0x13),
    (b"\x19\x04\x50\x11\x2a", False, 0x13),
    (b"\x14\xff\xff", False, 0x13),
    (b"\x14\x12\x34\x56", False, 0x31),
    (b"\x31\x01\x03\x01", False, 0x7E),
    (b"\x31\x04\x03\x01", False, 0x12),
    (b"\x31\x03\x03", False, 0x13),
    (b"\x31\x03\x12\x34", False, 0x31),
    (b"\x31\x01\x12\x34", True, 0x31),
    (b"\x31\x02\x03\x01\x00", True, 0x13),
])
def test_negative_responses_physical_and_functional(request_: bytes, extended: bool, nrc: int) -> None:
    r = Rig()
    if extended:
        r.raw(b"\x10\x03")
    assert r.raw(request_) == bytes((0x7F, request_[0], nrc))
    suppressed = nrc in (0x11, 0x12, 0x31, 0x7E, 0x7F)
    assert r.raw(request_, functional=True) == (None if suppressed else bytes((0x7F, request_[0], nrc)))


def test_udsoncan_sees_the_nrcs_of_the_wrong_service_length_did_and_session(rig: Rig) -> None:
    assert nrc_of(lambda: rig.client.request_seed(1)) == 0x11  # SecurityAccess: not offered
    with rig.client.payload_override(b"\x22\xf1"):
        assert nrc_of(lambda: rig.client.read_data_by_identifier(0xF195)) == 0x13
    assert nrc_of(lambda: rig.client.read_data_by_identifier(UNKNOWN_DID)) == 0x31
    assert nrc_of(lambda: rig.client.write_data_by_identifier(0x0210, {"lam": 100.0})) == 0x7F
    assert nrc_of(lambda: rig.client.start_routine(0x0301)) == 0x7E


def test_functional_requests_get_positive_answers_and_suppress_only_those_nrcs(rig: Rig) -> None:
    rig.conn.functional = True
    assert rig.client.tester_present().service_data is not None
    assert rig.client.read_data_by_identifier(0xF195).service_data.values[0xF195].strip() == "0.1.0"
    with pytest.raises(TimeoutException):  # NRC 0x31 suppressed for a functional request: nothing comes back
        rig.client.read_data_by_identifier(UNKNOWN_DID)
    assert rig.raw(b"\x10\x83", functional=True) is None and rig.server.session == EXTENDED
    assert rig.raw(b"", functional=False) is None


# --- the tables ----------------------------------------------------------------------------------------------

def test_the_did_and_routine_tables_render_and_the_snapshot_dids_match_the_freeze_frame() -> None:
    lines = did_markdown().splitlines()
    assert len(lines) == 2 + len(DIDS)
    assert any(line.startswith("| 0x0101 | `master_pressure` | 2 | MasterPressure: int16 x 0.001 MPa | default, "
                               "extended | - |") for line in lines)
    assert any(line.startswith("| 0x0202 | `calibration2` | 8 | slope: float32 mA/MPa; offset: float32 mA |")
               and "| default, extended | extended |" in line for line in lines)
    assert "| 0x0301 | `calibrate_valves` | channel_mask: uint8 |" in routine_markdown()
    by_did = {d.did: d for d in DIDS}
    assert len(by_did) == len(DIDS)
    names = [f.name for did in SNAPSHOT_DIDS[1:] for f in by_did[did].fields]
    assert tuple(names) == SNAPSHOT_SIGNALS
    assert [by_did[did].size for did in SNAPSHOT_DIDS] == [4, 2, 8, 8, 2]
