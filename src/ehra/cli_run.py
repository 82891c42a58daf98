"""``ehra run``: one closed-loop run from the command line, and ``ehra presets``.

Writes into ``--out DIR``: ``timeseries.csv`` (every stored signal), ``metrics.json``
(scores + status), ``config.toml`` (the fully resolved configuration, replayable with
``--config``), ``meta.json`` and the PNG plots ``tracking``, ``error``, ``command``,
``pressures``. Exit code: the verdict's (:data:`ehra.verdict.EXIT_CODES`: 0 ok,
1 nonfinite, 3 diverged, 4 frozen, 5 unstable, 6 overpressure, 7 saturated; 2 a
configuration error).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .errors import ConfigError


def configure_parser(p):
    p.add_argument("--controller", help="pid, fpid, fsmc, ibsc, ibsoc (default pid)")
    p.add_argument("--case", help="sinusoidal, chirp, multistep or sawtooth (default sinusoidal)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", help="rig preset id (default ehra-rig-v1)")
    p.add_argument("--plant", choices=["hifi", "design"], help="plant model (default hifi)")
    p.add_argument("--config", help="TOML configuration file (see docs/cli.md)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float, help="simulated time [s]")
    p.add_argument("--reference-csv", help="user reference: CSV of time [s], angle [rad]")
    p.add_argument("--plant-fmu", help="run against an FMU plant instead (needs --map)")
    p.add_argument("--map", help="TOML map of the FMU variables (with --plant-fmu)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def configure_presets(p):
    pass


def main_presets(args) -> int:
    from .presets import list_presets

    for name in list_presets():
        print(name)
    return 0


def build_table(args) -> dict:
    """The configuration table from ``--config``, the named options and ``--set``."""
    from .config import apply_override, load_toml, parse_override

    table = load_toml(args.config) if args.config else {}
    for opt in ("controller", "case", "preset", "plant", "seed", "duration"):
        val = getattr(args, opt, None)
        if val is not None:
            table[opt] = val
    if getattr(args, "reference_csv", None):
        table["reference"] = {"kind": "csv", "path": args.reference_csv}
    for item in args.set:
        path, value = parse_override(item)
        apply_override(table, path, value)
    return table


def main(args) -> int:
    from . import __version__
    from .config import dump_toml, resolve
    from .params import to_dict
    from .sim import simulate

    rc = resolve(build_table(args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.plant_fmu:
        if not args.map:
            raise ConfigError("--plant-fmu needs --map MAP.toml")
        from .interop.fmu_plant import simulate_fmu

        res = simulate_fmu(
            args.plant_fmu, args.map, rc.controller, rc.reference, rc.disturbance,
            rig=rc.rig, gains=rc.gains, duration=rc.duration, seed=rc.seed,
        )
    else:
        res = simulate(
            rc.rig, rc.controller, rc.reference, rc.disturbance, plant=rc.plant, gains=rc.gains,
            duration=rc.duration, seed=rc.seed, store_every=rc.store_every, delay_steps=rc.delay_steps,
            allow_infeasible=rc.allow_infeasible,
        )
    wall = time.perf_counter() - t0
    res.to_pandas().to_csv(out / "timeseries.csv", index=False)
    metrics = {"status": res.status, "message": res.message, "success": bool(res.success),
               "verdict": res.verdict.to_dict(), **res.metrics}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    resolved = dict(rc.table)
    resolved["rig"] = to_dict(rc.rig)
    resolved["gains"] = to_dict(rc.gains)
    if not isinstance(resolved.get("disturbance"), str):
        resolved["disturbance"] = {"base": "none", **to_dict(rc.disturbance)}
    (out / "config.toml").write_text(
        dump_toml(resolved, header=f"ehra {__version__} resolved run configuration; replay: ehra run --config THIS --out DIR")
    )
    meta = dict(res.meta)
    meta["wall_time_s"] = wall
    (out / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
    if not args.no_plots:
        res.plot(out)
    print(
        f"{rc.controller} on {rc.plant} ({rc.duration:g} s): rmse {res.metrics['rmse_rad']:.6g} rad, "
        f"max |e| {res.metrics['max_abs_err_rad']:.6g} rad, status {res.message}; wrote {out}"
    )
    from .verdict import EXIT_CODES

    return EXIT_CODES[res.status]  # 0 ok; documented per status in ehra.verdict.EXIT_CODES
