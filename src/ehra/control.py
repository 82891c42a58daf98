"""python-control bridge: ehra's plants and controllers as ``control`` systems (extra ``ehra[control]``).

* :func:`linearize` -- the design model linearised at an equilibrium (or at any state
  and input, as ``control.linearize(sys, xeq, ueq)``), as a :class:`control.StateSpace`
  (Jacobians by ``jax.jacfwd`` of the model's ``rhs`` and ``outputs``, exact);
* :func:`plant_iosys` -- a plant (design or high-fidelity) as a
  :class:`control.NonlinearIOSystem` whose update function *is* ehra's ``rhs``
  (jit-compiled), continuous-time, or discrete-time at the control period (``dt=``:
  one step = ehra's integrator over one period, exactly as :func:`ehra.sim.simulate`);
* :func:`controller_iosys` -- any registered ehra controller (``pid``, ``fpid``,
  ``fsmc``, ``ibsc``, ``ibsoc``, ...) as a discrete-time
  :class:`control.NonlinearIOSystem` whose update and output *are* the controller's
  ``step``: closed loops, margins (``control.linearize`` of it) and simulation in
  python-control;
* :func:`operating_point` -- the equilibrium used by :func:`linearize`.

Conventions follow python-control's ``(t, x, u, params)``. Signals (SI), the same names
in every system of this module:

=========== ================================================================ ===================
kind        names                                                            units
=========== ================================================================ ===================
states      ``theta, omega, a34`` (design), ``theta, omega, p1, p2,           rad, rad/s,
            motor_speed`` (hifi); a controller: its state pytree flattened    rad/s^2, Pa
plant in    ``pump_speed`` (command), ``load_torque``, ``leakage_factor``     rad/s, N m, -
plant out   ``theta, omega, p1, p2, dp`` (``dp = p1 - p2``)                   rad, rad/s, Pa
ctrl in     ``r, r1, r2, r3`` (reference and derivatives), ``theta, omega,    rad, rad/s^k, rad,
            p1, p2`` (measured)                                               rad/s, Pa
ctrl out    ``pump_speed``                                                    rad/s
=========== ================================================================ ===================

The linearised design model at rest (``omega = 0``, ``a34 = T_L/J``, pump speed
``u0 = k_l a34 / D_p`` replacing the leakage) has a pole at 0 (the angle integrates the
speed) and the hydraulic mode ``s^2 + (B/J + beta C_il (1/V1 + 1/V2)) s
+ w_h^2 + (B/J) beta C_il (1/V1 + 1/V2) = 0`` with ``w_h^2 = beta D_a^2 (1/V1 + 1/V2)/J``,
``V1 = V01 + D_a theta``, ``V2 = V02 - D_a theta`` (tested).
"""

from __future__ import annotations

from functools import lru_cache

import control
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .errors import ConfigError
from .plant import PlantInput, get_plant
from .scenario import resolve_rig

__all__ = ["linearize", "plant_iosys", "controller_iosys", "operating_point", "INPUT_NAMES", "OUTPUT_NAMES",
           "CONTROLLER_INPUT_NAMES"]

#: Inputs of every plant system (linear and nonlinear).
INPUT_NAMES = ("pump_speed", "load_torque", "leakage_factor")
#: Outputs of every plant system (linear and nonlinear).
OUTPUT_NAMES = ("theta", "omega", "p1", "p2", "dp")
#: Inputs of :func:`controller_iosys`: the reference (``ehra.references.Ref``) and the
#: measured outputs (``ehra.sensors.Obs``).
CONTROLLER_INPUT_NAMES = ("r", "r1", "r2", "r3", "theta", "omega", "p1", "p2")


