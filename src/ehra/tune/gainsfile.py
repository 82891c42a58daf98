"""``gains.toml``: a controller's gains as written by ``ehra tune``, read by ``ehra run --gains``.

Format (``format = "ehra-gains-v1"``)::

    format = "ehra-gains-v1"
    controller = "pid"
    preset = "ehra-rig-v1"        # the rig the gains were tuned on (informational)

    [gains]                       # every gain of the controller, tuned or not
    kp = 812.3
    ...

    [units]                       # the unit of every gain
    kp = "(rad/s)/rad"
    ...

    [tuning]                      # how they were obtained (informational, free-form)
    budget = 160
    ...

    rig_sha256 = "..."            # SHA-256 of the resolved rig (rig_hash)
    [rig]                         # the resolved rig the gains were tuned on, every table
    ...
    [[training]]                  # the training scenarios (reference, disturbance, seed)
    ...

``[gains]`` holds every field of the gains dataclass so that the file alone reproduces
the controller, whatever the package's defaults become later. Gains are written rounded
to 12 significant digits (``k1 = 100.0``, not ``99.99999999999997``: the rig rules'
float noise; the relative change, below 1e-12, is far below any effect on a run).

``[rig]`` binds the gains to their rig: ``ehra run --gains FILE`` on a rig whose
resolved tables differ (:func:`rig_differences`) refuses without ``--allow-other-rig``
and names the differing fields. Files without ``[rig]`` (written before it existed)
are not checked.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

from ..config import dump_toml, load_toml
from ..errors import ConfigError
from ..params import to_dict

__all__ = ["FORMAT", "write_gains", "read_gains", "read_gains_file", "rig_hash", "rig_differences", "scenario_tables",
           "check_gains_rig"]

FORMAT = "ehra-gains-v1"
_KEYS = {"format", "controller", "preset", "gains", "tuning", "units", "rig", "rig_sha256", "training"}
SIGNIFICANT = 12


def rig_hash(rig) -> str:
    """SHA-256 of a rig's resolved tables (canonical JSON of :func:`ehra.params.to_dict`)."""
    return hashlib.sha256(json.dumps(to_dict(rig), sort_keys=True, default=str).encode()).hexdigest()


def _flat(table: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def rig_differences(recorded: dict, rig) -> list[str]:
    """``"path: recorded -> given"`` for every field where the rig table ``recorded`` (a
    gains file's ``[rig]``) and ``rig`` differ (floats compared to 1e-12 relative)."""
    a, b = _flat(recorded), _flat(to_dict(rig))
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, (int, float)) and isinstance(vb, (int, float)) and not isinstance(va, bool):
            if math.isclose(float(va), float(vb), rel_tol=1e-12, abs_tol=0.0):
                continue
        elif va == vb:
            continue
        out.append(f"{k}: {va!r} -> {vb!r}")
    return out


def scenario_tables(scenarios) -> list[dict]:
    """Training scenarios as TOML tables: ``seed``, ``reference`` and ``disturbance``, and
    ``delay_steps`` where the scenarios have an extra delay."""
    out = []
    for s in scenarios:
        ref = {"kind": type(s.reference).__name__, **to_dict(s.reference)}
        entry = {"seed": int(s.seed), "reference": ref, "disturbance": to_dict(s.disturbance)}
        if s.delay_steps:
            entry["delay_steps"] = int(s.delay_steps)
        out.append(entry)
    return out


def _round(v):
    if isinstance(v, float) and math.isfinite(v) and v != 0.0:
        return float(f"{v:.{SIGNIFICANT}g}")
    return v


def _units(gains) -> dict:
    return {f.name: f.metadata["unit"] for f in dataclasses.fields(gains) if f.metadata.get("unit")}


def write_gains(path, controller: str, gains, preset: str = "", tuning: dict | None = None, header: str = "",
                rig=None, training=None) -> Path:
    """Write a gains file.

    Parameters
    ----------
    path : path-like
    controller : str
        Registry name of the controller.
    gains : gains dataclass
    preset : str
        Preset id of the rig the gains were obtained on.
    tuning : dict, optional
        Informational table (scalars and strings).
    header : str
        Comment lines at the top.
    rig : Rig, optional
        The resolved rig the gains were tuned on (``[rig]`` and ``rig_sha256``).
    training : sequence of ehra.scenario.Scenario, optional
        The training scenarios (``[[training]]``).
    """
    table = {"format": FORMAT, "controller": controller, "preset": preset,
             "gains": {k: _round(v) for k, v in to_dict(gains).items()}}
    units = _units(gains)
    if units:
        table["units"] = units
    if tuning:
        table["tuning"] = dict(tuning)
    if rig is not None:
        table["rig_sha256"] = rig_hash(rig)
        table["rig"] = to_dict(rig)
    if training:
        table["training"] = scenario_tables(training)
    path = Path(path)
    path.write_text(dump_toml(table, header=header))
    return path


def read_gains(path) -> tuple[str, dict]:
    """Read a gains file: ``(controller, {gain: value})``.

    Raises
    ------
    ConfigError
        On a missing file, invalid TOML, an unknown key or a wrong format.
    """
    table = read_gains_file(path)
    return table["controller"], table["gains"]


def read_gains_file(path) -> dict:
    """Read and check a gains file: the whole table (``controller``, ``gains``, and
    ``rig`` / ``rig_sha256`` / ``training`` where recorded)."""
    table = load_toml(path)
    unknown = set(table) - _KEYS
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {sorted(unknown)} in a gains file: expected {sorted(_KEYS)}")
    if table.get("format") != FORMAT:
        raise ConfigError(f"{path}: format = {table.get('format')!r}: expected {FORMAT!r}")
    controller = table.get("controller")
    if not isinstance(controller, str):
        raise ConfigError(f"{path}: controller = {controller!r}: expected a controller name")
    gains = table.get("gains")
    if not isinstance(gains, dict):
        raise ConfigError(f"{path}: expected a [gains] table")
    if "rig" in table and not isinstance(table["rig"], dict):
        raise ConfigError(f"{path}: rig = {table['rig']!r}: expected a [rig] table")
    return table


def check_gains_rig(path, rig, allow: bool = False, shown: int = 8) -> list[str]:
    """Compare the rig a gains file was tuned on with ``rig`` (the run's resolved rig).

    Returns the differences (:func:`rig_differences`; ``[]`` when equal or when the file
    records no rig). Raises :class:`ConfigError` naming the differing fields unless
    ``allow``, in which case it warns with the same text.
    """
    import warnings

    table = read_gains_file(path)
    recorded = table.get("rig")
    if recorded is None:
        return []
    diff = rig_differences(recorded, rig)
    if not diff:
        return []
    listed = "; ".join(diff[:shown]) + (f"; ... ({len(diff) - shown} more)" if len(diff) > shown else "")
    msg = (f"--gains {path} was tuned on another rig: {len(diff)} field(s) differ (tuned on -> this run): {listed}")
    if not allow:
        raise ConfigError(msg + "; run on the rig it was tuned on (--config), re-tune, or pass --allow-other-rig")
    warnings.warn(msg + " (--allow-other-rig: running anyway)", stacklevel=2)
    return diff
