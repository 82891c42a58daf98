"""Discrete PID on the angle error, the paper's baseline.

Law at sample k (``e = r - theta_meas``, period ``dt``)::

    P = kp e
    D = (tf D + kd (e - e_prev)) / (tf + dt)          # filtered derivative, tf >= 0
    v = P + ki * integ + D
    u = clip(v, -u_max, u_max)
    integ += e dt    unless anti-windup is on and the output is saturated with e
                     driving it further into saturation (conditional integration)

With ``tf = 0`` and ``anti_windup = False`` this is exactly the PID of benchmark P0
(``integ`` is updated before it is used, as there).

Gains are in pump-speed units: ``kp`` [(rad/s)/rad], ``ki`` [(rad/s)/(rad s)],
``kd`` [(rad/s)/(rad/s)]. Their defaults (``None``) follow the rig by the rule of
:func:`ehra.controllers.design.pid_defaults` (``docs/controllers.md``, "Design rules").
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..params import param, params_dataclass, static
from . import design
from .base import ControllerSpec, register


@params_dataclass
class PIDGains:
    """PID gains and options (pump-speed units, see module docstring)."""

    # tunable gains for ``ehra tune``: (lo, hi, scale), see ehra.tune.space
    # factors of the rig-resolved value ("relative") for the gains that follow the rig
    TUNABLE = {
        "kp": (0.1, 50.0, "log", "relative"), "ki": (0.03, 3000.0, "log", "relative"),
        "kd": (0.0, 2.0, "linear"), "tf": (2.0e-4, 2.0e-2, "log"),  # the rule gives kd = 0
    }

    kp: float | None = param(None, "(rad/s)/rad", 0.0, lo_open=False, doc="None: the rig rule (design.pid_defaults)")
    ki: float | None = param(None, "(rad/s)/(rad s)", 0.0, lo_open=False, doc="None: the rig rule")
    kd: float | None = param(None, "(rad/s)/(rad/s)", 0.0, lo_open=False, doc="None: the rig rule (0)")
    tf: float = param(2.0e-3, "s", 0.0, lo_open=False, doc="derivative filter time constant")
    u_max: float = param(0.0, "rad/s", 0.0, lo_open=False, doc="output limit (0: the drive speed limit)")
    anti_windup: bool = static(True)


@params_dataclass
class PIDParams:
    gains: PIDGains
    dt: float
    u_max: float


class PIDState(NamedTuple):
    integ: float
    e_prev: float
    d: float


def make_params(rig, gains: PIDGains, period=None) -> PIDParams:
    """Params for ``rig``; gains left ``None`` follow :func:`ehra.controllers.design.pid_defaults`."""
    if gains.kp is None or gains.ki is None or gains.kd is None:
        gains = design.fill(gains, design.pid_defaults(rig))
    u_max = gains.u_max if float(gains.u_max) > 0 else rig.drive.speed_limit
    return PIDParams(gains=gains, dt=rig.control.sample_time, u_max=u_max)


def init(params: PIDParams) -> PIDState:
    z = jnp.asarray(0.0)
    return PIDState(integ=z, e_prev=z, d=z)


def step(state: PIDState, obs, ref, params: PIDParams):
    g, dt = params.gains, params.dt
    e = ref.r - obs.theta
    integ = state.integ + e * dt
    d = (g.tf * state.d + g.kd * (e - state.e_prev)) / (g.tf + dt)
    v = g.kp * e + g.ki * integ + d
    u = jnp.clip(v, -params.u_max, params.u_max)
    if g.anti_windup:
        winding = (v != u) & (jnp.sign(e) == jnp.sign(v))
        integ = jnp.where(winding, state.integ, integ)
    return u, PIDState(integ=integ, e_prev=e, d=d)


def diagnostics(state: PIDState, params: PIDParams) -> dict:
    return {"integral": state.integ}


SPEC = register(
    ControllerSpec(
        name="pid",
        gains_cls=PIDGains,
        make_params=make_params,
        init=init,
        step=step,
        diagnostics=diagnostics,
        description="discrete PID with filtered derivative, saturation and anti-windup",
    )
)
