"""Interoperability: FMU plants and FMU export (FMPy, pythonfmu).

* :func:`simulate_fmu` -- run ehra's controllers against an FMI 2.0 FMU plant, connected
  by a map file (:mod:`ehra.interop.fmu_map`); :func:`inspect_fmu` checks an FMU and a
  map before running.
* :mod:`ehra.interop.fmu_export` -- ``ehra export-fmu``: ehra's high-fidelity plant as a
  co-simulation FMU (needs the optional ``pythonfmu``).

The Gymnasium environments are in :mod:`ehra.gym`, the python-control bridge in
:mod:`ehra.control`. FMPy is imported only when an FMU is used (extra ``ehra[fmi]``).
"""

from .fmu_map import FmuError, FmuMap, FmuMapError, VariableMap, check_map, load_map, parse_map
from .fmu_plant import FmuInfo, inspect_fmu, simulate_fmu

__all__ = [
    "simulate_fmu",
    "inspect_fmu",
    "FmuError",
    "FmuInfo",
    "FmuMap",
    "FmuMapError",
    "VariableMap",
    "load_map",
    "parse_map",
    "check_map",
]
