"""``ehra compare`` on every rig of the test family (docs/tuning.md, issue 22).

    python benchmarks/compare_family.py --work out/family --budget 48
    python benchmarks/compare_family.py --work out/family --table     # the tables of what has finished

For each rig of ``tests/rig_family.py`` (``FAMILY`` and the rigs kept aside, ``HELD_OUT``)
it writes the rig as a run configuration (``WORK/RIG/rig.toml``: ``[rig.*]`` overrides of
ehra-rig-v1) and runs the ``ehra compare`` command on it (``WORK/RIG/report``, resumable
through ``WORK/RIG/cells``). A rig whose report exists is skipped, so the same command
after an interruption continues. ``--table`` prints, per rig, the controller x case table
(default RMSE, tuned RMSE with its 95 % interval over the evaluation seeds, verdicts) read
from each report's ``runs.csv`` and ``ranking.csv``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE / "tests"))


def rig_toml(name: str) -> str:
    from rig_family import family_overrides

    by_part: dict[str, dict[str, float]] = {}
    for path, v in family_overrides(name).items():
        part, _, key = path.partition(".")
        by_part.setdefault(part, {})[key] = v
    lines = [f"# rig {name!r} of tests/rig_family.py as overrides of ehra-rig-v1"]
    for part, kv in by_part.items():
        lines.append(f"[rig.{part}]")
        lines += [f"{k} = {v!r}" for k, v in kv.items()]
    return "\n".join(lines) + "\n"


def run_rigs(a) -> None:
    work = Path(a.work)
    for name in a.rigs.split(","):
        d = work / name
        if (d / "report" / "ranking.csv").exists():
            print(f"{name}: done already", flush=True)
            continue
        d.mkdir(parents=True, exist_ok=True)
        (d / "rig.toml").write_text(rig_toml(name))
        cmd = [sys.executable, "-m", "ehra.cli", "compare", "--config", str(d / "rig.toml"),
               "--budget", str(a.budget), "--repeats", str(a.repeats), "--eval-seeds", str(a.eval_seeds),
               "--jobs", str(a.jobs), "--work", str(d / "cells"), "--out", str(d / "report"), "--no-progress"]
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        rc = subprocess.run(cmd).returncode
        wall = time.perf_counter() - t0
        line = f"{name}: exit {rc}, {wall:.0f} s wall, load {load0:.1f} -> {os.getloadavg()[0]:.1f}"
        print(line, flush=True)
        with open(work / "walls.txt", "a") as f:
            f.write(line + "\n")


def table(a) -> None:
    import pandas as pd

    work = Path(a.work)
    for name in a.rigs.split(","):
        rep = work / name / "report"
        if not (rep / "runs.csv").exists():
            continue
        runs = pd.read_csv(rep / "runs.csv")
        rank = pd.read_csv(rep / "ranking.csv")
        print(f"\n### `{name}`\n")
        print(runs.columns.tolist() if a.columns else "", end="")
        print(rank.to_markdown(index=False))


def main(argv=None):
    from rig_family import FAMILY, HELD_OUT

    p = argparse.ArgumentParser()
    p.add_argument("--rigs", default=",".join([*FAMILY, *HELD_OUT]))
    p.add_argument("--budget", type=int, default=48)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--eval-seeds", type=int, default=2)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--work", default="out/compare-family")
    p.add_argument("--table", action="store_true")
    p.add_argument("--columns", action="store_true")
    a = p.parse_args(argv)
    if a.table:
        table(a)
    else:
        run_rigs(a)


if __name__ == "__main__":
    main()
