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


def _verdicts(sub) -> str:
    counts = sub.status.value_counts()
    return ", ".join(f"{k} {v}" for k, v in counts.items())


def table(a) -> None:
    """Per rig: controller x case (default -> tuned held-out RMSE [mrad], mean over the
    evaluation seeds), the tuned score with its 95 % interval and rank, the default/tuned
    ratio of the scores and the verdicts of the tuned runs (of the default runs where they
    differ)."""
    import pandas as pd

    work = Path(a.work)
    for name in a.rigs.split(","):
        rep = work / name / "report"
        if not (rep / "runs.csv").exists():
            continue
        runs = pd.read_csv(rep / "runs.csv")
        rank = pd.read_csv(rep / "ranking.csv")
        cells = pd.read_csv(rep / "cells.csv")
        tuned, default = rank[rank.gains == "tuned"].set_index("controller"), rank[rank.gains == "default"].set_index("controller")
        cases = list(dict.fromkeys(runs.case))
        mean = runs.groupby(["controller", "gains", "case"]).rmse_rad.mean()
        print(f"\n`{name}` ({', '.join(cases)}):\n")
        print("| controller | " + " | ".join(f"{c} default -> tuned" for c in cases)
              + " | tuned score [95 % CI] (rank) | default / tuned | verdicts tuned (default) | constraints pass, "
                "tuned / default | feasible share |")
        print("|---|" + "---|" * (len(cases) + 5))
        for c in tuned.sort_values("rank").index:
            per = " | ".join(f"{1e3 * mean[(c, 'default', k)]:.3g} -> {1e3 * mean[(c, 'tuned', k)]:.3g}" for k in cases)
            t = tuned.loc[c]
            ratio = default.loc[c].mean_rad / t.mean_rad
            vt = _verdicts(runs[(runs.controller == c) & (runs.gains == "tuned")])
            vd = _verdicts(runs[(runs.controller == c) & (runs.gains == "default")])
            share = float(cells[cells.controller == c].feasible_share.mean())
            mine = runs[runs.controller == c]
            passes = "/".join(f"{int(mine[mine.gains == g].passes.sum())}" for g in ("tuned", "default"))
            print(f"| `{c}` | {per} | {1e3 * t.mean_rad:.3g} [{1e3 * t.lo_rad:.3g}, {1e3 * t.hi_rad:.3g}] "
                  f"({int(t['rank'])}{', ' + t.vs_next if isinstance(t.vs_next, str) else ''}) | {ratio:.2f} | "
                  f"{vt}{'' if vd == vt else f' ({vd})'} | {passes} of {len(mine) // 2} | {share:.0%} |")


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
    a = p.parse_args(argv)
    if a.table:
        table(a)
    else:
        run_rigs(a)


if __name__ == "__main__":
    main()
