"""The import rules of docs/architecture.md, read from the source (``scripts/arch_counts.py``).

* no import circle between modules (every ``ehra.*`` module its own node, not folded
  into packages; imports at module level and inside functions count alike);
* the layer table of docs/architecture.md (:data:`LAYERS`, checked against the doc's
  table itself): a module imports only from its own layer or below;
* no private name (``_x``) imported from another module, but for the ratchet
  :data:`PRIVATE_RATCHET`;
* imports inside functions only for optional or heavy dependencies
  (:data:`LAZY_OK`), but for the ratchet :data:`LAZY_RATCHET`.

The two ratchets are explicit lists that may only shrink: an entry that is no longer
needed fails the test until it is removed, a new private import or function-level
import of anything else fails it at once.
"""

from __future__ import annotations

import ast
import importlib.util
import re
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("ehra_arch_counts", ROOT / "scripts" / "arch_counts.py")
ac = importlib.util.module_from_spec(_spec)
sys.modules["ehra_arch_counts"] = ac
_spec.loader.exec_module(ac)
SRC = ac.SRC

#: The layer table of docs/architecture.md: layer -> its packages and top-level modules.
LAYERS = {
    0: ("errors", "params", "integrators", "_atomic", "_cache", "_pool", "_guard", "_interrupt", "_registry"),
    1: ("presets", "plant", "references", "disturbances", "sensors", "controllers", "metrics", "verdict", "analysis"),
    2: ("config", "scenario"),
    3: ("sim",),
    4: ("gym", "interop", "deploy", "margins", "control", "studies", "tune", "identify", "report", "plots"),
    5: ("cli",),
}

#: Dependencies that may be imported inside a function: optional extras (fmpy,
#: pythonfmu, dask, control, gymnasium, optax) and the heavy plotting / table stacks
#: (matplotlib, pandas) that a simulation never needs.
LAZY_OK = frozenset({"matplotlib", "fmpy", "pythonfmu", "pandas", "dask", "distributed", "control", "gymnasium",
                     "optax"})

#: Private names that still cross modules (importer, module, name). May only shrink.
PRIVATE_RATCHET = {
    ("ehra.sim", "ehra.sim.prepare", "_check_options"),
    ("ehra.sim", "ehra.sim.prepare", "_check_refs"),
    ("ehra.sim", "ehra.sim.prepare", "_check_x0"),
    ("ehra.sim", "ehra.sim.prepare", "_period"),
    ("ehra.sim", "ehra.sim.prepare", "_reference_stats"),
    ("ehra.sim", "ehra.sim.prepare", "_resolve_disturbance"),
    ("ehra.sim", "ehra.sim.prepare", "_resolve_reference"),
    ("ehra.sim", "ehra.sim.prepare", "_resolve_rig"),
    ("ehra.studies.ablation", "ehra.tune.shipped", "_tuning_table"),
    ("ehra.studies.sweep.execute", "ehra.studies.sweep.store", "_chunk_file"),
    ("ehra.studies.sweep.execute", "ehra.studies.sweep.store", "_columns"),
    ("ehra.studies.sweep.execute", "ehra.studies.sweep.store", "_prepare_out"),
    ("ehra.studies.sweep.execute", "ehra.studies.sweep.store", "_results_dir"),
    ("ehra.studies.sweep.execute", "ehra.studies.sweep.store", "_write_chunk"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_BASE_KEYS"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_DIST_OPTIONAL"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_TOP_KEYS"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_check_keys"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_err"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_number"),
    ("ehra.studies.sweep.parse", "ehra.studies.sweep.spec", "_parse_base"),
    # added by the merge of the issue-22..28 branches (made in parallel with this test): to be made public
    ("ehra.cli.excite", "ehra.cli.identify", "_base_args"),
    ("ehra.cli.excite", "ehra.cli.identify", "_base_table"),
    ("ehra.cli.export_controller", "ehra.sim.prepare", "_period"),
    ("ehra.cli.identify", "ehra.identify.fit", "_validate_options"),
    ("ehra.deploy.fmu", "ehra.deploy.trace", "_ident"),
    ("ehra.deploy.replay", "ehra.sim.prepare", "_period"),
    ("ehra.identify.fit", "ehra.identify.problem", "_advance"),
    ("ehra.identify.fit", "ehra.identify.problem", "_base_rig_of"),
    ("ehra.identify.fit", "ehra.identify.problem", "_block"),
    ("ehra.identify.fit", "ehra.identify.problem", "_chain_initial_states"),
    ("ehra.identify.fit", "ehra.identify.problem", "_default_sigma"),
    ("ehra.identify.fit", "ehra.identify.problem", "_estimate_x0"),
    ("ehra.identify.fit", "ehra.identify.problem", "_sim_rig"),
}

