"""ehra compare: one code path for "tune everyone, then compare" (issue 22).

Small budgets and short runs: the checks are structural (same settings for every
controller, held-out disjoint, resume to identical results, replay of a reported run),
not of which controller wins.
"""

import json

import numpy as np
import pandas as pd
import pytest

from ehra.cli import main as cli_main
from ehra.errors import ConfigError
from ehra.presets import get_preset
from ehra.tune.compare import CompareSettings, compare, rank, training_settings
from ehra.tune.scenarios import SPEED_SHARE, loaded_speed
from rig_family import family_rig

SMALL = dict(controllers=("pid", "fsmc"), budget=4, popsize=4, repeats=2, eval_seeds=2, eval_duration=0.5,
             cases=("sinusoidal", "multistep"), train_scenarios=1, train_duration=0.3, accept_duration=0.0)


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp") / "whole"
    res = compare(get_preset("ehra-rig-v1"), CompareSettings(**SMALL), out=out, progress=False)
    return out, res


def test_compare_writes_one_report(whole):
    out, res = whole
    for name in ("report.md", "report.html", "ranking.csv", "runs.csv", "cells.csv", "budget_curve.csv",
                 "budget.png", "margins.csv", "summary.json", "manifest.json"):
        assert (out / name).is_file(), name
    runs = pd.read_csv(out / "runs.csv")
    # every controller: defaults once (repeat 0), tuned per repeat, on every case x seed
    assert len(runs) == 2 * (1 + 2) * 2 * 2
    cells = pd.read_csv(out / "cells.csv")
    assert set(cells.evaluations) == {4} and (cells.invalid == 0).all()
    assert sorted(p.name for p in (out / "gains").iterdir()) == ["fsmc-r0.toml", "fsmc-r1.toml", "pid-r0.toml", "pid-r1.toml"]
    assert "<table>" in (out / "report.html").read_text()
    assert not (out.parent / f".{out.name}.ehra-compare-work").exists()  # work folder removed when complete


def test_interrupted_compare_resumes_to_identical_results_on_a_dask_cluster_too(whole, tmp_path):
    out, _ = whole
    part = tmp_path / "part"
    work = tmp_path / "work"

    def stop(name):
        if name == "pid-r1":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        compare(get_preset("ehra-rig-v1"), CompareSettings(**SMALL), out=part, work=work, progress=False, callback=stop)
    assert not part.exists()  # no half report
    done = sorted(p.name for p in (work / "cells").glob("*.csv"))
    assert done == ["pid-r0.csv", "pid-r1.csv"]
    # the rest on a Dask cluster's workers (--scheduler; the one task runner, ehra._pool.run_tasks)
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, processes=False, threads_per_worker=1, host="127.0.0.1",
                                  protocol="tcp://", dashboard_address=None) as cluster:
        compare(get_preset("ehra-rig-v1"), CompareSettings(**SMALL), out=part, work=work, progress=False,
                scheduler=cluster.scheduler_address)
    for name in ("runs.csv", "ranking.csv", "budget_curve.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(part / name), pd.read_csv(out / name))
    for g in (out / "gains").iterdir():
        assert (part / "gains" / g.name).read_text() == g.read_text()
    with pytest.raises(ConfigError, match="other settings"):
        compare(get_preset("ehra-rig-v1"), CompareSettings(**{**SMALL, "budget": 8}), out=tmp_path / "x", work=work,
                progress=False)


def test_ranking_resolves_only_separated_pairs():
    rows = []
    rng = np.random.default_rng(0)
    for seed in range(4):
        for c, base in (("a", 1.0), ("b", 1.001), ("c", 3.0)):
            noise = rng.normal(0.0, 0.05)  # independent per run: a - b is noise, c - b is not
            rows.append({"controller": c, "repeat": 0, "seed": seed, "case": "x", "gains": "tuned",
                         "rmse_rad": base + noise})
    tab = rank(pd.DataFrame(rows))
    assert sorted(tab.controller[:2]) == ["a", "b"] and tab.controller[2] == "c"
    assert list(tab.vs_next) == ["tie", "resolved", ""]
    assert (tab.lo_rad <= tab.mean_rad).all() and (tab.mean_rad <= tab.hi_rad).all()


def test_training_amplitudes_follow_the_rig_file():
    from ehra.references import Sine

    rig = get_preset("ehra-rig-v1")
    f, (lo, hi) = training_settings(rig, Sine(amplitude=0.5, frequency=0.5, phase=0.0))
    assert f == 0.5 and (lo, hi) == pytest.approx((0.2, 1.0))  # the paper's sine: the tuner's default range
    f, (lo, hi) = training_settings(rig, Sine(amplitude=2.0, frequency=1.0, phase=0.0))
    limit = loaded_speed(rig)  # a reference faster than the rig: the top at 90 % of its loaded speed
    assert f == 1.0 and hi == pytest.approx(0.9 * limit / (2 * np.pi))
    assert lo <= hi
    # a heavy rig (pump barely above the default range's 3.1 rad/s): the tuner's cap, half
    # the loaded speed, or the file's reference speed where that is faster
    heavy = family_rig("heavy-soft")
    f, (lo, hi) = training_settings(heavy, None)
    assert f == 0.5 and hi == pytest.approx(SPEED_SHARE * loaded_speed(heavy) / np.pi) and lo == 0.2
    f, (lo, hi) = training_settings(heavy, Sine(amplitude=0.8, frequency=0.5, phase=0.0))
    assert hi == pytest.approx(0.8)  # 2.5 rad/s = 67 % of its loaded speed: covered
    st = CompareSettings(controllers=("pid",)).tune_settings(heavy, None, 0)
    assert st.train_amplitude == pytest.approx((0.2, SPEED_SHARE * loaded_speed(heavy) / np.pi))
    assert st.train_speed_share is None  # capped here once, not again by the tuner


def test_cli_compare_and_replay_of_a_reported_run(tmp_path, capsys):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig.actuator]\ninertia = 0.12\n[reference]\nkind = "Sine"\namplitude = 0.3\nfrequency = 0.5\n')
    out = tmp_path / "rep"
    argv = ["compare", "--config", str(cfg), "--controllers", "pid", "--budget", "8", "--repeats", "1",
            "--eval-seeds", "1", "--eval-duration", "0.5", "--cases", "sinusoidal", "--train-duration", "0.3",
            "--accept-duration", "0", "--no-progress", "--out", str(out)]
    assert cli_main(argv) == 0
    assert "ranking (tuned" in capsys.readouterr().out
    text = (out / "report.md").read_text()
    assert "pid" in text and "config" in pd.read_csv(out / "runs.csv").case.unique()
    runs = pd.read_csv(out / "runs.csv")
    row = runs[(runs.gains == "tuned") & (runs.case == "config")].iloc[0]
    assert cli_main(["run", "--config", str(out / "replay" / "pid-tuned-config.toml"), "--seed", str(int(row.seed)),
                     "--no-plots", "--out", str(tmp_path / "replayed")]) in (0, 5, 7)
    m = json.loads((tmp_path / "replayed" / "metrics.json").read_text())
    assert m["rmse_rad"] == pytest.approx(row.rmse_rad, rel=1e-9)


def test_compare_refuses_a_bad_scheduler_address_before_any_work(tmp_path, capsys):
    rc = cli_main(["compare", "--scheduler", "localhost:8786", "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2 and "expected a Dask scheduler address" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / ".o.ehra-compare-work").exists()
