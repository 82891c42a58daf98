"""Scores of the protocol against direct NumPy definitions."""

import numpy as np
import pytest

from ehra import metrics


def test_streaming_metrics_match_numpy():
    rng = np.random.default_rng(0)
    n, dt = 5000, 1e-3
    t = np.arange(n) * dt
    r = 0.5 * np.sin(2 * np.pi * 0.5 * t)
    theta = r - 0.01 * rng.standard_normal(n)
    u = 50 * np.sin(3 * t) + rng.standard_normal(n)
    u[100:130] = 314.0
    power = rng.uniform(-100, 100, n)
    m = metrics.from_signals(t, r, theta, u, power, u_limit=314.0, dt=dt)
    e = r - theta
    assert m["rmse_rad"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    keep = np.abs(r) >= 0.01 * np.max(np.abs(r))
    assert m["are_pct"] == pytest.approx(100 * np.mean(np.abs(e[keep]) / np.abs(r[keep])), rel=1e-12)
    assert m["are_excluded_frac"] == pytest.approx(1 - keep.mean(), rel=1e-12)
    assert m["nare_pct"] == pytest.approx(100 * np.mean(np.abs(e)) / np.mean(np.abs(r)), rel=1e-12)
    assert m["max_abs_err_rad"] == pytest.approx(np.max(np.abs(e)), rel=1e-15)
    assert m["std_err_rad"] == pytest.approx(np.std(e), rel=1e-9)
    assert m["effort_rms_rad_s"] == pytest.approx(np.sqrt(np.mean(u**2)), rel=1e-12)
    assert m["saturated_frac"] == pytest.approx(30 / n)
    assert m["pump_energy_J"] == pytest.approx(np.sum(np.abs(power)) * dt, rel=1e-12)
    du = np.abs(np.diff(u, prepend=0.0))
    assert m["chatter_p99_rad_s"] == pytest.approx(np.percentile(du, 99), rel=0.025)
    w = t >= t[-1] + dt - 1.0  # last fifth of a 5-s run
    assert m["rmse_final_window_rad"] == pytest.approx(np.sqrt(np.mean(e[w] ** 2)), rel=1e-12)


def test_final_window():
    assert metrics.final_window(100.0) == 20.0
    assert metrics.final_window(5.0) == 1.0
