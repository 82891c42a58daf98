"""One closed-loop transition (ehra.sim.step.period) behind every entry point.

One Scenario with an extra transport delay of three control steps runs through
``simulate`` (the scan loop), the Gymnasium environment driven by the same controller's
commands, the FMU loop (the test-fixture FMU of the design model) and the linearisation
of ``margins``; each must honour the delay: the first three agree with ``simulate``
sample by sample (and differ from the run without delay, so that a dropped delay
fails), margins' phase margin drops by exactly the delay's phase ``w_gc d dt`` at an
unchanged gain crossover (a pure delay has gain 1). Fields a loop cannot honour are
refused with an error naming them.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import ehra
from ehra.controllers import get_controller, make_gains
from ehra.params import replace_path
from ehra.references import evaluate
from ehra.scenario import Scenario
from ehra.sensors import Obs
from ehra.sim import simulate

DELAY = 3
N = 300  # control steps (0.3 s)
HERE = Path(__file__).resolve().parent

# the design model with the fixture FMU's built-in bulk modulus, sensors without noise
# (the environment draws its own noise from reset(seed=))
_rig = replace_path(ehra.get_preset("ehra-rig-v1-design"), "fluid.bulk_modulus_design", 0.8e9)
RIG = dataclasses.replace(_rig, sensors=dataclasses.replace(_rig.sensors, noise=False))


def _scenario(delay_steps=DELAY, **kw):
    return Scenario(rig=RIG, reference="sinusoidal", disturbance=None, gains=None, controller="pid", plant="design",
                    duration=N * 1e-3, delay_steps=delay_steps, **kw)


_RUNS = {}


def _simulated(delay_steps):
    if delay_steps not in _RUNS:
        sc = _scenario(delay_steps)
        _RUNS[delay_steps] = simulate(sc.rig, sc.controller, sc.reference, plant=sc.plant, duration=sc.duration,
                                      delay_steps=sc.delay_steps)
    return _RUNS[delay_steps]


def test_the_delay_changes_the_run():
    """The check below can fail: a delay of three steps moves the trajectory."""
    a, b = _simulated(0), _simulated(DELAY)
    assert np.max(np.abs(a.signals["theta"] - b.signals["theta"])) > 1e-4
    assert b.meta["delay_steps"] == DELAY


def test_gym_env_honours_the_scenarios_delay():
    gym = pytest.importorskip("ehra.gym", reason="Gymnasium is not installed (extra ehra[gym])")
    ref_run = _simulated(DELAY)
    env = gym.PositionTrackingEnv(scenario=_scenario(), dtype=np.float64)
    assert env.delay_steps == DELAY and env.params.max_episode_steps == N
    spec = get_controller("pid")
    cp = spec.make_params(RIG, make_gains(spec, {}), 2.0)
    step, ev = jax.jit(spec.step), jax.jit(evaluate)
    c = spec.init(cp)
    obs, _ = env.reset(seed=0)
    wmax = float(RIG.drive.speed_limit)
    us, thetas = [], []
    for k in range(N):
        t = k * 1e-3
        u, c = step(c, Obs(t, obs[0], obs[1], obs[2], obs[3]), ev(env.params.reference, t), cp)
        us.append(float(u))
        obs, _, terminated, _, info = env.step(np.array([float(u) / wmax]))
        assert not terminated
        thetas.append(info["theta"])
    np.testing.assert_allclose(us, ref_run.signals["u"], rtol=0, atol=1e-9 * wmax)
    np.testing.assert_allclose(thetas[:-1], ref_run.signals["theta"][1:], rtol=0, atol=1e-10)
    # the vector environment composes the same period
    venv = gym.PositionTrackingVectorEnv(num_envs=2, scenario=_scenario(), dtype=np.float64)
    vobs, _ = venv.reset(seed=0)
    for u in us[:20]:
        vobs, _, _, _, vinfo = venv.step(np.full((2, 1), u / wmax))
    np.testing.assert_allclose(vinfo["theta"], ref_run.signals["theta"][20], rtol=0, atol=1e-10)


def test_gym_refuses_what_it_cannot_honour():
    gym = pytest.importorskip("ehra.gym", reason="Gymnasium is not installed (extra ehra[gym])")
    with pytest.raises(ehra.ConfigError, match=r"scenario.x0 = .*expected x0 = None"):
        gym.PositionTrackingEnv(scenario=_scenario(x0=(0.0, 0.0, 0.0, 0.0)))
    with pytest.raises(ehra.ConfigError, match="delay_steps = -1"):
        gym.PositionTrackingEnv(delay_steps=-1)


def _fixture_fmu(tmp_path_factory):
    pytest.importorskip("fmpy", reason="FMPy is not installed (extra ehra[fmi])")
    spec = importlib.util.spec_from_file_location("fmu_fixture_build", HERE / "fixtures" / "fmu" / "build.py")
    build = sys.modules.get("fmu_fixture_build")
    if build is None:
        build = importlib.util.module_from_spec(spec)
        sys.modules["fmu_fixture_build"] = build
        spec.loader.exec_module(build)
    if build.compiler() is None:
        pytest.skip("gcc not found: the test-fixture FMU cannot be built")
    d = tmp_path_factory.mktemp("fmu-delay")
    build.build_fmu(d / "design.fmu", ("cs",))
    return d / "design.fmu"


FMU_MAP = {
    "fmu": {"interface": "co-simulation"},
    "inputs": {"pump_speed": {"name": "pump_speed"}, "load_torque": {"name": "load_torque"},
               "leakage_factor": {"name": "leakage_factor"}},
    "outputs": {"theta": {"name": "theta"}, "omega": {"name": "omega"}, "p1": {"name": "p1"}, "p2": {"name": "p2"}},
}


def test_fmu_loop_honours_the_scenarios_delay(tmp_path_factory):
    fmu = _fixture_fmu(tmp_path_factory)
    from ehra.interop import simulate_fmu

    ref_run = _simulated(DELAY)
    res = simulate_fmu(fmu, FMU_MAP, _scenario())
    assert res.meta["delay_steps"] == DELAY
    np.testing.assert_allclose(res.signals["theta"], ref_run.signals["theta"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.signals["u"], ref_run.signals["u"], rtol=0, atol=1e-6)
    # store_every is honoured too (the scores see every sample)
    thin = simulate_fmu(fmu, FMU_MAP, _scenario(store_every=10))
    np.testing.assert_array_equal(thin.signals["theta"], res.signals["theta"][::10])
    assert thin.metrics["rmse_rad"] == res.metrics["rmse_rad"]
    with pytest.raises(ehra.ConfigError, match=r"theta0 = 0.1: an FMU plant starts from its own initial state"):
        simulate_fmu(fmu, FMU_MAP, _scenario(theta0=0.1))


def test_margins_linearise_the_period_with_its_delay():
    """A pure delay of d samples keeps the gain crossover and removes ``w_gc d dt`` rad of
    phase margin: the linearised period carries the delay queue."""
    from ehra.margins import margins

    m0 = margins(RIG, "pid", delay_steps=0)
    dt = float(RIG.control.sample_time)
    for d in (DELAY, 20):
        md = margins(RIG, "pid", delay_steps=d)
        assert md["w_gc"] == pytest.approx(m0["w_gc"], rel=1e-3)
        # the crossover is read on a grid (ehra.margins.N_FREQ): its phase to about 1e-3 rel
        assert m0["pm_deg"] - md["pm_deg"] == pytest.approx(np.rad2deg(m0["w_gc"] * d * dt), rel=1e-2)
    assert m0["pm_deg"] - md["pm_deg"] > 2.0  # 20 steps: 2.8 deg, far above the tolerance
