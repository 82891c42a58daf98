"""Plant models sharing one interface: ``rhs(t, x, u, rig) -> dx/dt``.

``x`` is a 1-D state vector (see each model's ``STATE_NAMES``), ``u`` a
:class:`PlantInput`, ``rig`` a :class:`ehra.params.Rig`.
"""

from .base import PLANTS, PlantInput, PlantModel, get_plant
from . import design, hifi  # noqa: F401  (registers the models)

__all__ = ["PLANTS", "PlantInput", "PlantModel", "get_plant"]
