"""Grey-box identification of the rig's parameters from logged data.

* :mod:`ehra.identify.excite` -- excitation signals (multisine, PRBS, chirp, steps)
  limited to the rig's pump, pressure and stroke;
* :mod:`ehra.identify.data` -- records, the column map, units and data checks;
* :mod:`ehra.identify.model` -- the open-loop replay through ehra's own plant;
* :mod:`ehra.identify.fit` -- the output-error fit, uncertainty, identifiability and
  validation (:func:`identify`);
* :mod:`ehra.identify.report` -- ``rig.toml``, ``identify.json``, plots and HTML.

Docs: ``docs/identification.md``.
"""

from .data import DataError, Record, check_record, load_record, parse_columns
from .fit import (FitError, IdentifyResult, hydraulic_frequency, identify, replay, simulate_command, state_from_measurement,
                  validation_scores)
from .model import SIGNALS, FitModel, ParamSpec, param_specs, rig_with

__all__ = [
    "DataError", "Record", "check_record", "load_record", "parse_columns",
    "FitError", "IdentifyResult", "identify", "hydraulic_frequency", "replay", "simulate_command", "state_from_measurement",
    "validation_scores",
    "SIGNALS", "FitModel", "ParamSpec", "param_specs", "rig_with",
]
