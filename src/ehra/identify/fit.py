"""Output-error identification of named rig parameters (:func:`identify`).

The residual is the measured minus the simulated signal (:mod:`ehra.identify.model`,
the plant replayed under the measured input), each signal divided by its noise level
``sigma_s``. ``scipy.optimize.least_squares`` (trust-region reflective, bounds, optional
robust loss) minimises it over the scaled parameter vector ``q`` and the initial state
of every shooting segment; the Jacobian comes from JAX (forward mode through the
simulation loop, one ``jvp`` per unknown of a segment).

Multiple shooting: a record is cut into ``m`` equal segments (``segment_duration``; the
last ``n mod m`` samples are dropped); every segment starts from its own unknown state,
and the defect between the end of segment ``j`` and the start of ``j + 1`` is a residual
``sqrt(L) (x_end_j - x0_{j+1}) / s_x`` (``L`` samples per segment, ``s_x`` the state's
noise-equivalent scale: ``sigma_theta`` for the angle, ``sigma_theta w_h`` for the speed,
the pressure noise for a pressure), so at the optimum the segments join to a fraction of
the noise; a segment's error cannot build up over a long or weakly damped record, and
the fit does not get lost in a local minimum of the long single-shooting simulation.
With one segment (default) it is plain single shooting from an unknown initial state.

Noise levels: a first pass uses the base rig's sensor figures (encoder step / sqrt(12),
pressure noise); ``sigma_s`` is then re-estimated as the RMS residual of each signal and
the fit repeated from the first optimum. Covariance of the unknowns:
``s^2 (J^T J)^+`` at the optimum (``s^2`` the weighted residual variance, ``J`` the
weighted Jacobian; the pseudo-inverse keeps an unidentifiable direction from blowing
up the others); the parameters' block of it gives standard deviations, 95 % intervals
(``q +- 1.96 sd``, i.e. multiplicative for a log-scaled parameter) and correlations.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..plant import get_plant
from .data import DataError, Record
from .model import FitModel, SIGNAL_UNITS, param_specs, rig_with, segments_and_jacobian, simulate_segments

__all__ = ["identify", "IdentifyResult", "hydraulic_frequency", "state_from_measurement", "replay", "simulate_command",
           "validation_scores"]

Z95 = 1.959963984540054


def hydraulic_frequency(rig) -> float:
    """Natural frequency of the hydraulic mode at mid stroke [Hz]:
    ``sqrt(D_a^2 beta (1/V01 + 1/V02) / J) / (2 pi)`` (design-model stiffness)."""
    a = rig.actuator
    beta = float(rig.design_bulk_modulus())
    k = float(a.displacement) ** 2 * beta * (1 / float(a.volume_1) + 1 / float(a.volume_2))
    return float(np.sqrt(k / float(a.inertia)) / (2 * np.pi))


def _base_rig_of(base):
    from ..params import Rig
    from ..presets import get_preset

    if isinstance(base, Rig):
        return base
    return get_preset(base or "ehra-rig-v1")


def _sim_rig(rig, plant: str, input_kind: str):
    """The rig the replay runs on: a measured motor speed is the pump speed, so the
    drive model is bypassed (hifi ``effects.drive = False``)."""
    if plant == "hifi" and input_kind == "motor_speed" and rig.effects.drive:
        return dataclasses.replace(rig, effects=dataclasses.replace(rig.effects, drive=False))
    return rig


def _speed_estimate(theta, k, dt, half=5):
    lo, hi = max(0, k - half), min(theta.shape[0] - 1, k + half)
    return 0.0 if hi == lo else float((theta[hi] - theta[lo]) / ((hi - lo) * dt))


def state_from_measurement(plant: str, rig, rec: Record, k: int) -> np.ndarray:
    """A plant state at sample ``k`` of ``rec`` from the measurements: the angle, the
    speed by a central difference over +-5 samples, the pressures measured (else the
    ones holding the load), the motor speed measured (else the input).

    Returns
    -------
    ndarray, shape (n_x,) in the order of the plant's ``state_names``.
    """
    dt = rec.dt
    th = float(rec.theta[k])
    om = _speed_estimate(rec.theta, k, dt)
    tl = float(rec.load_torque[k]) if rec.load_torque is not None else float(rig.load.torque)
    pc = float(rig.valves.charge_pressure)
    if rec.p1 is not None and rec.p2 is not None:
        p1, p2 = float(rec.p1[k]), float(rec.p2[k])
    else:
        dp = tl / float(rig.actuator.displacement)
        p1, p2 = pc + max(dp, 0.0), pc + max(-dp, 0.0)
    if plant == "design":
        return np.array([th, om, float(rig.actuator.displacement) / float(rig.actuator.inertia) * (p1 - p2)])
    wm = float(rec.motor_speed[k]) if rec.motor_speed is not None else float(rec.u[k])
    return np.array([th, om, p1, p2, wm])


def _state_scales(plant: str, rig, sigma: dict) -> tuple[np.ndarray, np.ndarray]:
    """(magnitude scale X for the unknowns, noise-equivalent scale s_x for the defects)."""
    sth = sigma.get("theta", 1e-4)
    sp = sigma.get("dp", sigma.get("p1", 2.5e4))
    wh = 2 * np.pi * hydraulic_frequency(rig)
    ja = float(rig.actuator.displacement) / float(rig.actuator.inertia)
    if plant == "design":
        return np.array([1.0, 1.0, ja * 1e6]), np.array([sth, sth * wh, ja * sp])
    ratio = float(rig.actuator.displacement) / float(rig.pump.displacement)
    return np.array([1.0, 1.0, 1e6, 1e6, 100.0]), np.array([sth, sth * wh, sp, sp, sth * wh * ratio])


def _default_sigma(rig, signals) -> dict:
    s = rig.sensors
    sp = float(s.pressure_noise * s.pressure_full_scale) if s.noise else 1e3
    st = float(s.encoder_step) / np.sqrt(12) if s.quantise else 1e-5
    table = {"theta": st, "p1": max(sp, 1e3), "p2": max(sp, 1e3), "dp": max(np.sqrt(2) * sp, 1e3),
             "motor_speed": 0.1}
    return {k: table[k] for k in signals}


@dataclass
class _Block:
    """One fitted record in segments."""

    rec: Record
    m: int
    L: int
    u: np.ndarray  # (m, L)
    tl: np.ndarray  # (m, L)
    y: np.ndarray  # (m, L, n_s)
    x0: np.ndarray  # (m, n_x) initial guess


def _block(rec: Record, plant: str, rig, signals, seg_samples: int | None) -> _Block:
    n = rec.n
    m = 1 if not seg_samples else max(1, n // int(seg_samples))
    L = n // m
    tl = rec.load_torque if rec.load_torque is not None else np.zeros(n)  # else: the rig's load.torque
    y = np.stack([rec.signal(s) for s in signals], axis=-1)
    x0 = np.stack([state_from_measurement(plant, rig, rec, j * L) for j in range(m)])
    return _Block(rec, m, L, rec.u[: m * L].reshape(m, L), tl[: m * L].reshape(m, L),
                  y[: m * L].reshape(m, L, len(signals)), x0)


@dataclass
class IdentifyResult:
    """What :func:`identify` found.

    Attributes
    ----------
    names : list of str
        Identified parameters (dotted rig paths).
    units : list of str
    initial, estimate, std : ndarray, shape (n_p,)
        Start values, estimates and standard deviations [unit] (std: linearised, the
        delta method for a log-scaled parameter).
    ci95 : ndarray, shape (n_p, 2)
        95 % intervals [unit].
    correlation : ndarray, shape (n_p, n_p)
    rig : Rig
        The base rig with the estimates.
    sigma : dict
        Noise level of every fitted signal at the optimum [its unit].
    identifiability : dict
        Singular values, condition number, flagged pairs and parameters, plain-words notes.
    fit_scores, validation : list of dict
        Per record: fit %, NRMSE, whiteness and input cross-correlation per signal.
    """

    names: list
    units: list
    initial: np.ndarray
    estimate: np.ndarray
    std: np.ndarray
    ci95: np.ndarray
    correlation: np.ndarray
    rig: object
    base_preset: str
    plant: str
    signals: tuple
    sigma: dict
    identifiability: dict
    fit_scores: list
    validation: list
    info: dict = field(default_factory=dict)
    traces: list = field(default_factory=list)  # (label, t, measured dict, simulated dict, u)

    def table(self) -> str:
        """Plain-text table of the estimates."""
        w = max(len(n) for n in self.names)
        lines = [f"{'parameter':<{w}}  {'initial':>11}  {'estimate':>11}  {'95 % interval':>25}  {'rel. sd':>8}  unit"]
        for i, n in enumerate(self.names):
            rel = self.std[i] / abs(self.estimate[i]) if self.estimate[i] else np.inf
            lines.append(f"{n:<{w}}  {self.initial[i]:11.4g}  {self.estimate[i]:11.4g}  "
                         f"[{self.ci95[i, 0]:11.4g}, {self.ci95[i, 1]:11.4g}]  {100 * rel:7.2f}%  {self.units[i]}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "plant": self.plant, "base_preset": self.base_preset, "signals": list(self.signals),
            "parameters": [
                {"name": n, "unit": u, "initial": float(i), "estimate": float(e), "std": float(s),
                 "ci95": [float(c[0]), float(c[1])]}
                for n, u, i, e, s, c in zip(self.names, self.units, self.initial, self.estimate, self.std, self.ci95)
            ],
            "correlation": self.correlation.tolist(),
            "sigma": {k: float(v) for k, v in self.sigma.items()},
            "sigma_units": {k: SIGNAL_UNITS[k] for k in self.sigma},
            "identifiability": self.identifiability,
            "fit": self.fit_scores,
            "validation": self.validation,
            "info": self.info,
        }

    def rig_table(self) -> dict:
        """The run-config table of the identified rig: ``preset``, ``plant`` and
        ``[rig.<component>]`` with the estimates (``ehra run --config`` spelling)."""
        rig: dict = {}
        for n, e in zip(self.names, self.estimate):
            comp, _, fname = n.partition(".")
            rig.setdefault(comp, {})[fname] = float(e)
        return {"preset": self.base_preset, "plant": self.plant, "rig": rig}


class _Problem:
    def __init__(self, model, rig, blocks, sigma, weight_cont, dt_list):
        self.model, self.rig, self.blocks = model, rig, blocks
        self.n_p = len(model.specs)
        self.n_x = model.n_x
        self.dts = dt_list
        self.set_sigma(sigma, weight_cont)
        self.offsets = []
        off = self.n_p
        for b in blocks:
            self.offsets.append(off)
            off += b.m * self.n_x
        self.n_z = off
        self._cache = None

    def set_sigma(self, sigma, weight_cont=10.0):
        self.sigma = dict(sigma)
        self.w = np.array([1.0 / self.sigma[s] for s in self.model.signals])
        self.X, sx = _state_scales(self.model.plant.name, self.rig, self.sigma)
        self.wc = [weight_cont * np.sqrt(b.L) / sx for b in self.blocks]
        self._cache = None

    def z0(self):
        parts = [np.zeros(self.n_p)] + [(b.x0 / self.X).ravel() for b in self.blocks]
        return np.concatenate(parts)

    def split(self, z):
        q = z[: self.n_p]
        xs = [z[o: o + b.m * self.n_x].reshape(b.m, self.n_x) * self.X for o, b in zip(self.offsets, self.blocks)]
        return q, xs

    def residual(self, z):
        q, xs = self.split(z)
        out = []
        for b, x0s, dt, wc in zip(self.blocks, xs, self.dts, self.wc):
            ys, xe = simulate_segments(self.model, self.rig, jnp.asarray(q), jnp.asarray(x0s), b.u, b.tl, dt)
            ys, xe = np.asarray(ys), np.asarray(xe)
            # a diverged simulation (a wild trial step) gives huge residuals: the step is refused
            out.append(np.nan_to_num(((ys - b.y) * self.w).ravel(), nan=1e12, posinf=1e12, neginf=-1e12))
            if b.m > 1:
                out.append(np.nan_to_num(((xe[:-1] - x0s[1:]) * wc).ravel(), nan=1e12, posinf=1e12, neginf=-1e12))
        return np.concatenate(out)

    def jacobian(self, z):
        q, xs = self.split(z)
        rows = []
        n_s = len(self.model.signals)
        for b, x0s, dt, wc, off in zip(self.blocks, xs, self.dts, self.wc, self.offsets):
            _, _, dys, dxe = segments_and_jacobian(self.model, self.rig, jnp.asarray(q), jnp.asarray(x0s), b.u, b.tl, dt)
            dys, dxe = np.asarray(dys), np.asarray(dxe)  # (m, n_p+n_x, L, n_s), (m, n_p+n_x, n_x)
            m, L = b.m, b.L
            J = np.zeros((m * L * n_s + (m - 1) * self.n_x, self.n_z))
            dyw = dys * self.w  # weight per signal
            for j in range(m):
                r0 = j * L * n_s
                blk = dyw[j].reshape(self.n_p + self.n_x, L * n_s).T
                J[r0: r0 + L * n_s, : self.n_p] = blk[:, : self.n_p]
                c0 = off + j * self.n_x
                J[r0: r0 + L * n_s, c0: c0 + self.n_x] = blk[:, self.n_p:] * self.X
            base = m * L * n_s
            for j in range(m - 1):
                r0 = base + j * self.n_x
                d = dxe[j].T  # (n_x, n_p + n_x)
                J[r0: r0 + self.n_x, : self.n_p] = d[:, : self.n_p] * wc[:, None]
                c0 = off + j * self.n_x
                J[r0: r0 + self.n_x, c0: c0 + self.n_x] = d[:, self.n_p:] * self.X * wc[:, None]
                J[r0: r0 + self.n_x, c0 + self.n_x: c0 + 2 * self.n_x] = -np.diag(self.X * wc)
            rows.append(J)
        return np.vstack(rows)

    def data_rows(self):
        """Row mask of the data residuals (not the continuity defects)."""
        masks = []
        n_s = len(self.model.signals)
        for b in self.blocks:
            masks.append(np.ones(b.m * b.L * n_s, bool))
            if b.m > 1:
                masks.append(np.zeros((b.m - 1) * self.n_x, bool))
        return np.concatenate(masks)

    def simulate(self, z):
        """Simulated signals of every block, (n_used, n_s) each, and the end state."""
        q, xs = self.split(z)
        out = []
        for b, x0s, dt in zip(self.blocks, xs, self.dts):
            ys, xe = simulate_segments(self.model, self.rig, jnp.asarray(q), jnp.asarray(x0s), b.u, b.tl, dt)
            out.append((np.asarray(ys).reshape(b.m * b.L, -1), np.asarray(xe)[-1]))
        return out


def replay(model: FitModel, rig, q, rec: Record, x0) -> np.ndarray:
    """Simulated signals ``(n, n_s)`` of a whole record from state ``x0`` (one segment)."""
    tl = rec.load_torque if rec.load_torque is not None else np.zeros(rec.n)
    ys, _ = simulate_segments(model, rig, jnp.asarray(q), jnp.asarray(x0)[None], rec.u[None], tl[None], rec.dt)
    return np.asarray(ys)[0]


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


def _identifiability(names, F_q, corr, rel_sd, fh, corr_limit=0.95, rel_limit=0.5, pair_sd=0.05, skip=()) -> dict:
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


def identify(
    records,
    base="ehra-rig-v1",
    params=("actuator.inertia",),
    *,
    plant: str = "design",
    signals=None,
    segment_duration: float | None = None,
    holdout: float = 0.0,
    validate=(),
    loss: str = "linear",
    f_scale: float = 3.0,
    bounds=None,
    max_nfev: int = 50,
    passes: int = 2,
    warm_start: float | None = 4.0,
    keep_traces: bool = True,
) -> IdentifyResult:
    """Fit the rig parameters ``params`` to logged ``records`` by output error.

    Parameters
    ----------
    records : Record or list of Record
        Fit data (:func:`ehra.identify.load_record`), all with the same input kind.
    base : Rig or str
        Base rig or preset id: start values, the fixed parameters, the noise levels of
        the first pass.
    params : sequence of str
        Dotted rig paths to identify (``actuator.inertia``, ``fluid.bulk_modulus_design``, ...).
    plant : {'design', 'hifi'}
        The model fitted (ehra's own plant).
    signals : sequence of str, optional
        Fitted signals among ``theta, dp, p1, p2, motor_speed`` (default ``theta`` and,
        when every record has both pressures, ``dp``).
    segment_duration : float, optional
        Length of a multiple-shooting segment [s] (default: one segment per record).
    holdout : float
        Fraction (0 to 0.9) of the end of every record kept out of the fit for
        validation (0: none; ``validate`` records are used when given).
    validate : list of Record
        Held-out records for validation (replayed from the initial state fitted to their
        first second, the parameters fixed).
    loss : {'linear', 'soft_l1', 'huber', 'cauchy', 'arctan'}
        ``least_squares`` loss (robust against outliers: the noise levels are then
        re-estimated by the median absolute deviation, and the covariance weights every
        residual by ``sqrt(rho'((r/f_scale)^2))``, the reweighted least-squares weights at
        the optimum: an approximation).
    f_scale : float
        Residual (in noise units) where a robust loss starts to flatten.
    bounds : dict, optional
        ``{name: (lo, hi)}`` [unit].
    max_nfev : int
        Function evaluations per pass.
    passes : int
        Fits with re-estimated noise levels (default 2: the rig's figures, then the residuals').
    warm_start : float or None
        Growing horizon [s]: fit the first ``warm_start`` seconds of every record, then
        4 x as many, ..., each from the previous stage's parameters, then the whole
        records (``None`` or 0: the whole records at once).

    Returns
    -------
    IdentifyResult
    """
    from scipy.optimize import least_squares

    t_start = time.perf_counter()
    rig = _base_rig_of(base)
    records = [records] if isinstance(records, Record) else list(records)
    validate = [validate] if isinstance(validate, Record) else list(validate)
    if not records:
        raise DataError("identify: expected at least one record")
    kinds = {r.input_kind for r in records + validate}
    if len(kinds) > 1:
        raise DataError(f"identify: the records mix input kinds {sorted(kinds)}: expected one")
    input_kind = kinds.pop()
    if plant not in ("design", "hifi"):
        raise ConfigError(f"plant {plant!r}: expected 'design' or 'hifi'")
    if loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
        raise ConfigError(f"loss {loss!r}: expected linear, soft_l1, huber, cauchy or arctan")
    if not (0.0 <= holdout <= 0.9):
        raise ConfigError(f"holdout = {holdout!r}: expected a fraction in [0, 0.9]")
    if signals is None:
        signals = ("theta", "dp") if all(r.p1 is not None and r.p2 is not None for r in records + validate) \
            else ("theta",)
    signals = tuple(signals)
    for s in signals:
        if s not in SIGNAL_UNITS:
            raise ConfigError(f"signal {s!r}: expected one of {list(SIGNAL_UNITS)}")
        for r in records + validate:
            if r.signal(s) is None:
                raise DataError(f"{r.name}: signal {s!r} is fitted but not logged (map its column(s) with --columns)")
    specs = param_specs(rig, list(params), bounds)
    sim_rig = _sim_rig(rig, plant, input_kind)
    loads = {r.load_torque is not None for r in records + validate}
    if len(loads) > 1:
        raise DataError("identify: some records have a load torque column and some do not: expected all or none")
    measured_load = loads.pop()
    if measured_load and "load.torque" in params:
        raise ConfigError("--params load.torque: the records give the load torque (a load_torque column): "
                          "expected it not identified, or the column not mapped")
    model = FitModel(get_plant(plant), specs, signals, len(get_plant(plant).state_names), measured_load)
    fit_recs, held = [], []
    for r in records:
        if holdout > 0 and not validate:
            cut = int(round(r.n * (1 - holdout)))
            if cut < 20 or r.n - cut < 20:
                raise DataError(f"{r.name}: {r.n} samples are too few to hold out {holdout:g} of them")
            fit_recs.append(r.slice(0, cut, f"{r.name} (fit part)"))
            held.append((r.slice(cut, r.n, f"{r.name} (held-out end)"), len(fit_recs) - 1))
        else:
            fit_recs.append(r)
    seg_samples = None
    if segment_duration:
        seg_samples = max(20, int(round(segment_duration / records[0].dt)))
    blocks = [_block(r, plant, sim_rig, signals, seg_samples) for r in fit_recs]
    sigma = _default_sigma(rig, signals)
    # Levenberg-Marquardt (MINPACK) converges in far fewer evaluations than the bounded
    # trust-region methods on the multiple-shooting problems here (docs/identification.md);
    # it takes no bounds or robust loss, so those use scipy's 'dogbox'
    method = "lm" if loss == "linear" and not bounds else "dogbox"
    dts = [r.dt for r in fit_recs]
    nfev, history = 0, []
    q_start = np.zeros(len(specs))

    def solve(prob, z, method, label):
        nonlocal nfev
        lo = np.full(prob.n_z, -np.inf)
        hi = np.full(prob.n_z, np.inf)
        for i, sp in enumerate(specs):
            lo[i] = sp.to_q(sp.lower) if (not sp.log or sp.lower > 0) else -np.inf
            hi[i] = sp.to_q(sp.upper) if np.isfinite(sp.upper) else np.inf
        if method == "lm":
            sol = least_squares(prob.residual, z, jac=prob.jacobian, method="lm", x_scale="jac", max_nfev=max_nfev)
            if np.any(sol.x < lo) or np.any(sol.x > hi):  # left the bounds: again, bounded, from the start
                method = "dogbox"
                nfev += sol.nfev
        if method != "lm":
            sol = least_squares(prob.residual, np.clip(z, lo + 1e-9, hi - 1e-9), jac=prob.jacobian, bounds=(lo, hi),
                                method=method, loss=loss, f_scale=f_scale, x_scale="jac", max_nfev=max_nfev)
        nfev += sol.nfev
        history.append({"pass": label, "method": method, "sigma_used": dict(prob.sigma), "cost": float(sol.cost),
                        "nfev": int(sol.nfev), "status": int(sol.status), "message": str(sol.message)})
        return sol.x, method

    # growing horizon: a long single-shooting replay of an integrating plant has a cost
    # surface full of local minima far from the start; fitting the first warm_start
    # seconds, then 4x as many, ... up to the whole record starts every stage close
    n_warm = int(round(warm_start / fit_recs[0].dt)) if warm_start else 0
    horizons = []
    h = n_warm
    while n_warm and h < min(r.n for r in fit_recs):
        horizons.append(h)
        h *= 4
    for h in horizons:
        sub = [r.slice(0, min(h, r.n)) for r in fit_recs]
        blocks_h = [_block(r, plant, sim_rig, signals, seg_samples) for r in sub]
        if any(b.m > 1 for b in blocks_h):
            _chain_initial_states(model, sim_rig, blocks_h, dts, q_start)
        prob_h = _Problem(model, sim_rig, blocks_h, sigma, 10.0, dts)
        z_h = prob_h.z0()
        z_h[: len(specs)] = q_start
        z_h, _ = solve(prob_h, z_h, method, f"horizon {h * fit_recs[0].dt:g} s")
        q_start = z_h[: len(specs)]
    if any(b.m > 1 for b in blocks):
        _chain_initial_states(model, sim_rig, blocks, dts, q_start)
    prob = _Problem(model, sim_rig, blocks, sigma, 10.0, dts)
    z = prob.z0()
    z[: len(specs)] = q_start
    for p in range(max(1, passes)):
        z, method = solve(prob, z, method, p + 1)
        r = prob.residual(z)
        mask = prob.data_rows()
        n_s = len(signals)
        rs = r[mask].reshape(-1, n_s) / prob.w
        if loss == "linear":
            new_sigma = {s: float(np.sqrt(np.mean(rs[:, i] ** 2))) for i, s in enumerate(signals)}
        else:  # robust: the scale of the bulk of the residuals (MAD), not inflated by outliers
            new_sigma = {s: float(1.4826 * np.median(np.abs(rs[:, i] - np.median(rs[:, i]))))
                         for i, s in enumerate(signals)}
        if p < passes - 1:
            prob.set_sigma({s: max(v, 1e-12) for s, v in new_sigma.items()})
    J = prob.jacobian(z)
    r = prob.residual(z)
    mask = prob.data_rows()
    n_data = int(mask.sum())
    if loss != "linear":
        # a robust loss: rows weighted by sqrt(rho'(z)), z = (r / f_scale)^2, the weights of
        # the iteratively reweighted least squares at the optimum (outliers count little)
        zz = (r / f_scale) ** 2
        d_rho = {"soft_l1": lambda v: 1 / np.sqrt(1 + v), "huber": lambda v: np.where(v <= 1, 1.0, 1 / np.sqrt(v)),
                 "cauchy": lambda v: 1 / (1 + v), "arctan": lambda v: 1 / (1 + v ** 2)}[loss](zz)
        wr = np.sqrt(d_rho)
        J, r = J * wr[:, None], r * wr
    s2 = float(np.sum(r ** 2) / max(n_data - prob.n_z, 1))
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    keep = S > S[0] * 1e-12
    cov_z = s2 * (Vt[keep].T / S[keep] ** 2) @ Vt[keep]
    n_p = len(specs)
    cov_q = cov_z[:n_p, :n_p]
    sd_q = np.sqrt(np.clip(np.diag(cov_q), 0, None))
    # a parameter without effect on the fitted signals (zero Jacobian column) is not
    # determined at all: infinite sd and no interval (the pseudo-inverse would say 0)
    colnorm = np.linalg.norm(J[:, :n_p], axis=0)
    no_effect = colnorm <= 1e-12 * max(colnorm.max(), 1e-300)
    sd_q = np.where(no_effect, np.inf, sd_q)
    q = z[:n_p]
    est = np.array([float(s.to_value(q[i])) for i, s in enumerate(specs)])
    init = np.array([s.initial for s in specs])
    sd = np.array([est[i] * sd_q[i] if s.log else s.scale * sd_q[i] for i, s in enumerate(specs)])
    ci = np.array([[float(s.to_value(q[i] - Z95 * sd_q[i])), float(s.to_value(q[i] + Z95 * sd_q[i]))]
                   if np.isfinite(sd_q[i]) else [np.nan, np.nan] for i, s in enumerate(specs)])
    sd_fin = np.where(no_effect, 0.0, sd_q)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_q / np.outer(sd_fin, sd_fin)
    corr = np.nan_to_num(corr, nan=0.0, posinf=0.0, neginf=0.0)
    np.fill_diagonal(corr, 1.0)
    # information on the parameters with the segment states eliminated (Schur complement)
    try:
        F_q = np.linalg.pinv(cov_q / s2, rcond=1e-14)
    except np.linalg.LinAlgError:  # pragma: no cover
        F_q = np.zeros((n_p, n_p))
    with np.errstate(invalid="ignore"):
        rel_sd = np.where(est != 0, sd / np.abs(np.where(est != 0, est, 1)), np.inf)
    rel_sd = np.where(no_effect, np.inf, rel_sd)
    fh = hydraulic_frequency(rig)
    ident = _identifiability([s.name for s in specs], F_q, corr, rel_sd, fh, skip=set(np.nonzero(no_effect)[0]))
    for i, s in enumerate(specs):
        if no_effect[i]:
            ident["notes"].insert(0, f"{s.name} has no effect on the fitted signals with plant {plant!r} (its "
                                  "Jacobian column is zero): drop it or fit the other plant.")
            ident["identifiable"] = False
    # fitted rig (validated on construction)
    fitted = rig
    for s, v in zip(specs, est):
        from ..params import replace_path

        fitted = replace_path(fitted, s.name, float(v))
    # scores on the fit data and on the held-out data
    fit_scores, val_scores, traces = [], [], []
    sims = prob.simulate(z)
    for b, (ys, xe) in zip(blocks, sims):
        n_used = b.m * b.L
        meas = b.y.reshape(n_used, -1)
        fit_scores.append(validation_scores(b.rec.name, signals, meas, ys, b.rec.u[:n_used]))
        if keep_traces:
            traces.append((b.rec.name, b.rec.t[:n_used], meas, ys, b.rec.u[:n_used]))
    qj = jnp.asarray(q)
    for rec, bi in held:
        b = blocks[bi]
        x_end = sims[bi][1]
        # continue the fitted trajectory over the dropped tail samples into the held-out part
        start = fit_recs[bi].slice(b.m * b.L, fit_recs[bi].n) if b.m * b.L < fit_recs[bi].n else None
        if start is not None and start.n > 0:
            x_end = _advance(model, sim_rig, qj, start, x_end)
        ys = replay(model, sim_rig, qj, rec, x_end)
        meas = np.stack([rec.signal(s) for s in signals], -1)
        val_scores.append(validation_scores(rec.name, signals, meas, ys, rec.u))
        if keep_traces:
            traces.append((rec.name, rec.t, meas, ys, rec.u))
    fitted_sim = _sim_rig(fitted, plant, input_kind)
    for rec in validate:
        x0 = _estimate_x0(model, fitted_sim, rec, prob.sigma)
        ys = replay(model, sim_rig, qj, rec, x0)
        meas = np.stack([rec.signal(s) for s in signals], -1)
        val_scores.append(validation_scores(rec.name, signals, meas, ys, rec.u))
        if keep_traces:
            traces.append((rec.name, rec.t, meas, ys, rec.u))
    info = {
        "nfev": nfev, "passes": history, "samples_fitted": n_data // len(signals), "unknowns": prob.n_z,
        "segments": [b.m for b in blocks], "segment_samples": [b.L for b in blocks],
        "residual_variance": s2, "loss": loss, "input_kind": input_kind, "wall_s": time.perf_counter() - t_start,
        "records": [r.name for r in records], "validation_records": [r.name for r in validate], "holdout": holdout,
    }
    return IdentifyResult(
        names=[s.name for s in specs], units=[s.unit for s in specs], initial=init, estimate=est, std=sd, ci95=ci,
        correlation=corr, rig=fitted, base_preset=rig.preset, plant=plant, signals=signals,
        sigma=dict(prob.sigma), identifiability=ident, fit_scores=fit_scores, validation=val_scores, info=info,
        traces=traces,
    )


def _estimate_x0(model: FitModel, rig, rec: Record, sigma: dict, seconds: float = 1.0) -> np.ndarray:
    """Initial state of a validation record: least squares over the state alone (the
    parameters fixed in ``rig``) on its first ``seconds``, from the measured state; as
    MATLAB's ``compare`` estimates it. A state taken from noisy pressures alone sets the
    open-loop replay off by a lasting angle offset."""
    from scipy.optimize import least_squares

    m0 = model._replace(specs=())
    n = min(rec.n, max(20, int(round(seconds / rec.dt))))
    b = _block(rec.slice(0, n), m0.plant.name, rig, m0.signals, None)
    prob = _Problem(m0, rig, [b], sigma, 10.0, [rec.dt])
    sol = least_squares(prob.residual, prob.z0(), jac=prob.jacobian, method="lm", x_scale="jac", max_nfev=20)
    return prob.split(sol.x)[1][0][0]


def _chain_initial_states(model, rig, blocks, dts, q_start=None):
    """Start values of the segment states: the first from the measurements, every next
    one the end of the previous segment simulated at the start parameters (the chain is
    continuous at the start, the fit then lets the segments part where the data say so)."""
    q0 = jnp.zeros(len(model.specs)) if q_start is None else jnp.asarray(q_start)
    for b, dt in zip(blocks, dts):
        x = b.x0[0]
        for j in range(1, b.m):
            _, xe = simulate_segments(model, rig, q0, jnp.asarray(x)[None], b.u[j - 1: j], b.tl[j - 1: j], dt)
            x = np.asarray(xe)[0]
            b.x0[j] = x


def _advance(model, rig, q, rec: Record, x0):
    tl = rec.load_torque if rec.load_torque is not None else np.zeros(rec.n)
    _, xe = simulate_segments(model, rig, q, jnp.asarray(x0)[None], rec.u[None], tl[None], rec.dt)
    return np.asarray(xe)[0]


def simulate_command(rig, t, u, plant: str = "hifi", load_torque=None, x0=None) -> dict:
    """Open-loop replay of a pump speed command (e.g. ``ehra excite --target pump``).

    Parameters
    ----------
    rig : Rig or str
    t : array, shape (n,)
        Uniform sample times [s].
    u : array, shape (n,)
        Pump speed command [rad/s], held over each sample.
    plant : {'hifi', 'design'}
    load_torque : array (n,) or None
        Load torque [N m] (default: the rig's ``load.torque``).
    x0 : array (n_x,) or None
        Initial state (default: at rest at 0 rad holding the load).

    Returns
    -------
    dict
        ``t`` and the true signals ``theta`` [rad], ``dp``, ``p1``, ``p2`` [Pa],
        ``motor_speed`` [rad/s], each (n,).
    """
    from .model import SIGNALS

    rig = _base_rig_of(rig)
    t = np.asarray(t, float)
    u = np.asarray(u, float)
    pm = get_plant(plant)
    model = FitModel(pm, (), SIGNALS, len(pm.state_names), load_torque is not None)
    tl = np.zeros_like(u) if load_torque is None else np.asarray(load_torque, float)
    if x0 is None:
        x0 = np.asarray(pm.initial_state(rig, 0.0, float(tl[0]) if load_torque is not None else None))
    dt = float(np.median(np.diff(t)))
    ys, _ = simulate_segments(model, rig, jnp.zeros(0), jnp.asarray(x0)[None], u[None], tl[None], dt)
    ys = np.asarray(ys)[0]
    return {"t": t, **{s: ys[:, i] for i, s in enumerate(SIGNALS)}}
