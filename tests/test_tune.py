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


def _speed_against_the_load(rig):
    # drive at its speed limit (a saturating P law on a far target), moving against the
    # load: the actuator's steady speed away from the stroke ends
    from ehra.references import MultiStep
    from ehra.sim import simulate

    ref = MultiStep(levels=(1.8, 1.8), slot_time=10.0, transition_time=0.01)
    res = simulate(rig, "pid", ref, gains={"kp": 1e4, "ki": 0.0, "kd": 0.0}, duration=0.8, theta0=-1.8,
                   allow_infeasible=True)
    w, th = np.asarray(res.signals["omega"]), np.asarray(res.signals["theta"])
    return float(np.median(np.abs(w[np.abs(th) < 0.8])))


@pytest.mark.parametrize("rig_name", ["heavily-loaded", "heavy-soft"])
def test_training_sines_stay_within_the_rigs_speed_under_load(rig_name):
    # issue 22: on heavy-soft the training sines reached 3.1 rad/s, 78 % of the pump's
    # ideal limit, so every high-ki PID saturated the drive on them and was rejected. The
    # cap comes from the rig's speed under its load, which a simulation of the full plant
    # (drive at its speed limit, against the load) measures independently.
    from rig_family import family_rig

    from ehra.references import sample
    from ehra.tune.scenarios import SPEED_SHARE, loaded_speed

    rig = family_rig(rig_name)
    measured = _speed_against_the_load(rig)
    assert loaded_speed(rig) == pytest.approx(measured, rel=0.05)
    ideal = float(rig.pump_full_flow() / rig.actuator.displacement)
    if rig_name == "heavily-loaded":  # the load's leakage costs a fifth of the ideal speed: not the ideal limit
        assert measured < 0.8 * ideal
    t = np.arange(0.0, 2.0, 1e-3)
    peak = max(float(np.max(np.abs(np.asarray(sample(s.reference, t).r1)))) for s in training_set(rig, 6, 5.0))
    assert peak <= SPEED_SHARE * measured * 1.05
    assert peak >= 0.9 * min(SPEED_SHARE * loaded_speed(rig), 2 * np.pi * 0.5 * 1.0)  # the cap, not less
    # uncapped (the shipped tunings' set), the heavy rig's training sines run near its limit
    if rig_name == "heavy-soft":
        raw = max(float(np.max(np.abs(np.asarray(sample(s.reference, t).r1))))
                  for s in training_set(rig, 6, 5.0, speed_share=None))
        assert raw > 0.7 * measured


def test_speed_cap_leaves_the_default_rigs_training_set_unchanged(rig):
    # ehra-rig-v1 runs at 9.8 rad/s under its load: the default sines (<= 3.1 rad/s) are
    # below half of it, so its tunings (and the shipped ones) see the same scenarios
    from ehra.tune.shipped import SHIPPED_SETTINGS

    assert training_set(rig, 6, 5.0, seed=0) == training_set(rig, 6, 5.0, seed=0, speed_share=None)
    from rig_family import FAMILY, HELD_OUT, family_rig

    from ehra.tune.scenarios import speed_capped_amplitude

    binds = {n for n in list(FAMILY) + list(HELD_OUT) if speed_capped_amplitude(family_rig(n), 0.5, (0.2, 1.0))[1] < 1.0}
    assert binds == {"heavy-soft", "mid-heavy-leaky"}  # docs/tuning.md: where the cap binds
    assert SHIPPED_SETTINGS.train_speed_share is None  # the pin that keeps the shipped files reproducible
    with pytest.raises(ConfigError, match="train_speed_share"):
        TuneSettings(train_speed_share=1.5)
    with pytest.raises(ConfigError, match="speed share"):
        training_set(rig, 2, 1.0, speed_share=0.0)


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
    # one type of a run: the tuner's scenarios are ehra.scenario.Scenario, on the rig, of the run's length
    from ehra.scenario import Scenario

    assert all(isinstance(s, Scenario) and s.rig is rig and s.duration == 5.0 for s in train)
    assert all(isinstance(s, Scenario) and s.duration == 10.0 for v in ev.values() for s in v)
    leak = ev["sinusoidal"][0].replace(seed=train[0].seed)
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
    row = hist[np.isclose(hist.kp, gains["kp"], rtol=1e-11, atol=0)]  # the file rounds to 12 digits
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
    for k, v in dataclasses.asdict(res.gains).items():  # same final gains as the uninterrupted CLI run
        assert v == (pytest.approx(gains[k], rel=1e-11, abs=0) if isinstance(v, float) else gains[k]), k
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


