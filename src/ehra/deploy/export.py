"""``export_controller``: resolve the controller as ``ehra run`` would, trace, write C (or an FMU)."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from ..controllers import get_controller
from ..errors import ConfigError
from .csource import CSource, generate
from .trace import Traced, trace_controller

__all__ = ["Resolved", "resolve_export", "generate_sources", "export_controller", "FORMATS", "REALS"]

FORMATS = ("c", "fmu")
REALS = ("double", "float")


class Resolved(NamedTuple):
    """What an export is made from: the controller, its params on the rig, and the traces."""

    controller: str
    rig: object
    rig_name: str
    gains: object
    cparams: object
    period: float | None
    traced: Traced


def resolve_export(controller, rig, gains=None, period=None, rig_name: str = "") -> Resolved:
    """Controller params as :func:`ehra.sim.prepare.prepare` builds them (``make_params(rig,
    gains, period)``; ``period`` sizes the learning memory), and the traced controller side."""
    from ..sim.prepare import gains_for

    spec = get_controller(controller)
    g = gains_for(spec, gains)
    if period is not None and not (isinstance(period, (int, float)) and period > 0):
        raise ConfigError(f"period = {period!r} s: expected a positive number or None")
    cparams = spec.make_params(rig, g, None if period is None else float(period))
    return Resolved(spec.name, rig, rig_name, g, cparams, period, trace_controller(spec, rig, cparams))


def generate_sources(res: Resolved, real: str = "double") -> CSource:
    if real not in REALS:
        raise ConfigError(f"real = {real!r}: expected one of {REALS}")
    return generate(res.traced, real, res.rig_name)


def export_controller(res: Resolved, out, fmt: str = "c", reals=REALS) -> list[Path]:
    """Write the export of ``res`` into the folder ``out`` (which must exist): for ``"c"``
    the ``.c``/``.h`` pair of each floating type in ``reals``; for ``"fmu"`` also the
    controller FMU (float64) built with the machine's C compiler. Returns the files."""
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: expected one of {FORMATS}")
    out = Path(out)
    written = []
    for real in reals:
        src = generate_sources(res, real)
        for name, text in src.files.items():
            (out / name).write_text(text)
            written.append(out / name)
    if fmt == "fmu":
        from .fmu import build_fmu

        written.append(build_fmu(res, out / f"{res.controller}_controller.fmu"))
    return written
