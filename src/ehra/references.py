"""Reference trajectories with analytic derivatives.

Every reference is a frozen pytree dataclass with a smooth closed form ``value(t)``
written in ``jax.numpy``; :func:`evaluate` returns the angle and its first three time
derivatives by forward-mode automatic differentiation of that closed form (exact, no
finite differences). Corners are smoothed so that every reference is at least twice
continuously differentiable (C2), as the paper's backstepping design requires:

* :class:`Sine` -- ``offset + A sin(2 pi f t + phase)``;
* :class:`Chirp` -- linear sweep ``f0 -> f1`` over ``sweep_time``, repeated, with a
  quintic amplitude taper over ``taper_time`` at both ends so the seam is C2;
* :class:`MultiStep` -- levels held, joined by minimum-jerk quintic transitions
  (position, speed and acceleration continuous);
* :class:`Sawtooth` -- linear rise, then a quintic Hermite return that matches position,
  speed and zero acceleration at both ends (C2);
* :class:`Spline` -- a user reference from samples (CSV), smoothed by a penalised
  cubic smoothing spline (:func:`scipy.interpolate.make_smoothing_spline`, C2).

:class:`Switched` holds one reference of each of a few kinds and a kind index that is
data, so that references of different kinds can be members of one compiled batch
(:func:`switched` builds them; :func:`ehra.simulate_batch` does so by itself).

All angles in rad, times in s.
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ReferenceSpecError, missing_file
from .params import param, params_dataclass, static

__all__ = [
    "Ref",
    "Sine",
    "Chirp",
    "MultiStep",
    "Sawtooth",
    "Spline",
    "Switched",
    "switched",
    "same_structure",
    "MAX_KINDS",
    "evaluate",
    "sample",
    "load_csv",
    "check_feasible",
    "report_infeasible",
    "paper_case",
    "CASES",
]


class Ref(NamedTuple):
    """Reference angle and its derivatives at one instant.

    Attributes
    ----------
    r, r1, r2, r3 : float
        Angle [rad], speed [rad/s], acceleration [rad/s^2], jerk [rad/s^3].
    """

    r: float
    r1: float
    r2: float
    r3: float


def _minjerk(s):
    """Quintic minimum-jerk blend 0 -> 1 on s in [0, 1] (C2 at both ends)."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _quintic_hermite(s, p0, v0, a0, p1, v1, a1):
    """Quintic Hermite on s in [0, 1] with scaled end derivatives (v, a already times T, T^2)."""
    s2, s3 = s * s, s * s * s
    s4, s5 = s3 * s, s3 * s2
    h0 = 1 - 10 * s3 + 15 * s4 - 6 * s5
    h1 = s - 6 * s3 + 8 * s4 - 3 * s5
    h2 = 0.5 * (s2 - 3 * s3 + 3 * s4 - s5)
    h3 = 10 * s3 - 15 * s4 + 6 * s5
    h4 = -4 * s3 + 7 * s4 - 3 * s5
    h5 = 0.5 * (s3 - 2 * s4 + s5)
    return p0 * h0 + v0 * h1 + a0 * h2 + p1 * h3 + v1 * h4 + a1 * h5


@params_dataclass
class Sine:
    """``offset + amplitude sin(2 pi frequency t + phase)``."""

    amplitude: float = param(0.5, "rad", 0.0, lo_open=False)
    frequency: float = param(0.5, "Hz", 0.0)
    phase: float = param(0.0, "rad", None, None)
    offset: float = param(0.0, "rad", None, None)

    @property
    def period(self):
        return 1.0 / self.frequency

    def value(self, t):
        return self.offset + self.amplitude * jnp.sin(2.0 * jnp.pi * self.frequency * t + self.phase)


@params_dataclass
class Chirp:
    """Linear chirp ``f0 -> f1`` over ``sweep_time``, repeated every ``sweep_time``,
    amplitude tapered to zero (quintic) over ``taper_time`` at both ends of each sweep."""

    amplitude: float = param(0.5, "rad", 0.0, lo_open=False)
    f0: float = param(0.1, "Hz", 0.0)
    f1: float = param(1.0, "Hz", 0.0)
    sweep_time: float = param(20.0, "s", 0.0)
    taper_time: float = param(0.5, "s", 0.0)

    @property
    def period(self):
        return self.sweep_time

    def value(self, t):
        tau = jnp.mod(t, self.sweep_time)
        phase = 2.0 * jnp.pi * (self.f0 * tau + 0.5 * (self.f1 - self.f0) * tau * tau / self.sweep_time)
        window = _minjerk(tau / self.taper_time) * _minjerk((self.sweep_time - tau) / self.taper_time)
        return self.amplitude * window * jnp.sin(phase)


