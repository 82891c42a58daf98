"""ehra: simulation and position control of pump-driven electro-hydraulic rotary actuators.

Importing ehra enables float64 in JAX (``jax_enable_x64``): every model and controller
is written in ``jax.numpy`` and runs eagerly, jit-compiled, vmapped over a batch of
scenarios and under ``jax.grad``. That is the one process-wide change the import makes,
and it is deliberate (docs/conventions.md, "Precision"): ehra's models are public pure
functions that a user composes under their own ``jit``/``grad``/``vmap``, outside any
call of ehra's that could wrap them in ``jax.enable_x64``, and in float32 the hydraulics
lose their pressure balance (a 1e9-Pa bulk modulus times a 1e-7 volume change).

The XLA:CPU loop option (:func:`configure_xla_cpu`, docs/performance.md) is *not* set at
import: the ``ehra`` command sets it when it starts, a Python user calls
``ehra.configure_xla_cpu()`` before their first JAX computation (same numbers, faster
loops).
"""

from __future__ import annotations

from ._interrupt import defer_during_import as _defer_sigint

_defer_sigint()  # in the `ehra` command only: a Ctrl-C during these imports ends it with 130 (ehra._interrupt)

from ._cache import configure_xla_cpu  # noqa: E402  (on request; the CLI calls it)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from .errors import ConfigError, EhraError, ParameterError, ReferenceSpecError, SimulationError  # noqa: E402
from .params import Rig  # noqa: E402
from .presets import get_preset, list_presets  # noqa: E402

__all__ = [
    "__version__",
    "configure_xla_cpu",
    "Rig",
    "get_preset",
    "list_presets",
    "EhraError",
    "ParameterError",
    "ConfigError",
    "ReferenceSpecError",
    "SimulationError",
]
