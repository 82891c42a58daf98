"""``ehra reproduce``: the paper's study (:func:`ehra.studies.reproduce.reproduce`).

The arguments and the driver of the command; the study and its run are
:mod:`ehra.studies.reproduce`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from ..studies.reproduce import default_cache_dir, reproduce
from ..studies.study import load_study

__all__ = ["configure", "main"]


def configure(p: argparse.ArgumentParser) -> None:
    """Options of ``ehra reproduce``."""
    p.add_argument("--out", default="out/reproduce", help="output folder (default: out/reproduce)")
    p.add_argument(
        "--study", default="ehra-paper-v1", metavar="PATH_OR_ID",
        help="study TOML file or packaged study id (default: ehra-paper-v1)",
    )
    p.add_argument("--seed", type=int, default=None, help="master seed (default: the study's)")
    p.add_argument("--duration", type=float, default=None, help="override the run duration [s] (e.g. 5 for a quick look)")
    p.add_argument(
        "--jobs", type=int, default=None,
        help="worker processes for independent runs (default: number of CPUs, at most 4; 1 = in-process)",
    )
    p.add_argument("--save-signals", action="store_true", help="also write every run's signals (npz, full rate)")
    p.add_argument(
        "--gains", default="tuned", metavar="tuned|DIR|none",
        help="gain sets of the equal-budget table beside the defaults one (table1_tuned.*): 'tuned' = the shipped "
             "tuned gains of the study's rig (default), DIR = a folder of <controller>.toml gains files, 'none' = "
             "defaults table only",
    )
    p.add_argument(
        "--seeds", type=int, default=1,
        help="also run every (case, controller, gain set) over N seeds: bootstrap CIs and paired win rates in "
             "stats.md (default 1: off; N = 10 adds 480 runs of 100 s: 19 min on 2 shared cores at load 5-6)",
    )
    p.add_argument("--cache-dir", default=None, help="JAX compilation cache (default: $EHRA_CACHE_DIR or ~/.cache/ehra/jax)")
    p.add_argument("--no-cache", action="store_true", help="do not use the persistent compilation cache (cold run)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def main(args) -> int:
    """Entry point of ``ehra reproduce``."""
    study = load_study(args.study)
    changes: dict[str, Any] = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.duration is not None:
        changes["duration"] = args.duration
    if changes:
        study = study.replace(**changes)
    jobs = args.jobs if args.jobs is not None else max(1, min(os.cpu_count() or 1, 4))
    cache = False if args.no_cache else (args.cache_dir or default_cache_dir())
    t0 = time.perf_counter()
    summary = reproduce(study, args.out, jobs=jobs, progress=not args.quiet, save_signals=args.save_signals, cache_dir=cache,
                        gains=None if args.gains == "none" else args.gains, seeds=args.seeds)
    if not args.quiet:
        print((Path(args.out) / "table1.md").read_text())
        if summary["tuned"] is not None:
            print((Path(args.out) / "table1_tuned.md").read_text())
        for n in summary["notes"]:
            print("-", n)
        c = summary["claims"]
        print(f"claim 1 ({c['claim_1']['text']}): met strictly = {c['claim_1']['met_strict']}, "
              f"excluding load steps = {c['claim_1']['met_excluding_load_steps']}")
        print(f"claim 2 ({c['claim_2']['text']}): met = {c['claim_2']['met']}")
        for n in c["notes"]:
            print("note:", n)
        print(f"wrote {len(summary['files'])} files to {args.out} in {time.perf_counter() - t0:.1f} s "
              f"(open {Path(args.out) / 'report.html'})")
    if summary["provenance"]["failed_runs"]:
        print("ehra reproduce: some runs failed: " + "; ".join(summary["provenance"]["failed_runs"]), file=sys.stderr)
        return 1
    return 0
