"""Optional gradient refinement of tuned gains through the simulator (``jax.grad`` + optax).

Starting from the CMA-ES result, Adam (optax) descends the mean training RMSE with
respect to the normalised coordinates ``z`` of the tuned gains, the gradient taken by
reverse-mode automatic differentiation through the whole closed loop (plant, sensors,
controller, scores). The refined gains are kept only if they pass the same constraints
and score lower than the start point (:func:`ehra.tune.objective.evaluate_population`).

The encoder quantises the measured angle (``round``), whose derivative is zero: through
it, reverse-mode differentiation cuts the feedback path and returns the gradient of a
different (open-loop) function; on ``ehra-rig-v1`` PID's gradient then has the wrong
sign in ``ki`` (measured against central differences, docs/tuning.md). The gradient is
therefore taken on a **surrogate**: the same rig with ``sensors.quantise = False`` (a
straight-through quantiser; there automatic and finite-difference gradients agree to
four digits), and every refined candidate is re-scored on the true rig.

Not every controller is differentiable in its gains: a ``make_params`` that turns a gain
into a Python number (a static size, a sample count) cannot be traced; :func:`refine`
then returns ``supported = False`` and the reason. Refinement steps are not counted in
the tuning budget (each costs about three closed-loop evaluations of the training set);
docs/tuning.md reports when they helped.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers import get_controller
from ..sim import ScenarioBatch, prepare_batch
from ..sim.loop import outcome
from .objective import evaluate_population
from .space import decode, encode

__all__ = ["refine", "RefineResult", "loss_and_grad", "surrogate_rig"]


class RefineResult(NamedTuple):
    """Outcome of :func:`refine`.

    Attributes
    ----------
    supported : bool
        Whether the loss could be differentiated.
    message : str
    gains : gains dataclass
        Refined gains if accepted, else the start gains.
    accepted : bool
    start_objective, final_objective : float
        Mean training RMSE [rad] before and after (the latter re-scored with constraints).
    history : pandas.DataFrame
        Per step: surrogate loss, gradient norm, z.
    wall_s : float
    """

    supported: bool
    message: str
    gains: object
    accepted: bool
    start_objective: float
    final_objective: float
    history: object
    wall_s: float

    def summary(self) -> dict:
        return {
            "supported": self.supported,
            "message": self.message,
            "accepted": self.accepted,
            "start_objective_rad": self.start_objective,
            "final_objective_rad": self.final_objective,
            "steps": int(len(self.history)),
            "wall_s": self.wall_s,
        }


def _unit_to_value(f, z):
    z = jnp.clip(z, 0.0, 1.0)
    if f.scale == "log":
        return f.lo * (f.hi / f.lo) ** z
    return f.lo + z * (f.hi - f.lo)


def _tree_stack(items):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


def surrogate_rig(rig):
    """``rig`` with the encoder quantisation off (the differentiable surrogate)."""
    return dataclasses.replace(rig, sensors=dataclasses.replace(rig.sensors, quantise=False))


def loss_and_grad(controller, rig, fields, base_gains, scenarios, *, plant="hifi", duration=5.0):
    """``f(z) -> (loss, grad)``: mean training RMSE [rad] and its gradient w.r.t. ``z`` (d,).

    Built on the same single run as :func:`ehra.sim.simulate` (``ehra.sim.loop.outcome``, vmapped)
    on ``rig`` as given (pass :func:`surrogate_rig` for a gradient through the feedback),
    set up and checked by the batch's one set-up (:func:`ehra.sim.prepare_batch`: the
    duration, the cost guard, the references against the pump and the stroke).
    Raises a JAX tracer error where ``make_params`` needs concrete gains.
    """
    spec = get_controller(controller)
    prep = prepare_batch(ScenarioBatch(
        rig=rig, reference=[s.reference for s in scenarios], disturbance=[s.disturbance for s in scenarios],
        gains=base_gains, seed=[s.seed for s in scenarios], controller=spec, plant=plant, duration=duration,
    ), signals=())
    cfg = prep.loop_config()._replace(batch=True)
    periods = [None if getattr(s.reference, "period", None) is None else float(s.reference.period) for s in scenarios]

    def loss(z):
        values = {}
        for i, f in enumerate(fields):  # in order: a fraction field follows its parent
            v = _unit_to_value(f, z[i])
            values[f.name] = v * (values[f.of] if f.of in values else getattr(base_gains, f.of)) if f.of else v
        g = dataclasses.replace(base_gains, **values)
        cp = _tree_stack([spec.make_params(rig, g, p) for p in periods])
        out = jax.vmap(lambda *a: outcome(cfg, *a))(
            prep.rig, cp, prep.reference, prep.disturbance, prep.keys, jnp.asarray(prep.theta0),
            jnp.asarray(prep.ref_peak)
        )
        return jnp.mean(out["metrics"]["rmse_rad"])

    return jax.jit(jax.value_and_grad(loss))


def refine(controller, rig, settings, fields, start_gains, *, steps: int = 20, learning_rate: float = 0.02) -> RefineResult:
    """Refine ``start_gains`` by ``steps`` Adam steps on the training objective.

    Parameters
    ----------
    controller : str or ControllerSpec
    rig : Rig
    settings : TuneSettings
        The tuning's settings (training scenarios, plant, constraints).
    fields : list of TunableField
    start_gains : gains dataclass
    steps : int
    learning_rate : float
        Adam step size in normalised coordinates.
    """
    import optax
    import pandas as pd

    t0 = time.perf_counter()
    spec = get_controller(controller)
    scen = settings.training_set(rig)
    z = jnp.asarray(encode(fields, start_gains))
    common = dict(base_gains=start_gains, plant=settings.plant, duration=settings.train_duration,
                  constraints=settings.constraints)
    start_ev = evaluate_population(spec, [decode(fields, np.asarray(z), start_gains)] * settings.popsize, scen, rig, **common)
    start_obj = float(start_ev.objective[0])
    try:
        f = loss_and_grad(spec, surrogate_rig(rig), fields, start_gains, scen, plant=settings.plant,
                          duration=settings.train_duration)
        f(z)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError,
            jax.errors.TracerIntegerConversionError, jax.errors.TracerBoolConversionError) as exc:
        msg = f"{spec.name}: the loss is not differentiable in its gains here ({type(exc).__name__}: make_params needs concrete values)"
        return RefineResult(False, msg, start_gains, False, start_obj, start_obj, pd.DataFrame(), time.perf_counter() - t0)
    opt = optax.adam(learning_rate)
    state = opt.init(z)
    rows = []
    best_z, best_loss = z, np.inf
    for k in range(steps):
        val, grad = f(z)
        val, gnorm = float(val), float(jnp.linalg.norm(grad))
        rows.append({"step": k, "loss": val, "grad_norm": gnorm,
                     **{f"z_{fl.name}": float(z[i]) for i, fl in enumerate(fields)}})
        if np.isfinite(val) and val < best_loss:
            best_z, best_loss = z, val
        if not np.all(np.isfinite(np.asarray(grad))):
            break
        upd, state = opt.update(grad, state, z)
        z = jnp.clip(optax.apply_updates(z, upd), 0.0, 1.0)
    values = decode(fields, np.asarray(best_z), start_gains)
    ev = evaluate_population(spec, [values] * settings.popsize, scen, rig, **common)
    final = float(ev.objective[0])
    accepted = bool(ev.feasible[0]) and final < start_obj
    gains = dataclasses.replace(start_gains, **values) if accepted else start_gains
    msg = "refined" if accepted else ("no improvement" if ev.feasible[0] else f"rejected: {ev.reason[0]}")
    return RefineResult(True, msg, gains, accepted, start_obj, final, pd.DataFrame(rows), time.perf_counter() - t0)
