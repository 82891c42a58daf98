"""Iterative backstepping: IBSC and IBSOC (the paper's proposal), one implementation.

Design model (``ehra.params.DesignParams``; ``b = B/J``, ``f = f(x1)``)::

    x1' = x2,   x2' = x3 - b x2 + d,   x3' = f (D_p u - D_a x2 - k_l x3)

Law (complete third step; derivation and deviations from the paper in
``docs/controllers-backstepping.md``)::

    z1 = x1 - r,                 alpha2 = r' - k1 z1
    z2 = x2 - alpha2,            alpha3 = -z1 - k2 z2 + b x2 - d_hat + r'' - k1 (x2 - r')
    z3 = x3 - alpha3
    u_fb = [ -z2 - k3 z3 + alpha3_dot + f (D_a x2 + k_l_hat x3) ] / (f D_p)
    u    = clip(u_fb + u_ff, -u_max, u_max)

``alpha3_dot`` is the exact time derivative of ``alpha3(x1, x2, d_hat, r, r', r'')``
along the model, computed by forward-mode differentiation (``jax.jvp``) with the
tangents ``x1' = x2``, ``x2' = x3 - b x2 + d_hat``, ``d_hat' = 0`` (its model-based
value, see the docs), ``r^(i)' = r^(i+1)`` (``ref.r3`` exact). No finite differences.

Adaptation (IBSOC): ``k_l_hat = eta k_l_nom``, ``eta' = -gamma_a (f k_l_nom x3) z3``,
explicit Euler at the sample time followed by projection (clipping) onto
``[eta_min, eta_max]``; a non-finite update keeps the previous value.

Learning: :mod:`ehra.controllers.ilc` (``ilc = "robust" | "paper" | "off"``).

Two registered specs share every function:

* ``ibsc``: measured states (``x2`` encoder speed, ``x3 = (D_a/J)(p1 - p2)`` from the
  noisy sensors), no disturbance observer (``d_hat = 0``), no adaptation, learning on.
* ``ibsoc``: extended-state observer (:mod:`ehra.controllers.observers`) for
  ``theta, omega, x3, d`` from the encoder angle, the command and (``use_pressure``)
  the pressures, projection adaptation of ``k_l``, learning on.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..params import DesignParams, param, params_dataclass, static
from . import design as design_rules
from . import ilc as ilc_mod
from . import observers as obs_mod
from .base import ControllerSpec, register

__all__ = ["IBSOCGains", "IBSCGains", "BSParams", "BSState", "make_params", "init", "step", "diagnostics", "alpha3"]


@params_dataclass
class IBSOCGains:
    """Gains and options of the iterative backstepping controllers (IBSOC defaults).

    The paper's ranges: feedback gains 5-100, observer gain 10-100, learning rate
    0.3-0.8 (see ``docs/controllers-backstepping.md`` for the values chosen). The rates left
    ``None`` (``k1, k2, k3, l, omega_o, h_p``) follow the rig:
    :func:`ehra.controllers.design.backstepping_defaults` (100, 100, 100, 100, 700, 200 on
    ``ehra-rig-v1``).
    """

    # tunable gains for ``ehra tune``: (lo, hi, scale), see ehra.tune.space (ilc_cutoff_hz is
    # not tuned: it sets the length of the Q-filter kernel, a static size)
    TUNABLE = {
        "k1": (0.05, 5.0, "log", "relative"), "k2": (0.05, 5.0, "log", "relative"),
        "k3": (0.05, 5.0, "log", "relative"), "l": (0.1, 10.0, "log", "relative"),
        "omega_o": (0.14, 4.3, "log", "relative"), "h_p": (0.1, 10.0, "log", "relative"),
        "gamma_a": (1.0e-6, 1.0e-2, "log"), "ilc_rate": (0.02, 1.0, "linear"),
    }

    k1: float | None = param(None, "1/s", 0.0, doc="position-error gain (paper 5..100)")
    k2: float | None = param(None, "1/s", 0.0, doc="speed-error gain (paper 5..100, > 1/2)")
    k3: float | None = param(None, "1/s", 0.0, doc="pressure-error gain (paper 5..100)")
    l: float | None = param(None, "1/s", 0.0, doc="disturbance-observer gain / ESO disturbance pole (paper 10..100)")
    omega_o: float | None = param(None, "rad/s", 0.0, doc="ESO state poles")
    h_p: float | None = param(None, "1/s", 0.0, doc="ESO pressure-innovation rate (use_pressure)")
    gamma_a: float = param(1.0e-4, "s^5/rad^2", 0.0, lo_open=False, doc="adaptation gain of eta = k_l_hat/k_l_nom")
    eta_min: float = param(0.2, "-", 0.0, doc="lower projection bound of k_l_hat / k_l_nom")
    eta_max: float = param(5.0, "-", 1.0, lo_open=False, doc="upper projection bound of k_l_hat / k_l_nom")
    ilc_rate: float = param(0.3, "-", 0.0, doc="robust ILC learning rate (fraction of the DC inverse; paper 0.3..0.8)")
    ilc_gamma: float = param(0.5, "-", 0.0, 1.0, hi_open=False, doc="paper eq. 43 Gamma in (0, 1]")
    ilc_cutoff_hz: float = param(30.0, "Hz", 0.0, doc="zero-phase Q-filter cut-off")
    ilc_advance: float = param(0.0, "s", 0.0, lo_open=False, doc="time advance (0: 2/min(k1, k2, k3))")
    u_max: float = param(0.0, "rad/s", 0.0, lo_open=False, doc="command limit (0: the drive speed limit)")
    state_source: str = static("observer", doc="'observer' (ESO) or 'measured'", choices=("observer", "measured"))
    use_pressure: bool = static(True, doc="ESO uses the measured pressures for x3")
    dob: bool = static(True, doc="compensate the estimated disturbance d (measured mode: the step-2 DOB; observer mode: the ESO's d)")
    adapt: bool = static(True, doc="projection adaptation of k_l")
    ilc: str = static("robust", doc="learning law", choices=ilc_mod.MODES)
    include_pump_leakage: bool = static(True, doc="nominal k_l includes the pump's cross-port leakage")


@params_dataclass
class IBSCGains(IBSOCGains):
    """IBSC: the same law with measured states, no observer, no adaptation."""

    # tunable gains for ``ehra tune`` (no observer, no adaptation: omega_o, h_p, gamma_a unused)
    TUNABLE = {
        "k1": (0.05, 5.0, "log", "relative"), "k2": (0.05, 5.0, "log", "relative"),
        "k3": (0.05, 5.0, "log", "relative"), "l": (0.1, 10.0, "log", "relative"),
        "ilc_rate": (0.02, 1.0, "linear"),
    }

    state_source: str = static("measured", doc="'observer' (ESO) or 'measured'", choices=("observer", "measured"))
    dob: bool = static(True, doc="step-2 disturbance observer (eq. 19-29) on the measured states")
    adapt: bool = static(False, doc="projection adaptation of k_l")


@params_dataclass
class BSParams:
    """Everything the step needs: gains, nominal model and precomputed arrays."""

    gains: IBSOCGains
    design: DesignParams
    dt: float
    u_max: float
    kl_nom: float
    eso_gain: jax.Array
    ilc_gain: float
    q_taps: jax.Array
    ilc_delay: jax.Array
    ilc_period: jax.Array  # samples per iteration n (data: members of a batch may differ), <= ilc_n
    ilc_active: jax.Array  # learning on (data: a non-periodic member of a learning batch learns nothing)
    learn: bool = static(False, doc="learning compiled in (a periodic reference, or a learning batch)")
    ilc_n: int = static(2, doc="learning memory length [samples], at least the period's")
    ilc_m: int = static(0, doc="half-width of the Q-filter kernel [samples] (zero-padded to a batch's largest)")


class BSState(NamedTuple):
    """Controller state (all explicit)."""

    eso: obs_mod.EsoState
    p: jax.Array  # DOB auxiliary state (measured mode)
    eta: jax.Array  # k_l_hat / k_l_nom
    ilc: ilc_mod.IlcState
    started: jax.Array
    diag: dict


def dc_gain(k1, k2, k3, g0):
    """DC gain from a constant ``u_ff`` [rad/s] to theta [rad] of the nominal error
    dynamics ``z1' = z2 - k1 z1, z2' = z3 - z1 - k2 z2, z3' = -z2 - k3 z3 + g0 u_ff``:
    ``g0 / (k1 + k3 (1 + k1 k2))`` with ``g0 = f(0) D_p`` [1/s^2]."""
    return g0 / (k1 + k3 * (1.0 + k1 * k2))


def make_params(rig, gains: IBSOCGains, period=None, memory=None) -> BSParams:
    """Controller parameters for ``rig``.

    Parameters
    ----------
    rig : Rig
    gains : IBSOCGains or IBSCGains
    period : float or None
        Reference period [s]; ``None`` switches learning off. Must be a multiple of
        the sample time.
    memory : int or ilc.Memory, optional
        Learning memory length [samples] (static), at least ``period / dt``: members
        of one batch with different periods share it (:func:`ehra.simulate_batch`
        passes an :class:`ehra.controllers.ilc.Memory`: the longest period's length
        and every member's period). The period's sample count is then data, the Q
        kernel is zero-padded to the largest half-width over the batch's periods
        (and the memory length's), and a member with ``period=None`` compiles the
        learning in but learns nothing (its feed-forward stays zero). Default: the
        period's own length.
    """
    if any(getattr(gains, k) is None for k in ("k1", "k2", "k3", "l", "omega_o", "h_p")):
        gains = design_rules.fill(gains, design_rules.backstepping_defaults(rig))
    design = rig.design()
    dt = rig.control.sample_time
    u_max = gains.u_max if float(gains.u_max) > 0 else rig.drive.speed_limit
    kl_nom = design.k_l
    if gains.include_pump_leakage:
        kl_nom = kl_nom + rig.pump.leakage_coefficient * design.inertia / design.displacement
    if float(gains.eta_max) <= float(gains.eta_min):
        raise ConfigError(f"gains.eta_max = {gains.eta_max!r}: expected more than eta_min = {gains.eta_min!r}")
    rates = (gains.l, gains.omega_o, gains.omega_o) + (() if gains.use_pressure else (gains.omega_o,))
    a_c = obs_mod.linear_model(design, kl_nom, gains.use_pressure)
    eso_gain = obs_mod.observer_gain(a_c, rates, dt)
    batch_periods: tuple = ()
    if isinstance(memory, ilc_mod.Memory):
        memory, batch_periods = memory.samples, tuple(p for p in memory.periods if p is not None)
    if memory is not None and (isinstance(memory, bool) or not isinstance(memory, (int, np.integer)) or memory < 2):
        raise ConfigError(f"memory = {memory!r}: expected an integer number of samples, at least 2")
    active = period is not None and gains.ilc != "off"  # this member learns
    learn = gains.ilc != "off" and (period is not None or memory is not None)  # learning compiled in
    if period is not None:
        nf = float(period) / float(dt)
        n = int(round(nf))
        if n < 2 or abs(nf - n) > 1e-6 * nf:
            if active:
                raise ConfigError(
                    f"reference period {period!r} s: expected a multiple of the sample time {float(dt)!r} s"
                )
            n = 2
    if not active:
        n = 2 if memory is None else int(memory)
    size = n if memory is None else int(memory)
    if size < n:
        raise ConfigError(
            f"memory = {memory!r} samples: expected at least the reference period's {n} samples "
            f"({period!r} s at {float(dt)!r} s)"
        )
    g0 = design.f(0.0) * design.pump_displacement
    ilc_gain = gains.ilc_rate / dc_gain(gains.k1, gains.k2, gains.k3, g0)
    adv = float(gains.ilc_advance) if float(gains.ilc_advance) > 0 else 2.0 / min(float(gains.k1), float(gains.k2), float(gains.k3))
    delay = int(round(adv / float(dt)))
    if learn and gains.ilc == "robust":
        q_taps = ilc_mod.q_kernel(n, dt, gains.ilc_cutoff_hz) if active else np.zeros(1)
        m_half = (q_taps.shape[0] - 1) // 2
        if memory is not None:  # one ring width for every member of the batch: the widest kernel's
            widths = [ilc_mod.q_halfwidth(n_p, dt, gains.ilc_cutoff_hz)
                      for n_p in {size} | {int(round(float(p) / float(dt))) for p in batch_periods}]
            m_pad = max([m_half] + widths)
            q_taps, m_half = ilc_mod.pad_taps(q_taps, m_pad), m_pad
        if active and delay + m_half >= n:
            raise ConfigError(
                f"gains.ilc_advance = {gains.ilc_advance!r} ({delay} samples) with a Q kernel of half-width "
                f"{m_half} samples (ilc_cutoff_hz = {gains.ilc_cutoff_hz!r}"
                + ("; the widest kernel of the batch's periods" if memory is not None else "")
                + f"): expected advance + half-width below the period, {n} samples"
            )
    else:
        q_taps, m_half = np.ones(1), 0
    return BSParams(
        gains=gains,
        design=design,
        dt=dt,
        u_max=u_max,
        kl_nom=kl_nom,
        eso_gain=eso_gain,
        ilc_gain=ilc_gain,
        q_taps=jnp.asarray(q_taps),
        ilc_delay=jnp.asarray(delay, dtype=jnp.int32),
        ilc_period=jnp.asarray(n, dtype=jnp.int32),
        ilc_active=jnp.asarray(active),
        learn=learn,
        ilc_n=size,
        ilc_m=m_half,
    )


_DIAG_KEYS = ("theta_hat", "omega_hat", "a34_hat", "d_hat", "kl_hat", "u_ff", "u_fb", "z1", "z2", "z3")


def init(params: BSParams) -> BSState:
    """State before the first sample."""
    z = jnp.asarray(0.0)
    return BSState(
        eso=obs_mod.eso_init(),
        p=z,
        eta=jnp.asarray(1.0),
        ilc=ilc_mod.ilc_init(params.ilc_n, params.ilc_m),
        started=jnp.asarray(False),
        diag={k: z for k in _DIAG_KEYS},
    )


def alpha3(x1, x2, d_hat, r, r1, r2, k1, k2, b):
    """Virtual control of the third step ``alpha3`` [rad/s^2] (see module docstring)."""
    z1 = x1 - r
    z2 = x2 - (r1 - k1 * z1)
    return -z1 - k2 * z2 + b * x2 - d_hat + r2 - k1 * (x2 - r1)


def step(state: BSState, obs, ref, params: BSParams):
    """One control sample.

    Parameters
    ----------
    state : BSState
    obs : Obs
        Measured ``theta`` [rad], ``omega`` [rad/s], ``p1, p2`` [Pa].
    ref : Ref
        ``r, r1, r2, r3`` [rad, rad/s, rad/s^2, rad/s^3].
    params : BSParams

    Returns
    -------
    (float, BSState)
        Pump-speed command [rad/s] and the new state.
    """
    g, dp, dt = params.gains, params.design, params.dt
    b = dp.viscous / dp.inertia
    x3_m = dp.scale * (obs.p1 - obs.p2)
    kl_hat = state.eta * params.kl_nom

    if g.state_source == "observer":
        xh = obs_mod.eso_step(state.eso, obs.theta, x3_m, dp, kl_hat, params.eso_gain, g.h_p, dt, g.use_pressure)
        x1, x2, x3 = xh[0], xh[1], xh[2]
        # the ESO always estimates d (its model needs it); ``dob`` says whether the law
        # compensates it (dob=False: d_hat = 0 in the law, as in measured mode)
        d_hat = xh[3] if g.dob else jnp.zeros_like(xh[3])
        p = state.p
    else:
        xh = None
        x1, x2, x3 = obs.theta, obs.omega, x3_m
        if g.dob:
            p0 = obs_mod.dob_init(b * x2 - x3, x2, g.l)  # at rest: d = b x2 - x3
            p = jnp.where(state.started, state.p, p0)
            d_hat = obs_mod.dob_estimate(p, x2, g.l)
        else:
            p = state.p
            d_hat = jnp.asarray(0.0)

    # --- backstepping, third step with the analytic derivative of alpha3
    f = dp.f(x1)
    x2_dot = x3 - b * x2 + d_hat
    a3, a3_dot = jax.jvp(
        lambda y1, y2, dh, r0, r1, r2: alpha3(y1, y2, dh, r0, r1, r2, g.k1, g.k2, b),
        (x1, x2, d_hat, ref.r, ref.r1, ref.r2),
        (x2, x2_dot, jnp.zeros_like(d_hat), ref.r1, ref.r2, ref.r3),
    )
    z1 = x1 - ref.r
    z2 = x2 - (ref.r1 - g.k1 * z1)
    z3 = x3 - a3
    u_fb = (-z2 - g.k3 * z3 + a3_dot + f * (dp.displacement * x2 + kl_hat * x3)) / (f * dp.pump_displacement)

    # --- learning feed-forward
    # the sample index from the loop's time t = k dt (unbatched in a vmapped batch)
    k_ilc = jnp.round(obs.t / params.dt).astype(jnp.int32)
    u_ff = ilc_mod.ilc_current(state.ilc, params.learn, k_ilc, params.ilc_period, params.ilc_active)
    u = jnp.clip(u_fb + u_ff, -params.u_max, params.u_max)
    mode = g.ilc if params.learn else "off"
    rec = (ref.r - obs.theta) if mode == "robust" else u
    ilc_state = ilc_mod.ilc_step(
        state.ilc, rec, mode, params.ilc_gain, g.ilc_gamma, params.q_taps, params.ilc_delay, k_ilc,
        params.ilc_period, params.ilc_active,
    )

    # --- observers and adaptation for the next sample
    if g.state_source == "observer":
        eso = obs_mod.eso_commit(xh, u)
    else:
        eso = state.eso
        if g.dob:
            p = obs_mod.dob_update(p, x2, x3, g.l, b, dt)
    if g.adapt:
        rate = -g.gamma_a * (f * params.kl_nom * x3) * z3
        eta_new = jnp.clip(state.eta + dt * rate, g.eta_min, g.eta_max)
        eta = jnp.where(jnp.isfinite(eta_new), eta_new, state.eta)
    else:
        eta = state.eta

    diag = {
        "theta_hat": x1,
        "omega_hat": x2,
        "a34_hat": x3,
        "d_hat": d_hat,
        "kl_hat": kl_hat,
        "u_ff": u_ff,
        "u_fb": u_fb,
        "z1": z1,
        "z2": z2,
        "z3": z3,
    }
    diag = {k: jnp.asarray(v, float) for k, v in diag.items()}
    return u, BSState(eso=eso, p=p, eta=eta, ilc=ilc_state, started=jnp.asarray(True), diag=diag)


def diagnostics(state: BSState, params: BSParams) -> dict:
    """Internals of the last sample: ``theta_hat, omega_hat, a34_hat`` (the states the
    law used), ``d_hat`` [rad/s^2], ``kl_hat`` (k_l units), ``u_ff, u_fb`` [rad/s],
    ``z1, z2, z3``."""
    return dict(state.diag)


_DESC = "iterative backstepping (complete third step, analytic alpha3_dot) + ILC"

IBSC_SPEC = register(
    ControllerSpec(
        name="ibsc",
        gains_cls=IBSCGains,
        make_params=make_params,
        init=init,
        step=step,
        diagnostics=diagnostics,
        learns=True,
        description=_DESC + "; measured states, no observer, no adaptation",
    )
)

IBSOC_SPEC = register(
    ControllerSpec(
        name="ibsoc",
        gains_cls=IBSOCGains,
        make_params=make_params,
        init=init,
        step=step,
        diagnostics=diagnostics,
        learns=True,
        description=_DESC + " + extended-state observer + projection adaptation of k_l",
    )
)
