"""PIDFF: the practitioner's PID -- PID plus reference-speed and leakage feed-forward.

Law at sample k (``e = r - theta_meas``, period ``dt``; the PID part is exactly
:mod:`ehra.controllers.pid`, same state, filter and anti-windup)::

    v_pid = kp e + ki integ + D                              (see pid.py)
    u_v   = kff (D_a/D_p) (r' + t_ff r'')                    # flow the reference speed needs,
                                                             # led by the drive lag + delay t_ff
    dp_r  = (J r'' + B r' + T_L) / D_a                       # pressure the reference needs
    u_l   = kleak (C_il + C_p) dp_r / D_p                    # flow lost to leakage at dp_r
    u     = clip(v_pid + u_v + u_l, -u_max, u_max)

``T_L`` is the rig's nominal load torque, ``C_il`` the cross-vane and ``C_p`` the pump's
cross-port leakage coefficient (from the volumetric efficiency), ``J, B, D_a, D_p`` the
design parameters. Both feed-forward terms depend on the reference only, so they leave the
feedback loop -- and its margins -- exactly those of the PID; the loop now corrects only
what the model does not predict (the way hydraulic servo loops are built in industry).
The feedback gains follow the rig by the PID's rule (``kp, ki, kd = None``:
:func:`ehra.controllers.design.pid_defaults`); the lead ``t_ff = None`` follows
:func:`ehra.controllers.design.pidff_lead`: the drive time constant plus the loop delay
(the speed command reaches the pump a first-order lag ``tau_d`` and ``1.5 dt`` late; the
lead cancels that lag to first order in frequency). With ``kff = kleak = 0`` it is the PID.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..params import param, params_dataclass, static
from . import design
from . import pid as pid_mod
from .base import ControllerSpec, register

__all__ = ["PIDFFGains", "PIDFFParams", "make_params", "init", "step"]


@params_dataclass
class PIDFFGains:
    """PID gains (pump-speed units, rig rule when ``None``) and the feed-forward weights."""

    # tunable gains for ``ehra tune``: the PID part over the PID's own ranges (an equal
    # search space: the fallback's x0.1-10 kept ki below 330, where the PID's tuning went
    # to 6e4), and the feed-forward weights
    TUNABLE = {
        "kp": (0.1, 50.0, "log", "relative"), "ki": (0.03, 3000.0, "log", "relative"),
        "kd": (0.0, 2.0, "linear"), "tf": (2.0e-4, 2.0e-2, "log"),
        "kff": (0.1, 10.0, "log"), "kleak": (0.1, 10.0, "log"),
    }

    kp: float | None = param(None, "(rad/s)/rad", 0.0, lo_open=False, doc="None: the rig rule (design.pid_defaults)")
    ki: float | None = param(None, "(rad/s)/(rad s)", 0.0, lo_open=False, doc="None: the rig rule")
    kd: float | None = param(None, "(rad/s)/(rad/s)", 0.0, lo_open=False, doc="None: the rig rule (0)")
    tf: float = param(2.0e-3, "s", 0.0, lo_open=False, doc="derivative filter time constant")
    kff: float = param(1.0, "-", 0.0, lo_open=False, doc="weight of the speed feed-forward (D_a/D_p) r'")
    kleak: float = param(1.0, "-", 0.0, lo_open=False, doc="weight of the leakage feed-forward")
    t_ff: float | None = param(None, "s", 0.0, lo_open=False,
                               doc="lead of the speed feed-forward (None: drive lag + loop delay, design.pidff_lead)")
    u_max: float = param(0.0, "rad/s", 0.0, lo_open=False, doc="output limit (0: the drive speed limit)")
    anti_windup: bool = static(True)


@params_dataclass
class PIDFFParams:
    pid: pid_mod.PIDParams
    gains: PIDFFGains
    ratio: float  # D_a / D_p [-]
    inertia: float  # J [kg m^2]
    viscous: float  # B [N m s/rad]
    load: float  # nominal T_L [N m]
    displacement: float  # D_a [m^3/rad]
    leak_per_dp: float  # (C_il + C_p) / D_p [(rad/s)/Pa]


class PIDFFState(NamedTuple):
    pid: pid_mod.PIDState
    u_ff: float  # feed-forward of the last sample [rad/s] (diagnostics)


def make_params(rig, gains: PIDFFGains, period=None) -> PIDFFParams:
    """Params for ``rig``; the PID gains left ``None`` follow the PID's rig rule."""
    if gains.kp is None or gains.ki is None or gains.kd is None:
        gains = design.fill(gains, design.pid_defaults(rig))
    if gains.t_ff is None:
        gains = design.fill(gains, {"t_ff": design.pidff_lead(rig)})
    u_max = gains.u_max if float(gains.u_max) > 0 else rig.drive.speed_limit
    pg = pid_mod.PIDGains(kp=gains.kp, ki=gains.ki, kd=gains.kd, tf=gains.tf, u_max=gains.u_max,
                          anti_windup=gains.anti_windup)
    d = rig.design()
    return PIDFFParams(
        pid=pid_mod.PIDParams(gains=pg, dt=rig.control.sample_time, u_max=u_max),
        gains=gains,
        ratio=d.displacement / d.pump_displacement,
        inertia=d.inertia,
        viscous=d.viscous,
        load=rig.load.torque,
        displacement=d.displacement,
        leak_per_dp=(rig.actuator.internal_leakage + rig.pump.leakage_coefficient) / d.pump_displacement,
    )


def init(params: PIDFFParams) -> PIDFFState:
    return PIDFFState(pid=pid_mod.init(params.pid), u_ff=jnp.asarray(0.0))


def feedforward(ref, params: PIDFFParams):
    """Feed-forward command [rad/s] of the reference ``ref`` (speed + leakage)."""
    g = params.gains
    dp_r = (params.inertia * ref.r2 + params.viscous * ref.r1 + params.load) / params.displacement
    return g.kff * params.ratio * (ref.r1 + g.t_ff * ref.r2) + g.kleak * params.leak_per_dp * dp_r


def step(state: PIDFFState, obs, ref, params: PIDFFParams):
    """One control step (module docstring). Returns the pump-speed command [rad/s] and the state."""
    p = params.pid
    g = p.gains
    e = ref.r - obs.theta
    ff = feedforward(ref, params)
    integ = state.pid.integ + e * p.dt
    d = (g.tf * state.pid.d + g.kd * (e - state.pid.e_prev)) / (g.tf + p.dt)
    v = g.kp * e + g.ki * integ + d + ff
    u = jnp.clip(v, -p.u_max, p.u_max)
    if g.anti_windup:
        winding = (v != u) & (jnp.sign(e) == jnp.sign(v))
        integ = jnp.where(winding, state.pid.integ, integ)
    return u, PIDFFState(pid=pid_mod.PIDState(integ=integ, e_prev=e, d=d), u_ff=ff)


def diagnostics(state: PIDFFState, params: PIDFFParams) -> dict:
    return {"integral": state.pid.integ, "u_ff": state.u_ff}


SPEC = register(
    ControllerSpec(
        name="pidff",
        gains_cls=PIDFFGains,
        make_params=make_params,
        init=init,
        step=step,
        diagnostics=diagnostics,
        description="PID + reference-speed feed-forward (D_a/D_p) r' + leakage feed-forward",
    )
)
