"""Fuzzy sliding-mode control (FSMC) of the relative-degree-3 design model.

Design model (``ehra.params.DesignParams``; ``x1 = theta``, ``x2 = omega``,
``x3 = (D_a/J)(P1 - P2)``)::

    x2' = x3 - b x2 + d,           b = B/J,  d = -T_L/J  (unknown)
    x3' = f(x1) (D_p u - D_a x2 - k_l x3)

The input appears in ``x3'``, i.e. in the third derivative of the tracking error
``e = r - x1``. The error derivatives are estimated from the measurements (``x2``: the
encoder speed; ``x3``: the two pressure sensors through a first-order filter ``x3_tf``)
and a load-disturbance estimate ``d_hat``::

    e1 = r' - x2,     e2 = r'' - x3 + b x2 - d_hat        (= e'' when d_hat = d)

``d_hat`` comes from a first-order disturbance observer that needs no derivative of the
measured speed: ``d_hat = q + l_d x2``, ``q' = -l_d (x3 - b x2 + d_hat)``, so that
``d_hat' = l_d (d - d_hat)``; at the first sample the rig is taken at rest
(``d_hat = -(x3 - b x2)``).

Sliding variable (``integral=True``, the default: an *integral* sliding surface)::

    s = e2 + 3 lam e1 + 3 lam^2 e + lam^3 z,      z' = e

On ``s = 0`` the integral of the error obeys ``(p + lam)^3 z = 0`` up to the residual
estimation error of ``e2``; a constant residual (leakage, friction, pump slip that the
design model lacks) is absorbed by ``z`` with zero steady error. Without the integral
(``integral=False``) ``s = e2 + 2 lam e1 + lam^2 e``. ``z`` is initialised at the first
sample so that ``s(0) = 0`` (no reaching phase).

Control: ``s' = -eta s - K sw(s)`` on the design model (``d`` taken constant and equal
to ``d_hat``) gives::

    u = [ f(x1)(D_a x2 + k_l x3) + r''' + b (x3 - b x2 + d_hat) + T
          + eta s + K sw(s) ] / g(x1),        g = f D_p,   u clipped to +-u_max
    T = 3 lam e2 + 3 lam^2 e1 + lam^3 e       (integral surface)
    T = 2 lam e2 + lam^2 e1                   (integral=False)

with the switching function ``sw`` chosen by ``switching``:

* ``"sign"``: ``sign(s)`` (the plain sliding mode);
* ``"sat"``: ``clip(s/phi, -1, 1)`` (boundary layer of width ``phi``);
* ``"fuzzy"`` (default): ``F(s/phi, s_dot/phi_d)``, the compiled 7x7 rule base
  ``fuzzy.FSMC_SWITCH`` on the sliding variable and its (filtered) rate: zero on the
  surface, growing with the distance from it and the speed of leaving it, saturating at
  ``+-0.889`` (the centroid of the outer label); the effective gain shrinks near ``s = 0``.

Anti-windup: ``z`` is frozen while the command is saturated in the direction of ``e``.
Derivation, gains and the tuning on ``ehra-rig-v1``: ``docs/controllers-fuzzy.md``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..params import param, params_dataclass, static
from . import design, fuzzy
from .base import ControllerSpec, register

SWITCHING = ("fuzzy", "sign", "sat")


@params_dataclass
class FSMCGains:
    """Surface, reaching law, switching term and filters."""

    # tunable gains for ``ehra tune``: (lo, hi, scale), see ehra.tune.space
    # factors of the rig-resolved value ("relative"): these gains follow the rig
    TUNABLE = {
        "lam": (0.125, 5.0, "log", "relative"), "eta": (0.01, 10.0, "log", "relative"),
        "k_sw": (0.005, 10.0, "log", "relative"), "phi": (0.08, 10.0, "log", "relative"),
        "sd_tf": (0.1, 10.0, "log", "relative"), "l_d": (0.067, 6.7, "log", "relative"),
        "x3_tf": (0.1, 10.0, "log", "relative"),
    }

    lam: float | None = param(None, "1/s", 0.0, doc="surface pole: error dynamics (p + lam)^3 on s = 0")
    eta: float | None = param(None, "1/s", 0.0, lo_open=False, doc="linear reaching gain: s' = -eta s - K sw")
    k_sw: float | None = param(None, "rad/s^3", 0.0, lo_open=False, doc="switching gain K")
    phi: float | None = param(None, "rad/s^2", 0.0, doc="s at which the fuzzy / sat switching saturates")
    phi_d: float | None = param(None, "rad/s^3", 0.0, doc="s_dot at which the fuzzy input saturates")
    sd_tf: float | None = param(None, "s", 0.0, lo_open=False, doc="filter time constant of s_dot")
    l_d: float | None = param(
        None, "1/s", 0.0, lo_open=False, doc="bandwidth of the load-disturbance observer (0: d_hat = 0)"
    )
    x3_tf: float | None = param(None, "s", 0.0, lo_open=False, doc="filter time constant of the measured x3")
    u_max: float = param(0.0, "rad/s", 0.0, lo_open=False, doc="output limit (0: the drive speed limit)")
    switching: str = static("fuzzy", doc="switching function", choices=SWITCHING)
    integral: bool = static(True, doc="integral sliding surface (rejects a constant load)")


@params_dataclass
class FSMCParams:
    gains: FSMCGains
    model: object  # DesignParams
    dt: float
    u_max: float
    s_sw: object  # (n, n) compiled fuzzy switching surface


class FSMCState(NamedTuple):
    z: float  # integral of e [rad s]
    x3: float  # filtered measured x3 [rad/s^2]
    s_prev: float  # previous s [rad/s^2]
    sd: float  # filtered s rate [rad/s^3]
    s: float  # s at the last step (diagnostics)
    q: float  # disturbance-observer state, d_hat = q + l_d omega [rad/s^2]
    d_hat: float  # disturbance estimate at the last step [rad/s^2]
    first: bool  # True before the first sample


def make_params(rig, gains: FSMCGains, period=None) -> FSMCParams:
    """Params for ``rig``: its design model, sample time, limit and the fuzzy surface; gains
    left ``None`` follow :func:`ehra.controllers.design.fsmc_defaults`."""
    names = ("lam", "eta", "l_d", "phi", "k_sw", "phi_d", "sd_tf", "x3_tf")
    if any(getattr(gains, k) is None for k in names):
        gains = design.fill(gains, design.fsmc_defaults(rig))
    u_max = gains.u_max if float(gains.u_max) > 0 else rig.drive.speed_limit
    return FSMCParams(
        gains=gains,
        model=rig.design(),
        dt=rig.control.sample_time,
        u_max=u_max,
        s_sw=jnp.asarray(fuzzy.surface(fuzzy.FSMC_SWITCH)),
    )


def init(params: FSMCParams) -> FSMCState:
    z = jnp.asarray(0.0)
    return FSMCState(z=z, x3=z, s_prev=z, sd=z, s=z, q=z, d_hat=z, first=jnp.asarray(True))


def switch(s, sd, params: FSMCParams):
    """Switching function ``sw(s)`` of the selected kind (dimensionless, in [-1, 1])."""
    g = params.gains
    if g.switching == "sign":
        return jnp.sign(s)
    if g.switching == "sat":
        return jnp.clip(s / g.phi, -1.0, 1.0)
    return fuzzy.lookup(params.s_sw, s / g.phi, sd / g.phi_d)


def step(state: FSMCState, obs, ref, params: FSMCParams):
    """One control step; see the module docstring for the law.

    Returns
    -------
    u : float
        Pump speed command [rad/s].
    state : FSMCState
    """
    g, m, dt = params.gains, params.model, params.dt
    lam = g.lam
    b = m.viscous / m.inertia
    x1, x2 = obs.theta, obs.omega
    x3_meas = m.scale * (obs.p1 - obs.p2)
    a3 = dt / (g.x3_tf + dt)
    x3 = jnp.where(state.first, x3_meas, state.x3 + a3 * (x3_meas - state.x3))

    # disturbance observer without a derivative of the measured speed:
    #   d_hat = q + l_d x2,  q' = -l_d (x3 - b x2 + d_hat)   =>   d_hat' = l_d (d - d_hat)
    # (explicit Euler at the sample rate). First sample: the rig is taken at rest,
    # d_hat = -(x3 - b x2), i.e. the measured pressure holds the load.
    ld = g.l_d
    q = jnp.where(state.first, -(x3 - b * x2) - ld * x2, state.q - dt * ld * (x3 - b * x2 + state.d_hat))
    d_hat = jnp.where(ld > 0, q + ld * x2, 0.0)

    e = ref.r - x1
    e1 = ref.r1 - x2
    e2 = ref.r2 - x3 + b * x2 - d_hat
    if g.integral:
        s_noz = e2 + 3.0 * lam * e1 + 3.0 * lam**2 * e
        z = jnp.where(state.first, -s_noz / lam**3, state.z + e * dt)
        s = s_noz + lam**3 * z
        tail = 3.0 * lam * e2 + 3.0 * lam**2 * e1 + lam**3 * e
    else:
        z = state.z
        s = e2 + 2.0 * lam * e1 + lam**2 * e
        tail = 2.0 * lam * e2 + lam**2 * e1
    sd_raw = jnp.where(state.first, 0.0, (s - state.s_prev) / dt)
    sd = (g.sd_tf * state.sd + dt * sd_raw) / (g.sd_tf + dt)

    f = m.f(x1)
    num = f * (m.displacement * x2 + m.k_l * x3) + ref.r3 + b * (x3 - b * x2 + d_hat) + tail
    num = num + g.eta * s + g.k_sw * switch(s, sd, params)
    v = num / (f * m.pump_displacement)
    u = jnp.clip(v, -params.u_max, params.u_max)
    if g.integral:
        winding = (v != u) & (jnp.sign(e) == jnp.sign(v)) & ~state.first
        z = jnp.where(winding, state.z, z)
    new = FSMCState(z=z, x3=x3, s_prev=s, sd=sd, s=s, q=q, d_hat=d_hat, first=jnp.asarray(False))
    return u, new


def diagnostics(state: FSMCState, params: FSMCParams) -> dict:
    return {"s": state.s, "s_dot": state.sd, "x3": state.x3, "d_hat": state.d_hat}


SPEC = register(
    ControllerSpec(
        name="fsmc",
        gains_cls=FSMCGains,
        make_params=make_params,
        init=init,
        step=step,
        diagnostics=diagnostics,
        description="integral sliding mode on the 3rd-order error with a fuzzy switching term",
    )
)
