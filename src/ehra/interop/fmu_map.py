"""Map files: which FMU variables are the plant's inputs and outputs.

A map file (TOML) tells :func:`ehra.interop.simulate_fmu` how an FMU's variables
correspond to ehra's plant signals. Example (the test-fixture FMU)::

    [fmu]
    interface = "co-simulation"     # "auto" (default), "co-simulation" or "model-exchange"
    steps_per_control_period = 1    # doStep calls per control period (co-simulation)
    tolerance = 1e-8                # relative tolerance of FMPy's CVode (model exchange)

    [inputs]
    pump_speed = { name = "pump_speed" }                 # required
    load_torque = { name = "load_torque", scale = 1.0 }  # optional
    # leakage_factor = { name = "..." }                  # optional

    [outputs]
    theta = { name = "theta" }                           # required
    omega = { name = "omega" }
    p1 = { name = "p1", scale = 1e5, offset = 0.0 }      # e.g. an FMU in bar
    p2 = { name = "p2", scale = 1e5 }
    # motor_speed = { name = "..." }                     # optional

    [start]                                              # optional start values
    theta0 = 0.0

Units: for every mapped variable ``ehra_value = scale * fmu_value + offset`` in ehra's SI
units (rad, rad/s, N.m, Pa gauge, 1). Inputs are converted the other way,
``fmu_value = (ehra_value - offset) / scale``. The units the FMU *declares* in its
``modelDescription.xml`` (a variable's ``unit`` or that of its ``declaredType``) are
read and checked by :func:`check_map`:

* a map entry **without** ``scale``/``offset`` takes the conversion from the declared
  unit: ehra's own unit (``rad``, ``rad/s``, ``N.m``, ``Pa``, ``1`` and usual spellings)
  converts with scale 1; another unit converts with the factor and offset of its
  ``<UnitDefinitions>`` entry when its base-unit exponents are those of ehra's unit
  (``rpm`` with ``rad=1, s=-1, factor=0.10471975511965977``), or with the factor of a
  short built-in table (:data:`KNOWN_UNITS`: ``deg``, ``rpm``, ``bar``, ``kPa``, ...); any
  other declared unit (``m`` for the angle) is an **error**;
* a map entry **with** ``scale``/``offset`` states the conversion itself and is used as
  given (an absolute pressure in bar: ``scale = 1e5, offset = -101325``, which no unit
  definition can say); an optional ``unit = "bar"`` in the entry is then checked against
  the declared unit;
* an FMU that declares no unit is taken at its word in the map (scale 1 unless stated).

Start values are written to the FMU before initialisation, in FMU units. Inputs must be
FMU variables of causality ``input``, outputs of causality ``output``, start values
``parameter`` or ``input`` variables; all must be ``Real``. :func:`load_map` reports every
problem of the file at once, :func:`check_map` every mismatch with an FMU.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError, SimulationError

__all__ = [
    "VariableMap", "FmuMap", "FmuError", "FmuMapError", "format_problems", "load_map", "parse_map", "check_map", "resolve_units",
    "declared_unit", "unit_conversion", "INPUT_ROLES", "OUTPUT_ROLES", "KNOWN_UNITS",
]

#: input roles -> (required, unit)
INPUT_ROLES = {"pump_speed": (True, "rad/s"), "load_torque": (False, "N.m"), "leakage_factor": (False, "1")}
#: output roles -> (required, unit)
OUTPUT_ROLES = {
    "theta": (True, "rad"),
    "omega": (False, "rad/s"),
    "p1": (False, "Pa"),
    "p2": (False, "Pa"),
    "motor_speed": (False, "rad/s"),
}
INTERFACES = ("auto", "co-simulation", "model-exchange")
_SECTIONS = ("fmu", "inputs", "outputs", "start")
_FMU_KEYS = ("interface", "steps_per_control_period", "tolerance")
_VAR_KEYS = ("name", "scale", "offset", "unit")

#: Base-unit exponents (kg, m, s, A, K, mol, cd, rad) of ehra's unit of each role.
_DIMENSION = {
    "rad": (0, 0, 0, 0, 0, 0, 0, 1),
    "rad/s": (0, 0, -1, 0, 0, 0, 0, 1),
    "N.m": (1, 2, -2, 0, 0, 0, 0, 0),
    "Pa": (1, -1, -2, 0, 0, 0, 0, 0),
    "1": (0, 0, 0, 0, 0, 0, 0, 0),
}
#: Spellings of ehra's own units in FMUs (converted with scale 1).
SI_SPELLINGS = {
    "rad": ("rad",),
    "rad/s": ("rad/s", "rad.s-1", "1/s", "s-1"),
    "N.m": ("N.m", "N m", "Nm", "N*m", "N·m", "J/rad"),
    "Pa": ("Pa", "N/m2", "N.m-2"),
    "1": ("1", "-", ""),
}
#: Common non-SI units an FMU may declare without a unit definition:
#: name -> (ehra unit, factor, offset) with ``ehra_value = factor * fmu_value + offset``.
KNOWN_UNITS = {
    "deg": ("rad", 0.017453292519943295, 0.0),
    "deg/s": ("rad/s", 0.017453292519943295, 0.0),
    "rpm": ("rad/s", 0.10471975511965977, 0.0),
    "1/min": ("rad/s", 0.10471975511965977, 0.0),
    "rev/min": ("rad/s", 0.10471975511965977, 0.0),
    "kN.m": ("N.m", 1e3, 0.0),
    "bar": ("Pa", 1e5, 0.0),
    "mbar": ("Pa", 1e2, 0.0),
    "kPa": ("Pa", 1e3, 0.0),
    "MPa": ("Pa", 1e6, 0.0),
    "psi": ("Pa", 6894.757293168361, 0.0),
}


def format_problems(source: str, problems: list[str], hint: str | None = None) -> str:
    """The one format of FMU and map errors: ``source: problem`` for one problem, else
    ``source: N problems:`` and one ``  - problem`` line each; ``hint`` (what to do about
    them, not a problem) on a line of its own."""
    if len(problems) == 1:
        text = f"{source}: {problems[0]}"
    else:
        text = f"{source}: {len(problems)} problems:\n" + "\n".join(f"  - {p}" for p in problems)
    return text + (f"\n{hint}" if hint else "")


class FmuError(SimulationError):
    """An FMU or its map cannot be used, or the FMU failed during a run: ``problems`` lists
    every problem, ``hint`` says what to do (not counted as a problem), ``source`` (also
    ``fmu``) names the file. :class:`FmuMapError` is the map file's case."""

    def __init__(self, source, problems, hint: str | None = None):
        self.source = self.fmu = str(source)
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        self.hint = hint
        super().__init__(format_problems(self.source, self.problems, hint))


