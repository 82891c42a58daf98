"""Diagnostics of a finished fit: validation scores (fit %, whiteness, independence
of the input), the identifiability report, and the model-adequacy verdict that decides
whether the 95 % intervals are presented as valid."""

from __future__ import annotations

import numpy as np

from .model import SIGNAL_UNITS

__all__ = ["validation_scores", "identifiability", "adequacy", "residual_band", "NOISE_FACTOR", "STRUCTURE_LIMIT"]


def _xcorr(a, b, lags):
    a = a - a.mean()
    b = b - b.mean()
    n = a.shape[0]
    den = np.sqrt(np.dot(a, a) * np.dot(b, b)) or 1.0
    out = []
    for k in lags:
        if k >= 0:
            out.append(np.dot(a[k:], b[: n - k]) / den)
        else:
            out.append(np.dot(a[: n + k], b[-k:]) / den)
    return np.array(out)


def validation_scores(label, signals, measured: np.ndarray, simulated: np.ndarray, u: np.ndarray,
                      max_lag: int = 25) -> dict:
    """Fit %, NRMSE, whiteness and input cross-correlation of every signal.

    ``fit % = 100 (1 - |y - y_sim| / |y - mean(y)|)`` (as MATLAB's ``compare``);
    ``NRMSE = rms(y - y_sim) / std(y)``; whiteness: the residual's autocorrelation at
    lags 1..``max_lag`` against the 99 % band ``+-2.58/sqrt(N)`` (white: every lag inside);
    independence: the cross-correlation of residual and input at lags ``-max_lag..max_lag``
    against the same band."""
    n = measured.shape[0]
    bound = 2.576 / np.sqrt(n)
    out = {"record": label, "samples": int(n), "band_99": float(bound), "signals": {}}
    for i, s in enumerate(signals):
        y, ys = measured[:, i], simulated[:, i]
        e = y - ys
        spread = np.linalg.norm(y - y.mean()) or 1.0
        ac = _xcorr(e, e, range(1, max_lag + 1))
        xc = _xcorr(e, u, range(-max_lag, max_lag + 1))
        out["signals"][s] = {
            "fit_percent": float(100 * (1 - np.linalg.norm(e) / spread)),
            "nrmse": float(np.sqrt(np.mean(e ** 2)) / (np.std(y) or 1.0)),
            "rms_error": float(np.sqrt(np.mean(e ** 2))), "unit": SIGNAL_UNITS[s],
            "autocorr_max": float(np.max(np.abs(ac))), "autocorr_outside": int(np.sum(np.abs(ac) > bound)),
            "white": bool(np.all(np.abs(ac) <= bound)),
            "xcorr_input_max": float(np.max(np.abs(xc))), "xcorr_input_outside": int(np.sum(np.abs(xc) > bound)),
            "independent_of_input": bool(np.all(np.abs(xc) <= bound)),
            "autocorr": ac.tolist(),
        }
    return out


_ADVICE = [
    ({"bulk_modulus", "volume", "air_fraction"},
     "the data see the hydraulic stiffness beta (1/V1 + 1/V2) and hardly beta and the volumes apart: excite over a "
     "large part of the stroke (the volumes change with the angle, beta does not) or fix the volumes from the "
     "drawing"),
    ({"inertia", "bulk_modulus"},
     "put energy around the hydraulic resonance ({fh:.0f} Hz) and log the pressures: far below it the motion "
     "depends on D_p/D_a only, at it on J and the stiffness together"),
    ({"inertia", "volume"},
     "put energy around the hydraulic resonance ({fh:.0f} Hz) and log the pressures"),
    ({"internal_leakage", "volumetric_efficiency"},
     "actuator and pump leakage are both a flow proportional to the pressure difference: they are separable only "
     "with the pump's own leakage measured (or fixed from its datasheet)"),
    ({"internal_leakage", "viscous"},
     "hold steady speeds at several loads: viscous friction grows with the speed, leakage with the pressure"),
    ({"coulomb", "breakaway", "stribeck"},
     "include slow constant-speed moves and speed reversals (the friction curve at low speed)"),
    ({"displacement"},
     "the pump and actuator displacements enter mainly as their ratio: fix one of them from the datasheet"),
]


