"""ehra.scenario: the one description of a run (parser, old spellings, pytree, shortcuts)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ehra.disturbances import Disturbance, paper_disturbance
from ehra.errors import ConfigError
from ehra.params import to_dict
from ehra.references import paper_case
from ehra.scenario import DISTURBANCES, REFERENCES, Scenario, controller_names, parse_scenario, plant_names
from ehra.sim import prepare, simulate


@pytest.mark.parametrize(
    "table, needle",
    [
        ({"rig": "ehra-rig-v1"}, "preset = 'ehra-rig-v1'"),
        ({"rig_overrides": {"actuator": {"inertia": 0.12}}}, "[rig.<component>]"),
        ({"disturbance": {"preset": "paper"}}, "disturbance.base = 'paper'"),
        ({"reference": {"kind": "sine", "amplitude": 0.3}}, "kind = 'Sine'"),
        ({"reference": {"kind": "multistep"}}, "kind = 'MultiStep'"),
        ({"reference": {"case": "chirp"}}, "case = 'chirp' in the scenario table"),
        ({"colour": 1}, "colour"),
        ({"disturbance": "windy"}, "'paper'"),
    ],
)
def test_old_and_wrong_spellings_name_the_spelling_to_write(table, needle):
    with pytest.raises(ConfigError) as exc:
        parse_scenario(table)
    assert needle in str(exc.value)


def test_parse_defaults_and_the_papers_numbers_in_one_place():
    sc, cfg = parse_scenario({"duration": 4.0})
    assert sc.controller == "pid" and sc.plant == "hifi" and cfg["preset"] == "ehra-rig-v1"
    assert sc.reference == paper_case("sinusoidal")
    assert to_dict(sc.disturbance) == to_dict(Disturbance())  # the default: nominal load only
    named, _ = parse_scenario({"duration": 4.0, "disturbance": "paper"})
    assert to_dict(named.disturbance) == to_dict(paper_disturbance(40.0, 4.0))  # the ramp spans the run
    # a table over the paper's disturbance, and a whole reference of the registry's spelling
    sc2, _ = parse_scenario({"disturbance": {"base": "paper", "noise_std": 2.0},
                             "reference": {"kind": "Chirp", "amplitude": 0.3}})
    assert sc2.disturbance.noise_std == 2.0 and sc2.disturbance.sine_amplitude == 5.0
    assert type(sc2.reference) is REFERENCES["Chirp"] and sc2.reference.amplitude == 0.3
    assert set(DISTURBANCES) == {"paper", "none"}
    assert {"hifi", "design"} <= set(plant_names()) and "ibsoc" in controller_names()


def test_scenario_is_a_validated_pytree():
    sc, _ = parse_scenario({"duration": 0.1, "plant": "design"})
    leaves, treedef = jax.tree.flatten(sc)
    assert leaves and jax.tree.unflatten(treedef, leaves) == sc
    doubled = jax.tree.map(lambda x: x, sc)
    assert isinstance(doubled, Scenario) and doubled.duration == 0.1
    for bad, needle in (({"duration": -1.0}, "duration"), ({"seed": -3}, "seed"), ({"delay_steps": 1.5}, "delay_steps"),
                        ({"store_every": 0}, "store_every")):
        with pytest.raises(ConfigError, match=needle):
            sc.replace(**bad)


def test_simulate_takes_a_scenario_and_prepare_resolves_the_shortcuts():
    sc, _ = parse_scenario({"duration": 0.1, "plant": "design", "seed": 4, "delay_steps": 1})
    a = simulate(sc)
    b = simulate(sc.rig, "pid", sc.reference, sc.disturbance, plant="design", duration=0.1, seed=4, delay_steps=1)
    for name in ("theta", "u", "meas_p1"):
        np.testing.assert_array_equal(a.signals[name], b.signals[name])
    # shortcuts: preset, case and disturbance names are resolved once, by prepare
    prep = prepare(Scenario(rig="ehra-rig-v1", reference="chirp", disturbance="paper", gains={"kp": 10.0},
                            duration=0.5))
    assert prep.scenario.reference == paper_case("chirp") and prep.n_steps == 500
    assert to_dict(prep.scenario.disturbance) == to_dict(paper_disturbance(40.0, 0.5))
    assert prep.gains.kp == 10.0
