"""Controllers: ``init`` / ``step`` over explicit state, one module each.

Registered names: ``pid``, ``fpid``, ``fsmc``, ``ibsc``, ``ibsoc``, ``pidff``. Default gains
follow the rig by the rules of :mod:`ehra.controllers.design`.
"""

from .base import BUILTIN_CONTROLLERS, ControllerSpec, get_controller, list_controllers, make_gains, register

__all__ = ["BUILTIN_CONTROLLERS", "ControllerSpec", "get_controller", "list_controllers", "make_gains", "register"]
