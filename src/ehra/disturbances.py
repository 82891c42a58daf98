"""Load-torque profiles and leakage drift.

A :class:`Disturbance` is the sum of:

* the rig's nominal load torque (``Rig.load.torque``);
* steps: ``step_values[i]`` added from ``step_times[i]`` on (so "+50 % at 30 s and back
  at 70 s" is ``step_times=(30, 70), step_values=(20, -20)``);
* a sinusoid ``sine_amplitude sin(2 pi sine_frequency t + sine_phase)``;
* band-limited white noise: discrete white noise at the control rate through a
  first-order low-pass of cut-off ``noise_bandwidth``, scaled so that the *output*
  standard deviation is ``noise_std`` (for ``y+ = a y + (1-a) w``,
  ``var y = (1-a)/(1+a) var w``).

Leakage drift: the cross-vane leakage factor goes linearly from ``leakage_start`` to
``leakage_end`` over ``leakage_ramp_time`` and then holds.

All torques in N m (positive acts in the negative angle direction), times in s.
Randomness: the caller supplies one standard normal per control step
(from the scenario's seed, see :mod:`ehra.sim`).
"""

from __future__ import annotations

import jax.numpy as jnp

from .errors import ParameterError
from .params import param, params_dataclass

__all__ = ["Disturbance", "paper_disturbance", "torque", "leakage_factor", "noise_update"]


@params_dataclass
class Disturbance:
    """Exogenous load torque (on top of the nominal) and leakage drift."""

    step_times: tuple = ()
    step_values: tuple = ()
    sine_amplitude: float = param(0.0, "N m", None, None)
    sine_frequency: float = param(1.0, "Hz", 0.0)
    sine_phase: float = param(0.0, "rad", None, None)
    noise_std: float = param(0.0, "N m", 0.0, lo_open=False)
    noise_bandwidth: float = param(100.0, "Hz", 0.0)
    leakage_start: float = param(1.0, "-", 0.0)
    leakage_end: float = param(1.0, "-", 0.0)
    leakage_ramp_time: float = param(100.0, "s", 0.0)

    def __post_init__(self):
        if isinstance(self.step_times, (tuple, list)) and isinstance(self.step_values, (tuple, list)):
            if len(self.step_times) != len(self.step_values):
                raise ParameterError(
                    f"Disturbance.step_times has {len(self.step_times)} entries but step_values has "
                    f"{len(self.step_values)}: expected the same number"
                )


def paper_disturbance(nominal_load: float = 40.0, duration: float = 100.0) -> Disturbance:
    """The disturbances of study ``ehra-paper-v1``: +50 % load at 30 s and back at 70 s,
    5 N m at 3.17 Hz, 1 N m band-limited (100 Hz) noise, leakage 1x -> 2x over the run."""
    return Disturbance(
        step_times=(30.0, 70.0),
        step_values=(0.5 * nominal_load, -0.5 * nominal_load),
        sine_amplitude=5.0,
        sine_frequency=3.17,
        noise_std=1.0,
        noise_bandwidth=100.0,
        leakage_start=1.0,
        leakage_end=2.0,
        leakage_ramp_time=duration,
    )


def noise_pole(dist: Disturbance, dt):
    """Pole ``a = exp(-2 pi f_c dt)`` of the noise low-pass."""
    return jnp.exp(-2.0 * jnp.pi * dist.noise_bandwidth * dt)


def noise_update(state, normal, dist: Disturbance, dt):
    """One control step of the band-limited noise torque: returns the new filter state [N m]."""
    a = noise_pole(dist, dt)
    sigma_w = dist.noise_std * jnp.sqrt((1.0 + a) / (1.0 - a))
    return a * state + (1.0 - a) * sigma_w * normal


def noise_initial(normal, dist: Disturbance):
    """Stationary initial state of the noise filter (standard deviation ``noise_std``)."""
    return dist.noise_std * normal


def torque(dist: Disturbance, t, nominal, noise_state):
    """Total load torque [N m] at time ``t``."""
    total = nominal + noise_state
    for ts, val in zip(dist.step_times, dist.step_values):
        total = total + jnp.where(t >= ts, val, 0.0)
    total = total + dist.sine_amplitude * jnp.sin(2.0 * jnp.pi * dist.sine_frequency * t + dist.sine_phase)
    return total


def leakage_factor(dist: Disturbance, t):
    """Cross-vane leakage multiplier [-] at time ``t``."""
    s = jnp.clip(t / dist.leakage_ramp_time, 0.0, 1.0)
    return dist.leakage_start + (dist.leakage_end - dist.leakage_start) * s
