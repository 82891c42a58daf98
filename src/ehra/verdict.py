"""The verdict of a run: ``ok`` only when the run is finite, stable, within pressure, not
pinned at the command limit **and tracks its reference**.

:func:`judge` reads the streaming health figures that every closed loop accumulates
(:func:`ehra.metrics.health_update`, on the *true* plant signals and every sample, so a
decimated or batched run is judged exactly as a full-rate one) and returns a
:class:`Verdict`: a ``status``, a one-line ``message`` and every :class:`Finding` that
failed, each with the time, the signal and the figure that triggered it.

Statuses, in the order a run's ``status`` is chosen when several findings fail (the
first is the most fundamental; every failed finding is listed):

============= ===========================================================================
status        when (thresholds: the module constants below)
============= ===========================================================================
nonfinite     a plant state or the command became NaN or infinite
diverged      the true angle left the stroke by more than half the stroke length
              (:data:`DIVERGED_STROKE_FRACTION`), or ``max |e|`` exceeds
              :data:`ABSURD_ERROR_FACTOR` times the reference range (at least 5 % of
              the stroke)
frozen        the true angle did not move at all (range <= :data:`FROZEN_RANGE_RAD`)
              while the command RMS exceeded :data:`FROZEN_COMMAND_FRACTION` of the
              speed limit: a broken or locked plant
unstable      the command carries oscillation power the reference does not need
              (below)
overpressure  a true chamber pressure exceeded the rig's one pressure limit,
              :func:`ehra.metrics.pressure_limit` = charge pressure + relief crack
              (the relief valve opens: the loop leans on a safety valve; the design
              model has no relief: any such pressure counts)
saturated     the command sat at the drive speed limit more than
              :data:`SATURATED_FRACTION` of the run
poor_tracking the run is healthy but does not track: ``RMSE / S`` exceeds
              :data:`POOR_TRACKING_RATIO`, ``S`` the RMS of the reference's motion from
              the start angle, ``sqrt(mean (r - theta_0)^2)``, at least
              :data:`TRACKING_FLOOR_FRACTION` of the stroke (a regulation run)
ok            none of the above: healthy **and** tracking
============= ===========================================================================

Health and tracking. ``poor_tracking`` is a status of its own, the last in precedence:
``ok`` means healthy *and* tracking, so every reader of the status (``ehra run``'s exit
code 8, the tuner's held-out check, ``ehra reproduce``'s tables and ``status`` column)
gets the tracking judgement without a second rule. Where a run only has to be
healthy -- the tuner's training constraint (its objective measures tracking), a sweep's
``failed`` rows (a poor-tracking row keeps its scores, its ``status`` is the verdict's
``poor_tracking``, not ``ok``), ``ehra reproduce``'s "some runs failed" -- the reader takes
:attr:`Verdict.healthy`. :attr:`Verdict.healthy` says whether
the run is healthy regardless of tracking (its only finding, if any, is
``poor_tracking``); :attr:`Verdict.tracking_ratio` is ``RMSE / S``. ``RMSE / S = 1`` is
what an actuator that never moves from ``theta_0`` scores on a reference that starts
there; a pure lag ``phi`` on a sinusoid scores ``2 sin(phi / 2)``, so the threshold 0.3
is a lag of about 17 deg or an amplitude error of 30 %. Measured on the rig family (0.5-rad
0.5-Hz sinusoid, 3 s, ``tests/test_rig_family.py``): the pre-issue-23 default PID scored
0.30-1.34 (RMSE 0.10-0.48 rad on ``S = 0.354`` rad), the default PIDFF 0.004-0.08.

Instability. The command ``u`` and the command the reference needs,
``u_r = (D_a/D_p) r'``, pass through the same band-pass: two first-order high-passes at
``f_lo = w_h / (3 * 2 pi)`` (a third of the design model's hydraulic natural
frequency: a loop made unstable by its gain oscillates near or above ``w_h``, so the
band holds the oscillation and little of a slow reference) and a first-order low-pass
at ``f_hi = 0.1 / dt`` (keeps sample-rate sensor noise and chatter out). The run is cut
into :data:`ehra.metrics.N_SEGMENTS` equal segments; a segment *oscillates* when the
band RMS of ``u`` exceeds ``K`` times that of ``u_r`` plus a floor,
``K =`` :data:`BAND_REFERENCE_FACTOR`, floor ``=`` :data:`BAND_FLOOR_FRACTION` of the
speed limit. ``unstable`` when the last :data:`SUSTAINED_SEGMENTS` segments all
oscillate (a sustained oscillation), or when the band RMS of ``u`` rose over each of the
last three segments to at least :data:`GROWTH_FACTOR` times its smallest value (segment 0,
the start transient, excluded) with an excess over ``K`` times the reference's of at
least a third of the floor (a growing oscillation caught before it is large).

Measured on ``ehra-rig-v1`` (hifi and design plants, the four cases, the paper's
disturbance, 20 s, every default controller): band RMS of ``u`` 0.3-5.1 rad/s, against a
floor of 9.4 rad/s; PID with ``kp = 1000`` on the hifi plant: 57 rad/s, sustained;
``kp = 400`` on the design model: 2, 7, 41, 175, 232 rad/s over the first segments
(``docs/results.md``, "Verdict").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .metrics import pressure_limit

__all__ = [
    "Finding",
    "Verdict",
    "judge",
    "judge_batch",
    "STATUSES",
    "EXIT_CODES",
    "HEALTHY_STATUSES",
    "SATURATED_FRACTION",
    "POOR_TRACKING_RATIO",
    "TRACKING_FLOOR_FRACTION",
    "pressure_limit",
    "BAND_REFERENCE_FACTOR",
    "BAND_FLOOR_FRACTION",
    "SUSTAINED_SEGMENTS",
    "GROWTH_FACTOR",
]

STATUSES = ("ok", "nonfinite", "diverged", "frozen", "unstable", "overpressure", "saturated", "poor_tracking")
"""Every status, ``ok`` first, then the failures in the order of precedence."""

HEALTHY_STATUSES = ("ok", "poor_tracking")
"""The statuses of a healthy run (:attr:`Verdict.healthy`): its scores are valid, whether it
tracks or not (readers of a status string, e.g. a table's ``status`` column)."""

EXIT_CODES = {
    "ok": 0,
    "nonfinite": 1,
    "diverged": 3,
    "frozen": 4,
    "unstable": 5,
    "overpressure": 6,
    "saturated": 7,
    "poor_tracking": 8,
}
"""Exit code of ``ehra run`` per status (2 is the CLI's configuration error)."""

SATURATED_FRACTION = 0.05
BAND_REFERENCE_FACTOR = 3.0
BAND_FLOOR_FRACTION = 0.03
SUSTAINED_SEGMENTS = 2
GROWTH_FACTOR = 3.0
DIVERGED_STROKE_FRACTION = 0.5
ABSURD_ERROR_FACTOR = 10.0
FROZEN_RANGE_RAD = 1e-9
FROZEN_COMMAND_FRACTION = 1e-3
POOR_TRACKING_RATIO = 0.3
TRACKING_FLOOR_FRACTION = 0.01


@dataclass(frozen=True)
class Finding:
    """One failed check.

    Attributes
    ----------
    status : str
        One of :data:`STATUSES` (not ``ok``).
    time_s : float
        When it triggered [s] (first time over the threshold, or the start of the
        segment where the oscillation was first found).
    signal : str
        The signal it was found on.
    value : float
        The figure (units of ``signal``).
    threshold : float
        The threshold it was compared with.
    text : str
        One sentence with all of the above.
    """

    status: str
    time_s: float
    signal: str
    value: float
    threshold: float
    text: str

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("status", "time_s", "signal", "value", "threshold", "text")}


