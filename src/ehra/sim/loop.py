"""Sampled-data closed loop: one pure single run, mapped for batches.

At every control step ``k`` (``t_k = k dt``):

1. the reference ``r, r', r'', r'''`` and the exogenous inputs (load torque, leakage
   factor) are evaluated at ``t_k``;
2. the sensors measure the plant state ``x(t_k)``;
3. the controller computes ``u_k`` from the measurement and the reference;
4. the signals at ``t_k`` are recorded and the scores updated;
5. the plant is integrated from ``t_k`` to ``t_{k+1}`` with ``u_{k-d}`` held (``d`` =
   ``delay_steps``, default 0), the load torque and leakage factor held too.

The loop is a ``jax.lax.scan`` over control steps (nested in blocks of ``store_every``
steps so that only every ``store_every``-th sample is stored, while the scores see
every sample). :func:`run` is the single run; :func:`run_batch` is ``jax.vmap`` of it.
Both are compiled once per static configuration (plant, controller, number of steps,
storage, delay, randomness, and the pytree structure of the arguments).

Randomness: one key per scenario (``jax.random.PRNGKey(seed)``); the normals of step
``k`` are drawn from ``fold_in(key, k)``, so a scenario's noise does not depend on the
batch it runs in.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import disturbances as dist_mod
from .. import metrics as met
from ..plant.base import PlantInput
from ..references import evaluate
from ..sensors import measure, sensor_init
from .integrators import integrate

__all__ = ["run", "run_batch", "LoopConfig"]


class LoopConfig(NamedTuple):
    """Static configuration of a compiled loop (hashable)."""

    plant: object
    controller: object
    n_steps: int
    store_every: int = 1
    delay_steps: int = 0
    stochastic: bool = True
    duration: float = 0.0


def _loop(cfg: LoopConfig, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0=None):
    plant, ctrl = cfg.plant, cfg.controller
    dt = rig.control.sample_time
    n_sub = rig.control.substeps
    method = rig.control.method
    u_limit = rig.drive.speed_limit
    r_thresh = 0.01 * ref_peak
    w_start = cfg.duration - met.final_window(cfg.duration)

    key_init, key_steps = jax.random.split(key)
    tl0 = dist_mod.torque(disturbance, 0.0, rig.load.torque, 0.0)
    x0 = plant.initial_state(rig, theta0, tl0) if x0 is None else jnp.asarray(x0, float)
    noise0 = (
        dist_mod.noise_initial(jax.random.normal(key_init, ()), disturbance)
        if cfg.stochastic
        else jnp.asarray(0.0)
    )
    c0 = ctrl.init(cparams)
    s0 = sensor_init(jnp.asarray(theta0, float), rig)
    ubuf0 = jnp.zeros((max(cfg.delay_steps, 1),))
    carry0 = (x0, c0, s0, noise0, ubuf0, jnp.asarray(0.0), jnp.asarray(0.0), met.init(), jnp.asarray(-1), met.health_init())

    def step(carry, k):
        x, c, s, noise, ubuf, u_prev, u_held, ms, bad_k, hs = carry
        t = k * dt
        ref = evaluate(reference, t)
        if cfg.stochastic:
            z = jax.random.normal(jax.random.fold_in(key_steps, k), (3,))
        else:
            z = jnp.zeros(3)
        tl = dist_mod.torque(disturbance, t, rig.load.torque, noise)
        lf = dist_mod.leakage_factor(disturbance, t)
        # the command applied over the last interval (for outputs such as an ideal drive's speed)
        true = plant.outputs(x, PlantInput(u_held, tl, lf), rig)
        obs, s = measure(t, true, s, z[:2], rig)
        u, c = ctrl.step(c, obs, ref, cparams)
        u = jnp.asarray(u, float)
        if cfg.delay_steps > 0:
            u_applied = ubuf[0]
            ubuf = jnp.concatenate([ubuf[1:], u[None]])
        else:
            u_applied = u
        inp = PlantInput(u_applied, tl, lf)
        pump_power = rig.pump.displacement * (true["p1"] - true["p2"]) * true["motor_speed"]
        e = ref.r - true["theta"]
        ms = met.update(
            ms, e, ref.r, u, u - u_prev, jnp.abs(u) >= u_limit * (1 - 1e-12), pump_power, t >= w_start - 1e-9,
            r_thresh, dt,
        )
        hs = met.health_update(hs, t, e, ref.r, ref.r1, true["theta"], u, true["p1"], true["p2"], rig, cfg.duration)
        record = {
            "t": t,
            "ref": ref.r,
            "ref_d": ref.r1,
            "theta": true["theta"],
            "omega": true["omega"],
            "p1": true["p1"],
            "p2": true["p2"],
            "motor_speed": true["motor_speed"],
            "u": u,
            "load_torque": tl,
            "leakage_factor": lf,
            "meas_theta": obs.theta,
            "meas_omega": obs.omega,
            "meas_p1": obs.p1,
            "meas_p2": obs.p2,
        }
        for name, val in ctrl.diagnostics(c, cparams).items():
            record[f"ctrl_{name}"] = jnp.asarray(val, float)
        x_new = integrate(plant.rhs, t, x, inp, rig, dt, n_sub, method)
        if cfg.stochastic:
            noise = dist_mod.noise_update(noise, z[2], disturbance, dt)
        finite = jnp.all(jnp.isfinite(x_new)) & jnp.isfinite(u)
        bad_k = jnp.where((bad_k < 0) & ~finite, k, bad_k)
        return (x_new, c, s, noise, ubuf, u, u_applied, ms, bad_k, hs), record

    n_blocks = cfg.n_steps // cfg.store_every
    if cfg.store_every == 1:
        carry, rec = jax.lax.scan(step, carry0, jnp.arange(cfg.n_steps))
    else:

        def block(carry, b):
            ks = b * cfg.store_every + jnp.arange(cfg.store_every)
            carry, recs = jax.lax.scan(step, carry, ks)
            return carry, jax.tree.map(lambda a: a[0], recs)

        carry, rec = jax.lax.scan(block, carry0, jnp.arange(n_blocks))
    x_f, c_f, *_rest, ms, bad_k, hs = carry
    return {
        "signals": rec, "metrics": met.finalize(ms), "final_state": x_f, "first_bad_step": bad_k,
        "health": met.health_finalize(hs, rig),
    }


@partial(jax.jit, static_argnums=0)
def run(cfg: LoopConfig, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0=None):
    """One closed-loop run (jit-compiled per static ``cfg``).

    Parameters
    ----------
    cfg : LoopConfig
    rig : Rig
    cparams : controller params pytree
    reference : reference pytree (``ehra.references``)
    disturbance : Disturbance
    key : PRNG key, shape (2,) uint32
    theta0 : float
        Initial angle [rad].
    ref_peak : float
        Peak |r| over the run [rad] (for the ARE exclusion threshold).
    x0 : array, shape (n_x,), optional
        Initial plant state (default: the plant's ``initial_state`` at ``theta0``, at
        rest, pressures holding the load).

    Returns
    -------
    dict
        ``signals`` (dict of arrays (n_store,)), ``metrics`` (dict of scalars),
        ``final_state`` (n_x,), ``first_bad_step`` (-1 if every state stayed finite),
        ``health`` (the verdict's streaming figures, :func:`ehra.metrics.health_finalize`).
    """
    return _loop(cfg, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0)


@partial(jax.jit, static_argnums=0)
def run_batch(cfg: LoopConfig, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0=None):
    """:func:`run` vmapped over a leading batch axis of every argument after ``cfg``."""
    return jax.vmap(partial(_loop, cfg))(rig, cparams, reference, disturbance, key, theta0, ref_peak, x0)
