"""Exception hierarchy of ehra.

Every error raised for bad user input derives from :class:`EhraError`, itself a
:class:`ValueError`, and names the parameter, the value and what was expected.
"""

from __future__ import annotations


class EhraError(ValueError):
    """Base class of every user-facing ehra error."""


class ParameterError(EhraError):
    """A physical or numerical parameter is out of its allowed range."""


class ConfigError(EhraError):
    """A configuration file or override is malformed (unknown key, bad type)."""


class ReferenceSpecError(EhraError):
    """A reference trajectory is invalid or not realisable by the rig."""


class SimulationError(EhraError):
    """A simulation produced a non-finite state or could not be set up."""


def describe_range(lo, hi, lo_open, hi_open) -> str:
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    lo_s = "-inf" if lo is None else repr(lo)
    hi_s = "inf" if hi is None else repr(hi)
    return f"{left}{lo_s}, {hi_s}{right}"


def short(value, limit: int = 120) -> str:
    """``repr(value)`` cut to about ``limit`` characters (a huge array in a config is not
    echoed whole in an error message)."""
    if hasattr(value, "dtype") and getattr(value, "shape", None) == ():  # a NumPy/JAX scalar: as a Python one
        try:
            value = value.item()
        except (AttributeError, TypeError, ValueError):
            pass
    if isinstance(value, (list, tuple, dict)) and len(value) > 50:
        kind = type(value).__name__
        head = list(value)[:3] if not isinstance(value, dict) else list(value)[:3]
        return f"<{kind} of {len(value)} items starting {short(head, limit // 2)}>"
    text = repr(value)
    if len(text) > limit:
        return f"{text[: limit - 20]}... ({len(text)} characters)"
    return text


def missing_file(path) -> str:
    """Why ``path`` cannot be read as a file (``path.is_file()`` is false): ``"is a
    folder: expected a file"`` or ``"does not exist"``."""
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        return "is a folder: expected a file"
    if p.exists():
        return "is not a regular file: expected a file"
    return "does not exist"
