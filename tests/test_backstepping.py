"""IBSC / IBSOC: Lyapunov decrease on the design model, projection, all study cases."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ehra  # noqa: F401
from ehra.controllers import get_controller, make_gains
from ehra.controllers import backstepping as bs
from ehra.disturbances import Disturbance
from ehra.errors import ConfigError
from ehra.presets import get_preset
from ehra.references import CASES, Ref, Sine, paper_case, sample
from ehra.sensors import Obs
from ehra.sim import simulate, simulate_batch

RIG = get_preset("ehra-rig-v1")


# --- V3 of the paper is non-increasing on the exact design model ------------------


def _design_rig():
    rig = get_preset("ehra-rig-v1-design")
    return dataclasses.replace(
        rig,
        sensors=dataclasses.replace(rig.sensors, speed_source="true"),
        control=dataclasses.replace(rig.control, sample_time=1e-4, substeps=2),
    )


V3_GAINS = dict(state_source="measured", dob=True, adapt=True, ilc="off", include_pump_leakage=False)
THETA0 = [0.004, -0.006, 0.002]  # initial errors (r(0) = 0) small enough that u never saturates


def test_lyapunov_v3_non_increasing_on_design_model():
    rig = _design_rig()
    ref = Sine(amplitude=0.5, frequency=0.5)
    res = simulate_batch(rig, "ibsoc", ref, None, plant="design", gains=V3_GAINS, duration=0.3, theta0s=THETA0)
    spec = get_controller("ibsoc")
    g = spec.make_params(rig, make_gains(spec, V3_GAINS), None).gains  # rig-resolved gains
    p = rig.design()
    s = res.signals
    t = s["t"][0]
    rr = sample(ref, t)
    r, r1, r2 = (np.asarray(a) for a in (rr.r, rr.r1, rr.r2))
    b = p.viscous / p.inertia
    d_true = -rig.load.torque / p.inertia
    th, w = s["theta"], s["omega"]
    x3 = p.scale * (s["p1"] - s["p2"])
    d_hat = s["ctrl_d_hat"]
    eta_err = 1.0 - s["ctrl_kl_hat"] / p.k_l
    # the paper's error variables, recomputed here from the true states
    z1 = th - r
    z2 = w - (r1 - g.k1 * z1)
    a3 = -z1 - g.k2 * z2 + b * w - d_hat + r2 - g.k1 * (w - r1)
    z3 = x3 - a3
    vz = 0.5 * (z1**2 + z2**2 + z3**2)
    v3 = vz + (d_true - d_hat) ** 2 / (2 * g.l) + eta_err**2 / (2 * g.gamma_a)
    assert np.all(res.metrics["saturated_frac"] == 0.0)
    for i in range(len(THETA0)):
        v = v3[i]
        rise = np.max(np.diff(v)) / v[0]
        assert rise <= 1e-6, f"theta0 = {THETA0[i]}: V3 rises by {rise:.3e} V3(0) in one sample"
        # the tracking part converges (at the pace of the adaptation: the k_l error left
        # by the start-up transient keeps z3 ~ f k_l~ x3 / k3 until eta recovers); the
        # parameter error itself is only guaranteed bounded, so V3 levels off
        assert vz[i, -1] < 1e-3 * v[0], (vz[i, -1], v[0])
        assert v[-1] < v[0]


# --- projection of the leakage estimate ---------------------------------------------

_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_big = st.floats(min_value=-1e12, max_value=1e12, allow_nan=False)


_N_SEQ = 32  # fixed length: one compiled program for every example


@jax.jit
def _kl_sequence(params, arr):
    spec = get_controller("ibsoc")

    def body(state, row):
        obs = Obs(t=0.0, theta=row[0] * 1e-9, omega=row[1] * 1e-9, p1=row[2], p2=row[3])
        ref = Ref(r=row[4] * 1e-9, r1=row[5] * 1e-9, r2=row[4], r3=row[5])
        _, state = spec.step(state, obs, ref, params)
        return state, state.eta * params.kl_nom

    return jax.lax.scan(body, spec.init(params), arr)[1]


@settings(max_examples=40, deadline=None)
@given(
    seq=st.lists(st.tuples(_big, _big, _floats, _floats, _big, _big), min_size=_N_SEQ, max_size=_N_SEQ),
    gamma=st.sampled_from([1e-5, 1.0, 1e6]),
)
def test_projection_keeps_kl_hat_in_bounds(seq, gamma):
    spec = get_controller("ibsoc")
    gains = make_gains(spec, {"gamma_a": gamma, "ilc": "off"})
    params = spec.make_params(RIG, gains, None)
    lo, hi = float(gains.eta_min * params.kl_nom), float(gains.eta_max * params.kl_nom)
    kl = np.asarray(_kl_sequence(params, jnp.asarray(np.array(seq, dtype=float))))
    assert np.all(np.isfinite(kl))
    assert np.all(kl >= lo * (1 - 1e-12)) and np.all(kl <= hi * (1 + 1e-12))


def test_unknown_gain_and_bad_bounds_are_errors():
    spec = get_controller("ibsoc")
    with pytest.raises(ConfigError, match="k4"):
        make_gains(spec, {"k4": 1.0})
    with pytest.raises(ConfigError, match="eta_max"):
        spec.make_params(RIG, make_gains(spec, {"eta_min": 2.0, "eta_max": 1.5}), None)


def test_alpha3_dot_is_the_exact_time_derivative():
    # along a smooth trajectory of the model with d_hat constant, the jvp equals the
    # numerical derivative of alpha3(t) (a check of the analytic tangents)
    k1, k2, b = 40.0, 60.0, 5.0
    tt = jnp.linspace(0.0, 1.0, 2001)
    x1 = jnp.sin(3 * tt)
    x2 = 3 * jnp.cos(3 * tt)
    x3 = -9 * jnp.sin(3 * tt) + b * x2 - 7.0  # so that x2' = x3 - b x2 + d_hat with d_hat = 7
    r = 0.2 * jnp.sin(2 * tt)
    a = jax.vmap(lambda *z: bs.alpha3(*z, k1, k2, b))(x1, x2, 7.0 + 0 * tt, r, 0.4 * jnp.cos(2 * tt), -0.8 * jnp.sin(2 * tt))
    num = np.gradient(np.asarray(a), np.asarray(tt))
    _, jv = jax.vmap(
        lambda y1, y2, y3, t_: jax.jvp(
            lambda a1, a2, r0, q1, q2: bs.alpha3(a1, a2, 7.0, r0, q1, q2, k1, k2, b),
            (y1, y2, 0.2 * jnp.sin(2 * t_), 0.4 * jnp.cos(2 * t_), -0.8 * jnp.sin(2 * t_)),
            (y2, y3 - b * y2 + 7.0, 0.4 * jnp.cos(2 * t_), -0.8 * jnp.sin(2 * t_), -1.6 * jnp.cos(2 * t_)),
        )
    )(x1, x2, x3, tt)
    np.testing.assert_allclose(np.asarray(jv)[5:-5], num[5:-5], rtol=1e-4, atol=1e-3)


# --- every study case runs (both controllers, hifi, disturbed) ----------------------

DUR = 3.0
DIST = Disturbance(
    step_times=(1.0, 2.0), step_values=(20.0, -20.0), sine_amplitude=5.0, sine_frequency=3.17,
    noise_std=1.0, noise_bandwidth=100.0, leakage_start=1.0, leakage_end=2.0, leakage_ramp_time=DUR,
)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("controller", ["ibsc", "ibsoc"])
def test_study_cases_run_within_limits(controller, case):
    res = simulate(RIG, controller, paper_case(case), DIST, plant="hifi", duration=DUR, seed=0)
    s = res.signals
    assert res.success, res.message
    for k in ("theta", "p1", "p2", "u", "ctrl_d_hat", "ctrl_kl_hat", "ctrl_u_ff"):
        assert np.all(np.isfinite(s[k])), k
    assert max(s["p1"].max(), s["p2"].max()) < 22e6
    assert np.max(np.abs(s["u"])) <= RIG.drive.speed_limit * (1 + 1e-12)
    for k in ("theta_hat", "omega_hat", "a34_hat", "d_hat", "kl_hat", "u_ff"):
        assert f"ctrl_{k}" in s
    late = s["t"] > 0.5
    assert np.max(np.abs(s["ref"] - s["theta"])[late]) < 0.05


@pytest.mark.parametrize("controller", ["ibsc", "ibsoc"])
def test_step_is_differentiable_and_vmappable(controller):
    spec = get_controller(controller)
    gains = make_gains(spec, {})
    params = spec.make_params(RIG, gains, 2.0)
    gains = params.gains  # the rig-resolved gains (defaults None -> rule values)
    state = spec.init(params)
    obs = Obs(t=0.0, theta=0.01, omega=0.2, p1=4.6e6, p2=0.5e6)
    ref = Ref(r=0.0, r1=1.0, r2=0.0, r3=-5.0)

    def u_of(k1):
        p = dataclasses.replace(params, gains=dataclasses.replace(gains, k1=k1))
        u, _ = spec.step(state, obs, ref, p)
        return u

    du = jax.jit(jax.grad(u_of))(100.0)
    u_of = jax.jit(u_of)
    fd = (u_of(100.0 + 1e-4) - u_of(100.0 - 1e-4)) / 2e-4
    assert np.isfinite(float(du)) and float(du) == pytest.approx(float(fd), rel=1e-5)
    us = jax.vmap(u_of)(jnp.array([50.0, 100.0]))
    assert us.shape == (2,) and float(us[1]) == pytest.approx(float(u_of(100.0)))