class FmuMapError(FmuError, ConfigError):
    """A map file is malformed (an :class:`FmuError`, and a :class:`ConfigError`: the
    user's configuration is wrong)."""


def _unknown(what: str, key, choices, prefix: str = "") -> str:
    """``unknown <what> <prefix>'key': expected one of [...]``, with "did you mean"
    (difflib) when a choice is close."""
    close = difflib.get_close_matches(str(key), list(choices), n=1, cutoff=0.5)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown {what} {prefix}{key!r}{hint}: expected one of {list(choices)}"


@dataclass(frozen=True)
class VariableMap:
    """One mapped FMU variable: ``ehra_value = scale * fmu_value + offset``."""

    name: str
    scale: float = 1.0
    offset: float = 0.0
    unit: str | None = None  # the FMU's unit as the map states it (checked against the FMU)
    stated: bool = False  # the map gives scale/offset itself (else taken from the FMU's unit)

    def to_ehra(self, fmu_value: float) -> float:
        return self.scale * fmu_value + self.offset

    def to_fmu(self, ehra_value: float) -> float:
        return (ehra_value - self.offset) / self.scale


@dataclass(frozen=True)
class FmuMap:
    """A parsed, validated map file (see module docstring)."""

    inputs: dict[str, VariableMap]
    outputs: dict[str, VariableMap]
    start: dict[str, float] = field(default_factory=dict)
    interface: str = "auto"
    steps_per_control_period: int = 1
    tolerance: float = 1e-8
    source: str = "<map>"


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _parse_var(section: str, role: str, value, problems: list[str]) -> VariableMap | None:
    path = f"{section}.{role}"
    if isinstance(value, str):
        value = {"name": value}
    if not isinstance(value, dict):
        problems.append(f"{path} = {value!r}: expected a table {{ name = \"...\", scale = 1.0, offset = 0.0 }}")
        return None
    ok = True
    for key in value:
        if key not in _VAR_KEYS:
            problems.append(_unknown("key", key, _VAR_KEYS, f"{path}."))
            ok = False
    name = value.get("name")
    if not isinstance(name, str) or not name:
        problems.append(f"{path}.name = {name!r}: expected the name of an FMU variable")
        ok = False
    scale = value.get("scale", 1.0)
    if not _number(scale) or scale == 0:
        problems.append(f"{path}.scale = {scale!r}: expected a finite non-zero number")
        ok = False
    offset = value.get("offset", 0.0)
    if not _number(offset):
        problems.append(f"{path}.offset = {offset!r}: expected a finite number")
        ok = False
    unit = value.get("unit")
    if unit is not None and not isinstance(unit, str):
        problems.append(f"{path}.unit = {unit!r}: expected the FMU's unit as a string")
        ok = False
    stated = "scale" in value or "offset" in value
    return VariableMap(name, float(scale), float(offset), unit, stated) if ok else None


