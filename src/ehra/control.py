"""python-control bridge: ehra's plants as ``control`` systems (extra ``ehra[control]``).

* :func:`linearize` -- the design model linearised at an equilibrium, as a
  :class:`control.StateSpace` (Jacobians by ``jax.jacfwd`` of the model's ``rhs``, exact);
* :func:`plant_iosys` -- a plant (design or high-fidelity) as a
  :class:`control.NonlinearIOSystem` whose update function *is* ehra's ``rhs``
  (jit-compiled), for simulation, interconnection and analysis with python-control;
* :func:`operating_point` -- the equilibrium used by :func:`linearize`.

Conventions follow python-control's ``(t, x, u, params)``. Signals (SI):

========== ======================================================= ===========
kind       names                                                    units
========== ======================================================= ===========
states     ``theta, omega, a34`` (design), ``theta, omega, p1,      rad, rad/s,
           p2, motor_speed`` (hifi)                                 rad/s^2, Pa
inputs     ``pump_speed`` (command), ``load_torque``                rad/s, N m
outputs    :func:`linearize`: ``theta, omega, dp`` (= P1 - P2);     rad, rad/s,
           :func:`plant_iosys`: ``theta, omega, p1, p2``            Pa
========== ======================================================= ===========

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

from .errors import ConfigError
from .params import Rig
from .plant import PlantInput, get_plant
from .presets import get_preset

__all__ = ["linearize", "plant_iosys", "operating_point"]

INPUT_NAMES = ("pump_speed", "load_torque")


def _rig(preset) -> Rig:
    if isinstance(preset, Rig):
        return preset
    if isinstance(preset, str):
        return get_preset(preset)
    raise ConfigError(f"preset = {preset!r}: expected a preset name or a Rig")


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
        ``x`` (3,) ``[theta, 0, T_L/J]``, ``u`` (2,) ``[pump_speed, load_torque]`` with the
        pump speed that replaces the leakage flow, and the inputs as given.
    """
    rig = _rig(preset)
    p = rig.design()
    tl = float(rig.load.torque) if load_torque is None else float(load_torque)
    a34 = tl / float(p.inertia)
    u0 = float(p.k_l) * leakage_factor * a34 / float(p.pump_displacement)
    return {
        "x": np.array([float(theta), 0.0, a34]),
        "u": np.array([u0, tl]),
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


def linearize(preset="ehra-rig-v1", operating_point=None) -> control.StateSpace:
    """The design model linearised at an equilibrium, as a continuous-time state space.

    Parameters
    ----------
    preset : str or Rig
        Rig whose nominal design parameters are used (``Rig.design()``).
    operating_point : None, float or dict
        ``None``: at rest at 0 rad holding the nominal load; a float: at that angle
        [rad]; a dict with ``theta`` [rad], ``load_torque`` [N m], ``leakage_factor`` [-].

    Returns
    -------
    control.StateSpace
        States ``theta, omega, a34``; inputs ``pump_speed, load_torque`` (deviations from
        the operating point); outputs ``theta, omega, dp`` (``dp = P1 - P2`` in Pa).
        ``A`` (3, 3), ``B`` (3, 2), ``C`` (3, 3), ``D`` (3, 2) zero.
    """
    rig = _rig(preset)
    op = _parse_op(rig, operating_point)
    model = get_plant("design")
    lf = op["leakage_factor"]

    def f(x, u):
        return model.rhs(0.0, x, PlantInput(u[0], u[1], lf), rig)

    x0 = jnp.asarray(op["x"])
    u0 = jnp.asarray(op["u"])
    a = np.asarray(jax.jacfwd(f, argnums=0)(x0, u0))
    b = np.asarray(jax.jacfwd(f, argnums=1)(x0, u0))
    c = np.diag([1.0, 1.0, 1.0 / float(rig.design().scale)])
    d = np.zeros((3, 2))
    return control.ss(
        a, b, c, d,
        states=list(model.state_names),
        inputs=list(INPUT_NAMES),
        outputs=["theta", "omega", "dp"],
        name=f"{rig.preset}-design-linear",
    )


@lru_cache(maxsize=None)
def _compiled(plant_name: str):
    model = get_plant(plant_name)

    @jax.jit
    def upd(t, x, u, rig):
        return model.rhs(t, x, PlantInput(u[0], u[1], 1.0), rig)

    @jax.jit
    def out(t, x, u, rig):
        y = model.outputs(x, PlantInput(u[0], u[1], 1.0), rig)
        return jnp.stack([y["theta"], y["omega"], y["p1"], y["p2"]])

    return model, upd, out


def plant_iosys(preset="ehra-rig-v1", plant: str = "design") -> control.NonlinearIOSystem:
    """An ehra plant as a python-control nonlinear input/output system.

    Parameters
    ----------
    preset : str or Rig
    plant : {'design', 'hifi'}

    Returns
    -------
    control.NonlinearIOSystem
        ``updfcn(t, x, u, params)`` is the plant's ``rhs`` (jit-compiled), ``outfcn``
        its true outputs. States as the plant's ``STATE_NAMES``; inputs
        ``pump_speed`` [rad/s], ``load_torque`` [N m]; outputs ``theta, omega, p1, p2``.
        ``params`` may carry ``{"rig": Rig}`` to evaluate another rig of the same
        static structure. Use ``get_plant(plant).initial_state(rig)`` for an initial state
        at rest.
    """
    rig = _rig(preset)
    model, upd, out = _compiled(get_plant(plant).name)

    def updfcn(t, x, u, params):
        r = (params or {}).get("rig", rig)
        return np.asarray(upd(t, jnp.asarray(x, float), jnp.asarray(u, float), r))

    def outfcn(t, x, u, params):
        r = (params or {}).get("rig", rig)
        return np.asarray(out(t, jnp.asarray(x, float), jnp.asarray(u, float), r))

    return control.nlsys(
        updfcn,
        outfcn,
        states=list(model.state_names),
        inputs=list(INPUT_NAMES),
        outputs=["theta", "omega", "p1", "p2"],
        name=f"{rig.preset}-{model.name}",
    )
