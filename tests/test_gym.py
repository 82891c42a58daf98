"""Gymnasium environments: API checks, ehra's physics, seeding, truncation, vector env."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium", reason="Gymnasium is not installed (extra ehra[gym])")

import jax  # noqa: E402

import ehra  # noqa: E402
import ehra.gym as eg  # noqa: E402
from ehra.controllers import get_controller, make_gains  # noqa: E402
from ehra.references import evaluate  # noqa: E402
from ehra.sensors import Obs  # noqa: E402
from ehra.sim import simulate  # noqa: E402

ID = "ehra/PositionTracking-Sinusoidal-v0"


def _quiet_rig():
    rig = ehra.get_preset("ehra-rig-v1")
    return dataclasses.replace(rig, sensors=dataclasses.replace(rig.sensors, noise=False))


def test_ids_registered_one_per_case():
    assert eg.ENV_IDS == tuple(f"ehra/PositionTracking-{c}-v0" for c in ("Sinusoidal", "Chirp", "Multistep", "Sawtooth"))
    for eid in eg.ENV_IDS:
        spec = gymnasium.spec(eid)
        assert spec.max_episode_steps == 10_000
        assert spec.vector_entry_point == "ehra.gym:PositionTrackingVectorEnv"


def test_check_env_passes_and_close_is_idempotent():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(ID)
    assert env.observation_space.dtype == env.action_space.dtype == np.float32
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value is.*infinity")
        check_env(env.unwrapped)
        check_env(gymnasium.make(ID, dtype=np.float64).unwrapped)
    env.close()
    env.close()
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.unwrapped.step(np.zeros(1))


def test_episode_driven_by_pid_reproduces_simulate():
    """The env integrates ehra's hifi plant with ehra's sensors: PID commands computed
    from its observations reproduce ehra.sim.simulate."""
    rig = _quiet_rig()
    n = 300
    ref_run = simulate(rig, "pid", "sinusoidal", plant="hifi", duration=n * 1e-3)
    env = eg.PositionTrackingEnv("sinusoidal", rig=rig, dtype=np.float64, max_episode_steps=n)
    spec = get_controller("pid")
    cp = spec.make_params(rig, make_gains(spec, {}), 2.0)
    step = jax.jit(spec.step)
    ev = jax.jit(evaluate)
    c = spec.init(cp)
    obs, _ = env.reset(seed=0)
    wmax = float(rig.drive.speed_limit)
    thetas, us, rewards = [], [], []
    for k in range(n):
        t = k * 1e-3
        u, c = step(c, Obs(t, obs[0], obs[1], obs[2], obs[3]), ev(env.params.reference, t), cp)
        np.testing.assert_allclose(obs[4], ref_run.signals["ref"][k], atol=1e-12)
        np.testing.assert_allclose(obs[0], ref_run.signals["meas_theta"][k], atol=1e-12)
        us.append(float(u))
        obs, reward, terminated, truncated, info = env.step(np.array([float(u) / wmax]))
        assert not terminated and not truncated
        assert ("status" in info) == (k == n - 1)  # the verdict comes with the episode's last step
        thetas.append(info["theta"])
        rewards.append(reward)
    # the same streaming health figures as the simulation: the same verdict
    assert info["status"] == ref_run.status and info["verdict"] == ref_run.message
    np.testing.assert_allclose(us, ref_run.signals["u"], rtol=0, atol=1e-9 * wmax)
    np.testing.assert_allclose(thetas[:-1], ref_run.signals["theta"][1:], rtol=0, atol=1e-10)
    # documented reward: -(1 - exp(-(e/e_scale)^2)) - effort_weight a^2 with the true angle
    e = ref_run.signals["ref"][1:] - ref_run.signals["theta"][1:]
    a = np.asarray(us[:-1]) / wmax
    np.testing.assert_allclose(rewards[:-1], -(1 - np.exp(-((e / 0.05) ** 2))) - 1e-3 * a**2, rtol=1e-7, atol=1e-12)


def test_seeding_action_clipping_and_time_limit():
    env = gymnasium.make(ID, max_episode_steps=4)  # the ehra-rig-v1 sensors are noisy
    o1, _ = env.reset(seed=5)
    r1 = [env.step(np.array([0.3]))[0] for _ in range(3)]
    o2, _ = env.reset(seed=5)
    r2 = [env.step(np.array([0.3]))[0] for _ in range(3)]
    o3, _ = env.reset(seed=6)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(np.array(r1), np.array(r2))
    assert not np.array_equal(o1[2:4], o3[2:4])  # pressure noise differs with the seed
    flags = [env.step(np.array([0.3]))[3] for _ in range(4)]
    assert flags == [False, False, False, True]  # TimeLimit truncation after 4 steps
    a, b = eg.PositionTrackingEnv(), eg.PositionTrackingEnv()
    a.reset(seed=1), b.reset(seed=1)
    oa = a.step(np.array([5.0]))
    ob = b.step(np.array([1.0]))
    np.testing.assert_array_equal(oa[0], ob[0])
    assert oa[4]["u"] == pytest.approx(float(ehra.get_preset().drive.speed_limit))


def test_vector_env_equals_single_envs_and_autoresets():
    venv = gymnasium.make_vec(ID, num_envs=2, max_episode_steps=5)
    assert isinstance(venv, eg.PositionTrackingVectorEnv)
    singles = [gymnasium.make(ID, max_episode_steps=5) for _ in range(2)]
    ov, _ = venv.reset(seed=10)
    os_ = [s.reset(seed=10 + i)[0] for i, s in enumerate(singles)]
    np.testing.assert_allclose(ov, np.stack(os_), rtol=0, atol=1e-9)
    actions = np.array([[0.2], [-0.4]])
    for k in range(5):
        ov, rv, tev, trv, _ = venv.step(actions)
        outs = [s.step(actions[i]) for i, s in enumerate(singles)]
        np.testing.assert_allclose(ov, np.stack([o[0] for o in outs]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(rv, [o[1] for o in outs], rtol=1e-9)
        assert list(trv) == [o[3] for o in outs] == [k == 4] * 2
    # next step: autoreset (NEXT_STEP mode) -> zero reward, start observation
    ov, rv, tev, trv, _ = venv.step(actions)
    assert np.all(rv == 0.0) and not trv.any() and not tev.any()
    np.testing.assert_allclose(ov[:, 4], 0.0, atol=1e-15)  # reference at t = 0
    venv.close()
    venv.close()


def test_reward_is_bounded_and_termination_pays_the_worst_remaining_return():
    env = eg.PositionTrackingEnv(max_episode_steps=50)
    env.reset(seed=0)
    rewards = [env.step(np.array([1.0], np.float32))[1] for k in range(40)]
    assert all(-(1 + 1e-3) <= r <= 0 for r in rewards) and min(rewards) < -0.9  # full speed loses the reference
    # a step into a non-finite state: the pure step (the one both envs jit)
    _, _, reset, step = eg._functions("hifi", True)
    with jax.enable_x64(True):
        state, _ = reset(env.params, jax.random.PRNGKey(0), 0.0)
        state = state._replace(x=state.x.at[1].set(np.nan), k=state.k + 10)
        _, _, reward, terminated, _ = step(env.params, state, np.array([0.0]))
    assert bool(terminated)
    # steps 10..49 remain (this one included), each worth at most -(1 + w)
    assert float(reward) == pytest.approx(-(1 + 1e-3) * 40)


def test_wrong_actions_are_clear_errors():
    env = eg.PositionTrackingEnv()
    env.reset(seed=0)
    with pytest.raises(ehra.ConfigError, match=r"action of shape \(2,\): expected shape \(1,\)"):
        env.step(np.zeros(2))
    with pytest.raises(ehra.ConfigError, match="expected finite values"):
        env.step(np.array([np.nan]))
    with pytest.raises(ehra.ConfigError, match="expected numbers"):
        env.step("left")
    venv = eg.PositionTrackingVectorEnv(num_envs=3)
    venv.reset(seed=0)
    with pytest.raises(ehra.ConfigError, match=r"expected shape \(3, 1\)"):
        venv.step(np.zeros((2, 1)))
    with pytest.raises(ehra.ConfigError, match="dtype"):
        eg.PositionTrackingEnv(dtype=np.int32)


def test_env_keeps_float64_inside_when_the_caller_turns_x64_off():
    """JAX's x64 flag is global; the env computes under jax.enable_x64(True) and a caller
    may switch the global flag back off for a float32 agent (module docstring)."""
    import jax.numpy as jnp

    rig = _quiet_rig()
    env = eg.PositionTrackingEnv(rig=rig, dtype=np.float64)
    env.reset(seed=3)
    ref = [env.step(np.array([0.4]))[2] for _ in range(5)]
    jax.config.update("jax_enable_x64", False)
    try:
        agent = jnp.ones(3) * 0.5
        env2 = eg.PositionTrackingEnv(rig=rig, dtype=np.float64)
        env2.reset(seed=3)
        out = [env2.step(np.array([0.4]))[2] for _ in range(5)]
        assert agent.dtype == jnp.float32 and (jnp.ones(2) + 1).dtype == jnp.float32
    finally:
        jax.config.update("jax_enable_x64", True)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=0)


def test_vector_info_masks_and_reset_info_match_the_single_env():
    venv = eg.PositionTrackingVectorEnv(num_envs=2, max_episode_steps=2)
    single = eg.PositionTrackingEnv(max_episode_steps=2)
    _, info = venv.reset(seed=0)
    _, sinfo = single.reset(seed=0)
    assert set(info) == set(sinfo) | {f"_{k}" for k in sinfo}
    np.testing.assert_array_equal(info["t"], [0.0, 0.0])
    assert info["_t"].dtype == bool and info["_t"].all()
    for _ in range(2):  # the second step ends the episode: both add status and verdict
        _, _, _, _, sinfo = single.step(np.zeros(1))
        _, _, _, trunc, info = venv.step(np.zeros((2, 1)))
        assert set(info) == set(sinfo) | {f"_{k}" for k in sinfo}
        assert all(info[f"_{k}"].all() for k in sinfo)
    assert trunc.all()
    _, _, _, _, info = venv.step(np.zeros((2, 1)))  # autoreset step: only t = 0 is reported
    np.testing.assert_array_equal(info["t"], [0.0, 0.0])
    assert info["_t"].all() and not info["_theta"].any()


def test_episode_verdict_in_info_single_and_vector():
    """A policy pinned at full pump speed is never an ``ok`` episode: the last step's info
    says ``saturated`` (single env; vector env with the ``_status`` mask)."""
    rig = _quiet_rig()
    n = 200
    env = eg.PositionTrackingEnv("sinusoidal", rig=rig, max_episode_steps=n)
    env.reset(seed=0)
    for _ in range(n):
        _, _, terminated, _, info = env.step(np.array([1.0], dtype=np.float32))
        if terminated:
            break
    assert info["status"] != "ok" and "saturated" in info["verdict"]
    venv = eg.PositionTrackingVectorEnv(2, "sinusoidal", rig=rig, max_episode_steps=n)
    venv.reset(seed=0)
    for k in range(n):
        _, _, term, trunc, info = venv.step(np.ones((2, 1), dtype=np.float32))
        if k < n - 1 and not term.any():
            assert "status" not in info
    assert info["_status"].all() and all(st != "ok" for st in info["status"])
    assert all("saturated" in m for m in info["verdict"])


def test_paper_disturbance_is_the_one_simulate_builds_ramped_over_the_episode():
    """One "paper" disturbance (ehra.scenario.DISTURBANCES): the env ramps the leakage over
    its episode as simulate ramps it over its run (it used a fixed 100 s before)."""
    from ehra.disturbances import paper_disturbance
    from ehra.params import to_dict

    n = 50
    env = eg.PositionTrackingEnv("sinusoidal", disturbance="paper", max_episode_steps=n)
    run = simulate("ehra-rig-v1", "pid", "sinusoidal", "paper", plant="design", duration=n * 1e-3)
    assert to_dict(env.params.disturbance) == run.meta["disturbance"]
    assert to_dict(env.params.disturbance) == to_dict(paper_disturbance(40.0, n * 1e-3))
    assert env.params.disturbance.leakage_ramp_time == pytest.approx(n * 1e-3)
    env.close()
    with pytest.raises(ehra.errors.ConfigError, match="paper"):
        eg.PositionTrackingEnv("sinusoidal", disturbance="papr")
    # the env takes a Scenario (a run description, as ehra run parses it) too
    from ehra.scenario import parse_scenario

    sc, _ = parse_scenario({"duration": n * 1e-3, "plant": "design", "case": "chirp", "disturbance": "paper"})
    env = eg.PositionTrackingEnv(scenario=sc)
    assert env.params.max_episode_steps == n and env.plant_name == "design"
    assert to_dict(env.params.disturbance) == to_dict(sc.disturbance) == run.meta["disturbance"]
    assert type(env.params.reference).__name__ == "Chirp"
    env.close()


def test_rewards_have_the_dtype_of_the_spaces():
    """float32 spaces: float32 rewards (SB3 / CleanRL buffers); float64 spaces: float64."""
    for dtype in (np.float32, np.float64):
        env = eg.PositionTrackingEnv(dtype=dtype, max_episode_steps=5)
        env.reset(seed=0)
        _, reward, _, _, _ = env.step(np.zeros(1, dtype))
        assert type(reward) is np.dtype(dtype).type
        venv = eg.PositionTrackingVectorEnv(num_envs=2, dtype=dtype, max_episode_steps=5)
        venv.reset(seed=0)
        _, rewards, _, _, _ = venv.step(np.zeros((2, 1), dtype))
        assert rewards.dtype == dtype


def test_ppo_example_trains_and_reports():
    """examples/ppo_tracking.py (CleanRL-style PPO in JAX + optax, float32 agent beside
    the float64 environment) runs end to end on a tiny budget: a cost per step within the
    reward's bounds for each training iteration and for the held-out policy, the zero
    command and the PID beside it; a bad argument exits 2. Its learning curve at full
    budget is measured, not tested (docs/interop.md, "Training an agent")."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("optax", reason="optax is not installed (extra ehra[tune])")
    script = Path(__file__).resolve().parents[1] / "examples" / "ppo_tracking.py"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, str(script), "--iterations", "2", "--envs", "2", "--episode-steps", "64"],
                         capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    costs = [float(c) for c in re.findall(r"mean cost per step (\S+),", out.stdout)]
    assert len(costs) == 2 and all(0.0 <= c <= 1.001 for c in costs), out.stdout
    policy = re.search(r"PPO policy \(mean action\) (\S+) / (\S+) mrad", out.stdout)
    zero = re.search(r"zero command +(\S+) / (\S+) mrad", out.stdout)
    pid = re.search(r"default PID .*/ (\S+) mrad", out.stdout)
    assert policy and zero and pid, out.stdout
    for value in (policy.group(1), zero.group(1)):
        assert 0.0 <= float(value) <= 1.001
    assert all(float(v) > 0 for v in (policy.group(2), zero.group(2), pid.group(1)))
    bad = subprocess.run([sys.executable, str(script), "--envs", "0"], capture_output=True, text=True, timeout=300,
                         env=env)
    assert bad.returncode == 2 and "--envs" in bad.stderr
