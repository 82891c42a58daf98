"""Fuzzy PID (FPID): the PID of :mod:`ehra.controllers.pid` with fuzzy-scheduled gains.

Law at sample k (``e = r - theta_meas``, period ``dt``)::

    de   = (tf de_prev + (e - e_prev)) / (tf + dt)        # filtered error rate [rad/s]
    en   = e / e_scale,   den = de / de_scale             # normalised, clipped to [-1, 1]
    kp   = kp0 + dkp Fp(en, den)                          # F*: compiled fuzzy surfaces
    ki   = ki0 + dki Fi(en, den)                          #     in [-1, 1] (fuzzy.lookup)
    kd   = kd0 + dkd Fd(en, den)
    x3   = (D_a/J)(P1 - P2) measured;  x3_lp += dt/(pf_tau + dt) (x3 - x3_lp)
    v    = kp e + I + ki e dt + kd de - kpf (x3 - x3_lp)  # dynamic pressure feedback
    u    = clip(v, -u_max, u_max)
    I   += ki e dt    unless anti-windup is on and the output is saturated with e
                      driving it further into saturation (conditional integration)

The integrator accumulates ``ki e dt`` (not ``e dt``), so a change of the scheduled
``ki`` does not bump the output. The last term is a deviation from a plain PID: a
high-passed feedback of the measured pressure difference (classic *dynamic pressure
feedback* of hydraulic servos) that damps the lightly damped hydraulic mode (about
115 rad/s, damping ratio 0.033 on the design model, where a plain PID is unstable for
``kp`` above about 240 (rad/s)/rad); the high-pass leaves the static load pressure
alone. ``kpf = 0`` gives the pure fuzzy PID. With ``kpf = dkp = dki = dkd = 0`` the
law is exactly the PID of :mod:`ehra.controllers.pid` with the same ``kp, ki, kd, tf``
(tested). The rule bases (``fuzzy.FPID_KP/KI/KD``) and the tuning of the defaults on
``ehra-rig-v1`` are in ``docs/controllers-fuzzy.md``.

Gains are in pump-speed units: ``kp`` [(rad/s)/rad], ``ki`` [(rad/s)/(rad s)],
``kd`` [(rad/s)/(rad/s)].
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..errors import ParameterError
from ..params import param, params_dataclass, static
from . import fuzzy
from . import design
from .base import ControllerSpec, register


@params_dataclass
class FPIDGains:
    """Base gains, fuzzy correction ranges, normalisation scales and options."""

    # tunable gains for ``ehra tune``: (lo, hi, scale), see ehra.tune.space
    # factors of the rig-resolved value ("relative") for the gains that follow the rig
    TUNABLE = {
        "kp": (0.05, 10.0, "log", "relative"), "ki": (0.01, 10.0, "log", "relative"),
        "kd": (0.003, 10.0, "log", "relative"), "dkp": (0.01, 10.0, "log", "relative"),
        "dki": (0.002, 10.0, "log", "relative"), "dkd": (7.0e-4, 7.0, "log", "relative"),
        "e_scale": (5.0e-3, 0.5, "log"), "de_scale": (0.3, 30.0, "log"), "kpf": (0.04, 12.0, "log", "relative"),
    }

    kp: float | None = param(None, "(rad/s)/rad", 0.0, lo_open=False, doc="base proportional gain kp0")
    ki: float | None = param(None, "(rad/s)/(rad s)", 0.0, lo_open=False, doc="base integral gain ki0")
    kd: float | None = param(None, "(rad/s)/(rad/s)", 0.0, lo_open=False, doc="base derivative gain kd0")
    dkp: float | None = param(None, "(rad/s)/rad", 0.0, lo_open=False, doc="range of the fuzzy kp correction")
    dki: float | None = param(None, "(rad/s)/(rad s)", 0.0, lo_open=False, doc="range of the fuzzy ki correction")
    dkd: float | None = param(None, "(rad/s)/(rad/s)", 0.0, lo_open=False, doc="range of the fuzzy kd correction")
    e_scale: float = param(0.05, "rad", 0.0, doc="error at which the fuzzy input saturates (PB)")
    de_scale: float = param(3.0, "rad/s", 0.0, doc="error rate at which the fuzzy input saturates (PB)")
    tf: float = param(5.0e-3, "s", 0.0, lo_open=False, doc="error-rate filter time constant")
    kpf: float | None = param(
        None, "(rad/s)/(rad/s^2)", 0.0, lo_open=False,
        doc="dynamic pressure feedback gain on the high-passed x3 = (D_a/J)(P1 - P2) (0: pure FPID; None: rig rule)",
    )
    pf_tau: float | None = param(None, "s", 0.0, doc="time constant of the pressure-feedback high-pass (None: 6/w_h)")
    u_max: float = param(0.0, "rad/s", 0.0, lo_open=False, doc="output limit (0: the drive speed limit)")
    anti_windup: bool = static(True)

    def __post_init__(self):
        for base, delta in (("kp", "dkp"), ("ki", "dki"), ("kd", "dkd")):
            b, d = getattr(self, base), getattr(self, delta)
            if _is_number(b) and _is_number(d) and float(d) > float(b):
                # the fuzzy outputs lie in [-1, 1]: dkp <= kp keeps the scheduled gain >= 0
                raise ParameterError(
                    f"FPIDGains.{delta} = {float(d)!r} exceeds {base} = {float(b)!r}: expected "
                    f"{delta} <= {base} so that the scheduled gain stays non-negative"
                )


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


@params_dataclass
class FPIDParams:
    gains: FPIDGains
    dt: float
    u_max: float
    scale: float  # D_a/J [rad/s^2 per Pa]
    s_kp: object  # (n, n) compiled surfaces, see ehra.controllers.fuzzy
    s_ki: object
    s_kd: object


class FPIDState(NamedTuple):
    integ: float  # accumulated ki e dt [rad/s]
    e_prev: float  # previous error [rad]
    de: float  # filtered error rate [rad/s]
    kp: float  # gains used at the last step (diagnostics)
    ki: float
    kd: float
    x3_lp: float  # low-passed measured x3 [rad/s^2] (pressure-feedback high-pass)
    first: bool  # True before the first sample


PF_TAU_PER_WH = 6.0
"""Rule: pressure-feedback high-pass time constant ``pf_tau = 6 / w_h`` (corner a sixth of
the hydraulic mode: the high-pass passes the mode and leaves the static load pressure)."""


def make_params(rig, gains: FPIDGains, period=None) -> FPIDParams:
    """Params for ``rig``: sample time, output limit and the compiled surfaces (81x81).
    Gains left ``None`` follow :func:`ehra.controllers.design.fpid_defaults`."""
    if any(getattr(gains, k) is None for k in ("kp", "ki", "kd", "dkp", "dki", "dkd", "kpf", "pf_tau")):
        pf_tau = gains.pf_tau if gains.pf_tau is not None else PF_TAU_PER_WH / design.rig_numbers(rig)["w_h"]
        vals = design.fpid_defaults(rig, float(pf_tau), float(gains.tf))
        gains = design.fill(gains, {k: vals[k] for k in ("kp", "ki", "kd", "kpf", "pf_tau")})
        sch = design.FPID_SCHEDULE
        gains = design.fill(gains, {"dkp": sch * gains.kp, "dki": sch * gains.ki, "dkd": sch * gains.kd})
    u_max = gains.u_max if float(gains.u_max) > 0 else rig.drive.speed_limit
    return FPIDParams(
        gains=gains,
        dt=rig.control.sample_time,
        u_max=u_max,
        scale=rig.design().scale,
        s_kp=jnp.asarray(fuzzy.surface(fuzzy.FPID_KP)),
        s_ki=jnp.asarray(fuzzy.surface(fuzzy.FPID_KI)),
        s_kd=jnp.asarray(fuzzy.surface(fuzzy.FPID_KD)),
    )


def init(params: FPIDParams) -> FPIDState:
    z = jnp.asarray(0.0)
    g = params.gains
    return FPIDState(integ=z, e_prev=z, de=z, kp=z + g.kp, ki=z + g.ki, kd=z + g.kd, x3_lp=z, first=jnp.asarray(True))


def scheduled_gains(e, de, params: FPIDParams):
    """``(kp, ki, kd)`` scheduled at error ``e`` [rad] and error rate ``de`` [rad/s]."""
    g = params.gains
    en = e / g.e_scale
    den = de / g.de_scale
    kp = g.kp + g.dkp * fuzzy.lookup(params.s_kp, en, den)
    ki = g.ki + g.dki * fuzzy.lookup(params.s_ki, en, den)
    kd = g.kd + g.dkd * fuzzy.lookup(params.s_kd, en, den)
    return kp, ki, kd


def step(state: FPIDState, obs, ref, params: FPIDParams):
    """One control step; see the module docstring for the law.

    Returns
    -------
    u : float
        Pump speed command [rad/s].
    state : FPIDState
    """
    g, dt = params.gains, params.dt
    e = ref.r - obs.theta
    de = (g.tf * state.de + (e - state.e_prev)) / (g.tf + dt)
    kp, ki, kd = scheduled_gains(e, de, params)
    integ = state.integ + ki * e * dt
    x3 = params.scale * (obs.p1 - obs.p2)
    a = dt / (g.pf_tau + dt)
    x3_lp = jnp.where(state.first, x3, state.x3_lp + a * (x3 - state.x3_lp))
    v = kp * e + integ + kd * de - g.kpf * (x3 - x3_lp)
    u = jnp.clip(v, -params.u_max, params.u_max)
    if g.anti_windup:
        winding = (v != u) & (jnp.sign(e) == jnp.sign(v))
        integ = jnp.where(winding, state.integ, integ)
    return u, FPIDState(integ=integ, e_prev=e, de=de, kp=kp, ki=ki, kd=kd, x3_lp=x3_lp, first=jnp.asarray(False))


def diagnostics(state: FPIDState, params: FPIDParams) -> dict:
    return {"integral": state.integ, "kp": state.kp, "ki": state.ki, "kd": state.kd}


SPEC = register(
    ControllerSpec(
        name="fpid",
        gains_cls=FPIDGains,
        make_params=make_params,
        init=init,
        step=step,
        diagnostics=diagnostics,
        description="PID with kp, ki, kd scheduled by 7x7 fuzzy rule bases on (e, de)",
    )
)
