"""Security defaults: nothing listens beyond loopback; the local bus serves frames only, no files, no config.

The listening sockets of a process are found as the kernel shows them: its socket inodes from /proc/PID/fd,
matched against /proc/net/tcp, tcp6, udp and udp6.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from support import marked_pids, reap

from hil.bus.local import RECORD, Broker, LocalBus

ROOT = Path(__file__).resolve().parents[1]
LISTEN = "0A"  # TCP state of a listening socket in /proc/net/tcp*


def _addr(text: str) -> tuple[str, int]:
    """'0100007F:1F90' (IPv4, little-endian words) or the 32-hex-digit IPv6 form -> (address, port)."""
    host, port = text.split(":")
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        ip = ipaddress.IPv4Address(raw[::-1])
    else:
        ip = ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
    return str(ip), int(port, 16)


def _inodes(pid: int) -> set[str]:
    found = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            link = os.readlink(fd)
        except OSError:
            continue
        if link.startswith("socket:["):
            found.add(link[8:-1])
    return found


def bound_sockets(pid: int) -> list[tuple[str, str, int, str]]:
    """(protocol, address, port, state) of every TCP/UDP socket of ``pid`` that listens or is bound."""
    mine = _inodes(pid)
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        path = Path(f"/proc/net/{proto}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if len(fields) < 10 or fields[9] not in mine:
                continue
            addr, port = _addr(fields[1])
            state = fields[3]
            if proto.startswith("tcp") and state != LISTEN:
                continue  # a connection, not a listener
            out.append((proto, addr, port, state))
    return out


def _loopback(addr: str) -> bool:
    ip = ipaddress.ip_address(addr)
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def _env(marker: str = "") -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "HIL_NO_FIFO": "1", "HIL_TEST_MARKER": marker}


def test_hil_bus_listens_on_loopback_only() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "bus"], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        channel = proc.stdout.readline().strip()
        host, port = channel.rsplit(":", 1)
        assert host == "127.0.0.1"
        socks = bound_sockets(proc.pid)
        assert (("tcp", "127.0.0.1", int(port), LISTEN)) in socks
        assert socks and all(_loopback(addr) for _, addr, _, _ in socks), socks
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err  # a stop is the normal end of a bus, not an interruption


@pytest.mark.realtime
def test_a_run_listens_on_loopback_only(tmp_path: Path) -> None:
    marker = uuid.uuid4().hex
    cmd = [sys.executable, "-m", "hil.cli", "run", "--controller", "smc", "--duration", "2", "--out",
           str(tmp_path), "--no-progress", "--bus", "local"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(marker), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    seen: dict[int, list] = {}
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and proc.poll() is None:
            for pid in marked_pids(marker):
                try:
                    socks = bound_sockets(pid)
                except OSError:
                    continue
                if socks:
                    seen[pid] = socks
            if len(seen) >= 1 and (tmp_path / "candump.log").exists():
                break
            time.sleep(0.1)
        out, err = proc.communicate(timeout=60)
    finally:
        reap(proc)
    # the run completed (ok, or degraded by the shared machine's scheduling: the verdict is not this test's
    # subject, the sockets are)
    assert proc.returncode in (0, 1), err
    listeners = [s for socks in seen.values() for s in socks]
    assert listeners, "the run's broker was never seen listening"
    assert all(_loopback(addr) for _, addr, _, _ in listeners), listeners


def _raw(broker: Broker) -> socket.socket:
    s = socket.create_connection((broker.host, broker.port), timeout=2.0)
    deadline = time.monotonic() + 2.0
    while broker.client_count < 1 and time.monotonic() < deadline:
        time.sleep(0.005)
    return s


def _closed_without_reply(s: socket.socket) -> bool:
    """True when the broker closes the connection without having sent a single byte."""
    got = b""
    s.settimeout(5.0)
    try:
        while True:
            chunk = s.recv(4096)
            if not chunk:
                return got == b""
            got += chunk
    except ConnectionResetError:
        return got == b""
    except TimeoutError:
        return False  # still open


@pytest.mark.parametrize(
    "payload",
    [
        b"GET /../../../../etc/passwd HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
        b"GET / HTTP/1.0\r\n\r\n",  # 18 bytes: less than one record, dropped after a second
        b'{"interface": "socketcan", "channel": "can0", "bitrate": 500000}\n',  # python-can-remote style config
        b"\xff" * 64,
    ],
)
def test_garbage_and_http_get_are_disconnected_and_nothing_served(payload: bytes) -> None:
    with Broker().start() as broker:
        s = _raw(broker)
        s.sendall(payload)
        assert _closed_without_reply(s)
        s.close()
        assert broker.stats["bad_records"] == 1 and broker.stats["frames_in"] == 0
        assert broker.host == "127.0.0.1"  # what a client sends never changes where the broker listens


def test_the_broker_sends_nothing_unasked_and_keeps_serving_others() -> None:
    with Broker().start() as broker:
        with LocalBus(broker.channel) as a, LocalBus(broker.channel) as b:
            s = _raw(broker)
            s.settimeout(0.3)
            with pytest.raises(TimeoutError):
                s.recv(1)  # no banner, no greeting, nothing until another client sends a frame
            s.sendall(b"GET / HTTP/1.1\r\n\r\n" + b"x" * 8)
            assert _closed_without_reply(s)
            import can

            a.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
            got = b.recv(2.0)
            assert got is not None and got.arbitration_id == 0x100
            s.close()


def test_the_wire_has_no_room_for_configuration() -> None:
    # a record is a frame and only a frame: an unknown flag or a combination no frame has (BRS without FD), a
    # length no frame has, a non-zero reserved field or an ID beyond its format disconnects the sender
    bad = [
        RECORD.pack(0.0, 0x100, 0x20, 8, 0, bytes(8)),  # BRS without FD
        RECORD.pack(0.0, 0x100, 0x80, 8, 0, bytes(8)),  # the notice flag from a client
        RECORD.pack(0.0, 0x100, 0x00, 9, 0, bytes(8)),
        RECORD.pack(0.0, 0x100, 0x10, 9, 0, bytes(8)),  # CAN FD has no 9-byte frame
        RECORD.pack(0.0, 0x100, 0x12, 8, 0, bytes(8)),  # CAN FD has no remote frame
        RECORD.pack(0.0, 0x100, 0x00, 8, 1, bytes(8)),
        RECORD.pack(0.0, 0x800, 0x00, 8, 0, bytes(8)),
    ]
    for record in bad:
        with Broker().start() as broker:
            s = _raw(broker)
            s.sendall(record)
            assert _closed_without_reply(s)
            s.close()
            assert broker.stats["bad_records"] == 1
