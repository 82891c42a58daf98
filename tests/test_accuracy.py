"""The default integrator against a tight-tolerance scipy reference, closed loop.

Reference: ``solve_ivp(method="Radau", rtol=1e-10)`` restarted at every control step
(the input is held between samples, so each interval is a smooth IVP), with the same
PID computing the command from the reference solution's own state.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import ehra
from ehra.controllers import get_controller, make_gains
from ehra.disturbances import Disturbance
from ehra.plant import PlantInput, get_plant
from ehra.references import evaluate, paper_case
from ehra.sensors import Obs
from ehra.sim import simulate

DURATION = 4.0  # two periods of the 0.5-Hz sine


def _reference_run(rig, plant_name, reference, n_steps):
    plant = get_plant(plant_name)
    spec = get_controller("pid")
    params = spec.make_params(rig, make_gains(spec), None)
    step = spec.step
    dt = float(rig.control.sample_time)
    tl = float(rig.load.torque)

    jac_fn = jax.jit(jax.jacfwd(lambda x, u: plant.rhs(0.0, x, PlantInput(u, tl, 1.0), rig)))
    rhs_fn = jax.jit(lambda x, u: plant.rhs(0.0, x, PlantInput(u, tl, 1.0), rig))
    @jax.jit
    def control(state, x, t):
        true = plant.outputs(x, PlantInput(0.0, tl, 1.0), rig)
        obs = Obs(t, true["theta"], true["omega"], true["p1"], true["p2"])
        return step(state, obs, evaluate(reference, t), params)

    def f(t, y, u):
        return np.asarray(rhs_fn(y, u))

    def jac(t, y, u):
        return np.asarray(jac_fn(y, u))

    x = np.asarray(plant.initial_state(rig, 0.0, tl), float)
    # absolute tolerance: 1e-10 of each state's scale (rad, rad/s, Pa or rad/s^2, rad/s)
    scales = {"design": [1.0, 10.0, 1e4], "hifi": [1.0, 10.0, 1e7, 1e7, 300.0]}[plant_name]
    atol = 1e-10 * np.asarray(scales)
    state = spec.init(params)
    xs = [x]
    for k in range(n_steps):
        t = k * dt
        u, state = control(state, x, t)
        u = float(u)
        sol = solve_ivp(f, (t, t + dt), x, method="Radau", rtol=1e-10, atol=atol,
                        jac=jac, args=(u,))
        assert sol.success, sol.message
        x = sol.y[:, -1]
        xs.append(x)
    return np.array(xs)


@pytest.mark.slow
@pytest.mark.parametrize("plant_name", ["design", "hifi"])
def test_rk4_against_radau_closed_loop(plant_name):
    rig = ehra.get_preset("ehra-rig-v1")
    rig = dataclasses.replace(rig, sensors=dataclasses.replace(rig.sensors, quantise=False, noise=False))
    reference = paper_case("sinusoidal")
    dt = float(rig.control.sample_time)
    n = int(round(DURATION / dt))
    ref = _reference_run(rig, plant_name, reference, n)
    res = simulate(rig, "pid", reference, Disturbance(), plant=plant_name, duration=DURATION)
    theta_ref = ref[:-1, 0]
    err_theta = np.max(np.abs(res.signals["theta"] - theta_ref))
    if plant_name == "hifi":
        p = np.stack([res.signals["p1"], res.signals["p2"]])
        pr = ref[:-1, 2:4].T
    else:
        scale = rig.design().scale
        p = (res.signals["p1"] - res.signals["p2"])[None]
        pr = (ref[:-1, 2] / scale)[None]
    err_p = np.max(np.abs(p - pr)) / np.max(np.abs(pr))
    print(f"{plant_name}: max angle error {err_theta:.3e} rad, max pressure error {err_p:.3e} (relative)")
    assert err_theta < 1e-6
    assert err_p < 1e-5
