"""The local bus: relay between clients, no echo, loopback only, idempotent shutdown, python-can registry."""

from __future__ import annotations

import socket
import time

import can
import pytest

from hil.bus.local import INTERFACE, RECORD, Broker, LocalBus, dead_reason, parse_channel
from hil.errors import ConfigError


@pytest.fixture
def broker():
    with Broker().start() as b:
        yield b


def _wait_clients(b: Broker, n: int) -> None:
    deadline = time.monotonic() + 2.0
    while b.client_count < n and time.monotonic() < deadline:
        time.sleep(0.005)
    assert b.client_count == n


def _msg(arb: int = 0x123, data: bytes = b"\x01\x02\x03") -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def test_relays_to_every_other_client_and_not_back(broker: Broker) -> None:
    with (
        can.Bus(interface=INTERFACE, channel=broker.channel) as a,
        can.Bus(interface=INTERFACE, channel=broker.channel) as b,
        can.Bus(interface=INTERFACE, channel=broker.channel) as c,
    ):
        _wait_clients(broker, 3)
        a.send(_msg(0x100, b"\xaa\xbb"))
        for bus in (b, c):
            got = bus.recv(2.0)
            assert got is not None
            assert (got.arbitration_id, bytes(got.data), got.dlc, got.is_extended_id) == (
                0x100,
                b"\xaa\xbb",
                2,
                False,
            )
            assert abs(got.timestamp - time.time()) < 5.0  # stamped by the broker
        assert a.recv(0.1) is None  # never echoed to the sender
        b.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))
        got = a.recv(2.0)
        assert got is not None and got.is_extended_id and got.arbitration_id == 0x1ABCDE
    assert broker.stats["frames_in"] == 2


def test_many_frames_arrive_in_order(broker: Broker) -> None:
    with LocalBus(broker.channel) as a, LocalBus(broker.channel) as b:
        _wait_clients(broker, 2)
        for k in range(500):
            a.send(_msg(0x200, k.to_bytes(2, "little")))
        seen = [int.from_bytes(b.recv(2.0).data, "little") for _ in range(500)]  # type: ignore[union-attr]
    assert seen == list(range(500))


@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.1", "::"])
def test_refuses_non_loopback_bind(host: str) -> None:
    with pytest.raises(ConfigError, match="loopback"):
        Broker(host)


def test_client_refuses_non_loopback_channel() -> None:
    with pytest.raises(can.CanInitializationError, match="loopback"):
        LocalBus("192.0.2.1:1234")
    with pytest.raises(ConfigError):
        parse_channel("127.0.0.1:notaport")


def test_shutdown_is_idempotent(broker: Broker) -> None:
    bus = LocalBus(broker.channel)
    bus.shutdown()
    bus.shutdown()
    broker.stop()
    broker.stop()


def test_malformed_record_disconnects_only_that_client(broker: Broker) -> None:
    with LocalBus(broker.channel) as good, LocalBus(broker.channel) as other:
        raw = socket.create_connection((broker.host, broker.port))
        _wait_clients(broker, 3)
        raw.sendall(RECORD.pack(0.0, 0x100, 0x80, 9, 0, b"\0" * 8))  # unknown flag, dlc 9
        deadline = time.monotonic() + 2.0
        while broker.client_count > 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert broker.stats["bad_records"] == 1 and broker.client_count == 2
        assert good.recv(0.1) is None
        good.send(_msg())
        assert other.recv(2.0) is not None
        raw.close()


def test_link_stats_and_limits_are_reported(broker: Broker) -> None:
    with LocalBus(broker.channel) as a, LocalBus(broker.channel) as b:
        _wait_clients(broker, 2)
        a.send(_msg())
        assert b.recv(2.0) is not None
        assert b.link_stats() == {"outages": 0, "outage_s": 0.0, "reconnects": 0, "frames_unsent": 0,
                                  "down": False, "last_error": None, "dead": None}
        assert dead_reason(b) is None
    stats = broker.stats
    assert stats["floods"] == [] and stats["clients_dropped_stalled"] == 0 and stats["throttled"] == 0
    assert stats["limits"]["max_clients"] == broker.max_clients == 16
    assert sorted(c["frames_in"] for c in stats["clients"].values()) == [0, 1]


def test_dead_reason_looks_through_wrappers_and_ignores_other_buses() -> None:
    class Wrapper:
        def __init__(self, inner: object) -> None:
            self.inner = inner

    class Gone:
        dead = "the local bus at 127.0.0.1:1 is gone"

    with can.Bus(interface="virtual", channel="x") as other:
        assert dead_reason(other) is None and dead_reason(Wrapper(other)) is None
    assert dead_reason(Wrapper(Gone())) == Gone.dead


@pytest.mark.parametrize("bad", [-1, "soon", float("nan")])
def test_reconnect_timeout_must_be_seconds(broker: Broker, bad: object) -> None:
    with pytest.raises(can.CanInitializationError, match="reconnect_timeout"):
        LocalBus(broker.channel, reconnect_timeout=bad)  # type: ignore[arg-type]


def test_registered_with_python_can() -> None:
    assert INTERFACE in can.interfaces.BACKENDS
    assert INTERFACE in can.VALID_INTERFACES


