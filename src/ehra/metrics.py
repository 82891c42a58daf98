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

Final-window scores carry the suffix ``_final_window`` (``rmse_final_window_rad`` ...);
the window's length is ``meta["final_window_s"]`` of a run's Result. (ehra 0.1 named
them ``*_last20``, which was wrong for runs shorter than 100 s.)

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

__all__ = [
    "MetricState", "init", "update", "add_du", "finalize", "from_signals", "METRIC_NAMES", "final_window",
    "HealthState", "health_init", "pressure_limit", "health_update", "health_finalize", "health_limits", "health_from_signals",
]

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
    out.update(_finalize_acc(state.window, "_final_window"))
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


# ---------------------------------------------------------------------------
# Health accumulators of the verdict (ehra.verdict): separate from the scores above
# ---------------------------------------------------------------------------

N_SEGMENTS = 8
"""Number of equal time segments of the per-segment oscillation and error figures."""

BAND_LO_FRACTION = 1.0 / 3.0
"""Lower edge of the oscillation band, as a fraction of the design model's hydraulic
natural frequency ``w_h`` (two cascaded first-order high-passes)."""

BAND_HI_HZ_DT = 0.1
"""Upper edge of the oscillation band, ``0.1 / dt`` Hz (one first-order low-pass: it keeps
sample-rate noise and chatter of the command out of the band)."""


class HealthState(NamedTuple):
    """Streaming figures the verdict needs (:mod:`ehra.verdict`); every field a scalar
    except the per-segment sums, shape ``(N_SEGMENTS,)``. Times in s, ``-1`` = never."""

    n: jax.Array
    p_max: jax.Array  # max true chamber pressure [Pa]
    t_p_max: jax.Array
    t_p_over: jax.Array  # first time a true chamber pressure exceeded p_limit
    sat_n: jax.Array  # samples with |u| at the drive speed limit
    t_sat: jax.Array  # first saturated sample
    th_min: jax.Array
    th_max: jax.Array
    th_first: jax.Array
    t_th_out: jax.Array  # first time theta left the stroke by more than half its length
    e_max: jax.Array
    t_e_max: jax.Array
    r_min: jax.Array
    r_max: jax.Array
    u2: jax.Array
    filt_u: jax.Array  # (3,) band-filter state of u: hp1, hp2, lp
    filt_r: jax.Array  # (3,) band-filter state of the reference's command (D_a/D_p) r'
    prev: jax.Array  # (2,) previous u, previous reference command
    seg_n: jax.Array  # (N_SEGMENTS,)
    seg_bu2: jax.Array  # sum of band-passed u^2 per segment
    seg_br2: jax.Array  # sum of band-passed reference command^2 per segment
    seg_e2: jax.Array  # sum of e^2 per segment
    seg_bu_max: jax.Array  # max |band-passed u| per segment
    rs2: jax.Array  # sum of (r - theta_first)^2: the reference's motion from the start angle


def health_init() -> HealthState:
    """Empty health accumulator."""
    z = jnp.asarray(0.0)
    m = jnp.asarray(-1.0)
    zs = jnp.zeros(N_SEGMENTS)
    return HealthState(
        n=z, p_max=jnp.asarray(-jnp.inf), t_p_max=m, t_p_over=m, sat_n=z, t_sat=m,
        th_min=jnp.asarray(jnp.inf), th_max=jnp.asarray(-jnp.inf), th_first=jnp.asarray(jnp.nan), t_th_out=m,
        e_max=z, t_e_max=m, r_min=jnp.asarray(jnp.inf), r_max=jnp.asarray(-jnp.inf), u2=z,
        filt_u=jnp.zeros(3), filt_r=jnp.zeros(3), prev=jnp.full(2, jnp.nan),
        seg_n=zs, seg_bu2=zs, seg_br2=zs, seg_e2=zs, seg_bu_max=zs, rs2=z,
    )