#: Function-level imports of anything outside :data:`LAZY_OK`, per file (ehra's own
#: modules, the standard library, required dependencies). May only shrink: lower a
#: count when an import moves to module level.
LAZY_RATCHET = {
    "_cache.py": 5,
    "_pool.py": 2,
    "cli/__init__.py": 12,
    "cli/ablation.py": 8,
    "cli/compare.py": 6,
    "cli/excite.py": 4,
    "cli/export_controller.py": 6,
    "cli/identify.py": 6,
    "cli/margins.py": 2,
    "cli/presets.py": 3,
    "cli/run.py": 15,
    "cli/sweep.py": 5,
    "cli/tune.py": 11,
    "config.py": 1,
    "control.py": 5,
    "controllers/base.py": 1,
    "controllers/design.py": 1,
    "controllers/fuzzy.py": 4,
    "deploy/build.py": 1,
    "deploy/csource.py": 1,
    "deploy/export.py": 2,
    "deploy/fmu.py": 3,
    "deploy/loop.py": 3,
    "errors.py": 1,
    "gym.py": 4,
    "identify/diagnostics.py": 1,
    "identify/excite.py": 4,
    "identify/problem.py": 1,
    "identify/report.py": 7,
    "identify/solve.py": 1,
    "interop/fmu_export.py": 4,
    "interop/fmu_map.py": 1,
    "interop/fmu_plant.py": 2,
    "params.py": 4,
    "references.py": 5,
    "report/figures.py": 2,
    "scenario.py": 19,
    "sim/__init__.py": 2,
    "sim/result.py": 3,
    "studies/ablation.py": 11,
    "studies/fair.py": 8,
    "studies/reproduce.py": 13,
    "studies/study.py": 3,
    "studies/summary.py": 2,
    "studies/sweep/execute.py": 11,
    "studies/sweep/parse.py": 5,
    "studies/sweep/scenarios.py": 2,
    "studies/sweep/store.py": 13,
    "tune/compare.py": 18,
    "tune/comparereport.py": 9,
    "tune/gainsfile.py": 1,
    "tune/objective.py": 2,
    "tune/optimise.py": 7,
    "tune/rigspace.py": 2,
    "tune/shipped.py": 6,
}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _layer_of() -> dict:
    return {u: layer for layer, units in LAYERS.items() for u in units}


def test_layers_mirror_the_table_of_docs_architecture():
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| (\d) [^|]*\| ([^|]*) \|", text, flags=re.M)
    doc = {int(n): tuple(re.sub(r"/$", "", m) for m in re.findall(r"`([^`]+)`", mods)) for n, mods in rows}
    assert set(doc) == set(LAYERS)
    for n, units in LAYERS.items():
        # the simulation row names the package and then its modules: `sim/` (`step`, ...)
        assert (doc[n][:1] if n == 3 else doc[n]) == units, f"layer {n}"


def test_every_module_has_a_layer():
    layer = _layer_of()
    units = {_unit(ac.module_name(p)) for p in ac.files()} - {"ehra"}
    assert units - set(layer) == set(), "a package or module missing from LAYERS (and docs/architecture.md)"


def test_imports_go_down_the_layers():
    layer = _layer_of()
    upward = []
    for path in ac.files():
        for imp in ac.ehra_imports(path):
            src, dst = _unit(imp.importer), _unit(imp.target)
            if "ehra" in (src, dst):
                continue  # the package's re-exports, and `import ehra`
            if layer[dst] > layer[src]:
                upward.append(f"{imp.importer}:{imp.line} imports {imp.target} (layer {layer[src]} -> {layer[dst]})")
    assert upward == []


