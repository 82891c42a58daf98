"""ehra.tune, the search: the long-horizon acceptance check, the rig-derived search space
(issue 22: every point a valid controller, the bounds from the rig's loop figures) and the
space-filling start (lhs-cmaes). Split from tests/test_tune.py so that the suite's two
workers share the long tunings (README)."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from ehra.controllers import get_controller, make_gains
from ehra.presets import get_preset
from ehra.errors import ConfigError
from ehra.tune import TuneSettings, check_disjoint, decode, encode, evaluation_set, tunable_fields, tune
from ehra.tune.optimise import resolved_gains


# --- long-horizon acceptance check ---------------------------------------------


_ACCEPT = dict(budget=8, popsize=4, train_scenarios=2, train_duration=0.5, seed=0, accept_duration=1.0)


def _failing_acceptance(monkeypatch, n_fail):
    """Make the acceptance runs (duration = accept_duration) of the first ``n_fail``
    candidates tried fail, as a long-horizon instability would."""
    import ehra.tune.objective as obj
    import ehra.tune.optimise as opt

    real, tried = obj.evaluate_population, []

    def fake(spec, candidates, scenarios, rig, **kw):
        ev = real(spec, candidates, scenarios, rig, **kw)
        if kw["duration"] != _ACCEPT["accept_duration"]:
            return ev
        feasible, reason = ev.feasible.copy(), list(ev.reason)
        for j in range(len(candidates)):
            if len(tried) < n_fail:
                feasible[j], reason[j] = False, "status unstable (forced)"
            tried.append(j)
        return ev._replace(feasible=feasible, reason=reason)

    monkeypatch.setattr(opt, "evaluate_population", fake)


def test_acceptance_returns_the_next_candidate_when_the_best_fails(rig, monkeypatch):
    settings = TuneSettings(**_ACCEPT)
    plain = tune("pid", rig, settings, progress=False)
    off = tune("pid", rig, dataclasses.replace(settings, accept_duration=0.0), progress=False)
    assert off.acceptance is None and off.accept_rank is None
    feas = plain.history[plain.history.feasible].sort_values(["objective", "evaluation"], kind="stable")
    assert len(feas) >= 2 and plain.accept_rank == 1  # nothing forced: the training best passes
    assert dataclasses.asdict(plain.gains) == dataclasses.asdict(off.gains)
    _failing_acceptance(monkeypatch, 1)
    res = tune("pid", rig, settings, progress=False)
    assert res.accept_rank == 2 and list(res.acceptance.passes) == [False, True]
    assert res.acceptance.reason.iloc[0] == "status unstable (forced)"
    second = feas.iloc[1]
    assert int(res.acceptance.evaluation.iloc[1]) == int(second.evaluation)
    assert res.objective == float(second.objective) and res.gains.kp == float(second.kp)
    # deterministic: the same tuning again gives the same gains and acceptance table
    _failing_acceptance(monkeypatch, 1)
    again = tune("pid", rig, settings, progress=False)
    assert dataclasses.asdict(again.gains) == dataclasses.asdict(res.gains)
    pd.testing.assert_frame_equal(again.acceptance, res.acceptance)


def test_acceptance_says_so_when_no_candidate_passes(rig, monkeypatch):
    from ehra.tune import TuningRejected, acceptance_scenarios

    settings = TuneSettings(**_ACCEPT)
    check_disjoint(acceptance_scenarios(rig, settings), evaluation_set(rig, 5, 10.0, seed=0))
    _failing_acceptance(monkeypatch, 10**6)
    with pytest.raises(TuningRejected, match="none of the .* feasible candidates passes the acceptance check") as exc:
        tune("pid", rig, settings, progress=False)
    acc = exc.value.result.acceptance
    assert len(acc) == int(exc.value.result.history.feasible.sum()) and not acc.passes.any()
    with pytest.raises(ConfigError, match="accept_duration"):
        TuneSettings(accept_duration=-1.0)


# --- the search space derived from the rig (issue 22, item 1) -------------------


def _space(name, rig):
    from ehra.tune.rigspace import rig_space

    spec = get_controller(name)
    g = resolved_gains(spec, rig, make_gains(spec), 2.0)
    return spec, g, tunable_fields(spec.gains_cls, start=g, space=rig_space(spec, rig, g))


def test_rig_space_kp_bound_is_the_design_models_stability_limit(rig):
    # kp_hi = KP_HEADROOM x the proportional gain at which the sampled design model with
    # the drive lag loses stability (the closed loop's poles, not the margin formula)
    from ehra.margins import margins
    from ehra.tune.rigspace import KP_HEADROOM, rig_figures

    spec, g, fields = _space("pid", rig)
    kp_stab = rig_figures(rig, "pid", g)["kp_stab"]
    assert {f.name: f for f in fields}["kp"].hi == pytest.approx(KP_HEADROOM * kp_stab)
    p_only = {"ki": 0.0, "kd": 0.0, "tf": float(g.tf)}
    assert margins(rig, "pid", {**p_only, "kp": 0.97 * kp_stab}, plant="design+drive")["stable"]
    assert not margins(rig, "pid", {**p_only, "kp": 1.03 * kp_stab}, plant="design+drive")["stable"]


@pytest.mark.parametrize("rig_name", ["ehra-rig-v1", "heavy-soft", "light-stiff"])
def test_every_point_of_the_fpid_space_is_a_valid_controller(rig_name):
    # FPID requires dkp <= kp (and dki <= ki, dkd <= kd): the rig space tunes them as
    # fractions of their base gains, so no candidate of the box is refused
    from scipy.stats import qmc

    from rig_family import family_rig
    from ehra.tune.objective import _valid_gains

    rig = get_preset("ehra-rig-v1") if rig_name == "ehra-rig-v1" else family_rig(rig_name)
    spec, g, fields = _space("fpid", rig)
    assert {f.name: f.of for f in fields if f.of} == {"dkp": "kp", "dki": "ki", "dkd": "kd"}
    pts = np.vstack([qmc.LatinHypercube(d=len(fields), seed=1).random(64), np.zeros(len(fields)), np.ones(len(fields))])
    for z in pts:
        vals = decode(fields, z, g)
        assert vals["dkp"] <= vals["kp"] and vals["dki"] <= vals["ki"] and vals["dkd"] <= vals["kd"]
        gains, why = _valid_gains(spec, rig, g, vals, {2.0})
        assert why == "", (z, why)
    # the declared box (ehra 0.1) does produce refused candidates: the test can fail
    declared = tunable_fields(spec.gains_cls, start=g)
    bad = [z for z in pts if _valid_gains(spec, rig, g, decode(declared, z), {2.0})[1]]
    assert bad
    np.testing.assert_allclose(encode(fields, make_gains(spec, decode(fields, pts[3], g), base=g)), pts[3], atol=1e-12)


def test_rig_space_covers_the_defaults_and_the_wider_integral_range():
    # the heavy rig of the issue: the box now reaches ki ~ 2e4 (the 0.1 box stopped at
    # 3000 x a rule ki of 1.5 there; the rule changed since), and holds the default
    from rig_family import family_rig

    rig = family_rig("heavy-soft")
    for name in ("pid", "pidff", "fpid"):
        spec, g, fields = _space(name, rig)
        for f in fields:
            v = float(getattr(g, f.name)) / (float(getattr(g, f.of)) if f.of else 1.0)
            assert f.lo <= v <= f.hi, (name, f)
    ki = {f.name: f for f in _space("pid", rig)[2]}["ki"]
    assert ki.scale == "log" and ki.hi >= 2e4


def test_fpid_tuning_has_no_invalid_candidates(rig):
    settings = TuneSettings(budget=8, popsize=8, train_scenarios=1, train_duration=0.3, seed=0, accept_duration=0.0,
                            optimiser="random")
    res = tune("fpid", rig, settings, progress=False)
    assert res.invalid == 0 and res.evaluations == 8
    old = tune("fpid", rig, dataclasses.replace(settings, space="declared"), progress=False)
    assert old.invalid > 0  # the declared box: some of the same budget refused


def test_lhs_cmaes_starts_with_a_space_filling_design_and_resumes(rig, tmp_path):
    settings = TuneSettings(budget=16, popsize=4, train_scenarios=1, train_duration=0.3, seed=0, accept_duration=0.0,
                            optimiser="lhs-cmaes")
    assert settings.init_generations == 1
    res = tune("pid", rig, settings, progress=False)
    z = res.history[res.history.generation == 0][[f"z_{f.name}" for f in res.fields]].to_numpy()
    # a Latin hypercube: each coordinate's 4 points fall in 4 different quarters
    for j in range(z.shape[1]):
        assert sorted(np.floor(z[:, j] * 4).astype(int)) == [0, 1, 2, 3]

    def stop(gen, ev):
        if gen == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tune("pid", rig, settings, out=tmp_path / "r", progress=False, callback=stop)
    again = tune("pid", rig, settings, out=tmp_path / "r", progress=False)
    pd.testing.assert_frame_equal(again.history.drop(columns="generation_wall_s"),
                                  res.history.drop(columns="generation_wall_s"))


# --- gains bound to their rig (issue 22, item 5) --------------------------------
