"""``ehra identify`` (and the base-rig arguments it shares with ``ehra excite``, :mod:`ehra.cli.excite`).

``ehra excite --preset BASE --out DIR`` writes ``excitation.csv`` (``time`` [s],
``reference`` [rad] or ``pump_speed`` [rad/s]), ``excitation.units.json``,
``excite.json`` (settings, amplitude, every limit and the binding one, crest factor),
``excitation.png``, ``run.toml`` (``ehra run --config DIR/run.toml`` plays the reference
in closed loop; its ``timeseries.csv`` is a record for ``ehra identify``) and
``manifest.json``.

``ehra identify DATA.csv [...] --preset BASE --params NAMES --out DIR`` fits the named
rig parameters by output error through ehra's own plant and writes ``rig.toml`` (the
run-config spelling: ``ehra run --config``, ``ehra tune --config`` and the studies take
it), ``identify.json``, ``report.html`` with PNG plots and ``manifest.json``. Library
functions: :func:`ehra.identify.excite.excite`, :func:`ehra.identify.identify`
(``docs/identification.md``).
"""

from __future__ import annotations

import shlex
import sys

from ..scenario import resolve_rig


def _base_args(p):
    p.add_argument("--preset", help="base rig preset id (default ehra-rig-v1)")
    p.add_argument("--config", help="run configuration TOML whose preset and [rig.*] tables give the base rig")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key of the base, e.g. rig.actuator.inertia=0.12 (repeatable)")


def _base_table(args) -> dict:
    from ..config import command_table

    return command_table(args.config, preset=args.preset, sets=args.set)


#: exit code of ``ehra identify`` when a pass over the whole records stopped at its
#: evaluation cap (outputs written, the estimates not converged; docs/security.md)
EXIT_UNCONVERGED = 3


