"""The tuned gain sets shipped with the package, and the one command that regenerates them.

``ehra/data/tuned/<preset>/<controller>.toml`` holds, for every controller of the
reproduction study, the gains found by :func:`ehra.tune.tune` with the settings of
:data:`SHIPPED_SETTINGS` (budget 160, seed 0, the command's defaults) on the preset rig.
They are regenerated, byte for byte, by::

    python -m ehra.tune.shipped                      # all six controllers, ehra-rig-v1
    python -m ehra.tune.shipped --controllers pid,ibsoc --work out/tune-shipped

(the same seed gives the same gains: CMA-ES is seeded and the simulation deterministic;
the files hold no wall time or date). ``--work DIR`` keeps each tuning's history there,
so an interrupted run resumes.

:func:`load_gain_sets` reads a folder of gains files (``tuned``: the shipped folder of
the study's rig) for ``ehra reproduce --gains``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from ..controllers import BUILTIN_CONTROLLERS
from ..errors import ConfigError
from ..scenario import resolve_rig

__all__ = ["SHIPPED_CONTROLLERS", "SHIPPED_SETTINGS", "shipped_dir", "generate", "load_gain_sets", "main"]

#: the controllers of the reproduction study (ehra-paper-v1)
SHIPPED_CONTROLLERS = BUILTIN_CONTROLLERS  # every built-in controller ships tuned gains for ehra-rig-v1


def _default_settings():
    from .optimise import TuneSettings

    # the shipped files were tuned in the gains classes' declared space (before the
    # rig-derived one, ehra.tune.rigspace): kept so that this command reproduces them
    # and the uncapped training sines (before their speed cap, ehra.tune.scenarios.loaded_speed)
    return TuneSettings(budget=160, seed=0, space="declared", train_speed_share=None)


#: settings of the shipped tunings (those of ``ehra tune``'s defaults)
SHIPPED_SETTINGS = _default_settings()


def shipped_dir(preset: str = "ehra-rig-v1") -> Path:
    """Folder of the shipped gains of ``preset`` (package data; may not exist)."""
    return Path(__file__).resolve().parent.parent / "data" / "tuned" / preset


def _tuning_table(res, settings) -> dict:
    # deterministic content only (no wall time, no date): same seed -> same file
    return {
        "budget": settings.budget,
        "popsize": settings.popsize,
        "seed": settings.seed,
        "optimiser": settings.optimiser,
        "train_scenarios": settings.train_scenarios,
        "train_duration_s": settings.train_duration,
        "evaluations": res.evaluations,
        "train_objective_default_rad": float(res.default_objective),
        "train_objective_tuned_rad": float(res.objective),
        "tuned_fields": ",".join(f.name for f in res.fields),
        "accept_duration_s": float(settings.accept_duration),
        "accept_tried": 0 if res.accept_rank is None else int(res.accept_rank),
    }


def generate(controllers=SHIPPED_CONTROLLERS, preset: str = "ehra-rig-v1", settings=None, dest=None, work=None,
             base_gains=None, progress: bool = True, log=print) -> dict:
    """Tune every controller of ``controllers`` on ``preset`` and write ``dest/<controller>.toml``.

    Parameters
    ----------
    controllers : sequence of str
    preset : str
        Rig preset (the gains are tuned on it).
    settings : TuneSettings, optional
        Default :data:`SHIPPED_SETTINGS`.
    dest : path-like, optional
        Output folder (default: the package's :func:`shipped_dir`).
    work : path-like, optional
        Folder for each tuning's history (``work/<controller>/``; resumable).
    base_gains : dict of str -> dict, optional
        Start gains per controller (default: the controllers' defaults).
    progress : bool
    log : callable

    Returns
    -------
    dict
        ``{controller: {"file": Path, "wall_s": float, "objective": float, "default_objective": float}}``.
    """
    from .. import __version__
    from .gainsfile import write_gains
    from .optimise import tune

    settings = SHIPPED_SETTINGS if settings is None else settings
    dest = shipped_dir(preset) if dest is None else Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    rig = resolve_rig(preset, where="preset")
    out = {}
    for c in controllers:
        t0 = time.perf_counter()
        res = tune(c, rig, settings, base_gains=(base_gains or {}).get(c), out=None if work is None else Path(work) / c,
                   progress=progress)
        wall = time.perf_counter() - t0
        path = write_gains(
            dest / f"{c}.toml", c, res.gains, preset=preset, tuning=_tuning_table(res, settings),
            header=(f"ehra {__version__}: gains of {c} tuned on {preset} (ehra.tune, docs/tuning.md)\n"
                    f"regenerate: python -m ehra.tune.shipped --controllers {c} (budget {settings.budget}, "
                    f"seed {settings.seed})"),
        )
        out[c] = {"file": path, "wall_s": wall, "objective": res.objective, "default_objective": res.default_objective,
                  "accept_rank": res.accept_rank}
        log(f"{c}: training RMSE {res.default_objective:.4g} -> {res.objective:.4g} rad, tuning wall {wall:.1f} s, "
            f"acceptance candidate {res.accept_rank} -> {path}")
    return out


def load_gain_sets(source, controllers, preset: str = "ehra-rig-v1") -> dict:
    """Gains per controller from a folder of gains files.

    Parameters
    ----------
    source : str or path-like
        ``"tuned"`` (the shipped folder of ``preset``) or a folder holding
        ``<controller>.toml`` or ``<controller>/gains.toml`` (what ``ehra tune --out``
        writes) for every controller.
    controllers : sequence of str
    preset : str

    Returns
    -------
    dict of str -> dict
        ``{controller: {gain: value}}``.

    Raises
    ------
    ConfigError
        If a controller's file is missing or holds another controller's gains.
    """
    from .gainsfile import read_gains

    folder = shipped_dir(preset) if str(source) == "tuned" else Path(source)
    if not folder.is_dir():
        what = f"no shipped tuned gains for rig {preset!r}" if str(source) == "tuned" else "not a folder"
        raise ConfigError(f"--gains {source}: {what} ({folder}); expected a folder of <controller>.toml gains files")
    sets = {}
    for c in controllers:
        cand = [folder / f"{c}.toml", folder / c / "gains.toml"]
        path = next((p for p in cand if p.is_file()), None)
        if path is None:
            raise ConfigError(f"--gains {source}: no gains file for controller {c!r} (expected {cand[0]} or {cand[1]})")
        name, gains = read_gains(path)
        if name != c:
            raise ConfigError(f"{path}: holds gains of {name!r}, expected {c!r}")
        sets[c] = gains
    return sets


def main(argv=None) -> int:
    """``python -m ehra.tune.shipped``: regenerate the shipped tuned gains."""
    p = argparse.ArgumentParser(prog="python -m ehra.tune.shipped", description=__doc__.split("\n\n")[0])
    p.add_argument("--controllers", default=",".join(SHIPPED_CONTROLLERS), help="comma-separated (default: all six)")
    p.add_argument("--preset", default="ehra-rig-v1", help="rig preset (default ehra-rig-v1)")
    p.add_argument("--budget", type=int, default=SHIPPED_SETTINGS.budget, help="evaluations per controller (default 160)")
    p.add_argument("--seed", type=int, default=SHIPPED_SETTINGS.seed, help="tuning seed (default 0)")
    p.add_argument("--dest", default=None, help="output folder (default: the package's data/tuned/<preset>)")
    p.add_argument("--work", default=None, help="folder for the tunings' histories (resumable)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    settings = dataclasses.replace(SHIPPED_SETTINGS, budget=a.budget, seed=a.seed)
    ctrls = tuple(c.strip() for c in a.controllers.split(",") if c.strip())
    from .._cache import enable_compilation_cache

    enable_compilation_cache()  # as the CLI: $EHRA_CACHE_DIR or ~/.cache/ehra/jax
    generate(ctrls, a.preset, settings, a.dest, a.work, progress=not a.no_progress,
             log=lambda s: print(s, flush=True))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
