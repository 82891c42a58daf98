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
import dataclasses
import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, ReferenceSpecError, short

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
    "fmu": dict,
}

SEED_LIMIT = 2**63  # seeds are integers in [0, 2^63)
MAX_DEPTH = 32  # tables/arrays nested deeper than this are an error
MAX_ITEMS = 1_000_000  # scalars in one configuration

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


def _loads(text: str, where: str) -> dict:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: invalid TOML: {short(exc)}") from None
    except RecursionError:
        raise ConfigError(f"{where}: arrays or tables nested too deeply: expected at most {MAX_DEPTH} levels") from None
    check_size(data, where)
    return data


def check_size(data, where: str) -> None:
    """Raise :class:`ConfigError` if ``data`` nests deeper than :data:`MAX_DEPTH` or holds
    more than :data:`MAX_ITEMS` values."""
    count = 0
    stack = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ConfigError(f"{where}: arrays or tables nested too deeply: expected at most {MAX_DEPTH} levels")
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        for child in children:
            count += 1
            if count > MAX_ITEMS:
                raise ConfigError(f"{where}: more than {MAX_ITEMS} values: expected a run configuration")
            if isinstance(child, (dict, list)):
                stack.append((child, depth + 1))


def load_toml(path) -> dict:
    """Read a TOML file, with a clear error for a missing, unreadable, binary or
    non-UTF-8 file, a syntax error or absurd nesting."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read ({exc.strerror})") from None
    if b"\x00" in raw:
        raise ConfigError(f"config file {str(path)!r} is binary (holds NUL bytes): expected a UTF-8 TOML text file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"config file {str(path)!r} is not UTF-8 text (byte {exc.start}): expected a UTF-8 TOML file"
        ) from None
    return _loads(text, str(path))


def check_seed(value, where: str = "seed") -> int:
    """``value`` as a seed: an integer in ``[0, 2^63)``, else :class:`ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{where} = {short(value)}: expected an integer in [0, 2^63)")
    if not 0 <= int(value) < SEED_LIMIT:
        raise ConfigError(f"{where} = {short(value)}: expected an integer in [0, 2^63)")
    return int(value)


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
    except RecursionError:
        raise ConfigError(f"--set {key}: value nested too deeply: expected at most {MAX_DEPTH} levels") from None
    check_size(value, f"--set {key}")
    return key.split("."), value


def apply_override(cfg: dict, path: list[str], value) -> dict:
    """Set ``cfg[path[0]][path[1]]... = value`` (creating tables), returning ``cfg``.

    ``disturbance.<field>`` changes one field of the disturbance in force (the named
    preset, ``"paper"`` by default: it becomes ``{base = "paper", <field> = value}``);
    ``reference.<field>`` changes one field of the case's reference (see :func:`resolve`).
    """
    node = cfg
    for depth, part in enumerate(path[:-1]):
        nxt = node.get(part)
        if depth == 0 and part == "disturbance" and (nxt is None or isinstance(nxt, str)):
            nxt = {"base": DEFAULTS["disturbance"] if nxt is None else nxt}
            node[part] = nxt
        elif nxt is None:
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
            raise ConfigError(f"{key} = {short(value)}: expected an integer")
        if not isinstance(value, expected):
            names = expected.__name__ if isinstance(expected, type) else " or ".join(t.__name__ for t in expected)
            raise ConfigError(f"{key} = {short(value)}: expected {names}")
    check_seed(cfg["seed"])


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


def _floats(values, where: str) -> tuple:
    """``values`` (a TOML array) as a tuple of floats, else :class:`ConfigError`."""
    if not isinstance(values, (list, tuple)):
        raise ConfigError(f"{where} = {short(values)}: expected an array of numbers")
    out = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}[{i}] = {short(v)}: expected a number")
        out.append(float(v))
    return tuple(out)


CSV_EXTEND = ("error", "hold")


def _build_reference(table: dict | None, case: str):
    from . import references as R
    from .params import from_dict

    if not table:
        return R.paper_case(case)
    table = dict(table)
    kinds = {"Sine": R.Sine, "Chirp": R.Chirp, "MultiStep": R.MultiStep, "Sawtooth": R.Sawtooth, "csv": None}
    if "kind" not in table:  # fields of the case's reference (e.g. --set reference.amplitude=0.3)
        base = R.paper_case(case)
        if "levels" in table and "levels" in {f.name for f in dataclasses.fields(base)}:
            base = dataclasses.replace(base, levels=_floats(table.pop("levels"), "reference.levels"))
        return from_dict(type(base), table, base=base, prefix="reference")
    kind = table.pop("kind")
    if kind not in kinds:
        raise ConfigError(f"reference.kind = {short(kind)}: expected one of {sorted(kinds)}")
    if kind == "csv":
        unknown = set(table) - {"path", "smoothing", "period", "extend"}
        if unknown:
            raise ConfigError(f"unknown key(s) {sorted(unknown)} in [reference] of kind 'csv'")
        if not isinstance(table.get("path"), str):
            raise ConfigError("reference of kind 'csv' needs a 'path' (a string)")
        if table.get("extend", "error") not in CSV_EXTEND:
            raise ConfigError(f"reference.extend = {short(table['extend'])}: expected one of {list(CSV_EXTEND)}")
        for key in ("smoothing", "period"):
            v = table.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0):
                raise ConfigError(f"reference.{key} = {short(v)}: expected a non-negative number")
        return R.load_csv(table["path"], smoothing=table.get("smoothing"), period=float(table.get("period", 0.0)))
    if "levels" in table and "levels" in {f.name for f in dataclasses.fields(kinds[kind])}:
        levels = _floats(table.pop("levels"), "reference.levels")
        base = kinds[kind](levels=levels)
    else:
        base = kinds[kind]()
    return from_dict(kinds[kind], table, base=base, prefix="reference")


def _check_csv_coverage(reference, table: dict | None, duration: float) -> None:
    """A CSV reference must cover ``[0, duration]`` unless ``extend = "hold"``."""
    from .references import Spline

    if not isinstance(reference, Spline) or (table or {}).get("extend") == "hold":
        return
    t0, t1 = float(reference.x[0]), float(reference.x[-1])
    tol = 1e-9 * max(1.0, duration)
    if t0 > tol or t1 < duration - tol:
        raise ReferenceSpecError(
            f"reference CSV {reference.source!r} covers [{t0:.6g}, {t1:.6g}] s but the run is [0, {duration:.6g}] s: "
            "give samples over the whole run, a shorter duration, or reference.extend = \"hold\" to hold the "
            "first/last value outside the samples"
        )


def _build_disturbance(spec, rig, duration):
    from .disturbances import Disturbance, paper_disturbance
    from .params import from_dict

    if isinstance(spec, str):
        if spec == "paper":
            return paper_disturbance(float(rig.load.torque), duration)
        if spec == "none":
            return Disturbance()
        raise ConfigError(f"disturbance = {short(spec)}: expected 'paper', 'none' or a table")
    spec = dict(spec)
    base_name = spec.pop("base", "none")
    if not isinstance(base_name, str):
        raise ConfigError(f"disturbance.base = {short(base_name)}: expected 'paper' or 'none'")
    base = _build_disturbance(base_name, rig, duration)
    for key in ("step_times", "step_values"):
        if key in spec:
            spec[key] = _floats(spec[key], f"disturbance.{key}")
    if len(spec.get("step_times", base.step_times)) != len(spec.get("step_values", base.step_values)):
        raise ConfigError(
            f"disturbance.step_times has {len(spec.get('step_times', base.step_times))} entries and step_values "
            f"{len(spec.get('step_values', base.step_values))}: expected the same number"
        )
    fixed = {k: spec.pop(k) for k in ("step_times", "step_values") if k in spec}
    if fixed:
        base = dataclasses.replace(base, **fixed)
    return from_dict(Disturbance, spec, base=base, prefix="disturbance")


def _check_fmu(cfg: dict) -> None:
    """``plant = "fmu"`` goes with an ``[fmu]`` table of ``path`` and ``map`` (and the
    FMU's ``sha256``, recorded by ``ehra run``: a changed FMU is an error on replay)."""
    fmu = cfg.get("fmu")
    if cfg["plant"] != "fmu" or not isinstance(fmu, dict):
        raise ConfigError('an FMU plant needs both plant = "fmu" and an [fmu] table with path and map')
    unknown = set(fmu) - {"path", "map", "sha256"}
    if unknown:
        raise ConfigError(f"unknown key(s) {sorted(unknown)} in [fmu]: expected path, map, sha256")
    for key in ("path", "map"):
        if not isinstance(fmu.get(key), str):
            raise ConfigError(f"fmu.{key} = {short(fmu.get(key))}: expected a file path")
        if not Path(fmu[key]).is_file():
            raise ConfigError(f"fmu.{key} = {fmu[key]!r}: file does not exist")
    if "sha256" in fmu:
        from ._atomic import sha256

        now = sha256(fmu["path"])
        if now != fmu["sha256"]:
            raise ConfigError(
                f"fmu.path = {fmu['path']!r} has changed since the config was written "
                f"(sha256 {now[:12]}..., recorded {str(fmu['sha256'])[:12]}...): expected the same FMU"
            )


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
    if "fmu" in cfg or cfg["plant"] == "fmu":
        _check_fmu(cfg)
    else:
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
    _check_csv_coverage(reference, cfg.get("reference"), cfg["duration"])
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
