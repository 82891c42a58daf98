"""Fixed-step integrators for the plant between control samples.

The plant is integrated over each control period with ``substeps`` equal steps of a
fixed-step explicit Runge-Kutta method, the input held (zero-order hold). The default,
classical RK4 at 10 kHz for a 1 kHz controller, is chosen because:

* the hold makes the input piecewise constant, so a fixed step aligned with the samples
  never straddles a discontinuity of ``u``;
* the stiffest modes of ``ehra-rig-v1`` (check valves at full opening, relief valves,
  the friction regularisation, the end stops) have |lambda| <= about 5e3 1/s, i.e.
  ``h |lambda| <= 0.5`` at h = 0.1 ms, well inside RK4's stability bound (2.78);
* it is 4th-order accurate: against ``solve_ivp(Radau, rtol=1e-10)`` the closed-loop
  angle error is below 1e-6 rad (tests/test_accuracy.py, figures in docs/model.md);
* it vectorises and compiles to a tight loop, which implicit or adaptive methods do not.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["step_rk4", "step_rk2", "step_euler", "integrate", "METHODS"]


def step_rk4(rhs, t, x, u, params, h):
    """One classical Runge-Kutta 4 step of ``x' = rhs(t, x, u, params)``."""
    hh = 0.5 * h
    k1 = rhs(t, x, u, params)
    k2 = rhs(t + hh, x + hh * k1, u, params)
    k3 = rhs(t + hh, x + hh * k2, u, params)
    k4 = rhs(t + h, x + h * k3, u, params)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def step_rk2(rhs, t, x, u, params, h):
    """One Heun (explicit trapezoidal, order 2) step."""
    k1 = rhs(t, x, u, params)
    k2 = rhs(t + h, x + h * k1, u, params)
    return x + (0.5 * h) * (k1 + k2)


def step_euler(rhs, t, x, u, params, h):
    """One explicit Euler step (order 1; for comparisons only)."""
    return x + h * rhs(t, x, u, params)


METHODS = {"rk4": step_rk4, "rk2": step_rk2, "euler": step_euler}


def _componentwise(rhs):
    """``rhs`` on a tuple of state components (each of any batch shape): the state is
    stacked only at the call, so the stage arithmetic of a vmapped batch runs on
    contiguous ``(batch,)`` vectors instead of the columns of a ``(batch, n_x)`` array."""

    def f(t, xs, u, params):
        dx = rhs(t, jnp.stack(xs), u, params)
        return tuple(dx[i] for i in range(len(xs)))

    return f


class _Tuple:
    """The arithmetic of the steppers (``x + a * k``) on tuples of components."""

    __slots__ = ("v",)

    def __init__(self, v):
        self.v = tuple(v)

    def __add__(self, o):
        return _Tuple(a + b for a, b in zip(self.v, o.v))

    def __rmul__(self, c):
        return _Tuple(c * a for a in self.v)

    __mul__ = __rmul__


def integrate(rhs, t0, x, u, params, dt, substeps: int, method: str = "rk4", componentwise: bool = False):
    """Integrate over ``[t0, t0 + dt]`` with ``substeps`` steps of ``method``, ``u`` held.

    The substeps are a rolled ``fori_loop``: unrolled, XLA:CPU compiles several times
    longer and runs slower (docs/performance.md). ``x`` is an array ``(n_x,)`` or a tuple
    of its components; the result has the same form.

    ``componentwise``: carry the state through the substeps as a tuple of components
    (the same operations in the same order). In a vmapped batch this keeps every
    component a contiguous ``(batch,)`` vector (P0, 1000 scenarios: 10-15 % faster);
    in a single run the array form is faster (IBSOC on the high-fidelity plant: 2x),
    so the loop asks for it only in batches (docs/performance.md)."""
    stepper = METHODS[method]
    h = dt / substeps
    as_tuple = isinstance(x, tuple)
    if not componentwise:
        xa = jnp.stack(x) if as_tuple else x

        def body_a(j, xj):
            return stepper(rhs, t0 + j * h, xj, u, params, h)

        xa = jax.lax.fori_loop(0, substeps, body_a, xa)
        return tuple(xa[i] for i in range(xa.shape[0])) if as_tuple else xa
    frhs = _componentwise(rhs)

    def rhs_t(t, xt, u_, p_):
        return _Tuple(frhs(t, xt.v, u_, p_))

    def body(j, xs):
        return stepper(rhs_t, t0 + j * h, _Tuple(xs), u, params, h).v

    xs = jax.lax.fori_loop(0, substeps, body, x if as_tuple else tuple(x[i] for i in range(x.shape[0])))
    return xs if as_tuple else jnp.stack(xs)