@params_dataclass
class MultiStep:
    """Levels held for ``slot_time`` each (cyclic); the last ``transition_time`` of every
    slot is a minimum-jerk transition to the next level. Period = n_levels * slot_time."""

    levels: tuple = (0.0, 0.6, -0.4, 0.9, 0.2, -0.8)
    slot_time: float = param(2.0, "s", 0.0)
    transition_time: float = param(0.4, "s", 0.0)

    def __post_init__(self):
        if isinstance(self.levels, (tuple, list)) and len(self.levels) < 2:
            raise ReferenceSpecError(f"MultiStep.levels = {self.levels!r}: expected at least 2 levels")

    @property
    def period(self):
        return len(self.levels) * self.slot_time

    def value(self, t):
        levels = jnp.stack([jnp.asarray(v, float) for v in self.levels])
        n = len(self.levels)
        tau = jnp.mod(t, n * self.slot_time)
        slot = jnp.clip(jnp.floor(tau / self.slot_time).astype(int), 0, n - 1)
        s = tau - slot * self.slot_time
        here = levels[slot]
        nxt = levels[(slot + 1) % n]
        blend = _minjerk((s - (self.slot_time - self.transition_time)) / self.transition_time)
        return here + (nxt - here) * blend


@params_dataclass
class Sawtooth:
    """Linear rise from -A to +A over ``rise_time``, then a C2 quintic return to -A over
    ``period - rise_time``. Phase-shifted so that r(0) = offset (mid-rise)."""

    amplitude: float = param(0.4, "rad", 0.0, lo_open=False)
    period_s: float = param(4.0, "s", 0.0)
    rise_time: float = param(3.4, "s", 0.0)
    offset: float = param(0.0, "rad", None, None)

    def __post_init__(self):
        if isinstance(self.rise_time, float) and isinstance(self.period_s, float):
            if not self.rise_time < self.period_s:
                raise ReferenceSpecError(
                    f"Sawtooth.rise_time = {self.rise_time!r} s: expected less than period_s = {self.period_s!r} s"
                )

    @property
    def period(self):
        return self.period_s

    def value(self, t):
        a, tr = self.amplitude, self.rise_time
        tf = self.period_s - tr
        tau = jnp.mod(t + 0.5 * tr, self.period_s)
        v = 2.0 * a / tr
        rise = -a + v * tau
        s = jnp.clip((tau - tr) / tf, 0.0, 1.0)
        ret = _quintic_hermite(s, a, v * tf, 0.0, -a, v * tf, 0.0)
        return self.offset + jnp.where(tau < tr, rise, ret)


@params_dataclass
class Spline:
    """Piecewise-cubic reference (e.g. a smoothed CSV): breakpoints ``x`` and
    coefficients ``c`` of :class:`scipy.interpolate.PPoly` (highest power first).
    Held constant (first/last value) outside the breakpoints; ``period_s`` is 0 for a
    non-periodic reference."""

    x: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0]))
    c: np.ndarray = field(default_factory=lambda: np.zeros((4, 1)))
    period_s: float = param(0.0, "s", 0.0, lo_open=False)
    source: str = static("", doc="where the samples came from")

    @property
    def period(self):
        return self.period_s if self.period_s > 0 else None

    def value(self, t):
        x = jnp.asarray(self.x)
        c = jnp.asarray(self.c)
        tc = jnp.clip(t, x[0], x[-1])
        i = jnp.clip(jnp.searchsorted(x, tc, side="right") - 1, 0, x.shape[0] - 2)
        dx = tc - x[i]
        out = c[0, i]
        for k in range(1, c.shape[0]):
            out = out * dx + c[k, i]
        return out


#: most kinds one :class:`Switched` batch may hold (a vmapped switch evaluates every branch)
MAX_KINDS = 8


def _node_types(td):
    nd = td.node_data()
    return (None if nd is None else nd[0], tuple(_node_types(c) for c in td.children()))


def _structure(reference):
    """What must agree for two references to be stacked: the pytree structure with its
    node classes (``PyTreeDef`` equality alone does not compare dataclass types), leaf
    shapes and dtypes."""
    leaves, treedef = jax.tree.flatten(reference)
    return (treedef, _node_types(treedef), tuple((np.shape(v), np.asarray(v).dtype.str) for v in leaves))


