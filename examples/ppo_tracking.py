"""Train a PPO agent on ehra's Gymnasium environment: the environment is usable for learning,
not only ``check_env``-clean.

A CleanRL-style PPO (clipped surrogate, GAE, one MLP actor and one MLP critic, Adam) written
in JAX + optax, as an agent in the same process as ehra would be: the agent computes in
float32 (JAX's default, switched back after ``import ehra.gym``), the environment keeps its
float64 plant and hands over float32 observations and rewards (docs/interop.md).

Task: ``PositionTrackingVectorEnv`` (the sinusoidal case of the paper's study, 0.5 rad at
0.5 Hz on ``ehra-rig-v1``, high-fidelity plant, nominal load), episodes of ``--episode-steps``
control periods (1 ms each), ``--envs`` copies stepped by one compiled call, the reward's
error scale ``e_scale`` widened to 0.3 rad (``--e-scale``; at the environment's default of
0.05 rad every error beyond 0.1 rad costs about the same; with it, 2000-step episodes and
no error feature, this script's cost per step was 0.908 in its first iteration and 0.905 in
its 20th, 320,000 steps). Each iteration
resets every copy (seeded), collects one whole episode from each, and runs ``--epochs`` epochs
of PPO over the batch; an episode's last step is terminal (fixed horizon, no bootstrap).
Observations are normalised by Gymnasium's ``NormalizeObservation`` vector wrapper (running
mean and variance), frozen for the evaluations.

It prints, per iteration, the mean cost per step of the training episodes (``-return / N``,
in [0, 1.001]: 0 is perfect tracking, 1 a lost reference), and at the end the deterministic
policy (the Gaussian's mean) on held-out seeds next to two yardsticks on the same episodes:
the zero command (the actuator holds still) and ehra's default PID (``ehra.sim.simulate``).
Measured results (shared 2-core CPU) are in docs/interop.md, "Training an agent".

Usage (the ``gym`` and ``tune`` extras: gymnasium, optax)::

    python examples/ppo_tracking.py                      # 30 iterations x 8 envs x 1000 steps
    python examples/ppo_tracking.py --iterations 3 --envs 4 --episode-steps 500   # a quick look

Exit status 0; 1 when an episode diverges (the plant state became non-finite); 2 for a bad
argument.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import NamedTuple

import numpy as np

import ehra

ehra.configure_xla_cpu()  # before any JAX computation: the environment's loop compiles to one kernel

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium.vector.utils import batch_space  # noqa: E402
from gymnasium.wrappers.vector import NormalizeObservation, TransformObservation  # noqa: E402

from ehra.gym import OBS_NAMES, PositionTrackingVectorEnv  # noqa: E402
from ehra.sim import simulate  # noqa: E402

jax.config.update("jax_enable_x64", False)  # the agent's JAX: float32, as most agents run


class Config(NamedTuple):
    iterations: int = 30
    envs: int = 8
    episode_steps: int = 1000
    epochs: int = 4
    minibatches: int = 8
    learning_rate: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    entropy_coef: float = 0.0
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 64
    e_scale: float = 0.3
    seed: int = 0


# --- the agent: an MLP actor (Gaussian, state-independent log std) and an MLP critic ------

def _dense(key, n_in, n_out, scale):
    w = jax.nn.initializers.orthogonal(scale)(key, (n_in, n_out), jnp.float32)
    return {"w": w, "b": jnp.zeros(n_out, jnp.float32)}


def init_agent(key, n_obs: int, hidden: int):
    k = jax.random.split(key, 6)
    s = float(np.sqrt(2.0))
    return {
        "actor": [_dense(k[0], n_obs, hidden, s), _dense(k[1], hidden, hidden, s), _dense(k[2], hidden, 1, 0.01)],
        "critic": [_dense(k[3], n_obs, hidden, s), _dense(k[4], hidden, hidden, s), _dense(k[5], hidden, 1, 1.0)],
        # exploration noise of 0.1 full scale: tracking 0.5 rad at 0.5 Hz needs about 0.16 at the
        # peak (1.6 rad/s x the displacement ratio 31 / the 314-rad/s limit); more noise than
        # that is all the agent would learn from
        "log_std": jnp.full((1,), float(np.log(0.1)), jnp.float32),
    }


def _mlp(layers, x):
    for layer in layers[:-1]:
        x = jnp.tanh(x @ layer["w"] + layer["b"])
    return x @ layers[-1]["w"] + layers[-1]["b"]


def _log_prob(mean, log_std, a):
    return jnp.sum(-0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


@jax.jit
def act(params, obs, key):
    """Sampled action, its log-probability and the critic's value, for a batch of observations."""
    mean = _mlp(params["actor"], obs)
    a = mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)
    return a, _log_prob(mean, params["log_std"], a), _mlp(params["critic"], obs)[:, 0]


@jax.jit
def act_deterministic(params, obs):
    return _mlp(params["actor"], obs)


