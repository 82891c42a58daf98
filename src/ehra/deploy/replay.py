"""The exported C step replayed against the JAX step of a closed-loop run.

:func:`native_run` runs a :class:`ehra.scenario.Scenario` with ``ehra.simulate`` (the
JAX step, compiled, as ``ehra run`` executes it) and returns, per control step, what
the controller received (measured angle and pressures, the reference and its
derivatives) and what it commanded. :func:`replay` feeds those inputs to a compiled
export (:class:`ehra.deploy.build.CController`) from its ``init`` and returns its
commands: the C controller, in the same closed loop, step by step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..references import evaluate
from ..sensors import sensor_init
from ..sim import simulate
from ..sim.prepare import _period, prepare
from .export import Resolved, resolve_export

__all__ = ["NativeRun", "native_run", "resolve_for", "replay", "command_error"]


class NativeRun(NamedTuple):
    inputs: np.ndarray  # (n, 7): theta, p1, p2, r, r1, r2, r3 as the controller saw them
    u: np.ndarray  # (n,) the JAX command [rad/s]
    theta: np.ndarray  # (n,) true angle [rad]
    theta0_meas: float  # the encoder angle before the first sample (sensor_init)
    u_max: float


@jax.jit
def _refs(reference, t):
    r = jax.vmap(lambda tt: evaluate(reference, tt))(t)
    return jnp.stack([r.r, r.r1, r.r2, r.r3], axis=1)


def resolve_for(scenario) -> Resolved:
    """The export of the scenario's controller, with the params its run uses."""
    pr = prepare(scenario)
    sc = pr.scenario
    return resolve_export(sc.controller, sc.rig, pr.gains, _period(sc.reference))


def native_run(scenario) -> NativeRun:
    """Run ``scenario`` natively (JAX) storing every step's controller inputs and command."""
    pr = prepare(scenario)
    sc = pr.scenario
    res = simulate(scenario.replace(store_every=1))
    s = res.signals
    n = s["u"].shape[0]
    t = np.arange(n) * pr.dt  # the loop's t = k dt
    refs = np.asarray(_refs(sc.reference, jnp.asarray(t)))
    inputs = np.column_stack([s["meas_theta"], s["meas_p1"], s["meas_p2"], refs])
    th0 = float(sensor_init(jnp.asarray(pr.theta0, float), sc.rig).theta_prev)
    return NativeRun(inputs, np.asarray(s["u"]), np.asarray(s["theta"]), th0, float(sc.rig.drive.speed_limit))


def replay(ctrl, run: NativeRun) -> np.ndarray:
    """Commands of the compiled export ``ctrl`` fed the inputs of ``run``."""
    return ctrl.run(run.inputs, run.theta0_meas)


def command_error(u_c, u_ref) -> dict:
    """Worst absolute and relative difference of two command sequences [rad/s]; relative
    to ``|u_ref|`` per step (steps with ``|u_ref| < 1e-9 rad/s`` count absolutely)."""
    u_c, u_ref = np.asarray(u_c, float), np.asarray(u_ref, float)
    d = np.abs(u_c - u_ref)
    rel = d / np.maximum(np.abs(u_ref), 1e-9)
    k = int(np.argmax(rel))
    return {"max_abs": float(d.max()), "max_rel": float(rel.max()), "worst_step": k,
            "max_abs_over_peak": float(d.max() / max(np.abs(u_ref).max(), 1e-300))}
