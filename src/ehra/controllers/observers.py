"""Observers of the backstepping controllers: disturbance observer and state observer.

Design model (``ehra.params.DesignParams``; ``x1 = theta`` [rad], ``x2 = omega``
[rad/s], ``x3 = (D_a/J)(P1 - P2)`` [rad/s^2], ``b = B/J``, ``d`` lumped disturbance
[rad/s^2])::

    x1' = x2,   x2' = x3 - b x2 + d,   x3' = f(x1) (D_p u - D_a x2 - k_l x3)

Disturbance observer (DOB)
--------------------------
The paper's eq. 22, ``d_hat' = -l (d_hat + x3 - x2')``, needs the derivative of the
measured speed. With the auxiliary state ``p = d_hat - l x2`` it becomes::

    d_hat = p + l x2,       p' = -l (x3 - b x2 + d_hat) = -l p - l ((l - b) x2 + x3)

so that ``d_hat' = l (x2' - x3 + b x2 - d_hat) = l (d - d_hat)``: the error
``d~ = d - d_hat`` obeys ``d~' = -l d~`` for a constant ``d`` with no derivative of the
speed anywhere. ``p`` is discretised exactly for ``x2, x3`` held over the sample
(zero-order hold)::

    p[k+1] = exp(-l dt) p[k] - (1 - exp(-l dt)) ((l - b) x2[k] + x3[k])

This is stable for every ``l dt > 0`` (no step-size condition).

State observer (extended-state observer, ESO)
---------------------------------------------
Discrete "current" (filter-form) Luenberger observer on the design model extended with
``d' = 0``. Each sample: predict ``x_hat`` over one period with one RK4 step of the
nonlinear design model (``u`` held, ``d_hat`` held), then correct with the innovation of
the encoder angle (and, with ``use_pressure``, of the measured ``x3``):

* ``use_pressure=False`` (no pressure sensors): states ``[theta, omega, x3, d]``, one
  output (theta); the gain ``M`` (4,) places the eigenvalues of the error map
  ``(I - M C) A_d`` at ``exp(-s_i dt)`` with ``s = (l, w_o, w_o, w_o)`` (Ackermann on the
  pair ``(A_d, C A_d)``, ``A_d = expm(A dt)`` of the model linearised at theta = 0).
* ``use_pressure=True``: ``x3`` is corrected by the measured pressure difference
  with ``1 - exp(-h dt)``; ``[theta, omega, d]`` are corrected by the angle with a gain
  (3,) placing ``(l, w_o, w_o)`` for the mechanical subsystem with ``x3`` as input.

In both cases the disturbance error's slowest mode is ``exp(-l t)``: the ESO's
disturbance channel plays the role of the paper's DOB with gain ``l``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from ..integrators import step_rk4

__all__ = [
    "dob_init",
    "dob_estimate",
    "dob_update",
    "design_rhs",
    "rk4_predict",
    "linear_model",
    "observer_gain",
    "error_map",
    "EsoState",
    "eso_init",
    "eso_step",
    "eso_commit",
]


# ---------------------------------------------------------------------------
# Disturbance observer (derivative-free form of paper eq. 22)
# ---------------------------------------------------------------------------


def dob_init(d_hat0, x2_0, l):
    """Auxiliary state ``p`` [rad/s^2] giving ``d_hat = d_hat0`` at speed ``x2_0`` [rad/s]."""
    return jnp.asarray(d_hat0, float) - l * x2_0


def dob_estimate(p, x2, l):
    """Disturbance estimate ``d_hat = p + l x2`` [rad/s^2]."""
    return p + l * x2


def dob_update(p, x2, x3, l, b, dt):
    """Exact zero-order-hold update of ``p`` over one sample.

    Parameters
    ----------
    p : float
        Auxiliary state at ``t_k`` [rad/s^2].
    x2, x3 : float
        Speed [rad/s] and scaled pressure difference [rad/s^2] at ``t_k`` (held).
    l : float
        Observer gain [1/s].
    b : float
        Viscous coefficient over inertia ``B/J`` [1/s].
    dt : float
        Sample time [s].

    Returns
    -------
    float
        ``p`` at ``t_{k+1}``.
    """
    a = jnp.exp(-l * dt)
    return a * p - (1.0 - a) * ((l - b) * x2 + x3)


# ---------------------------------------------------------------------------
# State observer
# ---------------------------------------------------------------------------


def design_rhs(xh, u, design, kl):
    """Extended design model ``[x1, x2, x3, d]' `` with ``d' = 0`` (shape (4,))."""
    x1, x2, x3, d = xh[0], xh[1], xh[2], xh[3]
    b = design.viscous / design.inertia
    f = design.f(x1)
    return jnp.stack(
        [
            x2,
            x3 - b * x2 + d,
            f * (design.pump_displacement * u - design.displacement * x2 - kl * x3),
            jnp.zeros_like(x1),
        ]
    )


def _extended_rhs(t, xh, u, params):
    design, kl = params
    return design_rhs(xh, u, design, kl)


def rk4_predict(xh, u, design, kl, dt):
    """One RK4 step of :func:`design_rhs` over ``dt`` with ``u`` held
    (:func:`ehra.integrators.step_rk4`, the plant's integrator)."""
    return step_rk4(_extended_rhs, 0.0, xh, u, (design, kl), dt)


def linear_model(design, kl, use_pressure: bool):
    """Continuous-time matrix ``A`` of the observer's error dynamics, linearised at theta = 0.

    Returns
    -------
    array
        (4, 4) for ``[x1, x2, x3, d]`` (``use_pressure=False``) or (3, 3) for
        ``[x1, x2, d]`` with ``x3`` an input (``use_pressure=True``).
    """
    b = design.viscous / design.inertia
    if use_pressure:
        return jnp.array([[0.0, 1.0, 0.0], [0.0, -b, 1.0], [0.0, 0.0, 0.0]])
    f0 = design.f(0.0)
    a = f0 * design.displacement
    c = f0 * kl
    z = jnp.zeros_like(jnp.asarray(a, float))
    one = z + 1.0
    return jnp.stack(
        [
            jnp.stack([z, one, z, z]),
            jnp.stack([z, -b + z, one, one]),
            jnp.stack([z, -a, -c, z]),
            jnp.stack([z, z, z, z]),
        ]
    )


def observer_gain(a_c, rates, dt):
    """Filter-form observer gain by Ackermann's formula.

    Parameters
    ----------
    a_c : array, shape (n, n)
        Continuous-time error-dynamics matrix; the output is the first state.
    rates : sequence of float, length n
        Desired continuous-time decay rates [1/s]; the discrete poles are ``exp(-rate dt)``.
    dt : float
        Sample time [s].

    Returns
    -------
    array, shape (n,)
        ``M`` such that the eigenvalues of ``(I - M C) A_d`` are the desired poles
        (``A_d = expm(a_c dt)``, ``C = e_1``).
    """
    n = a_c.shape[0]
    ad = jsl.expm(a_c * dt)
    c = jnp.zeros(n).at[0].set(1.0)
    cp = c @ ad  # output matrix of the pair (A_d, C A_d)
    rows = [cp]
    for _ in range(n - 1):
        rows.append(rows[-1] @ ad)
    obs = jnp.stack(rows)
    phi = jnp.eye(n)
    for r in rates:
        phi = phi @ (ad - jnp.exp(-r * dt) * jnp.eye(n))
    en = jnp.zeros(n).at[n - 1].set(1.0)
    return phi @ jnp.linalg.solve(obs, en)


def error_map(a_c, gain, dt):
    """Discrete error map ``(I - M C) A_d`` of :func:`observer_gain` (for checks)."""
    n = a_c.shape[0]
    ad = jsl.expm(a_c * dt)
    c = jnp.zeros(n).at[0].set(1.0)
    return (jnp.eye(n) - jnp.outer(gain, c)) @ ad


class EsoState(NamedTuple):
    """State of the ESO.

    Attributes
    ----------
    xh : array, shape (4,)
        ``[theta rad, omega rad/s, x3 rad/s^2, d rad/s^2]`` at the last sample.
    u_prev : float
        Pump-speed command applied since the last sample [rad/s].
    started : bool
        False before the first sample (the first sample initialises at rest).
    """

    xh: jax.Array
    u_prev: jax.Array
    started: jax.Array


def eso_init() -> EsoState:
    """ESO before the first sample."""
    return EsoState(jnp.zeros(4), jnp.asarray(0.0), jnp.asarray(False))


def eso_step(state: EsoState, theta_m, x3_m, design, kl, gain, h_p, dt, use_pressure: bool):
    """One sample of the ESO: predict, then correct with the measurement(s).

    Parameters
    ----------
    state : EsoState
    theta_m : float
        Encoder angle [rad].
    x3_m : float
        Measured ``(D_a/J)(P1 - P2)`` [rad/s^2] (used only with ``use_pressure``).
    design : DesignParams
    kl : float
        Scaled leakage coefficient ``k_l = C J / D_a`` used by the model (the adaptive
        estimate) [m^3 s/rad].
    gain : array, shape (4,) or (3,)
        Angle-innovation gain (:func:`observer_gain`).
    h_p : float
        Pressure-innovation rate [1/s] (``use_pressure`` only).
    dt : float
        Sample time [s].
    use_pressure : bool

    Returns
    -------
    array, shape (4,)
        Corrected estimate ``[theta, omega, x3, d]`` at this sample; the new
        :class:`EsoState` is made by :func:`eso_commit` once the command is known.
    """
    pred = rk4_predict(state.xh, state.u_prev, design, kl, dt)
    innov = theta_m - pred[0]
    if use_pressure:
        # written out element by element (no scatter: it keeps XLA:CPU from compiling
        # the simulation loop into one kernel, docs/performance.md)
        hd = 1.0 - jnp.exp(-h_p * dt)
        corr = pred + jnp.stack([gain[0] * innov, gain[1] * innov, hd * (x3_m - pred[2]), gain[2] * innov])
    else:
        corr = pred + gain * innov
    # first sample: at rest at the measured angle; with pressures the disturbance that
    # balances the measured pressure difference, without them x3 = d = 0
    x3_0 = jnp.where(use_pressure, x3_m, 0.0)
    rest = jnp.stack([jnp.asarray(theta_m, float), jnp.asarray(0.0), x3_0, -x3_0])
    return jnp.where(state.started, corr, rest)


def eso_commit(xh, u_applied) -> EsoState:
    """ESO state after the sample: the corrected estimate and the command now applied."""
    return EsoState(xh, jnp.asarray(u_applied, float), jnp.asarray(True))