@dataclass(frozen=True)
class Verdict:
    """Status of one run with every finding that failed (see the module docstring)."""

    status: str
    findings: tuple = field(default_factory=tuple)

    tracking_ratio: float = float("nan")

    @property
    def ok(self) -> bool:
        """Healthy and tracking."""
        return self.status == "ok"

    @property
    def healthy(self) -> bool:
        """No finding other than ``poor_tracking`` (finite, stable, within pressure, not pinned)."""
        return all(f.status == "poor_tracking" for f in self.findings)

    @property
    def message(self) -> str:
        if not self.findings:
            return "ok"
        return "; ".join(f.text for f in self.findings)

    def to_dict(self) -> dict:
        return {"status": self.status, "message": self.message, "healthy": self.healthy,
                "tracking_ratio": self.tracking_ratio, "findings": [f.to_dict() for f in self.findings]}


def _f(x) -> float:
    return float(np.asarray(x))


def _unstable(h: dict) -> Finding | None:
    bu = np.asarray(h["seg_band_u_rms"], float)
    br = np.asarray(h["seg_band_ref_rms"], float)
    seg_n = len(bu)
    duration = _f(h["n"]) * _f(h.get("sample_time", np.nan))
    floor = BAND_FLOOR_FRACTION * _f(h["u_limit"])
    thresh = BAND_REFERENCE_FACTOR * br + floor
    osc = bu > thresh
    band = f"u band-passed {_f(h['f_lo']):.3g}-{_f(h['f_hi']):.3g} Hz"
    seg_len = duration / seg_n if np.isfinite(duration) else np.nan
    if np.all(osc[-SUSTAINED_SEGMENTS:]):
        j = seg_n - 1
        while j > 0 and osc[j - 1]:
            j -= 1
        worst = int(np.argmax(bu[j:])) + j
        return Finding(
            "unstable", j * seg_len, band, float(bu[worst]), float(thresh[worst]),
            f"unstable: sustained oscillation of the command from t = {j * seg_len:.3g} s, RMS of the {band} "
            f"{bu[worst]:.3g} rad/s > {BAND_REFERENCE_FACTOR:g} x the reference's {br[worst]:.3g} + "
            f"{floor:.3g} rad/s",
        )
    if seg_n >= 4:
        tail = bu[-3:]
        base = float(np.min(bu[1:]))
        excess = bu[-1] - BAND_REFERENCE_FACTOR * br[-1]
        if np.all(np.diff(tail) > 0) and bu[-1] >= GROWTH_FACTOR * max(base, 1e-300) and excess >= floor / 3.0:
            t0 = (seg_n - 3) * seg_len
            return Finding(
                "unstable", t0, band, float(bu[-1]), float(GROWTH_FACTOR * base),
                f"unstable: growing oscillation of the command from t = {t0:.3g} s, RMS of the {band} rose to "
                f"{bu[-1]:.3g} rad/s, {bu[-1] / max(base, 1e-300):.3g} x its smallest segment value "
                f"{base:.3g} rad/s (limit {GROWTH_FACTOR:g} x)",
            )
    return None


