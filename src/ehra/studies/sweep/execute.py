"""Running a study: one chunk as one vmapped program, the local process pool or a
Dask cluster, resume, retries.

Part of :mod:`ehra.studies.sweep` (see its docstring for the study layout).
"""

from __future__ import annotations

import math
import os
import sys
import time
import warnings
from concurrent.futures.process import BrokenProcessPool
from functools import partial
from pathlib import Path

import numpy as np

from ..._pool import dask_client, run_tasks
from ...controllers import get_controller
from ...errors import ConfigError, EhraError
from .spec import STATUS_FAILED, STATUS_OK, SweepStudy
from .scenarios import Chunk, build_scenario, plan_chunks, scenario_table
from .store import (
    _chunk_file,
    _columns,
    _prepare_out,
    _results_dir,
    _write_chunk,
    chunk_problem,
    read_results,
    study_lock,
)


def _enable_compile_cache():
    from ..._cache import ensure_compilation_cache

    ensure_compilation_cache()


def _clean(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


def run_chunk(study: SweepStudy, chunk: Chunk) -> list[dict]:
    """Run one chunk and return its result rows (one per scenario).

    A simulated row's ``status`` and ``reason`` are :func:`row_status`'s (``ok`` only
    when the verdict is ``ok``; ``poor_tracking``; ``failed``: non-finite state,
    unhealthy verdict, non-finite score, max |e| over ``study.fail_error_rad``);
    scenarios whose parameters are invalid are failed without being simulated.

    Returns
    -------
    list of dict
        Scenario columns, ``controller``, ``chunk``, ``status``, ``reason``,
        ``first_bad_step`` and every score of :data:`ehra.metrics.METRIC_NAMES`.
    """
    import ehra  # noqa: F401  (float64 in a fresh worker)

    from ...metrics import METRIC_NAMES
    from ...sim import simulate_batch

    _enable_compile_cache()
    spec = get_controller(chunk.controller)
    ctrl = chunk.controller
    built, bad = [], {}
    # (design rig, gains, period) -> (the objects, None or the failure): one design per
    # distinct design (the objects are held so that their ids stay theirs)
    designed: dict = {}
    for i, row in enumerate(chunk.rows):
        try:
            sc = build_scenario(study, row, ctrl)  # a Scenario: the base with this row's values
        except EhraError as exc:
            bad[i] = f"invalid parameters: {exc}"
            continue
        design = study.design_rig(sc)
        period = getattr(sc.reference, "period", None)
        key = (id(design), id(sc.gains), None if period is None else float(period))
        if key not in designed:
            try:  # the controller design of this scenario (a drawn bound above its upper bound, ...)
                spec.make_params(design, sc.gains, None if period is None else float(period))
                failure = None
            except (MemoryError, RecursionError):
                raise
            except Exception as exc:
                failure = f"controller design failed: {type(exc).__name__}: {exc}"
            designed[key] = ((design, sc.gains), failure)
        if designed[key][1] is not None:
            bad[i] = designed[key][1]
            continue
        built.append((i, sc))
    out_rows = []
    metrics = {}
    fbs = {}
    sim_error = None
    if built:
        members = list(built) + [built[-1]] * (chunk.shape - len(built))
        scen = [b for _, b in members]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                # the chunk's Scenarios share plant, duration and delay (plan_chunks); a sweep
                # scores every row it can run, a reference faster than the pump included
                run_wide = dict(controller=ctrl, plant=study.plant, duration=study.duration,
                                delay_steps=chunk.delay_steps, store_every=1, allow_infeasible=True)
                res = simulate_batch(
                    [s.replace(**run_wide) for s in scen],
                    signals=(),  # scores and final states only: memory independent of the horizon
                    design_rigs=[study.design_rig(s) for s in scen],
                )
            dt = float(res.meta["sample_time"])
            for j, (i, _) in enumerate(built):
                metrics[i] = {k: float(np.asarray(res.metrics[k])[j]) for k in METRIC_NAMES}
                fbs[i] = (int(np.asarray(res.first_bad_step)[j]), dt, res.verdict[j])
        except (MemoryError, RecursionError):
            raise
        except Exception as exc:  # deterministic for these inputs: every member is a failed row
            sim_error = f"simulation failed: {type(exc).__name__}: {exc}"
    for i, row in enumerate(chunk.rows):
        rec = {k: _clean(v) for k, v in row.items()}
        rec["controller"] = chunk.controller
        rec["chunk"] = chunk.id
        reason = bad.get(i) or (sim_error if i not in metrics else None)
        if reason is None:
            try:
                m = metrics[i]
                k_bad, dt, verdict = fbs[i]
                status, reason = row_status(verdict, k_bad, dt, m, study.fail_error_rad)
                rec.update(status=status, reason=reason, first_bad_step=k_bad)
                rec.update(m)
            except Exception as exc:  # scoring: still one failed row
                reason = f"scoring failed: {type(exc).__name__}: {exc}"
        if rec.get("status") is None:
            rec.update(status=STATUS_FAILED, reason=reason, first_bad_step=-1)
            rec.update({k: float("nan") for k in METRIC_NAMES})
        out_rows.append(rec)
    return out_rows


def row_status(verdict, first_bad_step: int, dt: float, scores: dict, fail_error_rad: float) -> tuple[str, str]:
    """``(status, reason)`` of a simulated row: the verdict's rule (:mod:`ehra.verdict`),
    then the sweep's own checks.

    ``ok`` only when the verdict is ``ok`` (healthy *and* tracking) and every score is
    finite and max |e| is within ``fail_error_rad``; ``poor_tracking`` (the verdict's
    status, its message the reason) for a healthy run that does not track; ``failed``
    (:data:`STATUS_FAILED`, with the reason) for a non-finite state, an unhealthy
    verdict, a non-finite score or a run-away. Every simulated row keeps its scores.
    """
    reason = ""
    if first_bad_step >= 0:
        reason = f"non-finite state at step {first_bad_step} (t = {first_bad_step * dt:.6g} s)"
    elif not verdict.healthy:
        reason = verdict.message
    elif not all(math.isfinite(v) for v in scores.values()):
        reason = "non-finite score: " + ", ".join(k for k, v in scores.items() if not math.isfinite(v))
    elif scores["max_abs_err_rad"] > fail_error_rad:
        reason = (
            f"max |e| = {scores['max_abs_err_rad']:.4g} rad exceeds fail_error_rad = "
            f"{fail_error_rad:.4g} rad (ran away)"
        )
    if reason:
        return STATUS_FAILED, reason
    if not verdict.ok:  # healthy but not tracking: not ok (the verdict's status and message)
        return verdict.status, verdict.message
    return STATUS_OK, ""


def _worker_init():
    import ehra  # noqa: F401  (float64 in a fresh worker)

    _enable_compile_cache()


class _Progress:
    def __init__(self, total, initial, desc, enabled):
        self.bar = None
        if enabled:
            from ..._pool import progress_bar

            self.bar = progress_bar(total, desc, initial=initial, terminal_only=True)
        self.failed = 0

    def update(self, rows):
        self.failed += sum(r["status"] == STATUS_FAILED for r in rows)
        if self.bar is not None:
            self.bar.update(len(rows))
            self.bar.set_postfix(failed=self.failed)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_study(
    study: SweepStudy,
    out,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    retries: int = 1,
    log=None,
):
    """Run (or resume) ``study`` into directory ``out`` and return the results table.

    Parameters
    ----------
    study : SweepStudy
    out : path
        Output directory: ``study.json``, ``scenarios.parquet``, ``results/`` (one
        Parquet file per finished chunk, recording the study hash, ehra version and a
        checksum of its rows), ``.lock`` (one writer at a time).
    jobs : int, optional
        Worker processes (default: the number of CPUs; 1 runs in this process).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://HOST:PORT`` or
        ``tls://HOST:PORT``); overrides ``jobs``.
    progress : bool
        Show a tqdm progress bar (runs done, rate, time left) on a terminal.
    retries : int
        How often to restart a broken worker pool (a killed worker) before giving up.
    log : callable, optional
        Where to print messages (default: stderr).

    Returns
    -------
    pandas.DataFrame
        :func:`read_results` of ``out`` (one row per scenario x controller). A scenario
        that fails anywhere (parameters, controller design, simulation, scoring) is a
        ``failed`` row with its reason.

    Raises
    ------
    ConfigError
        ``out`` holds another study's results, is locked by another writer, or the
        scheduler is unreachable.
    SimulationError
        Some chunks could not be run at all (a worker died repeatedly, or a Dask task
        was lost); the others are kept; rerun to retry them.
    KeyboardInterrupt, ehra._pool.Terminated
        After saving every finished chunk and stopping the workers (rerun to resume).
    """
    from ...errors import SimulationError

    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file: expected a study folder")
    table = scenario_table(study)
    chunks = plan_chunks(study, table)
    client = dask_client(scheduler) if scheduler else None  # before anything is written
    try:
        existed = out.exists()
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            from ..._atomic import OutputError, describe_os_error

            raise OutputError(f"--out {str(out)!r}: cannot create it ({describe_os_error(exc)})") from None
        try:
            with study_lock(out):
                _prepare_out(study, out, table)
                return _run_locked(study, out, table, chunks, client, jobs, progress, retries, log, SimulationError)
        except EhraError as exc:
            from ..._atomic import OutputError

            kept = list(_results_dir(out).glob("chunk-*")) if out.is_dir() else []
            if not existed and not kept:  # a failed start leaves nothing behind
                import shutil

                shutil.rmtree(out, ignore_errors=True)
                if isinstance(exc, OutputError):
                    raise OutputError(f"{exc}; no chunk had finished: nothing was left in {str(out)!r}") from None
            elif isinstance(exc, OutputError):
                raise OutputError(f"{exc}; the {len(kept)} finished chunk(s) are kept in {str(out)!r}: rerun the same "
                                  "command to resume") from None
            raise
    finally:
        if client is not None:
            client.close()


def _run_locked(study, out, table, chunks, client, jobs, progress, retries, log, SimulationError):
    columns = _columns(study)
    todo, redo = [], {}
    for c in chunks:
        f = _chunk_file(out, c.id)
        if not f.exists():
            todo.append(c)
            continue
        why = chunk_problem(f, c.id, len(c.rows), study.hash)
        if why is not None:
            redo.setdefault(why.split(" (")[0], []).append(c.id)
            todo.append(c)
    if redo:
        log("redoing chunks that cannot be reused: " + "; ".join(f"{len(v)} {k}" for k, v in redo.items()))
    n_runs = len(table) * len(study.controllers)
    done_runs = sum(len(c.rows) for c in chunks if c not in todo)
    if done_runs:
        log(f"resuming {study.name}: {len(chunks) - len(todo)} of {len(chunks)} chunks already done")
    bar = _Progress(n_runs, done_runs, study.name, progress)
    errors: dict[str, str] = {}
    t0 = time.perf_counter()

    def finished(chunk, rows):
        _write_chunk(out, chunk, rows, columns, study.hash)
        bar.update(rows)

    from ..._pool import Terminated

    try:
        if client is not None:
            _run_dask(study, todo, client, finished, errors)
        elif (jobs or os.cpu_count() or 1) <= 1 or len(todo) <= 1:
            _enable_compile_cache()
            for chunk in todo:
                finished(chunk, run_chunk(study, chunk))
        else:
            _run_pool(study, todo, jobs or os.cpu_count(), finished, errors, retries, log)
    except (KeyboardInterrupt, Terminated):
        bar.close()
        n_done = sum(_chunk_file(out, c.id).exists() for c in chunks)
        log(f"stopped: {n_done} of {len(chunks)} chunks saved in {out}; run the same command again to resume")
        raise
    bar.close()
    if errors:
        first = next(iter(errors.items()))
        raise SimulationError(
            f"{len(errors)} of {len(chunks)} chunks could not be run (first: {first[0]}: {first[1]}); "
            f"the other chunks are saved in {out}; rerun to retry"
        )
    log(f"{study.name}: {n_runs} runs in {out} ({time.perf_counter() - t0:.1f} s this session)")
    return read_results(out)


def _run_pool(study, todo, jobs, finished, errors, retries, log):
    """The chunks on the process pool (:func:`ehra._pool.run_tasks`); a pool whose worker
    died is restarted for the unfinished chunks, up to ``retries`` times."""
    pending = list(todo)
    attempt = 0
    while pending:
        broken = []
        for chunk, rows in run_tasks(partial(run_chunk, study), pending, min(jobs, len(pending)),
                                     initializer=_worker_init, catch=True):
            if isinstance(rows, BrokenProcessPool):
                broken.append(chunk)
            elif isinstance(rows, Exception):  # not a scenario failure (those are rows): retry on a rerun
                errors[chunk.id] = f"{type(rows).__name__}: {rows}"
            else:
                finished(chunk, rows)
        pending = broken
        if pending:
            attempt += 1
            if attempt > retries:
                for c in pending:
                    errors[c.id] = "a worker process died (BrokenProcessPool)"
                return
            log(f"a worker process died; restarting the pool for {len(pending)} unfinished chunks")


def _run_dask(study, todo, client, finished, errors):
    for chunk, rows in run_tasks(partial(run_chunk, study), todo, client=client, catch=True,
                                 key=lambda c: f"ehra-{study.hash}-{c.id}-{time.time_ns()}"):
        if isinstance(rows, Exception):
            errors[chunk.id] = f"{type(rows).__name__}: {rows}"
        else:
            finished(chunk, rows)
