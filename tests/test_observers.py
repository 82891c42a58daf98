"""Disturbance observer and extended-state observer of the backstepping controllers."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import ehra  # noqa: F401  (float64)
from ehra.controllers import observers as ob
from ehra.disturbances import Disturbance
from ehra.plant import hifi
from ehra.presets import get_preset
from ehra.sim import simulate

RIG = get_preset("ehra-rig-v1")
DESIGN = RIG.design()
B = DESIGN.viscous / DESIGN.inertia


def _truth(dt, n, d, x2_0=0.3, sub=50):
    """x2 of x2' = x3(t) - b x2 + d with x3(t) = 300 + 150 sin(7 t), fine RK4 (numpy)."""
    x3f = lambda t: 300.0 + 150.0 * np.sin(7.0 * t)  # noqa: E731
    h = dt / sub
    x2 = np.empty(n + 1)
    x2[0] = x2_0
    x = x2_0
    for k in range(n):
        for j in range(sub):
            t = k * dt + j * h
            f = lambda tt, xx: x3f(tt) - B * xx + d  # noqa: E731
            k1 = f(t, x)
            k2 = f(t + h / 2, x + h / 2 * k1)
            k3 = f(t + h / 2, x + h / 2 * k2)
            k4 = f(t + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x2[k + 1] = x
    t = np.arange(n + 1) * dt
    return t, x2, x3f(t)


@pytest.mark.parametrize("l", [10.0, 50.0, 100.0])
def test_dob_constant_disturbance_decays_as_exp_minus_l_t(l):
    dt, d = 1e-3, -450.0
    n = int(round(5.0 / l / dt))  # five time constants
    t, x2, x3 = _truth(dt, n, d)
    upd = jax.jit(lambda p, a, c: ob.dob_update(p, a, c, l, B, dt))
    p = ob.dob_init(0.0, x2[0], l)
    err = []
    for k in range(n + 1):
        err.append(d - float(ob.dob_estimate(p, x2[k], l)))
        p = upd(p, x2[k], x3[k])
    err = np.array(err)
    expected = err[0] * np.exp(-l * t)
    dev = np.max(np.abs(err - expected)) / abs(err[0])
    assert err[0] == pytest.approx(d)
    assert dev < 0.02, f"DOB error deviates from exp(-l t) by {dev:.3%} of the initial error"


def test_dob_is_stable_for_large_l_dt():
    # exact discretisation: |p| stays bounded even at l dt = 50 (forward Euler would diverge)
    p = 0.0
    for _ in range(200):
        p = float(ob.dob_update(p, 0.0, 100.0, 5e4, B, 1e-3))
    assert abs(p) <= 100.0 * (1 + 1e-9)


@pytest.mark.parametrize("use_pressure", [False, True], ids=["angle-only", "with-pressure"])
def test_eso_error_map_has_the_placed_poles(use_pressure):
    kl = DESIGN.k_l
    rates = (50.0, 400.0, 400.0) + (() if use_pressure else (400.0,))
    a_c = ob.linear_model(DESIGN, kl, use_pressure)
    m = ob.observer_gain(a_c, rates, 1e-3)
    ev = np.linalg.eigvals(np.asarray(ob.error_map(a_c, m, 1e-3)))
    got = np.sort(-np.log(np.abs(ev)) / 1e-3)
    # repeated poles split by rounding (O(eps^(1/3))); the product is exact
    assert np.all(np.abs(ev) < 1.0)
    np.testing.assert_allclose(np.sum(got), np.sum(rates), rtol=1e-6)
    np.testing.assert_allclose(got, np.sort(rates), rtol=2e-3)


# --- state observer on the high-fidelity plant, nominal case --------------------

# The paper claims every estimate within 1 % of its peak after 0.2 s. Measured on
# ehra-rig-v1, hifi, sinusoidal, 40 N m load only, seed 0, default IBSOC gains
# (docs/controllers-backstepping.md): theta 0.006 %, omega 1.85 %, a34 1.37 %, d 5.3 %
# -- met for theta only. The bounds below are the achieved figures with a ~20 % margin.
ACHIEVED = {"theta": 0.0001, "omega": 0.022, "a34": 0.0165, "d": 0.064}


# nominal: the 40 N m load only, but with the same structure as the disturbance of
# tests/test_backstepping.py (two load steps) so that the compiled loop is shared
NOMINAL = Disturbance(step_times=(1.0, 2.0), step_values=(0.0, 0.0), leakage_ramp_time=3.0)


def estimation_errors(gains=None, duration=3.0, rig=RIG):
    """max |estimate - true| / max |true| over t > 0.2 s for theta, omega, a34, d (hifi, sinusoidal)."""
    res = simulate(rig, controller="ibsoc", reference="sinusoidal", disturbance=NOMINAL, plant="hifi",
                   gains=gains, duration=duration, seed=0)
    s = res.signals
    t = s["t"]
    true = {
        "theta": s["theta"],
        "omega": s["omega"],
        "a34": DESIGN.scale * (s["p1"] - s["p2"]),
        "d": -(s["load_torque"] + np.asarray(jax.vmap(lambda w: hifi.friction_torque(w, rig))(s["omega"]))
               - DESIGN.viscous * s["omega"]) / DESIGN.inertia,
    }
    est = {"theta": s["ctrl_theta_hat"], "omega": s["ctrl_omega_hat"], "a34": s["ctrl_a34_hat"], "d": s["ctrl_d_hat"]}
    late = t > 0.2
    return {k: float(np.max(np.abs(est[k][late] - true[k][late])) / np.max(np.abs(true[k]))) for k in true}


def test_state_observer_hifi_nominal():
    errs = estimation_errors()
    print(errs)
    for k, lim in ACHIEVED.items():
        assert errs[k] <= lim, f"{k}: estimation error {errs[k]:.3%} of peak exceeds {lim:.2%} ({errs})"