def _tracking(h: dict) -> tuple[float, Finding | None]:
    """``RMSE / S`` (module docstring) and the ``poor_tracking`` finding if it fails."""
    if "e_rms" not in h or "r_rms_from_start" not in h:
        return float("nan"), None
    stroke = _f(h["theta_max"]) - _f(h["theta_min"])
    scale = max(_f(h["r_rms_from_start"]), TRACKING_FLOOR_FRACTION * stroke)
    ratio = _f(h["e_rms"]) / scale
    if not ratio > POOR_TRACKING_RATIO:
        return ratio, None
    seg = np.asarray(h["seg_e_rms"], float)
    duration = _f(h["n"]) * _f(h.get("sample_time", np.nan))
    bad = np.nonzero(seg > POOR_TRACKING_RATIO * scale)[0]
    t0 = (int(bad[0]) if bad.size else 0) * duration / len(seg)
    return ratio, Finding(
        "poor_tracking", t0, "error", ratio, POOR_TRACKING_RATIO,
        f"poor_tracking: RMSE {_f(h['e_rms']):.4g} rad is {ratio:.3g} x the reference's RMS motion from the start "
        f"angle ({scale:.4g} rad; limit {POOR_TRACKING_RATIO:g} x), first over it in the segment from t = {t0:.3g} s",
    )


