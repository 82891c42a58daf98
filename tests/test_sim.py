"""Closed-loop simulator: batch = single runs, determinism, decimation, result object."""

import dataclasses

import numpy as np
import pytest

import ehra
from ehra.disturbances import paper_disturbance
from ehra.sim import scenario_seeds, simulate, simulate_batch

DUR = 1.0


@pytest.fixture(scope="module")
def batch16(rig):
    rigs = [dataclasses.replace(rig, load=dataclasses.replace(rig.load, torque=20.0 + 2.0 * i)) for i in range(16)]
    seeds = [int(s) for s in scenario_seeds(7, 16)]
    res = simulate_batch(rigs, "pid", "sinusoidal", "paper", seeds=seeds, duration=DUR)
    return rigs, seeds, res


def test_batch_equals_single_runs(batch16):
    rigs, seeds, res = batch16
    assert res.signals["theta"].shape == (16, int(DUR / 1e-3))
    for i in (0, 5, 15):
        one = simulate(rigs[i], "pid", "sinusoidal", "paper", seed=seeds[i], duration=DUR)
        for name in ("theta", "p1", "p2", "u", "meas_p1", "load_torque"):
            np.testing.assert_allclose(res.signals[name][i], one.signals[name], rtol=1e-12, atol=1e-12, err_msg=name)
        for k, v in one.metrics.items():
            assert res.metrics[k][i] == pytest.approx(v, rel=1e-10, abs=1e-14), k


def test_same_seed_same_result_and_different_seed_differs(rig):
    a = simulate(rig, "pid", "sinusoidal", "paper", seed=3, duration=DUR)
    b = simulate(rig, "pid", "sinusoidal", "paper", seed=3, duration=DUR)
    c = simulate(rig, "pid", "sinusoidal", "paper", seed=4, duration=DUR)
    for name in a.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name])
    assert not np.array_equal(a.signals["meas_p1"], c.signals["meas_p1"])


def test_noise_statistics(rig):
    """Pressure noise sigma = 0.1 % of 25 MPa; torque noise sigma = 1 N m (seeded)."""
    res = simulate(rig, "pid", "sinusoidal", "paper", seed=11, duration=5.0)
    s = res.signals
    pn = s["meas_p1"] - s["p1"]
    assert np.std(pn) == pytest.approx(25e3, rel=0.05)
    tl = s["load_torque"]
    t = s["t"]
    d = paper_disturbance(40.0, 5.0)
    deterministic = 40.0 + d.sine_amplitude * np.sin(2 * np.pi * d.sine_frequency * t)
    assert np.std(tl - deterministic) == pytest.approx(1.0, rel=0.15)


def test_decimation_keeps_scores(rig):
    full = simulate(rig, "pid", "chirp", "paper", seed=1, duration=2.0)
    dec = simulate(rig, "pid", "chirp", "paper", seed=1, duration=2.0, store_every=10)
    assert dec.signals["theta"].shape == (200,)
    np.testing.assert_allclose(dec.signals["theta"], full.signals["theta"][::10], rtol=0, atol=0)
    for k, v in full.metrics.items():
        assert dec.metrics[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k


def test_encoder_quantisation(rig):
    res = simulate(rig, "pid", "sinusoidal", duration=0.5)
    q = rig.sensors.encoder_step
    m = res.signals["meas_theta"]
    np.testing.assert_allclose(m / q, np.round(m / q), atol=1e-6)
    assert np.max(np.abs(m - res.signals["theta"])) <= 0.5 * q * (1 + 1e-9)


def test_result_to_pandas_and_meta(rig):
    res = simulate(rig, "pid", "sinusoidal", duration=0.2, seed=5)
    df = res.to_pandas()
    assert list(df.columns[:3]) == ["time", "ref", "ref_d"]  # FMPy's first column
    np.testing.assert_array_equal(df["pump_speed"], res.signals["u"])
    assert len(df) == 200
    assert res.meta["seed"] == 5 and res.meta["preset"] == "ehra-rig-v1"
    assert res.meta["ehra_version"] == ehra.__version__
    assert res.meta["controller"] == "pid" and res.meta["plant"] == "hifi"


def test_delay_steps_shift_command(design_rig):
    """An extra sample of delay: the applied command is the previous one."""
    a = simulate(design_rig, "pid", "sinusoidal", plant="design", duration=0.5)
    b = simulate(design_rig, "pid", "sinusoidal", plant="design", duration=0.5, delay_steps=1)
    # with ideal drive the design model's 'motor_speed' is the held (applied) command
    np.testing.assert_allclose(b.signals["motor_speed"][2:], b.signals["u"][:-2], atol=0)
    np.testing.assert_allclose(a.signals["motor_speed"][1:], a.signals["u"][:-1], atol=0)
    assert not np.allclose(a.signals["theta"], b.signals["theta"])