@dataclass(frozen=True)
class Switched:
    """A reference whose kind is data: ``branches[index]``.

    ``branches`` holds one reference of each kind (one instance per stackable
    structure, :func:`switched`); ``value(t)`` is ``jax.lax.switch(index, ...)`` over
    their ``value``, so :func:`evaluate` differentiates the chosen branch exactly as
    the reference alone. In a ``vmap`` with a batched ``index`` the switch becomes a
    select over every branch (each evaluated; fine for a handful of kinds, at most
    :data:`MAX_KINDS`). Results equal those of ``branches[index]`` alone.

    Attributes
    ----------
    index : int
        Which branch is the reference (0 .. len(branches) - 1).
    branches : tuple of references
        One reference per kind; the others than ``index`` are placeholders (valid
        references, so that evaluating them yields finite numbers).
    """

    index: Any
    branches: tuple

    def __post_init__(self):
        if not isinstance(self.branches, tuple) or not self.branches:
            raise ReferenceSpecError(f"Switched.branches = {self.branches!r}: expected a non-empty tuple of references")
        if len(self.branches) > MAX_KINDS:
            raise ReferenceSpecError(
                f"Switched has {len(self.branches)} kinds: expected at most {MAX_KINDS} (a batched switch "
                "evaluates every branch at every step)"
            )
        if isinstance(self.index, (int, np.integer)) and not 0 <= int(self.index) < len(self.branches):
            raise ReferenceSpecError(
                f"Switched.index = {self.index!r}: expected 0 .. {len(self.branches) - 1} (one per branch)"
            )

    @property
    def chosen(self):
        """The reference itself (``index`` must be concrete)."""
        return self.branches[int(np.asarray(self.index))]

    @property
    def period(self):
        return getattr(self.chosen, "period", None)

    def value(self, t):
        return jax.lax.switch(jnp.asarray(self.index, jnp.int32), [b.value for b in self.branches], t)


jax.tree_util.register_dataclass(Switched, data_fields=["index", "branches"], meta_fields=[])


def same_structure(references) -> bool:
    """Whether ``references`` stack as they are (one kind, the same array shapes)."""
    return len({_structure(r) for r in references}) <= 1


def switched(references) -> list:
    """The references of a batch as :class:`Switched` members of one structure.

    References that stack with each other (the same class and the same array shapes:
    two :class:`MultiStep` of six levels, two :class:`Spline` of as many breakpoints)
    share a branch; each further structure is one more branch, its first reference
    the placeholder of the members of other kinds.

    Returns
    -------
    list of Switched
        One per reference, in order; ``switched(refs)[i].chosen is refs[i]``.

    Raises
    ------
    ReferenceSpecError
        If the references have more than :data:`MAX_KINDS` structures, or one is
        already a :class:`Switched`.
    """
    refs = list(references)
    keys: dict = {}
    index = []
    for i, r in enumerate(refs):
        if isinstance(r, Switched):
            raise ReferenceSpecError(f"references[{i}] is a Switched reference: expected a plain reference kind")
        if not hasattr(r, "value"):
            raise ReferenceSpecError(f"references[{i}] = {r!r}: expected a reference with a value(t) method")
        index.append(keys.setdefault(_structure(r), len(keys)))
    if len(keys) > MAX_KINDS:
        kinds = sorted({type(r).__name__ for r in refs})
        raise ReferenceSpecError(
            f"the batch's references have {len(keys)} different structures (kinds {kinds}, or references of one "
            f"kind with arrays of different shapes, e.g. Spline breakpoints or MultiStep levels): expected at most "
            f"{MAX_KINDS} in one batch"
        )
    first = {}
    for j, r in zip(index, refs):
        first.setdefault(j, r)
    placeholders = [first[j] for j in range(len(keys))]
    out = []
    for j, r in zip(index, refs):
        branches = list(placeholders)
        branches[j] = r
        out.append(Switched(index=j, branches=tuple(branches)))
    return out


def evaluate(reference, t) -> Ref:
    """Angle and first three derivatives of ``reference`` at time ``t`` [s].

    Derivatives come from nested forward-mode differentiation (``jax.jvp``) of the
    closed form, so they are exact. Works under ``jit`` and ``vmap``.
    """
    t = jnp.asarray(t, float)
    if isinstance(reference, Switched):
        # every branch differentiated on its own, then the chosen one selected: in a
        # batch (a batched index) a switch is a select over the branches anyway, and the
        # derivatives of a switch's branches took about twice as long to compile
        refs = [evaluate(b, t) for b in reference.branches]
        i = jnp.asarray(reference.index, jnp.int32)
        return Ref(*(jax.lax.select_n(i, *(jnp.asarray(r[j], float) for r in refs)) for j in range(4)))
    f0 = reference.value

    def d1(s):
        return jax.jvp(f0, (s,), (jnp.ones_like(s),))[1]

    def d2(s):
        return jax.jvp(d1, (s,), (jnp.ones_like(s),))[1]

    def d3(s):
        return jax.jvp(d2, (s,), (jnp.ones_like(s),))[1]

    return Ref(f0(t), d1(t), d2(t), d3(t))