def gae(rewards, values, gamma, lam):
    """Advantages and returns of fixed-horizon episodes (time-major ``(T, envs)``; the last
    step is terminal)."""
    def back(carry, xs):
        r, v, v_next = xs
        delta = r + gamma * v_next - v
        carry = delta + gamma * lam * carry
        return carry, carry

    v_next = jnp.concatenate([values[1:], jnp.zeros_like(values[:1])])
    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (rewards, values, v_next), reverse=True)
    return adv, adv + values


def ppo_loss(params, batch, cfg: Config):
    obs, a, logp_old, adv, ret = batch
    mean = _mlp(params["actor"], obs)
    logp = _log_prob(mean, params["log_std"], a)
    ratio = jnp.exp(logp - logp_old)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv))
    v = _mlp(params["critic"], obs)[:, 0]
    v_loss = 0.5 * jnp.mean((v - ret) ** 2)
    entropy = jnp.sum(params["log_std"] + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
    return pg + cfg.value_coef * v_loss - cfg.entropy_coef * entropy, (pg, v_loss)


def make_update(cfg: Config, optimiser):
    grad = jax.value_and_grad(ppo_loss, has_aux=True)

    @jax.jit
    def update(params, opt_state, batch, key):
        n = batch[0].shape[0]
        size = n // cfg.minibatches

        def epoch(carry, k):
            params, opt_state = carry
            perm = jax.random.permutation(k, n)[: size * cfg.minibatches].reshape(cfg.minibatches, size)

            def minibatch(carry, idx):
                params, opt_state = carry
                (loss, aux), g = grad(params, tuple(x[idx] for x in batch), cfg)
                updates, opt_state = optimiser.update(g, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), (loss, *aux)

            return jax.lax.scan(minibatch, (params, opt_state), perm)

        (params, opt_state), stats = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.epochs))
        return params, opt_state, jax.tree.map(lambda s: s[-1].mean(), stats)

    return update


# --- rollouts and evaluation -------------------------------------------------------------

class Diverged(RuntimeError):
    """An episode ended early: the plant's state became non-finite."""


def sampled(params):
    """The training policy: a sampled action, its log-probability and the critic's value."""
    return lambda obs, key: tuple(np.asarray(x) for x in act(params, jnp.asarray(obs), key))


def mean_action(params):
    """The deterministic policy (the Gaussian's mean)."""
    return lambda obs, key: (np.asarray(act_deterministic(params, jnp.asarray(obs))), None, None)


def zero_command(obs, key):
    """The actuator's pump held still."""
    return np.zeros((obs.shape[0], 1), np.float32), None, None


def rollout(env, policy, key, seed: int, steps: int):
    """One whole episode from every copy under ``policy(obs, key) -> (action, logp, value)``
    (``logp``/``value`` None when it has none): time-major arrays and the true errors."""
    obs, _ = env.reset(seed=seed)
    n = env.num_envs
    none = np.zeros(n, np.float32)
    out = {name: [] for name in ("obs", "a", "logp", "v", "r", "err")}
    for _ in range(steps):
        key, k = jax.random.split(key)
        a, logp, v = policy(obs, k)
        nxt, r, term, trunc, info = env.step(a)
        if term.any():  # a non-finite plant state: the terminal penalty is in r; stop here
            raise Diverged(f"an episode terminated early (status {sorted(set(info.get('status', [])) - {''})}): "
                           "the plant state became non-finite under the agent's commands")
        for name, value in (("obs", obs), ("a", a), ("logp", none if logp is None else logp),
                            ("v", none if v is None else v), ("r", r), ("err", info["ref"] - info["theta"])):
            out[name].append(np.asarray(value))
        obs = nxt
    status = list(info.get("status", [""] * n))
    return {k: np.stack(v) for k, v in out.items()}, status


def pid_yardstick(episode_steps: int, seeds) -> tuple[float, list]:
    """ehra's default PID on the same task (``ehra.sim.simulate``): RMSE [rad] and verdicts."""
    jax.config.update("jax_enable_x64", True)  # ehra.simulate is a float64 computation
    try:
        rig = ehra.get_preset("ehra-rig-v1")
        rmses, status = [], []
        for s in seeds:
            res = simulate(rig, "pid", "sinusoidal", None, duration=episode_steps * rig.control.sample_time,
                           seed=int(s))
            e = np.asarray(res.signals["ref"] - res.signals["theta"])[1:]
            rmses.append(np.sqrt(np.mean(e ** 2)))
            status.append(res.status)
        return float(np.sqrt(np.mean(np.square(rmses)))), status
    finally:
        jax.config.update("jax_enable_x64", False)


def evaluate(env, policy, seed: int, steps: int):
    """Mean cost per step, RMSE [rad] and verdicts of ``policy`` on one episode per copy,
    with the normalisation frozen."""
    env.update_running_mean = False
    try:
        data, status = rollout(env, policy, jax.random.PRNGKey(0), seed, steps)
    finally:
        env.update_running_mean = True
    return float(-data["r"].mean()), float(np.sqrt(np.mean(data["err"] ** 2))), status


