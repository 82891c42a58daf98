"""Closed-loop simulation: :func:`simulate` (one run) and :func:`simulate_batch`.

Both build the same pure single run (:func:`ehra.sim.loop.run`); the batch is its
``vmap``. A batch therefore equals the corresponding single runs (tested).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import __version__
from ..controllers import get_controller, make_gains
from ..disturbances import Disturbance
from .._guard import check_cost
from ..config import check_seed
from ..errors import ConfigError, ReferenceSpecError, SimulationError
from ..params import Rig, to_dict
from ..plant import get_plant
from ..references import evaluate, same_structure, switched
from ..scenario import Scenario
from ..metrics import final_window
from .loop import LoopConfig, run, run_batch, varying_leaves
from .result import Result

__all__ = ["simulate", "simulate_batch", "prepare", "Prepared", "Result", "n_steps_for", "scenario_seeds", "stack"]


def scenario_seeds(master_seed: int, n: int) -> np.ndarray:
    """``n`` independent 32-bit seeds derived from ``master_seed`` (NumPy SeedSequence)."""
    return np.random.SeedSequence(int(master_seed)).generate_state(n, dtype=np.uint32)


from .prepare import (  # noqa: E402  (the setup of a run; private names kept for ehra.interop)
    Prepared,
    _check_options,
    _check_refs,
    _check_x0,
    gains_for,
    is_stochastic,
    _period,
    _reference_stats,
    _resolve_disturbance,
    _resolve_reference,
    _resolve_rig,
    n_steps_for,
    prepare,
    stack,
)


def simulate(
    rig: Rig | str | Scenario | None = None,
    controller="pid",
    reference=None,
    disturbance=None,
    *,
    plant: str = "hifi",
    gains=None,
    duration: float = 10.0,
    seed: int = 0,
    theta0: float | None = None,
    x0=None,
    store_every: int = 1,
    delay_steps: int = 0,
    allow_infeasible: bool = False,
    raise_on_nonfinite: bool = False,
    segment_steps: int | None = None,
    allow_large: bool = False,
) -> Result:
    """Simulate one closed-loop run.

    Parameters
    ----------
    rig : Rig, str or Scenario, optional
        Rig or preset name (default ``ehra-rig-v1``), or a whole
        :class:`ehra.scenario.Scenario` (then the run's options below are its own and
        only ``raise_on_nonfinite``, ``segment_steps`` and ``allow_large`` apply).
    controller : str or ControllerSpec
        ``pid``, ``fpid``, ``fsmc``, ``ibsc``, ``ibsoc`` or a registered spec.
    reference : reference or str, optional
        Reference object (``ehra.references``) or a study case name (default sinusoidal).
    disturbance : Disturbance or {'paper', 'none'}, optional
        Exogenous torque and leakage drift (default none: nominal load only).
    plant : {'hifi', 'design'}
    gains : dict or gains dataclass, optional
        Overrides of the controller's default gains.
    duration : float
        Simulated time [s]; must be a multiple of the sample time.
    seed : int
        Seed of all randomness of the run.
    theta0 : float, optional
        Initial angle [rad] (default: the reference at t = 0).
    x0 : array_like, shape (n_x,), optional
        Initial plant state in the order of the plant's ``state_names`` (SI units).
        Default: at rest at ``theta0``, pressures holding the load. When given,
        ``theta0`` defaults to ``x0[0]``.
    store_every : int
        Store every n-th sample (scores still use every sample).
    delay_steps : int
        Extra transport delay of the command, in control steps.
    allow_infeasible : bool
        Run (with a warning) a reference faster than the pump or outside the stroke.
    raise_on_nonfinite : bool
        Raise :class:`SimulationError` instead of returning a failed Result.
    segment_steps : int, optional
        Control steps per compiled segment (default: at most about a second of work each,
        :func:`ehra.sim.loop.segment_steps_for`; 0: one segment). Ctrl-C stops a run
        between two segments; the result does not depend on the segmentation.
    allow_large : bool
        Skip the cost guard (:mod:`ehra._guard`: integrator steps and stored memory
        are checked against documented limits before compiling).

    Returns
    -------
    Result
    """
    if isinstance(rig, Scenario):
        scenario = rig
    else:
        scenario = Scenario(
            rig=rig, reference=reference, disturbance=disturbance, gains=gains, controller=controller, plant=plant,
            duration=duration, seed=seed, delay_steps=delay_steps, store_every=store_every,
            allow_infeasible=allow_infeasible, theta0=theta0, x0=x0,
        )
    prep = prepare(scenario, allow_large=allow_large)
    sc = prep.scenario
    out = run(prep.loop_config(), *prep.loop_args(), segment_steps=segment_steps)
    res = Result(
        signals=out["signals"],
        metrics={k: float(v) for k, v in out["metrics"].items()},
        meta=run_meta(sc.rig, prep.spec, getattr(prep.cparams, "gains", prep.gains), prep.model, sc.reference,
                   sc.disturbance, sc.duration, prep.dt, sc.store_every, sc.delay_steps, seed=int(sc.seed)),
        first_bad_step=int(out["first_bad_step"]),
        final_state=np.asarray(out["final_state"]),
        health={k: np.asarray(v) for k, v in out["health"].items()},
    )
    if raise_on_nonfinite and not res.success:
        raise SimulationError(res.message)
    return res


def _as_list(x, n, name):
    if isinstance(x, (list, tuple)):
        if len(x) != n:
            raise ConfigError(f"{name} has {len(x)} entries: expected {n} (the batch size)")
        return list(x)
    return [x] * n


def simulate_batch(
    rigs=None,
    controller="pid",
    references=None,
    disturbances=None,
    *,
    seeds: Sequence[int] | None = None,
    n: int | None = None,
    plant: str = "hifi",
    gains=None,
    duration: float = 10.0,
    theta0s=None,
    x0s=None,
    store_every: int = 1,
    delay_steps: int = 0,
    allow_infeasible: bool = False,
    design_rigs=None,
    signals: Sequence[str] | None = None,
    segment_steps: int | None = None,
    allow_large: bool = False,
    dtype: str = "float64",
) -> Result:
    """Simulate a batch of scenarios in one vmapped, compiled program.

    ``rigs``, ``references``, ``disturbances``, ``gains`` and ``theta0s`` are each
    either one value (shared) or a list of the batch size (``x0s``, initial plant
    states as in :func:`simulate`, too); the batch size is
    ``len(seeds)``, or ``n``, or the length of the first list given. Members must
    share their static structure (switches, number of load steps); references of
    different kinds are wrapped into one :class:`ehra.references.Switched` structure
    (the kind as data, at most :data:`ehra.references.MAX_KINDS` kinds), and the
    learning controllers of members with different periods get one memory sized for
    the longest period, the period as data (``make_params(..., memory=)``).
    ``design_rigs`` (one rig or a list, default: ``rigs``) are the rigs the controllers
    are designed on (``spec.make_params``): pass the nominal rig to run controllers tuned
    on nominal values against perturbed plants (Monte Carlo). ``allow_large`` skips the
    cost guard (:mod:`ehra._guard`).

    Only what differs between members is mapped: every parameter (leaf of the stacked
    rigs, controller parameters, references, disturbances, initial states, keys) with
    the same value in every member stays one unbatched value in the compiled program
    (:func:`ehra.sim.loop.varying_leaves`); the batch still equals the single runs.

    Parameters
    ----------
    signals : sequence of str, optional
        Names of the signals to store (default: all, as :func:`simulate`; ``()``:
        none, only scores, final states and ``first_bad_step``, so that memory does
        not grow with ``duration``). Unknown names are errors.
    segment_steps : int, optional
        Control steps per compiled segment (default: about
        :data:`ehra.sim.loop.SEGMENT_WORK` scenario-steps per segment; 0: one
        segment). Ctrl-C stops between two segments.
    dtype : {"float64", "float32"}, optional
        Floating-point type of the compiled batch (default ``"float64"``, the type every
        model is written and tested for). ``"float32"`` traces the same program with
        JAX's 64-bit mode off (every float and integer of the run in 32 bits; the
        results are returned as float64 arrays): for accelerators with slow float64
        (on the project's CPU it takes ~0.6x the float64 time).
        Its error against float64 is measured in ``docs/performance.md`` (at most
        1.5e-5 rad of angle and 330 Pa of pressure over 100 s on the default rig, every
        controller, noise off; with noise on, the normals drawn differ); the default
        stays float64.

    Returns
    -------
    Result
        Signals of shape ``(batch, n_store)``, metrics of shape ``(batch,)``.
    """
    if dtype not in ("float64", "float32"):
        raise ConfigError(f"dtype = {dtype!r}: expected 'float64' (default) or 'float32'")
    spec = get_controller(controller)
    model = get_plant(plant)
    size = None
    for cand in (seeds, rigs, references, disturbances, gains, theta0s):
        if isinstance(cand, (list, tuple, np.ndarray)):
            size = len(cand)
            break
    if size is None:
        size = n if n is not None else 1
    if seeds is None:
        seeds = list(range(size))
    seeds = [check_seed(s, f"seeds[{i}]") for i, s in enumerate(seeds)]
    if len(seeds) != size:
        raise ConfigError(f"seeds has {len(seeds)} entries: expected {size} (the batch size)")
    rig_in = _as_list(rigs, size, "rigs")
    memo: dict = {}

    def once(kind, obj, make):
        # each distinct input object is resolved once (a Monte Carlo shares most of them)
        k = (kind, id(obj))
        if k not in memo:
            memo[k] = (obj, make(obj))
        return memo[k][1]

    rig_list = [once("rig", r, _resolve_rig) for r in rig_in]
    ref_list = [_resolve_reference(r) for r in _as_list(references, size, "references")]
    dts = {float(r.control.sample_time) for r in {id(r): r for r in rig_list}.values()}
    if len(dts) != 1:
        raise ConfigError(f"batch members have different sample times {sorted(dts)}: expected one")
    dt = dts.pop()
    n_steps = n_steps_for(duration, dt)
    _check_options(store_every, delay_steps, n_steps)
    # nothing stored per step when only scores are asked for (signals=())
    stored_every = n_steps if signals is not None and len(signals) == 0 else store_every
    check_cost(n_steps, max(r.control.substeps for r in rig_list), stored_every, delay_steps, size, allow_large)
    dist_list = [_resolve_disturbance(d, r, duration) for d, r in zip(_as_list(disturbances, size, "disturbances"), rig_list)]
    gains_in = _as_list(gains, size, "gains")
    gain_list = [once("gains", g, lambda g: gains_for(spec, g)) for g in gains_in]
    design_list = rig_list if design_rigs is None else [
        once("rig", r, _resolve_rig) for r in _as_list(design_rigs, size, "design_rigs")
    ]
    # one make_params per distinct (design rig, gains, period): the learning controllers'
    # kernels are computed on the host and a Monte Carlo shares them
    memory = _memory_for(spec, ref_list, dt)
    mem_kw = {} if memory is None else {"memory": memory}
    param_memo: dict = {}
    cparam_list = []
    for r, g_in, g, ref in zip(design_list, gains_in, gain_list, ref_list):
        key = (id(r), id(g_in), _period(ref))
        if key not in param_memo:
            param_memo[key] = spec.make_params(r, g, _period(ref), **mem_kw)
        cparam_list.append(param_memo[key])
    cparams = stack(cparam_list)
    rig_b = stack(rig_list)
    # references of different kinds: one Switched structure, the kind as data
    ref_b = stack(ref_list if same_structure(ref_list) else switched(ref_list))
    dist_b = stack(dist_list)
    ref_shared = not any(varying_leaves(ref_b))
    if ref_shared:
        stats = [np.repeat(st, size) for st in _reference_stats(stack(ref_list[:1]), duration, dt)]
    else:
        stats = _reference_stats(ref_b, duration, dt)
    _check_refs(stats, rig_b, allow_infeasible)
    x0_b = None
    if x0s is not None:
        shared = np.ndim(x0s) == 1  # one state for every member, else one per member
        x0_b = np.stack([_check_x0(x, model) for x in ([x0s] * size if shared else _as_list(list(x0s), size, "x0s"))])
        if theta0s is None:
            theta0s = [float(x[0]) for x in x0_b]
    th0 = stats[4] if theta0s is None else np.asarray(_as_list(theta0s, size, "theta0s"), float)
    stochastic = any(is_stochastic(r, d) for r, d in zip(rig_list, dist_list))
    stored = _check_signals(signals, spec)
    cfg = LoopConfig(model, spec, n_steps, store_every, delay_steps, stochastic, float(duration), stored)
    keys = np.asarray(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, dtype=jnp.int64)))
    args = (rig_b, cparams, ref_b, dist_b, keys, np.asarray(th0, float), np.asarray(stats[0], float), x0_b)
    batched = list(varying_leaves(args))
    if not any(batched):  # nothing varies: map the keys, so that the batch axis exists
        batched[len(jax.tree.leaves(args[:4]))] = True
    if dtype == "float32":
        with jax.enable_x64(False):  # the same program traced in 32 bits
            out = run_batch(cfg, *jax.tree.map(_to_32, args), batched=tuple(batched), segment_steps=segment_steps)
        out = jax.tree.map(lambda v: np.asarray(v, np.float64) if np.asarray(v).dtype.kind == "f" else np.asarray(v), out)
    else:
        out = run_batch(cfg, *args, batched=tuple(batched), segment_steps=segment_steps)
    g0 = jax.tree.map(lambda a: np.asarray(a)[0], cparams.gains) if hasattr(cparams, "gains") else gain_list[0]
    meta = run_meta(rig_list[0], spec, g0, model, ref_list[0], dist_list[0], duration, dt, store_every, delay_steps)
    if design_rigs is not None and "design" in meta:
        from ..controllers.design import rig_numbers

        meta["design"] = rig_numbers(design_list[0])
    meta["seeds"] = seeds
    meta["batch_size"] = size
    return Result(
        signals=out["signals"],
        metrics={k: np.asarray(v) for k, v in out["metrics"].items()},
        meta=meta,
        first_bad_step=np.asarray(out["first_bad_step"]),
        final_state=np.asarray(out["final_state"]),
        health={k: np.asarray(v) for k, v in out["health"].items()},
    )


def _memory_for(spec, references, dt: float):
    """The learning memory (:class:`ehra.controllers.ilc.Memory`: the longest period's
    length in samples, every member's period) of a batch whose members have different
    reference periods (the period itself is then data), or ``None`` when every member
    has the same period or the controller does not learn."""
    periods = {_period(r) for r in references}
    if len(periods) <= 1 or not spec.learns:
        return None
    import inspect

    try:
        sig = inspect.signature(spec.make_params).parameters
    except (TypeError, ValueError):  # pragma: no cover - a builtin without a signature
        sig = {}
    if "memory" not in sig and not any(p.kind is p.VAR_KEYWORD for p in sig.values()):
        shown = sorted(periods, key=lambda p: (p is None, p or 0.0))
        raise ConfigError(
            f"batch members of controller {spec.name!r} have different reference periods {shown} s, but its "
            "make_params(rig, gains, period) takes no memory keyword (the learning memory length in samples): "
            "expected one period per batch, or make_params(rig, gains, period, memory=None)"
        )
    from ..controllers.ilc import Memory

    return Memory(max(int(round(p / dt)) for p in periods if p is not None), tuple(_period(r) for r in references))


def _to_32(leaf):
    """A float64 / int64 leaf as float32 / int32 (the float32 batch); others unchanged."""
    arr = np.asarray(leaf)
    if arr.dtype == np.float64:
        return arr.astype(np.float32)
    if arr.dtype == np.int64:
        return arr.astype(np.int32)
    return arr


def _check_signals(signals, spec):
    """``signals`` as the tuple of ``LoopConfig.signals`` (``None``: all)."""
    if signals is None:
        return None
    if isinstance(signals, str):
        raise ConfigError(f"signals = {signals!r}: expected a sequence of signal names, not one string")
    names = tuple(dict.fromkeys(str(s) for s in signals))
    from .loop import SIGNALS

    for name in names:
        if name not in SIGNALS and not name.startswith("ctrl_"):
            raise ConfigError(f"unknown signal {name!r}: expected one of {list(SIGNALS)} or ctrl_<diagnostic>")
    return names


# the old private names, still read as attributes (tune.gradient: ``sim._is_stochastic``)
_is_stochastic, _gains_for = is_stochastic, gains_for


def run_meta(rig, spec, gains, model, reference, dist, duration, dt, store_every, delay_steps, seed=None) -> dict:
    meta = {
        "ehra_version": __version__,
        "preset": rig.preset,
        "plant": model.name,
        "controller": spec.name,
        "gains": to_dict(gains),
        "reference": {"kind": type(reference).__name__, **_safe_dict(reference)},
        "disturbance": to_dict(dist),
        "rig": to_dict(rig),
        "duration": float(duration),
        # length of the window of the *_final_window scores (ehra.metrics.final_window)
        "final_window_s": float(final_window(float(duration))),
        "sample_time": dt,
        "store_every": store_every,
        "delay_steps": delay_steps,
    }
    try:  # the rig-derived figures of the design rules (docs/controllers.md)
        from ..controllers.design import rig_numbers

        meta["design"] = rig_numbers(rig)
    except (TypeError, ValueError):  # pragma: no cover - a rig of tracers
        pass
    if seed is not None:
        meta["seed"] = seed
    return meta


_meta = run_meta


def _safe_dict(obj) -> dict:
    try:
        return to_dict(obj)
    except Exception:  # pragma: no cover - exotic user references
        return {}
