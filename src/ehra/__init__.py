"""ehra: simulation and position control of pump-driven electro-hydraulic rotary actuators.

Importing ehra enables float64 in JAX (``jax_enable_x64``): every model and controller
is written in ``jax.numpy`` and runs eagerly, jit-compiled, vmapped over a batch of
scenarios and under ``jax.grad``.
"""

from __future__ import annotations

from ._interrupt import defer_during_import as _defer_sigint

_defer_sigint()  # in the `ehra` command only: a Ctrl-C during these imports ends it with 130 (ehra._interrupt)

from ._cache import configure_xla_cpu as _configure_xla_cpu  # noqa: E402

_configure_xla_cpu()  # XLA:CPU compiles each simulation loop into one kernel (docs/performance.md)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from .errors import ConfigError, EhraError, ParameterError, ReferenceSpecError, SimulationError  # noqa: E402
from .params import Rig  # noqa: E402
from .presets import get_preset, list_presets  # noqa: E402

__all__ = [
    "__version__",
    "Rig",
    "get_preset",
    "list_presets",
    "EhraError",
    "ParameterError",
    "ConfigError",
    "ReferenceSpecError",
    "SimulationError",
]