def with_error(env):
    """The agent's one feature of its own: the measured tracking error ``r - theta_meas``
    appended to the observation (the angle and the reference are each normalised by their
    own spread, so their small difference would otherwise be a fine cancellation for the
    network to learn)."""
    i_theta, i_ref = OBS_NAMES.index("meas_theta"), OBS_NAMES.index("ref")
    one = spaces.Box(-np.inf, np.inf, (len(OBS_NAMES) + 1,), np.float32)
    return TransformObservation(
        env, lambda obs: np.concatenate([obs, obs[:, i_ref:i_ref + 1] - obs[:, i_theta:i_theta + 1]], axis=1),
        batch_space(one, env.num_envs), one)


def train(cfg: Config, log=print) -> dict:
    """Train with ``cfg``; returns the per-iteration training cost and the final evaluation."""
    env = NormalizeObservation(with_error(PositionTrackingVectorEnv(
        num_envs=cfg.envs, case="sinusoidal", max_episode_steps=cfg.episode_steps, e_scale=cfg.e_scale)))
    key = jax.random.PRNGKey(cfg.seed)
    key, k = jax.random.split(key)
    params = init_agent(k, env.single_observation_space.shape[0], cfg.hidden)
    optimiser = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate, eps=1e-5))
    opt_state = optimiser.init(params)
    update = make_update(cfg, optimiser)
    history = []
    t0 = time.perf_counter()
    for it in range(cfg.iterations):
        key, k_roll, k_upd = jax.random.split(key, 3)
        data, _ = rollout(env, sampled(params), k_roll, cfg.seed * 100_003 + it * cfg.envs, cfg.episode_steps)
        # the critic learns returns of rewards scaled by (1 - gamma), in [-1, 0]: a value loss of
        # order one, which the global gradient-norm clip does not let swamp the actor's gradient
        scaled = jnp.asarray(data["r"]) * (1.0 - cfg.gamma)
        adv, ret = gae(scaled, jnp.asarray(data["v"]), cfg.gamma, cfg.gae_lambda)
        flat = lambda x: jnp.reshape(jnp.asarray(x), (cfg.episode_steps * cfg.envs,) + np.shape(x)[2:])  # noqa: E731
        batch = (flat(data["obs"]), flat(data["a"]), flat(data["logp"]), flat(adv), flat(ret))
        params, opt_state, stats = update(params, opt_state, batch, k_upd)
        cost = float(-data["r"].mean())
        history.append(cost)
        log(f"iteration {it + 1:3d}/{cfg.iterations}: mean cost per step {cost:.3f}, "
            f"policy loss {float(stats[1]):+.4f}, value loss {float(stats[2]):.4f}, "
            f"std {float(jnp.exp(params['log_std'][0])):.3f}, {time.perf_counter() - t0:.0f} s")
    held_out = 10_000 + cfg.seed  # seeds no training episode used
    policy = evaluate(env, mean_action(params), held_out, cfg.episode_steps)
    zero = evaluate(env, zero_command, held_out, cfg.episode_steps)
    pid = pid_yardstick(cfg.episode_steps, range(held_out, held_out + min(cfg.envs, 2)))
    env.close()
    return {"history": history, "policy": policy, "zero": zero, "pid": pid, "params": params,
            "env_steps": cfg.iterations * cfg.envs * cfg.episode_steps, "wall_s": time.perf_counter() - t0}


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: expected a positive integer")
    return value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = Config()
    ap.add_argument("--iterations", type=_positive_int, default=d.iterations)
    ap.add_argument("--envs", type=_positive_int, default=d.envs)
    ap.add_argument("--episode-steps", type=_positive_int, default=d.episode_steps)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--e-scale", type=float, default=d.e_scale, help="error scale of the reward [rad]")
    args = ap.parse_args(argv)
    if args.envs * args.episode_steps < d.minibatches:
        ap.error(f"--envs x --episode-steps = {args.envs * args.episode_steps}: expected at least "
                 f"{d.minibatches} (one sample per minibatch)")
    cfg = d._replace(iterations=args.iterations, envs=args.envs, episode_steps=args.episode_steps, seed=args.seed,
                        e_scale=args.e_scale)
    try:
        out = train(cfg)
    except Diverged as exc:
        print(f"ppo_tracking: {exc}", file=sys.stderr)
        return 1
    (pc, pr, ps), (zc, zr, _), (dr, ds) = out["policy"], out["zero"], out["pid"]
    print(f"\n{out['env_steps']} environment steps in {out['wall_s']:.0f} s. Held-out episodes "
          f"({cfg.episode_steps} steps): mean cost per step / RMSE")
    print(f"  PPO policy (mean action) {pc:.3f} / {pr * 1e3:.1f} mrad   verdicts {sorted(set(ps))}")
    print(f"  zero command             {zc:.3f} / {zr * 1e3:.1f} mrad")
    print(f"  ehra's default PID           -   / {dr * 1e3:.1f} mrad   verdicts {sorted(set(ds))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
