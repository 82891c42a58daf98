"""Shipped tuned gains, statistics over seeds, the IBSOC ablation and the fixes they needed."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pandas as pd
import pytest

import ehra  # noqa: F401
from ehra.controllers import get_controller, make_gains
from ehra.presets import get_preset
from ehra.references import Sawtooth, Sine
from ehra.sensors import Obs
from ehra.studies import ablation, fair
from ehra.studies.study import load_study
from ehra.tune.shipped import SHIPPED_CONTROLLERS, SHIPPED_SETTINGS, generate, load_gain_sets, shipped_dir

RIG = get_preset("ehra-rig-v1")


# --- fixes ------------------------------------------------------------------------


def test_ibsoc_dob_switch_acts_in_observer_mode():
    spec = get_controller("ibsoc")
    obs = Obs(t=0.0, theta=0.01, omega=0.2, p1=4.6e6, p2=0.5e6)
    from ehra.references import Ref

    ref = Ref(r=0.0, r1=1.0, r2=0.0, r3=0.0)
    out = {}
    for dob in (True, False):
        params = spec.make_params(RIG, make_gains(spec, {"dob": dob}), None)
        state = spec.init(params)
        # an ESO that already estimates a disturbance of -300 rad/s^2 (the 40 N m load)
        state = state._replace(eso=state.eso._replace(xh=jax.numpy.array([0.01, 0.2, 60.0, -300.0]),
                                                      started=jax.numpy.asarray(True)))
        u, new = jax.jit(spec.step)(state, obs, ref, params)
        out[dob] = (float(u), float(new.diag["d_hat"]))
    assert out[False][1] == 0.0 and out[True][1] != 0.0
    # the law's d_hat enters alpha3 (-d_hat) and its derivative: the commands differ
    assert abs(out[True][0] - out[False][0]) > 1e-3


def test_batch_structure_tells_reference_kinds_apart():
    from ehra.sim.loop import TreeStructure

    a = jax.tree.structure(Sine(amplitude=0.5, frequency=0.5))
    b = jax.tree.structure(Sawtooth(amplitude=0.4, period_s=4.0, rise_time=3.4))
    # JAX holds these two treedefs equal (4 fields each); the static key must not
    assert TreeStructure(a) != TreeStructure(b)
    assert TreeStructure(a) == TreeStructure(jax.tree.structure(Sine(amplitude=1.0, frequency=2.0)))
    assert hash(TreeStructure(a)) == hash(TreeStructure(jax.tree.structure(Sine(amplitude=1.0, frequency=2.0))))



def test_fmu_step_cache_tells_reference_kinds_apart():
    """The FMU loop's compiled-step cache is keyed by the constants' bytes: a Sine and a
    Sawtooth with the same leaf values must not share a compiled step."""
    from ehra.interop.fmu_plant import _step_key

    sine = Sine(amplitude=0.4, frequency=4.0, phase=3.4)
    saw = Sawtooth(amplitude=0.4, period_s=4.0, rise_time=3.4)
    assert [float(x) for x in jax.tree.leaves(sine)] == [float(x) for x in jax.tree.leaves(saw)]
    assert _step_key("spec", False, (sine,)) != _step_key("spec", False, (saw,))
    assert _step_key("spec", False, (sine,)) == _step_key("spec", False, (Sine(amplitude=0.4, frequency=4.0, phase=3.4),))

# --- shipped tuned gains ----------------------------------------------------------------


def test_shipped_gains_cover_the_study_and_load():
    study = load_study("ehra-paper-v1")
    assert set(study.controllers) <= set(SHIPPED_CONTROLLERS)
    sets = load_gain_sets("tuned", study.controllers)
    from ehra.config import load_toml

    for c in study.controllers:
        spec = get_controller(c)
        g = make_gains(spec, sets[c])
        spec.make_params(RIG, g, 2.0)  # valid on the rig they were tuned on
        tab = load_toml(shipped_dir() / f"{c}.toml")["tuning"]
        assert tab["budget"] == SHIPPED_SETTINGS.budget and tab["seed"] == SHIPPED_SETTINGS.seed
        assert tab["train_objective_tuned_rad"] <= tab["train_objective_default_rad"] or c == "pid"


def test_shipped_gains_command_is_deterministic(tmp_path):
    # the generator of the shipped files on a tiny budget: same seed -> same bytes
    s = dataclasses.replace(SHIPPED_SETTINGS, budget=8, popsize=4, train_scenarios=1, train_duration=0.3,
                            accept_duration=0.6)
    a = generate(["pid"], settings=s, dest=tmp_path / "a", progress=False, log=lambda *_: None)
    b = generate(["pid"], settings=s, dest=tmp_path / "b", progress=False, log=lambda *_: None)
    assert a["pid"]["file"].read_bytes() == b["pid"]["file"].read_bytes()
    sets = load_gain_sets(tmp_path / "a", ["pid"])
    assert set(sets["pid"]) >= {"kp", "ki", "kd", "tf"}
    with pytest.raises(ehra.errors.ConfigError, match="no gains file for controller 'fsmc'"):
        load_gain_sets(tmp_path / "a", ["pid", "fsmc"])


# --- statistics over seeds --------------------------------------------------------------


def test_seed_grid_starts_with_the_study_seeds_and_is_distinct():
    study = load_study("ehra-paper-v1")
    g = fair.seed_grid(study, 10)
    assert {c: s[0] for c, s in g.items()} == study.case_seeds()
    allseeds = [s for v in g.values() for s in v]
    assert len(set(allseeds)) == len(allseeds) == 40
    assert fair.seed_grid(study, 3)["chirp"] == g["chirp"][:3]


def test_run_seeds_matches_single_runs_and_gives_cis():
    from ehra.sim import simulate

    base = load_study("ehra-paper-v1")
    study = base.replace(duration=0.4, controllers=["pid"], featured="pid")
    tuned = {"pid": {"kp": 500.0, "ki": 2000.0}}
    case = "sinusoidal"
    one = study.replace(cases=[e for e in study.to_dict()["cases"] if e["name"] == case])
    df = fair.run_seeds(one, {"default": {}, "tuned": tuned}, 3, progress=False)
    assert len(df) == 6 and set(df["gains"]) == {"default", "tuned"}
    # the batch member of seed 0 is the single run of the study's seed
    r0 = df[(df.gains == "tuned") & (df.scenario == 0)].iloc[0]
    res = simulate(one.rig(), "pid", one.case(case).reference(), one.disturbance_obj(), gains=tuned["pid"],
                   duration=0.4, seed=one.case_seeds()[case])
    assert r0["rmse_rad"] == pytest.approx(float(res.metrics["rmse_rad"]), rel=1e-9)
    st = fair.cell_stats(df)
    for r in st.itertuples():
        assert r.n == 3 and r.rmse_rad_lo <= r.rmse_rad <= r.rmse_rad_hi
    tv = fair.tuned_vs_default(df)
    assert len(tv) == 1 and tv.iloc[0]["n_pairs"] == 3
    d = df.pivot(index="scenario", columns="gains", values="rmse_rad")
    assert tv.iloc[0]["win_rate"] == pytest.approx(float(np.mean(d["tuned"] < d["default"])))
    assert tv.iloc[0]["mean_diff"] == pytest.approx(float(np.mean(d["default"] - d["tuned"])))
    md = fair.stats_markdown(one, df, 3)
    assert "| sinusoidal | tuned |" in md and "Tuned against default" in md


# --- ablation ------------------------------------------------------------------------


def test_ablation_variants_differ_by_one_part():
    v = ablation.VARIANTS
    assert len(v) == 10
    full, plain = v["full"]["switches"], v["plain"]["switches"]
    for part, (on, off) in ablation.PARTS.items():
        minus, plus = v[f"-{part}"]["switches"], v[f"+{part}"]["switches"]
        assert {k for k in full if full[k] != minus[k]} == set(off)
        assert {k for k in plain if plain[k] != plus[k]} == set(on)
    assert v["plain"]["fields"] == ("k1", "k2", "k3")
    assert "gamma_a" not in v["-adapt"]["fields"] and "ilc_rate" not in v["-learning"]["fields"]
    assert "omega_o" not in v["-observer"]["fields"] and "l" in v["-observer"]["fields"]
    for name, spec in v.items():  # every variant builds on the rig
        g = make_gains(get_controller("ibsoc"), spec["switches"])
        get_controller("ibsoc").make_params(RIG, g, 2.0)


def test_contributions_are_paired_differences():
    rows = []
    rng = np.random.default_rng(0)
    for i in range(8):
        b = 1.0 + rng.uniform()
        for v, val in (("full", b), ("-dob", b + 0.5), ("plain", 3 * b), ("+dob", 3 * b - 1.0)):
            rows.append({"case": "c", "controller": v, "scenario": i, "status": "ok", "rmse_rad": val})
    c = ablation.contributions(pd.DataFrame(rows), "rmse_rad")
    rem = c[(c.how == "removed")].iloc[0]
    add = c[(c.how == "added")].iloc[0]
    assert rem["part"] == "dob" and rem["mean_diff"] == pytest.approx(0.5)
    assert rem["diff_lo"] == pytest.approx(0.5) and rem["base_win_rate"] == 1.0
    assert add["mean_diff"] == pytest.approx(-1.0) and add["base_win_rate"] == 0.0


def test_periodic_case_repeats_with_the_reference():
    study = load_study("ehra-paper-v1")
    ref, dist = ablation.periodic_case(study)
    period = float(ref.period)
    assert (float(dist.sine_frequency) * period) % 1.0 == pytest.approx(0.0)
    assert len(dist.step_times) == 0 and float(dist.leakage_end) == float(dist.leakage_start)
