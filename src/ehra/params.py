"""Physical parameters of the rig as frozen, validated, JAX-compatible dataclasses.

Every class here is a frozen :mod:`dataclasses` dataclass registered as a JAX pytree:
float fields are *data* (they may be Python floats, NumPy arrays or JAX tracers, so
a batch of rigs is one :class:`Rig` whose leaves carry a leading batch axis), while
fields declared with ``static=True`` (switches, names) are compile-time constants.

Validation happens in ``__post_init__`` on concrete values only (Python numbers and
NumPy arrays); values that JAX substitutes while tracing are not checked. Every error
names the class, the field, the value and the allowed range, e.g.::

    ParameterError: Actuator.inertia = -1.0 is out of range: expected (0, inf) kg m^2

Vary parameters with :func:`dataclasses.replace` (or :func:`replace_path` for a
dotted path such as ``"actuator.inertia"``).

Sign conventions: positive angle and speed are counter-clockwise; chamber 1 is
pressurised (P1 > P2) to produce a positive actuator torque D_a (P1 - P2); a positive
load torque acts in the *negative* direction (the rig's 40 N m load is held with
P1 > P2). Pressures are gauge pressures in Pa.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import jax
import numpy as np

from .errors import ConfigError, ParameterError, describe_range, short

__all__ = [
    "Actuator",
    "Friction",
    "Pump",
    "Drive",
    "Fluid",
    "ValveBlock",
    "Load",
    "Sensors",
    "Control",
    "Effects",
    "Rig",
    "DesignParams",
    "replace_path",
    "to_dict",
    "from_dict",
    "param",
    "static",
    "params_dataclass",
    "PLAUSIBLE",
    "plausible_range",
]


def param(default, unit: str, lo=None, hi=None, lo_open=True, hi_open=True, doc: str = ""):
    """A float parameter field with its unit and allowed range (``None`` = unbounded)."""
    return field(
        default=default,
        metadata={"unit": unit, "range": (lo, hi, lo_open, hi_open), "doc": doc},
    )


def static(default, doc: str = "", choices=None, lo=None, hi=None):
    """A static (compile-time) field: a switch, an integer size or a name; an integer
    field may have an allowed closed range ``[lo, hi]``."""
    meta = {"static": True, "doc": doc, "choices": choices}
    if lo is not None or hi is not None:
        meta["int_range"] = (lo, hi)
    return field(default=default, metadata=meta)


#: Plausibility bounds ``[lo, hi]`` of the float fields, beyond their mathematical range:
#: orders of magnitude around any real pump-driven rotary actuator (a micro rig to a
#: ship's steering gear), so that a typo (a pressure in Pa given as 2^63, a volume of
#: 1e6 m^3, a speed of 1e-320 rad/s) is an error instead of a silently absurd run.
#: ``ehra presets --show ID`` prints them beside each value; docs/model.md states them.
PLAUSIBLE = {
    "Actuator.displacement": (1e-9, 1e-1),
    "Actuator.theta_min": (-1e3, 0.0),
    "Actuator.theta_max": (0.0, 1e3),
    "Actuator.volume_1": (1e-9, 1.0),
    "Actuator.volume_2": (1e-9, 1.0),
    "Actuator.internal_leakage": (0.0, 1e-6),
    "Actuator.external_leakage": (0.0, 1e-6),
    "Actuator.inertia": (1e-9, 1e6),
    "Actuator.end_stop_stiffness": (1e-3, 1e12),
    "Actuator.end_stop_damping": (0.0, 1e9),
    "Friction.viscous": (0.0, 1e6),
    "Friction.coulomb": (0.0, 1e7),
    "Friction.breakaway": (0.0, 1e7),
    "Friction.stribeck_velocity": (1e-9, 1e3),
    "Friction.smoothing_velocity": (1e-12, 1e3),
    "Pump.displacement": (1e-10, 1e-2),
    "Pump.rated_pressure": (1e3, 1e9),
    "Pump.rated_speed": (1e-3, 1e5),
    "Drive.speed_limit": (1e-3, 1e5),
    "Drive.time_constant": (1e-7, 1e3),
    "Drive.accel_limit": (1e-3, 1e9),
    "Fluid.density": (1.0, 1e5),
    "Fluid.bulk_modulus_liquid": (1e5, 1e11),
    "Fluid.polytropic_index": (0.5, 3.0),
    "Fluid.atmospheric_pressure": (1e3, 1e7),
    "Fluid.bulk_modulus_design": (1e5, 1e11),
    "Fluid.design_pressure": (0.0, 1e9),
    "ValveBlock.charge_pressure": (0.0, 1e8),
    "ValveBlock.check_crack": (0.0, 1e8),
    "ValveBlock.check_full_open": (1e-3, 1e8),
    "ValveBlock.check_area": (1e-12, 1.0),
    "ValveBlock.relief_crack": (1e3, 1e9),
    "ValveBlock.relief_range": (1.0, 1e9),
    "ValveBlock.relief_rated_flow": (1e-12, 10.0),
    "ValveBlock.laminar_pressure": (1e-3, 1e6),
    "Load.torque": (-1e9, 1e9),
    "Sensors.pressure_full_scale": (1e3, 1e9),
    "Sensors.pressure_noise": (0.0, 1.0),
    "Sensors.velocity_filter_hz": (0.0, 1e7),
    "Control.sample_time": (1e-7, 10.0),
}


def plausible_range(cls_name: str, field_name: str):
    """``(lo, hi)`` of :data:`PLAUSIBLE` for ``Class.field``, or None."""
    return PLAUSIBLE.get(f"{cls_name}.{field_name}")


def _is_concrete(value) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float, np.number)):
        return True
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiu":
        return True
    return False


def _validate(obj) -> None:
    cls = type(obj).__name__
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        meta = f.metadata
        if meta.get("static"):
            choices = meta.get("choices")
            if choices is not None and value not in choices:
                raise ParameterError(
                    f"{cls}.{f.name} = {short(value)} is not allowed: expected one of {sorted(choices)}"
                )
            int_range = meta.get("int_range")
            if int_range is not None:
                lo, hi = int_range
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or (
                    (lo is not None and value < lo) or (hi is not None and value > hi)
                ):
                    raise ParameterError(
                        f"{cls}.{f.name} = {short(value)} is out of range: expected an integer in "
                        f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
                    )
            continue
        rng = meta.get("range")
        if rng is None or not _is_concrete(value):
            continue
        lo, hi, lo_open, hi_open = rng
        arr = np.asarray(value, dtype=float)
        bad = ~np.isfinite(arr)
        if lo is not None:
            bad |= (arr <= lo) if lo_open else (arr < lo)
        if hi is not None:
            bad |= (arr >= hi) if hi_open else (arr > hi)
        if np.any(bad):
            shown = float(arr.flat[int(np.argmax(bad.ravel()))]) if arr.ndim else float(arr)
            raise ParameterError(
                f"{cls}.{f.name} = {shown!r} is out of range: expected "
                f"{describe_range(lo, hi, lo_open, hi_open)} {meta.get('unit', '')}".rstrip()
            )
        bounds = PLAUSIBLE.get(f"{cls}.{f.name}")
        if bounds is not None:
            far = (arr < bounds[0]) | (arr > bounds[1])
            if np.any(far):
                shown = float(arr.flat[int(np.argmax(far.ravel()))]) if arr.ndim else float(arr)
                raise ParameterError(
                    f"{cls}.{f.name} = {shown!r} {meta.get('unit', '')} is implausible for a hydraulic rig: expected "
                    f"[{bounds[0]:g}, {bounds[1]:g}] {meta.get('unit', '')} (ehra.params.PLAUSIBLE, docs/model.md)"
                )


def params_dataclass(cls):
    """Decorator: frozen dataclass + validation in ``__post_init__`` + JAX pytree."""
    user_post = getattr(cls, "__post_init__", None)

    def __post_init__(self):
        _validate(self)
        if user_post is not None:
            user_post(self)

    cls.__post_init__ = __post_init__
    cls = dataclass(frozen=True)(cls)
    jax.tree_util.register_dataclass(cls)
    return cls


# ---------------------------------------------------------------------------
# Component parameters
# ---------------------------------------------------------------------------


@params_dataclass
class Actuator:
    """Vane rotary actuator with its lines and the rotating load it carries."""

    displacement: float = param(1.0e-5, "m^3/rad", 0.0, doc="actuator displacement D_a")
    theta_min: float = param(-2.0, "rad", None, 0.0, doc="lower end of the stroke")
    theta_max: float = param(2.0, "rad", 0.0, None, doc="upper end of the stroke")
    volume_1: float = param(1.2e-4, "m^3", 0.0, doc="chamber-1 volume at 0 rad, lines included (V01)")
    volume_2: float = param(1.2e-4, "m^3", 0.0, doc="chamber-2 volume at 0 rad, lines included (V02)")
    internal_leakage: float = param(
        2.0e-13, "m^3/(s Pa)", 0.0, lo_open=False, doc="cross-vane leakage coefficient C_il"
    )
    external_leakage: float = param(
        1.0e-14, "m^3/(s Pa)", 0.0, lo_open=False, doc="external leakage per chamber C_el"
    )
    inertia: float = param(0.10, "kg m^2", 0.0, doc="load + rotor inertia J")
    end_stop_stiffness: float = param(1.0e5, "N m/rad", 0.0, doc="stiffness of the hard end stops")
    end_stop_damping: float = param(200.0, "N m s/rad", 0.0, lo_open=False, doc="damping in contact")

    def __post_init__(self):
        names = ("displacement", "theta_min", "theta_max", "volume_1", "volume_2")
        if all(_is_concrete(getattr(self, n)) for n in names):
            da = np.asarray(self.displacement)
            if np.any(np.asarray(self.volume_1) + da * np.asarray(self.theta_min) <= 0):
                raise ParameterError(
                    f"Actuator.volume_1 = {short(self.volume_1)} m^3 is too small: chamber 1 would vanish "
                    f"at theta_min; expected volume_1 > displacement * |theta_min|"
                )
            if np.any(np.asarray(self.volume_2) - da * np.asarray(self.theta_max) <= 0):
                raise ParameterError(
                    f"Actuator.volume_2 = {short(self.volume_2)} m^3 is too small: chamber 2 would vanish "
                    f"at theta_max; expected volume_2 > displacement * theta_max"
                )


@params_dataclass
class Friction:
    """Smooth Stribeck + Coulomb + viscous friction torque (Armstrong, Canudas de Wit)."""

    viscous: float = param(0.5, "N m s/rad", 0.0, lo_open=False, doc="viscous coefficient B")
    coulomb: float = param(2.0, "N m", 0.0, lo_open=False, doc="Coulomb friction torque T_c")
    breakaway: float = param(3.0, "N m", 0.0, lo_open=False, doc="breakaway (static) torque T_s")
    stribeck_velocity: float = param(0.05, "rad/s", 0.0, doc="Stribeck velocity w_s")
    smoothing_velocity: float = param(
        0.01, "rad/s", 0.0, doc="regularisation velocity of the sign function (tanh(w/w_eps))"
    )


@params_dataclass
class Pump:
    """Bidirectional external gear pump."""

    displacement: float = param(3.2e-7, "m^3/rad", 0.0, doc="pump displacement D_p")
    volumetric_efficiency: float = param(0.92, "-", 0.0, 1.0, hi_open=False, doc="eta_v at the rating point")
    rated_pressure: float = param(1.0e7, "Pa", 0.0, doc="pressure difference of the efficiency rating")
    rated_speed: float = param(157.0, "rad/s", 0.0, doc="shaft speed of the efficiency rating")

    @property
    def leakage_coefficient(self):
        """Pump cross-port leakage C_p = (1 - eta_v) D_p w_rated / dp_rated [m^3/(s Pa)]."""
        return (1.0 - self.volumetric_efficiency) * self.displacement * self.rated_speed / self.rated_pressure


@params_dataclass
class Drive:
    """Servo motor and drive: speed loop as first-order lag with speed and acceleration limits."""

    speed_limit: float = param(314.0, "rad/s", 0.0, doc="motor speed limit")
    time_constant: float = param(3.0e-3, "s", 0.0, doc="speed-loop time constant")
    accel_limit: float = param(2.0e4, "rad/s^2", 0.0, doc="motor acceleration limit")


@params_dataclass
class Fluid:
    """Hydraulic oil (ISO VG 46) with entrained air."""

    density: float = param(870.0, "kg/m^3", 0.0)
    bulk_modulus_liquid: float = param(1.5e9, "Pa", 0.0, doc="bulk modulus of the air-free liquid")
    air_fraction: float = param(0.005, "-", 0.0, 1.0, lo_open=False, doc="entrained air volume fraction at p_atm")
    polytropic_index: float = param(1.4, "-", 0.0)
    atmospheric_pressure: float = param(101325.0, "Pa", 0.0)
    bulk_modulus_design: float | None = param(
        None, "Pa", 0.0,
        doc="effective bulk modulus of the design model (None: from the liquid modulus, the air and "
        "design_pressure, see Rig.design_bulk_modulus)",
    )
    design_pressure: float | None = param(
        None, "Pa", 0.0, lo_open=False,
        doc="gauge pressure at which the design bulk modulus is taken (None: the two chambers at the "
        "holding point, see Rig.design_bulk_modulus)",
    )

    def effective_bulk_modulus(self, p):
        """Effective bulk modulus [Pa] of the oil with entrained air at gauge pressure ``p`` [Pa].

        Air-to-liquid volume ratio ``R = alpha0/(1-alpha0) (p_atm/p_abs)^(1/n)`` and the
        mixture law ``B_e = (1 + R) / (1/B_l + R/(n p_abs))`` (``p_abs`` kept above 1 kPa).
        """
        import jax.numpy as jnp

        p_abs = jnp.maximum(p + self.atmospheric_pressure, 1.0e3)
        # (p_atm / p_abs)^(1/n) as exp(log(.) / n): the same value within 1e-15 relative,
        # half the cost of a general power in the vectorised plant step (docs/performance.md)
        ratio = self.air_fraction / (1.0 - self.air_fraction) * jnp.exp(
            jnp.log(self.atmospheric_pressure / p_abs) * (1.0 / self.polytropic_index)
        )
        return (1.0 + ratio) / (1.0 / self.bulk_modulus_liquid + ratio / (self.polytropic_index * p_abs))


@params_dataclass
class ValveBlock:
    """Charge circuit with anti-cavitation check valves and cross-port relief valves."""

    charge_pressure: float = param(5.0e5, "Pa", 0.0, lo_open=False, doc="accumulator / reservoir pressure")
    check_crack: float = param(3.0e4, "Pa", 0.0, lo_open=False, doc="check-valve cracking pressure drop")
    check_full_open: float = param(1.0e5, "Pa", 0.0, doc="pressure drop at which the check valve is fully open")
    check_area: float | None = param(
        None, "m^2", 0.0,
        doc="check-valve full opening area (None: passes the pump's full flow from the charge pressure, "
        "see Rig.check_valve_area)",
    )
    discharge_coefficient: float = param(0.61, "-", 0.0, 1.0, hi_open=False)
    relief_crack: float = param(21.0e6, "Pa", 0.0, doc="relief-valve cracking pressure difference")
    relief_range: float = param(1.0e6, "Pa", 0.0, doc="pressure regulation range (crack to full flow)")
    relief_rated_flow: float | None = param(
        None, "m^3/s", 0.0,
        doc="relief flow at crack + range (None: 1.2 x the pump's full flow, see Rig.relief_flow_rating)",
    )
    laminar_pressure: float = param(
        1.0e3, "Pa", 0.0, doc="pressure drop below which orifice flow is regularised (laminar)"
    )

    def __post_init__(self):
        if _is_concrete(self.check_full_open) and _is_concrete(self.check_crack):
            if np.any(np.asarray(self.check_full_open) <= np.asarray(self.check_crack)):
                raise ParameterError(
                    f"ValveBlock.check_full_open = {short(self.check_full_open)} must exceed "
                    f"check_crack = {short(self.check_crack)} Pa"
                )


@params_dataclass
class Load:
    """Load-torque generator (nominal value; variations live in the disturbance)."""

    torque: float = param(40.0, "N m", None, None, doc="nominal load torque, positive acts in -theta")


@params_dataclass
class Sensors:
    """Encoder and pressure sensors."""

    encoder_bits: int = static(17, doc="encoder resolution per revolution [bit], 1 to 40", lo=1, hi=40)
    pressure_full_scale: float = param(25.0e6, "Pa", 0.0, doc="pressure sensor range 0 .. full scale")
    pressure_noise: float = param(1.0e-3, "-", 0.0, lo_open=False, doc="noise, 1 sigma, fraction of full scale")
    velocity_filter_hz: float = param(
        200.0, "Hz", 0.0, lo_open=False, doc="first-order filter on the encoder velocity (0 = none)"
    )
    quantise: bool = static(True, doc="apply encoder quantisation")
    speed_source: str = static(
        "encoder", doc="'encoder': filtered difference of the encoder angle; 'true': ideal speed sensor",
        choices=("encoder", "true"),
    )
    noise: bool = static(True, doc="add pressure-sensor noise")

    @property
    def encoder_step(self) -> float:
        """Angle quantum of the encoder [rad]."""
        return 2.0 * np.pi / 2.0**self.encoder_bits


@params_dataclass
class Control:
    """Sample time of the controller and substeps of the plant integrator."""

    sample_time: float = param(1.0e-3, "s", 0.0, doc="controller period, zero-order hold")
    substeps: int = static(10, doc="fixed integrator steps per control period (at least 1)", lo=1)
    method: str = static("rk4", doc="fixed-step integrator", choices=("rk4", "rk2", "euler"))


@params_dataclass
class Effects:
    """Switches of the high-fidelity plant's extra effects (all static)."""

    pump_leakage: bool = static(True)
    external_leakage: bool = static(True)
    entrained_air: bool = static(True)
    check_valves: bool = static(True)
    relief_valves: bool = static(True)
    friction: bool = static(True, doc="Stribeck + Coulomb (viscous friction is always on)")
    drive: bool = static(True, doc="speed-loop lag and speed/acceleration limits")
    end_stops: bool = static(True)

    @classmethod
    def none(cls) -> "Effects":
        """All extra effects off: the high-fidelity plant reduces to the design model."""
        return cls(**{f.name: False for f in dataclasses.fields(cls)})


