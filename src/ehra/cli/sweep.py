"""``ehra sweep STUDY.toml --out DIR``: run (or resume) a grid sweep study.

Runs every scenario of the study (grid points x repeats) for every controller, writes
one Parquet file per finished chunk under ``DIR/results/``, then ``DIR/summary.md``
and figures (:mod:`ehra.studies.summary`). Running the same command again resumes.

Exit status: 0 done (failed runs are rows of the results, with their reason), 1 every
run failed, 2 bad input or a folder that cannot be used, 130 interrupted (Ctrl-C),
143 terminated (SIGTERM); after 130/143 the same command resumes.
"""

from __future__ import annotations

import argparse

__all__ = ["configure", "main", "add_common_arguments", "run_from_args"]


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``ehra sweep`` and ``ehra montecarlo``."""
    p.add_argument("study", help="study TOML file, or the name of a shipped study (paper-robustness, rig-tolerance)")
    p.add_argument("--out", required=True, help="output directory (created; rerun with the same one to resume)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes (default: number of CPUs; 1 runs in this process)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the chunks on this Dask distributed scheduler (needs ehra[dask])")
    p.add_argument("--chunk-size", type=int, default=None, help="override the study's chunk_size")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-summary", action="store_true", help="do not write summary.md and figures")


def configure(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--repeats", type=int, default=None, help="override the study's repeats (draws per grid point)")


def run_from_args(args, kind: str, n=None) -> int:
    import dataclasses

    from ..errors import ConfigError
    from ..studies.sweep import load_study, run_study

    study = load_study(args.study)
    if study.kind != kind:
        other = "montecarlo" if kind == "sweep" else "sweep"
        raise ConfigError(f"{args.study}: kind = {study.kind!r}; run it with 'ehra {other}'")
    if n is not None:
        study = study.with_draws(n)
    if args.chunk_size is not None:
        if args.chunk_size < 1:
            raise ConfigError(f"--chunk-size {args.chunk_size}: expected a positive integer")
        study = dataclasses.replace(study, chunk_size=args.chunk_size,
                                    config={**study.config, "chunk_size": args.chunk_size})
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: expected a positive integer")
    df = run_study(study, args.out, jobs=args.jobs, scheduler=args.scheduler, progress=not args.no_progress)
    if not args.no_summary:
        from ..studies.summary import write_summary

        path = write_summary(args.out)
        print(f"summary: {path}")
    n_failed = int((df["status"] == "failed").sum()) if len(df) else 0
    n_poor = int((df["status"] == "poor_tracking").sum()) if len(df) else 0
    print(f"{len(df)} runs ({len(df) - n_failed - n_poor} ok, {n_poor} poor_tracking, {n_failed} failed) in "
          f"{args.out}/results")
    if len(df) == 0 or n_failed == len(df):
        import sys

        first = df["reason"].iloc[0] if len(df) else "no results"
        print(f"ehra {kind}: every run failed (first reason: {first})", file=sys.stderr)
        return 1
    return 0


def main(args) -> int:
    return run_from_args(args, "sweep", n=args.repeats)
