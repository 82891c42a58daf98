"""``ehra excite``: excitation signals within the rig's limits
(:func:`ehra.identify.excite.excite`; the base-rig arguments are shared with
:mod:`ehra.cli.identify`).

Every setting is checked before anything is computed (:class:`ehra.identify.excite.ExciteSpec`
and :meth:`~ehra.identify.excite.ExciteSpec.check_grid`), ``--out`` too; the folder is
written atomically with a manifest (:func:`ehra.identify.report.write_excite`).
"""

from __future__ import annotations

import shlex
import sys

from ..scenario import resolve_rig
from .identify import _base_args, _base_table

__all__ = ["configure", "main"]


def configure(p):
    from ..identify.excite import KINDS

    _base_args(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--kind", choices=KINDS, default="multisine", help="signal (default multisine)")
    p.add_argument("--target", choices=["reference", "pump"], default="reference",
                   help="angle reference for the rig's position controller (default) or open-loop pump speed command")
    p.add_argument("--duration", type=float, default=20.0, help="length [s] (default 20)")
    p.add_argument("--f-min", type=float, default=0.2, help="lowest frequency [Hz] (default 0.2)")
    p.add_argument("--f-max", type=float, default=10.0, help="highest frequency [Hz] (default 10)")
    p.add_argument("--period", type=float, help="multisine period [s] (default: duration minus lead-in)")
    p.add_argument("--hold", type=float, default=0.5, help="steps: time per level [s] (default 0.5)")
    p.add_argument("--amplitude", type=float, help="amplitude [rad or rad/s] (default: the largest the limits allow)")
    p.add_argument("--stroke-fraction", type=float, default=0.5, help="share of the half stroke used (default 0.5)")
    p.add_argument("--speed-fraction", type=float, default=0.6, help="share of the drive speed limit (default 0.6)")
    p.add_argument("--pressure-fraction", type=float, default=0.6,
                   help="share of the pressure limit (relief crack or sensor range; default 0.6)")
    p.add_argument("--lead-in", type=float, default=1.0, help="rest + fade-in at the start [s] (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random steps (default 0)")
    p.add_argument("--plant", choices=["hifi", "design"], default="hifi", help="plant of run.toml (default hifi)")
    p.add_argument("--controller", default="pid", help="controller of run.toml (default pid)")
    p.add_argument("--allow-large", action="store_true",
                   help="lift the size limits (cost guard, multisine synthesis) for a very long or dense signal")


def main(args) -> int:
    from .._atomic import check_out_dir
    from ..identify.excite import ExciteSpec, excite
    from ..identify.report import EXCITE_FILES, write_excite

    out = check_out_dir(args.out, "--out", owned=EXCITE_FILES)
    table = _base_table(args)
    rig = resolve_rig(table.get("preset"), table.get("rig", {}))  # the base rig: preset + [rig.*]
    spec = ExciteSpec(kind=args.kind, target=args.target, duration=args.duration, f_min=args.f_min,
                      f_max=args.f_max, period=args.period, hold=args.hold, amplitude=args.amplitude,
                      stroke_fraction=args.stroke_fraction, speed_fraction=args.speed_fraction,
                      pressure_fraction=args.pressure_fraction, lead_in=args.lead_in, seed=args.seed)
    exc = excite(rig, spec, allow_large=args.allow_large)
    cmd = "ehra " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["excite"] else ""
    write_excite(exc, out, rig.preset, plant=args.plant, controller=args.controller, command=cmd,
                 rig_table=table.get("rig"))
    lim = exc.limits
    print(f"{spec.kind} {spec.target}: amplitude {exc.amplitude:.4g} {exc.unit} (binding limit: {lim['binding']}; "
          f"peak pump {lim['peak_pump_speed_rad_s']:.4g} rad/s, peak dp {lim['peak_pressure_difference_pa'] / 1e6:.3g} "
          f"MPa, peak angle {lim['peak_angle_rad']:.3g} rad), crest factor {exc.crest_factor:.3f}; wrote {out}")
    return 0
