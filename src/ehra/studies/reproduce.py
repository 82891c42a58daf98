"""``ehra reproduce``: the paper's study end to end.

Runs every (case, controller) of a study (default ``ehra-paper-v1``, five controllers x
four references, 100 s each on the high-fidelity plant of ``ehra-rig-v1``, the same
seeded disturbances and sensor noise for every controller) and writes into ``--out``:

``table1.csv``
    one row per (case, controller): every score of :mod:`ehra.metrics` plus the rank by
    RMSE within the case;
``table1.md``
    the paper's Table 1 layout (RMSE / ARE per case and controller), ours beside the
    paper's, with the rank of each controller per case;
``fig_*.png``
    tracking and tracking error of all controllers per case, pump-speed command and
    chamber pressures of the featured controller (IBSOC) per case, learning convergence
    (RMSE per iteration of the reference), state-estimation errors;
``claims.json``
    the paper's two claims checked for the featured controller on every case;
``report.html``
    one self-contained page (figures embedded as data URIs, no external links);
``manifest.json``
    every file written (size, SHA-256) and the resolved study.

Each controller is one compiled closed loop (:func:`run_controller`): one
:func:`ehra.sim.simulate_batch` over all its cases and, with the tuned-gains table,
their twins with the tuned gains (8 members for the paper's study). The four references
are of different kinds, so the batch holds them as one
:class:`ehra.references.Switched` structure (the kind is data); the learning
controllers (IBSC, IBSOC) get one memory sized for the longest period (20 s of the
chirp) with each member's period as data; gains are data. Each member's signals are
then analysed as a single run's (:func:`analyse_cell`); a member equals its single run
(:func:`run_cell`) to rounding (``tests/test_reproduce_batch.py``). The controllers go
to ``--jobs`` worker processes (``spawn``), the learning ones (the longest) first; the
JAX persistent compilation cache makes a second invocation skip compilation. Results do
not depend on ``--jobs`` (every controller is the same batch wherever it runs).

Layout: the analyses of a run's signals live in :mod:`ehra.analysis` (below this module
and :mod:`ehra.report`), the study file in :mod:`ehra.studies.study`, the worker pool,
progress bar and compilation cache in :mod:`ehra._pool` / :mod:`ehra._cache`. What stays
here (about 700 lines) is the one job of running the study and writing its folder: the
cells, the tables, the claims and the notes they need, the provenance and the CLI.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import platform
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from .._atomic import write_json
from .._pool import progress_bar, run_tasks
from ..errors import ConfigError
from ..verdict import HEALTHY_STATUSES
from .cells import Cell, Traces
from .study import ReproductionStudy, load_study
from .tables import (  # noqa: F401  (public here too: the names reproduce always had)
    TABLE_COLUMNS,
    build_claims,
    honesty_notes,
    table_markdown,
    table_rows,
    write_csv,
)

__all__ = [
    "reproduce",
    "run_cell",
    "run_controller",
    "analyse_cell",
    "claim_position",
    "claim_estimation",
    "rmse_per_iteration",
    "TABLE_COLUMNS",
    "ESTIMATED_STATES",
]

from ..analysis import (  # noqa: E402,F401  (the analyses live below the report and the study)
    ESTIMATED_STATES,
    claim_estimation,
    claim_position,
    error_share_near,
    rmse_per_iteration,
    true_states,
)

_PLOT_POINTS = 8000  # samples kept per signal for the figures


def _decimate(x, stride):
    return np.asarray(x, float)[::stride].copy()


# ---------------------------------------------------------------------------
# One run (executed in a worker process or in-process)
# ---------------------------------------------------------------------------


def run_cell(study: ReproductionStudy, case: str, controller: str, keep_signals: bool = False) -> Cell:
    """Simulate one (case, controller) of ``study`` alone and analyse it (:func:`analyse_cell`).

    ``ehra reproduce`` runs every case of a controller as one batch
    (:func:`run_controller`); this single run gives the same cell.

    Returns
    -------
    Cell
        As :func:`analyse_cell`.
    """
    from ..sim import simulate

    t0 = time.perf_counter()
    res = simulate(
        study.rig(),
        controller,
        study.case(case).reference(),
        study.disturbance_obj(),
        plant=study.plant,
        gains=study.gains.get(controller) or None,
        duration=float(study.duration),
        seed=study.case_seeds()[case],
    )
    return analyse_cell(study, case, controller, res, keep_signals, t0)


def analyse_cell(study: ReproductionStudy, case: str, controller: str, res, keep_signals: bool = False, t0=None,
                 sim_s: float = 0.0) -> Cell:
    """Analyse the run ``res`` (a single-run :class:`ehra.sim.Result`) of one (case, controller).

    ``t0``: :func:`time.perf_counter` at the start of the run (``wall_s`` is counted from
    it), else ``sim_s`` [s] (the run's share of a batch) plus the time of this analysis.

    Returns
    -------
    Cell
        Its status and findings (the verdict), every score of :mod:`ehra.metrics`, the
        two claims, the convergence per iteration, the decimated :class:`Traces` of the
        figures, ``wall_s``; every signal at full rate if ``keep_signals``.
    """
    from ..controllers import get_controller

    t_a = time.perf_counter()
    spec = get_controller(controller)
    rig = study.rig()
    reference = study.case(case).reference()
    dist = study.disturbance_obj()
    seed = study.case_seeds()[case]
    sig = res.signals
    cl = study.claims
    claim1 = claim_position(
        sig["t"], sig["ref"], sig["theta"], cl.position_skip_s, dist.step_times, cl.load_step_exclusion_s,
        duration=study.duration,
    )
    claim2 = claim_estimation(sig, rig, cl.estimation_skip_s)
    period = getattr(reference, "period", None)
    conv = rmse_per_iteration(sig["t"], sig["ref"], sig["theta"], None if period is None else float(period))
    skip = cl.position_skip_s if study.duration > 2 * cl.position_skip_s else 0.0
    share = (
        error_share_near(sig["t"], np.asarray(sig["ref"]) - np.asarray(sig["theta"]), float(dist.sine_frequency), skip)
        if float(dist.sine_amplitude) != 0.0
        else None
    )
    n = sig["t"].shape[0]
    stride = max(1, n // _PLOT_POINTS)
    truth = true_states(sig, rig)
    has_d = "ctrl_d_hat" in sig
    plot = Traces(
        **{k: _decimate(sig[k], stride) for k in ("t", "ref", "theta", "u", "motor_speed", "p1", "p2", "load_torque")},
        err=_decimate(np.asarray(sig["ref"]) - np.asarray(sig["theta"]), stride),
        est_err={state: _decimate(np.asarray(sig[name]) - truth[state], stride)
                 for state, (name, _, _) in ESTIMATED_STATES.items() if name in sig},
        d_hat=_decimate(sig["ctrl_d_hat"], stride) if has_d else None,
        d_nominal=_decimate(-np.asarray(sig["load_torque"]) / float(rig.actuator.inertia), stride) if has_d else None,
        stride=stride,
    )
    return Cell(
        case=case,
        controller=controller,
        learns=bool(spec.learns),
        seed=int(seed),
        status=str(res.status),
        message=res.message,
        metrics={k: float(v) for k, v in res.metrics.items()},
        claim1=claim1,
        claim2=claim2,
        convergence=conv,
        err_share_disturbance_freq=share,
        plot=plot,
        wall_s=(time.perf_counter() - t0) if t0 is not None else sim_s + time.perf_counter() - t_a,
        # a copy: not a view of the whole batch
        signals={k: np.array(v) for k, v in sig.items()} if keep_signals else None,
    )


def run_controller(studies, controller: str, keep_signals: bool = False) -> dict:
    """Every case of every study in ``studies`` for one controller, as one batch.

    One :func:`ehra.sim.simulate_batch` (one compiled program) holds every (study,
    case): the references of the cases are of different kinds (the kind is data,
    :class:`ehra.references.Switched`), the learning controllers' memory is sized for
    the longest period (the period is data), the studies differ only in gains (data).
    Each member is then analysed by :func:`analyse_cell`; each member equals its single
    run (:func:`run_cell`) to rounding.

    Returns
    -------
    dict
        ``{case: [cell of studies[0], cell of studies[1], ...]}``.
    """
    from ..sim import simulate_batch

    t0 = time.perf_counter()
    base = studies[0]
    cases = list(base.case_names)
    members = [(i, c) for i in range(len(studies)) for c in cases]
    res = simulate_batch(
        base.rig(),
        controller,
        [base.case(c).reference() for _, c in members],
        base.disturbance_obj(),
        seeds=[base.case_seeds()[c] for _, c in members],
        plant=base.plant,
        gains=[studies[i].gains.get(controller) or None for i, _ in members],
        duration=float(base.duration),
        # one segment: one compiled program, init included (segments add the init's
        # program; the batch runs ~4 s, so Ctrl-C still stops within seconds)
        segment_steps=0,
    )
    share = (time.perf_counter() - t0) / len(members)  # each member's share of the batch
    out: dict = {c: [None] * len(studies) for c in cases}
    for j, (i, c) in enumerate(members):
        out[c][i] = analyse_cell(studies[i], c, controller, res[j], keep_signals, sim_s=share)
    return out


from .._cache import set_compilation_cache  # noqa: E402,F401  (public here since issue 4)


def default_cache_dir() -> Path:
    """The CLI's cache directory (``$EHRA_CACHE_DIR`` or ``~/.cache/ehra/jax``)."""
    from .._cache import cache_dir

    return cache_dir()


# ---------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------


def check_controllers(study: ReproductionStudy) -> None:
    """Raise :class:`ConfigError` naming every controller of ``study`` that is not registered."""
    from ..controllers import list_controllers

    have = list_controllers()
    missing = [c for c in study.controllers if c not in have]
    if missing:
        raise ConfigError(
            f"study {study.id!r} needs controller(s) {missing} that are not registered "
            f"(registered: {have}); expected modules ehra.controllers.<name> to register them"
        )


def _progress(total, enabled):
    return progress_bar(total, "ehra reproduce", enabled=enabled)


def _check_twins(studies) -> None:
    """The studies of one batch differ only in gains (the same rig, plant, cases, seeds,
    disturbance and duration): they are members of one compiled program."""
    keep = ("seed", "base", "cases")
    base = {k: studies[0].to_dict()[k] for k in keep}
    for other in studies[1:]:
        if {k: other.to_dict()[k] for k in keep} != base:
            raise ConfigError(
                f"study {other.id!r} differs from {studies[0].id!r} in more than its gains: expected the same "
                "rig, plant, cases, seed, disturbance and duration for the tuned-gains table"
            )


def _heaviest_first(controllers) -> list:
    """Controllers in the order their batches go to the workers: the learning ones (the
    longest runs) first, then the others in study order."""
    from ..controllers import get_controller

    return sorted(controllers, key=lambda k: not get_controller(k).learns)


def run_study(study: ReproductionStudy, jobs: int = 1, progress: bool = True, keep_signals: bool = False, cache_dir=None,
              also: ReproductionStudy | None = None):
    """Run every (case, controller) of ``study``; results in study order.

    Every controller is one task: one batch of all its cases (:func:`run_controller`).
    ``jobs > 1`` runs the tasks in that many ``spawn`` worker processes (the learning
    controllers first). ``cache_dir``: persistent compilation cache folder, ``False``
    for none, ``None`` to keep the setting of this process. ``also``: a second study
    with the same cases and controllers (other gains), its cells members of the same
    batches; then ``(cells, cells_also)`` is returned.
    """
    check_controllers(study)
    studies = [study] if also is None else [study, also]
    _check_twins(studies)
    if cache_dir is None:  # keep this process's setting, and hand it to the workers
        import jax

        cache_dir = jax.config.jax_compilation_cache_dir or False
    tasks = _heaviest_first(study.controllers)
    n_cases = len(study.cases)
    bar = _progress(len(tasks) * n_cases, progress)
    results: dict = {}

    def running(tasks_now):
        if bar is not None:
            bar.set_postfix_str("running " + ", ".join(tasks_now) if tasks_now else "writing report")

    work = partial(run_controller, studies, keep_signals=keep_signals)
    for ctrl, res in run_tasks(work, tasks, jobs, running, initializer=set_compilation_cache, initargs=(cache_dir,)):
        results[ctrl] = res
        if bar is not None:
            bar.update(n_cases)
    if bar is not None:
        bar.close()
    order = [(c.name, k) for c in study.cases for k in study.controllers]
    if also is not None:
        return [results[k][c][0] for c, k in order], [results[k][c][1] for c, k in order]
    return [results[k][c][0] for c, k in order]


def _git_commit() -> dict:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True,
            timeout=10, check=True,
        ).stdout.strip()
        return {"commit": sha or None, "dirty": bool(dirty)}
    except Exception:
        return {"commit": None, "dirty": None}


