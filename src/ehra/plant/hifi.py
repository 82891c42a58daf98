"""High-fidelity plant: the role of the paper's AMESim model.

States ``x = [theta, omega, p1, p2, motor_speed]`` (rad, rad/s, Pa, Pa, rad/s).

Effects (each switched by :class:`ehra.params.Effects`):

* gear pump with cross-port leakage from its volumetric efficiency;
* cross-vane leakage (always, scaled by the drift factor) and external leakage;
* effective bulk modulus of oil with entrained air, falling steeply at low pressure;
* anti-cavitation check valves from the charge pressure, cross-port relief valves,
  both with smooth (C1) opening characteristics;
* servo drive: first-order speed loop with speed and acceleration limits;
* smooth Stribeck + Coulomb friction (viscous friction always on);
* hard end stops (stiff spring-damper beyond the stroke);
* external load torque input.

With every effect off the model equals the design model exactly (same equations,
``beta = rig.design_bulk_modulus()``); a test checks it to 1e-9.
"""

from __future__ import annotations

import jax.numpy as jnp

from .base import PlantInput, PlantModel, register_plant

STATE_NAMES = ("theta", "omega", "p1", "p2", "motor_speed")


def _smoothstep(s):
    """C1 ramp 0 -> 1 on s in [0, 1] (3 s^2 - 2 s^3), clipped outside."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def chamber_volumes(theta, rig):
    """Chamber volumes V1 = V01 + D_a theta, V2 = V02 - D_a theta [m^3], each kept above
    5 % of its nominal value (only reachable far beyond the end stops)."""
    a = rig.actuator
    v1 = jnp.maximum(a.volume_1 + a.displacement * theta, 0.05 * a.volume_1)
    v2 = jnp.maximum(a.volume_2 - a.displacement * theta, 0.05 * a.volume_2)
    return v1, v2


def bulk_modulus(p, rig):
    """Effective bulk modulus [Pa] at gauge pressure ``p`` [Pa].

    With entrained air (volume fraction ``alpha0`` at atmospheric pressure, polytropic
    index ``n``), the air-to-liquid volume ratio is ``R = alpha0/(1-alpha0) (p_atm/p_abs)^(1/n)``
    and the mixture law gives ``B_e = (1 + R) / (1/B_l + R/(n p_abs))``. Without
    entrained air the design value ``rig.design_bulk_modulus()`` is used.
    """
    if not rig.effects.entrained_air:
        return jnp.full_like(jnp.asarray(p, float), rig.design_bulk_modulus())
    return rig.fluid.effective_bulk_modulus(p)


def check_valve_flow(p, rig):
    """Flow [m^3/s] from the charge circuit into a chamber at pressure ``p`` [Pa]."""
    v = rig.valves
    dp = v.charge_pressure - p
    opening = _smoothstep((dp - v.check_crack) / (v.check_full_open - v.check_crack))
    # (dp^2 + p_lam^2)^(1/4) as two square roots: the same value, far cheaper than pow
    orifice = jnp.sqrt(2.0 / rig.fluid.density) * dp / jnp.sqrt(jnp.sqrt(dp * dp + v.laminar_pressure**2))
    return v.discharge_coefficient * rig.check_valve_area() * opening * orifice


def relief_flow(dp, rig):
    """Cross-port relief flow [m^3/s] from chamber 1 to 2 for ``dp = P1 - P2`` [Pa]."""
    v = rig.valves
    mag = jnp.abs(dp)
    opening = _smoothstep((mag - v.relief_crack) / v.relief_range)
    return jnp.sign(dp) * rig.relief_flow_rating() * opening * jnp.sqrt(mag / (v.relief_crack + v.relief_range))


def friction_torque(omega, rig):
    """Friction torque [N m], opposing ``omega``: viscous always, plus smooth Stribeck +
    Coulomb ``(T_c + (T_s - T_c) exp(-(w/w_s)^2)) tanh(w/w_eps)`` when enabled."""
    fr = rig.friction
    torque = fr.viscous * omega
    if rig.effects.friction:
        level = fr.coulomb + (fr.breakaway - fr.coulomb) * jnp.exp(-((omega / fr.stribeck_velocity) ** 2))
        torque = torque + level * jnp.tanh(omega / fr.smoothing_velocity)
    return torque


def end_stop_torque(theta, omega, rig):
    """Reaction torque [N m] of the hard end stops (spring-damper, pushing only)."""
    if not rig.effects.end_stops:
        return jnp.asarray(0.0)
    a = rig.actuator
    over = jnp.maximum(theta - a.theta_max, 0.0)
    under = jnp.maximum(a.theta_min - theta, 0.0)
    upper = jnp.where(over > 0, jnp.maximum(a.end_stop_stiffness * over + a.end_stop_damping * omega, 0.0), 0.0)
    lower = jnp.where(under > 0, jnp.maximum(a.end_stop_stiffness * under - a.end_stop_damping * omega, 0.0), 0.0)
    return upper - lower


def pump_speed(x, u: PlantInput, rig):
    """Actual pump shaft speed [rad/s]: the motor state with the drive on, else the command."""
    return x[4] if rig.effects.drive else jnp.asarray(u.pump_speed_cmd, float)


def flows(x, u: PlantInput, rig):
    """Every volume flow of the circuit [m^3/s] and the bulk moduli [Pa], as a dict.

    Keys: ``pump`` (delivered, chamber 2 -> 1), ``pump_leak``, ``internal`` (1 -> 2),
    ``ext1``, ``ext2`` (to tank), ``check1``, ``check2`` (from charge), ``relief``
    (1 -> 2), ``beta1``, ``beta2``.
    """
    theta, omega, p1, p2 = x[0], x[1], x[2], x[3]
    a = rig.actuator
    eff = rig.effects
    dp = p1 - p2
    zero = jnp.zeros_like(dp)
    w_p = pump_speed(x, u, rig)
    pump_leak = rig.pump.leakage_coefficient * dp if eff.pump_leakage else zero
    return {
        "pump": rig.pump.displacement * w_p - pump_leak,
        "pump_leak": pump_leak,
        "internal": a.internal_leakage * u.leakage_factor * dp,
        "ext1": a.external_leakage * p1 if eff.external_leakage else zero,
        "ext2": a.external_leakage * p2 if eff.external_leakage else zero,
        "check1": check_valve_flow(p1, rig) if eff.check_valves else zero,
        "check2": check_valve_flow(p2, rig) if eff.check_valves else zero,
        "relief": relief_flow(dp, rig) if eff.relief_valves else zero,
        "beta1": bulk_modulus(p1, rig),
        "beta2": bulk_modulus(p2, rig),
    }


def rhs(t, x, u: PlantInput, rig):
    """Right-hand side of the high-fidelity plant.

    Parameters
    ----------
    t : float
        Time [s] (unused).
    x : array, shape (5,)
        ``[theta rad, omega rad/s, p1 Pa, p2 Pa, motor_speed rad/s]``.
    u : PlantInput
    rig : Rig

    Returns
    -------
    array, shape (5,)
    """
    theta, omega, p1, p2 = x[0], x[1], x[2], x[3]
    a = rig.actuator
    q = flows(x, u, rig)
    v1, v2 = chamber_volumes(theta, rig)
    torque = a.displacement * (p1 - p2) - friction_torque(omega, rig) - end_stop_torque(theta, omega, rig)
    domega = (torque - u.load_torque) / a.inertia
    swept = a.displacement * omega
    dp1 = q["beta1"] / v1 * (q["pump"] - swept - q["internal"] - q["ext1"] + q["check1"] - q["relief"])
    dp2 = q["beta2"] / v2 * (-q["pump"] + swept + q["internal"] - q["ext2"] + q["check2"] + q["relief"])
    if rig.effects.drive:
        d = rig.drive
        target = jnp.clip(u.pump_speed_cmd, -d.speed_limit, d.speed_limit)
        dmotor = jnp.clip((target - x[4]) / d.time_constant, -d.accel_limit, d.accel_limit)
    else:
        dmotor = jnp.zeros_like(omega)
    return jnp.stack([omega, domega, dp1, dp2, dmotor])


def initial_state(rig, theta0=0.0, load_torque0=None):
    """At rest at ``theta0``; the low-pressure chamber at the charge pressure and the
    other one above it by the pressure difference that holds the load torque."""
    tl = rig.load.torque if load_torque0 is None else load_torque0
    dp = tl / rig.actuator.displacement
    pc = rig.valves.charge_pressure
    return jnp.stack(
        [
            jnp.asarray(theta0, float),
            jnp.asarray(0.0),
            pc + jnp.maximum(dp, 0.0),
            pc + jnp.maximum(-dp, 0.0),
            jnp.asarray(0.0),
        ]
    )


def outputs(x, u: PlantInput, rig):
    """True signals ``theta, omega, p1, p2, motor_speed``."""
    return {"theta": x[0], "omega": x[1], "p1": x[2], "p2": x[3], "motor_speed": pump_speed(x, u, rig)}


MODEL = register_plant(
    PlantModel(name="hifi", state_names=STATE_NAMES, rhs=rhs, initial_state=initial_state, outputs=outputs)
)
