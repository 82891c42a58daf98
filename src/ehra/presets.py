"""Registry of named, versioned rig presets.

``ehra-rig-v1`` is the default rig of ``shared/reference-rig.md``. A preset is never
changed in place: a new set of values gets a new version (``ehra-rig-v2``) and a note in
``docs/model.md``. The preset id is stamped into every result's metadata.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from .errors import ConfigError
from .params import Effects, Rig

_PRESETS: dict[str, Callable[[], Rig]] = {}


def register_preset(name: str):
    """Decorator registering a zero-argument factory of a :class:`Rig` under ``name``."""

    def deco(fn: Callable[[], Rig]):
        if name in _PRESETS:
            raise ConfigError(f"preset {name!r} is already registered")
        _PRESETS[name] = fn
        return fn

    return deco


def list_presets() -> list[str]:
    """Names of all registered presets."""
    return sorted(_PRESETS)


def get_preset(name: str = "ehra-rig-v1") -> Rig:
    """The rig of preset ``name`` (a fresh, validated :class:`Rig`)."""
    try:
        factory = _PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}: expected one of {list_presets()}") from None
    return dataclasses.replace(factory(), preset=name)


@register_preset("ehra-rig-v1")
def _rig_v1() -> Rig:
    # The dataclass defaults are the values of shared/reference-rig.md (ehra-rig-v1).
    return Rig()


@register_preset("ehra-rig-v1-design")
def _rig_v1_design() -> Rig:
    """ehra-rig-v1 with every extra effect off and ideal sensors: the design model."""
    rig = Rig(effects=Effects.none())
    return dataclasses.replace(rig, sensors=dataclasses.replace(rig.sensors, quantise=False, noise=False))