def _advice(a: str, b: str, fh: float) -> str:
    fa, fb = a.rpartition(".")[2], b.rpartition(".")[2]
    for keys, text in _ADVICE:
        hit_a = any(k in fa for k in keys)
        hit_b = any(k in fb for k in keys)
        if hit_a and hit_b and (len(keys) == 1 or not any(k in fa and k in fb for k in keys) or fa == fb):
            return text.format(fh=fh)
    return ("these parameters change the measured signals in nearly the same way: a wider band, a larger amplitude, "
            "more measured signals (the pressures) or fixing one of them separates them")


def identifiability(names, F_q, corr, rel_sd, fh, corr_limit=0.95, rel_limit=0.5, pair_sd=0.05, skip=()) -> dict:
    """Plain-words report from the parameters' Fisher information ``F_q`` (scaled).

    A pair is *not separable* when its correlation is at least ``corr_limit`` in
    magnitude and one of the two has a relative sd of ``pair_sd`` or more (a correlated
    pair whose members are both determined to a few percent is reported as such); a
    parameter is *poorly determined* when its relative sd exceeds ``rel_limit``."""
    evals, evecs = np.linalg.eigh(F_q)
    evals = np.clip(evals, 0.0, None)
    sv = np.sqrt(evals)[::-1]
    evecs = evecs[:, ::-1]
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    notes, pairs, weak = [], [], []
    n = len(names)
    for i in range(n):
        for j in range(i + 1, n):
            if abs(corr[i, j]) >= corr_limit and max(rel_sd[i], rel_sd[j]) < pair_sd:
                notes.append(f"{names[i]} and {names[j]} are correlated ({corr[i, j]:+.4f}) but both are determined "
                             f"(relative sd {100 * rel_sd[i]:.2g} % and {100 * rel_sd[j]:.2g} %).")
            elif abs(corr[i, j]) >= corr_limit:
                how = "together" if corr[i, j] > 0 else "against each other"
                pairs.append({"a": names[i], "b": names[j], "correlation": float(corr[i, j]),
                              "advice": _advice(names[i], names[j], fh)})
                notes.append(f"{names[i]} and {names[j]} cannot be told apart by these data (correlation "
                             f"{corr[i, j]:+.4f}: their estimates move {how}); {_advice(names[i], names[j], fh)}.")
    for i in range(n):
        if i in skip:
            weak.append({"name": names[i], "relative_sd": None, "no_effect": True})
        elif not np.isfinite(rel_sd[i]) or rel_sd[i] > rel_limit:
            weak.append({"name": names[i], "relative_sd": float(rel_sd[i]) if np.isfinite(rel_sd[i]) else None})
            notes.append(f"{names[i]} is poorly determined (relative standard deviation "
                         f"{100 * rel_sd[i]:.0f} %): the data carry little information on it.")
    small = evecs[:, -1]
    direction = " ".join(f"{c:+.2f} ln({names[k]})" for k, c in sorted(enumerate(small), key=lambda kc: -abs(kc[1]))
                         if abs(c) > 0.1)
    if not pairs and not weak:
        notes.append(f"every parameter is identifiable from these data (no correlation above {corr_limit}, every "
                     f"relative sd below {100 * rel_limit:.0f} %).")
    notes.append(f"weakest direction (smallest singular value {sv[-1]:.3g}, condition number {cond:.3g}): {direction}.")
    return {"singular_values": sv.tolist(), "condition_number": cond, "weakest_direction": small.tolist(),
            "collinear_pairs": pairs, "poorly_determined": weak, "identifiable": not pairs and not weak,
            "notes": notes, "hydraulic_frequency_hz": fh, "correlation_limit": corr_limit,
            "relative_sd_limit": rel_limit, "pair_sd_limit": pair_sd}