def sample(reference, times) -> Ref:
    """:func:`evaluate` at every time in ``times`` (shape (n,)) -> Ref of arrays (n,)."""
    return jax.jit(jax.vmap(lambda s: evaluate(reference, s)))(jnp.asarray(times, float))


#: most samples of a CSV reference (200 s at 1 kHz); checked while the file is read
MAX_CSV_ROWS = 200_000


def load_csv(path, smoothing: float | None = None, period: float = 0.0, cache: bool = True) -> Spline:
    """User reference from a CSV file of ``time, angle`` rows (s, rad; header optional).

    The samples are fitted by a penalised cubic smoothing spline
    (:func:`scipy.interpolate.make_smoothing_spline`); ``smoothing`` is its penalty
    ``lam`` (``None``: chosen by generalised cross-validation). Derivatives of the
    spline give speed, acceleration and (piecewise-constant) jerk.

    The fit is cached (``cache=True``): the spline of a file's exact bytes and
    ``smoothing`` is stored in ``<ehra cache>/csv-references/`` (:func:`ehra._cache.cache_dir`)
    and reused, so a second run with the same CSV does not fit again. Choosing ``lam`` by
    cross-validation dominates the cost: a 40,001-row file took 20 s of CPU to fit
    (0.35 s with a given ``smoothing``) and under 0.01 s when cached.

    Raises
    ------
    ReferenceSpecError
        If the file has fewer than 5 or more than :data:`MAX_CSV_ROWS` rows, a
        non-numeric value, non-finite values, or time that is not strictly increasing
        (the row is named), or the spline cannot be fitted.
    """
    from scipy.interpolate import PPoly, make_smoothing_spline

    path = Path(path)
    if not path.is_file():
        raise ReferenceSpecError(f"reference CSV {str(path)!r} {missing_file(path)}")
    cached = _cache_file(path, smoothing) if cache else None
    if cached is not None and cached.is_file():
        try:
            with np.load(cached) as z:
                return Spline(x=np.asarray(z["x"], float), c=np.asarray(z["c"], float), period_s=float(period),
                              source=str(path))
        except (OSError, ValueError, KeyError):
            pass  # unreadable cache entry: fit again (and rewrite it)
    rows = []
    with path.open(newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < 2:
                raise ReferenceSpecError(f"{path}:{lineno}: expected two columns 'time, angle', got {row!r}")
            if len(rows) >= MAX_CSV_ROWS:
                raise ReferenceSpecError(
                    f"{path}: more than {MAX_CSV_ROWS} samples: expected at most that (the smoothing spline's fit "
                    "grows with the samples); resample the reference, e.g. to the controller's sample time")
            try:
                rows.append((float(row[0]), float(row[1]), lineno))
            except ValueError:
                if not rows and lineno == 1:
                    continue  # header
                raise ReferenceSpecError(f"{path}:{lineno}: non-numeric value in {row!r}") from None
    if len(rows) < 5:
        raise ReferenceSpecError(f"{path}: expected at least 5 samples, got {len(rows)}")
    t = np.array([r[0] for r in rows])
    y = np.array([r[1] for r in rows])
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ReferenceSpecError(f"{path}: non-finite time or angle")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise ReferenceSpecError(
            f"{path}:{rows[i][2]}: time must be strictly increasing, got t = {float(t[i])!r} s after {float(t[i - 1])!r} s"
        )
    try:
        spl = make_smoothing_spline(t, y, lam=smoothing)
    except (ValueError, np.linalg.LinAlgError) as exc:  # e.g. scipy's "ill-posed" on badly scaled samples
        raise ReferenceSpecError(f"{path}: the smoothing spline cannot be fitted ({exc}): expected samples of a "
                                 "smooth angle; give reference.smoothing or resample the file") from None
    pp = PPoly.from_spline(spl)
    # keep only the pieces inside the data range
    keep = (pp.x[:-1] >= t[0] - 1e-12) & (pp.x[:-1] < t[-1])
    idx = np.nonzero(keep)[0]
    x = np.append(pp.x[idx], t[-1])
    c = pp.c[:, idx]
    if cached is not None:
        _store(cached, x, c)
    return Spline(
        x=np.asarray(x, float),
        c=np.asarray(c, float),
        period_s=float(period),
        source=str(path),
    )


def _cache_file(path: Path, smoothing) -> Path | None:
    import hashlib

    from ._cache import cache_dir

    try:
        digest = hashlib.sha256(path.read_bytes() + f"|lam={smoothing!r}|v1".encode()).hexdigest()
    except OSError:
        return None
    return cache_dir() / "csv-references" / f"{digest[:32]}.npz"


def _store(file: Path, x, c) -> None:
    """Write a cache entry atomically; a cache that cannot be written is skipped."""
    import os
    import tempfile

    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, suffix=".tmp.npz")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, x=x, c=c)
        os.replace(tmp, file)
    except OSError:
        pass


