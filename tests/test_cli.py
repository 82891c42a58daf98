"""ehra run from the command line: files written, config replayable, errors clean."""

import json
import subprocess
import sys

import pandas as pd
import pytest

from ehra.cli import main


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("run", "presets"):
        assert cmd in out


def test_run_writes_files_and_replays(tmp_path):
    out = tmp_path / "x"
    # pidff: the default PID does not track the sinusoid (verdict poor_tracking, exit 8)
    rc = main(["run", "--controller", "pidff", "--case", "sinusoidal", "--out", str(out), "--duration", "1.0", "--seed", "3"])
    assert rc == 0
    for name in ("timeseries.csv", "metrics.json", "config.toml", "meta.json", "tracking.png", "error.png", "command.png", "pressures.png"):
        assert (out / name).is_file(), name
    df = pd.read_csv(out / "timeseries.csv")
    assert len(df) == 1000 and {"time", "ref", "theta", "p1", "p2", "pump_speed", "motor_speed", "load_torque"} <= set(df.columns)
    assert df.columns[0] == "time"
    units = json.loads((out / "timeseries.units.json").read_text())
    assert list(units) == list(df.columns)
    assert units["time"] == "s" and units["pump_speed"] == "rad/s" and units["p1"] == "Pa" and units["load_torque"] == "N.m"
    m1 = json.loads((out / "metrics.json").read_text())
    assert m1["success"] and m1["rmse_rad"] > 0
    out2 = tmp_path / "y"
    assert main(["run", "--config", str(out / "config.toml"), "--out", str(out2), "--no-plots"]) == 0
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m1 == m2


def test_run_overrides_and_errors(tmp_path, capsys):
    out = tmp_path / "z"
    assert main(["run", "--out", str(out), "--controller", "pidff", "--duration", "0.5", "--set", "rig.actuator.inertia=0.2",
                 "--set", "gains.kp=100", "--no-plots"]) == 0
    cfg = (out / "config.toml").read_text()
    assert "inertia = 0.2" in cfg and "kp = 100.0" in cfg
    assert main(["run", "--out", str(out), "--controller", "nope"]) == 2
    assert "unknown controller 'nope'" in capsys.readouterr().err
    assert main(["run", "--out", str(out), "--set", "rig.actuator.volume_1=0", "--duration", "0.5"]) == 2
    assert "Actuator.volume_1 = 0.0 is out of range" in capsys.readouterr().err


def test_console_script_entry_point():
    proc = subprocess.run([sys.executable, "-m", "ehra.cli", "presets"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "ehra-rig-v1" in proc.stdout
