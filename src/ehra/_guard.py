"""Cost guard: refuse absurdly large simulations before compiling them.

Before a run is compiled, :func:`check_cost` estimates

* the integrator steps: ``batch x n_steps x substeps`` (each one an ``rk4``/``rk2``/
  ``euler`` step of the plant), and
* the memory of what is stored: ``batch x (n_steps / store_every) x`` about
  :data:`SIGNALS_PER_SAMPLE` float64 signals, plus the command delay buffer
  ``batch x delay_steps`` floats,

and raises :class:`CostError` above the limits, with the numbers and the way to
override (``allow_large=True`` in Python, ``--allow-large`` on the command line):

=========================== ============== =========================================
limit                       default        environment variable
=========================== ============== =========================================
integrator steps            ``2e9``        ``EHRA_MAX_STEPS``
stored memory               ``4 GiB``      ``EHRA_MAX_MEMORY_BYTES``
=========================== ============== =========================================

``2e9`` steps is about 15-40 minutes of one CPU core for the high-fidelity plant; the
paper's study (100 s at 1 kHz, 10 substeps) is ``1e6`` steps and 19 MB per run.
"""

from __future__ import annotations

import os

from .errors import SimulationError

__all__ = ["CostError", "estimate_cost", "check_cost", "MAX_STEPS", "MAX_MEMORY_BYTES", "SIGNALS_PER_SAMPLE"]

MAX_STEPS = 2.0e9
MAX_MEMORY_BYTES = 4 * 2**30
SIGNALS_PER_SAMPLE = 24  # 15 loop signals + controller diagnostics, float64 each


class CostError(SimulationError):
    """A simulation would exceed the documented cost limits."""


def _limit(name: str, default: float) -> float:
    raw = os.environ.get(name)
    if not raw:
        return default
    try:
        return float(raw)
    except ValueError:
        raise SimulationError(f"${name} = {raw!r}: expected a number") from None


def estimate_cost(n_steps: int, substeps: int, store_every: int = 1, delay_steps: int = 0, batch: int = 1) -> dict:
    """``steps`` (integrator steps) and ``bytes`` (stored signals + delay buffer) of a run."""
    n_store = n_steps // max(store_every, 1)
    steps = float(batch) * float(n_steps) * float(substeps)
    mem = 8.0 * float(batch) * (float(n_store) * SIGNALS_PER_SAMPLE + float(max(delay_steps, 1)))
    return {"steps": steps, "bytes": mem}


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


def check_cost(n_steps, substeps, store_every=1, delay_steps=0, batch=1, allow_large: bool = False) -> dict:
    """Raise :class:`CostError` when :func:`estimate_cost` exceeds the limits (module
    docstring), unless ``allow_large``. Returns the estimate."""
    est = estimate_cost(n_steps, substeps, store_every, delay_steps, batch)
    if allow_large:
        return est
    max_steps = _limit("EHRA_MAX_STEPS", MAX_STEPS)
    max_mem = _limit("EHRA_MAX_MEMORY_BYTES", MAX_MEMORY_BYTES)
    problems = []
    if est["steps"] > max_steps:
        problems.append(
            f"{est['steps']:.3g} integrator steps ({batch} run(s) x {n_steps} control steps x {substeps} substeps) "
            f"exceed the limit {max_steps:.3g}"
        )
    if est["bytes"] > max_mem:
        problems.append(
            f"storing {_gib(est['bytes'])} ({batch} run(s) x {n_steps // max(store_every, 1)} samples x "
            f"{SIGNALS_PER_SAMPLE} signals, delay buffer {delay_steps} steps) exceeds the limit {_gib(max_mem)}"
        )
    if problems:
        raise CostError(
            "; ".join(problems)
            + ": shorten the run, raise store_every or lower substeps; or override with --allow-large "
            "(allow_large=True), or set $EHRA_MAX_STEPS / $EHRA_MAX_MEMORY_BYTES"
        )
    return est
