"""``ehra ablation``: the IBSOC ablation study (:mod:`ehra.studies.ablation`).

The arguments and the driver stay in :mod:`ehra.studies.ablation` beside the study they
run; this module is the subcommand's entry in the package.
"""

from __future__ import annotations

from ..studies.ablation import configure_parser as configure  # noqa: F401
from ..studies.ablation import main  # noqa: F401
