"""Objective and constraints of a tuning, the same for every controller.

A candidate (one set of gains) is scored on the whole training set: its **objective** is
the mean RMSE [rad] over the training scenarios. It is **feasible** when every run passes
:func:`violations`:

* the run is healthy, its status ``ok`` or ``poor_tracking``
  (:data:`ehra.verdict.HEALTHY_STATUSES`; :func:`run_status`: the result's verdict
  where the simulator gives one, else "every state stayed finite"): healthy; on the
  training set the objective measures tracking, while the held-out check
  (:func:`evaluate_heldout`, ``passes``) also requires ``ok``;
* the command is at the drive's speed limit at most ``max_saturated_frac`` of the time;
* the true chamber pressures stay at or below the rig's pressure limit
  (:func:`ehra.metrics.pressure_limit`: charge pressure + relief crack, the verdict's);
* the 99th percentile of the per-sample command change is at most
  ``max_chatter_frac`` of the drive's speed limit;
* with one extra sample of transport delay (one more than the scenario's own
  ``delay_steps``) the candidate passes the same checks on the first
  ``delay_scenarios`` training scenarios.

The fitness the optimiser minimises is the objective for a feasible candidate and
``PENALTY + sum of relative excesses`` (always larger) for an infeasible one.

A generation is evaluated by :func:`evaluate_population` as one
:func:`ehra.sim.simulate_batch` call over candidates x training scenarios, plus one for
the delayed runs.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import numpy as np

from ..controllers import get_controller, make_gains
from ..errors import EhraError
from ..metrics import pressure_limit
from ..sim import simulate_batch
from ..verdict import HEALTHY_STATUSES

__all__ = ["Constraints", "Evaluation", "run_status", "violations", "evaluate_population", "PENALTY"]

PENALTY = 10.0  # rad: more than any feasible RMSE on a stroke of a few rad


@dataclasses.dataclass(frozen=True)
class Constraints:
    """Constraints every candidate must meet (the same for every controller).

    Attributes
    ----------
    max_saturated_frac : float
        Largest share of samples with the command at the speed limit [-].
    max_chatter_frac : float
        Largest 99th percentile of ``|u_k - u_{k-1}|`` as a fraction of the drive's
        speed limit [-] (0.05: 15.7 rad/s per sample on ``ehra-rig-v1``).
    delay_scenarios : int
        Training scenarios re-run with one extra sample of delay (0: no delay check).
    """

    max_saturated_frac: float = 0.02
    max_chatter_frac: float = 0.05
    delay_scenarios: int = 1

    def __post_init__(self):
        from ..errors import ConfigError

        for name in ("max_saturated_frac", "max_chatter_frac"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 1):
                raise ConfigError(f"Constraints.{name} = {v!r}: expected a number in (0, 1]")
        if not isinstance(self.delay_scenarios, int) or self.delay_scenarios < 0:
            raise ConfigError(f"Constraints.delay_scenarios = {self.delay_scenarios!r}: expected an integer >= 0")


class Evaluation(NamedTuple):
    """Scores of a population.

    Attributes
    ----------
    objective : ndarray, shape (p,)
        Mean training RMSE [rad] (nan where the gains were invalid).
    fitness : ndarray, shape (p,)
        What the optimiser minimises (see module docstring).
    feasible : ndarray of bool, shape (p,)
    reason : list of str
        Why a candidate is infeasible ('' when feasible).
    rmse : ndarray, shape (p, s)
        RMSE per training scenario [rad].
    max_pressure : ndarray, shape (p,)
        Largest true chamber pressure over its runs [Pa].
    chatter_p99 : ndarray, shape (p,)
        Largest chatter p99 over its runs [rad/s].
    saturated_frac : ndarray, shape (p,)
        Largest saturated share over its runs [-].
    """

    objective: np.ndarray
    fitness: np.ndarray
    feasible: np.ndarray
    reason: list
    rmse: np.ndarray
    max_pressure: np.ndarray
    chatter_p99: np.ndarray
    saturated_frac: np.ndarray


def run_status(result) -> np.ndarray:
    """Status string of every run of a (batch) result: ``'ok'`` or what went wrong.

    Reads the result's ``status`` (the verdict of :mod:`ehra.verdict`: ``ok`` only for a
    finite, stable run within pressure and not pinned at the speed limit); for an object
    without one, ``'ok'`` where ``success`` and ``'nonfinite'`` elsewhere.
    """
    status = getattr(result, "status", None)  # ehra.sim.Result: the verdict (ehra.verdict)
    if status is not None:
        return np.atleast_1d(np.asarray(status, dtype=object)).astype(str)
    ok = np.atleast_1d(np.asarray(result.success))
    return np.where(ok, "ok", "nonfinite").astype(object).astype(str)


def _max_pressure(result) -> np.ndarray:
    health = getattr(result, "health", None)
    if health and "p_max" in health:  # the loop's streaming max of the true pressures
        return np.atleast_1d(np.asarray(health["p_max"], float))
    for key in ("p_max_Pa", "max_pressure_Pa"):
        if key in result.metrics:
            return np.atleast_1d(np.asarray(result.metrics[key], float))
    if "p1" not in result.signals or "p2" not in result.signals:
        from ..errors import ConfigError

        raise ConfigError("the pressure constraint needs the p1, p2 signals or a max-pressure metric in the result")
    p1 = np.atleast_2d(np.asarray(result.signals["p1"], float))
    p2 = np.atleast_2d(np.asarray(result.signals["p2"], float))
    return np.max(np.maximum(p1, p2), axis=-1)


def violations(result, rig, constraints: Constraints) -> tuple[list[str], np.ndarray]:
    """Check every run of ``result`` against ``constraints`` on ``rig``.

    Returns
    -------
    reasons : list of str
        Per run: '' if it passes, else the failed checks ('; '-separated).
    excess : ndarray, shape (n,)
        Sum of the relative excesses over the bounds (0 where it passes; 1 for a
        status that is not ok).
    """
    status = run_status(result)
    m = result.metrics
    sat = np.atleast_1d(np.asarray(m["saturated_frac"], float))
    chat = np.atleast_1d(np.asarray(m["chatter_p99_rad_s"], float))
    pmax = _max_pressure(result)
    relief = float(np.max(np.asarray(pressure_limit(rig))))  # the verdict's limit (ehra.metrics)
    chat_max = constraints.max_chatter_frac * float(np.max(np.asarray(rig.drive.speed_limit)))
    reasons, excess = [], np.zeros(len(status))
    for i in range(len(status)):
        r = []
        if status[i] not in HEALTHY_STATUSES:  # training: the objective itself measures tracking
            r.append(f"status {status[i]}")
            excess[i] += 1.0
        if not sat[i] <= constraints.max_saturated_frac:
            r.append(f"saturated {sat[i]:.3g} > {constraints.max_saturated_frac:g}")
            excess[i] += (sat[i] / constraints.max_saturated_frac - 1.0) if np.isfinite(sat[i]) else 1.0
        if not pmax[i] <= relief:
            r.append(f"pressure {pmax[i]:.4g} Pa > limit {relief:.4g} Pa")
            excess[i] += (pmax[i] / relief - 1.0) if np.isfinite(pmax[i]) else 1.0
        if not chat[i] <= chat_max:
            r.append(f"chatter p99 {chat[i]:.4g} > {chat_max:.4g} rad/s")
            excess[i] += (chat[i] / chat_max - 1.0) if np.isfinite(chat[i]) else 1.0
        reasons.append("; ".join(r))
    return reasons, excess


def _valid_gains(spec, rig, base, values: dict, periods):
    try:
        g = make_gains(spec, values, base=base)
        for p in periods:
            spec.make_params(rig, g, p)
        return g, ""
    except EhraError as exc:
        return None, f"invalid gains: {exc}"


def _period(ref):
    p = getattr(ref, "period", None)
    return None if p is None else float(p)


def evaluate_population(
    controller,
    candidates: Sequence[dict],
    scenarios,
    rig,
    *,
    base_gains=None,
    plant: str = "hifi",
    duration: float = 5.0,
    constraints: Constraints = Constraints(),
) -> Evaluation:
    """Score a population of gain sets on the training scenarios (one batch).

    Parameters
    ----------
    controller : str or ControllerSpec
    candidates : sequence of dict
        Gain values ``{name: value}`` over ``base_gains`` (default: the controller's).
    scenarios : sequence of ehra.scenario.Scenario
    rig : Rig
        The rig (the plant and the controllers' design rig).
    plant : {'hifi', 'design'}
    duration : float
        Run length [s].
    constraints : Constraints

    Returns
    -------
    Evaluation
    """
    spec = get_controller(controller)
    base = make_gains(spec, {}, base=base_gains)
    periods = {_period(s.reference) for s in scenarios}
    p, s = len(candidates), len(scenarios)
    gains, bad = [], []
    for c in candidates:
        g, why = _valid_gains(spec, rig, base, c, periods)
        gains.append(g if g is not None else base)  # keep the batch shape; the result is discarded
        bad.append(why)
    def run(scen, extra_delay=0):
        # every candidate on every scenario of ``scen``: one batch, candidate-major
        return simulate_batch(_members(spec, rig, scen, gains, plant, duration, extra_delay))

    res = run(scenarios)
    reasons, excess = violations(res, rig, constraints)
    rmse = np.asarray(res.metrics["rmse_rad"], float).reshape(p, s)
    excess = excess.reshape(p, s).sum(axis=1)
    why = [[r for r in reasons[i * s:(i + 1) * s] if r] for i in range(p)]
    pmax = _max_pressure(res).reshape(p, s).max(axis=1)
    chat = np.asarray(res.metrics["chatter_p99_rad_s"], float).reshape(p, s).max(axis=1)
    sat = np.asarray(res.metrics["saturated_frac"], float).reshape(p, s).max(axis=1)
    nd = min(constraints.delay_scenarios, s)
    if nd:
        dres = run(scenarios[:nd], extra_delay=1)
        dreasons, dexcess = violations(dres, rig, constraints)
        excess = excess + dexcess.reshape(p, nd).sum(axis=1)
        for i in range(p):
            why[i] += [f"with 1 sample delay: {r}" for r in dreasons[i * nd:(i + 1) * nd] if r]
    objective = np.where(np.array([b == "" for b in bad]), rmse.mean(axis=1), np.nan)
    reason, feasible, fitness = [], np.zeros(p, bool), np.zeros(p)
    for i in range(p):
        if bad[i]:
            reason.append(bad[i])
            fitness[i] = PENALTY + 100.0
            continue
        first = why[i][0] if why[i] else ""
        if first and len(why[i]) > 1:
            first += f" (+{len(why[i]) - 1} more)"
        reason.append(first)
        feasible[i] = not why[i] and np.isfinite(objective[i])
        if feasible[i]:
            fitness[i] = objective[i]
        else:
            fitness[i] = PENALTY + float(min(excess[i], 1e3)) if np.isfinite(excess[i]) else PENALTY + 1e3
    return Evaluation(objective, fitness, feasible, reason, rmse, pmax, chat, sat)


def _members(spec, rig, scenarios, gains, plant: str, duration: float, extra_delay: int = 0) -> list:
    """Every gain set of ``gains`` on every scenario (gain-major) as the
    :class:`ehra.scenario.Scenario` members of one batch: the scenario's reference,
    disturbance, seed and delay (plus ``extra_delay``), on ``rig`` and ``plant`` for
    ``duration`` s."""
    return [dataclasses.replace(s, rig=rig, gains=g, controller=spec, plant=plant, duration=float(duration),
                                delay_steps=int(s.delay_steps) + extra_delay) for g in gains for s in scenarios]


def evaluate_heldout(controller, gain_sets: dict, evaluation: dict, rig, *, plant: str = "hifi", duration: float = 10.0,
                     constraints: Constraints = Constraints()):
    """RMSE and constraint check of named gain sets on the held-out scenarios.

    Parameters
    ----------
    controller : str or ControllerSpec
    gain_sets : dict of str -> gains dataclass
        E.g. ``{"default": ..., "tuned": ...}``.
    evaluation : dict of str -> list of ehra.scenario.Scenario
        From :func:`ehra.tune.scenarios.evaluation_set`.
    rig : Rig
    plant : {'hifi', 'design'}
    duration : float
        Run length [s].

    Returns
    -------
    pandas.DataFrame
        One row per (case, gains, seed): ``rmse_rad``, ``nare_pct``, ``status``, ``passes``,
        ``reason``. One batch per disturbance structure (members: gain sets x cases x
        seeds; the study cases share one), each member equal to its single run.
    """
    import pandas as pd

    spec = get_controller(controller)
    names = list(gain_sets)
    # one batch (one compiled program) per disturbance structure: the study cases share
    # theirs, their references of different kinds held as one Switched structure
    groups: dict = {}
    for case, scen in evaluation.items():
        groups.setdefault(jax.tree.structure(scen[0].disturbance), []).append(case)
    out = {}  # (case, gains, seed index) -> (rmse, nare, status, reason)
    for cases in groups.values():
        scen = [s for c in cases for s in evaluation[c]]
        res = simulate_batch(_members(spec, rig, scen, [gain_sets[k] for k in names], plant, duration))
        reasons, _ = violations(res, rig, constraints)
        status = run_status(res)
        for j, name in enumerate(names):
            i = 0
            for c in cases:
                for m in range(len(evaluation[c])):
                    k = j * len(scen) + i
                    out[(c, name, m)] = (float(res.metrics["rmse_rad"][k]), float(res.metrics["nare_pct"][k]),
                                         str(status[k]), reasons[k])
                    i += 1
    rows = []
    for case, scen in evaluation.items():
        for name in names:
            for m, s in enumerate(scen):
                rmse, nare, st, why = out[(case, name, m)]
                rows.append({"gains": name, "case": case, "seed": int(s.seed), "rmse_rad": rmse, "nare_pct": nare,
                             "status": st, "passes": why == "" and st == "ok",  # and it tracks
                             "reason": why})
    return pd.DataFrame(rows)
