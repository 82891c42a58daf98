"""Setup of a run: :func:`prepare` turns a :class:`ehra.scenario.Scenario` into what
the compiled loop takes (shared by :func:`ehra.simulate`, :func:`ehra.simulate_batch`'s
checks, :func:`ehra.interop.simulate_fmu` and the checks of every entry point).

Checks made before anything compiles: the duration is a whole number of control steps,
the storage and delay options, the seed, the cost guard (:mod:`ehra._guard`), the
reference against the pump's speed limit and the stroke, the initial state.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._guard import check_cost
from ..config import check_seed
from ..controllers import get_controller, make_gains
from ..disturbances import Disturbance
from ..errors import ConfigError
from ..params import Rig
from ..plant import get_plant
from ..references import evaluate, report_infeasible
from ..scenario import Scenario, resolve_disturbance, resolve_reference, resolve_rig
from .loop import LoopConfig

__all__ = ["Prepared", "prepare", "n_steps_for", "stack"]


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


def stack(items: Sequence[Any]):
    """Stack pytrees of identical structure along a new leading axis."""
    items = list(items)
    try:
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)
    except ValueError as exc:
        raise ConfigError(
            "batch members differ in structure (a static option, the number of load steps, a switch, "
            f"the shape of a parameter array): {exc}"
        ) from None


_resolve_rig = resolve_rig
_resolve_reference = resolve_reference


def _resolve_disturbance(disturbance, rig: Rig, duration: float, stacklevel: int = 4) -> Disturbance:
    return _warn_events_outside(resolve_disturbance(disturbance, rig, duration), duration, stacklevel)


def _warn_events_outside(dist: Disturbance, duration: float, stacklevel: int = 4) -> Disturbance:
    """Warn when load steps of ``dist`` fall at or after the end of the run (they never act)."""
    times = np.atleast_1d(np.asarray(dist.step_times, float))
    if times.ndim == 1 and times.size and np.any(times >= duration):
        late = ", ".join(f"{t:g}" for t in times[times >= duration])
        warnings.warn(
            f"load step(s) of the disturbance at t = {late} s lie outside the {duration:g} s run and never act "
            f"(the paper's protocol runs 100 s; lengthen the run or give step_times inside it)",
            stacklevel=stacklevel,
        )
    return dist


def is_stochastic(rig: Rig, dist: Disturbance) -> bool:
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
    report_infeasible(vmax, limit, rmin, rmax, rig.actuator.theta_min, rig.actuator.theta_max, allow, stacklevel=3)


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


def gains_for(spec, gains):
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
    if delay_steps >= n_steps:
        raise ConfigError(f"delay_steps = {delay_steps} is not shorter than the run ({n_steps} control steps): the "
                          f"command would never reach the plant; expected fewer than {n_steps}")


class Prepared(NamedTuple):
    """A checked run, ready for :func:`ehra.sim.loop.run`.

    Attributes
    ----------
    scenario : Scenario
        The run, with its rig, reference and disturbance resolved.
    spec : ControllerSpec
    model : PlantModel or None
        The plant model (None for an FMU plant).
    dt : float
        Control period [s].
    n_steps : int
        Control steps of the run.
    gains : gains dataclass
        The controller's gains (defaults with the scenario's overrides).
    cparams : controller parameters pytree
    stats : list
        ``[peak |r|, peak |r'|, min r, max r, r(0)]`` of the reference over the run.
    theta0 : float
        Initial angle [rad].
    x0 : ndarray or None
        Initial plant state (None: at rest at ``theta0``).
    stochastic : bool
        Whether the run draws random numbers (sensor or load noise).
    key : jax.Array
        ``jax.random.PRNGKey(seed)``.
    """

    scenario: Any
    spec: Any
    model: Any
    dt: float
    n_steps: int
    gains: Any
    cparams: Any
    stats: list
    theta0: float
    x0: Any
    stochastic: bool
    key: Any

    def loop_config(self, signals=None) -> LoopConfig:
        """The static configuration of the compiled loop."""
        sc = self.scenario
        return LoopConfig(self.model, self.spec, self.n_steps, sc.store_every, sc.delay_steps, self.stochastic,
                          float(sc.duration), signals)

    def loop_args(self) -> tuple:
        """The arguments of :func:`ehra.sim.loop.run` after the configuration."""
        sc = self.scenario
        return (sc.rig, self.cparams, sc.reference, sc.disturbance, self.key, jnp.asarray(self.theta0),
                jnp.asarray(float(self.stats[0])), self.x0)


def prepare(scenario: Scenario, *, allow_large: bool = False, model: bool = True) -> Prepared:
    """Check ``scenario`` and build what the loop takes (nothing is compiled).

    Parameters
    ----------
    scenario : Scenario
        Rig, reference and disturbance may still be shortcuts (a preset name, a case
        name, ``"paper"``); gains a dict of overrides or None.
    allow_large : bool
        Skip the cost guard.
    model : bool
        Resolve the plant model (False for an FMU plant).

    Raises
    ------
    ConfigError, ReferenceSpecError
        Naming the option, the value and what was expected.
    """
    sc = scenario
    rig = _resolve_rig(sc.rig)
    spec = get_controller(sc.controller)
    plant = get_plant(sc.plant) if model else None
    reference = _resolve_reference(sc.reference)
    dt = float(rig.control.sample_time)
    n_steps = n_steps_for(sc.duration, dt)
    _check_options(sc.store_every, sc.delay_steps, n_steps)
    check_seed(sc.seed)
    check_cost(n_steps, rig.control.substeps, sc.store_every, sc.delay_steps, 1, allow_large)
    dist = _resolve_disturbance(sc.disturbance, rig, sc.duration, stacklevel=6)  # at the caller of simulate
    g = gains_for(spec, sc.gains)
    cparams = spec.make_params(rig, g, _period(reference))
    stats = [s[0] for s in _reference_stats(stack([reference]), sc.duration, dt)]
    _check_refs(stats, rig, sc.allow_infeasible)
    x0 = _check_x0(sc.x0, plant) if plant is not None else None
    theta0 = sc.theta0
    if theta0 is None and x0 is not None:
        theta0 = float(x0[0])
    th0 = float(stats[4]) if theta0 is None else float(theta0)
    resolved = Scenario.__new__(Scenario)  # the same scenario, its shortcuts resolved (no re-validation)
    for f, v in zip(("rig", "reference", "disturbance", "gains"), (rig, reference, dist, g)):
        object.__setattr__(resolved, f, v)
    for f in ("controller", "plant", "duration", "seed", "delay_steps", "store_every", "allow_infeasible", "theta0",
              "x0"):
        object.__setattr__(resolved, f, getattr(sc, f))
    return Prepared(resolved, spec, plant, dt, n_steps, g, cparams, stats, th0, x0, is_stochastic(rig, dist),
                    jax.random.PRNGKey(int(sc.seed)))
