"""Wall time of ``ehra.identify``: five parameters from 60 s of 1-kHz data.

    python benchmarks/identify.py [--plant design|hifi] [--duration 60] [--segment 10]
    python benchmarks/identify.py --coverage 15      # the recovery and coverage table

The record: the multisine of ``ehra excite`` (0.2-10 Hz) played by the PID controller
on a perturbed ``ehra-rig-v1-design`` rig with sensor noise and quantisation on (the
design plant; ``--plant hifi``: ``ehra-rig-v1`` with every effect on). Fitted: inertia,
design bulk modulus, cross-vane leakage, viscous friction, load torque (the last one
linear-scaled), from the preset values. Prints the wall time of the first call
(compilation included), of a second call on a fresh noise seed (compiled), the
estimates against the truth and the machine load.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plant", choices=["design", "hifi"], default="design")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--segment", type=float, default=None, help="multiple-shooting segment [s] (default: one)")
    ap.add_argument("--coverage", type=int, default=0,
                    help="instead: coverage of the 95 %% intervals over this many noise seeds x 2 parameter sets "
                    "(design plant, 3 s records, the set-up of tests/test_identify.py)")
    args = ap.parse_args()
    if args.coverage:
        return coverage(args.coverage)

    import ehra
    from ehra import references as R
    from ehra.identify import Record, identify
    from ehra.identify.excite import excite
    from ehra.params import replace_path
    from ehra.sim import simulate

    preset = "ehra-rig-v1-design" if args.plant == "design" else "ehra-rig-v1"
    base = ehra.get_preset(preset)
    base = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, noise=True, quantise=True))
    names = ["actuator.inertia", "fluid.bulk_modulus_design", "actuator.internal_leakage", "friction.viscous",
             "load.torque"]
    if args.plant == "hifi":
        names[1] = "fluid.air_fraction"
    truth = {"actuator.inertia": 0.115, "fluid.bulk_modulus_design": 0.8e9, "fluid.air_fraction": 0.008,
             "actuator.internal_leakage": 2.6e-13, "friction.viscous": 0.6, "load.torque": 35.0}
    true = base
    for n in names:
        true = replace_path(true, n, truth[n])
    exc = excite(base, kind="multisine", duration=args.duration)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "ex.csv")
        np.savetxt(path, np.c_[exc.t, exc.value], delimiter=",", header="time,reference", comments="")
        ref = R.load_csv(path, smoothing=1e-12, cache=False)
    times = []
    for seed in (0, 1):
        s = simulate(true, "pid", ref, "none", plant=args.plant, duration=args.duration, seed=seed).signals
        rec = Record(f"seed{seed}", s["t"], s["u"], s["meas_theta"], s["meas_p1"], s["meas_p2"])
        t0 = time.perf_counter()
        res = identify(rec, base, names, plant=args.plant, segment_duration=args.segment, keep_traces=False)
        times.append(time.perf_counter() - t0)
    print(res.table())
    print("truth: " + ", ".join(f"{n} {truth[n]:.4g}" for n in names))
    inside = [lo <= truth[n] <= hi for n, (lo, hi) in zip(names, res.ci95)]
    print(f"true value inside the 95 % interval: {sum(inside)}/{len(inside)}")
    print(f"identify, {len(names)} parameters, {args.duration:g} s at 1 kHz ({rec.n} samples), plant {args.plant}, "
          f"segments {res.info['segments'][0]}: first call {times[0]:.2f} s (compile included), "
          f"second call {times[1]:.2f} s; {res.info['nfev']} evaluations")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")


def coverage(n_seeds: int):
    """True vs estimate vs 95 % interval over ``n_seeds`` seeds for two perturbed rigs."""
    import ehra
    import pandas as pd
    from ehra import references as R
    from ehra.identify import Record, identify
    from ehra.params import replace_path
    from ehra.sim import simulate

    base = ehra.get_preset("ehra-rig-v1-design")
    base = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, noise=True, quantise=True))
    names = ["actuator.inertia", "fluid.bulk_modulus_design", "actuator.internal_leakage"]
    sets = [(0.12, 0.8e9, 3e-13), (0.09, 1.0e9, 1.5e-13)]
    rows = []
    t0 = time.perf_counter()
    for si, vals in enumerate(sets):
        true = base
        for n, v in zip(names, vals):
            true = replace_path(true, n, v)
        for seed in range(n_seeds):
            offset = float(np.random.default_rng(seed).uniform(0.0, 0.02))
            s = simulate(true, "pid", R.Sine(amplitude=0.3, frequency=1.5, offset=offset), "none", plant="design",
                         duration=3.0, seed=seed).signals
            rec = Record("syn", s["t"], s["u"], s["meas_theta"], s["meas_p1"], s["meas_p2"], load_torque=s["load_torque"])
            res = identify(rec, base, names, plant="design", keep_traces=False)
            for i, n in enumerate(names):
                rows.append(dict(set=si, seed=seed, name=n, true=vals[i], est=res.estimate[i], lo=res.ci95[i, 0],
                                 hi=res.ci95[i, 1], sd=res.std[i], valid=res.intervals_valid,
                                 converged=res.converged))
    df = pd.DataFrame(rows)
    df["inside"] = (df.lo <= df.true) & (df.true <= df.hi)
    df["z2"] = ((df.est - df.true) / df.sd) ** 2
    tab = df.groupby(["set", "name"], sort=False).agg(
        true=("true", "first"), estimate_mean=("est", "mean"), estimate_sd=("est", "std"), reported_sd=("sd", "mean"),
        ci_lo_mean=("lo", "mean"), ci_hi_mean=("hi", "mean"), coverage=("inside", "mean"), mean_z2=("z2", "mean"))
    print(tab.to_string(float_format=lambda v: f"{v:.6g}"))
    fits = df.groupby(["set", "seed"]).first()
    print(f"fits converged {int(fits.converged.sum())}/{len(fits)}, intervals valid by the verdict "
          f"{int(fits.valid.sum())}/{len(fits)}")
    print(f"coverage {df.inside.mean():.3f} ({int(df.inside.sum())}/{len(df)}), mean z^2 {df.z2.mean():.3f}, "
          f"{time.perf_counter() - t0:.1f} s; load {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    from ehra import configure_xla_cpu

    configure_xla_cpu()  # as the `ehra` command runs (docs/performance.md, item 1)
    main()
