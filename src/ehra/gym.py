"""Gymnasium environments: position tracking on ehra's plant (extra ``ehra[gym]``).

**Precision (read first).** ``import ehra`` -- hence ``import ehra.gym`` -- switches JAX
to float64 for the whole process (``jax_enable_x64``; every ehra model is written for
float64) and changes nothing else (``ehra.configure_xla_cpu()``, called before the
first JAX computation, adds the XLA:CPU loop option: faster loops, never another
number). JAX has no per-library precision, only this global flag and the thread-local
context ``jax.enable_x64(...)``, with compiled functions cached separately per mode
(checked with JAX 0.10). So the environments run every JAX computation of their own
inside ``jax.enable_x64(True)``, and a caller who wants JAX's float32 default back for
an agent in the same process switches it back explicitly after the import::

    import jax
    import ehra.gym
    jax.config.update("jax_enable_x64", False)   # the agent's JAX: float32 again

the environments still integrate the plant in float64 (tested: same trajectories to
1e-12, float32 arrays of the agent stay float32). Observations, actions and rewards are float32
(``dtype=np.float64`` to get float64 spaces).

Importing :mod:`ehra.gym` registers one environment id per case of study
``ehra-paper-v1`` (:data:`ehra.references.CASES`)::

    ehra/PositionTracking-Sinusoidal-v0    ehra/PositionTracking-Chirp-v0
    ehra/PositionTracking-Multistep-v0     ehra/PositionTracking-Sawtooth-v0

``gymnasium.make("ehra.gym:ehra/PositionTracking-Sinusoidal-v0")`` imports the module
itself; ``gymnasium.make_vec(id, num_envs=n)`` builds :class:`PositionTrackingVectorEnv`,
the same pure step ``vmap``-ped over ``n`` environments in one compiled call.

The physics is ehra's own: the plant's ``rhs`` (:func:`ehra.plant.get_plant`,
high-fidelity by default) integrated over each control period by
:func:`ehra.sim.integrators.integrate` (the rig's method and substeps), the load torque
and leakage drift of :mod:`ehra.disturbances`, the sensors of :func:`ehra.sensors.measure`,
the reference of :func:`ehra.references.evaluate` -- composed by the same step functions
(:mod:`ehra.sim.step`) as :mod:`ehra.sim.loop`, so an episode driven by a controller's commands reproduces
:func:`ehra.sim.simulate` (tested).

Spaces (one control period ``dt`` = ``rig.control.sample_time`` per step)

=========== ===== ========= ==========================================================
space       index unit      meaning
=========== ===== ========= ==========================================================
observation 0     rad       measured angle (encoder)
observation 1     rad/s     measured speed (encoder-derived, filtered)
observation 2     Pa        measured chamber-1 pressure (gauge)
observation 3     Pa        measured chamber-2 pressure (gauge)
observation 4     rad       reference angle r(t)
observation 5     rad/s     reference speed r'(t)
action      0     -         pump-speed command normalised to [-1, 1]: u = a w_max
=========== ===== ========= ==========================================================

``w_max`` is the drive speed limit (314 rad/s for ``ehra-rig-v1``); actions outside
[-1, 1] are clipped; an action of the wrong shape or a non-finite action raises
:class:`ehra.errors.ConfigError` naming what was expected. Observations are in SI units,
unbounded (wrap them in ``gymnasium.wrappers.NormalizeObservation`` for learning).

Reward after the step from ``t_k`` to ``t_{k+1}`` (bounded, in ``[-(1 + effort_weight), 0]``)::

    reward = -(1 - exp(-(e / e_scale)^2)) - effort_weight * a_k^2,   e = r(t_{k+1}) - theta(t_{k+1})

with the *true* angle ``theta``, ``e_scale`` = 0.05 rad and ``effort_weight`` = 1e-3 by
default: perfect tracking costs 0, an error of 0.01 rad about 0.04 per step, 0.05 rad
0.63, a lost reference (``|e| >> e_scale``) 1; a full-scale command adds 0.001, so
tracking dominates and the effort term only penalises needless pumping. The return of an
episode of ``N`` steps is in ``[-(1 + effort_weight) N, 0]``; divided by ``N`` it is the
mean cost per step in [0, 1 + effort_weight].

Episodes end with ``terminated`` when the plant state becomes non-finite; that step is
rewarded ``-(1 + effort_weight) * (max_episode_steps - k)`` (``k`` steps taken before
it, at least one step's worth): the worst return the remaining steps could have had, so
ending an episode early never pays. They are truncated by Gymnasium's ``TimeLimit``
after ``max_episode_steps`` (10 s = 10000 steps by default; pass the same
``max_episode_steps`` to the constructor when you change the limit). ``reset(seed=s)`` seeds the sensor and disturbance noise; the initial state is
at rest at ``r(0)`` holding the load (``options={"theta0": x}`` to start elsewhere).

Verdict: the environment accumulates the same streaming health figures as a simulation
run (:func:`ehra.metrics.health_update` on the true signals) and, on the step that ends an
episode (terminated, or the ``max_episode_steps``-th step), adds ``info["status"]`` (``ok``,
``nonfinite``, ``diverged``, ``frozen``, ``unstable``, ``overpressure`` or ``saturated``,
:mod:`ehra.verdict`) and ``info["verdict"]`` (its message); the vector environment reports
them with the masks ``_status`` / ``_verdict`` set for the environments whose episode ended.

(About 540 lines, one concept: the environments' specification above, their pure
reset and step over ehra's step functions, the single and the vector environment.)

Version history: v0 -- first version (within v0, ehra 0.1: bounded reward, terminal
penalty of the worst remaining return, float32 spaces, Gymnasium vector-info masks).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, NamedTuple

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import metrics as met
from .verdict import judge
from .errors import ConfigError
from .plant import get_plant
from .references import CASES, evaluate
from .sim import step as S

__all__ = ["PositionTrackingEnv", "PositionTrackingVectorEnv", "env_id", "ENV_IDS", "OBS_NAMES"]

OBS_NAMES = ("meas_theta", "meas_omega", "meas_p1", "meas_p2", "ref", "ref_d")
DEFAULT_EPISODE_STEPS = 10_000


class EnvParams(NamedTuple):
    """Data of an environment (a pytree; batched along a leading axis for the vector env)."""

    rig: Any
    reference: Any
    disturbance: Any
    e_scale: float
    effort_weight: float
    max_episode_steps: int


class EnvState(NamedTuple):
    """Explicit state of one environment at ``t_k``: ``sensor`` is the sensor state before
    the measurement at ``t_k`` (the observation the agent got is that measurement,
    made again by :func:`ehra.sim.step.period` when the agent's command comes)."""

    x: jax.Array  # plant state, (n_x,)
    sensor: Any  # SensorState
    noise: jax.Array  # band-limited load-noise filter state [N m]
    k: jax.Array  # control step index
    key: jax.Array  # PRNG key of this episode's noise
    health: Any  # streaming health figures of the episode (ehra.metrics.HealthState)
    ubuf: jax.Array  # transport-delay queue of commands (max(delay_steps, 1),) [rad/s]
    u_held: jax.Array  # command applied over the last interval [rad/s]


def env_id(case: str) -> str:
    """Registered id of ``case`` (``"sinusoidal"`` -> ``ehra/PositionTracking-Sinusoidal-v0``)."""
    return f"ehra/PositionTracking-{case.capitalize()}-v0"


ENV_IDS = tuple(env_id(c) for c in CASES)


def _stochastic(rig, disturbance) -> bool:
    from .sim.prepare import is_stochastic

    return is_stochastic(rig, disturbance)


def _scenario_args(scenario, rig, plant, disturbance, reference, max_episode_steps, delay_steps):
    """``(rig, plant, disturbance, reference, max_episode_steps, delay_steps, theta0)`` of a
    :class:`ehra.scenario.Scenario` (the episode is its duration), else the arguments.
    A field the environment cannot honour (``x0``) is refused."""
    if scenario is None:
        return rig, plant, disturbance, reference, max_episode_steps, delay_steps, None
    from .scenario import Scenario, resolve_reference, resolve_rig
    from .sim.prepare import n_steps_for

    if not isinstance(scenario, Scenario):
        raise ConfigError(f"scenario = {scenario!r}: expected an ehra.scenario.Scenario")
    if scenario.x0 is not None:
        raise ConfigError(f"scenario.x0 = {scenario.x0!r}: the environment starts at rest at theta0 "
                          "(reset(options={'theta0': ...})); expected x0 = None")
    rig = resolve_rig(scenario.rig)
    steps = n_steps_for(scenario.duration, float(rig.control.sample_time))
    return (rig, scenario.plant, scenario.disturbance, resolve_reference(scenario.reference), steps,
            scenario.delay_steps, scenario.theta0)


def _check_delay(delay_steps) -> int:
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 0:
        raise ConfigError(f"delay_steps = {delay_steps!r}: expected a non-negative integer [control steps]")
    return int(delay_steps)


@lru_cache(maxsize=None)
def _functions(plant_name: str, stochastic: bool, delay_steps: int = 0):
    """Pure ``reset`` and ``step`` of one environment for a plant, randomness switch and
    transport delay: the period of :func:`ehra.sim.step.period` with the agent acting."""
    plant = get_plant(plant_name)

    def observation(p: EnvParams, state: EnvState):
        """The observation at ``t_k`` of ``state``, with the true outputs and reference."""
        rig = p.rig
        z = S.normals(state.key, state.k, stochastic)
        _, _, true, ref, obs, _ = S.sense(plant.outputs, rig, p.reference, p.disturbance,
                                          state.k * rig.control.sample_time, state.x, state.sensor, state.noise,
                                          state.u_held, z)
        vec = jnp.stack([obs.theta, obs.omega, obs.p1, obs.p2, ref.r, ref.r1]).astype(float)
        return vec, true, ref

    def reset(p: EnvParams, key, theta0):
        ini = S.initial(plant, p.rig, p.disturbance, key, theta0, None, stochastic)
        state = EnvState(ini.x, ini.sensor, ini.noise, jnp.asarray(0), ini.key_steps, met.health_init(),
                         S.delay_buffer(delay_steps), jnp.asarray(0.0))
        obs, _, _ = observation(p, state)
        return state, jnp.nan_to_num(obs)

    def step(p: EnvParams, state: EnvState, action):
        rig = p.rig
        dt = rig.control.sample_time
        a = jnp.clip(jnp.reshape(jnp.asarray(action, float), ()), -1.0, 1.0)
        u = a * rig.drive.speed_limit
        k = state.k

        def act(obs, ref, c):  # the agent's command for this period
            return u, c

        def score(smp, health):  # the sample of step k for the verdict, as in the simulation loop
            true = smp.true
            return met.health_update(health, smp.t, smp.ref.r - true["theta"], smp.ref.r, smp.ref.r1, true["theta"],
                                     smp.u, true["p1"], true["p2"], rig, p.max_episode_steps * dt)

        z = S.normals(state.key, k, stochastic)
        per = S.period(plant, rig, p.reference, p.disturbance, k, z, state.x, state.sensor, state.noise, state.ubuf,
                       state.u_held, act, None, delay_steps=delay_steps, stochastic=stochastic, score=score,
                       scores=state.health)
        new = EnvState(per.x, per.sensor, per.noise, k + 1, state.key, per.scores, per.ubuf, per.sample.u_applied)
        obs, true, ref = observation(p, new)
        err = ref.r - true["theta"]
        reward = -(1.0 - jnp.exp(-((err / p.e_scale) ** 2))) - p.effort_weight * a * a
        finite = jnp.all(jnp.isfinite(per.x)) & jnp.all(jnp.isfinite(obs))
        worst = -(1.0 + p.effort_weight) * jnp.maximum(p.max_episode_steps - k, 1)
        reward = jnp.where(finite, reward, worst)
        info = {"t": (k + 1) * dt, "theta": true["theta"], "ref": ref.r, "u": u, "load_torque": per.sample.load_torque}
        return new, jnp.nan_to_num(obs), reward, ~finite, info

    return jax.jit(reset), jax.jit(step), reset, step


_health_final = jax.jit(met.health_finalize)


def _episode_verdict(state: EnvState, rig, terminated: bool):
    """Verdict of the episode that ends with ``state`` (one environment, concrete)."""
    dt = float(np.asarray(rig.control.sample_time))
    k = int(np.asarray(state.k))
    health = {key: np.asarray(v) for key, v in _health_final(state.health, rig).items()}
    return judge(health, k - 1 if terminated else -1, dt)


def _make_params(case, rig, disturbance, e_scale, effort_weight, reference=None, max_episode_steps=DEFAULT_EPISODE_STEPS):
    from .scenario import resolve_disturbance, resolve_reference, resolve_rig

    rig = resolve_rig(rig)
    if reference is None:
        if case not in CASES:
            raise ConfigError(f"case = {case!r}: expected one of {list(CASES)}")
        reference = resolve_reference(case)
    for name, value in (("e_scale", e_scale), ("effort_weight", effort_weight)):
        if not (isinstance(value, (int, float)) and np.isfinite(value)) or value < 0 or (name == "e_scale" and value == 0):
            raise ConfigError(f"{name} = {value!r}: expected a {'positive' if name == 'e_scale' else 'non-negative'} number")
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
        raise ConfigError(f"max_episode_steps = {max_episode_steps!r}: expected a positive integer")
    # a named disturbance ("paper") is built over the episode, as simulate builds it over
    # the run: the leakage ramp spans max_episode_steps control periods
    episode_s = int(max_episode_steps) * float(rig.control.sample_time)
    disturbance = resolve_disturbance(disturbance, rig, episode_s)
    return EnvParams(rig, reference, disturbance, float(e_scale), float(effort_weight), int(max_episode_steps))


def _dtype(dtype):
    dt = np.dtype(dtype)
    if dt not in (np.float32, np.float64):
        raise ConfigError(f"dtype = {dtype!r}: expected numpy.float32 (default) or numpy.float64")
    return dt


def _spaces(dtype=np.float32):
    obs = spaces.Box(low=-np.inf, high=np.inf, shape=(len(OBS_NAMES),), dtype=dtype)
    act = spaces.Box(low=-1.0, high=1.0, shape=(1,), dtype=dtype)
    return obs, act


def _check_actions(action, shape: tuple) -> np.ndarray:
    """``action`` as a float64 array of ``shape`` (a size-matching array is reshaped)."""
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(
            f"action = {action!r}: expected numbers, a normalised pump-speed command in [-1, 1] of shape {shape}"
        ) from None
    if arr.size != int(np.prod(shape)):
        raise ConfigError(
            f"action of shape {arr.shape}: expected shape {shape} (one normalised pump-speed command in [-1, 1] "
            f"per environment)"
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"action = {arr.tolist()!r}: expected finite values in [-1, 1]")
    return arr.reshape(shape)


def _seed_key(rng: np.random.Generator):
    return jax.random.PRNGKey(int(rng.integers(0, 2**31 - 1)))


class PositionTrackingEnv(gymnasium.Env):
    """Track a reference with the pump-speed command (see the module docstring).

    Parameters
    ----------
    case : str
        Case of study (``sinusoidal``, ``chirp``, ``multistep``, ``sawtooth``).
    rig : Rig or str
        Rig or preset (default ``ehra-rig-v1``).
    plant : {'hifi', 'design'}
        Plant model integrated between steps.
    disturbance : None, 'paper', 'none' or Disturbance
        Load torque and leakage drift (default: the nominal load only). A name is
        built as :func:`ehra.simulate` builds it (:data:`ehra.scenario.DISTURBANCES`):
        ``'paper'``'s leakage ramp spans the episode (``max_episode_steps`` control
        periods), as it spans the run of a simulation.
    e_scale : float
        Error scale of the reward [rad]: an error of ``e_scale`` costs ``1 - 1/e`` per step.
    effort_weight : float
        Weight of the squared normalised command in the reward [-].
    reference : reference, optional
        Any ehra reference instead of the case's.
    max_episode_steps : int
        Episode length the terminal penalty assumes (the registered ``TimeLimit``'s).
    dtype : {numpy.float32, numpy.float64}
        dtype of the observation and action spaces (default float32).
    render_mode : None
        No rendering.
    scenario : Scenario, optional
        Take the rig, plant, reference, disturbance, the episode length (its
        duration), the transport delay and the start angle ``theta0`` from an
        :class:`ehra.scenario.Scenario` (as ``ehra run`` would run it) instead of
        ``rig``, ``plant``, ``case``/``reference``, ``disturbance``,
        ``max_episode_steps`` and ``delay_steps``; the agent replaces its controller
        and gains, ``reset(seed=)`` its seed; a scenario with ``x0`` is refused.
    delay_steps : int
        Extra transport delay of the command [control steps], as in
        :func:`ehra.simulate`: the action of step ``k`` acts over ``[t_{k+d}, t_{k+d+1})``.
    """

    metadata = {"render_modes": []}

    def __init__(self, case="sinusoidal", rig="ehra-rig-v1", plant="hifi", disturbance=None, e_scale=0.05,
                 effort_weight=1e-3, reference=None, max_episode_steps=DEFAULT_EPISODE_STEPS, dtype=np.float32,
                 render_mode=None, scenario=None, delay_steps=0):
        rig, plant, disturbance, reference, max_episode_steps, delay_steps, theta0 = _scenario_args(
            scenario, rig, plant, disturbance, reference, max_episode_steps, delay_steps)
        self.delay_steps = _check_delay(delay_steps)
        if render_mode is not None:
            raise ConfigError(f"render_mode = {render_mode!r}: this environment does not render (expected None)")
        self.dtype = _dtype(dtype)
        self.params = _make_params(case, rig, disturbance, e_scale, effort_weight, reference, max_episode_steps)
        self.plant_name = get_plant(plant).name
        self._reset_fn, self._step_fn, _, _ = _functions(
            self.plant_name, _stochastic(self.params.rig, self.params.disturbance), self.delay_steps)
        with jax.enable_x64(True):
            self._theta0 = float(evaluate(self.params.reference, 0.0).r) if theta0 is None else float(theta0)
        self.observation_space, self.action_space = _spaces(self.dtype)
        self.render_mode = None
        self._state = None
        self._closed = False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"theta0"}
        if unknown:
            raise ConfigError(f"unknown reset options {sorted(unknown)}: expected 'theta0'")
        theta0 = options.get("theta0")
        if theta0 is None:
            theta0 = self._theta0
        with jax.enable_x64(True):
            self._state, obs = self._reset_fn(self.params, _seed_key(self.np_random), jnp.asarray(float(theta0)))
            obs = np.asarray(obs, dtype=self.dtype)
        return obs, {"t": 0.0}

    def step(self, action):
        if self._state is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        action = _check_actions(action, (1,))
        with jax.enable_x64(True):
            self._state, obs, reward, terminated, info = self._step_fn(self.params, self._state, action)
            info = {k: float(v) for k, v in info.items()}
            obs = np.asarray(obs, dtype=self.dtype)
            reward, terminated = self.dtype.type(reward), bool(terminated)  # float32 with float32 spaces
            if terminated or int(np.asarray(self._state.k)) >= self.params.max_episode_steps:
                v = _episode_verdict(self._state, self.params.rig, terminated)
                info["status"], info["verdict"] = v.status, v.message
        return obs, reward, terminated, False, info

    def close(self):
        """Release the episode state; safe to call any number of times."""
        self._state = None
        self._closed = True


class PositionTrackingVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`PositionTrackingEnv` stepped by one ``vmap``-ped,
    compiled call of the same pure step (autoreset mode ``NEXT_STEP``; truncation after
    ``max_episode_steps``). ``reset(seed=s)`` seeds environment ``i`` with ``s + i``.

    ``info`` follows Gymnasium's vector convention: every key holds an array of
    ``num_envs`` values and ``info["_key"]`` a boolean mask of the environments that
    report it. ``reset`` returns ``{"t": zeros, "_t": all True}`` (the single
    environment's ``{"t": 0.0}``); a step returns the single environment's keys, and an
    environment that autoresets on this step reports only ``t = 0`` (its other masks
    are False)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, case="sinusoidal", rig="ehra-rig-v1", plant="hifi", disturbance=None,
                 e_scale=0.05, effort_weight=1e-3, reference=None, max_episode_steps=DEFAULT_EPISODE_STEPS,
                 dtype=np.float32, render_mode=None, scenario=None, delay_steps=0):
        rig, plant, disturbance, reference, max_episode_steps, delay_steps, theta0 = _scenario_args(
            scenario, rig, plant, disturbance, reference, max_episode_steps, delay_steps)
        self.delay_steps = _check_delay(delay_steps)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ConfigError(f"num_envs = {num_envs!r}: expected a positive integer")
        if render_mode is not None:
            raise ConfigError(f"render_mode = {render_mode!r}: this environment does not render (expected None)")
        self.dtype = _dtype(dtype)
        self.num_envs = num_envs
        one = _make_params(case, rig, disturbance, e_scale, effort_weight, reference, max_episode_steps)
        self.max_episode_steps = one.max_episode_steps
        self.params = jax.tree.map(lambda v: np.stack([np.asarray(v)] * num_envs), one)
        with jax.enable_x64(True):
            self._theta0 = float(evaluate(one.reference, 0.0).r) if theta0 is None else float(theta0)
        plant_name = get_plant(plant).name
        _, _, reset, step = _functions(plant_name, _stochastic(one.rig, one.disturbance), self.delay_steps)
        self._vreset = jax.jit(jax.vmap(reset))
        max_steps = self.max_episode_steps

        def vstep(params, state, actions, autoreset, reset_keys, theta0):
            stepped, obs, reward, terminated, info = jax.vmap(step)(params, state, actions)
            fresh, obs0 = jax.vmap(reset)(params, reset_keys, theta0)
            pick = lambda a, b: jnp.where(jnp.reshape(autoreset, autoreset.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            new_state = jax.tree.map(pick, fresh, stepped)
            obs = pick(obs0, obs)
            reward = jnp.where(autoreset, 0.0, reward)
            terminated = jnp.where(autoreset, False, terminated)
            truncated = jnp.where(autoreset, False, stepped.k >= max_steps)
            info = {k: jnp.where(autoreset, 0.0, v) for k, v in info.items()}
            return new_state, obs, reward, terminated, truncated, info

        self._vstep = jax.jit(vstep)
        self.single_observation_space, self.single_action_space = _spaces(self.dtype)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._state = None
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._rngs = None
        self._closed = False

    def _keys(self, mask=None):
        idx = range(self.num_envs) if mask is None else np.nonzero(mask)[0]
        keys = np.zeros((self.num_envs, 2), dtype=np.uint32)
        for i in idx:
            keys[i] = np.asarray(_seed_key(self._rngs[i]))
        return keys

    def reset(self, *, seed=None, options=None):
        options = options or {}
        unknown = set(options) - {"theta0"}
        if unknown:
            raise ConfigError(f"unknown reset options {sorted(unknown)}: expected 'theta0'")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ConfigError(f"seed has {len(seeds)} entries: expected {self.num_envs}")
        if seed is not None or self._rngs is None:
            self._rngs = [np.random.default_rng(s) for s in seeds]
        self._theta0_b = np.full(self.num_envs, float(options.get("theta0", self._theta0)))
        with jax.enable_x64(True):
            self._state, obs = self._vreset(self.params, self._keys(), self._theta0_b)
            obs = np.asarray(obs, dtype=self.dtype)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        return obs, {"t": np.zeros(self.num_envs), "_t": np.ones(self.num_envs, dtype=bool)}

    def step(self, actions):
        if self._state is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        actions = _check_actions(actions, (self.num_envs, 1))
        resetting = self._autoreset
        with jax.enable_x64(True):
            keys = self._keys(resetting) if resetting.any() else np.zeros((self.num_envs, 2), np.uint32)
            self._state, obs, reward, terminated, truncated, info = self._vstep(
                self.params, self._state, actions, resetting, keys, self._theta0_b
            )
            obs = np.asarray(obs, dtype=self.dtype)
            reward = np.asarray(reward, dtype=self.dtype)  # float32 with float32 spaces
            terminated = np.asarray(terminated, dtype=bool)
            truncated = np.asarray(truncated, dtype=bool)
            raw = {k: np.asarray(v, dtype=np.float64) for k, v in info.items()}
            ended = terminated | truncated
            status = np.full(self.num_envs, "", dtype=object)
            message = np.full(self.num_envs, "", dtype=object)
            for i in np.nonzero(ended)[0]:  # the verdict of each episode that ends here
                one = jax.tree.map(lambda a: np.asarray(a)[i], self._state)
                rig_i = jax.tree.map(lambda a: np.asarray(a)[i], self.params.rig)
                v = _episode_verdict(one, rig_i, bool(terminated[i]))
                status[i], message[i] = v.status, v.message
        info = {}
        for k, v in raw.items():
            info[k] = v
            info[f"_{k}"] = np.ones(self.num_envs, dtype=bool) if k == "t" else ~resetting
        if ended.any():
            info["status"], info["_status"] = status, ended.copy()
            info["verdict"], info["_verdict"] = message, ended.copy()
        self._autoreset = ended
        return obs, reward, terminated, truncated, info

    def close(self, **kwargs):
        """Release the state; safe to call any number of times."""
        self._state = None
        self._closed = True


def _register():
    for case in CASES:
        eid = env_id(case)
        if eid in gymnasium.registry:
            continue
        gymnasium.register(
            id=eid,
            entry_point="ehra.gym:PositionTrackingEnv",
            vector_entry_point="ehra.gym:PositionTrackingVectorEnv",
            max_episode_steps=DEFAULT_EPISODE_STEPS,
            kwargs={"case": case},
        )


_register()
