"""Layered run configuration: defaults < TOML file < ``key=value`` overrides.

A run configuration is a scenario table (:mod:`ehra.scenario`, the one vocabulary of
a run in every file)::

    preset = "ehra-rig-v1"        # rig preset id
    plant = "hifi"                # "hifi" or "design"
    controller = "pid"
    case = "sinusoidal"           # study case (reference), or give [reference]
    duration = 10.0               # s
    seed = 0
    store_every = 1
    delay_steps = 0
    allow_infeasible = false
    disturbance = "paper"         # "paper", "none", or a [disturbance] table
    [disturbance]                 #   base = "paper" or "none" (default), then fields
    base = "paper"
    noise_std = 2.0
    [rig.actuator]                # any Rig field, nested (overrides of the preset)
    inertia = 0.12
    [gains]                       # controller gains (see docs/controllers.md)
    kp = 300.0
    [reference]                   # optional, replaces the case: kind + fields
    kind = "Sine"
    amplitude = 0.3
    frequency = 1.0

Every key is checked: unknown keys raise :class:`ehra.errors.ConfigError` naming the key;
old spellings (``rig = "<preset>"``, ``[rig_overrides.*]``, ``[disturbance] preset``,
``kind = "sine"``) name the spelling to write instead. The one parser is
:func:`ehra.scenario.parse_scenario`: every command passes the table to it and uses
the :class:`ehra.scenario.Scenario` it returns (and the merged table, for replay files).
:func:`dump_toml` writes the resolved configuration so that ``--config`` replays it.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from .errors import ConfigError, missing_file, short

__all__ = ["load_toml", "parse_override", "apply_override", "apply_overrides", "command_table", "dump_toml"]

MAX_DEPTH = 32  # tables/arrays nested deeper than this are an error
MAX_ITEMS = 1_000_000  # scalars in one configuration
MAX_BYTES = 8 * 2**20  # size of a configuration file, checked before it is read and parsed

from .scenario import DEFAULTS, SEED_LIMIT, TOP_KEYS, check_seed  # noqa: E402,F401  (the scenario table's keys)

def _loads(text: str, where: str) -> dict:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: invalid TOML: {short(exc)}") from None
    except RecursionError:
        raise ConfigError(f"{where}: arrays or tables nested too deeply: expected at most {MAX_DEPTH} levels") from None
    check_size(data, where)
    return data


def check_size(data, where: str) -> None:
    """Raise :class:`ConfigError` if ``data`` nests deeper than :data:`MAX_DEPTH` or holds
    more than :data:`MAX_ITEMS` values."""
    count = 0
    stack = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ConfigError(f"{where}: arrays or tables nested too deeply: expected at most {MAX_DEPTH} levels")
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        for child in children:
            count += 1
            if count > MAX_ITEMS:
                raise ConfigError(f"{where}: more than {MAX_ITEMS} values: expected a run configuration")
            if isinstance(child, (dict, list)):
                stack.append((child, depth + 1))


def load_toml(path) -> dict:
    """Read a TOML file, with a clear error for a missing, unreadable, binary or
    non-UTF-8 file, a syntax error or absurd nesting."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} {missing_file(path)}")
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise ConfigError(f"config file {str(path)!r} is {size / 2**20:.3g} MiB: expected at most "
                              f"{MAX_BYTES // 2**20} MiB (a run configuration is a few kB)")
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read ({exc.strerror})") from None
    if b"\x00" in raw:
        raise ConfigError(f"config file {str(path)!r} is binary (holds NUL bytes): expected a UTF-8 TOML text file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"config file {str(path)!r} is not UTF-8 text (byte {exc.start}): expected a UTF-8 TOML file"
        ) from None
    return _loads(text, str(path))


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``a.b.c=value``; the value is read as a TOML value (number, bool, string,
    array), falling back to a bare string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, _, raw = text.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError:
        raise ConfigError(f"--set {key}: value nested too deeply: expected at most {MAX_DEPTH} levels") from None
    check_size(value, f"--set {key}")
    return key.split("."), value


def apply_override(cfg: dict, path: list[str], value) -> dict:
    """Set ``cfg[path[0]][path[1]]... = value`` (creating tables), returning ``cfg``.

    ``disturbance.<field>`` changes one field of the disturbance in force (the named
    preset, ``"none"`` by default, :data:`ehra.scenario.DEFAULTS`: it becomes ``{base = "none", <field> = value}``);
    ``reference.<field>`` changes one field of the case's reference
    (:func:`ehra.scenario.build_reference`).
    """
    node = cfg
    for depth, part in enumerate(path[:-1]):
        nxt = node.get(part)
        if depth == 0 and part == "disturbance" and (nxt is None or isinstance(nxt, str)):
            nxt = {"base": DEFAULTS["disturbance"] if nxt is None else nxt}
            node[part] = nxt
        elif nxt is None:
            nxt = {}
            node[part] = nxt
        if not isinstance(nxt, dict):
            raise ConfigError(f"cannot set {'.'.join(path)!r}: {part!r} is not a table")
        node = nxt
    node[path[-1]] = value
    return cfg


def apply_overrides(cfg: dict, items) -> dict:
    """Apply ``KEY=VALUE`` strings (``--set``) in order with :func:`apply_override`;
    returns ``cfg``."""
    for item in items:
        apply_override(cfg, *parse_override(item))
    return cfg


def command_table(path=None, *, preset: str | None = None, sets=()) -> dict:
    """The scenario table a command starts from: the TOML file at ``path`` (or an empty
    table), then ``preset`` if given, then the ``--set`` items."""
    table = load_toml(path) if path else {}
    if preset:
        table["preset"] = preset
    return apply_overrides(table, sets)


def _plain(v, path: str):
    """``v`` with ``None`` entries dropped and tuples as lists (what tomli-w writes)."""
    if isinstance(v, dict):
        return {k: _plain(x, f"{path}.{k}" if path else k) for k, x in v.items() if x is not None}
    if isinstance(v, (list, tuple)):
        return [_plain(x, f"{path}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{path} = {v!r}: cannot write a non-finite number to TOML")
    if isinstance(v, (bool, int, float, str)):
        return v
    raise ConfigError(f"{path} = {v!r} ({type(v).__name__}): cannot be written to TOML")


def dump_toml(table: dict, header: str = "") -> str:
    """Serialise a nested dict of scalars, arrays and tables as TOML text (``tomli-w``).

    ``None`` entries are left out; ``header`` becomes ``#`` comment lines at the top.
    Strings with newlines or quotes and keys that need quoting are written as valid TOML
    (``tomllib.loads(dump_toml(t))`` returns ``t``).
    """
    import tomli_w

    lines = "".join(f"# {line}\n" for line in header.splitlines()) if header else ""
    return lines + tomli_w.dumps(_plain(table, ""))
