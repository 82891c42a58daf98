"""Sensor models composed around the plant: encoder and pressure transducers.

* Encoder: angle quantised to ``2 pi / 2^bits`` (rounding); speed from the encoder by a
  backward difference of the quantised angle at the control rate, through a first-order
  low-pass of cut-off ``velocity_filter_hz`` (0: no filter).
* Pressure sensors: additive Gaussian noise ``pressure_noise * full_scale`` (1 sigma),
  output clipped to ``[0, full_scale]``.

The sensor state (previous quantised angle, filtered speed) is explicit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["Obs", "SensorState", "sensor_init", "measure"]


class Obs(NamedTuple):
    """What a controller sees at a sample instant.

    Attributes
    ----------
    t : float
        Time [s].
    theta : float
        Measured angle [rad].
    omega : float
        Encoder-derived speed [rad/s].
    p1, p2 : float
        Measured chamber pressures [Pa].
    """

    t: float
    theta: float
    omega: float
    p1: float
    p2: float


class SensorState(NamedTuple):
    theta_prev: float
    omega_filt: float


def _quantise(theta, rig):
    if not rig.sensors.quantise:
        return theta
    q = rig.sensors.encoder_step
    return q * jnp.round(theta / q)


def sensor_init(true_theta, rig) -> SensorState:
    """Sensor state before the first sample: at rest at the current angle."""
    return SensorState(_quantise(true_theta, rig), jnp.zeros_like(true_theta))


def measure(t, true, state: SensorState, normals, rig):
    """Measure the true signals.

    Parameters
    ----------
    t : float
        Sample time [s].
    true : dict
        ``theta, omega, p1, p2`` true values (from the plant's ``outputs``).
    state : SensorState
    normals : array, shape (2,)
        Standard normal draws for the two pressure sensors.
    rig : Rig

    Returns
    -------
    (Obs, SensorState)
    """
    s = rig.sensors
    dt = rig.control.sample_time
    theta_m = _quantise(true["theta"], rig)
    raw_speed = (theta_m - state.theta_prev) / dt
    if isinstance(s.velocity_filter_hz, float) and s.velocity_filter_hz == 0.0:
        omega_f = raw_speed
    else:
        alpha = jnp.where(s.velocity_filter_hz > 0, 1.0 - jnp.exp(-2.0 * jnp.pi * s.velocity_filter_hz * dt), 1.0)
        omega_f = state.omega_filt + alpha * (raw_speed - state.omega_filt)
    if s.speed_source == "true":
        omega_f = jnp.asarray(true["omega"], float)
    p1, p2 = true["p1"], true["p2"]
    if s.noise:
        sigma = s.pressure_noise * s.pressure_full_scale
        p1 = jnp.clip(p1 + sigma * normals[0], 0.0, s.pressure_full_scale)
        p2 = jnp.clip(p2 + sigma * normals[1], 0.0, s.pressure_full_scale)
    obs = Obs(t=t, theta=theta_m, omega=omega_f, p1=p1, p2=p2)
    return obs, SensorState(theta_m, omega_f)
