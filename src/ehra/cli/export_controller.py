"""``ehra export-controller``: the controller side of ``ehra run`` as C99 or a controller FMU.

The controller, its gains and the rig are resolved as ``ehra run`` resolves them
(``--config``, ``--preset``, ``--gains`` from ``ehra tune``, ``--set``); the reference's
period (or ``--period``) sizes the learning memory. Writes into ``--out DIR`` the
``.c``/``.h`` pair in float64 and float32 (``ehra_<controller>[_f32].{c,h}``), with
``--format fmu`` also ``<controller>_controller.fmu`` (FMI 2.0 co-simulation, built with
the machine's C compiler), ``export.json`` (what was exported: parameters, state
size, code size) and ``manifest.json``. See ``docs/deploy.md``.
"""

from __future__ import annotations

from ..errors import ConfigError
from ..scenario import parse_scenario


def configure(p):
    from ..scenario import DEFAULTS, controller_names

    p.add_argument("--controller", help=f"{', '.join(controller_names())} (default {DEFAULTS['controller']})")
    p.add_argument("--gains", help="gains file written by ehra tune (sets the controller and its [gains])")
    p.add_argument("--config", help="TOML configuration file, as for ehra run (rig, reference, gains)")
    p.add_argument("--preset", help="rig preset id (default ehra-rig-v1)")
    p.add_argument("--case", help="reference case whose period sizes the learning memory")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument("--period", type=float,
                   help="reference period [s] that sizes the learning memory (default: the reference's own)")
    p.add_argument("--format", choices=["c", "fmu"], default="c", help="c: the .c/.h pairs; fmu: also the controller FMU")
    p.add_argument("--out", required=True, help="output folder")


EXPORT_FILES = ("ehra_*.c", "ehra_*.h", "*_controller.fmu", "export.json", "manifest.json")


def main(args) -> int:
    from .. import __version__
    from .._atomic import atomic_dir, check_out_dir, dumps, write_manifest, write_text
    from ..deploy.export import export_controller, generate_sources, resolve_export
    from ..sim.prepare import _period
    from .run import build_table

    out = check_out_dir(args.out, "--out", owned=EXPORT_FILES)
    for opt in ("plant", "seed", "duration", "reference_csv"):
        setattr(args, opt, None)
    table = build_table(args)
    sc, cfg = parse_scenario(table)
    period = args.period if args.period is not None else _period(sc.reference)
    if args.period is not None and not args.period > 0:
        raise ConfigError(f"--period {args.period!r}: expected a positive number of seconds")
    preset = cfg.get("preset") or ""
    res = resolve_export(sc.controller, sc.rig, sc.gains, period, rig_name=str(preset))
    info = {"ehra_version": __version__, "controller": res.controller, "rig": preset, "period_s": period,
            "sample_time_s": res.traced.dt, "format": args.format, "variants": {}}
    for real in ("double", "float"):
        src = generate_sources(res, real)
        info["variants"][real] = {
            "prefix": src.prefix, "source_bytes": len(src.source.encode()),
            "parameters": [{"name": n, "shape": list(s), "dtype": str(d)} for n, s, d, _ in src.params],
            "state": [{"name": n, "shape": list(s), "dtype": str(d)} for n, s, d in src.state],
        }
    with atomic_dir(out, "--out", owned=EXPORT_FILES) as tmp:
        files = export_controller(res, tmp, args.format)
        write_text(tmp / "export.json", dumps(info))
        write_manifest(tmp, {"ehra_output": "export-controller", "ehra_version": __version__})
    names = ", ".join(f.name for f in files)
    print(f"{res.controller}: wrote {names} to {out}")
    return 0
