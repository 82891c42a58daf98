"""Rig-aware design rules: the default gains follow the rig they run on.

Every gain field whose default is ``None`` is computed here from the rig when the
controller's ``make_params`` runs (an explicit value always wins). The rules use the
figures of :func:`rig_numbers` -- the design model's hydraulic natural frequency and
damping at mid stroke, the pump's cross-port leakage, the drive time constant, the sample
time and the loop delay -- and are documented with their measured margins in
``docs/controllers.md`` ("Design rules"). :func:`ehra.margins.margins` checks the result
on the linearised sampled loop (``tests/test_margins.py``, ``tests/test_rig_family.py``).

The rules need concrete rig values (floats or NumPy scalars): a rig of JAX tracers
(differentiating through ``make_params``) must give every gain explicitly.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ..errors import ConfigError

__all__ = [
    "rig_numbers",
    "pi_loop_gain",
    "GM_TARGET_DB",
    "PM_TARGET_DEG",
    "DESIGN_GM_FLOOR_DB",
    "INTEGRAL_RATIO",
    "PID_INTEGRAL_RATIOS",
    "integrator_phase_margin",
    "DELAY_SAMPLES",
    "ZETA_TARGET",
    "fill",
    "pid_defaults",
    "pidff_lead",
    "time_scale",
    "BACKSTEPPING_S_MAX",
    "backstepping_defaults",
    "fsmc_defaults",
    "fpid_defaults",
    "FPID_SCHEDULE",
    "FPID_KD_TIME",
]

GM_TARGET_DB = 7.0
"""Gain margin [dB] the PID-type rules aim at on their plant (the sampled design model with
the pump's cross-port leakage, :func:`_plant_ss`) with and without drive lag, with delay:
1 dB above the 6 dB the sampled loop is required to keep
(``tests/test_margins.py``). The loop gain of a PI(D) on the angle error is bounded by the
hydraulic resonance (``K <~ 2 zeta_h w_h / GM``), so every dB costs 12 % of the bandwidth;
measured on the rig family (3-s 0.5-Hz sinusoid), 10 -> 7 dB lowered FPID's RMSE by 0-36 %
(``docs/controllers.md``). FPID's fuzzy schedule is covered: its rule checks the largest
scheduled gain."""

DESIGN_GM_FLOOR_DB = 2.0
"""Gain margin [dB] the PID-type rules keep on the design model *without* the pump's
leakage (a tighter pump or thicker oil than the rating; the controllers' own model): the
loop must be stable there at every gain factor up to this (measured on the family: without
it the PID rule's default on ``big-actuator`` has -2.3 dB there, docs/controllers.md)."""

PM_TARGET_DEG = 30.0
"""Phase margin [deg] the PID-type rules aim at: the 30 deg the sampled loop is required to
keep (``tests/test_margins.py``). A PI(D) on the angle error has its gain bounded by the
hydraulic resonance (:data:`GM_TARGET_DB`); the phase margin is what its integral corner
(PID, :data:`PID_INTEGRAL_RATIOS`) and the pressure feedback against the drive lag (FPID,
:func:`pressure_feedback_gain`) spend to track. Measured on the rig family (3-s 0.5-Hz
sinusoid), 45 -> 30 deg: docs/controllers.md ("Defaults against tuned")."""

INTEGRAL_RATIO = 5.0
"""FPID: integral corner ``ki/kp = K / INTEGRAL_RATIO`` (``K = kp D_p/D_a`` the loop gain)."""

PID_INTEGRAL_RATIOS = (1.0, 0.7, 0.5, 0.35)
"""PID / PIDFF: the candidate ratios ``K / w_i`` of loop gain to integral corner
(``ki/kp = w_i = K / ratio``); the rule takes the one whose largest passing ``K`` gives the
largest acceleration constant ``K w_i = K^2 / ratio`` (the low-frequency loop gain
``L ~ K w_i / s^2`` that sets the error on a slow reference and the decay of the load sag).
Below 1 the corner sits above the loop gain: a type-2 loop whose phase margin is at most
:func:`integrator_phase_margin` of the ratio."""


DELAY_SAMPLES = 1.5
"""Loop delay the rules allow for, in samples: half a sample of zero-order hold plus one
sample of computation or transport delay."""

ZETA_TARGET = 0.5
"""Damping ratio of the hydraulic mode that FPID's dynamic pressure feedback aims at."""


def _f(x) -> float:
    return float(np.asarray(x))


def rig_numbers(rig) -> dict:
    """The rig-derived figures the design rules use (plain floats, SI).

    Returns
    -------
    dict
        ``beta_design`` [Pa] (:meth:`ehra.params.Rig.design_bulk_modulus`), ``w_h`` [rad/s]
        and ``zeta_h`` [-] of the design model's hydraulic mode at mid stroke
        (``w_h^2 = b c + f D_a``, ``2 zeta_h w_h = b + c``, ``b = B/J``, ``c = f k_l``,
        ``f = f(0)``), ``g0 = f(0) D_p`` [1/s^2 per rad/s], ``pump_ratio = D_p/D_a`` [-],
        ``tau_drive`` [s], ``sample_time`` [s], ``t_delay = DELAY_SAMPLES * dt`` [s],
        ``pump_full_flow`` [m^3/s], ``relief_rated_flow`` [m^3/s], ``check_area`` [m^2].
    """
    d = rig.design()
    f0 = _f(d.f(0.0))
    b = _f(d.viscous) / _f(d.inertia)
    c = f0 * _f(d.k_l)
    wh2 = b * c + f0 * _f(d.displacement)
    w_h = math.sqrt(wh2) if wh2 >= 0 else float("nan")
    if not (math.isfinite(w_h) and w_h > 0 and math.isfinite(b + c)):
        raise ConfigError(
            f"rig: the design model's hydraulic natural frequency w_h = sqrt((B/J) f k_l + f D_a) = {w_h!r} rad/s "
            f"(actuator.inertia = {_f(d.inertia)!r} kg m^2, actuator.displacement = {_f(d.displacement)!r} m^3/rad, "
            f"design bulk modulus = {_f(d.bulk_modulus)!r} Pa, volumes {_f(d.volume_1)!r}, {_f(d.volume_2)!r} m^3): "
            "expected a finite positive value -- the rig's values are outside what float64 can resolve, "
            "so no default gain can follow it (give every gain explicitly, or a physical rig)"
        )
    dt = _f(rig.control.sample_time)
    # the pump's cross-port leakage (its volumetric efficiency): linear in the pressure
    # difference like the cross-vane leakage, in every hifi run that does not switch it off
    pump_leak = _f(rig.pump.leakage_coefficient) if rig.effects.pump_leakage else 0.0
    return {
        "beta_design": _f(rig.design_bulk_modulus()),
        "w_h": w_h,
        "zeta_h": (b + c) / (2.0 * w_h),
        "g0": f0 * _f(d.pump_displacement),
        "pump_ratio": _f(d.pump_displacement) / _f(d.displacement),
        "visc_rate": b,
        "leak_rate": c,
        "pump_leak_rate": f0 * pump_leak * _f(d.inertia) / _f(d.displacement),
        "tau_drive": _f(rig.drive.time_constant),
        "sample_time": dt,
        "t_delay": DELAY_SAMPLES * dt,
        "pump_full_flow": _f(rig.pump_full_flow()),
        "relief_rated_flow": _f(rig.relief_flow_rating()),
        "check_area": _f(rig.check_valve_area()),
    }


def _plant_ss(n: dict, drive: bool):
    """The rules' plant: the design model with the pump's cross-port leakage added to the
    cross-vane leakage (``c + pump_leak_rate``: the linear part of the high-fidelity plant),
    sampled (ZOH at ``dt``), with or without the drive lag, plus one sample of command
    delay: states ``[theta, omega, x3, (w_motor), u_delayed]``, input the command, measured
    ``theta`` and ``x3``. Returns ``(A, B, c_theta, c_x3)`` (numpy)."""
    from scipy.linalg import expm

    b, g0, dt = n["visc_rate"], n["g0"], n["sample_time"]
    fda = n["w_h"] ** 2 - b * n["leak_rate"]  # f(0) D_a
    c = n["leak_rate"] + n["pump_leak_rate"]
    if drive:
        tau = n["tau_drive"]
        a = np.array([[0, 1, 0, 0], [0, -b, 1, 0], [0, -fda, -c, g0], [0, 0, 0, -1 / tau]], float)
        bu = np.array([0, 0, 0, 1 / tau], float)
    else:
        a = np.array([[0, 1, 0], [0, -b, 1], [0, -fda, -c]], float)
        bu = np.array([0, 0, g0], float)
    m = a.shape[0]
    aug = np.zeros((m + 1, m + 1))
    aug[:m, :m] = a * dt
    aug[:m, m] = bu * dt
    e = expm(aug)
    ad, bd = e[:m, :m], e[:m, m]
    # one sample of delay: the plant integrates the command of the previous sample
    A = np.zeros((m + 1, m + 1))
    A[:m, :m] = ad
    A[:m, m] = bd
    B = np.zeros(m + 1)
    B[m] = 1.0
    ct = np.zeros(m + 1)
    ct[0] = 1.0
    cx = np.zeros(m + 1)
    cx[2] = 1.0
    return A, B, ct, cx


@functools.lru_cache(maxsize=256)
def _plant_cached(key: tuple, drive: bool):
    return _plant_ss(dict(key), drive)


def _loop_ss(n: dict, drive: bool, kp: float, ki: float, kd: float = 0.0, tf: float = 0.0,
             kpf: float = 0.0, tau_pf: float = 1.0):
    """Open loop broken at the command, ``(A, B, C)``: sampled plant + the PID / FPID law of
    ``pid.py`` / ``fpid.py`` at its linear point (``r = 0``, ``e = -theta``; PID integral
    updated before use, filtered derivative, high-passed pressure feedback)."""
    Ap, Bp, ct, cx = _plant_cached(_key(n), drive)
    dt = n["sample_time"]
    npl = Ap.shape[0]
    # controller states: integ, e_prev, de, x3_lp
    N = npl + 4
    A = np.zeros((N, N))
    A[:npl, :npl] = Ap
    B = np.zeros(N)
    B[:npl] = Bp
    e_row = np.zeros(N)
    e_row[:npl] = -ct  # e_k = -theta_k
    x3_row = np.zeros(N)
    x3_row[:npl] = cx
    i_int, i_ep, i_de, i_lp = npl, npl + 1, npl + 2, npl + 3
    integ_new = e_row * dt
    integ_new[i_int] += 1.0
    de_new = (e_row.copy())
    de_new[i_ep] -= 1.0
    de_new = de_new / (tf + dt)
    de_new[i_de] += tf / (tf + dt)
    a_lp = dt / (tau_pf + dt)
    lp_new = a_lp * x3_row
    lp_new[i_lp] += 1.0 - a_lp
    C = kp * e_row + ki * integ_new + kd * de_new - kpf * (x3_row - lp_new)
    A[i_int] = integ_new
    A[i_ep] = e_row
    A[i_de] = de_new
    A[i_lp] = lp_new
    return A, B, C


@functools.lru_cache(maxsize=512)
def _resolvent(key: tuple, drive: bool, tf: float, tau_pf: float):
    """``(zI - A)^-1 B`` of :func:`_loop_ss` on the rules' frequency grid (2000 log-spaced
    points from ``1e-3 w_h`` to Nyquist): ``A`` and ``B`` do not depend on the gains (only
    ``C`` does), so one solve serves every gain the rules try."""
    n = dict(key)
    A, B, _ = _loop_ss(n, drive, 0.0, 0.0, 0.0, tf, 0.0, tau_pf)
    dt = n["sample_time"]
    w = np.logspace(math.log10(1e-3 * n["w_h"]), math.log10(0.999 * math.pi / dt), 2000)
    z = np.exp(1j * w * dt)
    M = z[:, None, None] * np.eye(A.shape[0])[None] - A[None]
    X = np.linalg.solve(M, np.broadcast_to(B[:, None], (len(z), A.shape[0], 1)))[..., 0]
    X.setflags(write=False)
    return X


def _rho(A, B, C, a):
    return float(np.max(np.abs(np.linalg.eigvals(A + a * np.outer(B, C)))))


def _ok(n: dict, kp, ki, kd=0.0, tf=0.0, kpf=0.0, tau_pf=1.0, gm_db=GM_TARGET_DB, pm_deg=None) -> bool:
    """The sampled loop on the rules' plant (:func:`_plant_ss`, with and without the drive
    lag) is stable at the gain, at every gain factor up to ``gm_db`` (default
    :data:`GM_TARGET_DB`), and keeps ``pm_deg`` of phase margin (default
    :data:`PM_TARGET_DEG`); without the pump's leakage it is stable up to
    :data:`DESIGN_GM_FLOOR_DB`."""
    gm_t = 10 ** (gm_db / 20.0)
    pm_t = PM_TARGET_DEG if pm_deg is None else pm_deg
    rows = {}
    for drive in (True, False):
        A, B, C = _loop_ss(n, drive, kp, ki, kd, tf, kpf, tau_pf)
        for a in (1.0, 0.5 * (1.0 + gm_t), gm_t):
            if _rho(A, B, C, a) >= 1.0:
                return False
        rows[drive] = C
    if n["pump_leak_rate"] > 0.0:  # and without the pump's leakage: DESIGN_GM_FLOOR_DB
        n0 = {**n, "pump_leak_rate": 0.0}
        for drive in (True, False):
            A, B, C = _loop_ss(n0, drive, kp, ki, kd, tf, kpf, tau_pf)
            for a in (1.0, 10 ** (DESIGN_GM_FLOOR_DB / 20.0)):
                if _rho(A, B, C, a) >= 1.0:
                    return False
    for drive, C in rows.items():
        # phase margin on the frequency response of L = -C (zI - A)^-1 B
        L = -(_resolvent(_key(n), drive, float(tf), float(tau_pf)) @ C)
        k = np.nonzero(np.diff(np.sign(np.abs(L) - 1.0)) != 0)[0]
        for i in k:
            if abs(math.degrees(np.angle(-L[i]))) < pm_t:
                return False
    return True


def _largest_gain(n: dict, kpf, tau_pf, kd_time, tf, ratio, gm_db, pm_deg, k_min=0.0):
    """The descending scan of :func:`pi_loop_gain`; ``None`` if no value down to
    ``max(k_min, 1e-4 w_h)`` passes."""
    for K in n["w_h"] * np.logspace(math.log10(3.0), -4.0, 80):
        if K < k_min:
            return None
        kp = K / n["pump_ratio"]
        if _ok(n, kp, kp * K / ratio, kp * kd_time, tf, kpf, tau_pf, gm_db, pm_deg):
            return float(K)
    return None


def pi_loop_gain(n: dict, kpf: float = 0.0, tau_pf: float = 1.0, kd_time: float = 0.0, tf: float = 0.0,
                 ratio: float = INTEGRAL_RATIO, gm_db: float = GM_TARGET_DB, pm_deg: float | None = None) -> float:
    """Largest loop gain ``K = kp D_p/D_a`` [1/s] of the PI law ``kp e + (kp K/ratio) int e``
    (with an optional derivative ``kd = kp kd_time`` and high-passed pressure feedback
    ``kpf``) for which :func:`_ok` holds at ``gm_db`` and ``pm_deg``: a descending scan over
    80 log-spaced values from ``3 w_h`` down to ``1e-4 w_h``; the first that passes (the
    last if none does)."""
    K = _largest_gain(n, kpf, tau_pf, kd_time, tf, ratio, gm_db, pm_deg)
    return float(1e-4 * n["w_h"]) if K is None else K


def pressure_feedback_gain(n: dict, tau_pf: float) -> float:
    """FPID's pressure-feedback gain ``kpf`` [(rad/s)/(rad/s^2)]: the value that lifts the
    design model's damping to :data:`ZETA_TARGET` (``g0 kpf = 2 (zeta_t - zeta_h) w_h``),
    multiplied by 0.8 until the loop with a negligible PI part passes :func:`_ok`."""
    kpf = max(2.0 * (ZETA_TARGET - n["zeta_h"]) * n["w_h"], 0.0) / n["g0"]
    K = 1e-3 * n["w_h"]
    kp = K / n["pump_ratio"]
    for _ in range(40):
        if _ok(n, kp, kp * K / INTEGRAL_RATIO, 0.0, 0.0, kpf, tau_pf):
            return kpf
        kpf *= 0.8
    return 0.0


def integrator_phase_margin(ratio: float) -> float:
    """Phase margin [deg] of ``L = K (s + K/ratio) / s^2`` (the PI law on a pure integrator,
    no lag): ``atan(ratio x)`` with the crossover ``x = w_c / K``,
    ``x^2 = (1 + sqrt(1 + 4 / ratio^2)) / 2`` (51.8 deg at ratio 1, 32.8 deg at 0.35). The
    lag and delay only take from it, so no gain passes a target above it."""
    x = math.sqrt(0.5 * (1.0 + math.sqrt(1.0 + 4.0 / ratio**2)))
    return math.degrees(math.atan(ratio * x))


@functools.lru_cache(maxsize=4096)
def _pid_rule(key: tuple) -> tuple:
    n = dict(key)
    best = None  # (K, ratio) with the largest K^2 / ratio
    for ratio in PID_INTEGRAL_RATIOS:
        if integrator_phase_margin(ratio) <= PM_TARGET_DEG:
            continue
        # a smaller ratio wins only with K > K_best sqrt(ratio / ratio_best): scan no lower
        k_min = 0.0 if best is None else best[0] * math.sqrt(ratio / best[1])
        K = _largest_gain(n, 0.0, 1.0, 0.0, 0.0, ratio, GM_TARGET_DB, PM_TARGET_DEG, k_min)
        if K is not None and (best is None or K * K / ratio > best[0] ** 2 / best[1]):
            best = (K, ratio)
    if best is None:
        best = (float(1e-4 * n["w_h"]), PID_INTEGRAL_RATIOS[0])
    K, ratio = best
    kp = K / n["pump_ratio"]
    return kp, kp * K / ratio


def _key(n: dict) -> tuple:
    return tuple(sorted(n.items()))


def pid_defaults(rig) -> dict:
    """PID / PIDFF rule: of the integral corners ``w_i = K / ratio`` of
    :data:`PID_INTEGRAL_RATIOS`, the one whose largest loop gain ``K = kp D_p/D_a``
    (:func:`pi_loop_gain` at :data:`GM_TARGET_DB`, :data:`PM_TARGET_DEG`) gives the largest
    ``K w_i``; ``kp = K D_a/D_p``, ``ki = kp w_i``, ``kd = 0`` (a derivative of the angle
    error adds gain at the hydraulic mode, where the margin is smallest, and no damping:
    only pressure feedback damps a pump-controlled actuator)."""
    kp, ki = _pid_rule(_key(rig_numbers(rig)))
    return {"kp": kp, "ki": ki, "kd": 0.0}


def pidff_lead(rig) -> float:
    """PIDFF rule: lead ``t_ff`` [s] of the speed feed-forward, the drive time constant plus the
    loop delay of :data:`DELAY_SAMPLES` samples (``tau_d + 1.5 dt``): the pump speed follows
    the command through ``1 / ((tau_d s + 1) e^{s t_d})``, whose first-order inverse is
    ``1 + (tau_d + t_d) s``."""
    n = rig_numbers(rig)
    return n["tau_drive"] + n["t_delay"]


@functools.lru_cache(maxsize=4096)
def _fpid_rule(key: tuple, tau_pf: float, tf: float) -> tuple:
    n = dict(key)
    # the largest scheduled gains kp (1 + FPID_SCHEDULE) must pass; of the pressure feedbacks
    # kpf0 0.8^j (j <= FPID_KPF_STEPS) the largest that allows the largest K (kpf damps the
    # resonance; its phase at the crossover costs loop gain on a slow drive)
    kpf = pressure_feedback_gain(n, tau_pf)
    best = (kpf, pi_loop_gain(n, kpf, tau_pf, FPID_KD_TIME, tf))
    for _ in range(FPID_KPF_STEPS):
        kpf *= 0.8
        # only a larger K counts: the scan stops below it
        K = _largest_gain(n, kpf, tau_pf, FPID_KD_TIME, tf, INTEGRAL_RATIO, GM_TARGET_DB, None, best[1] * 1.0001)
        if K is not None:
            best = (kpf, K)
    return best


FPID_KPF_STEPS = 6
"""FPID: at most this many steps of 0.8 down from the damping rule's pressure feedback
(:func:`_fpid_rule`)."""


FPID_SCHEDULE = 0.5
"""FPID: the fuzzy correction ranges are this fraction of the base gains (``dkp = 0.5 kp``)."""

FPID_KD_TIME = 3.0e-4
"""FPID: base derivative gain per proportional gain, ``kd = kp * 0.3 ms`` [s]."""


def fpid_defaults(rig, pf_tau: float, tf: float = 5e-3) -> dict:
    """FPID rule: of the pressure feedbacks ``kpf0 0.8^j`` (``kpf0`` of
    :func:`pressure_feedback_gain`, ``j <=`` :data:`FPID_KPF_STEPS`) the largest that allows
    the largest loop gain, the largest scheduled gain ``kp (1 + FPID_SCHEDULE)`` at that loop
    gain (:func:`pi_loop_gain`); ``ki = kp K0 / INTEGRAL_RATIO`` (``K0 = kp D_p/D_a``);
    ``kd = kp FPID_KD_TIME``; correction ranges ``FPID_SCHEDULE`` x the base gains."""
    n = rig_numbers(rig)
    kpf, K = _fpid_rule(_key(n), float(pf_tau), float(tf))
    kp = K / n["pump_ratio"] / (1.0 + FPID_SCHEDULE)
    k0 = kp * n["pump_ratio"]
    ki = kp * k0 / INTEGRAL_RATIO
    kd = kp * FPID_KD_TIME
    return {"kp": kp, "ki": ki, "kd": kd, "dkp": FPID_SCHEDULE * kp, "dki": FPID_SCHEDULE * ki,
            "dkd": FPID_SCHEDULE * kd, "kpf": kpf, "pf_tau": pf_tau}


REF_W_H = 123.27
"""Hydraulic natural frequency of ``ehra-rig-v1``'s design model [rad/s] (0.911 GPa)."""

REF_TAU = 4.5e-3
"""Drive time constant plus loop delay of ``ehra-rig-v1`` (3 ms + 1.5 samples of 1 ms) [s]."""


REF_LEAK_RATE = 9.14
"""Leakage rate ``c + c_p`` of ``ehra-rig-v1``'s rules' plant (cross-vane 3.04 plus pump
6.10) [1/s]. IBSOC's extended-state observer predicts the pressure with the design model,
which leaves the pump's leakage out, and corrects it at the pressure-innovation rate
``h_p``: the rule keeps ``h_p`` at least ``200 / 9.14 = 21.9`` times the rig's leakage rate
(:func:`backstepping_defaults`). Measured on the family (3-s 0.5-Hz sinusoid): high-leakage
IBSOC ``unstable`` (9.1 mrad, a sustained 7-100 Hz oscillation of the command) -> ``ok``
2.6 mrad at ``h_p`` 998 1/s (``unstable`` still at 600); ``ehra-rig-v1`` unchanged."""

BACKSTEPPING_S_MAX = 1.8
"""Largest time scale of the IBSC / IBSOC and FSMC rates (:func:`time_scale`): on a rig
faster than ``ehra-rig-v1`` (higher ``w_h`` and a shorter drive lag) they are sped up, by at
most 1.8x. Measured on ``light-stiff`` (3-s 0.5-Hz sinusoid, ``s`` = 1.8 by its drive lag):
IBSOC RMSE 2.82 -> 1.02 mrad, IBSC 4.36 -> 1.16 mrad, both ``ok`` (IBSOC tuned: 0.70 mrad).
FSMC (capped at 1 before, its ``s^3`` switching gain unchecked above it), on the same rig's
10-s held-out runs of ``ehra compare`` (paper disturbance, 2 seeds): 19.2 -> 2.11 mrad on
the sinusoid, 27.2 -> 2.00 on the multistep, 19.4 -> 1.44 on the chirp, every run ``ok`` and
within the tuner's constraints; its linearised loop (``design+drive``) 0.79 dB / 7.7 deg ->
3.7 dB / 25 deg (at ``s = 1`` the rig-v1 rates sit near a limit cycle of the lighter rig)."""


def time_scale(rig, s_max: float = 1.0) -> float:
    """Time-scaling factor ``s = min(s_max, w_h / REF_W_H, max(1, REF_TAU / (tau_drive +
    t_delay)))`` of the model-based controllers' rates (FSMC, IBSC, IBSOC:
    ``s_max =`` :data:`BACKSTEPPING_S_MAX`).

    Their gains were tuned and justified on ``ehra-rig-v1`` (``docs/controllers-*.md``);
    on another rig every rate is multiplied by ``s`` (every gain of dimension ``1/s^n`` by
    ``s^n``): the closed loop is slowed down by the ratio of the rig's hydraulic frequency
    to that rig's, and sped up by at most ``s_max`` and only as far as the drive lag plus
    delay is shorter than that rig's. A slower drive does not slow them down: measured on
    the rig family (3-s 0.5-Hz sinusoid), slowing by the drive lag made IBSOC, IBSC and FSMC
    worse on every rig where it bound (slow-drive IBSOC 147 -> 4.4 mrad without it,
    docs/controllers.md, "Defaults against tuned").
    """
    n = rig_numbers(rig)
    return min(float(s_max), n["w_h"] / REF_W_H, max(1.0, REF_TAU / (n["tau_drive"] + n["t_delay"])))


def backstepping_defaults(rig) -> dict:
    """IBSC / IBSOC rule: ``k1 = k2 = k3 = l = 100 s``, ``omega_o = 700 s`` [1/s] with ``s``
    of :func:`time_scale` at ``s_max =`` :data:`BACKSTEPPING_S_MAX` (the ``ehra-rig-v1``
    values at ``s = 1``); ``h_p = 200 max(s, lambda / REF_LEAK_RATE)`` [1/s] with
    ``lambda = c + c_p`` the leakage rate of the rules' plant (:data:`REF_LEAK_RATE`)."""
    sc = time_scale(rig, BACKSTEPPING_S_MAX)
    n = rig_numbers(rig)
    leak = (n["leak_rate"] + n["pump_leak_rate"]) / REF_LEAK_RATE
    return {"k1": 100.0 * sc, "k2": 100.0 * sc, "k3": 100.0 * sc, "l": 100.0 * sc, "omega_o": 700.0 * sc,
            "h_p": 200.0 * max(sc, leak)}


def fsmc_defaults(rig) -> dict:
    """FSMC rule: the ``ehra-rig-v1`` values scaled by ``s`` of :func:`time_scale` (at most
    :data:`BACKSTEPPING_S_MAX`): ``lam = 40 s``,
    ``eta = 100 s``, ``l_d = 150 s`` [1/s], ``phi = 60 s^2`` [rad/s^2], ``k_sw = 2000 s^3``,
    ``phi_d = 20000 s^3`` [rad/s^3], ``sd_tf = 10 ms / s``, ``x3_tf = 2 ms / s``."""
    sc = time_scale(rig, BACKSTEPPING_S_MAX)
    return {"lam": 40.0 * sc, "eta": 100.0 * sc, "l_d": 150.0 * sc, "phi": 60.0 * sc**2, "k_sw": 2000.0 * sc**3,
            "phi_d": 20000.0 * sc**3, "sd_tf": 1.0e-2 / sc, "x3_tf": 2.0e-3 / sc}


def fill(gains, values: dict):
    """``gains`` with every field that is ``None`` set from ``values`` (explicit values win)."""
    upd = {k: float(v) for k, v in values.items() if getattr(gains, k) is None}
    return dataclasses.replace(gains, **upd) if upd else gains
