"""Physics of the plants against analytic results and conservation laws."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehra
from ehra.params import Effects
from ehra.plant import PlantInput, get_plant
from ehra.plant import hifi
from ehra.sim.integrators import integrate

from helpers import open_loop

HIFI = get_plant("hifi")
DESIGN = get_plant("design")


def _rig(**component_changes):
    rig = ehra.get_preset("ehra-rig-v1")
    for comp, changes in component_changes.items():
        rig = dataclasses.replace(rig, **{comp: dataclasses.replace(getattr(rig, comp), **changes)})
    return rig


def test_hydraulic_natural_frequency():
    """Undamped, leak-free, linearised: w_n = sqrt(beta D_a^2 (1/V1 + 1/V2) / J) within 1 %."""
    rig = _rig(friction={"viscous": 0.0}, actuator={"internal_leakage": 0.0, "external_leakage": 0.0})
    rig = dataclasses.replace(rig, effects=Effects.none())
    a, beta = rig.actuator, rig.design_bulk_modulus()
    wn = np.sqrt(beta * a.displacement**2 * (1 / a.volume_1 + 1 / a.volume_2) / a.inertia)
    # small pressure imbalance, no pump flow, no load: free oscillation about theta = 0
    x0 = [0.0, 0.0, 2.0e6 + 1.0e4, 2.0e6, 0.0]
    xs = np.asarray(open_loop(HIFI, rig, x0, lambda k: 0.0, n_steps=2000))
    omega = xs[:, 1]
    t = np.arange(omega.size) * 1e-3
    s = np.sign(omega)
    idx = np.nonzero(s[1:] * s[:-1] < 0)[0]
    # linear interpolation of the zero crossings
    tz = t[idx] - omega[idx] * (t[idx + 1] - t[idx]) / (omega[idx + 1] - omega[idx])
    period = 2 * np.mean(np.diff(tz))
    w_meas = 2 * np.pi / period
    assert len(tz) > 20
    assert abs(w_meas / wn - 1) < 0.01, (w_meas, wn)


def test_locked_rotor_steady_pressure():
    """Locked rotor, constant pump speed: dp = D_p w / (C_pump + C_il) within 0.5 %.

    The rotor is held by the largest plausible inertia and viscous friction (1e6 each,
    ehra.params.PLAUSIBLE): its swept flow is then below 1e-5 of the pump's."""
    rig = _rig(actuator={"inertia": 1e6, "internal_leakage": 2e-11, "external_leakage": 0.0},
               friction={"viscous": 1e6})
    rig = dataclasses.replace(rig, effects=dataclasses.replace(Effects.none(), pump_leakage=True))
    w = 20.0
    x0 = [0.0, 0.0, 1.0e6, 1.0e6, 0.0]
    xs = np.asarray(open_loop(HIFI, rig, x0, lambda k: w, n_steps=40000))
    dp = xs[-1, 2] - xs[-1, 3]
    expected = rig.pump.displacement * w / (rig.pump.leakage_coefficient + rig.actuator.internal_leakage)
    assert abs(rig.actuator.displacement * xs[-1, 1]) < 1e-5 * rig.pump.displacement * w  # really locked
    assert abs(dp / expected - 1) < 0.005, (dp, expected)


