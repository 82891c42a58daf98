"""Figures and the self-contained HTML report of a study (:mod:`.figures`, :mod:`.html`)."""

from . import figures, html

__all__ = ["figures", "html"]