def operating_point(preset="ehra-rig-v1", theta: float = 0.0, load_torque: float | None = None,
                    leakage_factor: float = 1.0) -> dict:
    """Equilibrium of the design model at rest at ``theta`` holding ``load_torque``.

    Parameters
    ----------
    preset : str or Rig
    theta : float
        Angle [rad].
    load_torque : float, optional
        Load torque [N m] (default: the rig's nominal load).
    leakage_factor : float
        Cross-vane leakage multiplier [-].

    Returns
    -------
    dict
        ``x`` (3,) ``[theta, 0, T_L/J]``, ``u`` (3,) ``[pump_speed, load_torque,
        leakage_factor]`` (:data:`INPUT_NAMES`) with the pump speed that replaces the
        leakage flow, and the inputs as given.
    """
    rig = resolve_rig(preset, where="preset")
    p = rig.design()
    tl = float(rig.load.torque) if load_torque is None else float(load_torque)
    a34 = tl / float(p.inertia)
    u0 = float(p.k_l) * leakage_factor * a34 / float(p.pump_displacement)
    return {
        "x": np.array([float(theta), 0.0, a34]),
        "u": np.array([u0, tl, float(leakage_factor)]),
        "theta": float(theta),
        "load_torque": tl,
        "leakage_factor": float(leakage_factor),
    }


def _parse_op(rig, op) -> dict:
    if op is None:
        return operating_point(rig)
    if isinstance(op, (int, float)) and not isinstance(op, bool):
        return operating_point(rig, theta=float(op))
    if isinstance(op, dict):
        allowed = {"theta", "load_torque", "leakage_factor"}
        unknown = set(op) - allowed
        if unknown:
            raise ConfigError(f"unknown operating-point keys {sorted(unknown)}: expected some of {sorted(allowed)}")
        return operating_point(rig, **op)
    raise ConfigError(f"operating_point = {op!r}: expected None, an angle [rad] or a dict with {{theta, load_torque}}")


def _outputs_vector(model, x, inp, rig):
    y = model.outputs(x, inp, rig)
    return jnp.stack([y["theta"], y["omega"], y["p1"], y["p2"], y["p1"] - y["p2"]])


def linearize(preset="ehra-rig-v1", xeq=None, ueq=None, *, operating_point=None) -> control.StateSpace:
    """The design model linearised, as a continuous-time state space.

    The arguments follow ``control.linearize(sys, xeq, ueq)``: ``linearize(rig, x, u)``
    linearises at the state ``x`` and input ``u`` (and equals python-control's
    linearisation of :func:`plant_iosys`, tested). Given an operating point instead of
    a state (``None``, an angle or a dict), it linearises at that equilibrium at rest.

    Parameters
    ----------
    preset : str or Rig
        Rig whose nominal design parameters are used (``Rig.design()``).
    xeq : None, float, dict or array_like (3,)
        ``None``: at rest at 0 rad holding the nominal load; a float: at rest at that
        angle [rad]; a dict with ``theta`` [rad], ``load_torque`` [N m],
        ``leakage_factor`` [-] (:func:`operating_point`); an array: the state
        ``[theta, omega, a34]`` (rad, rad/s, rad/s^2), then ``ueq`` is required.
    ueq : array_like (3,) or (2,), optional
        Input ``[pump_speed, load_torque, leakage_factor]`` (rad/s, N m, -; a missing
        leakage factor is 1) when ``xeq`` is a state.
    operating_point : None, float or dict
        Keyword spelling of an operating point (ehra 0.1's second argument).

    Returns
    -------
    control.StateSpace
        States ``theta, omega, a34``; inputs :data:`INPUT_NAMES`, outputs
        :data:`OUTPUT_NAMES` (deviations from the point). ``A`` (3, 3), ``B`` (3, 3),
        ``C`` (5, 3), ``D`` (5, 3) (zero: no output depends on the inputs).
    """
    rig = resolve_rig(preset, where="preset")
    if operating_point is not None:
        if xeq is not None:
            raise ConfigError("give either xeq or operating_point, not both")
        xeq = operating_point
    model = get_plant("design")
    if xeq is None or isinstance(xeq, (dict, int, float)) and not isinstance(xeq, bool):
        if ueq is not None:
            raise ConfigError("ueq is only used with a state xeq (an array); an operating point sets the input itself")
        op = _parse_op(rig, xeq)
        x0, u0 = op["x"], op["u"]
    else:
        x0 = np.asarray(xeq, float)
        if x0.shape != (len(model.state_names),):
            raise ConfigError(f"xeq of shape {x0.shape}: expected ({len(model.state_names)},) {list(model.state_names)}")
        if ueq is None:
            raise ConfigError("xeq is a state: give ueq = [pump_speed, load_torque, leakage_factor] too")
        u0 = np.asarray(ueq, float)
        if u0.shape == (2,):
            u0 = np.append(u0, 1.0)
        if u0.shape != (3,):
            raise ConfigError(f"ueq of shape {u0.shape}: expected (3,) {list(INPUT_NAMES)}")

    def f(x, u):
        return model.rhs(0.0, x, PlantInput(u[0], u[1], u[2]), rig)

    def h(x, u):
        return _outputs_vector(model, x, PlantInput(u[0], u[1], u[2]), rig)

    x0 = jnp.asarray(x0, float)
    u0 = jnp.asarray(u0, float)
    a, b = (np.asarray(m) for m in jax.jacfwd(f, argnums=(0, 1))(x0, u0))
    c, d = (np.asarray(m) for m in jax.jacfwd(h, argnums=(0, 1))(x0, u0))
    return control.ss(
        a, b, c, d,
        states=list(model.state_names),
        inputs=list(INPUT_NAMES),
        outputs=list(OUTPUT_NAMES),
        name=f"{rig.preset}-design-linear",
    )


