"""Speed-suite figure ``montecarlo10k_s``: wall time of 10,000 Monte Carlo scenarios of
20 s with IBSOC on the high-fidelity plant (the rig-tolerance distributions).

Usage::

    python benchmarks/montecarlo10k.py                    # the full 10,000 scenarios
    python benchmarks/montecarlo10k.py --n 1000 --jobs 2  # measure 1000, extrapolate
    python benchmarks/montecarlo10k.py --json out.json

It runs :func:`ehra.studies.sweep.run_study` exactly as ``ehra montecarlo`` does
(chunks of ``--chunk-size`` scenarios, ``--jobs`` worker processes, one Parquet file
per chunk) in a fresh temporary directory. With ``--n`` below 10,000 the figure is
extrapolated, and reported as such: ``montecarlo10k_s = t_setup + (t_n - t_setup) *
10000 / n``, where ``t_setup`` is the wall time of a one-chunk run of the same shape
(start-up and compilation, measured first, in the same way) and ``t_n`` the wall time of
the ``n``-scenario run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import ehra
from ehra.studies.sweep import load_study, parse_study, run_study

TARGET = 10_000


def _study(n: int, chunk: int, duration: float):
    base = load_study("rig-tolerance", check_controllers=True)
    cfg = {**base.config, "controllers": ["ibsoc"], "chunk_size": chunk, "duration": duration,
           "name": "montecarlo10k"}
    cfg["n"] = n
    return parse_study(cfg, "montecarlo10k")


def _timed_run(study, jobs):
    out = Path(tempfile.mkdtemp(prefix="ehra-mc10k-"))
    t0 = time.perf_counter()
    try:
        df = run_study(study, out, jobs=jobs, progress=True, log=lambda m: None)
    finally:
        elapsed = time.perf_counter() - t0
    n_failed = int((df["status"] != "ok").sum())
    shutil.rmtree(out, ignore_errors=True)
    return elapsed, len(df), n_failed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=TARGET, help="scenarios to measure (default 10000)")
    p.add_argument("--jobs", type=int, default=os.cpu_count(), help="worker processes")
    p.add_argument("--chunk-size", type=int, default=250)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)

    chunk = min(args.chunk_size, args.n)
    setup_s = None
    if args.n < TARGET:
        # a run of one chunk per worker: start-up + compilation (+ one chunk of work)
        setup_s, _, _ = _timed_run(_study(chunk * max(1, args.jobs), chunk, args.duration), args.jobs)
    t_n, rows, failed = _timed_run(_study(args.n, chunk, args.duration), args.jobs)
    if args.n >= TARGET:
        figure, how = t_n * TARGET / args.n, "measured"
    else:
        # setup run = start-up + compile + one chunk per worker; the n-run = same + the rest
        per_scen = (t_n - setup_s) / max(args.n - chunk * max(1, args.jobs), 1)
        figure = setup_s + per_scen * (TARGET - chunk * max(1, args.jobs))
        how = f"extrapolated from a measured {args.n}-scenario run ({t_n:.1f} s) and a one-chunk-per-worker run ({setup_s:.1f} s)"
    res = {
        "montecarlo10k_s": round(figure, 1),
        "how": how,
        "measured_n": args.n,
        "measured_s": round(t_n, 2),
        "setup_s": None if setup_s is None else round(setup_s, 2),
        "failed_runs": failed,
        "rows": rows,
        "jobs": args.jobs,
        "chunk_size": chunk,
        "duration_s": args.duration,
        "controller": "ibsoc",
        "plant": "hifi",
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} CPUs",
        "ehra_version": ehra.__version__,
    }
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
