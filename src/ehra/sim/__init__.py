"""Closed-loop simulation: :func:`simulate` (one run) and :func:`simulate_batch`.

Both build the same pure single run (:func:`ehra.sim.loop.run`); the batch is its
``vmap``. A batch therefore equals the corresponding single runs (tested).
"""

from __future__ import annotations

from typing import Sequence

import jax
import numpy as np

from .. import __version__
from ..errors import ConfigError, SimulationError
from ..params import Rig, to_dict
from ..scenario import Scenario
from ..metrics import final_window
from .loop import run, run_batch
from .result import Result

__all__ = ["simulate", "simulate_batch", "prepare", "Prepared", "prepare_batch", "PreparedBatch", "ScenarioBatch", "Result", "n_steps_for", "scenario_seeds", "stack"]


def scenario_seeds(master_seed: int, n: int) -> np.ndarray:
    """``n`` independent 32-bit seeds derived from ``master_seed`` (NumPy SeedSequence)."""
    return np.random.SeedSequence(int(master_seed)).generate_state(n, dtype=np.uint32)


from .prepare import (  # noqa: E402  (the setup of a run; private names kept for ehra.interop)
    Prepared,
    PreparedBatch,
    ScenarioBatch,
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
    prepare_batch,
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
    ``len(seeds)``, or ``n``, or the length of the first list given. ``rigs`` may
    also be **one rig whose varying fields are arrays** of the batch size (a rig
    family, :class:`ehra.sim.ScenarioBatch`): the fast set-up, with no rig object
    per member. ``rigs`` may be a whole :class:`ehra.sim.ScenarioBatch` or a list of
    :class:`ehra.scenario.Scenario` (then the run's options are theirs and only
    ``design_rigs``, ``signals``, ``segment_steps``, ``allow_large`` and ``dtype``
    apply). The set-up is :func:`ehra.sim.prepare.prepare_batch`. Members must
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
    if isinstance(rigs, ScenarioBatch) or (
        isinstance(rigs, (list, tuple)) and rigs and all(isinstance(s, Scenario) for s in rigs)
    ):
        batch = rigs if isinstance(rigs, ScenarioBatch) else ScenarioBatch.of(rigs)
    else:
        batch = ScenarioBatch(
            rig=rigs, reference=references, disturbance=disturbances, gains=gains, seed=seeds, theta0=theta0s,
            x0=x0s, controller=controller, plant=plant, duration=duration, delay_steps=delay_steps,
            store_every=store_every, allow_infeasible=allow_infeasible, size=n,
        )
    prep = prepare_batch(batch, design_rigs=design_rigs, signals=signals, allow_large=allow_large)
    cfg, args = prep.loop_config(), prep.loop_args()
    if dtype == "float32":
        with jax.enable_x64(False):  # the same program traced in 32 bits
            out = run_batch(cfg, *jax.tree.map(_to_32, args), batched=prep.batched, segment_steps=segment_steps)
        out = jax.tree.map(lambda v: np.asarray(v, np.float64) if np.asarray(v).dtype.kind == "f" else np.asarray(v), out)
    else:
        out = run_batch(cfg, *args, batched=prep.batched, segment_steps=segment_steps)
    first, cparams = prep.first, prep.cparams
    g0 = jax.tree.map(lambda a: np.asarray(a)[0], cparams.gains) if hasattr(cparams, "gains") else first["gains"]
    o = prep.options
    meta = run_meta(first["rig"], prep.spec, g0, prep.model, first["reference"], first["disturbance"], o.duration,
                    prep.dt, o.store_every, o.delay_steps)
    if design_rigs is not None and "design" in meta:
        from ..controllers.design import rig_numbers

        meta["design"] = rig_numbers(first["design_rig"])
    meta["seeds"] = prep.seeds
    meta["batch_size"] = prep.size
    return Result(
        signals=out["signals"],
        metrics={k: np.asarray(v) for k, v in out["metrics"].items()},
        meta=meta,
        first_bad_step=np.asarray(out["first_bad_step"]),
        final_state=np.asarray(out["final_state"]),
        health={k: np.asarray(v) for k, v in out["health"].items()},
    )


def _to_32(leaf):
    """A float64 / int64 leaf as float32 / int32 (the float32 batch); others unchanged."""
    arr = np.asarray(leaf)
    if arr.dtype == np.float64:
        return arr.astype(np.float32)
    if arr.dtype == np.int64:
        return arr.astype(np.int32)
    return arr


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
