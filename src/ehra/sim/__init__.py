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
from ..disturbances import Disturbance, paper_disturbance
from .._guard import check_cost
from ..config import check_seed
from ..errors import ConfigError, ReferenceSpecError, SimulationError
from ..params import Rig, to_dict
from ..plant import get_plant
from ..presets import get_preset
from ..references import evaluate, paper_case
from ..metrics import final_window
from .loop import LoopConfig, run, run_batch, varying_leaves
from .result import Result

__all__ = ["simulate", "simulate_batch", "Result", "n_steps_for", "scenario_seeds", "stack"]


def n_steps_for(duration: float, sample_time: float) -> int:
    """Number of control steps, checking that ``sample_time`` divides ``duration``."""
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ConfigError(f"duration = {duration!r} s: expected a positive number")
    sample_time = float(sample_time)
    n = duration / sample_time
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ConfigError(
            f"sample time {sample_time!r} s does not divide duration {duration!r} s "
            f"(ratio {n!r}): expected an integer number of control steps"
        )
    return int(round(n))


def scenario_seeds(master_seed: int, n: int) -> np.ndarray:
    """``n`` independent 32-bit seeds derived from ``master_seed`` (NumPy SeedSequence)."""
    return np.random.SeedSequence(int(master_seed)).generate_state(n, dtype=np.uint32)


def stack(items: Sequence[Any]):
    """Stack pytrees of identical structure along a new leading axis."""
    items = list(items)
    try:
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)
    except ValueError as exc:
        raise ConfigError(
            "batch members differ in structure (a static option, a reference kind, the number "
            f"of load steps or a switch): {exc}"
        ) from None


def _resolve_rig(rig) -> Rig:
    if rig is None:
        return get_preset("ehra-rig-v1")
    if isinstance(rig, str):
        return get_preset(rig)
    if not isinstance(rig, Rig):
        raise ConfigError(f"rig = {rig!r}: expected a Rig or a preset name")
    return rig


def _resolve_reference(reference):
    if reference is None:
        return paper_case("sinusoidal")
    if isinstance(reference, str):
        return paper_case(reference)
    if not hasattr(reference, "value"):
        raise ConfigError(f"reference = {reference!r}: expected a reference object or a case name")
    return reference


def _resolve_disturbance(disturbance, rig: Rig, duration: float) -> Disturbance:
    if disturbance is None:
        return Disturbance()
    if isinstance(disturbance, str):
        if disturbance == "paper":
            return _warn_events_outside(paper_disturbance(float(rig.load.torque), duration), duration)
        if disturbance == "none":
            return Disturbance()
        raise ConfigError(f"disturbance = {disturbance!r}: expected 'paper', 'none' or a Disturbance")
    if not isinstance(disturbance, Disturbance):
        raise ConfigError(f"disturbance = {disturbance!r}: expected a Disturbance")
    return _warn_events_outside(disturbance, duration)


def _warn_events_outside(dist: Disturbance, duration: float) -> Disturbance:
    """Warn when load steps of ``dist`` fall at or after the end of the run (they never act)."""
    times = np.atleast_1d(np.asarray(dist.step_times, float))
    if times.ndim == 1 and times.size and np.any(times >= duration):
        late = ", ".join(f"{t:g}" for t in times[times >= duration])
        warnings.warn(
            f"load step(s) of the disturbance at t = {late} s lie outside the {duration:g} s run and never act "
            f"(the paper's protocol runs 100 s; lengthen the run or give step_times inside it)",
            stacklevel=4,
        )
    return dist


def _is_stochastic(rig: Rig, dist: Disturbance) -> bool:
    noisy_sensor = rig.sensors.noise and np.any(np.asarray(rig.sensors.pressure_noise) > 0)
    return bool(noisy_sensor or np.any(np.asarray(dist.noise_std) > 0))


@jax.jit
def _ref_stats_batch(refs, grid):
    def one(ref):
        rr = jax.vmap(lambda t: evaluate(ref, t))(grid)
        return jnp.max(jnp.abs(rr.r)), jnp.max(jnp.abs(rr.r1)), jnp.min(rr.r), jnp.max(rr.r), rr.r[0]

    return jax.lax.map(one, refs)


def _reference_stats(refs_stacked, duration: float, dt: float):
    n = min(int(round(duration / dt)), 20000)
    grid = jnp.linspace(0.0, duration, n + 1)
    return [np.asarray(a) for a in _ref_stats_batch(refs_stacked, grid)]


def _check_refs(stats, rig: Rig, allow: bool):
    peak, vmax, rmin, rmax, _ = stats
    limit = np.asarray(rig.pump.displacement * rig.drive.speed_limit / rig.actuator.displacement)
    problems = []
    if np.any(vmax > limit):
        i = int(np.argmax(vmax - limit))
        problems.append(
            f"reference speed {float(np.atleast_1d(vmax)[i] if np.ndim(vmax) else vmax):.4g} rad/s exceeds the "
            f"pump limit D_p*w_max/D_a = {float(np.max(limit)):.4g} rad/s"
        )
    if np.any(rmax > np.asarray(rig.actuator.theta_max)) or np.any(rmin < np.asarray(rig.actuator.theta_min)):
        problems.append(
            f"reference angle range [{float(np.min(rmin)):.4g}, {float(np.max(rmax)):.4g}] rad leaves the stroke"
        )
    if problems:
        msg = "; ".join(problems)
        if not allow:
            raise ReferenceSpecError(msg + " (pass allow_infeasible=True to run it anyway)")
        warnings.warn(msg, stacklevel=3)


