"""``tune``: equal-budget CMA-ES over a controller's tunable gains, resumable.

One tuning spends ``budget`` closed-loop evaluations (one evaluation = one candidate gain
set run on every training scenario, plus its delayed check runs), the same for every
controller: ``budget / popsize`` generations of CMA-ES (the ``cmaes`` package) in the
normalised box ``[0, 1]^d`` of :mod:`ehra.tune.space`, started at the controller's
default gains. Each generation is scored as one batch by
:func:`ehra.tune.objective.evaluate_population`. The default gains are scored too (not
counted in the budget). The feasible gain sets seen, the defaults included, are then put
through a **long-horizon acceptance check** (``accept_duration``, default 100 s, the
study's length): in order of training objective, best first, each is re-run on the
first ``accept_scenarios`` training scenarios regenerated at that length, under the same
constraints, and the first that passes is the result. A gain set can pass every 5-s
training run and go into a sustained oscillation later (IBSOC's ablation variant
``full`` did, on every 100-s study run); the check makes the tuner's verdict hold over
the horizon the study runs. The acceptance runs are not counted in the budget (the best
candidate alone first, then ``popsize`` at a time); which candidates were tried and why
they failed is ``TuneResult.acceptance`` (``OUT/acceptance.parquet``). When none
passes, :class:`TuningRejected` is raised. ``accept_duration = 0`` switches the check
off (the result is then the best feasible gain set). A tuning never returns gains that
score worse on the training set than the defaults unless the better ones failed the
acceptance check.

Resume: after every generation the whole history is written to ``OUT/history.parquet``.
CMA-ES is deterministic given its seed and the fitness values it was told, so a resumed
tuning rebuilds the optimiser by replaying the recorded generations (asking the same
candidates, checked, and telling the recorded fitness) and goes on: an interrupted and
resumed tuning ends with the same gains as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..controllers import get_controller, make_gains
from ..errors import ConfigError, EhraError
from ..params import to_dict
from ..scenario import resolve_rig
from .objective import Constraints, evaluate_population
from .scenarios import SPEED_SHARE, training_set
from .space import TunableField, decode, encode, tunable_fields

__all__ = ["TuneSettings", "TuneResult", "TuningRejected", "tune", "OPTIMISERS"]

OPTIMISERS = ("cmaes", "lhs-cmaes", "random")

INIT_SHARE = 0.25
"""``lhs-cmaes``: the share of the budget spent on the space-filling initial design."""


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """Everything that defines a tuning (two tunings with equal settings agree exactly).

    Attributes
    ----------
    budget : int
        Closed-loop evaluations (candidate gain sets), a multiple of ``popsize``.
    popsize : int
        CMA-ES population (candidates per generation, evaluated as one batch).
    sigma0 : float
        Initial CMA-ES step size in normalised coordinates (the box is [0, 1]).
    seed : int
        Seed of the optimiser and of the training scenarios.
    train_scenarios : int
        Number of training scenarios.
    train_duration : float
        Length of each training run [s].
    train_frequency : float
        Frequency of the training sines [Hz].
    train_amplitude : (float, float)
        Range of the training sines' amplitudes [rad] (``ehra compare`` derives it from
        the rig file's reference); its top is capped by ``train_speed_share``.
    train_speed_share : float or None
        The fastest training sine peaks at no more than this share of the rig's speed
        under its load (:func:`ehra.tune.scenarios.loaded_speed`; default
        :data:`ehra.tune.scenarios.SPEED_SHARE`, one half); ``None``: no cap (the
        shipped tunings' training set).
    plant : {'hifi', 'design'}
    constraints : Constraints
    optimiser : {'cmaes', 'lhs-cmaes', 'random'}
        CMA-ES started at the defaults; ``lhs-cmaes``: a space-filling Latin hypercube
        design (``scipy.stats.qmc``, :data:`INIT_SHARE` of the budget, at least one
        generation) and then CMA-ES started at the best feasible point seen (the
        defaults included); or uniform random search in the normalised box (the baseline
        of docs/tuning.md; generation ``g`` draws from ``SeedSequence(seed, spawn_key=(3, g))``).
    space : {'rig', 'declared'}
        ``rig``: the search space derived from the rig (:mod:`ehra.tune.rigspace`) for
        the gains it covers, the class declarations for the others; ``declared``: the
        gains classes' declarations only (the space of ehra 0.1).
    fields : tuple of str, optional
        Tune only these gains (default: every declared tunable gain).
    bounds : tuple of (str, (lo, hi, scale)), optional
        Bounds replacing the declared ones.
    accept_duration : float
        Length of the long-horizon acceptance runs [s] (see :func:`tune`; default 100 s,
        the study's protocol length). ``0`` switches the acceptance check off.
    accept_scenarios : int
        Acceptance scenarios: the first ``accept_scenarios`` training scenarios (the
        largest amplitudes) regenerated at ``accept_duration``.
    delay_steps : int
        The rig's extra transport delay of the command [control steps] (a run
        configuration's ``delay_steps``): every training and acceptance run has it, and
        the constraints' delay check adds one sample more (default 0).
    """

    budget: int = 160
    popsize: int = 8
    sigma0: float = 0.2
    seed: int = 0
    train_scenarios: int = 6
    train_duration: float = 5.0
    train_frequency: float = 0.5
    train_amplitude: tuple = (0.2, 1.0)
    train_speed_share: float | None = SPEED_SHARE
    plant: str = "hifi"
    constraints: Constraints = Constraints()
    optimiser: str = "cmaes"
    space: str = "rig"
    fields: tuple | None = None
    bounds: tuple = ()
    accept_duration: float = 100.0
    accept_scenarios: int = 1
    delay_steps: int = 0

    def __post_init__(self):
        if not isinstance(self.popsize, int) or self.popsize < 4:
            raise ConfigError(f"popsize = {self.popsize!r}: expected an integer >= 4")
        if not isinstance(self.budget, int) or self.budget < self.popsize or self.budget % self.popsize:
            raise ConfigError(
                f"budget = {self.budget!r}: expected a positive multiple of the population size {self.popsize}"
            )
        if self.optimiser not in OPTIMISERS:
            raise ConfigError(f"optimiser = {self.optimiser!r}: expected one of {list(OPTIMISERS)}")
        from .rigspace import SPACES

        if self.space not in SPACES:
            raise ConfigError(f"space = {self.space!r}: expected one of {list(SPACES)}")
        if not isinstance(self.train_scenarios, int) or self.train_scenarios < 1:
            raise ConfigError(f"train_scenarios = {self.train_scenarios!r}: expected a positive integer")
        if not (isinstance(self.sigma0, (int, float)) and 0 < self.sigma0 <= 1):
            raise ConfigError(f"sigma0 = {self.sigma0!r}: expected a number in (0, 1]")
        a = self.train_amplitude
        if not (isinstance(a, (tuple, list)) and len(a) == 2 and all(isinstance(x, (int, float)) for x in a)
                and 0 < a[0] <= a[1] and math.isfinite(a[1])):
            raise ConfigError(f"train_amplitude = {a!r} rad: expected (lo, hi) with 0 < lo <= hi")
        sh = self.train_speed_share
        if sh is not None and not (isinstance(sh, (int, float)) and 0 < sh <= 1):
            raise ConfigError(f"train_speed_share = {sh!r}: expected a number in (0, 1] or None (no cap)")
        if not (isinstance(self.train_duration, (int, float)) and self.train_duration > 0):
            raise ConfigError(f"train_duration = {self.train_duration!r} s: expected a positive number")
        if not (isinstance(self.accept_duration, (int, float)) and math.isfinite(self.accept_duration)
                and self.accept_duration >= 0):
            raise ConfigError(f"accept_duration = {self.accept_duration!r} s: expected a number >= 0 (0: no acceptance check)")
        if not (isinstance(self.accept_scenarios, int) and 1 <= self.accept_scenarios <= self.train_scenarios):
            raise ConfigError(f"accept_scenarios = {self.accept_scenarios!r}: expected an integer in "
                              f"[1, train_scenarios = {self.train_scenarios}]")
        if not (isinstance(self.delay_steps, int) and not isinstance(self.delay_steps, bool) and self.delay_steps >= 0):
            raise ConfigError(f"delay_steps = {self.delay_steps!r}: expected an integer >= 0 (control steps)")

    def training_set(self, rig, duration: float | None = None) -> list:
        """The training scenarios of this tuning on ``rig``
        (:func:`ehra.tune.scenarios.training_set` with these settings; ``duration``
        default ``train_duration``)."""
        return training_set(rig, self.train_scenarios, float(self.train_duration if duration is None else duration),
                            self.seed, self.train_frequency, self.train_amplitude, self.train_speed_share,
                            delay_steps=self.delay_steps)

    @property
    def init_generations(self) -> int:
        """Generations of the space-filling initial design (``lhs-cmaes``; 0 otherwise)."""
        if self.optimiser != "lhs-cmaes":
            return 0
        return max(1, int(round(INIT_SHARE * self.generations)))

    @property
    def generations(self) -> int:
        return self.budget // self.popsize


@dataclasses.dataclass
class TuneResult:
    """Outcome of :func:`tune`.

    Attributes
    ----------
    controller : str
    fields : list of TunableField
    gains : gains dataclass
        Best feasible gains found (the defaults if nothing feasible beat them).
    default_gains : gains dataclass
    objective, default_objective : float
        Mean training RMSE [rad] of ``gains`` and of the defaults.
    history : pandas.DataFrame
        One row per evaluated gain set (generation -1: the defaults).
    evaluations : int
        Candidates evaluated (the budget when complete).
    wall_s : float
        Wall time of this call [s] (a resumed tuning counts only its own part).
    out : Path or None
    acceptance : pandas.DataFrame or None
        The long-horizon acceptance runs (None when ``accept_duration = 0``): one row per
        candidate tried, in the order tried (``rank`` 1 = best training objective), with
        its ``evaluation``, training ``objective``, acceptance ``accept_objective`` [rad]
        (mean RMSE of the long runs), ``passes`` and ``reason``.
    accept_rank : int or None
        Rank (1 = best feasible training objective) of the returned candidate: the
        number of candidates tried (None when the check is off).
    """

    controller: str
    fields: list
    gains: object
    default_gains: object
    objective: float
    default_objective: float
    history: object
    evaluations: int
    wall_s: float
    out: Path | None = None
    acceptance: object = None
    accept_rank: int | None = None

    @property
    def improvement(self) -> float:
        """Relative reduction of the training objective, ``1 - objective / default``."""
        return 1.0 - self.objective / self.default_objective

    @property
    def invalid(self) -> int:
        """Candidates of the budget the controller refused ("invalid gains"): 0 when
        every point of the search space is a valid controller."""
        h = self.history
        return int(((h.generation >= 0) & h.reason.astype(str).str.startswith("invalid gains")).sum())


class TuningRejected(EhraError):
    """No feasible candidate of a tuning passed the long-horizon acceptance check.

    ``.result`` holds the :class:`TuneResult` (``gains``: the best training candidate,
    ``acceptance``: every candidate tried and why it failed).
    """

    def __init__(self, message, result):
        super().__init__(message)
        self.result = result


#: settings that only act after the optimisation (the acceptance check): left out of the
#: fingerprint, so a finished history is reused when only they change
_POST_SETTINGS = ("accept_duration", "accept_scenarios")


def _fingerprint(spec, fields, settings, rig, base) -> dict:
    st = {k: v for k, v in dataclasses.asdict(settings).items() if k not in _POST_SETTINGS}
    body = {
        "ehra_version": __version__,
        "controller": spec.name,
        "fields": [list(f) for f in fields],
        "settings": json.loads(json.dumps(st, default=str)),
        "base_gains": to_dict(base),
    }
    from .gainsfile import rig_hash

    body["rig_sha256"] = rig_hash(rig)
    return body


def _rows(gen, start_eval, fields, zs, ev, wall, values=None):
    values = [decode(fields, z) for z in zs] if values is None else values
    rows = []
    for i, z in enumerate(zs):
        row = {"generation": gen, "index": i, "evaluation": start_eval + i}
        row.update({f"z_{f.name}": float(z[j]) for j, f in enumerate(fields)})
        row.update(values[i])
        row.update(
            {
                "objective": float(ev.objective[i]),
                "fitness": float(ev.fitness[i]),
                "feasible": bool(ev.feasible[i]),
                "reason": ev.reason[i],
                "max_pressure_Pa": float(ev.max_pressure[i]),
                "chatter_p99_rad_s": float(ev.chatter_p99[i]),
                "saturated_frac": float(ev.saturated_frac[i]),
                "generation_wall_s": float(wall),
            }
        )
        rows.append(row)
    return rows


def _write_parquet(rows, path: Path):
    import pandas as pd

    tmp = path.with_suffix(".parquet.tmp")
    pd.DataFrame(rows).to_parquet(tmp, index=False)
    os.replace(tmp, path)


def _load_history(out: Path, fp: dict):
    import pandas as pd

    fp_path, hist_path = out / "tune.json", out / "history.parquet"
    if not fp_path.is_file():
        return []
    try:
        old = json.loads(fp_path.read_text())
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise ConfigError(f"{fp_path} is not a readable tuning record ({type(exc).__name__}: {exc}): "
                          "remove the folder or use another --out") from None
    if not isinstance(old, dict):
        raise ConfigError(f"{fp_path} is not a tuning record (a {type(old).__name__}): remove the folder or use another --out")
    if old != json.loads(json.dumps(fp)):
        diff = sorted(k for k in set(old) | set(fp) if old.get(k) != json.loads(json.dumps(fp)).get(k))
        raise ConfigError(
            f"{out} holds a tuning with other settings (differs in {diff}): use another --out, or remove it"
        )
    if not hist_path.is_file():
        return []
    try:
        rows = pd.read_parquet(hist_path).to_dict("records")
    except Exception as exc:  # noqa: BLE001 - pyarrow's errors (ArrowInvalid, OSError) on a damaged file
        raise ConfigError(f"{hist_path} is not a readable tuning history ({type(exc).__name__}: {exc}): "
                          "remove the folder (or only this file, to start the tuning again) or use another --out") from None
    need = {"generation", "index", "fitness", "objective", "feasible"}
    if rows and not need <= set(rows[0]):
        raise ConfigError(f"{hist_path} lacks the columns {sorted(need - set(rows[0]))}: remove it or use another --out")
    return rows


class _Optimiser:
    """Ask a generation, tell its fitness: CMA-ES (``cmaes``), a Latin hypercube design
    then CMA-ES (``lhs-cmaes``) or uniform random search. Deterministic given the seed
    and the fitness told (a resume replays the history through it)."""

    def __init__(self, z0, settings: TuneSettings):
        self.settings, self.d, self.gen = settings, len(z0), 0
        self.cma = None
        self.seen: list[tuple[np.ndarray, float]] = []  # (z, fitness) told so far
        if settings.optimiser == "cmaes":
            self.cma = self._cma(z0)
        elif settings.optimiser == "lhs-cmaes":
            from scipy.stats import qmc

            n = settings.init_generations * settings.popsize
            rng = np.random.default_rng(np.random.SeedSequence(settings.seed, spawn_key=(4,)))
            self.design = qmc.LatinHypercube(d=self.d, seed=rng).random(n)

    def _cma(self, mean):
        from cmaes import CMA

        s = self.settings
        return CMA(mean=np.clip(mean, 1e-9, 1 - 1e-9), sigma=s.sigma0, bounds=np.tile([0.0, 1.0], (self.d, 1)),
                   seed=s.seed, population_size=s.popsize)

    def note(self, z, fitness):
        """A point scored outside the generations (the defaults)."""
        self.seen.append((np.asarray(z, float), float(fitness)))

    def ask(self) -> list[np.ndarray]:
        s, P = self.settings, self.settings.popsize
        if s.optimiser == "random":
            rng = np.random.default_rng(np.random.SeedSequence(s.seed, spawn_key=(3, self.gen)))
            return list(rng.uniform(size=(P, self.d)))
        if s.optimiser == "lhs-cmaes" and self.gen < s.init_generations:
            return list(self.design[self.gen * P:(self.gen + 1) * P])
        if self.cma is None:  # lhs-cmaes after its design: start at the best point seen
            self.cma = self._cma(min(self.seen, key=lambda p: p[1])[0])
        return [self.cma.ask() for _ in range(P)]

    def tell(self, zs, fitness):
        self.seen += [(np.asarray(z, float), float(f)) for z, f in zip(zs, fitness)]
        if self.cma is not None:
            self.cma.tell([(z, float(f)) for z, f in zip(zs, fitness)])
        self.gen += 1


def resolved_gains(spec, rig, gains, period=None):
    """``gains`` with every field that follows the rig (``None``) resolved on ``rig``.

    The controller's own design (``spec.make_params``) computes them; controllers whose
    parameters do not carry their gains (``params.gains``) are returned unchanged.
    """
    params = spec.make_params(rig, gains, None if period is None else float(period))
    resolved = getattr(params, "gains", None)
    if resolved is None or type(resolved) is not type(gains):
        return gains
    return _as_floats(resolved)


def _as_floats(gains):
    """Gains with every array-valued float field (after ``make_params``) as a Python float."""
    upd = {}
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if isinstance(v, (bool, str)) or v is None or f.metadata.get("static"):
            continue
        try:
            arr = np.asarray(v)
        except Exception:  # noqa: BLE001 - leave non-numeric fields as they are
            continue
        if arr.shape == () and np.issubdtype(arr.dtype, np.floating):
            upd[f.name] = float(arr)
    return dataclasses.replace(gains, **upd) if upd else gains


def tune(
    controller,
    rig=None,
    settings: TuneSettings = TuneSettings(),
    *,
    base_gains=None,
    out=None,
    progress: bool = True,
    callback: Callable[[int, object], None] | None = None,
) -> TuneResult:
    """Tune the tunable gains of ``controller`` on ``rig`` (see module docstring).

    Parameters
    ----------
    controller : str or ControllerSpec
        A registered controller (custom ones too).
    rig : Rig or str, optional
        Rig or preset (default ``ehra-rig-v1``).
    settings : TuneSettings
    base_gains : dict or gains dataclass, optional
        Start point and values of the untuned gains (default: the controller's defaults).
    out : path-like, optional
        Folder for ``history.parquet`` and ``tune.json``; a folder holding an unfinished
        tuning with the same settings is resumed.
    progress : bool
        Show a tqdm progress bar (one tick per evaluated candidate).
    callback : callable, optional
        ``callback(generation, evaluation)`` after each generation (history written).

    Returns
    -------
    TuneResult

    Raises
    ------
    TuningRejected
        When ``settings.accept_duration > 0`` and no feasible candidate passes the
        long-horizon acceptance check (the exception's ``result`` says which were tried).
    """
    import pandas as pd
    from .._pool import progress_bar

    t_start = time.perf_counter()
    spec = get_controller(controller)
    rig = resolve_rig(rig)
    base = make_gains(spec, base_gains) if not dataclasses.is_dataclass(base_gains) else base_gains
    scen = settings.training_set(rig)
    base, fields = _start_and_space(spec, rig, settings, base, scen)
    common = dict(base_gains=base, plant=settings.plant, duration=settings.train_duration, constraints=settings.constraints)
    fp = _fingerprint(spec, fields, settings, rig, base)

    rows: list[dict] = []
    hist_path = None
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out}: exists and is not a folder: expected a folder (new or of a tuning)")
        out.mkdir(parents=True, exist_ok=True)
        rows = _load_history(out, fp)
        (out / "tune.json").write_text(json.dumps(fp, indent=2))
        hist_path = out / "history.parquet"

    P = settings.popsize
    opt = _Optimiser(encode(fields, base), settings)
    rows, done = _score_defaults_and_replay(spec, rig, scen, common, base, fields, opt, rows, hist_path, P)

    bar = progress_bar(settings.budget, f"tune {spec.name}", unit="eval", initial=len(done) * P, enabled=progress)
    for g in range(len(done), settings.generations):
        t0 = time.perf_counter()
        zs = opt.ask()
        values = [decode(fields, z, base) for z in zs]
        ev = evaluate_population(spec, values, scen, rig, **common)
        opt.tell(zs, ev.fitness)
        rows += _rows(g, 1 + g * P, fields, zs, ev, time.perf_counter() - t0, values=values)
        if hist_path is not None:
            _write_parquet(rows, hist_path)
        best = min((r["objective"] for r in rows if r["feasible"]), default=math.nan)
        if bar is not None:
            bar.set_postfix(best_rmse=f"{best:.4g}")
            bar.update(P)
        if callback is not None:
            callback(g, ev)
    if bar is not None:
        bar.close()

    hist = pd.DataFrame(rows)
    default_row = hist[hist.generation < 0].iloc[0]
    # feasible candidates, best training objective first (ties: the earlier evaluation)
    feas = hist[hist.feasible].sort_values(["objective", "evaluation"], kind="stable")

    def gains_of(row):
        if int(row.generation) < 0:
            return base
        return make_gains(spec, {f.name: float(row[f.name]) for f in fields}, base=base)

    best_row, acceptance, accept_rank = _select(spec, rig, settings, base, fields, feas, default_row, out, progress)
    result = TuneResult(
        controller=spec.name,
        fields=fields,
        gains=gains_of(best_row if best_row is not None else feas.iloc[0]),
        default_gains=base,
        objective=float((best_row if best_row is not None else feas.iloc[0]).objective),
        default_objective=float(default_row.objective),
        history=hist,
        evaluations=int((hist.generation >= 0).sum()),
        wall_s=time.perf_counter() - t_start,
        out=out,
        acceptance=acceptance,
        accept_rank=accept_rank,
    )
    if best_row is None:
        first = acceptance.iloc[0]
        raise TuningRejected(
            f"tuning of {spec.name}: none of the {len(acceptance)} feasible candidates passes the acceptance check "
            f"({settings.accept_scenarios} run(s) of {settings.accept_duration:g} s; the best training candidate: "
            f"{first.reason}); lengthen the training runs (train_duration) or raise the budget", result)
    return result


def _start_and_space(spec, rig, settings: TuneSettings, base, scen):
    """The start point, the defaults resolved on *this* rig (gains left None follow the
    rig: ehra.controllers.design; relative bounds are factors of these values), and the
    tunable fields of the search space (warning where the start lies outside them)."""
    base = resolved_gains(spec, rig, base, getattr(scen[0].reference, "period", None))
    space = {}
    if settings.space == "rig":
        from .rigspace import rig_space

        space = rig_space(spec, rig, base)
    fields: list[TunableField] = tunable_fields(
        spec.gains_cls, settings.fields, dict(settings.bounds) or None, start=base, space=space
    )
    for f in fields:
        v = float(getattr(base, f.name))
        if f.of:
            v = v / float(getattr(base, f.of)) if float(getattr(base, f.of)) > 0 else f.lo
        if not f.lo <= v <= f.hi:
            warnings.warn(f"start value {spec.name}.{f.name} = {v!r} lies outside [{f.lo!r}, {f.hi!r}]: clipped",
                          stacklevel=3)
    return base, fields


def _score_defaults_and_replay(spec, rig, scen, common, base, fields, opt, rows, hist_path, P):
    """The defaults scored (once: generation -1) and the recorded generations replayed
    into ``opt`` (the same asks, the recorded tells; a history that does not replay is
    refused). Returns the rows and the generations done."""
    z0 = encode(fields, base)
    if not any(int(r["generation"]) < 0 for r in rows):
        t0 = time.perf_counter()
        # the defaults (as given, even outside the bounds) in a batch of the population's
        # size: the generations' compiled program
        ev = evaluate_population(spec, [{}] * P, scen, rig, **common)
        ev = type(ev)(*(x[:1] for x in ev))
        rows = _rows(-1, 0, fields, [z0], ev, time.perf_counter() - t0,
                     values=[{f.name: float(getattr(base, f.name)) for f in fields}]) + rows
        if hist_path is not None:
            _write_parquet(rows, hist_path)
    opt.note(z0, next(float(r["fitness"]) for r in rows if int(r["generation"]) < 0))
    done = sorted({int(r["generation"]) for r in rows if int(r["generation"]) >= 0})
    if done != list(range(len(done))):
        raise ConfigError(f"{hist_path}: generations {done} are not consecutive")
    zcols = [f"z_{f.name}" for f in fields]
    for g in done:  # replay: same asks, recorded tells
        recorded = [r for r in rows if int(r["generation"]) == g]
        recorded.sort(key=lambda r: int(r["index"]))
        asked = opt.ask()
        zr = np.array([[r[c] for c in zcols] for r in recorded])
        if zr.shape != (P, len(fields)) or not np.allclose(np.array(asked), zr, rtol=0, atol=1e-12):
            raise ConfigError(f"{hist_path}: generation {g} does not replay (the optimiser asked other candidates)")
        opt.tell(asked, [float(r["fitness"]) for r in recorded])
    return rows, done


def _select(spec, rig, settings: TuneSettings, base, fields, feas, default_row, out, progress: bool):
    """The gain set a tuning returns: ``(row, acceptance table, its rank)``; the defaults
    (with a warning) when nothing was feasible, the best feasible candidate that passes
    the long-horizon acceptance (``None`` when none does) or, without it, the best."""
    if not len(feas):
        warnings.warn(f"no feasible gain set for {spec.name} (the defaults included): returning the defaults",
                      stacklevel=3)
        return default_row, None, None
    if settings.accept_duration > 0:
        best_row, acceptance, accept_rank = _accept(spec, rig, settings, base, fields, feas, progress)
        if out is not None:
            _write_parquet(acceptance.to_dict("records"), out / "acceptance.parquet")
        return best_row, acceptance, accept_rank
    return feas.iloc[0], None, None


def acceptance_scenarios(rig, settings: TuneSettings) -> list:
    """The long-horizon acceptance scenarios of a tuning: the first ``accept_scenarios``
    training scenarios regenerated at ``accept_duration`` (same seeds, references and
    disturbance draws, the load steps and leakage drift stretched over the longer run;
    disjoint from :func:`ehra.tune.scenarios.evaluation_set` like the training set)."""
    return settings.training_set(rig, settings.accept_duration)[: settings.accept_scenarios]


def _accept(spec, rig, settings: TuneSettings, base, fields, feas, progress: bool):
    """Re-run the feasible candidates (``feas``, best first) on the acceptance scenarios.

    The best one is tried alone; if it fails, the next ones follow ``popsize`` at a time
    (one batch each, padded to the population's size). Returns ``(row of the first that
    passes or None, acceptance table, its rank or None)``. These runs are not counted in
    the budget.
    """
    import pandas as pd
    from .._pool import progress_bar

    scen = acceptance_scenarios(rig, settings)
    common = dict(base_gains=base, plant=settings.plant, duration=float(settings.accept_duration),
                  constraints=settings.constraints)
    records = [r for _, r in feas.iterrows()]
    out, i = [], 0
    bar = progress_bar(len(records), f"accept {spec.name}", unit="cand", enabled=progress)
    while i < len(records):
        chunk = records[i:i + (1 if i == 0 else settings.popsize)]
        values = [{} if int(r.generation) < 0 else {f.name: float(r[f.name]) for f in fields} for r in chunk]
        n = len(values)
        if i > 0 and n < settings.popsize:  # pad: one compiled program for every later chunk
            values = values + [values[-1]] * (settings.popsize - n)
        ev = evaluate_population(spec, values, scen, rig, **common)
        for j, r in enumerate(chunk):
            out.append({"rank": i + j + 1, "generation": int(r.generation), "evaluation": int(r.evaluation),
                        "objective": float(r.objective), "accept_objective": float(ev.objective[j]),
                        "passes": bool(ev.feasible[j]), "reason": ev.reason[j],
                        "accept_duration_s": float(settings.accept_duration)})
        if bar is not None:
            bar.update(n)
        for j, r in enumerate(chunk):
            if ev.feasible[j]:
                k = i + j + 1
                if bar is not None:  # the check ends at the first pass: the bar ends full
                    bar.total = k
                    bar.n = k
                    bar.refresh()
                    bar.close()
                return r, pd.DataFrame(out[:k]), k
        i += n
    if bar is not None:
        bar.close()
    return None, pd.DataFrame(out), None
