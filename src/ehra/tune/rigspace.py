"""The search space of a tuning derived from the rig (``TuneSettings.space = "rig"``).

A box around the default cannot find what a controller can do when the default is far
off (on a heavy rig the PID's rule gave ``ki`` 1.5 where ``ki`` 20,000 tracks 9x better,
docs/tuning.md). Here the ranges of the PID-type gains come from two figures of the rig:

* ``kp_stab`` [(rad/s)/rad]: the stability limit of the proportional gain on the
  **sampled design model with the drive lag** (``ehra.margins``, plant
  ``"design+drive"``), read as ``kp * 10^(GM / 20)`` from the gain margin of the law at
  the rule's gains with the integral and derivative parts off (exact for a P law, whose
  loop scales with ``kp``; for FPID it scales the pressure feedback along with ``kp``);
* ``w_h`` [rad/s]: the design model's hydraulic natural frequency
  (:func:`ehra.controllers.design.rig_numbers`).

Ranges (log scale unless said):

* ``kp`` in ``[kp_stab / KP_SPAN, KP_HEADROOM kp_stab]``: the high-fidelity plant has
  damping the design model lacks (friction, leakage, valves), so its limit lies above
  the design model's (on ``ehra-rig-v1`` the shipped tuned PID runs at kp 656, 2.3x the
  design-model limit of 284);
* ``ki`` in ``[kp_lo w_h / KI_SPAN, kp_hi w_h]``: the integral corner ``ki / kp`` up to
  the hydraulic natural frequency at the largest ``kp``;
* PID ``kd`` linear in ``[0, kp_stab / w_h]`` (derivative corner at ``w_h`` at the
  limit); FPID ``kd`` log in ``[1e-3, 1] kp_stab / w_h``;
* ``tf`` (derivative filter) in ``[0.2, 20]`` control samples;
* FPID's fuzzy ranges ``dkp, dki, dkd`` as **fractions** ``[0, 1]`` (linear) of ``kp, ki,
  kd``: the controller requires ``dkp <= kp`` (the scheduled gain stays non-negative),
  so every point of the box is a valid controller.

Every other gain keeps its declaration in the gains class (``TUNABLE``): the
backstepping and sliding-mode rates are declared relative to the rig rule, which is
itself time-scaled by ``w_h`` (sped up only on a faster drive,
:func:`ehra.controllers.design.time_scale`); PIDFF's ``kff, kleak`` and FPID's
``e_scale, de_scale`` are dimensionless ratios or signal scales.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math

from .gainsfile import rig_hash

__all__ = ["rig_space", "rig_figures", "KP_HEADROOM", "KP_SPAN", "KI_SPAN", "SPACES"]

SPACES = ("rig", "declared")
KP_HEADROOM = 4.0
"""Upper bound of ``kp`` as a multiple of the design model's stability limit."""
KP_SPAN = 100.0
"""Lower bound of ``kp``: the stability limit divided by this."""
KI_SPAN = 1000.0
"""Lower bound of ``ki``: ``kp_lo w_h / KI_SPAN`` (integral corner 1/1000 of ``w_h``)."""

_PID_LIKE = ("pid", "pidff")


NO_CROSSOVER_GM_DB = 60.0
"""Gain margin taken when the phase never crosses -180 deg (no limit from the model)."""


@functools.lru_cache(maxsize=64)
def _figures(key: str, controller: str, gains_json: str) -> tuple:
    # one margins() call per (rig, controller, probe gains): the rig is looked up by its hash
    from ..controllers import design, get_controller, make_gains
    from ..margins import margins

    rig = _RIGS[key]
    spec = get_controller(controller)
    gains = make_gains(spec, json.loads(gains_json))
    gm = float(margins(rig, spec, gains, plant="design+drive")["gm_db"])
    if not math.isfinite(gm):
        gm = NO_CROSSOVER_GM_DB
    return float(gains.kp) * 10.0 ** (gm / 20.0), float(design.rig_numbers(rig)["w_h"]), float(rig.control.sample_time)


_RIGS: dict = {}  # rig hash -> rig, for the cache above


def rig_figures(rig, controller: str, start) -> dict:
    """``{"kp_stab", "w_h", "dt"}`` of ``rig`` for a PID-type ``controller`` whose
    rig-resolved gains are ``start`` (see module docstring)."""
    key = rig_hash(rig)
    _RIGS[key] = rig
    probe = {"kp": float(start.kp), "ki": 0.0, "kd": 0.0}
    if controller == "fpid":
        probe.update({"dkp": 0.0, "dki": 0.0, "dkd": 0.0, "kpf": float(start.kpf), "pf_tau": float(start.pf_tau),
                      "tf": float(start.tf)})
    else:
        probe["tf"] = float(start.tf)
    kp_stab, w_h, dt = _figures(key, controller, json.dumps(probe, sort_keys=True))
    return {"kp_stab": kp_stab, "w_h": w_h, "dt": dt}


def rig_space(spec, rig, start) -> dict:
    """The rig-derived declarations of ``spec``'s gains (``{name: declaration}`` in the
    format of :func:`ehra.tune.space.tunable_fields`); ``{}`` for a controller without
    one (its class declarations then hold)."""
    name = spec.name
    if name not in _PID_LIKE + ("fpid",) or not dataclasses.is_dataclass(start):
        return {}
    fig = rig_figures(rig, name, start)
    kp_stab, w_h, dt = fig["kp_stab"], fig["w_h"], fig["dt"]
    kp_lo, kp_hi = kp_stab / KP_SPAN, KP_HEADROOM * kp_stab
    out = {
        "kp": (kp_lo, kp_hi, "log"),
        "ki": (kp_lo * w_h / KI_SPAN, kp_hi * w_h, "log"),
    }
    if name in _PID_LIKE:
        out["kd"] = (0.0, kp_stab / w_h, "linear")
        out["tf"] = (0.2 * dt, 20.0 * dt, "log")
    else:
        out["kd"] = (1e-3 * kp_stab / w_h, kp_stab / w_h, "log")
        for g, parent in (("dkp", "kp"), ("dki", "ki"), ("dkd", "kd")):
            out[g] = (0.0, 1.0, "linear", "of", parent)
    return out
