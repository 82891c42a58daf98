"""Run ehra's controllers against a plant exported as an FMI 2.0 FMU (FMPy).

The paper validated its controller against an AMESim plant by co-simulation; AMESim,
Simscape, Hopsan and OpenModelica all export FMI 2.0 FMUs. :func:`simulate_fmu` closes
ehra's loop around such an FMU: the controller, the reference, the load torque and the
sensors stay ehra's own (pure JAX, one jit-compiled step called from a Python loop),
the plant is the FMU, connected through a map file (:mod:`ehra.interop.fmu_map`).
The setup is :func:`ehra.sim.prepare`'s and each control period is
:func:`ehra.sim.step.period`, as in the scan loop (``advance_plant=False``: the host then
advances the FMU with the command out of the run's delay queue). One module (about 780 lines)
for one concept: the FMU wrapper (both interfaces, event iteration, error reporting) and
the loop that drives it are read together.

At every control step ``k`` (``t_k = k dt``), as in :mod:`ehra.sim.loop`:

1. the mapped outputs (angle, speed, chamber pressures) are read from the FMU and
   converted to SI;
2. ehra's compiled step evaluates the reference, the load torque and leakage factor,
   measures the outputs (:func:`ehra.sensors.measure`, the rig's sensors) and runs the
   controller (the same ``spec.step`` as in ehra's simulator);
3. the pump-speed command (``delay_steps`` steps old with an extra delay), load
   torque and leakage factor are written to the FMU and
   held while the FMU advances to ``t_{k+1}``: a co-simulation FMU by
   ``steps_per_control_period`` calls of ``fmi2DoStep``, a model-exchange FMU by FMPy's
   CVode solver (restarted at each control step, where the held inputs jump).

Before anything runs, the FMU is checked and every problem is reported at once
(:class:`FmuError`): not an FMU, FMPy's validation of ``modelDescription.xml`` (an error
by default, a warning with ``fmu_validation="warn"``), an FMI version other than 2.0, no
binary for this platform, the interface asked for missing, and every mismatch of the map
(missing variable, wrong causality or type, a declared unit that does not convert; the
declared units set the map's conversions, :func:`ehra.interop.fmu_map.resolve_units`). During the
run, a failed FMI call (``fmi2DoStep`` with its time) and a non-finite output (name,
value, time) raise :class:`FmuError`. The FMU instance is always terminated and freed
(``try``/``finally``, also on ``KeyboardInterrupt``) and its extraction folder removed.

The FMU's initial state is its own (set it with ``[start]`` values of the map); the load
torque input holds its value at ``t = 0`` during initialisation, so an FMU that
initialises "at rest holding the load" (as ehra's plants do) starts like ehra's.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
import time
import warnings
import zipfile
import zlib
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics as met
from ..errors import ConfigError
from ..sensors import sensor_init
from ..scenario import Scenario
from ..sim import prepare, run_meta
from ..sim import step as S
from ..sim.loop import TreeStructure
from ..sim.result import Result
from .fmu_map import FmuError, FmuMap, load_map, parse_map, resolve_units  # noqa: F401  (FmuError: re-exported)

__all__ = ["simulate_fmu", "inspect_fmu", "FmuError", "FmuInfo"]

_OUTPUT_ORDER = ("theta", "omega", "p1", "p2", "motor_speed")




@dataclass(frozen=True)
class FmuInfo:
    """What :func:`inspect_fmu` found: the model description and the interface to use."""

    path: str
    model_description: object
    interface: str  # "co-simulation" or "model-exchange"
    fmu_map: FmuMap

    @property
    def model_identifier(self) -> str:
        md = self.model_description
        impl = md.coSimulation if self.interface == "co-simulation" else md.modelExchange
        return impl.modelIdentifier


def _as_map(fmu_map) -> FmuMap:
    if isinstance(fmu_map, FmuMap):
        return fmu_map
    if isinstance(fmu_map, dict):
        return parse_map(fmu_map)
    return load_map(fmu_map)


FMU_MAX_EXTRACTED_BYTES = 512 * 2**20  # default cap of an FMU's extracted size; $EHRA_FMU_MAX_BYTES


def _check_members(path: str, infos) -> None:
    """Refuse archive members with absolute paths or ``..`` (they would be written outside
    the extraction folder) and archives whose extracted size exceeds the cap
    (:data:`FMU_MAX_EXTRACTED_BYTES`, or ``$EHRA_FMU_MAX_BYTES``)."""
    import os

    for zi in infos:
        name = zi.filename.replace("\\", "/")
        if name.startswith("/") or (len(name) > 1 and name[1] == ":") or ".." in name.split("/"):
            raise FmuError(path, f"unsafe FMU: archive member {name!r} has an absolute path or '..': expected relative paths")
    cap = int(float(os.environ.get("EHRA_FMU_MAX_BYTES") or FMU_MAX_EXTRACTED_BYTES))
    total = sum(zi.file_size for zi in infos)
    if total > cap:
        raise FmuError(
            path, f"the FMU extracts to {total / 2**20:.1f} MiB, above the limit {cap / 2**20:.1f} MiB "
            "(set $EHRA_FMU_MAX_BYTES to allow more)"
        )




VALIDATION_MODES = ("strict", "warn")


def inspect_fmu(fmu_path, fmu_map, validation: str = "strict") -> FmuInfo:
    """Check an FMU and a map against each other before running.

    Parameters
    ----------
    fmu_path : path-like
        The ``.fmu`` file.
    fmu_map : path-like, dict or FmuMap
        The map (file, parsed TOML or :class:`~ehra.interop.fmu_map.FmuMap`).
    validation : {'strict', 'warn'}
        What a finding of FMPy's ``validate_fmu`` does: ``strict`` (default) rejects the
        FMU, ``warn`` issues one ``UserWarning`` listing the findings and goes on (for
        FMUs that FMPy itself simulates despite findings). Every other check is always
        an error.

    Returns
    -------
    FmuInfo
        With the map's conversions resolved from the FMU's declared units
        (:func:`ehra.interop.fmu_map.resolve_units`).

    Raises
    ------
    FmuError
        Listing every problem found (see module docstring).
    FmuMapError
        When the map file itself is malformed.
    """
    import fmpy
    from fmpy.model_description import read_model_description
    from fmpy.validation import validate_fmu

    if validation not in VALIDATION_MODES:
        raise ConfigError(f"validation = {validation!r}: expected one of {list(VALIDATION_MODES)}")
    fmap = _as_map(fmu_map)
    path = str(fmu_path)
    if not Path(path).is_file():
        raise FmuError(path, "file does not exist")
    if not zipfile.is_zipfile(path):
        raise FmuError(path, "not an FMU: the file is not a ZIP archive")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            _check_members(path, zf.infolist())  # before anything is decompressed
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError, zlib.error) as exc:
        raise FmuError(path, f"not an FMU: corrupt ZIP archive ({exc})") from None
    if bad is not None:
        raise FmuError(path, f"corrupt FMU: archive member {bad!r} fails its CRC check")
    if "modelDescription.xml" not in names:
        raise FmuError(path, "not an FMU: the archive has no modelDescription.xml")
    problems = [f"modelDescription.xml: {p}" for p in validate_fmu(path)]
    if problems and validation == "strict":
        raise FmuError(path, problems, hint="(FMPy's validation; pass --fmu-validation warn / validation='warn' to run anyway)")
    if problems:
        warnings.warn(f"{path}: FMPy's validation found {len(problems)} problem(s), running anyway "
                      f"(validation='warn'):\n" + "\n".join(f"  - {p}" for p in problems), stacklevel=2)
    try:
        md = read_model_description(path, validate=False)
    except Exception as exc:  # FMPy raises bare Exceptions for malformed content
        raise FmuError(path, f"modelDescription.xml cannot be read: {exc}") from None
    if md.fmiVersion != "2.0":
        raise FmuError(path, f"FMI version {md.fmiVersion}: ehra supports FMI 2.0 FMUs")
    problems = []
    platforms = fmpy.supported_platforms(path)
    if fmpy.platform not in platforms:
        have = ", ".join(p for p in platforms if p != "c-code") or "none"
        hint = (
            f" (it ships C sources: build the binary with FMPy's command line, `fmpy compile {path}`,"
            " which needs CMake and a C compiler)"
            if "c-code" in platforms else ""
        )
        problems.append(
            f"the FMU has no binary for this platform ({fmpy.platform}): it has binaries for {have}{hint}"
        )
    available = []
    if md.coSimulation is not None:
        available.append("co-simulation")
    if md.modelExchange is not None:
        available.append("model-exchange")
    interface = fmap.interface
    if interface == "auto":
        interface = available[0] if available else "co-simulation"
    if interface not in available:
        problems.append(f"fmu.interface = {interface!r} but the FMU provides {available or 'no interface'}")
    fmap, map_problems = resolve_units(fmap, md)
    problems.extend(f"map {fmap.source}: {p}" for p in map_problems)
    if problems:
        raise FmuError(path, problems)
    return FmuInfo(path=path, model_description=md, interface=interface, fmu_map=fmap)


# ---------------------------------------------------------------------------
# ehra's side of the loop: one compiled step (reference, disturbance, sensors, controller)
# ---------------------------------------------------------------------------


def _fmu_outputs(y, inp, rig):
    """The true outputs sensed from the FMU: ``y = [theta, omega, p1, p2]`` as read (SI)."""
    return {"theta": y[0], "omega": y[1], "p1": y[2], "p2": y[3]}


def _step_function(spec, stochastic: bool, delay_steps: int = 0):
    """The ehra side of one control period for one controller, randomness switch and
    delay (pure JAX): :func:`ehra.sim.step.period` with the FMU's read outputs sensed and
    the FMU advanced by the host (``advance_plant=False``).

    ``step(carry, k, y, rig, cparams, reference, disturbance) -> (carry, out)`` with
    ``carry = (controller state, sensor state, noise, delay queue)``,
    ``y = [theta, omega, p1, p2, z0, z1, z2]``: the true outputs (SI) and the step's three
    standard normals (:func:`_normals`), and ``out`` one flat vector ``[u, load_torque,
    leakage_factor, ref, ref_d, meas_theta, meas_omega, meas_p1, meas_p2, u_applied,
    *diagnostics]`` (``u_applied``: the delayed command the host writes to the FMU).
    """

    def step(carry, k, y, rig, cparams, reference, disturbance):
        c, s, noise, ubuf = carry
        z = y[4:7] if stochastic else jnp.zeros(3)

        def act(obs, ref, c):
            return spec.step(c, obs, ref, cparams)

        p = S.period(None, rig, reference, disturbance, k, z, y[:4], s, noise, ubuf, 0.0, act, c,
                     delay_steps=delay_steps, stochastic=stochastic, outputs=_fmu_outputs, advance_plant=False)
        smp, c = p.sample, p.act_state
        diag = [jnp.asarray(v, float) for v in spec.diagnostics(c, cparams).values()]
        vals = (smp.u, smp.load_torque, smp.leakage_factor, smp.ref.r, smp.ref.r1, smp.obs.theta, smp.obs.omega,
                smp.obs.p1, smp.obs.p2, smp.u_applied)
        out = jnp.stack([jnp.asarray(v, float) for v in vals] + diag)
        return (c, p.sensor, p.noise, p.ubuf), out

    return step


_STEP_CACHE: dict = {}
_STEP_CACHE_SIZE = 16


def _step_key(spec, stochastic: bool, constants, delay_steps: int = 0) -> tuple:
    """The cache key of a compiled step: the structure of the constants with their node
    types (:class:`ehra.sim.loop.TreeStructure`: a ``Sine`` and a ``Sawtooth`` with equal
    leaves are different runs) and the exact bytes of every leaf."""
    leaves, treedef = jax.tree.flatten(constants)
    return (spec, stochastic, delay_steps, TreeStructure(treedef),
            tuple((np.asarray(x).dtype.str, np.shape(x), np.asarray(x).tobytes()) for x in leaves))


def _closed_step(spec, stochastic: bool, delay_steps: int, constants):
    """The step jit-compiled with the run's constants closed over (compiled in).

    A call then passes only the small carry, ``k`` and ``y``, which keeps the dispatch
    overhead per control step low. Compiled steps are cached by the exact values of
    the constants (their bytes), so repeated runs of one configuration compile once.
    """
    key = _step_key(spec, stochastic, constants, delay_steps)
    fn = _STEP_CACHE.get(key)
    if fn is None:
        raw = _step_function(spec, stochastic, delay_steps)

        def closed(c, k, y):
            c, out = raw(c, k, y, *constants)
            # a strongly typed carry out, so feeding it back never retraces
            return jax.tree.map(lambda a: jax.lax.convert_element_type(a, jnp.result_type(a)), c), out

        fn = jax.jit(closed)
        if len(_STEP_CACHE) >= _STEP_CACHE_SIZE:
            _STEP_CACHE.pop(next(iter(_STEP_CACHE)))
        _STEP_CACHE[key] = fn
    return fn


@partial(jax.jit, static_argnums=1)
def _normals(key_steps, n_steps: int):
    """The normals of every step, ``(n_steps, 3)``: row ``k`` is
    :func:`ehra.sim.step.normals` of step ``k``, made in one vectorised call instead of
    one per step."""
    return jax.vmap(lambda k: S.normals(key_steps, k, True))(jnp.arange(n_steps))


@lru_cache(maxsize=None)
def _compiled_init(spec, stochastic: bool, delay_steps: int = 0):
    """The initial carry of :func:`_step_function` (:func:`ehra.sim.step.initial`
    without a plant state: the FMU's is its own), the key of the steps and the load
    torque and leakage factor at ``t = 0``."""

    def init(rig, cparams, disturbance, key, theta0):
        ini = S.initial(None, rig, disturbance, key, theta0, None, stochastic)
        carry = (spec.init(cparams), ini.sensor, ini.noise, S.delay_buffer(delay_steps))
        tl0, lf0 = S.exogenous(disturbance, rig, 0.0, 0.0)
        return carry, ini.key_steps, jnp.stack([jnp.asarray(tl0, float), jnp.asarray(lf0, float)])

    return jax.jit(init)


# ---------------------------------------------------------------------------
# the FMU's side
# ---------------------------------------------------------------------------


class _NoInput:
    """FMPy's solvers re-apply input signals; ehra sets the held inputs itself."""

    def apply(self, time, continuous=True, discrete=True, after_event=False):
        return None

    def nextEvent(self, time):
        return float("inf")


class _Plant:
    """An instantiated FMU behind a minimal interface: ``read()``, ``write(u)``, ``advance(t, dt)``."""

    def __init__(self, info: FmuInfo, unzipdir: str, dt: float):
        from fmpy.fmi2 import FMU2Model, FMU2Slave, fmi2Real, fmi2ValueReference

        md = info.model_description
        fmap = info.fmu_map
        self.info = info
        self.cs = info.interface == "co-simulation"
        self.dt = dt
        self.fmu = None
        self.initialized = False
        self.solver = None
        self.fmu_seconds = 0.0
        variables = {v.name: v for v in md.modelVariables}
        self.out_roles = [r for r in _OUTPUT_ORDER if r in fmap.outputs]
        self.in_roles = [r for r in ("pump_speed", "load_torque", "leakage_factor") if r in fmap.inputs]
        outs = [fmap.outputs[r] for r in self.out_roles]
        ins = [fmap.inputs[r] for r in self.in_roles]
        self._out_scale_l = [v.scale for v in outs]
        self._out_offset_l = [v.offset for v in outs]
        self._in_scale_l = [v.scale for v in ins]
        self._in_offset_l = [v.offset for v in ins]
        self._out_vr = (fmi2ValueReference * len(outs))(*[variables[v.name].valueReference for v in outs])
        self._out_val = (fmi2Real * len(outs))()
        self._in_vr = (fmi2ValueReference * len(ins))(*[variables[v.name].valueReference for v in ins])
        self._in_val = (fmi2Real * len(ins))()
        self._n_out, self._n_in = len(outs), len(ins)
        cls = FMU2Slave if self.cs else FMU2Model
        try:
            self.fmu = cls(
                guid=md.guid,
                unzipDirectory=unzipdir,
                modelIdentifier=info.model_identifier,
                instanceName="ehra_plant",
            )
        except Exception as exc:
            raise FmuError(info.path, f"loading the FMU's binary failed: {exc}") from None
        try:
            self.fmu.instantiate()
        except Exception as exc:
            self.fmu.freeLibrary()
            self.fmu = None  # no instance to free
            raise FmuError(info.path, f"fmi2Instantiate failed: {exc}") from None
        except BaseException:  # Ctrl-C while instantiating: free whatever was created
            self.close()
            raise
        self.start_vr = {n: variables[n].valueReference for n in fmap.start}

    def _call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except Exception as exc:
            raise FmuError(self.info.path, f"{what} failed: {exc}") from None

    def initialize(self, u0: np.ndarray):
        fmu = self.fmu
        self._call("fmi2SetupExperiment", fmu.setupExperiment, None, 0.0)
        for name, value in self.info.fmu_map.start.items():
            self._call(f"setting start value {name} = {value!r}", fmu.setReal, [self.start_vr[name]], [value])
        self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
        self.initialized = True
        self.write(u0)
        self._call("fmi2ExitInitializationMode", fmu.exitInitializationMode)
        if not self.cs:
            self._event_iteration()
            self._call("fmi2EnterContinuousTimeMode", fmu.enterContinuousTimeMode)
            from fmpy.sundials import CVodeSolver

            md = self.info.model_description
            self.solver = CVodeSolver(
                nx=md.numberOfContinuousStates,
                nz=md.numberOfEventIndicators or 0,
                get_x=fmu.getContinuousStates,
                set_x=fmu.setContinuousStates,
                get_dx=fmu.getDerivatives,
                get_z=fmu.getEventIndicators,
                get_nominals=fmu.getNominalsOfContinuousStates,
                set_time=fmu.setTime,
                input=_NoInput(),
                startTime=0.0,
                maxStep=self.dt,
                relativeTolerance=self.info.fmu_map.tolerance,
            )
            self.next_event = float("inf")

    def _event_iteration(self):
        needed, self.next_event = True, float("inf")
        while needed:
            needed, terminate, _, _, defined, t_next = self._call("fmi2NewDiscreteStates", self.fmu.newDiscreteStates)
            if terminate:
                raise FmuError(self.info.path, "the FMU requested termination during an event update")
            self.next_event = t_next if defined else float("inf")

    def read(self) -> list:
        """Mapped outputs in SI (Python floats), order of ``out_roles``."""
        t0 = time.perf_counter()
        self.fmu.fmi2GetReal(self.fmu.component, self._out_vr, self._n_out, self._out_val)
        self.fmu_seconds += time.perf_counter() - t0
        return [a * v + b for a, v, b in zip(self._out_scale_l, self._out_val, self._out_offset_l)]

    def write(self, values):
        """Mapped inputs from SI values in the order of ``in_roles``."""
        for i, (v, a, b) in enumerate(zip(values, self._in_scale_l, self._in_offset_l)):
            self._in_val[i] = (v - b) / a
        t0 = time.perf_counter()
        try:
            self.fmu.fmi2SetReal(self.fmu.component, self._in_vr, self._n_in, self._in_val)
        except Exception as exc:
            raise FmuError(self.info.path, f"fmi2SetReal of the inputs failed: {exc}") from None
        self.fmu_seconds += time.perf_counter() - t0

    def advance(self, t: float):
        """Advance the FMU from ``t`` to ``t + dt`` with the inputs held."""
        t0 = time.perf_counter()
        if self.cs:
            n = self.info.fmu_map.steps_per_control_period
            h = self.dt / n
            for j in range(n):
                tj = t + j * h
                try:
                    self.fmu.doStep(tj, h)
                except Exception as exc:
                    raise FmuError(
                        self.info.path, f"fmi2DoStep failed at t = {tj:.9g} s (step size {h:.6g} s): {exc}"
                    ) from None
        else:
            self._advance_me(t, t + self.dt)
        self.fmu_seconds += time.perf_counter() - t0

    def _advance_me(self, t: float, t_end: float):
        fmu, solver = self.fmu, self.solver
        md = self.info.model_description
        solver.reset(t)  # the held inputs jumped at t
        tt = t
        while tt < t_end - 1e-12 * max(1.0, abs(t_end)):
            target = min(t_end, self.next_event)
            try:
                state_event, _roots, tt = solver.step(tt, target)
            except Exception as exc:
                raise FmuError(self.info.path, f"CVode failed at t = {tt:.9g} s: {exc}") from None
            self._call(f"fmi2SetTime at t = {tt:.9g} s", fmu.setTime, tt)
            step_event = False
            if md.modelExchange.needsCompletedIntegratorStep:
                step_event, terminate = self._call(
                    f"fmi2CompletedIntegratorStep at t = {tt:.9g} s", fmu.completedIntegratorStep
                )
                if terminate:
                    raise FmuError(self.info.path, f"the FMU requested termination at t = {tt:.9g} s")
            time_event = abs(tt - self.next_event) <= 1e-12 * max(1.0, abs(tt))
            if state_event or step_event or time_event:
                self._call(f"fmi2EnterEventMode at t = {tt:.9g} s", fmu.enterEventMode)
                self._event_iteration()
                self._call("fmi2EnterContinuousTimeMode", fmu.enterContinuousTimeMode)
                solver.reset(tt)

    def close(self):
        """Terminate and free the instance (safe to call twice)."""
        fmu, self.fmu = self.fmu, None
        if fmu is None:
            return
        try:
            if self.initialized:
                fmu.terminate()
        except Exception:
            pass  # the instance is freed below whatever terminate said
        finally:
            self.solver = None
            if getattr(fmu, "component", None) is None:
                fmu.freeLibrary()  # never instantiated: only the library to unload
            else:
                fmu.freeInstance()  # fmi2FreeInstance + unload the library


# ---------------------------------------------------------------------------
# public entry point
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _FmuPlantTag:
    name: str


def simulate_fmu(
    fmu_path,
    map_path,
    controller="pid",
    reference=None,
    disturbance=None,
    *,
    rig=None,
    gains=None,
    duration: float = 10.0,
    seed: int = 0,
    delay_steps: int = 0,
    store_every: int = 1,
    fmu_validation: str = "strict",
):
    """Simulate one closed-loop run of an ehra controller against an FMU plant.

    Parameters
    ----------
    fmu_path : path-like
        FMI 2.0 FMU (co-simulation or model exchange) for this platform.
    map_path : path-like, dict or FmuMap
        Map of the FMU's variables (:mod:`ehra.interop.fmu_map`).
    controller : str, ControllerSpec or Scenario
        ``pid``, ``fpid``, ``fsmc``, ``ibsc``, ``ibsoc`` or a registered spec; or a whole
        :class:`ehra.scenario.Scenario` (its rig, controller, gains, reference,
        disturbance, duration, seed, delay, storage and ``allow_infeasible``; the
        arguments below are then ignored). A scenario with ``theta0`` or ``x0`` is
        refused: the FMU's initial state is its own (its map's ``[start]`` values).
    reference : reference or str, optional
        Reference (``ehra.references``) or study case name (default sinusoidal).
    disturbance : Disturbance or {'paper', 'none'}, optional
        Load torque (written to the FMU's load-torque input, if mapped) and leakage
        drift (to the leakage-factor input, if mapped).
    rig : Rig or str, optional
        The rig the controller is designed for and whose sensors, sample time and
        drive speed limit are used (default ``ehra-rig-v1``).
    gains : dict or gains dataclass, optional
        Overrides of the controller's default gains.
    duration : float
        Simulated time [s], a multiple of the sample time.
    seed : int
        Seed of the sensor and disturbance noise (as in :func:`ehra.sim.simulate`).
    delay_steps : int
        Extra transport delay of the command [control steps], as in
        :func:`ehra.sim.simulate`: the FMU's pump-speed input gets the command of
        ``delay_steps`` steps before (the ``u`` signal is the controller's command).
    store_every : int
        Store every n-th sample (the scores see every sample), as in :func:`ehra.sim.simulate`.
    fmu_validation : {'strict', 'warn'}
        Whether a finding of FMPy's validation rejects the FMU (default) or only warns
        (:func:`inspect_fmu`).

    Returns
    -------
    ehra.sim.Result
        Signals of :data:`ehra.sim.result.SIGNAL_UNITS` (shape ``(n,)``, one per control
        step; signals the map does not provide are NaN; ``motor_speed`` is the held
        command unless mapped), the scores of :mod:`ehra.metrics`, and ``meta`` with
        ``plant = "fmu:<modelName>"``, ``meta["fmu"]`` (file, model, interface, map) and
        ``meta["timing"]`` (wall-clock microseconds per control step: the whole loop,
        the time inside FMU calls, and the rest = ehra's overhead).

    Raises
    ------
    FmuError
        The FMU cannot be used (every problem listed), a call fails (with the time), an
        output or the command is non-finite (name, value, time).
    FmuMapError
        The map is malformed.
    """
    # the setup of every run (ehra.sim.prepare); the FMU integrates itself, so ehra's
    # cost guard on integrator steps does not apply
    scenario = _fmu_scenario(controller, rig, reference, disturbance, gains, duration, seed, delay_steps, store_every)
    prep = prepare(scenario, allow_large=True, model=False)
    info = inspect_fmu(fmu_path, map_path, validation=fmu_validation)
    diag_names = [f"ctrl_{k}" for k in prep.spec.diagnostics(prep.spec.init(prep.cparams), prep.cparams)]
    outs, trues, timing = _run_loop(info, prep, len(diag_names))
    return _fmu_result(info, prep, diag_names, outs, trues, timing)


def _fmu_scenario(controller, rig, reference, disturbance, gains, duration, seed, delay_steps, store_every):
    """The run description of :func:`simulate_fmu` (its plant the FMU); refuses the fields
    an FMU plant cannot honour."""
    if isinstance(controller, Scenario):  # a whole run description; its plant is the FMU
        scenario = dataclasses.replace(controller, plant="fmu")
    else:
        scenario = Scenario(rig=rig, reference=reference, disturbance=disturbance, gains=gains, controller=controller,
                            plant="fmu", duration=duration, seed=seed, delay_steps=delay_steps,
                            store_every=store_every)
    for name in ("theta0", "x0"):  # a field this loop cannot honour is refused, not dropped
        if getattr(scenario, name) is not None:
            raise ConfigError(f"{name} = {getattr(scenario, name)!r}: an FMU plant starts from its own initial "
                              "state (the map's [start] values); expected None")
    return scenario


def _run_loop(info, prep, n_diag: int):
    """The closed loop with the FMU: ``(outs, trues, timing)``, one row per control step
    (the compiled step's outputs; the FMU's true theta, omega, p1, p2, motor speed)."""
    import fmpy

    rig, reference, dist = prep.scenario.rig, prep.scenario.reference, prep.scenario.disturbance
    spec, cparams = prep.spec, prep.cparams
    dt, n_steps, stochastic = prep.dt, prep.n_steps, prep.stochastic
    delay = prep.scenario.delay_steps
    init = _compiled_init(spec, stochastic, delay)
    outs = np.full((n_steps, 10 + n_diag), np.nan)
    trues = np.full((n_steps, len(_OUTPUT_ORDER)), np.nan)
    unzipdir = tempfile.mkdtemp(prefix="ehra-fmu-")
    plant = None
    u_held = 0.0  # the command applied over the last interval
    try:
        fmpy.extract(info.path, unzipdir)
        plant = _Plant(info, unzipdir, dt)
        _warn_unmapped(plant.in_roles, dist, path=info.path)
        key = jax.random.PRNGKey(int(prep.scenario.seed))
        carry, key_steps, tl_lf0 = init(rig, cparams, dist, key, jnp.asarray(0.0))
        step = _closed_step(spec, stochastic, delay, (rig, cparams, reference, dist))
        normals = np.asarray(_normals(key_steps, n_steps)) if stochastic else np.zeros((n_steps, 3))
        inputs0 = _input_vector(plant.in_roles, 0.0, *np.asarray(tl_lf0))
        nan = float("nan")
        plant.initialize(inputs0)
        col = {r: i for i, r in enumerate(plant.out_roles)}
        # The carry is made strongly typed (its dtypes fixed) and the warm-up call gets
        # exactly the argument types of the loop, so the one compilation of ``step``
        # happens here, outside the timed loop (a weakly typed carry would compile a
        # second time at k = 0; tested with the jit cache size).
        carry = _strong(carry)
        t_compile0 = time.perf_counter()
        jax.block_until_ready(step(carry, 0, np.full(7, np.nan)))  # pure: result unused
        compile_s = time.perf_counter() - t_compile0
        plant.fmu_seconds = 0.0
        t_loop0 = time.perf_counter()
        idx4 = [col.get(role) for role in ("theta", "omega", "p1", "p2")]
        i_motor = col.get("motor_speed")
        in_roles = plant.in_roles
        for k in range(n_steps):
            t = k * dt
            y = plant.read()
            for i, v in enumerate(y):
                if not math.isfinite(v):
                    raise FmuError(
                        info.path,
                        f"non-finite output {plant.out_roles[i]} = {v!r} (FMU variable "
                        f"{info.fmu_map.outputs[plant.out_roles[i]].name!r}) at t = {t:.9g} s",
                    )
            y4 = [nan if j is None else y[j] for j in idx4]
            if k == 0:
                carry = _strong((carry[0], sensor_init(jnp.asarray(y4[0]), rig), *carry[2:]))
            carry, out = step(carry, k, np.array([*y4, *normals[k]]))
            out = np.asarray(out)
            u = float(out[0])
            if not math.isfinite(u):
                missing = [r for r in ("omega", "p1", "p2") if r not in col]
                hint = f" (the map provides no {', '.join(missing)}: NaN to the controller)" if missing else ""
                raise FmuError(info.path, f"controller {spec.name!r} returned a non-finite command u = {u!r} at t = {t:.9g} s{hint}")
            outs[k] = out
            trues[k] = (*y4, u_held if i_motor is None else y[i_motor])
            u_held = float(out[9])  # the delayed command (delay_steps), held while the FMU advances
            values = {"pump_speed": u_held, "load_torque": float(out[1]), "leakage_factor": float(out[2])}
            plant.write([values[r] for r in in_roles])
            plant.advance(t)
        loop_s = time.perf_counter() - t_loop0
        fmu_s = plant.fmu_seconds
    finally:
        if plant is not None:
            plant.close()
        shutil.rmtree(unzipdir, ignore_errors=True)
    timing = {
        "loop_us_per_step": 1e6 * loop_s / n_steps,
        "fmu_us_per_step": 1e6 * fmu_s / n_steps,
        "ehra_us_per_step": 1e6 * (loop_s - fmu_s) / n_steps,
        "compile_s": compile_s,
    }
    return outs, trues, timing


def _fmu_result(info, prep, diag_names, outs, trues, timing):
    """The :class:`ehra.sim.Result` of a run with the FMU: signals, scores, health, meta."""
    sc = prep.scenario
    rig, dt, n_steps, duration = sc.rig, prep.dt, prep.n_steps, sc.duration
    md = info.model_description
    times = np.arange(n_steps) * dt
    signals = {
        "t": times,
        "ref": outs[:, 3],
        "ref_d": outs[:, 4],
        "theta": trues[:, 0],
        "omega": trues[:, 1],
        "p1": trues[:, 2],
        "p2": trues[:, 3],
        "motor_speed": trues[:, 4],
        "u": outs[:, 0],
        "load_torque": outs[:, 1],
        "leakage_factor": outs[:, 2],
        "meas_theta": outs[:, 5],
        "meas_omega": outs[:, 6],
        "meas_p1": outs[:, 7],
        "meas_p2": outs[:, 8],
    }
    for i, name in enumerate(diag_names):
        signals[name] = outs[:, 10 + i]
    power = float(rig.pump.displacement) * (signals["p1"] - signals["p2"]) * signals["motor_speed"]
    metrics = met.from_signals(
        times, signals["ref"], signals["theta"], signals["u"], power, float(rig.drive.speed_limit), dt, float(duration)
    )
    meta = run_meta(rig, prep.spec, prep.gains, _FmuPlantTag(f"fmu:{md.modelName}"), sc.reference, sc.disturbance,
                    duration, dt, sc.store_every, sc.delay_steps, seed=int(sc.seed))
    fmap = info.fmu_map
    meta["fmu"] = {
        "path": str(Path(info.path).resolve()),
        "model_name": md.modelName,
        "guid": md.guid,
        "generation_tool": md.generationTool,
        "interface": info.interface,
        "map": {
            "source": fmap.source,
            "inputs": {k: vars(v) for k, v in fmap.inputs.items()},
            "outputs": {k: vars(v) for k, v in fmap.outputs.items()},
            "start": dict(fmap.start),
            "steps_per_control_period": fmap.steps_per_control_period,
            "tolerance": fmap.tolerance,
        },
    }
    meta["timing"] = timing
    health = met.health_from_signals(signals, rig, float(duration))
    signals = {name: v[::sc.store_every] for name, v in signals.items()}  # scores and health saw every sample
    return Result(signals=signals, metrics=metrics, meta=meta, first_bad_step=-1, final_state=None, health=health)


def _strong(tree):
    """``tree`` with every leaf a strongly typed JAX array of its own dtype."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.result_type(a)), tree)


def _warn_unmapped(in_roles, dist, path="") -> None:
    """Warn when the disturbance drives an input the FMU map does not provide (it would be
    dropped silently otherwise)."""
    import warnings

    unused = []
    if "leakage_factor" not in in_roles and (float(dist.leakage_start) != 1.0 or float(dist.leakage_end) != 1.0):
        unused.append(f"leakage drift {float(dist.leakage_start):g} -> {float(dist.leakage_end):g} (leakage_factor)")
    torque = (
        len(dist.step_times) > 0 or float(dist.sine_amplitude) != 0.0 or float(dist.noise_std) != 0.0
    )
    if "load_torque" not in in_roles and torque:
        unused.append("load-torque steps/sine/noise (load_torque)")
    if unused:
        warnings.warn(
            f"FMU {path}: the map has no input for the disturbance's " + "; ".join(unused)
            + ": it is not applied to the plant", stacklevel=3,
        )


def _input_vector(roles, u, tl, lf) -> np.ndarray:
    values = {"pump_speed": u, "load_torque": tl, "leakage_factor": lf}
    return np.array([float(values[r]) for r in roles])

