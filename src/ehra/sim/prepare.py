"""Setup of a run: :func:`prepare` turns a :class:`ehra.scenario.Scenario` into what
the compiled loop takes (shared by :func:`ehra.simulate`, :func:`ehra.simulate_batch`'s
checks, :func:`ehra.interop.simulate_fmu` and the checks of every entry point), and
:func:`prepare_batch` does the same for a batch (:class:`ScenarioBatch` or a list of
scenarios: :func:`ehra.simulate_batch`, the gradient of :mod:`ehra.tune.gradient`), in
arrays: each distinct input once, one array per stacked leaf, a rig family as one rig
whose varying fields are arrays.

Checks made before anything compiles: the duration is a whole number of control steps,
the storage and delay options, the seed, the cost guard (:mod:`ehra._guard`), the
reference against the pump's speed limit and the stroke, the initial state.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import sys
import warnings
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._guard import check_cost
from ..config import check_seed
from ..controllers import get_controller, make_gains
from ..controllers.ilc import Memory
from ..disturbances import Disturbance
from ..errors import ConfigError
from ..params import Rig
from ..plant import get_plant
from ..references import evaluate, report_infeasible, same_structure, switched
from ..scenario import Scenario, resolve_disturbance, resolve_reference, resolve_rig
from .loop import SIGNALS, LoopConfig, varying_leaves

__all__ = ["Prepared", "prepare", "PreparedBatch", "prepare_batch", "ScenarioBatch", "n_steps_for", "stack"]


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
    """Stack pytrees of identical structure along a new leading axis (one array per leaf)."""
    items = list(items)
    flat = [jax.tree.flatten(x) for x in items]
    treedef = flat[0][1] if flat else None
    if any(td != treedef for _, td in flat):
        try:  # JAX's message names the first difference
            jax.tree.map(lambda *xs: None, *items)
            detail = "different pytree structures"
        except ValueError as exc:
            detail = str(exc)
        raise ConfigError(
            "batch members differ in structure (a static option, the number of load steps, a switch, "
            f"the shape of a parameter array): {detail}"
        ) from None
    if not flat:
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)
    try:
        return jax.tree.unflatten(treedef, [_stack_leaf(col) for col in zip(*(leaves for leaves, _ in flat))])
    except ValueError as exc:
        raise ConfigError(
            "batch members differ in structure (a static option, the number of load steps, a switch, "
            f"the shape of a parameter array): {exc}"
        ) from None


def _stack_leaf(column) -> np.ndarray:
    if all(type(x) in (float, int, bool) for x in column):  # numbers: one conversion of the column
        return np.array(column)
    return np.stack([np.asarray(x) for x in column])


_resolve_rig = resolve_rig
_resolve_reference = resolve_reference


def _resolve_disturbance(disturbance, rig: Rig, duration: float, stacklevel: int | None = 4) -> Disturbance:
    return _warn_events_outside(resolve_disturbance(disturbance, rig, duration), duration, stacklevel)


def _outside_ehra() -> int:
    """The ``stacklevel`` of :func:`warnings.warn`, called here, that names the first
    frame outside the ehra package (the user's call)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    level, frame = 1, sys._getframe(1)
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(root):
        level, frame = level + 1, frame.f_back
    return level


def _warn_events_outside(dist: Disturbance, duration: float, stacklevel: int | None = 4) -> Disturbance:
    """Warn when load steps of ``dist`` fall at or after the end of the run (they never act).
    ``stacklevel`` None: the first frame outside ehra."""
    times = np.atleast_1d(np.asarray(dist.step_times, float))
    if times.ndim == 1 and times.size and np.any(times >= duration):
        late = ", ".join(f"{t:g}" for t in times[times >= duration])
        warnings.warn(
            f"load step(s) of the disturbance at t = {late} s lie outside the {duration:g} s run and never act "
            f"(the paper's protocol runs 100 s; lengthen the run or give step_times inside it)",
            stacklevel=_outside_ehra() if stacklevel is None else stacklevel,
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


# ---------------------------------------------------------------------------
# The batch: prepare_batch
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScenarioBatch:
    """A batch of scenarios in arrays: the fields of :class:`ehra.scenario.Scenario`,
    each one value shared by every member or one value per member, without a Python
    object per member where members share their structure.

    Parameters
    ----------
    rig : Rig, str, list or None
        One rig or preset name (shared), a list of one per member, or **one rig whose
        fields are arrays of shape ``(size,)`` where members differ** (a rig family
        in arrays: ``dataclasses.replace(rig, load=dataclasses.replace(rig.load,
        torque=np.array([...])))``; its checks run once, on the arrays). Every other
        field of such a rig stays a number shared by the members.
    reference, disturbance, gains : one value or a list of ``size``
        As in :class:`~ehra.scenario.Scenario` (shortcuts allowed).
    seed : sequence of int or None
        One seed per member (default ``0, 1, ..., size - 1``).
    theta0 : float, sequence of float or None
        Initial angles [rad] (default: the reference at t = 0, or ``x0[..., 0]``).
    x0 : array_like or None
        One initial plant state ``(n_x,)`` for every member or one per member
        ``(size, n_x)``.
    controller, plant, duration, delay_steps, store_every, allow_infeasible
        Run-wide options, as in :class:`~ehra.scenario.Scenario`.
    size : int, optional
        The batch size when no field is given per member (default 1). Otherwise it
        is the length of the first of ``seed``, ``rig``, ``reference``,
        ``disturbance``, ``gains``, ``theta0`` given per member.
    """

    rig: Any = None
    reference: Any = None
    disturbance: Any = None
    gains: Any = None
    seed: Any = None
    theta0: Any = None
    x0: Any = None
    controller: Any = "pid"
    plant: str = "hifi"
    duration: float = 10.0
    delay_steps: int = 0
    store_every: int = 1
    allow_infeasible: bool = False
    size: int | None = None

    def __post_init__(self):
        n = None
        for name in ("seed", "rig", "reference", "disturbance", "gains", "theta0"):
            value = getattr(self, name)
            if isinstance(value, (list, tuple, np.ndarray)):
                n = len(value)
                break
            if name == "rig" and isinstance(value, Rig):
                lengths = {np.shape(leaf)[0] for leaf in jax.tree.leaves(value) if np.ndim(leaf)}
                if lengths:
                    n = max(lengths)  # a wrong length is named by prepare_batch
                    break
        if n is None:
            n = 1 if self.size is None else self.size
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ConfigError(f"batch size = {n!r}: expected a positive integer")
        object.__setattr__(self, "size", int(n))

    @classmethod
    def of(cls, scenarios: Sequence[Scenario]) -> "ScenarioBatch":
        """The batch of ``scenarios`` (their run-wide options must agree)."""
        scenarios = list(scenarios)
        if not scenarios or not all(isinstance(s, Scenario) for s in scenarios):
            raise ConfigError(f"scenarios = {scenarios!r}: expected a non-empty sequence of Scenario")
        run_wide = {}
        for f in ("controller", "plant", "duration", "delay_steps", "store_every", "allow_infeasible"):
            values = [getattr(s, f) for s in scenarios]
            if any(v != values[0] for v in values):
                raise ConfigError(f"scenarios differ in {f} ({sorted({repr(v) for v in values})}): expected one "
                                  f"{f} per batch")
            run_wide[f] = values[0]

        def each(f):
            values = [getattr(s, f) for s in scenarios]
            if all(v is None for v in values):
                return None
            if any(v is None for v in values):
                raise ConfigError(f"scenarios give {f} for some members only: expected it for all or none")
            return values

        x0 = each("x0")
        return cls(rig=[s.rig for s in scenarios], reference=[s.reference for s in scenarios],
                   disturbance=[s.disturbance for s in scenarios], gains=[s.gains for s in scenarios],
                   seed=[s.seed for s in scenarios], theta0=each("theta0"),
                   x0=None if x0 is None else np.stack([np.asarray(v, float) for v in x0]), **run_wide)


class PreparedBatch(NamedTuple):
    """A checked batch, ready for :func:`ehra.sim.loop.run_batch`.

    Every leaf of ``rig``, ``cparams``, ``reference``, ``disturbance``, ``keys``,
    ``theta0``, ``ref_peak`` and ``x0`` carries the leading batch axis (a shared value
    as a read-only broadcast view); ``batched`` flags the leaves that differ between
    members (:func:`ehra.sim.loop.varying_leaves`).

    Attributes
    ----------
    spec, model, dt, n_steps, stochastic
        As :class:`Prepared`.
    size : int
    seeds : list of int
    rig, cparams, reference, disturbance, keys, theta0, ref_peak, x0
        The loop's arguments, batched.
    batched : tuple of bool
    first : dict
        Member 0's resolved ``rig``, ``gains``, ``reference``, ``disturbance`` and
        ``design_rig`` (the metadata of the result).
    options : ScenarioBatch
        The batch's run-wide options.
    signals : tuple of str or None
    """

    spec: Any
    model: Any
    dt: float
    n_steps: int
    stochastic: bool
    size: int
    seeds: list
    rig: Any
    cparams: Any
    reference: Any
    disturbance: Any
    keys: Any
    theta0: Any
    ref_peak: Any
    x0: Any
    batched: tuple
    first: dict
    options: Any
    signals: Any

    def loop_config(self) -> LoopConfig:
        """The static configuration of the compiled loop."""
        o = self.options
        return LoopConfig(self.model, self.spec, self.n_steps, o.store_every, o.delay_steps, self.stochastic,
                          float(o.duration), self.signals)

    def loop_args(self) -> tuple:
        """The arguments of :func:`ehra.sim.loop.run_batch` after the configuration."""
        return (self.rig, self.cparams, self.reference, self.disturbance, self.keys, self.theta0, self.ref_peak,
                self.x0)


class _Members:
    """One member-wise input: its distinct values, each member's index into them and
    (for parameter pytrees) their stack over the members, every leaf ``(size, ...)``.
    ``array``: the input was one pytree of arrays (a rig family), ``stacked`` is then
    the input and a member is read from it."""

    __slots__ = ("values", "index", "stacked", "array", "_built")

    def __init__(self, values, index, stacked=None, array: bool = False):
        self.values, self.index, self.stacked, self.array = values, index, stacked, array
        self._built: dict = {}  # the members of a family read so far (each one validated object)

    def member(self, i: int):
        if not self.array:
            return self.values[int(self.index[i])]
        if i not in self._built:
            self._built[i] = _member(self.stacked, i)
        return self._built[i]


def _distinct(value, size: int, name: str, resolve, key=None) -> _Members:
    """``value`` (one, or a list of ``size``) as its distinct objects, each resolved once:
    ``resolve(v, i)`` of the first member ``i`` with ``key(v, i)`` (default: the object)."""
    if not isinstance(value, (list, tuple)):
        return _Members([resolve(value, 0)], np.zeros(size, np.intp))
    if len(value) != size:
        raise ConfigError(f"{name} has {len(value)} entries: expected {size} (the batch size)")
    seen: dict = {}
    values = []
    index = np.empty(size, np.intp)
    for i, v in enumerate(value):
        k = id(v) if key is None else key(v, i)
        j = seen.get(k)
        if j is None:
            j = seen[k] = len(values)
            values.append(resolve(v, i))
        index[i] = j
    return _Members(values, index)


def _take(tree, index):
    return jax.tree.map(lambda a: np.take(a, index, axis=0), tree)


def _spread(stacked, index: np.ndarray, size: int):
    """A stack of distinct values spread over the members (one value: broadcast views)."""
    leaves = jax.tree.leaves(stacked)
    n = len(leaves[0]) if leaves else 0
    if n == 1:
        return jax.tree.map(lambda a: np.broadcast_to(a[0], (size,) + a.shape[1:]), stacked)
    if n == size and np.array_equal(index, np.arange(size)):
        return stacked
    return _take(stacked, index)


def _is_array_rig(rig) -> bool:
    return isinstance(rig, Rig) and any(np.ndim(leaf) for leaf in jax.tree.leaves(rig))


def _batched_rig(rig, size: int) -> Rig:
    """A rig whose fields are numbers or arrays of ``(size,)`` as a rig of ``(size,)`` arrays."""
    out = []
    for path, leaf in jax.tree.flatten_with_path(rig)[0]:
        arr = np.asarray(leaf)
        if arr.shape not in ((), (size,)):
            raise ConfigError(f"rig field {jax.tree_util.keystr(path).lstrip('.')} has shape {arr.shape}: expected a "
                              f"number or an array of shape ({size},) (one value per batch member)")
        out.append(np.broadcast_to(arr, (size,)))
    return jax.tree.unflatten(jax.tree.structure(rig), out)


def _member(tree, i: int):
    """Member ``i`` of a batched pytree (Python numbers where the leaves are 1-d)."""
    return jax.tree.map(lambda a: a[i].item() if np.ndim(a) == 1 else np.asarray(a[i]), tree)


def _rig_members(value, size: int, name: str) -> _Members:
    """Rigs: one, a list (each distinct object resolved once) or one rig of arrays."""
    if _is_array_rig(value):
        return _Members([value], np.zeros(size, np.intp), _batched_rig(value, size), array=True)
    m = _distinct(value, size, name, lambda r, i: _resolve_rig(r))
    for j, r in enumerate(m.values):
        if _is_array_rig(r):
            raise ConfigError(f"{name}[{int(np.argmax(m.index == j))}] has fields that are arrays: expected a list of "
                              "rigs of numbers, or one rig whose fields are arrays of the batch size")
    m.stacked = _spread(stack(m.values), m.index, size)
    return m


def _on_array_rig(fn, members: _Members, size: int):
    """``fn`` of a rig family (``members.array``) as one call on its rig of arrays when
    ``fn`` is elementwise in the rig's fields, every output leaf ``(size, ...)``: its
    value agrees with ``fn`` of the first and of the last member (to 1e-12); else None."""
    try:
        leaves, treedef = jax.tree.flatten(fn(members.values[0]))
        out = None
        for i in sorted({0, size - 1}):
            one, td = jax.tree.flatten(fn(members.member(i)))
            if td != treedef:
                return None
            if out is None:  # shared leaves (the shape of one member's) get the batch axis
                out = []
                for a, s in zip(leaves, one):
                    a = np.asarray(a)
                    if a.shape == np.shape(s):
                        a = np.broadcast_to(a, (size,) + a.shape)
                    elif a.shape != (size,) + np.shape(s):
                        return None
                    out.append(a)
            if not all(np.allclose(a[i], s, rtol=1e-12, atol=0.0, equal_nan=True) for a, s in zip(out, one)):
                return None
    except Exception:  # noqa: BLE001 - not elementwise (a float() of a field, a design on the host): per member
        return None
    return jax.tree.unflatten(treedef, out)


def _named(disturbance) -> bool:
    return disturbance is None or isinstance(disturbance, str)


def _disturbance_members(value, rigs: _Members, size: int, duration: float) -> _Members:
    """Disturbances; a named one is built on each distinct rig (on a rig family's arrays
    when that is elementwise, else on each member)."""
    def resolve(d, r):
        return _resolve_disturbance(d, r, duration, stacklevel=None)

    if isinstance(value, (list, tuple)) and any(_named(d) for d in value):
        m = _distinct(value, size, "disturbances", lambda d, i: resolve(d, rigs.member(i)),
                      key=lambda d, i: (id(d), (i if rigs.array else int(rigs.index[i])) if _named(d) else None))
    elif not _named(value):
        m = _distinct(value, size, "disturbances", lambda d, i: resolve(d, None))
    elif rigs.array:
        one = _on_array_rig(lambda r: resolve(value, r), rigs, size)
        if one is not None:
            return _Members([None], np.zeros(size, np.intp), one, array=True)
        m = _Members([resolve(value, rigs.member(i)) for i in range(size)], np.arange(size))
    else:
        m = _Members([resolve(value, r) for r in rigs.values], rigs.index)
    m.stacked = _spread(stack(m.values), m.index, size)
    return m


def _controller_params(spec, design: _Members, gains: _Members, periods: tuple, memory, size: int):
    """The controller parameters of every member, stacked: one ``make_params`` per
    distinct (design rig, gains, period) (the learning controllers' kernels are computed
    on the host and a Monte Carlo shares them); on a rig family's arrays in one call when
    ``make_params`` is elementwise in the rig's fields."""
    mem_kw = {} if memory is None else {"memory": memory}
    period_ids = {p: k for k, p in enumerate(dict.fromkeys(periods))}
    if design.array and len(period_ids) == 1 and len(gains.values) == 1:
        g = gains.values[0]
        out = _on_array_rig(lambda r: spec.make_params(r, g, periods[0], **mem_kw), design, size)
        if out is not None:
            return out
    design_index = np.arange(size) if design.array else design.index  # a family not elementwise: per member
    key = np.stack([design_index, gains.index, np.fromiter((period_ids[p] for p in periods), np.intp, size)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    made = [spec.make_params(design.member(i), gains.member(i), periods[i], **mem_kw) for i in first]
    return _spread(stack(made), np.asarray(inverse).reshape(-1), size)


def _memory_for(spec, periods: tuple, dt: float):
    """The learning memory (:class:`ehra.controllers.ilc.Memory`: the longest period's
    length in samples, every member's period) of a batch whose members have different
    reference periods (the period itself is then data), or ``None`` when every member
    has the same period or the controller does not learn."""
    distinct = set(periods)
    if len(distinct) <= 1 or not spec.learns:
        return None
    try:
        sig = inspect.signature(spec.make_params).parameters
    except (TypeError, ValueError):  # pragma: no cover - a builtin without a signature
        sig = {}
    if "memory" not in sig and not any(p.kind is p.VAR_KEYWORD for p in sig.values()):
        shown = sorted(distinct, key=lambda p: (p is None, p or 0.0))
        raise ConfigError(
            f"batch members of controller {spec.name!r} have different reference periods {shown} s, but its "
            "make_params(rig, gains, period) takes no memory keyword (the learning memory length in samples): "
            "expected one period per batch, or make_params(rig, gains, period, memory=None)"
        )
    return Memory(max(int(round(p / dt)) for p in distinct if p is not None), tuple(periods))


def _check_signals(signals, spec):
    """``signals`` as the tuple of ``LoopConfig.signals`` (``None``: all)."""
    if signals is None:
        return None
    if isinstance(signals, str):
        raise ConfigError(f"signals = {signals!r}: expected a sequence of signal names, not one string")
    names = tuple(dict.fromkeys(str(s) for s in signals))
    for name in names:
        if name not in SIGNALS and not name.startswith("ctrl_"):
            raise ConfigError(f"unknown signal {name!r}: expected one of {list(SIGNALS)} or ctrl_<diagnostic>")
    return names


def _check_seeds(seeds, size: int) -> list:
    if seeds is None:
        return list(range(size))
    if isinstance(seeds, np.ndarray) and seeds.dtype.kind in "iu" and seeds.ndim == 1:
        bad = (seeds < 0) | (seeds.astype(np.float64) >= 2.0**63)
        if not np.any(bad):
            seeds = seeds.tolist()
    seeds = [check_seed(s, f"seeds[{i}]") for i, s in enumerate(seeds)]
    if len(seeds) != size:
        raise ConfigError(f"seeds has {len(seeds)} entries: expected {size} (the batch size)")
    return seeds


def _initial_states(x0s, size: int, model):
    """``x0s`` (one state or one per member) as a ``(size, n_x)`` array, or None."""
    if x0s is None:
        return None
    if np.ndim(x0s) == 1:  # one state for every member
        return np.broadcast_to(_check_x0(x0s, model), (size, len(model.state_names)))
    arr = np.asarray(x0s, float) if np.ndim(x0s) == 2 else None
    if arr is not None and arr.shape == (size, len(model.state_names)) and np.all(np.isfinite(arr)):
        return arr
    # the member-wise checks name the wrong entry
    members = list(x0s)
    if len(members) != size:
        raise ConfigError(f"x0s has {len(members)} entries: expected {size} (the batch size)")
    return np.stack([_check_x0(x, model) for x in members])


_keys = jax.jit(jax.vmap(jax.random.PRNGKey))  # compiled once per batch size (not traced per call)


def prepare_batch(batch, *, design_rigs=None, signals=None, allow_large: bool = False) -> PreparedBatch:
    """Check a batch of scenarios and build what :func:`ehra.sim.loop.run_batch` takes
    (nothing is compiled): the batch's one set-up, used by :func:`ehra.simulate_batch`.

    The set-up is done in arrays: each distinct input object is resolved (and designed
    for) once, the members' parameters are stacked with one array operation per leaf,
    a rig whose fields are arrays (:class:`ScenarioBatch`) is checked and used as it
    is, and the reference is checked once when every member has the same reference.

    Parameters
    ----------
    batch : ScenarioBatch or sequence of Scenario
    design_rigs : one rig or a list, optional
        The rigs the controllers are designed on (default: the members' rigs); one rig
        of arrays as in :class:`ScenarioBatch` too.
    signals : sequence of str, optional
        The signals to store (None: all; ``()``: none).
    allow_large : bool
        Skip the cost guard.

    Raises
    ------
    ConfigError, ReferenceSpecError
        Naming the option, the value and what was expected.
    """
    b = batch if isinstance(batch, ScenarioBatch) else ScenarioBatch.of(batch)
    size, duration = b.size, b.duration
    spec = get_controller(b.controller)
    model = get_plant(b.plant)
    seeds = _check_seeds(b.seed, size)
    rigs = _rig_members(b.rig, size, "rigs")
    refs = _distinct(b.reference, size, "references", lambda r, i: _resolve_reference(r))
    dts = np.unique(np.asarray(rigs.stacked.control.sample_time, float))
    if len(dts) != 1:
        raise ConfigError(f"batch members have different sample times {dts.tolist()}: expected one")
    dt = float(dts[0])
    n_steps = n_steps_for(duration, dt)
    _check_options(b.store_every, b.delay_steps, n_steps)
    # nothing stored per step when only scores are asked for (signals=())
    stored_every = n_steps if signals is not None and len(signals) == 0 else b.store_every
    check_cost(n_steps, rigs.stacked.control.substeps, stored_every, b.delay_steps, size, allow_large)
    dists = _disturbance_members(b.disturbance, rigs, size, duration)
    gains = _distinct(b.gains, size, "gains", lambda g, i: gains_for(spec, g))
    design = rigs if design_rigs is None else _rig_members(design_rigs, size, "design_rigs")
    ref_periods = [_period(r) for r in refs.values]
    periods = tuple(ref_periods[j] for j in refs.index)
    cparams = _controller_params(spec, design, gains, periods, _memory_for(spec, periods, dt), size)
    # references of different kinds: one Switched structure, the kind as data
    ref_d = stack(refs.values if same_structure(refs.values) else switched(refs.values))
    if len(refs.values) == 1 or not any(varying_leaves(ref_d)):  # one reference: checked once
        stats = [np.broadcast_to(s[:1], (size,)) for s in _reference_stats(_take(ref_d, [0]), duration, dt)]
    else:
        stats = [np.take(s, refs.index) for s in _reference_stats(ref_d, duration, dt)]
    _check_refs(stats, rigs.stacked, b.allow_infeasible)
    x0_b = _initial_states(b.x0, size, model)
    theta0s = x0_b[:, 0] if b.theta0 is None and x0_b is not None else b.theta0
    if theta0s is None:
        th0 = np.asarray(stats[4], float)
    elif isinstance(theta0s, (list, tuple, np.ndarray)):
        if len(theta0s) != size:
            raise ConfigError(f"theta0s has {len(theta0s)} entries: expected {size} (the batch size)")
        th0 = np.asarray(theta0s, float)
    else:
        th0 = np.broadcast_to(np.asarray(theta0s, float), (size,))
    keys = np.asarray(_keys(np.asarray(seeds, dtype=np.int64)))
    args = (rigs.stacked, cparams, _spread(ref_d, refs.index, size), dists.stacked, keys, th0,
            np.asarray(stats[0], float), x0_b)
    batched = list(varying_leaves(args))
    if not any(batched):  # nothing varies: map the keys, so that the batch axis exists
        batched[len(jax.tree.leaves(args[:4]))] = True
    first = {"rig": rigs.member(0), "gains": gains.member(0), "reference": refs.member(0),
             "disturbance": dists.member(0), "design_rig": design.member(0)}
    return PreparedBatch(spec, model, dt, n_steps, is_stochastic(rigs.stacked, dists.stacked), size, seeds, *args,
                         tuple(batched), first, b, _check_signals(signals, spec))
