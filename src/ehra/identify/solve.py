"""Solving an output-error fit: the growing-horizon stages, the passes with re-estimated
noise levels, what each of them stopped on, and a fit that diverges as a clear error.

Every call of ``scipy.optimize.least_squares`` becomes a :class:`PassRecord`: its
termination reason (scipy's ``status`` and ``message``), the evaluations it used and its
cap. ``status`` 1-4 is a tolerance met (converged); 0 is the evaluation cap reached
without meeting any tolerance. The fit as a whole is *converged* when every pass over the
whole records is; a warm-start stage that stops at its cap only gives the next stage a
worse start (reported, not an error).

A failure inside the solver (an SVD that does not converge, a non-finite Jacobian at an
accepted point, a simulation that is non-finite at the start values) is a
:class:`FitError` naming what diverged: the signal, the record and time, and the
parameter values at that point.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import EhraError
from .problem import NonFinite, Problem

__all__ = ["FitError", "PassRecord", "horizons", "run_pass", "CONVERGED_STATUS"]

#: scipy ``least_squares`` statuses that mean a tolerance was met
CONVERGED_STATUS = (1, 2, 3, 4)


class FitError(EhraError):
    """The fit could not be carried out (the message says what diverged and where)."""


@dataclass
class PassRecord:
    """What one ``least_squares`` call did.

    Attributes
    ----------
    label : str
        ``"horizon 2 s"`` (a warm-start stage) or ``"pass 1"``, ``"pass 2"`` (the whole records).
    stage : bool
        A warm-start stage (True) or a pass over the whole records.
    method : str
    nfev, max_nfev : int
        Residual evaluations used and the cap.
    status : int
        scipy's termination status (1-4 converged, 0 cap reached).
    message : str
    converged : bool
    cost : float
        ``0.5 sum r^2`` at the end (weighted residuals).
    samples : int
        Samples per signal fitted in this pass.
    sigma_used : dict
    """

    label: str
    stage: bool
    method: str
    nfev: int
    max_nfev: int
    status: int
    message: str
    converged: bool
    cost: float
    samples: int
    sigma_used: dict

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        how = "converged" if self.converged else "STOPPED AT ITS CAP"
        return (f"{self.label}: {how} after {self.nfev} of {self.max_nfev} evaluations ({self.method}; "
                f"{self.message.rstrip('.')}; cost {self.cost:.4g} over {self.samples} samples)")


def horizons(n_warm: int, n_min: int, growth: float = 2.0) -> list[int]:
    """Sample counts of the warm-start stages: ``n_warm``, ``growth`` x as many, ...
    while shorter than the shortest record (``n_warm = 0``: none)."""
    out, h = [], int(n_warm)
    while n_warm and h < n_min:
        out.append(h)
        h = int(round(h * growth))
    return out


def _fmt_values(values: dict) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in values.items())


def _diverged(info: dict, label: str) -> FitError:
    return FitError(
        f"the fit diverged in {label}: the {info['what']} is not finite (signal {info['signal']}, record "
        f"{info['record']}, from t = {info['time_s']:.6g} s) at {_fmt_values(info['parameters'])}: expected a "
        "stable replay (check the start values and --bound, the record's units and that the plant fits the rig)")


def check_start(prob: Problem, z, label: str) -> None:
    """A :class:`FitError` if the replay at the start values is not finite."""
    prob.residual(z)
    if prob.last_nonfinite is not None:
        info = prob.last_nonfinite
        raise FitError(
            f"the replay at the start values is not finite in {label} (signal {info['signal']}, record "
            f"{info['record']}, from t = {info['time_s']:.6g} s) at {_fmt_values(info['parameters'])}: expected a "
            "finite simulation of the record (check its units, the input column and the base rig)")


def run_pass(prob: Problem, z, specs, method: str, loss: str, f_scale: float, max_nfev: int, label: str,
             stage: bool) -> tuple[np.ndarray, str, PassRecord]:
    """One ``least_squares`` call (Levenberg-Marquardt, or ``dogbox`` with bounds / a
    robust loss, or when LM leaves the bounds). Returns the unknowns, the method used
    (LM falls back to dogbox for the rest of the fit) and the record."""
    from scipy.optimize import least_squares

    lo = np.full(prob.n_z, -np.inf)
    hi = np.full(prob.n_z, np.inf)
    for i, sp in enumerate(specs):
        lo[i] = sp.to_q(sp.lower) if (not sp.log or sp.lower > 0) else -np.inf
        hi[i] = sp.to_q(sp.upper) if np.isfinite(sp.upper) else np.inf
    check_start(prob, z, label)
    nfev = 0
    try:
        if method == "lm":
            try:
                sol = least_squares(prob.residual, z, jac=prob.jacobian, method="lm", x_scale="jac",
                                    max_nfev=max_nfev)
                left = np.any(sol.x < lo) or np.any(sol.x > hi)
                nfev += sol.nfev
            except NonFinite as exc:  # diverged outside the bounds (an unbounded LM step along a
                q = exc.args[0]["q"]  # weak direction): the bounded method; inside them: an error
                if not (np.any(q < lo[: q.size]) or np.any(q > hi[: q.size])):
                    raise
                left = True
            if left:  # left the bounds: again, bounded, from the start
                method = "dogbox"
        if method != "lm":
            sol = least_squares(prob.residual, np.clip(z, lo + 1e-9, hi - 1e-9), jac=prob.jacobian, bounds=(lo, hi),
                                method=method, loss=loss, f_scale=f_scale, x_scale="jac", max_nfev=max_nfev)
            nfev += sol.nfev
    except NonFinite as exc:
        raise _diverged(exc.args[0], label) from None
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
        where = prob.last_nonfinite
        detail = (f"; the last simulation was not finite (signal {where['signal']}, from t = {where['time_s']:.6g} s)"
                  if where else "")
        raise FitError(f"the least-squares solver failed in {label} ({type(exc).__name__}: {exc}){detail} at "
                       f"{_fmt_values(prob.values(z))} (the values it started from): expected a well-posed fit "
                       "(fewer parameters, --bound, or a record that excites them)") from None
    samples = sum(b.m * b.L for b in prob.blocks)
    rec = PassRecord(label=label, stage=stage, method=method, nfev=int(nfev), max_nfev=int(max_nfev),
                     status=int(sol.status), message=str(sol.message), converged=int(sol.status) in CONVERGED_STATUS,
                     cost=float(sol.cost), samples=int(samples),
                     sigma_used={k: float(v) for k, v in prob.sigma.items()})
    prob.residual(sol.x)
    if prob.last_nonfinite is not None:
        raise _diverged(prob.last_nonfinite, label)
    return sol.x, method, rec
