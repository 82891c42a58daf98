"""Grid sweeps and Monte Carlo studies: the study model and the execution engine.

A *study* (a TOML file, see ``docs/robustness.md``) names a base configuration (rig
preset and overrides, reference, disturbance, controller gains), the controllers to
compare, grid **axes** (``[[axis]]``: a parameter path and its values) and random
**parameters** (``[[param]]``: a parameter path and its distribution). Its scenarios
are the product of the grid points and the draws (``repeats`` draws per grid point in
a sweep, ``n`` in a Monte Carlo study)::

    scenario id = draw * n_grid + grid_index

Every scenario runs once per controller, on the same plant, reference, disturbance
and noise seed (a paired design). Parameter paths:

=============================== ==============================================================
path                            what it changes
=============================== ==============================================================
``rig.<component>.<field>``     a float field of the rig (``rig.actuator.inertia``)
``reference.<field>``           a field of the reference (``reference.frequency``)
``disturbance.<field>``         a float field of the disturbance (``disturbance.noise_std``)
``disturbance.load_step_pct``   a load step of this % of the scenario's nominal load torque
                                at ``load_step_time`` (default: half the duration)
``gains.<controller>.<field>``  a gain of one controller (the others are unchanged)
``delay_steps``                 the extra transport delay of the command [control steps]
=============================== ==============================================================

with an operation ``op``: ``set`` (the value), ``scale`` (base value times the value),
``percent`` (base value times ``1 + value/100``) or ``add`` (base value plus the value).
The controllers are designed on the nominal (base) rig unless ``design = "perturbed"``.

Reproducibility: the noise seed of draw ``d`` is ``ehra.sim.scenario_seeds(seed, n)[d]``
and its parameter values come from ``numpy.random.default_rng(SeedSequence(seed,
spawn_key=(d,)))``, so a scenario's values depend only on the study seed and its draw
index (running 500 draws gives the first 500 rows of running 1000).

Execution: the scenarios of one controller and one delay are cut into chunks of
``chunk_size`` and each chunk runs as one vmapped program
(:func:`ehra.sim.simulate_batch`, no signal stored: the scores come from the in-loop
streaming accumulator, only what differs between the scenarios is mapped). The last chunk of a group is padded to the same shape,
so there is one compiled program per controller and delay. Chunks run in worker
processes (``jobs``) or on a Dask cluster (``scheduler``); each finished chunk is written
at once to ``DIR/results/chunk-<id>.parquet`` (temporary name, then an atomic rename),
so an interruption loses at most the chunks in flight, and running again skips the
finished chunks. ``DIR/study.json`` holds the study and its hash; a rerun with a
different study in the same directory is an error.

Status: a run is ``failed`` (with its reason, never dropped) when its state became
non-finite (``Result.first_bad_step >= 0``), its verdict is not ``ok`` (unstable,
overpressure, saturated, ...: :mod:`ehra.verdict`, the reason is the verdict's
message), a score is not finite, or its max |e|
exceeds ``fail_error_rad`` (default: half the stroke, i.e. the actuator ran away);
a scenario whose drawn parameters are invalid is ``failed`` for every controller.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import sys
import time
import tomllib
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, EhraError, short

__all__ = [
    "Axis",
    "Distribution",
    "Study",
    "Chunk",
    "load_study",
    "parse_study",
    "list_studies",
    "scenario_table",
    "plan_chunks",
    "build_scenario",
    "run_chunk",
    "run_study",
    "read_results",
    "STATUS_OK",
    "STATUS_FAILED",
]

STATUS_OK = "ok"
STATUS_FAILED = "failed"

OPS = ("set", "scale", "percent", "add")
DISTS = {
    "normal": ("mean", "std"),
    "uniform": ("low", "high"),
    "lognormal": ("median", "sigma"),
    "integers": ("low", "high"),
    "choice": ("values",),
}
_DIST_OPTIONAL = {"clip", "p", "median"}
FIXED_COLUMNS = (
    "scenario",
    "draw",
    "grid",
    "seed",
    "controller",
    "chunk",
    "delay_steps",
    "status",
    "reason",
    "first_bad_step",
)
_TOP_KEYS = {
    "name", "description", "kind", "seed", "controllers", "chunk_size", "repeats", "n",
    "fail_error_rad", "design", "load_step_time", "base", "gains", "axis", "param",
}
#: keys of the scenario table that moved into ``[base]`` (earlier layout)
_BASE_KEYS = ("preset", "plant", "duration", "delay_steps", "rig", "reference", "disturbance", "case")
#: keys of a scenario table that a study's ``[base]`` does not take, and why
_NOT_IN_BASE = {
    "controller": "the study's controllers = [...] list",
    "seed": "the study's top-level seed (the master seed of every draw)",
    "gains": "[gains.<controller>] tables at the top of the study",
    "store_every": "nothing (a study stores scores only)",
    "fmu": "nothing (studies run ehra's own plants)",
    "allow_infeasible": "nothing (a study checks the base reference and runs every scenario)",
}
#: defaults of a study's [base] (a scenario table; 20 s runs)
BASE_DEFAULTS = {"duration": 20.0}


# ---------------------------------------------------------------------------
# Study model
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """One grid axis.

    Attributes
    ----------
    name : str
        Column name in the results.
    path : str
        Parameter path (module docstring).
    op : str
        ``set``, ``scale``, ``percent`` or ``add``.
    values : tuple of float
        Grid values (units of the parameter, or factor / % for ``scale`` / ``percent``).
    """

    name: str
    path: str
    op: str
    values: tuple


@dataclass(frozen=True)
class Distribution:
    """One randomly drawn parameter.

    Attributes
    ----------
    name, path, op : str
        As for :class:`Axis`.
    dist : str
        ``normal`` (mean, std), ``uniform`` (low, high), ``lognormal`` (median, sigma:
        ``median * exp(sigma z)``), ``integers`` (low, high, both included) or ``choice``
        (values, optional probabilities p).
    args : tuple of (str, value)
        The distribution's parameters.
    clip : tuple or None
        ``(lo, hi)``: draws are clipped to this interval.
    """

    name: str
    path: str
    op: str
    dist: str
    args: tuple
    clip: tuple | None = None

    def kwargs(self) -> dict:
        return dict(self.args)

    def draw(self, rng: np.random.Generator):
        """One value from ``rng`` (a NumPy Generator)."""
        a = self.kwargs()
        if self.dist == "normal":
            v = rng.normal(a["mean"], a["std"])
        elif self.dist == "uniform":
            v = rng.uniform(a["low"], a["high"])
        elif self.dist == "lognormal":
            v = a.get("median", 1.0) * math.exp(a["sigma"] * rng.standard_normal())
        elif self.dist == "integers":
            v = int(rng.integers(int(a["low"]), int(a["high"]) + 1))
        else:  # choice
            vals = list(a["values"])
            v = vals[int(rng.choice(len(vals), p=a.get("p")))]
        if self.clip is not None:
            v = type(v)(min(max(v, self.clip[0]), self.clip[1]))
        return v

    def extremes(self) -> list:
        """Values at the ends of the support (the median for unbounded ones)."""
        a = self.kwargs()
        if self.dist in ("uniform", "integers"):
            out = [a["low"], a["high"]]
        elif self.dist == "choice":
            out = list(a["values"])
        elif self.dist == "normal":
            out = [a["mean"]]
        else:
            out = [a.get("median", 1.0)]
        if self.clip is not None:
            out = [min(max(v, self.clip[0]), self.clip[1]) for v in out] + list(self.clip)
        return out


@dataclass(frozen=True)
class Study:
    """A validated study (see the module docstring and ``docs/robustness.md``).

    Attributes
    ----------
    name, description, kind : str
        ``kind`` is ``sweep`` or ``montecarlo``.
    seed : int
        Master seed of every random number of the study.
    preset, plant : str
        Rig preset and plant model (``hifi`` or ``design``).
    controllers : tuple of str
    duration : float
        Run length [s].
    chunk_size : int
        Scenarios per vmapped program.
    n_draws : int
        Draws per grid point (``repeats`` of a sweep, ``n`` of a Monte Carlo study).
    delay_steps : int
        Base extra delay of the command [control steps].
    fail_error_rad : float
        A run whose max |e| exceeds this is failed [rad].
    design : str
        ``nominal``: controllers are designed on the base rig; ``perturbed``: on each
        scenario's rig.
    load_step_time : float
        Time of the ``disturbance.load_step_pct`` step [s].
    config : dict
        The study table as read (for the hash and ``study.json``).
    axes : tuple of Axis
    params : tuple of Distribution
    """

    name: str
    description: str
    kind: str
    seed: int
    preset: str
    plant: str
    controllers: tuple
    duration: float
    chunk_size: int
    n_draws: int
    delay_steps: int
    fail_error_rad: float
    design: str
    load_step_time: float
    config: dict = field(repr=False)
    axes: tuple = ()
    params: tuple = ()

    # -- derived objects (rebuilt on demand; the study stays a plain picklable value) --
    @functools.cached_property
    def base_scenario(self):
        """The :class:`ehra.scenario.Scenario` of ``[base]`` (controller: the default's)."""
        return _parse_base(self.config.get("base", {}))[0]

    @property
    def base_rig(self):
        return self.base_scenario.rig

    @property
    def base_reference(self):
        return self.base_scenario.reference

    def base_disturbance(self, rig=None):
        """The base disturbance built on ``rig`` (a named one follows the rig's load)."""
        from ..scenario import DEFAULTS, build_disturbance

        if rig is None:
            return self.base_scenario.disturbance
        spec = self.config.get("base", {}).get("disturbance", DEFAULTS["disturbance"])
        return build_disturbance(spec, rig, self.duration, "base.disturbance")

    def base_gains(self, controller: str):
        from ..controllers import get_controller, make_gains

        cache = self.__dict__.setdefault("_gains_cache", {})
        if controller not in cache:
            cache[controller] = make_gains(get_controller(controller), self.config.get("gains", {}).get(controller, {}))
        return cache[controller]

    @property
    def n_grid(self) -> int:
        return int(np.prod([len(a.values) for a in self.axes])) if self.axes else 1

    @property
    def n_scenarios(self) -> int:
        return self.n_grid * self.n_draws

    @property
    def items(self) -> tuple:
        """Axes then random parameters, in file order."""
        return tuple(self.axes) + tuple(self.params)

    def with_draws(self, n: int) -> "Study":
        """This study with ``n`` draws (``--n`` of ``ehra montecarlo``)."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"n = {n!r}: expected a positive integer number of draws")
        cfg = dict(self.config)
        cfg["repeats" if self.kind == "sweep" else "n"] = n
        return dataclasses.replace(self, n_draws=n, config=cfg)

    def canonical(self) -> dict:
        """The configuration that determines the results (description left out)."""
        cfg = {k: v for k, v in self.config.items() if k != "description"}
        cfg["repeats" if self.kind == "sweep" else "n"] = self.n_draws
        return cfg

    @property
    def hash(self) -> str:
        """SHA-256 of the canonical configuration (hex, 16 characters)."""
        blob = json.dumps(self.canonical(), sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _err(where: str, msg: str) -> ConfigError:
    return ConfigError(f"{where}: {msg}")


def _check_keys(table, allowed, where):
    if not isinstance(table, dict):
        raise _err(where, f"expected a table, got {table!r}")
    for k in table:
        if k not in allowed:
            raise ConfigError(f"unknown key {where + '.' if where else ''}{k!s}: expected one of {sorted(allowed)}")


def _number(value, where, lo=None, hi=None, lo_open=True, hi_open=True, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(where, f"{value!r} is not a number")
    if integer and not isinstance(value, int):
        raise _err(where, f"{value!r}: expected an integer")
    if not math.isfinite(value):
        raise _err(where, f"{value!r}: expected a finite number")
    bad = (lo is not None and (value <= lo if lo_open else value < lo)) or (
        hi is not None and (value >= hi if hi_open else value > hi)
    )
    if bad:
        from ..errors import describe_range

        raise _err(where, f"{value!r} is out of range: expected {describe_range(lo, hi, lo_open, hi_open)}")
    return value


def _parse_base(base):
    """The scenario of a study's ``[base]`` (:func:`ehra.scenario.parse_scenario`) and
    its merged table."""
    from ..scenario import DEFAULTS, parse_scenario

    if not isinstance(base, dict):
        raise _err("base", f"expected a scenario table, got {base!r}")
    for k, instead in _NOT_IN_BASE.items():
        if k in base:
            raise ConfigError(f"base.{k}: a study's [base] does not take it: write {instead}")
    return parse_scenario(base, where="base", defaults={**DEFAULTS, **BASE_DEFAULTS})


def _parse_item(table, where, is_axis, controllers):
    keys = {"name", "path", "op"} | ({"values", "linspace"} if is_axis else {"dist"} | _DIST_OPTIONAL | {
        a for args in DISTS.values() for a in args
    })
    if not isinstance(table, dict):
        raise _err(where, f"expected a table, got {table!r}")
    if not is_axis and table.get("dist") not in DISTS:
        raise _err(f"{where}.dist", f"{table.get('dist')!r}: expected one of {list(DISTS)}")
    _check_keys(table, keys, where)
    path = table.get("path")
    if not isinstance(path, str) or not path:
        raise _err(f"{where}.path", f"{path!r}: expected a parameter path such as 'rig.actuator.inertia'")
    head = path.split(".")[0]
    if head not in ("rig", "reference", "disturbance", "gains", "delay_steps"):
        raise _err(
            f"{where}.path",
            f"{path!r}: expected a path starting with rig., reference., disturbance., gains.<controller>. or delay_steps",
        )
    if head == "gains":
        parts = path.split(".")
        if len(parts) != 3 or parts[1] not in controllers:
            raise _err(f"{where}.path", f"{path!r}: expected gains.<controller>.<gain> with a controller of {list(controllers)}")
    op = table.get("op", "set")
    if op not in OPS:
        raise _err(f"{where}.op", f"{op!r}: expected one of {list(OPS)}")
    if path == "delay_steps" and op not in ("set", "add"):
        raise _err(f"{where}.op", f"{op!r}: delay_steps takes 'set' or 'add'")
    if path == "disturbance.load_step_pct" and op != "set":
        raise _err(f"{where}.op", f"{op!r}: disturbance.load_step_pct takes 'set'")
    name = table.get("name", path)
    if not isinstance(name, str) or not name:
        raise _err(f"{where}.name", f"{name!r}: expected a non-empty string")
    if is_axis:
        if ("values" in table) == ("linspace" in table):
            raise _err(where, "expected exactly one of 'values' (a list) or 'linspace' ([start, stop, num])")
        if "values" in table:
            vals = table["values"]
            if not isinstance(vals, list) or not vals:
                raise _err(f"{where}.values", f"{vals!r}: expected a non-empty list of numbers")
            vals = tuple(_number(v, f"{where}.values") for v in vals)
        else:
            ls = table["linspace"]
            if not isinstance(ls, list) or len(ls) != 3:
                raise _err(f"{where}.linspace", f"{ls!r}: expected [start, stop, num]")
            a, b = _number(ls[0], f"{where}.linspace[0]"), _number(ls[1], f"{where}.linspace[1]")
            num = _number(ls[2], f"{where}.linspace[2]", 1, None, lo_open=False, integer=True)
            vals = tuple(float(v) for v in np.round(np.linspace(a, b, num), 12))
        if len(set(vals)) != len(vals):
            raise _err(f"{where}.values", f"{list(vals)!r}: values repeat")
        if path == "delay_steps":
            for v in vals:
                if not float(v).is_integer():
                    raise _err(f"{where}.values", f"{v!r}: delay_steps needs integers")
            vals = tuple(int(v) for v in vals)
        return Axis(name=name, path=path, op=op, values=vals)
    dist = table.get("dist")
    if dist not in DISTS:
        raise _err(f"{where}.dist", f"{dist!r}: expected one of {list(DISTS)}")
    needed = DISTS[dist]
    allowed_here = set(needed) | {"clip"} | ({"p"} if dist == "choice" else set()) | (
        {"median"} if dist == "lognormal" else set()
    )
    for k in table:
        if k not in allowed_here | {"name", "path", "op", "dist"}:
            raise ConfigError(f"unknown key {where}.{k} for dist {dist!r}: expected one of {sorted(allowed_here)}")
    args = {}
    for k in needed:
        if k == "median" and k not in table:
            continue
        if k not in table:
            raise _err(where, f"dist {dist!r} needs {k!r}")
    if dist == "normal":
        args["mean"] = float(_number(table["mean"], f"{where}.mean"))
        args["std"] = float(_number(table["std"], f"{where}.std", 0.0))
    elif dist == "uniform":
        lo, hi = _number(table["low"], f"{where}.low"), _number(table["high"], f"{where}.high")
        if not hi > lo:
            raise _err(f"{where}.high", f"{hi!r} must exceed low = {lo!r}")
        args.update(low=float(lo), high=float(hi))
    elif dist == "lognormal":
        args["median"] = float(_number(table.get("median", 1.0), f"{where}.median", 0.0))
        args["sigma"] = float(_number(table["sigma"], f"{where}.sigma", 0.0))
    elif dist == "integers":
        lo = _number(table["low"], f"{where}.low", integer=True)
        hi = _number(table["high"], f"{where}.high", integer=True)
        if hi < lo:
            raise _err(f"{where}.high", f"{hi!r} must be >= low = {lo!r}")
        args.update(low=lo, high=hi)
    else:
        vals = table["values"]
        if not isinstance(vals, list) or not vals:
            raise _err(f"{where}.values", f"{vals!r}: expected a non-empty list of numbers")
        args["values"] = tuple(_number(v, f"{where}.values") for v in vals)
        if "p" in table:
            p = table["p"]
            if not isinstance(p, list) or len(p) != len(vals):
                raise _err(f"{where}.p", f"{p!r}: expected {len(vals)} probabilities")
            p = tuple(float(_number(x, f"{where}.p", 0.0, 1.0, lo_open=False, hi_open=False)) for x in p)
            if abs(sum(p) - 1.0) > 1e-9:
                raise _err(f"{where}.p", f"{list(p)!r} sums to {sum(p)!r}: expected 1")
            args["p"] = p
    clip = None
    if "clip" in table:
        c = table["clip"]
        if not isinstance(c, list) or len(c) != 2:
            raise _err(f"{where}.clip", f"{c!r}: expected [lo, hi]")
        lo, hi = _number(c[0], f"{where}.clip[0]"), _number(c[1], f"{where}.clip[1]")
        if not hi > lo:
            raise _err(f"{where}.clip", f"{c!r}: expected lo < hi")
        clip = (lo, hi)
    if path == "delay_steps" and dist not in ("integers", "choice"):
        raise _err(f"{where}.dist", f"{dist!r}: delay_steps needs an integer distribution ('integers' or 'choice')")
    return Distribution(name=name, path=path, op=op, dist=dist, args=tuple(sorted(args.items())), clip=clip)


def parse_study(data: dict, source: str = "<study>", check_controllers: bool = True) -> Study:
    """Validate a study table (as read from TOML) and return a :class:`Study`.

    Parameters
    ----------
    data : dict
        The study table (see ``docs/robustness.md``).
    source : str
        Where it came from (for messages).
    check_controllers : bool
        Check that every controller is registered (``ehra.controllers.list_controllers``).

    Raises
    ------
    ConfigError
        Unknown keys, bad types, impossible ranges or values outside a parameter's range,
        naming the field.
    """
    from ..controllers import list_controllers
    from ..metrics import METRIC_NAMES
    from ..sim import n_steps_for

    if isinstance(data, dict):
        for k in _BASE_KEYS:
            if k in data:
                raise ConfigError(
                    f"{k}: the study's scenario is its [base] table now: write base.{k} "
                    f"(e.g. [base] {k} = ...; [base.{k}] for a table)"
                )
    _check_keys(data, _TOP_KEYS, "")
    for req in ("name", "kind", "controllers"):
        if req not in data:
            raise ConfigError(f"{source}: missing key {req!r}")
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise _err("name", f"{name!r}: expected a non-empty string")
    kind = data["kind"]
    if kind not in ("sweep", "montecarlo"):
        raise _err("kind", f"{kind!r}: expected 'sweep' or 'montecarlo'")
    seed = _number(data.get("seed", 0), "seed", 0, 2**63, lo_open=False, integer=True)
    base_sc, base_cfg = _parse_base(data.get("base", {}))
    preset, plant = base_cfg["preset"], base_sc.plant
    ctrls = data["controllers"]
    if not isinstance(ctrls, list) or not ctrls or not all(isinstance(c, str) for c in ctrls):
        raise _err("controllers", f"{ctrls!r}: expected a non-empty list of controller names")
    if len(set(ctrls)) != len(ctrls):
        raise _err("controllers", f"{ctrls!r}: names repeat")
    if check_controllers:
        available = list_controllers()
        missing = [c for c in ctrls if c not in available]
        if missing:
            raise _err(
                "controllers",
                f"{missing!r} not available in this installation (registered: {available}); "
                "remove them from the study or install the controller modules",
            )
    duration = float(base_sc.duration)
    if kind == "sweep" and "n" in data:
        raise ConfigError("n: applies to Monte Carlo studies; a sweep takes 'repeats' (draws per grid point)")
    if kind == "montecarlo" and "repeats" in data:
        raise ConfigError("repeats: applies to sweeps; a Monte Carlo study takes 'n' (number of draws)")
    # default from measured throughput (IBSOC, hifi plant, rig-tolerance draws, 2 s, CPU s
    # per scenario): 16 -> 0.0098, 50 -> 0.0106, 128 -> 0.0135, 256 -> 0.0166 (a batch's
    # working set leaves the cache); below ~16 the per-chunk set-up dominates
    chunk_size = _number(data.get("chunk_size", 32), "chunk_size", 1, None, lo_open=False, integer=True)
    repeats = _number(data.get("repeats", 1), "repeats", 1, None, lo_open=False, integer=True)
    n = _number(data.get("n", 100), "n", 1, None, lo_open=False, integer=True)
    delay = base_sc.delay_steps
    design = data.get("design", "nominal")
    if design not in ("nominal", "perturbed"):
        raise _err("design", f"{design!r}: expected 'nominal' or 'perturbed'")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise _err("description", f"{description!r}: expected a string")
    if "gains" in data and not isinstance(data["gains"], dict):
        raise _err("gains", f"expected a table, got {data['gains']!r}")
    for c in data.get("gains", {}):
        if c not in ctrls:
            raise ConfigError(f"unknown key gains.{c}: expected one of the study's controllers {ctrls}")
    axes_raw = data.get("axis", [])
    params_raw = data.get("param", [])
    if not isinstance(axes_raw, list) or not isinstance(params_raw, list):
        raise ConfigError("axis and param: expected arrays of tables ([[axis]], [[param]])")
    axes = tuple(_parse_item(t, f"axis[{i}]", True, ctrls) for i, t in enumerate(axes_raw))
    params = tuple(_parse_item(t, f"param[{i}]", False, ctrls) for i, t in enumerate(params_raw))
    names = [it.name for it in axes + params]
    for nm in names:
        if names.count(nm) > 1:
            raise ConfigError(f"parameter name {nm!r} is used twice in axis/param: expected unique names")
        if nm in FIXED_COLUMNS or nm in METRIC_NAMES:
            raise ConfigError(f"parameter name {nm!r} clashes with a results column: choose another 'name'")
    paths = [it.path for it in axes + params]
    for p in paths:
        if paths.count(p) > 1:
            raise ConfigError(f"parameter path {p!r} appears twice in axis/param: expected each path once")
    if kind == "sweep" and not axes:
        raise ConfigError(f"{source}: a sweep needs at least one [[axis]]")
    if kind == "montecarlo" and not params:
        raise ConfigError(f"{source}: a Monte Carlo study needs at least one [[param]]")

    rig = base_sc.rig
    try:
        n_steps_for(duration, float(rig.control.sample_time))
    except ConfigError as exc:
        raise ConfigError(f"base.duration: {exc}") from None
    lst = data.get("load_step_time", duration / 2.0)
    lst = float(_number(lst, "load_step_time", 0.0, duration))
    fail = data.get("fail_error_rad", 0.5 * float(rig.actuator.theta_max - rig.actuator.theta_min))
    fail = float(_number(fail, "fail_error_rad", 0.0))
    study = Study(
        name=name, description=description, kind=kind, seed=int(seed), preset=preset, plant=plant,
        controllers=tuple(ctrls), duration=duration, chunk_size=int(chunk_size),
        n_draws=int(repeats if kind == "sweep" else n), delay_steps=int(delay), fail_error_rad=fail,
        design=design, load_step_time=lst, config=json.loads(json.dumps(data)), axes=axes, params=params,
    )
    _validate_values(study, check_controllers)
    return study


def _validate_values(study: Study, check_controllers: bool) -> None:
    """Build every axis value and every distribution extreme alone on the base scenario."""
    from ..references import check_feasible

    base_rig = study.base_rig
    ref = study.base_reference
    study.base_disturbance(base_rig)
    if check_controllers:
        for c in study.controllers:
            study.base_gains(c)
    check_feasible(ref, base_rig, study.duration)
    for i, it in enumerate(study.items):
        where = f"{'axis' if isinstance(it, Axis) else 'param'}[{i if isinstance(it, Axis) else i - len(study.axes)}]"
        vals = it.values if isinstance(it, Axis) else it.extremes()
        for v in vals:
            if not check_controllers and it.path.startswith("gains."):
                continue
            try:
                sc = build_scenario(study, {it.name: v}, only=(it,))
            except EhraError as exc:
                raise ConfigError(f"{where} ({it.path}) value {v!r}: {exc}") from None
            if it.path.startswith("reference."):
                try:
                    check_feasible(sc["reference"], base_rig, study.duration)
                    if check_controllers:
                        from ..controllers import get_controller

                        period = getattr(sc["reference"], "period", None)
                        for c in study.controllers:
                            get_controller(c).make_params(
                                base_rig, study.base_gains(c), None if period is None else float(period)
                            )
                except EhraError as exc:
                    raise ConfigError(f"{where} ({it.path}) value {v!r}: {exc}") from None


def list_studies() -> list[str]:
    """Names of the studies shipped in the package (``ehra/data/studies/*.toml``)."""
    folder = resources.files("ehra") / "data" / "studies"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_study(path, check_controllers: bool = True) -> Study:
    """Read and validate a study file, or a shipped study by name (``paper-robustness``).

    Raises
    ------
    ConfigError
        The file is missing, is not valid TOML, or fails validation.
    """
    p = Path(path)
    if not p.exists():
        shipped = resources.files("ehra") / "data" / "studies" / f"{path}.toml"
        if shipped.is_file():
            text = shipped.read_text()
            source = f"{path} (shipped)"
        else:
            raise ConfigError(f"study {str(path)!r}: no such file and no shipped study of that name ({list_studies()})")
    else:
        text = p.read_text()
        source = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return parse_study(data, source, check_controllers)


# ---------------------------------------------------------------------------
# Scenarios
# ---------------------------------------------------------------------------


def _get_path(obj, path):
    for part in path.split("."):
        if not dataclasses.is_dataclass(obj) or part not in {f.name for f in dataclasses.fields(obj)}:
            raise ConfigError(f"unknown parameter path component {part!r} in {path!r}")
        obj = getattr(obj, part)
    return obj


def _apply(op, base, v):
    if isinstance(base, (bool, str, int)) or dataclasses.is_dataclass(base) or isinstance(base, tuple):
        raise ConfigError(f"not a float parameter (value {base!r}): switches, sizes and names are compile-time "
                          "constants and cannot vary within a study")
    if base is None and op != "set":
        raise ConfigError(f"op = {op!r} needs a nominal value, but the parameter is derived from the rig (None): "
                          "use op = 'set', or give the nominal value in the study's [rig] table")
    base = float(base) if base is not None else None
    if op == "set":
        return float(v)
    if op == "scale":
        return base * v
    if op == "percent":
        return base * (1.0 + v / 100.0)
    return base + v


def build_scenario(study: Study, values: dict, only=None) -> dict:
    """The objects of one scenario.

    Parameters
    ----------
    study : Study
    values : dict
        Parameter name -> value (of the study's axes and params; missing ones keep
        their base value).
    only : sequence of Axis/Distribution, optional
        Apply only these items (validation).

    Returns
    -------
    dict
        ``rig`` (plant), ``design_rig``, ``reference``, ``disturbance``, ``gains``
        (controller -> gains dataclass or dict), ``delay_steps``.

    Raises
    ------
    EhraError
        A value is outside its parameter's range.
    """
    from ..params import replace_path

    items = study.items if only is None else tuple(only)
    base_rig = study.base_rig
    rig = base_rig
    ref = study.base_reference
    ref0 = ref
    gains: dict[str, Any] = {}
    delay = study.delay_steps
    dist_vals = {}
    load_step = None
    for it in items:
        if it.name not in values:
            continue
        v = values[it.name]
        head, _, rest = it.path.partition(".")
        if head == "rig":
            rig = replace_path(rig, rest, _apply(it.op, _get_path(base_rig, rest), v))
        elif head == "reference":
            ref = replace_path(ref, rest, _apply(it.op, _get_path(ref0, rest), v))
        elif head == "disturbance":
            if rest == "load_step_pct":
                load_step = float(v)
            else:
                dist_vals[rest] = (it.op, v)
        elif head == "gains":
            ctrl, _, gname = rest.partition(".")
            if ctrl not in gains:
                gains[ctrl] = study.base_gains(ctrl)
            gains[ctrl] = replace_path(gains[ctrl], gname, _apply(it.op, _get_path(study.base_gains(ctrl), gname), v))
        else:  # delay_steps
            iv = int(round(float(v)))
            delay = iv if it.op == "set" else study.delay_steps + iv
            if delay < 0:
                raise ConfigError(f"delay_steps = {delay}: expected a non-negative integer")
    dist0 = study.base_disturbance(rig)
    dist = dist0
    for rest, (op, v) in dist_vals.items():
        dist = replace_path(dist, rest, _apply(op, _get_path(dist0, rest), v))
    if any(it.path == "disturbance.load_step_pct" for it in study.items):
        pct = 0.0 if load_step is None else load_step
        dist = dataclasses.replace(
            dist,
            step_times=tuple(dist.step_times) + (study.load_step_time,),
            step_values=tuple(dist.step_values) + (pct / 100.0 * float(rig.load.torque),),
        )
    return {
        "rig": rig,
        "design_rig": base_rig if study.design == "nominal" else rig,
        "reference": ref,
        "disturbance": dist,
        "gains": gains,
        "delay_steps": delay,
    }


def scenario_table(study: Study):
    """The scenarios of ``study`` as a :class:`pandas.DataFrame`.

    Columns: ``scenario``, ``draw``, ``grid``, ``seed`` (of the noise), one column per
    axis and per random parameter, and ``delay_steps``. Rows are ordered by scenario id.
    """
    import pandas as pd

    from ..sim import scenario_seeds

    grid = list(itertools.product(*[a.values for a in study.axes])) if study.axes else [()]
    n_grid = len(grid)
    seeds = scenario_seeds(study.seed, study.n_draws)
    rows = []
    for d in range(study.n_draws):
        rng = np.random.default_rng(np.random.SeedSequence(study.seed, spawn_key=(d,)))
        drawn = {p.name: p.draw(rng) for p in study.params}
        for g, point in enumerate(grid):
            row = {"scenario": d * n_grid + g, "draw": d, "grid": g, "seed": int(seeds[d])}
            row.update({a.name: v for a, v in zip(study.axes, point)})
            row.update(drawn)
            rows.append(row)
    df = pd.DataFrame(rows)
    delay_item = [it for it in study.items if it.path == "delay_steps"]
    if delay_item:
        it = delay_item[0]
        col = df[it.name].round().astype(int)
        df["delay_steps"] = col if it.op == "set" else study.delay_steps + col
    else:
        df["delay_steps"] = study.delay_steps
    return df


@dataclass(frozen=True)
class Chunk:
    """A batch of scenarios of one controller and one delay, run as one program.

    Attributes
    ----------
    id : str
        ``<controller>-d<delay>-s<structure>-<k>``; also the file name of its results.
    controller : str
    delay_steps : int
    rows : tuple of dict
        The scenario rows (as in :func:`scenario_table`).
    shape : int
        Batch size of the compiled program (rows are padded up to it).
    """

    id: str
    controller: str
    delay_steps: int
    rows: tuple
    shape: int


def _structure_key(study: Study, ctrl: str, row: dict, cache: dict) -> str:
    """Pytree structure of the controller parameters of a scenario (static fields such as
    a learning memory sized by the reference period differ between scenarios that
    cannot share a compiled program)."""
    import jax

    from ..controllers import get_controller

    items = tuple(it for it in study.items if it.path.startswith(("reference.", "gains.")))
    sig = tuple(row[it.name] for it in items)
    if sig not in cache:
        sc = build_scenario(study, {it.name: row[it.name] for it in items}, only=items)
        spec = get_controller(ctrl)
        gains = sc["gains"].get(ctrl) or study.base_gains(ctrl)
        period = getattr(sc["reference"], "period", None)
        cparams = spec.make_params(sc["design_rig"], gains, None if period is None else float(period))
        cache[sig] = str(jax.tree_util.tree_structure((cparams, sc["reference"], sc["disturbance"])))
    return cache[sig]


def plan_chunks(study: Study, table) -> list[Chunk]:
    """Cut the scenario table into chunks.

    Scenarios are grouped per controller by delay and by the static structure of the
    controller parameters (e.g. a learning memory sized by the reference period); each
    group is cut into chunks of ``chunk_size`` in scenario order. Deterministic: the
    same study gives the same chunks.
    """
    chunks = []
    records = table.to_dict("records")
    for ctrl in study.controllers:
        cache: dict = {}
        groups: dict[int, dict[str, list]] = {}  # delay -> structure -> rows (insertion-ordered)
        for r in records:
            try:
                skey = _structure_key(study, ctrl, r, cache)
            except EhraError:
                skey = "invalid"  # recorded as failed by run_chunk
            groups.setdefault(int(r["delay_steps"]), {}).setdefault(skey, []).append(r)
        for delay in sorted(groups):
            for sid, group in enumerate(groups[delay].values()):
                shape = min(study.chunk_size, len(group))
                for k in range(0, len(group), shape):
                    chunks.append(
                        Chunk(
                            id=f"{ctrl}-d{delay}-s{sid}-{k // shape:05d}",
                            controller=ctrl,
                            delay_steps=delay,
                            rows=tuple(group[k : k + shape]),
                            shape=shape,
                        )
                    )
    return chunks


# ---------------------------------------------------------------------------
# Worker side
# ---------------------------------------------------------------------------


def _enable_compile_cache():
    """Turn on JAX's persistent compilation cache (:func:`ehra._cache.enable_compilation_cache`,
    ``$EHRA_CACHE_DIR``) unless a cache directory is set already, so that worker processes
    and later runs reuse each other's compiled programs."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    from .._cache import enable_compilation_cache

    enable_compilation_cache()


def _clean(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


def run_chunk(study: Study, chunk: Chunk) -> list[dict]:
    """Run one chunk and return its result rows (one per scenario).

    Runs whose state became non-finite, whose scores are not finite, or whose max |e|
    exceeds ``study.fail_error_rad`` get ``status = 'failed'`` and a ``reason``;
    scenarios whose parameters are invalid are failed without being simulated.

    Returns
    -------
    list of dict
        Scenario columns, ``controller``, ``chunk``, ``status``, ``reason``,
        ``first_bad_step`` and every score of :data:`ehra.metrics.METRIC_NAMES`.
    """
    import ehra  # noqa: F401  (float64 in a fresh worker)

    from ..metrics import METRIC_NAMES
    from ..sim import simulate_batch

    from ..controllers import get_controller, make_gains

    _enable_compile_cache()
    spec = get_controller(chunk.controller)
    ctrl = chunk.controller
    built, bad = [], {}
    for i, row in enumerate(chunk.rows):
        try:
            sc = build_scenario(study, row)
        except EhraError as exc:
            bad[i] = f"invalid parameters: {exc}"
            continue
        gains = sc["gains"].get(ctrl, study.config.get("gains", {}).get(ctrl))
        try:  # the controller design of this scenario (a drawn bound above its upper bound, ...)
            g = gains if dataclasses.is_dataclass(gains) else make_gains(spec, gains)
            period = getattr(sc["reference"], "period", None)
            spec.make_params(sc["design_rig"], g, None if period is None else float(period))
        except (MemoryError, RecursionError):
            raise
        except Exception as exc:
            bad[i] = f"controller design failed: {type(exc).__name__}: {exc}"
            continue
        built.append((i, sc))
    out_rows = []
    metrics = {}
    fbs = {}
    sim_error = None
    if built:
        members = list(built) + [built[-1]] * (chunk.shape - len(built))
        scen = [b for _, b in members]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = simulate_batch(
                    [s["rig"] for s in scen],
                    ctrl,
                    [s["reference"] for s in scen],
                    [s["disturbance"] for s in scen],
                    seeds=[int(chunk.rows[i]["seed"]) for i, _ in members],
                    plant=study.plant,
                    gains=[s["gains"].get(ctrl, study.config.get("gains", {}).get(ctrl)) for s in scen],
                    duration=study.duration,
                    signals=(),  # scores and final states only: memory independent of the horizon
                    delay_steps=chunk.delay_steps,
                    allow_infeasible=True,
                    design_rigs=[s["design_rig"] for s in scen],
                )
            dt = float(res.meta["sample_time"])
            for j, (i, _) in enumerate(built):
                metrics[i] = {k: float(np.asarray(res.metrics[k])[j]) for k in METRIC_NAMES}
                fbs[i] = (int(np.asarray(res.first_bad_step)[j]), dt, res.verdict[j])
        except (MemoryError, RecursionError):
            raise
        except Exception as exc:  # deterministic for these inputs: every member is a failed row
            sim_error = f"simulation failed: {type(exc).__name__}: {exc}"
    for i, row in enumerate(chunk.rows):
        rec = {k: _clean(v) for k, v in row.items()}
        rec["controller"] = chunk.controller
        rec["chunk"] = chunk.id
        reason = bad.get(i) or (sim_error if i not in metrics else None)
        if reason is None:
            try:
                m = metrics[i]
                k_bad, dt, verdict = fbs[i]
                reason = ""
                if k_bad >= 0:
                    reason = f"non-finite state at step {k_bad} (t = {k_bad * dt:.6g} s)"
                elif not verdict.ok:
                    reason = verdict.message
                elif not all(math.isfinite(v) for v in m.values()):
                    reason = "non-finite score: " + ", ".join(k for k, v in m.items() if not math.isfinite(v))
                elif m["max_abs_err_rad"] > study.fail_error_rad:
                    reason = (
                        f"max |e| = {m['max_abs_err_rad']:.4g} rad exceeds fail_error_rad = "
                        f"{study.fail_error_rad:.4g} rad (ran away)"
                    )
                rec.update(status=STATUS_FAILED if reason else STATUS_OK, reason=reason, first_bad_step=k_bad)
                rec.update(m)
            except Exception as exc:  # scoring: still one failed row
                reason = f"scoring failed: {type(exc).__name__}: {exc}"
        if rec.get("status") is None:
            rec.update(status=STATUS_FAILED, reason=reason, first_bad_step=-1)
            rec.update({k: float("nan") for k in METRIC_NAMES})
        out_rows.append(rec)
    return out_rows


def _worker_init(parent_pid=None):
    import ehra  # noqa: F401

    from .._pool import worker_setup

    worker_setup(parent_pid)  # dies with the driver (SIGKILL included), leaves Ctrl-C to it
    _enable_compile_cache()


# ---------------------------------------------------------------------------
# Driver side
# ---------------------------------------------------------------------------


def _results_dir(out: Path) -> Path:
    return out / "results"


def _chunk_file(out: Path, chunk_id: str) -> Path:
    return _results_dir(out) / f"chunk-{chunk_id}.parquet"


CHUNK_META_KEY = b"ehra.chunk"


def _rows_digest(df) -> str:
    """SHA-256 of a chunk's rows (strict JSON of its records: floats exact, NaN as null)."""
    from .._atomic import dumps

    return hashlib.sha256(dumps(df.to_dict("records"), indent=None, sort_keys=True).encode()).hexdigest()


def _write_chunk(out: Path, chunk: Chunk, rows: list[dict], columns: list[str], study_hash: str = "") -> None:
    """Write a chunk's rows as Parquet with, in the file's metadata, the study hash, the
    ehra version, the chunk id, its row count and a checksum of the rows (temporary
    name, fsync, atomic rename)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .. import __version__

    df = pd.DataFrame(rows)
    df = df[[c for c in columns if c in df.columns]]
    info = {
        "study_hash": study_hash,
        "ehra_version": __version__,
        "chunk": chunk.id,
        "n_rows": len(df),
        "rows_sha256": _rows_digest(df),
    }
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), CHUNK_META_KEY: json.dumps(info).encode()})
    final = _chunk_file(out, chunk.id)
    tmp = final.with_name(f".tmp-{os.getpid()}-{final.name}")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except OSError as exc:
        from .._atomic import OutputError, describe_os_error

        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(
            f"could not write {final}: {describe_os_error(exc)}; the finished chunks are kept, rerun to resume"
        ) from None


def chunk_problem(path: Path, chunk_id: str, n_rows: int, study_hash: str) -> str | None:
    """Why the chunk file ``path`` cannot be reused (``None``: it is complete and ours).

    A chunk is redone when it is unreadable or truncated, was written by another study
    (its recorded study hash), by another ehra version, for another chunk or row count,
    or its rows do not match their checksum.
    """
    import pyarrow.parquet as pq

    from .. import __version__

    try:
        table = pq.read_table(path)
        info = json.loads((table.schema.metadata or {})[CHUNK_META_KEY])
    except KeyError:
        return "foreign (no ehra chunk record)"
    except Exception as exc:  # pyarrow raises several types for a truncated or garbled file
        return f"unreadable ({type(exc).__name__})"
    if info.get("study_hash") != study_hash:
        return f"foreign (study hash {info.get('study_hash')})"
    if info.get("ehra_version") != __version__:
        return f"stale (ehra {info.get('ehra_version')})"
    if info.get("chunk") != chunk_id or info.get("n_rows") != n_rows or table.num_rows != n_rows:
        return "wrong chunk or row count"
    if _rows_digest(table.to_pandas()) != info.get("rows_sha256"):
        return "checksum mismatch"
    return None


_LOCK = ".lock"


@contextlib.contextmanager
def study_lock(out: Path):
    """Hold an exclusive lock on study folder ``out`` (``fcntl.flock`` on ``out/.lock``,
    released by the kernel when the process dies), or raise :class:`ConfigError` naming
    the process that holds it."""
    import socket

    path = out / _LOCK
    fh = open(path, "a+")
    try:
        try:
            import fcntl

            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            raise ConfigError(
                f"{out} is being written by {holder}: expected one writer per study folder; wait for it to "
                "finish (or stop it), or use another --out"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"process {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        yield
    finally:
        fh.close()


def _study_info(study: Study) -> dict:
    from .. import __version__

    return {
        "name": study.name,
        "kind": study.kind,
        "hash": study.hash,
        "n_draws": study.n_draws,
        "n_scenarios": study.n_scenarios,
        "controllers": list(study.controllers),
        "axes": [a.name for a in study.axes],
        "params": [p.name for p in study.params],
        "ehra_version": __version__,
        "study": study.canonical(),
        "description": study.description,
    }


def _prepare_out(study: Study, out: Path, table) -> None:
    """Check ``out/study.json`` against ``study`` (or write it), and delete temporary
    files of dead processes. Called with the study lock held."""
    from .._atomic import pid_alive, write_json

    _results_dir(out).mkdir(exist_ok=True)
    manifest = out / "study.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise ConfigError(
                f"{manifest}: unreadable ({short(str(exc))}); delete it to go on: every chunk records its study "
                "hash and is checked against it, so chunks of another study are redone, never reused"
            ) from None
        if old.get("hash") != study.hash:
            raise ConfigError(
                f"{out} holds results of another study (hash {short(old.get('hash'))}, name {short(old.get('name'))}, "
                f"{short(old.get('n_draws'))} draws); this one has hash {study.hash} ({study.n_draws} draws): "
                "use another --out directory or delete it"
            )
    if not manifest.exists() or not (out / "scenarios.parquet").exists():
        tmp = out / f".tmp-{os.getpid()}-scenarios.parquet"
        table.to_parquet(tmp, index=False)
        os.replace(tmp, out / "scenarios.parquet")
        write_json(manifest, _study_info(study))
    for folder in (out, _results_dir(out)):
        for stale in folder.glob(".tmp-*"):
            pid = stale.name.split("-")[1] if stale.name.count("-") >= 2 else ""
            if pid.isdigit() and pid_alive(int(pid)) and int(pid) != os.getpid():
                continue  # a live process's file (the lock makes this a process of another host or a leftover)
            with contextlib.suppress(OSError):
                stale.unlink()


def _columns(study: Study) -> list[str]:
    from ..metrics import METRIC_NAMES

    names = [it.name for it in study.items]
    return ["scenario", "draw", "grid", "seed", "controller", *names, "delay_steps", "chunk", "status",
            "reason", "first_bad_step", *METRIC_NAMES]


class _Progress:
    def __init__(self, total, initial, desc, enabled):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit="run", dynamic_ncols=True,
                            disable=None, smoothing=0.1)
        self.failed = 0

    def update(self, rows):
        self.failed += sum(r["status"] != STATUS_OK for r in rows)
        if self.bar is not None:
            self.bar.update(len(rows))
            self.bar.set_postfix(failed=self.failed)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _local_executor(jobs):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init, initargs=(os.getpid(),))


DASK_CONNECT_TIMEOUT_S = 10


def _check_scheduler_address(address: str) -> None:
    from urllib.parse import urlsplit

    if not isinstance(address, str) or "://" not in address:
        raise ConfigError(
            f"--scheduler {short(address)}: expected a Dask scheduler address such as tcp://HOST:PORT, "
            "tls://HOST:PORT (or inproc://...)"
        )
    parts = urlsplit(address)
    if parts.scheme not in ("tcp", "tls", "ucx", "ws", "wss", "inproc"):
        raise ConfigError(f"--scheduler {short(address)}: unknown protocol {parts.scheme!r}: expected tcp:// or tls://")
    if parts.scheme != "inproc":
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise ConfigError(f"--scheduler {short(address)}: expected HOST:PORT after {parts.scheme}://")


def _dask_client(address: str):
    """A Dask client of ``address``, with a bounded connection time and a clear error for
    an unreachable address or a service that is not a Dask scheduler. ``tls://`` uses
    the Dask security configuration (``distributed.comm.tls.*``, see docs/security.md)."""
    _check_scheduler_address(address)
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            f"--scheduler {address}: Dask is not installed; install the optional extra: pip install 'ehra[dask]'"
        ) from None
    import dask
    from distributed.security import Security

    security = Security()  # from the Dask configuration (distributed.comm.tls.*, docs/security.md)
    if address.startswith("tls://") and security.get_connection_args("client").get("ssl_context") is None:
        raise ConfigError(
            f"--scheduler {address}: tls:// needs a Dask TLS configuration: set distributed.comm.tls.ca-file, "
            "distributed.comm.tls.client.cert and .key (e.g. DASK_DISTRIBUTED__COMM__TLS__CA_FILE=...; docs/security.md)"
        )
    with dask.config.set({"distributed.comm.timeouts.connect": f"{DASK_CONNECT_TIMEOUT_S}s"}):
        try:
            return Client(address, timeout=f"{DASK_CONNECT_TIMEOUT_S}s", security=security)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {address}: cannot connect to a Dask scheduler ({short(str(exc), 300)})") from None
        except (MemoryError, ValueError, TypeError, EOFError) as exc:
            raise ConfigError(
                f"--scheduler {address}: the service there does not speak the Dask protocol "
                f"({type(exc).__name__}): expected a Dask distributed scheduler"
            ) from None
        except Exception as exc:  # distributed raises its own comm errors
            raise ConfigError(
                f"--scheduler {address}: cannot use it as a Dask scheduler ({type(exc).__name__}: {short(str(exc), 300)})"
            ) from None


def run_study(
    study: Study,
    out,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    retries: int = 1,
    log=None,
):
    """Run (or resume) ``study`` into directory ``out`` and return the results table.

    Parameters
    ----------
    study : Study
    out : path
        Output directory: ``study.json``, ``scenarios.parquet``, ``results/`` (one
        Parquet file per finished chunk, recording the study hash, ehra version and a
        checksum of its rows), ``.lock`` (one writer at a time).
    jobs : int, optional
        Worker processes (default: the number of CPUs; 1 runs in this process).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://HOST:PORT`` or
        ``tls://HOST:PORT``); overrides ``jobs``.
    progress : bool
        Show a tqdm progress bar (runs done, rate, time left) on a terminal.
    retries : int
        How often to restart a broken worker pool (a killed worker) before giving up.
    log : callable, optional
        Where to print messages (default: stderr).

    Returns
    -------
    pandas.DataFrame
        :func:`read_results` of ``out`` (one row per scenario x controller). A scenario
        that fails anywhere (parameters, controller design, simulation, scoring) is a
        ``failed`` row with its reason.

    Raises
    ------
    ConfigError
        ``out`` holds another study's results, is locked by another writer, or the
        scheduler is unreachable.
    SimulationError
        Some chunks could not be run at all (a worker died repeatedly, or a Dask task
        was lost); the others are kept; rerun to retry them.
    KeyboardInterrupt, ehra._pool.Terminated
        After saving every finished chunk and stopping the workers (rerun to resume).
    """
    from ..errors import SimulationError

    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file: expected a study folder")
    table = scenario_table(study)
    chunks = plan_chunks(study, table)
    client = _dask_client(scheduler) if scheduler else None  # before anything is written
    try:
        existed = out.exists()
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            from .._atomic import OutputError, describe_os_error

            raise OutputError(f"--out {str(out)!r}: cannot create it ({describe_os_error(exc)})") from None
        try:
            with study_lock(out):
                _prepare_out(study, out, table)
                return _run_locked(study, out, table, chunks, client, jobs, progress, retries, log, SimulationError)
        except EhraError:
            if not existed:  # a failed start leaves nothing behind
                import shutil

                if not any(_results_dir(out).glob("chunk-*")):
                    shutil.rmtree(out, ignore_errors=True)
            raise
    finally:
        if client is not None:
            client.close()


def _run_locked(study, out, table, chunks, client, jobs, progress, retries, log, SimulationError):
    columns = _columns(study)
    todo, redo = [], {}
    for c in chunks:
        f = _chunk_file(out, c.id)
        if not f.exists():
            todo.append(c)
            continue
        why = chunk_problem(f, c.id, len(c.rows), study.hash)
        if why is not None:
            redo.setdefault(why.split(" (")[0], []).append(c.id)
            todo.append(c)
    if redo:
        log("redoing chunks that cannot be reused: " + "; ".join(f"{len(v)} {k}" for k, v in redo.items()))
    n_runs = len(table) * len(study.controllers)
    done_runs = sum(len(c.rows) for c in chunks if c not in todo)
    if done_runs:
        log(f"resuming {study.name}: {len(chunks) - len(todo)} of {len(chunks)} chunks already done")
    bar = _Progress(n_runs, done_runs, study.name, progress)
    errors: dict[str, str] = {}
    t0 = time.perf_counter()

    def finished(chunk, rows):
        _write_chunk(out, chunk, rows, columns, study.hash)
        bar.update(rows)

    from .._pool import Terminated

    try:
        if client is not None:
            _run_dask(study, todo, client, finished, errors)
        elif (jobs or os.cpu_count() or 1) <= 1 or len(todo) <= 1:
            _enable_compile_cache()
            for chunk in todo:
                finished(chunk, run_chunk(study, chunk))
        else:
            _run_pool(study, todo, jobs or os.cpu_count(), finished, errors, retries, log)
    except (KeyboardInterrupt, Terminated):
        bar.close()
        n_done = sum(_chunk_file(out, c.id).exists() for c in chunks)
        log(f"stopped: {n_done} of {len(chunks)} chunks saved in {out}; run the same command again to resume")
        raise
    bar.close()
    if errors:
        first = next(iter(errors.items()))
        raise SimulationError(
            f"{len(errors)} of {len(chunks)} chunks could not be run (first: {first[0]}: {first[1]}); "
            f"the other chunks are saved in {out}; rerun to retry"
        )
    log(f"{study.name}: {n_runs} runs in {out} ({time.perf_counter() - t0:.1f} s this session)")
    return read_results(out)


def _run_pool(study, todo, jobs, finished, errors, retries, log):
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    from .._pool import stop_pool

    pending = list(todo)
    attempt = 0
    while pending:
        ex = _local_executor(min(jobs, len(pending)))
        broken = []
        try:
            futures = {ex.submit(run_chunk, study, c): c for c in pending}
            for fut in as_completed(futures):
                chunk = futures[fut]
                try:
                    rows = fut.result()
                except BrokenProcessPool:
                    broken.append(chunk)
                    continue
                except Exception as exc:  # not a scenario failure (those are rows): retry on a rerun
                    errors[chunk.id] = f"{type(exc).__name__}: {exc}"
                    continue
                finished(chunk, rows)
        except BaseException:  # Ctrl-C, SIGTERM, a write error: stop every worker now
            stop_pool(ex)
            raise
        ex.shutdown(wait=True)
        pending = broken
        if pending:
            attempt += 1
            if attempt > retries:
                for c in pending:
                    errors[c.id] = "a worker process died (BrokenProcessPool)"
                return
            log(f"a worker process died; restarting the pool for {len(pending)} unfinished chunks")


def _run_dask(study, todo, client, finished, errors):
    from distributed import as_completed

    futures = {}
    for c in todo:
        f = client.submit(run_chunk, study, c, pure=False, key=f"ehra-{study.hash}-{c.id}-{time.time_ns()}")
        futures[f] = c
    try:
        for fut in as_completed(list(futures)):
            chunk = futures[fut]
            try:
                rows = fut.result()
            except Exception as exc:
                errors[chunk.id] = f"{type(exc).__name__}: {exc}"
                continue
            finished(chunk, rows)
    except BaseException:
        client.cancel(list(futures))
        raise


def read_results(out):
    """The results table of directory ``out`` (finished chunks of the study in
    ``out/study.json`` only: chunks recording another study hash, and unreadable ones,
    are left out), sorted by scenario and controller (in the study's order).

    Returns
    -------
    pandas.DataFrame
        One row per scenario x controller.
    """
    import pandas as pd

    import pyarrow.parquet as pq

    out = Path(out)
    info = json.loads((out / "study.json").read_text())
    frames = []
    for f in sorted(_results_dir(out).glob("chunk-*.parquet")):
        try:
            t = pq.read_table(f)
            rec = json.loads((t.schema.metadata or {}).get(CHUNK_META_KEY, b"{}"))
        except Exception:  # unreadable: redone by the next run
            continue
        if rec.get("study_hash") == info.get("hash"):  # never mix in another study's chunks
            frames.append(t.to_pandas())
    if not frames:
        return pd.DataFrame()
    df = pd.concat(frames, ignore_index=True)
    order = {c: i for i, c in enumerate(info["controllers"])}
    df["_c"] = df["controller"].map(order)
    df = df.sort_values(["scenario", "_c"], kind="stable").drop(columns="_c").reset_index(drop=True)
    return df
