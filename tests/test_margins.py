"""Margins of the linearised sampled loop (ehra.margins) and the rig rules they check."""

import numpy as np
import pytest

import ehra  # noqa: F401

pytest.importorskip("control", reason="python-control is not installed (extra ehra[control])")

from ehra.controllers import design  # noqa: E402
from ehra.margins import margins  # noqa: E402
from ehra.params import replace_path  # noqa: E402
from ehra.presets import get_preset  # noqa: E402
from rig_family import FAMILY, family_rig  # noqa: E402


@pytest.mark.parametrize("name", list(FAMILY))
def test_default_pid_has_margin_on_the_design_model_of_every_test_rig(name):
    m = margins(family_rig(name), "pid", plant="design")
    assert m["stable"] and m["gm_db"] >= 6.0 and m["pm_deg"] >= 30.0, m


def test_old_default_pid_was_unstable_on_the_design_model():
    """The issue's figures: kp = 250, ki = 2000, kd = 0.5 on the 0.8-GPa design model."""
    rig = replace_path(get_preset("ehra-rig-v1"), "fluid.bulk_modulus_design", 0.8e9)
    m = margins(rig, "pid", {"kp": 250.0, "ki": 2000.0, "kd": 0.5}, plant="design")
    assert m["gm_db"] < 0 and m["pm_deg"] < 0 and m["max_pole"] > 1.0 and not m["stable"]
    assert m["gm_db"] == pytest.approx(-0.9, abs=0.5) and m["max_pole"] == pytest.approx(1.0004, abs=2e-4)


def test_feedforward_leaves_the_loop_of_the_pid():
    """PIDFF's feed-forward depends on the reference only: the same margins as the PID."""
    rig = get_preset("ehra-rig-v1")
    a = margins(rig, "pid", plant="design+drive")
    b = margins(rig, "pidff", plant="design+drive")
    for k in ("gm_db", "pm_deg", "max_pole", "w_gc"):
        assert b[k] == pytest.approx(a[k], rel=1e-9), k


def test_rule_model_agrees_with_the_linearised_simulation():
    """The design rules' own sampled model (numpy, analytic ZOH, one sample of delay) and the
    jax linearisation of the simulation's pure functions give the same gain margin: the gain
    factor at which the rule model's closed loop reaches |z| = 1 (bisection on its poles)
    equals python-control's margin of the simulation's loop."""
    rig = get_preset("ehra-rig-v1")
    n = design.rig_numbers(rig)
    g = {"kp": 200.0, "ki": 500.0, "kd": 0.0}
    A, B, C = design._loop_ss(n, True, g["kp"], g["ki"], 0.0, 2e-3)  # kd = 0: tf plays no part
    lo, hi = 1.0, 100.0
    assert design._rho(A, B, C, lo) < 1.0 <= design._rho(A, B, C, hi)
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if design._rho(A, B, C, mid) < 1.0 else (lo, mid)
    m = margins(rig, "pid", g, plant="design+drive", delay_steps=1)
    assert 20 * np.log10(lo) == pytest.approx(m["gm_db"], abs=0.05)


def test_margins_command(tmp_path, capsys):
    import json

    from ehra.cli import main

    out = tmp_path / "m.json"
    assert main(["margins", "--controller", "pid", "--plant", "design", "--json", str(out)]) == 0
    assert "pid" in capsys.readouterr().out
    (m,) = json.loads(out.read_text())
    assert m["controller"] == "pid" and m["gm_db"] >= 6.0
    # the old PID on the 0.8-GPa design model: unstable, exit code 1
    assert main(["margins", "--controller", "pid", "--plant", "design", "--set", "gains.kp=250.0",
                 "--set", "gains.ki=2000.0", "--set", "gains.kd=0.5",
                 "--set", "rig.fluid.bulk_modulus_design=800000000.0"]) == 1
