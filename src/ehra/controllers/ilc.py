"""Iterative learning laws over the periods of a periodic reference.

One *iteration* is one period of the reference: ``n = period / dt`` samples. The
learning memory is controller state: two arrays of shape ``(n,)``, the feed-forward
applied in the current iteration (``ff``) and what is recorded during it (``rec``).
At sample ``k`` the index in the period is ``i = k mod n``; the controller adds
``ff[i]`` to its command and stores ``rec[i]``; after the last sample of an iteration
(``i = n - 1``) the feed-forward of the next iteration is computed from the whole
stored iteration.

Two laws (``mode``):

``"robust"`` -- standard P-type ILC with a zero-phase Q-filter and a time advance::

    ff_{j+1}(t) = Q[ ff_j(t) + L e_j(t + delta) ]

where ``e = r - theta_meas`` [rad] is recorded, ``L`` [(rad/s)/rad] is the learning
gain, ``delta`` the advance [samples] and ``Q`` a zero-phase low-pass. Both the advance
and ``Q`` act on the stored iteration as a *periodic* signal, in the frequency domain
(real FFT of length ``n``): the advance multiplies by ``exp(+j w delta)`` (an exact
circular shift), ``Q`` by ``|H(f)|^2 = 1 / (1 + (f/f_c)^4)``, the magnitude-squared of
a 2nd-order Butterworth, i.e. exactly what forward-backward (``filtfilt``) filtering with
that Butterworth does to a periodic signal -- real and non-negative, so zero phase.

``"paper"`` -- the paper's eq. 43, ``u_j(t) = Gamma u_{j-1}(t) + u*_j(t)``: the total
command of the previous iteration (``rec`` = the applied, saturated command) scaled by
``Gamma`` is the feed-forward of the next one; ``u*`` is the backstepping feedback.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["IlcState", "ilc_init", "q_response", "advance_phasor", "robust_update", "paper_update", "ilc_step"]

MODES = ("robust", "paper", "off")


class IlcState(NamedTuple):
    """Learning memory.

    Attributes
    ----------
    ff : array, shape (n,)
        Feed-forward of the current iteration [rad/s].
    rec : array, shape (n,)
        Signal recorded during the current iteration (error [rad] or command [rad/s]).
    k : int
        Sample counter since the start of the run.
    """

    ff: jax.Array
    rec: jax.Array
    k: jax.Array


def ilc_init(n: int) -> IlcState:
    """Empty memory of ``n`` samples per iteration."""
    return IlcState(jnp.zeros(n), jnp.zeros(n), jnp.asarray(0, dtype=jnp.int32))


def q_response(n: int, dt, cutoff_hz):
    """Zero-phase Q-filter response on the real-FFT grid of an ``n``-sample period.

    Returns
    -------
    array, shape (n // 2 + 1,)
        ``1 / (1 + (f / f_c)^4)`` at ``f = m / (n dt)``, ``m = 0 .. n // 2``.
    """
    freqs = jnp.arange(n // 2 + 1) / (n * dt)
    return 1.0 / (1.0 + (freqs / cutoff_hz) ** 4)


def advance_phasor(n: int, advance_samples):
    """``exp(+j 2 pi m delta / n)``: a circular advance by ``delta`` samples (shape (n//2+1,))."""
    m = jnp.arange(n // 2 + 1)
    return jnp.exp(2j * jnp.pi * m * advance_samples / n)


def robust_update(ff, err, gain, q_resp, phasor):
    """``Q[ff + L e(t + delta)]`` over one stored period.

    Parameters
    ----------
    ff : array, shape (n,)
        Feed-forward of the finished iteration [rad/s].
    err : array, shape (n,)
        Tracking error recorded in it [rad].
    gain : float
        Learning gain ``L`` [(rad/s)/rad].
    q_resp : array, shape (n // 2 + 1,)
        :func:`q_response`.
    phasor : array, shape (n // 2 + 1,)
        :func:`advance_phasor`.

    Returns
    -------
    array, shape (n,)
        Feed-forward of the next iteration [rad/s].
    """
    n = ff.shape[0]
    spec = jnp.fft.rfft(ff) + gain * phasor * jnp.fft.rfft(err)
    return jnp.fft.irfft(q_resp * spec, n=n)


def paper_update(u_rec, gamma):
    """Paper eq. 43: next feed-forward ``Gamma u_{j-1}`` (shape (n,)) [rad/s]."""
    return gamma * u_rec


def ilc_current(state: IlcState, enabled: bool):
    """Feed-forward at the current sample [rad/s] (0 when learning is off)."""
    if not enabled:
        return jnp.asarray(0.0)
    n = state.ff.shape[0]
    return state.ff[state.k % n]


def ilc_step(state: IlcState, value, mode: str, gain, gamma, q_resp, phasor) -> IlcState:
    """Record ``value`` at the current sample and, after the last sample of an
    iteration, compute the next iteration's feed-forward.

    Parameters
    ----------
    state : IlcState
    value : float
        ``e = r - theta`` [rad] for ``"robust"``, the applied command [rad/s] for ``"paper"``.
    mode : {"robust", "paper", "off"}
    gain, gamma : float
        Robust learning gain ``L`` and the paper's ``Gamma``.
    q_resp, phasor : arrays
        Q-filter response and advance phasor (robust form).

    Returns
    -------
    IlcState
    """
    if mode == "off":
        return state._replace(k=state.k + 1)
    n = state.ff.shape[0]
    i = state.k % n
    rec = state.rec.at[i].set(value)

    def boundary(_):
        if mode == "robust":
            new = robust_update(state.ff, rec, gain, q_resp, phasor)
        else:
            new = paper_update(rec, gamma)
        return new

    ff = jax.lax.cond(i == n - 1, boundary, lambda _: state.ff, None)
    return IlcState(ff, rec, state.k + 1)
