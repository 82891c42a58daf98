"""Layered run configuration: defaults < TOML file < ``key=value`` overrides.

A run configuration is a nested table::

    preset = "ehra-rig-v1"        # rig preset id
    plant = "hifi"                # "hifi" or "design"
    controller = "pid"
    case = "sinusoidal"           # study case (reference), or give [reference]
    duration = 10.0               # s
    seed = 0
    store_every = 1
    delay_steps = 0
    allow_infeasible = false
    disturbance = "paper"         # "paper", "none", or a [disturbance] table
    [rig.actuator]                # any Rig field, nested (overrides of the preset)
    inertia = 0.12
    [gains]                       # controller gains (see docs/controllers.md)
    kp = 300.0
    [reference]                   # optional, replaces the case: kind + fields
    kind = "Sine"
    amplitude = 0.3
    frequency = 1.0

Every key is checked: unknown keys raise :class:`ehra.errors.ConfigError` naming the key.
:func:`dump_toml` writes the resolved configuration so that ``--config`` replays it.
"""

from __future__ import annotations

import copy
import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

__all__ = ["RunConfig", "load_toml", "parse_override", "apply_override", "dump_toml", "resolve"]

TOP_KEYS = {
    "preset": str,
    "plant": str,
    "controller": str,
    "case": str,
    "duration": float,
    "seed": int,
    "store_every": int,
    "delay_steps": int,
    "allow_infeasible": bool,
    "disturbance": (str, dict),
    "rig": dict,
    "gains": dict,
    "reference": dict,
}

DEFAULTS: dict[str, Any] = {
    "preset": "ehra-rig-v1",
    "plant": "hifi",
    "controller": "pid",
    "case": "sinusoidal",
    "duration": 10.0,
    "seed": 0,
    "store_every": 1,
    "delay_steps": 0,
    "allow_infeasible": False,
    "disturbance": "paper",
    "rig": {},
    "gains": {},
}


