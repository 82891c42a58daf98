"""Iterative learning laws: filter algebra, robust-form convergence, paper-form behaviour."""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

import ehra  # noqa: F401
from ehra.controllers import ilc
from ehra.presets import get_preset
from ehra.references import Sine
from ehra.sim import simulate, simulate_batch


def test_advance_is_an_exact_circular_shift_and_q_is_zero_phase():
    rng = np.random.default_rng(0)
    n, dt = 400, 1e-3
    ff, e = rng.normal(size=n), rng.normal(size=n)
    ones = jnp.ones(n // 2 + 1)
    got = ilc.robust_update(jnp.asarray(ff), jnp.asarray(e), 2.5, ones, ilc.advance_phasor(n, 7))
    np.testing.assert_allclose(np.asarray(got), ff + 2.5 * np.roll(e, -7), atol=1e-12)
    # Q = |H|^2 of a 2nd-order Butterworth (what filtfilt does), real and non-negative
    q = np.asarray(ilc.q_response(n, dt, 20.0))
    f = np.arange(n // 2 + 1) / (n * dt)
    bb, aa = signal.butter(2, 2 * np.pi * 20.0, analog=True)
    _, h = signal.freqs(bb, aa, 2 * np.pi * f)
    np.testing.assert_allclose(q, np.abs(h) ** 2, rtol=1e-10)
    # a symmetric (even) signal stays symmetric: no phase shift
    x = np.cos(2 * np.pi * 3 * np.arange(n) / n) + np.cos(2 * np.pi * 90 * np.arange(n) / n)
    y = np.asarray(ilc.robust_update(jnp.zeros(n), jnp.asarray(x), 1.0, jnp.asarray(q), ilc.advance_phasor(n, 0)))
    np.testing.assert_allclose(y, y[(-np.arange(n)) % n], atol=1e-12)


def _stream(n, values, mode, gain, gamma, taps, delay):
    """Feed ``values`` sample by sample; return the applied feed-forward per sample."""
    st = ilc.ilc_init(n, (len(taps) - 1) // 2)
    applied = []
    for v in values:
        applied.append(float(ilc.ilc_current(st, True)))
        st = ilc.ilc_step(st, v, mode, gain, gamma, jnp.asarray(taps), delay)
    return np.array(applied)


def test_streaming_robust_law_equals_the_batch_law_inside_a_period():
    rng = np.random.default_rng(1)
    n, dt, cutoff, delay, gain = 120, 1e-3, 60.0, 4, 2.5
    taps = ilc.q_kernel(n, dt, cutoff)
    m = (len(taps) - 1) // 2
    assert 0 < m < n // 2 and np.allclose(taps, taps[::-1]) and taps.sum() == pytest.approx(1.0)
    e = rng.normal(size=3 * n)
    ff = _stream(n, e, "robust", gain, 0.5, taps, delay).reshape(3, n)
    e = e.reshape(3, n)
    assert np.all(ff[0] == 0.0)  # no feed-forward in the first iteration
    q = ilc.q_response(n, dt, cutoff)
    ph = ilc.advance_phasor(n, delay)
    inner = slice(m, n - m - delay)  # no sample of a neighbouring iteration involved
    for j in (0, 1):
        ref = np.asarray(ilc.robust_update(jnp.asarray(ff[j]), jnp.asarray(e[j]), gain, q, ph))
        np.testing.assert_allclose(ff[j + 1][inner], ref[inner], atol=1e-7)
    # everywhere, boundaries included: the repetitive-control form in global sample time,
    # ff(t + n) = sum_m q_m s(t + m), s(t) = ff(t) + L e(t + delta), ff and e zero before
    # the first sample (so s(t) = L e(t + delta) for -delta <= t < 0)
    ffg, eg = ff.ravel(), e.ravel()
    tau = np.arange(-m, 3 * n - delay)  # s_pad[j] = s(j - m)
    ff_tau = np.where(tau >= 0, ffg[np.clip(tau, 0, None)], 0.0)
    e_tau = np.where(tau + delay >= 0, eg[np.clip(tau + delay, 0, None)], 0.0)
    s_pad = ff_tau + gain * e_tau
    t = np.arange(0, 2 * n - m - delay)  # s(t + m) known for these t
    want = np.array([np.dot(taps, s_pad[ti : ti + 2 * m + 1]) for ti in t])
    np.testing.assert_allclose(ffg[t + n], want, rtol=1e-12, atol=1e-12)


def test_paper_law_applies_gamma_times_last_iterations_command():
    n = 7
    u = np.arange(1.0, 3 * n + 1)
    ff = _stream(n, u, "paper", 2.0, 0.5, np.ones(1), 0).reshape(3, n)
    np.testing.assert_array_equal(ff[0], 0.0)
    np.testing.assert_allclose(ff[1], 0.5 * u[:n])
    np.testing.assert_allclose(ff[2], 0.5 * u[n : 2 * n])


# --- learning on a repeatable plant ----------------------------------------------


def _quiet_rig():
    rig = get_preset("ehra-rig-v1")
    return dataclasses.replace(rig, sensors=dataclasses.replace(rig.sensors, noise=False))


# period 1 s; starts at rest (r' = 0 at t = 0) so that iteration 1 is not dominated by
# a start-up transient that would shrink without any learning
REF = Sine(amplitude=0.5, frequency=1.0, phase=-0.5 * np.pi)
N_IT = 10
NO_LEARNING = {"ilc_rate": 1e-12}  # same compiled program as the robust form, learning ~ 0
# the top of the paper's range; the default (0.3) is chosen for the disturbed study, where
# most of the error does not repeat (docs/controllers-backstepping.md)
FAST = {"ilc_rate": 0.8}


def _per_iteration_rmse(sig):
    e = sig["ref"] - sig["theta"]
    n = int(round(1.0 / 1e-3))
    return np.sqrt(np.mean(e[..., : N_IT * n].reshape(*e.shape[:-1], N_IT, n) ** 2, axis=-1))


@functools.lru_cache(maxsize=None)
def _robust_and_off():
    res = simulate_batch(_quiet_rig(), "ibsoc", REF, None, plant="hifi", duration=float(N_IT), gains=[FAST, NO_LEARNING])
    return _per_iteration_rmse(res.signals)


def test_robust_ilc_rmse_falls_5x_in_10_iterations():
    rm, off = _robust_and_off()
    print("robust", rm, "off", off)
    assert rm[0] / rm[-1] >= 5.0, f"per-iteration RMSE {rm}"
    # the fall is due to learning: without it the error stays at its first-iteration level
    assert off[-1] > 0.5 * off[0]
    assert rm[-1] < 0.2 * off[-1]


# measured behaviour of the paper's eq. 43 (see docs/controllers-backstepping.md):
# Gamma < 1 stalls after one iteration at an error well above that of no learning,
# growing with Gamma; Gamma = 1 (pure accumulation across iterations) diverges
PAPER_GAMMAS = [0.3, 0.8, 1.0]


def _v01_rig():
    """The quiet rig as ehra <= 0.1 had it: 0.8-GPa design model and the fixed valve ratings
    (now derived from the oil and the pump), the rig these figures were measured on."""
    rig = _quiet_rig()
    return dataclasses.replace(
        rig, fluid=dataclasses.replace(rig.fluid, bulk_modulus_design=0.8e9),
        valves=dataclasses.replace(rig.valves, relief_rated_flow=1.2e-4, check_area=5e-6),
    )


V01_RATES = {"k1": 100.0, "k2": 100.0, "k3": 100.0, "l": 100.0, "omega_o": 700.0, "h_p": 200.0}


def test_paper_ilc_behaviour():
    res = simulate_batch(
        _v01_rig(), "ibsoc", REF, None, plant="hifi", duration=float(N_IT),
        gains=[{"ilc": "paper", "ilc_gamma": g, **V01_RATES} for g in PAPER_GAMMAS],
    )
    rm = _per_iteration_rmse(res.signals)
    _, off = _robust_and_off()
    print("paper", rm, "off", off)
    low, high, one = rm
    for row in (low, high):  # stalls: flat over the last iterations, far above no learning
        assert np.max(np.abs(row[3:] / row[-1] - 1.0)) < 0.05
        assert row[-1] > 3.0 * off[-1]
    assert high[-1] > 2.0 * low[-1]
    assert one[-1] > 1.3 * one[4]  # grows
    assert one[-1] > high[-1]
