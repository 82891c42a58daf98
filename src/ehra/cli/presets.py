"""``ehra presets``: list the rig presets, or every value of one (``--show ID``) with
its unit and its plausibility bounds (:data:`ehra.params.PLAUSIBLE`)."""

from __future__ import annotations


def configure(p):
    p.add_argument("--show", metavar="ID",
                   help="print every value of preset ID with its unit and plausible range [lo, hi]")


def _plausible(path: str) -> str:
    """``[lo, hi]`` of the rig field ``group.name`` (e.g. ``actuator.inertia``), or ""."""
    import dataclasses

    from ..params import Rig, plausible_range

    group, _, name = path.partition(".")
    types = {f.name: f.default_factory for f in dataclasses.fields(Rig)
             if f.default_factory is not dataclasses.MISSING}
    cls = types.get(group)
    bounds = plausible_range(getattr(cls, "__name__", ""), name) if cls is not None else None
    return "" if bounds is None else f"[{bounds[0]:g}, {bounds[1]:g}]"


def main(args) -> int:
    from ..presets import describe, format_value, get_preset, list_presets

    if not getattr(args, "show", None):
        for name in list_presets():
            print(name)
        return 0
    rows = describe(get_preset(args.show))
    width = max(len(r[0]) for r in rows)
    vwidth = max(len(format_value(r[1])) for r in rows)
    ranges = [_plausible(r[0]) for r in rows]
    rwidth = max(len(r) for r in ranges)
    print(f"preset {args.show} (units: SI; plausible range: ehra.params.PLAUSIBLE; docs/model.md)")
    for (name, value, unit, doc), rng in zip(rows, ranges):
        line = f"  {name:<{width}}  {format_value(value):>{vwidth}}  {unit:<8}  {rng:<{rwidth}}"
        print((line + (f"  {doc}" if doc else "")).rstrip())
    return 0
