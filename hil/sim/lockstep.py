"""Lockstep runner: plant and ECU in one process, in simulated time, deterministic for a seed.

The kernel (:mod:`hil.sim.kernel`) with a direct link: every plant tick (1 ms) the plant advances; every tenth
tick the control laws read the newest sensor values (those published at the end of the previous tick, as over
CAN) and their commands take effect from that tick on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.errors import ConfigError
from ecu import ECU_PERIOD, SAFE_COMMAND, Measurement, make_controller
from ecu.calibration import CalibrationTable
from hil.sim.kernel import Schedule, simulate
from hil.sim.scenario import Scenario
from plant.model import Plant
from plant.params import PlantConfig, ValveParams, valve_preset
from plant.profiles import Profile

ECU_EVERY = round(ECU_PERIOD / PlantConfig.tick)  #: plant ticks per ECU period


@dataclass
class RunResult:
    """Every time series of a run (SI units); `t` is the plant tick time, `t_ecu` the ECU step time."""

    scenario: str
    controller: str
    t: np.ndarray
    pm: np.ndarray
    pm_meas: np.ndarray
    pw: np.ndarray  #: (channels, ticks)
    pw_meas: np.ndarray
    ref: np.ndarray  #: reference held from the newest ECU step, (channels, ticks)
    x: np.ndarray
    i: np.ndarray
    i_cmd: np.ndarray  #: commanded current, held, (channels, ticks)
    duty: np.ndarray
    t_ecu: np.ndarray
    components: list[list[dict[str, float]]] = field(default_factory=list)

    @property
    def channels(self) -> int:
        return int(self.pw.shape[0])

    def rmse_by_channel(self, t0: float = 0.0, measured: bool = True, rate: str = "ecu") -> list[float]:
        """RMSE of wheel pressure against the reference over t >= t0 [Pa], one per channel.

        rate "ecu" (the default, the paper's 100 Hz rig): at every ECU step, the wheel pressure the ECU
        read against the reference of that step. rate "tick": at every 1 kHz sample, against the
        reference held from the newest ECU step (what a 1 kHz log shows; a ramp then adds a sawtooth of
        up to one period's reference change).
        """
        pw = self.pw_meas if measured else self.pw
        if rate == "tick":
            sel = self.t >= t0
            err = pw[:, sel] - self.ref[:, sel]
        elif rate == "ecu":
            j = np.arange(ECU_EVERY, self.t.size, ECU_EVERY)
            j = j[self.t[j - 1] >= t0]
            err = pw[:, j - 1] - self.ref[:, j]
        else:
            raise ValueError(f"rate must be 'ecu' or 'tick', got {rate!r}")
        return [float(v) for v in np.sqrt(np.mean(err**2, axis=1))]

    def rmse(self, t0: float = 0.0, measured: bool = True, rate: str = "ecu") -> float:
        return float(np.mean(self.rmse_by_channel(t0, measured, rate)))


def build_plant(sc: Scenario, substeps: int = 8, valves: tuple[ValveParams, ...] | None = None) -> Plant:
    """The scenario's plant; ``valves`` replace its presets (one per channel) when given."""
    if valves is not None and len(valves) != len(sc.valves):
        raise ConfigError(f"{len(valves)} valves for a scenario of {len(sc.valves)} channels")
    cfg = PlantConfig(
        valves=tuple(valves) if valves is not None else tuple(valve_preset(v) for v in sc.valves),
        temperature_C=sc.temperature_C,
        seed=sc.seed,
        substeps=substeps,
    )
    return Plant(cfg, sc.master)


def run(
    sc: Scenario,
    controller: str,
    table: CalibrationTable | None = None,
    params: dict[str, float] | None = None,
    keep_components: bool = False,
) -> RunResult:
    """Run one scenario with one controller (one instance per channel)."""
    plant = build_plant(sc)
    n = plant.n
    kw: dict[str, Any] = dict(params or {})
    if table is not None and controller != "smc" and controller != "pwm":
        kw["table"] = table
    ctrls = [make_controller(controller, **kw) for _ in range(n)]
    schedule = Schedule.of(plant.config.tick, ECU_PERIOD)
    ticks = schedule.ticks(sc.duration)
    t = np.empty(ticks)
    pm = np.empty(ticks)
    pm_m = np.empty(ticks)
    pw = np.empty((n, ticks))
    pw_m = np.empty((n, ticks))
    ref = np.empty((n, ticks))
    x = np.empty((n, ticks))
    cur = np.empty((n, ticks))
    icmd = np.empty((n, ticks))
    duty = np.empty((n, ticks))
    t_ecu: list[float] = []
    comps: list[list[dict[str, float]]] = [[] for _ in range(n)]
    refs = [0.0] * n
    cmds = [SAFE_COMMAND] * n
    reference: Profile = sc.reference

    def ecu_step(_: int, tk: float) -> None:  # the direct link: the law reads the plant's newest outputs
        out = plant.outputs
        t_ecu.append(tk)
        r = reference.value(tk)
        rr = reference.rate(tk)
        for ch in range(n):
            refs[ch] = r
            cmds[ch] = ctrls[ch].step(Measurement(out.pm_meas, out.pw_meas[ch], r, out.temperature_meas, rr))
            if keep_components:
                comps[ch].append(dict(ctrls[ch].components))
        plant.apply(cmds)

    def plant_step(k: int, _: float) -> None:
        out = plant.step()
        t[k] = out.t
        pm[k] = out.pm
        pm_m[k] = out.pm_meas
        for ch in range(n):
            pw[ch, k] = out.pw[ch]
            pw_m[ch, k] = out.pw_meas[ch]
            ref[ch, k] = refs[ch]
            x[ch, k] = out.x[ch]
            cur[ch, k] = out.i[ch]
            icmd[ch, k] = cmds[ch].current
            duty[ch, k] = cmds[ch].duty

    simulate(schedule, ticks, ecu=ecu_step, plant=plant_step)
    return RunResult(sc.name, controller, t, pm, pm_m, pw, pw_m, ref, x, cur, icmd, duty, np.array(t_ecu), comps)
