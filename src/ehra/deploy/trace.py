"""The controller side of ehra's loop as two traced functions (``init``, ``step``).

What runs between the sensors and the drive in :func:`ehra.sim.step.controller_side`,
less the reference evaluation (the reference and its derivatives are inputs) and less
the sensor hardware (encoder quantisation, pressure noise: the inputs are the measured
signals)::

    t      = k dt                                   # the loop's sample time
    obs    = sensors.measure(t, measured, ...)      # encoder speed: difference + low-pass
    u, c   = spec.step(c, obs, ref, cparams)        # the law, its limits, its memory
    k     += 1

Both functions are the project's own (``ehra.sensors.measure`` with the hardware effects
switched off, the registered controller's ``init`` and ``step``), traced with
:func:`jax.make_jaxpr`; nothing of the law is written here. The traced arguments are
the controller state, the inputs and the *parameters*: every numeric leaf of the
controller's params (gains and rig-derived constants as ``make_params`` resolved them)
and of the rig that the step reads (sample time, velocity-filter cut-off). Static
options (the law's variant, the learning memory's length) are fixed at export.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers import get_controller
from ..errors import ConfigError
from ..references import Ref
from ..sensors import measure, sensor_init

__all__ = ["INPUTS", "Inputs", "CtrlState", "Traced", "controller_rig", "trace_controller", "leaf_names"]


class Inputs(NamedTuple):
    """The exported step's inputs (SI units)."""

    theta: float  # measured (encoder) angle [rad]
    p1: float  # measured chamber-1 pressure [Pa]
    p2: float  # measured chamber-2 pressure [Pa]
    r: float  # reference angle [rad]
    r1: float  # reference speed [rad/s]
    r2: float  # reference acceleration [rad/s^2]
    r3: float  # reference jerk [rad/s^3]


#: Input names, units and descriptions (C struct, FMU variables, docs).
INPUTS = (
    ("theta", "rad", "measured (encoder) angle"),
    ("p1", "Pa", "measured chamber-1 pressure"),
    ("p2", "Pa", "measured chamber-2 pressure"),
    ("r", "rad", "reference angle"),
    ("r1", "rad/s", "reference speed"),
    ("r2", "rad/s2", "reference acceleration"),
    ("r3", "rad/s3", "reference jerk"),
)


class CtrlState(NamedTuple):
    """State of the exported controller side."""

    ctrl: Any  # the controller's own state
    sensor: Any  # SensorState (previous angle, filtered speed)
    k: jax.Array  # sample counter (int64)


class Traced(NamedTuple):
    """The traced controller side of one controller on one rig.

    ``init_jaxpr(params..., theta0) -> state leaves``;
    ``step_jaxpr(state leaves..., inputs..., params...) -> (u, state leaves...)``.
    ``params`` are the flattened ``(cparams, rig)`` leaves (``param_names``, ``param_values``),
    ``state_names`` the flattened :class:`CtrlState` leaves.
    """

    name: str
    init_jaxpr: Any
    step_jaxpr: Any
    param_names: tuple
    param_values: tuple
    state_names: tuple
    state_treedef: Any
    n_inputs: int
    dt: float


def controller_rig(rig):
    """``rig`` with the sensor hardware switched off (no quantisation, no noise): the
    controller side receives signals already measured."""
    if rig.sensors.speed_source != "encoder":
        raise ConfigError(
            f"rig.sensors.speed_source = {rig.sensors.speed_source!r}: an exported controller has only the "
            f"encoder angle, expected 'encoder'"
        )
    return dataclasses.replace(rig, sensors=dataclasses.replace(rig.sensors, quantise=False, noise=False))


def _ident(path) -> str:
    parts = []
    for p in path:
        s = getattr(p, "name", None) or getattr(p, "key", None)
        if s is None:
            s = getattr(p, "idx", p)
        parts.append(str(s))
    name = re.sub(r"[^0-9A-Za-z_]", "_", "_".join(parts))
    return name if not name[:1].isdigit() else "_" + name


def leaf_names(tree, prefix: str = "") -> tuple:
    """C identifiers of the leaves of ``tree`` (from their key paths)."""
    return tuple(prefix + _ident(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0])


def make_functions(spec, rig):
    """``(init, step)`` of the controller side as plain JAX functions of pytrees
    (``rig``: :func:`controller_rig`'s, passed to both as ``crig``)."""

    def init(cparams, crig, theta0):
        return CtrlState(spec.init(cparams), sensor_init(jnp.asarray(theta0, float), crig),
                         jnp.asarray(0, dtype=jnp.int64))

    def step(cs: CtrlState, inp: Inputs, cparams, crig):
        t = cs.k * crig.control.sample_time  # as the loop: t = k dt
        true = {"theta": inp.theta, "omega": jnp.asarray(0.0), "p1": inp.p1, "p2": inp.p2}
        obs, sensor = measure(t, true, cs.sensor, jnp.zeros(2), crig)
        u, c = spec.step(cs.ctrl, obs, Ref(inp.r, inp.r1, inp.r2, inp.r3), cparams)
        return jnp.asarray(u, float), CtrlState(c, sensor, cs.k + 1)

    return init, step


def trace_controller(controller, rig, cparams) -> Traced:
    """Trace the controller side of ``controller`` (name or spec) with ``cparams``
    (from its ``make_params``) on ``rig``."""
    spec = get_controller(controller)
    crig = controller_rig(rig)
    init, step = make_functions(spec, crig)
    params = (cparams, crig)
    p_leaves, p_def = jax.tree.flatten(params)
    names = leaf_names(cparams, "") + leaf_names(crig, "rig_")

    def init_flat(*args):
        cp, rg = jax.tree.unflatten(p_def, args[:-1])
        return jax.tree.leaves(init(cp, rg, args[-1]))

    theta0 = jnp.asarray(0.0)
    init_jaxpr = jax.make_jaxpr(init_flat)(*p_leaves, theta0)
    s0 = init(cparams, crig, theta0)
    s_leaves, s_def = jax.tree.flatten(s0)
    inp0 = Inputs(*[jnp.asarray(0.0)] * len(Inputs._fields))
    n_s, n_i = len(s_leaves), len(Inputs._fields)

    def step_flat(*args):
        cs = jax.tree.unflatten(s_def, args[:n_s])
        inp = Inputs(*args[n_s:n_s + n_i])
        cp, rg = jax.tree.unflatten(p_def, args[n_s + n_i:])
        u, new = step(cs, inp, cp, rg)
        new_leaves, new_def = jax.tree.flatten(new)
        if new_def != s_def:
            raise ConfigError(f"controller {spec.name!r}: its step returns a state of another structure than init")
        return [u] + new_leaves

    step_jaxpr = jax.make_jaxpr(step_flat)(*s_leaves, *inp0, *p_leaves)
    state_names = leaf_names(s0, "")
    return Traced(spec.name, init_jaxpr, step_jaxpr, tuple(names), tuple(np.asarray(v) for v in p_leaves),
                  state_names, s_def, n_i, float(rig.control.sample_time))
