"""Accuracy and cost of the plant integrator settings (docs/performance.md, issue 26 item 3).

    python benchmarks/integrator_accuracy.py                       # the table
    python benchmarks/integrator_accuracy.py --duration 20 --configs rk4:10,rk4:4

For every (method, substeps) of ``--configs`` it runs the reproduction study's protocol
(``ehra-paper-v1``: the four references, the paper's disturbance, sensor noise, the rig's
seeds) for every controller with default gains on the high-fidelity plant, each
controller's four cases as one batch, with ``rig.control.method`` and
``rig.control.substeps`` set, and compares with the first configuration (the default,
RK4 x 10, itself within 1.2e-10 rad of a Radau reference at rtol 1e-10:
``tests/test_accuracy.py``, docs/model.md):

* the largest angle difference over every run [rad] and the largest chamber-pressure
  difference [Pa];
* the largest relative change of any run's RMSE and of its nARE;
* whether any run's verdict changed;
* (``--ideal-sensors``: with the encoder's quantisation and the sensor noise off, so
  that an angle difference below the 4.8e-5-rad quantum is not hidden by it);
* the warm wall time of one batch of ``--batch`` IBSOC scenarios of ``--timing-duration`` s
  (compilation excluded; the configurations interleaved, the fastest of ``--repeats``
  rounds each), as a ratio of the first configuration's.

Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

import ehra

ehra.configure_xla_cpu()

from ehra.params import replace_path  # noqa: E402
from ehra.sim import simulate_batch  # noqa: E402
from ehra.studies import load_study  # noqa: E402


def _rig(study, method, substeps, ideal_sensors=False):
    rig = replace_path(study.rig(), "control.method", method)
    if ideal_sensors:  # no quantisation, no noise: differences are the integrator's alone
        rig = replace_path(replace_path(rig, "sensors.quantise", False), "sensors.noise", False)
    return replace_path(rig, "control.substeps", substeps)


def _runs(study, rig, controller):
    cases = list(study.case_names)
    res = simulate_batch(
        rig, controller, [study.case(c).reference() for c in cases], study.disturbance_obj(),
        seeds=[study.case_seeds()[c] for c in cases], plant=study.plant, duration=float(study.duration),
        signals=("theta", "p1", "p2"), segment_steps=0,
    )
    return res


def _timing(study, rig, n, duration):
    cases = ["sinusoidal"] * n
    kw = dict(seeds=list(range(n)), plant="hifi", duration=duration, signals=(), segment_steps=0)
    ref = [study.case(c).reference() for c in cases]
    t0 = time.perf_counter()
    simulate_batch(rig, "ibsoc", ref, study.disturbance_obj(), **kw)
    return time.perf_counter() - t0


def montecarlo(n: int, substeps: int, controllers=("ibsoc",)) -> None:
    """The rig-tolerance Monte Carlo (``n`` draws, 20 s) at the rig's 10 substeps and at
    ``substeps``: per scenario, the verdict and the RMSE compared."""
    import shutil
    import tempfile
    from pathlib import Path

    import pandas as pd

    from ehra.studies.sweep import load_study as load_sweep
    from ehra.studies.sweep import parse_study, run_study

    base = load_sweep("rig-tolerance", check_controllers=True)
    dfs = {}
    for sub in (10, substeps):
        cfg = {**base.config, "controllers": list(controllers), "n": n, "chunk_size": 32, "name": f"acc-{sub}",
               "base": {**base.config["base"], "rig": {"control": {"substeps": sub}}}}
        out = Path(tempfile.mkdtemp(prefix="ehra-acc-"))
        try:
            dfs[sub] = run_study(parse_study(cfg, f"acc-{sub}"), out, jobs=1, progress=False, log=lambda m: None)
        finally:
            shutil.rmtree(out, ignore_errors=True)
    a, b = (dfs[k].sort_values(["controller", "scenario"]).reset_index(drop=True) for k in (10, substeps))
    both = (a.status == "ok") & (b.status == "ok")
    rel = (b.rmse_rad[both] / a.rmse_rad[both] - 1).abs()
    changed = a.status != b.status
    print(f"rig-tolerance Monte Carlo, {n} draws x {', '.join(controllers)}, 20 s: RK4 x 10 vs RK4 x {substeps}: "
          f"verdicts changed {int(changed.sum())} of {len(a)} "
          f"({pd.crosstab(a.status[changed], b.status[changed]).to_dict() if changed.any() else 'none'}); "
          f"not ok {int((a.status != 'ok').sum())} -> {int((b.status != 'ok').sum())}; "
          f"RMSE of the runs ok in both: max relative change {rel.max():.2e}, median {rel.median():.2e}")


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--configs", default="rk4:10,rk4:5,rk4:4,rk4:3,rk4:2,rk2:10,rk2:5")
    p.add_argument("--duration", type=float, default=100.0, help="study run length [s] (default the protocol's 100)")
    p.add_argument("--controllers", default="pid,fpid,fsmc,ibsc,ibsoc,pidff")
    p.add_argument("--batch", type=int, default=64, help="IBSOC scenarios of the timing batch")
    p.add_argument("--timing-duration", type=float, default=5.0)
    p.add_argument("--repeats", type=int, default=3, help="timing rounds (the fastest counts)")
    p.add_argument("--ideal-sensors", action="store_true",
                   help="no encoder quantisation and no sensor noise (a quantum of 4.8e-5 rad hides smaller differences)")
    p.add_argument("--montecarlo", type=int, default=0, metavar="N",
                   help="instead: the rig-tolerance Monte Carlo with N draws at 10 substeps and at --mc-substeps")
    p.add_argument("--mc-substeps", type=int, default=5)
    a = p.parse_args(argv)
    warnings.simplefilter("ignore")  # short runs of the 100-s protocol's disturbance
    if a.montecarlo:
        montecarlo(a.montecarlo, a.mc_substeps)
        return
    study = load_study("ehra-paper-v1").replace(duration=a.duration)
    configs = [(c.split(":")[0], int(c.split(":")[1])) for c in a.configs.split(",")]
    ctrls = a.controllers.split(",")
    base = None
    rows = []
    for method, sub in configs:
        rig = _rig(study, method, sub, a.ideal_sensors)
        runs = {}
        for c in ctrls:
            try:
                res = _runs(study, rig, c)
                runs[c] = (np.asarray(res.signals["theta"]), np.maximum(np.asarray(res.signals["p1"]),
                                                                         np.asarray(res.signals["p2"])),
                           np.asarray(res.metrics["rmse_rad"]), np.asarray(res.metrics["nare_pct"]),
                           np.asarray(res.status, dtype=object).astype(str))
            except Exception as exc:  # noqa: BLE001 - an unstable integrator setting is a row too
                runs[c] = exc
        if base is None:
            base = (runs, None)
        row = {"config": f"{method.upper()} x {sub}", "rig": rig}
        d_th, d_p, d_rmse, d_nare, changed, failed = 0.0, 0.0, 0.0, 0.0, [], []
        for c in ctrls:
            if isinstance(runs[c], Exception):
                failed.append(c)
                continue
            th, pr, rm, na, st = runs[c]
            th0, pr0, rm0, na0, st0 = base[0][c]
            fin = np.isfinite(th).all() and np.isfinite(pr).all()
            if not fin:
                failed.append(c)
                continue
            d_th = max(d_th, float(np.max(np.abs(th - th0))))
            d_p = max(d_p, float(np.max(np.abs(pr - pr0))))
            d_rmse = max(d_rmse, float(np.max(np.abs(rm / rm0 - 1))))
            d_nare = max(d_nare, float(np.max(np.abs(na / na0 - 1))))
            changed += [f"{c}/{case}: {s0} -> {s}" for case, s0, s in zip(study.case_names, st0, st) if s0 != s]
        row.update(d_theta=d_th, d_p=d_p, d_rmse=d_rmse, d_nare=d_nare, changed="; ".join(changed) or "none",
                   failed=", ".join(failed) or "none")
        rows.append(row)
        print({k: v for k, v in row.items() if k != "rig"}, flush=True)
    # timing: the configurations interleaved, the fastest of --repeats rounds each (the
    # machine is shared: a ratio within one round, not across the accuracy runs above)
    walls = {r["config"]: [] for r in rows}
    for r in rows:
        _timing(study, r["rig"], a.batch, a.timing_duration)  # compile every program first
    for _ in range(a.repeats):
        for r in rows:
            walls[r["config"]].append(_timing(study, r["rig"], a.batch, a.timing_duration))
    for r in rows:
        r["wall"] = min(walls[r["config"]]) / min(walls[rows[0]["config"]])
    print(f"\nehra-paper-v1 protocol, {a.duration:g} s, controllers {', '.join(ctrls)} (default gains), hifi plant, "
          f"{'ideal sensors' if a.ideal_sensors else 'the rig sensors (quantised, noisy)'};"
          f" timing: {a.batch} IBSOC x {a.timing_duration:g} s, warm\n")
    print("| integrator | max angle diff [rad] | max pressure diff [Pa] | max RMSE change | max nARE change | "
          "verdicts changed | non-finite | batch wall (ratio) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['d_theta']:.2e} | {r['d_p']:.2e} | {r['d_rmse']:.2e} | {r['d_nare']:.2e} | "
              f"{r['changed']} | {r['failed']} | {r['wall']:.2f} |")


if __name__ == "__main__":
    main()
