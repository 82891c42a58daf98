"""Controller interface and registry.

A controller is a :class:`ControllerSpec` of pure functions over explicit state::

    params = spec.make_params(rig, gains, period)     # pytree (gains + nominal model)
    state  = spec.init(params)                         # pytree
    u, state = spec.step(state, obs, ref, params)      # u: pump speed command [rad/s]
    diag   = spec.diagnostics(state, params)           # dict of scalars, recorded

``obs`` is an :class:`ehra.sensors.Obs`, ``ref`` an :class:`ehra.references.Ref`.
Gains are a frozen, validated dataclass per controller (``spec.gains_cls``); unknown
gain names are errors. ``period`` is the reference period in s (``None`` if not
periodic), used by controllers that learn across iterations.

A learning controller (``learns=True``) may also accept ``memory=``, an
:class:`ehra.controllers.ilc.Memory` (the memory length in samples, the longest period's,
and every member's period): :func:`ehra.simulate_batch` passes it when the members of a
batch have different periods, so that one compiled program holds them all (the period
then is data; a member with ``period=None`` must learn nothing). A ``make_params``
without the keyword keeps working for batches of one period; a batch of several periods
is then refused with a :class:`ehra.errors.ConfigError`. Non-learning controllers are
always called with the three arguments.

A new controller is one module that builds a ``ControllerSpec`` and calls
:func:`register`; see ``docs/controllers.md`` for a 50-line example.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

from .._registry import Registry
from ..params import from_dict

__all__ = ["ControllerSpec", "register", "get_controller", "list_controllers", "make_gains"]


def _no_diagnostics(state, params) -> dict:
    return {}


@dataclass(frozen=True)
class ControllerSpec:
    """A controller as pure functions (see module docstring).

    Attributes
    ----------
    name : str
        Registry name (``pid``, ``fpid``, ...).
    gains_cls : type
        Frozen dataclass of the gains and options, with documented defaults.
    make_params : callable
        ``make_params(rig, gains, period) -> params`` pytree (a learning controller may
        take ``memory=`` too, see the module docstring).
    init : callable
        ``init(params) -> state``.
    step : callable
        ``step(state, obs, ref, params) -> (u, state)``.
    diagnostics : callable
        ``diagnostics(state, params) -> dict`` of scalar internals to record.
    learns : bool
        Whether the controller learns across iterations of a periodic reference.
    description : str
    """

    name: str
    gains_cls: type
    make_params: Callable
    init: Callable
    step: Callable
    diagnostics: Callable = _no_diagnostics
    learns: bool = False
    description: str = ""


def register(spec: ControllerSpec) -> ControllerSpec:
    """Add ``spec`` to the registry (replacing one of the same name)."""
    return _REGISTRY.register(spec.name, spec)


def list_controllers() -> list[str]:
    return _REGISTRY.names()


def get_controller(name: str | ControllerSpec) -> ControllerSpec:
    """Controller by name (or pass a spec through)."""
    if isinstance(name, ControllerSpec):
        return name
    return _REGISTRY.lookup(name)


def make_gains(spec: ControllerSpec, overrides: dict[str, Any] | None = None, base=None):
    """Gains of ``spec`` from its defaults (or ``base``) updated by ``overrides``."""
    overrides = overrides or {}
    return from_dict(spec.gains_cls, overrides, base=base, prefix=f"gains.{spec.name}")


_BUILTIN = ("pid", "fpid", "fsmc", "backstepping", "pidff")

#: The built-in controllers, in the paper's order (Table 1, then the practitioner's PID
#: with feed-forward): the one list that the run description's listings, the shipped tuned
#: gains and ``ehra compare`` use (the registry's own order follows the order of imports).
#: ``tests/test_architecture.py`` checks it names exactly what the modules of
#: :data:`_BUILTIN` register.
BUILTIN_CONTROLLERS = ("pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff")


def _load_builtin():
    import importlib

    for mod in _BUILTIN:
        try:
            importlib.import_module(f"ehra.controllers.{mod}")
        except ModuleNotFoundError as exc:  # a controller module not written yet
            if exc.name != f"ehra.controllers.{mod}":
                raise


#: The controllers (:class:`ehra._registry.Registry`): the built-in ones register when
#: their modules are first needed (:func:`_load_builtin`).
_REGISTRY = Registry("controller", loader=_load_builtin)
