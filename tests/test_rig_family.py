"""Every controller's default on every rig of the family (tests/rig_family.py): ``ok`` with a
tracking error within a stated factor of the rig's best, or a clear failed verdict; never
``ok`` while saturated or over pressure."""

import numpy as np
import pytest

import ehra  # noqa: F401
from ehra.references import Sine
from ehra.sim import simulate_batch
from ehra.verdict import SATURATED_FRACTION
from rig_family import FAMILY, family_rig

DUR = 3.0
#: an ok run's RMSE may be at most this many times the rig's best ok RMSE. The PID (no
#: pressure feedback, no feed-forward) is bandwidth-limited by the hydraulic damping
#: (loop gain ~ 2 zeta_h w_h / 3.2, docs/controllers.md): measured 26-168x; the others 1-12x.
FACTOR = {"pid": 300.0}
FACTOR_OTHERS = 20.0
BUILTIN = ("pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff")


@pytest.fixture(scope="module")
def family():
    names = list(FAMILY)
    rigs = [family_rig(n) for n in names]
    out = {}
    for c in BUILTIN:  # not list_controllers(): other tests register custom ones in-process
        res = simulate_batch(rigs, c, Sine(amplitude=0.5, frequency=0.5), duration=DUR, store_every=int(DUR * 1000))
        out[c] = res
    return names, out


def test_every_default_is_ok_near_the_best_or_fails_clearly(family):
    names, out = family
    table = []
    for i, rig in enumerate(names):
        ok = {c: float(r.metrics["rmse_rad"][i]) for c, r in out.items() if r.status[i] == "ok"}
        assert ok, f"no controller works on {rig}"
        best = min(ok.values())
        for c, r in out.items():
            v, h = r.verdict[i], {k: np.asarray(a)[i] for k, a in r.health.items()}
            table.append((c, rig, v.status, float(r.metrics["rmse_rad"][i])))
            if v.ok:
                assert h["saturated_frac"] <= SATURATED_FRACTION and h["p_max"] <= h["p_limit"]
                assert ok[c] <= FACTOR.get(c, FACTOR_OTHERS) * best, (c, rig, ok[c], best)
            else:
                assert v.findings and v.findings[0].text.startswith(v.status), (c, rig, v.message)
    print("\n".join(f"{c:6s} {rig:13s} {s:12s} {e:.5f}" for c, rig, s, e in table))


def test_the_defaults_follow_the_rig(family):
    names, out = family
    gains = out["ibsoc"].meta  # member 0's gains in meta; the batch carries every member's own
    assert gains["gains"]["k1"] == pytest.approx(100.0)  # ehra-rig-v1: the documented value
    from ehra.controllers import get_controller, make_gains

    spec = get_controller("ibsoc")
    k1 = {n: float(spec.make_params(family_rig(n), make_gains(spec), None).gains.k1) for n in names}
    assert k1["heavy-soft"] < 0.5 * k1["default"] and k1["light-stiff"] == pytest.approx(100.0)


def test_a_rig_the_rules_cannot_resolve_is_a_config_error(tmp_path):
    """Issue 27: an inertia of 1e308 makes the design model's hydraulic frequency underflow
    to 0; the rules say so (naming the inertia) instead of dividing by zero."""
    from ehra.cli import main
    from ehra.controllers import design
    from ehra.errors import ConfigError
    from ehra.params import replace_path
    from ehra.presets import get_preset

    rig = replace_path(get_preset("ehra-rig-v1"), "actuator.inertia", 1e308)
    with pytest.raises(ConfigError, match=r"actuator\.inertia = 1e\+308"):
        design.rig_numbers(rig)
    rc = main(["run", "--controller", "pid", "--duration", "0.1", "--out", str(tmp_path / "o"), "--no-plots",
               "--set", "rig.actuator.inertia=1e308"])
    assert rc == 2 and not (tmp_path / "o").exists()
