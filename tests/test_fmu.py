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
p1 = { name = "p1", unit = "bar" }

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
        "unknown key inputs.'pump'",
        "inputs.pump_speed is missing",
        "outputs.theta.scale = 0",
        "unknown key outputs.p1.'unit'",
        "start.theta0 = 'zero'",
    ):
        assert needle in msg, (needle, msg)
    assert len(exc.value.problems) == 7
    assert isinstance(exc.value, ehra.ConfigError)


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
    assert len(exc.value.problems) == 5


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


def test_export_fmu_round_trip_against_native_hifi(tmp_path, capsys):
    pytest.importorskip("pythonfmu", reason="pythonfmu is not installed (needed only by ehra export-fmu)")
    from fmpy.validation import validate_fmu

    from ehra.cli import main

    out = tmp_path / "rig.fmu"
    assert main(["export-fmu", "--preset", "ehra-rig-v1", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert validate_fmu(str(out)) == []
    # the paper's disturbance and noisy sensors, same seed: the FMU is ehra's own plant
    res = simulate_fmu(out, HIFI_MAP, "pid", "sinusoidal", "paper", rig="ehra-rig-v1", duration=0.3, seed=3)
    ref = simulate("ehra-rig-v1", "pid", "sinusoidal", "paper", plant="hifi", duration=0.3, seed=3)
    assert res.meta["fmu"]["generation_tool"].startswith("PythonFMU")
    assert np.ptp(ref.signals["theta"]) > 0.05  # moves (the rig-rule PID: 0.073 rad in 0.3 s)
    np.testing.assert_allclose(res.signals["theta"], ref.signals["theta"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.signals["p1"], ref.signals["p1"], rtol=1e-9)
    np.testing.assert_allclose(res.signals["motor_speed"], ref.signals["motor_speed"], rtol=0, atol=1e-9)


def test_export_fmu_errors(tmp_path, capsys):
    from ehra.cli import main

    assert main(["export-fmu", "--preset", "no-such-rig", "--out", str(tmp_path / "x.fmu")]) == 2
    assert "unknown preset 'no-such-rig'" in capsys.readouterr().err
    assert main(["export-fmu", "--out", str(tmp_path / "x.zip")]) == 2
    assert "expected a file name ending in .fmu" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# docs/interop.md: every python block runs as written (one session, in order)
# ---------------------------------------------------------------------------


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
    assert (tmp_path / "fmu-run" / "metrics.json").is_file()
    if skipped:
        pytest.skip(f"docs python blocks {skipped} not run: pythonfmu is not installed (the others passed)")
