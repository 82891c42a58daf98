"""Search space and optimiser of ``ehra tune`` on rigs of the test family (docs/tuning.md).

For each (rig, controller, optimiser, budget, seed) given: one tuning (resumable in
``--work``), then the tuned gains on held-out runs (the study sinusoid; 2 seeds
of 20 s). Prints one JSON line per tuning and writes them to ``--work/results.jsonl``.

    python benchmarks/tune_optimiser.py --rigs heavy-soft --controllers pid \\
        --optimisers cmaes,lhs-cmaes --budgets 160 --seeds 0 --work out/bench-tune

``--space declared`` runs the gains classes' own boxes (ehra 0.1's space) for comparison.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--rigs", default="heavy-soft")
    p.add_argument("--controllers", default="pid")
    p.add_argument("--optimisers", default="cmaes,lhs-cmaes")
    p.add_argument("--budgets", default="160")
    p.add_argument("--seeds", default="0")
    p.add_argument("--space", default="rig")
    p.add_argument("--train-duration", type=float, default=5.0)
    p.add_argument("--accept-duration", type=float, default=100.0)
    p.add_argument("--eval-duration", type=float, default=20.0)
    p.add_argument("--work", default="out/bench-tune")
    a = p.parse_args(argv)

    from rig_family import family_rig

    from ehra.tune import TuneSettings, TuningRejected, evaluate_heldout, evaluation_set, tune

    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    for rig_name in a.rigs.split(","):
        rig = family_rig(rig_name)
        for ctrl in a.controllers.split(","):
            for opt in a.optimisers.split(","):
                for budget in (int(b) for b in a.budgets.split(",")):
                    for seed in (int(s) for s in a.seeds.split(",")):
                        st = TuneSettings(budget=budget, seed=seed, optimiser=opt, space=a.space,
                                          train_duration=a.train_duration, accept_duration=a.accept_duration)
                        tag = f"{rig_name}-{ctrl}-{opt}-{a.space}-b{budget}-s{seed}"
                        t0 = time.perf_counter()
                        try:
                            res = tune(ctrl, rig, st, out=work / tag, progress=False)
                        except TuningRejected as exc:
                            res = exc.result
                        wall = time.perf_counter() - t0
                        ev = evaluation_set(rig, 2, a.eval_duration, seed, ("sinusoidal",))
                        df = evaluate_heldout(ctrl, {"default": res.default_gains, "tuned": res.gains}, ev, rig,
                                              duration=a.eval_duration)
                        h = df.groupby(["gains", "case"]).rmse_rad.mean().unstack("case")
                        hist = res.history[res.history.generation >= 0]
                        row = {
                            "tag": tag, "rig": rig_name, "controller": ctrl, "optimiser": opt, "space": a.space,
                            "budget": budget, "seed": seed, "train_default": res.default_objective,
                            "train_tuned": res.objective, "invalid": res.invalid,
                            "feasible_share": float(hist.feasible.mean()),
                            "best_at": {k: float(hist[(hist.evaluation <= k) & hist.feasible].objective.min())
                                        for k in (budget // 4, budget // 2, budget)},
                            "heldout_tuned": {c: float(v) for c, v in h.loc["tuned"].items()},
                            "heldout_default": {c: float(v) for c, v in h.loc["default"].items()},
                            "heldout_pass": bool(df[df.gains == "tuned"].passes.all()),
                            "gains": {f.name: float(getattr(res.gains, f.name)) for f in res.fields},
                            "wall_s": wall,
                        }
                        line = json.dumps(row)
                        print(line, flush=True)
                        with open(work / "results.jsonl", "a") as fh:
                            fh.write(line + "\n")


if __name__ == "__main__":
    main()
