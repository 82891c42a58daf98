"""What ``ehra tune --config`` and ``ehra compare --config`` do with each key of a run
configuration: honour it (rig, plant, delay, reference and disturbance) or refuse it by
name (``ehra.tune.scenarios.NOT_FOR_TUNING``); never drop it silently (issue 21)."""

import dataclasses

import numpy as np
import pytest

from ehra.sim import simulate
from ehra.cli import main as cli_main
from ehra.controllers import get_controller, make_gains
from ehra.presets import get_preset
from ehra.scenario import DEFAULTS, TOP_KEYS
from ehra.tune import TuneSettings, evaluate_heldout
from ehra.tune.compare import CompareSettings, heldout_set
from ehra.tune.objective import Constraints, evaluate_population
from ehra.tune.scenarios import NOT_FOR_TUNING, rig_file_scenario


@pytest.mark.parametrize("command", ["tune", "compare"])
@pytest.mark.parametrize("line, name, instead", [
    ("duration = 20.0", "duration", "--train-duration"),
    ("seed = 5", "seed", "--seed"),
    ("store_every = 4", "store_every", "stores no signals"),
    ("allow_infeasible = true", "allow_infeasible", "left out and listed"),
    ('plant = "fmu"\nfmu = "x.fmu"', "fmu", "own plant models"),
])
def test_a_key_a_tuning_cannot_honour_is_refused_by_name(tmp_path, capsys, command, line, name, instead):
    cfg = tmp_path / "rig.toml"
    cfg.write_text(line + "\n[rig.actuator]\ninertia = 0.12\n")
    argv = [command, "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"]
    argv += ["--controller", "pid"] if command == "tune" else ["--controllers", "pid"]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert name in err and instead in err and "remove them from the file" in err
    assert not (tmp_path / "o").exists()


def test_every_run_configuration_key_is_honoured_or_listed():
    # a key added to the run configuration must be decided for tuning: honoured by
    # rig_file_scenario's callers (below) or refused in NOT_FOR_TUNING
    honoured = {"preset", "rig", "plant", "controller", "gains", "delay_steps", "reference", "case", "disturbance"}
    assert set(TOP_KEYS) == honoured | set(NOT_FOR_TUNING), set(TOP_KEYS) ^ (honoured | set(NOT_FOR_TUNING))


def test_defaults_of_a_written_run_configuration_are_accepted():
    table = {k: DEFAULTS[k] for k in ("duration", "seed", "store_every", "allow_infeasible")}
    sc, has_ref = rig_file_scenario({**table, "delay_steps": 2, "case": "chirp"}, "--config x")
    assert sc.delay_steps == 2 and has_ref


def test_the_rig_files_delay_reaches_every_tuning_run():
    rig = get_preset("ehra-rig-v1")
    st = TuneSettings(train_scenarios=2, train_duration=0.4, delay_steps=2)
    train = st.training_set(rig)
    assert [s.delay_steps for s in train] == [2, 2]
    ev, _ = heldout_set(rig, CompareSettings(controllers=("pid",), eval_seeds=1, eval_duration=0.4,
                                             cases=("sinusoidal", "multistep"), delay_steps=2))
    assert all(s.delay_steps == 2 for scen in ev.values() for s in scen)
    # the tuner's objective is the RMSE of exactly these runs, delay included
    ev_pop = evaluate_population("pid", [{}], train, rig, duration=0.4, constraints=Constraints(delay_scenarios=0))
    single = [simulate(dataclasses.replace(s, controller="pid")).metrics["rmse_rad"] for s in train]
    np.testing.assert_allclose(ev_pop.rmse[0], single, rtol=1e-12)
    undelayed = [simulate(dataclasses.replace(s, controller="pid", delay_steps=0)).metrics["rmse_rad"] for s in train]
    assert not np.allclose(single, undelayed, rtol=1e-6)  # the delay changes the runs
    # the held-out cases run as one batch (references of two kinds): each row is its single run
    df = evaluate_heldout("pid", {"default": make_gains(get_controller("pid"), {})}, ev, rig, duration=0.4)
    assert df.case.tolist() == ["sinusoidal", "multistep"]
    for case, row in zip(df.case, df.itertuples()):
        one = simulate(dataclasses.replace(ev[case][0], controller="pid")).metrics["rmse_rad"]
        assert row.rmse_rad == pytest.approx(one, rel=1e-11)


