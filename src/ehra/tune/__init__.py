"""Equal-budget automatic tuning of any registered controller (``ehra tune``).

* :mod:`ehra.tune.space` -- tunable fields, bounds, scales, normalised coordinates;
* :mod:`ehra.tune.scenarios` -- training and held-out evaluation scenarios (disjoint);
* :mod:`ehra.tune.objective` -- objective, constraints, batched population scoring;
* :mod:`ehra.tune.optimise` -- :func:`tune` (CMA-ES, history, resume);
* :mod:`ehra.tune.gradient` -- optional gradient refinement (``jax.grad`` + optax);
* :mod:`ehra.tune.gainsfile` -- ``gains.toml`` writer and reader;
* :mod:`ehra.tune.figure` -- convergence figure;
* :mod:`ehra.tune.folder` -- :func:`~ehra.tune.folder.tune_into`: one tuning into a folder
  (tuning, refinement, held-out evaluation, gains file, summary), what ``ehra tune`` runs;
* :mod:`ehra.tune.compare` -- ``ehra compare``: every controller tuned the same way, with intervals.

See ``docs/tuning.md``.
"""

from .gainsfile import read_gains, write_gains
from .objective import Constraints, evaluate_heldout, evaluate_population, run_status, violations
from .optimise import TuneResult, TuneSettings, TuningRejected, acceptance_scenarios, tune
from .scenarios import check_disjoint, evaluation_set, training_set
from .space import TunableField, decode, encode, tunable_fields

__all__ = [
    "tune",
    "TuneSettings",
    "TuneResult",
    "TuningRejected",
    "acceptance_scenarios",
    "Constraints",
    "evaluate_population",
    "evaluate_heldout",
    "run_status",
    "violations",
    "training_set",
    "evaluation_set",
    "check_disjoint",
    "TunableField",
    "tunable_fields",
    "encode",
    "decode",
    "read_gains",
    "write_gains",
]
