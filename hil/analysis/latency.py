"""Measured real-time figures: the 1 kHz loop's timing, and sensor-to-actuation latency over the bus.

Two measurements, each in processes of its own so that the caller's heap, threads and scheduling class do
not leak into the figures (``hil bench`` runs both; ``python -m hil.analysis.latency rt|e2e`` runs one and prints JSON):

``rt_loop``
    :class:`hil.run.rt.PeriodicLoop` at 1 kHz for a stated duration with a small realistic work item: one
    1 ms tick of a one-channel plant, the PlantPressures frame encoded through the codec and wrapped in a
    ``can.Message`` (about 15-25 us; no bus, so that only the loop is judged). Lateness is the loop's own
    period error: the first clock reading at or after the deadline minus the deadline. A deadline is
    *missed* when the loop skipped it (the work of a tick ended after the next deadline, see hil/run/rt.py);
    the miss ratio is missed deadlines / all deadlines of the run. SCHED_FIFO is used when permitted;
    ``HIL_NO_FIFO=1`` in the child's environment gives the figures without it.

``e2e_latency``
    The real nodes, processes and bus of ``hil run``: a broker (hil.bus.local), a recorder writing a candump
    log, :class:`hil.nodes.rig.PlantNode` (1 ms loop) and :class:`hil.nodes.ecu.EcuNode` (10 ms loop), started on
    one common instant as the runner does. Each node's bus is wrapped in :class:`StampingBus`, which
    records ``perf_counter_ns()`` (CLOCK_MONOTONIC, one clock for every process) and the E2E alive counter
    of chosen frames, without touching the frames:

    * plant: every PlantPressures handed to the bus (the sample leaving the plant), every ValveCommandA
      taken off the bus (at the start of a plant tick, where PlantNode latches it for the physics: the
      command applied);
    * ECU: every PlantPressures taken off the bus, and every ValveCommandA handed to the bus, together
      with the counter and receive time of the newest PlantPressures the ECU had read by then (the sample
      this command answers: EcuNode controls on the newest pressures it drained).

    Afterwards the stamps are joined by alive counter (0..14, so by counter *and* time: the latest frame
    with that counter sent before it was received; :func:`join_e2e`). Latency = command applied at the
    plant - answered sample handed to the bus by the plant, and it splits into
    ``uplink`` (sample handed to the bus -> read by the ECU: the broker relay; the ECU reads its frames as they
    come, between its steps too, :meth:`hil.nodes.EcuNode.prefetch`), ``ecu`` (read -> command handed to the
    bus: the rest of the step, and the wait for the step's deadline when the sample came before it) and
    ``downlink`` (command handed to the bus -> read by the plant: broker relay plus the wait for the plant's
    next tick).

Reads the wall clock: for reports, never for assertions.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from array import array
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.analysis.machine import MachineWatch, percentiles
from hil.analysis.rtloop import rt_loop
from hil.errors import BusError
from hil.run.children import child_setup
from hil.run.protocol import ChildMessage, Kind, Signals, wait_for
from hil.run.settings import FRESH_WAIT_S, START_DELAY_S
from hil.sim.kernel import Schedule
from hil.wire import e2e
from hil.wire.codec import Codec, load_database

__all__ = ["StampingBus", "e2e_latency", "join_e2e"]

COUNTERS = e2e.COUNTER_MAX + 1  #: E2E alive counter values, 0..14


def frame_ids(codec: Codec) -> tuple[int, int]:
    """The IDs of the two frames a latency is measured between, from the DBC: PlantPressures, ValveCommandA."""
    return codec.frame_id("PlantPressures"), codec.frame_id("ValveCommandA")


def alive_counter(data: bytes | bytearray) -> int:
    """The E2E alive counter of a frame of this project (the high nibble of its counter byte)."""
    return e2e.counter_of(data)


# ------------------------------------------------------------------------------------- what else ran


# ------------------------------------------------------------------------------------------- rt loop


# ------------------------------------------------------------------------------------------ e2e harness


class StampingBus:
    """A python-can bus seen through a recorder of send and receive instants of chosen frame IDs.

    Delegates ``send``, ``recv`` and ``shutdown`` to ``bus``; frames pass unchanged. For a frame whose ID is
    in ``send_ids`` it records (``perf_counter_ns()`` just before the send, alive counter); for one in
    ``recv_ids``, the same just after ``recv`` returned it. With ``answer_of`` set (an ID in ``recv_ids``),
    every send also records the counter and receive instant of the newest ``answer_of`` frame received so
    far (-1 before the first).
    """

    def __init__(
        self, bus: can.BusABC, send_ids: set[int], recv_ids: set[int], answer_of: int | None = None
    ) -> None:
        self.bus = bus
        self.send_ids = frozenset(send_ids)
        self.recv_ids = frozenset(recv_ids)
        self.answer_of = answer_of
        self.sent: dict[int, tuple[array, array]] = {i: (array("q"), array("b")) for i in self.send_ids}
        self.received: dict[int, tuple[array, array]] = {i: (array("q"), array("b")) for i in self.recv_ids}
        self.answers: dict[int, tuple[array, array]] = {i: (array("q"), array("b")) for i in self.send_ids}
        self._last_rx_ns = -1
        self._last_rx_counter = -1
        self._clock = time.perf_counter_ns

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        arb = msg.arbitration_id
        if arb in self.send_ids:
            t, c = self.sent[arb]
            t.append(self._clock())
            c.append(alive_counter(msg.data))
            at, ac = self.answers[arb]
            at.append(self._last_rx_ns)
            ac.append(self._last_rx_counter)
        self.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None and msg.arbitration_id in self.recv_ids and len(msg.data) >= 8:
            now = self._clock()
            counter = alive_counter(msg.data)
            t, c = self.received[msg.arbitration_id]
            t.append(now)
            c.append(counter)
            if msg.arbitration_id == self.answer_of:
                self._last_rx_ns, self._last_rx_counter = now, counter
        return msg

    def shutdown(self) -> None:
        self.bus.shutdown()

    def export(self) -> dict[str, Any]:
        """The stamps as plain lists (for a multiprocessing queue)."""

        def pair(d: dict[int, tuple[array, array]]) -> dict[int, tuple[list[int], list[int]]]:
            return {k: (t.tolist(), c.tolist()) for k, (t, c) in d.items()}

        return {"sent": pair(self.sent), "received": pair(self.received), "answers": pair(self.answers)}


def _match(times: np.ndarray, counters: np.ndarray, at: np.ndarray, counter: np.ndarray) -> np.ndarray:
    """Index of the latest event with ``counter`` at or before ``at``, in a stream whose alive counter steps by
    one per event (mod 15); -1 where there is none or the counters do not fit (a gap in the stream)."""
    if times.size == 0:
        return np.full(np.shape(at), -1, dtype=np.int64)
    idx = np.searchsorted(times, at, side="right") - 1
    ok = (idx >= 0) & (counter >= 0)
    back = np.where(ok, (counters[np.maximum(idx, 0)] - counter) % COUNTERS, 0)
    found = idx - back
    ok &= found >= 0
    found = np.where(ok, found, 0)
    ok &= counters[found] == counter
    return np.where(ok, found, -1)


def join_e2e(
    plant_tx: tuple[np.ndarray, np.ndarray],
    ecu_tx: tuple[np.ndarray, np.ndarray],
    ecu_answer: tuple[np.ndarray, np.ndarray],
    plant_rx: tuple[np.ndarray, np.ndarray],
    ecu_step: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Join the stamps of one run into per-command latencies [ns].

    Arguments are (times_ns, counters) pairs: PlantPressures sent by the plant, ValveCommandA sent by the
    ECU, the (receive time, counter) of the sample each command answers (aligned with ``ecu_tx``),
    ValveCommandA read by the plant; ``ecu_step``, if given, the start of the ECU step that sent each
    command (aligned with ``ecu_tx``). Returns arrays, one entry per command that reached the plant and
    whose sample was identified: ``total``, ``uplink``, ``ecu``, ``downlink`` (and ``age_at_step``,
    ``step_to_command`` with ``ecu_step``), and ``lost``, the number of ECU commands between the first and
    the last one matched that the plant never read.
    """
    ptx_t, ptx_c = (np.asarray(a, dtype=np.int64) for a in plant_tx)
    etx_t, etx_c = (np.asarray(a, dtype=np.int64) for a in ecu_tx)
    ans_t, ans_c = (np.asarray(a, dtype=np.int64) for a in ecu_answer)
    prx_t, prx_c = (np.asarray(a, dtype=np.int64) for a in plant_rx)
    # which command did the plant read: the latest one sent with that counter before it was read
    cmd = _match(etx_t, etx_c, prx_t, prx_c)
    got = cmd >= 0
    cmd, applied = cmd[got], prx_t[got]
    # which sample did that command answer: the latest one sent with that counter before the ECU read it
    sample = _match(ptx_t, ptx_c, ans_t[cmd], ans_c[cmd])
    ok = sample >= 0
    cmd, applied, sample = cmd[ok], applied[ok], sample[ok]
    sent = ptx_t[sample]
    read = ans_t[cmd]
    issued = etx_t[cmd]
    seen = np.unique(cmd)
    lost = int(seen[-1] - seen[0] + 1 - seen.size) if seen.size else 0
    out = {
        "total": applied - sent,
        "uplink": read - sent,
        "ecu": issued - read,
        "downlink": applied - issued,
        "lost": np.array(lost),
    }
    if ecu_step is not None:
        step = np.asarray(ecu_step, dtype=np.int64)[cmd]
        out["age_at_step"] = step - sent
        out["step_to_command"] = issued - step
    return out


