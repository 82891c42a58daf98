"""References: analytic derivatives, C2 smoothness at seams, CSV smoothing spline."""

import jax
import numpy as np
import pytest

from ehra.references import CASES, Sine, evaluate, load_csv, paper_case, sample


@pytest.mark.parametrize("case", CASES)
def test_derivatives_match_finite_differences(case):
    ref = paper_case(case)
    t = np.linspace(0.013, 39.7, 397)
    h = 1e-5
    R = sample(ref, t)
    Rp, Rm = sample(ref, t + h), sample(ref, t - h)
    for lo, hi in (("r", "r1"), ("r1", "r2")):
        fd = (np.asarray(getattr(Rp, lo)) - np.asarray(getattr(Rm, lo))) / (2 * h)
        scale = np.max(np.abs(np.asarray(getattr(R, hi)))) + 1e-12
        assert np.max(np.abs(fd - np.asarray(getattr(R, hi)))) < 1e-5 * scale + 1e-6, (case, hi)


@pytest.mark.parametrize("case", CASES)
def test_c2_continuity_and_periodicity(case):
    """r, r' and r'' have no jumps anywhere (dense sampling): C2 as the paper requires."""
    ref = paper_case(case)
    T = ref.period
    t = np.arange(0.0, 2 * T, 1e-4)
    R = sample(ref, t)
    for name, deriv in (("r", "r1"), ("r1", "r2"), ("r2", "r3")):
        x = np.asarray(getattr(R, name))
        bound = np.max(np.abs(np.asarray(getattr(R, deriv)))) * 1e-4 * 1.01 + 1e-9
        assert np.max(np.abs(np.diff(x))) <= bound, (case, name)
    # periodic: one period later the same values
    R2 = sample(ref, t[:1000] + T)
    np.testing.assert_allclose(np.asarray(R2.r), np.asarray(R.r[:1000]), atol=1e-9)
    assert float(R.r[0]) == pytest.approx(0.0, abs=1e-12)


def test_protocol_shapes():
    ms = sample(paper_case("multistep"), np.array([1.0, 3.0, 5.0, 7.0, 9.0, 11.0]))
    np.testing.assert_allclose(np.asarray(ms.r), [0.0, 0.6, -0.4, 0.9, 0.2, -0.8], atol=1e-12)
    saw = sample(paper_case("sawtooth"), np.linspace(0, 1.69, 50))
    np.testing.assert_allclose(np.asarray(saw.r1), 0.8 / 3.4, rtol=1e-12)  # linear rise
    ch = paper_case("chirp")
    assert ch.period == 20.0


def test_sine_exact():
    ref = Sine(amplitude=0.5, frequency=0.5)
    r = evaluate(ref, 0.3)
    w = np.pi
    assert float(r.r) == pytest.approx(0.5 * np.sin(w * 0.3), rel=1e-14)
    assert float(r.r1) == pytest.approx(0.5 * w * np.cos(w * 0.3), rel=1e-14)
    assert float(r.r2) == pytest.approx(-0.5 * w**2 * np.sin(w * 0.3), rel=1e-14)
    assert float(r.r3) == pytest.approx(-0.5 * w**3 * np.cos(w * 0.3), rel=1e-14)


def test_csv_reference_smoothing_spline(tmp_path):
    t = np.linspace(0, 4, 401)
    y = 0.3 * np.sin(1.5 * t)
    p = tmp_path / "ref.csv"
    np.savetxt(p, np.column_stack([t, y]), delimiter=",", header="time,angle", comments="")
    ref = load_csv(p, smoothing=1e-8)
    R = sample(ref, np.linspace(0.5, 3.5, 31))
    tt = np.linspace(0.5, 3.5, 31)
    np.testing.assert_allclose(np.asarray(R.r), 0.3 * np.sin(1.5 * tt), atol=1e-5)
    np.testing.assert_allclose(np.asarray(R.r1), 0.45 * np.cos(1.5 * tt), atol=1e-3)
    # jit/vmap friendly
    assert jax.jit(lambda s: evaluate(ref, s).r)(1.0).shape == ()
