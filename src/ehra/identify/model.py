"""Open-loop replay of a record through ehra's own plant, in shooting segments.

The measured input (pump speed command, or the measured motor speed with the drive
model bypassed) and the load torque are held over each sample (zero-order hold, as in
the closed loop of :mod:`ehra.sim.loop`) and the plant's ``rhs`` is integrated by
:func:`ehra.sim.integrators.integrate` with the rig's ``control.substeps`` and
``control.method``: the same physics and the same integrator as every simulation, no
second copy. At sample ``k`` the plant's ``outputs`` give the simulated signals, then
the state moves from ``t_k`` to ``t_{k+1}`` under ``u_k``.

Unknown parameters enter as a vector ``q``: a log-scaled entry ``q_i = ln(p_i / p_i0)``
for a parameter that must stay positive, a linear ``q_i = (p_i - p_i0) / s_i`` for one
that may be zero or negative (:class:`ParamSpec`).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..params import replace_path
from ..plant.base import PlantInput
from ..sim.integrators import integrate

__all__ = ["ParamSpec", "FitModel", "param_specs", "rig_with", "SIGNALS", "simulate_segments"]

#: Signals a record can be fitted on (units: rad, Pa, Pa, Pa, rad/s).
SIGNALS = ("theta", "dp", "p1", "p2", "motor_speed")
SIGNAL_UNITS = {"theta": "rad", "dp": "Pa", "p1": "Pa", "p2": "Pa", "motor_speed": "rad/s"}


class ParamSpec(NamedTuple):
    """One identified parameter.

    Attributes
    ----------
    name : str
        Dotted rig path, e.g. ``"actuator.inertia"``.
    unit : str
    initial : float
        Start value ``p0`` (from the base rig) [unit].
    log : bool
        Log-scaled (``q = ln(p/p0)``) or linear (``q = (p - p0)/scale``).
    scale : float
        Scale of a linear parameter [unit] (1 for a log one).
    lower, upper : float
        Bounds [unit].
    """

    name: str
    unit: str
    initial: float
    log: bool
    scale: float
    lower: float
    upper: float

    def to_value(self, q):
        return self.initial * jnp.exp(q) if self.log else self.initial + self.scale * q

    def to_q(self, value):
        return float(np.log(value / self.initial)) if self.log else float((value - self.initial) / self.scale)


def _field(rig, path: str):
    obj = rig
    parts = path.split(".")
    for part in parts[:-1]:
        names = {f.name for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else set()
        if part not in names:
            raise ConfigError(f"--params {path!r}: unknown rig component {part!r}: expected a dotted rig path such "
                              "as actuator.inertia (ehra presets --show ID lists them)")
        obj = getattr(obj, part)
    if not dataclasses.is_dataclass(obj):
        raise ConfigError(f"--params {path!r}: expected component.field, e.g. actuator.inertia")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    if parts[-1] not in fields:
        raise ConfigError(f"--params {path!r}: unknown field {parts[-1]!r} of {type(obj).__name__}: expected one of "
                          f"{sorted(fields)}")
    return obj, fields[parts[-1]]


def _derived_initial(rig, path: str):
    """Start value of a field whose preset value is ``None`` (derived by the rig)."""
    derived = {
        "fluid.bulk_modulus_design": rig.design_bulk_modulus,
        "valves.check_area": rig.check_valve_area,
        "valves.relief_rated_flow": rig.relief_flow_rating,
    }
    if path not in derived:
        raise ConfigError(f"--params {path!r}: the base rig has no value for it (None) and ehra derives none")
    return float(derived[path]())


def param_specs(rig, names, bounds=None, default_span: float = 100.0) -> tuple[ParamSpec, ...]:
    """Specifications of the parameters ``names`` (dotted rig paths) with start values
    from ``rig``.

    A parameter whose allowed range starts at 0 (and whose start value is positive) is
    log-scaled with default bounds ``[p0 / default_span, p0 * default_span]`` (clipped to
    the field's range); any other parameter is linear with scale ``max(|p0|, 1)`` and the
    field's range as bounds. ``bounds`` maps a name to ``(lo, hi)`` [unit] overriding
    the defaults.
    """
    bounds = dict(bounds or {})
    if not names:
        raise ConfigError("--params: expected at least one parameter name (e.g. actuator.inertia)")
    if len(set(names)) != len(names):
        raise ConfigError(f"--params {','.join(names)}: a parameter is named twice")
    unknown = set(bounds) - set(names)
    if unknown:
        raise ConfigError(f"--bound for {sorted(unknown)}: not among the identified parameters {list(names)}")
    specs = []
    for name in names:
        obj, f = _field(rig, name)
        if f.metadata.get("static"):
            raise ConfigError(f"--params {name!r} is a switch or size (static), not a physical parameter")
        value = getattr(obj, f.name)
        p0 = _derived_initial(rig, name) if value is None else float(np.asarray(value))
        lo, hi, lo_open, hi_open = f.metadata.get("range", (None, None, True, True))
        unit = f.metadata.get("unit", "")
        if lo == 0.0 and p0 > 0:
            b_lo = max(p0 / default_span, 0.0)
            b_hi = p0 * default_span if hi is None else min(p0 * default_span, hi * (1 - 1e-12) if hi_open else hi)
            spec = ParamSpec(name, unit, p0, True, 1.0, b_lo, b_hi)
        else:
            b_lo = -np.inf if lo is None else lo
            b_hi = np.inf if hi is None else hi
            spec = ParamSpec(name, unit, p0, False, max(abs(p0), 1.0), b_lo, b_hi)
        if name in bounds:
            b_lo, b_hi = (float(v) for v in bounds[name])
            if not (b_lo < b_hi) or (spec.log and b_lo <= 0):
                raise ConfigError(f"--bound {name}={b_lo:g}:{b_hi:g}: expected lo < hi" +
                                  (" and lo > 0 (a positive parameter)" if spec.log else ""))
            if not (b_lo <= p0 <= b_hi):
                raise ConfigError(f"--bound {name}={b_lo:g}:{b_hi:g} excludes the start value {p0:g} {unit}: expected "
                                  "bounds around the base rig's value")
            spec = spec._replace(lower=b_lo, upper=b_hi)
        specs.append(spec)
    return tuple(specs)


def rig_with(rig, specs, q):
    """``rig`` with every parameter of ``specs`` set from the scaled vector ``q``."""
    for i, s in enumerate(specs):
        rig = replace_path(rig, s.name, s.to_value(q[i]))
    return rig


class FitModel(NamedTuple):
    """Static part of a fit (hashable: a compile-time constant)."""

    plant: object  # PlantModel
    specs: tuple
    signals: tuple
    n_x: int
    measured_load: bool = False  # False: the load torque is the rig's load.torque (may be identified)


def _signal(out, name):
    if name == "dp":
        return out["p1"] - out["p2"]
    return out[name]


def simulate_segment(model: FitModel, rig, q, x0, u, tl, dt):
    """Replay one segment.

    Parameters
    ----------
    model : FitModel
    rig : Rig
        The base rig (its identified fields are replaced from ``q``).
    q : array, shape (n_p,)
    x0 : array, shape (n_x,)
        State at the segment's first sample.
    u, tl : array, shape (L,)
        Input [rad/s] and load torque [N m] at the segment's samples (without a
        measured load, ``model.measured_load = False``: added to the rig's
        ``load.torque``, so that an identified load torque acts).
    dt : float
        Sample time [s].

    Returns
    -------
    ys : array, shape (L, n_s)
        Simulated signals at the samples.
    x_end : array, shape (n_x,)
        State one sample after the segment's last one.
    """
    r = rig_with(rig, model.specs, q)
    plant = model.plant
    substeps, method = r.control.substeps, r.control.method

    def step(carry, inp):
        x, u_prev = carry
        uk, tlk = inp
        out = plant.outputs(x, PlantInput(u_prev, tlk, 1.0), r)
        y = jnp.stack([_signal(out, s) for s in model.signals])
        x_new = integrate(plant.rhs, 0.0, x, PlantInput(uk, tlk, 1.0), r, dt, substeps, method)
        return (x_new, uk), y

    if not model.measured_load:
        tl = tl + r.load.torque
    (x_end, _), ys = jax.lax.scan(step, (x0, u[0]), (u, tl))
    return ys, x_end


@partial(jax.jit, static_argnums=0)
def simulate_segments(model: FitModel, rig, q, x0s, u, tl, dt):
    """:func:`simulate_segment` over ``m`` segments at once (vmapped): ``x0s (m, n_x)``,
    ``u, tl (m, L)`` -> ``ys (m, L, n_s)``, ``x_ends (m, n_x)``."""
    return jax.vmap(simulate_segment, in_axes=(None, None, None, 0, 0, 0, None))(model, rig, q, x0s, u, tl, dt)


@partial(jax.jit, static_argnums=0)
def segments_and_jacobian(model: FitModel, rig, q, x0s, u, tl, dt):
    """Values and forward-mode Jacobians (``jax.jvp`` over the unit tangents of ``q``
    and of the segment's initial state, one pass) of every segment.

    Returns
    -------
    ys : (m, L, n_s), x_ends : (m, n_x),
    dys : (m, n_p + n_x, L, n_s), dx_ends : (m, n_p + n_x, n_x)
    """
    n_p = q.shape[0]
    n_x = x0s.shape[1]
    basis = jnp.eye(n_p + n_x)

    def one(x0, uj, tlj):
        f = lambda qq, xx: simulate_segment(model, rig, qq, xx, uj, tlj, dt)  # noqa: E731

        def jvp(v):
            return jax.jvp(f, (q, x0), (v[:n_p], v[n_p:]))

        (ys, xe), (dys, dxe) = jax.vmap(jvp)(basis)
        return ys[0], xe[0], dys, dxe

    return jax.vmap(one)(x0s, u, tl)
