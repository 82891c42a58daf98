"""The batch's one set-up (:func:`ehra.sim.prepare.prepare_batch`): a rig family given
as one rig of arrays, a :class:`ehra.sim.ScenarioBatch` and a list of
:class:`ehra.scenario.Scenario` give the same batch as the member-wise lists, and the
set-up's checks name the field, the value and what was expected."""

import dataclasses

import numpy as np
import pytest

from ehra import get_preset
from ehra.errors import ConfigError
from ehra.references import Sine
from ehra.scenario import Scenario
from ehra.sim import ScenarioBatch, prepare_batch, simulate_batch, stack

DUR = 0.05
REF = Sine(amplitude=0.3, frequency=5.0)
TORQUES = np.array([30.0, 40.0, 55.0])
GAINS = {"kp": 300.0, "ki": 100.0, "kd": 2.0}


def _family(field="torque", values=TORQUES):
    base = get_preset("ehra-rig-v1")
    if field == "torque":
        return dataclasses.replace(base, load=dataclasses.replace(base.load, torque=values))
    return dataclasses.replace(base, actuator=dataclasses.replace(base.actuator, inertia=values))


def _members(family):
    """The rig family as one rig object per member (the slow, member-wise input)."""
    import jax

    return [jax.tree.map(lambda a, i=i: float(np.asarray(a)[i]) if np.ndim(a) else a, family)
            for i in range(len(TORQUES))]


def _same(a, b):
    assert set(a.metrics) == set(b.metrics)
    for k in a.metrics:
        np.testing.assert_allclose(a.metrics[k], b.metrics[k], rtol=1e-12, atol=0.0, err_msg=k)
    np.testing.assert_allclose(a.final_state, b.final_state, rtol=1e-12, atol=0.0)
    assert a.meta == b.meta


def test_rig_family_in_arrays_equals_the_list_of_rigs():
    family = _family()
    kw = dict(gains=GAINS, duration=DUR, seeds=[1, 2, 3], signals=())
    arrays = simulate_batch(family, "pid", REF, "paper", **kw)
    listed = simulate_batch(_members(family), "pid", REF, "paper", **kw)
    _same(arrays, listed)
    # the same batch as a ScenarioBatch and as a list of Scenario
    batch = ScenarioBatch(rig=family, reference=REF, disturbance="paper", gains=GAINS, seed=[1, 2, 3],
                          duration=DUR)
    _same(simulate_batch(batch, signals=()), arrays)
    scenarios = [Scenario(rig=r, reference=REF, disturbance="paper", gains=GAINS, seed=s, duration=DUR)
                 for r, s in zip(_members(family), (1, 2, 3))]
    _same(simulate_batch(scenarios, signals=()), arrays)


def test_rig_family_whose_design_is_not_elementwise_is_designed_per_member():
    # the default PID gains follow the rig's design rules (host-side numbers): the
    # family falls back to one design per member and equals the list of rigs
    family = _family("inertia", np.array([0.08, 0.10, 0.12]))
    arrays = simulate_batch(family, "pid", REF, "none", duration=DUR, signals=())
    listed = simulate_batch(_members(family), "pid", REF, "none", duration=DUR, signals=())
    _same(arrays, listed)
    prep = prepare_batch(ScenarioBatch(rig=family, reference=REF, duration=DUR))
    kp = np.asarray(prep.cparams.gains.kp)
    assert kp.shape == (3,) and len(set(kp.tolist())) == 3  # designed on each member's inertia


def test_rig_family_checks_name_the_field():
    with pytest.raises(ConfigError, match=r"rig field load.torque has shape \(3,\): expected a number or an array "
                                          r"of shape \(4,\)"):
        prepare_batch(ScenarioBatch(rig=_family(), seed=[0, 1, 2, 3], duration=DUR))
    with pytest.raises(ConfigError, match=r"rigs\[0\] has fields that are arrays"):
        prepare_batch(ScenarioBatch(rig=[_family()] * 3, duration=DUR))


def test_prepare_batch_of_scenarios_checks_the_run_wide_options():
    def scenario(duration):
        return Scenario(rig=None, reference=REF, disturbance=None, gains=None, duration=duration)

    with pytest.raises(ConfigError, match=r"scenarios differ in duration \(\['0.1', '0.2'\]\): expected one duration"):
        prepare_batch([scenario(0.1), scenario(0.2)])
    with pytest.raises(ConfigError, match="expected a non-empty sequence of Scenario"):
        prepare_batch([])


def test_shared_inputs_are_set_up_once_and_not_mapped():
    prep = prepare_batch(ScenarioBatch(rig="ehra-rig-v1", reference=REF, gains=GAINS, duration=DUR, size=1000))
    assert prep.size == 1000 and prep.seeds == list(range(1000))
    # only the keys differ between the members
    assert sum(prep.batched) == 1
    assert np.asarray(prep.rig.load.torque).shape == (1000,)


def test_stack_keeps_the_leaf_types():
    out = stack([{"a": 1, "b": 2.0, "c": True}, {"a": 3, "b": 4, "c": False}])
    assert out["a"].dtype == np.int64 and out["b"].dtype == np.float64 and out["c"].dtype == np.bool_
    with pytest.raises(ConfigError, match="differ in structure"):
        stack([{"a": 1.0}, {"a": 1.0, "b": 2.0}])
