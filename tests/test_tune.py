"""ehra.tune: search space, scenarios, constraints, gains files, and one real tuning.

The tuning test is the issue's "Done when": a small controller (PID) tuned on short
scenarios with a small budget beats its default on held-out seeds while meeting the
constraints, and an interrupted tuning resumed ends with the same gains.
"""

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import ehra
from ehra.cli import main as cli_main
from ehra.verdict import Finding, Verdict
from ehra.controllers import ControllerSpec, get_controller, list_controllers, make_gains
from ehra.errors import ConfigError
from ehra.params import param, params_dataclass
from ehra.sim.result import Result
from ehra.tune import (
    Constraints,
    TuneSettings,
    check_disjoint,
    decode,
    encode,
    evaluate_heldout,
    evaluation_set,
    read_gains,
    training_set,
    tunable_fields,
    tune,
    violations,
    write_gains,
)
from ehra.presets import get_preset
from ehra.tune.optimise import resolved_gains
from ehra.tune.space import TunableField, parse_bound

# --- search space ------------------------------------------------------------


@pytest.mark.parametrize("name", ["pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff"])
@pytest.mark.parametrize("rig_name", ["ehra-rig-v1", "heavy-soft"])
def test_builtin_declarations_contain_the_defaults(name, rig_name):
    # the start point is the default resolved on the rig given (its gains follow the rig)
    from rig_family import family_rig

    spec = get_controller(name)
    rig = get_preset("ehra-rig-v1") if rig_name == "ehra-rig-v1" else family_rig(rig_name)
    g = resolved_gains(spec, rig, make_gains(spec), 2.0)
    fields = tunable_fields(spec.gains_cls, start=g)
    assert fields
    for f in fields:
        assert f.lo <= float(getattr(g, f.name)) <= f.hi, f
    z = encode(fields, g)
    back = decode(fields, z)
    for f in fields:  # the defaults survive the round trip through normalised coordinates
        assert back[f.name] == pytest.approx(float(getattr(g, f.name)), rel=1e-12)


def test_scales_map_the_box_onto_the_bounds():
    lg = TunableField("k", 10.0, 1000.0, "log")
    lin = TunableField("r", 0.2, 1.0, "linear")
    assert lg.from_unit(0.5) == pytest.approx(100.0, rel=1e-14)  # geometric midpoint
    assert lin.from_unit(0.5) == pytest.approx(0.6, rel=1e-14)
    assert lg.to_unit(5.0) == 0.0 and lg.to_unit(1e4) == 1.0  # clipped into the box


@params_dataclass
class _PlainGains:
    a: float = param(2.0, "-", 0.0)
    b: float = param(0.0, "-", 0.0, lo_open=False)  # zero default: not tuned by the fallback


@params_dataclass
class _MetaGains:
    a: float = dataclasses.field(default=2.0, metadata={"tune": (1.0, 4.0, "linear")})
    b: float = 3.0


def test_custom_gains_get_tuning_for_free():
    assert tunable_fields(_PlainGains) == [TunableField("a", 0.2, 20.0, "log")]
    assert tunable_fields(_MetaGains) == [TunableField("a", 1.0, 4.0, "linear")]
    assert tunable_fields(_MetaGains, bounds={"b": (1.0, 9.0, "log")})[-1] == TunableField("b", 1.0, 9.0, "log")
    pid = get_controller("pid")
    start = resolved_gains(pid, get_preset("ehra-rig-v1"), make_gains(pid), None)
    assert [f.name for f in tunable_fields(pid.gains_cls, names=["kp"], start=start)] == ["kp"]
    with pytest.raises(ConfigError, match="relative to the start value"):  # a rig-rule gain needs the rig
        tunable_fields(pid.gains_cls, names=["kp"])


@pytest.mark.parametrize(
    "bounds, match",
    [
        ({"a": (3.0, 1.0, "log")}, "lo < hi"),
        ({"a": (0.0, 1.0, "log")}, "lo > 0"),
        ({"a": (1.0, 2.0, "cubic")}, "scale"),
        ({"nope": (1.0, 2.0, "log")}, "nope"),
    ],
)
def test_bad_declarations_name_the_field(bounds, match):
    with pytest.raises(ConfigError, match=match):
        tunable_fields(_MetaGains, bounds=bounds)


def test_parse_bound():
    assert parse_bound("kp=10:3000") == ("kp", (10.0, 3000.0, "log"))
    assert parse_bound("r=0:1:linear") == ("r", (0.0, 1.0, "linear"))
    with pytest.raises(ConfigError, match="NAME=LO:HI"):
        parse_bound("kp=10")


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="multiple of the population"):
        TuneSettings(budget=10, popsize=8)
    with pytest.raises(ConfigError, match="popsize"):
        TuneSettings(budget=8, popsize=2)


