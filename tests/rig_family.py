"""A family of test rigs around ehra-rig-v1 (not shipped as presets).

Spans inertia 0.3-10x, actuator displacement 0.5-3x, chamber volumes 0.5-3x, pump
displacement 0.5-2x, liquid bulk modulus 0.7-1.5 GPa with 0-3 % air, drive lag 1-25 ms,
load 0-5x, internal leakage 1-10x (factors of ehra-rig-v1's values), in corner and mixed
combinations that stay valid: chambers larger than the swept volume, the reference speed
within the pump's, the load within the relief setting. Every rig has the same static
structure, so one batch runs them all.

:data:`FAMILY` is what defaults, rules and tuner ranges may be developed on;
:data:`HELD_OUT` are rigs kept aside: check on them, never tune a rule on them.
:func:`family_overrides` gives a rig as dotted-path overrides of ehra-rig-v1 (for
``--set`` options or a rig TOML file).
"""

from ehra.params import replace_path
from ehra.presets import get_preset

#: name -> ((inertia, D_a, V01 = V02, D_p, load) factors, liquid modulus [Pa], air [-],
#: drive lag [s], extra overrides {dotted path: factor of ehra-rig-v1's value})
FAMILY = {
    "default": ((1.0, 1.0, 1.0, 1.0, 1.0), 1.5e9, 0.005, 3e-3, {}),
    "light-stiff": ((0.3, 1.0, 0.5, 1.0, 0.0), 1.5e9, 0.0, 1e-3, {}),
    "heavy-soft": ((5.0, 1.5, 2.0, 0.6, 3.0), 1.0e9, 0.02, 8e-3, {}),
    "big-actuator": ((10.0, 3.0, 3.0, 2.0, 5.0), 0.7e9, 0.01, 5e-3, {}),
    "slow-airy": ((1.0, 1.0, 1.0, 1.0, 1.0), 1.2e9, 0.03, 10e-3, {}),
    "small-pump": ((2.0, 0.5, 1.0, 0.5, 1.0), 1.5e9, 0.005, 3e-3, {}),
    # holding pressure ~3/4 of the 21-MPa relief crack (157.5 N m on 1e-5 m^3/rad),
    # 5x the cross-vane leakage, a 10-ms drive
    "heavily-loaded": ((1.0, 1.0, 1.0, 1.0, 3.9375), 1.5e9, 0.005, 10e-3,
                       {"actuator.internal_leakage": 5.0}),
    # worn actuator and pump: 10x cross-vane leakage, pump efficiency 0.80 at the rating
    "high-leakage": ((1.0, 1.0, 1.0, 1.0, 1.0), 1.5e9, 0.005, 3e-3,
                     {"actuator.internal_leakage": 10.0, "pump.volumetric_efficiency": 0.80 / 0.92}),
    # a slow servo drive: 25-ms speed loop, a quarter of the acceleration limit
    "slow-drive": ((1.0, 1.0, 1.0, 1.0, 1.0), 1.5e9, 0.005, 25e-3, {"drive.accel_limit": 0.25}),
}

#: rigs kept aside (same format): never used to develop a rule or a range
HELD_OUT = {
    "mid-heavy-leaky": ((3.0, 1.2, 1.5, 0.8, 2.0), 1.2e9, 0.01, 6e-3, {"actuator.internal_leakage": 3.0}),
    "light-fast-small": ((0.5, 0.7, 0.7, 1.5, 0.5), 1.4e9, 0.002, 2e-3, {}),
    "airy-loaded-slow": ((2.0, 1.0, 1.5, 1.0, 2.5), 1.1e9, 0.025, 15e-3, {"drive.accel_limit": 0.5}),
}


def _entry(name: str):
    if name in FAMILY:
        return FAMILY[name]
    if name in HELD_OUT:
        return HELD_OUT[name]
    raise KeyError(f"unknown family rig {name!r}: expected one of {sorted(FAMILY) + sorted(HELD_OUT)}")


def family_overrides(name: str) -> dict:
    """The rig ``name`` of :data:`FAMILY` or :data:`HELD_OUT` as {dotted path: value}
    overrides of ehra-rig-v1."""
    (fj, fa, fv, fp, fl), beta, air, tau, extra = _entry(name)
    base = get_preset("ehra-rig-v1")

    def value(path):
        head, _, tail = path.partition(".")
        return float(getattr(getattr(base, head), tail))

    out = {}
    for path, f in (("actuator.inertia", fj), ("actuator.displacement", fa), ("actuator.volume_1", fv),
                    ("actuator.volume_2", fv), ("pump.displacement", fp), ("load.torque", fl)):
        out[path] = value(path) * f
    out["fluid.bulk_modulus_liquid"] = beta
    out["fluid.air_fraction"] = air
    out["drive.time_constant"] = tau
    for path, f in extra.items():
        out[path] = value(path) * f
    return out


def family_rig(name: str):
    """The rig ``name`` of :data:`FAMILY` or :data:`HELD_OUT`."""
    rig = get_preset("ehra-rig-v1")
    for path, v in family_overrides(name).items():
        rig = replace_path(rig, path, v)
    return rig
