"""``ehra margins``: gain, phase and delay margins of the linearised sampled loop.

Prints one line per controller (``--controller``, default every registered one) for the
rig of ``--preset`` / ``--config`` / ``--set`` (the same configuration layers as ``ehra
run``), on the design model with the drive lag (``--plant design+drive``, default) or
without it (``--plant design``), or either with the pump's cross-port leakage (the plant
the PID-type design rules are shaped on), at ``--theta`` [rad], with the configuration's
``delay_steps`` (or ``--delay-steps``); ``--json FILE`` writes the figures. A
configuration's ``plant`` (the simulated plant of ``ehra run``) is not what is linearised:
the summary line says so instead of dropping it silently.
Library function: :func:`ehra.margins.margins`. Exit code 0, or 1 if a loop is unstable.
"""

from __future__ import annotations

import json
import warnings

from ..config import command_table
from ..errors import ConfigError
from ..scenario import parse_scenario


def configure(p):
    p.add_argument("--controller", action="append", help="controller (repeatable; default: every registered one)")
    p.add_argument("--preset", help="rig preset id (default ehra-rig-v1)")
    p.add_argument("--config", help="TOML configuration file (as for ehra run)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument("--plant", default="design+drive",
                   help="linearised plant: design+drive (default: design model + drive lag), design, or either "
                        "with the pump's cross-port leakage (design+pump-leak+drive, design+pump-leak)")
    p.add_argument("--theta", type=float, default=0.0, help="operating angle [rad] (default 0)")
    p.add_argument("--delay-steps", type=int, default=None,
                   help="extra command delay [control steps] (default: the configuration's delay_steps, 0)")
    p.add_argument("--json", help="write the figures to this JSON file")


def main(args) -> int:
    from ..controllers import list_controllers
    from ..margins import PLANTS, margins

    if args.plant not in PLANTS:
        raise ConfigError(f"--plant {args.plant!r}: expected one of {', '.join(PLANTS)}")

    table = command_table(args.config, preset=args.preset, sets=args.set)
    names = args.controller or list_controllers()
    rows = []
    print(f"{'controller':<10} {'GM [dB]':>9} {'PM [deg]':>9} {'DM [ms]':>9} {'w_gc':>8} {'w_pc':>8} {'max|z|':>10}")
    delay = None
    for name in names:
        t = dict(table)
        t["controller"] = name
        sc, _ = parse_scenario(t)
        delay = sc.delay_steps if args.delay_steps is None else args.delay_steps
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = margins(sc.rig, name, sc.gains, plant=args.plant, theta0=args.theta, delay_steps=delay)
        rows.append(m)
        print(f"{name:<10} {m['gm_db']:9.2f} {m['pm_deg']:9.1f} {1e3 * m['dm_s']:9.2f} {m['w_gc']:8.1f} "
              f"{m['w_pc']:8.1f} {m['max_pole']:10.6f}{'' if m['stable'] else '  UNSTABLE'}")
    note = f"; the configuration's plant {table['plant']!r} is simulated, not linearised" if "plant" in table else ""
    print(f"(linearised sampled loop broken at the command, plant {args.plant}, theta0 = {args.theta:g} rad, "
          f"{delay} extra delay step(s){note}; rad/s; ehra.margins)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0 if all(m["stable"] for m in rows) else 1
