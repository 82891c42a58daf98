"""What a first run sees: the defaults of ``ehra run`` and of ``simulate()`` are one
(``ehra.scenario.DEFAULTS``), and a default run does not warn about its own defaults."""

import json
import warnings

import numpy as np
import pandas as pd

from ehra.cli import main
from ehra.scenario import DEFAULTS, DISTURBANCES, resolve_disturbance
from ehra.sim import simulate
from ehra.verdict import EXIT_CODES


def test_default_disturbance_is_one_and_fits_the_default_run(rig):
    assert DEFAULTS["disturbance"] in DISTURBANCES
    d = resolve_disturbance(None, rig, DEFAULTS["duration"])
    assert d == resolve_disturbance(DEFAULTS["disturbance"], rig, DEFAULTS["duration"])
    # every load step of the default acts within the default run
    assert np.all(np.asarray(d.step_times, float) < DEFAULTS["duration"])


def test_cli_default_run_equals_simulate_default_and_does_not_warn(tmp_path):
    out = tmp_path / "x"
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        code = main(["run", "--out", str(out), "--no-plots"])
        res = simulate()
    # the default controller is the PID, whose rule-based default does not track the
    # default sinusoid (poor_tracking, exit 8: docs/results.md, "Verdict"); the exit code
    # is the verdict's, and the CLI's verdict is simulate()'s
    assert code == EXIT_CODES[res.status] and res.status in ("ok", "poor_tracking")
    df = pd.read_csv(out / "timeseries.csv")
    assert len(df) == len(res.signals["theta"])
    np.testing.assert_allclose(df["theta"].to_numpy(), np.asarray(res.signals["theta"]), rtol=0, atol=1e-12)
    m = json.loads((out / "metrics.json").read_text())
    assert abs(m["rmse_rad"] - res.metrics["rmse_rad"]) <= 1e-12


def test_units_sidecar_has_one_spelling_and_no_null(tmp_path):
    """timeseries.units.json speaks the exported FMU's unit spelling (N.m, 1) and states
    a unit for every column of a built-in controller, internals included."""
    from ehra.sim.result import DIAGNOSTIC_UNITS

    for controller in ("pid", "fpid", "ibsoc"):
        out = tmp_path / controller
        # exit 8 (poor_tracking) writes every file too: only the units are checked here
        assert main(["run", "--controller", controller, "--out", str(out), "--no-plots", "--duration", "0.2"]) in (0, 8)
        units = json.loads((out / "timeseries.units.json").read_text())
        assert list(units) == list(pd.read_csv(out / "timeseries.csv", nrows=1).columns)
        assert all(isinstance(u, str) and u for u in units.values()), units
        assert {c for c in units if c.startswith("ctrl_")} == {f"ctrl_{k}" for k in DIAGNOSTIC_UNITS[controller]}
        assert units["load_torque"] == "N.m" and units["leakage_factor"] == "1" and units["pump_speed"] == "rad/s"


def test_progress_bar_says_the_time_left(capsys):
    from ehra._pool import progress_bar

    bar = progress_bar(4, "reproduce")
    bar.update(2)
    bar.close()
    err = capsys.readouterr().err
    assert "2/4 run" in err and "ETA " in err and "elapsed" in err
