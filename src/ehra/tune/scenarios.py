"""Training and evaluation scenarios of a tuning, disjoint by construction.

* The **training set** (what the optimiser sees) is a family of sine references of one
  period (``frequency``) with random phases and amplitudes stratified over ``amplitude``
  (one per stratum, largest first, so the delayed check of
  :mod:`ehra.tune.objective` runs on the fastest reference), each with its own load
  disturbance: a load step of random size and timing and back, a sinusoidal torque of
  random amplitude, frequency and phase, band-limited noise and a random leakage drift.
  All members share their static structure, so a whole generation runs as one batch.
* The training sines are **capped by what the rig can do under its load**
  (:func:`loaded_speed`, :func:`speed_capped_amplitude`): the largest amplitude is at
  most ``speed_share`` (:data:`SPEED_SHARE`, one half) of the rig's loaded speed
  divided by ``2 pi frequency``, so the fastest training sine leaves the controller the
  other half of the drive's speed to correct errors and reject the load steps. On
  ``ehra-rig-v1`` (loaded speed 9.8 rad/s) the cap (1.55 rad at 0.5 Hz) does not bind
  on the default range; on a heavy rig whose pump barely exceeds the default range's
  3.1 rad/s it does (docs/tuning.md: every high-``ki`` PID saturated the drive on the
  uncapped set and was rejected, though it tracked the held-out sine 15x better).
* The **evaluation set** (held out) is the study's cases (``ehra.references.CASES``,
  the paper's references) under the paper's disturbance compressed to the run's
  duration (load steps at 30 % and 70 % of it, leakage 1x -> 2x over it).

Every scenario is an :class:`ehra.scenario.Scenario` (the one type of a run): the rig,
the reference, the disturbance, the duration and the seed; its controller and gains are
the tuner's (a candidate replaces them), ``gains = None`` (the defaults) until then.

The scenario parameters and seeds of the two sets come from two independent streams
of one master seed (``numpy.random.SeedSequence(seed, spawn_key=(1,))`` for training,
``(2,)`` for evaluation); a seed that would occur in both is redrawn, and
:func:`check_disjoint` verifies it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..disturbances import Disturbance, paper_disturbance
from ..errors import ConfigError
from ..references import CASES, Sine, paper_case
from ..scenario import DEFAULTS, Scenario, parse_scenario

__all__ = ["training_set", "evaluation_set", "check_disjoint", "loaded_speed", "speed_capped_amplitude",
           "SPEED_SHARE", "rig_file_scenario", "NOT_FOR_TUNING", "LOAD_SHARE", "holding_torque", "max_load_step",
           "heldout_disturbance", "load_step_note"]

#: Keys of a run configuration that a tuning cannot honour (its runs have their own
#: lengths, seeds and storage), with what sets them instead. A rig file of ``ehra tune``
#: or ``ehra compare`` that gives one of them with a value other than the default is
#: refused (:func:`rig_file_scenario`); every other key is honoured.
NOT_FOR_TUNING = {
    "duration": "the run lengths are --train-duration, --accept-duration and --eval-duration",
    "seed": "the seed is --seed",
    "store_every": "a tuning stores no signals",
    "allow_infeasible": "a held-out case faster than the rig is left out and listed",
    "fmu": "a tuning runs ehra's own plant models",
}

SPEED_SHARE = 0.5
"""Default cap of the training sines' peak speed, as a share of :func:`loaded_speed`."""

LOAD_SHARE = 0.9
"""A training or held-out load step is capped so that the peak load torque (nominal, step,
ripple amplitude and three standard deviations of the noise) stays within this share of
:func:`holding_torque` (:func:`max_load_step`)."""

_TRAIN_RIPPLE = (2.5, 7.5)  # N m: the range of the training ripple amplitudes (training_set)
_TRAIN_NOISE_STD = 1.0  # N m: the training load noise


def holding_torque(rig) -> float:
    """Largest load torque [N m] the actuator holds with its relief valves closed: the
    relief crack times the actuator displacement (the low chamber at the charge pressure;
    friction, which would help, left out)."""
    return float(rig.valves.relief_crack) * abs(float(rig.actuator.displacement))


