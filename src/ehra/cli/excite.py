"""``ehra excite``: excitation signals within the rig's limits (see :mod:`ehra.cli.identify`,
which holds the arguments both commands share)."""

from .identify import configure_excite as configure, main_excite as main

__all__ = ["configure", "main"]
