"""docker-compose.yml and the Dockerfile.

Fast: every service's `command:` is a `hil` command line the CLI's parser accepts, on the bus its profile is for,
and the services carry the settings the file promises. Slow (``slow``, ``realtime``): where a Docker daemon
answers and a base image is in the local image store, build the image, run the ``local`` profile with
``docker compose`` (or ``docker-compose``) for 15 s, and judge the recorded candump log with ``hil check-log``.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from hil.analysis.candump import load_log
from hil.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"

PROFILES = {
    "vcan": {"recorder": "vcan-recorder", "plant": "vcan-plant", "ecu": "vcan-ecu"},
    "local": {"bus": "bus", "recorder": "recorder", "plant": "plant", "ecu": "ecu"},
}
DEFAULT_PORT = "29536"


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load that refuses a key given twice in one mapping (PyYAML keeps the last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_VAR = re.compile(r"\$(?:\$|\{(\w+)(?:(:?-)([^}]*))?\})")


def _interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution (``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``$$``)."""
    if isinstance(value, str):

        def sub(m: re.Match[str]) -> str:
            if m.group(0) == "$$":
                return "$"
            name, op, default = m.group(1), m.group(2), m.group(3)
            got = env.get(name)
            if (op == ":-" and not got) or (op == "-" and got is None):
                return default
            return got or ""

        return _VAR.sub(sub, value)
    if isinstance(value, list):
        return [_interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: _interpolate(v, env) for k, v in value.items()}
    return value


def _services(env: dict[str, str] | None = None) -> dict[str, Any]:
    doc = yaml.load(COMPOSE.read_text(), Loader=_UniqueKeyLoader)
    return _interpolate(doc["services"], env or {})


SERVICES = _services()


