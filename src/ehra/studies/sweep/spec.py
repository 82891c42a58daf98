"""The study model: axes, distributions, the validated :class:`SweepStudy` (and the
helpers that check a study table).

Part of :mod:`ehra.studies.sweep` (see its docstring for the study layout).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...controllers import get_controller, make_gains
from ...errors import ConfigError, describe_range
from ...scenario import DEFAULTS, build_disturbance, parse_scenario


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
class SweepStudy:
    """A validated study (see the module docstring and ``docs/robustness.md``).

    Attributes
    ----------
    name, description, kind : str
        ``kind`` is ``sweep`` or ``montecarlo``.
    seed : int
        Master seed of every random number of the study.
    base : Scenario
        The parsed ``[base]`` (:func:`ehra.scenario.parse_scenario`): rig, plant,
        reference, disturbance, duration and delay of every scenario before the axes and
        parameters change it (its controller and gains are the scenario defaults: a
        scenario of the study takes each controller with its ``[gains.<controller>]``,
        :func:`ehra.studies.sweep.build_scenario`). ``plant``, ``duration`` and
        ``delay_steps`` read it.
    controllers : tuple of str
    chunk_size : int
        Scenarios per vmapped program.
    n_draws : int
        Draws per grid point (``repeats`` of a sweep, ``n`` of a Monte Carlo study).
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
    base: Any = field(compare=False, repr=False)  # parsed from config["base"], which is compared
    controllers: tuple
    chunk_size: int
    n_draws: int
    fail_error_rad: float
    design: str
    load_step_time: float
    config: dict = field(repr=False)
    axes: tuple = ()
    params: tuple = ()

    # -- views of the base scenario (no second copy) ------------------------------------
    @property
    def plant(self) -> str:
        """Plant model of every scenario (``base.plant``)."""
        return self.base.plant

    @property
    def duration(self) -> float:
        """Run length [s] (``base.duration``)."""
        return float(self.base.duration)

    @property
    def delay_steps(self) -> int:
        """Base extra delay of the command [control steps] (``base.delay_steps``)."""
        return self.base.delay_steps

    @property
    def base_rig(self):
        return self.base.rig

    @property
    def base_reference(self):
        return self.base.reference

    def base_disturbance(self, rig=None):
        """The base disturbance built on ``rig`` (a named one follows the rig's load;
        None: ``base.disturbance``)."""
        if rig is None:
            return self.base.disturbance
        spec = self.config.get("base", {}).get("disturbance", DEFAULTS["disturbance"])
        return build_disturbance(spec, rig, self.duration, "base.disturbance")

    def design_rig(self, scenario):
        """The rig the controller of ``scenario`` is designed on: the base rig
        (``design = "nominal"``) or the scenario's own (``"perturbed"``)."""
        return self.base.rig if self.design == "nominal" else scenario.rig

    def base_gains(self, controller: str):
        """The gains of ``controller`` in every scenario: its defaults with the study's
        ``[gains.<controller>]`` (one object per controller)."""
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

    def with_draws(self, n: int) -> "SweepStudy":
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


#: The name before issue 21 (two classes shared it); use :class:`SweepStudy`.
Study = SweepStudy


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
        raise _err(where, f"{value!r} is out of range: expected {describe_range(lo, hi, lo_open, hi_open)}")
    return value


def _parse_base(base):
    """The scenario of a study's ``[base]`` (:func:`ehra.scenario.parse_scenario`) and
    its merged table."""
    if not isinstance(base, dict):
        raise _err("base", f"expected a scenario table, got {base!r}")
    for k, instead in _NOT_IN_BASE.items():
        if k in base:
            raise ConfigError(f"base.{k}: a study's [base] does not take it: write {instead}")
    return parse_scenario(base, where="base", defaults={**DEFAULTS, **BASE_DEFAULTS})
