"""Sampled-data closed loop: one pure single run, mapped for batches.

At every control step ``k`` (``t_k = k dt``):

1. the reference ``r, r', r'', r'''`` and the exogenous inputs (load torque, leakage
   factor) are evaluated at ``t_k``;
2. the sensors measure the plant state ``x(t_k)``;
3. the controller computes ``u_k`` from the measurement and the reference;
4. the signals at ``t_k`` are recorded and the scores updated;
5. the plant is integrated from ``t_k`` to ``t_{k+1}`` with ``u_{k-d}`` held (``d`` =
   ``delay_steps``, default 0), the load torque and leakage factor held too.

The loop is a ``jax.lax.scan`` over control steps (nested in blocks of ``store_every``
steps so that only every ``store_every``-th sample is stored, while the scores see
every sample; ``LoopConfig.signals`` names the stored signals, ``()`` stores none, so
that a scores-only run keeps nothing per step and its memory does not grow with the
horizon).

Segments. A run is a chain of compiled *segments* of a fixed number of control
steps: ``_init`` builds the loop state, ``_advance`` runs one segment (carry in,
carry out, the step index ``k0`` of its first step as data) and ``_finish`` turns a
carry into scores and the final state (each segment returns them; a run of one
segment is one compiled program, init included). The Python
driver (:func:`run`, :func:`run_batch`) waits for each segment before it starts the
next, so ``KeyboardInterrupt`` (Ctrl-C) stops a long run within one segment (at most
about a second of wall time by default, :func:`segment_steps_for`). Every step does the
same operations whatever the segmentation, so the result does not depend on it
(tested: bitwise identical).

Batches. :func:`run_batch` is ``jax.vmap`` of the same single run. Only the leaves of
the arguments that differ between members are mapped (``batched``: one flag per leaf
of the flattened arguments, as :func:`varying_leaves` finds them); the shared ones
(the rig parameters a study does not vary, the sample time, the reference, ...) stay
unbatched scalars in the compiled program, so that the cost per scenario-step is the
arithmetic of what varies.

Both are compiled once per static configuration (plant, controller, number of steps,
segment length, storage, delay, randomness, the pytree structure of the arguments and
which leaves are batched).

Randomness: one key per scenario (``jax.random.PRNGKey(seed)``); the normals of step
``k`` are drawn from ``fold_in(key, k)``, so a scenario's noise does not depend on the
batch it runs in.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics as met
from . import step as S

__all__ = [
    "run",
    "run_batch",
    "outcome",
    "LoopConfig",
    "LoopState",
    "SIGNALS",
    "segment_steps_for",
    "varying_leaves",
]

#: Signals every run can store (``ctrl_<name>`` diagnostics of the controller come on top).
SIGNALS = (
    "t", "ref", "ref_d", "theta", "omega", "p1", "p2", "motor_speed", "u", "load_torque",
    "leakage_factor", "meas_theta", "meas_omega", "meas_p1", "meas_p2",
)

#: Scenario-steps per segment aimed at by :func:`segment_steps_for`: about 0.9 s on one
#: core of the reference machine for IBSOC on the full-effect plant (~4.5 us per
#: scenario-step), 0.04 s for P0 (~0.2 us); a single 100-s run is one segment.
SEGMENT_WORK = 200_000


class LoopConfig(NamedTuple):
    """Static configuration of a compiled loop (hashable).

    ``signals``: names of the stored signals (``None``: all of :data:`SIGNALS` and the
    controller's diagnostics; ``()``: none, scores and final state only).
    ``batch``: set by :func:`run_batch` (the integrator then carries the state as
    separate components, faster when vmapped; the same values).
    """

    plant: object
    controller: object
    n_steps: int
    store_every: int = 1
    delay_steps: int = 0
    stochastic: bool = True
    duration: float = 0.0
    signals: tuple | None = None
    batch: bool = False


class _Args(NamedTuple):
    rig: object
    cparams: object
    reference: object
    disturbance: object
    key: object
    theta0: object
    ref_peak: object
    x0: object


class LoopState(NamedTuple):
    """The carry of the scan: the state of one run between two control steps.

    In a batch the plant state ``x`` is carried as a tuple of its components
    (contiguous ``(batch,)`` vectors, no ``(batch, n_x)`` columns); a single run keeps
    the array.
    """

    x: object  # plant state (n_x,) or tuple of n_x components
    ctrl: object  # controller state
    sensor: object  # SensorState
    noise: jax.Array  # band-limited load-noise filter state [N m]
    ubuf: jax.Array  # transport-delay queue of commands (max(delay_steps, 1),) [rad/s]
    u_prev: jax.Array  # command of the previous step [rad/s]
    u_held: jax.Array  # command applied over the last interval [rad/s]
    scores: object  # streaming scores (ehra.metrics.init)
    bad_k: jax.Array  # first step with a non-finite state (-1: none)
    health: object  # streaming health figures (ehra.metrics.health_init)


def _init(cfg: LoopConfig, a: _Args) -> LoopState:
    plant, ctrl, rig = cfg.plant, cfg.controller, a.rig
    ini = S.initial(plant, rig, a.disturbance, a.key, a.theta0, a.x0, cfg.stochastic)
    x0 = ini.x
    ubuf0 = S.delay_buffer(cfg.delay_steps)
    z = jnp.asarray(0.0)
    xs0 = tuple(x0[i] for i in range(x0.shape[0])) if cfg.batch else x0
    state = LoopState(xs0, ctrl.init(a.cparams), ini.sensor, ini.noise, ubuf0, z, z, met.init(), jnp.asarray(-1),
                      met.health_init())
    # every leaf strongly typed, as a segment returns them: with the weak types of the
    # literals above the first segment after `_init_batch` was a second compiled program
    return jax.tree.map(_strong, state)


def _strong(v):
    """``v`` with its dtype made explicit (no weak type; the same value)."""
    v = jnp.asarray(v)
    return jnp.asarray(v, dtype=v.dtype)


def _wanted(cfg: LoopConfig, name: str) -> bool:
    return cfg.signals is None or name in cfg.signals


def _step(cfg: LoopConfig, a: _Args, carry: LoopState, k):
    plant, ctrl, rig = cfg.plant, cfg.controller, a.rig
    dt = rig.control.sample_time
    u_limit = rig.drive.speed_limit
    r_thresh = 0.01 * a.ref_peak
    w_start = cfg.duration - met.final_window(cfg.duration)
    _, key_steps = S.keys(a.key)

    xs, c, s, noise, ubuf, u_prev, u_held, ms, bad_k, hs = carry

    def act(obs, ref, c):
        return ctrl.step(c, obs, ref, a.cparams)

    def score(smp, scores):
        ms, hs = scores
        true, ref, u, t = smp.true, smp.ref, smp.u, smp.t
        pump_power = rig.pump.displacement * (true["p1"] - true["p2"]) * true["motor_speed"]
        e = ref.r - true["theta"]
        ms = met.update(
            ms, e, ref.r, u, u - u_prev, jnp.abs(u) >= u_limit * (1 - 1e-12), pump_power, t >= w_start - 1e-9,
            r_thresh, dt,
        )
        hs = met.health_update(hs, t, e, ref.r, ref.r1, true["theta"], u, true["p1"], true["p2"], rig, cfg.duration)
        return ms, hs

    z = S.normals(key_steps, k, cfg.stochastic)
    p = S.period(plant, rig, a.reference, a.disturbance, k, z, xs, s, noise, ubuf, u_held, act, c,
                 delay_steps=cfg.delay_steps, stochastic=cfg.stochastic, score=score, scores=(ms, hs),
                 batch=cfg.batch)
    smp, c = p.sample, p.act_state
    ms, hs = p.scores
    u, true, ref, obs = smp.u, smp.true, smp.ref, smp.obs
    record = {}
    if cfg.signals is None or cfg.signals:
        full = {
            "t": lambda: smp.t,
            "ref": lambda: ref.r,
            "ref_d": lambda: ref.r1,
            "theta": lambda: true["theta"],
            "omega": lambda: true["omega"],
            "p1": lambda: true["p1"],
            "p2": lambda: true["p2"],
            "motor_speed": lambda: true["motor_speed"],
            "u": lambda: u,
            "load_torque": lambda: smp.load_torque,
            "leakage_factor": lambda: smp.leakage_factor,
            "meas_theta": lambda: obs.theta,
            "meas_omega": lambda: obs.omega,
            "meas_p1": lambda: obs.p1,
            "meas_p2": lambda: obs.p2,
        }
        for name, val in full.items():
            if _wanted(cfg, name):
                record[name] = val()
        for name, val in ctrl.diagnostics(c, a.cparams).items():
            if _wanted(cfg, f"ctrl_{name}"):
                record[f"ctrl_{name}"] = jnp.asarray(val, float)
    x_new = p.x
    if isinstance(x_new, tuple):
        finite = jnp.isfinite(u)
        for xi in x_new:
            finite = finite & jnp.isfinite(xi)
    else:
        finite = jnp.all(jnp.isfinite(x_new)) & jnp.isfinite(u)
    bad_k = jnp.where((bad_k < 0) & ~finite, k, bad_k)
    # |du| of every step goes out of the step (a buffer of the segment's length) and into
    # the chatter histogram once per segment (metrics.add_du): no scatter per step
    return LoopState(x_new, c, p.sensor, p.noise, p.ubuf, u, smp.u_applied, ms, bad_k, hs), (record, u - u_prev)


def _with_du(carry: LoopState, du) -> LoopState:
    """The carry with the segment's command changes ``du`` added to its histogram."""
    return carry._replace(scores=met.add_du(carry.scores, du))


def _segment(cfg: LoopConfig, n: int, fresh: bool, a: _Args, carry, k0):
    """:func:`_advance`, from a fresh carry if ``fresh`` (a run of one segment is then
    one compiled program), with the scores and final state of the carry reached."""
    if fresh:
        carry = _init(cfg, a)
    carry, rec = _advance(cfg, n, a, carry, k0)
    return carry, rec, _finish(carry, a.rig)


def _advance(cfg: LoopConfig, n: int, a: _Args, carry, k0):
    """``n`` control steps from step ``k0`` (``n`` a multiple of ``store_every``)."""
    step = partial(_step, cfg, a)
    ks = k0 + jnp.arange(n)
    if cfg.store_every == 1:
        carry, (rec, du) = jax.lax.scan(step, carry, ks)
        return _with_du(carry, du), rec
    n_blocks = n // cfg.store_every
    rec_shape = jax.eval_shape(lambda c: step(c, k0)[1][0], carry)
    if not rec_shape:
        carry, (_, du) = jax.lax.scan(step, carry, ks)
        return _with_du(carry, du), {}

    def block(carry, kb):
        # the record of the block's first step is kept in the carry (one select per
        # signal and step), so the steps of a block store nothing but |du|
        def inner(cr, j):
            c, rec = cr
            c, (r, du) = step(c, kb + j)
            rec = jax.tree.map(lambda old, new: jnp.where(j == 0, new, old), rec, r)
            return (c, rec), du

        rec0 = jax.tree.map(lambda sd: jnp.zeros(sd.shape, sd.dtype), rec_shape)
        (carry, rec), du = jax.lax.scan(inner, (carry, rec0), jnp.arange(cfg.store_every))
        return carry, (rec, du)

    carry, (rec, du) = jax.lax.scan(block, carry, k0 + cfg.store_every * jnp.arange(n_blocks))
    return _with_du(carry, du), rec


def _finish(carry: LoopState, rig):
    x_f = jnp.stack(carry.x) if isinstance(carry.x, tuple) else carry.x
    return {
        "metrics": met.finalize(carry.scores), "final_state": x_f, "first_bad_step": carry.bad_k,
        "health": met.health_finalize(carry.health, rig),
    }


# ---------------------------------------------------------------------------
# batching: which leaves vary
# ---------------------------------------------------------------------------


def varying_leaves(args) -> tuple:
    """One flag per leaf of ``jax.tree.leaves(args)``: whether the leaf (stacked along a
    leading batch axis) differs between batch members. Concrete (NumPy) leaves only."""
    flags = []
    for leaf in jax.tree.leaves(args):
        arr = np.asarray(leaf)
        flags.append(bool(arr.ndim and arr.shape[0] > 1 and not np.array_equal(arr, arr[:1].repeat(arr.shape[0], 0))))
    return tuple(flags)


def _node_types(td):
    nd = td.node_data()
    return (None if nd is None else nd[0], tuple(_node_types(c) for c in td.children()))


class TreeStructure:
    """A treedef as a static ``jax.jit`` argument that also compares its node types.

    JAX 0.10's ``PyTreeDef.__eq__`` holds two ``register_dataclass`` nodes of different
    classes with the same number of fields equal (``Sine`` and ``Sawtooth``), so a
    compiled batch segment of one reference kind was reused for the other (a sine run
    after a sawtooth one in the same process came out non-finite)."""

    __slots__ = ("treedef", "_key")

    def __init__(self, treedef):
        self.treedef = treedef
        self._key = (treedef, _node_types(treedef))

    def __hash__(self):
        return hash(self._key[1])

    def __eq__(self, other):
        return isinstance(other, TreeStructure) and self._key[1] == other._key[1] and self.treedef == other.treedef

    def unflatten(self, leaves):
        return jax.tree.unflatten(self.treedef, leaves)


def _split(args: _Args, batched: tuple | None):
    """(mapped leaves, shared leaves, treedef); shared leaves lose their batch axis."""
    leaves, treedef = jax.tree.flatten(args)
    treedef = TreeStructure(treedef)
    if batched is None:
        return leaves, [], treedef
    if len(batched) != len(leaves):
        raise ValueError(f"batched has {len(batched)} flags: expected {len(leaves)} (the leaves of the arguments)")
    mapped = [leaf for leaf, b in zip(leaves, batched) if b]
    shared = [leaf[0] for leaf, b in zip(leaves, batched) if not b]
    return mapped, shared, treedef


def _join(mapped, shared, treedef, batched):
    if batched is None:
        return treedef.unflatten(list(mapped))
    it_m, it_s = iter(mapped), iter(shared)
    return treedef.unflatten([next(it_m) if b else next(it_s) for b in batched])


def _mapped(fn, batched, treedef):
    """``fn(args, *rest)`` vmapped over the mapped leaves and ``rest`` (axis 0)."""

    def single(mapped, shared, *rest):
        return fn(_join(mapped, shared, treedef, batched), *rest)

    return single


@partial(jax.jit, static_argnums=(0, 1, 2))
def _init_batch(cfg, treedef, batched, mapped, shared):
    return jax.vmap(_mapped(partial(_init, cfg), batched, treedef), in_axes=(0, None))(mapped, shared)


# the carry of the previous segment is donated: its buffers are reused for the next one
# (no new allocation per segment; peak memory stays flat over the run)
@partial(jax.jit, static_argnums=(0, 1, 2, 3, 4), donate_argnums=(7,))
def _segment_batch(cfg, n, fresh, treedef, batched, mapped, shared, carry, k0):
    fn = _mapped(lambda a, c: _segment(cfg, n, fresh, a, c, k0), batched, treedef)
    return jax.vmap(fn, in_axes=(0, None, None if fresh else 0))(mapped, shared, carry)


@partial(jax.jit, static_argnums=0)
def _init_single(cfg, a):
    return _init(cfg, a)


@partial(jax.jit, static_argnums=(0, 1, 2), donate_argnums=(4,))
def _segment_single(cfg, n, fresh, a, carry, k0):
    return _segment(cfg, n, fresh, a, carry, k0)


# ---------------------------------------------------------------------------
# segments and the drivers
# ---------------------------------------------------------------------------


def outcome(cfg: LoopConfig, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0=None) -> dict:
    """Scores, final state, ``first_bad_step`` and health figures of one whole run, as a
    pure JAX function (no segments, no host transfer): for ``jax.jit``, ``jax.vmap`` and
    ``jax.grad`` through the simulation (gradient tuning). Same arithmetic as :func:`run`
    with one segment; stores nothing (``cfg.signals`` is ignored).
    """
    cfg = cfg._replace(signals=())
    a = _Args(rig, cparams, reference, disturbance, key, theta0, ref_peak, x0)
    return _segment(cfg, cfg.n_steps, True, a, None, jnp.asarray(0))[2]


def segment_steps_for(n_steps: int, store_every: int = 1, batch: int = 1, work: int = SEGMENT_WORK) -> int:
    """Control steps per segment: about ``work / batch``, a multiple of ``store_every``.

    A divisor of ``n_steps`` is preferred (one compiled segment); when there is none
    between half and all of the aimed length the run ends with one shorter segment
    (a second, smaller compile)."""
    blocks = n_steps // store_every
    aim = max(1, int(work // max(batch, 1)) // store_every)
    if aim >= blocks:
        return n_steps
    for m in range(aim, max(aim // 2, 1) - 1, -1):
        if blocks % m == 0:
            return m * store_every
    return aim * store_every


def _segments(n_steps: int, seg: int):
    k = 0
    while k < n_steps:
        n = min(seg, n_steps - k)
        yield k, n
        k += n


def _check_segment(cfg: LoopConfig, segment_steps):
    if segment_steps is None:
        return None
    if not isinstance(segment_steps, (int, np.integer)) or isinstance(segment_steps, bool) or segment_steps < 0:
        raise ValueError(f"segment_steps = {segment_steps!r}: expected a non-negative integer (0: one segment)")
    seg = int(segment_steps) or cfg.n_steps
    if seg % cfg.store_every:
        raise ValueError(f"segment_steps = {seg} is not a multiple of store_every = {cfg.store_every}")
    return min(seg, cfg.n_steps)


def _collect(recs: list, axis: int) -> dict:
    if not recs or not recs[0]:
        return {}
    if len(recs) == 1:
        return {k: np.asarray(v) for k, v in recs[0].items()}
    return {k: np.concatenate([np.asarray(r[k]) for r in recs], axis=axis) for k in recs[0]}


def run(cfg: LoopConfig, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0=None, *, segment_steps=None):
    """One closed-loop run, in compiled segments.

    Parameters
    ----------
    cfg : LoopConfig
    rig : Rig
    cparams : controller params pytree
    reference : reference pytree (``ehra.references``)
    disturbance : Disturbance
    key : PRNG key, shape (2,) uint32
    theta0 : float
        Initial angle [rad].
    ref_peak : float
        Peak |r| over the run [rad] (for the ARE exclusion threshold).
    x0 : array, shape (n_x,), optional
        Initial plant state (default: the plant's ``initial_state`` at ``theta0``, at
        rest, pressures holding the load).
    segment_steps : int, optional
        Control steps per compiled segment (default :func:`segment_steps_for`; 0: the
        whole run in one segment). A multiple of ``cfg.store_every``.

    Returns
    -------
    dict
        ``signals`` (dict of arrays (n_store,)), ``metrics`` (dict of scalars),
        ``final_state`` (n_x,), ``first_bad_step`` (-1 if every state stayed finite),
        ``health`` (the verdict's streaming figures, :func:`ehra.metrics.health_finalize`).
    """
    a = _Args(rig, cparams, reference, disturbance, key, theta0, ref_peak, x0)
    seg = _check_segment(cfg, segment_steps) or segment_steps_for(cfg.n_steps, cfg.store_every, 1)
    fresh = seg >= cfg.n_steps  # one segment: init, loop and scores in one program
    carry = None if fresh else _init_single(cfg, a)
    recs = []
    for k0, n in _segments(cfg.n_steps, seg):
        carry, rec, out = _segment_single(cfg, n, fresh, a, carry, jnp.asarray(k0))
        jax.block_until_ready(carry)  # one segment at a time: Ctrl-C stops between two
        recs.append(rec)
    out = dict(out)
    out["signals"] = _collect(recs, 0)
    return out


def run_batch(
    cfg: LoopConfig, rig, cparams, reference, disturbance, key, theta0, ref_peak, x0=None, *,
    batched: tuple | None = None, segment_steps=None,
):
    """:func:`run` vmapped over a leading batch axis of the arguments after ``cfg``.

    Parameters
    ----------
    batched : tuple of bool, optional
        One flag per leaf of ``jax.tree.leaves((rig, cparams, reference, disturbance,
        key, theta0, ref_peak, x0))``: mapped (``True``, the leaf has the batch axis) or
        shared (``False``: every member has the same value; the leaf still carries the
        batch axis and its first entry is used). Default: every leaf mapped.
        :func:`varying_leaves` computes it from concrete arguments.
    segment_steps : int, optional
        As in :func:`run` (default aims at :data:`SEGMENT_WORK` scenario-steps).

    Returns
    -------
    dict
        As :func:`run`, every array with a leading batch axis.
    """
    cfg = cfg._replace(batch=True)
    a = _Args(rig, cparams, reference, disturbance, key, theta0, ref_peak, x0)
    mapped, shared, treedef = _split(a, None if batched is None else tuple(bool(b) for b in batched))
    batched = None if batched is None else tuple(bool(b) for b in batched)
    size = int(np.shape(mapped[0])[0]) if mapped else 1
    if not mapped:  # nothing varies: map the key anyway so that the batch axis exists
        raise ValueError("run_batch: no leaf is mapped (at least the PRNG keys must carry the batch axis)")
    seg = _check_segment(cfg, segment_steps) or segment_steps_for(cfg.n_steps, cfg.store_every, size)
    fresh = seg >= cfg.n_steps
    carry = None if fresh else _init_batch(cfg, treedef, batched, mapped, shared)
    recs = []
    for k0, n in _segments(cfg.n_steps, seg):
        carry, rec, out = _segment_batch(cfg, n, fresh, treedef, batched, mapped, shared, carry, jnp.asarray(k0))
        jax.block_until_ready(carry)
        recs.append(rec)
    out = dict(out)
    out["signals"] = _collect(recs, 1)
    return out
