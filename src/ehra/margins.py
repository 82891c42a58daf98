"""Stability margins of the linearised sampled loop, via python-control.

The loop is broken at the pump-speed command. One control period of the open loop is
the map ``(X_k, u_k) -> (X_{k+1}, v_k)`` with ``X = (plant state, sensor state,
controller state, delay line)``: the sensors measure the plant (no noise, no
quantisation), the controller's own ``step`` computes its output ``v_k`` at the constant
reference ``r = theta0``, and the plant integrates ``u_k`` over the period with the
loop's own integrator (:func:`ehra.sim.integrators.integrate`, the rig's substeps and
method). Its Jacobians at the operating point (``jax.jacfwd`` of the *same* pure
functions the simulation runs: no hand-written linear model) give a discrete state space
``G(z): u -> v``; the loop transfer is ``L(z) = -G(z)`` (negative feedback closes it with
``u = v``), and :func:`control.stability_margins` gives the gain, phase and delay margins.

The operating point: at rest at ``theta0`` holding the rig's nominal load, the pump
replacing the cross-vane leakage flow; the controller state is taken after
``warmup_steps`` samples of the measurement held at that point (integrators, filters and
observers settle; PID and PIDFF are affine, so their linearisation does not depend on it).

Plants (``plant``):

* ``"design"``: the design model (paper eq. 1-5) with the rig's design parameters;
* ``"design+drive"`` (default): the design model with the drive's first-order speed
  lag (the high-fidelity plant with every other effect off, which equals the design
  model, tested): what a real servo drive adds to every loop;
* ``"design+pump-leak+drive"``, ``"design+pump-leak"``: the same with (and without) the
  drive lag, plus the pump's cross-port leakage (``Effects.pump_leakage``, linear in the
  pressure difference): the plant the PID-type design rules are shaped on
  (:mod:`ehra.controllers.design`);

Controllers with a learning memory linearise with learning off (no periodic reference).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import control
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import get_controller, make_gains
from .disturbances import Disturbance
from .errors import ConfigError
from .params import Effects, Rig
from .plant import get_plant
from .references import Sine
from .scenario import resolve_rig
from .sensors import sensor_init
from .sim import step as S

__all__ = ["loop_system", "margins", "PLANTS", "N_FREQ", "NEUTRAL_TOL"]

N_FREQ = 6000
"""Points of the log frequency grid (1e-3 rad/s .. Nyquist) the margins are read on."""

NEUTRAL_TOL = 1e-9
"""Closed-loop poles up to ``1 + NEUTRAL_TOL`` count as stable: modes no controller sees
(a learning memory that is off, the pressure-sum mode of the two-chamber plant without
external leakage) sit exactly on the unit circle."""

PLANTS = ("design+drive", "design", "design+pump-leak+drive", "design+pump-leak")


def _plant_rig(rig: Rig, plant: str):
    if plant not in PLANTS:
        raise ConfigError(f"plant = {plant!r}: expected one of {list(PLANTS)}")
    sensors = dataclasses.replace(rig.sensors, quantise=False, noise=False)
    rig = dataclasses.replace(rig, sensors=sensors)
    if plant == "design":
        return get_plant("design"), rig
    effects = Effects.none()
    if plant != "design+pump-leak":
        effects = dataclasses.replace(effects, drive=True)
    if "pump-leak" in plant:
        effects = dataclasses.replace(effects, pump_leakage=True)
    return get_plant("hifi"), dataclasses.replace(rig, effects=effects)


def _is_float(leaf) -> bool:
    return jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating)


def loop_system(rig=None, controller="pid", gains=None, *, plant: str = "design+drive", theta0: float = 0.0,
                delay_steps: int = 0, warmup_steps: int = 500) -> dict:
    """The linearised sampled open loop, broken at the command.

    Parameters
    ----------
    rig : Rig or str, optional
        Rig or preset (default ``ehra-rig-v1``).
    controller : str
        Registered controller name.
    gains : dict or gains dataclass, optional
        Overrides of the controller's defaults (rig-derived where documented).
    plant : {'design+drive', 'design', 'design+pump-leak+drive', 'design+pump-leak'}
    theta0 : float
        Operating angle [rad].
    delay_steps : int
        Extra transport delay of the command [control steps], as in ``simulate``.
    warmup_steps : int
        Samples of the held measurement before linearising the controller.

    Returns
    -------
    dict
        ``G`` (:class:`control.StateSpace`, discrete, ``dt`` = the sample time; input the
        applied command [rad/s], output the controller's command [rad/s]), ``L = -G``,
        ``A_cl`` (closed-loop state matrix), ``u0`` (operating command [rad/s]).
    """
    rig = resolve_rig(rig)
    spec = get_controller(controller)
    model, prig = _plant_rig(rig, plant)
    g = gains if (gains is not None and not isinstance(gains, dict)) else make_gains(spec, gains)
    cparams = spec.make_params(rig, g, None)
    dt = float(rig.control.sample_time)
    tl = float(rig.load.torque)
    d = rig.design()
    leak = float(rig.actuator.internal_leakage)
    if model.name == "hifi" and prig.effects.pump_leakage:
        leak += float(rig.pump.leakage_coefficient)
    u0 = leak * (tl / float(d.displacement)) / float(d.pump_displacement)
    x0 = model.initial_state(prig, theta0, tl)
    if model.name == "hifi":
        x0 = x0.at[4].set(u0)
    reference = Sine(amplitude=0.0, offset=float(theta0))  # the constant reference r = theta0
    nominal = Disturbance()  # the rig's nominal load, leakage factor 1
    s0 = sensor_init(jnp.asarray(float(theta0)), prig)
    zeros3 = jnp.zeros(3)

    @jax.jit
    def warm(c):
        _, _, _, ref, obs, _ = S.sense(model.outputs, prig, reference, nominal, 0.0, x0, s0, 0.0, u0, zeros3)

        def body(c, _):
            _, c = spec.step(c, obs, ref, cparams)
            return c, None

        c, _ = jax.lax.scan(body, c, None, length=warmup_steps)
        return c

    c_eq = warm(spec.init(cparams))
    leaves, treedef = jax.tree.flatten(c_eq)
    fidx = [i for i, lf in enumerate(leaves) if _is_float(lf)]
    shapes = [jnp.shape(leaves[i]) for i in fidx]
    sizes = [int(np.prod(sh)) for sh in shapes]
    nx, ns, nd = int(x0.shape[0]), 2, max(int(delay_steps), 0)

    def unpack(vec):
        x = vec[:nx]
        s = type(s0)(vec[nx], vec[nx + 1])
        off = nx + ns
        new = list(leaves)
        for i, sh, n in zip(fidx, shapes, sizes):
            new[i] = vec[off:off + n].reshape(sh)
            off += n
        buf = vec[off:off + nd]
        return x, s, jax.tree.unflatten(treedef, new), buf

    def pack(x, s, c, buf):
        cl = jax.tree.leaves(c)
        parts = [x, jnp.stack([s.theta_prev, s.omega_filt])] + [jnp.ravel(cl[i]) for i in fidx] + [buf]
        return jnp.concatenate([jnp.ravel(jnp.asarray(p, float)) for p in parts])

    def open_loop(vec, u_in):
        """One control period of the simulation (:func:`ehra.sim.step.period`), the loop
        broken at the command: the controller's output ``v`` goes out, ``u_in`` into the
        delay queue in its place."""
        x, s, c, buf = unpack(vec)

        def act(obs, ref, c):
            v, c_new = spec.step(c, obs, ref, cparams)
            return u_in, (c_new, jnp.asarray(v, float))

        p = S.period(model, prig, reference, nominal, 0, zeros3, x, s, 0.0, buf, u0, act, c, delay_steps=nd,
                     stochastic=False)
        c_new, v = p.act_state
        return pack(p.x, p.sensor, c_new, p.ubuf), v

    vec0 = pack(x0, s0, c_eq, jnp.full(nd, u0))
    u_in0 = jnp.asarray(u0)
    jac = jax.jit(jax.jacfwd(open_loop, argnums=(0, 1)))
    (ax, bx), (cx, dx) = jac(vec0, u_in0)
    a = np.asarray(ax)
    b = np.asarray(bx).reshape(-1, 1)
    c = np.asarray(cx).reshape(1, -1)
    dd = np.asarray(dx).reshape(1, 1)
    G = control.ss(a, b, c, dd, dt)
    a_cl = a + b @ np.linalg.solve(np.eye(1) - dd, c)
    return {"G": G, "L": -G, "A_cl": a_cl, "u0": u0, "dt": dt}


def margins(rig=None, controller="pid", gains=None, *, plant: str = "design+drive", theta0: float = 0.0,
            delay_steps: int = 0) -> dict[str, Any]:
    """Gain, phase and delay margins of the linearised sampled loop (:func:`loop_system`).

    Returns
    -------
    dict
        ``gm_db`` gain margin [dB] (``inf`` if the phase never crosses -180 deg; negative:
        the loop is unstable), ``pm_deg`` phase margin [deg], ``dm_s`` delay margin
        ``pm / w_c`` [s], ``w_gc`` gain-crossover and ``w_pc`` phase-crossover frequency
        [rad/s] (read on a grid of :data:`N_FREQ` points), ``max_pole`` the largest
        closed-loop pole magnitude ``|z|``, ``stable`` (``max_pole <= 1 +``
        :data:`NEUTRAL_TOL`), and the operating point.
    """
    sysd = loop_system(rig, controller, gains, plant=plant, theta0=theta0, delay_steps=delay_steps)
    L = sysd["L"]
    # frequency response on a grid up to Nyquist (the state-space resolvent, exact even with the
    # neutral modes that the controller never sees; a polynomial transfer function is not)
    dt = sysd["dt"]
    omega = np.logspace(-3, np.log10(np.pi / dt) - 1e-9, N_FREQ)
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(control.frd(L, omega))
    max_pole = float(np.max(np.abs(np.linalg.eigvals(sysd["A_cl"]))))
    gm_db = float(20.0 * np.log10(gm)) if np.isfinite(gm) and gm > 0 else float("inf")
    pm = float(pm)
    wgc = float(wgc)
    dm = float(np.deg2rad(pm) / wgc) if np.isfinite(pm) and wgc > 0 else float("inf")
    return {
        "controller": get_controller(controller).name,
        "plant": plant,
        "theta0": float(theta0),
        "delay_steps": int(delay_steps),
        "gm_db": gm_db,
        "pm_deg": pm,
        "dm_s": dm,
        "w_gc": wgc,
        "w_pc": float(wpc),
        "max_pole": max_pole,
        "stable": bool(max_pole < 1.0 + NEUTRAL_TOL),
        "u0": sysd["u0"],
    }
