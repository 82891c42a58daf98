"""Sweeps and Monte Carlo: validation, reproducible draws, failed runs, resume after a
kill, process pool and Dask cluster giving the same table, summary statistics.

Every simulation here uses one compiled program (PID, high-fidelity plant, 1 s runs,
chunks of 2, the same pytree structure), so the module compiles once.
"""

from __future__ import annotations

import copy
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import ehra
from ehra.errors import ConfigError
from ehra.metrics import METRIC_NAMES
from ehra.sim import scenario_seeds
from ehra.studies.sweep import (
    build_scenario,
    list_studies,
    load_study,
    parse_study,
    plan_chunks,
    read_results,
    run_study,
    scenario_table,
)
from ehra.studies.summary import bootstrap_ci, paired_comparison, wilson_interval, write_summary

BASE = {
    "name": "tiny",
    "kind": "sweep",
    "seed": 11,
    "controllers": ["pid"],
    "chunk_size": 2,
    "repeats": 2,
    "base": {
        "duration": 1.0,
        "reference": {"kind": "Sine", "amplitude": 0.3, "frequency": 0.5},
        "disturbance": {"noise_std": 1.0},
    },
    "axis": [
        {"name": "load_pct", "path": "disturbance.load_step_pct", "values": [0, 50]},
        # inertia 1e-7 kg m^2 makes the explicit integrator blow up: a NaN scenario
        {"name": "inertia", "path": "rig.actuator.inertia", "values": [0.1, 1e-7]},
    ],
}


