"""Grid sweeps and Monte Carlo studies: the study model and the execution engine.

A package along the jobs: :mod:`.spec` (the study model), :mod:`.parse` (reading a
study file), :mod:`.scenarios` (draws, the objects of a scenario, chunks),
:mod:`.execute` (running chunks locally or on Dask, resume) and :mod:`.store` (the
results folder); this module re-exports the public names.

A *study* (a TOML file, see ``docs/robustness.md``) names a base scenario (``[base]``,
a scenario table of :mod:`ehra.scenario`: rig preset and overrides, reference,
disturbance, duration, delay), per-controller gains, the controllers to compare, grid **axes** (``[[axis]]``: a parameter path and its values) and random
**parameters** (``[[param]]``: a parameter path and its distribution). Its scenarios
are the product of the grid points and the draws (``repeats`` draws per grid point in
a sweep, ``n`` in a Monte Carlo study)::

    scenario id = draw * n_grid + grid_index

Every scenario runs once per controller, on the same plant, reference, disturbance
and noise seed (a paired design). Parameter paths:

=============================== ==============================================================
path                            what it changes
=============================== ==============================================================
``rig.<component>.<field>``     a float field of the rig (``rig.actuator.inertia``)
``reference.<field>``           a field of the reference (``reference.frequency``)
``disturbance.<field>``         a float field of the disturbance (``disturbance.noise_std``)
``disturbance.load_step_pct``   a load step of this % of the scenario's nominal load torque
                                at ``load_step_time`` (default: half the duration)
``gains.<controller>.<field>``  a gain of one controller (the others are unchanged)
``delay_steps``                 the extra transport delay of the command [control steps]
=============================== ==============================================================

with an operation ``op``: ``set`` (the value), ``scale`` (base value times the value),
``percent`` (base value times ``1 + value/100``) or ``add`` (base value plus the value).
:func:`build_scenario` applies them: one :class:`ehra.scenario.Scenario` per scenario and
controller, the study's base Scenario (``SweepStudy.base``, ``[base]`` parsed once) with
each value replaced at its dotted path.
The controllers are designed on the nominal (base) rig unless ``design = "perturbed"``.

Reproducibility: the noise seed of draw ``d`` is ``ehra.sim.scenario_seeds(seed, n)[d]``
and its parameter values come from ``numpy.random.default_rng(SeedSequence(seed,
spawn_key=(d,)))``, so a scenario's values depend only on the study seed and its draw
index (running 500 draws gives the first 500 rows of running 1000).

Execution: the scenarios of one controller and one delay are cut into chunks of
``chunk_size`` and each chunk runs as one vmapped program
(:func:`ehra.sim.simulate_batch`, no signal stored: the scores come from the in-loop
streaming accumulator, only what differs between the scenarios is mapped). The last chunk of a group is padded to the same shape,
so there is one compiled program per controller and delay. Chunks run in worker
processes (``jobs``) or on a Dask cluster (``scheduler``); each finished chunk is written
at once to ``DIR/results/chunk-<id>.parquet`` (temporary name, then an atomic rename),
so an interruption loses at most the chunks in flight, and running again skips the
finished chunks. ``DIR/study.json`` holds the study and its hash; a rerun with a
different study in the same directory is an error.

Status (:func:`ehra.studies.sweep.execute.row_status`): a run is ``ok`` only when its
verdict is ``ok`` (healthy *and* tracking, :mod:`ehra.verdict`) and the sweep's own checks
pass. It is ``failed`` (with its reason, never dropped) when its state became
non-finite (``Result.first_bad_step >= 0``), its verdict is unhealthy (unstable,
overpressure, saturated, ...: the reason is the verdict's message), a score is not
finite, or its max |e| exceeds ``fail_error_rad`` (default: half the stroke, i.e. the
actuator ran away); a scenario whose drawn parameters are invalid is ``failed`` for every
controller. A healthy run that does not track is ``poor_tracking`` (the verdict's status;
its message the reason): not ``ok``, not ``failed``, its scores kept and counted in the
summary's statistics (:data:`ehra.verdict.HEALTHY_STATUSES`). Before issue 21 such a row
was ``ok``.
"""


from ..._pool import DASK_CONNECT_TIMEOUT_S
from .execute import run_chunk, run_study
from .parse import list_studies, load_study, parse_study
from .scenarios import Chunk, build_scenario, plan_chunks, scenario_table
from .spec import BASE_DEFAULTS, DISTS, FIXED_COLUMNS, OPS, STATUS_FAILED, STATUS_OK, Axis, Distribution, Study, SweepStudy
from .store import CHUNK_META_KEY, chunk_problem, read_results, study_lock

__all__ = [
    "Axis",
    "Distribution",
    "SweepStudy",
    "Study",
    "Chunk",
    "load_study",
    "parse_study",
    "list_studies",
    "scenario_table",
    "plan_chunks",
    "build_scenario",
    "run_chunk",
    "run_study",
    "read_results",
    "chunk_problem",
    "study_lock",
    "STATUS_OK",
    "STATUS_FAILED",
    "OPS",
    "DISTS",
    "FIXED_COLUMNS",
    "BASE_DEFAULTS",
    "CHUNK_META_KEY",
    "DASK_CONNECT_TIMEOUT_S",
]
