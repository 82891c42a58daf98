"""Iterative learning laws over the periods of a periodic reference.

One *iteration* is one period of the reference: ``n = period / dt`` samples. The
feed-forward is controller state, a memory ``ff`` of ``N >= n`` samples: at sample ``k``
the controller adds the feed-forward ``ff(k)`` to its command. Both laws update the memory
*while the iteration runs* (streaming), one sample per control sample, with no
branch over arrays and no whole-period transform, so that the simulation loop
stays one native kernel (``docs/performance.md``).

Two laws (``mode``):

``"robust"`` -- P-type ILC with a zero-phase Q-filter and a time advance
(the repetitive-control form, in global sample time ``t``)::

    ff(t + n) = sum_{m=-M..M} q_m s(t + m),     s(t) = ff(t) + L e(t + delta)

where ``e = r - theta_meas`` [rad] is recorded, ``L`` [(rad/s)/rad] is the learning
gain, ``delta`` the advance [samples] and ``q`` a symmetric (zero-phase) FIR kernel of
half-width ``M``: the impulse response of ``|H(f)|^2 = 1 / (1 + (f/f_c)^4)`` (the
magnitude-squared of a 2nd-order Butterworth, i.e. what forward-backward
(``filtfilt``) filtering with it does) on the ``n``-sample period grid, truncated where
its taps fall below ``Q_TAP_TOL`` of the central one and scaled to unit DC gain
(:func:`q_kernel`). At sample ``k`` the newest error ``e(k)`` completes
``s(k - delta)``, kept in a ring of the last ``2M + 1`` values (``rec``), and the
ring then holds every input of ``ff(t + n)`` for ``t = k - delta - M``. The new value
is needed ``n - delta - M`` samples later, so ``n > delta + M`` is required. Before the
first sample ``e`` and ``ff`` are zero, and the first iteration has no feed-forward.

Layout: every value is stored in the slot of the sample that *writes* it, ``k mod N``
(``ff(t + n)`` of the robust law, ``Gamma u(k)`` of the paper's), and read back
``lag`` samples later (``n - delta - M`` robust, ``n`` paper), so that ``N`` may exceed
``n``: members of one batch with different periods share one memory length ``N`` (the
longest period's) with ``n`` as data. Writes then go to one slot index for every member
(a slice, updated in place), and only the reads (two scalars per member and sample)
depend on ``n``; a write index that depended on ``n`` would be a scatter, which copied
the whole memory at every step (measured: ~120 us per step for 4 members x 20,000
samples). The values of the next sample are read right after the write (``IlcState.cur``,
``src``): a read before the write of the same sample, its value recorded, also made XLA
copy the memory at every step (single run, 20,000 samples: ~7 us per step). The filter
ring is indexed by the writing sample as well.

Inside a period this is exactly the batch law ``ff_{j+1} = Q[ff_j + L e_j(. + delta)]``
of :func:`robust_update` (a circular FFT filter, kept as the reference); within
``M + delta`` samples of a period boundary the filter reads the neighbouring
iteration's samples instead of wrapping around the same iteration (identical once the
iterations repeat).

``"paper"`` -- the paper's eq. 43, ``u_j(t) = Gamma u_{j-1}(t) + u*_j(t)``: the total
command of the previous iteration (the applied, saturated command) scaled by ``Gamma``
is the feed-forward of the next one; ``u*`` is the backstepping feedback.
``Gamma u(k)`` is stored at sample ``k`` and applied ``n`` samples later.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Memory",
    "IlcState",
    "ilc_init",
    "q_response",
    "q_kernel",
    "q_halfwidth",
    "pad_taps",
    "advance_phasor",
    "robust_update",
    "paper_update",
    "ilc_current",
    "ilc_step",
]

MODES = ("robust", "paper", "off")

#: Truncation of the Q kernel: every discarded tap is below this fraction of the central one.
Q_TAP_TOL = 1e-8


class Memory(NamedTuple):
    """The learning memory shared by the members of a batch (``make_params(...,
    memory=)`` of a learning controller, built by :func:`ehra.simulate_batch`).

    Attributes
    ----------
    samples : int
        Memory length [samples]: the longest period's ``period / dt``.
    periods : tuple of float or None
        Every member's reference period [s] (``None``: not periodic), so that each
        member can size what must agree across the batch (the Q kernel's half-width).
    """

    samples: int
    periods: tuple = ()


class IlcState(NamedTuple):
    """Learning memory.

    Attributes
    ----------
    ff : array, shape (N,)
        Feed-forward memory [rad/s], ``N`` at least the period's ``n`` samples: slot
        ``j mod N`` holds the value written at sample ``j``, the feed-forward of sample
        ``j + lag`` (module docstring).
    rec : array, shape (2 (2 M + 1),)
        Ring of the last ``w = 2 M + 1`` filter inputs ``s = ff + L e(. + delta)``
        [rad/s] (robust form; unused otherwise), ``s(k - delta)`` (completed at sample
        ``k``) in slots ``k mod w`` and ``k mod w + w`` (stored twice so that a window
        is one contiguous slice).
    k : int
        Sample counter since the start of the run.
    cur : float
        The feed-forward of sample ``k`` [rad/s], read from ``ff`` at the end of the
        previous sample (after its write).
    src : float
        ``ff(k - delta)`` [rad/s], the memory part of the next filter input (robust
        form), read likewise.
    """

    ff: jax.Array
    rec: jax.Array
    k: jax.Array
    cur: jax.Array = None
    src: jax.Array = None


def ilc_init(n: int, halfwidth: int = 0) -> IlcState:
    """Empty memory of ``n`` samples (at least the period's) and a Q kernel of half-width ``halfwidth``."""
    z = jnp.asarray(0.0)
    return IlcState(jnp.zeros(n), jnp.zeros(2 * (2 * int(halfwidth) + 1)), jnp.asarray(0, dtype=jnp.int32), z, z)


def q_response(n: int, dt, cutoff_hz):
    """Zero-phase Q-filter response on the real-FFT grid of an ``n``-sample period.

    Returns
    -------
    array, shape (n // 2 + 1,)
        ``1 / (1 + (f / f_c)^4)`` at ``f = m / (n dt)``, ``m = 0 .. n // 2``.
    """
    freqs = jnp.arange(n // 2 + 1) / (n * dt)
    return 1.0 / (1.0 + (freqs / cutoff_hz) ** 4)


def q_halfwidth(n: int, dt: float, cutoff_hz: float, tol: float = Q_TAP_TOL) -> int:
    """Half-width ``M`` of :func:`q_kernel` (cached: a batch asks once per period)."""
    return _q_halfwidth(int(n), float(dt), float(cutoff_hz), float(tol))


@functools.lru_cache(maxsize=256)
def _q_halfwidth(n, dt, cutoff_hz, tol):
    return (q_kernel(n, dt, cutoff_hz, tol).shape[0] - 1) // 2


def q_kernel(n: int, dt: float, cutoff_hz: float, tol: float = Q_TAP_TOL) -> np.ndarray:
    """Symmetric FIR taps of the Q-filter (host-side, concrete arguments).

    The periodic impulse response of :func:`q_response` on the ``n``-sample grid,
    truncated to the smallest half-width ``M`` (at most ``(n - 1) // 2``) beyond which
    every tap is below ``tol`` times the central one, then scaled so the taps sum to 1
    (the DC gain of ``Q``).

    Returns
    -------
    ndarray, shape (2 M + 1,)
        ``q_{-M} .. q_M`` (even: ``q_{-m} = q_m``).
    """
    freqs = np.arange(n // 2 + 1) / (n * float(dt))
    q = np.fft.irfft(1.0 / (1.0 + (freqs / float(cutoff_hz)) ** 4), n=n)
    half = (n - 1) // 2
    mag = np.maximum(np.abs(q[: half + 1]), np.abs(q[(-np.arange(half + 1)) % n]))  # max |q_m|, |q_-m|
    over = np.nonzero(mag > tol * mag[0])[0]
    m_half = int(over[-1])
    taps = q[np.arange(-m_half, m_half + 1) % n]
    return taps / taps.sum()


def pad_taps(taps, halfwidth: int) -> np.ndarray:
    """``taps`` (shape (2 M + 1,)) with zero taps added at both ends to half-width
    ``halfwidth >= M``: the same filter with a wider ring (see :func:`ilc_step`)."""
    taps = np.asarray(taps, float)
    m_half = (taps.shape[0] - 1) // 2
    if halfwidth < m_half:
        raise ValueError(f"halfwidth = {halfwidth}: expected at least the kernel's own half-width {m_half}")
    return np.pad(taps, halfwidth - m_half)


def advance_phasor(n: int, advance_samples):
    """``exp(+j 2 pi m delta / n)``: a circular advance by ``delta`` samples (shape (n//2+1,))."""
    m = jnp.arange(n // 2 + 1)
    return jnp.exp(2j * jnp.pi * m * advance_samples / n)


def robust_update(ff, err, gain, q_resp, phasor):
    """Batch (whole-period, circular) form ``Q[ff + L e(t + delta)]``: the reference the
    streaming law of :func:`ilc_step` equals away from period boundaries.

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
    """Paper eq. 43: next feed-forward ``Gamma u_{j-1}`` [rad/s] (any shape)."""
    return gamma * u_rec


def _read(a, i):
    """``a[i]`` as a dynamic slice (no gather, also when ``a`` is batched and ``i`` not)."""
    return jax.lax.dynamic_index_in_dim(a, i, keepdims=False)


def _write(a, i, v):
    """``a.at[i].set(v)`` as a dynamic update slice (no scatter)."""
    return jax.lax.dynamic_update_slice(a, jnp.reshape(jnp.asarray(v, a.dtype), (1,)), (i,))


def ilc_current(state: IlcState, enabled: bool, k=None, n=None, active=None):
    """Feed-forward at the current sample [rad/s] (0 when learning is off).

    The value was read from the memory at the end of the previous sample
    (:func:`ilc_step`, after its write: a read before the write of the same sample would
    make XLA copy the whole memory at every step). ``k`` and ``n`` are accepted for
    symmetry with :func:`ilc_step` and unused. ``active``: learning on as data (default
    on); when false the feed-forward is 0."""
    if not enabled:
        return jnp.asarray(0.0)
    v = state.cur
    return v if active is None else jnp.where(active, v, jnp.zeros_like(v))


def ilc_step(state: IlcState, value, mode: str, gain, gamma, q_taps, delay, k=None, n=None, active=None) -> IlcState:
    """Record ``value`` at the current sample and update the memory (streaming).

    Call after :func:`ilc_current` of the same sample.

    Parameters
    ----------
    state : IlcState
    value : float
        ``e = r - theta`` [rad] for ``"robust"``, the applied command [rad/s] for ``"paper"``.
    mode : {"robust", "paper", "off"}
    gain, gamma : float
        Robust learning gain ``L`` and the paper's ``Gamma``.
    q_taps : array, shape (2 M + 1,)
        :func:`q_kernel` (robust form; ``M`` must match ``state.rec``). A kernel padded
        with zero taps to a larger ``M`` (:func:`pad_taps`) gives the same memory (each
        value is written ``M`` - its own half-width samples later), as long as
        ``delta + M < n``.
    delay : int
        Advance ``delta`` [samples] (robust form), ``delta + M < n``.
    k : int, optional
        The sample index (default ``state.k``, see :func:`ilc_current`).
    n : int, optional
        Samples per iteration, may be traced (default ``state.ff.shape[0]``); at most
        the memory length.
    active : bool, optional
        Learning on as data (default on): when false only zeros are written.

    Returns
    -------
    IlcState
    """
    k_next = state.k + 1
    k = state.k if k is None else jnp.asarray(k, state.k.dtype)
    if mode == "off":
        return state._replace(k=k_next)
    size = state.ff.shape[0]
    n = size if n is None else jnp.asarray(n, dtype=k.dtype)
    slot = k % size  # the same slice for every member of a batch
    if mode == "paper":
        new = paper_update(value, gamma)
        ff = _write(state.ff, slot, new if active is None else jnp.where(active, new, jnp.zeros_like(new)))
        # the next sample's feed-forward, Gamma u(k + 1 - n), read after the write
        return IlcState(ff, state.rec, k_next, _read(ff, (k + 1 - n) % size), state.src)
    w = state.rec.shape[0] // 2
    m_half = (w - 1) // 2
    if q_taps.shape[-1] != w:
        raise ValueError(f"q_taps has {q_taps.shape[-1]} taps: expected {w} (the ring of the state)")
    delay = jnp.asarray(delay, dtype=k.dtype)
    # s(k - delta) = ff(k - delta) + L e(k) (ff(k - delta) read at the end of the last sample)
    s_new = state.src + gain * value
    # the ring is stored twice (slots j and j + w) so that any w consecutive samples
    # are one contiguous slice
    r = k % w
    rec = jax.lax.dynamic_update_slice(state.rec, jnp.stack([s_new]), (r,))
    rec = jax.lax.dynamic_update_slice(rec, jnp.stack([s_new]), (r + w,))
    # ff(t + n) = sum_m q_m s(t + m) for t = k - delta - M: s(t - M .. t + M) are the
    # values completed at samples k - 2M .. k, slots (k + 1) mod w onwards
    window = jax.lax.dynamic_slice(rec, ((k + 1) % w,), (w,))
    new = jnp.dot(q_taps, window)
    t = k - delay - m_half
    write = t >= 0 if active is None else (t >= 0) & active
    ff = _write(state.ff, slot, jnp.where(write, new, jnp.zeros_like(new)))
    # for the next sample, read after the write: its feed-forward ff(k + 1), written at
    # sample k + 1 - (n - delta - M), and ff(k + 1 - delta), written at k + 1 - n + M
    # (both at most n <= N samples ago: still in the memory)
    cur = _read(ff, (k + 1 - n + delay + m_half) % size)
    src = _read(ff, (k + 1 - n + m_half) % size)
    return IlcState(ff, rec, k_next, cur, src)
