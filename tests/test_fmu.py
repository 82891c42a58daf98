"""FMU plants: ehra's controllers against the test-fixture FMU (the design model in C).

The fixture is compiled with gcc at test time (tests/fixtures/fmu/build.py). The
co-simulation closed loop must equal ehra's native design-model run to 1e-6 rad over
10 s (both integrate with 10 RK4 substeps per 1 ms control period); broken maps and
broken FMUs must give errors that name each problem.
"""

from __future__ import annotations

import importlib.util
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fmpy", reason="FMPy is not installed (extra ehra[fmi])")

import ehra  # noqa: E402
from ehra.params import replace_path  # noqa: E402
from ehra.interop import FmuError, FmuMapError, inspect_fmu, load_map, simulate_fmu  # noqa: E402
from ehra.sim import simulate  # noqa: E402

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("fmu_fixture_build", HERE / "fixtures" / "fmu" / "build.py")
build = importlib.util.module_from_spec(_spec)
sys.modules["fmu_fixture_build"] = build
_spec.loader.exec_module(build)

# the fixture FMU's design model has beta = 0.8 GPa built in (fixtures/fmu/ehra_design.c)
RIG = replace_path(ehra.get_preset("ehra-rig-v1-design"), "fluid.bulk_modulus_design", 0.8e9)

MAP = {
    "fmu": {"interface": "co-simulation"},
    "inputs": {
        "pump_speed": {"name": "pump_speed"},
        "load_torque": {"name": "load_torque"},
        "leakage_factor": {"name": "leakage_factor"},
    },
    "outputs": {"theta": {"name": "theta"}, "omega": {"name": "omega"}, "p1": {"name": "p1"}, "p2": {"name": "p2"}},
}


def _with(base, **sections):
    out = {k: dict(v) for k, v in base.items()}
    for k, v in sections.items():
        out[k] = {**out.get(k, {}), **v}
    return out


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory):
    if build.compiler() is None:
        pytest.skip("gcc not found: the test-fixture FMU cannot be built")
    d = tmp_path_factory.mktemp("fmu")
    build.build_fmu(d / "design.fmu", ("cs", "me"))
    return d


@pytest.fixture(scope="session")
def design_fmu(fmu_dir):
    return fmu_dir / "design.fmu"


@pytest.fixture(scope="session")
def map_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("map") / "map.toml"
    p.write_text(
        """
[fmu]
interface = "co-simulation"

[inputs]
pump_speed = { name = "pump_speed" }
load_torque = { name = "load_torque" }
leakage_factor = { name = "leakage_factor" }

[outputs]
theta = { name = "theta" }
omega = { name = "omega" }
p1 = { name = "p1" }
p2 = { name = "p2" }
"""
    )
    return p


_NATIVE = {}


def native(controller, duration, disturbance=None):
    key = (controller, duration, disturbance)
    if key not in _NATIVE:
        _NATIVE[key] = simulate(RIG, controller, "sinusoidal", disturbance, plant="design", duration=duration)
    return _NATIVE[key]


def test_fixture_passes_fmpy_validation(design_fmu):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(design_fmu)) == []
    info = inspect_fmu(design_fmu, MAP)
    assert info.interface == "co-simulation"
    assert info.model_description.modelExchange is not None


