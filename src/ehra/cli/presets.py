"""``ehra presets``: list the rig presets, or every value of one (``--show ID``)."""

from __future__ import annotations


def configure(p):
    p.add_argument("--show", metavar="ID", help="print every value of preset ID with its unit")


def main(args) -> int:
    from ..presets import describe, format_value, get_preset, list_presets

    if not getattr(args, "show", None):
        for name in list_presets():
            print(name)
        return 0
    rows = describe(get_preset(args.show))
    width = max(len(r[0]) for r in rows)
    vwidth = max(len(format_value(r[1])) for r in rows)
    print(f"preset {args.show} (units: SI; docs/model.md)")
    for name, value, unit, doc in rows:
        line = f"  {name:<{width}}  {format_value(value):>{vwidth}}  {unit:<8}"
        print((line + (f"  {doc}" if doc else "")).rstrip())
    return 0
