"""Scores of the benchmark protocol, computed by one streaming accumulator.

The same :func:`update` runs inside the simulation loop (so long or decimated runs
keep exact scores without storing every sample) and over stored signals
(:func:`from_signals`). Scores, over the whole run and over the final window
(the last 20 s, or the last fifth of runs shorter than 100 s):

================== ========= ==============================================================
name               unit      definition
================== ========= ==============================================================
rmse_rad           rad       sqrt(mean e^2), paper eq. 44, ``e = r - theta`` (true angle)
are_pct            %         paper eq. 45, ``100 mean(|e|/|r|)`` over samples with
                             ``|r| >= 1 %`` of the reference peak (the paper divides by a
                             signal that crosses zero; see docs/deviations.md)
are_excluded_frac  -         fraction of samples excluded from ``are_pct``
nare_pct           %         normalised ARE ``100 mean|e| / mean|r|``
max_abs_err_rad    rad       max |e|
mean_abs_err_rad   rad       mean |e|
std_err_rad        rad       standard deviation of e
effort_rms_rad_s   rad/s     RMS of the pump-speed command
chatter_p99_rad_s  rad/s     99th percentile of |u_k - u_{k-1}| (per control step), from a
                             log-spaced histogram (bin ratio 1.023: within 2.3 %), filled
                             once per block of steps (:func:`add_du`), not per step
saturated_frac     -         fraction of samples with |u| at the drive speed limit
pump_energy_J      J         sum of |D_p (P1 - P2) w_pump| dt (pump shaft energy, ideal pump)
================== ========= ==============================================================

Final-window scores carry the suffix ``_last20`` (``rmse_last20_rad`` ...).

The chatter histogram is not updated sample by sample: the simulation loop keeps the
``|du|`` of the steps of a segment (one value per step, a buffer whose size is the
segment's, not the run's) and adds them to the histogram at the end of the segment
(:func:`add_du`), so that the per-step work of a vmapped batch has no scatter. The
counts, hence the score, are the same as a per-sample update (counting is exact and
does not depend on the order).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["MetricState", "init", "update", "add_du", "finalize", "from_signals", "METRIC_NAMES", "final_window"]

_HIST_LO, _HIST_HI, _HIST_BINS = 1e-6, 1e4, 1000
_LOG_LO, _LOG_HI = np.log10(_HIST_LO), np.log10(_HIST_HI)


class _Acc(NamedTuple):
    n: jax.Array
    se: jax.Array
    se2: jax.Array
    sabs: jax.Array
    maxabs: jax.Array
    are_sum: jax.Array
    are_n: jax.Array
    sabs_r: jax.Array
    su2: jax.Array
    sat: jax.Array
    energy: jax.Array


class MetricState(NamedTuple):
    """Accumulators of the whole run, of the final window, and the |du| histogram."""

    whole: _Acc
    window: _Acc
    hist: jax.Array


def final_window(duration: float) -> float:
    """Length [s] of the final scoring window: 20 s, or duration/5 if shorter than 100 s."""
    return 20.0 if duration >= 100.0 else duration / 5.0


def _acc0():
    z = jnp.asarray(0.0)
    return _Acc(z, z, z, z, z, z, z, z, z, z, z)


def init() -> MetricState:
    return MetricState(_acc0(), _acc0(), jnp.zeros(_HIST_BINS + 1))


def _acc_update(a: _Acc, w, e, r, u, sat, power, r_thresh, dt):
    ae = jnp.abs(e)
    ar = jnp.abs(r)
    valid = (ar >= r_thresh) * w
    return _Acc(
        n=a.n + w,
        se=a.se + w * e,
        se2=a.se2 + w * e * e,
        sabs=a.sabs + w * ae,
        maxabs=jnp.maximum(a.maxabs, w * ae),
        are_sum=a.are_sum + jnp.where(valid > 0, ae / jnp.where(valid > 0, ar, 1.0), 0.0),
        are_n=a.are_n + valid,
        sabs_r=a.sabs_r + w * ar,
        su2=a.su2 + w * u * u,
        sat=a.sat + w * sat,
        energy=a.energy + w * jnp.abs(power) * dt,
    )


def update(state: MetricState, e, r, u, du, saturated, power, in_window, r_thresh, dt) -> MetricState:
    """Add one sample (every score but the chatter histogram, see :func:`add_du`).

    Parameters
    ----------
    e, r : float
        Tracking error and reference [rad].
    u, du : float
        Command and its change since the previous sample [rad/s] (``du`` goes to the
        histogram through :func:`add_du`, by blocks; it is not used here).
    saturated : bool
        Whether the command is at the speed limit.
    power : float
        Pump shaft power [W].
    in_window : bool
        Whether the sample lies in the final window.
    r_thresh : float
        ARE exclusion threshold (1 % of the reference peak) [rad].
    dt : float
        Sample time [s].
    """
    sat = jnp.asarray(saturated, float)
    whole = _acc_update(state.whole, 1.0, e, r, u, sat, power, r_thresh, dt)
    window = _acc_update(state.window, jnp.asarray(in_window, float), e, r, u, sat, power, r_thresh, dt)
    return MetricState(whole, window, state.hist)


def _hist_index(du):
    logv = jnp.log10(jnp.maximum(jnp.abs(du), 1e-300))
    return jnp.where(
        jnp.abs(du) < _HIST_LO,
        0,
        1 + jnp.clip(((logv - _LOG_LO) / (_LOG_HI - _LOG_LO) * _HIST_BINS).astype(int), 0, _HIST_BINS - 1),
    )


def add_du(state: MetricState, du) -> MetricState:
    """Add a block of command changes ``du`` (array, shape (n,), rad/s) to the chatter
    histogram (one scatter-add for the block)."""
    du = jnp.ravel(jnp.asarray(du, float))
    return state._replace(hist=state.hist.at[_hist_index(du)].add(1.0))


def _finalize_acc(a: _Acc, suffix: str) -> dict:
    n = jnp.maximum(a.n, 1.0)
    mean = a.se / n
    out = {
        "rmse": jnp.sqrt(a.se2 / n),
        "are_pct": 100.0 * a.are_sum / jnp.maximum(a.are_n, 1.0),
        "are_excluded_frac": 1.0 - a.are_n / n,
        "nare_pct": 100.0 * a.sabs / jnp.maximum(a.sabs_r, 1e-300),
        "max_abs_err": a.maxabs,
        "mean_abs_err": a.sabs / n,
        "std_err": jnp.sqrt(jnp.maximum(a.se2 / n - mean * mean, 0.0)),
        "effort_rms": jnp.sqrt(a.su2 / n),
        "saturated_frac": a.sat / n,
        "pump_energy_J": a.energy,
    }
    units = {
        "rmse": "_rad",
        "max_abs_err": "_rad",
        "mean_abs_err": "_rad",
        "std_err": "_rad",
        "effort_rms": "_rad_s",
    }
    named = {}
    for k, v in out.items():
        base, unit = k, units.get(k, "")
        if base.endswith("_pct") or base.endswith("_frac") or base.endswith("_J"):
            head, _, tail = base.rpartition("_")
            named[f"{head}{suffix}_{tail}"] = v
        else:
            named[f"{base}{suffix}{unit}"] = v
    return named


def _hist_quantile(hist, q):
    total = jnp.sum(hist)
    cum = jnp.cumsum(hist)
    i = jnp.argmax(cum >= q * total)
    centre = 10.0 ** (_LOG_LO + (i - 0.5) / _HIST_BINS * (_LOG_HI - _LOG_LO))
    return jnp.where(i == 0, 0.0, centre)


def finalize(state: MetricState) -> dict:
    """Scores (a dict of scalars, names as in the module docstring)."""
    out = _finalize_acc(state.whole, "")
    out.update(_finalize_acc(state.window, "_last20"))
    out["chatter_p99_rad_s"] = _hist_quantile(state.hist, 0.99)
    return out


METRIC_NAMES = tuple(finalize(init()).keys())


def from_signals(t, r, theta, u, power, u_limit, dt, duration=None) -> dict:
    """Scores from stored full-rate signals (arrays of shape (n,)), via :func:`update`."""
    t = jnp.asarray(t, float)
    r = jnp.asarray(r, float)
    duration = float(t[-1] + dt) if duration is None else duration
    r_thresh = 0.01 * jnp.max(jnp.abs(r))
    w_start = duration - final_window(duration)
    u = jnp.asarray(u, float)
    du = jnp.diff(u, prepend=0.0)

    def body(s, xs):
        tk, rk, thk, uk, duk, pk = xs
        s = update(s, rk - thk, rk, uk, duk, jnp.abs(uk) >= u_limit * (1 - 1e-12), pk, tk >= w_start - 1e-9, r_thresh, dt)
        return s, None

    s, _ = jax.lax.scan(body, init(), (t, r, jnp.asarray(theta, float), u, du, jnp.asarray(power, float)))
    s = add_du(s, du)
    return {k: float(v) for k, v in finalize(s).items()}