def max_load_step(rig, ripple: float, noise_std: float) -> float:
    """Largest load step [N m] (in the nominal load's direction) that keeps
    ``|nominal| + step + |ripple| + 3 noise_std`` within :data:`LOAD_SHARE` of
    :func:`holding_torque`; 0 when the nominal load leaves no room.

    A larger step is a load no controller can hold: the relief valves open and the
    actuator is back-driven (on the family's ``heavily-loaded`` rig, holding 3/4 of the
    relief setting, the paper's +50 % step and the tuner's +25-75 % steps both exceed it,
    and every candidate of every controller failed with ``overpressure`` before the cap).
    """
    room = LOAD_SHARE * holding_torque(rig) - abs(float(rig.load.torque)) - abs(float(ripple)) - 3.0 * float(noise_std)
    return max(0.0, room)


def _capped(step: float, cap: float) -> float:
    return math.copysign(min(abs(step), cap), step)


def rig_file_scenario(table: dict, where: str) -> tuple[Scenario, bool]:
    """The rig file of a tuning (``ehra tune --config``, ``ehra compare --config``)
    parsed by the one parser: ``(scenario, has_reference)``.

    Honoured: the rig (``preset``, ``[rig.*]``), ``plant``, ``delay_steps`` (every
    training, acceptance and held-out run has it), ``[gains]`` (the start point of
    ``ehra tune``), and a ``reference`` or ``case`` with the ``disturbance``: the
    training sines follow the reference (:func:`ehra.tune.compare.training_settings`)
    and the held-out set gains the case ``config``, that reference under that
    disturbance (``has_reference`` is true). The keys of :data:`NOT_FOR_TUNING` are
    refused with a :class:`ConfigError` naming them and what sets them instead, unless
    they hold their default value (so a run's written ``config.toml`` is accepted).
    """
    bad = [f"{k} = {table[k]!r} ({why})" for k, why in NOT_FOR_TUNING.items()
           if k in table and (k == "fmu" or table[k] != DEFAULTS[k])]
    if table.get("plant") == "fmu":
        bad.append(f"plant = 'fmu' ({NOT_FOR_TUNING['fmu']})")
    if bad:
        raise ConfigError(f"{where}: {'; '.join(bad)}: a tuning does not use these keys of a run configuration; "
                          f"remove them from the file")
    sc, _ = parse_scenario(table)
    return sc, "reference" in table or "case" in table


def loaded_speed(rig) -> float:
    """Steady actuator speed [rad/s] the rig reaches with the drive at its speed limit
    while carrying its nominal load (``rig.load.torque``).

    The pump's ideal flow ``Q = D_p w_max`` less the leakage at the pressure difference
    that holds the load, the Coulomb friction and the viscous friction at that speed,
    ``dp = (T_load + T_c + B w) / D_a``: ``D_a w = Q - C dp`` with ``C`` the pump's
    cross-port leakage coefficient (:meth:`ehra.params.Pump.leakage_coefficient`, when
    ``effects.pump_leakage``), the cross-vane leakage ``C_il`` and one chamber's external
    leakage ``C_el`` (when ``effects.external_leakage``); solved for ``w`` (linear). If
    that ``dp`` exceeds the relief setting, the relief valve bypasses the flow and the
    speed is the one at which the relief pressure just balances the load and friction,
    ``B w = p_relief D_a - T_load - T_c`` (0 if the relief cannot hold the load).
    """
    a, fr, pump, eff = rig.actuator, rig.friction, rig.pump, rig.effects
    d_a = float(a.displacement)
    q = float(rig.pump_full_flow())
    c = float(a.internal_leakage)
    if eff.pump_leakage:
        c += float(pump.leakage_coefficient)
    if eff.external_leakage:
        c += float(a.external_leakage)
    torque = abs(float(rig.load.torque)) + (float(fr.coulomb) if eff.friction else 0.0)
    b = float(fr.viscous)
    w = max(0.0, (q - c * torque / d_a) / (d_a + c * b / d_a))
    p_relief = float(rig.valves.relief_crack)
    if eff.relief_valves and (torque + b * w) / d_a > p_relief:
        w = max(0.0, (p_relief * d_a - torque) / b) if b > 0 else 0.0
    return float(w)


