"""python-control bridge: linearisation against the analytic hydraulic mode, and the
nonlinear I/O system against ehra's own integrator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

control = pytest.importorskip("control", reason="python-control is not installed (extra ehra[control])")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import ehra  # noqa: E402
import ehra.control as ec  # noqa: E402
from ehra.plant import PlantInput, get_plant  # noqa: E402
from ehra.sim.integrators import integrate  # noqa: E402


def _analytic_poles(rig, theta):
    """Poles from the rig's raw parameters (not from DesignParams): 0 and the
    hydraulic mode with viscous and leakage damping."""
    a, fl, fr = rig.actuator, rig.fluid, rig.friction
    beta, da, j = rig.design_bulk_modulus(), a.displacement, a.inertia
    v1 = a.volume_1 + da * theta
    v2 = a.volume_2 - da * theta
    wh2 = beta * da**2 * (1 / v1 + 1 / v2) / j
    leak = beta * a.internal_leakage * (1 / v1 + 1 / v2)
    visc = fr.viscous / j
    hyd = np.roots([1.0, visc + leak, wh2 + visc * leak])
    return np.sort_complex(np.concatenate([[0.0], hyd]))


@pytest.mark.parametrize("theta", [0.0, 0.8, -1.5])
def test_linearized_poles_match_the_hydraulic_mode(theta):
    rig = ehra.get_preset("ehra-rig-v1")
    sys = ec.linearize("ehra-rig-v1", {"theta": theta, "load_torque": 40.0})
    assert isinstance(sys, control.StateSpace)
    assert sys.nstates == 3 and sys.ninputs == 3 and sys.noutputs == 5
    poles = np.sort_complex(sys.poles())
    expected = _analytic_poles(rig, theta)
    np.testing.assert_allclose(poles, expected, rtol=1e-10, atol=1e-12)
    # a lightly damped oscillatory mode near 115 rad/s at mid-stroke
    mode = expected[np.argmax(np.abs(expected))]
    wn = np.abs(mode)
    assert 50 < wn < 300
    zeta = -mode.real / wn
    assert 0 < zeta < 0.1


def test_linearization_varies_with_stiffer_oil_and_matches_python_control():
    rig = ehra.get_preset("ehra-rig-v1")
    stiff = dataclasses.replace(rig, fluid=dataclasses.replace(rig.fluid, bulk_modulus_design=2 * float(rig.design_bulk_modulus())))
    w1 = np.max(np.abs(ec.linearize(rig).poles()))
    w2 = np.max(np.abs(ec.linearize(stiff).poles()))
    assert w2 / w1 == pytest.approx(np.sqrt(2.0), rel=1e-4)
    # python-control's own (finite-difference) linearisation of the nonlinear system agrees
    op = ec.operating_point(rig, theta=0.3)
    nl = ec.plant_iosys(rig, "design")
    lin_pc = control.linearize(nl, op["x"], op["u"])
    lin = ec.linearize(rig, 0.3)
    np.testing.assert_allclose(lin_pc.A, lin.A, rtol=1e-5, atol=1e-6 * np.max(np.abs(lin.A)))
    np.testing.assert_allclose(lin_pc.B, lin.B, rtol=1e-5, atol=1e-6 * np.max(np.abs(lin.B)))
    # the operating point is an equilibrium
    f = get_plant("design").rhs(0.0, jnp.asarray(op["x"]), PlantInput(*op["u"]), rig)
    np.testing.assert_allclose(np.asarray(f), 0.0, atol=1e-9)


def test_operating_point_errors():
    with pytest.raises(ehra.ConfigError, match="unknown operating-point keys"):
        ec.linearize("ehra-rig-v1", {"angle": 0.1})
    with pytest.raises(ehra.ConfigError, match="unknown preset"):
        ec.linearize("no-such-rig")


def _ehra_open_loop(rig, plant, x0, u, duration):
    """ehra's own fixed-step integration (the rig's RK4 substeps per control period)."""
    model = get_plant(plant)
    dt = float(rig.control.sample_time)
    inp = PlantInput(u[0], u[1], u[2])

    @jax.jit
    def run(x0):
        def body(x, k):
            x1 = integrate(model.rhs, k * dt, x, inp, rig, dt, rig.control.substeps, rig.control.method)
            return x1, x1

        _, xs = jax.lax.scan(body, x0, jnp.arange(int(round(duration / dt))))
        return jnp.concatenate([x0[None], xs])

    return np.asarray(run(jnp.asarray(x0)))


@pytest.mark.parametrize("plant", ["design", "hifi"])
def test_iosys_response_matches_ehra(plant):
    rig = ehra.get_preset("ehra-rig-v1")
    model = get_plant(plant)
    sys = ec.plant_iosys("ehra-rig-v1", plant)
    assert isinstance(sys, control.NonlinearIOSystem)
    assert sys.state_labels == list(model.state_names)
    x0 = np.asarray(model.initial_state(rig, 0.0, 40.0))
    u = np.array([60.0, 40.0, 1.5])  # pump speed step (rad/s), nominal load, 1.5 x leakage
    duration = 0.1
    xs = _ehra_open_loop(rig, plant, x0, u, duration)
    t = np.arange(xs.shape[0]) * float(rig.control.sample_time)
    resp = control.input_output_response(
        sys, t, np.tile(u[:, None], (1, t.size)), x0, return_states=True,
        solve_ivp_method="LSODA", solve_ivp_kwargs={"rtol": 1e-10, "atol": 1e-12},
    )
    theta = resp.outputs[0]
    assert np.ptp(xs[:, 0]) > 0.05  # it moves
    np.testing.assert_allclose(theta, xs[:, 0], rtol=0, atol=1e-7)
    np.testing.assert_allclose(resp.states[1], xs[:, 1], rtol=0, atol=1e-5 * np.max(np.abs(xs[:, 1])))
    # outputs: p1 from the plant's outputs
    y_end = model.outputs(jnp.asarray(xs[-1]), PlantInput(*u), rig)
    assert resp.outputs[2][-1] == pytest.approx(float(y_end["p1"]), rel=1e-6)


def test_one_naming_and_python_control_argument_order():
    rig = ehra.get_preset("ehra-rig-v1")
    nl = ec.plant_iosys(rig, "design")
    lin = ec.linearize(rig, 0.3)
    assert nl.input_labels == lin.input_labels == ["pump_speed", "load_torque", "leakage_factor"]
    assert nl.output_labels == lin.output_labels == ["theta", "omega", "p1", "p2", "dp"]
    assert ec.plant_iosys(rig, "hifi").input_labels == nl.input_labels
    # linearize(rig, xeq, ueq) as control.linearize(sys, xeq, ueq), at a point off equilibrium too
    x, u = np.array([0.3, 0.2, 350.0]), np.array([10.0, 35.0, 1.3])
    ours, theirs = ec.linearize(rig, x, u), control.linearize(nl, x, u)
    for m in "ABCD":
        a, b = getattr(ours, m), getattr(theirs, m)
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * max(np.max(np.abs(a)), 1.0))
    # ehra 0.1's spellings still work and agree
    op = ec.operating_point(rig, theta=0.3)
    np.testing.assert_array_equal(ec.linearize(rig, op["x"], op["u"]).A, lin.A)
    np.testing.assert_array_equal(ec.linearize(rig, operating_point={"theta": 0.3}).A, lin.A)
    with pytest.raises(ehra.ConfigError, match="give ueq"):
        ec.linearize(rig, x)


def test_pid_as_python_control_system_has_the_analytic_transfer_function():
    rig = ehra.get_preset("ehra-rig-v1")
    pid = ec.controller_iosys("pid", rig)
    assert pid.dt == float(rig.control.sample_time) and pid.output_labels == ["pump_speed"]
    lin = control.linearize(pid, pid.x0, np.zeros(pid.ninputs))
    spec = ehra.controllers.get_controller("pid")
    g = spec.make_params(rig, ehra.controllers.make_gains(spec), None).gains  # the rig-resolved gains
    dt = float(rig.control.sample_time)
    for z in (np.exp(1j * 0.01), np.exp(1j * 0.7), 1.3):
        # u/e of u = kp e + ki dt z/(z-1) e + kd (z-1)/((tf+dt) z - tf) e, e = r - theta
        c = g.kp + g.ki * dt * z / (z - 1) + g.kd * (z - 1) / ((g.tf + dt) * z - g.tf)
        h = lin(z)  # (1, 8)
        assert h[0, 0] == pytest.approx(c, rel=1e-9)  # from r
        assert h[0, 4] == pytest.approx(-c, rel=1e-9)  # from the measured angle


@pytest.mark.parametrize("controller, n", [("pid", 200), ("ibsoc", 30)])
def test_closed_loop_built_in_python_control_equals_simulate(controller, n):
    """Plant and controller interconnected by python-control through their shared signal
    names reproduce ehra.sim.simulate on the design rig (ideal sensors)."""
    from ehra.references import paper_case, sample
    from ehra.sim import simulate

    rig = ehra.get_preset("ehra-rig-v1-design")
    plant = ec.plant_iosys(rig, "design", dt=True)
    ctrl = ec.controller_iosys(controller, rig, period=2.0)
    loop = control.interconnect([plant, ctrl], inputs=["r", "r1", "r2", "r3", "load_torque", "leakage_factor"],
                                outputs=["theta", "pump_speed"], check_unused=False)
    t = np.arange(n) * float(rig.control.sample_time)
    ref = sample(paper_case("sinusoidal"), t)
    inputs = np.vstack([*(np.asarray(v) for v in ref), np.full(n, 40.0), np.ones(n)])
    x0 = np.concatenate([np.asarray(get_plant("design").initial_state(rig, 0.0, 40.0)), ctrl.x0])
    resp = control.input_output_response(loop, t, inputs, x0)
    native = simulate(rig, controller, "sinusoidal", plant="design", duration=n * float(rig.control.sample_time))
    assert np.ptp(native.signals["u"]) > 1.0
    np.testing.assert_allclose(resp.outputs[0], native.signals["theta"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(resp.outputs[1], native.signals["u"], rtol=0, atol=1e-9)