def test_volume_balance():
    """Constant bulk modulus, valves shut: pump volume = swept + compressed + leaked (1e-6)."""
    rig = dataclasses.replace(
        ehra.get_preset("ehra-rig-v1"),
        effects=Effects(entrained_air=False, check_valves=False, relief_valves=False, drive=False),
    )
    beta = rig.design_bulk_modulus()
    da = rig.actuator.displacement
    dt, nsub, n = 1e-3, 10, 10000

    def aug_rhs(t, z, u, rig):
        x = z[:5]
        dx = hifi.rhs(t, x, u, rig)
        q = hifi.flows(x, u, rig)
        return jnp.concatenate(
            [dx, jnp.stack([q["pump"], q["internal"] + q["ext1"], x[2] * x[1], -q["internal"] + q["ext2"], x[3] * x[1]])]
        )

    def u_of_k(k):
        return 60.0 * jnp.sin(2 * jnp.pi * 0.7 * k * dt) + 8.0

    @jax.jit
    def go(z0):
        def body(z, k):
            return integrate(aug_rhs, k * dt, z, PlantInput(u_of_k(k), 40.0, 1.0), rig, dt, nsub), None

        z, _ = jax.lax.scan(body, z0, jnp.arange(n))
        return z

    x0 = HIFI.initial_state(rig, 0.0, 40.0)
    z0 = jnp.concatenate([x0, jnp.zeros(5)])
    z = np.asarray(go(z0))
    th0, th = 0.0, z[0]
    v1 = lambda th: rig.actuator.volume_1 + da * th  # noqa: E731
    v2 = lambda th: rig.actuator.volume_2 - da * th  # noqa: E731
    pump = z[5]
    # chamber 1: int Q_p = swept + int V1 dP1/beta + leaked, with int V dP = [V P] - D_a int P w
    swept = da * (th - th0)
    comp1 = (v1(th) * z[2] - v1(th0) * float(x0[2]) - da * z[7]) / beta
    res1 = pump - (swept + comp1 + z[6])
    # chamber 2: int Q_p = swept - int V2 dP2/beta - (int Q_il... ) : -Q_p + Q_il - Q_e2 = V2 P2'/beta - D_a w
    comp2 = (v2(th) * z[3] - v2(th0) * float(x0[3]) + da * z[9]) / beta
    res2 = pump - (swept - comp2 - z[8])
    scale = abs(swept) + abs(comp1) + abs(z[6]) + abs(pump)
    assert abs(res1) / scale < 1e-6, (res1, scale)
    assert abs(res2) / scale < 1e-6, (res2, scale)
    assert abs(pump) > 1e-7  # the pump really moved oil


def test_hifi_all_effects_off_equals_design(design_rig):
    """With every extra effect off the high-fidelity plant is the design model (1e-9)."""
    from ehra.sim import simulate

    kw = dict(controller="pid", reference="sinusoidal", duration=5.0)
    a = simulate(design_rig, plant="hifi", **kw)
    b = simulate(design_rig, plant="design", **kw)
    for name in ("theta", "omega"):
        scale = np.max(np.abs(b.signals[name]))
        assert np.max(np.abs(a.signals[name] - b.signals[name])) <= 1e-9 * scale, name
    dpa = a.signals["p1"] - a.signals["p2"]
    dpb = b.signals["p1"] - b.signals["p2"]
    assert np.max(np.abs(dpa - dpb)) <= 1e-9 * np.max(np.abs(dpb))


