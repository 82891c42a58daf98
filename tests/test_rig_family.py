"""Every controller's default on every rig of the family (tests/rig_family.py): ``ok`` with a
tracking error within 3x of the same controller tuned on that rig (stored references,
``tests/data/tuned_family.txt``), or a failed verdict that says why; never ``ok`` while
saturated, over pressure or not tracking."""

from pathlib import Path

import numpy as np
import pytest

import ehra  # noqa: F401
from ehra.references import Sine
from ehra.sim import simulate_batch
from ehra.verdict import POOR_TRACKING_RATIO, SATURATED_FRACTION
from rig_family import FAMILY, family_rig

DUR = 3.0
#: the issue's factor: a default that is ok tracks within this many times the tuned RMSE
TUNED_FACTOR = 3.0
#: controllers without a stored tuned reference: an ok run within this many times the
#: rig's best ok default
FACTOR_OTHERS = 20.0
BUILTIN = ("pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff")
TUNED_FILE = Path(__file__).parent / "data" / "tuned_family.txt"
#: (rig, controller) whose default is ok (healthy and tracking) but more than 3x its tuned
#: reference: the open gaps of issue 23, each with why (docs/controllers.md, "Defaults
#: against tuned"). The test fails when one closes, so the list cannot go stale.
KNOWN_GAPS = {
    ("default", "pid"): "PI at the 7-dB margin of the rules' plant (design model + pump leakage): K is bounded "
                        "by the resonance's damping (zeta 0.058); the shipped tuned PID (data/tuned) is unstable "
                        "on that plant (linearised: GM -1.4 dB; simulated with only the pump leakage and the drive "
                        "lag on: unstable) and leans on the hifi plant's nonlinear effects",
    ("slow-drive", "pid"): "as default (the same hydraulics); the 25-ms drive lag takes phase at the crossover",
    ("heavily-loaded", "pid"): "as default, with a 10-ms drive; found when the tuner could first tune on this rig "
                               "(its training load steps capped within what the relief holds): tuned 11.8 mrad, "
                               "default 44.9 mrad",
}


def tuned_references() -> dict:
    """{(rig, controller): tuned RMSE [rad]} from :data:`TUNED_FILE` (``#`` lines are its
    header: settings and the command that regenerates it)."""
    out = {}
    for line in TUNED_FILE.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            rig, c, rmse = line.split()[:3]
            out[(rig, c)] = float(rmse)
    return out


@pytest.fixture(scope="module")
def family():
    names = list(FAMILY)
    rigs = [family_rig(n) for n in names]
    out = {}
    for c in BUILTIN:  # not list_controllers(): other tests register custom ones in-process
        res = simulate_batch(rigs, c, Sine(amplitude=0.5, frequency=0.5), duration=DUR, store_every=int(DUR * 1000))
        out[c] = res
    return names, out


def test_the_tuned_references_cover_the_family():
    ref = tuned_references()
    for rig in FAMILY:
        for c in ("pid", "pidff", "fpid", "ibsoc"):
            assert (rig, c) in ref and ref[(rig, c)] > 0, (rig, c)


def test_every_default_is_ok_within_3x_of_tuned_or_fails_clearly(family):
    names, out = family
    ref = tuned_references()
    table, bad = [], []
    for i, rig in enumerate(names):
        ok = {c: float(r.metrics["rmse_rad"][i]) for c, r in out.items() if r.status[i] == "ok"}
        best = min(ok.values()) if ok else np.inf
        for c, r in out.items():
            v, h = r.verdict[i], {k: np.asarray(a)[i] for k, a in r.health.items()}
            e = float(r.metrics["rmse_rad"][i])
            t = ref.get((rig, c), np.nan)
            table.append((c, rig, v.status, e, t, e / t))
            if v.ok:
                assert h["saturated_frac"] <= SATURATED_FRACTION and h["p_max"] <= h["p_limit"]
                assert v.tracking_ratio <= POOR_TRACKING_RATIO
                if (rig, c) in KNOWN_GAPS:
                    if not e > TUNED_FACTOR * t:
                        bad.append(f"{c} on {rig} is within 3x now: remove it from KNOWN_GAPS")
                elif (rig, c) in ref:
                    if not e <= TUNED_FACTOR * t:
                        bad.append(f"{c} on {rig}: ok with RMSE {e:.4g} rad > 3 x tuned {t:.4g} rad")
                elif not e <= FACTOR_OTHERS * best:
                    bad.append(f"{c} on {rig}: ok with RMSE {e:.4g} rad > {FACTOR_OTHERS:g} x the best {best:.4g}")
            else:
                assert v.findings and v.findings[0].text.startswith(v.status), (c, rig, v.message)
    print("\n".join(f"{c:6s} {rig:15s} {s:13s} {e:.5f} {t:.5f} {q:.2f}" for c, rig, s, e, t, q in table))
    assert not bad, bad


