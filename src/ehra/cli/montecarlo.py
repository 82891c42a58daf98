"""``ehra montecarlo STUDY.toml --out DIR --n N``: run (or resume) a Monte Carlo study.

Draws ``N`` perturbed plants from the study's distributions (seeded: the same
command gives the same table), runs each with every controller, writes one Parquet
file per finished chunk under ``DIR/results/``, then ``DIR/summary.md`` and figures.
Running the same command again resumes; a different ``N`` needs another directory.
"""

from __future__ import annotations

import argparse

from .sweep import add_common_arguments, run_from_args

__all__ = ["configure", "main"]


def configure(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--n", type=int, default=None, help="number of draws (default: the study's n)")


def main(args) -> int:
    return run_from_args(args, "montecarlo", n=args.n)
