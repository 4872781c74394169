"""`hil diag` against real processes: a broker (`hil bus`), the rig (`hil plant`) and the ECU (`hil ecu`), each its
own process as a user starts them, and the tester run as a subprocess the way a user types it.

One rig serves the module; the tests run in file order: the pressures are read while the rig runs, then the DTC
test stops the rig (the ECU fails its sensor-timeout monitor) and the rest talk to the ECU alone, which leaves
the shared CPUs to the testers. Marked realtime.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import marked_pids

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.realtime]


class Procs:
    """Separately launched `hil` processes; every one is stopped and reaped, whatever happens."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.marker = uuid.uuid4().hex
        self.env = {**os.environ, "HIL_TEST_MARKER": self.marker, "PYTHONPATH": str(ROOT), "HIL_NO_FIFO": "1"}
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen[str]:
        p = subprocess.Popen([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, env=self.env, text=True,
                             stdout=subprocess.PIPE, stderr=open(self.tmp / f"{name}.err", "w"))  # noqa: SIM115
        self.procs[name] = p
        return p

    def bus(self, name: str = "bus") -> list[str]:
        p = self.start(name, "bus", "--port", "0")
        assert p.stdout is not None
        channel = p.stdout.readline().strip()
        assert channel.startswith("127.0.0.1:"), channel
        return ["--bus", "local", "-c", channel]

    def err(self, name: str) -> str:
        return (self.tmp / f"{name}.err").read_text()

    def stop(self, name: str, timeout: float = 10.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        p.communicate(timeout=timeout)
        return p.returncode

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(5)
            if p.stdout is not None:
                p.stdout.close()
        for pid in marked_pids(self.marker):
            os.kill(pid, signal.SIGKILL)

    def diag(self, bus: list[str], *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "hil.cli", "diag", *bus, *args], cwd=ROOT, env=self.env,
                              capture_output=True, text=True, timeout=timeout)


class Rig:
    def __init__(self, procs: Procs, bus: list[str]) -> None:
        self.procs = procs
        self.bus = bus

    def diag(self, *args: str) -> subprocess.CompletedProcess[str]:
        return self.procs.diag(self.bus, *args)

    def ok(self, *args: str) -> str:
        res = self.diag(*args)
        assert res.returncode == 0, f"hil diag {' '.join(args)}: {res.stderr}"
        assert "Traceback" not in res.stderr
        return res.stdout

    def json(self, *args: str) -> Any:
        return json.loads(self.ok(*args, "--json"))

    def values(self, did: str) -> list[dict[str, Any]]:
        (d,) = self.json("read", did)["dids"]
        return d["values"]


def one_line_error(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    procs = Procs(tmp_path_factory.mktemp("diag"))
    try:
        bus = procs.bus()
        procs.start("ecu", "ecu", *bus, "--channels", "3")
        procs.start("plant", "plant", *bus, "--scenario", "tracking", "--duration", "20")
        r = Rig(procs, bus)
        deadline = time.monotonic() + 20
        while "Ctrl-C to stop" not in procs.err("ecu") and time.monotonic() < deadline:
            time.sleep(0.1)  # the ECU is on the bus: from here the rig's standstill and the zeros take 0.3 s
        while True:  # the ECU runs (EcuState 1) once it has the rig's frames and its sensor zeros
            res = r.diag("read", "ecu_state", "--json", "--timeout", "0.5")
            if res.returncode == 0 and json.loads(res.stdout)["dids"][0]["values"][0]["value"] == 1:
                break
            assert time.monotonic() < deadline, f"the ECU never ran: {res.stderr} {procs.err('ecu')}"
            assert procs.procs["ecu"].poll() is None, procs.err("ecu")
            time.sleep(0.2)
        yield r
        for name in ("plant", "ecu", "bus"):
            procs.stop(name)
        assert "Traceback" not in procs.err("ecu") + procs.err("plant")
    finally:
        procs.close()
        assert marked_pids(procs.marker) == []


def test_read_identification_and_pressures(rig: Rig) -> None:
    ident, pressures = rig.json("read", "F195", "wheel_pressures")["dids"]
    assert ident["value"] == "brake-hil 0.1.0"
    values = pressures["values"]
    assert [v["unit"] for v in values] == ["MPa"] * 4
    for v in values[:3]:  # the ECU drives three channels
        assert isinstance(v["value"], float) and -0.2 < v["value"] < 10.0, values
    assert values[3]["value"] is None  # channel 4: not available
    text = rig.ok("read", "0xF195", "wheel_pressures", "coil_currents", "temperature").splitlines()
    assert text[0] == '0xF195 software_version: "brake-hil 0.1.0"', text
    assert text[1] == "0x0102 wheel_pressures:" and text[2].startswith("  WheelPressure1 "), text
    assert text[2].endswith(" MPa") and any(t.endswith(" mA") for t in text) and text[-1].endswith(" degC"), text


def test_dtcs_when_the_rig_stops(rig: Rig) -> None:
    assert rig.procs.stop("plant") in (0, 1, 130)
    time.sleep(1.0)  # 50 ms to fail, 0.5 s to confirm
    text = rig.ok("dtc")
    assert "C1020-87  sensor_timeout  status 0x2F" in text, text
    assert "status bits: testFailed, testFailedThisOperationCycle, pendingDTC, confirmedDTC" in text, text
    assert "pressure sensor frame (PlantPressures) missing" in text, text

    frame = rig.json("dtc", "--snapshot", "C1020-87")
    assert frame["name"] == "sensor_timeout" and "confirmedDTC" in frame["status_bits"]
    by_name = {s["name"]: s["values"] for s in frame["snapshots"]}
    assert [v["unit"] for v in by_name["wheel_pressures"]] == ["MPa"] * 4
    assert all(isinstance(v["value"], float) for v in by_name["wheel_pressures"][:3])
    assert by_name["coil_currents"][0]["unit"] == "mA" and by_name["temperature"][0]["unit"] == "degC"
    frozen_at = by_name["ecu_time"][0]["value"]

    assert rig.ok("clear", "all").startswith("cleared all DTCs")
    time.sleep(0.3)  # the rig is still away: the monitor fails again, with a new freeze frame
    again = rig.ok("dtc", "--snapshot", "sensor_timeout")
    assert "freeze frame (snapshot record 0x01):" in again, again
    (line,) = [x for x in again.splitlines() if "ecu_time" in x]
    assert int(line.split()[-2]) > frozen_at, (line, frozen_at)


def test_session_extended(rig: Rig) -> None:
    out = rig.ok("session", "extended")
    assert "extended session" in out and "P2server_max 50 ms" in out, out
    assert rig.values("active_session")[0]["label"] == "extended"
    rig.ok("session", "default")  # the next test finds it there


def test_negative_response_is_one_line_exit_2(rig: Rig) -> None:
    line = one_line_error(rig.diag("read", "0x9999"))
    assert "NRC 0x31 requestOutOfRange" in line and "0x9999" in line, line
    # `write` enters the extended session itself (in the default one the service would be 0x7F), where a
    # read-only DID is out of range
    assert "NRC 0x31" in one_line_error(rig.diag("write", "master_pressure", "1.0"))


def test_a_refused_calibration_start_says_why() -> None:
    """NRC 0x22 to the routine's start is the ECU seeing a braking demand: the line says so and what to do."""
    import argparse
    import contextlib

    from hil.cli.diag import _routine
    from hil.run.tester import NegativeResponseError

    class Refusing:
        nrc = 0x22

        def extended(self, restore: bool) -> Any:
            return contextlib.nullcontext()

        def routine(self, sub: int, mask: int | None = None) -> dict[str, Any]:
            raise NegativeResponseError(self.nrc, "RoutineControl 0x0301")

    tester = Refusing()
    args = argparse.Namespace(results=False, stop=False, wait=False, json=False)
    with pytest.raises(NegativeResponseError, match=r"NRC 0x22 conditionsNotCorrect for the calibration's start: "
                                                    r"the ECU calibrates only while no braking demand stands"):
        _routine(tester, args, None)
    tester.nrc = 0x7E  # any other NRC as the ECU gave it
    with pytest.raises(NegativeResponseError, match=r"^ECU answered NRC 0x7E .* for RoutineControl 0x0301$"):
        _routine(tester, args, None)


def test_malformed_input_is_named(rig: Rig) -> None:
    assert "'whel_pressures'" in one_line_error(rig.diag("read", "whel_pressures"))


def test_what_the_tester_accepts() -> None:
    """The parsers behind those one-line errors, without processes."""
    from hil.errors import ConfigError
    from hil.run import tester as t

    assert [t.parse_did(x) for x in ("F195", "0x0102", "wheel_pressures", "f186")] == [0xF195, 0x0102, 0x0102, 0xF186]
    assert [t.parse_dtc(x) for x in ("C1011-2A", "c10112a", "0x50112A", "wheel1_stuck")] == [0x50112A] * 4
    assert t.parse_hex(["22 F1 95"]) == t.parse_hex(["22F195"]) == t.parse_hex(["0x22,0xF1", "95"]) == b"\x22\xf1\x95"
    assert t.parse_byte("0x2F", "--mask") == t.parse_byte("2f", "--mask") == 0x2F
    assert t.parse_values(0x0201, ["40", "80.5"]) == {"slope": 40.0, "offset": 80.5}
    for call, named in ((lambda: t.parse_did("F19X"), "'F19X'"), (lambda: t.parse_dtc("C10-2A"), "'C10-2A'"),
                        (lambda: t.parse_hex(["2 F1"]), "'2 F1'"), (lambda: t.parse_byte("100", "--mask"), "'100'"),
                        (lambda: t.parse_values(0x0210, ["nan"]), "'nan'"),
                        (lambda: t.parse_values(0x0201, ["1"]), "takes 2 value(s)"),
                        # beyond a float32: it was an OverflowError traceback from the packing
                        (lambda: t.parse_values(0x0201, ["1e39", "85"]), "beyond what its f4 field carries")):
        with pytest.raises(ConfigError, match=named.replace("(", r"\(").replace(")", r"\)")):
            call()
    assert t.nrc_name(0x31) == "requestOutOfRange" and t.nrc_name(0x7F) == "serviceNotSupportedInActiveSession"


def test_write_enters_the_extended_session_and_reads_back(rig: Rig) -> None:
    from ecu import controller_defaults

    lam = controller_defaults("smc-lpd")["lam"]  # the value `hil ecu` runs with: it keeps tracking as before
    out = rig.json("write", "gain_lam", repr(lam))
    assert out["written"]["did"] == "0x0210" and out["written"]["values"][0]["value"] == lam


def test_functional_and_raw_requests(rig: Rig) -> None:
    text = rig.ok("--functional", "read", "F195", "active_session")
    assert "brake-hil 0.1.0" in text
    assert "session 1 (default)" in text, text  # every `write` above left the session as it found it
    res = rig.diag("raw", "10 02")  # programming session: no boot loader here
    assert res.stdout.strip() == "7F 10 12"
    assert "NRC 0x12 subFunctionNotSupported for the request 10 02" in one_line_error(res)


def test_no_ecu_on_the_bus(tmp_path: Path) -> None:
    procs = Procs(tmp_path)
    try:
        bus = procs.bus()
        t0 = time.monotonic()
        line = one_line_error(procs.diag(bus, "read", "F195", "--timeout", "0.5"))
        assert time.monotonic() - t0 < 15
        assert "no ECU answered" in line and "is `hil ecu` running on the same bus" in line, line
    finally:
        procs.close()
        assert marked_pids(procs.marker) == []
