"""The rig on the bus: the plant emulator and the test sequencer that owns the scenario.

:class:`PlantNode` does one plant tick (1 ms) per ``step()``: it applies the newest valid valve commands,
integrates the plant (:mod:`plant`), publishes the sensor frames, and, as the rig's sequencer, sends the
pressure demand of the scenario (``BrakePressureDemand`` and ``BrakePressureDemandRate``, every 10 ms). The
ECU knows nothing of the scenario: it tracks the demand it receives.

The scenario clock. With ``start="ecu"`` (the default of ``hil plant``) the rig waits, physics running with
the master pressure and the demand held at their first values and ``RigState`` = wait, until the ECU is on
the bus: the first EcuStatusA its E2E receiver passes. Scenario time 0 is the first 10-ms slot after that frame, and
``duration`` counts scenario time from there, so plant and ECU started apart, in either order, run the same
scenario. With ``start="now"`` scenario time 0 is the node's time 0: ``hil run`` uses it, since it hands both
nodes one start instant itself.

A scenario's standstill (``standstill_s``) comes before scenario time 0 in either mode: the rig stands, master
pressure and demand at their first values and RigState wait, for that long after the node's time 0 (``now``)
or after the ECU appeared (``ecu``), rounded up to whole demand slots. The ECU learns its sensors' zeros there.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import can

from core.command import ValveCommand, ValveMode
from hil.errors import ConfigError
from hil.nodes.base import Node, dbc_limits, frame_channels
from hil.scenarios import Scenario
from hil.sim.lockstep import build_plant
from hil.wire import plausibility
from hil.wire.codec import Codec
from hil.wire.e2e_receiver import E2EConfig
from plant.profiles import Profile

__all__ = ["PlantNode", "RIG_END", "RIG_RUN", "RIG_WAIT", "SensorHook", "START_MODES"]


RIG_WAIT, RIG_RUN, RIG_END = 0, 1, 2  #: RigState values (BrakePressureDemand)
START_MODES = ("ecu", "now")
START_SETTLE_S = 0.2  #: with start="ecu", scenario time 0 is never earlier than this in node time [s]

SensorHook = Callable[[float, list[float]], list[float]]
"""``hook(t_s, [master, wheel1, ...] in MPa) -> readings``: a plant-side sensor fault (hil.run.faults)."""


class PlantNode(Node):
    """The plant emulator and the rig's sequencer on the bus. Call :meth:`step` once per plant tick (1 ms).

    ``start``: ``"now"`` (scenario time 0 at node time 0) or ``"ecu"`` (at the first valid EcuStatusA).
    ``duration``: scenario seconds after which :attr:`finished` turns true and RigState says end
    (None: run until the driver stops).
    """

    ROLE = "plant"
    COMMANDS = ("ValveCommandA", "ValveCommandB")

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        sc: Scenario,
        *,
        command_timeout_s: float = 0.03,
        substeps: int | None = None,
        epoch: float = 0.0,
        start_tick: int = 0,
        e2e_config: E2EConfig | None = None,
        limits: plausibility.Limits = plausibility.DEFAULT_LIMITS,
        start: str = "now",
        duration: float | None = None,
        valves: tuple[Any, ...] | None = None,
    ) -> None:
        """``valves``: ValveParams per channel instead of the scenario's presets (tolerance studies)."""
        if start not in START_MODES:
            raise ConfigError(f"start {start!r}: choose 'ecu' (when the ECU is on the bus) or 'now'")
        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise ConfigError(f"duration {duration} must be a positive number of seconds")
        plant = build_plant(sc, 8 if substeps is None else substeps, valves)
        n = plant.n
        if n > 4:
            raise ConfigError(f"scenario {sc.name!r} has {n} channels; the DBC carries at most 4")
        consumed = {name: (0.010, 0.005) for name in self.COMMANDS[: 1 if n <= 2 else 2]}
        if start == "ecu":
            consumed["EcuStatusA"] = (0.010, 0.005)  # the ECU's presence starts the scenario clock
        super().__init__(bus, codec, epoch, consumed, e2e_config)
        self.scenario = sc
        self.start_mode = start
        self.duration = duration
        self.plant = plant
        self.n = n
        self.limits = dbc_limits(codec, limits)
        self.tick_s = self.plant.config.tick
        self.loop_period = self.tick_s
        # how far ahead BrakePressureDemandNext looks: one cycle of the demand frames (the DBC's)
        self.demand_period = self.cycle_of("BrakePressureDemand")
        self._demand_ticks = round(self.demand_period / self.tick_s)
        #: the scenario's standstill in plant ticks, a whole number of demand slots (Scenario.standstill)
        self.standstill_ticks = int(round(sc.standstill(self.demand_period) / self.tick_s))
        # scenario time 0 in plant ticks; None while the rig waits for the ECU
        self.start_tick: int | None = self.standstill_ticks if start == "now" else None
        if self.start_tick:
            self.plant.master = sc.master.shifted(self.start_tick * self.tick_s)
        if start_tick > 0:
            # A restarted emulator: the hydraulics start at rest at the current instant (valves open, wheels at
            # the master pressure), so the master profile and the frames' time base go on where the run is.
            self.plant.ticks = start_tick
            pm0 = self.plant.master.value(start_tick * self.tick_s)
            for s in self.plant.states:
                s.pw = pm0
        if start == "ecu":
            self.plant.master = Profile.constant(sc.master.value(0.0))
        self.rig_state = RIG_WAIT if self.start_tick is None else RIG_RUN
        self.finished = False
        self._demand_names = [f"PressureDemand{ch}" for ch in range(1, 5)]
        self._next_names = [f"PressureDemandNext{ch}" for ch in range(1, 5)]
        # the frames' slots in plant ticks, from the DBC's cycle times: status and demand every 10 ms,
        # the ambient temperature every 100 ms (a slot's frames go out at its first tick run)
        self._slot_ticks = round(self.cycle_of("PlantStatusA") / self.tick_s)
        self._temp_ticks = round(self.cycle_of("AmbientTemperature") / self.tick_s)
        self.timeout_ticks = max(1, int(round(command_timeout_s / self.tick_s)))
        self.commands: list[ValveCommand] = [ValveCommand() for _ in range(self.n)]
        self._received: list[ValveCommand] = list(self.commands)
        self._last_used_tick: list[int | None] = [None] * self.n
        self._prev_target: int | None = None  # the tick of the previous step() call
        self._now_tick = self.plant.ticks
        self.timed_out = [True] * self.n
        self._had_timeout = [False] * self.n
        self._slot10 = self._slot100 = -1  # last 10-ms / 100-ms slot whose frames were sent
        self.ticks = 0
        self.outputs = self.plant.outputs
        self._dirty = False
        self._wheel_names = [f"WheelPressure{ch + 1}" for ch in range(self.n)]
        self.sensor_hook: SensorHook | None = None
        self.stats.update(tx_suppressed_nonfinite=0, tx_on_change=0, timeouts=0)
        # tracking of the true wheel pressures against the demand this rig sent: the log's metric
        # (hil.analysis.report.demand_tracking) on the plant's truth instead of the sensors' frames
        self._held_demand: float | None = None  # [Pa] the newest demand sent while the scenario runs
        self._true_sq = [0.0] * self.n
        self._true_n = 0
        self._true_done = False

    def scenario_time(self) -> float | None:
        """Scenario seconds at the start of the next tick; None while the rig waits for the ECU."""
        if self.start_tick is None:
            return None
        return max(0.0, (self.plant.ticks - self.start_tick) * self.tick_s)

    def _start_scenario(self, t_s: float, why: str) -> None:
        # scenario time 0 on the next 10-ms slot, so the first demand frame of the run carries t = 0, and not
        # before the rig's own loop has settled: its first tens of milliseconds run late (first calls, page
        # faults), measured to bunch the first three demand frames of a rig started after the ECU.
        slot = self._demand_ticks
        k = max(-(-self._now_tick // slot) * slot + self.standstill_ticks, int(round(START_SETTLE_S / self.tick_s)))
        if self.start_tick is None and k > self._now_tick:
            why += f" (clock starts at node time {k * self.tick_s:.3f} s, after the rig's start-up)"
        self.start_tick = k
        self.plant.master = self.scenario.master.shifted(k * self.tick_s)
        self.rig_state = RIG_RUN
        self.stats["scenario_start_tick"] = k
        self.event(t_s, "SCENARIO_START", "rig", why)

    def _consume(self, name: str, v: dict[str, float], t_s: float) -> bool:
        if name == "EcuStatusA":
            if self.start_tick is None:
                self._start_scenario(t_s, "first valid EcuStatusA")
            return True
        first = 1 if name == "ValveCommandA" else 3
        new: list[tuple[int, ValveCommand]] = []
        for ch in (first, first + 1):
            if ch > self.n:
                continue
            mode = v[f"ValveMode{ch}"]
            current = v[f"CoilCurrentCmd{ch}"]
            duty = v[f"PwmDuty{ch}"]
            problem = plausibility.command_problem(mode, current, duty, self.limits)
            if problem is not None:
                self.event(t_s, "IMPLAUSIBLE", name, problem)
                return False  # the whole frame is suspect: keep the previous commands
            new.append((ch - 1, ValveCommand(ValveMode(int(mode)), current, duty)))
        for idx, cmd in new:
            self._received[idx] = cmd
            self._last_used_tick[idx] = self._now_tick
        self._dirty = True
        return True

    MAX_CATCH_UP = 50  #: most missed ticks integrated in one call (50 ms of physics, about 10 ms of CPU)

    def peer_waits_for(self) -> frozenset[str]:
        return frozenset({"PlantPressures"})  # the ECU controls on this tick's sample (Node.wait_for_frame)

    def step(self, t_s: float) -> None:
        """One plant tick at time ``t_s``: apply the newest valid commands, integrate, publish.

        When the driving loop skipped deadlines (an overrun, ``t_s`` jumped), the physics first integrates
        the missed ticks silently, commands held: the hydraulics do not pause when the emulator's CPU does,
        and the plant's clock must stay on the ECU's. Frames go out for this tick only: the bus sees the gap.
        """
        self.t = t_s
        # Commands are stamped with the tick they arrive at, not the physics' tick before a catch-up: a stall
        # of this process must not look like the ECU's commands going missing.
        self._now_tick = max(self.plant.ticks, int(round(t_s / self.tick_s)))
        self.drain(t_s)
        target = int(round(t_s / self.tick_s))
        missed = target - self.plant.ticks
        # Nor may it age the commands: the ticks this process was not called for are not counted against the
        # newest command of each channel (its successors may still be queued, see Node._close_cycles). Only
        # the ticks skipped since the previous call: a plant that lags behind after a long stall is not aged
        # again and again while it catches up.
        skipped = target - self._prev_target - 1 if self._prev_target is not None else 0
        self._prev_target = target
        if skipped > 0:
            now = self._now_tick
            self._last_used_tick = [None if last is None else min(now, last + skipped)
                                    for last in self._last_used_tick]
        if missed > 0:
            catch_up = min(missed, self.MAX_CATCH_UP)
            for _ in range(catch_up):
                self.plant.step()
            self.stats["ticks_caught_up"] = self.stats.get("ticks_caught_up", 0) + catch_up
            self.stats["ticks_lagging"] = missed - catch_up
        k = self.plant.ticks  # simulated time in ticks: the command timeout and the frame cadence follow it
        changed = self._dirty
        flags_changed = False
        limit = self.timeout_ticks
        timed_out = self.timed_out
        for ch, last in enumerate(self._last_used_tick):
            out = last is None or k - last > limit
            if out != timed_out[ch]:
                timed_out[ch] = out
                changed = flags_changed = True
                if last is not None:
                    if out:
                        self.stats["timeouts"] += 1
                        self._had_timeout[ch] = True
                    what = "TIMEOUT" if out else "RESUME" if self._had_timeout[ch] else "START"
                    self.event(t_s, what, f"channel {ch + 1}",
                               "de-energised" if out else "commands valid")
        if changed:
            self.commands = [
                ValveCommand() if self.timed_out[ch] else self._received[ch] for ch in range(self.n)
            ]
            self.plant.apply(self.commands)
            self._dirty = False
        o = self.plant.step()
        self.outputs = o
        readings = [o.pm_meas, *o.pw_meas]
        if self.sensor_hook is not None:
            readings = self.sensor_hook(t_s, readings)
        if plausibility.finite(*readings):
            # a reading beyond what the frame carries is sent saturated (Node.send), not refused
            sig: dict[str, float] = {"MasterPressure": readings[0]}
            for name, p in zip(self._wheel_names, readings[1:]):
                sig[name] = p
            self.send("PlantPressures", sig, t_s)
        else:
            # A sensor that reads NaN/inf has no CAN value: the frame is not sent, the ECU sees it missing.
            self.stats["tx_suppressed_nonfinite"] += 1
        self.send_soak(t_s)
        # A slot's frames go out at its first tick, or at the first tick run in it after an overrun; a change
        # of the Deenergised/CommandTimeout flags goes out at once, so the log shows when the plant reacted.
        if k // self._slot_ticks != self._slot10:
            self._slot10 = k // self._slot_ticks
            self._send_status(t_s)
            self._send_demand(t_s, k)
        elif flags_changed:
            self.stats["tx_on_change"] += 1
            self._send_status(t_s)
        if self._held_demand is not None and not self._true_done:
            # this tick's wheel pressures against the newest demand at or before them (a demand frame of this
            # tick carries this tick's time, as in the log), from the first running frame to the end frame
            d = self._held_demand
            for ch, pw in enumerate(o.pw):
                e = pw - d
                self._true_sq[ch] += e * e
            self._true_n += 1
            if self.rig_state == RIG_END:
                self._true_done = True
        if k // self._temp_ticks != self._slot100:
            self._slot100 = k // self._temp_ticks
            self.send(
                "AmbientTemperature", {"AmbientTemperature": o.temperature_meas}, t_s
            )
        self.ticks += 1

    def send_end(self, t_s: float) -> None:
        """The scenario's end frames (RigState end), alone, stamped ``t_s``: for a run that stops after its last
        tick (lockstep), so that its log ends with the end frame as a real-time rig's does. They carry the demand
        last sent (now and ahead alike), so that every sample keeps the demand it is judged against."""
        held = self._held_demand if self._held_demand is not None else self._demand_value(0.0)
        self.rig_state = RIG_END
        self.finished = True
        dem: dict[str, float] = {name: (held if ch < self.n else 0.0) for ch, name in enumerate(self._demand_names)}
        dem["RigState"] = RIG_END
        self.send("BrakePressureDemand", dem, t_s)
        self.send("BrakePressureDemandNext",
                  {name: (held if ch < self.n else 0.0) for ch, name in enumerate(self._next_names)}, t_s)

    def _send_demand(self, t_s: float, k: int) -> None:
        """The sequencer's frames: the demand of scenario time at tick ``k`` and its rate (eq 27's look-ahead)."""
        if self.start_tick is None or k < self.start_tick:
            t_sc, state = 0.0, RIG_WAIT
            t_next = 0.0
        else:
            t_sc = (k - self.start_tick) * self.tick_s
            state = RIG_RUN
            if self.duration is not None and t_sc >= self.duration - 1e-9:
                state = RIG_END
                self.finished = True
            t_next = t_sc + self.demand_period if state == RIG_RUN else t_sc
        self.rig_state = state
        now = self._demand_value(t_sc)
        if state != RIG_WAIT:
            self._held_demand = now
        ahead = self._demand_value(t_next)
        # channels the rig does not have get demand 0, so an ECU configured for more channels holds them open
        dem: dict[str, float] = {name: (now if ch < self.n else 0.0) for ch, name in enumerate(self._demand_names)}
        dem["RigState"] = state
        self.send("BrakePressureDemand", dem, t_s)
        self.send("BrakePressureDemandNext",
                  {name: (ahead if ch < self.n else 0.0) for ch, name in enumerate(self._next_names)}, t_s)

    def _demand_value(self, t_sc: float) -> float:
        d = self.scenario.demand.value(t_sc)
        return max(d, 0.0) if math.isfinite(d) else 0.0  # [Pa]; above the frame's range it is sent saturated

    def _send_status(self, t_s: float) -> None:
        o = self.outputs
        for name, channels in frame_channels(self.n, "PlantStatusA", "PlantStatusB"):
            sig: dict[str, float] = {}
            for ch in channels:
                i = ch - 1
                sig[f"CoilCurrent{ch}"] = o.i[i]
                sig[f"SpoolPosition{ch}"] = o.x[i]
                sig[f"Deenergised{ch}"] = int(self.timed_out[i] or self.commands[i].mode == ValveMode.OFF)
                sig[f"CommandTimeout{ch}"] = int(self.timed_out[i])
            self.send(name, sig, t_s)

    def safety(self) -> dict[str, Any]:
        return {"timed_out": list(self.timed_out), "timeouts": self.stats["timeouts"],
                "command_timeout_ms": self.timeout_ticks * self.tick_s * 1e3}

    def true_tracking(self) -> dict[str, Any] | None:
        """RMSE [MPa] of the true wheel pressures against the demand the rig sent, per channel and mean, over the
        samples the log's metric uses (every tick from the first running demand frame to the end frame); None
        before the scenario ran."""
        if not self._true_n:
            return None
        by_ch = [math.sqrt(sq / self._true_n) / 1e6 for sq in self._true_sq]
        return {"rmse_MPa_by_channel": by_ch, "rmse_MPa": sum(by_ch) / len(by_ch), "samples": self._true_n,
                "ended_by_rig": self._true_done}


