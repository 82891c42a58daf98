"""Common plant interface and registry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

from .._registry import Registry


class PlantInput(NamedTuple):
    """Inputs held constant over one control period (zero-order hold).

    Attributes
    ----------
    pump_speed_cmd : float
        Pump (motor) speed command [rad/s].
    load_torque : float
        External load torque [N m]; positive acts in the negative angle direction.
    leakage_factor : float
        Multiplier on the cross-vane leakage coefficient (temperature / wear drift) [-].
    """

    pump_speed_cmd: float
    load_torque: float
    leakage_factor: float = 1.0


@dataclass(frozen=True)
class PlantModel:
    """A plant: its states, right-hand side, initial state and true outputs.

    Attributes
    ----------
    name : str
    state_names : tuple of str
        Names (and order) of the state vector entries.
    rhs : callable
        ``rhs(t, x, u, rig) -> dx``, shapes ``(n,) -> (n,)``, SI units.
    initial_state : callable
        ``initial_state(rig, theta0, load_torque0) -> x0``: at rest, pressures in
        static equilibrium with the load.
    outputs : callable
        ``outputs(x, u, rig) -> dict`` of the true signals ``theta, omega, p1, p2,
        motor_speed`` (each a scalar).
    """

    name: str
    state_names: tuple[str, ...]
    rhs: Callable
    initial_state: Callable
    outputs: Callable


#: The plant models (:class:`ehra._registry.Registry`).
PLANTS = Registry("plant")


def register_plant(model: PlantModel) -> PlantModel:
    return PLANTS.register(model.name, model)


def get_plant(name: str) -> PlantModel:
    """Plant model by name (``"design"`` or ``"hifi"``)."""
    return PLANTS.lookup(name)
