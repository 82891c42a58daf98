"""``ehra tune``: equal-budget tuning of a controller's gains (see docs/tuning.md).

Writes into ``--out DIR``: ``gains.toml`` (accepted by ``ehra run --gains``; it records
the resolved rig, its hash and the training scenarios), ``history.parquet`` (every
evaluated gain set), ``acceptance.parquet`` (the candidates re-run on the long
acceptance scenario), ``tune.json`` (the settings, used to resume), ``convergence.png``,
``heldout.csv`` (default vs tuned on the held-out scenarios) and ``summary.json``.
Running the same command again on an unfinished ``DIR`` resumes it. Every option is
checked before any work.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from ..tune.compare import CompareSettings, heldout_set, training_settings
from ..tune.scenarios import rig_file_scenario


def configure(p):
    from ..tune.optimise import OPTIMISERS
    from ..tune.rigspace import SPACES

    p.add_argument("--controller", required=True, help="controller to tune (pid, fpid, fsmc, ibsc, ibsoc or a registered one)")
    p.add_argument("--config", help="run configuration TOML: the rig (preset + [rig.*]), plant, delay_steps, start "
                   "[gains], and a reference with its disturbance (training sines follow it; held-out case 'config')")
    p.add_argument("--budget", type=int, default=160, help="closed-loop evaluations (candidate gain sets; default 160)")
    p.add_argument("--out", required=True, help="output folder (an unfinished tuning there is resumed)")
    p.add_argument("--seed", type=int, default=0, help="seed of the optimiser and of the scenarios (default 0)")
    p.add_argument("--optimiser", choices=list(OPTIMISERS), default="cmaes",
                   help="CMA-ES from the defaults (default), a Latin-hypercube design then CMA-ES, or uniform random search")
    p.add_argument("--space", choices=list(SPACES), default="rig",
                   help="search space: derived from the rig (default; docs/tuning.md) or the gains classes' declarations")
    p.add_argument("--popsize", type=int, default=8, help="CMA-ES population per generation (default 8)")
    p.add_argument("--train-scenarios", type=int, default=6, help="training scenarios (default 6)")
    p.add_argument("--train-duration", type=float, default=5.0, help="length of a training run [s] (default 5)")
    p.add_argument("--accept-duration", type=float, default=100.0,
                   help="length of the long-horizon acceptance run of the best candidates [s] (default 100; 0: off)")
    p.add_argument("--eval-seeds", type=int, default=3, help="held-out seeds per study case (default 3; 0: skip)")
    p.add_argument("--eval-cases", default="sinusoidal,chirp,multistep,sawtooth", help="held-out study cases (comma-separated; default all four)")
    p.add_argument("--eval-duration", type=float, default=10.0, help="length of a held-out run [s] (default 10)")
    p.add_argument("--fields", help="comma-separated gains to tune (default: the declared tunable gains)")
    p.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI[:log|linear]", help="bounds of a gain (repeatable)")
    p.add_argument("--refine-steps", type=int, default=0, help="gradient refinement steps after CMA-ES (jax.grad + optax Adam; default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


#: options that do not change the result (left out of the ``# reproduce:`` line)
_NOT_REPRODUCED = ("out", "no_progress", "command", "_entry")


def reproduce_command(args) -> str:
    """The ``ehra tune`` command line that redoes this tuning: every option whose value
    differs from its default (``--out`` left to the user)."""
    p = argparse.ArgumentParser()
    configure(p)
    parts = ["ehra", "tune"]
    for action in p._actions:
        dest = action.dest
        if dest in _NOT_REPRODUCED or dest == "help" or not action.option_strings:
            continue
        value = getattr(args, dest, action.default)
        if value == action.default and not action.required:
            continue
        flag = action.option_strings[-1]
        values = value if isinstance(value, list) else [value]
        for v in values:
            parts += [flag, shlex.quote(str(v))]
    return " ".join(parts + ["--out", "DIR"])


def _cases(text: str):
    from ..errors import ConfigError
    from ..references import CASES

    cases = tuple(c.strip() for c in text.split(",") if c.strip())
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        raise ConfigError(f"--eval-cases {text!r}: unknown case(s) {unknown}: expected names from {list(CASES)}")
    return cases


def check_args(args) -> None:
    """Every option of ``ehra tune`` that the library does not check, before any work."""
    from ..errors import ConfigError

    for opt, v in (("--refine-steps", args.refine_steps), ("--eval-seeds", args.eval_seeds)):
        if v < 0:
            raise ConfigError(f"{opt} {v}: expected a non-negative integer")
    if args.train_scenarios < 1:
        raise ConfigError(f"--train-scenarios {args.train_scenarios}: expected a positive integer")
    if not args.eval_duration > 0:
        raise ConfigError(f"--eval-duration {args.eval_duration}: expected a positive number of seconds")
    if args.eval_seeds > 0:
        _cases(args.eval_cases)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a folder: expected a folder (new, or of a tuning to resume)")


def main(args) -> int:
    from .. import __version__
    from ..config import load_toml
    from ..tune import TuneSettings, check_disjoint
    from ..tune.folder import tune_into
    from ..tune.optimise import acceptance_scenarios
    from ..tune.space import parse_bound

    check_args(args)
    table = load_toml(args.config) if args.config else {}
    if table.get("controller", args.controller) != args.controller:
        table.pop("gains", None)  # start gains of another controller do not apply
    table["controller"] = args.controller
    sc, has_reference = rig_file_scenario(table, f"--config {args.config}")
    follow = {}
    if has_reference:  # the training sines follow the file's reference, as in ehra compare
        freq, amp = training_settings(sc.rig, sc.reference)
        follow = dict(train_frequency=freq, train_amplitude=amp, train_speed_share=None)
    settings = TuneSettings(
        budget=args.budget,
        popsize=args.popsize,
        optimiser=args.optimiser,
        space=args.space,
        seed=args.seed,
        train_scenarios=args.train_scenarios,
        train_duration=args.train_duration,
        accept_duration=args.accept_duration,
        plant=sc.plant,
        delay_steps=sc.delay_steps,
        **follow,
        fields=tuple(s.strip() for s in args.fields.split(",") if s.strip()) if args.fields else None,
        bounds=tuple(parse_bound(b) for b in args.bound),
    )
    out = Path(args.out)
    train = settings.training_set(sc.rig)
    ev = None
    if args.eval_seeds > 0:  # built and checked disjoint before the tuning
        ev, left_out = heldout_set(
            sc.rig, CompareSettings(controllers=(args.controller,), eval_seeds=args.eval_seeds,
                                    eval_duration=args.eval_duration, seed=settings.seed, cases=_cases(args.eval_cases),
                                    delay_steps=settings.delay_steps),
            sc.reference if has_reference else None, sc.disturbance if has_reference else None)
        for case, why in left_out:
            print(f"held-out case {case} left out: {why}")
        check_disjoint(train, ev)
        if settings.accept_duration > 0:
            check_disjoint(acceptance_scenarios(sc.rig, settings), ev)
    header = (f"ehra {__version__} tuned gains; use: ehra run --gains THIS ...\n"
              f"reproduce: {reproduce_command(args)}")
    done = tune_into(out, sc.controller, sc.rig, settings, base_gains=sc.gains, evaluation=ev,
                     eval_duration=args.eval_duration, refine_steps=args.refine_steps, header=header,
                     progress=not args.no_progress)
    res = done.result
    if done.heldout is not None:
        print(f"held-out RMSE [rad], mean over {args.eval_seeds} seed(s) of {args.eval_duration:g} s:")
        print(done.heldout.to_string(float_format=lambda v: f"{v:.4g}"))
    print(
        f"{sc.controller}: training RMSE {res.default_objective:.4g} -> {res.objective:.4g} rad "
        f"({100 * res.improvement:.1f} % lower) in {res.evaluations} evaluations "
        f"({res.invalid} invalid), {res.wall_s:.1f} s; wrote {out}/gains.toml"
    )
    if res.objective >= res.default_objective:
        n_feas = int(res.history[res.history.generation >= 0].feasible.sum())
        print(f"{sc.controller}: no candidate beat the defaults ({n_feas} of {res.evaluations} feasible"
              f"{', the better ones failed the acceptance check' if (res.accept_rank or 1) > 1 else ''}): "
              f"the gains file holds the defaults; raise --budget (now {settings.budget}) or try --optimiser lhs-cmaes")
    return 0
