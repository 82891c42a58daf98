"""One run, described once: :class:`Scenario`, its parser, string shortcuts and registries.

A *scenario table* is the one vocabulary of a run, the same in every file (``ehra run
--config``, the ``[base]`` of a sweep / Monte Carlo study and of the reproduction
study, ``ehra identify``'s ``rig.toml``)::

    preset = "ehra-rig-v1"        # rig preset id (ehra.presets)
    plant = "hifi"                # a registered plant (PLANTS: hifi, design) or "fmu"
    controller = "pid"            # a registered controller (ehra.controllers)
    case = "sinusoidal"           # a case of study ehra-paper-v1, or give [reference]
    duration = 10.0               # s
    seed = 0
    store_every = 1
    delay_steps = 0
    allow_infeasible = false
    disturbance = "none"          # a registered disturbance (DISTURBANCES), or a table:
    [disturbance]                 #   base = "paper" | "none" (default "none") + fields
    base = "paper"
    noise_std = 2.0
    [rig.actuator]                # any Rig field, nested (overrides of the preset)
    inertia = 0.12
    [gains]                       # gains of the controller (see docs/controllers.md)
    kp = 300.0
    [reference]                   # replaces the case: kind (REFERENCES) + fields,
    kind = "Sine"                 #   or fields alone (they change the case's reference)
    amplitude = 0.3

:func:`parse_scenario` is the one parser of this table (unknown keys, wrong types and
old spellings raise :class:`ehra.errors.ConfigError` naming the key and the spelling
expected); :func:`resolve_rig`, :func:`resolve_reference` and
:func:`resolve_disturbance` are the one set of string shortcuts of the Python API
(``simulate(rig="ehra-rig-v1", reference="chirp", disturbance="paper")``, the
Gymnasium environments). The registries :data:`REFERENCES`, :data:`DISTURBANCES`,
:func:`plant_names` and :func:`controller_names` give the choices and the help of the
command line.

One module by design (about 560 lines): the vocabulary, its one parser, its shortcuts and
its registries are one concept, the description of a run, and are read together.

The paper's numbers live in one place each: the references of its four cases in
:func:`ehra.references.paper_case`, its disturbance in
:func:`ehra.disturbances.paper_disturbance` (registered here as ``"paper"``; the
leakage ramp spans the run, whatever its length, for every entry point).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._registry import Registry
from .errors import ConfigError, ReferenceSpecError, short

__all__ = [
    "Scenario",
    "parse_scenario",
    "build_reference",
    "build_disturbance",
    "resolve_rig",
    "resolve_reference",
    "resolve_disturbance",
    "REFERENCES",
    "DISTURBANCES",
    "plant_names",
    "controller_names",
    "TOP_KEYS",
    "DEFAULTS",
    "check_seed",
]

#: Keys of a scenario table and their types.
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

#: Defaults of a scenario table (``ehra run`` with no file).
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
    # "none" (nominal load only), the one default of every entry point (``ehra run``,
    # simulate(), scenario files): the paper's protocol ("paper") is a 100-s one (load
    # steps at 30 s and 70 s), run by the study and named where a run wants it.
    "disturbance": "none",
    "rig": {},
    "gains": {},
}

#: Old spellings of earlier file dialects -> the spelling to write instead.
OLD_KEYS = {
    "rig_overrides": "[rig.<component>] tables (e.g. [rig.actuator] inertia = 0.12)",
}

CSV_EXTEND = ("error", "hold")

SEED_LIMIT = 2**63  # seeds are integers in [0, 2^63)


def check_seed(value, where: str = "seed") -> int:
    """``value`` as a seed: an integer in ``[0, 2^63)``, else :class:`ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{where} = {short(value)}: expected an integer in [0, 2^63)")
    if not 0 <= int(value) < SEED_LIMIT:
        raise ConfigError(f"{where} = {short(value)}: expected an integer in [0, 2^63)")
    return int(value)


# ---------------------------------------------------------------------------
# Registries
# ---------------------------------------------------------------------------


def _reference_classes() -> Registry:
    from . import references as R

    return Registry("reference kind", {"Sine": R.Sine, "Chirp": R.Chirp, "MultiStep": R.MultiStep,
                                       "Sawtooth": R.Sawtooth})


#: ``[reference] kind`` -> reference class of :mod:`ehra.references` (``"csv"``, a
#: user's samples, is read by :func:`ehra.references.load_csv`); a
#: :class:`ehra._registry.Registry`, as the other three.
REFERENCES = _reference_classes()


def _paper(rig, duration):
    from .disturbances import paper_disturbance

    return paper_disturbance(float(rig.load.torque), duration)


@functools.lru_cache(maxsize=1)
def _no_disturbance():
    """The one ``Disturbance()`` (frozen): built and validated once, shared by every run
    that names none (a batch of 1000 members built 1000 before)."""
    from .disturbances import Disturbance

    return Disturbance()


def _none(rig, duration):
    return _no_disturbance()


#: Named disturbances: name -> ``f(rig, duration) -> Disturbance`` (a
#: :class:`ehra._registry.Registry`). ``"paper"``: the paper's protocol on the rig's
#: nominal load, the leakage ramp over the run.
DISTURBANCES = Registry("disturbance", {"paper": _paper, "none": _none})


def plant_names() -> list[str]:
    """Registered plant models (:data:`ehra.plant.PLANTS`)."""
    from .plant import PLANTS

    return list(PLANTS)


def controller_names() -> list[str]:
    """Registered controllers (:func:`ehra.controllers.list_controllers`): the built-in
    ones in the paper's order, then any other in alphabetical order (the same list
    whatever the order in which modules were imported)."""
    from .controllers import BUILTIN_CONTROLLERS, list_controllers

    names = list_controllers()
    return [n for n in BUILTIN_CONTROLLERS if n in names] + sorted(n for n in names if n not in BUILTIN_CONTROLLERS)


def _old_kind(kind) -> str | None:
    """The registered spelling of an old/other spelling of a reference kind, else None."""
    if not isinstance(kind, str):
        return None
    for name in REFERENCES:
        if kind.lower() == name.lower() and kind != name:
            return name
    return None


# ---------------------------------------------------------------------------
# The scenario
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """Everything one closed-loop run needs (validated on construction; a JAX pytree).

    Attributes
    ----------
    rig : Rig
        The plant's parameters (SI units).
    reference : reference
        A reference of :mod:`ehra.references` (angles rad, times s).
    disturbance : Disturbance
        Exogenous load torque [N m] and leakage drift.
    gains : gains dataclass
        Gains of ``controller``.
    controller : str
        A registered controller.
    plant : str
        A registered plant model (``hifi``, ``design``) or ``fmu``.
    duration : float
        Simulated time [s].
    seed : int
        Seed of every random number of the run, in ``[0, 2^63)``.
    delay_steps : int
        Extra transport delay of the command [control steps].
    store_every : int
        Store every n-th sample.
    allow_infeasible : bool
        Run a reference faster than the pump or outside the stroke (with a warning).
    theta0 : float or None
        Initial angle [rad] (None: the reference at t = 0).
    x0 : tuple of float or None
        Initial plant state in the plant's ``state_names`` order (None: at rest).

    The array-valued members (``rig``, ``reference``, ``disturbance``, ``gains``) are
    the pytree's leaves; the rest is static (hashable) data.
    """

    rig: Any
    reference: Any
    disturbance: Any
    gains: Any
    controller: str = "pid"
    plant: str = "hifi"
    duration: float = 10.0
    seed: int = 0
    delay_steps: int = 0
    store_every: int = 1
    allow_infeasible: bool = False
    theta0: float | None = None
    x0: tuple | None = None

    def __post_init__(self):
        # the static members are checked here; rig, reference, disturbance and gains may
        # still be shortcuts (a preset name, a case name, "paper", a dict of overrides),
        # resolved and checked by ehra.sim.prepare
        if not isinstance(self.controller, str) and not hasattr(self.controller, "make_params"):
            raise ConfigError(f"controller = {short(self.controller)}: expected a controller name or ControllerSpec")
        if not isinstance(self.plant, str):
            raise ConfigError(f"plant = {short(self.plant)}: expected a plant name")
        d = self.duration
        if isinstance(d, bool) or not isinstance(d, (int, float, np.floating)) or not (math.isfinite(d) and d > 0):
            raise ConfigError(f"duration = {d!r} s: expected a positive number")
        check_seed(self.seed)
        if isinstance(self.store_every, bool) or not isinstance(self.store_every, int) or self.store_every < 1:
            raise ConfigError(f"store_every = {self.store_every!r}: expected a positive integer")
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int) or self.delay_steps < 0:
            raise ConfigError(f"delay_steps = {self.delay_steps!r}: expected a non-negative integer")
        if self.x0 is not None:
            x0 = np.asarray(self.x0, float)
            if x0.ndim != 1 or not np.all(np.isfinite(x0)):
                raise ConfigError(f"x0 = {x0.tolist()!r}: expected finite values, one per plant state")
            object.__setattr__(self, "x0", tuple(float(v) for v in x0))

    def replace(self, **changes) -> "Scenario":
        """A copy with fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)


_DATA_FIELDS = ("rig", "reference", "disturbance", "gains")


def _register_pytree():
    import jax

    meta = [f.name for f in dataclasses.fields(Scenario) if f.name not in _DATA_FIELDS]
    jax.tree_util.register_dataclass(Scenario, data_fields=list(_DATA_FIELDS), meta_fields=meta)


_register_pytree()


# ---------------------------------------------------------------------------
# String shortcuts (the Python API)
# ---------------------------------------------------------------------------


def resolve_rig(rig=None, overrides: dict | None = None, where: str = "rig"):
    """The one builder of a rig from a preset and overrides.

    Parameters
    ----------
    rig : Rig, str or None
        A :class:`ehra.params.Rig`, a preset name (:mod:`ehra.presets`), or None
        (``DEFAULTS["preset"]``, ``ehra-rig-v1``).
    overrides : dict, optional
        Nested :class:`ehra.params.Rig` fields applied on top (the ``[rig.<component>]``
        tables of a scenario table); every key and value is checked. None: none.
    where : str
        Name of the parameter in messages (``base.rig`` for a study's ``[base]``).

    Returns
    -------
    Rig

    Raises
    ------
    ConfigError
        An unknown preset, a ``rig`` of another type, an unknown or invalid override
        (named ``<where>.<component>.<field>``).
    """
    from .params import Rig, from_dict
    from .presets import get_preset

    if rig is None:
        rig = get_preset(DEFAULTS["preset"])
    elif isinstance(rig, str):
        rig = get_preset(rig)
    elif not isinstance(rig, Rig):
        raise ConfigError(f"{where} = {short(rig)}: expected a Rig or a preset name")
    return rig if overrides is None else from_dict(Rig, overrides, base=rig, prefix=where)


def resolve_reference(reference):
    """``reference`` as a reference object: one, a case name, or None (``sinusoidal``)."""
    from .references import paper_case

    if reference is None:
        return paper_case("sinusoidal")
    if isinstance(reference, str):
        return paper_case(reference)
    if not hasattr(reference, "value"):
        raise ConfigError(f"reference = {reference!r}: expected a reference object or a case name")
    return reference


def resolve_disturbance(disturbance, rig, duration: float):
    """``disturbance`` as a :class:`ehra.disturbances.Disturbance`: one, a name of
    :data:`DISTURBANCES` (built on ``rig`` over ``duration`` s), or None (the default,
    ``DEFAULTS["disturbance"]``)."""
    from .disturbances import Disturbance

    if disturbance is None:
        disturbance = DEFAULTS["disturbance"]
    if isinstance(disturbance, str):
        if disturbance not in DISTURBANCES:
            raise ConfigError(
                f"disturbance = {disturbance!r}: expected one of {list(DISTURBANCES)} or a Disturbance"
            )
        return DISTURBANCES[disturbance](rig, float(duration))
    if not isinstance(disturbance, Disturbance):
        raise ConfigError(f"disturbance = {disturbance!r}: expected a Disturbance")
    return disturbance


# ---------------------------------------------------------------------------
# The parser of a scenario table
# ---------------------------------------------------------------------------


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


def build_reference(table: dict | None, case: str, where: str = "reference"):
    """The reference of a scenario table: ``[reference]`` (``kind`` + fields, or fields
    of the case's reference alone), or the case's reference when ``table`` is empty."""
    from . import references as R
    from .params import from_dict

    if not table:
        return R.paper_case(case)
    if not isinstance(table, dict):
        raise ConfigError(f"{where} = {short(table)}: expected a table")
    table = dict(table)
    if "case" in table:
        raise ConfigError(f"{where}.case: write case = {short(table['case'])} in the scenario table, not in [reference]")
    if "kind" not in table:  # fields of the case's reference (e.g. --set reference.amplitude=0.3)
        base = R.paper_case(case)
        if "levels" in table and "levels" in {f.name for f in dataclasses.fields(base)}:
            base = dataclasses.replace(base, levels=_floats(table.pop("levels"), f"{where}.levels"))
        return from_dict(type(base), table, base=base, prefix=where)
    kind = table.pop("kind")
    if kind == "csv":
        unknown = set(table) - {"path", "smoothing", "period", "extend"}
        if unknown:
            raise ConfigError(f"unknown key(s) {sorted(unknown)} in [{where}] of kind 'csv'")
        if not isinstance(table.get("path"), str):
            raise ConfigError(f"{where} of kind 'csv' needs a 'path' (a string)")
        if table.get("extend", "error") not in CSV_EXTEND:
            raise ConfigError(f"{where}.extend = {short(table['extend'])}: expected one of {list(CSV_EXTEND)}")
        for key in ("smoothing", "period"):
            v = table.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0):
                raise ConfigError(f"{where}.{key} = {short(v)}: expected a non-negative number")
        return R.load_csv(table["path"], smoothing=table.get("smoothing"), period=float(table.get("period", 0.0)))
    if kind not in REFERENCES:
        new = _old_kind(kind)
        if new is not None:
            raise ConfigError(f"{where}.kind = {short(kind)}: write kind = {new!r} (the class name of ehra.references)")
        raise ConfigError(f"{where}.kind = {short(kind)}: expected one of {sorted([*REFERENCES, 'csv'])}")
    cls = REFERENCES[kind]
    tuples = {
        f.name: _floats(table.pop(f.name), f"{where}.{f.name}")
        for f in dataclasses.fields(cls) if f.name in table and isinstance(f.default, tuple)
    }
    base = cls(**tuples) if tuples else cls()
    return from_dict(cls, table, base=base, prefix=where)


def build_disturbance(spec, rig, duration: float, where: str = "disturbance"):
    """The disturbance of a scenario table: a name of :data:`DISTURBANCES` or a table
    ``{base = name (default "none"), <field> = value, ...}``, on ``rig`` over ``duration`` s."""
    from .disturbances import Disturbance
    from .params import from_dict

    if isinstance(spec, str):
        if spec not in DISTURBANCES:
            raise ConfigError(f"{where} = {short(spec)}: expected one of {list(DISTURBANCES)} or a table")
        return DISTURBANCES[spec](rig, float(duration))
    if not isinstance(spec, dict):
        raise ConfigError(f"{where} = {short(spec)}: expected one of {list(DISTURBANCES)} or a table")
    spec = dict(spec)
    if "preset" in spec:
        raise ConfigError(f"{where}.preset = {short(spec['preset'])}: write {where}.base = {short(spec['preset'])}")
    base_name = spec.pop("base", "none")
    if not isinstance(base_name, str) or base_name not in DISTURBANCES:
        raise ConfigError(f"{where}.base = {short(base_name)}: expected one of {list(DISTURBANCES)}")
    base = DISTURBANCES[base_name](rig, float(duration))
    for key in ("step_times", "step_values"):
        if key in spec:
            spec[key] = _floats(spec[key], f"{where}.{key}")
    if len(spec.get("step_times", base.step_times)) != len(spec.get("step_values", base.step_values)):
        raise ConfigError(
            f"{where}.step_times has {len(spec.get('step_times', base.step_times))} entries and step_values "
            f"{len(spec.get('step_values', base.step_values))}: expected the same number"
        )
    fixed = {k: spec.pop(k) for k in ("step_times", "step_values") if k in spec}
    if fixed:
        base = dataclasses.replace(base, **fixed)
    return from_dict(Disturbance, spec, base=base, prefix=where)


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


def _check_top(cfg: dict, where: str = ""):
    pre = f"{where}." if where else ""
    for key, value in cfg.items():
        if key not in TOP_KEYS:
            if key in OLD_KEYS:
                raise ConfigError(f"{pre}{key} is an old spelling: write {OLD_KEYS[key]}")
            raise ConfigError(f"unknown config key {pre + key!r}: expected one of {sorted(TOP_KEYS)}")
        expected = TOP_KEYS[key]
        if key == "rig" and isinstance(value, str):
            raise ConfigError(f"{pre}rig = {short(value)} is an old spelling: write {pre}preset = {short(value)}")
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            cfg[key] = float(value)
            continue
        if expected is int and isinstance(value, bool):
            raise ConfigError(f"{pre}{key} = {short(value)}: expected an integer")
        if not isinstance(value, expected):
            names = expected.__name__ if isinstance(expected, type) else " or ".join(t.__name__ for t in expected)
            raise ConfigError(f"{pre}{key} = {short(value)}: expected {names}")
    check_seed(cfg["seed"], f"{pre}seed")


def merge_defaults(table: dict, defaults: dict | None = None) -> dict:
    """``table`` over ``defaults`` (:data:`DEFAULTS`), deep-copied."""
    cfg = copy.deepcopy(DEFAULTS if defaults is None else defaults)
    for key, value in table.items():
        cfg[key] = copy.deepcopy(value)
    return cfg


def parse_scenario(table: dict, *, where: str = "", defaults: dict | None = None) -> tuple[Scenario, dict]:
    """The one parser of a scenario table (module docstring): validate ``table`` merged
    over ``defaults`` and build the :class:`Scenario`.

    Parameters
    ----------
    table : dict
        A scenario table (as read from TOML).
    where : str
        Prefix of the keys in messages (``"base"`` for a study's ``[base]``).
    defaults : dict, optional
        Defaults under the table (default :data:`DEFAULTS`).

    Returns
    -------
    (Scenario, dict)
        The scenario and the merged table (for replay files).

    Raises
    ------
    ConfigError
        An unknown key, an old spelling, a wrong type or an out-of-range value, named.
    """
    from .controllers import get_controller, make_gains
    from .plant import get_plant
    from .references import CASES

    if not isinstance(table, dict):
        raise ConfigError(f"{where or 'scenario'}: expected a table, got {short(table)}")
    cfg = merge_defaults(table, defaults)
    _check_top(cfg, where)
    pre = f"{where}." if where else ""
    if not math.isfinite(cfg["duration"]) or cfg["duration"] <= 0:
        raise ConfigError(f"{pre}duration = {cfg['duration']!r}: expected a positive number of seconds")
    if "fmu" in cfg or cfg["plant"] == "fmu":
        _check_fmu(cfg)
    else:
        get_plant(cfg["plant"])
    spec = get_controller(cfg["controller"])
    if "reference" not in cfg and cfg["case"] not in CASES:
        raise ConfigError(f"unknown case {cfg['case']!r}: expected one of {list(CASES)}")
    rig = resolve_rig(cfg["preset"], cfg["rig"], where=f"{pre}rig")
    gains = make_gains(spec, cfg["gains"])
    reference = build_reference(cfg.get("reference"), cfg["case"], f"{pre}reference")
    ref_table = cfg.get("reference") or {}
    if spec.learns and ref_table.get("kind") == "csv" and not ref_table.get("period"):
        warnings.warn(
            f"controller {spec.name!r} learns across periods of the reference, but the CSV reference "
            f"{ref_table.get('path')!r} has no period: learning stays off (set reference.period, in s, "
            f"e.g. --set reference.period=2.0, to learn)",
            stacklevel=3,
        )
    _check_csv_coverage(reference, cfg.get("reference"), cfg["duration"])
    dist = build_disturbance(cfg["disturbance"], rig, cfg["duration"], f"{pre}disturbance")
    scenario = Scenario(
        rig=rig,
        reference=reference,
        disturbance=dist,
        gains=gains,
        controller=spec.name,
        plant=cfg["plant"],
        duration=cfg["duration"],
        seed=cfg["seed"],
        delay_steps=cfg["delay_steps"],
        store_every=cfg["store_every"],
        allow_infeasible=cfg["allow_infeasible"],
    )
    return scenario, cfg
