"""``ehra reproduce``: the paper's study (:func:`ehra.studies.reproduce.reproduce`).

The arguments and the driver stay in :mod:`ehra.studies.reproduce` beside the study
they run (edited there); this module is the subcommand's entry in the package.
"""

from __future__ import annotations

from ..studies.reproduce import configure_parser as configure  # noqa: F401
from ..studies.reproduce import main  # noqa: F401
