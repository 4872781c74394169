"""Parameter sets for the plant, as frozen data.

Values the paper gives come from its Table 1 (with the corrections recorded in docs/model.md: the cone
angle is the half angle 57 deg, valve 3's Ki is 14.8 N/A). Every value the paper does not give is marked
"chosen" and its source is given in docs/model.md, section "Parameters the paper does not give".
All fields are SI: m, m^2, kg, N/m, N/A, Pa, A, V, ohm, H, K or degC where named so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from core.errors import ConfigError


@dataclass(frozen=True)
class ValveParams:
    """ABS inlet on/off valve: spool, seat, spring, coil (Table 1 of the paper, SI units)."""

    d2: float = 1.2e-3  #: big-end diameter of the valve seat [m] (Table 1)
    d1: float = 0.65e-3  #: little-end diameter of the valve seat [m] (Table 1)
    R20: float = 7.4  #: coil resistance at the reference temperature [ohm] (Table 1)
    half_angle_deg: float = 57.0  #: seat cone half angle alpha [deg] (Table 1 prints the full 114)
    Ki: float = 13.5  #: current-force coefficient [N/A] (Table 1)
    Kxe: float = 12.0  #: displacement-force coefficient [N/m] (Table 1: 0.012 N/mm)
    A0: float = 0.38e-6  #: inlet section area [m^2] (Table 1)
    m: float = 2.1e-3  #: spool mass [kg] (Table 1)
    xm: float = 0.3e-3  #: maximum spool displacement [m] (Table 1)
    x0: float = 3.1e-3  #: spring pretension displacement [m] (Table 1)
    dv: float = 1.588e-3  #: sphere diameter [m] (Table 1)
    Ks: float = 340.0  #: spring stiffness [N/m] (Table 1: 0.34 N/mm)
    turns: int = 450  #: coil turn number (Table 1; enters only through Ki)
    # --- chosen (docs/model.md) ---
    Cd: float = 0.61  #: discharge coefficient [-]
    rho: float = 1050.0  #: brake fluid density [kg/m^3] (DOT 4 near 20 degC)
    B: float = 2.0  #: viscous damping coefficient of eq (5) [N s/m]
    L_damp: float = 4.0e-3  #: damping length of eq (8) [m]
    dp_transition: float = 2.0e3  #: laminar/turbulent transition of the orifice law [Pa]
    L_coil: float = 8.0e-3  #: coil inductance [H]
    V_supply: float = 13.5  #: supply voltage available to the coil driver [V]
    alpha_cu: float = 3.93e-3  #: copper resistance temperature coefficient [1/K]
    T_ref_C: float = 20.0  #: temperature at which R20 holds and the driver is calibrated [degC]
    k_contact: float = 2.0e6  #: penalty stiffness of the seat and the end stop [N/m]
    c_contact: float = 100.0  #: damping of the seat and end-stop contact [N s/m] (about critical)

    @property
    def alpha(self) -> float:
        """Cone half angle [rad]."""
        return math.radians(self.half_angle_deg)

    @property
    def Rv(self) -> float:
        """Sphere radius [m]."""
        return self.dv / 2.0

    @property
    def dm(self) -> float:
        """Mean seat diameter (d1 + d2) / 2 [m], used by eq (7-3)."""
        return 0.5 * (self.d1 + self.d2)

    @property
    def A_static(self) -> float:
        """Effective area of the static pressure force, pi Rv^2 cos^2(alpha) [m^2], eq (7-1) and (19)."""
        return math.pi * self.Rv**2 * math.cos(self.alpha) ** 2

    @property
    def Aj_per_x(self) -> float:
        """Throttle area per unit opening, eq (7-3): (pi dm / Rv) sqrt(Rv^2 - dm^2/4) [m^2/m]."""
        return math.pi * self.dm / self.Rv * math.sqrt(self.Rv**2 - self.dm**2 / 4.0)

    @property
    def preload_force(self) -> float:
        """Spring force at the closed position, Ks (x0 + xm) [N], eq (18)."""
        return self.Ks * (self.x0 + self.xm)

    def critical_current(self, dp: float) -> float:
        """Eq (21): coil current [A] that holds pressure drop dp [Pa] in the critical open equilibrium."""
        return (self.A_static * dp + self.preload_force) / self.Ki

    def critical_drop(self, current: float) -> float:
        """Eq (21) inverted (eq (22) without pin): pressure drop [Pa] held by coil current [A]."""
        return (self.Ki * current - self.preload_force) / self.A_static

    def resistance(self, T_C: float) -> float:
        """Coil resistance at temperature T_C [ohm], linear copper law."""
        return self.R20 * (1.0 + self.alpha_cu * (T_C - self.T_ref_C))


@dataclass(frozen=True)
class WheelParams:
    """Wheel cylinder (eq 12-14) and the check valve in parallel with the inlet valve."""

    Aw: float = 2.29e-3  #: piston area [m^2] (chosen: 54 mm piston)
    kw: float = 2.6e7  #: cylinder stiffness of eq (13) [N/m] (chosen, gives 0.2 cm^3/MPa)
    check_area: float = 0.2e-6  #: return check valve flow area [m^2] (chosen)
    check_crack: float = 0.02e6  #: return check valve cracking pressure [Pa] (chosen)

    @property
    def capacitance(self) -> float:
        """Hydraulic capacitance dV/dp = Aw^2 / kw [m^3/Pa], the inverse of eq (14)'s kw/Aw^2."""
        return self.Aw**2 / self.kw


