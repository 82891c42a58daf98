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
def test_default_pid_has_margin_on_the_rules_plant_of_every_test_rig(name):
    """The PID rule shapes the loop on the design model plus the pump's cross-port leakage
    (design.py, ``_plant_ss``): 6 dB and 30 deg there, with and without the drive lag; on
    the design model alone (no pump leakage: a tighter pump, thicker oil) still stable with
    the rule's floor (``DESIGN_GM_FLOOR_DB`` at the rule's one sample of delay; read here
    without that delay, which leaves less: 1.96 dB on light-stiff)."""
    rig = family_rig(name)
    for plant in ("design+pump-leak", "design+pump-leak+drive"):
        m = margins(rig, "pid", plant=plant)
        assert m["stable"] and m["gm_db"] >= 6.0 and m["pm_deg"] >= 30.0, (plant, m)
    m = margins(rig, "pid", plant="design")
    assert m["stable"] and m["gm_db"] >= 1.5, m
    m = margins(rig, "pid", plant="design", delay_steps=1)
    assert m["gm_db"] >= design.DESIGN_GM_FLOOR_DB - 0.05, m


def test_pid_rule_is_type_2_where_the_margins_allow():
    """The integral corner is the candidate with the largest ``K w_i``: above the loop gain
    on ehra-rig-v1 (``ki/kp > K``), where the 30-deg target leaves room for it, and never
    at a ratio whose ideal phase margin is below the target."""
    rig = get_preset("ehra-rig-v1")
    n = design.rig_numbers(rig)
    g = design.pid_defaults(rig)
    K = g["kp"] * n["pump_ratio"]
    ratio = K / (g["ki"] / g["kp"])
    assert ratio < 1.0 and min(abs(ratio - r) for r in design.PID_INTEGRAL_RATIOS) < 1e-9
    assert design.integrator_phase_margin(ratio) > design.PM_TARGET_DEG


def test_integrator_phase_margin_is_the_phase_at_crossover():
    """The analytic phase margin of ``K (s + K/r) / s^2`` against its frequency response."""
    for r in (1.0, 0.5, 0.35):
        w = np.logspace(-2, 2, 200001)
        L = (1j * w + 1.0 / r) / (1j * w) ** 2  # K = 1
        i = np.argmin(np.abs(np.abs(L) - 1.0))
        assert design.integrator_phase_margin(r) == pytest.approx(180.0 + np.degrees(np.angle(L[i])), abs=0.01)
    assert design.integrator_phase_margin(1.0) == pytest.approx(51.83, abs=0.01)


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
    """The design rules' own sampled model (numpy, analytic ZOH, one sample of delay; the
    design model plus the pump's leakage) and the jax linearisation of the simulation's pure
    functions (hifi with the drive and the pump leakage on) give the same gain margin: the gain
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
    m = margins(rig, "pid", g, plant="design+pump-leak+drive", delay_steps=1)
    assert 20 * np.log10(lo) == pytest.approx(m["gm_db"], abs=0.05)
    # without the pump's leakage the rule model is the design model with the drive lag
    A, B, C = design._loop_ss({**n, "pump_leak_rate": 0.0}, True, g["kp"], g["ki"], 0.0, 2e-3)
    lo, hi = 1.0, 100.0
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
    # the CLI's design model has no pump leakage: the rule keeps its floor there (6 dB hold on
    # design+pump-leak, test_default_pid_has_margin_on_the_rules_plant_of_every_test_rig)
    assert m["controller"] == "pid" and m["stable"] and m["gm_db"] >= design.DESIGN_GM_FLOOR_DB
    # the old PID on the 0.8-GPa design model: unstable, exit code 1
    assert main(["margins", "--controller", "pid", "--plant", "design", "--set", "gains.kp=250.0",
                 "--set", "gains.ki=2000.0", "--set", "gains.kd=0.5",
                 "--set", "rig.fluid.bulk_modulus_design=800000000.0"]) == 1


def test_margins_command_honours_the_configurations_delay_and_says_its_plant(tmp_path, capsys):
    """Issue 21: an entry point does not drop a field silently. The configuration's
    ``delay_steps`` is the loop's delay (``--delay-steps`` overrides it); its ``plant`` (the
    simulated plant) is not what is linearised, and the summary says so."""
    import json

    from ehra.cli import main

    out = tmp_path / "m.json"
    assert main(["margins", "--controller", "pid", "--set", "delay_steps=2", "--set", "plant=hifi",
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 extra delay step(s)" in text and "plant 'hifi' is simulated, not linearised" in text, text
    (m,) = json.loads(out.read_text())
    ref = margins(ehra.get_preset("ehra-rig-v1"), "pid", plant="design+drive", delay_steps=2)
    assert m["pm_deg"] == pytest.approx(ref["pm_deg"], rel=1e-12)
    assert m["pm_deg"] < margins(ehra.get_preset("ehra-rig-v1"), "pid", plant="design+drive")["pm_deg"]
    assert main(["margins", "--controller", "pid", "--set", "delay_steps=2", "--delay-steps", "0",
                 "--json", str(out)]) == 0
    assert "0 extra delay step(s)" in capsys.readouterr().out
    assert main(["margins", "--plant", "hifi"]) == 2  # not a linearised plant: refused, named
    assert "--plant 'hifi': expected one of design+drive" in capsys.readouterr().err