def pressure_limit(rig):
    """The one pressure limit of ``rig`` [Pa]: ``charge_pressure + relief_crack``.

    The cross-port relief valves open when ``|p1 - p2|`` exceeds ``relief_crack``; the low
    chamber is held at or above the charge pressure by the check valves, so a true chamber
    pressure above ``charge_pressure + relief_crack`` means the relief has (nearly) opened:
    the actuator's torque is then limited by a safety valve, not by the controller, and the
    pump's flow is dumped as heat. The crack, not the full-flow pressure
    (``+ relief_range``, the limit of the verdict before issue 23), because a control loop
    that needs the safety valve is not working as designed. Used by the verdict
    (``overpressure``), the tuner's constraint (:func:`ehra.tune.objective.violations`),
    the reports and the docs.
    """
    return rig.valves.charge_pressure + rig.valves.relief_crack


def health_limits(rig) -> dict:
    """Thresholds the health figures are taken against, from ``rig`` (scalars, SI):

    ``p_limit`` [Pa] the rig's pressure limit (:func:`pressure_limit`: charge pressure +
    relief crack); ``u_limit`` [rad/s] the drive speed limit; ``stroke`` [rad] and its ends;
    ``w_h`` [rad/s] the design model's hydraulic natural frequency at mid stroke
    ``sqrt(beta D_a^2 (1/V01 + 1/V02) / J)``; ``f_lo``, ``f_hi`` [Hz] the oscillation
    band (:data:`BAND_LO_FRACTION` ``w_h / 2 pi`` .. :data:`BAND_HI_HZ_DT` ``/ dt``);
    ``u_per_ref_speed`` ``D_a / D_p`` (pump speed per actuator speed).
    """
    d = rig.design()
    w_h = jnp.sqrt(d.bulk_modulus * d.displacement**2 * (1.0 / d.volume_1 + 1.0 / d.volume_2) / d.inertia)
    return {
        "p_limit": pressure_limit(rig),
        "u_limit": rig.drive.speed_limit,
        "theta_min": rig.actuator.theta_min,
        "theta_max": rig.actuator.theta_max,
        "w_h": w_h,
        "f_lo": BAND_LO_FRACTION * w_h / (2.0 * jnp.pi),
        "f_hi": BAND_HI_HZ_DT / rig.control.sample_time,
        "u_per_ref_speed": rig.actuator.displacement / rig.pump.displacement,
    }


def _band(state, x, x_prev, a_hp, a_lp):
    """Two first-order high-passes and one first-order low-pass (state (3,))."""
    h1 = a_hp * (state[0] + x - x_prev)
    h2 = a_hp * (state[1] + h1 - state[0])
    lp = state[2] + a_lp * (h2 - state[2])
    return jnp.stack([h1, h2, lp]), lp


