"""Studies: the paper reproduction (``ehra reproduce``), sweeps and Monte Carlo.

A study is data (a versioned TOML file, :mod:`ehra.studies.study`); the packaged
``ehra-paper-v1`` is the study of ``shared/reference-rig.md``.
"""

from .study import CaseSpec, ClaimSpec, ReproductionStudy, Study, list_studies, load_study, parse_study

__all__ = ["ReproductionStudy", "Study", "CaseSpec", "ClaimSpec", "load_study", "parse_study", "list_studies"]
