"""Benchmark problem P0 written for python-control, the comparison point of the figure
``python_control_vs_ehra``.

This is how a control engineer would write P0 without ehra: the plant and the PID as
discrete-time :class:`control.NonlinearIOSystem` objects at the 1 kHz control rate (the
plant's update function integrates the ZOH plant over one period with 10 RK4 substeps,
the same numbers as the C reference), joined with :func:`control.interconnect` and run
with :func:`control.input_output_response`. Plain Python floats, P0's values hard-coded
as in ``../shared/bench-reference/p0.c``; it is a yardstick, not part of ehra.
"""

from __future__ import annotations

import math
import time

import numpy as np

J, DR, DP, BV, TL, BETA, V0, CIL = 0.05, 1.0e-5, 1.6e-6, 0.5, 20.0, 1.2e9, 1.5e-4, 2e-13
KP, KI, KD, U_MAX, DT, N_SUB = 40.0, 20.0, 0.2, 300.0, 1.0e-3, 10


def _rhs(th, w, p1, p2, u):
    dp = p1 - p2
    q = DP * u - DR * w - CIL * dp
    return w, (DR * dp - BV * w - TL) / J, BETA / (V0 + DR * th) * q, -BETA / (V0 - DR * th) * q


def _plant_update(t, x, u, params):
    th, w, p1, p2 = x
    u = u[0]
    h = DT / N_SUB
    hh, h6 = 0.5 * h, h / 6.0
    for _ in range(N_SUB):
        a = _rhs(th, w, p1, p2, u)
        b = _rhs(th + hh * a[0], w + hh * a[1], p1 + hh * a[2], p2 + hh * a[3], u)
        c = _rhs(th + hh * b[0], w + hh * b[1], p1 + hh * b[2], p2 + hh * b[3], u)
        d = _rhs(th + h * c[0], w + h * c[1], p1 + h * c[2], p2 + h * c[3], u)
        th = th + h6 * (a[0] + 2.0 * b[0] + 2.0 * c[0] + d[0])
        w = w + h6 * (a[1] + 2.0 * b[1] + 2.0 * c[1] + d[1])
        p1 = p1 + h6 * (a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2])
        p2 = p2 + h6 * (a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3])
    return [th, w, p1, p2]


def _pid_update(t, x, u, params):
    integ, _e_prev = x
    e = u[0] - u[1]
    return [integ + e * DT, e]


def _pid_output(t, x, u, params):
    integ, e_prev = x
    e = u[0] - u[1]
    integ = integ + e * DT
    v = KP * e + KI * integ + KD * (e - e_prev) / DT
    return [min(max(v, -U_MAX), U_MAX)]


def system():
    """The closed loop as one python-control system: input ``r``, output ``theta``."""
    import control as ct

    plant = ct.nlsys(
        _plant_update, lambda t, x, u, p: [x[0]], inputs=["u"], outputs=["theta"],
        states=["th", "w", "p1", "p2"], dt=DT, name="plant",
    )
    pid = ct.nlsys(
        _pid_update, _pid_output, inputs=["r", "theta"], outputs=["u"], states=["integ", "e_prev"],
        dt=DT, name="pid",
    )
    return ct.interconnect([plant, pid], inputs=["r"], outputs=["theta"], dt=DT)


def run(horizon: float = 10.0):
    """Simulate P0 for ``horizon`` s; returns ``(theta at t_k, wall time [s])``."""
    import control as ct

    sys = system()
    n = int(round(horizon / DT))
    t = np.arange(n) * DT
    r = 0.5 * np.sin(2.0 * math.pi * 0.5 * t)
    x0 = [0.0, 0.0, 1.0e6, 1.0e6, 0.0, 0.0]
    t0 = time.perf_counter()
    resp = ct.input_output_response(sys, t, r, x0)
    wall = time.perf_counter() - t0
    return np.asarray(resp.outputs).ravel(), wall