def test_the_defaults_follow_the_rig(family):
    names, out = family
    gains = out["ibsoc"].meta  # member 0's gains in meta; the batch carries every member's own
    assert gains["gains"]["k1"] == pytest.approx(100.0)  # ehra-rig-v1: the documented value
    from ehra.controllers import design, get_controller, make_gains

    spec = get_controller("ibsoc")
    g = {n: spec.make_params(family_rig(n), make_gains(spec), None).gains for n in names}
    k1 = {n: float(v.k1) for n, v in g.items()}
    assert k1["heavy-soft"] < 0.5 * k1["default"]
    assert k1["light-stiff"] == pytest.approx(100.0 * design.BACKSTEPPING_S_MAX)  # faster rig: sped up, capped
    fsmc = get_controller("fsmc")  # FSMC the same way (capped at 1 before: 26x its tuned score on light-stiff)
    lam = {n: float(fsmc.make_params(family_rig(n), make_gains(fsmc), None).gains.lam) for n in names}
    assert lam["light-stiff"] == pytest.approx(40.0 * design.BACKSTEPPING_S_MAX) and lam["default"] == pytest.approx(40.0)
    # a slower drive does not slow the rates down (the 25-ms drive of slow-drive, same hydraulics)
    assert k1["slow-drive"] == pytest.approx(k1["default"])
    # the pressure-innovation rate follows the leakage (10x cross-vane, a worn pump); ehra-rig-v1: 200 1/s
    n = design.rig_numbers(family_rig("high-leakage"))
    assert float(g["default"].h_p) == pytest.approx(200.0)
    assert float(g["high-leakage"].h_p) == pytest.approx(200.0 * (n["leak_rate"] + n["pump_leak_rate"])
                                                          / design.REF_LEAK_RATE) and float(g["high-leakage"].h_p) > 900


def test_a_rig_the_rules_cannot_resolve_is_a_config_error(tmp_path):
    """Issue 27: an inertia of 1e308 makes the design model's hydraulic frequency underflow
    to 0; the rules say so (naming the inertia) instead of dividing by zero."""
    from ehra.cli import main
    from ehra.controllers import design
    from ehra.errors import ConfigError
    from ehra.params import replace_path
    from ehra.presets import get_preset

    import copy

    from ehra.errors import ParameterError

    base = get_preset("ehra-rig-v1")
    with pytest.raises(ParameterError, match="implausible"):  # the rig's plausibility bound comes first
        replace_path(base, "actuator.inertia", 1e308)
    # the rules' own guard, behind it: a rig built around the bound (object.__setattr__ on copies)
    act, rig = copy.copy(base.actuator), copy.copy(base)
    object.__setattr__(act, "inertia", 1e308)
    object.__setattr__(rig, "actuator", act)
    with pytest.raises(ConfigError, match=r"actuator\.inertia = 1e\+308"):
        design.rig_numbers(rig)
    rc = main(["run", "--controller", "pid", "--duration", "0.1", "--out", str(tmp_path / "o"), "--no-plots",
               "--set", "rig.actuator.inertia=1e308"])
    assert rc == 2 and not (tmp_path / "o").exists()