def configure_identify(p):
    p.add_argument("data", nargs="+", help="record CSV file(s) to fit (several: fitted together)")
    _base_args(p)
    p.add_argument("--params", required=True,
                   help="comma-separated rig parameters to identify, e.g. actuator.inertia,fluid.bulk_modulus_design")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--plant", choices=["hifi", "design"], default="hifi",
                   help="plant model fitted (default hifi, as ehra run)")
    p.add_argument("--columns", help="column map role=column[:unit],... roles time, input, theta, p1, p2, "
                   "motor_speed, load_torque; units e.g. ms, deg, rpm, bar, kPa (default: ehra run's timeseries.csv names)")
    p.add_argument("--input", choices=["command", "motor_speed"], default="command",
                   help="the input column is the pump speed command (default) or the measured motor speed "
                   "(the drive model is then bypassed)")
    p.add_argument("--input-sampling", choices=["point", "mean"], default="point",
                   help="--input motor_speed: the speed at the sample time (point, as ehra run logs it; default) or "
                   "the mean over the preceding sample interval (mean, e.g. an encoder count difference)")
    load = p.add_mutually_exclusive_group()
    load.add_argument("--load-torque", type=float, metavar="VALUE",
                      help="constant load torque [N m] of records without a load column")
    load.add_argument("--assume-rig-load", action="store_true",
                      help="records without a load column take the base rig's load.torque")
    p.add_argument("--signals", help="fitted signals among theta, dp, p1, p2, motor_speed (default theta and dp "
                   "when the pressures are logged)")
    p.add_argument("--validate", action="append", default=[], metavar="CSV",
                   help="held-out record for validation (repeatable)")
    p.add_argument("--holdout", type=float,
                   help="fraction of the end of each record held out for validation (default 0.2 without --validate)")
    p.add_argument("--segment", type=float, help="multiple-shooting segment length [s] (default: one segment)")
    p.add_argument("--loss", choices=["linear", "soft_l1", "huber", "cauchy", "arctan"], default="linear",
                   help="least-squares loss (robust ones against outliers; default linear)")
    p.add_argument("--f-scale", type=float, default=3.0,
                   help="robust loss: residual [noise sd] where it flattens (> 0; default 3)")
    p.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI", help="bounds of a parameter")
    p.add_argument("--max-nfev", type=int, default=50, help="evaluations per stage and pass (>= 1; default 50)")
    p.add_argument("--allow-unconverged", action="store_true",
                   help=f"exit 0 even when a pass stopped at its evaluation cap (default: exit {EXIT_UNCONVERGED})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def _warn(text: str) -> None:
    print(f"ehra identify: warning: {text}", file=sys.stderr)


def main_identify(args) -> int:
    from .._atomic import check_out_dir
    from ..errors import ConfigError
    from ..identify import identify, load_record, parse_columns
    from ..identify.fit import _validate_options
    from ..identify.report import IDENTIFY_FILES, write_identify

    holdout = args.holdout if args.holdout is not None else (0.0 if args.validate else 0.2)
    _validate_options(args.plant, args.loss, holdout, args.f_scale, args.max_nfev, 2, 1.0, args.input_sampling,
                      args.load_torque)
    if args.segment is not None and not (args.segment > 0 and args.segment < float("inf")):
        raise ConfigError(f"--segment {args.segment!r}: expected a segment length > 0 [s]")
    out = check_out_dir(args.out, "--out", owned=IDENTIFY_FILES)
    table = _base_table(args)
    rig = resolve_rig(table.get("preset"), table.get("rig", {}))  # the base rig: preset + [rig.*]
    cols = parse_columns(args.columns)
    recs = [load_record(p, cols, rig, args.input) for p in args.data]
    vals = [load_record(p, cols, rig, args.input) for p in args.validate]
    bounds = {}
    for b in args.bound:
        name, _, rng = b.partition("=")
        try:
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise ConfigError(f"--bound {b!r}: expected NAME=LO:HI with numbers") from None
        bounds[name.strip()] = (lo, hi)
    signals = tuple(s.strip() for s in args.signals.split(",") if s.strip()) if args.signals else None
    names = [s.strip() for s in args.params.split(",") if s.strip()]
    res = identify(recs, rig, names, plant=args.plant, signals=signals, segment_duration=args.segment,
                   holdout=holdout, validate=vals, loss=args.loss, f_scale=args.f_scale, bounds=bounds,
                   max_nfev=args.max_nfev, load_torque=args.load_torque, assume_rig_load=args.assume_rig_load,
                   input_sampling=args.input_sampling, progress=not args.no_progress)
    cmd = "ehra " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["identify"] else ""
    write_identify(res, out, base_table=table, command=cmd, plots=not args.no_plots)
    print(res.table())
    for note in res.identifiability["notes"]:
        print(f"- {note}")
    for sc in res.validation:
        figs = ", ".join(f"{s} fit {v['fit_percent']:.1f} %" for s, v in sc["signals"].items())
        print(f"validation {sc['record']}: {figs}")
    for line in res.convergence_lines():
        print(f"convergence: {line}")
    for a in res.info["assumptions"]:
        print(f"assumption: {a}")
    adeq = res.adequacy
    print(f"verdict: {adeq['verdict']}")
    for prob in adeq["problems"]:
        print(f"- {prob}")
    print(f"wrote {out}/rig.toml ({res.info['wall_s']:.1f} s)")
    for name in res.info["at_bound"]:
        _warn(f"{name} = {res.estimate[res.names.index(name)]:.6g} sits at a bound of its search range (--bound): "
              "the data push it further; its interval is not a 95 % interval")
    if not res.converged:
        caps = [h for h in res.info["passes"] if not h["stage"] and not h["converged"]]
        _warn(f"the fit did not converge: {', '.join(h['label'] for h in caps)} stopped at the cap of "
              f"{res.info['max_nfev']} evaluations without meeting the tolerances; the estimates are where it stopped "
              f"(raise --max-nfev, or --allow-unconverged to accept them)")
        if not args.allow_unconverged:
            return EXIT_UNCONVERGED
    return 0