def test_tune_follows_the_rig_files_reference_and_judges_it_held_out(tmp_path, capsys):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('delay_steps = 1\n[reference]\nkind = "Sine"\namplitude = 0.3\nfrequency = 1.0\n'
                   '[disturbance]\nbase = "none"\nstep_times = [0.1]\nstep_values = [10.0]\n')
    out = tmp_path / "t"
    assert cli_main(["tune", "--controller", "pid", "--config", str(cfg), "--budget", "4", "--popsize", "4",
                     "--train-scenarios", "1", "--train-duration", "0.3", "--accept-duration", "0", "--eval-seeds", "1",
                     "--eval-cases", "sinusoidal", "--eval-duration", "0.3", "--no-progress", "--out", str(out)]) == 0
    import pandas as pd

    held = pd.read_csv(out / "heldout.csv")
    assert sorted(set(held.case)) == ["config", "sinusoidal"]
    text = (out / "gains.toml").read_text()
    assert "frequency = 1.0" in text and "delay_steps = 1" in text, text


def test_load_steps_stay_within_what_the_rig_holds():
    """On a rig that holds 3/4 of its relief setting, the paper's +50 % load step and the
    tuner's +25-75 % steps are loads no controller holds (the relief opens, the actuator
    is back-driven); the tuner caps them at what the rig holds (LOAD_SHARE of the relief
    crack x displacement) and binds nowhere else in the family."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from rig_family import FAMILY, HELD_OUT, family_rig

    from ehra.disturbances import paper_disturbance
    from ehra.tune.scenarios import (LOAD_SHARE, heldout_disturbance, holding_torque, load_step_note,
                                     max_load_step, training_set)

    binds = {n for n in [*FAMILY, *HELD_OUT] if load_step_note(family_rig(n))}
    assert binds == {"heavily-loaded"}  # docs/tuning.md
    rig = family_rig("heavily-loaded")
    hold, load = holding_torque(rig), float(rig.load.torque)
    for s in training_set(rig, 6, 3.0):
        d = s.disturbance
        assert load + d.step_values[0] + d.sine_amplitude + 3 * d.noise_std <= LOAD_SHARE * hold + 1e-9
        assert d.step_values[0] > 0  # capped, not removed
    d = heldout_disturbance(rig, 3.0)
    assert load + d.step_values[0] + d.sine_amplitude + 3 * d.noise_std == pytest.approx(LOAD_SHARE * hold)
    # the physics behind the cap: the default FSMC holds the capped step within pressure,
    # and with the paper's step the relief opens whatever it does
    ev, _ = heldout_set(rig, CompareSettings(controllers=("fsmc",), eval_seeds=1, eval_duration=3.0,
                                             cases=("sinusoidal",)))
    sc = ev["sinusoidal"][0].replace(controller="fsmc")
    assert sc.disturbance == d and sc.duration == 3.0
    assert simulate(sc).status == "ok"
    paper = dataclasses.replace(paper_disturbance(load, 3.0), step_times=(0.9, 2.1))
    assert simulate(sc.replace(disturbance=paper)).status == "overpressure"
    # ehra-rig-v1: the largest training step (75 % of 40 N m) and the paper's are below the cap
    v1 = get_preset("ehra-rig-v1")
    assert max_load_step(v1, 7.5, 1.0) > 0.75 * 40.0 and heldout_disturbance(v1, 10.0).step_values == (20.0, -20.0)
