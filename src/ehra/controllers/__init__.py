"""Controllers: ``init`` / ``step`` over explicit state, one module each.

Registered names: ``pid``, ``fpid``, ``fsmc``, ``ibsc``, ``ibsoc``.
"""

from .base import ControllerSpec, get_controller, list_controllers, make_gains, register

__all__ = ["ControllerSpec", "get_controller", "list_controllers", "make_gains", "register"]
