"""One control period in its one order, shared by every loop.

:func:`period` owns the order of a control period, ``sense -> act -> delay -> advance
-> score``; every closed loop of ehra is a composition of it:

* :mod:`ehra.sim.loop` (the scan of :func:`ehra.simulate`): the controller acts, the
  plant's ``rhs`` advances, the streaming scores score;
* :mod:`ehra.gym` (the Gymnasium environments): the agent acts (its command for the
  period), the plant advances, the verdict's health figures score;
* :mod:`ehra.interop.fmu_plant` (a controller against an FMU): the FMU's outputs are
  sensed, the controller acts, the FMU advances (``advance=False`` here; the host then
  writes the delayed command ``u_applied`` to the FMU and steps it);
* :mod:`ehra.margins`: the open loop broken at the command, linearised by
  ``jax.jacfwd`` over :func:`period`.

A field of the run (the transport delay ``delay_steps``, the noise) is therefore
honoured by every loop or by none. The pieces:

* :func:`keys` -- the run's key split into the key of the initial draws and the key
  of the steps; :func:`normals` -- the three standard normals of step ``k``
  (``fold_in(key_steps, k)``: a scenario's noise does not depend on its batch);
* :func:`initial` -- the initial plant state (at rest at ``theta0`` holding the load,
  or ``x0``), band-limited noise state and sensor state;
* :func:`exogenous` -- load torque [N m] and leakage factor [-] at ``t``;
* :func:`sense` -- exogenous inputs, the plant's true outputs, the reference and the
  measurement at ``t``;
* :func:`delayed` -- the command out of the transport-delay queue;
* :func:`advance` -- the plant integrated over one control period with the command and
  the exogenous inputs held; :func:`noise_step` -- the noise filter advanced.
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

__all__ = [
    "Initial", "Sample", "Period", "keys", "normals", "initial", "exogenous", "sense", "period", "delayed",
    "advance", "noise_step", "delay_buffer",
]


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
    """Initial plant, noise and sensor states of a run (``x`` is None for ``plant=None``)."""
    key_init, key_steps = keys(key)
    tl0 = dist_mod.torque(disturbance, 0.0, rig.load.torque, 0.0)
    if x0 is not None:
        x = jnp.asarray(x0, float)
    else:  # no plant of ehra's (an FMU's own initial state): no state
        x = None if plant is None else plant.initial_state(rig, theta0, tl0)
    noise = (
        dist_mod.noise_initial(jax.random.normal(key_init, ()), disturbance) if stochastic else jnp.asarray(0.0)
    )
    return Initial(x, noise, sensor_init(jnp.asarray(theta0, float), rig), key_steps)


def exogenous(disturbance, rig, t, noise):
    """``(load_torque [N m], leakage_factor [-])`` at ``t`` with noise state ``noise``."""
    return dist_mod.torque(disturbance, t, rig.load.torque, noise), dist_mod.leakage_factor(disturbance, t)


class Sample(NamedTuple):
    """What one control period sensed and did: the record of step ``k``."""

    t: jax.Array  # time t_k [s]
    load_torque: jax.Array  # [N m]
    leakage_factor: jax.Array  # [-]
    true: dict  # the plant's true outputs at t_k (SI)
    ref: object  # Ref: reference and derivatives at t_k
    obs: object  # Obs: the measurement at t_k
    u: jax.Array  # the command computed at t_k [rad/s]
    u_applied: jax.Array  # the command out of the delay queue, held over [t_k, t_k+1) [rad/s]


class Period(NamedTuple):
    """What :func:`period` returns: the states after the period and its :class:`Sample`."""

    x: object  # plant state at t_k+1 (the state passed in with advance=False)
    sensor: object  # SensorState after the measurement at t_k
    noise: jax.Array  # noise filter state at t_k+1
    ubuf: jax.Array  # delay queue
    act_state: object  # the actor's state after acting (a controller's state)
    scores: object  # the score's state after scoring (None without a score)
    sample: Sample


def sense(outputs, rig, reference, disturbance, t, x, sensor, noise, u_held, z):
    """Exogenous inputs, true outputs, reference and measurement at ``t``:
    ``(load_torque, leakage_factor, true, ref, obs, sensor)``.

    ``outputs(x, PlantInput, rig) -> dict`` is the plant's ``outputs`` (``u_held``: the
    command applied over the last interval, for outputs such as an ideal drive's speed)."""
    tl, lf = exogenous(disturbance, rig, t, noise)
    true = outputs(x, PlantInput(u_held, tl, lf), rig)
    ref = evaluate(reference, t)
    obs, sensor = measure(t, true, sensor, z[:2], rig)
    return tl, lf, true, ref, obs, sensor


