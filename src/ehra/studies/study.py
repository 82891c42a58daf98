"""Study files: a benchmark study as versioned, validated data (TOML).

A study fixes everything a reproduction needs: the rig preset (and optional overrides),
the plant model, the run duration, the master seed, the controllers, the reference of
every case, the disturbances, the thresholds of the paper's claims and the paper's
Table 1 for comparison. The packaged study ``ehra-paper-v1``
(``ehra/data/studies/ehra-paper-v1.toml``) is the study of ``shared/reference-rig.md``;
users copy and edit it and pass the path to ``ehra reproduce --study``.

Every key is validated: an unknown key raises :class:`ehra.errors.ConfigError` naming the
key (with its dotted path) and the keys that are allowed; a wrong type or an out-of-range
value names the key, the value and what was expected.

Layout (``schema = 2``; the run is a scenario table of :mod:`ehra.scenario`, the
spelling of ``ehra run --config``)::

    schema, id, version, title, seed, controllers, featured
    [base]                 the scenario of every run: preset, plant, duration,
                           disturbance ("paper", "none" or a table), [base.rig.<component>]
    [gains.<controller>]   fields of the controller's gains dataclass
    [[cases]]              name, and case = "<paper case>" or a [cases.reference] table
                           (kind = "Sine" | "Chirp" | "MultiStep" | "Sawtooth" + fields,
                           or fields alone: they change the case's reference)
    [claims]               thresholds and windows of the paper's two claims
    [paper_table1.<case>]  <controller> = [rmse_rad, are_pct]

(About 530 lines: the file layout, its validation with named errors and the derived
objects of one study.) Schema 1 (``rig = "<preset>"``, ``[rig_overrides]``, ``kind = "sine"`` in a case, a
top-level ``[disturbance]``) is an error that names the new spelling.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ..disturbances import Disturbance
from ..errors import ConfigError, EhraError, missing_file
from ..params import Rig, to_dict
from ..scenario import DEFAULTS as SCENARIO_DEFAULTS
from ..scenario import REFERENCES, Scenario, build_reference, parse_scenario

__all__ = [
    "ReproductionStudy",
    "Study",
    "CaseSpec",
    "ClaimSpec",
    "load_study",
    "parse_study",
    "list_studies",
    "study_path",
]

SCHEMA = 2

#: reference kind -> reference class (the registry of :mod:`ehra.scenario`)
REFERENCE_KINDS = REFERENCES

_TOP_KEYS = {
    "schema", "id", "version", "title", "seed", "controllers", "featured", "base", "gains", "cases",
    "claims", "paper_table1",
}
_REQUIRED = ("schema", "id", "version", "seed", "controllers", "cases")
#: keys of the [base] scenario table of a reproduction study
_BASE_KEYS = {"preset", "plant", "duration", "disturbance", "rig"}
_BASE_DEFAULTS = {"preset": "ehra-rig-v1", "plant": "hifi", "duration": 100.0, "disturbance": "paper", "rig": {}}
#: schema-1 keys -> the spelling to write
_OLD_TOP = {
    "rig": "[base] preset = ...",
    "plant": "[base] plant = ...",
    "duration": "[base] duration = ...",
    "rig_overrides": "[base.rig.<component>] tables",
    "disturbance": '[base] disturbance = "paper" or a [base.disturbance] table (base = "paper" | "none" + fields)',
}
#: [base] keys of a scenario table that a reproduction study takes elsewhere
_NOT_IN_BASE = {
    "controller": "the study's controllers = [...] list",
    "seed": "the study's top-level seed",
    "gains": "[gains.<controller>] tables",
    "case": "[[cases]] entries",
    "reference": "[[cases]] entries (case = ... or [cases.reference])",
}


@dataclass(frozen=True)
class CaseSpec:
    """One case of a study: a named reference.

    Attributes
    ----------
    name : str
        Case name (``sinusoidal``, ``chirp``, ...), used in tables and file names.
    case : str
        Case of study ``ehra-paper-v1`` whose reference it starts from (default: ``name``).
    table : dict
        The ``[cases.reference]`` table (a reference table of :mod:`ehra.scenario`;
        empty: the case's reference as it is).
    """

    name: str
    case: str
    table: dict = field(default_factory=dict)

    def reference(self):
        """The reference object (a validated :mod:`ehra.references` dataclass)."""
        return build_reference(self.table, self.case, f"cases.{self.name}.reference")

    @property
    def kind(self) -> str:
        """Class name of the reference (a key of :data:`ehra.scenario.REFERENCES`)."""
        return type(self.reference()).__name__

    @property
    def params(self) -> dict:
        """Fields of the reference (rad, s, Hz)."""
        return to_dict(self.reference())


@dataclass(frozen=True)
class ClaimSpec:
    """Thresholds and windows of the paper's two claims (see ``shared/reference-rig.md``).

    Attributes
    ----------
    position_error_pct : float
        Claim 1 threshold on max|e| / peak|r| [%].
    position_skip_s : float
        Claim 1 ignores the first ``position_skip_s`` seconds [s].
    load_step_exclusion_s : float
        Claim 1 is also reported excluding this long after each load step [s].
    estimation_error_pct : float
        Claim 2 threshold on max|est - true| / max|true| [%].
    estimation_skip_s : float
        Claim 2 considers t > ``estimation_skip_s`` only [s].
    """

    position_error_pct: float = 0.5
    position_skip_s: float = 10.0
    load_step_exclusion_s: float = 1.0
    estimation_error_pct: float = 1.0
    estimation_skip_s: float = 0.2


@dataclass(frozen=True)
class ReproductionStudy:
    """A resolved, validated study (see the module docstring for the file layout).

    Attributes
    ----------
    id : str
    version : int
    title : str
    base : Scenario
        The parsed ``[base]`` (:func:`ehra.scenario.parse_scenario`): the rig (named
        ``<preset>+overrides`` when ``[base.rig]`` changes it), plant, duration and
        disturbance of every run. Its controller, gains, reference and seed are the
        scenario defaults: a member of the study replaces them (the study's
        ``controllers``, ``gains``, ``cases`` and ``case_seeds``).
    base_table : dict
        The ``[base]`` table as written, merged over its defaults (``preset``, ``plant``,
        ``duration``, ``disturbance``, ``rig``): what :meth:`to_dict` writes back.
    seed : int
        Master seed; case ``i`` runs with ``ehra.sim.scenario_seeds(seed, n_cases)[i]``
        for every controller.
    controllers : tuple of str
    featured : str
        Controller of the pump, pressure and estimation figures and of the claims.
    gains : dict
        Per-controller gain overrides (``{}``: documented defaults).
    cases : tuple of CaseSpec
    claims : ClaimSpec
    paper_table1 : dict
        ``{case: {controller: (rmse_rad, are_pct)}}``.
    source : str
        Where the study came from (packaged id or file path).

    ``rig_preset``, ``rig_overrides``, ``plant``, ``duration`` and ``disturbance`` read
    ``base`` / ``base_table`` (no second copy).
    """

    id: str
    version: int
    title: str
    base: Scenario = field(compare=False)  # derived from base_table, which is compared
    base_table: dict
    seed: int
    controllers: tuple
    featured: str
    gains: dict
    cases: tuple
    claims: ClaimSpec = field(default_factory=ClaimSpec)
    paper_table1: dict = field(default_factory=dict)
    source: str = ""

    # -- views of [base] ---------------------------------------------------------------

    @property
    def rig_preset(self) -> str:
        """``[base] preset``."""
        return self.base_table["preset"]

    @property
    def rig_overrides(self) -> dict:
        """``[base.rig]``: nested :class:`ehra.params.Rig` fields applied on top of the preset."""
        return self.base_table["rig"]

    @property
    def plant(self) -> str:
        return self.base.plant

    @property
    def duration(self) -> float:
        """Duration of every run [s]."""
        return self.base.duration

    @property
    def disturbance(self):
        """``[base] disturbance`` as written: a name of :data:`ehra.scenario.DISTURBANCES`
        or a table (``base`` + fields of :class:`ehra.disturbances.Disturbance`)."""
        return self.base_table["disturbance"]

    def rig(self) -> Rig:
        """The rig of every run (``base.rig``: the preset with the overrides applied)."""
        return self.base.rig

    def disturbance_obj(self) -> Disturbance:
        """The disturbance of every run (``base.disturbance``; ``"paper"``: its leakage
        ramp spans the run)."""
        return self.base.disturbance

    def case(self, name: str) -> CaseSpec:
        for c in self.cases:
            if c.name == name:
                return c
        raise ConfigError(f"unknown case {name!r} in study {self.id!r}: expected one of {self.case_names}")

    @property
    def case_names(self) -> list[str]:
        return [c.name for c in self.cases]

    def case_seeds(self) -> dict[str, int]:
        """Seed of each case (the same for every controller)."""
        from ..sim import scenario_seeds

        seeds = scenario_seeds(self.seed, len(self.cases))
        return {c.name: int(s) for c, s in zip(self.cases, seeds)}

    def replace(self, **changes) -> "ReproductionStudy":
        """A copy with fields replaced (``duration``, ``seed``, ...), re-validated."""
        data = self.to_dict()
        mapping = {"rig_preset": "preset", "rig_overrides": "rig"}
        for k, v in changes.items():
            key = mapping.get(k, k)
            if key in _BASE_KEYS:
                data["base"][key] = v
            elif key not in data:
                raise ConfigError(f"unknown study field {k!r}: expected one of {sorted(set(data) | _BASE_KEYS)}")
            else:
                data[key] = v
        return parse_study(data, source=self.source)

    def to_dict(self) -> dict:
        """The study as a plain dict in the file layout (round-trips through :func:`parse_study`)."""
        return {
            "schema": SCHEMA,
            "id": self.id,
            "version": self.version,
            "title": self.title,
            "seed": self.seed,
            "controllers": list(self.controllers),
            "featured": self.featured,
            "base": {k: copy.deepcopy(self.base_table[k]) for k in ("preset", "plant", "duration", "disturbance", "rig")},
            "gains": copy.deepcopy(self.gains),
            "cases": [
                {"name": c.name, "case": c.case, **({"reference": copy.deepcopy(c.table)} if c.table else {})}
                for c in self.cases
            ],
            "claims": dataclasses.asdict(self.claims),
            "paper_table1": {c: {k: list(v) for k, v in row.items()} for c, row in self.paper_table1.items()},
        }

    def resolved(self) -> dict:
        """The study plus everything derived from it (rig, references, disturbance, seeds)."""
        out = self.to_dict()
        out["source"] = self.source
        out["resolved"] = {
            "rig": to_dict(self.rig()),
            "references": {c.name: {"kind": type(c.reference()).__name__, **to_dict(c.reference())} for c in self.cases},
            "disturbance": to_dict(self.disturbance_obj()),
            "case_seeds": self.case_seeds(),
        }
        return out


#: The name before issue 21 (two classes shared it); use :class:`ReproductionStudy`.
Study = ReproductionStudy


# ---------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------


def _studies_dir():
    return resources.files("ehra").joinpath("data", "studies")


def _is_reproduce_study(data) -> bool:
    return isinstance(data, dict) and "schema" in data and "cases" in data and "kind" not in data


def list_studies() -> list[str]:
    """Ids of the packaged reproduction studies (files of other kinds, e.g. sweeps, are skipped)."""
    ids = []
    for p in _studies_dir().iterdir():
        if not p.name.endswith(".toml"):
            continue
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError:
            continue
        if _is_reproduce_study(data):
            ids.append(p.name[: -len(".toml")])
    return sorted(ids)


def study_path(study_id: str) -> Path:
    """Path of a packaged study file."""
    p = _studies_dir().joinpath(f"{study_id}.toml")
    if not p.is_file():
        raise ConfigError(f"unknown study {study_id!r}: expected a file path or one of {list_studies()}")
    return Path(str(p))


def load_study(path_or_id: str | Path = "ehra-paper-v1") -> ReproductionStudy:
    """Load and validate a study from a TOML file path or a packaged study id.

    Raises
    ------
    ConfigError
        If the file does not exist, is not valid TOML, or any key is unknown, missing,
        of the wrong type or out of range (the message names the key).
    """
    text_path = Path(path_or_id)
    if text_path.suffix == ".toml" or text_path.is_file():
        if not text_path.is_file():
            raise ConfigError(f"study file {str(text_path)!r} {missing_file(text_path)}")
        path, source = text_path, str(text_path)
    else:
        path, source = study_path(str(path_or_id)), str(path_or_id)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"study file {str(path)!r} is not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"study file {str(path)!r} is not UTF-8 text (byte {exc.start}): expected a UTF-8 TOML "
                          "file") from None
    except RecursionError:
        raise ConfigError(f"study file {str(path)!r}: arrays or tables nested too deeply") from None
    if isinstance(data, dict) and "kind" in data and "schema" not in data:
        raise ConfigError(
            f"study file {str(path)!r} is a {data['kind']!r} study, not a reproduction study "
            f"(run it with 'ehra {data['kind']}'); reproduction studies: {list_studies()}"
        )
    return parse_study(data, source=source)


def _unknown(keys, allowed, where: str):
    for k in keys:
        if k not in allowed:
            path = f"{where}.{k}" if where else k
            raise ConfigError(f"unknown key {path!r} in study: expected one of {sorted(allowed)}")


def _number(value, path: str, lo=None, lo_open=True, integer=False) -> float:
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type:
        raise ConfigError(f"{path} = {value!r}: expected {'an integer' if integer else 'a number'}")
    v = int(value) if integer else float(value)
    if not integer and not math.isfinite(v):
        raise ConfigError(f"{path} = {value!r}: expected a finite number")
    if lo is not None and ((v <= lo) if lo_open else (v < lo)):
        raise ConfigError(f"{path} = {value!r}: expected {'>' if lo_open else '>='} {lo}")
    return v



def _string(value, path: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{path} = {value!r}: expected a non-empty string")
    return value


def _case(entry, i: int) -> CaseSpec:
    where = f"cases[{i}]"
    if not isinstance(entry, dict):
        raise ConfigError(f"{where}: expected a table, got {entry!r}")
    if "name" not in entry:
        raise ConfigError(f"{where}: missing key 'name'")
    name = _string(entry["name"], f"{where}.name")
    if "kind" in entry:
        raise ConfigError(
            f"cases.{name}.kind is the schema-1 spelling: write a [cases.reference] table with kind = "
            f"{'/'.join(REFERENCES)} and the reference's fields (or case = \"<paper case>\")"
        )
    _unknown(entry, {"name", "case", "reference"}, f"cases.{name}")
    from ..references import CASES

    case = _string(entry.get("case", name), f"cases.{name}.case")
    table = entry.get("reference", {}) or {}
    if not isinstance(table, dict):
        raise ConfigError(f"cases.{name}.reference = {table!r}: expected a table")
    if case not in CASES and "kind" not in table:
        raise ConfigError(
            f"cases.{name}.case = {case!r}: expected one of {list(CASES)} (the case whose reference "
            "[cases.reference] changes), or give a whole reference: [cases.reference] kind = ... and its fields"
        )
    spec = CaseSpec(name=name, case=case if case in CASES else CASES[0], table=copy.deepcopy(table))
    try:
        spec.reference()  # unknown keys, types and range checks of the reference class
    except ConfigError:
        raise
    except (EhraError, TypeError, ValueError) as exc:
        raise ConfigError(f"cases.{name}: {exc}") from None
    return spec


def _base(raw) -> tuple[Scenario, dict]:
    """The [base] scenario (:func:`ehra.scenario.parse_scenario`, every key, type and
    value checked) and its table merged over its defaults."""
    if not isinstance(raw, dict):
        raise ConfigError(f"base = {raw!r}: expected a scenario table")
    for k, instead in _NOT_IN_BASE.items():
        if k in raw:
            raise ConfigError(f"base.{k}: a reproduction study's [base] does not take it: write {instead}")
    _unknown(raw, _BASE_KEYS, "base")
    base = {**copy.deepcopy(_BASE_DEFAULTS), **copy.deepcopy(raw)}
    scenario, _ = parse_scenario(base, where="base", defaults={**SCENARIO_DEFAULTS, **_BASE_DEFAULTS})
    if base["rig"]:  # a changed rig is not the preset: tables and figures say so
        scenario = scenario.replace(rig=dataclasses.replace(scenario.rig, preset=f"{base['preset']}+overrides"))
    base["duration"] = float(base["duration"])
    return scenario, base


def parse_study(data: dict[str, Any], source: str = "") -> ReproductionStudy:
    """Validate a study given as a dict (the parsed TOML) and return a :class:`ReproductionStudy`."""
    if not isinstance(data, dict):
        raise ConfigError(f"study: expected a table, got {data!r}")
    for k, instead in _OLD_TOP.items():
        if k in data:
            raise ConfigError(f"{k} is the schema-1 spelling: write {instead} (schema = {SCHEMA})")
    _unknown(data, _TOP_KEYS, "")
    for k in _REQUIRED:
        if k not in data:
            raise ConfigError(f"study {source!r}: missing key {k!r}")
    schema = _number(data["schema"], "schema", integer=True)
    if schema != SCHEMA:
        raise ConfigError(
            f"schema = {schema!r}: this version of ehra reads schema {SCHEMA} (the run in a [base] scenario table: "
            "preset, plant, duration, disturbance, [base.rig.*]; cases with case = ... or [cases.reference])"
        )
    sid = _string(data["id"], "id")
    version = _number(data["version"], "version", lo=0, integer=True)
    title = data.get("title", "")
    if not isinstance(title, str):
        raise ConfigError(f"title = {title!r}: expected a string")
    base, base_table = _base(data.get("base", {}))
    duration = base.duration
    seed = _number(data["seed"], "seed", lo=0, lo_open=False, integer=True)
    from ..config import check_seed

    seed = check_seed(seed, "seed")  # [0, 2^63), as for every other seed
    ctrls = data["controllers"]
    if not isinstance(ctrls, list) or not ctrls or not all(isinstance(c, str) and c for c in ctrls):
        raise ConfigError(f"controllers = {ctrls!r}: expected a non-empty list of controller names")
    if len(set(ctrls)) != len(ctrls):
        raise ConfigError(f"controllers = {ctrls!r}: a controller is listed twice")
    featured = data.get("featured", ctrls[-1])
    if featured not in ctrls:
        raise ConfigError(f"featured = {featured!r}: expected one of the study's controllers {ctrls}")
    gains = data.get("gains", {}) or {}
    if not isinstance(gains, dict):
        raise ConfigError(f"gains = {gains!r}: expected a table of per-controller tables")
    _unknown(gains, set(ctrls), "gains")
    for c, g in gains.items():
        if not isinstance(g, dict):
            raise ConfigError(f"gains.{c} = {g!r}: expected a table")
    cases_raw = data["cases"]
    if not isinstance(cases_raw, list) or not cases_raw:
        raise ConfigError(f"cases = {cases_raw!r}: expected a non-empty array of tables [[cases]]")
    cases = tuple(_case(e, i) for i, e in enumerate(cases_raw))
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise ConfigError(f"cases: names {names} are not unique")
    claims_raw = data.get("claims", {}) or {}
    if not isinstance(claims_raw, dict):
        raise ConfigError(f"claims = {claims_raw!r}: expected a table")
    _unknown(claims_raw, {f.name for f in dataclasses.fields(ClaimSpec)}, "claims")
    claims = ClaimSpec(**{k: _number(v, f"claims.{k}", lo=0.0, lo_open=False) for k, v in claims_raw.items()})
    paper = data.get("paper_table1", {}) or {}
    if not isinstance(paper, dict):
        raise ConfigError(f"paper_table1 = {paper!r}: expected a table")
    paper_t: dict = {}
    for case, row in paper.items():
        if not isinstance(row, dict):
            raise ConfigError(f"paper_table1.{case} = {row!r}: expected a table")
        paper_t[case] = {}
        for ctrl, pair in row.items():
            if not (isinstance(pair, list) and len(pair) == 2):
                raise ConfigError(f"paper_table1.{case}.{ctrl} = {pair!r}: expected [rmse_rad, are_pct]")
            paper_t[case][ctrl] = tuple(_number(x, f"paper_table1.{case}.{ctrl}") for x in pair)
    study = ReproductionStudy(
        id=sid,
        version=version,
        title=title,
        base=base,
        base_table=base_table,
        seed=seed,
        controllers=tuple(ctrls),
        featured=featured,
        gains=copy.deepcopy(gains),
        cases=cases,
        claims=claims,
        paper_table1=paper_t,
        source=source,
    )
    dt = float(study.rig().control.sample_time)
    n = duration / dt
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ConfigError(f"duration = {duration!r} s: expected a multiple of the sample time {dt} s")
    return study