def _node_child(
    role: str, channel: str, sc: Any, controller: str, table: Any, seconds: float, ecu_offset_ns: int,
    ecu_margin_s: float | None, q: Any, go: Any, stop: Any, start_ns: Any,
) -> None:
    parent = child_setup()
    try:
        from hil.bus.local import INTERFACE
        from hil.nodes import EcuNode, PlantNode
        from hil.run.buses import open_bus
        from hil.run.rt import PeriodicLoop
        from hil.wire.codec import Codec, load_database

        codec = Codec(load_database())
        pressures_id, command_id = frame_ids(codec)
        with open_bus({"interface": INTERFACE, "channel": channel}) as raw:
            node: Any
            if role == "plant":
                bus = StampingBus(raw, {pressures_id}, {command_id})
                node = PlantNode(bus, codec, sc)
                period, offset, margin = Schedule.from_codec(codec).tick, 0, None
            else:
                bus = StampingBus(raw, {command_id}, {pressures_id}, answer_of=pressures_id)
                node = EcuNode(bus, codec, sc.channels, controller, table=table)
                node.fresh_wait_s = FRESH_WAIT_S  # as hil run's ECU
                period, offset, margin = Schedule.from_codec(codec).ecu_period, ecu_offset_ns, ecu_margin_s
            q.put(ChildMessage(Kind.READY, role, os.getpid(), None))
            while not go.wait(0.2):
                if stop.is_set() or os.getppid() != parent:
                    return
            node.hand_over = node.peer_waits_for()  # as hil run's nodes
            loop = PeriodicLoop(period, spin_margin_s=margin, name=role)
            steps = array("q")
            clock = time.perf_counter_ns
            # the nodes' time base as hil run sets it (hil.run.children): t = 0 at start_ns, on the wall clock that
            # the local bus stamps received frames with
            node.epoch = time.time() - (time.perf_counter_ns() - int(start_ns.value)) * 1e-9

            def work(k: int, t: float) -> None:
                steps.append(clock())
                node.step(t)

            stats = loop.run(
                work,
                start_ns=int(start_ns.value) + offset,
                ticks=int(round(seconds / period)),
                should_stop=lambda: stop.is_set() or os.getppid() != parent,
                idle=node.prefetch if role == "ecu" else None,  # as hil run's ECU
            )
            stamps = bus.export()
            stamps["steps"] = steps.tolist()
            result = {"loop": stats, "stamps": stamps, "node": dict(node.stats)}
            q.put(ChildMessage(Kind.DONE, role, os.getpid(), result))
    except Exception as err:  # reported to the parent, which raises it again (hil.run.protocol)
        q.put(ChildMessage.failed(role, os.getpid(), err))


