"""ehra's plant closed with an exported controller FMU (``ehra run --controller-fmu``).

The plant side is ehra's own: every control period is :func:`ehra.sim.step.period`, the
one order of the simulation loop (sense -> act -> delay -> advance), with the FMU
acting: at step ``k`` the FMU's inputs (measurement and reference at ``t_k``) are set,
``fmi2DoStep(t_k, dt)`` runs, its output ``u`` is read, and the period senses, applies
the transport delay and integrates the plant with it. The only thing the FMU replaces is
the controller step (and the encoder-speed filter, which is the controller's side and
inside the FMU).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics as met
from ..errors import ConfigError
from ..sim import step as S
from ..sim.result import Result
from .trace import INPUTS

__all__ = ["simulate_controller_fmu", "ControllerFmu"]


class ControllerFmu:
    """An exported controller FMU driven through FMPy (co-simulation, FMI 2.0)."""

    def __init__(self, path, dt: float):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        self.path = str(Path(path))
        if not Path(self.path).is_file():
            raise ConfigError(f"--controller-fmu {self.path!r}: file does not exist")
        md = read_model_description(self.path)
        self.md = md
        names = {v.name: v for v in md.modelVariables}
        missing = [n for n, _, _ in INPUTS if n not in names] + [n for n in ("u", "theta0") if n not in names]
        if missing or md.coSimulation is None:
            raise ConfigError(
                f"--controller-fmu {self.path!r}: not an ehra controller FMU (expected co-simulation with the "
                f"variables {[n for n, _, _ in INPUTS] + ['u', 'theta0']}; missing {missing})"
            )
        step = float(md.defaultExperiment.stepSize) if md.defaultExperiment and md.defaultExperiment.stepSize else None
        if step is None or abs(step - dt) > 1e-12 * dt:
            raise ConfigError(
                f"--controller-fmu {self.path!r}: exported for sample time {step!r} s, the rig's is {dt!r} s"
            )
        self.dt = dt
        self._dir = extract(self.path, tempfile.mkdtemp(prefix="ehra-ctrl-fmu-"))
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._dir,
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName="controller")
        self.vr_in = [names[n].valueReference for n, _, _ in INPUTS]
        self.vr_u = [names["u"].valueReference]
        self.vr_theta0 = [names["theta0"].valueReference]

    def start(self, theta0: float):
        f = self.fmu
        f.instantiate()
        f.setupExperiment(startTime=0.0)
        f.enterInitializationMode()
        f.setReal(self.vr_theta0, [float(theta0)])
        f.exitInitializationMode()

    def step(self, t: float, inputs) -> float:
        self.fmu.setReal(self.vr_in, [float(v) for v in inputs])
        self.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=self.dt)
        return float(self.fmu.getReal(self.vr_u)[0])

    def close(self):
        try:
            self.fmu.terminate()
            self.fmu.freeInstance()
        finally:
            shutil.rmtree(self._dir, ignore_errors=True)


def _observe(plant, stochastic, rig, reference, disturbance, state):
    """The controller FMU's inputs at ``t_k`` of ``state`` (measurement and reference, as
    :func:`ehra.sim.step.period` senses them)."""
    x, sensor, noise, _, u_held, k, key_steps = state
    z = S.normals(key_steps, k, stochastic)
    _, _, _, ref, obs, _ = S.sense(plant.outputs, rig, reference, disturbance, k * rig.control.sample_time, x, sensor,
                                   noise, u_held, z)
    return jnp.stack([obs.theta, obs.p1, obs.p2, ref.r, ref.r1, ref.r2, ref.r3])


@partial(jax.jit, static_argnums=(0, 1, 2))
def _first(plant, stochastic, delay, rig, reference, disturbance, key, theta0):
    ini = S.initial(plant, rig, disturbance, key, theta0, None, stochastic)
    state = (ini.x, ini.sensor, ini.noise, S.delay_buffer(delay), jnp.asarray(0.0), jnp.asarray(0, dtype=jnp.int64),
             ini.key_steps)
    return state, _observe(plant, stochastic, rig, reference, disturbance, state)


def _period_fn(plant, stochastic, delay, rig, reference, disturbance, state, u):
    """One control period with the FMU's command ``u`` (the one order of
    :func:`ehra.sim.step.period`, the FMU acting): the record of step ``k``, the state at
    ``t_k+1`` and the FMU's next inputs."""
    x, sensor, noise, ubuf, u_held, k, key_steps = state
    z = S.normals(key_steps, k, stochastic)

    def act(obs, ref, c):  # the FMU's command for this period
        return u, c

    per = S.period(plant, rig, reference, disturbance, k, z, x, sensor, noise, ubuf, u_held, act, None,
                   delay_steps=delay, stochastic=stochastic)
    smp = per.sample
    true = smp.true
    rec = jnp.stack([true["theta"], true["omega"], true["p1"], true["p2"], true["motor_speed"], smp.load_torque,
                     smp.leakage_factor, smp.obs.omega])
    new = (per.x, per.sensor, per.noise, per.ubuf, smp.u_applied, k + 1, key_steps)
    return new, rec, _observe(plant, stochastic, rig, reference, disturbance, new)


