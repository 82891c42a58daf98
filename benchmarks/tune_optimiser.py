"""Search space and optimiser of ``ehra tune`` on rigs of the test family (docs/tuning.md).

For each (rig, controller, optimiser, budget, seed) given: one tuning (resumable in
``--work``), then the tuned gains on held-out runs (the study sinusoid; 2 seeds
of 20 s). Prints one JSON line per tuning and writes them to ``--work/results.jsonl``.

    python benchmarks/tune_optimiser.py --rigs heavy-soft --controllers pid \\
        --optimisers cmaes,lhs-cmaes --budgets 160 --seeds 0 --work out/bench-tune

``--space declared`` runs the gains classes' own boxes (ehra 0.1's space) for comparison;
``--train-speed-share none`` the uncapped training sines (before issue 22's cap).

``--direct N`` adds, per (rig, controller), the reference of the 1.5x target: a direct
search of N evaluations in the same box **on the held-out sine itself** (a quarter Latin
hypercube, then CMA-ES from the best feasible point, population 16, started also from
the tuned gains; the same constraints), i.e. the best gains of this controller a search
can find for that scenario. Printed as a row with ``"optimiser": "direct"``.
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
    p.add_argument("--train-speed-share", default="default",
                   help="cap of the training sines' peak speed (share of the loaded speed), 'none' or 'default'")
    p.add_argument("--direct", type=int, default=0, help="budget of the direct search on the held-out sine (0: none)")
    p.add_argument("--work", default="out/bench-tune")
    a = p.parse_args(argv)

    from rig_family import family_rig

    from ehra.tune import TuneSettings, TuningRejected, evaluate_heldout, evaluation_set, tune

    share = {}
    if a.train_speed_share != "default":
        share = {"train_speed_share": None if a.train_speed_share == "none" else float(a.train_speed_share)}
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    for rig_name in a.rigs.split(","):
        rig = family_rig(rig_name)
        for ctrl in a.controllers.split(","):
            for opt in a.optimisers.split(","):
                for budget in (int(b) for b in a.budgets.split(",")):
                    for seed in (int(s) for s in a.seeds.split(",")):
                        st = TuneSettings(budget=budget, seed=seed, optimiser=opt, space=a.space,
                                          train_duration=a.train_duration, accept_duration=a.accept_duration, **share)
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
                        _emit(work, row)
            if a.direct:
                _emit(work, direct_search(ctrl, rig, rig_name, res, a, seed))


def _emit(work, row):
    line = json.dumps(row)
    print(line, flush=True)
    with open(work / "results.jsonl", "a") as fh:
        fh.write(line + "\n")


def direct_search(ctrl, rig, rig_name, res, a, seed, popsize=16):
    """CMA-ES directly on the held-out sine in the tuning's box (module docstring)."""

    import numpy as np
    from cmaes import CMA
    from scipy.stats import qmc

    from ehra.tune import decode, encode, evaluate_population, evaluation_set

    scen = evaluation_set(rig, 2, a.eval_duration, seed, ("sinusoidal",))["sinusoidal"]
    fields, base = res.fields, res.default_gains
    t0 = time.perf_counter()
    best = (np.inf, None, None)  # (rmse, gains, z)

    def score(zs):
        nonlocal best
        cands = [decode(fields, z, base) for z in zs]
        ev = evaluate_population(ctrl, cands, scen, rig, base_gains=base, duration=a.eval_duration)
        for z, c, o, f in zip(zs, cands, ev.objective, ev.feasible):
            if f and o < best[0]:
                best = (float(o), c, np.asarray(z))
        return np.asarray(ev.fitness, float)

    d = len(fields)
    score([encode(fields, res.gains), encode(fields, base)])
    n_lhs = max(popsize, (a.direct // 4) // popsize * popsize)
    design = qmc.LatinHypercube(d=d, seed=np.random.default_rng(seed)).random(n_lhs)
    for i in range(0, n_lhs, popsize):
        score(list(design[i:i + popsize]))
    cma = CMA(mean=np.clip(best[2], 1e-9, 1 - 1e-9), sigma=0.1, bounds=np.tile([0.0, 1.0], (d, 1)), seed=seed,
              population_size=popsize)
    for _ in range((a.direct - n_lhs) // popsize):
        zs = [cma.ask() for _ in range(popsize)]
        cma.tell(list(zip(zs, score(zs))))
    return {"tag": f"{rig_name}-{ctrl}-direct-b{a.direct}-s{seed}", "rig": rig_name, "controller": ctrl,
            "optimiser": "direct", "budget": a.direct, "seed": seed, "heldout_sine_rmse": best[0],
            "gains": {k: float(v) for k, v in (best[1] or {}).items()},
            "base": {f.name: float(getattr(base, f.name)) for f in fields}, "wall_s": time.perf_counter() - t0,
            "note": "direct search on the held-out sine (2 seeds); feasible under the tuner's constraints"}


if __name__ == "__main__":
    from ehra import configure_xla_cpu

    configure_xla_cpu()  # as the `ehra` command runs (docs/performance.md, item 1)
    main()
