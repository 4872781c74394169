"""The vcan tier: tests marked ``vcan`` run natively where vcan0 and vcan1 exist (or can be created), else all
together in one user-mode Linux guest (``hil.guest``), else they skip with the reason.

In the guest case the host session does not run their bodies: the first one due boots a guest that runs
``pytest`` on exactly the delegated node ids, with a reporter that writes each phase's outcome to a file on the
host; the host then reports those outcomes as its own, test by test, so ``-m vcan`` shows the same ids pass, fail
or skip as they did in the guest. A guest that dies, or a test it never reported, is a failure, never a skip.
``HIL_VCAN_GUEST=0`` turns the guest off (the tests then skip where the host has no vcan).
``HIL_VCAN_REQUIRED=1`` (set by ``.ci/run``) turns a skip into a failure: CI must not pass without the tier.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
from _pytest.reports import TestReport

ROOT = Path(__file__).resolve().parents[1]
REPORT_ENV = "HIL_GUEST_REPORT"
INTERFACES = ("vcan0", "vcan1")


def _have_interfaces() -> bool:
    return all(Path(f"/sys/class/net/{i}").exists() for i in INTERFACES)


def _try_create() -> bool:
    """Create vcan0/vcan1 as root where the kernel has vcan; False (quietly) where it cannot."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    if shutil.which("modprobe"):
        subprocess.run(["modprobe", "vcan"], capture_output=True)
    for i in INTERFACES:
        if not Path(f"/sys/class/net/{i}").exists():
            if subprocess.run(["ip", "link", "add", "dev", i, "type", "vcan"], capture_output=True).returncode:
                return False
        subprocess.run(["ip", "link", "set", i, "mtu", "72", "up"], capture_output=True)  # CAN FD
    return _have_interfaces()


class VcanTier:
    def __init__(self, config: pytest.Config) -> None:
        self.config = config
        self.mode: str | None = None  # "native", "guest", "skip"
        self.reason = ""
        self.kernel: Any = None
        self.delegated: list[pytest.Item] = []
        self.failing: list[pytest.Item] = []
        self.results: dict[str, list[dict[str, Any]]] | None = None
        self.guest_seconds = 0.0
        self.guest_error: str | None = None
        self.guest_output = ""

    def decide(self) -> None:
        if self.mode is not None:
            return
        if _have_interfaces() or _try_create():
            self.mode = "native"
            return
        if os.environ.get("HIL_VCAN_GUEST", "1") == "0":
            self.mode, self.reason = "skip", "no vcan0/vcan1 here and HIL_VCAN_GUEST=0"
            return
        from hil.guest import uml

        self.kernel, reasons = uml.find_kernel()
        if self.kernel is None:
            self.mode = "skip"
            self.reason = "no vcan0/vcan1 here and no user-mode Linux guest: " + "; ".join(reasons)
        else:
            self.mode = "guest"

    @pytest.hookimpl(trylast=True)
    def pytest_collection_modifyitems(self, config: pytest.Config, items: list[pytest.Item]) -> None:
        wanted = [it for it in items if it.get_closest_marker("vcan") is not None]
        if not wanted:
            return
        self.decide()
        if self.mode == "skip":
            if os.environ.get("HIL_VCAN_REQUIRED") == "1":
                self.failing = wanted
                return
            for it in wanted:
                it.add_marker(pytest.mark.skip(reason=self.reason))
        elif self.mode == "guest":
            self.delegated = wanted

    def pytest_runtest_setup(self, item: pytest.Item) -> None:
        if item in self.failing:
            pytest.fail(f"HIL_VCAN_REQUIRED=1, but the vcan tier cannot run: {self.reason}", pytrace=False)

    def _run_guest(self) -> None:
        from hil.guest import uml

        with tempfile.TemporaryDirectory(prefix="hil-vcan-tier-") as tmp:
            report = Path(tmp) / "report.jsonl"
            argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                    *[it.nodeid for it in self.delegated]]
            env = {**os.environ, REPORT_ENV: str(report)}
            started = time.monotonic()
            try:
                res = uml.run(argv, kernel=self.kernel, cwd=Path(str(self.config.rootpath)), env=env,
                              timeout=float(os.environ.get("HIL_VCAN_GUEST_TIMEOUT", "900")))
                self.guest_output = res.output
            except uml.GuestError as err:
                self.guest_error = str(err)
            self.guest_seconds = time.monotonic() - started
            self.results = {}
            if report.exists():
                for line in report.read_text().splitlines():
                    rec = json.loads(line)
                    self.results.setdefault(rec["nodeid"], []).append(rec)

    def pytest_runtest_protocol(self, item: pytest.Item, nextitem: pytest.Item | None) -> bool | None:
        if item not in self.delegated:
            return None
        if self.results is None:
            self._run_guest()
        assert self.results is not None
        ihook = item.ihook
        ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
        records = list(self.results.get(item.nodeid) or [])
        phases = {r["when"]: r["outcome"] for r in records}
        # complete: setup failed or skipped, or a call and a teardown; anything less died in the guest
        complete = phases.get("setup") in ("failed", "skipped") or {"call", "teardown"} <= phases.keys()
        if not complete:
            why = self.guest_error or "the guest did not report this test to its end"
            tail = "\n".join(self.guest_output.splitlines()[-30:])
            records = [r for r in records if r["when"] == "setup"] + [
                {"when": "call", "outcome": "failed", "duration": 0.0,
                 "longrepr": f"vcan tier: {why}\n--- end of the guest's output ---\n{tail}"}]
        for rec in records:
            longrepr: Any = rec.get("longrepr")
            if rec["outcome"] == "skipped" and isinstance(longrepr, list):
                longrepr = tuple(longrepr)
            elif rec["outcome"] == "failed" and longrepr:
                longrepr = f"[ran in the user-mode Linux guest]\n{longrepr}"
            report = TestReport(item.nodeid, item.location, {k: 1 for k in item.keywords}, rec["outcome"],
                                longrepr, rec["when"], sections=[tuple(s) for s in rec.get("sections", [])],
                                duration=rec.get("duration", 0.0))
            ihook.pytest_runtest_logreport(report=report)
        ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
        return True

    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        if self.mode == "guest" and self.results is not None:
            kernel = f"{self.kernel.path} {self.kernel.version}"
            terminalreporter.write_line(
                f"vcan tier: {len(self.delegated)} tests ran in a user-mode Linux guest ({kernel}) "
                f"in {self.guest_seconds:.1f} s" + (f"; guest error: {self.guest_error}" if self.guest_error else ""))


class GuestReporter:
    """Inside the guest: every phase's outcome as one JSON line in ``$HIL_GUEST_REPORT`` (a host file)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def pytest_runtest_logreport(self, report: TestReport) -> None:
        if report.outcome == "skipped" and isinstance(report.longrepr, tuple):
            longrepr: Any = [str(x) for x in report.longrepr]
        else:
            longrepr = None if report.longrepr is None else str(report.longrepr)
        rec = {"nodeid": report.nodeid, "when": report.when, "outcome": report.outcome, "longrepr": longrepr,
               "duration": report.duration, "sections": [list(s) for s in report.sections]}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get(REPORT_ENV):
        config.pluginmanager.register(GuestReporter(os.environ[REPORT_ENV]), "hil-guest-reporter")
    elif not config.pluginmanager.has_plugin("hil-vcan-tier"):
        config.pluginmanager.register(VcanTier(config), "hil-vcan-tier")
