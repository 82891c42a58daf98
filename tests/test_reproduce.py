"""Tests of the study files and of ``ehra reproduce`` (issue 4).

The end-to-end test runs the packaged study with every one of the paper's five
controllers that is registered, shortened to 5 s (with a load step at 2 s and 3.5 s so
that the claim windows are exercised), in two worker processes, twice: the second run
reads the persistent compilation cache of the first and must give the same
``table1.csv`` byte for byte.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import math
import tomllib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

import ehra
from ehra.controllers import list_controllers
from ehra.disturbances import paper_disturbance
from ehra.errors import ConfigError
from ehra.params import to_dict
from ehra.references import paper_case
from ehra.studies import load_study, parse_study
from ehra.studies.reproduce import (
    TABLE_COLUMNS,
    check_controllers,
    claim_estimation,
    claim_position,
    rmse_per_iteration,
)
from ehra.studies.study import study_path

FIVE = ("pid", "fpid", "fsmc", "ibsc", "ibsoc")
CASES = ("sinusoidal", "chirp", "multistep", "sawtooth")


def _raw():
    return tomllib.loads(study_path("ehra-paper-v1").read_text())


# ---------------------------------------------------------------------------
# The study file
# ---------------------------------------------------------------------------


def test_packaged_study_is_the_reference_page_study():
    s = load_study("ehra-paper-v1")
    assert s.id == "ehra-paper-v1" and s.version == 1
    assert s.controllers[:5] == FIVE and s.controllers[5:] == ("pidff",) and s.featured == "ibsoc"
    assert tuple(s.case_names) == CASES
    assert s.duration == 100.0 and s.plant == "hifi" and s.rig().preset == "ehra-rig-v1"
    for c in s.cases:
        assert c.reference() == paper_case(c.name), c.name
    assert to_dict(s.disturbance_obj()) == to_dict(paper_disturbance(40.0, 100.0))
    short = s.replace(duration=5.0)
    assert to_dict(short.disturbance_obj()) == to_dict(paper_disturbance(40.0, 5.0))
    assert set(s.paper_table1) == set(CASES)
    assert all(set(row) == set(FIVE) for row in s.paper_table1.values())
    # same seed for every controller, distinct per case, reproducible
    seeds = s.case_seeds()
    assert len(set(seeds.values())) == 4 and seeds == load_study("ehra-paper-v1").case_seeds()


def test_study_round_trips_and_loads_from_a_path(tmp_path):
    s = load_study("ehra-paper-v1")
    assert parse_study(s.to_dict(), source=s.source) == s
    p = tmp_path / "copy.toml"
    p.write_text(study_path("ehra-paper-v1").read_text().replace("seed = 20250101", "seed = 7"))
    s2 = load_study(p)
    assert s2.seed == 7 and s2.case_seeds() != s.case_seeds() and s2.source == str(p)


@pytest.mark.parametrize(
    "where, key",
    [
        ((), "colour"),
        (("cases", 0, "reference"), "amplitud"),
        (("base", "disturbance"), "step_time"),
        (("claims",), "position_error"),
        (("base", "rig", "actuator"), "inertai"),
        (("gains",), "lqr"),
        (("base",), "colour"),
    ],
    ids=["top", "case", "disturbance", "claims", "rig", "gains", "base"],
)
def test_unknown_key_is_an_error_naming_it(where, key):
    data = _raw()
    data["base"]["disturbance"] = {"base": "paper"}
    node = data
    for w in where:
        if isinstance(node, dict) and w not in node:
            node[w] = {}
        node = node[w]
    node[key] = {} if where == ("gains",) else 1.0
    with pytest.raises(ConfigError, match=key):
        parse_study(data)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["base"].update(duration=-1.0), "duration"),
        (lambda d: d["base"].update(duration=1.0005), "multiple of the sample time"),
        (lambda d: d["cases"][1].update(reference={"kind": "square"}), "kind"),
        (lambda d: d["cases"][0].update(reference={"amplitude": -0.5}), "amplitude"),
        (lambda d: d["cases"][2].update(reference={"levels": [0.0, "x"]}), "levels"),
        (lambda d: d.update(featured="lqr"), "featured"),
        (lambda d: d.update(controllers=["pid", "pid"]), "twice"),
        (lambda d: d["base"].update(plant="fmu"), "plant"),
        (lambda d: d["base"].update(preset="ehra-rig-v9"), "ehra-rig-v9"),
        (lambda d: d["paper_table1"]["chirp"].update(pid=[0.1]), "paper_table1.chirp.pid"),
        (lambda d: d.pop("cases"), "cases"),
        # schema-1 spellings name the new one
        (lambda d: d.update(rig="ehra-rig-v1"), r"\[base\] preset"),
        (lambda d: d.update(rig_overrides={}), r"\[base.rig"),
        (lambda d: d.update(disturbance={"noise_std": 1.0}), r"\[base.disturbance\]"),
        (lambda d: d["cases"][0].update(kind="sine"), r"\[cases.reference\]"),
        (lambda d: d["cases"][0].update(reference={"kind": "sine"}), "'Sine'"),
        (lambda d: d.update(schema=1), "schema 2"),
        (lambda d: d["base"].update(seed=1), "top-level seed"),
    ],
    ids=["neg-duration", "duration-grid", "kind", "range", "levels-type", "featured", "dup", "plant", "rig", "paper",
         "missing", "old-rig", "old-overrides", "old-disturbance", "old-kind", "old-kind-case", "old-schema", "base-seed"],
)
def test_bad_values_are_config_errors(edit, match):
    data = copy.deepcopy(_raw())
    edit(data)
    with pytest.raises(ConfigError, match=match):
        parse_study(data)


def test_missing_controller_fails_naming_it():
    data = _raw()
    data["controllers"] = ["pid", "nosuchctrl"]
    data["featured"] = "pid"
    data["paper_table1"] = {}
    s = parse_study(data)
    with pytest.raises(ConfigError, match="nosuchctrl"):
        check_controllers(s)


def test_all_five_paper_controllers_are_registered():
    missing = [c for c in FIVE if c not in list_controllers()]
    if missing:
        pytest.skip(f"controllers not written yet (other issue): {missing}")
    check_controllers(load_study("ehra-paper-v1"))


# ---------------------------------------------------------------------------
# Analyses on synthetic signals
# ---------------------------------------------------------------------------


def test_claim_position_strict_and_excluding_load_steps():
    t = np.arange(0, 20.0, 1e-3)
    ref = 0.5 * np.sin(2 * np.pi * 0.5 * t)
    theta = ref - 1e-3  # 0.2 % of the peak everywhere
    theta[(t >= 30.0)] -= 1.0  # beyond the run: ignored
    theta[(t >= 12.0) & (t < 12.5)] -= 0.01  # inside the 1 s after the step at 12 s
    theta[(t < 10.0)] -= 0.1  # before the skip window
    out = claim_position(t, ref, theta, 10.0, step_times=(12.0, 30.0), exclusion_s=1.0, duration=20.0)
    assert out["peak_ref_rad"] == pytest.approx(0.5, abs=1e-9)
    assert out["strict_max_abs_err_rad"] == pytest.approx(0.011, abs=1e-12)
    assert out["strict_pct"] == pytest.approx(2.2, rel=1e-9)
    assert out["excluding_max_abs_err_rad"] == pytest.approx(1e-3, abs=1e-12)
    assert out["excluding_load_steps_pct"] == pytest.approx(0.2, rel=1e-9)
    assert out["load_steps_in_run_s"] == [12.0]
    assert out["n_strict"] == 10000 and out["n_excluding"] == 9000
    empty = claim_position(t[:100], ref[:100], theta[:100], 10.0)
    assert empty["strict_pct"] is None and empty["n_strict"] == 0


def test_claim_estimation_and_rmse_per_iteration():
    rig = ehra.get_preset("ehra-rig-v1")
    t = np.arange(0, 2.0, 1e-3)
    p1 = 5e6 + 1e6 * np.sin(t)
    p2 = np.full_like(t, 1e6)
    a34 = (1e-5 / 0.1) * (p1 - p2)
    sig = {
        "t": t,
        "theta": np.sin(t),
        "omega": np.cos(t),
        "p1": p1,
        "p2": p2,
        "ctrl_theta_hat": np.sin(t) + np.where(t < 0.2, 1.0, 0.004),
        "ctrl_a34_hat": a34 * 1.02,
    }
    out = claim_estimation(sig, rig, 0.2)
    assert set(out) == {"theta", "a34"}  # omega_hat not recorded
    mask = t > 0.2
    assert out["theta"]["pct"] == pytest.approx(100 * 0.004 / np.max(np.abs(np.sin(t[mask]))), rel=1e-12)
    assert out["a34"]["pct"] == pytest.approx(2.0, rel=1e-9)
    # RMSE per period: error 0.1 in period 1, 0.2 in period 2, partial third dropped
    t = np.arange(0, 5.0, 1e-3)
    err = np.where(t < 2.0, 0.1, np.where(t < 4.0, -0.2, 9.0))
    conv = rmse_per_iteration(t, err, np.zeros_like(t), 2.0)
    assert conv["period_s"] == 2.0
    assert conv["rmse_rad"] == pytest.approx([0.1, 0.2], rel=1e-12)
    assert rmse_per_iteration(t, err, 0 * t, None)["rmse_rad"] == []


def test_error_share_near_a_disturbance_frequency():
    from ehra.studies.reproduce import error_share_near

    t = np.arange(0, 40.0, 1e-3)
    e = 0.01 * np.sin(2 * np.pi * 3.17 * t) + 0.001 * np.sin(2 * np.pi * 0.5 * t) + 0.02
    # variance shares 1e-4 : 1e-6 (the offset is removed)
    assert error_share_near(t, e, 3.17, skip_s=10.0) == pytest.approx(1e-4 / (1e-4 + 1e-6), rel=1e-3)
    assert error_share_near(t, e, 1.7, skip_s=10.0) < 1e-3
    assert error_share_near(t[:100], e[:100], 3.17) is None


# ---------------------------------------------------------------------------
# End to end: a 5-s version of the study
# ---------------------------------------------------------------------------


def _available():
    return [c for c in FIVE if c in list_controllers()]


def _short_study(tmp: Path) -> Path:
    ctrls = _available()
    text = study_path("ehra-paper-v1").read_text()
    text = text.replace(
        'controllers = ["pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff"]', "controllers = " + json.dumps(ctrls)
    )
    feat = "ibsoc" if "ibsoc" in ctrls else ctrls[-1]
    text = text.replace('featured = "ibsoc"', f'featured = "{feat}"')
    text = text.replace('disturbance = "paper"', 'disturbance = { base = "paper", step_times = [2.0, 3.5] }')
    text = text.replace("position_skip_s = 10.0", "position_skip_s = 1.0")
    p = tmp / "short-study.toml"
    p.write_text(text)
    return p


def _run(study_path_, out, cache):
    from ehra.cli import main

    rc = main(
        ["reproduce", "--study", str(study_path_), "--duration", "5", "--out", str(out), "--jobs", "2",
         "--save-signals", "--cache-dir", str(cache), "--quiet"]
    )
    assert rc == 0


@pytest.fixture(scope="module")
def runs():
    # A private folder (not pytest's numbered tmp dirs, which a concurrent pytest session
    # may rotate away during this long-running fixture).
    import shutil
    import tempfile

    base = Path(tempfile.mkdtemp(prefix="ehra-test-reproduce-"))
    try:
        study = _short_study(base)
        _run(study, base / "a", base / "cache")
        _run(study, base / "b", base / "cache")
        yield base / "a", base / "b", load_study(study).replace(duration=5.0)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _read_table(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_reproduce_writes_every_file_with_a_complete_finite_table(runs):
    out, _, study = runs
    missing = [c for c in FIVE if c not in study.controllers]
    rows = _read_table(out / "table1.csv")
    assert [(r["case"], r["controller"]) for r in rows] == [(c, k) for c in CASES for k in study.controllers]
    for r in rows:
        for col in TABLE_COLUMNS:
            assert math.isfinite(float(r[col])), (r["case"], r["controller"], col)
        assert float(r["rmse_rad"]) > 0 and float(r["max_abs_err_rad"]) >= float(r["rmse_rad"])
    for case in CASES:
        ranks = sorted(int(r["rank_rmse"]) for r in rows if r["case"] == case)
        assert ranks == list(range(1, len(study.controllers) + 1))
    names = {p.name for p in out.iterdir() if p.is_file()}
    assert {"table1.csv", "table1.md", "claims.json", "report.html", "manifest.json"} <= names
    feat = study.featured
    for case in CASES:
        for kind in ("tracking", "error"):
            assert f"fig_{case}_{kind}.png" in names
        assert f"fig_{case}_{feat}_pump.png" in names and f"fig_{case}_{feat}_pressure.png" in names
    from ehra.controllers import get_controller

    if any(get_controller(k).learns for k in study.controllers):
        assert "fig_learning_convergence.png" in names
    if feat == "ibsoc":
        assert "fig_ibsoc_estimation_errors.png" in names
    # the manifest lists every file with its hash, and the resolved study
    man = json.loads((out / "manifest.json").read_text())
    listed = {f["path"]: f for f in man["files"]}
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()} - {"manifest.json"}
    assert set(listed) == on_disk
    for name, f in listed.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == f["sha256"]
    assert man["study"]["base"]["duration"] == 5.0 and man["study"]["controllers"] == list(study.controllers)
    assert man["study"]["resolved"]["case_seeds"] == study.case_seeds()
    md = (out / "table1.md").read_text()
    for case in CASES:
        assert f"| {case} | ours |" in md and f"| {case} | paper |" in md
    # the equal-budget table beside it: the same cells, run with the shipped tuned gains
    tuned = _read_table(out / "table1_tuned.csv")
    assert [(r["case"], r["controller"]) for r in tuned] == [(r["case"], r["controller"]) for r in rows]
    assert all(float(t["rmse_rad"]) != float(r["rmse_rad"]) for t, r in zip(tuned, rows))
    both = (out / "table1_tuned.md").read_text()
    for case in CASES:
        assert f"| {case} | defaults |" in both and f"| {case} | tuned |" in both
    assert man["provenance"]["tuned_gains"] == "tuned"
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "Table 1 with the tuned gains" in page and "Default against equal-budget tuned gains" in page
    # the defaults' claims come before the tuned gains' (each under its own heading)
    assert page.index("The paper's claims with the default gains") < page.index("The paper's claims with the tuned gains")
    if missing:
        pytest.skip(f"ran with {list(study.controllers)}; not written yet: {missing}")


class _Collector(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.attrs = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.attrs.append((tag, dict(attrs)))


def test_report_is_self_contained_html(runs):
    import base64

    out, _, _ = runs
    text = (out / "report.html").read_text(encoding="utf-8")
    p = _Collector()
    p.feed(text)
    p.close()
    assert p.tags[0] == "html" and "body" in p.tags
    # every figure file embedded; the default-vs-tuned comparison is drawn into the page only
    imgs = [a["src"] for t, a in p.attrs if t == "img" and not a.get("alt", "").startswith("RMSE with the default")]
    pngs = sorted(f.name for f in out.glob("*.png"))
    assert len(imgs) == len(pngs) > 0
    embedded = set()
    for src in imgs:
        assert src.startswith("data:image/png;base64,")
        raw = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n"
        embedded.add(hashlib.sha256(raw).hexdigest())
    assert embedded == {hashlib.sha256((out / n).read_bytes()).hexdigest() for n in pngs}
    for tag, attrs in p.attrs:
        assert tag not in ("link", "script", "iframe", "a"), tag
        for k, v in attrs.items():
            if k in ("href", "src", "action"):
                assert v.startswith("data:"), (tag, k, v[:60])
    assert "http://" not in text and "https://" not in text
    for word in ("Provenance", "git", "seed", "platform", "run_time_s", "claim", "Table 1"):
        assert word in text, word


def test_claims_match_table_and_signals(runs):
    out, _, study = runs
    claims = json.loads((out / "claims.json").read_text())
    rows = {(r["case"], r["controller"]): r for r in _read_table(out / "table1.csv")}
    feat = claims["controller"]
    assert feat == study.featured
    c1 = claims["claim_1"]
    for case in CASES:
        v = c1["cases"][case]
        row = rows[(case, feat)]
        for k, x in v["table"].items():
            assert x == float(row[k]), (case, k)
        sig = np.load(out / "signals" / f"{case}_{feat}.npz")
        t, ref, theta = sig["t"], sig["ref"], sig["theta"]
        e = np.abs(ref - theta)
        # independent recomputation from the stored full-rate signals
        peak = np.max(np.abs(ref))
        strict = e[t >= 1.0].max()
        keep = (t >= 1.0) & ~((t >= 2.0) & (t < 3.0)) & ~((t >= 3.5) & (t < 4.5))
        assert v["strict_max_abs_err_rad"] == pytest.approx(strict, rel=1e-12)
        assert v["strict_pct"] == pytest.approx(100 * strict / peak, rel=1e-12)
        assert v["excluding_max_abs_err_rad"] == pytest.approx(e[keep].max(), rel=1e-12)
        assert v["met_strict"] == (100 * strict / peak < 0.5)
        # the subset of samples cannot have a larger error than the whole run in the table
        assert v["strict_max_abs_err_rad"] <= float(row["max_abs_err_rad"]) * (1 + 1e-12)
        assert float(row["max_abs_err_rad"]) == pytest.approx(e.max(), rel=1e-12)
        assert float(row["rmse_rad"]) == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-9)
        for k in study.controllers:
            assert v["all_controllers_strict_pct"][k] is not None
    assert c1["met_strict"] == all(c1["cases"][c]["met_strict"] for c in CASES)
    c2 = claims["claim_2"]
    if feat == "ibsoc":
        rig = study.rig()
        for case in CASES:
            sig = dict(np.load(out / "signals" / f"{case}_{feat}.npz"))
            states = c2["cases"][case]["states"]
            assert {"theta", "omega", "a34"} <= set(states)
            mask = sig["t"] > 0.2
            a34 = rig.actuator.displacement / rig.actuator.inertia * (sig["p1"] - sig["p2"])
            for s, true in (("theta", sig["theta"]), ("omega", sig["omega"]), ("a34", a34)):
                err = np.abs(sig[f"ctrl_{s}_hat"] - true)[mask].max()
                pct = 100 * err / np.abs(true[mask]).max()
                assert states[s]["pct"] == pytest.approx(pct, rel=1e-9)
                assert states[s]["met"] == (pct < 1.0)
        assert c2["met"] == all(c2["cases"][c]["met"] for c in CASES)


def test_same_seed_reproduces_table_exactly(runs):
    a, b, _ = runs
    assert (a / "table1.csv").read_bytes() == (b / "table1.csv").read_bytes()
    assert (a / "table1_tuned.csv").read_bytes() == (b / "table1_tuned.csv").read_bytes()
    assert json.loads((a / "claims.json").read_text()) == json.loads((b / "claims.json").read_text())


def test_report_reads_as_a_page_not_as_source(runs):
    """No raw Markdown or JSON text in report.html: tables are tables, provenance a
    table, the title said once, legends with the controllers' display names."""
    from ehra.report.html import markdown_html

    out, _, study = runs
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "<pre>" not in page and "|---" not in page and "**" not in page
    assert "{&quot;" not in page and '{"' not in page.split("<body>", 1)[1]
    assert page.count(f"<h1>{study.title or study.id}</h1>") == 1 and "ehra reproduce: " not in page
    assert "RMSE [rad] / ARE [%]" not in page and "does not state" in page  # the paper's ARE scale
    html_table = markdown_html("# T\n\n| a | b |\n|---|---|\n| x | **y** `z` |\n\nnote")
    assert html_table.count("<table>") == 1 and "<b>y</b>" in html_table and "<code>z</code>" in html_table
    assert "|" not in html_table and "<p>note</p>" in html_table


def test_report_renders_within_1400_px_in_headless_chromium(runs):
    """scripts/check_report.py: Chromium lays the page out no wider than 1400 px, with no
    raw Markdown or JSON in what a reader sees (skipped without Chromium)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_report", Path(__file__).parents[1] / "scripts" / "check_report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if mod.chromium() is None:
        pytest.skip("no Chromium on PATH (apt-get install chromium): the rendered page is not checked")
    out, _, _ = runs
    assert mod.check(out / "report.html", 1400, out.parent / "report-1400.png") == []
    assert (out.parent / "report-1400.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
