"""A family of test rigs around ehra-rig-v1 (not shipped as presets).

Spans inertia 0.3-10x, actuator displacement 0.5-3x, chamber volumes 0.5-3x, pump
displacement 0.5-2x, liquid bulk modulus 0.7-1.5 GPa with 0-3 % air, drive lag 1-10 ms and
load 0-5x (factors of ehra-rig-v1's values), in corner and mixed combinations that stay
valid: chambers larger than the swept volume, the reference speed within the pump's, the
load within the relief setting. Every rig has the same static structure, so one batch
runs them all.
"""

from ehra.params import replace_path
from ehra.presets import get_preset

#: name -> (inertia, D_a, V01 = V02, D_p, load) factors, liquid modulus [Pa], air [-], drive lag [s]
FAMILY = {
    "default": ((1.0, 1.0, 1.0, 1.0, 1.0), 1.5e9, 0.005, 3e-3),
    "light-stiff": ((0.3, 1.0, 0.5, 1.0, 0.0), 1.5e9, 0.0, 1e-3),
    "heavy-soft": ((5.0, 1.5, 2.0, 0.6, 3.0), 1.0e9, 0.02, 8e-3),
    "big-actuator": ((10.0, 3.0, 3.0, 2.0, 5.0), 0.7e9, 0.01, 5e-3),
    "slow-airy": ((1.0, 1.0, 1.0, 1.0, 1.0), 1.2e9, 0.03, 10e-3),
    "small-pump": ((2.0, 0.5, 1.0, 0.5, 1.0), 1.5e9, 0.005, 3e-3),
}


def family_rig(name: str):
    """The rig ``name`` of :data:`FAMILY`."""
    (fj, fa, fv, fp, fl), beta, air, tau = FAMILY[name]
    rig = base = get_preset("ehra-rig-v1")
    for path, f in (("actuator.inertia", fj), ("actuator.displacement", fa), ("actuator.volume_1", fv),
                    ("actuator.volume_2", fv), ("pump.displacement", fp), ("load.torque", fl)):
        head, _, tail = path.partition(".")
        rig = replace_path(rig, path, float(getattr(getattr(base, head), tail)) * f)
    rig = replace_path(rig, "fluid.bulk_modulus_liquid", beta)
    rig = replace_path(rig, "fluid.air_fraction", air)
    return replace_path(rig, "drive.time_constant", tau)
