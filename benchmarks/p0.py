"""Benchmark problem P0 (``../shared/bench-reference/``) expressed with ehra's public API,
and helpers to build and run its C reference.

P0 is a two-chamber plant under a position-only PID at 1 kHz, RK4 at 10 kHz, 100 s.
In ehra it is the high-fidelity plant with every extra effect off (which is then the
design model with two chamber pressures), P0's parameter values set with
:func:`dataclasses.replace`, ideal sensors, ehra's PID with the P0 gains, no derivative
filter and no anti-windup, and the initial state ``P1 = P2 = 1 MPa`` given as ``x0``.

Every P0 quantity -> ehra field:

============ ================ ==============================================
P0           value            ehra
============ ================ ==============================================
J            0.05 kg m^2      ``actuator.inertia``
Dr           1.0e-5 m^3/rad   ``actuator.displacement``
Dp           1.6e-6 m^3/rad   ``pump.displacement``
B            0.5 N m s/rad    ``friction.viscous``
TL           20 N m           ``load.torque``
beta         1.2e9 Pa         ``fluid.bulk_modulus_design`` (entrained air off)
V0           1.5e-4 m^3       ``actuator.volume_1``, ``actuator.volume_2``
Cil          2e-13 m^3/(s Pa) ``actuator.internal_leakage``
DT, substeps 1 ms, 10 x RK4   ``control.sample_time``, ``control.substeps``
KP, KI, KD   40, 20, 0.2      PID ``kp, ki, kd``; ``tf = 0``, no anti-windup
u limit      300 rad/s        PID ``u_max``
r            0.5 sin(pi t)    :class:`ehra.references.Sine` (0.5 rad, 0.5 Hz)
============ ================ ==============================================
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

import ehra

ehra.configure_xla_cpu()  # measured as the `ehra` command runs (docs/performance.md, item 1)

from ehra.params import Effects  # noqa: E402
from ehra.references import Sine  # noqa: E402
from ehra.sim import ScenarioBatch, simulate, simulate_batch  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
C_SOURCE = SHARED / "bench-reference" / "p0.c"

DURATION = 100.0
LOAD_TORQUE = 20.0
P_INIT = 1.0e6
GAINS = {"kp": 40.0, "ki": 20.0, "kd": 0.2, "tf": 0.0, "anti_windup": False, "u_max": 300.0}
REFERENCE = Sine(amplitude=0.5, frequency=0.5)
FINAL_THETA_README = -0.219520604765562  # rad, single scenario after 100 s (README)


def rig(load_torque=LOAD_TORQUE) -> ehra.Rig:
    """The P0 plant as an ehra :class:`~ehra.params.Rig` (hifi plant, effects off).

    ``load_torque`` [N m]: a number, or an array of one per batch member (a rig family
    in arrays, :class:`ehra.sim.ScenarioBatch`: one rig for the whole batch)."""
    base = ehra.get_preset("ehra-rig-v1")
    r = dataclasses.replace
    return r(
        base,
        actuator=r(
            base.actuator,
            inertia=0.05,
            displacement=1.0e-5,
            volume_1=1.5e-4,
            volume_2=1.5e-4,
            internal_leakage=2e-13,
        ),
        pump=r(base.pump, displacement=1.6e-6),
        friction=r(base.friction, viscous=0.5),
        fluid=r(base.fluid, bulk_modulus_design=1.2e9),
        load=r(base.load, torque=float(load_torque) if np.ndim(load_torque) == 0 else np.asarray(load_torque, float)),
        sensors=r(base.sensors, quantise=False, noise=False),
        control=r(base.control, sample_time=1.0e-3, substeps=10, method="rk4"),
        effects=Effects.none(),
        preset="p0",
    )


def x0() -> np.ndarray:
    """P0's initial state ``[theta, omega, P1, P2, motor_speed] = [0, 0, 1e6, 1e6, 0]``."""
    return np.array([0.0, 0.0, P_INIT, P_INIT, 0.0])


