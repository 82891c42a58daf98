"""Simulation results as data: named signals, scores, metadata, status."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Result", "SIGNAL_UNITS"]

SIGNAL_UNITS = {
    "t": "s",
    "ref": "rad",
    "ref_d": "rad/s",
    "theta": "rad",
    "omega": "rad/s",
    "p1": "Pa",
    "p2": "Pa",
    "motor_speed": "rad/s",
    "u": "rad/s",
    "load_torque": "N m",
    "leakage_factor": "-",
    "meas_theta": "rad",
    "meas_omega": "rad/s",
    "meas_p1": "Pa",
    "meas_p2": "Pa",
}


@dataclass
class Result:
    """Result of one run or of a batch of runs.

    Attributes
    ----------
    signals : dict of str -> ndarray
        Time series, shape ``(n,)`` for one run or ``(batch, n)`` for a batch (time is
        the last axis). Names and units: :data:`SIGNAL_UNITS`; controller internals
        are prefixed ``ctrl_``.
    metrics : dict of str -> float or ndarray
        Scores (:mod:`ehra.metrics`), scalars or ``(batch,)``.
    meta : dict
        ehra version, preset, plant, controller, gains, seed(s), duration, resolved
        configuration.
    first_bad_step : int or ndarray
        Control step at which a state first became non-finite, -1 if never.
    """

    signals: dict[str, np.ndarray]
    metrics: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    first_bad_step: Any = -1
    final_state: Any = None

    def __post_init__(self):
        order = [k for k in SIGNAL_UNITS if k in self.signals]
        order += sorted(k for k in self.signals if k not in SIGNAL_UNITS)
        self.signals = {k: self.signals[k] for k in order}

    @property
    def batched(self) -> bool:
        return np.ndim(self.first_bad_step) > 0

    @property
    def success(self):
        """True (or a boolean array for a batch) where every state stayed finite."""
        return np.asarray(self.first_bad_step) < 0

    @property
    def message(self) -> str:
        """Human-readable status."""
        bad = np.atleast_1d(np.asarray(self.first_bad_step))
        dt = self.meta.get("sample_time", float("nan"))
        if np.all(bad < 0):
            return "ok"
        i = int(np.argmax(bad >= 0))
        return (
            f"{int(np.sum(bad >= 0))} run(s) produced a non-finite state; first: run {i} at "
            f"step {int(bad[i])} (t = {bad[i] * dt:.6g} s)"
        )

    def __len__(self) -> int:
        return int(np.shape(self.first_bad_step)[0]) if self.batched else 1

    def __getitem__(self, i: int) -> "Result":
        """The ``i``-th run of a batch, as a single-run Result."""
        if not self.batched:
            raise IndexError("not a batch result")
        meta = dict(self.meta)
        if "seeds" in meta:
            meta["seed"] = int(np.asarray(meta["seeds"])[i])
        return Result(
            signals={k: np.asarray(v)[i] for k, v in self.signals.items()},
            metrics={k: float(np.asarray(v)[i]) for k, v in self.metrics.items()},
            meta=meta,
            first_bad_step=int(np.asarray(self.first_bad_step)[i]),
            final_state=None if self.final_state is None else np.asarray(self.final_state)[i],
        )

    def to_pandas(self):
        """Signals as a :class:`pandas.DataFrame` (one row per stored sample; a batch is
        in long format with a ``run`` column)."""
        import pandas as pd

        if not self.batched:
            return pd.DataFrame({k: np.asarray(v) for k, v in self.signals.items()})
        frames = []
        for i in range(len(self)):
            df = pd.DataFrame({k: np.asarray(v)[i] for k, v in self.signals.items()})
            df.insert(0, "run", i)
            frames.append(df)
        return pd.concat(frames, ignore_index=True)

    def plot(self, path=None, title: str | None = None):
        """Tracking, error, command and pressure plots (see :func:`ehra.plots.plot_run`)."""
        from ..plots import plot_run

        return plot_run(self, path=path, title=title)
