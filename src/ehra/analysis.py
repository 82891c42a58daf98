"""Analyses of a run's full-rate signals for the paper's claims (pure NumPy).

Below both :mod:`ehra.studies.reproduce` (which runs the study and writes the tables) and
:mod:`ehra.report` (which draws them), so neither imports the other for them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "ESTIMATED_STATES",
    "claim_position",
    "true_states",
    "claim_estimation",
    "rmse_per_iteration",
    "error_share_near",
]

#: estimated state -> (diagnostic signal, how the true value is formed, unit)
ESTIMATED_STATES = {
    "theta": ("ctrl_theta_hat", "theta", "rad"),
    "omega": ("ctrl_omega_hat", "omega", "rad/s"),
    "a34": ("ctrl_a34_hat", "(D_a/J)(P1 - P2)", "rad/s^2"),
}


def claim_position(t, ref, theta, skip_s: float, step_times=(), exclusion_s: float = 1.0, duration=None) -> dict:
    """Claim 1: ``max |e|`` after ``skip_s``, relative to the peak reference.

    Parameters
    ----------
    t, ref, theta : ndarray, shape (n,)
        Time [s], reference and true angle [rad] at every control step.
    skip_s : float
        Samples with ``t < skip_s`` are ignored [s].
    step_times : sequence of float
        Load-step instants [s]; the ``excluding`` figure also ignores
        ``[t_s, t_s + exclusion_s)`` after each of them.
    exclusion_s : float
        Length of the window ignored after each load step [s].

    Returns
    -------
    dict
        ``peak_ref_rad``; ``strict_pct`` and ``excluding_load_steps_pct`` (100 max|e| /
        peak|r|, None where no sample is left); ``strict_max_abs_err_rad``,
        ``excluding_max_abs_err_rad``; ``n_strict``, ``n_excluding`` (samples used).
    """
    t = np.asarray(t, float)
    e = np.abs(np.asarray(ref, float) - np.asarray(theta, float))
    peak = float(np.max(np.abs(ref)))
    strict = t >= skip_s - 1e-12
    excl = strict.copy()
    end = float(t[-1]) if duration is None else float(duration)
    used_steps = [float(ts) for ts in step_times if ts <= end]
    for ts in used_steps:
        excl &= ~((t >= ts - 1e-12) & (t < ts + exclusion_s - 1e-12))

    def figure(mask):
        if not np.any(mask):
            return None, None
        m = float(np.max(e[mask]))
        return m, 100.0 * m / peak if peak > 0 else math.inf

    m_s, p_s = figure(strict)
    m_x, p_x = figure(excl)
    return {
        "peak_ref_rad": peak,
        "strict_max_abs_err_rad": m_s,
        "strict_pct": p_s,
        "excluding_max_abs_err_rad": m_x,
        "excluding_load_steps_pct": p_x,
        "n_strict": int(np.sum(strict)),
        "n_excluding": int(np.sum(excl)),
        "load_steps_in_run_s": used_steps,
    }


def true_states(signals: dict, rig) -> dict:
    """True values of the estimated states from plant signals (arrays (n,))."""
    scale = float(rig.actuator.displacement) / float(rig.actuator.inertia)
    return {
        "theta": np.asarray(signals["theta"], float),
        "omega": np.asarray(signals["omega"], float),
        "a34": scale * (np.asarray(signals["p1"], float) - np.asarray(signals["p2"], float)),
    }


def claim_estimation(signals: dict, rig, skip_s: float) -> dict:
    """Claim 2: ``max |est - true| / max |true|`` over ``t > skip_s`` per estimated state.

    The estimate recorded at control step ``k`` (after the controller's update with the
    measurement of ``t_k``) is compared with the true state at ``t_k``.

    Returns
    -------
    dict
        ``{state: {"max_abs_err", "max_abs_true", "pct", "unit"}}`` for every state of
        :data:`ESTIMATED_STATES` whose diagnostic signal is present (empty if none).
    """
    t = np.asarray(signals["t"], float)
    mask = t > skip_s + 1e-12
    truth = true_states(signals, rig)
    out = {}
    for state, (sig, _, unit) in ESTIMATED_STATES.items():
        if sig not in signals or not np.any(mask):
            continue
        err = np.abs(np.asarray(signals[sig], float) - truth[state])[mask]
        ref = float(np.max(np.abs(truth[state][mask])))
        m = float(np.max(err))
        out[state] = {
            "max_abs_err": m,
            "max_abs_true": ref,
            "pct": 100.0 * m / ref if ref > 0 else math.inf,
            "unit": unit,
        }
    return out


def rmse_per_iteration(t, ref, theta, period) -> dict:
    """RMSE of each full iteration (period) of a periodic reference.

    Returns
    -------
    dict
        ``period_s`` and ``rmse_rad`` (list, one per complete period; empty if the
        reference is not periodic or no period fits in the run).
    """
    if period is None or not period > 0:
        return {"period_s": None, "rmse_rad": []}
    t = np.asarray(t, float)
    e = np.asarray(ref, float) - np.asarray(theta, float)
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    n_per = int(round(period / dt))
    n_iter = t.size // n_per if n_per > 0 else 0
    vals = [float(np.sqrt(np.mean(e[i * n_per : (i + 1) * n_per] ** 2))) for i in range(n_iter)]
    return {"period_s": float(period), "rmse_rad": vals}


def error_share_near(t, err, frequency, skip_s: float = 0.0, rel_band: float = 0.1):
    """Fraction of the tracking-error variance within ``frequency (1 +- rel_band)`` [Hz].

    Hann-windowed periodogram of ``err`` (mean removed) over ``t >= skip_s``. Used to say
    how much of an error comes from a sinusoidal disturbance torque that is not periodic
    with the reference (so a learning controller cannot remove it).

    Returns
    -------
    float or None
        Share in [0, 1]; None if fewer than 256 samples are left or ``frequency`` is not
        resolved by the window.
    """
    t = np.asarray(t, float)
    x = np.asarray(err, float)[t >= skip_s]
    if x.size < 256 or not frequency or frequency <= 0:
        return None
    dt = float(t[1] - t[0])
    if 1.0 / (x.size * dt) > rel_band * frequency:
        return None
    x = x - x.mean()
    p = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    f = np.fft.rfftfreq(x.size, dt)
    total = p[1:].sum()
    if total <= 0:
        return None
    band = (f >= frequency * (1 - rel_band)) & (f <= frequency * (1 + rel_band))
    return float(p[band].sum() / total)