def report_infeasible(max_speed, limit, r_min, r_max, theta_min, theta_max, allow: bool, stacklevel: int = 2):
    """Raise (or with ``allow`` warn) when a reference is faster than the pump or leaves
    the stroke: the one decision and message of :func:`check_feasible` and of the batch
    checks of :func:`ehra.simulate_batch`.

    Parameters
    ----------
    max_speed, limit : float or array, shape (batch,)
        Peak reference speed and the pump's ideal limit ``D_p w_max / D_a`` [rad/s].
    r_min, r_max, theta_min, theta_max : float or array, shape (batch,)
        Reference angle range and the stroke's ends [rad].
    allow : bool
        Warn instead of raising.
    stacklevel : int
        Of the warning, as if the caller warned with it.

    Raises
    ------
    ReferenceSpecError
        If a limit is exceeded by any member and ``allow`` is false.
    """
    v, lim = np.broadcast_arrays(np.atleast_1d(np.asarray(max_speed, float)), np.asarray(limit, float))
    lo, hi = np.asarray(theta_min, float), np.asarray(theta_max, float)
    problems = []
    if np.any(v > lim):
        i = int(np.argmax(v - lim))
        problems.append(
            f"reference speed {float(v[i]):.4g} rad/s exceeds the pump limit D_p*w_max/D_a = {float(lim[i]):.4g} rad/s"
        )
    if np.any(np.asarray(r_max) > hi) or np.any(np.asarray(r_min) < lo):
        problems.append(
            f"reference angle range [{float(np.min(r_min)):.4g}, {float(np.max(r_max)):.4g}] rad leaves the stroke "
            f"[{float(np.min(lo)):.4g}, {float(np.max(hi)):.4g}] rad"
        )
    if problems:
        msg = "; ".join(problems)
        if not allow:
            raise ReferenceSpecError(msg + " (pass allow_infeasible=True to run it anyway)")
        warnings.warn(msg, stacklevel=stacklevel + 1)


def check_feasible(reference, rig, duration: float, allow: bool = False) -> dict:
    """Check that ``reference`` is realisable by ``rig`` over ``[0, duration]``.

    The actuator speed must stay below the pump's ideal limit
    ``D_p w_max / D_a`` and the angle inside the stroke.

    Returns
    -------
    dict
        ``max_speed_rad_s``, ``speed_limit_rad_s``, ``peak_rad``.

    Raises
    ------
    ReferenceSpecError
        If a limit is exceeded and ``allow`` is false (with ``allow`` a warning is issued).
    """
    dt = float(rig.control.sample_time)
    times = np.arange(0.0, duration + 0.5 * dt, dt)
    ref = sample(reference, times)
    max_speed = float(np.max(np.abs(np.asarray(ref.r1))))
    peak = float(np.max(np.abs(np.asarray(ref.r))))
    limit = float(rig.pump.displacement * rig.drive.speed_limit / rig.actuator.displacement)
    r = np.asarray(ref.r)
    report_infeasible(max_speed, limit, r.min(), r.max(), rig.actuator.theta_min, rig.actuator.theta_max, allow,
                      stacklevel=2)
    return {"max_speed_rad_s": max_speed, "speed_limit_rad_s": limit, "peak_rad": peak}


CASES = ("sinusoidal", "chirp", "multistep", "sawtooth")


def paper_case(name: str):
    """Reference of a case of study ``ehra-paper-v1`` (``shared/reference-rig.md``)."""
    if name == "sinusoidal":
        return Sine(amplitude=0.5, frequency=0.5)
    if name == "chirp":
        return Chirp(amplitude=0.5, f0=0.1, f1=1.0, sweep_time=20.0, taper_time=0.5)
    if name == "multistep":
        return MultiStep(levels=(0.0, 0.6, -0.4, 0.9, 0.2, -0.8), slot_time=2.0, transition_time=0.4)
    if name == "sawtooth":
        return Sawtooth(amplitude=0.4, period_s=4.0, rise_time=3.4)
    raise ReferenceSpecError(f"unknown case {name!r}: expected one of {list(CASES)}")
