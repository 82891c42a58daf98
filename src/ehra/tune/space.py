"""The search space of a tuning: which gains are tuned, their bounds and their scale.

A gains dataclass declares its tunable fields in one of two ways (the first found wins):

1. a class-level table ``TUNABLE = {"kp": (10.0, 3000.0, "log"), ...}`` (the built-in
   controllers do this, so that default values and bounds are read in one place);
2. field metadata: ``kp: float = field(default=250.0, metadata={"tune": (10.0, 3000.0, "log")})``.

A declaration ``(lo, hi, scale, "relative")`` gives the bounds as factors of the start
value (the rig-resolved default, :func:`ehra.tune.optimise.tune`), so that a gain whose
default follows the rig (``None`` in the gains class, computed by
:mod:`ehra.controllers.design`) is searched around the value for *this* rig, not ours.
The built-in controllers declare their rig-rule gains this way.

A gains class that declares nothing still gets tuning: every non-static float field
with a positive default (or a positive rig-resolved start value, for a ``None`` default)
is tuned on a log scale over ``[start / 10, 10 start]`` (:data:`FALLBACK_FACTOR`).

A declaration ``(lo, hi, scale, "of", parent)`` makes the field a **fraction of another
gain**: the coordinate gives ``q`` in ``[lo, hi]`` and the gain is ``q * parent``. This is
how a structural constraint ``a <= b`` is re-parametrised so that every point of the box
is a valid controller (FPID's ``dkp <= kp``: ``dkp`` as a fraction ``[0, 1]`` of ``kp``).

The rig-derived search space of the built-in controllers (``TuneSettings.space = "rig"``,
the default) is :mod:`ehra.tune.rigspace`; it replaces these declarations field by field.

The optimiser works in normalised coordinates ``z`` in ``[0, 1]^d``: a ``linear`` field
maps ``z`` to ``lo + z (hi - lo)``, a ``log`` field to ``lo (hi / lo)^z``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import numpy as np

from ..errors import ConfigError

__all__ = ["TunableField", "tunable_fields", "encode", "decode", "parse_bound", "FALLBACK_FACTOR", "SCALES"]

SCALES = ("log", "linear")
FALLBACK_FACTOR = 10.0


class TunableField(NamedTuple):
    """One tuned gain.

    Attributes
    ----------
    name : str
        Field name in the gains dataclass.
    lo, hi : float
        Bounds, in the field's own unit (``0 < lo < hi`` for ``log``).
    scale : {'log', 'linear'}
    of : str
        ``''``: ``lo, hi`` bound the gain itself; a gain's name: ``lo, hi`` bound the
        fraction ``value / of`` (the gain is that fraction of the other one).
    """

    name: str
    lo: float
    hi: float
    scale: str
    of: str = ""

    def to_unit(self, value) -> np.ndarray:
        """Value(s) -> normalised coordinate(s) in [0, 1] (clipped)."""
        v = np.asarray(value, float)
        if self.scale == "log":
            z = np.log(v / self.lo) / math.log(self.hi / self.lo)
        else:
            z = (v - self.lo) / (self.hi - self.lo)
        return np.clip(z, 0.0, 1.0)

    def from_unit(self, z) -> np.ndarray:
        """Normalised coordinate(s) in [0, 1] -> value(s)."""
        z = np.clip(np.asarray(z, float), 0.0, 1.0)
        if self.scale == "log":
            return self.lo * (self.hi / self.lo) ** z
        return self.lo + z * (self.hi - self.lo)


def _check(cls_name: str, name: str, decl, start=None) -> TunableField:
    where = f"{cls_name}.{name}"
    if isinstance(decl, TunableField):
        decl = (decl.lo, decl.hi, decl.scale) + (("of", decl.of) if decl.of else ())
    if not (isinstance(decl, (tuple, list)) and (len(decl) == 3 or (len(decl) == 4 and decl[3] == "relative")
                                                  or (len(decl) == 5 and decl[3] == "of" and isinstance(decl[4], str)))):
        raise ConfigError(
            f"tunable declaration of {where} = {decl!r}: expected (lo, hi, 'log' or 'linear'[, 'relative']) "
            "or (lo, hi, scale, 'of', OTHER_GAIN)"
        )
    lo, hi, scale = decl[:3]
    of = decl[4] if len(decl) == 5 else ""
    if len(decl) == 4:  # factors of the start value
        v = None if start is None else getattr(start, name, None)
        if v is None or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(
                f"tunable bounds of {where} = {decl!r} are relative to the start value, which is {v!r}: "
                "expected a positive number (pass the rig-resolved gains as start, or give absolute bounds)"
            )
        try:
            lo, hi = float(lo) * float(v), float(hi) * float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"tunable bounds of {where} = {decl!r}: expected two numbers") from None
    try:
        lo, hi = float(lo), float(hi)
    except (TypeError, ValueError):
        raise ConfigError(f"tunable bounds of {where} = {decl!r}: expected two numbers") from None
    if scale not in SCALES:
        raise ConfigError(f"tunable scale of {where} = {scale!r}: expected one of {list(SCALES)}")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"tunable bounds of {where} = ({lo!r}, {hi!r}): expected finite lo < hi")
    if scale == "log" and lo <= 0:
        raise ConfigError(f"tunable bounds of {where} = ({lo!r}, {hi!r}) on a log scale: expected lo > 0")
    if of and lo < 0:
        raise ConfigError(f"tunable fraction of {where} = ({lo!r}, {hi!r}) of {of!r}: expected lo >= 0")
    return TunableField(name, lo, hi, scale, of)


def _float_fields(gains_cls) -> dict[str, dataclasses.Field]:
    out = {}
    for f in dataclasses.fields(gains_cls):
        if f.metadata.get("static"):
            continue
        if f.default is None and "float" in str(f.type):  # a gain that follows the rig
            out[f.name] = f
            continue
        if isinstance(f.default, bool) or not isinstance(f.default, (int, float)):
            continue
        out[f.name] = f
    return out


def tunable_fields(
    gains_cls, names: Sequence[str] | None = None, bounds: dict | None = None, start=None, space: dict | None = None
) -> list[TunableField]:
    """The tunable fields of a gains dataclass (see module docstring).

    Parameters
    ----------
    gains_cls : type
        A gains dataclass (``spec.gains_cls``).
    names : sequence of str, optional
        Tune only these fields (each must be a float field of ``gains_cls``).
    bounds : dict of str -> (lo, hi, scale), optional
        Bounds that replace (or add to) the declared ones.
    start : gains dataclass, optional
        The start values (the rig-resolved defaults): needed by relative declarations
        and by the fallback for gains whose class default is ``None``.
    space : dict of str -> declaration, optional
        Declarations that replace the class's own field by field (the rig-derived space
        of :func:`ehra.tune.rigspace.rig_space`); ``bounds`` still override them.

    Returns
    -------
    list of TunableField
        In declaration order.
    """
    cls_name = gains_cls.__name__
    floats = _float_fields(gains_cls)
    table = getattr(gains_cls, "TUNABLE", None)
    if table is not None:
        decls = dict(table)
    else:
        decls = {n: f.metadata["tune"] for n, f in floats.items() if "tune" in f.metadata}
    if not decls:
        decls = {}
        for n, f in floats.items():
            v = f.default if f.default is not None else (None if start is None else getattr(start, n, None))
            if isinstance(v, (int, float)) and math.isfinite(v) and float(v) > 0:
                decls[n] = (float(v) / FALLBACK_FACTOR, float(v) * FALLBACK_FACTOR, "log")
    for n, decl in (space or {}).items():
        decls[n] = decl
    for n, decl in (bounds or {}).items():
        decls[n] = decl
    for n in list(decls) + list(names or []):
        if n not in floats:
            raise ConfigError(f"tunable field {cls_name}.{n}: expected one of the float gains {sorted(floats)}")
    if names is not None:
        missing = [n for n in names if n not in decls]
        if missing:
            raise ConfigError(f"fields {missing} of {cls_name} have no bounds: give them with a bound NAME=LO:HI[:log|linear]")
        decls = {n: decls[n] for n in names}
    fields = [_check(cls_name, n, d, start) for n, d in decls.items()]
    if not fields:
        raise ConfigError(f"{cls_name} has no tunable field: declare TUNABLE or give fields with bounds")
    # a fraction follows its parent gain: the parent first (decode resolves in order)
    order = {f.name: i for i, f in enumerate(fields)}
    for f in fields:
        if f.of and f.of not in floats:
            raise ConfigError(f"tunable field {cls_name}.{f.name} is a fraction of {f.of!r}: expected one of the float gains {sorted(floats)}")
        if f.of and f.of in order and fields[order[f.of]].of:
            raise ConfigError(f"tunable field {cls_name}.{f.name} is a fraction of {f.of!r}, itself a fraction: expected a plain gain")
    fields.sort(key=lambda f: (order[f.of] + 0.5) if f.of in order else order[f.name])
    return fields


def _parent(f: TunableField, values: dict, base):
    if f.of in values:
        return values[f.of]
    if base is None:
        raise ConfigError(f"gain {f.name} is a fraction of {f.of}, which is not tuned: pass the base gains")
    return float(getattr(base, f.of))


def encode(fields: Sequence[TunableField], gains) -> np.ndarray:
    """Gains dataclass -> normalised vector ``z``, shape (d,)."""
    out = []
    for f in fields:
        v = float(getattr(gains, f.name))
        if f.of:
            p = float(getattr(gains, f.of))
            v = v / p if p > 0 else f.lo
        out.append(float(f.to_unit(v)))
    return np.array(out)


def decode(fields: Sequence[TunableField], z, base=None) -> dict[str, float]:
    """Normalised vector ``z`` (d,) -> ``{name: value}`` in the fields' units.

    ``base`` (gains dataclass) gives the value of an untuned parent of a fraction field.
    """
    z = np.asarray(z, float)
    out: dict[str, float] = {}
    for i, f in enumerate(fields):
        v = float(f.from_unit(z[i]))
        out[f.name] = v * _parent(f, out, base) if f.of else v
    return out


def parse_bound(text: str) -> tuple[str, tuple]:
    """``NAME=LO:HI[:log|linear]`` -> ``(name, (lo, hi, scale))`` (default scale log)."""
    name, sep, rest = text.partition("=")
    parts = rest.split(":")
    if not sep or not name.strip() or len(parts) not in (2, 3):
        raise ConfigError(f"--bound {text!r}: expected NAME=LO:HI[:log|linear]")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(f"--bound {text!r}: expected numbers for LO and HI") from None
    scale = parts[2] if len(parts) == 3 else "log"
    return name.strip(), (lo, hi, scale)