def test_bus_choice(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    from hil.run import buses as runner

    monkeypatch.setattr(runner, "VCAN_SYS", tmp_path / "absent")
    spec = runner.resolve_bus()
    assert spec.kind == "local" and spec.start_broker
    monkeypatch.setattr(runner, "VCAN_SYS", tmp_path)
    assert runner.resolve_bus().kwargs == {"interface": "socketcan", "channel": "vcan0"}
    assert runner.resolve_bus("auto", "pcan", "PCAN_USBBUS1", 500000).kwargs == {
        "interface": "pcan",
        "channel": "PCAN_USBBUS1",
        "bitrate": 500000,
    }
    assert runner.resolve_bus("auto", None, "127.0.0.1:5000").kind == "local"
    for bad in (
        dict(mode="local", interface="pcan"),
        dict(mode="auto", interface="virtual"),
        dict(mode="auto", bitrate=-5),
        dict(mode="local", channel="10.1.2.3:5000"),
    ):
        with pytest.raises(ConfigError):
            runner.resolve_bus(**bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="hil bus"):
        runner.resolve_bus("local", may_start_broker=False)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--controller", "nope"],
        ["run", "--duration", "-1"],
        ["run", "--lockstep", "-i", "pcan", "--connect-timeout", "0"],  # a bus that cannot be opened
        ["run", "--scenario", "nope"],
        ["bus", "--port", "70000"],
    ],
)
def test_bad_options_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    assert main(argv) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_can_fd_frames_cross_the_local_bus_whole() -> None:
    # python-can's conventions: is_fd, bitrate_switch, error_state_indicator; 0..64 bytes in the FD lengths
    with Broker().start() as broker:
        with can.Bus(interface=INTERFACE, channel=broker.channel, fd=True, data_bitrate=2_000_000) as a, \
                can.Bus(interface=INTERFACE, channel=broker.channel, fd=True) as b:
            sent = [
                can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                            is_extended_id=False),
                can.Message(arbitration_id=0x1ABCDE, data=bytes(range(12)), is_fd=True, error_state_indicator=True,
                            is_extended_id=True),
                can.Message(arbitration_id=0x7, data=b"\x01\x02", is_extended_id=False),  # classic among them
            ]
            for m in sent:
                a.send(m)
            got = [b.recv(2.0) for _ in sent]
            for s, g in zip(sent, got):
                assert g is not None
                assert (g.arbitration_id, bytes(g.data), g.is_fd, g.bitrate_switch, g.error_state_indicator,
                        g.is_extended_id) == (s.arbitration_id, bytes(s.data), s.is_fd, s.bitrate_switch,
                                              s.error_state_indicator, s.is_extended_id)
            with pytest.raises(can.CanOperationError, match="CAN FD frame carries"):
                a.send(can.Message(arbitration_id=0x1, data=bytes(9), is_fd=True, is_extended_id=False))


def test_receive_own_messages_echoes_in_bus_order() -> None:
    with Broker().start() as broker:
        with can.Bus(interface=INTERFACE, channel=broker.channel, receive_own_messages=True) as a, \
                can.Bus(interface=INTERFACE, channel=broker.channel) as b:
            time.sleep(0.1)
            b.send(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False))
            time.sleep(0.1)
            a.send(can.Message(arbitration_id=0x20, data=b"\x02", is_extended_id=False))
            first, second = a.recv(2.0), a.recv(2.0)
            assert first is not None and first.arbitration_id == 0x10 and first.is_rx
            assert second is not None and second.arbitration_id == 0x20 and not second.is_rx  # its own, echoed
            other = b.recv(2.0)
            assert other is not None and other.arbitration_id == 0x20 and other.is_rx  # others: a normal frame
            assert b.recv(0.2) is None  # and b, without the option, never hears itself


def test_a_broker_out_of_descriptors_does_not_spin_and_recovers(tmp_path) -> None:
    """With its descriptors used up, a failed accept left the listener readable and the relay spun a whole core
    (201 CPU ticks in 2 s). It now leaves the listener alone for a moment, and serves again once they are free."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "HIL_NO_FIFO": "1"}  # a spinning FIFO thread would hog a CPU
    proc = subprocess.Popen(["bash", "-c", f"ulimit -n 40; exec {sys.executable} -m hil.cli bus --port 0"],
                            cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    socks: list[socket.socket] = []
    try:
        assert proc.stdout is not None
        channel = proc.stdout.readline().strip()
        host, port = channel.rsplit(":", 1)
        for _ in range(60):  # more than the 40 descriptors: the rest wait in the backlog
            socks.append(socket.create_connection((host, int(port)), timeout=2.0))
        time.sleep(0.5)

        def cpu_s() -> float:
            fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

        c0, t0 = cpu_s(), time.monotonic()
        time.sleep(1.5)
        share = (cpu_s() - c0) / (time.monotonic() - t0)
        assert share < 0.3, f"the broker used {share:.0%} of a CPU while out of descriptors"
        for s in socks:
            s.close()
        socks.clear()
        time.sleep(0.5)  # the closed clients are noticed and their descriptors freed
        with LocalBus(channel) as a, LocalBus(channel) as b:
            deadline = time.monotonic() + 5.0
            got = None
            while got is None and time.monotonic() < deadline:
                a.send(_msg(0x321, b"\x07"))
                got = b.recv(0.2)
            assert got is not None and got.arbitration_id == 0x321  # it serves again
    finally:
        for s in socks:
            s.close()
        proc.terminate()
        proc.wait(10)
