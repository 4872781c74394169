"""The 1 kHz loop's own timing (lateness, missed deadlines) with a realistic work item, in a process of its
own (what is measured: :mod:`hil.analysis.latency`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

import can
import numpy as np

from hil.analysis.machine import MachineWatch, percentiles
from hil.errors import BusError
from hil.wire import e2e

START_DELAY_NS = 50_000_000  #: from rt_loop's start to its first deadline


def rt_loop(seconds: float, fifo: bool | None = None) -> dict[str, Any]:
    """Run the 1 kHz loop in this process for ``seconds`` with the work item above; figures in us."""
    from hil.run.rt import PeriodicLoop
    from hil.sim.experiments import ramp_to
    from hil.sim.kernel import Schedule
    from hil.wire.codec import Codec, load_database
    from plant import VALVE1, Plant, PlantConfig, ValveCommand

    plant = Plant(PlantConfig(valves=(VALVE1,)), ramp_to(3.0e6))
    plant.apply([ValveCommand.current_mode(0.15)])
    codec = Codec(load_database())
    encode = codec.encode_si  # as the rig's node sends it: SI in, the DBC's units and saturation out
    pressures_id = codec.frame_id("PlantPressures")
    tick = Schedule.from_codec(codec).tick  # the plant's tick: PlantPressures' cycle in the DBC
    message = can.Message

    def work(k: int, _t: float) -> None:
        o = plant.step()
        data = encode(
            "PlantPressures",
            {"MasterPressure": o.pm_meas, "WheelPressure1": o.pw_meas[0]},
            k % (e2e.COUNTER_MAX + 1),
        )
        message(timestamp=k * tick, arbitration_id=pressures_id, data=data, is_extended_id=False, check=False)

    ticks = int(round(seconds / tick))
    loop = PeriodicLoop(tick, fifo=fifo, name="rt-bench")
    # the first deadline a little ahead, as hil run's nodes get theirs: the loop's own set-up (scheduler
    # switch, a full garbage collection) is not part of the figures
    stats = loop.run(work, ticks=ticks, start_ns=time.perf_counter_ns() + START_DELAY_NS)
    lateness = np.frombuffer(loop.lateness, dtype=np.int64).astype(float)
    exec_ns = np.frombuffer(loop.exec_ns, dtype=np.int64).astype(float)
    deadlines = loop.ticks_run + loop.overruns
    late = percentiles(lateness, 1e-3)
    return {
        "duration_s": seconds,
        "deadlines": deadlines,
        "ticks_run": loop.ticks_run,
        "missed": loop.overruns,
        "miss_ratio": loop.overruns / deadlines if deadlines else float("nan"),
        "p50_lateness_us": late["p50"],
        "p99_lateness_us": late["p99"],
        "max_lateness_us": late["max"],
        "late_over_100us": int(np.count_nonzero(lateness > 100e3)),
        "work_us": percentiles(exec_ns, 1e-3),
        "sched_fifo": bool(stats["fifo"]),
        "fifo_note": stats["fifo_note"],
        "spin_margin_us": stats["spin_margin_us"],
    }


class RtChild:
    """:func:`rt_loop` running in a fresh Python process (``HIL_NO_FIFO=1`` in its environment if ``no_fifo``);
    :meth:`result` waits for it and returns its figures."""

    def __init__(self, seconds: float, no_fifo: bool = False) -> None:
        env = dict(os.environ)
        if no_fifo:
            env["HIL_NO_FIFO"] = "1"
        else:
            env.pop("HIL_NO_FIFO", None)
        self.seconds = seconds
        cmd = [sys.executable, "-m", "hil.analysis.latency", "rt", "--seconds", repr(seconds)]
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.watch = MachineWatch(lambda: {self.proc.pid})

    def result(self) -> dict[str, Any]:
        limit = self.seconds + 60.0
        try:
            out, err = self.proc.communicate(timeout=limit)
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            self.proc.communicate()
            self.watch.summary()
            raise BusError(f"the real-time loop child did not finish within {limit:.0f} s") from exc
        if self.proc.returncode != 0:
            tail = " ".join(err.split()[-40:])
            raise BusError(f"the real-time loop child failed (status {self.proc.returncode}): {tail}")
        result: dict[str, Any] = json.loads(out)
        result["machine"] = self.watch.summary()
        return result


def rt_loop_in_child(seconds: float, no_fifo: bool = False) -> dict[str, Any]:
    """:func:`rt_loop` in a fresh Python process; see :class:`RtChild`."""
    return RtChild(seconds, no_fifo).result()