def health_update(h: HealthState, t, e, r, r1, theta, u, p1, p2, rig, duration) -> HealthState:
    """Add one sample (called in the loop with the *true* plant signals).

    Parameters
    ----------
    t : float
        Time [s].
    e, r, r1 : float
        Error ``r - theta`` [rad], reference [rad] and its speed [rad/s].
    theta : float
        True angle [rad].
    u : float
        Command [rad/s].
    p1, p2 : float
        True chamber pressures [Pa].
    rig : Rig
    duration : float
        Run length [s] (static), which sets the segments.
    """
    lim = health_limits(rig)
    dt = rig.control.sample_time
    u_r = lim["u_per_ref_speed"] * r1
    first = h.n == 0
    p = jnp.maximum(p1, p2)
    p_new = p > h.p_max
    over = (p > lim["p_limit"]) & (h.t_p_over < 0)
    sat = jnp.abs(u) >= lim["u_limit"] * (1.0 - 1e-9)
    stroke = lim["theta_max"] - lim["theta_min"]
    out = ((theta > lim["theta_max"] + 0.5 * stroke) | (theta < lim["theta_min"] - 0.5 * stroke)) & (h.t_th_out < 0)
    ae = jnp.abs(e)
    e_new = ae > h.e_max
    tau_hp = 1.0 / (2.0 * jnp.pi * lim["f_lo"])
    tau_lp = 1.0 / (2.0 * jnp.pi * lim["f_hi"])
    a_hp = tau_hp / (tau_hp + dt)
    a_lp = dt / (tau_lp + dt)
    th0 = jnp.where(first, theta, h.th_first)
    u_prev = jnp.where(first, u, h.prev[0])
    r_prev = jnp.where(first, u_r, h.prev[1])
    fu, bu = _band(h.filt_u, u, u_prev, a_hp, a_lp)
    fr, br = _band(h.filt_r, u_r, r_prev, a_hp, a_lp)
    seg = jnp.clip(jnp.floor(t / duration * N_SEGMENTS).astype(int), 0, N_SEGMENTS - 1)
    # only the current segment's entry is updated (a dynamic slice at an index that
    # depends on t alone, unbatched in a batch); a one-hot product over all segments
    # cost ~4 % of a P0 batch step (docs/performance.md)
    def seg_add(arr, x, op=jnp.add):
        return jax.lax.dynamic_update_index_in_dim(arr, op(jax.lax.dynamic_index_in_dim(arr, seg, keepdims=False), x), seg, 0)

    return HealthState(
        n=h.n + 1.0,
        p_max=jnp.where(p_new, p, h.p_max),
        t_p_max=jnp.where(p_new, t, h.t_p_max),
        t_p_over=jnp.where(over, t, h.t_p_over),
        sat_n=h.sat_n + sat,
        t_sat=jnp.where(sat & (h.t_sat < 0), t, h.t_sat),
        th_min=jnp.minimum(h.th_min, theta),
        th_max=jnp.maximum(h.th_max, theta),
        th_first=th0,
        t_th_out=jnp.where(out, t, h.t_th_out),
        e_max=jnp.where(e_new, ae, h.e_max),
        t_e_max=jnp.where(e_new, t, h.t_e_max),
        r_min=jnp.minimum(h.r_min, r),
        r_max=jnp.maximum(h.r_max, r),
        u2=h.u2 + u * u,
        filt_u=fu,
        filt_r=fr,
        prev=jnp.stack([jnp.asarray(u, float), jnp.asarray(u_r, float)]),
        seg_n=seg_add(h.seg_n, 1.0),
        seg_bu2=seg_add(h.seg_bu2, bu * bu),
        seg_br2=seg_add(h.seg_br2, br * br),
        seg_e2=seg_add(h.seg_e2, e * e),
        seg_bu_max=seg_add(h.seg_bu_max, jnp.abs(bu), jnp.maximum),
        rs2=h.rs2 + (r - th0) ** 2,
    )


def health_finalize(h: HealthState, rig) -> dict:
    """Health figures (a dict of scalars and ``(N_SEGMENTS,)`` arrays) with the limits
    of :func:`health_limits`; judged by :func:`ehra.verdict.judge`."""
    n = jnp.maximum(h.n, 1.0)
    sn = jnp.maximum(h.seg_n, 1.0)
    out = {
        "n": h.n,
        "p_max": h.p_max,
        "t_p_max": h.t_p_max,
        "t_p_over": h.t_p_over,
        "saturated_frac": h.sat_n / n,
        "t_sat": h.t_sat,
        "theta_low": h.th_min,
        "theta_high": h.th_max,
        "theta_first": h.th_first,
        "t_theta_out": h.t_th_out,
        "e_max": h.e_max,
        "t_e_max": h.t_e_max,
        "r_range": h.r_max - h.r_min,
        "u_rms": jnp.sqrt(h.u2 / n),
        "seg_band_u_rms": jnp.sqrt(h.seg_bu2 / sn),
        "seg_band_ref_rms": jnp.sqrt(h.seg_br2 / sn),
        "seg_e_rms": jnp.sqrt(h.seg_e2 / sn),
        "seg_band_u_max": h.seg_bu_max,
        "e_rms": jnp.sqrt(jnp.sum(h.seg_e2) / n),
        "r_rms_from_start": jnp.sqrt(h.rs2 / n),
    }
    lim = health_limits(rig)
    out.update({k: jnp.asarray(v, float) for k, v in lim.items()})
    return out


def health_from_signals(signals: dict, rig, duration: float) -> dict:
    """Health figures from stored full-rate signals (``t, ref, ref_d, theta, u, p1, p2``,
    true values, shape (n,)), via :func:`health_update` (used by the FMU runs)."""
    xs = tuple(jnp.asarray(signals[k], float) for k in ("t", "ref", "ref_d", "theta", "u", "p1", "p2"))

    def body(h, x):
        t, r, r1, th, u, p1, p2 = x
        return health_update(h, t, r - th, r, r1, th, u, p1, p2, rig, duration), None

    h, _ = jax.lax.scan(body, health_init(), xs)
    return {k: np.asarray(v) for k, v in health_finalize(h, rig).items()}