def run_single(duration: float = DURATION, load_torque: float = LOAD_TORQUE, store_every: int = 1):
    """One P0 run through :func:`ehra.sim.simulate`. Returns the :class:`~ehra.sim.Result`."""
    return simulate(
        rig(load_torque),
        "pid",
        REFERENCE,
        "none",
        plant="hifi",
        gains=GAINS,
        duration=duration,
        x0=x0(),
        store_every=store_every,
    )


def batch_torques(n: int = 1000, seed: int = 0) -> np.ndarray:
    """Load torques of the batch variant: uniform in [10, 30] N m, scenario 0 at 20 N m."""
    tl = np.random.default_rng(seed).uniform(10.0, 30.0, n)
    tl[0] = LOAD_TORQUE
    return tl


def scenario_batch(load_torques, duration: float = DURATION, store_every: int = 1, rigs=None) -> ScenarioBatch:
    """P0 for every load torque as one :class:`ehra.sim.ScenarioBatch`: its rig is one
    rig whose load torque is the array ``load_torques`` (:func:`rig`; no rig object per
    member), or ``rigs`` (a rig family or a list of rigs) when given."""
    return ScenarioBatch(
        rig=rig(np.asarray(load_torques, float)) if rigs is None else rigs,
        reference=REFERENCE,
        disturbance="none",
        gains=GAINS,
        x0=x0(),
        controller="pid",
        plant="hifi",
        duration=duration,
        store_every=store_every,
    )


def run_batch(load_torques, duration: float = DURATION, store_every: int | None = None, rigs=None,
              dtype: str = "float64"):
    """P0 for every load torque, one vmapped program (:func:`ehra.sim.simulate_batch`),
    set up in the call (:func:`scenario_batch`).

    ``store_every`` defaults to storing nothing (scores and final states only: a sweep
    of 1000 runs needs no full-rate time series). ``rigs``: as :func:`scenario_batch`.
    ``dtype``: as :func:`ehra.sim.simulate_batch` (``"float32"``: the optional 32-bit batch).
    """
    batch = scenario_batch(load_torques, duration, 1 if store_every is None else store_every, rigs)
    return simulate_batch(batch, signals=() if store_every is None else None, dtype=dtype)


# ---------------------------------------------------------------------------
# C reference
# ---------------------------------------------------------------------------


def build_c(workdir, openmp: bool = False) -> Path:
    """Compile ``p0.c`` with ``gcc -O2`` into ``workdir``; returns the executable.

    Raises FileNotFoundError when gcc or the C source is missing."""
    if shutil.which("gcc") is None:
        raise FileNotFoundError("gcc not found on PATH")
    if not C_SOURCE.is_file():
        raise FileNotFoundError(f"C reference {C_SOURCE} not found (../shared beside the repository)")
    exe = Path(workdir) / ("p0_omp" if openmp else "p0")
    cmd = ["gcc", "-O2"] + (["-fopenmp"] if openmp else []) + ["-o", str(exe), str(C_SOURCE), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe


def run_c(exe, mode: str, horizon: float, reps: int, tl_file=None, out_file=None, threads: int = 1) -> dict:
    """Run the C reference; returns the parsed ``RESULT`` JSON (``times_s``, ``final_theta``)."""
    args = [str(exe), mode, repr(float(horizon)), str(int(reps)), "10"]
    if tl_file is not None:
        args.append(str(tl_file))
    elif out_file is not None:
        args.append("-")  # unused placeholder in single mode (TL_FILE is ignored there)
    if out_file is not None:
        args.append(str(out_file))
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    out = subprocess.run(args, check=True, capture_output=True, text=True, env=env).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def c_trajectory(exe, workdir, horizon: float = DURATION) -> dict:
    """Trajectory of the C reference, single scenario: ``theta, p1, p2`` at every step
    (``n + 1`` samples, t = 0 .. horizon) and ``final_state`` (4,)."""
    out = Path(workdir) / "p0_traj.bin"
    res = run_c(exe, "single", horizon, 1, out_file=out)
    n = int(round(horizon / 1.0e-3))
    data = np.fromfile(out, dtype=np.float64)
    th, p1, p2 = data[: n + 1], data[n + 1 : 2 * n + 2], data[2 * n + 2 : 3 * n + 3]
    return {"theta": th, "p1": p1, "p2": p2, "final_state": data[3 * n + 3 : 3 * n + 7], "result": res}