def test_rhs_equals_design_model_pointwise(design_rig):
    """Same right-hand side at random states (theta, omega, dp) and inputs."""
    rng = np.random.default_rng(1)
    p = design_rig.design()
    for _ in range(20):
        th, w, dp = rng.uniform(-1.5, 1.5), rng.uniform(-3, 3), rng.uniform(-5e6, 5e6)
        u = PlantInput(rng.uniform(-300, 300), rng.uniform(-50, 50), rng.uniform(0.5, 3))
        xh = jnp.array([th, w, 1e6 + dp, 1e6, 0.0])
        dh = np.asarray(HIFI.rhs(0.0, xh, u, design_rig))
        dd = np.asarray(DESIGN.rhs(0.0, jnp.array([th, w, p.scale * dp]), u, design_rig))
        np.testing.assert_allclose(dh[:2], dd[:2], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(p.scale * (dh[2] - dh[3]), dd[2], rtol=1e-11)


def test_bulk_modulus_with_air_falls_at_low_pressure(rig):
    b = lambda p: float(hifi.bulk_modulus(jnp.asarray(p), rig))  # noqa: E731
    assert b(0.0) < 0.3 * b(10e6)
    assert b(1e6) < b(2e6) < b(5e6) < b(20e6) < rig.fluid.bulk_modulus_liquid
    # air-free limit: the liquid modulus
    no_air = dataclasses.replace(rig, fluid=dataclasses.replace(rig.fluid, air_fraction=0.0))
    assert abs(float(hifi.bulk_modulus(jnp.asarray(5e6), no_air)) / rig.fluid.bulk_modulus_liquid - 1) < 1e-12


def test_valves_and_friction_characteristics(rig):
    q = lambda p: float(hifi.check_valve_flow(jnp.asarray(p), rig))  # noqa: E731
    pc = rig.valves.charge_pressure
    assert q(pc) == 0.0 and q(pc - 2.9e4) == 0.0 and q(pc - 0.1e6) > 0.0
    # fully open: orifice law with the full area
    full = rig.valves.discharge_coefficient * rig.check_valve_area() * np.sqrt(2 * 2e5 / rig.fluid.density)
    assert abs(q(pc - 2e5) / full - 1) < 1e-3
    rq = lambda dp: float(hifi.relief_flow(jnp.asarray(dp), rig))  # noqa: E731
    assert rq(20.9e6) == 0.0 and rq(-20.9e6) == 0.0
    assert abs(rq(22e6) / rig.relief_flow_rating() - 1) < 1e-12
    assert rq(-21.5e6) == -rq(21.5e6) < 0
    f = lambda w: float(hifi.friction_torque(jnp.asarray(w), rig))  # noqa: E731
    assert f(0.0) == 0.0
    assert abs(f(1.0) - (rig.friction.coulomb + rig.friction.viscous)) < 1e-3  # far above Stribeck
    assert f(0.03) > f(1.0) - rig.friction.viscous * 1.0  # Stribeck hump above Coulomb
    assert f(-0.5) == -f(0.5)


def test_drive_lag_and_limits(rig):
    x = jnp.array([0.0, 0.0, 1e6, 1e6, 0.0])
    d = np.asarray(HIFI.rhs(0.0, x, PlantInput(1000.0, 0.0, 1.0), rig))
    assert d[4] == pytest.approx(rig.drive.accel_limit)  # acceleration-limited
    d = np.asarray(HIFI.rhs(0.0, x, PlantInput(10.0, 0.0, 1.0), rig))
    assert d[4] == pytest.approx(10.0 / rig.drive.time_constant)  # first-order lag


def test_end_stops_hold(rig):
    """Driving into the end stop at full pump speed: the angle stays near theta_max."""
    from ehra.sim import simulate
    from ehra.references import Sine

    res = simulate(rig, "pid", Sine(amplitude=1.99, frequency=0.05), duration=8.0,
                   gains={"kp": 2000.0, "ki": 0.0, "kd": 0.0}, allow_infeasible=True)
    assert res.first_bad_step < 0  # finite (the verdict rightly fails this pinned, high-gain run)
    assert np.max(res.signals["theta"]) < rig.actuator.theta_max + 0.02


def test_pressures_stay_positive_with_valves(rig):
    """Aggressive motion: check valves keep both chambers above zero gauge pressure."""
    from ehra.sim import simulate

    res = simulate(rig, "pid", "multistep", "paper", duration=12.0, gains={"kp": 600.0, "ki": 0.0})
    assert res.success
    assert np.min(res.signals["p1"]) > 0 and np.min(res.signals["p2"]) > 0
    assert np.max(res.signals["p1"] - res.signals["p2"]) < rig.valves.relief_crack + rig.valves.relief_range


def test_nonfinite_state_is_reported_not_silent():
    """An unstable integration (RK4 far outside its stability region) is flagged."""
    from ehra.errors import SimulationError
    from ehra.sim import simulate

    rig = ehra.get_preset("ehra-rig-v1")
    rig = dataclasses.replace(rig, control=dataclasses.replace(rig.control, sample_time=5e-2, substeps=1))
    res = simulate(rig, "pid", "sinusoidal", duration=5.0)
    assert not res.success
    assert "non-finite" in res.message
    with pytest.raises(SimulationError, match="non-finite"):
        simulate(rig, "pid", "sinusoidal", duration=5.0, raise_on_nonfinite=True)
