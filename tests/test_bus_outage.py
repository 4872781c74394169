"""A local bus that loses its broker says so: reconnects, counts, gives up with a reason; the broker's limits.

A broker killed under a client and restarted on the same port: the client carries on (outage counted, no call
blocked). Never restarted: the client gives up after ``reconnect_timeout`` with a one-line reason. A full broker
tells a new client its limit; idle clients that hold slots without reading are dropped; a burst of connects
is accepted without SYN retries; a client flooding the bus is rate-limited and listed in the broker's stats.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from hil.bus.local import INTERFACE, MAX_CLIENTS, MAX_RATE_FPS, RECORD, Broker, LocalBus, dead_reason
from hil.bus.record import NOTICE_ID

ROOT = Path(__file__).resolve().parents[1]

BROKER_SCRIPT = (
    "import sys\n"
    "from hil.bus.local import Broker\n"
    "b = Broker(port=int(sys.argv[1]))\n"
    "print(b.channel, flush=True)\n"
    "b.serve_forever()\n"
)


def _msg(k: int = 0) -> can.Message:
    return can.Message(arbitration_id=0x123, data=k.to_bytes(4, "little"), is_extended_id=False)


def _broker_process(port: int = 0) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-c", BROKER_SCRIPT, str(port)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
    assert proc.stdout is not None
    return proc, proc.stdout.readline().strip()


def _wait_clients(b: Broker, n: int, within: float = 3.0) -> None:
    deadline = time.monotonic() + within
    while b.client_count != n and time.monotonic() < deadline:
        time.sleep(0.005)
    assert b.client_count == n


def _timed(fn, *args):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    try:
        return fn(*args), None, time.perf_counter() - t0
    except can.CanOperationError as err:
        return None, err, time.perf_counter() - t0


def test_broker_killed_and_restarted_on_the_same_port_the_clients_resume() -> None:
    proc, channel = _broker_process()
    port = int(channel.rsplit(":", 1)[1])
    restarted = None
    try:
        with LocalBus(channel, reconnect_timeout=5.0) as a, LocalBus(channel) as b:
            a.send(_msg())
            assert b.recv(3.0) is not None  # both on the bus
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            killed = time.monotonic()
            slowest = 0.0
            send_errors = 0
            while time.monotonic() - killed < 0.4:  # the 1-ms loop of a node while the broker is away
                _, err, dt = _timed(a.send, _msg(1))
                send_errors += err is not None
                got, err_rx, dt_rx = _timed(b.recv, 0.0)
                assert err_rx is None and got is None  # no exception from recv while down
                slowest = max(slowest, dt, dt_rx)
                time.sleep(0.001)
            assert send_errors > 100 and a.link_stats()["down"] and b.link_stats()["down"]
            restarted = Broker(port=port).start()  # the same host:port, within a second of the kill
            back_at = time.monotonic()
            resumed = None
            k = 2
            while time.monotonic() - back_at < 3.0:
                _, _, dt = _timed(a.send, _msg(k))
                got, err_rx, dt_rx = _timed(b.recv, 0.0)
                assert err_rx is None
                slowest = max(slowest, dt, dt_rx)
                if got is not None and int.from_bytes(got.data, "little") >= 2:
                    resumed = time.monotonic()
                    break
                k += 1
                time.sleep(0.001)
            assert resumed is not None, "frames never flowed again after the broker came back"
            assert resumed - back_at < 1.5
            for _ in range(5):  # and they keep flowing
                a.send(_msg(7))
                assert b.recv(2.0) is not None
            time.sleep(0.6)  # a only sends: its new connection is confirmed after CONFIRM_S
            a.send(_msg(8))
            sa, sb = a.link_stats(), b.link_stats()
            assert sa["outages"] == sb["outages"] == 1 and sa["reconnects"] == sb["reconnects"] == 1, (sa, sb)
            assert not sa["down"] and not sb["down"] and sa["dead"] is None and sb["dead"] is None
            assert 0.3 < sa["outage_s"] < 2.0 and 0.3 < sb["outage_s"] < 2.0
            assert sa["frames_unsent"] >= send_errors
            assert slowest < 0.05, f"a call blocked {slowest * 1000:.1f} ms while the broker was away"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if restarted is not None:
            restarted.stop()


def test_a_broker_that_never_comes_back_is_given_up_with_a_reason() -> None:
    broker = Broker().start()
    port = broker.port
    bus = can.Bus(interface=INTERFACE, channel=broker.channel, reconnect_timeout=0.5)  # passed through
    try:
        assert isinstance(bus, LocalBus) and bus.reconnect_timeout == 0.5
        broker.stop()
        gone = time.monotonic()
        while bus.dead is None and time.monotonic() - gone < 3.0:
            try:
                assert bus.recv(0.01) is None  # while reconnecting: nothing, no exception
            except can.CanOperationError:
                assert bus.dead is not None  # the give-up itself
            try:
                bus.send(_msg())
            except can.CanOperationError:
                pass
        waited = time.monotonic() - gone
        assert bus.dead is not None and 0.45 < waited < 1.5
        assert "\n" not in bus.dead and f"hil bus --port {port}" in bus.dead and "0.5 s" in bus.dead
        assert dead_reason(bus) == bus.dead and bus.link_stats()["dead"] == bus.dead
        with pytest.raises(can.CanOperationError, match=re.escape(bus.dead)):
            bus.send(_msg())
        with pytest.raises(can.CanOperationError, match=re.escape(bus.dead)):
            bus.recv(0.0)
        with pytest.raises(can.CanOperationError, match=re.escape(bus.dead)):
            bus.recv(0.2)
        assert bus.link_stats()["outages"] == 1 and bus.link_stats()["reconnects"] == 0
    finally:
        bus.shutdown()
        broker.stop()


def _notice_of(s: socket.socket) -> bytes:
    s.settimeout(3.0)
    got = b""
    try:
        while chunk := s.recv(4096):
            got += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return got


def test_a_full_broker_says_its_limit_to_the_client_it_refuses() -> None:
    with Broker().start() as broker:
        idle = [socket.create_connection((broker.host, broker.port)) for _ in range(MAX_CLIENTS)]
        try:
            _wait_clients(broker, MAX_CLIENTS)
            extra = socket.create_connection((broker.host, broker.port))
            got = _notice_of(extra)
            extra.close()
            _, arb, _, _, length, _ = RECORD.unpack_from(got)
            assert arb == NOTICE_ID and len(got) == RECORD.size + length
            assert f"{MAX_CLIENTS} clients already (limit {MAX_CLIENTS})".encode() in got
            bus = LocalBus(broker.channel, reconnect_timeout=0.5)
            try:
                start = time.monotonic()
                while bus.dead is None and time.monotonic() - start < 3.0:
                    try:
                        bus.recv(0.05)
                    except can.CanOperationError as err:
                        assert str(err) == bus.dead
                assert bus.dead is not None and f"(limit {MAX_CLIENTS})" in bus.dead, bus.dead
                assert "closed the connection" not in bus.dead
            finally:
                bus.shutdown()
            with LocalBus(broker.channel, reconnect_timeout=0.3) as sender:  # one that only sends learns it too
                start = time.monotonic()
                while sender.dead is None and time.monotonic() - start < 3.0:
                    try:
                        sender.send(_msg())
                    except can.CanOperationError:
                        pass
                    time.sleep(0.002)
                assert sender.dead is not None and f"(limit {MAX_CLIENTS})" in sender.dead, sender.dead
            assert broker.stats["clients_refused"] >= 2 and broker.client_count == MAX_CLIENTS
        finally:
            for s in idle:
                s.close()


def test_idle_clients_that_hold_slots_without_reading_are_dropped() -> None:
    with Broker(stall_timeout=0.3, max_rate=0).start() as broker:
        idle = []
        for _ in range(MAX_CLIENTS - 1):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.connect((broker.host, broker.port))
            idle.append(s)
        try:
            with LocalBus(broker.channel) as sender:
                _wait_clients(broker, MAX_CLIENTS)
                start = time.monotonic()
                k = 0
                while broker.stats["clients_dropped_stalled"] < len(idle) and time.monotonic() - start < 10.0:
                    for _ in range(200):
                        try:
                            sender.send(_msg(k))
                            k += 1
                        except can.CanOperationError:
                            break
                    time.sleep(0.005)
                assert broker.stats["clients_dropped_stalled"] == len(idle), broker.stats
                _wait_clients(broker, 1)
                with LocalBus(broker.channel) as late:
                    _wait_clients(broker, 2)
                    sender.send(_msg(1))
                    got = late.recv(2.0)
                    assert got is not None and late.dead is None
                closed = [c["closed"] for c in broker.stats["clients"].values() if c["closed"]]
                assert sum("read nothing" in c for c in closed) == len(idle)
        finally:
            for s in idle:
                s.close()


def test_a_burst_of_connects_is_accepted_without_stalls() -> None:
    proc, channel = _broker_process()  # a broker process of its own, as `hil bus` runs
    host, port = channel.rsplit(":", 1)
    socks, times = [], []
    try:
        for _ in range(300):
            t0 = time.perf_counter()
            socks.append(socket.create_connection((host, int(port)), timeout=5.0))
            times.append(time.perf_counter() - t0)
    finally:
        for s in socks:
            s.close()
        proc.kill()
        proc.wait(10)
    slow = [round(t, 3) for t in times if t > 0.5]
    assert not slow, f"{len(slow)} of 300 connects waited for a SYN retry: {slow}"


def test_a_flooding_client_is_rate_limited_and_listed_as_a_flood() -> None:
    with Broker().start() as broker, LocalBus(broker.channel) as listener:
        flooder = socket.create_connection((broker.host, broker.port))
        me = "{}:{}".format(*flooder.getsockname()[:2])
        _wait_clients(broker, 2)
        flooder.setblocking(False)
        chunk = RECORD.pack(0.0, 0x7FF, 0, 8, 0, bytes(8)) * 1000
        seconds = 1.5
        offered = [0]

        def flood() -> None:
            end = time.monotonic() + seconds
            pending = memoryview(chunk)
            while time.monotonic() < end:
                try:
                    n = flooder.send(pending)
                except BlockingIOError:
                    time.sleep(0.0005)
                    continue
                offered[0] += n
                pending = pending[n:] if n < len(pending) else memoryview(chunk)

        t = threading.Thread(target=flood, daemon=True)
        start = time.monotonic()
        t.start()
        got = 0
        while time.monotonic() - start < seconds + 0.3:
            if listener.recv(0.05) is not None:
                got += 1
        t.join(5.0)
        time.sleep(1.1)  # the broker closes its 1-s accounting window
        flooder.close()
        elapsed = time.monotonic() - start
        stats = broker.stats
        assert offered[0] // RECORD.size > 2 * MAX_RATE_FPS * seconds  # it did offer more than the limit
        assert got <= MAX_RATE_FPS * elapsed * 1.2, got  # the others saw no more than the limit
        floods = [f for f in stats["floods"] if f["client"] == me]
        assert floods, stats["floods"]
        assert floods[0]["frames_per_s"] > MAX_RATE_FPS / 2 and floods[0]["seconds"] >= 1.0
        assert {"at", "t_s", "frames"} <= set(floods[0])
        assert stats["throttled"] > 0 and stats["clients"][me]["frames_in"] > 0


# --- the commands on a bus that goes away for good ----------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.parametrize("command", ["record", "plant", "ecu"])
def test_a_node_whose_bus_is_gone_says_so_in_one_line_and_exits_non_zero(tmp_path, command) -> None:  # type: ignore[no-untyped-def]
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    bus = subprocess.Popen([sys.executable, "-m", "hil.cli", "bus", "--port", "0"], cwd=root, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert bus.stdout is not None
        channel = bus.stdout.readline().strip()
        args = {"record": ["record", "--out", str(tmp_path / "r.log")], "plant": ["plant", "--duration", "60"],
                "ecu": ["ecu"]}[command]
        node = subprocess.Popen([sys.executable, "-m", "hil.cli", *args, "--bus", "local", "-c", channel], cwd=root,
                                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(1.5)
        bus.send_signal(signal.SIGINT)  # the broker goes away and is not restarted
        bus.wait(10)
        t0 = time.monotonic()
        _, err = node.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        for p in (bus, locals().get("node")):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert node.returncode == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "local bus" in lines[0], err
    assert took < 5.0 + 3.0  # the give-up time (reconnect_timeout, 5 s) and a margin
