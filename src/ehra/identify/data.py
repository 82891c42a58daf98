"""Logged records for identification: the column map, units and data checks.

A record is a table sampled at a uniform rate: time, the input (pump speed command, or
the measured motor speed), the angle and whichever of the chamber pressures, the motor
speed and the load torque were logged. The *column map* names the CSV column of each
(``role=column[:unit]``); without one, the names of ``ehra run``'s ``timeseries.csv``
are used (``time``, ``pump_speed``, ``meas_theta``, ``meas_p1``, ``meas_p2``, and
``load_torque`` / ``motor_speed`` when present).

Every problem is a :class:`DataError` (an :class:`ehra.errors.EhraError`) naming the
file, the column, the row and what was expected: missing columns, non-numeric or
non-finite values, non-increasing time, gaps (a step more than 1 % off the median
sample time), saturated pressure channels (the maximum, or a minimum at or below 1 kPa,
repeated in >= 1 % of the samples: clipping), angles beyond the rig's stroke, and magnitudes that do not fit the
stated unit (degrees given as rad, bar as Pa, rpm as rad/s, ms as s), and a speed column (input,
motor speed) whose implied pump flow the angle does not show (:func:`flow_ratio`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import EhraError, missing_file

__all__ = ["DataError", "Record", "parse_columns", "load_record", "check_record", "flow_ratio", "UNITS", "ROLES",
           "FLOW_FACTOR"]


class DataError(EhraError):
    """A logged record cannot be used as it is (the message says which column and why)."""


#: unit name -> (SI unit, factor to SI)
UNITS = {
    "s": ("s", 1.0), "ms": ("s", 1e-3), "us": ("s", 1e-6),
    "rad": ("rad", 1.0), "mrad": ("rad", 1e-3), "deg": ("rad", np.pi / 180.0),
    "rad/s": ("rad/s", 1.0), "rpm": ("rad/s", 2.0 * np.pi / 60.0), "deg/s": ("rad/s", np.pi / 180.0),
    "Pa": ("Pa", 1.0), "kPa": ("Pa", 1e3), "MPa": ("Pa", 1e6), "bar": ("Pa", 1e5), "psi": ("Pa", 6894.757293168),
    "N m": ("N m", 1.0), "N.m": ("N m", 1.0), "Nm": ("N m", 1.0), "N*m": ("N m", 1.0), "kN m": ("N m", 1e3),
}

#: role -> (SI unit, required, default column names tried in order)
ROLES = {
    "time": ("s", True, ("time", "t")),
    "input": ("rad/s", True, ("pump_speed", "u")),
    "theta": ("rad", True, ("meas_theta", "theta")),
    "p1": ("Pa", False, ("meas_p1",)),
    "p2": ("Pa", False, ("meas_p2",)),
    "motor_speed": ("rad/s", False, ("motor_speed",)),
    "load_torque": ("N m", False, ("load_torque",)),
}


@dataclass(frozen=True)
class Record:
    """One logged record in SI units, uniformly sampled.

    Attributes
    ----------
    name : str
    t : ndarray, shape (n,)
        Time [s], starting anywhere, uniform step ``dt``.
    u : ndarray, shape (n,)
        Input [rad/s]: the pump speed command (``input_kind = "command"``) or the
        measured motor speed (``"motor_speed"``).
    theta : ndarray, shape (n,)
        Measured angle [rad].
    p1, p2, motor_speed, load_torque : ndarray (n,) or None
        Measured chamber pressures [Pa] (gauge), motor speed [rad/s], load torque [N m].
    input_kind : str
    """

    name: str
    t: np.ndarray
    u: np.ndarray
    theta: np.ndarray
    p1: np.ndarray | None = None
    p2: np.ndarray | None = None
    motor_speed: np.ndarray | None = None
    load_torque: np.ndarray | None = None
    input_kind: str = "command"

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """Sample time [s] (median step)."""
        return float(np.median(np.diff(self.t)))

    def signal(self, name: str):
        """Measured signal ``theta``, ``dp`` (= p1 - p2), ``p1``, ``p2`` or ``motor_speed`` (None if not logged)."""
        if name == "dp":
            return None if self.p1 is None or self.p2 is None else self.p1 - self.p2
        return getattr(self, name)

    def slice(self, start: int, stop: int, name: str | None = None) -> "Record":
        """Samples ``start:stop`` as a record of their own."""
        kw = {f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[start:stop])
              for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), np.ndarray)}
        return dataclasses.replace(self, name=name or f"{self.name}[{start}:{stop}]", **kw)


def parse_columns(spec: str | None) -> dict:
    """``"time=t:ms,input=cmd:rpm,theta=angle:deg"`` -> ``{role: (column, unit)}``.

    Roles: time, input, theta, p1, p2, motor_speed, load_torque. The unit (after the
    last ``:``) is one of :data:`UNITS` (default: the role's SI unit). An empty column
    (``load_torque=``) leaves an optional role out even where a column of its default
    name exists."""
    out = {}
    if not spec:
        return out
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise DataError(f"--columns {item!r}: expected role=column[:unit], e.g. theta=angle:deg")
        role, _, rest = item.partition("=")
        role = role.strip()
        if role not in ROLES:
            raise DataError(f"--columns {item!r}: unknown role {role!r}: expected one of {list(ROLES)}")
        col, unit = rest, None
        if ":" in rest:
            col, _, unit = rest.rpartition(":")
            unit = unit.strip()
            if unit not in UNITS:
                raise DataError(f"--columns {item!r}: unknown unit {unit!r}: expected one of {list(UNITS)}")
            if UNITS[unit][0] != ROLES[role][0]:
                raise DataError(f"--columns {item!r}: unit {unit!r} is a {UNITS[unit][0]} unit but {role} is in "
                                f"{ROLES[role][0]}")
        out[role] = (col.strip(), unit)
    return out


def load_record(path, columns: dict | None = None, rig=None, input_kind: str = "command",
                check: bool = True) -> Record:
    """Read a CSV record (header line of column names, one row per sample).

    Parameters
    ----------
    path : path-like
    columns : dict, optional
        ``{role: (column, unit or None)}`` (:func:`parse_columns`); roles not given take
        the default names of :data:`ROLES` (optional ones only when present).
    rig : Rig, optional
        For the plausibility checks (stroke, speed limit, pressure range).
    input_kind : {'command', 'motor_speed'}
    check : bool
        Run :func:`check_record`.

    Raises
    ------
    DataError
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise DataError(f"record {str(path)!r} {missing_file(path)}")
    if input_kind not in ("command", "motor_speed"):
        raise DataError(f"input kind {input_kind!r}: expected 'command' or 'motor_speed'")
    try:
        df = pd.read_csv(path)
    except (ValueError, UnicodeDecodeError, pd.errors.ParserError) as exc:
        raise DataError(f"{path}: cannot be read as CSV ({str(exc).splitlines()[0]})") from None
    columns = dict(columns or {})
    arrays, units_used = {}, {}
    for role, (si, required, defaults) in ROLES.items():
        if role in columns:
            col, unit = columns[role]
            if col == "":
                if required:
                    raise DataError(f"--columns {role}=: {role} is required: expected a column name")
                continue  # role=  (empty): not used even if a default-named column exists
            if col not in df.columns:
                raise DataError(f"{path}: column {col!r} (for {role}) is missing: the file has {list(df.columns)}")
        else:
            col = next((c for c in defaults if c in df.columns), None)
            unit = None
            if col is None:
                if required:
                    raise DataError(
                        f"{path}: no column for {role} (tried {list(defaults)}): the file has {list(df.columns)}; "
                        f"name it with --columns {role}=COLUMN[:UNIT] (unit default {si})")
                continue
        raw = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
        bad_text = np.nonzero(np.isnan(raw) & df[col].notna().to_numpy())[0]
        if bad_text.size:
            i = int(bad_text[0])
            raise DataError(f"{path}: column {col!r} ({role}) row {i + 2}: non-numeric value {df[col].iloc[i]!r}: "
                            f"expected a number in {unit or si}")
        bad = np.nonzero(~np.isfinite(raw))[0]
        if bad.size:
            i = int(bad[0])
            raise DataError(f"{path}: column {col!r} ({role}) has {bad.size} missing or non-finite value(s), first "
                            f"at row {i + 2} ({raw[i]!r}): expected finite numbers in {unit or si} (fill or cut the gap)")
        arrays[role] = raw * (UNITS[unit][1] if unit else 1.0)
        units_used[role] = (col, unit or si)
    rec = Record(name=str(path), t=arrays["time"], u=arrays["input"], theta=arrays["theta"],
                 p1=arrays.get("p1"), p2=arrays.get("p2"), motor_speed=arrays.get("motor_speed"),
                 load_torque=arrays.get("load_torque"), input_kind=input_kind)
    if check:
        check_record(rec, rig, units_used)
    return rec


def check_record(rec: Record, rig=None, columns: dict | None = None) -> None:
    """Raise :class:`DataError` if ``rec`` cannot be fitted (module docstring)."""
    cols = columns or {}

    def name(role):
        c = cols.get(role)
        return f"column {c[0]!r} ({role}, {c[1]})" if c else role

    where = rec.name
    if rec.n < 20:
        raise DataError(f"{where}: {rec.n} samples: expected at least 20")
    for role in ROLES:
        v = getattr(rec, "t" if role == "time" else "u" if role == "input" else role, None)
        if v is None:
            continue
        if v.shape != rec.t.shape:
            raise DataError(f"{where}: {name(role)} has {v.shape[0]} samples, time has {rec.n}")
        bad = np.nonzero(~np.isfinite(v))[0]
        if bad.size:
            raise DataError(f"{where}: {name(role)} is not finite at row {int(bad[0]) + 2}: expected finite numbers")
    d = np.diff(rec.t)
    nonmono = np.nonzero(d <= 0)[0]
    if nonmono.size:
        i = int(nonmono[0]) + 1
        raise DataError(f"{where}: {name('time')} is not strictly increasing at row {i + 2}: t = {rec.t[i]!r} after "
                        f"{rec.t[i - 1]!r}: expected increasing time (sort the rows or remove repeated samples)")
    dt = float(np.median(d))
    gaps = np.nonzero(np.abs(d - dt) > 0.01 * dt)[0]
    if gaps.size:
        i = int(gaps[0]) + 1
        raise DataError(
            f"{where}: {name('time')} has {gaps.size} irregular step(s), first at row {i + 2}: step {d[i - 1]:.6g} s "
            f"where the sample time is {dt:.6g} s: expected uniform sampling (a gap in the log: split the record "
            "there or resample it)")
    if dt > 0.1:
        raise DataError(f"{where}: {name('time')} has a sample time of {dt:g} s: expected seconds at a control "
                        "rate (time in ms? give time=COLUMN:ms)")
    th = rec.theta
    if np.max(np.abs(th)) > 2 * np.pi:
        raise DataError(f"{where}: {name('theta')} reaches {np.max(np.abs(th)):.4g}: expected radians within one "
                        "turn (degrees? give theta=COLUMN:deg)")
    if rig is not None:
        a = rig.actuator
        tol = 1e-3
        out = np.nonzero((th > float(a.theta_max) + tol) | (th < float(a.theta_min) - tol))[0]
        if out.size:
            i = int(out[0])
            raise DataError(
                f"{where}: {name('theta')} = {th[i]:.4g} rad at row {i + 2} lies beyond the rig's stroke "
                f"[{float(a.theta_min):g}, {float(a.theta_max):g}] rad (on the end stop): expected a record inside the "
                "stroke (cut it, or check the angle's zero and unit)")
        w_max = float(rig.drive.speed_limit)
        umax = float(np.max(np.abs(rec.u)))
        if umax > 1.5 * w_max:
            hint = " (rpm? give input=COLUMN:rpm)" if umax * 2 * np.pi / 60 <= 1.5 * w_max else ""
            raise DataError(f"{where}: {name('input')} reaches {umax:.4g}: expected rad/s within 1.5 x the drive's "
                            f"speed limit {w_max:g} rad/s{hint}")
        for role, v in (("input", rec.u), ("motor_speed", rec.motor_speed)):
            if v is not None:
                _check_flow(rec, rig, v, role, name(role), where)
    for role in ("p1", "p2"):
        p = getattr(rec, role)
        if p is None:
            continue
        pmax = float(np.max(np.abs(p)))
        if pmax < 1e3:
            raise DataError(f"{where}: {name(role)} peaks at {pmax:.4g}: expected gauge pressures in Pa "
                            f"(MPa or bar? give {role}=COLUMN:bar)")
        if pmax > 1e9:
            raise DataError(f"{where}: {name(role)} reaches {pmax:.4g} Pa: expected below 1 GPa (wrong unit?)")
        # clipping at the top of the range, or at (or below) zero; a low chamber that sits
        # at the charge pressure (the design model's low side, a noise-free log) is no fault
        for label, ext in (("maximum", float(np.max(p))), ("minimum", float(np.min(p)))):
            count = int(np.sum(p == ext))
            if label == "minimum" and ext > 1e3:
                continue
            if count >= max(10, 0.01 * rec.n):
                raise DataError(
                    f"{where}: {name(role)} is saturated: {count} samples ({100 * count / rec.n:.1f} %) sit at its "
                    f"{label} {ext:.6g} Pa (sensor range or clipping): expected an unclipped signal (cut the "
                    "saturated part or drop the channel)")
    if rec.motor_speed is not None:
        m = float(np.max(np.abs(rec.motor_speed)))
        if rig is not None and m > 1.5 * float(rig.drive.speed_limit):
            raise DataError(f"{where}: {name('motor_speed')} reaches {m:.4g}: expected rad/s (rpm? give "
                            "motor_speed=COLUMN:rpm)")


#: the pump flow a speed column implies and the flow the angle shows may differ by at most
#: this factor (compressibility, leakage and the hydraulic mode stay well inside it below
#: 10 Hz; a unit mistake is 9.55 for rpm, 57.3 for deg/s)
FLOW_FACTOR = 3.0


def flow_ratio(rec: Record, rig, speed) -> float | None:
    """RMS of the actuator speed a pump speed ``speed`` implies (``D_p / D_a x speed``)
    over the RMS of the speed the angle shows, both after a 50-ms moving mean (below the
    hydraulic mode) and without their means (the leakage's holding flow); None when the
    column commands too little motion to judge (RMS below 0.01 rad/s)."""
    ratio = float(rig.pump.displacement) / float(rig.actuator.displacement)
    win = max(1, int(round(0.05 / rec.dt)))
    if rec.n < 4 * win:
        return None
    kern = np.ones(win) / win
    implied = ratio * np.convolve(speed, kern, "valid")
    shown = np.gradient(np.convolve(rec.theta, kern, "valid"), rec.dt)
    a, b = np.std(implied), np.std(shown)
    if a < 0.01:
        return None
    return float(a / max(b, 1e-12))


def _check_flow(rec, rig, speed, role, label, where):
    r = flow_ratio(rec, rig, speed)
    if r is None or 1 / FLOW_FACTOR <= r <= FLOW_FACTOR:
        return
    hint = ""
    for unit, f in (("rpm", 60 / (2 * np.pi)), ("deg/s", 180 / np.pi)):
        if 0.7 * f <= r <= 1.4 * f:
            hint = f" (in {unit}? give {role}=COLUMN:{unit})"
    raise DataError(
        f"{where}: {label} implies a pump flow {r:.3g} x what the angle shows (the actuator speed D_p/D_a x "
        f"{role} against d theta/dt, 50-ms means, RMS): expected within a factor {FLOW_FACTOR:g}{hint or ' (a unit, a scale or the wrong column?)'}")
