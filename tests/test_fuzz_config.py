"""Property-based fuzzing of run configurations: every table, TOML text or override is
either a clear error (:class:`ehra.errors.EhraError`, which the CLI prints as
``ehra <command>: error: ...``) or a valid run, never a traceback.

The resolution layer is fuzzed broadly (no simulation); the run layer with random float
fields of the rig, disturbance and reference, on 0.02-s runs sharing one compiled program,
and with every rig parameter scaled by up to 1e4 either way: each run the verdict calls
``ok`` is checked on its signals (finite, within the pressure limit, not pinned, tracking).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehra.config import TOP_KEYS, apply_override, load_toml, parse_override
from ehra.scenario import parse_scenario
from ehra.errors import EhraError
from ehra.params import Rig

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)

scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids,
                                                                                         max_size=3), max_leaves=12)


def _rig_tables():
    comps = {f.name: [g.name for g in dataclasses.fields(f.default_factory())]
             for f in dataclasses.fields(Rig) if f.default_factory is not dataclasses.MISSING}
    comp = st.sampled_from(sorted(comps))
    return comp.flatmap(lambda c: st.dictionaries(st.sampled_from(comps[c] + ["nosuch"]), values, max_size=3)
                        .map(lambda d, c=c: {c: d}))


reference_tables = st.fixed_dictionaries(
    {"kind": st.sampled_from(["Sine", "Chirp", "MultiStep", "Sawtooth", "csv", "sine", 3])},
    optional={
        "amplitude": values, "frequency": values, "levels": values, "slot_time": values, "period_s": values,
        "rise_time": values, "f0": values, "f1": values, "path": values, "extend": values,
    },
)
disturbance_tables = st.fixed_dictionaries(
    {},
    optional={
        "base": st.sampled_from(["paper", "none", "other"]) | values, "step_times": values, "step_values": values,
        "noise_std": values, "sine_amplitude": values, "leakage_end": values,
    },
)
tables = st.fixed_dictionaries(
    {},
    optional={
        "preset": st.sampled_from(["ehra-rig-v1", "nosuch"]) | values,
        "plant": st.sampled_from(["hifi", "design", "fmu"]) | values,
        "controller": st.sampled_from(["pid", "fpid", "nosuch"]) | values,
        "case": st.sampled_from(["sinusoidal", "chirp", "x"]) | values,
        "duration": values, "seed": values, "store_every": values, "delay_steps": values,
        "allow_infeasible": values, "disturbance": disturbance_tables | values, "rig": _rig_tables() | values,
        "gains": st.dictionaries(st.sampled_from(["kp", "ki", "kd", "x"]), values, max_size=2) | values,
        "reference": reference_tables | values, "fmu": values,
        "colour": values,
    },
)


@FAST
@given(tables)
def test_parse_scenario_gives_a_scenario_or_a_clear_error(table):
    try:
        sc, cfg = parse_scenario(table)
    except EhraError as exc:
        assert str(exc)
        assert len(str(exc)) < 2000, "a huge value is not echoed whole"
        return
    assert set(cfg) <= set(TOP_KEYS)
    assert math.isfinite(sc.duration) and sc.duration > 0
    assert 0 <= sc.seed < 2**63


@FAST
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_any_config_file_is_a_dict_or_a_clear_error(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("fuzz") / "c.toml"
    p.write_bytes(data)
    try:
        got = load_toml(p)
    except EhraError as exc:
        assert str(p) in str(exc)
        return
    assert isinstance(got, dict)


@FAST
@given(st.text(max_size=40))
def test_any_override_is_applied_or_a_clear_error(text):
    try:
        path, value = parse_override(text)
        table = apply_override({}, path, value)
        parse_scenario(table)
    except EhraError:
        return


FLOAT_FIELDS = [
    ("rig", "actuator", "inertia"), ("rig", "actuator", "volume_1"), ("rig", "friction", "coulomb"),
    ("rig", "pump", "volumetric_efficiency"), ("rig", "load", "torque"), ("rig", "drive", "speed_limit"),
    ("disturbance", None, "sine_amplitude"), ("disturbance", None, "leakage_end"),
    ("reference", None, "amplitude"), ("reference", None, "frequency"),
]
numbers = st.one_of(
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
    st.sampled_from([0.0, -1.0, 1e-12, 1e300, -1e300, float("inf"), float("nan")]),
)


@pytest.mark.filterwarnings("ignore::UserWarning")
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(st.dictionaries(st.sampled_from(FLOAT_FIELDS), numbers, min_size=1, max_size=4))
def test_random_float_fields_give_a_valid_run_or_a_clear_error(changes):
    table = {"duration": 0.02, "disturbance": {"base": "none"}, "reference": {"kind": "Sine", "amplitude": 0.3,
                                                                               "frequency": 0.5}}
    for (head, comp, name), v in changes.items():
        node = table.setdefault(head, {})
        if comp is not None:
            node = node.setdefault(comp, {})
        node[name] = v
    ran = _resolve_and_run(table)
    if ran is None:
        return
    rc, res = ran
    assert isinstance(res.message, str) and res.message
    assert res.signals["t"].shape == (20,)
    if res.success:  # `ok` means what it says, checked on the signals, not on the verdict's own figures
        _assert_ok_holds(rc.rig, res.signals)


def _resolve_and_run(table):
    """``(Scenario, Result)`` of the run ``table`` describes, or None when it is a
    clear error (:class:`EhraError`)."""
    from ehra.sim import simulate

    try:
        sc, _ = parse_scenario(table)
        return sc, simulate(sc.replace(allow_infeasible=True))
    except EhraError:
        return None


def _assert_ok_holds(rig, sig):
    """What an ``ok`` run must show in its stored signals (docs/conventions.md, verdict):
    finite, every true chamber pressure within the one limit, the command not pinned at the
    drive limit, the RMS error within 0.3 of the reference's RMS motion from the start angle
    (or of 1 % of the stroke)."""
    from ehra.metrics import pressure_limit

    for name in ("theta", "omega", "p1", "p2", "u"):
        assert np.all(np.isfinite(sig[name])), name
    limit = pressure_limit(rig)
    assert max(np.max(np.abs(sig["p1"])), np.max(np.abs(sig["p2"]))) <= limit * (1 + 1e-9)
    assert np.mean(np.abs(sig["u"]) >= rig.drive.speed_limit * (1 - 1e-9)) < 1.0
    e_rms = np.sqrt(np.mean((sig["ref"] - sig["theta"]) ** 2))
    motion = np.sqrt(np.mean((sig["ref"] - sig["theta"][0]) ** 2))
    stroke = rig.actuator.theta_max - rig.actuator.theta_min
    assert e_rms <= 0.3 * max(motion, 0.01 * stroke) * (1 + 1e-6), (e_rms, motion)


@pytest.mark.parametrize("text", ["a=" + "[" * 3000 + "]" * 3000, "seed=" + "9" * 40, "x.y.z=1", "=1", "rig=3"])
def test_hostile_overrides(text):
    with pytest.raises(EhraError):
        path, value = parse_override(text)
        parse_scenario(apply_override({}, path, value))


def _float_fields():
    """(component, field) of every float parameter of the default rig."""
    rig = Rig()
    out = []
    for comp in dataclasses.fields(Rig):
        sub = getattr(rig, comp.name)
        if not dataclasses.is_dataclass(sub):
            continue
        out += [(comp.name, f.name) for f in dataclasses.fields(sub)
                if isinstance(getattr(sub, f.name), float) and not isinstance(getattr(sub, f.name), bool)]
    return sorted(out)


RIG_FLOATS = _float_fields()


@pytest.mark.filterwarnings("ignore::UserWarning")
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(st.sampled_from(["pidff", "ibsc", "ibsoc", "fsmc", "fpid"]),  # each tracks this sine (ok) on the shipped rig
       st.dictionaries(st.sampled_from(RIG_FLOATS), st.tuples(st.integers(-4, 4), st.sampled_from([1.0, -1.0])),
                       min_size=1, max_size=3))
def test_nonsense_physics_is_refused_or_not_called_ok(controller, changes):
    """Rig values scaled by 1e-4 .. 1e4 (and sign-flipped): each is refused by its bound
    (a clear error), or the run's verdict is not ``ok``, or the signals show what ``ok``
    claims (finite, within pressure, not pinned, tracking)."""
    rig = Rig()
    table = {"controller": controller, "duration": 0.2, "disturbance": {"base": "none"},
             "reference": {"kind": "Sine", "amplitude": 0.3, "frequency": 0.5}, "rig": {}}
    for (comp, name), (decade, sign) in changes.items():
        table["rig"].setdefault(comp, {})[name] = sign * getattr(getattr(rig, comp), name) * 10.0 ** decade
    ran = _resolve_and_run(table)
    if ran is None:
        return
    rc, res = ran
    if res.success:
        _assert_ok_holds(rc.rig, res.signals)