def test_no_import_cycle_between_modules():
    graph = ac.module_graph()
    assert "ehra.studies.reproduce" in graph and "ehra.sim.loop" in graph  # the scan found the imports
    assert ac.cycles(graph) == []


def test_the_cycle_finder_finds_a_circle():
    assert ac.cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c"]]
    assert ac.cycles({"a": {"b"}, "b": set()}) == []
    assert ac.cycles({"a.x": {"a.y"}, "a.y": {"a.x"}, "b": {"a.x"}}) == [["a.x", "a.y"]]


def test_private_names_do_not_cross_modules_beyond_the_ratchet():
    found = set(ac.private_imports())
    assert found - PRIVATE_RATCHET == set(), "a new private name crosses modules: make it public or keep it local"
    assert PRIVATE_RATCHET - found == set(), "no longer imported: remove from PRIVATE_RATCHET (it may only shrink)"


def _lazy_counts() -> Counter:
    counts = Counter()
    for path in ac.files():
        for node, in_fn, _ in ac.all_imports(path):
            if not in_fn:
                continue
            if isinstance(node, ast.ImportFrom):
                top = "ehra" if node.level else (node.module or "").split(".")[0]
            else:
                top = node.names[0].name.split(".")[0]
            if top not in LAZY_OK:
                counts[path.relative_to(SRC).as_posix()] += 1
    return counts


def test_function_level_imports_only_for_optional_dependencies_beyond_the_ratchet():
    counts = _lazy_counts()
    over = {f: (n, LAZY_RATCHET.get(f, 0)) for f, n in counts.items() if n > LAZY_RATCHET.get(f, 0)}
    under = {f: (counts.get(f, 0), n) for f, n in LAZY_RATCHET.items() if counts.get(f, 0) < n}
    assert over == {}, "(found, allowed): new function-level imports; import at module level"
    assert under == {}, "(found, allowed): fewer than the ratchet allows; lower LAZY_RATCHET (it may only shrink)"


def test_one_parser_of_a_run_description():
    """The reference and disturbance of a scenario table are built in ehra.scenario only."""
    owners = set()
    for path in SRC.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        for name in ("def build_reference", "def build_disturbance", "def _build_reference", "def _build_disturbance",
                     "def parse_scenario", "def _resolve_rig(", "def resolve_rig("):
            if name in text:
                owners.add(path.relative_to(SRC).as_posix())
    assert owners == {"scenario.py"}


def test_one_builder_of_a_rig_from_a_preset_and_overrides():
    """A rig is built from a preset (and overrides) by ehra.scenario.resolve_rig only:
    no other module calls get_preset or applies Rig overrides itself (ehra presets
    --show describes a preset as it is)."""
    callers = set()
    for path in SRC.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        if re.search(r"\bget_preset\(|from_dict\(\s*Rig\b", text):
            callers.add(path.relative_to(SRC).as_posix())
    # interop/fmu_export.py: the FMU's own script rebuilds the rig it was exported with
    # from its whole dict (inside the FMU; no preset, no overrides)
    assert callers == {"presets.py", "scenario.py", "cli/presets.py", "interop/fmu_export.py"}


def test_the_builtin_controller_list_names_what_the_builtin_modules_register():
    """One list of the built-in controllers (``ehra.controllers.BUILTIN_CONTROLLERS``), read
    by the scenario listings, the shipped gains and ``ehra compare``: it names exactly the
    controllers that ehra's own controller modules register, and no module of ehra spells
    the list out again."""
    from ehra.controllers import base

    base.list_controllers()
    modules = {f"ehra.controllers.{m}" for m in base._BUILTIN}
    registered = {n for n, spec in base._REGISTRY.items() if spec.step.__module__ in modules}
    assert registered == set(base.BUILTIN_CONTROLLERS)
    spelt = re.compile(r"\(\s*" + r",\s*".join(r'"[a-z]+"' for _ in base.BUILTIN_CONTROLLERS) + r"\s*\)")
    again = [p.relative_to(SRC).as_posix() for p in SRC.rglob("*.py")
             if p.name != "base.py" and any(set(re.findall(r'"([a-z]+)"', m)) == set(base.BUILTIN_CONTROLLERS)
                                            for m in spelt.findall(p.read_text(encoding="utf-8")))]
    assert again == [], f"the built-in controller list written again in {again}: use BUILTIN_CONTROLLERS"