def e2e_latency(
    seconds: float = 30.0,
    *,
    scenario_name: str = "tracking",
    controller: str = "smc-lpd",
    table: Any = None,
    ecu_offset_s: float = 0.0,
    ecu_spin_margin_s: float | None = None,
    log_dir: Path | None = None,
    keep_samples: bool = False,
) -> dict[str, Any]:
    """Sensor-to-actuation latency over the local bus with the real nodes in real processes (see above).

    ``ecu_offset_s`` starts the ECU's deadlines that much after the plant's (0: in phase, as ``hil run``
    starts them); ``ecu_spin_margin_s`` overrides the ECU loop's spin margin (None: hil.run.rt's default, 1 ms
    at 100 Hz). Both exist to test what would change the figure; the defaults are ``hil run``'s.
    Returns figures in ms plus the loops' stats (with ``keep_samples``, also every command's
    parts in ms under ``samples``); the candump log goes to ``log_dir`` (a temporary folder by default,
    removed afterwards).
    """
    from hil.bus.local import INTERFACE
    from hil.nodes.base import TABLE_FREE_CONTROLLERS, make_table
    from hil.run.children import recorder_main, serve_in_process
    from hil.scenarios import scenario

    sc = scenario(scenario_name)
    if table is None and controller not in TABLE_FREE_CONTROLLERS:
        table = make_table()
    sig = Signals.make()  # the queue, the start/stop events and the start instant shared with the children
    ctx, q, go, stop, broker_stop, start_ns = sig.ctx, sig.q, sig.go, sig.stop, sig.broker_stop, sig.start_ns
    procs: list[Any] = []
    got: dict[str, Any] = {}
    tmp = None
    if log_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="hil-e2e-")
        log_dir = Path(tmp.name)
    log_dir.mkdir(parents=True, exist_ok=True)

    def on_message(msg: ChildMessage) -> None:
        if msg.kind == Kind.ERROR:
            raise msg.payload.rebuild(f"e2e harness: the {msg.role} process failed")
        if msg.kind == Kind.BROKER:
            got["channel"] = msg.payload
        elif msg.kind in (Kind.DONE, Kind.BROKER_STATS):
            got[msg.role] = msg.payload

    def wait(kind: str, roles: set[str], timeout: float) -> None:
        wait_for(q, procs, Kind(kind), roles, timeout, on_message, "e2e harness: ")

    def spawn(name: str, target: Any, *args: Any) -> None:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # children start with SIGINT ignored
        try:
            p = ctx.Process(target=target, args=args, name=name, daemon=True)
            p.start()
        finally:
            signal.signal(signal.SIGINT, old)
        procs.append(p)

    watch = MachineWatch(lambda: {p.pid for p in procs if p.pid is not None})
    try:
        spawn("broker", serve_in_process, q, broker_stop)
        wait("broker", {"broker"}, 30.0)
        channel = got["channel"]
        spawn("recorder", recorder_main, {"interface": INTERFACE, "channel": channel}, str(log_dir / "candump.log"),
              q, stop)
        wait("ready", {"recorder"}, 30.0)
        offset_ns = int(round(ecu_offset_s * 1e9))
        for role in ("plant", "ecu"):
            spawn(role, _node_child, role, channel, sc, controller, table, seconds, offset_ns, ecu_spin_margin_s,
                  q, go, stop, start_ns)
        wait("ready", {"plant", "ecu"}, 60.0)
        time.sleep(0.05)
        start_ns.value = time.perf_counter_ns() + int(START_DELAY_S * 1e9)
        go.set()
        wait("done", {"plant", "ecu"}, seconds + START_DELAY_S + 60.0)
    finally:
        stop.set()
        go.set()
        try:
            if "recorder" not in got:
                wait("done", {"recorder"}, 10.0)
        except BusError:
            pass
        broker_stop.set()
        try:
            wait("done", {"broker"}, 5.0)
        except BusError:
            pass
        for p in procs:
            p.join(5.0)
            if p.is_alive():
                p.terminate()
                p.join(2.0)
            if p.is_alive():
                p.kill()
                p.join(2.0)
        q.close()
        q.join_thread()
        machine = watch.summary()
        if tmp is not None:
            tmp.cleanup()

    plant, ecu = got["plant"], got["ecu"]
    ps, es = plant["stamps"], ecu["stamps"]

    def arrays(pair: tuple[list[int], list[int]]) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(pair[0], dtype=np.int64), np.asarray(pair[1], dtype=np.int64)

    pressures_id, command_id = frame_ids(Codec(load_database()))
    ecu_tx = arrays(es["sent"][command_id])
    steps = np.asarray(es["steps"], dtype=np.int64)
    parts = join_e2e(
        arrays(ps["sent"][pressures_id]),
        ecu_tx,
        arrays(es["answers"][command_id]),
        arrays(ps["received"][command_id]),
        steps if steps.size == ecu_tx[0].size else None,  # one ValveCommandA per ECU step
    )
    # the first commands go out before the plant's frames arrive (state init): skip the first 0.1 s
    warm = 10
    res: dict[str, Any] = {
        "duration_s": seconds,
        "ecu_offset_ms": ecu_offset_s * 1e3,
        "ecu_spin_margin_ms": ecu["loop"]["spin_margin_us"] * 1e-3,
        "scenario": scenario_name,
        "controller": controller,
        "commands": int(parts["total"].size),
        "commands_lost": int(parts["lost"]),
        "sched_fifo": bool(plant["loop"]["fifo"] and ecu["loop"]["fifo"]),
        "plant_overruns": plant["loop"]["overruns"],
        "ecu_overruns": ecu["loop"]["overruns"],
        "plant_exec_us": plant["loop"]["exec_us"],
        "ecu_exec_us": ecu["loop"]["exec_us"],
        "frames_recorded": got.get("recorder", {}).get("frames", 0),
        "machine": machine,
    }
    for name in ("total", "uplink", "ecu", "downlink", "age_at_step", "step_to_command"):
        if name in parts:
            res[name + "_ms"] = percentiles(parts[name][warm:].astype(float), 1e-6)
    if keep_samples:
        res["samples"] = {k: (v[warm:] * 1e-6).tolist() for k, v in parts.items() if v.ndim == 1}
    return res


# ------------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.analysis.latency", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("rt", help="the 1 kHz loop's lateness and misses (HIL_NO_FIFO=1: without SCHED_FIFO)")
    p.add_argument("--seconds", type=float, default=10.0)
    p = sub.add_parser("e2e", help="sensor-to-actuation latency over the local bus")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--ecu-offset-ms", type=float, default=0.0)
    p.add_argument("--ecu-spin-margin-ms", type=float, default=None)
    p.add_argument("--controller", default="smc-lpd")
    args = parser.parse_args(argv)
    if args.what == "rt":
        out = rt_loop(args.seconds)
    else:
        margin = None if args.ecu_spin_margin_ms is None else args.ecu_spin_margin_ms * 1e-3
        out = e2e_latency(args.seconds, controller=args.controller, ecu_offset_s=args.ecu_offset_ms * 1e-3,
                          ecu_spin_margin_s=margin)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