@lru_cache(maxsize=None)
def _compiled(plant_name: str):
    model = get_plant(plant_name)

    @jax.jit
    def upd(t, x, u, rig):
        return model.rhs(t, x, PlantInput(u[0], u[1], u[2]), rig)

    @jax.jit
    def out(t, x, u, rig):
        return _outputs_vector(model, x, PlantInput(u[0], u[1], u[2]), rig)

    @jax.jit
    def advance(t, x, u, rig):
        from .sim.integrators import integrate

        return integrate(model.rhs, t, x, PlantInput(u[0], u[1], u[2]), rig, rig.control.sample_time,
                         rig.control.substeps, rig.control.method)

    return model, upd, out, advance


def _inputs(u) -> jnp.ndarray:
    u = np.asarray(u, float).reshape(-1)
    if u.size == 2:  # (pump_speed, load_torque): nominal leakage
        u = np.append(u, 1.0)
    return jnp.asarray(u)


def plant_iosys(preset="ehra-rig-v1", plant: str = "design", dt=None) -> control.NonlinearIOSystem:
    """An ehra plant as a python-control nonlinear input/output system.

    Parameters
    ----------
    preset : str or Rig
    plant : {'design', 'hifi'}
    dt : None or True
        ``None``: continuous time (``updfcn`` is the plant's ``rhs``). ``True``: discrete
        time at the rig's control period, ``updfcn`` one period of ehra's integrator
        (the rig's method and substeps) with the inputs held, as in
        :func:`ehra.sim.simulate`; interconnect it with :func:`controller_iosys`.

    Returns
    -------
    control.NonlinearIOSystem
        ``updfcn(t, x, u, params)`` the plant's ``rhs`` or one integrated period
        (jit-compiled), ``outfcn`` its true outputs. States as the plant's
        ``STATE_NAMES``; inputs :data:`INPUT_NAMES` (``pump_speed`` [rad/s],
        ``load_torque`` [N m], ``leakage_factor`` [-]); outputs :data:`OUTPUT_NAMES`.
        ``params`` may carry ``{"rig": Rig}`` to evaluate another rig of the same
        static structure. Use ``get_plant(plant).initial_state(rig)`` for an initial
        state at rest.
    """
    rig = resolve_rig(preset, where="preset")
    model, upd, out, advance = _compiled(get_plant(plant).name)
    if dt not in (None, True):
        raise ConfigError(f"dt = {dt!r}: expected None (continuous time) or True (the rig's control period)")
    step = upd if dt is None else advance

    def updfcn(t, x, u, params):
        r = (params or {}).get("rig", rig)
        return np.asarray(step(t, jnp.asarray(x, float), _inputs(u), r))

    def outfcn(t, x, u, params):
        r = (params or {}).get("rig", rig)
        return np.asarray(out(t, jnp.asarray(x, float), _inputs(u), r))

    return control.nlsys(
        updfcn,
        outfcn,
        states=list(model.state_names),
        inputs=list(INPUT_NAMES),
        outputs=list(OUTPUT_NAMES),
        dt=0 if dt is None else float(rig.control.sample_time),
        name=f"{rig.preset}-{model.name}" + ("" if dt is None else "-discrete"),
    )


