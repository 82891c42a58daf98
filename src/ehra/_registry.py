"""One registry idiom for what a run description names: controllers, plant models,
reference kinds and named disturbances.

A :class:`Registry` is a ``dict`` (name -> entry) that knows what it holds: entries are
added with :meth:`Registry.register` (a call or a decorator), looked up with
:meth:`Registry.lookup` (an unknown name is a :class:`ehra.errors.ConfigError` that names
the kind, the name and the choices, with a "did you mean" for a near miss), and every list
of choices (command-line help, error messages, ``list_controllers``) is derived from it.
The four registries: ``ehra.controllers.base._REGISTRY``, :data:`ehra.plant.PLANTS`,
:data:`ehra.scenario.REFERENCES`, :data:`ehra.scenario.DISTURBANCES`.
"""

from __future__ import annotations

import difflib

from .errors import ConfigError

__all__ = ["Registry"]


class Registry(dict):
    """name -> entry, for entries of one ``kind`` (``"controller"``, ``"plant"``, ...).

    ``loader`` (optional) is called before a lookup or a listing, once it is needed: the
    built-in entries that register when their modules are imported."""

    def __init__(self, kind: str, entries=(), *, loader=None):
        super().__init__(entries)
        self.kind = kind
        self._loader = loader

    def load(self) -> "Registry":
        """The registry with its built-in entries loaded (see ``loader``)."""
        if self._loader is not None:
            self._loader()
        return self

    def register(self, name: str, entry=None):
        """Add ``entry`` under ``name`` (replacing one of the same name) and return it;
        without ``entry``, a decorator that registers the decorated object."""
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{self.kind} name = {name!r}: expected a non-empty string")
        if entry is None:
            def decorate(obj):
                self[name] = obj
                return obj

            return decorate
        self[name] = entry
        return entry

    def names(self) -> list[str]:
        """The registered names, in registration order."""
        return list(self.load())

    def lookup(self, name, where: str | None = None):
        """The entry of ``name``; an unknown name is a :class:`ConfigError` naming it
        (``where = name``, or ``unknown <kind> name``), the choices and a near miss."""
        self.load()
        try:
            return self[name]
        except (KeyError, TypeError):
            pass
        choices = list(self)
        near = difflib.get_close_matches(name, choices, n=1) if isinstance(name, str) else []
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        head = f"{where} = {name!r}" if where else f"unknown {self.kind} {name!r}"
        raise ConfigError(f"{head}: expected one of {choices}{hint}") from None