def _argv(svc: dict[str, Any]) -> list[str]:
    cmd = svc["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else [str(a) for a in cmd]


def _parse(argv: list[str]) -> Any:
    assert argv[0] == "hil", f"{argv}: not a `hil` command line"
    try:
        return build_parser().parse_args(argv[1:])
    except SystemExit as err:  # argparse's error: the message is on stderr
        pytest.fail(f"`{shlex.join(argv)}` does not parse with hil's CLI (exit {err.code})")


def _role(name: str) -> str:
    return name.removeprefix("vcan-")


# ------------------------------------------------------------------------------------------------ fast


def test_profiles_and_services() -> None:
    by_profile: dict[str, set[str]] = {}
    for name, svc in SERVICES.items():
        profiles = svc.get("profiles") or []
        assert len(profiles) == 1, f"{name}: every service belongs to exactly one profile, has {profiles}"
        by_profile.setdefault(profiles[0], set()).add(name)
    assert by_profile == {p: set(names.values()) for p, names in PROFILES.items()}


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_settings(name: str) -> None:
    svc = SERVICES[name]
    assert svc["network_mode"] == "host"
    assert svc["image"] == "brake-hil:latest"
    build = svc["build"]
    assert build["context"] == "."
    assert build["network"] == "host"
    assert build["args"]["BASE"] == "python:3.11-slim"
    assert svc["stop_signal"] == "SIGINT"
    assert svc["stop_grace_period"] == "10s"
    assert svc["cap_add"] == ["SYS_NICE"]
    assert svc["environment"]["HIL_NO_FIFO"] == "0"


def test_settings_follow_the_environment() -> None:
    env = {"HIL_IMAGE": "brake-hil:x", "HIL_BASE": "local/python:3.11-slim", "HIL_BUS_PORT": "40001",
           "HIL_RUNS": "/tmp/r", "HIL_NO_FIFO": "1"}
    services = _services(env)
    for name, svc in services.items():
        assert svc["image"] == "brake-hil:x"
        assert svc["build"]["args"]["BASE"] == "local/python:3.11-slim"
        assert svc["environment"]["HIL_NO_FIFO"] == "1"
        if _role(name) == "recorder":
            assert svc["volumes"] == ["/tmp/r:/runs"]
    for name in PROFILES["local"].values():
        argv = _argv(services[name])
        assert "40001" in " ".join(argv) and DEFAULT_PORT not in " ".join(argv), f"{name}: {argv}"


def test_start_order() -> None:
    for names in PROFILES.values():
        if "bus" in names:
            assert SERVICES[names["recorder"]]["depends_on"] == [names["bus"]]
        assert SERVICES[names["plant"]]["depends_on"] == [names["recorder"]]
        assert SERVICES[names["ecu"]]["depends_on"] == [names["recorder"]]


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_command_parses(name: str) -> None:
    argv = _argv(SERVICES[name])
    args = _parse(argv)
    assert callable(args.func)
    assert args.command == {"recorder": "record"}.get(_role(name), _role(name))
    profile = SERVICES[name]["profiles"][0]
    if profile == "vcan":
        assert (args.interface, args.channel) == ("socketcan", "vcan0")
    elif name == "bus":
        assert args.port == int(DEFAULT_PORT)
    else:
        assert (args.bus, args.channel) == ("local", f"127.0.0.1:{DEFAULT_PORT}")
    if _role(name) == "recorder":
        assert args.out == "/runs/candump.log"
        assert SERVICES[name]["volumes"] == ["./runs:/runs"]
    if _role(name) == "plant":
        assert args.scenario == "tracking"
    if _role(name) == "ecu":
        assert (args.controller, args.channels) == ("smc-lpd", 3)  # the tracking scenario's three valves
    if name == "plant":
        assert args.duration == 6.0


def test_dockerfile() -> None:
    lines = [ln.strip() for ln in DOCKERFILE.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert lines[0] == "ARG BASE=python:3.11-slim"
    assert "FROM ${BASE}" in lines
    text = "\n".join(lines)
    assert re.search(r"(?<![\w/-])python(?![\w.:-])", text) is None, "call python3, not python"
    assert "-m pip install --no-cache-dir" in text and "-e ." not in text
    keep = {ln[1:] for ln in DOCKERIGNORE.read_text().splitlines() if ln.startswith("!")}
    for ln in lines:
        if ln.startswith("COPY ") and "--from=" not in ln:
            for src in ln.split()[1:-1]:
                assert (ROOT / src).exists(), f"Dockerfile copies {src}, which does not exist"
                assert src in keep, f"Dockerfile copies {src}, which .dockerignore keeps out"


# ------------------------------------------------------------------------------------------------ slow

RUN_S = 15.0  #: how long the local profile runs at least
PLANT_WAIT_S = 60.0  #: and at most, from `up`, waiting for the plant to finish its scenario
MAX_RMSE_MPA = 0.015
MIN_WINDOW_S = 5.9
RATE_TOL = 0.05  #: relative tolerance of the frame rates in the scenario window (often without SCHED_FIFO)


def _run(cmd: list[str], timeout: float, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False, **kw)


def _tail(text: str, n: int = 40) -> str:
    return "\n".join(text.splitlines()[-n:])


def _docker_or_skip() -> str:
    docker = shutil.which("docker")
    if docker is None:
        pytest.skip("no Docker daemon answers: no `docker` command")
    try:
        info = _run([docker, "info"], timeout=60)
    except subprocess.TimeoutExpired:
        pytest.skip("no Docker daemon answers: `docker info` timed out")
    if info.returncode != 0:
        pytest.skip(f"no Docker daemon answers: `docker info`: {_tail(info.stderr or info.stdout, 1)}")
    return docker


def _base_or_skip(docker: str) -> str:
    if os.environ.get("HIL_DOCKER_BASE"):
        return os.environ["HIL_DOCKER_BASE"]
    for image in ("local/python:3.11-slim", "python:3.11-slim"):
        if _run([docker, "image", "inspect", image], timeout=60).returncode == 0:
            return image
    pytest.skip("no base image: neither local/python:3.11-slim nor python:3.11-slim is in the local image "
                "store; build a base image (Debian-like, python3 >= 3.11) and set HIL_DOCKER_BASE")


def _compose_or_skip(docker: str) -> list[str]:
    if _run([docker, "compose", "version"], timeout=60).returncode == 0:
        return [docker, "compose"]
    v1 = shutil.which("docker-compose")
    if v1 and _run([v1, "version"], timeout=60).returncode == 0:
        return [v1]
    pytest.skip("neither `docker compose` (v2) nor `docker-compose` (v1) works here")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _state(docker: str, project: str, service: str) -> str:
    res = _run([docker, "ps", "-a", "--filter", f"label=com.docker.compose.project={project}",
                "--filter", f"label=com.docker.compose.service={service}", "--format", "{{.State}}"], timeout=60)
    return res.stdout.strip()


def _rate_in(t: np.ndarray, t0: float, t1: float) -> float:
    return float(np.count_nonzero((t >= t0) & (t <= t1)) / (t1 - t0))


@pytest.mark.slow
@pytest.mark.realtime
def test_compose_local_profile(tmp_path: Path) -> None:
    docker = _docker_or_skip()
    base = _base_or_skip(docker)
    compose = _compose_or_skip(docker)

    token = secrets.token_hex(4)
    tag, project = f"brake-hil:test-{token}", f"hiltest{token}"
    runs = tmp_path / "runs"
    runs.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
    env.update(HIL_IMAGE=tag, HIL_BASE=base, HIL_BUS_PORT=str(_free_port()), HIL_RUNS=str(runs))
    cc = [*compose, "-p", project, "-f", str(COMPOSE), "--profile", "local"]
    up_log = tmp_path / "up.log"
    up: subprocess.Popen[bytes] | None = None
    try:
        build = _run([docker, "build", "--network", "host", "--build-arg", f"BASE={base}", "-t", tag, str(ROOT)],
                     timeout=1800)
        assert build.returncode == 0, f"docker build (BASE={base}) failed:\n{_tail(build.stdout + build.stderr)}"

        with up_log.open("wb") as out:
            up = subprocess.Popen([*cc, "up", "--no-build", "--no-color"], stdout=out, stderr=subprocess.STDOUT,
                                  env=env, cwd=ROOT)
            start = time.monotonic()
            time.sleep(RUN_S)
            # the plant exits by itself after its 6 s scenario; give a slow start the time it needs
            while time.monotonic() - start < PLANT_WAIT_S and up.poll() is None:
                if _state(docker, project, "plant") == "exited":
                    break
                time.sleep(0.5)
            time.sleep(0.5)  # the recorder takes the plant's last frames
            stop = _run([*cc, "stop"], timeout=120, env=env, cwd=ROOT)
            try:
                up.wait(timeout=60)
            except subprocess.TimeoutExpired:
                up.kill()
                up.wait(timeout=30)
        up_text = up_log.read_text(errors="replace")
        assert stop.returncode == 0, f"compose stop failed: {_tail(stop.stdout + stop.stderr)}"
        assert _state(docker, project, "plant") == "exited", f"the plant did not finish:\n{_tail(up_text)}"

        log_path = runs / "candump.log"
        assert log_path.is_file() and log_path.stat().st_size > 0, f"no candump log in {runs}:\n{_tail(up_text)}"
        res = _run([sys.executable, "-m", "hil.cli", "check-log", str(log_path)], timeout=300, cwd=ROOT)
        # clean (exit 0), or exit 1 for timing alone: containers here get no SCHED_FIFO, and a stalled plant loop
        # leaves a gap (and `hil run`'s 2 % rate and 98 % frame limits, which check-log applies in the scenario,
        # are often missed there; this test judges the rates itself below, within RATE_TOL); anything else (lost
        # frames, CRC failures, cut lines, a scenario not whole, a sender that stopped, the ECU not running) fails
        assert res.returncode in (0, 1), f"hil check-log failed: {_tail(res.stdout + res.stderr)}"
        check = json.loads(res.stdout)
        kinds = {p["kind"] for p in check.get("problems", [])}
        timing = {"gap", "rate", "frames"}
        if "gap" in kinds:  # a stalled plant loop: the ECU's sensor timeout rightly takes it safe for a moment
            timing.add("ecu_state")
        assert kinds <= timing, f"hil check-log found problems: {check.get('problems')}"
        context = f"check-log: {json.dumps(check)}\n--- compose up:\n{_tail(up_text, 40)}"

        tracking = check.get("tracking")
        assert tracking, f"hil check-log finds no scenario window to judge tracking over\n{context}"
        t0, t1 = (float(x) for x in tracking["window_s"])
        rmse = [float(x) for x in tracking["rmse_MPa_by_channel"]]
        assert tracking["channels"] == 3 and len(rmse) == 3, context
        assert t1 - t0 >= MIN_WINDOW_S, f"scenario window {t0:.3f}..{t1:.3f} s is short\n{context}"
        assert max(rmse) <= MAX_RMSE_MPA, f"tracking RMSE {rmse} MPa over {MAX_RMSE_MPA}\n{context}"
        assert check["crc_failures"] == 0 and check["unknown_ids"] == [], context

        log = load_log(log_path)  # the window is in log time, as load_log's timestamps are
        rates = {name: _rate_in(log.messages(name), t0, t1) for name in ("PlantPressures", "ValveCommandA")}
        for name, nominal in (("PlantPressures", 1000.0), ("ValveCommandA", 100.0)):
            assert abs(rates[name] - nominal) <= RATE_TOL * nominal, (
                f"{name} at {rates[name]:.1f} Hz in the scenario window, expected {nominal:.0f} Hz "
                f"(+-{RATE_TOL:.0%}); by_message: {check['by_message'].get(name)}\n{context}"
            )
        print(f"compose local profile ({' '.join(compose)}, BASE={base}): window {t1 - t0:.3f} s, "
              f"RMSE {rmse} MPa, rates {rates}")
    finally:
        if up is not None and up.poll() is None:
            up.kill()
            up.wait(timeout=30)
        _run([*cc, "down", "-v", "--remove-orphans"], timeout=180, env=env, cwd=ROOT)
        _run([docker, "rmi", tag], timeout=180)