def controller_iosys(controller="pid", preset="ehra-rig-v1", gains=None, period=None):
    """An ehra controller as a discrete-time python-control system.

    Parameters
    ----------
    controller : str or ControllerSpec
        ``pid``, ``fpid``, ``fsmc``, ``ibsc``, ``ibsoc`` or any registered spec.
    preset : str or Rig
        The rig the controller is designed for (its sample time is the system's ``dt``).
    gains : dict or gains dataclass, optional
        Overrides of the controller's default gains.
    period : float, optional
        Reference period [s] for controllers that learn across periods.

    Returns
    -------
    control.NonlinearIOSystem
        Discrete time, ``dt`` = the rig's sample time [s]. Inputs
        :data:`CONTROLLER_INPUT_NAMES` (reference ``r`` [rad] and its derivatives
        ``r1, r2, r3`` [rad/s^k], measured ``theta`` [rad], ``omega`` [rad/s], ``p1, p2``
        [Pa]); output ``pump_speed`` [rad/s]; states the controller's state pytree
        flattened (labels from the state's field names; ``sys.x0`` is the flattened
        ``spec.init``).
        At sample ``k`` the output is ``u_k`` of ``spec.step(state_k, obs_k, ref_k)`` and
        the update its new state, exactly ehra's controller (the time passed to the
        controller is ``k dt``). ``control.linearize(sys, sys.x0, u0)`` gives its
        discrete transfer functions (the PID's is tested against the analytic one).
    """
    from .controllers import get_controller
    from .references import Ref
    from .sensors import Obs
    from .sim import gains_for

    rig = resolve_rig(preset, where="preset")
    spec = get_controller(controller)
    g = gains_for(spec, gains)
    cparams = spec.make_params(rig, g, period)
    # one float vector; unravel restores each leaf's dtype (integer counters of ILC memories)
    x0, unravel = ravel_pytree(spec.init(cparams))
    x0 = jnp.asarray(x0, float)
    dt = float(rig.control.sample_time)

    @jax.jit
    def both(t, x, u):
        obs = Obs(t, u[4], u[5], u[6], u[7])
        ref = Ref(u[0], u[1], u[2], u[3])
        cmd, c = spec.step(unravel(x), obs, ref, cparams)
        x1 = jnp.asarray(ravel_pytree(c)[0], float)
        return x1, jnp.reshape(jnp.asarray(cmd, float), (1,))

    def updfcn(t, x, u, params):
        return np.asarray(both(float(t), jnp.asarray(x, float), jnp.asarray(u, float))[0])

    def outfcn(t, x, u, params):
        return np.asarray(both(float(t), jnp.asarray(x, float), jnp.asarray(u, float))[1])

    sys = control.nlsys(
        updfcn, outfcn, states=_state_labels(spec.init(cparams)), inputs=list(CONTROLLER_INPUT_NAMES),
        outputs=["pump_speed"], dt=dt, name=f"{spec.name}-{rig.preset}",
    )
    sys.x0 = np.asarray(x0)
    return sys


def _state_labels(state) -> list[str]:
    labels = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        name = "".join(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) + "." for k in path).strip(".")
        size = int(np.size(leaf))
        labels += [name] if size == 1 else [f"{name}[{i}]" for i in range(size)]
    return labels