@dataclass(frozen=True)
class SensorParams:
    """Pressure sensors (0-10 MPa, 0.1 % FS accuracy) and the thermometer."""

    full_scale: float = 10.0e6  #: pressure sensor range [Pa]
    accuracy: float = 1.0e-3  #: total error band as a fraction of full scale (+/-)
    bits: int = 12  #: ADC resolution over the full scale
    #: share of the band taken by a fixed offset, drawn once per sensor from the seed (uniform within
    #: +/- offset_share * accuracy * full_scale); the rest is white noise with 3 sigma = the remainder
    offset_share: float = 0.5
    temp_resolution: float = 0.1  #: thermometer resolution [K]
    #: how far below zero the output still reads, as a fraction of full scale (a ratiometric sensor's output
    #: stage has headroom under its 0-MPa voltage), so a negative offset shows at rest and can be learnt
    below_zero: float = 0.01

    @property
    def noise_sigma(self) -> float:
        return self.full_scale * self.accuracy * (1.0 - self.offset_share) / 3.0

    @property
    def offset_max(self) -> float:
        return self.full_scale * self.accuracy * self.offset_share

    @property
    def floor(self) -> float:
        """The lowest reading [Pa] (negative: -below_zero * full_scale)."""
        return -self.below_zero * self.full_scale

    @property
    def lsb(self) -> float:
        return self.full_scale / (2**self.bits - 1)


TEMPERATURE_RANGE_C = (-40.0, 125.0)  #: ambient temperatures the plant model is defined for [degC]


@dataclass(frozen=True)
class PlantConfig:
    """Everything the plant needs: one valve per channel (1 to 4), one wheel, sensors, ambient temperature."""

    valves: tuple[ValveParams, ...] = (ValveParams(),)
    wheel: WheelParams = field(default_factory=WheelParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    temperature_C: float = 20.0
    tick: float = 1.0e-3  #: plant tick [s] (1 kHz)
    substeps: int = 8  #: integrator substeps per tick
    pwm_period_ticks: int = 10  #: PWM period of the switching-valve mode, in ticks
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= len(self.valves) <= 4:
            raise ConfigError(f"a plant has 1 to 4 channels, got {len(self.valves)}; give 1-4 valves")
        if self.substeps < 1:
            raise ConfigError(f"substeps must be >= 1, got {self.substeps}")
        lo, hi = TEMPERATURE_RANGE_C
        if not math.isfinite(self.temperature_C) or not lo <= self.temperature_C <= hi:
            raise ConfigError(f"temperature {self.temperature_C} degC is outside {lo:g}..{hi:g} degC")


VALVE1 = ValveParams()
#: Presets by name. Fig 11 variants vary one parameter of valve 1 each.
VALVE_PRESETS: dict[str, ValveParams] = {
    "valve1": VALVE1,
    "valve2": replace(VALVE1, dv=1.688e-3),
    "valve3": replace(VALVE1, Ki=14.8),
    "valve3-as-printed": replace(VALVE1, Ki=4.8),
    "cone112": replace(VALVE1, half_angle_deg=56.0),
    "cone114": VALVE1,
    "cone116": replace(VALVE1, half_angle_deg=58.0),
    "spring330": replace(VALVE1, Ks=330.0),
    "spring340": VALVE1,
    "spring350": replace(VALVE1, Ks=350.0),
    "sphere1.488": replace(VALVE1, dv=1.488e-3),
    "sphere1.588": VALVE1,
    "sphere1.688": replace(VALVE1, dv=1.688e-3),
}

#: Ambient temperatures of Figs 12 and 16 [degC].
TEMPERATURE_PRESETS: dict[str, float] = {"-3C": -3.0, "+3C": 3.0, "+13C": 13.0, "+24C": 24.0}


def valve_preset(name: str) -> ValveParams:
    """Look a valve preset up by name, with a message listing the known ones."""
    try:
        return VALVE_PRESETS[name]
    except KeyError:
        known = ", ".join(sorted(VALVE_PRESETS))
        raise ConfigError(f"unknown valve preset {name!r}; known presets: {known}") from None
