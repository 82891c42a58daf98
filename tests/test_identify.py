"""ehra.identify: excitation limits, data checks, recovery and coverage of the 95 %
intervals, an unidentifiable pair, rig.toml round trip through ``ehra run --config``.

Short records on the design plant with sensor noise and quantisation on; the fit is
compiled once and reused across seeds and parameter sets (the data are arguments)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import ehra
import ehra._atomic
from ehra import references as R
from ehra.identify import DataError, Record, identify, load_record, parse_columns
from ehra.identify.excite import ExciteSpec, excite
from ehra.errors import ConfigError
from ehra.params import replace_path
from ehra.sim import simulate

NAMES = ["actuator.inertia", "fluid.bulk_modulus_design", "actuator.internal_leakage"]
SETS = [(0.12, 0.8e9, 3.0e-13), (0.09, 1.0e9, 1.5e-13)]
SEEDS = 8
DURATION = 3.0


@pytest.fixture(scope="module")
def base():
    r = ehra.get_preset("ehra-rig-v1-design")
    return dataclasses.replace(r, sensors=dataclasses.replace(r.sensors, noise=True, quantise=True))


def _true(base, vals, names=NAMES):
    rig = base
    for n, v in zip(names, vals):
        rig = replace_path(rig, n, v)
    return rig


#: the PID that plays the synthetic records: fixed gains (the rule-based default of
#: ehra-rig-v1 until the second round of issue 23), so that the records, and the limits
#: the tests below read off them, do not move when the default rules change
RECORD_GAINS = {"kp": 105.35, "ki": 355.1, "kd": 0.0}


def _record(rig, seed, ref=None, duration=DURATION, name="syn"):
    # a random offset per seed: the encoder's quantisation error differs between seeds
    # (with the same path it would be the same error every time, not noise)
    offset = float(np.random.default_rng(seed).uniform(0.0, 0.02))
    s = simulate(rig, "pid", ref or R.Sine(amplitude=0.3, frequency=1.5, offset=offset), "none", plant="design",
                 duration=duration, seed=seed, gains=RECORD_GAINS).signals
    return Record(name, s["t"], s["u"], s["meas_theta"], s["meas_p1"], s["meas_p2"], load_torque=s["load_torque"])


@pytest.fixture(scope="module")
def coverage_runs(base):
    out = []
    for vals in SETS:
        true = _true(base, vals)
        for seed in range(SEEDS):
            res = identify(_record(true, seed), base, NAMES, plant="design", keep_traces=False)
            out.append((np.array(vals), res))
    return out


def test_recovery_and_coverage(coverage_runs):
    """True values inside the 95 % intervals at about the nominal rate, and the
    standardised errors (est - true)/sd with mean square about 1 (intervals neither too
    narrow nor too wide). Bounds: 2 x 8 seeds x 3 parameters = 48 intervals; misses ~
    Binomial(48, 0.05) (mean 2.4, sd 1.5): at most 7 allowed (P(X > 7) < 0.4 %); mean of
    z^2 over 48 values of a chi^2_1 has sd 0.2: [0.4, 1.8] is -3 .. +4 sd."""
    inside, z2 = [], []
    for true, res in coverage_runs:
        assert res.names == NAMES
        inside += list((res.ci95[:, 0] <= true) & (true <= res.ci95[:, 1]))
        z2 += list(((res.estimate - true) / res.std) ** 2)
        # every estimate within 5 % of the truth (the intervals are ~1 % wide)
        assert np.all(np.abs(res.estimate / true - 1) < 0.05), (res.estimate, true)
    misses = len(inside) - int(np.sum(inside))
    assert misses <= 7, f"{misses} of {len(inside)} intervals miss the true value"
    assert 0.4 < np.mean(z2) < 1.8, np.mean(z2)


def test_result_fields(coverage_runs):
    true, res = coverage_runs[0]
    d = res.to_dict()
    assert [p["name"] for p in d["parameters"]] == NAMES
    assert np.allclose(np.diag(res.correlation), 1.0)
    assert np.all(np.abs(res.correlation) <= 1 + 1e-9)
    # the residual variance in noise units is about 1 after the noise re-estimation
    assert 0.8 < res.info["residual_variance"] < 1.25
    sc = res.fit_scores[0]["signals"]
    assert sc["theta"]["fit_percent"] > 99
    # the fit is noise-limited: the residuals are the sensors' noise (sqrt(2) x 25 kPa on
    # the pressure difference; encoder step / sqrt(12) on the angle)
    assert sc["dp"]["rms_error"] == pytest.approx(np.sqrt(2) * 25e3, rel=0.1)
    assert sc["theta"]["rms_error"] == pytest.approx(2 * np.pi / 2**17 / np.sqrt(12), rel=0.2)
    # correct model structure: white residuals for the pressure (pure sensor noise)
    assert sc["dp"]["autocorr_outside"] <= 3


def test_unidentifiable_pair_reported(base):
    """Bulk modulus and chamber-1 volume from a small-stroke record: the data see
    only beta (1/V1 + 1/V2), so the pair is reported as not separable."""
    true = _true(base, (0.8e9,), ["fluid.bulk_modulus_design"])
    rec = _record(true, 1, R.Sine(amplitude=0.05, frequency=2.0), duration=3.0)
    res = identify(rec, base, ["fluid.bulk_modulus_design", "actuator.volume_1"], plant="design", keep_traces=False)
    ident = res.identifiability
    assert not ident["identifiable"]
    assert {(p["a"], p["b"]) for p in ident["collinear_pairs"]} == {("fluid.bulk_modulus_design", "actuator.volume_1")}
    assert abs(res.correlation[0, 1]) > 0.99
    assert any("cannot be told apart" in n and "stroke" in n for n in ident["notes"])
    assert ident["condition_number"] > 100


def test_multiple_shooting_agrees(base):
    """Segments of 0.5 s joined by continuity residuals: the estimates agree with single
    shooting within a standard deviation (on the same record the two estimators differ by
    a fraction of it: 0.73 sd of the leakage for this record, 0.5 sd or less for the one
    the earlier rule-based PID played), and the intervals are not narrower (the soft joins
    give away some of the information of the long-term drift: the leakage's interval is
    wider, docs/identification.md)."""
    true = _true(base, SETS[0])
    rec = _record(true, 3)
    one = identify(rec, base, NAMES, plant="design", keep_traces=False)
    ms = identify(rec, base, NAMES, plant="design", segment_duration=0.5, keep_traces=False)
    assert ms.info["segments"] == [6]
    assert np.all(np.abs(ms.estimate - one.estimate) < ms.std), (ms.estimate, one.estimate, ms.std)
    assert np.all(ms.std >= 0.9 * one.std)
    assert np.all((ms.ci95[:, 0] <= true_vals(SETS[0])) & (true_vals(SETS[0]) <= ms.ci95[:, 1]))


def true_vals(vals):
    return np.array(vals)


def test_excite_limits(base):
    rig = ehra.get_preset("ehra-rig-v1")
    for kind in ("multisine", "prbs", "chirp", "steps"):
        e = excite(rig, kind=kind, duration=6.0, f_max=8.0)
        lim = e.limits
        da, dp = float(rig.actuator.displacement), float(rig.pump.displacement)
        # the binding limit is met with equality, the others hold
        w = np.max(np.abs(np.gradient(e.value, e.t))) * da / dp
        assert w <= 0.6 * float(rig.drive.speed_limit) * (1 + 1e-6)
        assert np.max(np.abs(e.value)) <= 0.5 * 2.0 * (1 + 1e-9)
        assert lim["peak_pressure_difference_pa"] <= 0.6 * lim["pressure_limit_pa"] * (1 + 1e-6)
        assert lim["binding"] in ("stroke", "pump_speed", "pressure")
        assert np.allclose(e.value[e.t < 0.5], 0.0)  # at rest during the first half of the lead-in
    with pytest.raises(ConfigError, match="exceeds the rig's"):
        excite(rig, kind="multisine", amplitude=1.0)


def test_multisine_band_and_crest():
    rig = ehra.get_preset("ehra-rig-v1")
    spec = ExciteSpec(kind="multisine", duration=11.0, lead_in=1.0, f_min=0.5, f_max=5.0)
    e = excite(rig, spec)
    x = e.value[(e.t >= 1.0)][:-1]  # one period, 10 s
    X = np.abs(np.fft.rfft(x)) / x.size
    f = np.fft.rfftfreq(x.size, 1e-3)
    inband = (f >= 0.5 - 1e-9) & (f <= 5.0 + 1e-9)
    assert np.sum(X[~inband] ** 2) < 1e-12 * np.sum(X[inband] ** 2)
    lines = X[inband][X[inband] > 1e-9]
    assert lines.size == 46 and np.ptp(lines) < 1e-9 * lines.max()  # flat amplitude spectrum
    assert e.crest_factor < 1.7  # Schroeder phases + clipping; a random-phase multisine is ~3


def _write_csv(path, rec, **cols):
    import pandas as pd

    data = {"time": rec.t, "pump_speed": rec.u, "meas_theta": rec.theta, "meas_p1": rec.p1, "meas_p2": rec.p2,
            "load_torque": rec.load_torque}
    data.update(cols)
    pd.DataFrame(data).to_csv(path, index=False)
    return path


@pytest.fixture(scope="module")
def small_record(base):
    return _record(_true(base, SETS[0]), 0, duration=1.0)


def test_bad_data_errors(tmp_path, small_record, base):
    rec = small_record
    ok = _write_csv(tmp_path / "ok.csv", rec)
    assert load_record(ok, rig=base).n == rec.n
    t = rec.t.copy()
    t[100:] += 0.01
    with pytest.raises(DataError, match=r"column 'time'.*irregular step.*row 102"):
        load_record(_write_csv(tmp_path / "gap.csv", rec, time=t), rig=base)
    t = rec.t.copy()
    t[50] = t[48]
    with pytest.raises(DataError, match="not strictly increasing at row 52"):
        load_record(_write_csv(tmp_path / "mono.csv", rec, time=t), rig=base)
    th = rec.theta.copy()
    th[10] = np.nan
    with pytest.raises(DataError, match=r"column 'meas_theta' \(theta\).*non-finite.*row 12"):
        load_record(_write_csv(tmp_path / "nan.csv", rec, meas_theta=th), rig=base)
    p = np.minimum(rec.p1, np.quantile(rec.p1, 0.9))
    with pytest.raises(DataError, match=r"'meas_p1'.*saturated.*maximum"):
        load_record(_write_csv(tmp_path / "sat.csv", rec, meas_p1=p), rig=base)
    with pytest.raises(DataError, match=r"'meas_theta'.*expected radians.*deg"):
        load_record(_write_csv(tmp_path / "deg.csv", rec, meas_theta=np.degrees(rec.theta) * 30), rig=base)
    with pytest.raises(DataError, match=r"'meas_p1'.*expected gauge pressures in Pa.*bar"):
        load_record(_write_csv(tmp_path / "bar.csv", rec, meas_p1=rec.p1 / 1e5), rig=base)
    with pytest.raises(DataError, match=r"'pump_speed'.*rpm"):
        load_record(_write_csv(tmp_path / "rpm.csv", rec, pump_speed=rec.u * 60 / (2 * np.pi) + 400), rig=base)
    with pytest.raises(DataError, match=r"time in ms"):
        load_record(_write_csv(tmp_path / "ms.csv", rec, time=rec.t * 1e3), rig=base)
    with pytest.raises(DataError, match="column 'angle' .*is missing"):
        load_record(ok, parse_columns("theta=angle:deg"), rig=base)
    with pytest.raises(DataError, match="unknown unit"):
        parse_columns("theta=angle:furlong")
    with pytest.raises(DataError, match="is a Pa unit but theta"):
        parse_columns("theta=angle:bar")


def test_unit_conversion(tmp_path, small_record, base):
    rec = small_record
    import pandas as pd

    pd.DataFrame({"t_ms": rec.t * 1e3, "cmd": rec.u * 60 / (2 * np.pi), "ang": np.degrees(rec.theta),
                  "pa": rec.p1 / 1e5, "pb": rec.p2 / 1e6}).to_csv(tmp_path / "u.csv", index=False)
    got = load_record(tmp_path / "u.csv", parse_columns("time=t_ms:ms,input=cmd:rpm,theta=ang:deg,p1=pa:bar,p2=pb:MPa"),
                      rig=base)
    for a, b in ((got.t, rec.t), (got.u, rec.u), (got.theta, rec.theta), (got.p1, rec.p1), (got.p2, rec.p2)):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_cli_identify_rig_toml_round_trip(tmp_path, base, small_record, capsys):
    """``ehra identify`` on a CSV, then ``ehra run --config rig.toml`` runs the identified
    rig (its resolved config holds the estimates)."""
    import tomllib

    from ehra.cli import main

    rec = _record(_true(base, SETS[0]), 5, duration=2.0)
    csv = _write_csv(tmp_path / "rec.csv", rec)
    out = tmp_path / "id"
    rc = main(["identify", str(csv), "--preset", "ehra-rig-v1-design", "--set", "rig.sensors.noise=true",
               "--set", "rig.sensors.quantise=true", "--plant", "design", "--params", ",".join(NAMES), "--out", str(out),
               "--no-plots"])
    assert rc == 0
    err = capsys.readouterr().err  # the progress bar: evaluations and the pass with its cost
    assert "identify" in err and "eval" in err and "pass 2, cost" in err
    files = {p.name for p in out.iterdir()}
    assert {"rig.toml", "identify.json", "report.html", "manifest.json"} <= files
    data = json.loads((out / "identify.json").read_text())
    est = {p["name"]: p["estimate"] for p in data["parameters"]}
    assert abs(est["actuator.inertia"] / 0.12 - 1) < 0.05
    assert data["validation"] and data["validation"][0]["signals"]["theta"]["fit_percent"] > 95
    table = tomllib.loads((out / "rig.toml").read_text())
    assert table["rig"]["actuator"]["inertia"] == pytest.approx(est["actuator.inertia"], rel=1e-12)
    run_out = tmp_path / "run"
    assert main(["run", "--config", str(out / "rig.toml"), "--controller", "pidff", "--duration", "0.5", "--out", str(run_out),
                 "--no-plots"]) == 0
    resolved = tomllib.loads((run_out / "config.toml").read_text())
    assert resolved["plant"] == "design"
    assert resolved["rig"]["actuator"]["inertia"] == pytest.approx(est["actuator.inertia"], rel=1e-12)
    assert resolved["rig"]["fluid"]["bulk_modulus_design"] == pytest.approx(est["fluid.bulk_modulus_design"], rel=1e-12)
    # a sweep / Monte Carlo study's [base] is a scenario table: rig.toml is one
    from importlib import resources

    from ehra.studies.sweep import parse_study

    study = tomllib.loads((resources.files("ehra") / "data" / "studies" / "rig-tolerance.toml").read_text())
    study["base"].update(table)
    st = parse_study(study, "rig-tolerance + rig.toml")
    assert float(st.base_rig.actuator.inertia) == pytest.approx(est["actuator.inertia"], rel=1e-12)


def test_cli_excite_run_toml(tmp_path):
    """``ehra excite`` writes a CSV that ehra's CSV reference reads back exactly, and a
    run.toml that ``ehra run`` accepts."""
    from ehra.cli import main
    from ehra.config import load_toml
    from ehra.scenario import parse_scenario

    out = tmp_path / "ex"
    assert main(["excite", "--preset", "ehra-rig-v1", "--kind", "prbs", "--duration", "3", "--f-max", "5",
                 "--out", str(out)]) == 0
    meta = json.loads((out / "excite.json").read_text())
    assert meta["limits"]["binding"] in ("stroke", "pump_speed", "pressure")
    rc, _ = parse_scenario(load_toml(out / "run.toml"))
    data = np.loadtxt(out / "excitation.csv", delimiter=",", skiprows=1)
    r = np.array([float(R.evaluate(rc.reference, float(t)).r) for t in data[::250, 0]])
    assert np.allclose(r, data[::250, 1], atol=1e-6)
    assert rc.duration == pytest.approx(3.0)


def test_param_errors(base, small_record):
    with pytest.raises(ConfigError, match="unknown field 'inertiaa'"):
        identify(small_record, base, ["actuator.inertiaa"])
    with pytest.raises(ConfigError, match="static"):
        identify(small_record, base, ["effects.friction"])
    with pytest.raises(DataError, match="not logged"):
        identify(dataclasses.replace(small_record, p1=None), base, ["actuator.inertia"], signals=("theta", "dp"))


def test_no_effect_parameter(base, small_record):
    """A parameter the fitted plant does not use (the drive lag on the design model) is
    reported without an interval, not as perfectly determined."""
    res = identify(small_record, base, ["actuator.inertia", "drive.time_constant"], plant="design",
                   keep_traces=False)
    assert np.isinf(res.std[1]) and np.all(np.isnan(res.ci95[1]))
    assert np.isfinite(res.std[0]) and res.ci95[0, 0] < res.estimate[0] < res.ci95[0, 1]
    assert not res.identifiability["identifiable"]
    assert any("drive.time_constant has no effect" in n for n in res.identifiability["notes"])
    par = json.loads(json.dumps(ehra._atomic.jsonable(res.to_dict())))["parameters"][1]
    assert par["ci95_if_model_right"] == [None, None]


def test_pump_target_open_loop_within_limits():
    """An open-loop pump command from ``excite --target pump`` replayed by
    ``simulate_command`` on the design model without load: the angle reaches the stroke
    limit it was scaled to and no further, the pressure difference its predicted peak."""
    from ehra.identify import simulate_command

    rig = replace_path(ehra.get_preset("ehra-rig-v1-design"), "load.torque", 0.0)
    e = excite(rig, kind="multisine", target="pump", duration=4.0)
    sim = simulate_command(rig, e.t, e.value, plant="design")
    lim = e.limits
    assert lim["binding"] == "stroke"
    assert np.max(np.abs(sim["theta"])) == pytest.approx(0.5 * 2.0, rel=1e-3)
    assert np.max(np.abs(sim["dp"])) == pytest.approx(lim["peak_pressure_difference_pa"], rel=1e-3)
    assert np.max(np.abs(e.value)) <= 0.6 * 314.0 * (1 + 1e-9)


def test_zero_clip_is_saturation_charge_pressure_is_not(tmp_path, small_record, base):
    rec = small_record
    p = rec.p2.copy()
    p[: rec.n // 2] = 0.0
    with pytest.raises(DataError, match=r"'meas_p2'.*saturated.*minimum 0 Pa"):
        load_record(_write_csv(tmp_path / "zero.csv", rec, meas_p2=p), rig=base)
    p = rec.p2.copy()
    p[: rec.n // 2] = 5e5  # a noise-free low side at the charge pressure
    assert load_record(_write_csv(tmp_path / "charge.csv", rec, meas_p2=p), rig=base).n == rec.n


def test_validation_record(base):
    """A held-out record (another seed and amplitude) replayed with the estimates from
    its fitted initial state: the residuals are the sensor noise, white on dp."""
    true = _true(base, SETS[0])
    fit = _record(true, 11)
    val = _record(true, 12, R.Sine(amplitude=0.2, frequency=2.5, offset=0.01), duration=2.0, name="val")
    res = identify(fit, base, NAMES, plant="design", validate=[val], keep_traces=False)
    (v,) = res.validation
    assert v["record"] == "val"
    assert v["signals"]["theta"]["rms_error"] == pytest.approx(2 * np.pi / 2**17 / np.sqrt(12), rel=0.3)
    assert v["signals"]["dp"]["rms_error"] == pytest.approx(np.sqrt(2) * 25e3, rel=0.1)
    assert v["signals"]["dp"]["white"]


def test_robust_loss_outliers(base):
    """20 pressure spikes of 2 MPa: the linear fit's intervals of the inertia and modulus
    (determined by the pressure) widen about 4x, soft_l1
    (noise from the MAD, IRLS weights in the covariance) stays near the clean fit."""
    true = _true(base, SETS[0])
    rec = _record(true, 3)
    p1 = rec.p1.copy()
    p1[np.random.default_rng(0).choice(rec.n, 20, replace=False)] += 2e6
    dirty = dataclasses.replace(rec, p1=p1)
    clean = identify(rec, base, NAMES, plant="design", keep_traces=False)
    lin = identify(dirty, base, NAMES, plant="design", keep_traces=False)
    rob = identify(dirty, base, NAMES, plant="design", loss="soft_l1", keep_traces=False)
    assert np.all(lin.std[:2] > 3 * clean.std[:2])
    assert np.all(rob.std < 1.5 * clean.std)
    assert np.all(np.abs(rob.estimate - clean.estimate) < 0.5 * clean.std)
    assert np.all((rob.ci95[:, 0] <= np.array(SETS[0])) & (np.array(SETS[0]) <= rob.ci95[:, 1]))


# --------------------------------------------------------------- when not to trust it (issue 24)


def test_unconverged_fit_warns_and_exits_3(tmp_path, base, capsys):
    """A pass stopped at its evaluation cap: every pass's termination reason, evaluations
    and cap in the console, identify.json and report.html; exit 3 unless
    --allow-unconverged."""
    from ehra.cli import main
    from ehra.cli.identify import EXIT_UNCONVERGED

    csv = _write_csv(tmp_path / "rec.csv", _record(_true(base, SETS[0]), 5, duration=1.5))
    argv = ["identify", str(csv), "--preset", "ehra-rig-v1-design", "--set", "rig.sensors.noise=true", "--set",
            "rig.sensors.quantise=true", "--plant", "design", "--params", ",".join(NAMES), "--max-nfev", "2",
            "--no-plots", "--no-progress"]
    assert main(argv + ["--out", str(tmp_path / "a")]) == EXIT_UNCONVERGED == 3
    cap = capsys.readouterr()
    assert "warning: the fit did not converge: pass 1, pass 2 stopped at the cap of 2 evaluations" in cap.err
    assert "convergence: pass 1: STOPPED AT ITS CAP after 2 of 2 evaluations" in cap.out
    assert "intervals withheld" in cap.out and "(withheld)" in cap.out
    data = json.loads((tmp_path / "a" / "identify.json").read_text())
    assert data["converged"] is False and data["intervals_valid"] is False
    assert all(p["ci95"] is None for p in data["parameters"])
    final = [p for p in data["info"]["passes"] if not p["stage"]]
    assert [(p["nfev"], p["max_nfev"], p["status"], p["converged"]) for p in final] == [(2, 2, 0, False)] * 2
    html = (tmp_path / "a" / "report.html").read_text()
    assert "STOPPED AT ITS CAP" in html and "did not converge" in html
    assert main(argv + ["--out", str(tmp_path / "b"), "--allow-unconverged"]) == 0


@pytest.mark.parametrize("opt, value, match", [("--max-nfev", "0", "max_nfev .*expected an integer >= 1"),
                                               ("--f-scale", "-1", "f_scale .*expected a finite number > 0"),
                                               ("--holdout", "1.5", "holdout")])
def test_options_checked_before_work(tmp_path, small_record, capsys, opt, value, match):
    from ehra.cli import main

    csv = _write_csv(tmp_path / "rec.csv", small_record)
    rc = main(["identify", str(csv), "--params", "actuator.inertia", "--out", str(tmp_path / "o"), opt, value])
    assert rc == 2
    import re

    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


def test_missing_load_column_is_an_error(base, small_record):
    rec = dataclasses.replace(small_record, load_torque=None)
    with pytest.raises(DataError, match=r"no load torque column.*--load-torque VALUE.*--assume-rig-load"):
        identify(rec, base, ["actuator.inertia"], plant="design")
    # said out loud: the rig's 40 N m (the record's true load) or a value
    res = identify(rec, base, NAMES, plant="design", assume_rig_load=True, keep_traces=False)
    assert any("40 N m" in a and "--assume-rig-load" in a for a in res.info["assumptions"])
    assert np.all(np.abs(res.estimate / np.array(SETS[0]) - 1) < 0.05)
    with pytest.raises(ConfigError, match="one source of the load"):
        identify(small_record, base, ["actuator.inertia"], plant="design", load_torque=40.0)


def test_rpm_without_unit_caught_by_the_record(tmp_path, small_record, base):
    """An input column in rpm declared without unit, under the 1.5 x w_max limit: the
    flow it implies is 9.55 x what the angle shows."""
    rec = small_record
    rpm = rec.u * 60 / (2 * np.pi)
    assert np.max(np.abs(rpm)) < 1.5 * float(base.drive.speed_limit)
    with pytest.raises(DataError, match=r"'pump_speed'.*implies a pump flow 9.* x what the angle shows.*input=COLUMN:rpm"):
        load_record(_write_csv(tmp_path / "rpm.csv", rec, pump_speed=rpm), rig=base)


def test_diverging_fit_is_a_clear_error(base, small_record, monkeypatch):
    """A replay that is not finite (an explicit integrator far beyond its stability limit:
    inertia 1e-7 kg m^2) and a failing SVD: FitError naming the signal and the parameters."""
    from ehra.identify import FitError

    tiny = replace_path(base, "actuator.inertia", 1e-7)
    with pytest.raises(FitError, match=r"not finite .*signal (theta|dp).*actuator.inertia = 1e-07"):
        identify(small_record, tiny, ["actuator.inertia"], plant="design")

    def bad_svd(*a, **k):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(np.linalg, "svd", bad_svd)
    with pytest.raises(FitError, match=r"covariance .*SVD did not converge.*actuator.inertia"):
        identify(small_record, base, ["actuator.inertia"], plant="design", keep_traces=False)


def test_mismatched_structure_reported_as_inadequate(base):
    """The record's rig differs in parameters that are not fitted (bulk modulus and
    leakage): the fit of the inertia alone leaves a structured residual; the verdict says
    the model does not explain the data, names the signal, withholds the intervals and
    suggests parameters to free. The same record with every differing parameter freed
    passes (white enough, noise = the sensors')."""
    rec = _record(_true(base, SETS[0]), 2)
    bad = identify(rec, base, ["actuator.inertia"], plant="design", keep_traces=False)
    a = bad.adequacy
    assert not bad.intervals_valid and not a["model_explains_data"]
    assert "the model does not explain the data" in a["verdict"] and "withheld" in a["verdict"]
    assert {s["signal"] for s in a["structured"]} & {"theta", "dp"}
    assert any("noise re-estimated" in p for p in a["problems"])
    assert "actuator.internal_leakage" in a["verdict"]
    assert "(withheld)" in bad.table()
    good = identify(rec, base, NAMES, plant="design", keep_traces=False)
    assert good.intervals_valid, good.adequacy
    assert "intervals valid" in good.adequacy["verdict"]


@pytest.mark.slow
def test_readme_identification_sequence(tmp_path, monkeypatch):
    """README's Identification commands as written (excite -> run -> identify; the tune
    line is left out), in a fresh folder: the identify run converges and the three true
    values (the run's --set values) lie inside the 95 % intervals, presented as valid."""
    import re
    import shlex
    from pathlib import Path

    from ehra.cli import main

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text[text.index("## Identification\n"):].split("\n## ", 1)[0]
    lines = [shlex.split(line.strip().removeprefix(".venv/bin/").split(" #")[0])[1:]
             for line in section.splitlines() if line.startswith("    .venv/bin/ehra ")]
    assert [a[0] for a in lines] == ["excite", "run", "identify", "tune"]
    truth = dict(re.findall(r"rig\.([a-z_.]+)=([0-9.e-]+)", " ".join(lines[1])))
    assert set(truth) == {"actuator.inertia", "actuator.internal_leakage", "fluid.air_fraction"}
    monkeypatch.chdir(tmp_path)
    for argv in lines[:3]:
        # the run logs the excitation through run.toml's rule-based PID, which does not
        # track it closely: poor_tracking, exit 8 (its log is what identification needs)
        ok = (0, 8) if argv[0] == "run" else (0,)
        assert main(argv + (["--no-progress", "--no-plots"] if argv[0] == "identify" else [])) in ok, argv
    data = json.loads((tmp_path / "out/id/identify.json").read_text())
    assert data["converged"] and data["intervals_valid"], data["verdict"]
    for p in data["parameters"]:
        lo, hi = p["ci95"]
        assert lo <= float(truth[p["name"]]) <= hi, p


def test_estimate_at_a_bound_is_reported(base):
    """A bound below the true inertia (0.12): the estimate ends on it, is reported as such
    and the intervals are withheld."""
    rec = _record(_true(base, SETS[0]), 4, duration=2.0)
    res = identify(rec, base, NAMES, plant="design", bounds={"actuator.inertia": (0.05, 0.105)}, keep_traces=False)
    assert res.info["at_bound"] == ["actuator.inertia"]
    assert res.estimate[0] == pytest.approx(0.105, rel=1e-5)
    assert not res.intervals_valid
    assert any("actuator.inertia sits at a bound" in p for p in res.adequacy["problems"])
    assert "AT A BOUND" in res.table()
