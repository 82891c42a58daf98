"""References of different kinds and learning controllers of different periods in one
batch (issue 11, item 2): the batch equals the single runs.

``simulate_batch`` wraps references of different kinds into one
:class:`ehra.references.Switched` structure (the kind as data) and sizes the learning
memory of IBSC / IBSOC for the longest period (the period as data, the Q kernel
zero-padded); a non-periodic member of a learning batch learns nothing.
"""

import dataclasses

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from ehra.controllers import get_controller
from ehra.controllers import backstepping as bs
from ehra.controllers.ilc import Memory
from ehra.controllers.base import ControllerSpec, register, _REGISTRY
from ehra.errors import ConfigError, ReferenceSpecError
from ehra import get_preset
from ehra.references import (
    MAX_KINDS, Chirp, MultiStep, Sawtooth, Sine, Spline, Switched, sample, same_structure, switched,
)
from ehra.sim import simulate, simulate_batch

DUR = 1.2
# short periods (0.2 .. 0.5 s, each above the 163 samples that the 287-tap Q kernel and
# the advance need): the learning controllers learn 2-6 times. The corners of the
# sawtooth and the multistep (where the jerk r3 jumps) lie between two samples: on a
# sample instant a last-digit difference of t between two compiled programs picks the
# jerk of one side or the other (measured: 49 rad/s of IBSOC command for one sample with
# the sawtooth corner at t = 0.55 s exactly; the backstepping law uses r3)
_t = np.linspace(0.0, DUR, 13)
SPLINE = Spline(x=_t, c=CubicSpline(_t, 0.2 * np.sin(3.0 * _t)).c)  # not periodic: no learning
REFS = [
    Sine(amplitude=0.3, frequency=5.0),
    Chirp(amplitude=0.2, f0=1.0, f1=4.0, sweep_time=0.5, taper_time=0.1),
    Sawtooth(amplitude=0.15, period_s=0.4, rise_time=0.3005),
    MultiStep(levels=(0.0, 0.15, -0.05), slot_time=0.1, transition_time=0.0805),
    SPLINE,
    Sine(amplitude=0.2, frequency=2.5, phase=0.3),  # a second sine: same kind, other period
]
SEEDS = [1, 2, 3, 4, 5, 6]


def _close(a, b, rtol=1e-12):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        return False
    if b.size == 0:
        return True
    finite = np.isfinite(b)
    scale = np.max(np.abs(b[finite])) if finite.any() else 0.0
    with np.errstate(invalid="ignore"):  # inf - inf: equal non-finite values (and NaN, NaN) pass
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        return bool(np.all(same | (np.abs(a - b) <= rtol * max(scale, 1e-300))))


def test_switched_evaluates_as_each_reference():
    sw = switched(REFS)
    assert [s.index for s in sw] == [0, 1, 2, 3, 4, 0]  # the two sines share a branch
    assert len(sw[0].branches) == 5 and all(s.chosen is r for s, r in zip(sw, REFS))
    assert [s.period for s in sw] == [r.period for r in REFS]
    t = np.linspace(0.0, DUR, 49)
    for s, r in zip(sw, REFS):
        # to rounding: the branch is compiled inside the switch, the reference alone not
        for a, b in zip(sample(s, t), sample(r, t)):
            assert _close(a, b, rtol=1e-13), type(r).__name__
    assert same_structure(REFS[:1] + REFS[-1:]) and not same_structure(REFS)


def test_switched_refuses_too_many_kinds_and_bad_index():
    many = [Spline(x=np.linspace(0.0, 1.0, k + 2), c=np.zeros((4, k + 1))) for k in range(MAX_KINDS + 1)]
    # splines of different breakpoint counts are different structures, each one branch
    assert [s.index for s in switched(many[:3])] == [0, 1, 2]
    with pytest.raises(ReferenceSpecError, match=f"expected at most {MAX_KINDS}"):
        switched(many)
    with pytest.raises(ReferenceSpecError, match="Switched.index = 2"):
        Switched(index=2, branches=(Sine(), Chirp()))


@pytest.mark.parametrize("ctrl", ["pid", "ibsoc"])
def test_mixed_kind_mixed_period_batch_equals_single_runs(ctrl):
    gains = [None] * len(REFS)
    if ctrl == "ibsoc":  # gains are data too: one member with other gains
        gains[5] = {"k1": 80.0, "ilc_rate": 0.5}
    batch = simulate_batch(None, ctrl, REFS, "paper", seeds=SEEDS, gains=gains, duration=DUR,
                           signals=("theta", "u") + (("ctrl_u_ff",) if ctrl == "ibsoc" else ()))
    for i, (ref, seed) in enumerate(zip(REFS, SEEDS)):
        single = simulate(None, ctrl, ref, "paper", gains=gains[i], duration=DUR, seed=seed)
        assert batch.status[i] == single.status
        for k, v in single.metrics.items():
            # scores to 5e-12: the zero-padded Q kernel sums in another order, and a ratio
            # score amplifies the signals' rounding (measured: signals within 1e-13 of their
            # scale, IBSOC's final-window ARE within 3.2e-12)
            assert _close(batch.metrics[k][i], v, rtol=5e-12), (ctrl, i, k, float(batch.metrics[k][i]), v)
        for k in batch.signals:
            assert _close(batch.signals[k][i], single.signals[k]), (ctrl, i, k)
    if ctrl == "ibsoc":
        u_ff = batch.signals["ctrl_u_ff"]
        assert np.all(u_ff[4] == 0.0)  # the non-periodic member learns nothing
        assert np.all(np.abs(u_ff[[0, 1, 2, 3, 5]]).max(axis=1) > 0)  # the periodic ones do


