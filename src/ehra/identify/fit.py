"""Output-error identification of named rig parameters (:func:`identify`), in four jobs:

* **setup** (:mod:`ehra.identify.problem`): records checked and cut into shooting
  segments, the scaled unknowns, the weighted residual and its JAX Jacobian;
* **solve** (:mod:`ehra.identify.solve`): the growing-horizon stages and the passes with
  re-estimated noise levels, each with its termination reason, evaluations and cap;
* **uncertainty** (here): ``s^2 (J^T J)^+`` at the optimum (``s^2`` the weighted residual
  variance, ``J`` the weighted Jacobian; the pseudo-inverse keeps an unidentifiable
  direction from blowing up the others); the parameters' block gives standard
  deviations, 95 % intervals (``q +- 1.96 sd``, multiplicative for a log-scaled
  parameter) and correlations;
* **diagnostics and validation** (:mod:`ehra.identify.diagnostics`): fit scores on the fit
  and held-out data, the identifiability report and the adequacy verdict that decides
  whether the intervals are presented as valid.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from .._pool import progress_bar
from ..errors import ConfigError
from ..params import replace_path
from ..plant import get_plant
from .data import DataError, Record
from .diagnostics import adequacy, identifiability, validation_scores
from .model import SIGNAL_UNITS, SIGNALS, FitModel, param_specs, simulate_segments
from .problem import (Problem, _advance, _base_rig_of, _block, _chain_initial_states, _default_sigma, _estimate_x0,
                      _sim_rig, hydraulic_frequency, replay, state_from_measurement)
from .solve import FitError, PassRecord, horizons, run_pass

__all__ = ["identify", "IdentifyResult", "FitError", "hydraulic_frequency", "state_from_measurement", "replay",
           "simulate_command", "validation_scores", "INPUT_SAMPLING"]

Z95 = 1.959963984540054
#: conventions of a measured motor speed input (``--input motor_speed``)
INPUT_SAMPLING = ("point", "mean")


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

    @property
    def converged(self) -> bool:
        """Every pass over the whole records met a tolerance (none stopped at its cap)."""
        return bool(self.info.get("converged", True))

    @property
    def adequacy(self) -> dict:
        """The model-adequacy verdict (:func:`ehra.identify.diagnostics.adequacy`)."""
        return self.info.get("adequacy", {})

    @property
    def intervals_valid(self) -> bool:
        """Converged, residuals without structure, noise as the sensors', no estimate at
        a bound: only then are ``ci95`` 95 % intervals."""
        return bool(self.adequacy.get("intervals_valid", False))

    def table(self) -> str:
        """Plain-text table of the estimates (intervals shown as withheld when not valid)."""
        w = max(len(n) for n in self.names)
        bound = set(self.info.get("at_bound", []))
        lines = [f"{'parameter':<{w}}  {'initial':>11}  {'estimate':>11}  {'95 % interval':>25}  {'rel. sd':>8}  unit"]
        for i, n in enumerate(self.names):
            rel = self.std[i] / abs(self.estimate[i]) if self.estimate[i] else np.inf
            ci = (f"[{self.ci95[i, 0]:11.4g}, {self.ci95[i, 1]:11.4g}]" if self.intervals_valid
                  else f"{'(withheld)':>25}")
            lines.append(f"{n:<{w}}  {self.initial[i]:11.4g}  {self.estimate[i]:11.4g}  {ci}  {100 * rel:7.2f}%  "
                         f"{self.units[i]}" + ("  AT A BOUND" if n in bound else ""))
        return "\n".join(lines)

    def convergence_lines(self) -> list[str]:
        """One line per stage and pass: termination reason, evaluations used and cap."""
        return [PassRecord(**h).summary() for h in self.info.get("passes", [])]

    def to_dict(self) -> dict:
        valid = self.intervals_valid
        bound = set(self.info.get("at_bound", []))
        return {
            "plant": self.plant, "base_preset": self.base_preset, "signals": list(self.signals),
            "converged": self.converged, "intervals_valid": valid,
            "verdict": self.adequacy.get("verdict"),
            "parameters": [
                {"name": n, "unit": u, "initial": float(i), "estimate": float(e), "std": float(s),
                 "ci95": [float(c[0]), float(c[1])] if valid else None,
                 "ci95_if_model_right": [float(c[0]), float(c[1])], "at_bound": n in bound}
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


def _validate_options(plant, loss, holdout, f_scale, max_nfev, passes, warm_start, input_sampling, load_torque):
    """Every option checked before any work (the error names the option and the range)."""
    if plant not in ("design", "hifi"):
        raise ConfigError(f"plant {plant!r}: expected 'design' or 'hifi'")
    if loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
        raise ConfigError(f"loss {loss!r}: expected linear, soft_l1, huber, cauchy or arctan")
    if not (isinstance(holdout, (int, float)) and 0.0 <= holdout <= 0.9):
        raise ConfigError(f"holdout = {holdout!r}: expected a fraction in [0, 0.9]")
    if not (isinstance(f_scale, (int, float)) and np.isfinite(f_scale) and f_scale > 0):
        raise ConfigError(f"f_scale (--f-scale) = {f_scale!r}: expected a finite number > 0 [noise sd]")
    if isinstance(max_nfev, bool) or not isinstance(max_nfev, (int, np.integer)) or max_nfev < 1:
        raise ConfigError(f"max_nfev (--max-nfev) = {max_nfev!r}: expected an integer >= 1 (evaluations per pass)")
    if isinstance(passes, bool) or not isinstance(passes, (int, np.integer)) or passes < 1:
        raise ConfigError(f"passes = {passes!r}: expected an integer >= 1")
    if warm_start is not None and not (np.isfinite(warm_start) and warm_start >= 0):
        raise ConfigError(f"warm_start = {warm_start!r}: expected a duration >= 0 [s] or None")
    if input_sampling not in INPUT_SAMPLING:
        raise ConfigError(f"input_sampling (--input-sampling) {input_sampling!r}: expected one of {list(INPUT_SAMPLING)}")
    if load_torque is not None and not np.isfinite(load_torque):
        raise ConfigError(f"load_torque (--load-torque) = {load_torque!r}: expected a finite torque [N m]")


def _hold_input(rec: Record, sampling: str) -> Record:
    """The value the replay holds over ``[t_k, t_k+1]`` from a measured motor speed:
    ``point`` (the speed at ``t_k``, as ``ehra run`` logs it): the interval mean of a
    linear interpolation, ``(u_k + u_k+1) / 2``; ``mean`` (the mean over the preceding
    interval ``[t_k-1, t_k]``, e.g. an encoder count difference): ``u_k+1``. The last
    sample repeats its value."""
    u = rec.u
    nxt = np.append(u[1:], u[-1])
    return dataclasses.replace(rec, u=0.5 * (u + nxt) if sampling == "point" else nxt)


def _covariance(prob, z, loss, f_scale):
    """Covariance of the unknowns at ``z`` (module docstring), the residual variance,
    the weighted Jacobian and the number of data rows."""
    J = prob.jacobian(z)
    r = prob.residual(z)
    n_data = int(prob.data_rows().sum())
    if loss != "linear":
        # a robust loss: rows weighted by sqrt(rho'(z)), z = (r / f_scale)^2, the weights of
        # the iteratively reweighted least squares at the optimum (outliers count little)
        zz = (r / f_scale) ** 2
        d_rho = {"soft_l1": lambda v: 1 / np.sqrt(1 + v), "huber": lambda v: np.where(v <= 1, 1.0, 1 / np.sqrt(v)),
                 "cauchy": lambda v: 1 / (1 + v), "arctan": lambda v: 1 / (1 + v ** 2)}[loss](zz)
        wr = np.sqrt(d_rho)
        J, r = J * wr[:, None], r * wr
    s2 = float(np.sum(r ** 2) / max(n_data - prob.n_z, 1))
    if not np.all(np.isfinite(J)):
        raise FitError(f"the Jacobian at the optimum is not finite at {prob.values(z)}: no covariance")
    try:
        _, S, Vt = np.linalg.svd(J, full_matrices=False)
    except np.linalg.LinAlgError as exc:
        raise FitError(f"the covariance at the optimum cannot be computed (SVD: {exc}) at parameters "
                       f"{prob.values(z)}: the Jacobian is degenerate (fewer parameters, or a record that excites "
                       "them)") from None
    keep = S > S[0] * 1e-12
    cov_z = s2 * (Vt[keep].T / S[keep] ** 2) @ Vt[keep]
    return cov_z, s2, J, n_data


def _at_bound(specs, q, rtol=1e-6) -> list:
    """Parameters whose estimate sits at (within ``rtol`` in the scaled unknown) a bound."""
    out = []
    for i, s in enumerate(specs):
        lo = s.to_q(s.lower) if (not s.log or s.lower > 0) and np.isfinite(s.lower) else -np.inf
        hi = s.to_q(s.upper) if np.isfinite(s.upper) else np.inf
        span = max(hi - lo, 1.0) if np.isfinite(hi - lo) else 1.0
        if q[i] <= lo + rtol * span or q[i] >= hi - rtol * span:
            out.append(s.name)
    return out


def _sensor_sigma(rig, signals):
    """The sensors' noise figures, or None when the base rig's sensors have neither
    noise nor quantisation (no figure to compare the residuals with)."""
    s = rig.sensors
    if not (s.noise or s.quantise):
        return None
    table = _default_sigma(rig, signals)
    if not s.noise:
        table = {k: v for k, v in table.items() if k == "theta"}
    if not s.quantise:
        table.pop("theta", None)
    table.pop("motor_speed", None)  # no sensor figure for the motor speed
    return table or None


def identify(
    records,
    base="ehra-rig-v1",
    params=("actuator.inertia",),
    *,
    plant: str = "hifi",
    signals=None,
    segment_duration: float | None = None,
    holdout: float = 0.0,
    validate=(),
    loss: str = "linear",
    f_scale: float = 3.0,
    bounds=None,
    max_nfev: int = 50,
    passes: int = 2,
    warm_start: float | None = 1.0,
    horizon_growth: float = 2.0,
    load_torque: float | None = None,
    assume_rig_load: bool = False,
    input_sampling: str = "point",
    progress: bool = False,
    keep_traces: bool = True,
) -> IdentifyResult:
    """Fit the rig parameters ``params`` to logged ``records`` by output error.

    Parameters
    ----------
    records : Record or list of Record
        Fit data (:func:`ehra.identify.load_record`), all with the same input kind.
    base : Rig or str
        Base rig or preset id: start values, the fixed parameters, the noise levels of
        the first pass (and the sensor figures the residuals are compared with).
    params : sequence of str
        Dotted rig paths to identify (``actuator.inertia``, ``fluid.bulk_modulus_design``, ...).
    plant : {'hifi', 'design'}
        The model fitted (ehra's own plant; default hifi, as ``ehra run``).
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
        Residual (in noise units, > 0) where a robust loss starts to flatten.
    bounds : dict, optional
        ``{name: (lo, hi)}`` [unit].
    max_nfev : int
        Function evaluations per stage and pass (>= 1).
    passes : int
        Fits with re-estimated noise levels (default 2: the rig's figures, then the residuals').
    warm_start : float or None
        Growing horizon [s]: fit the first ``warm_start`` seconds of every record, then
        ``horizon_growth`` x as many, ..., each from the previous stage's parameters, then
        the whole records (``None`` or 0: the whole records at once).
    horizon_growth : float
        Factor between the horizons (> 1; default 2).
    load_torque : float, optional
        Constant load torque [N m] for records without a load column.
    assume_rig_load : bool
        Records without a load column take the base rig's ``load.torque`` (without this,
        ``load_torque`` or an identified ``load.torque``, such records are an error).
    input_sampling : {'point', 'mean'}
        A measured motor speed input (``input_kind = "motor_speed"``): sampled at the
        sample time (``point``, as ``ehra run`` logs it) or the mean over the preceding
        sample interval (``mean``); ignored for a command input.
    progress : bool
        A progress bar on stderr (stage, evaluations, cost).

    Returns
    -------
    IdentifyResult

    Raises
    ------
    ConfigError, DataError
        Bad options or records (before any fitting).
    FitError
        The fit diverged (a non-finite simulation or Jacobian, a failed SVD).
    """
    t_start = time.perf_counter()
    _validate_options(plant, loss, holdout, f_scale, max_nfev, passes, warm_start, input_sampling, load_torque)
    if not (np.isfinite(horizon_growth) and horizon_growth > 1):
        raise ConfigError(f"horizon_growth = {horizon_growth!r}: expected a factor > 1")
    # --- setup: records, signals, the load's source, the problem
    rig = _base_rig_of(base)
    records, validate, input_kind, signals = _check_records(records, validate, signals, input_sampling)
    rig, measured_load, assumptions = _load_source(rig, records + validate, params, load_torque, assume_rig_load)
    if input_kind == "motor_speed":
        assumptions.append(f"motor speed input sampled as '{input_sampling}' (held over each sample as "
                           + ("(u_k + u_k+1)/2)" if input_sampling == "point" else "u_k+1)"))
    specs = param_specs(rig, list(params), bounds)
    sim_rig = _sim_rig(rig, plant, input_kind)
    model = FitModel(get_plant(plant), specs, signals, len(get_plant(plant).state_names), measured_load)
    fit_recs, held = _split_holdout(records, validate, holdout)
    seg_samples = max(20, int(round(segment_duration / records[0].dt))) if segment_duration else None
    blocks = [_block(r, plant, sim_rig, signals, seg_samples) for r in fit_recs]

    # --- solve
    prob, z, history = _solve(model, sim_rig, plant, fit_recs, blocks, seg_samples, _default_sigma(rig, signals),
                              loss=loss, f_scale=f_scale, bounds=bounds, max_nfev=max_nfev, passes=passes,
                              warm_start=warm_start, horizon_growth=horizon_growth, progress=progress)
    converged = all(h.converged for h in history if not h.stage)

    # --- uncertainty
    est, sd, ci, corr, ident, s2, n_data = _uncertainty(prob, z, specs, loss, f_scale, rig, plant)
    q = z[: len(specs)]
    init = np.array([s.initial for s in specs])
    fitted = rig
    for s, v in zip(specs, est):
        fitted = replace_path(fitted, s.name, float(v))  # validated on construction

    # --- validation and diagnostics
    fit_scores, val_scores, traces, residuals = _scores(model, sim_rig, fitted, plant, input_kind, prob, z, blocks,
                                                        fit_recs, held, validate, signals, keep_traces)
    at_bound = _at_bound(specs, q)
    adeq = adequacy(fit_scores + val_scores, residuals, dict(prob.sigma), _sensor_sigma(rig, signals),
                    fit_recs[0].dt, plant, [s.name for s in specs], converged, at_bound)
    info = {
        "nfev": sum(h.nfev for h in history), "passes": [h.to_dict() for h in history], "converged": converged,
        "max_nfev": int(max_nfev), "samples_fitted": n_data // len(signals), "unknowns": prob.n_z,
        "segments": [b.m for b in blocks], "segment_samples": [b.L for b in blocks],
        "residual_variance": s2, "loss": loss, "input_kind": input_kind,
        "input_sampling": input_sampling if input_kind == "motor_speed" else None,
        "assumptions": assumptions, "at_bound": at_bound, "adequacy": adeq,
        "wall_s": time.perf_counter() - t_start,
        "records": [r.name for r in records], "validation_records": [r.name for r in validate], "holdout": holdout,
    }
    return IdentifyResult(
        names=[s.name for s in specs], units=[s.unit for s in specs], initial=init, estimate=est, std=sd, ci95=ci,
        correlation=corr, rig=fitted, base_preset=rig.preset, plant=plant, signals=signals,
        sigma=dict(prob.sigma), identifiability=ident, fit_scores=fit_scores, validation=val_scores, info=info,
        traces=traces,
    )


def _check_records(records, validate, signals, input_sampling):
    """Setup, records: (fit records, validation records, their one input kind, the fitted
    signals), a measured motor speed input held as ``input_sampling`` says; bad records
    are a :class:`DataError` naming the record."""
    records = [records] if isinstance(records, Record) else list(records)
    validate = [validate] if isinstance(validate, Record) else list(validate)
    if not records:
        raise DataError("identify: expected at least one record")
    kinds = {r.input_kind for r in records + validate}
    if len(kinds) > 1:
        raise DataError(f"identify: the records mix input kinds {sorted(kinds)}: expected one")
    input_kind = kinds.pop()
    if input_kind == "motor_speed":
        records = [_hold_input(r, input_sampling) for r in records]
        validate = [_hold_input(r, input_sampling) for r in validate]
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
    return records, validate, input_kind, signals


def _load_source(rig, records, params, load_torque, assume_rig_load):
    """Setup, the load: (rig, whether the records measure the load, the stated
    assumptions). Exactly one source of the load torque: a column of every record, the
    ``load_torque`` option, the base rig's (``assume_rig_load``), or ``load.torque``
    among the identified ``params``."""
    loads = {r.load_torque is not None for r in records}
    if len(loads) > 1:
        raise DataError("identify: some records have a load torque column and some do not: expected all or none")
    measured_load = loads.pop()
    assumptions = []
    if measured_load:
        if "load.torque" in params:
            raise ConfigError("--params load.torque: the records give the load torque (a load_torque column): "
                              "expected it not identified, or the column not mapped")
        if load_torque is not None or assume_rig_load:
            raise ConfigError("--load-torque / --assume-rig-load: the records have a load torque column: expected "
                              "one source of the load")
    elif load_torque is not None:
        rig = replace_path(rig, "load.torque", float(load_torque))
        assumptions.append(f"no load column: a constant load of {float(load_torque):g} N m (--load-torque)")
    elif assume_rig_load:
        assumptions.append(f"no load column: the base rig's load.torque {float(rig.load.torque):g} N m assumed "
                           "(--assume-rig-load)")
    elif "load.torque" in params:
        assumptions.append("no load column: a constant load torque identified (load.torque)")
    else:
        raise DataError(
            f"{records[0].name}: no load torque column: expected one mapped (--columns load_torque=COLUMN), or the load "
            "said (--load-torque VALUE [N m], --assume-rig-load for the base rig's "
            f"{float(rig.load.torque):g} N m, or --params ...,load.torque to identify it)")
    return rig, measured_load, assumptions


def _solve(model, sim_rig, plant, fit_recs, blocks, seg_samples, sigma, *, loss, f_scale, bounds, max_nfev, passes,
           warm_start, horizon_growth, progress):
    """Solve: the growing-horizon stages, then the passes over the whole records with
    re-estimated noise levels; (the whole-record problem, its optimum, the stage and
    pass records)."""
    # Levenberg-Marquardt (MINPACK) converges in far fewer evaluations than the bounded
    # trust-region methods on the multiple-shooting problems here (docs/identification.md);
    # it takes no bounds or robust loss, so those use scipy's 'dogbox'
    method = "lm" if loss == "linear" and not bounds else "dogbox"
    signals = model.signals
    dts = [r.dt for r in fit_recs]
    n_warm = int(round(warm_start / fit_recs[0].dt)) if warm_start else 0
    stages = horizons(n_warm, min(r.n for r in fit_recs), horizon_growth)
    bar = progress_bar(max_nfev * (len(stages) + max(1, passes)), "identify", unit="eval") if progress else None
    history = []
    q = np.zeros(len(model.specs))

    def watch(prob, label):
        if bar is not None:
            def on_eval(cost):
                bar.update(1)
                bar.set_postfix_str(f"{label}, cost {cost:.4g}", refresh=False)
            prob.on_eval = on_eval

    try:
        for h in stages:
            sub = [r.slice(0, min(h, r.n)) for r in fit_recs]
            blocks_h = [_block(r, plant, sim_rig, signals, seg_samples) for r in sub]
            if any(b.m > 1 for b in blocks_h):
                _chain_initial_states(model, sim_rig, blocks_h, dts, q)
            prob_h = Problem(model, sim_rig, blocks_h, sigma, 10.0, dts)
            watch(prob_h, f"horizon {h * fit_recs[0].dt:g} s")
            z_h = prob_h.z0()
            z_h[: len(q)] = q
            z_h, _, rec = run_pass(prob_h, z_h, model.specs, method, loss, f_scale, max_nfev,
                                   f"horizon {h * fit_recs[0].dt:g} s", True)
            if bar is not None:
                bar.update(max_nfev - min(rec.nfev, max_nfev))
            history.append(rec)
            q = z_h[: len(q)]
        if any(b.m > 1 for b in blocks):
            _chain_initial_states(model, sim_rig, blocks, dts, q)
        prob = Problem(model, sim_rig, blocks, sigma, 10.0, dts)
        z = prob.z0()
        z[: len(q)] = q
        for p in range(max(1, passes)):
            watch(prob, f"pass {p + 1}")
            z, method, rec = run_pass(prob, z, model.specs, method, loss, f_scale, max_nfev, f"pass {p + 1}", False)
            if bar is not None:
                bar.update(max_nfev - min(rec.nfev, max_nfev))
            history.append(rec)
            if p < passes - 1:
                prob.set_sigma({s: max(v, 1e-12) for s, v in _residual_sigma(prob, z, signals, loss).items()})
    finally:
        if bar is not None:
            bar.close()
    prob.on_eval = None
    return prob, z, history


def _uncertainty(prob, z, specs, loss, f_scale, rig, plant):
    """Estimates, standard deviations, 95 % intervals, correlations and the
    identifiability report at the optimum ``z`` (module docstring)."""
    cov_z, s2, J, n_data = _covariance(prob, z, loss, f_scale)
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
    ident = identifiability([s.name for s in specs], F_q, corr, rel_sd, fh, skip=set(np.nonzero(no_effect)[0]))
    for i, s in enumerate(specs):
        if no_effect[i]:
            ident["notes"].insert(0, f"{s.name} has no effect on the fitted signals with plant {plant!r} (its "
                                  "Jacobian column is zero): drop it or fit the other plant.")
            ident["identifiable"] = False
    return est, sd, ci, corr, ident, s2, n_data


def _split_holdout(records, validate, holdout):
    """(fit records, [(held-out end, index of its fit record)])."""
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
    return fit_recs, held


def _residual_sigma(prob, z, signals, loss) -> dict:
    """Noise level of every signal from the residuals at ``z``: RMS, or with a robust
    loss the scale of their bulk (MAD x 1.4826, not inflated by outliers)."""
    r = prob.residual(z)
    rs = r[prob.data_rows()].reshape(-1, len(signals)) / prob.w
    if loss == "linear":
        return {s: float(np.sqrt(np.mean(rs[:, i] ** 2))) for i, s in enumerate(signals)}
    return {s: float(1.4826 * np.median(np.abs(rs[:, i] - np.median(rs[:, i])))) for i, s in enumerate(signals)}


def _scores(model, sim_rig, fitted, plant, input_kind, prob, z, blocks, fit_recs, held, validate, signals,
            keep_traces):
    """Fit scores on the fit data and validation scores on the held-out data; the
    traces and the residuals of every record (fit first)."""
    fit_scores, val_scores, traces, residuals = [], [], [], []
    sims = prob.simulate(z)
    for b, (ys, xe) in zip(blocks, sims):
        n_used = b.m * b.L
        meas = b.y.reshape(n_used, -1)
        fit_scores.append(validation_scores(b.rec.name, signals, meas, ys, b.rec.u[:n_used]))
        residuals.append(meas - ys)
        if keep_traces:
            traces.append((b.rec.name, b.rec.t[:n_used], meas, ys, b.rec.u[:n_used]))
    qj = jnp.asarray(z[: len(model.specs)])

    def check(ys, name):
        if not np.all(np.isfinite(ys)):
            raise FitError(f"the replay of {name} with the estimates is not finite: the estimates "
                           f"{prob.values(z)} do not give a stable model of that record")

    for rec, bi in held:
        b = blocks[bi]
        x_end = sims[bi][1]
        # continue the fitted trajectory over the dropped tail samples into the held-out part
        start = fit_recs[bi].slice(b.m * b.L, fit_recs[bi].n) if b.m * b.L < fit_recs[bi].n else None
        if start is not None and start.n > 0:
            x_end = _advance(model, sim_rig, qj, start, x_end)
        ys = replay(model, sim_rig, qj, rec, x_end)
        check(ys, rec.name)
        meas = np.stack([rec.signal(s) for s in signals], -1)
        val_scores.append(validation_scores(rec.name, signals, meas, ys, rec.u))
        residuals.append(meas - ys)
        if keep_traces:
            traces.append((rec.name, rec.t, meas, ys, rec.u))
    fitted_sim = _sim_rig(fitted, plant, input_kind)
    for rec in validate:
        x0 = _estimate_x0(model, fitted_sim, rec, prob.sigma)
        ys = replay(model, sim_rig, qj, rec, x0)
        check(ys, rec.name)
        meas = np.stack([rec.signal(s) for s in signals], -1)
        val_scores.append(validation_scores(rec.name, signals, meas, ys, rec.u))
        residuals.append(meas - ys)
        if keep_traces:
            traces.append((rec.name, rec.t, meas, ys, rec.u))
    return fit_scores, val_scores, traces, residuals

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
