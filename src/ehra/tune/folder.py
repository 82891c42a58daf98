"""One tuning written into a folder: what ``ehra tune`` does once its options are read.

:func:`tune_into` runs :func:`ehra.tune.tune` (resumable in the folder), the optional
gradient refinement, the held-out evaluation of the defaults and the tuned gains, and
writes ``gains.toml`` (bound to the rig, with the training scenarios), ``heldout.csv``,
``convergence.png`` and ``summary.json``. The command line (:mod:`ehra.cli.tune`) only
parses, checks and prints.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

from .. import __version__
from .figure import plot_convergence
from .gainsfile import write_gains
from .gradient import refine
from .objective import evaluate_heldout
from .optimise import TuneResult, TuneSettings, tune

__all__ = ["tune_into", "FolderTuning"]


class FolderTuning(NamedTuple):
    """What :func:`tune_into` produced: the summary (as ``summary.json``), the tuning's
    result, the gains written (refined where the refinement was accepted) and the
    held-out table (mean RMSE [rad] per case and gain set; None without an evaluation)."""

    summary: dict
    result: TuneResult
    gains: object
    heldout: object


def tune_into(out, controller: str, rig, settings: TuneSettings, *, base_gains=None, evaluation=None,
              eval_duration: float = 10.0, refine_steps: int = 0, header: str = "",
              progress: bool = True) -> FolderTuning:
    """Tune ``controller`` on ``rig`` with ``settings`` into the folder ``out``.

    Parameters
    ----------
    evaluation : dict of str -> list of ehra.scenario.Scenario, optional
        The held-out set (checked disjoint from the training and acceptance scenarios by
        the caller, before any work); ``heldout.csv`` and the summary's ``heldout_*``.
    eval_duration : float
        Length of a held-out run [s].
    refine_steps : int
        Gradient refinement steps after the search (:func:`ehra.tune.gradient.refine`; 0: none).
    header : str
        Comment lines at the top of ``gains.toml`` (e.g. the command that redoes it).
    """
    out = Path(out)
    res = tune(controller, rig, settings, base_gains=base_gains, out=out, progress=progress)
    gains, refine_info = res.gains, None
    if refine_steps > 0:
        ref = refine(controller, rig, settings, res.fields, res.gains, steps=refine_steps)
        refine_info = ref.summary()
        ref.history.to_parquet(out / "refine.parquet", index=False)
        if ref.accepted:
            gains = ref.gains
    plot_convergence(res.history, out / "convergence.png", title=f"{res.controller}: {settings.optimiser}, budget "
                                                                  f"{settings.budget}")
    summary = {
        "ehra_version": __version__,
        "controller": res.controller,
        "budget": settings.budget,
        "optimiser": settings.optimiser,
        "space": settings.space,
        "evaluations": res.evaluations,
        "invalid_candidates": res.invalid,
        "seed": settings.seed,
        "train_objective_default_rad": res.default_objective,
        "train_objective_tuned_rad": res.objective,
        "train_improvement": res.improvement,
        "tune_wall_s": res.wall_s,
        "accept_duration_s": settings.accept_duration,
        "accept_tried": res.accept_rank,
        "tuned": {f.name: float(getattr(gains, f.name)) for f in res.fields},
        "default": {f.name: float(getattr(res.default_gains, f.name)) for f in res.fields},
        "bounds": {f.name: [f.lo, f.hi, f.scale] + ([f"of {f.of}"] if f.of else []) for f in res.fields},
    }
    if refine_info is not None:
        summary["refine"] = refine_info
        if refine_info["accepted"]:
            summary["train_objective_refined_rad"] = refine_info["final_objective_rad"]
    table = None
    if evaluation is not None:
        t0 = time.perf_counter()
        df = evaluate_heldout(controller, {"default": res.default_gains, "tuned": gains}, evaluation, rig,
                              plant=settings.plant, duration=eval_duration, constraints=settings.constraints)
        df.to_csv(out / "heldout.csv", index=False)
        table = df.groupby(["case", "gains"]).rmse_rad.mean().unstack("gains")
        summary["heldout_rmse_rad"] = {c: {k: float(v) for k, v in row.items()} for c, row in table.iterrows()}
        summary["heldout_all_pass"] = {k: bool(v) for k, v in df.groupby("gains").passes.all().items()}
        summary["heldout_wall_s"] = time.perf_counter() - t0
    write_gains(out / "gains.toml", res.controller, gains, preset=rig.preset,
                tuning={k: v for k, v in summary.items() if not isinstance(v, dict)},
                header=header, rig=rig, training=settings.training_set(rig))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return FolderTuning(summary, res, gains, table)
