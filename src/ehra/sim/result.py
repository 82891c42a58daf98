"""Simulation results as data: named signals, scores, metadata, status."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Result", "SIGNAL_UNITS", "COLUMN_NAMES", "column_units"]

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
    "load_torque": "N.m",
    "leakage_factor": "1",
    "meas_theta": "rad",
    "meas_omega": "rad/s",
    "meas_p1": "Pa",
    "meas_p2": "Pa",
}

#: Table columns (``to_pandas``, ``to_csv``) whose name differs from the signal's: the
#: names of FMPy's CSV convention and of ehra's FMU (``time``, the input ``pump_speed``).
#: Every other column is named as its signal (``load_torque``, ``leakage_factor``,
#: ``theta``, ... are already the FMU's names).
COLUMN_NAMES = {"t": "time", "u": "pump_speed"}


#: Units of the built-in controllers' internals (``ctrl_<name>`` columns), read from each
#: controller's state: controller -> diagnostic -> unit. A name may differ in unit between
#: controllers (PID's ``integral`` integrates the error, FPID's ``ki e``).
DIAGNOSTIC_UNITS = {
    "pid": {"integral": "rad.s"},
    "pidff": {"integral": "rad.s", "u_ff": "rad/s"},
    "fpid": {"integral": "rad/s", "kp": "s-1", "ki": "s-2", "kd": "1"},
    "fsmc": {"s": "rad/s2", "s_dot": "rad/s3", "x3": "rad/s2", "d_hat": "rad/s2"},
    **{name: {"theta_hat": "rad", "omega_hat": "rad/s", "a34_hat": "rad/s2", "d_hat": "rad/s2",
              "kl_hat": "m3.s/rad", "u_ff": "rad/s", "u_fb": "rad/s", "z1": "rad", "z2": "rad/s",
              "z3": "rad/s2"} for name in ("ibsc", "ibsoc")},
}


def column_units(columns, controller: str | None = None) -> dict:
    """Unit of each table column, in the FMI / UCUM spelling of ehra's FMU (``N.m``,
    ``1`` for a number, ``rad/s2``). A controller internal ``ctrl_<name>`` has the unit of
    :data:`DIAGNOSTIC_UNITS` for ``controller``; one it does not declare (a user's
    controller) is ``""``, FMI's spelling of "no unit stated"."""
    by_column = {COLUMN_NAMES.get(k, k): v for k, v in SIGNAL_UNITS.items()}
    by_column["run"] = "1"
    diag = DIAGNOSTIC_UNITS.get(controller or "", {})
    return {c: by_column.get(c, diag.get(c.removeprefix("ctrl_"), "")) for c in columns}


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
    final_state : ndarray, optional
        Plant state at the end of the run.
    health : dict, optional
        Streaming figures of the verdict (:func:`ehra.metrics.health_finalize`), scalars
        and ``(N_SEGMENTS,)`` arrays, or with a leading batch axis; ``None``: the verdict
        judges finiteness only.
    """

    signals: dict[str, np.ndarray]
    metrics: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    first_bad_step: Any = -1
    final_state: Any = None
    health: dict | None = None

    def __post_init__(self):
        order = [k for k in SIGNAL_UNITS if k in self.signals]
        order += sorted(k for k in self.signals if k not in SIGNAL_UNITS)
        self.signals = {k: self.signals[k] for k in order}

    @property
    def batched(self) -> bool:
        return np.ndim(self.first_bad_step) > 0

    @property
    def verdict(self):
        """:class:`ehra.verdict.Verdict` of the run (a list of them for a batch), from the
        streaming health figures (``health``) and ``first_bad_step``."""
        cached = self.__dict__.get("_verdict")
        if cached is None:
            from ..verdict import judge, judge_batch

            dt = float(self.meta.get("sample_time", float("nan")))
            if self.batched:
                cached = judge_batch(self.health, self.first_bad_step, dt)
            else:
                cached = judge(self.health, int(self.first_bad_step), dt)
            self.__dict__["_verdict"] = cached
        return cached

    @property
    def status(self):
        """Verdict status (``ok``, ``nonfinite``, ``diverged``, ``frozen``, ``unstable``,
        ``overpressure``, ``saturated``; :mod:`ehra.verdict`); an array of them for a batch."""
        v = self.verdict
        return np.array([x.status for x in v]) if self.batched else v.status

    @property
    def success(self):
        """True (or a boolean array for a batch) where the verdict is ``ok``: finite,
        stable, within pressure and not pinned at the speed limit."""
        v = self.verdict
        return np.array([x.ok for x in v]) if self.batched else v.ok

    @property
    def message(self) -> str:
        """Human-readable status: ``ok`` or every finding of the verdict (for a batch,
        the count of failed runs and the first failed run's findings)."""
        v = self.verdict
        if not self.batched:
            return v.message
        failed = [i for i, x in enumerate(v) if not x.ok]
        if not failed:
            return "ok"
        i = failed[0]
        return f"{len(failed)} run(s) failed; first: run {i}: {v[i].message}"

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
            health=None if self.health is None else {k: np.asarray(v)[i] for k, v in self.health.items()},
        )

    def to_pandas(self):
        """Signals as a :class:`pandas.DataFrame` (one row per stored sample; a batch is
        in long format with a ``run`` column). Columns are named as the signals except
        :data:`COLUMN_NAMES` (``t`` -> ``time``, ``u`` -> ``pump_speed``), so a table of
        a run is directly the input of an FMU with ehra's input names (FMPy's
        convention: first column ``time``); units: :func:`column_units`."""
        import pandas as pd

        cols = {k: COLUMN_NAMES.get(k, k) for k in self.signals}
        if not self.batched:
            return pd.DataFrame({cols[k]: np.asarray(v) for k, v in self.signals.items()})
        frames = []
        for i in range(len(self)):
            df = pd.DataFrame({cols[k]: np.asarray(v)[i] for k, v in self.signals.items()})
            df.insert(0, "run", i)
            frames.append(df)
        return pd.concat(frames, ignore_index=True)

    def to_csv(self, path) -> tuple:
        """Write the table of :meth:`to_pandas` as CSV and its units as a JSON sidecar.

        ``path`` (e.g. ``timeseries.csv``) gets one header line of column names and one
        row per sample (``%.17g``: lossless); ``<stem>.units.json`` beside it maps every
        column to its unit (``{"time": "s", "pump_speed": "rad/s", ...}``; ``null`` for a
        controller internal). The CSV has nothing but names and numbers, so
        ``fmpy.util.read_csv(path)`` reads it as an FMU input (FMPy ignores columns that
        are not inputs of the FMU) and ``pandas.read_csv(path)`` as a table.

        Returns
        -------
        (Path, Path)
            The CSV file and the units file.
        """
        import json
        from pathlib import Path

        path = Path(path)
        df = self.to_pandas()
        df.to_csv(path, index=False, float_format="%.17g")
        units = path.with_name(path.stem + ".units.json")
        units.write_text(json.dumps(column_units(df.columns, self.meta.get("controller")), indent=1) + "\n")
        return path, units