#: the re-estimated noise of a signal may be at most this factor off the sensor figure
#: (encoder step / sqrt(12), pressure noise x full scale) for the intervals to be valid
NOISE_FACTOR = 2.0
#: a residual is *structured* when its autocorrelation (lags 1-25) or its
#: cross-correlation with the input (lags -25..25) reaches this magnitude: a fixed effect
#: size, not the 99 % band, which on 10^4 samples already flags the encoder's
#: quantisation error following a slow motion (0.03-0.10 on a correct model, measured)
STRUCTURE_LIMIT = 0.3

#: structural parameters worth freeing, by plant, in the order suggested (what each
#: stands for); those already fitted are left out
_STRUCTURAL = {
    "hifi": [("valves.check_area", "check-valve rating"), ("valves.relief_rated_flow", "relief-valve rating"),
             ("pump.volumetric_efficiency", "pump leakage"), ("drive.time_constant", "drive lag"),
             ("friction.coulomb", "Coulomb friction"), ("friction.viscous", "viscous friction"),
             ("fluid.air_fraction", "entrained air"), ("actuator.internal_leakage", "actuator leakage")],
    "design": [("actuator.internal_leakage", "leakage (the design model's only one)"),
               ("friction.viscous", "viscous friction"), ("fluid.bulk_modulus_design", "stiffness")],
}


