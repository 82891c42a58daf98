"""The fixed-step integrators, at their historical path (:mod:`ehra.integrators`).

They live below the controllers and the simulation (the state observers integrate the
design model with the same RK4 step) and are re-exported here.
"""

from ..integrators import METHODS, integrate, step_euler, step_rk2, step_rk4  # noqa: F401

__all__ = ["step_rk4", "step_rk2", "step_euler", "integrate", "METHODS"]