def test_gains_file_records_its_rig_and_run_refuses_another(tmp_path, capsys, rig):
    from ehra.tune.gainsfile import read_gains_file, rig_hash

    g = resolved_gains(get_controller("ibsc"), rig, make_gains(get_controller("ibsc")), 2.0)
    path = write_gains(tmp_path / "g.toml", "ibsc", g, preset="ehra-rig-v1", rig=rig,
                       training=training_set(rig, 2, 1.0, 0))
    table = read_gains_file(path)
    assert table["rig_sha256"] == rig_hash(rig) and len(table["training"]) == 2
    assert table["units"]["k1"] == "1/s"
    for v in table["gains"].values():  # 12 significant digits: no float noise like 99.99999999999997
        if isinstance(v, float):
            assert float(f"{v:.12g}") == v
    base = ["run", "--gains", str(path), "--duration", "0.05", "--no-plots"]
    assert cli_main(base + ["--out", str(tmp_path / "same")]) == 0  # its own rig: no complaint
    assert "another rig" not in capsys.readouterr().err
    other = base + ["--set", "rig.actuator.inertia=0.2", "--set", "rig.load.torque=50"]
    assert cli_main(other + ["--out", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert "tuned on another rig" in err and "actuator.inertia" in err and "load.torque" in err
    assert "--allow-other-rig" in err and not (tmp_path / "other").exists()
    with pytest.warns(UserWarning, match="actuator.inertia"):
        assert cli_main(other + ["--allow-other-rig", "--out", str(tmp_path / "allowed")]) == 0


# --- ehra tune's options checked before any work (issue 27) ---------------------


@pytest.mark.parametrize("extra, match", [
    (["--refine-steps", "-3"], "--refine-steps -3"),
    (["--train-scenarios", "0"], "--train-scenarios 0"),
    (["--eval-cases", "nosuch"], "--eval-cases 'nosuch'"),
    (["--eval-duration", "0"], "--eval-duration 0"),
])
def test_tune_rejects_bad_options_before_any_work(tmp_path, capsys, extra, match):
    out = tmp_path / "t"
    assert cli_main(["tune", "--controller", "pid", "--out", str(out), "--no-progress"] + extra) == 2
    err = capsys.readouterr().err
    assert match in err and "accept_scenarios" not in err
    assert not out.exists()  # nothing was started


def test_tune_out_over_a_file_or_damaged_records(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli_main(["tune", "--controller", "pid", "--out", str(f)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    small = ["tune", "--controller", "pid", "--budget", "4", "--popsize", "4", "--train-scenarios", "1",
             "--train-duration", "0.3", "--accept-duration", "0", "--eval-seeds", "0", "--no-progress"]
    out = tmp_path / "t"
    assert cli_main(small + ["--out", str(out)]) == 0
    capsys.readouterr()
    hist = out / "history.parquet"
    hist.write_bytes(hist.read_bytes()[: hist.stat().st_size // 2])  # truncated
    assert cli_main(small + ["--out", str(out)]) == 2
    assert "history.parquet is not a readable tuning history" in capsys.readouterr().err
    (out / "tune.json").write_text('{"controller": "pid", ')  # corrupt
    assert cli_main(small + ["--out", str(out)]) == 2
    assert "tune.json is not a readable tuning record" in capsys.readouterr().err


def test_reproduce_line_of_the_gains_file_redoes_the_tuning(tmp_path, capsys):
    import shlex

    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig.actuator]\ninertia = 0.12\n')
    argv = ["tune", "--controller", "pid", "--config", str(cfg), "--budget", "8", "--popsize", "4",
            "--train-scenarios", "1", "--train-duration", "0.3", "--accept-duration", "0.5", "--eval-seeds", "0",
            "--seed", "3", "--optimiser", "random", "--bound", "kp=5:500:log", "--no-progress"]
    assert cli_main(argv + ["--out", str(tmp_path / "a")]) == 0
    text = (tmp_path / "a" / "gains.toml").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("# reproduce: "))[len("# reproduce: "):]
    cmd = shlex.split(line)
    assert cmd[:2] == ["ehra", "tune"] and cmd[-2:] == ["--out", "DIR"]
    for opt in ("--config", "--seed", "--optimiser", "--bound", "--budget", "--popsize", "--train-scenarios",
                "--train-duration", "--accept-duration", "--eval-seeds"):
        assert opt in cmd, opt
    assert cli_main(cmd[1:-1] + [str(tmp_path / "b"), "--no-progress"]) == 0
    assert read_gains(tmp_path / "a" / "gains.toml") == read_gains(tmp_path / "b" / "gains.toml")


def test_tune_says_when_nothing_beat_the_defaults(tmp_path, capsys, monkeypatch):
    import ehra.tune.optimise as opt

    real = opt.evaluate_population

    def worse(spec, candidates, scenarios, rig, **kw):  # every candidate infeasible
        ev = real(spec, candidates, scenarios, rig, **kw)
        if all(c == {} for c in candidates):
            return ev
        return ev._replace(feasible=np.zeros_like(ev.feasible), fitness=ev.fitness + 20.0,
                           reason=["status unstable (forced)"] * len(candidates))

    monkeypatch.setattr(opt, "evaluate_population", worse)
    argv = ["tune", "--controller", "pid", "--budget", "4", "--popsize", "4", "--train-scenarios", "1",
            "--train-duration", "0.3", "--accept-duration", "0", "--eval-seeds", "0", "--no-progress",
            "--out", str(tmp_path / "t")]
    assert cli_main(argv) == 0
    out = capsys.readouterr().out
    assert "no candidate beat the defaults" in out and "raise --budget" in out


def test_tune_with_refinement_writes_its_record(tmp_path, capsys):
    # ehra.tune.folder.tune_into: the gradient refinement after the search, its history
    # and its verdict in summary.json (the tuned gains are the refined ones only if accepted)
    out = tmp_path / "t"
    assert cli_main(["tune", "--controller", "pid", "--budget", "4", "--popsize", "4", "--train-scenarios", "1",
                     "--train-duration", "0.3", "--accept-duration", "0", "--eval-seeds", "0", "--refine-steps", "2",
                     "--no-progress", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "refine.parquet").is_file() and set(summary["refine"]) >= {"accepted", "final_objective_rad"}
    controller, gains = read_gains(out / "gains.toml")
    if summary["refine"]["accepted"]:
        assert summary["train_objective_refined_rad"] <= summary["train_objective_tuned_rad"]
    else:
        assert "train_objective_refined_rad" not in summary
    assert controller == "pid"
    for k, v in summary["tuned"].items():  # the file holds the gains the summary reports (12 digits)
        assert gains[k] == pytest.approx(v, rel=1e-11)