def speed_capped_amplitude(rig, frequency: float, amplitude, speed_share=SPEED_SHARE) -> tuple[float, float]:
    """``amplitude = (lo, hi)`` [rad] with ``hi`` capped so that a sine of ``frequency``
    [Hz] peaks at no more than ``speed_share`` of :func:`loaded_speed` (and ``lo <= hi``);
    ``speed_share = None`` returns the range unchanged."""
    lo, hi = float(amplitude[0]), float(amplitude[1])
    if speed_share is None:
        return lo, hi
    if not (isinstance(speed_share, (int, float)) and 0 < speed_share <= 1):
        raise ConfigError(f"training speed share = {speed_share!r}: expected a number in (0, 1] or None")
    top = float(speed_share) * loaded_speed(rig) / (2.0 * math.pi * float(frequency))
    if not top > 0:
        raise ConfigError(f"training amplitude cap = {top!r} rad: the rig cannot move its load "
                          f"(loaded speed {loaded_speed(rig)!r} rad/s): expected a rig whose pump and relief carry it")
    hi = min(hi, top)
    return min(lo, hi), hi


def _stream(seed: int, which: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(which,)))


def _seeds(rng: np.random.Generator, n: int, avoid=frozenset()) -> list[int]:
    out: list[int] = []
    while len(out) < n:
        s = int(rng.integers(0, 2**31 - 1))
        if s not in avoid and s not in out:
            out.append(s)
    return out


def training_set(
    rig,
    n: int = 6,
    duration: float = 5.0,
    seed: int = 0,
    frequency: float = 0.5,
    amplitude=(0.2, 1.0),
    speed_share=SPEED_SHARE,
    *,
    delay_steps: int = 0,
) -> list[Scenario]:
    """The training scenarios (see module docstring).

    Parameters
    ----------
    rig : Rig
        Rig whose nominal load sets the size of the load steps.
    n : int
        Number of scenarios.
    duration : float
        Length of each run [s] (the load step falls inside it).
    seed : int
        Master seed of the tuning.
    frequency : float
        Frequency of every training sine [Hz] (one period: learning controllers batch).
    amplitude : (float, float)
        Range of the sine amplitudes [rad]; the default reaches 3.1 rad/s, the speed of
        the study's chirp (a tuning on slower references alone let a PID pass its
        training runs and go into a limit cycle on the 1.6 rad/s study sine); its top is
        capped by ``speed_share``.
    speed_share : float or None
        The fastest training sine peaks at no more than this share of the rig's loaded
        speed (:func:`speed_capped_amplitude`); ``None``: no cap (the training set of
        the shipped tunings).
    delay_steps : int
        Extra transport delay of every scenario [control steps] (the rig's, e.g. a run
        configuration's ``delay_steps``).

    Returns
    -------
    list of ehra.scenario.Scenario
        On ``rig``, ``duration`` s each (controller and gains: the tuner's).
    """
    if not isinstance(n, int) or n < 1:
        raise ConfigError(f"number of training scenarios = {n!r}: expected a positive integer")
    if not (isinstance(frequency, (int, float)) and frequency > 0 and math.isfinite(frequency)):
        raise ConfigError(f"training frequency = {frequency!r} Hz: expected a positive number")
    rng = _stream(seed, 1)
    load = float(rig.load.torque)
    seeds = _seeds(rng, n, avoid=frozenset(_eval_seed_pool(seed)))
    out = []
    lo, hi = speed_capped_amplitude(rig, frequency, amplitude, speed_share)
    cap = max_load_step(rig, _TRAIN_RIPPLE[1], _TRAIN_NOISE_STD)
    for i, s in enumerate(seeds):
        stratum = n - 1 - i  # largest amplitude first
        ref = Sine(
            amplitude=lo + (hi - lo) * (stratum + float(rng.uniform())) / n,
            frequency=float(frequency),
            phase=float(rng.uniform(0.0, 2.0 * np.pi)),
        )
        t_on = float(rng.uniform(0.2, 0.45)) * duration
        t_off = float(rng.uniform(0.6, 0.85)) * duration
        step = _capped(float(rng.uniform(0.25, 0.75)) * (load if load != 0 else 40.0), cap)
        dist = Disturbance(
            step_times=(t_on, t_off),
            step_values=(step, -step),
            sine_amplitude=float(rng.uniform(*_TRAIN_RIPPLE)),
            sine_frequency=float(rng.uniform(1.0, 6.0)),
            sine_phase=float(rng.uniform(0.0, 2.0 * np.pi)),
            noise_std=_TRAIN_NOISE_STD,
            noise_bandwidth=100.0,
            leakage_start=1.0,
            leakage_end=float(rng.uniform(1.5, 2.5)),
            leakage_ramp_time=float(duration),
        )
        out.append(Scenario(rig=rig, reference=ref, disturbance=dist, gains=None, duration=float(duration), seed=s,
                            delay_steps=delay_steps))
    return out


