"""Design model of the paper (eq. 1-5) in consistent SI units.

States ``x = [theta, omega, a34]`` with ``a34 = (D_a/J)(P1 - P2)`` [rad/s^2]::

    theta' = omega
    omega' = a34 - (B/J) omega - T_L/J
    a34'   = f(theta) (D_p u - D_a omega - k_l lambda a34)

with ``f`` and ``k_l`` of :class:`ehra.params.DesignParams` and ``lambda`` the leakage
drift factor of the input. The derivation from the two-chamber equations and the
mapping to the paper's symbols are in ``docs/model.md``.
"""

from __future__ import annotations

import jax.numpy as jnp

from .base import PlantInput, PlantModel, register_plant

STATE_NAMES = ("theta", "omega", "a34")


def rhs(t, x, u: PlantInput, rig):
    """Right-hand side of the design model.

    Parameters
    ----------
    t : float
        Time [s] (unused: the model is autonomous given ``u``).
    x : array, shape (3,)
        ``[theta rad, omega rad/s, a34 rad/s^2]``.
    u : PlantInput
        Pump speed [rad/s], load torque [N m], leakage factor [-].
    rig : Rig

    Returns
    -------
    array, shape (3,)
    """
    p = rig.design()
    theta, omega, a34 = x[0], x[1], x[2]
    domega = a34 - (p.viscous / p.inertia) * omega - u.load_torque / p.inertia
    da34 = p.f(theta) * (
        p.pump_displacement * u.pump_speed_cmd - p.displacement * omega - p.k_l * u.leakage_factor * a34
    )
    return jnp.stack([omega, domega, da34])


def initial_state(rig, theta0=0.0, load_torque0=None):
    """At rest at ``theta0`` with the pressure difference that holds the load torque."""
    tl = rig.load.torque if load_torque0 is None else load_torque0
    p = rig.design()
    return jnp.stack([jnp.asarray(theta0, float), jnp.asarray(0.0), jnp.asarray(tl / p.inertia, float)])


def outputs(x, u: PlantInput, rig):
    """True signals. The design model has only the pressure difference; chamber
    pressures are reported with the low side at the charge pressure."""
    p = rig.design()
    dp = x[2] / p.scale
    pc = rig.valves.charge_pressure
    return {
        "theta": x[0],
        "omega": x[1],
        "p1": pc + jnp.maximum(dp, 0.0),
        "p2": pc + jnp.maximum(-dp, 0.0),
        "motor_speed": jnp.asarray(u.pump_speed_cmd, float),
    }


MODEL = register_plant(
    PlantModel(name="design", state_names=STATE_NAMES, rhs=rhs, initial_state=initial_state, outputs=outputs)
)