def parse_map(data: dict[str, Any], source: str = "<map>") -> FmuMap:
    """Validate a map given as a nested dict (the parsed TOML).

    Raises
    ------
    FmuMapError
        Listing every problem: unknown sections or keys, missing required roles,
        bad names, scales, offsets, start values or options.
    """
    problems: list[str] = []
    if not isinstance(data, dict):
        raise FmuMapError(source, [f"expected a TOML table, got {type(data).__name__}"])
    for key in data:
        if key not in _SECTIONS:
            problems.append(_unknown("section", key, _SECTIONS))
    opts = data.get("fmu", {})
    interface, steps, tol = "auto", 1, 1e-8
    if not isinstance(opts, dict):
        problems.append(f"fmu = {opts!r}: expected a table")
        opts = {}
    for key in opts:
        if key not in _FMU_KEYS:
            problems.append(_unknown("key", key, _FMU_KEYS, "fmu."))
    if "interface" in opts:
        interface = opts["interface"]
        if interface not in INTERFACES:
            problems.append(f"fmu.interface = {interface!r}: expected one of {list(INTERFACES)}")
    if "steps_per_control_period" in opts:
        steps = opts["steps_per_control_period"]
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            problems.append(f"fmu.steps_per_control_period = {steps!r}: expected a positive integer")
    if "tolerance" in opts:
        tol = opts["tolerance"]
        if not _number(tol) or not (0 < tol < 1):
            problems.append(f"fmu.tolerance = {tol!r}: expected a number in (0, 1)")

    maps: dict[str, dict[str, VariableMap]] = {}
    for section, roles in (("inputs", INPUT_ROLES), ("outputs", OUTPUT_ROLES)):
        table = data.get(section)
        out: dict[str, VariableMap] = {}
        if table is None:
            table = {}
        if not isinstance(table, dict):
            problems.append(f"{section} = {table!r}: expected a table")
            table = {}
        for role, value in table.items():
            if role not in roles:
                problems.append(_unknown("key", role, roles, f"{section}."))
                continue
            var = _parse_var(section, role, value, problems)
            if var is not None:
                out[role] = var
        for role, (required, unit) in roles.items():
            if required and role not in table:
                problems.append(f"{section}.{role} is missing: name the FMU variable of the {role.replace('_', ' ')} [{unit}]")
        maps[section] = out

    start = data.get("start", {})
    starts: dict[str, float] = {}
    if not isinstance(start, dict):
        problems.append(f"start = {start!r}: expected a table of FMU variable = value")
        start = {}
    for name, value in start.items():
        if not _number(value):
            problems.append(f"start.{name} = {value!r}: expected a finite number (in FMU units)")
        else:
            starts[name] = float(value)
    if problems:
        raise FmuMapError(source, problems)
    return FmuMap(
        inputs=maps["inputs"],
        outputs=maps["outputs"],
        start=starts,
        interface=interface,
        steps_per_control_period=int(steps),
        tolerance=float(tol),
        source=source,
    )


def load_map(path) -> FmuMap:
    """Read and validate a TOML map file (see module docstring).

    Raises
    ------
    FmuMapError
        When the file is missing, is not valid TOML, or has any problem of :func:`parse_map`.
    """
    path = Path(path)
    if not path.is_file():
        raise FmuMapError(str(path), ["map file does not exist"])
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise FmuMapError(str(path), [f"not valid TOML: {exc}"]) from None
    return parse_map(data, str(path))


def _names_with(variables: dict, causalities) -> str:
    names = [n for n, v in variables.items() if v.causality in causalities]
    shown = ", ".join(names[:20]) + (f", ... ({len(names)} in all)" if len(names) > 20 else "")
    return shown or "none"


def _lookup(variables: dict, name: str, where: str, problems: list[str], causalities=()):
    var = variables.get(name)
    if var is None:
        close = difflib.get_close_matches(name, list(variables), n=3)
        if close:
            hint = f" (close matches: {', '.join(close)})"
        else:
            kinds = "/".join(causalities)
            hint = f" (the FMU's {kinds} variables: {_names_with(variables, causalities)})"
        problems.append(f"{where}: FMU variable {name!r} not found{hint}")
    return var


def declared_unit(var) -> str | None:
    """The unit an FMU declares for a variable (its own or its ``declaredType``'s)."""
    unit = getattr(var, "unit", None)
    if unit is None and getattr(var, "declaredType", None) is not None:
        unit = var.declaredType.unit
    return unit


