"""The plant: one master cylinder feeding 1-4 channels (inlet valve + wheel cylinder), sensors, driver.

Pure: no I/O, no clock. Time advances only by `step()`, one tick (1 ms by default) at a time; the master
pressure comes from a `Profile` evaluated at the plant's own tick count. The integrator is semi-implicit
(symplectic) Euler on the spool, exact exponential on the coil and explicit Euler on the wheel pressure,
with `substeps` steps per tick; tests check it against scipy's solve_ivp on the same right-hand side.

Coil driver (docs/model.md, MN 6): a voltage-mode driver calibrated at the valve's reference temperature:
it applies V = R(T_ref) * i_cmd, limited to [0, V_supply]. The coil's resistance follows the ambient
temperature, so a cold coil draws more current than commanded and holds a larger pressure drop (Fig 12).
PWM mode switches the coil between that on-current and 0 V at tick resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core.command import SAFE_COMMAND, ValveCommand, ValveMode
from core.errors import ConfigError
from plant.driver import on_voltage, pwm_on_ticks
from plant.hydraulics import ChannelConstants, flow, seat_force
from plant.kernel import advance
from plant.params import PlantConfig
from plant.profiles import Profile
from plant.sensors import PressureSensor

OFF = SAFE_COMMAND  #: every channel de-energised


@dataclass(slots=True)
class ChannelState:
    x: float
    v: float
    i: float
    pw: float
    xm: float  #: end stop, for clipping the reported opening


@dataclass(slots=True)
class PlantOutputs:
    """What the plant shows after a tick. True values are SI; measured ones are what the sensors read."""

    t: float
    pm: float
    pw: list[float]
    pm_meas: float
    pw_meas: list[float]
    x: list[float]
    i: list[float]
    temperature_meas: float = field(default=20.0)
    _raw: list[tuple[float, float, float]] = field(default_factory=list, repr=False)  # (x, v, pw) unclipped
    _consts: list[ChannelConstants] = field(default_factory=list, repr=False)

    @property
    def q(self) -> list[float]:
        """Net flow into each wheel cylinder [m^3/s] (computed on demand: not needed on the 1 kHz path)."""
        return [flow(c, x, self.pm, pw) for (x, _, pw), c in zip(self._raw, self._consts)]

    @property
    def seat(self) -> list[float]:
        """Supportive seat force of eq (15) per channel [N]."""
        return [seat_force(c, x, v) for (x, v, _), c in zip(self._raw, self._consts)]


class Plant:
    """Master cylinder + N (inlet valve, wheel cylinder) channels + sensors, stepped one tick at a time."""

    def __init__(self, config: PlantConfig, master: Profile) -> None:
        self.config = config
        self.master = master
        self.n = len(config.valves)
        self._consts = [ChannelConstants.build(v, config.wheel) for v in config.valves]
        self._rng = np.random.default_rng(config.seed)
        self._noise: list[float] = []
        off = config.sensors.offset_max
        # one fixed offset per pressure sensor: index 0 the master, 1..n the wheels
        self._offsets = self._rng.uniform(-off, off, self.n + 1).tolist()
        self._read = PressureSensor.of(config.sensors).read
        self.set_temperature(config.temperature_C)
        self.commands: list[ValveCommand] = [OFF] * self.n
        self.reset()

    # --- configuration ---------------------------------------------------------------------------------
    def set_temperature(self, T_C: float) -> None:
        if not math.isfinite(T_C):
            raise ConfigError(f"temperature must be finite, got {T_C}")
        self.temperature_C = T_C
        res = self.config.sensors.temp_resolution
        self._temp_meas = round(T_C / res) * res
        self._R = [v.resistance(T_C) for v in self.config.valves]
        self._Rcal = [v.R20 for v in self.config.valves]
        h = self.config.tick / self.config.substeps
        self._coil_decay = [math.exp(-R * h / v.L_coil) for R, v in zip(self._R, self.config.valves)]
        # constants of the substep loop, one tuple per channel, so that a tick unpacks once
        self._fast = [
            (c.kA, c.A0, c.flow_k, c.dpt2, c.inv_C, c.cv_k, c.cv_crack, c.Ki, c.A_st, c.rho_L, c.B,
             c.Ks * c.x0_xm, c.Ks + c.Kxe, c.two_cd2 * c.cos_a, 1.0 / c.m, c.xm, c.k_c, c.c_c, c.k_c / c.m,
             1.0 + h * c.c_c / c.m + h * h * c.k_c / c.m)
            for c in self._consts
        ]

    def reset(self) -> None:
        """Back to t = 0: valves open on their end stop, coils off, wheel cylinders at the master pressure."""
        pm0 = self.master.value(0.0)
        self.ticks = 0
        self.states = [ChannelState(x=c.xm, v=0.0, i=0.0, pw=pm0, xm=c.xm) for c in self._consts]
        self.commands = [OFF] * self.n
        self.outputs = self._outputs(pm0)

    # --- stepping ----------------------------------------------------------------------------------------
    def apply(self, commands: list[ValveCommand]) -> None:
        """Latch commands; they hold until the next call (the plant applies the last valid command)."""
        if len(commands) != self.n:
            raise ConfigError(f"plant has {self.n} channels, got {len(commands)} commands")
        self.commands = list(commands)

    def voltage(self, ch: int, tick_in_period: int) -> float:
        """Driver output for a channel at the given tick [V]."""
        cmd = self.commands[ch]
        valve = self.config.valves[ch]
        if cmd.mode == ValveMode.OFF:
            return 0.0
        if cmd.mode == ValveMode.PWM and tick_in_period >= pwm_on_ticks(cmd.duty, self.config.pwm_period_ticks):
            return 0.0
        return on_voltage(self._Rcal[ch], cmd.current, valve.V_supply)

    def step(self) -> PlantOutputs:
        """Advance one tick and return the outputs at its end."""
        cfg = self.config
        tick = cfg.tick
        nsub = cfg.substeps
        h = tick / nsub
        t0 = self.ticks * tick
        pm_a = self.master.value(t0)
        pm_b = self.master.value(t0 + tick)
        dpm = (pm_b - pm_a) / tick
        phase = self.ticks % cfg.pwm_period_ticks
        for ch in range(self.n):
            s = self.states[ch]
            volt = self.voltage(ch, phase)
            i_inf = volt / self._R[ch]
            decay = self._coil_decay[ch]
            # The right-hand side of plant.hydraulics.derivatives and its semi-implicit update, written out
            # in plant.kernel (compiled where the install could build it); the integrator test checks it
            # against solve_ivp on derivatives().
            s.x, s.v, s.i, s.pw = advance(s.x, s.v, s.i, s.pw, pm_a, dpm, h, nsub, i_inf, decay, *self._fast[ch])
        self.ticks += 1
        self.outputs = self._outputs(pm_b)
        return self.outputs

    # --- sensors ---------------------------------------------------------------------------------------------
    def _measure(self, p: float, sensor: int) -> float:
        if not self._noise:
            self._noise = self._rng.standard_normal(4096).tolist()
        return self._read(p, self._offsets[sensor], self._noise.pop())

    def _outputs(self, pm: float) -> PlantOutputs:
        states = self.states
        pw = [s.pw for s in states]
        measure = self._measure
        return PlantOutputs(
            self.ticks * self.config.tick,
            pm,
            pw,
            measure(pm, 0),
            [measure(p, k + 1) for k, p in enumerate(pw)],
            [0.0 if s.x < 0.0 else (s.xm if s.x > s.xm else s.x) for s in states],
            [s.i for s in states],
            self._temp_meas,
            [(s.x, s.v, s.pw) for s in states],
            self._consts,
        )
