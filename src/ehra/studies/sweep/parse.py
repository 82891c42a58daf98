"""Reading a study file: :func:`parse_study`, :func:`load_study`, :func:`list_studies`.

Part of :mod:`ehra.studies.sweep` (see its docstring for the study layout).
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from ...controllers import get_controller
from ...errors import ConfigError, EhraError
from .spec import (
    Axis,
    DISTS,
    Distribution,
    FIXED_COLUMNS,
    OPS,
    SweepStudy,
    _BASE_KEYS,
    _DIST_OPTIONAL,
    _TOP_KEYS,
    _check_keys,
    _err,
    _number,
    _parse_base,
)
from .scenarios import build_scenario


#: most points of one sweep axis (a linspace's num): larger grids are a typo, not a study
MAX_AXIS_POINTS = 100_000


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
            num = _number(ls[2], f"{where}.linspace[2]", 1, MAX_AXIS_POINTS, lo_open=False, hi_open=False,
                          integer=True)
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


def parse_study(data: dict, source: str = "<study>", check_controllers: bool = True) -> SweepStudy:
    """Validate a study table (as read from TOML) and return a :class:`SweepStudy`.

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
    from ...controllers import list_controllers
    from ...metrics import METRIC_NAMES
    from ...sim import n_steps_for

    if isinstance(data, dict):
        if isinstance(data.get("rig"), str):
            raise ConfigError(
                f"rig = {data['rig']!r} is the old spelling of the rig preset: write [base] preset = {data['rig']!r}"
            )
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
    base_sc, _ = _parse_base(data.get("base", {}))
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
    study = SweepStudy(
        name=name, description=description, kind=kind, seed=int(seed), base=base_sc,
        controllers=tuple(ctrls), chunk_size=int(chunk_size),
        n_draws=int(repeats if kind == "sweep" else n), fail_error_rad=fail,
        design=design, load_step_time=lst, config=json.loads(json.dumps(data)), axes=axes, params=params,
    )
    _validate_values(study, check_controllers)
    return study


def _validate_values(study: SweepStudy, check_controllers: bool) -> None:
    """Build every axis value and every distribution extreme alone on the base scenario."""
    from ...references import check_feasible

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
            ctrl = it.path.split(".")[1] if it.path.startswith("gains.") else None
            try:
                sc = build_scenario(study, {it.name: v}, ctrl, only=(it,))
            except EhraError as exc:
                raise ConfigError(f"{where} ({it.path}) value {v!r}: {exc}") from None
            if it.path.startswith("reference."):
                try:
                    check_feasible(sc.reference, base_rig, study.duration)
                    if check_controllers:
                        period = getattr(sc.reference, "period", None)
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


def load_study(path, check_controllers: bool = True) -> SweepStudy:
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
    else:  # the checks of a run configuration: a file, its size, UTF-8 text, TOML, nesting
        from ...config import load_toml

        return parse_study(load_toml(p), str(p), check_controllers)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return parse_study(data, source, check_controllers)