@pytest.mark.parametrize("controller", ["pid", "ibsoc"])
def test_cosimulation_matches_native_design_run(design_fmu, map_file, controller):
    from ehra.controllers import list_controllers

    if controller not in list_controllers():
        pytest.skip(f"controller {controller!r} is not registered (ehra.controllers.backstepping missing)")
    res = simulate_fmu(design_fmu, map_file, controller, "sinusoidal", rig=RIG, duration=10.0)
    ref = native(controller, 10.0)
    assert set(res.signals) == set(ref.signals)
    assert res.signals["theta"].shape == ref.signals["theta"].shape == (10000,)
    # the loop really tracks (not a trivially equal pair of flat lines)
    assert np.ptp(ref.signals["theta"]) > 0.5  # (the rig-rule PID of 0.2 tracks slowly: 0.69 rad)
    np.testing.assert_allclose(res.signals["theta"], ref.signals["theta"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res.signals["u"], ref.signals["u"], rtol=0, atol=1e-6 * np.max(np.abs(ref.signals["u"])) + 1e-9)
    np.testing.assert_allclose(res.signals["p1"], ref.signals["p1"], rtol=1e-9, atol=1e-3)
    np.testing.assert_allclose(res.metrics["rmse_rad"], ref.metrics["rmse_rad"], rtol=1e-6)
    assert res.meta["plant"] == "fmu:ehra_design"
    assert res.meta["fmu"]["interface"] == "co-simulation"
    assert res.meta["timing"]["loop_us_per_step"] > 0


def test_cosim_substeps_disturbance_and_output_scale(design_fmu):
    """Two doStep calls per period, the paper's disturbance (load steps, noise with the
    seed) through the FMU's load-torque and leakage inputs, a scaled output."""
    dist = ehra.disturbances.Disturbance(
        step_times=(0.25,), step_values=(20.0,), sine_amplitude=5.0, sine_frequency=3.17, noise_std=1.0,
        leakage_start=1.0, leakage_end=2.0, leakage_ramp_time=0.5,
    )
    fmap = _with(MAP, fmu={"steps_per_control_period": 2}, outputs={"p1": {"name": "p1", "scale": 1e-5, "offset": 3.0}})
    res = simulate_fmu(design_fmu, fmap, "pid", "sinusoidal", dist, rig=RIG, duration=0.5, seed=7)
    ref = simulate(RIG, "pid", "sinusoidal", dist, plant="design", duration=0.5, seed=7)
    assert np.ptp(ref.signals["load_torque"]) > 20.0
    np.testing.assert_allclose(res.signals["load_torque"], ref.signals["load_torque"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.signals["theta"], ref.signals["theta"], rtol=0, atol=1e-9)
    # ehra p1 = 1e-5 * FMU p1 + 3
    np.testing.assert_allclose(res.signals["p1"], 1e-5 * ref.signals["p1"] + 3.0, rtol=1e-9)


def test_timing_compiles_once_outside_the_timed_loop(design_fmu, monkeypatch):
    """The step of a configuration never seen before is compiled exactly once, before the
    timed loop (a weakly typed carry used to compile a second time inside it)."""
    from ehra.interop import fmu_plant

    monkeypatch.setattr(fmu_plant, "_STEP_CACHE", {})
    res = simulate_fmu(design_fmu, MAP, "pid", "sinusoidal", rig=RIG, duration=0.05)
    (step,) = fmu_plant._STEP_CACHE.values()
    assert step._cache_size() == 1
    timing = res.meta["timing"]
    assert timing["compile_s"] > 0
    assert timing["loop_us_per_step"] >= timing["fmu_us_per_step"] > 0


def test_timeseries_csv_drives_the_fmu_in_plain_fmpy(design_fmu, tmp_path):
    """ehra's CSV (columns time, pump_speed, load_torque, ...) is FMPy's input format: the
    recorded commands replayed open loop through fmpy.simulate_fmu give the same angle."""
    import json

    import fmpy
    from fmpy.util import read_csv

    run = native("pid", 10.0)  # shared with the co-simulation test
    csv, units = run.to_csv(tmp_path / "timeseries.csv")
    assert json.loads(units.read_text())["pump_speed"] == "rad/s"
    signals = read_csv(csv)
    assert signals.dtype.names[:2] == ("time", "ref")
    out = fmpy.simulate_fmu(str(design_fmu), fmi_type="CoSimulation", stop_time=0.299, output_interval=1e-3,
                            input=signals, output=["theta"])
    np.testing.assert_allclose(out["theta"], run.signals["theta"][: len(out)], rtol=0, atol=1e-12)
    assert len(out) == 300 and np.ptp(out["theta"]) > 0.05


def test_model_exchange_with_cvode(design_fmu):
    fmap = _with(MAP, fmu={"interface": "model-exchange", "tolerance": 1e-9})
    res = simulate_fmu(design_fmu, fmap, "pid", "sinusoidal", rig=RIG, duration=0.5)
    ref = native("pid", 0.5)
    assert res.meta["fmu"]["interface"] == "model-exchange"
    # a different integrator (variable-step BDF) against RK4: close, not bit-equal
    err = np.max(np.abs(res.signals["theta"] - ref.signals["theta"]))
    assert err < 1e-5, err
    assert np.ptp(ref.signals["theta"]) > 0.2  # moves (the rig-rule PID: 0.26 rad in 0.5 s)


def test_start_values_are_applied(design_fmu):
    fmap = _with(MAP, start={"theta0": 0.2})
    res = simulate_fmu(design_fmu, fmap, "pid", "sinusoidal", rig=RIG, duration=0.1)
    assert res.signals["theta"][0] == pytest.approx(0.2, abs=1e-15)


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------


def test_broken_map_reports_every_problem(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(
        """
[fmu]
interface = "cosim"
stepsize = 1

[inputs]
pump = { name = "pump_speed" }

[outputs]
theta = { name = "theta", scale = 0 }
p1 = { name = "p1", units = "bar" }

[start]
theta0 = "zero"
"""
    )
    with pytest.raises(FmuMapError) as exc:
        load_map(p)
    msg = str(exc.value)
    for needle in (
        "fmu.interface = 'cosim'",
        "unknown key fmu.'stepsize'",
        "unknown key inputs.'pump' (did you mean 'pump_speed'?)",
        "inputs.pump_speed is missing",
        "outputs.theta.scale = 0",
        "unknown key outputs.p1.'units' (did you mean 'unit'?)",
        "start.theta0 = 'zero'",
    ):
        assert needle in msg, (needle, msg)
    assert "unknown key fmu.'stepsize' (did you mean" not in msg  # no close key: no guess
    assert len(exc.value.problems) == 7
    # one error class and format for maps and FMUs: a map error is an FmuError (and a ConfigError)
    assert isinstance(exc.value, ehra.ConfigError) and isinstance(exc.value, FmuError)
    assert msg.startswith(f"{p}: 7 problems:\n  - ")


def test_map_not_toml_and_missing(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[inputs\npump_speed = 1")
    with pytest.raises(FmuMapError, match="not valid TOML"):
        load_map(p)
    with pytest.raises(FmuMapError, match="does not exist"):
        load_map(tmp_path / "nope.toml")


def test_map_that_does_not_fit_the_fmu(design_fmu):
    fmap = _with(
        MAP,
        inputs={"pump_speed": {"name": "pumpspeed"}, "load_torque": {"name": "theta"}},
        outputs={"omega": {"name": "load_torque"}},
        start={"p1": 1.0, "no_such": 2.0},
    )
    with pytest.raises(FmuError) as exc:
        simulate_fmu(design_fmu, fmap, "pid", rig=RIG, duration=0.1)
    msg = str(exc.value)
    assert "inputs.pump_speed: FMU variable 'pumpspeed' not found (close matches: pump_speed" in msg
    assert "inputs.load_torque: FMU variable 'theta' has causality 'output': expected 'input'" in msg
    assert "outputs.omega: FMU variable 'load_torque' has causality 'input': expected 'output'" in msg
    assert "start.p1: FMU variable 'p1' (causality 'output'" in msg
    assert "start.no_such: FMU variable 'no_such' not found" in msg
    # the declared units say the same: an angle [rad] is no torque, a torque [N.m] no speed
    assert "inputs.load_torque: FMU variable 'theta' is in 'rad', which does not convert to ehra's 'N.m'" in msg
    assert "outputs.omega: FMU variable 'load_torque' is in 'N.m', which does not convert to ehra's 'rad/s'" in msg
    assert len(exc.value.problems) == 7


def test_corrupt_fmus(design_fmu, tmp_path):
    # truncated archive
    data = design_fmu.read_bytes()
    trunc = tmp_path / "trunc.fmu"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(FmuError, match="not an FMU|corrupt"):
        inspect_fmu(trunc, MAP)
    # not a zip at all
    junk = tmp_path / "junk.fmu"
    junk.write_text("hello")
    with pytest.raises(FmuError, match="not a ZIP archive"):
        inspect_fmu(junk, MAP)
    # no modelDescription.xml
    nomd = tmp_path / "nomd.fmu"
    with zipfile.ZipFile(nomd, "w") as zf:
        zf.writestr("binaries/linux64/x.so", b"")
    with pytest.raises(FmuError, match="no modelDescription.xml"):
        inspect_fmu(nomd, MAP)
    # model description that breaks the FMI schema
    bad = tmp_path / "badxml.fmu"
    with zipfile.ZipFile(design_fmu) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            body = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                body = body.replace(b'causality="output" variability="continuous" initial="calculated" description="actuator angle"',
                                    b'causality="outlet" variability="continuous" initial="calculated" description="actuator angle"')
            dst.writestr(item, body)
    with pytest.raises(FmuError) as exc:
        inspect_fmu(bad, MAP)
    assert "modelDescription.xml" in str(exc.value) and "outlet" in str(exc.value)


def _edit_xml(src_fmu, dst, *replacements):
    """A copy of ``src_fmu`` with byte replacements in its modelDescription.xml."""
    with zipfile.ZipFile(src_fmu) as src, zipfile.ZipFile(dst, "w") as out:
        for item in src.infolist():
            body = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                for a, b in replacements:
                    assert a in body, a
                    body = body.replace(a, b)
            out.writestr(item, body)
    return dst


def test_fmu_validation_strict_by_default_or_warn(design_fmu, tmp_path):
    # p2 left out of <ModelStructure><Outputs>: FMPy's validation objects, the FMU still runs
    fmu = _edit_xml(design_fmu, tmp_path / "finding.fmu", (b'<Unknown index="7" dependencies=""/>', b""))
    with pytest.raises(FmuError, match="--fmu-validation warn") as exc:
        inspect_fmu(fmu, MAP)
    assert any("modelDescription.xml" in p for p in exc.value.problems)
    # the hint is said once, on its own line, and is not counted as a problem
    assert all("--fmu-validation" not in p for p in exc.value.problems)
    assert str(exc.value).endswith("\n" + exc.value.hint) and "--fmu-validation warn" in exc.value.hint
    with pytest.warns(UserWarning, match="FMPy's validation found"):
        info = inspect_fmu(fmu, MAP, validation="warn")
    assert info.interface == "co-simulation"
    with pytest.raises(ehra.ConfigError, match="validation = 'lenient'"):
        inspect_fmu(fmu, MAP, validation="lenient")


_DEG = (b'<Unit name="s">', b'<Unit name="deg"><BaseUnit rad="1" factor="0.017453292519943295"/></Unit>\n    <Unit name="s">')


def test_declared_units_are_converted_or_rejected(design_fmu, tmp_path):
    from ehra.interop.fmu_map import KNOWN_UNITS

    # theta declared in deg (with a unit definition), omega in rpm (no definition: built-in table)
    fmu = _edit_xml(design_fmu, tmp_path / "deg.fmu", _DEG,
                    (b'description="actuator angle"><Real unit="rad"/>', b'description="actuator angle"><Real unit="deg"/>'),
                    (b'description="actuator speed"><Real unit="rad/s"/>', b'description="actuator speed"><Real unit="rpm"/>'))
    with pytest.warns(UserWarning, match='The unit "rpm" of variable "omega"'):  # FMPy: rpm is not defined
        info = inspect_fmu(fmu, MAP, validation="warn")
    assert info.fmu_map.outputs["theta"].scale == 0.017453292519943295
    assert info.fmu_map.outputs["omega"].scale == KNOWN_UNITS["rpm"][1] == pytest.approx(2 * np.pi / 60, rel=1e-15)
    assert info.fmu_map.outputs["p1"].scale == 1.0  # declared Pa: ehra's unit
    # a conversion stated in the map wins
    fmap = _with(MAP, outputs={"theta": {"name": "theta", "scale": 2.0}, "omega": {"name": "omega", "scale": 3.0}})
    with pytest.warns(UserWarning, match="rpm"):
        assert inspect_fmu(fmu, fmap, validation="warn").fmu_map.outputs["theta"].scale == 2.0
    # a unit that is not an angle is an error unless the map states the conversion
    h = _edit_xml(design_fmu, tmp_path / "h.fmu", (b'<Unit name="s">', b'<Unit name="m"><BaseUnit m="1"/></Unit><Unit name="s">'),
                  (b'description="actuator angle"><Real unit="rad"/>', b'description="actuator angle"><Real unit="m"/>'))
    with pytest.raises(FmuError) as exc:
        inspect_fmu(h, MAP)
    assert "outputs.theta: FMU variable 'theta' is in 'm', which does not convert to ehra's 'rad'" in str(exc.value)
    assert inspect_fmu(h, _with(MAP, outputs={"theta": {"name": "theta", "scale": 1.0}})).fmu_map.outputs["theta"].unit is None
    # the map's own statement of the unit is checked against the FMU's
    with pytest.raises(FmuError, match="the map says FMU variable 'p1' is in 'bar', the FMU declares 'Pa'"):
        inspect_fmu(design_fmu, _with(MAP, outputs={"p1": {"name": "p1", "unit": "bar", "scale": 1e5}}))


def test_map_error_lists_the_fmus_variables_without_close_match(design_fmu):
    fmap = _with(MAP, outputs={"theta": {"name": "h"}})
    with pytest.raises(FmuError) as exc:
        inspect_fmu(design_fmu, fmap)
    assert "outputs.theta: FMU variable 'h' not found (the FMU's output variables: theta, omega, p1, p2)" in str(exc.value)


def test_fmu_for_another_platform(fmu_dir):
    other = build.build_fmu(fmu_dir / "win.fmu", ("cs",), platform_dir="win64")
    with pytest.raises(FmuError, match=r"no binary for this platform \(linux64\): it has binaries for win64"):
        inspect_fmu(other, MAP)


def test_missing_interface(fmu_dir):
    cs_only = build.build_fmu(fmu_dir / "cs_only.fmu", ("cs",))
    with pytest.raises(FmuError, match="fmu.interface = 'model-exchange' but the FMU provides \\['co-simulation'\\]"):
        inspect_fmu(cs_only, _with(MAP, fmu={"interface": "model-exchange"}))


@pytest.fixture
def free_counter(monkeypatch):
    """Count fmi2FreeInstance calls made through FMPy."""
    import fmpy.fmi2

    calls = []
    orig = fmpy.fmi2._FMU2.freeInstance

    def counting(self):
        calls.append(self)
        return orig(self)

    monkeypatch.setattr(fmpy.fmi2._FMU2, "freeInstance", counting)
    return calls


def test_failed_dostep_names_the_time_and_frees(design_fmu, free_counter):
    fmap = _with(MAP, start={"fail_time": 0.0125})
    with pytest.raises(FmuError, match=r"fmi2DoStep failed at t = 0\.013 s \(step size 0\.001 s\)"):
        simulate_fmu(design_fmu, fmap, "pid", rig=RIG, duration=0.1)
    assert len(free_counter) == 1


def test_nonfinite_output_names_signal_and_time(design_fmu, free_counter):
    fmap = _with(MAP, start={"nan_time": 0.02})
    with pytest.raises(FmuError, match=r"non-finite output theta = nan \(FMU variable 'theta'\) at t = 0\.02 s"):
        simulate_fmu(design_fmu, fmap, "pid", rig=RIG, duration=0.1)
    assert len(free_counter) == 1


def test_keyboard_interrupt_frees_the_instance(design_fmu, free_counter, monkeypatch):
    from ehra.interop import fmu_plant

    orig = fmu_plant._Plant.advance
    n = {"k": 0}

    def interrupted(self, t):
        n["k"] += 1
        if n["k"] == 5:
            raise KeyboardInterrupt
        return orig(self, t)

    monkeypatch.setattr(fmu_plant._Plant, "advance", interrupted)
    for interface in ("co-simulation", "model-exchange"):
        n["k"] = 0
        with pytest.raises(KeyboardInterrupt):
            simulate_fmu(design_fmu, _with(MAP, fmu={"interface": interface}), "pid", rig=RIG, duration=0.1)
    assert len(free_counter) == 2


# ---------------------------------------------------------------------------
# FMU export (pythonfmu) round trip
# ---------------------------------------------------------------------------

HIFI_MAP = _with(
    {k: v for k, v in MAP.items() if k != "fmu"},
    outputs={"motor_speed": {"name": "motor_speed"}},
)


@pytest.fixture(scope="session")
def exported_fmu(tmp_path_factory):
    """ehra-rig-v1 exported by ``ehra export-fmu`` (once per session)."""
    pytest.importorskip("pythonfmu", reason="pythonfmu is not installed (needed only by ehra export-fmu)")
    from ehra.cli import main

    out = tmp_path_factory.mktemp("export") / "rig.fmu"
    assert main(["export-fmu", "--preset", "ehra-rig-v1", "--out", str(out)]) == 0
    return out


def test_export_fmu_round_trip_against_native_hifi(exported_fmu):
    from fmpy.validation import validate_fmu

    out = exported_fmu
    assert validate_fmu(str(out)) == []
    # the paper's disturbance and noisy sensors, same seed: the FMU is ehra's own plant
    res = simulate_fmu(out, HIFI_MAP, "pid", "sinusoidal", "paper", rig="ehra-rig-v1", duration=0.3, seed=3)
    ref = simulate("ehra-rig-v1", "pid", "sinusoidal", "paper", plant="hifi", duration=0.3, seed=3)
    assert res.meta["fmu"]["generation_tool"].startswith("PythonFMU")
    assert np.ptp(ref.signals["theta"]) > 0.05  # moves (the rig-rule PID: 0.073 rad in 0.3 s)
    np.testing.assert_allclose(res.signals["theta"], ref.signals["theta"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.signals["p1"], ref.signals["p1"], rtol=1e-9)
    np.testing.assert_allclose(res.signals["motor_speed"], ref.signals["motor_speed"], rtol=0, atol=1e-9)


def test_exported_model_description_states_units_experiment_and_structure(exported_fmu):
    from fmpy.model_description import read_model_description

    md = read_model_description(str(exported_fmu))
    assert md.modelName == md.coSimulation.modelIdentifier == "ehra_rig_v1_hifi"
    assert md.coSimulation.needsExecutionTool is True  # a Python 3 with ehra and JAX
    assert (md.defaultExperiment.startTime, md.defaultExperiment.stepSize) == ("0.0", "0.001")
    units = {v.name: v.unit for v in md.modelVariables}
    assert units == {"pump_speed": "rad/s", "load_torque": "N.m", "leakage_factor": "1", "theta": "rad",
                     "omega": "rad/s", "p1": "Pa", "p2": "Pa", "motor_speed": "rad/s", "theta0": "rad",
                     "load_torque0": "N.m"}
    defs = {u.name: u.baseUnit for u in md.unitDefinitions}
    assert (defs["N.m"].kg, defs["N.m"].m, defs["N.m"].s) == (1, 2, -2) and defs["rad/s"].rad == 1
    index = {v.name: i for i, v in enumerate(md.modelVariables)}
    outs = {u.variable.name: u.dependencies for u in md.outputs}
    assert outs == {n: [] for n in ("theta", "omega", "p1", "p2", "motor_speed")}
    init = {u.variable.name: sorted(index[d.name] for d in u.dependencies) for u in md.initialUnknowns}
    assert init["p1"] == sorted([index["load_torque0"], index["theta0"]]) and init["omega"] == []
    assert all(v.initial == "calculated" and v.start is None for v in md.modelVariables if v.causality == "output")
    # ehra's map reads these units: scale 1 everywhere
    info = inspect_fmu(exported_fmu, HIFI_MAP)
    assert all(v.scale == 1.0 for v in [*info.fmu_map.inputs.values(), *info.fmu_map.outputs.values()])


def test_exported_fmu_starts_at_the_rigs_equilibrium_for_its_start_values(exported_fmu):
    """The outputs at t = 0 are ehra's hifi equilibrium for the load_torque0 and theta0
    given (the load input at t = 0 does not move the start state)."""
    import fmpy
    import jax.numpy as jnp

    from ehra.plant import PlantInput, get_plant

    out = fmpy.simulate_fmu(str(exported_fmu), stop_time=0.001, output_interval=0.001,
                            start_values={"load_torque0": 15.0, "load_torque": 30.0, "theta0": 0.4},
                            output=["theta", "p1", "p2"])
    rig = ehra.get_preset("ehra-rig-v1")
    hifi = get_plant("hifi")
    y = hifi.outputs(hifi.initial_state(rig, 0.4, 15.0), PlantInput(0.0, 15.0, 1.0), rig)
    assert out["theta"][0] == pytest.approx(0.4, abs=1e-15)
    assert out["p1"][0] == pytest.approx(float(y["p1"]), rel=1e-12)
    assert out["p2"][0] == pytest.approx(float(y["p2"]), rel=1e-12)
    assert out["p1"][0] - out["p2"][0] == pytest.approx(15.0 / float(rig.actuator.displacement), rel=1e-9)


def test_timeseries_csv_of_a_noisy_run_replays_through_the_exported_fmu_in_plain_fmpy(exported_fmu, tmp_path):
    """ehra run's timeseries.csv (the paper's noisy load: row 0 holds 40 N m + noise) as
    plain FMPy input to the exported FMU, theta0 from row 0: the native angle to 1e-6 rad."""
    import fmpy
    from fmpy.util import read_csv

    from ehra.cli import main

    out = tmp_path / "run"
    assert main(["run", "--out", str(out), "--no-plots", "--duration", "0.3", "--seed", "3",
                 "--set", "disturbance=paper"]) in (0, 8)  # the default PID: poor_tracking (exit 8) writes too
    signals = read_csv(out / "timeseries.csv")
    assert abs(signals["load_torque"][0] - 40.0) > 0.1  # the noisy first sample the issue tripped on
    res = fmpy.simulate_fmu(str(exported_fmu), stop_time=0.299, output_interval=1e-3, input=signals,
                            start_values={"theta0": float(signals["theta"][0])}, output=["theta"])
    assert len(res) == 300 and np.ptp(res["theta"]) > 0.05
    np.testing.assert_allclose(res["theta"], signals["theta"][:300], rtol=0, atol=1e-6)


def _libpython():
    import sysconfig

    if not sysconfig.get_config_var("Py_ENABLE_SHARED"):
        return None
    lib = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("INSTSONAME")
    return lib if lib.is_file() else None


def test_exported_fmu_in_a_minimal_c_host_runs_and_exits_cleanly(exported_fmu, tmp_path):
    """A C importer (tests/fixtures/fmu/host.c, built with gcc) loads the exported FMU with
    the documented requirements (libpython preloaded, PYTHONPATH with ehra), steps it and
    exits with status 0 (pythonfmu's interpreter used to segfault at unload)."""
    import os
    import site
    import subprocess
    import sysconfig

    if build.compiler() is None:
        pytest.skip("gcc not found: the C host cannot be built")
    lib = _libpython()
    if lib is None:
        pytest.skip("this Python has no shared libpython: a C host cannot run a pythonfmu FMU")
    host = tmp_path / "host"
    subprocess.run([build.compiler(), "-Wall", "-Wextra", "-Werror", "-I", str(build.fmi2_headers()),
                    str(HERE / "fixtures" / "fmu" / "host.c"), "-o", str(host), "-ldl"], check=True)
    unz = tmp_path / "fmu"
    with zipfile.ZipFile(exported_fmu) as zf:
        zf.extractall(unz)
        guid = __import__("re").search(r'guid="([^"]+)"', zf.read("modelDescription.xml").decode()).group(1)
    src = Path(ehra.__file__).resolve().parent.parent
    env = dict(os.environ, LD_PRELOAD=str(lib),
               PYTHONPATH=os.pathsep.join([str(src), *site.getsitepackages(), sysconfig.get_path("purelib")]))
    so = unz / "binaries" / "linux64" / "ehra_rig_v1_hifi.so"
    proc = subprocess.run([str(host), str(so), guid, (unz / "resources").as_uri(), "20", "20"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    first, last = (np.array(line.split(), float) for line in proc.stdout.split("\n")[:2])
    # ehra's own hifi plant: 20 control periods of 30 rad/s against a 20 N m load, from
    # the start state holding load_torque0 (the rig's nominal load; the host sets inputs only)
    rig = ehra.get_preset("ehra-rig-v1")
    from ehra.plant import PlantInput, get_plant
    from ehra.sim.integrators import integrate

    hifi = get_plant("hifi")
    x = hifi.initial_state(rig, 0.0, float(rig.load.torque))
    inp = PlantInput(30.0, 20.0, 1.0)
    assert first[2] == pytest.approx(float(hifi.outputs(x, inp, rig)["p1"]), rel=1e-12)
    for k in range(20):
        x = integrate(hifi.rhs, k * 1e-3, x, inp, rig, 1e-3, rig.control.substeps, rig.control.method)
    y = hifi.outputs(x, inp, rig)
    assert last[0] == 20 and abs(last[1]) > 1e-7
    np.testing.assert_allclose(last[1:], [float(y[k]) for k in ("theta", "p1", "p2", "motor_speed")], rtol=1e-9, atol=1e-12)


def test_export_fmu_errors(tmp_path, capsys):
    from ehra.cli import main

    assert main(["export-fmu", "--preset", "no-such-rig", "--out", str(tmp_path / "x.fmu")]) == 2
    assert "unknown preset 'no-such-rig'" in capsys.readouterr().err
    assert main(["export-fmu", "--out", str(tmp_path / "x.zip")]) == 2
    assert "expected a file name ending in .fmu" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# docs/interop.md: every python block runs as written (one session, in order)
# ---------------------------------------------------------------------------


# expected: the docs' `ehra run --plant-fmu` example runs the paper disturbance against the
# fixture FMU, which has no leakage input, and ehra says so (tests/test_faults.py checks it)
@pytest.mark.filterwarnings("ignore:FMU .*the map has no input for the disturbance:UserWarning")
def test_docs_examples_run(tmp_path, monkeypatch, capsys):
    import re

    if build.compiler() is None:
        pytest.skip("gcc not found: the docs' FMU example needs the fixture FMU")
    have_pythonfmu = importlib.util.find_spec("pythonfmu") is not None
    text = (HERE.parent / "docs" / "interop.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 6
    (tmp_path / "tests").symlink_to(HERE)  # the docs run from the repository root
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))
    namespace: dict = {"__name__": "__docs__"}
    skipped = []
    for i, code in enumerate(blocks):
        if "export_fmu" in code and not have_pythonfmu:
            skipped.append(i)  # section 3 needs pythonfmu; the other sections still run
            continue
        exec(compile(code, f"docs/interop.md[python block {i}]", "exec"), namespace)
    out = capsys.readouterr().out
    # the documented error output is what the code prints
    shown = re.search(r"prints\n\n```text\n(.*?)```", text, flags=re.S).group(1)
    assert shown.strip() in out
    assert (tmp_path / "out" / "fmu-run" / "metrics.json").is_file()
    if skipped:
        pytest.skip(f"docs python blocks {skipped} not run: pythonfmu is not installed (the others passed)")


def test_scenario_drives_the_fmu_as_the_arguments_do(design_fmu, map_file):
    """simulate_fmu takes a Scenario (the run description of every entry point)."""
    from ehra.scenario import Scenario

    sc = Scenario(rig=RIG, reference="chirp", disturbance="paper", gains=None, controller="pid", duration=0.5, seed=3)
    a = simulate_fmu(design_fmu, map_file, sc)
    b = simulate_fmu(design_fmu, map_file, "pid", "chirp", "paper", rig=RIG, duration=0.5, seed=3)
    assert a.meta["seed"] == b.meta["seed"] == 3 and a.meta["duration"] == 0.5
    for name in ("theta", "u", "load_torque", "meas_p1"):
        np.testing.assert_array_equal(a.signals[name], b.signals[name])


def test_exported_fmu_gets_sets_and_serialises_its_state(exported_fmu):
    """canGetAndSetFMUstate / canSerializeFMUstate: a co-simulation master's rollback.
    Steps after restoring a saved state repeat the steps after saving it, bit for bit."""
    import fmpy
    from fmpy.fmi2 import FMU2Slave
    from fmpy.model_description import read_model_description

    md = read_model_description(str(exported_fmu))
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unz = fmpy.extract(str(exported_fmu))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unz, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="rollback")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    out = [vr[n] for n in ("theta", "omega", "p1", "p2", "motor_speed")]

    def steps(t0, speeds):
        rows = []
        for k, w in enumerate(speeds):
            fmu.setReal([vr["pump_speed"]], [w])
            fmu.doStep(t0 + k * 1e-3, 1e-3)
            rows.append(fmu.getReal(out))
        return np.array(rows)

    steps(0.0, [40.0] * 20)
    saved = fmu.getFMUstate()
    blob = fmu.serializeFMUstate(saved)
    first = steps(0.02, [-30.0] * 10 + [60.0] * 10)
    assert np.ptp(first[:, 0]) > 1e-4  # it moved
    fmu.setFMUstate(saved)
    again = steps(0.02, [-30.0] * 10 + [60.0] * 10)
    np.testing.assert_array_equal(again, first)
    restored = fmu.deSerializeFMUstate(blob)
    fmu.setFMUstate(restored)
    np.testing.assert_array_equal(steps(0.02, [-30.0] * 10 + [60.0] * 10), first)
    fmu.freeFMUstate(saved)
    fmu.freeFMUstate(restored)
    fmu.terminate()
    fmu.freeInstance()


def test_export_fmu_replaces_its_output_atomically(tmp_path, monkeypatch):
    """A copy that fails half-way (disk full) leaves the earlier FMU as it was and no
    partial file beside it (docs/security.md: nothing lost on failure)."""
    pytest.importorskip("pythonfmu")
    import pythonfmu

    from ehra._atomic import OutputError
    from ehra.interop import fmu_export

    def fake_build(script, dest, **kwargs):
        Path(dest).write_bytes(b"new archive " * 1000)
        return dest

    def full_disk(src, dst, *args):
        dst.write(src.read(100))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pythonfmu.FmuBuilder, "build_FMU", staticmethod(fake_build))
    monkeypatch.setattr(fmu_export, "_rewrite_model_description", lambda fmu: None)
    out = tmp_path / "rig.fmu"
    out.write_bytes(b"earlier FMU")
    monkeypatch.setattr(fmu_export.shutil, "copyfileobj", full_disk)
    with pytest.raises(OutputError, match="no space left"):
        fmu_export.export_fmu("ehra-rig-v1", out)
    assert out.read_bytes() == b"earlier FMU"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.fmu"]
    monkeypatch.undo()
    monkeypatch.setattr(pythonfmu.FmuBuilder, "build_FMU", staticmethod(fake_build))
    monkeypatch.setattr(fmu_export, "_rewrite_model_description", lambda fmu: None)
    assert fmu_export.export_fmu("ehra-rig-v1", out) == out
    assert out.read_bytes() == b"new archive " * 1000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.fmu"]
