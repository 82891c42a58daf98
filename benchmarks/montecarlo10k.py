"""Speed-suite figure ``montecarlo10k_s``: wall time of 10,000 Monte Carlo scenarios of
20 s with IBSOC on the high-fidelity plant (the rig-tolerance distributions).

Usage::

    python benchmarks/montecarlo10k.py                    # the full 10,000 scenarios
    python benchmarks/montecarlo10k.py --n 1000 --jobs 2  # measure 1000, extrapolate
    python benchmarks/montecarlo10k.py --json out.json

It runs :func:`ehra.studies.sweep.run_study` exactly as ``ehra montecarlo`` does
(chunks of ``--chunk-size`` scenarios, ``--jobs`` worker processes, one Parquet file
per chunk) in a fresh temporary directory. With ``--n`` below 10,000 the figure is
extrapolated, and reported as such: with ``--jobs 1`` the chunks run one after the other,
so the first chunk of each compiled program gives the set-up (start-up + compilation) and
the others the steady time per scenario (from the chunk files' modification times); with
more jobs, the time until every worker has finished its first chunk plus the remaining
scenarios at the steady rate after it. ``linear_upper_s`` is the plain
``t_n * 10000 / n``. The CPU seconds of the run (this process and its workers) are
reported too, with ``idle_estimate_10k_s = cpu_s / n * 10000 / jobs``: on a machine
shared with other work the wall time overstates what an idle machine needs. That
estimate scales each worker's start-up and compilations with the scenarios too, so a
CPU-time model is given beside it (``idle_model_10k_s``): one chunk of each program run
twice in this process after the study (the first compiles or loads from the persistent
cache, the second gives the steady CPU seconds per scenario), the import of ehra timed in
a child process, ``idle_model_10k_s = start-up + compilations + 10000 x steady / jobs``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

import ehra

ehra.configure_xla_cpu()  # as the `ehra` command runs (docs/performance.md, item 1)

from ehra.studies.sweep import load_study, parse_study, run_study  # noqa: E402

TARGET = 10_000


def _study(n: int, chunk: int, duration: float, substeps: int | None = None):
    base = load_study("rig-tolerance", check_controllers=True)
    cfg = {**base.config, "controllers": ["ibsoc"], "chunk_size": chunk, "name": "montecarlo10k",
           "base": {**base.config["base"], "duration": duration}}
    if substeps is not None:  # the cheaper integrator setting of docs/performance.md (rig.control.substeps)
        cfg["base"]["rig"] = {**cfg["base"].get("rig", {}), "control": {"substeps": substeps}}
    cfg["n"] = n
    return parse_study(cfg, "montecarlo10k")


def _timed_run(study, jobs):
    """Run ``study`` in a fresh directory; wall time, rows, failures, chunk finish times
    (s after the start, from the files' modification times) and the CPU seconds used by
    this process and its (joined) worker processes."""
    out = Path(tempfile.mkdtemp(prefix="ehra-mc10k-"))
    ru0 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    t0_wall = time.time()
    t0 = time.perf_counter()
    try:
        df = run_study(study, out, jobs=jobs, progress=True, log=lambda m: None)
        elapsed = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = sum((b.ru_utime + b.ru_stime) - (a.ru_utime + a.ru_stime) for a, b in zip(ru0, ru1))
        files = sorted((out / "results").glob("chunk-*.parquet"), key=lambda f: f.stat().st_mtime)
        import pandas as pd

        finish = [(f.stat().st_mtime - t0_wall, len(pd.read_parquet(f, columns=["scenario"])), f.name)
                  for f in files]
    finally:
        shutil.rmtree(out, ignore_errors=True)
    n_failed = int((df["status"] != "ok").sum())
    return elapsed, len(df), n_failed, finish, cpu


def _cpu_model(study, jobs: int) -> dict:
    """CPU-time model of the 10,000-scenario run: per worker, its start-up (the import of
    ehra, measured in a child process) and one compilation per program (the first chunk of
    each program run here minus its steady time), then every scenario at the steady CPU cost
    of a warm chunk; ``idle_model_10k_s = setup + 10000 x steady / jobs``."""
    import subprocess
    import sys

    from ehra.studies.sweep import plan_chunks, run_chunk, scenario_table

    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import ehra, ehra.sim, ehra.studies.sweep"], check=True)
    startup = time.perf_counter() - t0
    chunks = plan_chunks(study, scenario_table(study))
    programs: dict = {}
    for ch in chunks:  # the first two chunks of each program (delay group)
        programs.setdefault((ch.controller, ch.delay_steps), []).append(ch)
    compile_cpu, steady = 0.0, []
    for chs in programs.values():
        c0 = time.process_time()
        run_chunk(study, chs[0])
        first = time.process_time() - c0
        if len(chs) < 2:
            continue
        c0 = time.process_time()
        run_chunk(study, chs[1])
        second = time.process_time() - c0
        steady.append(second / len(chs[1].rows))
        compile_cpu += max(first - second * len(chs[0].rows) / len(chs[1].rows), 0.0)
    if not steady:
        return {}
    per = sum(steady) / len(steady)
    setup = startup + compile_cpu
    return {
        "steady_cpu_s_per_scenario": round(per, 4),
        "setup_cpu_s_per_worker": round(setup, 1),
        "idle_model_10k_s": round(setup + TARGET * per / max(1, min(jobs, os.cpu_count() or 1)), 1),
        "idle_model_how": (f"per worker: start-up {startup:.1f} s + {len(programs)} compilations {compile_cpu:.1f} CPU s; "
                           f"then {per:.4f} CPU s per scenario (a warm chunk of {len(chunks[1].rows)}) x {TARGET} / {jobs} jobs"),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=TARGET, help="scenarios to measure (default 10000)")
    p.add_argument("--jobs", type=int, default=os.cpu_count(), help="worker processes")
    # 32: see the chunk_size default of ehra.studies.sweep (measured CPU s per scenario
    # rises with the chunk from ~16 on: 0.0098 at 16, 0.0106 at 50, 0.0166 at 256)
    p.add_argument("--chunk-size", type=int, default=32)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--substeps", type=int, default=None,
                   help="RK4 substeps per control period (default the rig's 10; docs/performance.md)")
    p.add_argument("--model-only", action="store_true",
                   help="only the CPU-time model (no timed study): steady CPU s per scenario and the idle estimate")
    args = p.parse_args(argv)
    if args.model_only:
        study = _study(max(args.n, 8 * args.chunk_size), args.chunk_size, args.duration, args.substeps)
        print(json.dumps({"substeps": args.substeps or 10, **_cpu_model(study, args.jobs)}, indent=2))
        return 0

    chunk = min(args.chunk_size, args.n)
    load0 = os.getloadavg()
    t_n, rows, failed, finish, cpu = _timed_run(_study(args.n, chunk, args.duration, args.substeps), args.jobs)
    load1 = os.getloadavg()
    res = {"measured_n": args.n, "measured_s": round(t_n, 2), "cpu_s": round(cpu, 1)}
    if args.n >= TARGET:
        res["montecarlo10k_s"] = round(t_n * TARGET / args.n, 1)
        res["how"] = "measured"
    else:
        # steady state: after the first chunk of every worker (start-up + compilation)
        k = min(args.jobs, len(finish) - 1)
        t_k = finish[k - 1][0] if k >= 1 else 0.0
        done_k = sum(r for _, r, _ in finish[:k])
        rate = (sum(r for _, r, _ in finish[k:])) / max(finish[-1][0] - t_k, 1e-9) if len(finish) > k else None
        res["linear_upper_s"] = round(t_n * TARGET / args.n, 1)
        if rate:
            res["montecarlo10k_s"] = round(t_k + (TARGET - done_k) / rate, 1)
        else:
            res["montecarlo10k_s"] = res["linear_upper_s"]
        res["how"] = (
            f"extrapolated from a measured {args.n}-scenario run: time to the first chunk of each worker "
            f"({t_k:.1f} s, start-up and compilation) + the rest at the steady rate "
            f"({(rate or 0) * 1.0:.2f} scenarios/s); linear_upper_s = measured x 10000/n"
        )
    if args.jobs == 1 and len(finish) > 1:
        # sequential chunks: chunk i took finish[i] - finish[i-1]; the first chunk of each
        # program (delay group) includes its compilation, the others are steady state
        steady, slots, overhead = 0.0, 0, finish[0][0]
        prev = 0.0
        for (t, r, name) in finish:
            dur, prev = t - prev, t
            if name.endswith("-00000.parquet"):
                continue
            steady += dur
            slots += chunk
        if slots:
            per_slot = steady / slots
            first = [(t - p_, name) for (t, _, name), p_ in zip(finish, [0.0] + [f[0] for f in finish[:-1]])
                     if name.endswith("-00000.parquet")]
            setup = sum(d for d, _ in first) - per_slot * chunk * len(first)
            res["steady_s_per_scenario"] = round(per_slot, 4)
            res["setup_s"] = round(setup, 1)
            res["montecarlo10k_s"] = round(setup + per_slot * TARGET, 1)
            res["how"] = (f"extrapolated from a measured {args.n}-scenario run in one process (jobs=1): "
                          f"setup (start-up + {len(first)} compilations) {setup:.1f} s + {per_slot:.4f} s per "
                          f"scenario in steady state x 10000; linear_upper_s = measured x 10000/n")
    # on a machine shared with other work, the CPU time is the better figure: what the
    # same run needs on an otherwise idle machine with `jobs` free cores
    res["cpu_s_per_scenario"] = round(cpu / args.n, 4)
    res["idle_estimate_10k_s"] = round(cpu / args.n * TARGET / max(1, min(args.jobs, os.cpu_count() or 1)), 1)
    # ... but it scales each worker's start-up and compilations with the scenarios. The
    # model below separates them: one chunk of each program run twice in this process
    # (CPU seconds: the first compiles, the second is the steady cost per scenario)
    res.update(_cpu_model(_study(args.n, chunk, args.duration, args.substeps), args.jobs))
    res.update({
        "failed_runs": failed,
        "rows": rows,
        "jobs": args.jobs,
        "chunk_size": chunk,
        "duration_s": args.duration,
        "controller": "ibsoc",
        "plant": "hifi",
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
        "load_average_before_after": [round(load0[0], 2), round(load1[0], 2)],
        "chunk_finish_s": {name: round(t, 1) for t, _, name in finish},
        "ehra_version": ehra.__version__,
    })
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
