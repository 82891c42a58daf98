"""The controller leaves ehra: generated C code and a binary controller FMU.

:func:`export_controller` traces the controller side of ``ehra run``'s loop
(:mod:`ehra.deploy.trace`), translates the jaxpr to C99 (:mod:`ehra.deploy.cgen`,
:mod:`ehra.deploy.csource`) and, for ``fmt="fmu"``, wraps it as an FMI 2.0
co-simulation FMU (:mod:`ehra.deploy.fmu`). See ``docs/deploy.md``.
"""

from .export import export_controller, generate_sources, resolve_export
from .loop import simulate_controller_fmu

__all__ = ["export_controller", "generate_sources", "resolve_export", "simulate_controller_fmu"]
