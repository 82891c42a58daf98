"""``ehra export-fmu``: the high-fidelity plant as an FMI 2.0 co-simulation FMU
(:func:`ehra.interop.fmu_export.export_fmu`).

The arguments stay in :mod:`ehra.interop.fmu_export` beside the exporter (optional
dependencies are imported there); this module is the subcommand's entry in the package.
"""

from __future__ import annotations

from ..interop.fmu_export import configure_parser as configure  # noqa: F401
from ..interop.fmu_export import main  # noqa: F401