def simulate_controller_fmu(scenario, fmu_path) -> Result:
    """Run ``scenario`` (an :class:`ehra.scenario.Scenario`: rig, plant, reference,
    disturbance, duration, seed, delay) with the controller FMU at ``fmu_path`` in place
    of the scenario's controller. Signals and scores as :func:`ehra.simulate`
    (full rate; no ``ctrl_*`` diagnostics)."""
    from ..sim import run_meta
    from ..sim.prepare import prepare

    pr = prepare(scenario)
    sc = pr.scenario
    rig, plant, dt, n = sc.rig, pr.model, pr.dt, pr.n_steps
    if sc.store_every != 1:
        raise ConfigError(f"store_every = {sc.store_every}: a controller-FMU run stores every step (expected 1)")
    ctrl = ControllerFmu(fmu_path, dt)
    statics = (plant, pr.stochastic, int(sc.delay_steps))
    dyn = (rig, sc.reference, sc.disturbance)
    ins = np.empty((n, len(INPUTS)))
    recs = np.empty((n, 8))
    us = np.empty(n)
    # one compiled program per run with the run's arguments closed over: a call per step
    # then passes only the carry (flattening the rig at every call cost ~ms)
    step = jax.jit(lambda state, u: _period_fn(*statics, *dyn, state, u))
    t0 = time.perf_counter()
    try:
        state, ci = _first(*statics, *dyn, pr.key, jnp.asarray(pr.theta0, float))
        ctrl.start(_theta_prev0(pr))
        for k in range(n):
            ins[k] = ci = np.asarray(ci)
            u = ctrl.step(k * dt, ci)
            us[k] = u
            state, rec, ci = step(state, np.float64(u))
            recs[k] = np.asarray(rec)
    finally:
        ctrl.close()
    wall = time.perf_counter() - t0
    times = np.arange(n) * dt
    signals = {
        "t": times, "ref": ins[:, 3], "ref_d": ins[:, 4], "theta": recs[:, 0], "omega": recs[:, 1],
        "p1": recs[:, 2], "p2": recs[:, 3], "motor_speed": recs[:, 4], "u": us, "load_torque": recs[:, 5],
        "leakage_factor": recs[:, 6], "meas_theta": ins[:, 0], "meas_omega": recs[:, 7], "meas_p1": ins[:, 1],
        "meas_p2": ins[:, 2],
    }
    power = float(rig.pump.displacement) * (signals["p1"] - signals["p2"]) * signals["motor_speed"]
    metrics = {k: float(v) for k, v in met.from_signals(
        times, signals["ref"], signals["theta"], us, power, float(rig.drive.speed_limit), dt, float(sc.duration)).items()}
    meta = run_meta(rig, pr.spec, pr.gains, plant, sc.reference, sc.disturbance, sc.duration, dt, 1, sc.delay_steps,
                 seed=int(sc.seed))
    meta["controller"] = f"fmu:{ctrl.md.modelName}"
    meta["controller_fmu"] = {"path": str(Path(fmu_path).resolve()), "model_name": ctrl.md.modelName,
                              "guid": ctrl.md.guid, "generation_tool": ctrl.md.generationTool}
    meta["timing"] = {"loop_us_per_step": 1e6 * wall / n}
    health = {k: np.asarray(v) for k, v in met.health_from_signals(signals, rig, float(sc.duration)).items()}
    bad = np.nonzero(~(np.isfinite(us) & np.isfinite(recs[:, 0])))[0]
    return Result(signals=signals, metrics=metrics, meta=meta, first_bad_step=int(bad[0]) if bad.size else -1,
                  final_state=None, health=health)


def _theta_prev0(pr) -> float:
    """The encoder angle before the first sample (the sensor state's, :func:`ehra.sensors.sensor_init`)."""
    from ..sensors import sensor_init

    return float(sensor_init(jnp.asarray(pr.theta0, float), pr.scenario.rig).theta_prev)
