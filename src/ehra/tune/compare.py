"""``ehra compare``: tune every listed controller the same way on the user's rig, then
compare defaults and tuned gains on held-out scenarios, with the uncertainty.

One **cell** is (controller, tuning repeat ``r``): :func:`ehra.tune.tune` with the
comparison's settings and tuning seed ``seed + r`` (the same budget, optimiser, search
space rule, constraints and training scenarios for every controller), then the tuned
gains (and, for ``r = 0``, the defaults) on the held-out set. Cells are written to the
work folder as they finish (the tuning's own history after every generation), so a
killed compare run again with the same settings continues where it stopped and ends
with the same numbers (everything is seeded; :func:`compare` checks the settings).

**Training scenarios from the rig file** (:func:`training_settings`): sines at the
frequency of the file's reference (0.5 Hz when it has none) with amplitudes over
``[0.4 A, 2 A]`` (``A`` its amplitude; ``[0.2, 1.0]`` rad when it has none, which is
that rule for the paper's 0.5-rad sine), the top capped by the rig's speed under its
load (:func:`ehra.tune.scenarios.loaded_speed`): the fastest training sine peaks at
no more than half of it (:data:`ehra.tune.scenarios.SPEED_SHARE`, the tuner's cap),
or at the file's reference's own peak speed where that is faster, up to
:data:`MAX_SPEED_SHARE` (90 %) of the loaded speed; so the training runs span the
operating speeds of the file's reference and leave the controller speed to correct
errors on the rig. Their disturbances are the tuner's own
(load steps of 25-75 % of the file's nominal load ``[rig.load]``, sinusoidal torque,
noise, leakage drift: :func:`ehra.tune.scenarios.training_set`): the file's
``[disturbance]`` is kept for the held-out set, so the tuning does not see the exact
disturbance it is judged on.

**Held out** (:func:`heldout_set`): the study cases feasible on the rig (a case whose
reference is faster than the pump allows is left out and listed) under the paper's
disturbance compressed to ``eval_duration``, and, when a rig file gives a reference,
its own scenario as the case ``config`` (its reference and disturbance); ``eval_seeds``
seeds each, from the evaluation stream, checked disjoint from every repeat's training
and acceptance scenarios.

**Score and uncertainty** (:func:`rank`): a controller's score is the mean held-out
RMSE [rad] over the cases; its unit of replication is (tuning repeat, evaluation
seed), so with ``R`` repeats and ``S`` seeds it has ``R S`` scores, whose mean and 95 %
Student-t interval the report gives. Two controllers' difference is **resolved** when
the 95 % t-interval of their paired differences (same repeat index and seed) excludes
zero, else a **tie**. The verdict of each run is ``ehra.verdict``'s status (as the
tuner's constraints read it), reported per controller; no pass/fail rule is added here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from functools import partial
from pathlib import Path

import numpy as np

from .._pool import dask_client, progress_bar, run_tasks
from ..controllers import BUILTIN_CONTROLLERS
from ..errors import ConfigError
from ..scenario import Scenario
from .comparereport import write_report
from .optimise import TuneSettings
from .scenarios import SPEED_SHARE, loaded_speed, speed_capped_amplitude

__all__ = ["CompareSettings", "compare", "training_settings", "heldout_set", "rank", "CONTROLLERS"]

CONTROLLERS = BUILTIN_CONTROLLERS  # the default: every built-in controller
AMPLITUDE_SPAN = (0.4, 2.0)
MAX_SPEED_SHARE = 0.9
"""Largest share of the loaded speed a training sine may reach (a fast rig-file reference)."""
WORK_FORMAT = "ehra-compare-work-v1"


@dataclasses.dataclass(frozen=True)
class CompareSettings:
    """Everything that defines a comparison.

    Attributes
    ----------
    controllers : tuple of str
    budget, popsize : int
        Per tuning (:class:`ehra.tune.TuneSettings`).
    repeats : int
        Tuning seeds per controller (``seed, seed + 1, ...``).
    seed : int
        First tuning seed; also the seed of the held-out scenarios.
    eval_seeds : int
        Held-out seeds per case.
    eval_duration : float
        Length of a held-out run [s].
    cases : tuple of str
        Study cases of the held-out set (those infeasible on the rig are left out).
    train_duration, accept_duration : float
    optimiser, space : str
    delay_steps : int
        The rig's extra transport delay [control steps] (the rig file's
        ``delay_steps``): every training, acceptance and held-out run has it.
    """

    # the tuning's own settings default to ehra tune's (TuneSettings), stated once
    controllers: tuple = CONTROLLERS
    budget: int = TuneSettings.budget
    popsize: int = TuneSettings.popsize
    repeats: int = 1
    seed: int = TuneSettings.seed
    eval_seeds: int = 3
    eval_duration: float = 10.0
    cases: tuple = ("sinusoidal", "chirp", "multistep", "sawtooth")
    train_scenarios: int = TuneSettings.train_scenarios
    train_duration: float = TuneSettings.train_duration
    accept_duration: float = TuneSettings.accept_duration
    optimiser: str = TuneSettings.optimiser
    space: str = TuneSettings.space
    delay_steps: int = TuneSettings.delay_steps

    def __post_init__(self):
        from ..controllers import get_controller
        from ..references import CASES

        if not self.controllers:
            raise ConfigError("controllers = (): expected at least one controller")
        for c in self.controllers:
            get_controller(c)  # names the registered ones on a typo
        if len(set(self.controllers)) != len(self.controllers):
            raise ConfigError(f"controllers = {list(self.controllers)}: expected each once")
        if not isinstance(self.repeats, int) or self.repeats < 1:
            raise ConfigError(f"repeats = {self.repeats!r}: expected a positive integer")
        if not isinstance(self.eval_seeds, int) or not 1 <= self.eval_seeds <= 64:
            raise ConfigError(f"eval_seeds = {self.eval_seeds!r}: expected an integer in [1, 64]")
        if not (isinstance(self.eval_duration, (int, float)) and self.eval_duration > 0):
            raise ConfigError(f"eval_duration = {self.eval_duration!r} s: expected a positive number")
        bad = [c for c in self.cases if c not in CASES]
        if bad:
            raise ConfigError(f"cases {bad}: expected names from {list(CASES)}")

    def tune_settings(self, rig, reference, repeat: int):
        """The :class:`ehra.tune.TuneSettings` of repeat ``repeat`` (tuning seed ``seed + repeat``)."""
        freq, amp = training_settings(rig, reference)  # already speed-capped: no second cap
        return TuneSettings(budget=self.budget, popsize=self.popsize, seed=self.seed + repeat,
                            train_scenarios=self.train_scenarios, train_duration=self.train_duration,
                            train_frequency=freq, train_amplitude=amp, train_speed_share=None,
                            accept_duration=self.accept_duration,
                            optimiser=self.optimiser, space=self.space, delay_steps=self.delay_steps)


def training_settings(rig, reference=None) -> tuple[float, tuple[float, float]]:
    """``(frequency [Hz], (a_lo, a_hi) [rad])`` of the training sines (module docstring)."""
    freq = getattr(reference, "frequency", None)
    amp = getattr(reference, "amplitude", None)
    try:
        freq = float(np.asarray(freq)) if freq is not None else 0.5
        amp = float(np.asarray(amp)) if amp is not None else None
    except (TypeError, ValueError):  # a reference whose amplitude is not a number
        freq, amp = 0.5, None
    if not (math.isfinite(freq) and freq > 0):
        freq = 0.5
    lo, hi = (0.2, 1.0) if amp is None or not amp > 0 else (AMPLITUDE_SPAN[0] * amp, AMPLITUDE_SPAN[1] * amp)
    share = SPEED_SHARE
    if amp is not None and amp > 0:  # cover the file's reference speed, within MAX_SPEED_SHARE
        share = max(share, min(MAX_SPEED_SHARE, 2 * math.pi * freq * amp / loaded_speed(rig)))
    lo, hi = speed_capped_amplitude(rig, freq, (lo, hi), share)
    return freq, (float(lo), float(hi))


def _infeasible(reference, rig, duration) -> str:
    from ..errors import ReferenceSpecError
    from ..references import check_feasible

    try:
        check_feasible(reference, rig, duration)
    except ReferenceSpecError as exc:
        return str(exc).replace(" (pass allow_infeasible=True to run it anyway)", "")
    return ""


def heldout_set(rig, settings: CompareSettings, reference=None, disturbance=None) -> tuple[dict, list]:
    """``({case: [Scenario]}, [(case, why left out)])`` (module docstring)."""
    from .scenarios import evaluation_set

    ev = evaluation_set(rig, settings.eval_seeds, settings.eval_duration, settings.seed, settings.cases,
                        delay_steps=settings.delay_steps)
    left = []
    for case in list(ev):
        why = _infeasible(ev[case][0].reference, rig, settings.eval_duration)
        if why:
            left.append((case, why))
            del ev[case]
    if reference is not None:
        seeds = [s.seed for s in next(iter(evaluation_set(rig, settings.eval_seeds, settings.eval_duration,
                                                          settings.seed, ("sinusoidal",)).values()))]
        why = _infeasible(reference, rig, settings.eval_duration)
        if why:
            left.append(("config", why))
        else:
            ev["config"] = [Scenario(rig=rig, reference=reference, disturbance=disturbance, gains=None,
                                     duration=float(settings.eval_duration), seed=s,
                                     delay_steps=settings.delay_steps) for s in seeds]
    if not ev:
        raise ConfigError(f"no held-out case is feasible on this rig: {left}")
    return ev, left


# --- work folder (resume) ---------------------------------------------------------


def _fingerprint(settings: CompareSettings, rig, reference, disturbance) -> dict:
    from .. import __version__
    from ..params import to_dict
    from .gainsfile import rig_hash

    return json.loads(json.dumps({
        "format": WORK_FORMAT, "ehra_version": __version__, "settings": dataclasses.asdict(settings),
        "rig_sha256": rig_hash(rig),
        "reference": None if reference is None else {"kind": type(reference).__name__, **to_dict(reference)},
        "disturbance": None if disturbance is None else to_dict(disturbance),
    }, default=str))


def _open_work(work: Path, fp: dict) -> None:
    work.mkdir(parents=True, exist_ok=True)
    path = work / "compare.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError as exc:
            raise ConfigError(f"{path} is not a readable compare record ({exc}): remove {work}") from None
        if old != fp:
            diff = sorted(k for k in set(old) | set(fp) if old.get(k) != fp.get(k))
            raise ConfigError(f"{work} holds a comparison with other settings (differs in {diff}): "
                              f"remove it or use another --out")
        return
    from .._atomic import write_text

    write_text(path, json.dumps(fp, indent=2))


def _cell_name(controller: str, repeat: int) -> str:
    return f"{controller}-r{repeat}"


def _run_cell(controller, repeat, settings, rig, plant, reference, evaluation, work: Path, progress: bool):
    """Tune one (controller, repeat) and score it on the held-out set; writes
    ``work/cells/<cell>.json`` and ``.csv`` (atomically, last)."""
    from .._atomic import write_text
    from .gainsfile import write_gains
    from .objective import evaluate_heldout
    from .optimise import TuningRejected, tune

    name = _cell_name(controller, repeat)
    st = dataclasses.replace(settings.tune_settings(rig, reference, repeat), plant=plant)
    t0 = time.perf_counter()
    rejected = ""
    try:
        res = tune(controller, rig, st, out=work / "tune" / name, progress=progress)
    except TuningRejected as exc:  # no candidate held over the long horizon: the defaults are scored
        res, rejected = exc.result, str(exc)
        res = dataclasses.replace(res, gains=res.default_gains, objective=res.default_objective)
    tune_wall = time.perf_counter() - t0
    sets = {"tuned": res.gains} if repeat else {"default": res.default_gains, "tuned": res.gains}
    df = evaluate_heldout(controller, sets, evaluation, rig, plant=plant, duration=settings.eval_duration,
                          constraints=st.constraints)
    df.insert(0, "repeat", repeat)
    df.insert(0, "controller", controller)
    hist = res.history[res.history.generation >= 0].sort_values("evaluation")
    curve = hist.objective.where(hist.feasible).cummin()
    info = {
        "controller": controller, "repeat": repeat, "tune_seed": st.seed,
        "gains": {f.name: float(getattr(res.gains, f.name)) for f in res.fields},
        "default_gains": {f.name: float(getattr(res.default_gains, f.name)) for f in res.fields},
        "bounds": {f.name: [f.lo, f.hi, f.scale, f.of] for f in res.fields},
        "train_default_rad": res.default_objective, "train_tuned_rad": res.objective,
        "evaluations": res.evaluations, "invalid": res.invalid,
        "feasible_share": float(hist.feasible.mean()), "accept_tried": res.accept_rank,
        "rejected": rejected, "tune_wall_s": tune_wall,
        "curve": [None if not np.isfinite(v) else float(v) for v in curve.to_numpy()],
    }
    cells = work / "cells"
    cells.mkdir(exist_ok=True)
    write_gains(cells / f"{name}.toml", controller, res.gains, preset=rig.preset,
                tuning={"budget": st.budget, "seed": st.seed, "optimiser": st.optimiser, "space": st.space,
                        "train_objective_rad": res.objective, "invalid_candidates": res.invalid},
                header=f"ehra compare: {controller}, tuning repeat {repeat} (seed {st.seed})",
                rig=rig, training=st.training_set(rig))
    write_text(cells / f"{name}.json", json.dumps(info, indent=2))
    write_text(cells / f"{name}.csv", df.to_csv(index=False))  # last: the cell is done
    return name


def _run_cell_task(args, cell):
    """:func:`_run_cell` of ``cell = (controller, repeat)`` (a task of :func:`ehra._pool.run_tasks`)."""
    return _run_cell(*cell, *args, progress=False)


def _cell_done(work: Path, name: str) -> bool:
    return all((work / "cells" / f"{name}.{ext}").is_file() for ext in ("csv", "json", "toml"))


# --- statistics ---------------------------------------------------------------


def _t_interval(x) -> tuple[float, float, float]:
    from scipy import stats

    x = np.asarray(x, float)
    m = float(np.mean(x))
    if len(x) < 2:
        return m, math.nan, math.nan
    h = float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / math.sqrt(len(x)))
    return m, m - h, m + h


def unit_scores(runs, gains: str = "tuned"):
    """Per (controller, repeat, seed): the mean held-out RMSE over the cases [rad]."""
    d = runs[runs.gains == gains]
    return d.groupby(["controller", "repeat", "seed"]).rmse_rad.mean().rename("score").reset_index()


def rank(runs, gains: str = "tuned"):
    """Ranking table (best first): ``controller, mean, lo, hi, n`` and, against the next
    one down, ``vs_next`` (``resolved`` / ``tie``), ``diff_lo, diff_hi`` (95 % t-interval of
    the paired differences next - this [rad])."""
    import pandas as pd

    u = unit_scores(runs, gains)
    rows = []
    for c, g in u.groupby("controller"):
        m, lo, hi = _t_interval(g.score)
        rows.append({"controller": c, "mean_rad": m, "lo_rad": lo, "hi_rad": hi, "n": len(g)})
    tab = pd.DataFrame(rows).sort_values("mean_rad", kind="stable").reset_index(drop=True)
    piv = u.pivot_table(index=["repeat", "seed"], columns="controller", values="score")
    vs, dlo, dhi = [], [], []
    for i in range(len(tab)):
        if i + 1 == len(tab):
            vs.append(""), dlo.append(math.nan), dhi.append(math.nan)
            continue
        a, b = tab.controller[i], tab.controller[i + 1]
        d = (piv[b] - piv[a]).dropna()
        _, lo, hi = _t_interval(d)
        vs.append("resolved" if np.isfinite(lo) and (lo > 0 or hi < 0) else "tie")
        dlo.append(lo), dhi.append(hi)
    tab["vs_next"], tab["diff_lo_rad"], tab["diff_hi_rad"] = vs, dlo, dhi
    tab.insert(0, "rank", np.arange(1, len(tab) + 1))
    return tab


# --- the comparison -------------------------------------------------------------


def compare(rig, settings: CompareSettings = CompareSettings(), *, out, work=None, plant: str = "hifi",
            reference=None, disturbance=None, config_path: str | None = None, jobs: int = 1,
            scheduler: str | None = None, progress: bool = True, callback=None):
    """Run the comparison (module docstring) and write the report folder ``out``.

    Parameters
    ----------
    rig : Rig
    settings : CompareSettings
    out : path-like
        Report folder, written atomically (:mod:`ehra._atomic`): complete or untouched.
    work : path-like, optional
        Work folder of the cells (resume); default the hidden sibling ``.<out>.ehra-compare-work``.
        Removed after a complete report unless it was given.
    reference, disturbance : optional
        The rig file's scenario (training amplitudes, the held-out case ``config``).
    config_path : str, optional
        The rig file, for the replay commands.
    jobs : int
        Cells run in parallel worker processes (``ehra._pool``).
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://HOST:PORT``, ``tls://...``): the cells run on
        its workers instead (``jobs`` then does not apply). Each cell writes its results
        to the work folder, so the workers must see it (one machine, or a shared file
        system); a cell that did not finish is run again by the next call.
    callback : callable, optional
        ``callback(cell_name)`` after each finished cell (tests interrupt here).

    Returns
    -------
    dict
        ``ranking`` (DataFrame), ``runs`` (DataFrame), ``out`` (Path).
    """
    import pandas as pd

    from .._atomic import check_out_dir
    from .optimise import acceptance_scenarios
    from .scenarios import check_disjoint

    out = check_out_dir(out, "--out", owned=REPORT_FILES)
    if not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs = {jobs!r}: expected a positive integer")
    explicit_work = work is not None
    work = Path(work) if explicit_work else out.absolute().parent / f".{out.name}.ehra-compare-work"
    evaluation, left_out = heldout_set(rig, settings, reference, disturbance)
    for r in range(settings.repeats):  # before any work: the held-out set is never trained on
        st = settings.tune_settings(rig, reference, r)
        check_disjoint(st.training_set(rig), evaluation)
        if st.accept_duration > 0:
            check_disjoint(acceptance_scenarios(rig, st), evaluation)
    client = dask_client(scheduler) if scheduler else None  # before anything is written
    try:
        _open_work(work, _fingerprint(settings, rig, reference, disturbance))
        cells = [(c, r) for c in settings.controllers for r in range(settings.repeats)]
        todo = [(c, r) for c, r in cells if not _cell_done(work, _cell_name(c, r))]
        bar = progress_bar(len(cells), "compare", unit="cell", initial=len(cells) - len(todo), enabled=progress)
        t0 = time.perf_counter()
        cell = partial(_run_cell_task, (settings, rig, plant, reference, evaluation, work))
        key = None if client is None else (lambda t: f"ehra-compare-{_cell_name(*t)}-{time.time_ns()}")
        try:
            for _, name in run_tasks(cell, todo, jobs, client=client, key=key):
                if bar is not None:
                    bar.set_postfix(last=name)
                    bar.update(1)
                if callback is not None:
                    callback(name)
        finally:
            if bar is not None:
                bar.close()
    finally:
        if client is not None:
            client.close()
    wall = time.perf_counter() - t0
    runs = pd.concat([pd.read_csv(work / "cells" / f"{_cell_name(c, r)}.csv") for c, r in cells], ignore_index=True)
    infos = {_cell_name(c, r): json.loads((work / "cells" / f"{_cell_name(c, r)}.json").read_text()) for c, r in cells}
    ranking = write_report(out, work, settings, rig, plant, runs, infos, evaluation, left_out, config_path, wall,
                           ranking=rank(runs, "tuned"), ranking_default=rank(runs, "default"), owned=REPORT_FILES)
    if not explicit_work:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return {"ranking": ranking, "runs": runs, "out": out}


REPORT_FILES = ("report.md", "report.html", "ranking.csv", "runs.csv", "cells.csv", "budget_curve.csv",
                "budget.png", "margins.csv", "replay", "gains", "manifest.json", "summary.json")