def test_the_documented_custom_controller_tunes_for_free(rig):
    text = (Path(__file__).resolve().parents[1] / "docs" / "controllers.md").read_text()
    exec(compile(re.findall(r"```python\n(.*?)```", text, flags=re.S)[0], "docs/controllers.md", "exec"), {})
    spec = get_controller("pff")
    assert tunable_fields(spec.gains_cls) == [TunableField("kp", 20.0, 2000.0, "log"), TunableField("kff", 0.1, 10.0, "log")]
    res = tune("pff", rig, TuneSettings(budget=4, popsize=4, train_scenarios=1, train_duration=0.5, accept_duration=1.0),
               progress=False)
    assert res.evaluations == 4 and len(res.history) == 5
    assert res.objective <= res.default_objective


# --- scenarios ---------------------------------------------------------------


def test_training_and_evaluation_sets_are_disjoint(rig):
    train = training_set(rig, 6, 5.0, seed=3)
    ev = evaluation_set(rig, 5, 10.0, seed=3)
    check_disjoint(train, ev)
    assert len({s.seed for s in train}) == 6
    assert {s.seed for s in train}.isdisjoint({s.seed for v in ev.values() for s in v})
    assert training_set(rig, 6, 5.0, seed=3) == train  # deterministic
    assert training_set(rig, 6, 5.0, seed=4) != train
    for s in train:  # the load steps fall inside the run
        assert 0 < s.disturbance.step_times[0] < s.disturbance.step_times[1] < 5.0
    leak = ev["sinusoidal"][0]._replace(seed=train[0].seed)
    with pytest.raises(ConfigError, match="also in the training set"):
        check_disjoint(train, {"sinusoidal": [leak]})


# --- constraints -------------------------------------------------------------


def _fake(rig, *, sat=0.0, chat=1.0, p=5e6, bad=-1):
    n = 10
    sig = {"p1": np.full((2, n), p), "p2": np.full((2, n), 1e6)}
    m = {"saturated_frac": np.array([0.0, sat]), "chatter_p99_rad_s": np.array([1.0, chat]), "rmse_rad": np.zeros(2)}
    return Result(signals=sig, metrics=m, first_bad_step=np.array([-1, bad]))


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"sat": 0.5}, "saturated"),
        ({"chat": 100.0}, "chatter"),
        ({"p": 25e6}, "pressure"),
        ({"bad": 3}, "status nonfinite"),
    ],
)
def test_each_constraint_rejects(rig, kw, match):
    reasons, excess = violations(_fake(rig, **kw), rig, Constraints())
    if "p" in kw:  # the pressure is in both runs of the fake batch
        assert match in reasons[0]
    else:
        assert reasons[0] == "" and excess[0] == 0.0
    assert match in reasons[1] and excess[1] > 0


def test_constraints_read_a_verdict_when_the_result_has_one(rig):
    res = _fake(rig)
    res.__dict__["_verdict"] = [Verdict("ok"), Verdict("unstable", (Finding("unstable", 0.5, "u", 9.0, 1.0, "x"),))]
    reasons, _ = violations(res, rig, Constraints())
    assert reasons == ["", "status unstable"]


# --- gains files -------------------------------------------------------------


def test_gains_file_round_trip_and_errors(tmp_path):
    g = make_gains(get_controller("pid"), {"kp": 321.5})
    path = write_gains(tmp_path / "g.toml", "pid", g, preset="ehra-rig-v1", tuning={"budget": 8})
    controller, gains = read_gains(path)
    assert controller == "pid" and make_gains(get_controller("pid"), gains) == g
    (tmp_path / "bad.toml").write_text("extra = 1\n" + path.read_text())
    with pytest.raises(ConfigError, match="extra"):
        read_gains(tmp_path / "bad.toml")
    (tmp_path / "fmt.toml").write_text(path.read_text().replace("ehra-gains-v1", "v0"))
    with pytest.raises(ConfigError, match="format"):
        read_gains(tmp_path / "fmt.toml")


# --- one real tuning (Done when) ---------------------------------------------

_SETTINGS = dict(budget=16, popsize=8, train_scenarios=3, train_duration=2.0, seed=0, accept_duration=4.0)
_CLI = [
    "tune", "--controller", "pid", "--budget", "16", "--popsize", "8", "--train-scenarios", "3",
    "--train-duration", "2", "--accept-duration", "4", "--eval-seeds", "2", "--eval-duration", "2", "--eval-cases", "sinusoidal",
    "--no-progress",
]


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune_pid")
    assert cli_main(_CLI + ["--out", str(out)]) == 0
    return out


