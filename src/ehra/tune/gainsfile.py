"""``gains.toml``: a controller's gains as written by ``ehra tune``, read by ``ehra run --gains``.

Format (``format = "ehra-gains-v1"``)::

    format = "ehra-gains-v1"
    controller = "pid"
    preset = "ehra-rig-v1"        # the rig the gains were tuned on (informational)

    [gains]                       # every gain of the controller, tuned or not
    kp = 812.3
    ...

    [tuning]                      # how they were obtained (informational, free-form)
    budget = 160
    ...

``[gains]`` holds every field of the gains dataclass so that the file alone reproduces
the controller, whatever the package's defaults become later.
"""

from __future__ import annotations

from pathlib import Path

from ..config import dump_toml, load_toml
from ..errors import ConfigError
from ..params import to_dict

__all__ = ["FORMAT", "write_gains", "read_gains"]

FORMAT = "ehra-gains-v1"
_KEYS = {"format", "controller", "preset", "gains", "tuning"}


def write_gains(path, controller: str, gains, preset: str = "", tuning: dict | None = None, header: str = "") -> Path:
    """Write a gains file.

    Parameters
    ----------
    path : path-like
    controller : str
        Registry name of the controller.
    gains : gains dataclass
    preset : str
        Preset id of the rig the gains were obtained on.
    tuning : dict, optional
        Informational table (scalars and strings).
    header : str
        Comment lines at the top.
    """
    table = {"format": FORMAT, "controller": controller, "preset": preset, "gains": to_dict(gains)}
    if tuning:
        table["tuning"] = dict(tuning)
    path = Path(path)
    path.write_text(dump_toml(table, header=header))
    return path


def read_gains(path) -> tuple[str, dict]:
    """Read a gains file: ``(controller, {gain: value})``.

    Raises
    ------
    ConfigError
        On a missing file, invalid TOML, an unknown key or a wrong format.
    """
    table = load_toml(path)
    unknown = set(table) - _KEYS
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {sorted(unknown)} in a gains file: expected {sorted(_KEYS)}")
    if table.get("format") != FORMAT:
        raise ConfigError(f"{path}: format = {table.get('format')!r}: expected {FORMAT!r}")
    controller = table.get("controller")
    if not isinstance(controller, str):
        raise ConfigError(f"{path}: controller = {controller!r}: expected a controller name")
    gains = table.get("gains")
    if not isinstance(gains, dict):
        raise ConfigError(f"{path}: expected a [gains] table")
    return controller, gains