def residual_band(e: np.ndarray, dt: float, floor_sigma: float | None = None, share: float = 0.8) -> dict:
    """Frequency band holding ``share`` of the residual's power above a white floor.

    Welch spectrum of ``e`` (one-sided); the floor is a white noise of sd ``floor_sigma``
    (``2 sigma^2 dt``), or the median of the spectrum's upper half without one; the band
    runs from the 10 % to the 90 % point of the cumulative excess power (``share = 0.8``).
    Returns ``{"f_low_hz", "f_high_hz", "excess_share"}`` (the excess power's share of
    the residual's power)."""
    from scipy.signal import welch

    e = np.asarray(e, float) - np.mean(e)
    n = e.shape[0]
    f, p = welch(e, fs=1.0 / dt, nperseg=min(n, 2048))
    floor = 2.0 * floor_sigma ** 2 * dt if floor_sigma else float(np.median(p[len(p) // 2:]))
    excess = np.clip(p - floor, 0.0, None)
    total = float(np.sum(p)) or 1.0
    if not np.any(excess > 0):
        return {"f_low_hz": None, "f_high_hz": None, "excess_share": 0.0, "f_resolution_hz": float(f[1])}
    c = np.cumsum(excess) / np.sum(excess)
    lo_q, hi_q = (1 - share) / 2, 1 - (1 - share) / 2
    return {"f_low_hz": float(f[np.searchsorted(c, lo_q)]), "f_high_hz": float(f[min(np.searchsorted(c, hi_q),
                                                                                          len(f) - 1)]),
            "excess_share": float(np.sum(excess) / total), "f_resolution_hz": float(f[1])}


def adequacy(scores: list, residuals: list, sigma: dict, sensor_sigma: dict | None, dt: float, plant: str,
             fitted: list, converged: bool, at_bound: list) -> dict:
    """Whether the model explains the data, and so whether the intervals are valid.

    Parameters
    ----------
    scores : list of dict
        :func:`validation_scores` of every record (fit and held out).
    residuals : list of ndarray (n, n_s)
        Measured minus simulated, the same records.
    sigma : dict
        Re-estimated noise of every signal.
    sensor_sigma : dict or None
        The sensors' figures (None: the base rig's sensors have noise and quantisation
        off, so there is no figure to compare with).
    plant : str
    fitted : list of str
        The identified parameters (left out of the suggestions).
    converged : bool
    at_bound : list of str
        Parameters whose estimate sits at a bound.

    Returns
    -------
    dict
        ``intervals_valid``, ``verdict`` (one line), ``problems`` (plain words),
        ``structured`` (per record and signal: correlation, band), ``noise_ratio``,
        ``suggest`` (structural parameters to free), the limits used.
    """
    problems, structured = [], []
    for sc, res in zip(scores, residuals):
        for k, (s, v) in enumerate(sc["signals"].items()):
            if v["autocorr_max"] >= STRUCTURE_LIMIT or v["xcorr_input_max"] >= STRUCTURE_LIMIT:
                floor = sensor_sigma.get(s) if sensor_sigma else None
                band = residual_band(res[:, k], dt, floor)
                structured.append({"record": sc["record"], "signal": s, "autocorr_max": v["autocorr_max"],
                                   "xcorr_input_max": v["xcorr_input_max"], **band})
    for st in structured:
        band = ""
        if st["f_low_hz"] is not None:
            top = max(st["f_high_hz"], st["f_resolution_hz"])
            where = (f"below {top:.3g} Hz" + (" (a drift or slow error)" if top <= 2.0 else "")
                     if st["f_low_hz"] <= st["f_resolution_hz"] else
                     f"between {st['f_low_hz']:.3g} and {st['f_high_hz']:.3g} Hz")
            band = f", its excess power ({100 * st['excess_share']:.0f} % of the residual's) {where}"
        problems.append(f"the {st['signal']} residual of {st['record']} is structured (autocorrelation up to "
                        f"{st['autocorr_max']:.2f}, correlation with the input up to {st['xcorr_input_max']:.2f}; "
                        f"limit {STRUCTURE_LIMIT}){band}")
    ratio = {}
    if sensor_sigma:
        for s, v in sigma.items():
            if s in sensor_sigma and sensor_sigma[s] > 0:
                ratio[s] = float(v / sensor_sigma[s])
                if not (1 / NOISE_FACTOR <= ratio[s] <= NOISE_FACTOR):
                    problems.append(f"the {s} noise re-estimated from the residuals is {ratio[s]:.3g} x the sensor "
                                    f"figure ({v:.4g} against {sensor_sigma[s]:.4g} {SIGNAL_UNITS[s]}; allowed within "
                                    f"a factor {NOISE_FACTOR:g})")
    explained = not problems
    if not converged:
        problems.insert(0, "the fit did not converge (a pass over the whole records stopped at its evaluation cap)")
    for name in at_bound:
        problems.append(f"{name} sits at a bound of its search range: its interval is one-sided, not a 95 % interval")
    fitted = set(fitted)
    suggest = [{"name": n, "what": w} for n, w in _STRUCTURAL.get(plant, []) if n not in fitted][:4]
    valid = not problems
    if valid:
        verdict = (f"intervals valid: converged, residuals without structure (correlations below {STRUCTURE_LIMIT}) "
                   f"and noise within {NOISE_FACTOR:g} x the sensor figures" +
                   ("" if sensor_sigma else " (not checked: the base rig's sensors have no noise figures)"))
    elif not explained:
        names = ", ".join(f"{s['name']} ({s['what']})" for s in suggest)
        verdict = ("the model does not explain the data: intervals withheld (they assume white residuals of the "
                   "sensors' size and would be too narrow by an unknown factor)" +
                   (f"; free structural parameters, e.g. {names}" if names else "") +
                   ("; or fit --plant hifi (the design model has no pump leakage, Coulomb friction or drive lag)"
                    if plant == "design" else ""))
    else:
        verdict = "intervals withheld: " + "; ".join(problems)
    return {"intervals_valid": valid, "model_explains_data": explained, "verdict": verdict, "problems": problems,
            "structured": structured, "noise_ratio": ratio, "suggest": suggest if not explained else [],
            "noise_factor": NOISE_FACTOR, "structure_limit": STRUCTURE_LIMIT}