def test_tuning_beats_the_default_on_held_out_seeds(tuned, rig):
    summary = json.loads((tuned / "summary.json").read_text())
    hist = pd.read_parquet(tuned / "history.parquet")
    assert len(hist) == 16 + 1 and (hist.generation >= 0).sum() == 16  # the budget, plus the defaults
    assert summary["train_objective_tuned_rad"] <= summary["train_objective_default_rad"]
    held = pd.read_csv(tuned / "heldout.csv")
    mean = held.groupby("gains").rmse_rad.mean()
    assert mean["tuned"] < mean["default"]
    assert held[held.gains == "tuned"].passes.all()  # constraints hold on the held-out runs too
    # the chosen gains are a feasible row of the history, and the best one
    controller, gains = read_gains(tuned / "gains.toml")
    row = hist[hist.kp == gains["kp"]]
    assert controller == "pid" and len(row) == 1 and bool(row.feasible.iloc[0])
    acc = pd.read_parquet(tuned / "acceptance.parquet")  # the long-horizon check: the first that passes
    assert acc.passes.iloc[-1] and not acc.passes.iloc[:-1].any() and summary["accept_tried"] == len(acc)
    assert int(acc.evaluation.iloc[-1]) == int(row.evaluation.iloc[0])
    best = hist[hist.feasible].sort_values(["objective", "evaluation"], kind="stable")
    assert list(acc.evaluation) == list(best.evaluation.iloc[: len(acc)])
    assert (tuned / "convergence.png").stat().st_size > 1000


def test_run_accepts_the_gains_file(tuned, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["run", "--gains", str(tuned / "gains.toml"), "--duration", "0.2", "--no-plots", "--out", str(out)]
    # a tiny-budget PID may not track a 0.2-s run: healthy, exit 0 (ok) or 8 (poor_tracking)
    assert cli_main(argv) in (0, 8)
    _, gains = read_gains(tuned / "gains.toml")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["controller"] == "pid" and meta["gains"]["kp"] == gains["kp"]
    assert cli_main(argv[:3] + ["--controller", "ibsoc"] + argv[3:]) == 2
    assert "holds gains of 'pid'" in capsys.readouterr().err


def test_interrupted_tuning_resumes_to_the_same_result(tuned, tmp_path):
    out = tmp_path / "resume"
    settings = TuneSettings(**_SETTINGS)

    def stop(gen, ev):
        if gen == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tune("pid", settings=settings, out=out, progress=False, callback=stop)
    assert sorted(pd.read_parquet(out / "history.parquet").generation.unique()) == [-1, 0]
    res = tune("pid", settings=settings, out=out, progress=False)
    _, gains = read_gains(tuned / "gains.toml")
    assert dataclasses.asdict(res.gains) == gains  # same final gains as the uninterrupted CLI run
    pd.testing.assert_frame_equal(
        res.history.drop(columns="generation_wall_s"),
        pd.read_parquet(tuned / "history.parquet").drop(columns="generation_wall_s"),
    )
    with pytest.raises(ConfigError, match="other settings"):
        tune("pid", settings=dataclasses.replace(settings, seed=1), out=out, progress=False)


# --- gradient refinement -----------------------------------------------------


def test_gradient_through_the_loop_matches_central_differences(rig):
    import jax.numpy as jnp

    from ehra.tune.gradient import loss_and_grad, surrogate_rig

    srig = surrogate_rig(rig)
    spec = get_controller("pid")
    g0 = resolved_gains(spec, srig, make_gains(spec), 0.3)
    fields = tunable_fields(spec.gains_cls, names=["kp", "ki"], start=g0)
    f = loss_and_grad(spec, srig, fields, g0, training_set(srig, 1, 0.3, 0), plant="design", duration=0.3)
    z0 = jnp.asarray(encode(fields, g0))
    _, grad = f(z0)
    h = 1e-4
    for i in range(len(fields)):
        e = np.zeros(len(fields))
        e[i] = h
        fd = (float(f(z0 + e)[0]) - float(f(z0 - e)[0])) / (2 * h)
        assert float(grad[i]) == pytest.approx(fd, rel=1e-4)


def test_defaults_outside_the_bounds_are_scored_as_given(tmp_path):
    settings = TuneSettings(**_SETTINGS)
    with pytest.warns(UserWarning, match="outside"):
        res = tune("pid", settings=settings, base_gains={"tf": 0.05}, progress=False)  # bound: 0.2-20 ms
    default = res.history[res.history.generation < 0].iloc[0]
    assert default.tf == 0.05 and res.default_gains.tf == 0.05
    assert (res.history[res.history.generation >= 0].tf <= 0.02).all()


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