@params_dataclass
class Rig:
    """The whole rig: every component, the sample time and the effect switches."""

    actuator: Actuator = field(default_factory=Actuator)
    friction: Friction = field(default_factory=Friction)
    pump: Pump = field(default_factory=Pump)
    drive: Drive = field(default_factory=Drive)
    fluid: Fluid = field(default_factory=Fluid)
    valves: ValveBlock = field(default_factory=ValveBlock)
    load: Load = field(default_factory=Load)
    sensors: Sensors = field(default_factory=Sensors)
    control: Control = field(default_factory=Control)
    effects: Effects = field(default_factory=Effects)
    preset: str = static("custom", doc="id of the preset this rig came from")

    def design_bulk_modulus(self):
        """Effective bulk modulus of the design model [Pa].

        ``fluid.bulk_modulus_design`` when given. Otherwise, with ``fluid.design_pressure``
        given, the effective modulus of the oil with its entrained air at that pressure
        (:meth:`Fluid.effective_bulk_modulus`); with neither, the mean of the effective
        moduli of the two chambers at the holding point (low chamber at the charge pressure,
        high chamber higher by ``|T_L| / D_a``), which gives the linearised two-chamber model
        the design model's stiffness ``beta (1/V1 + 1/V2)`` at mid stroke for equal chambers.
        ``ehra-rig-v1``: 0.911 GPa (0.428 and 1.394 GPa).
        """
        fl = self.fluid
        if fl.bulk_modulus_design is not None:
            return fl.bulk_modulus_design
        if fl.design_pressure is not None:
            return fl.effective_bulk_modulus(fl.design_pressure)
        import jax.numpy as jnp

        pc = self.valves.charge_pressure
        dp = jnp.abs(self.load.torque) / self.actuator.displacement
        return 0.5 * (fl.effective_bulk_modulus(pc) + fl.effective_bulk_modulus(pc + dp))

    def pump_full_flow(self):
        """Pump flow at the drive speed limit ``D_p w_max`` [m^3/s] (leakage-free)."""
        return self.pump.displacement * self.drive.speed_limit

    def relief_flow_rating(self):
        """Relief flow at crack + range [m^3/s]: ``valves.relief_rated_flow``, or (None)
        1.2 x :meth:`pump_full_flow` so that one relief valve takes the whole pump flow
        within its regulation range."""
        v = self.valves.relief_rated_flow
        return 1.2 * self.pump_full_flow() if v is None else v

    def check_valve_area(self):
        """Check-valve full opening area [m^2]: ``valves.check_area``, or (None) the area
        that passes :meth:`pump_full_flow` with the charge pressure as the pressure drop,
        ``D_p w_max / (C_d sqrt(2 p_charge / rho))`` (a chamber at 0 Pa gauge is refilled as
        fast as the pump can empty it)."""
        import jax.numpy as jnp

        v = self.valves
        if v.check_area is not None:
            return v.check_area
        return self.pump_full_flow() / (v.discharge_coefficient * jnp.sqrt(2.0 * v.charge_pressure / self.fluid.density))

    def design(self) -> "DesignParams":
        """Nominal parameters of the design model (paper eq. 1-5) derived from this rig."""
        a = self.actuator
        return DesignParams(
            inertia=a.inertia,
            displacement=a.displacement,
            pump_displacement=self.pump.displacement,
            bulk_modulus=self.design_bulk_modulus(),
            volume_1=a.volume_1,
            volume_2=a.volume_2,
            leakage=a.internal_leakage,
            viscous=self.friction.viscous,
            speed_limit=self.drive.speed_limit,
            sample_time=self.control.sample_time,
        )