def provenance(study: ReproductionStudy, jobs: int, wall_s: float, started: str) -> dict:
    """ehra version, git commit, seed, platform and run time of a reproduction."""
    import jax

    from .. import __version__

    return {
        "ehra_version": __version__,
        "git": _git_commit(),
        "study": study.id,
        "study_version": study.version,
        "study_source": study.source,
        "seed": study.seed,
        "case_seeds": study.case_seeds(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "jobs": jobs,
        "started_utc": started,
        "run_time_s": round(wall_s, 3),
        "command": " ".join(["ehra"] + sys.argv[1:]) if sys.argv and "ehra" in Path(sys.argv[0]).name else None,
    }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# what `ehra reproduce` writes into its folder (a folder holding other files is refused)
REPRODUCE_FILES = ("table1.csv", "table1.md", "claims.json", "report.html", "manifest.json", "signals", "*.png", "*.svg",
                   "table1_tuned.csv", "table1_tuned.md", "claims_tuned.json", "seeds.csv", "stats.csv", "stats.md")


def reproduce(
    study: ReproductionStudy | str = "ehra-paper-v1",
    out="out/reproduce",
    *,
    jobs: int = 1,
    progress: bool = True,
    save_signals: bool = False,
    cache_dir=None,
    gains="tuned",
    seeds: int = 1,
) -> dict:
    """Run ``study`` and write table, figures, claims, report and manifest into ``out``.

    Parameters
    ----------
    study : ReproductionStudy or str
        A study or a packaged id / TOML path.
    out : path
        Output folder (created).
    jobs : int
        Worker processes (1: run in this process).
    progress : bool
        Show a progress bar on stderr.
    save_signals : bool
        Also write every signal of every run at full rate (``signals/<case>_<controller>.npz``).
    cache_dir : path or False, optional
        JAX persistent compilation cache folder; ``False``: none (a cold run); ``None``:
        the setting of this process.
    gains : str, path or None
        Gain sets of the second, equal-budget table (``table1_tuned.*``): ``"tuned"``
        (the shipped tuned gains of the study's rig, :mod:`ehra.tune.shipped`), a folder
        of gains files, or ``None`` / ``"none"`` (only the defaults table).
    seeds : int
        ``>= 2``: also every (case, controller, gain set) over that many seeds, with
        bootstrap CIs and paired win rates (``seeds.csv``, ``stats.csv``, ``stats.md``;
        :mod:`ehra.studies.fair`).

    Returns
    -------
    dict
        ``rows`` (table1 rows), ``claims``, ``files`` (written, relative to ``out``),
        ``provenance``.
    """
    from ..report import figures as figs
    from ..report import html as html_report

    if not isinstance(study, ReproductionStudy):
        study = load_study(study)
    if not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs = {jobs!r}: expected a positive integer")
    from .._atomic import atomic_dir, check_out_dir

    if not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"seeds = {seeds!r}: expected a positive integer")
    from . import fair

    tuned_sets, study_t = fair.tuned_study(study, gains)  # before any simulation: a missing file fails now
    out = check_out_dir(out, "out", owned=REPRODUCE_FILES)  # before any simulation
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    cells = run_study(study, jobs=jobs, progress=progress, keep_signals=save_signals, cache_dir=cache_dir,
                      also=study_t)
    cells, cells_t = cells if study_t is not None else (cells, None)
    sim_s = time.perf_counter() - t0
    seed_df = None
    if seeds >= 2:
        sets = {"default": {}} if study_t is None else {"default": {}, "tuned": tuned_sets}
        seed_df = fair.run_seeds(study, sets, seeds, progress=progress)
    # a failed run is an unhealthy one; poor_tracking (healthy, not tracking) is marked in the tables
    bad = [f"{c.case}/{c.controller}: {c.message}" for c in cells if c.status not in HEALTHY_STATUSES]
    rows = table_rows(study, cells)
    files: list[str] = []

    def wrote(name):
        files.append(name)

    # every file goes into a temporary sibling folder, the manifest last; the folder is
    # swapped into place only when complete (ehra._atomic)
    with atomic_dir(out, "out", owned=REPRODUCE_FILES) as tmp:
        write_csv(tmp / "table1.csv", rows)
        wrote("table1.csv")
        (tmp / "table1.md").write_text(table_markdown(study, rows))
        wrote("table1.md")
        claims = build_claims(study, cells, rows)
        write_json(tmp / "claims.json", claims)
        wrote("claims.json")
        if save_signals:
            (tmp / "signals").mkdir(exist_ok=True)
            for c in cells:
                name = f"signals/{c.case}_{c.controller}.npz"
                np.savez_compressed(tmp / name, **c.signals)
                wrote(name)
        figures = figs.study_figures(study, cells, tmp)
        for f in figures:
            wrote(f["file"])
        notes = honesty_notes(study, rows, cells)
        tuned = None
        if study_t is not None:
            tuned = fair.write_tuned(tmp, study, study_t, cells, cells_t, gains)
            files.extend(tuned["files"])
        stats_md = ""
        if seed_df is not None:
            files.extend(fair.write_seed_stats(tmp, study, seed_df, seeds))
            stats_md = (tmp / "stats.md").read_text()
        wall = time.perf_counter() - t0
        prov = provenance(study, jobs, wall, started)
        prov["simulation_s"] = round(sim_s, 3)
        prov["per_run_wall_s"] = {f"{c.case}/{c.controller}": round(c.wall_s, 3) for c in cells}
        prov["failed_runs"] = bad + ([] if cells_t is None else
                                     [f"tuned {c.case}/{c.controller}: {c.message}" for c in cells_t
                                      if c.status not in HEALTHY_STATUSES])
        if tuned is not None:
            prov["tuned_gains"] = tuned["source"]
        prov["seeds"] = seeds
        html = html_report.render(
            study=study, rows=rows, claims=claims, figures=figures, notes=notes, provenance=prov, out=tmp,
            table_md=(tmp / "table1.md").read_text(), tuned=tuned, stats_md=stats_md,
        )
        (tmp / "report.html").write_text(html, encoding="utf-8")
        wrote("report.html")
        manifest = {
            "ehra_reproduce": 1,
            "study": study.resolved(),
            "provenance": prov,
            "files": [{"path": f, "bytes": (tmp / f).stat().st_size, "sha256": _sha256(tmp / f)} for f in files],
        }
        write_json(tmp / "manifest.json", manifest)
    return {"rows": rows, "claims": claims, "files": files + ["manifest.json"], "provenance": prov, "notes": notes,
            "tuned": tuned, "seeds": seed_df}


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------
