"""Setting up an output-error fit: records cut into shooting segments, the scaled
unknowns (parameters and segment initial states), the weighted residual and its JAX
Jacobian (:class:`Problem`), and the state helpers (a state read off the measurements,
the chained segment starts, the replay of a whole record).

The residual is the measured minus the simulated signal (:mod:`ehra.identify.model`),
each signal divided by its noise level ``sigma_s``; with several segments the defect
between the end of segment ``j`` and the start of ``j + 1`` is a residual
``w_c sqrt(L) (x_end_j - x0_{j+1}) / s_x`` (``L`` samples per segment, ``s_x`` the state's
noise-equivalent scale, ``w_c = 10``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..scenario import resolve_rig
from .data import Record
from .model import FitModel, segments_and_jacobian, simulate_segments

__all__ = ["Problem", "NonFinite", "hydraulic_frequency", "state_from_measurement", "replay"]


def hydraulic_frequency(rig) -> float:
    """Natural frequency of the hydraulic mode at mid stroke [Hz]:
    ``sqrt(D_a^2 beta (1/V01 + 1/V02) / J) / (2 pi)`` (design-model stiffness)."""
    a = rig.actuator
    beta = float(rig.design_bulk_modulus())
    k = float(a.displacement) ** 2 * beta * (1 / float(a.volume_1) + 1 / float(a.volume_2))
    return float(np.sqrt(k / float(a.inertia)) / (2 * np.pi))


def _base_rig_of(base):
    return resolve_rig(base or None, where="base")  # a Rig, a preset name, or None/"" (the default)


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


class NonFinite(Exception):
    """A non-finite Jacobian at an accepted point (``args[0]``: where, as :meth:`Problem._nonfinite`)."""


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


class Problem:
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
        self.on_eval = None  # called with the cost after every residual evaluation (progress)
        self.last_nonfinite = None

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

    def values(self, z) -> dict:
        """``{parameter: value}`` at the scaled unknowns ``z`` [unit]."""
        return {s.name: float(s.to_value(z[i])) for i, s in enumerate(self.model.specs)}

    def _nonfinite(self, z, ys, b, what):
        """Where a simulation went non-finite: the signal, the time, the parameters."""
        bad = ~np.isfinite(ys.reshape(-1, ys.shape[-1]))
        rows, cols = np.nonzero(bad)
        k = int(rows.min()) if rows.size else 0
        sig = self.model.signals[int(cols[rows == k][0])] if rows.size else "the state"
        return {"what": what, "signal": sig, "record": b.rec.name, "time_s": float(b.rec.t[min(k, b.rec.n - 1)]),
                "parameters": self.values(z), "q": np.array(z[: self.n_p], float)}

    def residual(self, z):
        q, xs = self.split(z)
        out = []
        self.last_nonfinite = None
        for b, x0s, dt, wc in zip(self.blocks, xs, self.dts, self.wc):
            ys, xe = simulate_segments(self.model, self.rig, jnp.asarray(q), jnp.asarray(x0s), b.u, b.tl, dt)
            ys, xe = np.asarray(ys), np.asarray(xe)
            if not (np.all(np.isfinite(ys)) and np.all(np.isfinite(xe))):
                self.last_nonfinite = self._nonfinite(z, ys, b, "simulation")
            # a diverged simulation (a wild trial step) gives huge residuals: the step is
            # refused; at an accepted point the solver stops on it (solve.py)
            out.append(np.nan_to_num(((ys - b.y) * self.w).ravel(), nan=1e12, posinf=1e12, neginf=-1e12))
            if b.m > 1:
                out.append(np.nan_to_num(((xe[:-1] - x0s[1:]) * wc).ravel(), nan=1e12, posinf=1e12, neginf=-1e12))
        r = np.concatenate(out)
        if self.on_eval is not None:
            self.on_eval(0.5 * float(r @ r))
        return r

    def jacobian(self, z):
        q, xs = self.split(z)
        rows = []
        n_s = len(self.model.signals)
        for b, x0s, dt, wc, off in zip(self.blocks, xs, self.dts, self.wc, self.offsets):
            _, _, dys, dxe = segments_and_jacobian(self.model, self.rig, jnp.asarray(q), jnp.asarray(x0s), b.u, b.tl, dt)
            dys, dxe = np.asarray(dys), np.asarray(dxe)  # (m, n_p+n_x, L, n_s), (m, n_p+n_x, n_x)
            if not (np.all(np.isfinite(dys)) and np.all(np.isfinite(dxe))):
                where = np.where(np.all(np.isfinite(dys), axis=1), 0.0, np.nan)  # (m, L, n_s)
                raise NonFinite(self._nonfinite(z, where, b, "Jacobian"))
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



def _estimate_x0(model: FitModel, rig, rec: Record, sigma: dict, seconds: float = 1.0) -> np.ndarray:
    """Initial state of a validation record: least squares over the state alone (the
    parameters fixed in ``rig``) on its first ``seconds``, from the measured state; as
    MATLAB's ``compare`` estimates it. A state taken from noisy pressures alone sets the
    open-loop replay off by a lasting angle offset."""
    from scipy.optimize import least_squares

    m0 = model._replace(specs=())
    n = min(rec.n, max(20, int(round(seconds / rec.dt))))
    b = _block(rec.slice(0, n), m0.plant.name, rig, m0.signals, None)
    prob = Problem(m0, rig, [b], sigma, 10.0, [rec.dt])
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


