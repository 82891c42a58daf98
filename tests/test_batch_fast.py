"""The fast batch path equals single runs; segmented runs equal unsegmented ones.

``simulate_batch`` maps only the parameters that differ between members (the shared
ones stay unbatched), stores only the requested signals and runs in compiled
segments; none of that may change a result: every member equals its single run
(rtol 1e-12) for every controller, and the segmentation changes nothing (rtol 1e-12:
a segment's length is static, so two segmentations are two compiled programs).
"""

import dataclasses

import numpy as np
import pytest

from ehra import get_preset
from ehra.errors import ConfigError
from ehra.references import Sine
from ehra.sim import simulate, simulate_batch
from ehra.sim.loop import _segments, segment_steps_for, varying_leaves

CONTROLLERS = ("pid", "fpid", "fsmc", "ibsc", "ibsoc")
DUR = 0.4
REF = Sine(amplitude=0.3, frequency=5.0)  # 0.2-s period: the learning controllers learn twice
TORQUES = (30.0, 40.0, 55.0)
SEEDS = (3, 3, 11)  # members 0 and 1 share their noise, member 2 does not


def _rigs():
    base = get_preset("ehra-rig-v1")
    return [dataclasses.replace(base, load=dataclasses.replace(base.load, torque=t)) for t in TORQUES]


def _close(a, b, rtol=1e-12):
    """Equal to ``rtol`` relative to the largest magnitude of ``b`` (a signal's scale:
    a command that is 0 in one run may be 1e-15 in the other)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and np.all(np.abs(a - b) <= rtol * np.max(np.abs(b)))


@pytest.mark.parametrize("ctrl", CONTROLLERS)
def test_fast_batch_equals_single_runs(ctrl):
    rigs = _rigs()
    # each member designed on its own rig, as a single run is (the rig-aware design uses
    # the load: the design bulk modulus is taken at the pressure that holds it)
    batch = simulate_batch(
        rigs, ctrl, REF, "paper", seeds=list(SEEDS), duration=DUR, signals=("theta", "u", "p1"),
    )
    assert set(batch.signals) == {"theta", "u", "p1"}
    for i, (rig, seed) in enumerate(zip(rigs, SEEDS)):
        single = simulate(rig, ctrl, REF, "paper", duration=DUR, seed=seed)
        assert batch.status[i] == single.status  # the same verdict, from the same figures
        m_b = {k: float(v[i]) for k, v in batch.metrics.items()}
        for k, v in single.metrics.items():
            # scores: 2e-12 (a ratio score such as ARE amplifies the signals' rounding;
            # measured 1.1e-12 for IBSOC's final-window ARE, signals within 1e-12)
            assert _close(m_b[k], v, rtol=2e-12), (ctrl, i, k, m_b[k], v)
        for k in ("theta", "u", "p1"):
            assert _close(batch.signals[k][i], single.signals[k]), (ctrl, i, k)
        assert _close(batch.final_state[i], single.final_state)


def test_scores_only_batch_stores_nothing_and_scores_the_same():
    rigs = _rigs()
    full = simulate_batch(rigs, "pid", REF, "paper", seeds=list(SEEDS), duration=DUR)
    bare = simulate_batch(rigs, "pid", REF, "paper", seeds=list(SEEDS), duration=DUR, signals=())
    assert bare.signals == {}
    for k, v in full.metrics.items():
        assert _close(bare.metrics[k], v), k
    assert _close(bare.final_state, full.final_state)


def test_segments_do_not_change_the_run():
    rig = get_preset("ehra-rig-v1")
    kw = dict(duration=DUR, seed=5)
    whole = simulate(rig, "ibsoc", REF, "paper", segment_steps=0, **kw)
    parts = simulate(rig, "ibsoc", REF, "paper", segment_steps=100, **kw)  # four segments
    # two compiled programs (segment length is static), so equal to rounding (rtol 1e-12)
    for k, v in whole.signals.items():
        assert _close(parts.signals[k], v), k
    for k, v in whole.metrics.items():
        assert _close(parts.metrics[k], v), k
    assert _close(parts.final_state, whole.final_state)
    assert parts.status == whole.status



def test_a_segmented_run_compiles_its_segment_once():
    """The carry built by the loop's init has the types a segment returns (no weak types):
    every segment of a run is the same compiled program (it was two: the first segment
    after the init was compiled apart)."""
    from ehra.sim import loop

    batch, single = loop._segment_batch, loop._segment_single
    if not hasattr(batch, "_cache_size"):
        pytest.skip("this jax has no jit cache size")
    b0, s0 = batch._cache_size(), single._cache_size()
    # a duration no other test uses: a configuration compiled here for the first time
    simulate_batch(None, "pid", REF, "none", seeds=[0, 1], duration=0.237, plant="design", segment_steps=79)
    simulate(None, "pid", REF, "none", duration=0.237, plant="design", segment_steps=79)
    assert batch._cache_size() - b0 == 1
    assert single._cache_size() - s0 == 1

def test_segment_length_choice():
    assert segment_steps_for(100_000, 1, 1) == 100_000
    n = segment_steps_for(20_000, 1, 1000, work=400_000)
    assert 20_000 % n == 0 and 200 <= n <= 400
    assert segment_steps_for(20_000, 40, 1000) % 40 == 0
    assert segment_steps_for(997, 1, 10_000, work=400_000) == 40  # prime: a shorter last segment
    assert list(_segments(997, 40))[-1] == (960, 37)
    assert sum(n for _, n in _segments(997, 40)) == 997


def test_varying_leaves_and_signal_names():
    a = (np.array([1.0, 1.0]), np.array([[1.0, 2.0], [1.0, 3.0]]), np.array([0, 1]))
    assert varying_leaves(a) == (False, True, True)
    with pytest.raises(ConfigError, match="unknown signal"):
        simulate_batch(None, "pid", duration=0.01, n=2, signals=("thetaa",))


def test_float32_batch_stays_near_float64():
    """The optional float32 batch is the same program in 32 bits: on a deterministic run
    (sensor and load noise off) it stays within 1e-4 rad and 2 kPa of float64 (measured
    over 100 s for every controller: <= 1.5e-5 rad, <= 330 Pa; docs/performance.md), yet
    is not the float64 run (it really computes in 32 bits)."""
    base = get_preset("ehra-rig-v1")
    rig = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, noise=False, quantise=False))
    kw = dict(n=2, duration=DUR, signals=("theta", "p1", "p2"))
    r64 = simulate_batch(rig, "pid", REF, "none", **kw)
    r32 = simulate_batch(rig, "pid", REF, "none", dtype="float32", **kw)
    assert r32.signals["theta"].dtype == np.float64  # returned as float64 arrays
    err_th = np.max(np.abs(r32.signals["theta"] - r64.signals["theta"]))
    err_p = max(np.max(np.abs(r32.signals[k] - r64.signals[k])) for k in ("p1", "p2"))
    assert 0.0 < err_th < 1e-4 and err_p < 2e3, (err_th, err_p)
    assert abs(r32.metrics["rmse_rad"][0] / r64.metrics["rmse_rad"][0] - 1.0) < 1e-3
    with pytest.raises(ConfigError, match="dtype"):
        simulate_batch(rig, "pid", REF, "none", dtype="float16", **kw)