def period(plant, rig, reference, disturbance, k, z, x, sensor, noise, ubuf, u_held, act, act_state, *,
           delay_steps: int, stochastic: bool, score=None, scores=None, outputs=None, advance_plant: bool = True,
           batch: bool = False) -> Period:
    """One control period from ``t_k = k dt``: sense -> act -> delay -> advance -> score.

    Parameters
    ----------
    plant : PlantModel
        Its ``outputs`` are sensed (unless ``outputs`` is given) and its ``rhs`` advanced.
    k, z : step index and its three normals (:func:`normals`).
    x, sensor, noise, ubuf, u_held : the states at ``t_k`` (``x`` a tuple of components
        in a batch); ``ubuf`` the delay queue (:func:`delay_buffer`), ``u_held`` the
        command applied over the last interval.
    act : ``act(obs, ref, act_state) -> (u [rad/s], act_state)``
        The controller's ``step`` with its parameters, or an agent's given command.
    delay_steps : int
        Extra transport delay of the command [control steps].
    score : ``score(sample, scores) -> scores``, optional
        Streaming scores of the sample (the loop's metrics, the verdict's health figures).
    outputs : ``outputs(x, PlantInput, rig) -> dict``, optional
        True outputs other than ``plant.outputs`` (an FMU's read values).
    advance_plant : bool
        ``False``: the plant is advanced by the caller with ``u_applied`` (an FMU); the
        noise filter is advanced here either way.
    """
    dt = rig.control.sample_time
    t = k * dt
    xs = jnp.stack(x) if isinstance(x, tuple) else x
    tl, lf, true, ref, obs, sensor = sense(outputs or plant.outputs, rig, reference, disturbance, t, xs, sensor,
                                           noise, u_held, z)
    u, act_state = act(obs, ref, act_state)
    u = jnp.asarray(u, float)
    u_applied, ubuf = delayed(ubuf, u, delay_steps)
    sample = Sample(t, tl, lf, true, ref, obs, u, u_applied)
    x_new = advance(plant, rig, t, x, u_applied, tl, lf, batch) if advance_plant else x
    noise = noise_step(noise, z, disturbance, dt, stochastic)
    if score is not None:
        scores = score(sample, scores)
    return Period(x_new, sensor, noise, ubuf, act_state, scores, sample)


def delay_buffer(delay_steps: int, u0=0.0):
    """The initial delay queue: ``max(delay_steps, 1)`` commands ``u0`` (the queue of a
    run without delay is one unused entry, so that every loop carries the same shapes)."""
    return jnp.full((max(int(delay_steps), 1),), u0, dtype=float)


def delayed(ubuf, u, delay_steps: int):
    """``(u_applied, ubuf)``: the command ``delay_steps`` steps old (``u`` when 0)."""
    if delay_steps > 0:
        return ubuf[0], jnp.concatenate([ubuf[1:], u[None]])
    return u, ubuf


def advance(plant, rig, t, x, u_applied, tl, lf, batch: bool = False):
    """The plant integrated from ``t`` over one control period (command, load torque and
    leakage factor held)."""
    inp = PlantInput(u_applied, tl, lf)
    return integrate(plant.rhs, t, x, inp, rig, rig.control.sample_time, rig.control.substeps, rig.control.method,
                     batch)


def noise_step(noise, z, disturbance, dt, stochastic: bool):
    """The band-limited load-noise filter advanced by one period with normal ``z[2]``."""
    if stochastic:
        return dist_mod.noise_update(noise, z[2], disturbance, dt)
    return noise
