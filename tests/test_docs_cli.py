"""Docs and CLI: generated docs match their sources, presets with units, warnings that
say what a run silently does, figure captions from the rig."""

from __future__ import annotations

import dataclasses
import importlib.util
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

import ehra
from ehra.cli import main
from ehra.disturbances import Disturbance
from ehra.presets import describe

ROOT = Path(__file__).resolve().parent.parent


def _gen_docs():
    spec = importlib.util.spec_from_file_location("gen_docs", ROOT / "scripts" / "gen_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generated_docs_match_the_parsers_and_presets():
    """docs/cli.md and the preset table of docs/model.md are what scripts/gen_docs.py
    writes (regenerate with `python scripts/gen_docs.py`)."""
    for path, text in _gen_docs().expected().items():
        assert path.read_text() == text, f"{path} is out of date: run python scripts/gen_docs.py"
    cli_md = (ROOT / "docs" / "cli.md").read_text()
    for command in ("run", "reproduce", "sweep", "montecarlo", "export-fmu", "presets"):
        assert f"## `ehra {command}`" in cli_md
    assert "--fmu-validation {strict,warn}" in cli_md and "--show ID" in cli_md


def test_presets_show_prints_every_value_with_its_unit(capsys):
    assert main(["presets", "--show", "ehra-rig-v1"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = describe(ehra.get_preset("ehra-rig-v1"))
    assert len(out) == len(rows) + 1
    line = next(x for x in out if x.split()[0] == "load.torque")
    assert line.split()[1:4] == ["40", "N", "m"]
    assert next(x for x in out if x.split()[0] == "actuator.inertia").split()[1:4] == ["0.1", "kg", "m^2"]
    assert main(["presets", "--show", "no-such-rig"]) == 2
    assert "unknown preset 'no-such-rig'" in capsys.readouterr().err


def test_pressure_caption_follows_the_rig(tmp_path):
    from ehra.report import figures
    from ehra.studies.cells import Cell, Traces

    t = np.linspace(0, 1, 11)
    for load, phrase in ((25.0, "the 25 N m load is held with P1 > P2"), (-10.0, "P2 > P1"), (0.0, "no nominal load")):
        rig = ehra.get_preset("ehra-rig-v1")
        rig = dataclasses.replace(rig, load=dataclasses.replace(rig.load, torque=load))
        study = types.SimpleNamespace(featured="pid", rig=lambda rig=rig: rig)
        z = 0 * t
        plot = Traces(t=t, ref=z, theta=z, u=z, motor_speed=z, p1=z + 1e6, p2=z, load_torque=z, err=z)
        cells = [Cell(case="sinusoidal", controller="pid", learns=False, seed=0, status="ok", message="ok", metrics={},
                      claim1={}, claim2={}, convergence={}, err_share_disturbance_freq=None, plot=plot, wall_s=0.0)]
        fig = figures._pressure(study, cells, "sinusoidal", tmp_path)
        assert phrase in fig["caption"] and "40 N m" not in fig["caption"]


def test_load_steps_outside_the_run_warn():
    from ehra.sim import simulate

    late = Disturbance(step_times=(0.02, 0.07), step_values=(5.0, -5.0))
    with pytest.warns(UserWarning, match=r"load step\(s\) of the disturbance at t = 0.07 s lie outside the 0.05 s run"):
        simulate("ehra-rig-v1-design", "pid", "sinusoidal", late, plant="design", duration=0.05)
    inside = Disturbance(step_times=(0.02, 0.04), step_values=(5.0, -5.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        simulate("ehra-rig-v1-design", "pid", "sinusoidal", inside, plant="design", duration=0.05)
    with pytest.warns(UserWarning, match=r"t = 30, 70 s lie outside the 20 s run"):
        ehra.sim._resolve_disturbance("paper", ehra.get_preset(), 20.0)


def _csv(path, n=200):
    t = np.arange(n) * 0.01
    np.savetxt(path, np.c_[t, 0.3 * np.sin(2 * np.pi * 0.5 * t)], delimiter=",", header="time,angle", comments="")
    return path


def test_csv_reference_with_a_learning_controller_says_learning_is_off(tmp_path):
    from ehra.scenario import parse_scenario

    path = str(_csv(tmp_path / "ref.csv"))
    with pytest.warns(UserWarning, match="has no period: learning stays off"):
        parse_scenario({"controller": "ibsoc", "duration": 1.0, "reference": {"kind": "csv", "path": path}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse_scenario({"controller": "ibsoc", "duration": 1.0, "reference": {"kind": "csv", "path": path, "period": 2.0}})
        parse_scenario({"controller": "pid", "duration": 1.0, "reference": {"kind": "csv", "path": path}})


def test_csv_reference_fit_is_cached(tmp_path, monkeypatch):
    import scipy.interpolate

    from ehra.references import load_csv

    monkeypatch.setenv("EHRA_CACHE_DIR", str(tmp_path / "cache"))
    path = _csv(tmp_path / "ref.csv")
    first = load_csv(path)
    assert len(list((tmp_path / "cache" / "csv-references").glob("*.npz"))) == 1

    def no_fit(*a, **k):
        raise AssertionError("fitted again")

    monkeypatch.setattr(scipy.interpolate, "make_smoothing_spline", no_fit)
    again = load_csv(path, period=2.0)
    np.testing.assert_array_equal(again.c, first.c)
    np.testing.assert_array_equal(again.x, first.x)
    assert again.period == 2.0
    with pytest.raises(AssertionError, match="fitted again"):
        load_csv(path, smoothing=1e-6)  # another smoothing is another fit
    path.write_text(path.read_text() + "2.0,0.1\n")  # other bytes: fit again
    with pytest.raises(AssertionError, match="fitted again"):
        load_csv(path)