@params_dataclass
class DesignParams:
    """Nominal design-model parameters, as a controller sees the plant.

    The design model (paper eq. 1-5, in consistent SI units) has the states
    ``x1 = theta [rad]``, ``x2 = omega [rad/s]`` and the scaled pressure difference
    ``x3 = (D_a/J)(P1 - P2) [rad/s^2]``::

        x1' = x2
        x2' = x3 - (B/J) x2 + d,            d = -T_L/J  (lumped disturbance)
        x3' = f(x1) (D_p w - D_a x2 - k_l x3)
        f(x1) = (D_a/J) beta (V01 + V02) / ((V01 + D_a x1)(V02 - D_a x1))
        k_l = C_il J / D_a,   g(x1) = f(x1) D_p
    """

    inertia: float = param(0.1, "kg m^2", 0.0)
    displacement: float = param(1e-5, "m^3/rad", 0.0)
    pump_displacement: float = param(3.2e-7, "m^3/rad", 0.0)
    bulk_modulus: float = param(0.8e9, "Pa", 0.0)
    volume_1: float = param(1.2e-4, "m^3", 0.0)
    volume_2: float = param(1.2e-4, "m^3", 0.0)
    leakage: float = param(2e-13, "m^3/(s Pa)", 0.0, lo_open=False)
    viscous: float = param(0.5, "N m s/rad", 0.0, lo_open=False)
    speed_limit: float = param(314.0, "rad/s", 0.0)
    sample_time: float = param(1e-3, "s", 0.0)

    @property
    def scale(self):
        """D_a/J: converts a pressure difference [Pa] into x3 [rad/s^2]."""
        return self.displacement / self.inertia

    @property
    def k_l(self):
        """Scaled leakage coefficient k_l = C_il J / D_a (so that C_il dp = k_l x3)."""
        return self.leakage * self.inertia / self.displacement

    def f(self, theta):
        """f(x1) of eq. 3 in consistent units [rad/s^2 per m^3/s]; theta is clipped to
        keep both chamber volumes above 5 % of their nominal value."""
        import jax.numpy as jnp

        v1 = jnp.maximum(self.volume_1 + self.displacement * theta, 0.05 * self.volume_1)
        v2 = jnp.maximum(self.volume_2 - self.displacement * theta, 0.05 * self.volume_2)
        return self.scale * self.bulk_modulus * (self.volume_1 + self.volume_2) / (v1 * v2)

    def g(self, theta):
        """g(x1) = f(x1) D_p of eq. 4 [rad/s^2 per rad/s of pump speed... per s]."""
        return self.f(theta) * self.pump_displacement


