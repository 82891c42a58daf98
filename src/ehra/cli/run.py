"""``ehra run``: one closed-loop run from the command line.

Writes into ``--out DIR``: ``timeseries.csv`` (every stored signal; columns ``time``,
``pump_speed`` and the other signal names, :meth:`ehra.sim.Result.to_csv`) with its units
in ``timeseries.units.json``, ``metrics.json``
(scores + status, strict JSON: a non-finite score is ``null``), ``config.toml`` (the fully
resolved configuration, replayable with ``--config``; an FMU run records the FMU, its
SHA-256 and the map), ``meta.json``, the PNG plots ``tracking``, ``error``, ``command``,
``pressures`` and, last, ``manifest.json`` (size and SHA-256 of every file). The folder is
written as a temporary sibling and swapped into place when complete (:mod:`ehra._atomic`):
an interrupted or failed run leaves the previous output, never a mix. ``--out`` is checked
before anything runs. Exit code: the verdict's
(:data:`ehra.verdict.EXIT_CODES`: 0 ok, 1 nonfinite, 3 diverged, 4 frozen, 5 unstable,
6 overpressure, 7 saturated, 8 poor_tracking -- healthy but not tracking; 2 a configuration
error). The summary line gives the status and the tracking ratio ``RMSE / S`` of the verdict.
"""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import ConfigError, missing_file
from ..scenario import parse_scenario


def configure(p):
    # choices and help from the registries (ehra.scenario): a registered controller or
    # plant shows up here without an edit
    from ..references import CASES
    from ..scenario import DEFAULTS, controller_names, plant_names

    p.add_argument("--controller", help=f"{', '.join(controller_names())} (default {DEFAULTS['controller']})")
    p.add_argument("--case", help=f"{', '.join(CASES)} (default {DEFAULTS['case']})")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", help="rig preset id (default ehra-rig-v1)")
    p.add_argument("--plant", choices=plant_names(), help=f"plant model (default {DEFAULTS['plant']})")
    p.add_argument("--config", help="TOML configuration file (see docs/cli.md)")
    p.add_argument("--gains", help="gains file written by ehra tune (sets the controller and its [gains])")
    p.add_argument("--allow-other-rig", action="store_true",
                   help="run --gains on a rig other than the one they were tuned on (a warning instead of an error)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float, help="simulated time [s]")
    p.add_argument("--reference-csv", help="user reference: CSV of time [s], angle [rad]")
    p.add_argument("--plant-fmu", help="run against an FMU plant instead (needs --map)")
    p.add_argument("--map", help="TOML map of the FMU variables (with --plant-fmu)")
    p.add_argument("--fmu-validation", choices=["strict", "warn"], default="strict",
                   help="strict: a finding of FMPy's validation rejects the FMU (default); warn: warn and run")
    p.add_argument("--controller-fmu", help="close the loop with a controller FMU of ehra export-controller instead")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--allow-large", action="store_true",
        help="run even above the cost guard's limits (2e9 integrator steps, 4 GiB stored; see docs/security.md)",
    )


def build_table(args) -> dict:
    """The configuration table from ``--config``, the named options and ``--set``."""
    from ..config import apply_overrides, load_toml

    table = load_toml(args.config) if args.config else {}
    if getattr(args, "gains", None):
        from ..tune.gainsfile import read_gains

        controller, gains = read_gains(args.gains)
        given = getattr(args, "controller", None) or table.get("controller")
        if given is not None and given != controller:
            raise ConfigError(f"--gains {args.gains} holds gains of {controller!r}, not of controller {given!r}")
        table["controller"] = controller
        table["gains"] = {**table.get("gains", {}), **gains}
    for opt in ("controller", "case", "preset", "plant", "seed", "duration"):
        val = getattr(args, opt, None)
        if val is not None:
            table[opt] = val
    if getattr(args, "reference_csv", None):
        table["reference"] = {"kind": "csv", "path": args.reference_csv}
    return apply_overrides(table, args.set)


RUN_FILES = ("timeseries.csv", "timeseries.units.json", "metrics.json", "config.toml", "meta.json", "manifest.json", "*.png")