def load_toml(path) -> dict:
    """Read a TOML file, with a clear error for a missing file or a syntax error."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``a.b.c=value``; the value is read as a TOML value (number, bool, string,
    array), falling back to a bare string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, _, raw = text.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def apply_override(cfg: dict, path: list[str], value) -> dict:
    """Set ``cfg[path[0]][path[1]]... = value`` (creating tables), returning ``cfg``."""
    node = cfg
    for part in path[:-1]:
        nxt = node.get(part)
        if nxt is None or isinstance(nxt, str) and part == "disturbance":
            nxt = {}
            node[part] = nxt
        if not isinstance(nxt, dict):
            raise ConfigError(f"cannot set {'.'.join(path)!r}: {part!r} is not a table")
        node = nxt
    node[path[-1]] = value
    return cfg


def _check_top(cfg: dict):
    for key, value in cfg.items():
        if key not in TOP_KEYS:
            raise ConfigError(f"unknown config key {key!r}: expected one of {sorted(TOP_KEYS)}")
        expected = TOP_KEYS[key]
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            cfg[key] = float(value)
            continue
        if expected is int and isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: expected an integer")
        if not isinstance(value, expected):
            names = expected.__name__ if isinstance(expected, type) else " or ".join(t.__name__ for t in expected)
            raise ConfigError(f"{key} = {value!r}: expected {names}")


@dataclass
class RunConfig:
    """A fully resolved run: the objects to simulate and the plain table behind them."""

    table: dict
    rig: Any
    reference: Any
    disturbance: Any
    gains: Any
    controller: str
    plant: str
    duration: float
    seed: int
    store_every: int = 1
    delay_steps: int = 0
    allow_infeasible: bool = False
    extra: dict = field(default_factory=dict)


def _build_reference(table: dict | None, case: str):
    from . import references as R

    if not table:
        return R.paper_case(case)
    table = dict(table)
    kind = table.pop("kind", None)
    kinds = {"Sine": R.Sine, "Chirp": R.Chirp, "MultiStep": R.MultiStep, "Sawtooth": R.Sawtooth, "csv": None}
    if kind not in kinds:
        raise ConfigError(f"reference.kind = {kind!r}: expected one of {sorted(kinds)}")
    if kind == "csv":
        unknown = set(table) - {"path", "smoothing", "period"}
        if unknown:
            raise ConfigError(f"unknown key(s) {sorted(unknown)} in [reference] of kind 'csv'")
        if "path" not in table:
            raise ConfigError("reference of kind 'csv' needs a 'path'")
        return R.load_csv(table["path"], smoothing=table.get("smoothing"), period=float(table.get("period", 0.0)))
    from .params import from_dict

    if "levels" in table:
        table["levels"] = tuple(float(v) for v in table["levels"])
        levels = table.pop("levels")
        base = kinds[kind](levels=levels)
    else:
        base = kinds[kind]()
    return from_dict(kinds[kind], table, base=base, prefix="reference")


def _build_disturbance(spec, rig, duration):
    from .disturbances import Disturbance, paper_disturbance
    from .params import from_dict

    if isinstance(spec, str):
        if spec == "paper":
            return paper_disturbance(float(rig.load.torque), duration)
        if spec == "none":
            return Disturbance()
        raise ConfigError(f"disturbance = {spec!r}: expected 'paper', 'none' or a table")
    spec = dict(spec)
    base_name = spec.pop("base", "none")
    base = _build_disturbance(base_name, rig, duration)
    for key in ("step_times", "step_values"):
        if key in spec:
            spec[key] = tuple(float(v) for v in spec[key])
    import dataclasses

    fixed = {k: spec.pop(k) for k in ("step_times", "step_values") if k in spec}
    if fixed:
        base = dataclasses.replace(base, **fixed)
    return from_dict(Disturbance, spec, base=base, prefix="disturbance")


def resolve(table: dict) -> RunConfig:
    """Merge ``table`` over the defaults, validate every key, build the objects."""
    from .controllers import get_controller, make_gains
    from .params import Rig, from_dict
    from .plant import get_plant
    from .presets import get_preset
    from .references import CASES

    cfg = copy.deepcopy(DEFAULTS)
    for key, value in table.items():
        cfg[key] = copy.deepcopy(value)
    _check_top(cfg)
    if not math.isfinite(cfg["duration"]) or cfg["duration"] <= 0:
        raise ConfigError(f"duration = {cfg['duration']!r}: expected a positive number of seconds")
    get_plant(cfg["plant"])
    spec = get_controller(cfg["controller"])
    if "reference" not in cfg and cfg["case"] not in CASES:
        raise ConfigError(f"unknown case {cfg['case']!r}: expected one of {list(CASES)}")
    rig = get_preset(cfg["preset"])
    rig = from_dict(Rig, cfg["rig"], base=rig, prefix="rig")
    gains = make_gains(spec, cfg["gains"])
    reference = _build_reference(cfg.get("reference"), cfg["case"])
    ref_table = cfg.get("reference") or {}
    if spec.learns and ref_table.get("kind") == "csv" and not ref_table.get("period"):
        warnings.warn(
            f"controller {spec.name!r} learns across periods of the reference, but the CSV reference "
            f"{ref_table.get('path')!r} has no period: learning stays off (set reference.period, in s, "
            f"e.g. --set reference.period=2.0, to learn)",
            stacklevel=2,
        )
    dist = _build_disturbance(cfg["disturbance"], rig, cfg["duration"])
    return RunConfig(
        table=cfg,
        rig=rig,
        reference=reference,
        disturbance=dist,
        gains=gains,
        controller=spec.name,
        plant=cfg["plant"],
        duration=cfg["duration"],
        seed=cfg["seed"],
        store_every=cfg["store_every"],
        delay_steps=cfg["delay_steps"],
        allow_infeasible=cfg["allow_infeasible"],
    )


def _plain(v, path: str):
    """``v`` with ``None`` entries dropped and tuples as lists (what tomli-w writes)."""
    if isinstance(v, dict):
        return {k: _plain(x, f"{path}.{k}" if path else k) for k, x in v.items() if x is not None}
    if isinstance(v, (list, tuple)):
        return [_plain(x, f"{path}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{path} = {v!r}: cannot write a non-finite number to TOML")
    if isinstance(v, (bool, int, float, str)):
        return v
    raise ConfigError(f"{path} = {v!r} ({type(v).__name__}): cannot be written to TOML")


def dump_toml(table: dict, header: str = "") -> str:
    """Serialise a nested dict of scalars, arrays and tables as TOML text (``tomli-w``).

    ``None`` entries are left out; ``header`` becomes ``#`` comment lines at the top.
    Strings with newlines or quotes and keys that need quoting are written as valid TOML
    (``tomllib.loads(dump_toml(t))`` returns ``t``).
    """
    import tomli_w

    lines = "".join(f"# {line}\n" for line in header.splitlines()) if header else ""
    return lines + tomli_w.dumps(_plain(table, ""))