def _toml(d: dict) -> str:
    """Minimal TOML writer for the study dicts of this file."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    def table(name, t):
        out = [f"[{name}]"] + [f"{kk} = {val(vv)}" for kk, vv in t.items() if not isinstance(vv, dict)]
        for kk, vv in t.items():
            if isinstance(vv, dict):
                out += table(f"{name}.{kk}", vv)
        return out

    lines = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, (dict, list)) or
             (isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += table(k, v)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{kk} = {val(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def _study(**changes):
    d = copy.deepcopy(BASE)
    if changes.get("kind") == "montecarlo":
        d.pop("repeats")
    d.update(changes)
    return d


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """An uninterrupted in-process run of the resume study (4 grid points x 6 repeats)."""
    root = tmp_path_factory.mktemp("sweep")
    study_file = root / "study.toml"
    # a stiff PID (the pre-0.2 defaults), so that the load step shows in the final window
    study_file.write_text(_toml(_study(repeats=6)) + "\n[gains.pid]\nkp = 250.0\nki = 2000.0\nkd = 0.5\n")
    df = run_study(load_study(study_file), root / "baseline", jobs=1, progress=False)
    return {"root": root, "file": study_file, "df": df, "out": root / "baseline"}


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"colour": "red"}, "colour"),
        ({"kind": "grid"}, "kind"),
        ({"base": {**BASE["base"], "duration": 1.0005}}, "duration"),
        # old spellings name the new one
        ({"duration": 1.0}, "base.duration"),
        ({"preset": "ehra-rig-v1"}, "base.preset"),
        ({"rig": "ehra-rig-v1"}, "[base] preset = 'ehra-rig-v1'"),
        ({"reference": {"kind": "Sine"}}, "base.reference"),
        ({"base": {**BASE["base"], "reference": {"kind": "sine"}}}, "'Sine'"),
        ({"base": {**BASE["base"], "disturbance": {"preset": "paper"}}}, "base.disturbance.base"),
        ({"base": {**BASE["base"], "seed": 3}}, "top-level seed"),
        ({"base": {**BASE["base"], "colour": 1}}, "base.colour"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"controllers": ["pid", "nosuch"]}, "nosuch"),
        ({"axis": [{"name": "x", "path": "rig.actuator.inertia", "values": [0.1], "step": 1}]}, "axis[0].step"),
        ({"axis": [{"path": "rig.actuator.inertia", "values": [0.1, -0.1]}]}, "inertia"),
        ({"axis": [{"path": "rig.actuator.nosuch", "values": [1.0]}]}, "nosuch"),
        ({"axis": [{"path": "plant.inertia", "values": [1.0]}]}, "axis[0].path"),
        ({"axis": [{"path": "rig.actuator.inertia", "op": "times", "values": [1.0]}]}, "axis[0].op"),
        ({"axis": [{"path": "reference.frequency", "values": [0.5, 8.0]}]}, "pump limit"),
        ({"gains": {"pid": {"kq": 1.0}}}, "kq"),
        ({"n": 10}, "repeats"),
        ({"axis": [{"path": "rig.sensors.encoder_bits", "values": [12.0]}]}, "compile-time"),
    ],
)
def test_invalid_sweep_is_a_config_error_naming_the_field(change, needle):
    with pytest.raises(ConfigError, match=None) as exc:
        parse_study(_study(**change))
    assert needle in str(exc.value)


@pytest.mark.parametrize(
    "param, needle",
    [
        ({"path": "rig.pump.volumetric_efficiency", "dist": "uniform", "low": 0.9, "high": 1.2}, "volumetric_efficiency"),
        ({"path": "rig.actuator.inertia", "dist": "uniform", "low": 0.2, "high": 0.1}, "param[0].high"),
        ({"path": "rig.actuator.inertia", "dist": "normal", "mean": 0.1, "std": -1.0}, "param[0].std"),
        ({"path": "rig.actuator.inertia", "dist": "gamma", "k": 1.0}, "param[0].dist"),
        ({"path": "rig.actuator.inertia", "dist": "normal", "mean": 0.1, "std": 0.01, "sigma": 1}, "sigma"),
        ({"path": "delay_steps", "dist": "uniform", "low": 0, "high": 2}, "integer"),
        ({"path": "rig.actuator.inertia", "op": "scale", "dist": "lognormal", "sigma": 0.1, "clip": [1.2, 0.8]}, "clip"),
    ],
)
def test_invalid_distribution_is_a_config_error_naming_the_field(param, needle):
    d = _study(kind="montecarlo", n=4, param=[param])
    with pytest.raises(ConfigError) as exc:
        parse_study(d)
    assert needle in str(exc.value)


def test_shipped_studies_parse_and_name_all_five_controllers():
    names = list_studies()
    assert "paper-robustness" in names and "rig-tolerance" in names
    pr = load_study("paper-robustness", check_controllers=False)
    rt = load_study("rig-tolerance", check_controllers=False)
    for s in (pr, rt):
        assert set(s.controllers) == {"pid", "fpid", "fsmc", "ibsc", "ibsoc"}
    ax = {a.path: a.values for a in pr.axes}
    assert min(ax["disturbance.load_step_pct"]) == 0 and max(ax["disturbance.load_step_pct"]) == 50
    assert min(ax["reference.frequency"]) == 0.1 and max(ax["reference.frequency"]) == 1.0
    assert rt.kind == "montecarlo" and any(p.path == "delay_steps" for p in rt.params)



def test_documented_studies_parse():
    """The controlled sweeps of docs/robustness.md stay valid study files (they differ in the design only)."""
    docs = Path(__file__).resolve().parents[1] / "docs" / "studies"
    nominal = load_study(docs / "ibsoc-stiffness-delay.toml", check_controllers=False)
    perturbed = load_study(docs / "ibsoc-stiffness-delay-perturbed-design.toml", check_controllers=False)
    assert (nominal.design, perturbed.design) == ("nominal", "perturbed")
    assert nominal.n_grid == perturbed.n_grid == 48
    assert [a.path for a in nominal.axes] == [a.path for a in perturbed.axes]


# --------------------------------------------------------------------------- scenarios


def test_draws_are_seeded_prefix_stable_and_clipped():
    d = _study(kind="montecarlo", n=40, axis=[BASE["axis"][0]], param=[
        {"name": "J", "path": "rig.actuator.inertia", "op": "scale", "dist": "normal", "mean": 1.0, "std": 0.5,
         "clip": [0.8, 1.2]},
        {"name": "extra_delay", "path": "delay_steps", "op": "add", "dist": "integers", "low": 0, "high": 1},
    ])
    s = parse_study(d)
    t40 = scenario_table(s)
    t10 = scenario_table(s.with_draws(10))
    pd.testing.assert_frame_equal(t40.iloc[: len(t10)].reset_index(drop=True), t10)
    pd.testing.assert_frame_equal(scenario_table(parse_study(d)), t40)
    assert t40["J"].between(0.8, 1.2).all() and (t40["J"] == 1.2).any() and (t40["J"] == 0.8).any()
    assert set(t40["delay_steps"]) == {0, 1}
    # noise seed of draw d is scenario_seeds(seed, n)[d]; both grid points share it (paired)
    np.testing.assert_array_equal(t40["seed"].to_numpy(), np.repeat(scenario_seeds(11, 40), 2))
    # a different study seed gives other draws
    assert not scenario_table(parse_study({**d, "seed": 12}))["J"].equals(t40["J"])
    # chunks: one delay per chunk, every scenario once per controller, common shape per group
    chunks = plan_chunks(s, t40)
    for c in chunks:
        assert {r["delay_steps"] for r in c.rows} == {c.delay_steps}
        assert len(c.rows) <= c.shape == 2
    ids = sorted(r["scenario"] for c in chunks for r in c.rows)
    assert ids == list(range(80))


# --------------------------------------------------------------------------- runs


def test_unstable_scenario_recorded_as_failed_not_dropped(baseline):
    df = baseline["df"]
    assert len(df) == 24 and list(df["scenario"]) == list(range(24))
    bad = df[df["inertia"] == 1e-7]
    good = df[df["inertia"] == 0.1]
    assert (bad["status"] == "failed").all()
    assert bad["reason"].str.contains("non-finite state").all()
    assert (bad["first_bad_step"] >= 0).all()
    assert (good["status"] == "ok").all() and (good["first_bad_step"] == -1).all()
    assert np.isfinite(good[list(METRIC_NAMES)].to_numpy()).all()
    # the load step (at 0.5 s) raises the final-window error; repeats (different noise seeds) differ slightly
    g = good.groupby("load_pct")["rmse_final_window_rad"].mean()
    assert g[50] > g[0]
    assert good[good["load_pct"] == 0]["rmse_rad"].nunique() == 6


def test_resume_after_kill_gives_the_uninterrupted_table(baseline):
    out = baseline["root"] / "killed"
    cmd = [sys.executable, "-m", "ehra.cli", "sweep", str(baseline["file"]), "--out", str(out), "--jobs", "1",
           "--no-progress", "--no-summary"]
    env = dict(os.environ)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    results = out / "results"
    deadline = time.monotonic() + 100
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and any(results.glob("chunk-*.parquet")):
            break
        time.sleep(0.01)
    assert proc.poll() is None, proc.stderr.read().decode()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list(results.glob("chunk-*.parquet")))
    assert 1 <= n_done < 12, "the kill should land part-way"
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=200)
    assert rerun.returncode == 0, rerun.stderr
    assert "resuming" in rerun.stderr
    assert not list(results.glob(".tmp-*"))
    pd.testing.assert_frame_equal(read_results(out), baseline["df"], check_exact=True)


def test_rerun_with_another_study_in_the_same_directory_is_an_error(baseline):
    other = load_study(baseline["file"]).with_draws(7)
    with pytest.raises(ConfigError, match="another study"):
        run_study(other, baseline["out"], jobs=1, progress=False)


def test_process_pool_and_dask_cluster_give_the_same_numbers(baseline, tmp_path):
    distributed = pytest.importorskip("distributed")
    study = load_study(baseline["file"])
    pool = run_study(study, tmp_path / "pool", jobs=2, progress=False)
    pd.testing.assert_frame_equal(pool, baseline["df"], check_exact=True)
    with distributed.LocalCluster(n_workers=1, processes=False, threads_per_worker=1, host="127.0.0.1", protocol="tcp://",
                                  dashboard_address=None) as cluster:
        dask_df = run_study(study, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    pd.testing.assert_frame_equal(dask_df, baseline["df"], check_exact=True)


def test_montecarlo_cli_records_invalid_draws_and_writes_summary(baseline, tmp_path):
    from ehra.cli import main

    d = _study(kind="montecarlo", n=3, axis=[BASE["axis"][0]], param=[
        # a wide normal on the efficiency draws values above 1: invalid parameters, failed
        {"name": "eta", "path": "rig.pump.volumetric_efficiency", "dist": "normal", "mean": 0.92, "std": 0.2},
        {"name": "J", "path": "rig.actuator.inertia", "op": "scale", "dist": "uniform", "low": 0.8, "high": 1.2},
    ])
    f = tmp_path / "mc.toml"
    f.write_text(_toml(d))
    rc = main(["montecarlo", str(f), "--out", str(tmp_path / "mc"), "--n", "5", "--jobs", "1", "--no-progress"])
    assert rc == 0
    df = read_results(tmp_path / "mc")
    assert len(df) == 10
    invalid = df["eta"] >= 1.0
    assert invalid.any() and (~invalid).any()
    assert (df.loc[invalid, "status"] == "failed").all()
    assert df.loc[invalid, "reason"].str.contains("invalid parameters").all()
    # the valid draws are healthy: ok, or poor_tracking (the default PID in 1 s: not ok, scores kept)
    valid = df.loc[~invalid]
    assert valid["status"].isin(["ok", "poor_tracking"]).all()
    assert ((valid["status"] == "ok") == (valid["reason"] == "")).all()
    assert np.isfinite(valid["rmse_rad"]).all()
    text = (tmp_path / "mc" / "summary.md").read_text()
    n_bad = int(invalid.sum())
    assert f"| pid | 10 | {n_bad} | {n_bad / 10:.3f}" in text
    assert (tmp_path / "mc" / "figures" / "box_scores.png").stat().st_size > 1000
    # a sweep study given to 'ehra montecarlo' is refused
    assert main(["montecarlo", str(baseline["file"]), "--out", str(tmp_path / "x"), "--no-progress"]) == 2


# --------------------------------------------------------------------------- statistics


def test_paired_comparison_win_rate_and_differences():
    rows = []
    ref = [1.0, 2.0, 3.0, 4.0, 5.0]
    other = [2.0, 1.0, 4.0, np.nan, 5.0]  # scenario 3: other failed -> reference wins
    for i, (a, b) in enumerate(zip(ref, other)):
        rows.append({"scenario": i, "controller": "ibsoc", "status": "ok", "rmse_rad": a})
        rows.append({"scenario": i, "controller": "pid", "status": "ok" if np.isfinite(b) else "failed",
                     "rmse_rad": b})
    rows.append({"scenario": 5, "controller": "ibsoc", "status": "failed", "rmse_rad": np.nan})
    rows.append({"scenario": 5, "controller": "pid", "status": "failed", "rmse_rad": np.nan})
    pc = paired_comparison(pd.DataFrame(rows), "ibsoc", "rmse_rad", n_boot=200).iloc[0]
    assert pc["n_pairs"] == 5  # both-failed scenario left out
    assert pc["win_rate"] == pytest.approx((1 + 0 + 1 + 1 + 0.5) / 5)
    assert pc["mean_diff"] == pytest.approx(np.mean([1.0, -1.0, 1.0, 0.0]))
    assert pc["win_lo"] <= pc["win_rate"] <= pc["win_hi"]


def test_bootstrap_and_wilson_intervals():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 1.0, 400)
    lo, hi = bootstrap_ci(x, np.mean, 1000, seed=1)
    se = x.std(ddof=1) / math.sqrt(x.size)
    assert lo < x.mean() < hi
    assert hi - lo == pytest.approx(2 * 1.96 * se, rel=0.15)
    assert bootstrap_ci(x, np.mean, 500, seed=1) == bootstrap_ci(x, np.mean, 500, seed=1)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)


def test_chunks_split_by_controller_structure():
    """IBSOC's learning memory is sized by the reference period (a static field), so the
    0.1 Hz and 1 Hz scenarios cannot share a compiled program; PID's can."""
    from ehra.controllers import list_controllers

    if "ibsoc" not in list_controllers():
        pytest.skip("ibsoc not installed")
    s = parse_study(_study(controllers=["pid", "ibsoc"], axis=[
        {"name": "f", "path": "reference.frequency", "values": [0.1, 1.0]}]))
    chunks = plan_chunks(s, scenario_table(s))
    by_ctrl = {c: [ch for ch in chunks if ch.controller == c] for c in ("pid", "ibsoc")}
    assert {len({r["f"] for r in ch.rows}) for ch in by_ctrl["ibsoc"]} == {1}
    assert len({ch.id.split("-")[2] for ch in by_ctrl["ibsoc"]}) == 2
    assert len({ch.id.split("-")[2] for ch in by_ctrl["pid"]}) == 1
    # a period that is no multiple of the sample time is refused at load time
    with pytest.raises(ConfigError, match="reference.frequency"):
        parse_study(_study(controllers=["ibsoc"], axis=[{"path": "reference.frequency", "values": [0.3]}]))