_EVAL_POOL = 64  # the evaluation stream's first seeds, kept out of the training set


def _eval_seed_pool(seed: int) -> list[int]:
    return _seeds(_stream(seed, 2), _EVAL_POOL)


def evaluation_set(rig, n_seeds: int = 3, duration: float = 10.0, seed: int = 0, cases=CASES, *,
                   delay_steps: int = 0) -> dict[str, list[Scenario]]:
    """The held-out scenarios: ``{case: [ehra.scenario.Scenario] * n_seeds}`` on ``rig``,
    ``duration`` s each, with ``delay_steps`` extra samples of delay (see module docstring)."""
    if not isinstance(n_seeds, int) or not 1 <= n_seeds <= _EVAL_POOL:
        raise ConfigError(f"number of evaluation seeds = {n_seeds!r}: expected an integer in [1, {_EVAL_POOL}]")
    seeds = _eval_seed_pool(seed)[:n_seeds]
    dist = heldout_disturbance(rig, duration)
    return {case: [Scenario(rig=rig, reference=paper_case(case), disturbance=dist, gains=None, duration=float(duration),
                            seed=s, delay_steps=delay_steps) for s in seeds] for case in cases}


def heldout_disturbance(rig, duration: float):
    """The paper's disturbance (:func:`ehra.disturbances.paper_disturbance`) compressed to
    ``duration`` (load steps at 30 % and 70 % of it, leakage 1x -> 2x over it), its +50 %
    load step capped by :func:`max_load_step` where the rig could not hold it."""
    paper = paper_disturbance(float(rig.load.torque), float(duration))
    cap = max_load_step(rig, paper.sine_amplitude, paper.noise_std)
    step = _capped(float(paper.step_values[0]), cap)
    return dataclasses.replace(paper, step_times=(0.3 * duration, 0.7 * duration), step_values=(step, -step))


def load_step_note(rig) -> str:
    """A sentence on the held-out load step when :func:`max_load_step` caps it ('' else)."""
    paper = paper_disturbance(float(rig.load.torque), 10.0)
    d = heldout_disturbance(rig, 10.0)
    if d.step_values[0] == paper.step_values[0]:
        return ""
    return (f"the held-out load step is {d.step_values[0]:.4g} N m, not the paper's +50 % = {paper.step_values[0]:.4g} "
            f"N m: the rig holds at most {holding_torque(rig):.4g} N m with its relief valves closed (relief crack x "
            f"actuator displacement), and the peak load is kept within {LOAD_SHARE:.0%} of it; the training load steps "
            f"are capped the same way")


def check_disjoint(train: list[Scenario], evaluation: dict[str, list[Scenario]]) -> None:
    """Raise :class:`ConfigError` if a seed or a (reference, disturbance) pair is shared."""
    train_seeds = {s.seed for s in train}
    train_keys = {(repr(s.reference), repr(s.disturbance)) for s in train}
    for case, scen in evaluation.items():
        for s in scen:
            if s.seed in train_seeds or (repr(s.reference), repr(s.disturbance)) in train_keys:
                raise ConfigError(f"evaluation scenario of case {case!r} (seed {s.seed}) is also in the training set")