def unit_conversion(fmu_unit: str, ehra_unit: str, unit_definitions=()) -> tuple[float, float] | None:
    """``(factor, offset)`` with ``ehra_value = factor * fmu_value + offset``, or ``None``.

    Parameters
    ----------
    fmu_unit : str
        The unit the FMU declares.
    ehra_unit : str
        ehra's SI unit of the role (``rad``, ``rad/s``, ``N.m``, ``Pa``, ``1``).
    unit_definitions : list of fmpy Unit
        The FMU's ``<UnitDefinitions>``: a definition whose base-unit exponents equal
        ehra's unit gives its ``factor`` and ``offset``.
    """
    if fmu_unit in SI_SPELLINGS[ehra_unit]:
        return 1.0, 0.0
    for u in unit_definitions or ():
        if u.name == fmu_unit and u.baseUnit is not None:
            b = u.baseUnit
            if (b.kg, b.m, b.s, b.A, b.K, b.mol, b.cd, b.rad) == _DIMENSION[ehra_unit]:
                return float(b.factor), float(b.offset)
            return None
    known = KNOWN_UNITS.get(fmu_unit)
    if known is not None and known[0] == ehra_unit:
        return known[1], known[2]
    return None


def _check_unit(where: str, role_unit: str, vm: VariableMap, var, unit_defs, problems: list[str]) -> VariableMap:
    """``vm`` with the conversion the FMU's declared unit implies (see module docstring)."""
    fmu_unit = declared_unit(var)
    if vm.unit is not None and fmu_unit is not None and vm.unit != fmu_unit:
        problems.append(
            f"{where}: the map says FMU variable {vm.name!r} is in {vm.unit!r}, the FMU declares {fmu_unit!r}"
        )
        return vm
    unit = fmu_unit if fmu_unit is not None else vm.unit
    if vm.stated or unit is None:
        return vm  # the map states the conversion, or nobody states a unit
    conv = unit_conversion(unit, role_unit, unit_defs)
    if conv is None:
        problems.append(
            f"{where}: FMU variable {vm.name!r} is in {unit!r}, which does not convert to ehra's {role_unit!r}: "
            f"map the right variable, or state the conversion (scale, offset: ehra = scale * fmu + offset)"
        )
        return vm
    return VariableMap(vm.name, conv[0], conv[1], unit, False)


def resolve_units(fmu_map: FmuMap, model_description) -> tuple[FmuMap, list[str]]:
    """``fmu_map`` with the conversions implied by the FMU's declared units, and every
    problem of :func:`check_map` (missing variables, causality, type, units)."""
    import dataclasses

    problems: list[str] = []
    variables = {v.name: v for v in model_description.modelVariables}
    unit_defs = getattr(model_description, "unitDefinitions", None) or []
    resolved: dict[str, dict[str, VariableMap]] = {}
    for section, expected, roles in (("inputs", "input", INPUT_ROLES), ("outputs", "output", OUTPUT_ROLES)):
        resolved[section] = {}
        for role, vm in getattr(fmu_map, section).items():
            where = f"{section}.{role}"
            var = _lookup(variables, vm.name, where, problems, (expected,))
            resolved[section][role] = vm
            if var is None:
                continue
            if var.type != "Real":
                problems.append(f"{where}: FMU variable {vm.name!r} is of type {var.type}: expected Real")
            if var.causality != expected:
                problems.append(
                    f"{where}: FMU variable {vm.name!r} has causality {var.causality!r}: expected {expected!r}"
                )
            resolved[section][role] = _check_unit(where, roles[role][1], vm, var, unit_defs, problems)
    for name in fmu_map.start:
        where = f"start.{name}"
        var = _lookup(variables, name, where, problems, ("parameter", "input"))
        if var is None:
            continue
        if var.type != "Real":
            problems.append(f"{where}: FMU variable {name!r} is of type {var.type}: expected Real")
        if var.causality not in ("parameter", "input") or var.variability == "constant":
            problems.append(
                f"{where}: FMU variable {name!r} (causality {var.causality!r}, variability "
                f"{var.variability!r}) cannot be given a start value: expected a parameter or an input"
            )
    out = dataclasses.replace(fmu_map, inputs=resolved["inputs"], outputs=resolved["outputs"])
    return out, problems


def check_map(fmu_map: FmuMap, model_description) -> list[str]:
    """Every mismatch between ``fmu_map`` and an FMU's model description.

    Parameters
    ----------
    fmu_map : FmuMap
    model_description : fmpy.model_description.ModelDescription

    Returns
    -------
    list of str
        Missing variables (with close matches, or else the FMU's variables of the right
        causality), wrong causality or type, declared units that do not convert; empty
        if the map fits. :func:`resolve_units` also returns the converted map.
    """
    return resolve_units(fmu_map, model_description)[1]
