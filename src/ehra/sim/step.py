"""The closed-loop step as a few pure functions, shared by every loop.

:mod:`ehra.sim.loop` (the scan of :func:`ehra.simulate`), :mod:`ehra.gym` (the
Gymnasium environments) and :mod:`ehra.interop.fmu_plant` (a controller against an
FMU) are each a composition of these functions, so the three agree by construction:

* :func:`keys` -- the run's key split into the key of the initial draws and the key
  of the steps; :func:`normals` -- the three standard normals of step ``k``
  (``fold_in(key_steps, k)``: a scenario's noise does not depend on its batch);
* :func:`initial` -- the initial plant state (at rest at ``theta0`` holding the load,
  or ``x0``), band-limited noise state and sensor state;
* :func:`exogenous` -- load torque [N m] and leakage factor [-] at ``t``;
* :func:`controller_side` -- reference at ``t``, measurement of the true outputs,
  controller command;
* :func:`delayed` -- the command out of the transport-delay queue;
* :func:`plant_side` -- the plant integrated over one control period with the
  command and the exogenous inputs held, and the noise filter advanced
  (:func:`noise_step`; the FMU loop advances its FMU instead of the plant).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import disturbances as dist_mod
from ..plant.base import PlantInput
from ..references import evaluate
from ..sensors import measure, sensor_init
from ..integrators import integrate

__all__ = ["Initial", "keys", "normals", "initial", "exogenous", "controller_side", "delayed", "plant_side", "noise_step"]


class Initial(NamedTuple):
    """Initial conditions of a run."""

    x: jax.Array  # plant state (n_x,)
    noise: jax.Array  # band-limited load-noise filter state [N m]
    sensor: object  # SensorState
    key_steps: jax.Array  # key of the per-step normals


def keys(key):
    """``(key_init, key_steps)``: the run's PRNG key split once."""
    return jax.random.split(key)


def normals(key_steps, k, stochastic: bool):
    """The three standard normals of step ``k`` (zeros in a deterministic run):
    two for the pressure sensors, one for the load noise."""
    if stochastic:
        return jax.random.normal(jax.random.fold_in(key_steps, k), (3,))
    return jnp.zeros(3)


def initial(plant, rig, disturbance, key, theta0, x0, stochastic: bool) -> Initial:
    """Initial plant, noise and sensor states of a run."""
    key_init, key_steps = keys(key)
    tl0 = dist_mod.torque(disturbance, 0.0, rig.load.torque, 0.0)
    x = plant.initial_state(rig, theta0, tl0) if x0 is None else jnp.asarray(x0, float)
    noise = (
        dist_mod.noise_initial(jax.random.normal(key_init, ()), disturbance) if stochastic else jnp.asarray(0.0)
    )
    return Initial(x, noise, sensor_init(jnp.asarray(theta0, float), rig), key_steps)


def exogenous(disturbance, rig, t, noise):
    """``(load_torque [N m], leakage_factor [-])`` at ``t`` with noise state ``noise``."""
    return dist_mod.torque(disturbance, t, rig.load.torque, noise), dist_mod.leakage_factor(disturbance, t)


def controller_side(ctrl, c, sensor, t, true, z, reference, cparams, rig):
    """Reference at ``t``, measurement of the true outputs ``true`` (dict of SI values),
    controller command: ``(ref, obs, sensor, u [rad/s], c)``."""
    ref = evaluate(reference, t)
    obs, sensor = measure(t, true, sensor, z[:2], rig)
    u, c = ctrl.step(c, obs, ref, cparams)
    return ref, obs, sensor, jnp.asarray(u, float), c


def delayed(ubuf, u, delay_steps: int):
    """``(u_applied, ubuf)``: the command ``delay_steps`` steps old (``u`` when 0)."""
    if delay_steps > 0:
        return ubuf[0], jnp.concatenate([ubuf[1:], u[None]])
    return u, ubuf


def plant_side(plant, rig, t, x, u_applied, tl, lf, noise, z, disturbance, stochastic: bool, batch: bool = False):
    """The plant integrated from ``t`` over one control period (command, load torque and
    leakage factor held), and the noise filter advanced: ``(x_new, noise)``."""
    dt = rig.control.sample_time
    inp = PlantInput(u_applied, tl, lf)
    x_new = integrate(plant.rhs, t, x, inp, rig, dt, rig.control.substeps, rig.control.method, batch)
    return x_new, noise_step(noise, z, disturbance, dt, stochastic)


def noise_step(noise, z, disturbance, dt, stochastic: bool):
    """The band-limited load-noise filter advanced by one period with normal ``z[2]``."""
    if stochastic:
        return dist_mod.noise_update(noise, z[2], disturbance, dt)
    return noise
