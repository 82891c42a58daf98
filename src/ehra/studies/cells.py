"""The typed record of one analysed run of the reproduction study (a *cell*: one case x
one controller), read by its tables (:mod:`ehra.studies.tables`), figures
(:mod:`ehra.report.figures`) and report.

A cell is built by :func:`ehra.studies.reproduce.analyse_cell`; its figures' signals are
a :class:`Traces` (decimated, one array per named signal, the state-estimation errors
keyed by the state of :data:`ehra.analysis.ESTIMATED_STATES`), not a dict of strings
composed by the readers.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["Cell", "Traces"]


@dataclasses.dataclass(frozen=True)
class Traces:
    """Signals of one run kept for the figures: every ``stride``-th sample (SI units).

    Attributes
    ----------
    t, ref, theta, u, motor_speed, p1, p2, load_torque : ndarray
        Time [s], reference and angle [rad], command and motor speed [rad/s], chamber
        pressures [Pa], load torque [N m].
    err : ndarray
        Tracking error ``ref - theta`` [rad].
    est_err : dict of str -> ndarray
        Estimate minus truth of every state the controller estimates (keys of
        :data:`ehra.analysis.ESTIMATED_STATES`; empty for a controller without an observer).
    d_hat, d_nominal : ndarray or None
        The controller's lumped-disturbance estimate and the load's share of it,
        ``-T_L / J`` [rad/s^2] (controllers that estimate it; else None).
    stride : int
        Decimation of the full-rate signals.
    """

    t: np.ndarray
    ref: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    motor_speed: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    load_torque: np.ndarray
    err: np.ndarray
    est_err: dict = dataclasses.field(default_factory=dict)
    d_hat: np.ndarray | None = None
    d_nominal: np.ndarray | None = None
    stride: int = 1

    def arrays(self) -> dict[str, np.ndarray]:
        """Every stored trace by name (the estimation errors as ``est_err.<state>``): for
        comparing two cells' traces."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("est_err", "stride") and getattr(self, f.name) is not None}
        out.update({f"est_err.{k}": v for k, v in self.est_err.items()})
        return out


@dataclasses.dataclass(frozen=True)
class Cell:
    """One analysed run of the reproduction study.

    Attributes
    ----------
    case, controller : str
    learns : bool
        The controller learns across periods of the reference (its convergence figure).
    seed : int
    status : str
        The verdict's status (``ehra.verdict``); ``success`` is ``status == "ok"``.
    message : str
        The verdict's findings (``ok`` when there are none).
    metrics : dict of str -> float
        Every score of :mod:`ehra.metrics`.
    claim1, claim2 : dict
        The paper's two claims on this run (:func:`ehra.analysis.claim_position`,
        :func:`ehra.analysis.claim_estimation`: per estimated state; empty without one).
    convergence : dict
        RMSE per iteration of the reference (:func:`ehra.analysis.rmse_per_iteration`).
    err_share_disturbance_freq : float or None
        Share of the error near the disturbance's ripple frequency (None without ripple).
    plot : Traces
    wall_s : float
        The run's wall time (its share of a batch plus the analysis) [s].
    signals : dict of str -> ndarray or None
        Every signal at full rate (``keep_signals``), else None.
    """

    case: str
    controller: str
    learns: bool
    seed: int
    status: str
    message: str
    metrics: dict
    claim1: dict
    claim2: dict
    convergence: dict
    err_share_disturbance_freq: float | None
    plot: Traces
    wall_s: float
    signals: dict | None = None

    @property
    def success(self) -> bool:
        """The run's verdict is ``ok`` (healthy and tracking)."""
        return self.status == "ok"

    def replace(self, **changes: Any) -> "Cell":
        return dataclasses.replace(self, **changes)
