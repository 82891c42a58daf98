"""The scenarios of a study: seeded draws, the objects of one scenario, chunks.

Part of :mod:`ehra.studies.sweep` (see its docstring for the study layout).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from ...controllers import get_controller
from ...errors import ConfigError, EhraError
from ...params import replace_path
from ...scenario import Scenario
from .spec import Axis, Distribution, SweepStudy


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


def build_scenario(study: SweepStudy, values: dict, controller: str | None = None, only=None) -> Scenario:
    """One scenario of the study: the base :class:`ehra.scenario.Scenario` with the value
    of every axis and parameter applied at its dotted path (``dataclasses.replace``).

    Parameters
    ----------
    study : SweepStudy
    values : dict
        Parameter name -> value (of the study's axes and params; missing ones keep
        their base value); a ``seed`` entry (a row of :func:`scenario_table`) becomes the
        scenario's seed.
    controller : str, optional
        The controller of the scenario, with its gains of the study
        (:meth:`SweepStudy.base_gains`); ``gains.<other controller>.*`` items leave it
        alone. Default: the base scenario's controller and gains.
    only : sequence of Axis/Distribution, optional
        Apply only these items (validation).

    Returns
    -------
    Scenario
        Its controller is designed on :meth:`SweepStudy.design_rig` (the base rig unless
        ``design = "perturbed"``). The disturbance is built on the scenario's rig (a
        named one follows its load) before the ``disturbance.*`` items apply.

    Raises
    ------
    EhraError
        A value is outside its parameter's range.
    """
    items = study.items if only is None else tuple(only)
    base = study.base
    if controller is not None:
        base = base.replace(controller=controller, gains=study.base_gains(controller))
    if "seed" in values:
        base = base.replace(seed=int(values["seed"]))
    sc = base
    dist_items = []
    for it in items:
        if it.name not in values:
            continue
        v = values[it.name]
        head, _, rest = it.path.partition(".")
        if head == "disturbance":  # after the rig: the disturbance follows the rig's load
            dist_items.append((it, rest, v))
        elif head == "delay_steps":
            iv = int(round(float(v)))
            sc = sc.replace(delay_steps=iv if it.op == "set" else base.delay_steps + iv)
        elif head == "gains":
            ctrl, _, gname = rest.partition(".")
            if ctrl == sc.controller:  # a gain of another controller leaves this one alone
                path = f"gains.{gname}"
                sc = replace_path(sc, path, _apply(it.op, _get_path(base, path), v))
        else:  # rig.<component>.<field>, reference.<field>
            sc = replace_path(sc, it.path, _apply(it.op, _get_path(base, it.path), v))
    dist0 = study.base_disturbance(sc.rig)
    dist = dist0
    load_step = None
    for it, rest, v in dist_items:
        if rest == "load_step_pct":
            load_step = float(v)
        else:
            dist = replace_path(dist, rest, _apply(it.op, _get_path(dist0, rest), v))
    if any(it.path == "disturbance.load_step_pct" for it in study.items):
        pct = 0.0 if load_step is None else load_step
        dist = dataclasses.replace(
            dist,
            step_times=tuple(dist.step_times) + (study.load_step_time,),
            step_values=tuple(dist.step_values) + (pct / 100.0 * float(sc.rig.load.torque),),
        )
    return sc.replace(disturbance=dist)


def scenario_table(study: SweepStudy):
    """The scenarios of ``study`` as a :class:`pandas.DataFrame`.

    Columns: ``scenario``, ``draw``, ``grid``, ``seed`` (of the noise), one column per
    axis and per random parameter, and ``delay_steps``. Rows are ordered by scenario id.
    """
    import pandas as pd

    from ...sim import scenario_seeds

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


def _structure_key(study: SweepStudy, ctrl: str, row: dict, cache: dict) -> str:
    """Pytree structure of the controller parameters of a scenario (static fields such as
    a learning memory sized by the reference period differ between scenarios that
    cannot share a compiled program)."""
    import jax

    items = tuple(it for it in study.items if it.path.startswith(("reference.", "gains.")))
    sig = tuple(row[it.name] for it in items)
    if sig not in cache:
        sc = build_scenario(study, {it.name: row[it.name] for it in items}, ctrl, only=items)
        period = getattr(sc.reference, "period", None)
        cparams = get_controller(ctrl).make_params(study.design_rig(sc), sc.gains, None if period is None else float(period))
        cache[sig] = str(jax.tree_util.tree_structure((cparams, sc.reference, sc.disturbance)))
    return cache[sig]


def plan_chunks(study: SweepStudy, table) -> list[Chunk]:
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