# ---------------------------------------------------------------------------
# Dict / dotted-path helpers (configuration layer)
# ---------------------------------------------------------------------------


def to_dict(obj) -> dict[str, Any]:
    """Nested plain dict of a params dataclass (floats as Python floats)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, (bool, str, int)) or v is None:
            out[f.name] = v
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            arr = np.asarray(v)
            out[f.name] = float(arr) if arr.ndim == 0 else arr.tolist()
    return out


def _coerce(cls_name: str, f: dataclasses.Field, value, path: str):
    if f.metadata.get("static"):
        default = f.default
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{path} = {short(value)}: expected true or false")
            return value
        if isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{path} = {short(value)}: expected an integer")
            return value
        if isinstance(default, str):
            if not isinstance(value, str):
                raise ConfigError(f"{path} = {short(value)}: expected a string")
            return value
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path} = {short(value)}: expected a number [{f.metadata.get('unit', '')}]")
    return float(value)


def from_dict(cls, data: dict[str, Any], base=None, prefix: str = ""):
    """Build (or update ``base`` of) dataclass ``cls`` from a nested dict.

    Unknown keys raise :class:`ConfigError` naming the key and the known keys.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or cls.__name__}: expected a table, got {short(data)}")
    base = base if base is not None else cls()
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            raise ConfigError(
                f"unknown key {path!r}: expected one of {sorted(fields)}"
            )
        f = fields[key]
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            kwargs[key] = from_dict(type(current), value, current, path)
        else:
            kwargs[key] = _coerce(cls.__name__, f, value, path)
    return dataclasses.replace(base, **kwargs)


def replace_path(obj, path: str, value):
    """Return ``obj`` with the field at dotted ``path`` (e.g. ``"actuator.inertia"``) replaced."""
    head, _, rest = path.partition(".")
    names = {f.name for f in dataclasses.fields(obj)}
    if head not in names:
        raise ConfigError(f"unknown key {path!r} in {type(obj).__name__}: expected one of {sorted(names)}")
    if rest:
        return dataclasses.replace(obj, **{head: replace_path(getattr(obj, head), rest, value)})
    return dataclasses.replace(obj, **{head: value})