# --------------------------------------------------------------------------- the verdict's rule


def test_row_status_reads_the_verdict_then_the_sweeps_own_checks():
    from ehra.studies.sweep.execute import row_status
    from ehra.verdict import Finding, Verdict

    def finding(status):
        return Finding(status, 0.5, "e", 1.0, 0.3, f"{status}: found at 0.5 s")

    scores = {k: 0.01 for k in METRIC_NAMES}
    ok, poor = Verdict("ok"), Verdict("poor_tracking", (finding("poor_tracking"),))
    unstable = Verdict("unstable", (finding("unstable"), finding("poor_tracking")))
    assert row_status(ok, -1, 1e-3, scores, 2.0) == ("ok", "")
    assert row_status(poor, -1, 1e-3, scores, 2.0) == ("poor_tracking", poor.message)  # healthy, not ok
    assert row_status(unstable, -1, 1e-3, scores, 2.0) == ("failed", unstable.message)
    assert row_status(ok, 7, 1e-3, scores, 2.0)[0] == "failed"
    assert row_status(ok, -1, 1e-3, {**scores, "rmse_rad": float("nan")}, 2.0) == ("failed", "non-finite score: rmse_rad")
    assert "ran away" in row_status(poor, -1, 1e-3, {**scores, "max_abs_err_rad": 3.0}, 2.0)[1]


def test_a_row_is_ok_only_when_the_verdict_of_its_single_run_is(tmp_path):
    """The stiff PID of the baseline with a hundredth of its kp is healthy but does not
    track: its row is poor_tracking (before issue 21: ok), the stiff PID's ok, as the
    verdicts of the single runs say."""
    from ehra.sim import simulate

    d = _study(repeats=1, axis=[{"name": "kp_scale", "path": "gains.pid.kp", "op": "scale", "values": [0.01, 1.0]}])
    d["base"]["disturbance"] = "none"
    d["gains"] = {"pid": {"kp": 250.0, "ki": 2000.0, "kd": 0.5}}
    study = parse_study(d)
    df = run_study(study, tmp_path / "o", jobs=1, progress=False)
    assert len(df) == 2
    for row in df.to_dict("records"):
        sc = build_scenario(study, row, "pid")
        single = simulate(sc.replace(allow_infeasible=True))
        assert row["status"] == single.verdict.status, (row["kp_scale"], row["reason"])
        assert math.isclose(row["rmse_rad"], single.metrics["rmse_rad"], rel_tol=1e-9)
    assert df.set_index("kp_scale")["status"].to_dict() == {0.01: "poor_tracking", 1.0: "ok"}
