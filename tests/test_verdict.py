"""The verdict (ehra.verdict): every failure built deliberately, judged from the in-loop
streaming figures, the same for decimated and batched runs and for stored signals."""

import dataclasses
import json
import warnings

import numpy as np
import pytest

import ehra  # noqa: F401
from ehra import metrics as met
from ehra import verdict as vd
from ehra.params import replace_path
from ehra.presets import get_preset
from ehra.references import Sine
from ehra.sim import simulate, simulate_batch

DUR = 2.0
#: a stiff PID (the pre-0.2 defaults) that drives the failures hard; the rig-rule default is
#: too gentle to pin a 60 rad/s drive or to load a locked vane in 2 s
STIFF = {"kp": 250.0, "ki": 2000.0, "kd": 0.5}
#: a PID that tracks: the shipped tuned gains (src/ehra/data/tuned/ehra-rig-v1/pid.toml, rounded)
TRACKING = {"kp": 656.3, "ki": 63467.0, "kd": 0.3185, "tf": 0.00911}
#: a P controller far too weak for the rig: stable, within every limit, but it does not track
FEEBLE = {"kp": 5.0, "ki": 0.0, "kd": 0.0}


@pytest.fixture(scope="module")
def batch():
    """One compiled batch: a healthy tracking run (the shipped tuned PID), a huge-gain PID, a too-fast reference
    for a small speed limit, a feeble P controller that sags under the load."""
    base = get_preset("ehra-rig-v1")
    slow = replace_path(base, "drive.speed_limit", 60.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate_batch(
            [base, base, slow, base], "pid",
            [Sine(amplitude=0.5, frequency=0.5), Sine(amplitude=0.5, frequency=0.5), Sine(amplitude=0.5, frequency=1.0),
             Sine(amplitude=0.5, frequency=0.5)],
            gains=[TRACKING, {"kp": 3000.0}, STIFF, FEEBLE], duration=DUR, store_every=100, allow_infeasible=True,
        )


def test_healthy_run_is_ok(batch):
    assert batch.status[0] == "ok"
    assert batch[0].success and batch[0].message == "ok"
    v = batch.verdict[0]
    assert v.healthy and v.tracking_ratio < vd.POOR_TRACKING_RATIO


def test_a_run_that_does_not_track_is_poor_tracking(batch):
    v = batch.verdict[3]
    assert v.status == "poor_tracking" and not v.ok and v.healthy and not batch.success[3]
    assert [f.status for f in v.findings] == ["poor_tracking"]
    h = {k: np.asarray(a)[3] for k, a in batch.health.items()}
    # the ratio from the streaming figures is the score's RMSE over the reference's motion:
    # a 0.5-rad sine from theta_0 = 0 has an RMS of 0.5 / sqrt(2) over whole periods
    assert h["e_rms"] == pytest.approx(batch.metrics["rmse_rad"][3], rel=1e-9)
    assert h["r_rms_from_start"] == pytest.approx(0.5 / np.sqrt(2.0), rel=1e-3)
    assert v.tracking_ratio == pytest.approx(h["e_rms"] / h["r_rms_from_start"], rel=1e-12)
    assert v.tracking_ratio > vd.POOR_TRACKING_RATIO and v.findings[0].value == v.tracking_ratio
    assert v.to_dict()["healthy"] is True and v.to_dict()["tracking_ratio"] == v.tracking_ratio


def test_the_tuners_heldout_check_fails_a_run_that_does_not_track():
    from ehra.disturbances import Disturbance
    from ehra.scenario import Scenario
    from ehra.tune import evaluate_heldout

    ev = {"sine": [Scenario(get_preset("ehra-rig-v1"), Sine(amplitude=0.5, frequency=0.5), Disturbance(), None,
                            duration=DUR, seed=0)]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        df = evaluate_heldout("pid", {"tracking": TRACKING, "feeble": FEEBLE}, ev, get_preset("ehra-rig-v1"),
                              duration=DUR)
    row = df.set_index("gains")
    assert row.loc["tracking", "status"] == "ok" and row.loc["tracking", "passes"]
    # healthy (no constraint violated: reason empty) but not tracking: the check fails it
    assert row.loc["feeble", "status"] == "poor_tracking" and row.loc["feeble", "reason"] == ""
    assert not row.loc["feeble", "passes"]


def test_batch_member_equals_single_and_decimation_does_not_matter(batch):
    base = get_preset("ehra-rig-v1")
    one = simulate(base, "pid", Sine(amplitude=0.5, frequency=0.5), gains={"kp": 3000.0}, duration=DUR)
    assert one.status == "unstable"
    for k, v in one.health.items():
        np.testing.assert_allclose(batch.health[k][1], v, rtol=1e-9, atol=1e-12, err_msg=k)
    # the full-rate stored signals give the same figures (the FMU path)
    h = met.health_from_signals(one.signals, base, DUR)
    for k, v in one.health.items():
        np.testing.assert_allclose(h[k], v, rtol=1e-9, atol=1e-12, err_msg=k)


def test_locked_actuator_without_relief_is_overpressure():
    rig = get_preset("ehra-rig-v1")
    rig = dataclasses.replace(rig, effects=dataclasses.replace(rig.effects, relief_valves=False))
    rig = replace_path(rig, "actuator.theta_max", 0.1)  # the end stop locks the vane at 0.1 rad
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = simulate(rig, "pid", Sine(amplitude=0.5, frequency=0.5), gains=STIFF, duration=DUR, store_every=100,
                       allow_infeasible=True)
    assert res.status == "overpressure"
    f = res.verdict.findings[0]
    limit = 0.5e6 + 21e6  # charge + relief crack
    assert met.pressure_limit(rig) == pytest.approx(limit) == vd.pressure_limit(rig)
    assert f.threshold == pytest.approx(limit) and f.value > limit
    assert 0.0 < f.time_s < DUR and f.signal == "p1/p2 (true)"


def _health(**kw):
    """Figures of a healthy synthetic run, updated by ``kw``."""
    n = met.N_SEGMENTS
    h = {
        "n": 1000.0, "p_max": 6e6, "t_p_max": 0.5, "t_p_over": -1.0, "saturated_frac": 0.0, "t_sat": -1.0,
        "theta_low": -0.5, "theta_high": 0.5, "theta_first": 0.0, "t_theta_out": -1.0, "e_max": 0.01,
        "t_e_max": 0.2, "r_range": 1.0, "u_rms": 30.0, "seg_band_u_rms": np.full(n, 2.0),
        "seg_band_ref_rms": np.full(n, 0.2), "seg_e_rms": np.full(n, 0.005), "seg_band_u_max": np.full(n, 6.0),
        "e_rms": 0.005, "r_rms_from_start": 0.354,
        "p_limit": 21.5e6, "u_limit": 314.0, "theta_min": -2.0, "theta_max": 2.0, "w_h": 115.0, "f_lo": 6.1,
        "f_hi": 100.0, "u_per_ref_speed": 31.25,
    }
    h.update(kw)
    return h


def test_synthetic_findings():
    dt = 1e-3
    assert vd.judge(_health(), -1, dt).status == "ok"
    # growing oscillation still below the sustained threshold: caught by the growth rule
    grow = np.array([2.0, 1.0, 1.0, 1.0, 1.0, 2.0, 3.5, 6.0])
    v = vd.judge(_health(seg_band_u_rms=grow), -1, dt)
    assert v.status == "unstable" and "growing" in v.message
    assert v.findings[0].time_s == pytest.approx(5 * 1000 * dt / 8)
    # the same growth explained by the reference (a chirp) is not an instability
    assert vd.judge(_health(seg_band_u_rms=grow, seg_band_ref_rms=grow), -1, dt).status == "ok"
    # frozen plant, divergence, absurd error, non-finite
    assert vd.judge(_health(theta_low=0.3, theta_high=0.3), -1, dt).status == "frozen"
    assert vd.judge(_health(t_theta_out=0.7, theta_high=4.5), -1, dt).status == "diverged"
    v = vd.judge(_health(e_max=50.0, t_e_max=0.9), -1, dt)
    assert v.status == "diverged" and v.findings[0].signal == "error" and v.findings[0].time_s == 0.9
    v = vd.judge(_health(), 123, dt)
    assert v.status == "nonfinite" and v.findings[0].time_s == pytest.approx(0.123)
    assert vd.judge(None, -1, dt).status == "ok"
    # tracking: RMSE over the reference's RMS motion from the start angle
    lim = vd.POOR_TRACKING_RATIO * 0.354
    assert vd.judge(_health(e_rms=0.99 * lim), -1, dt).status == "ok"
    v = vd.judge(_health(e_rms=1.01 * lim, seg_e_rms=np.r_[np.full(4, 0.005), np.full(4, 0.2)]), -1, dt)
    assert v.status == "poor_tracking" and v.healthy and v.findings[0].time_s == pytest.approx(0.5)
    assert v.tracking_ratio == pytest.approx(1.01 * vd.POOR_TRACKING_RATIO)
    # a regulation run (the reference never leaves theta_0) is scaled by 1 % of the stroke
    v = vd.judge(_health(r_rms_from_start=0.0, e_rms=0.013), -1, dt)
    assert v.status == "poor_tracking" and v.tracking_ratio == pytest.approx(0.013 / 0.04)
    assert vd.judge(_health(r_rms_from_start=0.0, e_rms=0.011), -1, dt).status == "ok"
    # a failed health check comes first; the tracking finding is still listed
    v = vd.judge(_health(e_rms=1.0, saturated_frac=0.5, t_sat=0.1), -1, dt)
    assert v.status == "saturated" and not v.healthy and [f.status for f in v.findings] == ["saturated", "poor_tracking"]


def test_one_pressure_limit_for_the_verdict_and_the_tuner():
    from types import SimpleNamespace

    from ehra.tune import Constraints, violations

    rig = get_preset("ehra-rig-v1")
    lim = met.pressure_limit(rig)
    assert met.health_limits(rig)["p_limit"] == lim
    for p, over in ((lim * (1 - 1e-6), False), (lim * (1 + 1e-6), True)):
        h = _health(p_max=p, t_p_over=0.3 if over else -1.0, p_limit=lim)
        v = vd.judge(h, -1, 1e-3)
        assert (v.status == "overpressure") is over
        res = SimpleNamespace(status=np.array([v.status]), health={"p_max": np.array([p])},
                              metrics={"saturated_frac": np.array([0.0]), "chatter_p99_rad_s": np.array([1.0])})
        reasons, _ = violations(res, rig, Constraints())
        assert ("> limit" in reasons[0]) is over


def test_cli_run_exits_with_the_verdict_code(tmp_path):
    from ehra.cli import main

    out = tmp_path / "sat"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", "--controller", "pid", "--duration", str(DUR), "--out", str(out), "--no-plots",
                   "--set", "rig.drive.speed_limit=30.0", "--set", "allow_infeasible=true",
                   "--set", "gains.kp=250.0", "--set", "gains.ki=2000.0"])
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "saturated" and not m["success"]
    assert rc == vd.EXIT_CODES["saturated"] != 0
    assert m["verdict"]["findings"][0]["signal"] == "u"


def test_cli_run_that_does_not_track_exits_with_its_code(tmp_path, capsys):
    from ehra.cli import main

    out = tmp_path / "feeble"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", "--controller", "pid", "--duration", str(DUR), "--out", str(out), "--no-plots",
                   "--set", "gains.kp=5.0", "--set", "gains.ki=0.0", "--set", "gains.kd=0.0"])
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "poor_tracking" and not m["success"] and m["verdict"]["healthy"]
    assert rc == vd.EXIT_CODES["poor_tracking"] == 8
    line = capsys.readouterr().out
    assert "status poor_tracking" in line and "tracking ratio" in line