def test_one_registry_idiom():
    """Controllers, plants, reference kinds and named disturbances are each a
    :class:`ehra._registry.Registry` (docs/architecture.md, "One registry idiom"), and an
    unknown name gets one error: the kind, the name, the choices and a near miss."""
    import pytest

    from ehra._registry import Registry
    from ehra.controllers import base, get_controller
    from ehra.errors import ConfigError
    from ehra.plant import PLANTS, get_plant
    from ehra.scenario import DISTURBANCES, REFERENCES

    for reg, kind in ((base._REGISTRY, "controller"), (PLANTS, "plant"), (REFERENCES, "reference kind"),
                      (DISTURBANCES, "disturbance")):
        assert isinstance(reg, Registry) and reg.kind == kind
    with pytest.raises(ConfigError, match=r"unknown controller 'fsmcc': expected one of \[.*\] \(did you mean 'fsmc'\?\)"):
        get_controller("fsmcc")
    with pytest.raises(ConfigError, match=r"unknown plant 'hifl': expected one of \['design', 'hifi'\] \(did you mean 'hifi'\?\)"):
        get_plant("hifl")
    r = Registry("thing")

    @r.register("a")
    def a():
        return 1

    assert r.lookup("a") is a and r.names() == ["a"]
    with pytest.raises(ConfigError, match=r"thing name = ''"):
        r.register("", a)


def test_one_pass_fail_rule():
    """Whether a run passed is the verdict's status (``ehra.verdict``): the sweep's rows,
    the tuner's constraints and reproduce's failed runs read ``STATUSES`` /
    ``HEALTHY_STATUSES`` from there, and no other module writes its own set of statuses."""
    from ehra.verdict import HEALTHY_STATUSES, STATUSES

    assert HEALTHY_STATUSES == ("ok", "poor_tracking") and set(HEALTHY_STATUSES) <= set(STATUSES)
    names = "|".join(STATUSES)
    own_set = re.compile(rf"""[(\[{{]\s*["']({names})["']\s*,\s*["']({names})["']""")
    again = [p.relative_to(SRC).as_posix() for p in SRC.rglob("*.py")
             if p.name != "verdict.py" and own_set.search(p.read_text(encoding="utf-8"))]
    assert again == [], f"a set of verdict statuses written again in {again}: use ehra.verdict.HEALTHY_STATUSES"
    readers = {p.relative_to(SRC).as_posix() for p in SRC.rglob("*.py") if "HEALTHY_STATUSES" in p.read_text("utf-8")}
    assert {"tune/objective.py", "studies/reproduce.py"} <= readers, readers


def test_one_order_of_a_control_period():
    """The building blocks of a period after acting (the delay queue, the plant's advance,
    the noise filter) are called by ehra.sim.step.period only: every loop (scan, batch,
    Gymnasium, plant FMU, controller FMU, margins) composes ``period`` instead of writing
    the order again."""
    callers = [p.relative_to(SRC).as_posix() for p in SRC.rglob("*.py")
               if p.relative_to(SRC).as_posix() != "sim/step.py"
               and re.search(r"\b(S|step)\.(delayed|advance|noise_step)\(|from [.\w]*step import [^\n]*\b(delayed|advance|"
                             r"noise_step)\b", p.read_text(encoding="utf-8"))]
    assert callers == [], f"the period's order written again in {callers}: compose ehra.sim.step.period"
    users = {p.relative_to(SRC).as_posix() for p in SRC.rglob("*.py") if "period(" in p.read_text(encoding="utf-8")}
    assert {"gym.py", "interop/fmu_plant.py", "deploy/loop.py", "margins.py"} <= users, users