def judge(health: dict | None, first_bad_step: int = -1, sample_time: float = float("nan")) -> Verdict:
    """Verdict of one run.

    Parameters
    ----------
    health : dict or None
        Figures of :func:`ehra.metrics.health_finalize` for one run (scalars and
        ``(N_SEGMENTS,)`` arrays); ``None`` judges finiteness only.
    first_bad_step : int
        First control step with a non-finite state, -1 if none.
    sample_time : float
        Control period [s].

    Returns
    -------
    Verdict
    """
    found: list[Finding] = []
    ratio = float("nan")
    k = int(first_bad_step)
    if k >= 0:
        t = k * sample_time
        found.append(Finding("nonfinite", t, "state", float("nan"), float("nan"),
                             f"nonfinite: a plant state or the command became non-finite at step {k} (t = {t:.6g} s)"))
    if health is not None and k < 0:
        h = dict(health)
        h.setdefault("sample_time", sample_time)
        stroke = _f(h["theta_max"]) - _f(h["theta_min"])
        t_out = _f(h["t_theta_out"])
        lo, hi = _f(h["theta_low"]), _f(h["theta_high"])
        if t_out >= 0:
            val = max(hi - _f(h["theta_max"]), _f(h["theta_min"]) - lo)
            found.append(Finding(
                "diverged", t_out, "theta", val, DIVERGED_STROKE_FRACTION * stroke,
                f"diverged: the angle left the stroke by {val:.4g} rad (> {DIVERGED_STROKE_FRACTION:g} x the "
                f"{stroke:.4g}-rad stroke) at t = {t_out:.6g} s",
            ))
        else:
            e_lim = ABSURD_ERROR_FACTOR * max(_f(h["r_range"]), 0.05 * stroke)
            if _f(h["e_max"]) > e_lim:
                found.append(Finding(
                    "diverged", _f(h["t_e_max"]), "error", _f(h["e_max"]), e_lim,
                    f"diverged: max |e| = {_f(h['e_max']):.4g} rad at t = {_f(h['t_e_max']):.6g} s exceeds "
                    f"{ABSURD_ERROR_FACTOR:g} x the reference range ({e_lim:.4g} rad)",
                ))
        th_range = hi - lo
        if th_range <= FROZEN_RANGE_RAD and _f(h["u_rms"]) > FROZEN_COMMAND_FRACTION * _f(h["u_limit"]):
            found.append(Finding(
                "frozen", 0.0, "theta", th_range, FROZEN_RANGE_RAD,
                f"frozen: the angle did not move (range {th_range:.3g} rad) while the command RMS was "
                f"{_f(h['u_rms']):.4g} rad/s",
            ))
        un = _unstable(h)
        if un is not None:
            found.append(un)
        if _f(h["t_p_over"]) >= 0:
            found.append(Finding(
                "overpressure", _f(h["t_p_over"]), "p1/p2 (true)", _f(h["p_max"]), _f(h["p_limit"]),
                f"overpressure: true chamber pressure reached {_f(h['p_max']) / 1e6:.4g} MPa (at t = "
                f"{_f(h['t_p_max']):.6g} s), above the pressure limit (charge + relief crack) "
                f"{_f(h['p_limit']) / 1e6:.4g} MPa "
                f"first at t = {_f(h['t_p_over']):.6g} s",
            ))
        if _f(h["saturated_frac"]) > SATURATED_FRACTION:
            found.append(Finding(
                "saturated", _f(h["t_sat"]), "u", _f(h["saturated_frac"]), SATURATED_FRACTION,
                f"saturated: the command was at the {_f(h['u_limit']):.4g} rad/s speed limit "
                f"{100 * _f(h['saturated_frac']):.3g} % of the time (limit {100 * SATURATED_FRACTION:g} %), "
                f"first at t = {_f(h['t_sat']):.6g} s",
            ))
        ratio, tr = _tracking(h)
        if tr is not None:
            found.append(tr)
    found.sort(key=lambda f: STATUSES.index(f.status))
    return Verdict(found[0].status if found else "ok", tuple(found), ratio)


def judge_batch(health: dict | None, first_bad_step, sample_time: float) -> list[Verdict]:
    """:func:`judge` for every member of a batch (health arrays with a leading batch axis)."""
    fbs = np.atleast_1d(np.asarray(first_bad_step))
    out = []
    for i in range(fbs.shape[0]):
        hi = None if health is None else {k: np.asarray(v)[i] for k, v in health.items()}
        out.append(judge(hi, int(fbs[i]), sample_time))
    return out
