"""``ehra compare``: tune every listed controller the same way on the user's rig and
compare defaults and tuned gains on held-out scenarios, with intervals
(:func:`ehra.tune.compare.compare`, docs/tuning.md).

``--out DIR`` receives ``report.md``, ``report.html``, ``ranking.csv``, ``runs.csv``,
``cells.csv``, ``budget_curve.csv``, ``budget.png``, ``margins.csv``, ``gains/``,
``replay/``, ``summary.json`` and ``manifest.json``; the folder appears complete or not
at all. The cells are kept in a work folder (default ``.DIR.ehra-compare-work`` beside
``DIR``): the same command after an interruption continues where it stopped.
"""

from __future__ import annotations

from .._pool import check_scheduler_address
from ..tune.scenarios import rig_file_scenario


def configure(p):
    from ..tune.compare import CONTROLLERS, CompareSettings
    from ..tune.optimise import OPTIMISERS
    from ..tune.rigspace import SPACES

    d = CompareSettings()
    p.add_argument("--config", help="the rig: a run configuration TOML (preset, [rig.*], plant, delay_steps, reference, "
                   "disturbance)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help=f"comma-separated (default {','.join(CONTROLLERS)})")
    p.add_argument("--budget", type=int, default=d.budget, help=f"evaluations per tuning (default {d.budget})")
    p.add_argument("--repeats", type=int, default=d.repeats, help=f"tuning seeds per controller (default {d.repeats})")
    p.add_argument("--seed", type=int, default=d.seed, help="first tuning seed and the held-out seed (default 0)")
    p.add_argument("--eval-seeds", type=int, default=d.eval_seeds, help=f"held-out seeds per case (default {d.eval_seeds})")
    p.add_argument("--eval-duration", type=float, default=d.eval_duration, help=f"held-out run length [s] (default {d.eval_duration:g})")
    p.add_argument("--cases", default=",".join(d.cases), help="held-out study cases (default all four)")
    p.add_argument("--train-duration", type=float, default=d.train_duration, help="training run length [s] (default 5)")
    p.add_argument("--accept-duration", type=float, default=d.accept_duration, help="acceptance run length [s] (default 100; 0: off)")
    p.add_argument("--optimiser", choices=list(OPTIMISERS), default=d.optimiser, help=f"(default {d.optimiser})")
    p.add_argument("--space", choices=list(SPACES), default=d.space, help=f"search space (default {d.space})")
    p.add_argument("--jobs", type=int, default=1, help="cells in parallel worker processes (default 1)")
    p.add_argument("--scheduler", help="a Dask scheduler address (tcp://HOST:PORT, tls://...): the cells run on its "
                   "workers, which must see the work folder")
    p.add_argument("--work", help="work folder of the cells (default .DIR.ehra-compare-work; kept when given)")
    p.add_argument("--out", required=True, help="report folder (written atomically)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args) -> int:
    from .._atomic import check_out_dir
    from ..config import load_toml
    from ..tune.compare import REPORT_FILES, CompareSettings, compare

    out = check_out_dir(args.out, "--out", owned=REPORT_FILES)  # before any work
    if args.scheduler is not None:
        check_scheduler_address(args.scheduler)
    table = load_toml(args.config) if args.config else {}
    table.pop("gains", None)  # every controller starts at its own rig-resolved defaults
    table.pop("controller", None)
    sc, has_reference = rig_file_scenario(table, f"--config {args.config}")
    settings = CompareSettings(
        controllers=tuple(c.strip() for c in args.controllers.split(",") if c.strip()),
        budget=args.budget, repeats=args.repeats, seed=args.seed, eval_seeds=args.eval_seeds,
        eval_duration=args.eval_duration, cases=tuple(c.strip() for c in args.cases.split(",") if c.strip()),
        train_duration=args.train_duration, accept_duration=args.accept_duration, optimiser=args.optimiser,
        space=args.space, delay_steps=sc.delay_steps,
    )
    settings.tune_settings(sc.rig, sc.reference, 0)  # budget, popsize, durations checked before any work
    res = compare(sc.rig, settings, out=out, work=args.work, plant=sc.plant,
                  reference=sc.reference if has_reference else None,
                  disturbance=sc.disturbance if has_reference else None,
                  config_path=args.config, jobs=args.jobs, scheduler=args.scheduler,
                  progress=not args.no_progress)
    r = res["ranking"]
    print("ranking (tuned, mean held-out RMSE over the cases [mrad], 95 % interval, vs next):")
    for _, x in r.iterrows():
        print(f"  {x['rank']}. {x.controller:6s} {1e3 * x.mean_rad:.4g} [{1e3 * x.lo_rad:.4g}, {1e3 * x.hi_rad:.4g}]"
              f" {x.vs_next}")
    print(f"wrote {res['out']}/report.md")
    return 0