def test_memory_keyword_sizes_and_pads():
    rig = get_preset("ehra-rig-v1")
    g = get_controller("ibsoc").gains_cls()
    own = bs.make_params(rig, g, 0.2)
    big = bs.make_params(rig, g, 0.2, memory=5000)
    off = bs.make_params(rig, g, None, memory=5000)
    assert (own.ilc_n, int(own.ilc_period)) == (200, 200) and (big.ilc_n, int(big.ilc_period)) == (5000, 200)
    assert big.ilc_m == off.ilc_m >= own.ilc_m and off.learn and not bool(off.ilc_active)
    taps = np.asarray(big.q_taps)
    m = own.ilc_m
    # the padded kernel is the period's own kernel with zero taps around it
    assert np.array_equal(taps[big.ilc_m - m: big.ilc_m + m + 1], np.asarray(own.q_taps))
    assert taps.sum() == pytest.approx(1.0) and np.all(np.asarray(off.q_taps) == 0.0)
    # with every period of the batch given, the widest kernel sets the ring (short periods
    # can have wider kernels: more of the infinite kernel wraps around; 149 taps each side
    # for 0.3 s, 143 for 5 s)
    short = bs.make_params(rig, g, 0.3)
    mixed = bs.make_params(rig, g, 0.2, memory=Memory(5000, (0.3, 0.2, None)))
    assert mixed.ilc_m == max(short.ilc_m, big.ilc_m) and short.ilc_m > big.ilc_m
    with pytest.raises(ConfigError, match="memory = 100 samples: expected at least the reference period's 200"):
        bs.make_params(rig, g, 0.2, memory=100)
    with pytest.raises(ConfigError, match="expected an integer number of samples"):
        bs.make_params(rig, g, 0.2, memory=2.5)


def test_third_party_learning_controller_without_memory_keyword():
    base = get_controller("ibsoc")

    def make_params(rig, gains, period):  # the documented three-argument form
        return base.make_params(rig, gains, period)

    spec = register(dataclasses.replace(base, name="ibsoc_3arg", make_params=make_params))
    try:
        same = [Sine(amplitude=0.3, frequency=5.0), Sine(amplitude=0.2, frequency=5.0)]
        out = simulate_batch(None, spec, same, duration=0.4, signals=())  # one period: works
        assert out.metrics["rmse_rad"].shape == (2,)
        with pytest.raises(ConfigError, match="takes no memory keyword"):
            simulate_batch(None, spec, [same[0], Sine(amplitude=0.3, frequency=2.5)], duration=0.4, signals=())
    finally:
        _REGISTRY.pop("ibsoc_3arg", None)


def test_reproduce_batch_gives_the_cells_of_single_runs():
    """``ehra reproduce``'s batch of one controller (every case, default and tuned gains)
    gives the cells of the single runs, the analyses included."""
    from ehra.studies import fair, load_study
    from ehra.studies.reproduce import _check_twins, run_cell, run_controller

    study = load_study("ehra-paper-v1").replace(duration=0.5)
    _, tuned = fair.tuned_study(study, "tuned")
    cells = run_controller([study, tuned], "pid")
    assert list(cells) == list(study.case_names)
    for case, (c_def, c_tun) in cells.items():
        for st, got in ((study, c_def), (tuned, c_tun)):
            want = run_cell(st, case, "pid")
            assert type(got) is type(want) and got.case == case and got.seed == want.seed
            assert (got.status, got.success, got.message) == (want.status, want.success, want.message)
            for k, v in want.metrics.items():
                # a standard deviation is sqrt(mean(e^2) - mean(e)^2) of streaming sums: the
                # rounding of the batch's other summation order is amplified by
                # (rms / std)^2 where the error is nearly constant (measured 1.8e-12, PID,
                # multistep, final window, with the loop-shaped defaults)
                rtol = 1e-11 if k.startswith("std_err") else 1e-12
                assert _close(got.metrics[k], v, rtol=rtol), (case, k)
            assert set(got.plot.arrays()) == set(want.plot.arrays()) and got.plot.stride == want.plot.stride
            for k, v in want.plot.arrays().items():
                assert _close(got.plot.arrays()[k], v, rtol=1e-12), (case, k)
            assert got.convergence["period_s"] == want.convergence["period_s"]
            assert _close(got.convergence["rmse_rad"], want.convergence["rmse_rad"], rtol=1e-12)
        assert c_def.metrics["rmse_rad"] != c_tun.metrics["rmse_rad"]  # the gains did reach the batch
    with pytest.raises(ConfigError, match="differs from .* in more than its gains"):
        _check_twins([study, study.replace(seed=study.seed + 1)])