def _check_x0(x0, model):
    if x0 is None:
        return None
    x0 = np.asarray(x0, float)
    n = len(model.state_names)
    if x0.shape != (n,) or not np.all(np.isfinite(x0)):
        raise ConfigError(
            f"x0 = {x0.tolist()!r}: expected {n} finite values {list(model.state_names)} for plant {model.name!r}"
        )
    return x0


def _gains_for(spec, gains):
    if gains is None or isinstance(gains, dict):
        return make_gains(spec, gains)
    if not isinstance(gains, spec.gains_cls):
        raise ConfigError(f"gains for {spec.name!r}: expected a dict or {spec.gains_cls.__name__}, got {gains!r}")
    return gains


def _period(reference):
    p = getattr(reference, "period", None)
    return None if p is None else float(p)


def _check_options(store_every, delay_steps, n_steps):
    if not isinstance(store_every, int) or store_every < 1:
        raise ConfigError(f"store_every = {store_every!r}: expected a positive integer")
    if n_steps % store_every:
        raise ConfigError(f"store_every = {store_every} does not divide the {n_steps} control steps")
    if not isinstance(delay_steps, int) or delay_steps < 0:
        raise ConfigError(f"delay_steps = {delay_steps!r}: expected a non-negative integer")


def simulate(
    rig: Rig | str | None = None,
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
    rig : Rig or str, optional
        Rig or preset name (default ``ehra-rig-v1``).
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
    rig = _resolve_rig(rig)
    spec = get_controller(controller)
    model = get_plant(plant)
    reference = _resolve_reference(reference)
    dt = float(rig.control.sample_time)
    n_steps = n_steps_for(duration, dt)
    _check_options(store_every, delay_steps, n_steps)
    check_seed(seed)
    check_cost(n_steps, rig.control.substeps, store_every, delay_steps, 1, allow_large)
    dist = _resolve_disturbance(disturbance, rig, duration)
    g = _gains_for(spec, gains)
    cparams = spec.make_params(rig, g, _period(reference))
    stats = _reference_stats(stack([reference]), duration, dt)
    stats = [s[0] for s in stats]
    _check_refs(stats, rig, allow_infeasible)
    x0 = _check_x0(x0, model)
    if theta0 is None and x0 is not None:
        theta0 = float(x0[0])
    th0 = float(stats[4]) if theta0 is None else float(theta0)
    cfg = LoopConfig(model, spec, n_steps, store_every, delay_steps, _is_stochastic(rig, dist), float(duration))
    key = jax.random.PRNGKey(int(seed))
    out = run(
        cfg, rig, cparams, reference, dist, key, jnp.asarray(th0), jnp.asarray(float(stats[0])), x0,
        segment_steps=segment_steps,
    )
    res = Result(
        signals=out["signals"],
        metrics={k: float(v) for k, v in out["metrics"].items()},
        meta=_meta(rig, spec, getattr(cparams, "gains", g), model, reference, dist, duration, dt, store_every,
                   delay_steps, seed=int(seed)),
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
) -> Result:
    """Simulate a batch of scenarios in one vmapped, compiled program.

    ``rigs``, ``references``, ``disturbances``, ``gains`` and ``theta0s`` are each
    either one value (shared) or a list of the batch size (``x0s``, initial plant
    states as in :func:`simulate`, too); the batch size is
    ``len(seeds)``, or ``n``, or the length of the first list given. Members must
    share their static structure (switches, reference kind, number of load steps).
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

    Returns
    -------
    Result
        Signals of shape ``(batch, n_store)``, metrics of shape ``(batch,)``.
    """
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
    gain_list = [once("gains", g, lambda g: _gains_for(spec, g)) for g in gains_in]
    design_list = rig_list if design_rigs is None else [
        once("rig", r, _resolve_rig) for r in _as_list(design_rigs, size, "design_rigs")
    ]
    # one make_params per distinct (design rig, gains, period): the learning controllers'
    # kernels are computed on the host and a Monte Carlo shares them
    param_memo: dict = {}
    cparam_list = []
    for r, g_in, g, ref in zip(design_list, gains_in, gain_list, ref_list):
        key = (id(r), id(g_in), _period(ref))
        if key not in param_memo:
            param_memo[key] = spec.make_params(r, g, _period(ref))
        cparam_list.append(param_memo[key])
    cparams = stack(cparam_list)
    rig_b = stack(rig_list)
    ref_b = stack(ref_list)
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
    stochastic = any(_is_stochastic(r, d) for r, d in zip(rig_list, dist_list))
    stored = _check_signals(signals, spec)
    cfg = LoopConfig(model, spec, n_steps, store_every, delay_steps, stochastic, float(duration), stored)
    keys = np.asarray(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, dtype=jnp.int64)))
    args = (rig_b, cparams, ref_b, dist_b, keys, np.asarray(th0, float), np.asarray(stats[0], float), x0_b)
    batched = list(varying_leaves(args))
    if not any(batched):  # nothing varies: map the keys, so that the batch axis exists
        batched[len(jax.tree.leaves(args[:4]))] = True
    out = run_batch(cfg, *args, batched=tuple(batched), segment_steps=segment_steps)
    g0 = jax.tree.map(lambda a: np.asarray(a)[0], cparams.gains) if hasattr(cparams, "gains") else gain_list[0]
    meta = _meta(rig_list[0], spec, g0, model, ref_list[0], dist_list[0], duration, dt, store_every, delay_steps)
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


def _meta(rig, spec, gains, model, reference, dist, duration, dt, store_every, delay_steps, seed=None) -> dict:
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


def _safe_dict(obj) -> dict:
    try:
        return to_dict(obj)
    except Exception:  # pragma: no cover - exotic user references
        return {}