def _fmu_table(args, table: dict) -> dict | None:
    """The ``[fmu]`` table of the run (``--plant-fmu``/``--map`` or the config's), with
    absolute paths so that the recorded config replays from anywhere."""
    fmu = table.get("fmu")
    if args.plant_fmu or args.map:
        if not (args.plant_fmu and args.map):
            raise ConfigError("--plant-fmu needs --map MAP.toml (and --map needs --plant-fmu)")
        for flag, value in (("--plant-fmu", args.plant_fmu), ("--map", args.map)):
            if not Path(value).is_file():
                raise ConfigError(f"{flag} {value!r} {missing_file(value)}")
        from .._atomic import sha256

        fmu = {"path": args.plant_fmu, "map": args.map, "sha256": sha256(args.plant_fmu)}
    if fmu is None:
        return None
    if not isinstance(fmu, dict):
        return fmu  # parse_scenario names the problem
    return {k: str(Path(v).absolute()) if k in ("path", "map") and isinstance(v, str) else v for k, v in fmu.items()}


def main(args) -> int:
    from .. import __version__
    from .._atomic import atomic_dir, check_out_dir, dumps, write_manifest, write_text
    from ..config import dump_toml
    from ..params import to_dict
    from ..sim import simulate

    out = check_out_dir(args.out, "--out", owned=RUN_FILES)  # before any work
    table = build_table(args)
    fmu = _fmu_table(args, table)
    if fmu is not None:
        table["fmu"] = fmu
        table["plant"] = "fmu"
    sc, cfg = parse_scenario(table)  # the one Scenario of the run, every key checked
    if getattr(args, "gains", None):  # gains are bound to the rig they were tuned on
        from ..tune.gainsfile import check_gains_rig

        check_gains_rig(args.gains, sc.rig, allow=args.allow_other_rig)
    t0 = time.perf_counter()
    if getattr(args, "controller_fmu", None):
        if fmu is not None:
            raise ConfigError("--controller-fmu runs ehra's own plant: it does not combine with --plant-fmu")
        from ..deploy.loop import simulate_controller_fmu

        res = simulate_controller_fmu(sc, args.controller_fmu)
    elif fmu is not None:
        from ..interop.fmu_plant import simulate_fmu

        # the whole Scenario: its delay, storage and start fields are honoured or refused
        res = simulate_fmu(fmu["path"], fmu["map"], sc, fmu_validation=args.fmu_validation)
    else:
        res = simulate(sc, allow_large=args.allow_large)  # Scenario -> prepare -> the loop
    wall = time.perf_counter() - t0
    metrics = {"status": res.status, "message": res.message, "success": bool(res.success),
               "verdict": res.verdict.to_dict(), **res.metrics}
    resolved = dict(cfg)
    resolved["rig"] = to_dict(sc.rig)
    resolved["gains"] = to_dict(sc.gains)
    if not isinstance(resolved.get("disturbance"), str):
        resolved["disturbance"] = {"base": "none", **to_dict(sc.disturbance)}
    meta = dict(res.meta)
    meta["wall_time_s"] = wall
    with atomic_dir(out, "--out", owned=RUN_FILES) as tmp:
        try:
            res.to_csv(tmp / "timeseries.csv")  # + timeseries.units.json
        except OSError as exc:
            exc.filename = exc.filename or "timeseries.csv"
            raise
        # strict JSON: a non-finite score is null, the status says why
        write_text(tmp / "metrics.json", dumps(metrics, sort_keys=True))
        write_text(
            tmp / "config.toml",
            dump_toml(resolved, header=f"ehra {__version__} resolved run configuration; replay: ehra run --config THIS --out DIR"),
        )
        write_text(tmp / "meta.json", dumps(meta))
        if not args.no_plots:
            from ..plots import plot_run

            plot_run(res, path=tmp)
        write_manifest(tmp, {"ehra_output": "run", "ehra_version": __version__, "status": res.message})
    print(
        f"{sc.controller} on {sc.plant} ({sc.duration:g} s): rmse {res.metrics['rmse_rad']:.6g} rad, "
        f"max |e| {res.metrics['max_abs_err_rad']:.6g} rad, tracking ratio {res.verdict.tracking_ratio:.3g}, "
        f"status {res.message}; wrote {out}"
    )
    from ..verdict import EXIT_CODES

    return EXIT_CODES[res.status]  # 0 ok; documented per status in ehra.verdict.EXIT_CODES
