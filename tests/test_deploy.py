"""ehra.deploy: the exported C controller and controller FMU against the JAX step.

Every comparison runs the controller side as ``ehra run`` executes it (``ehra.simulate``,
compiled JAX) in a closed loop, records what the controller received each step, feeds it
to the generated C (gcc, ctypes) from its ``init`` and compares the commands. Skipped
cleanly when there is no C compiler.
"""

from __future__ import annotations

import re
import subprocess
import sys
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from ehra.controllers import ControllerSpec, register
from ehra.deploy.build import CController, compile_shared, find_compiler
from ehra.deploy.cgen import UnsupportedPrimitive
from ehra.deploy.export import generate_sources, resolve_export
from ehra.deploy.replay import command_error, native_run, resolve_for
from ehra.params import param, params_dataclass
from ehra.scenario import Scenario

needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (gcc/cc) on this machine")

CONTROLLERS = ("pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff")
PLANTS = ("design", "hifi")
DURATION = 10.0

_RUNS: dict = {}


def _scenario(controller, plant, duration=DURATION):
    return Scenario("ehra-rig-v1", "sinusoidal", "none", None, controller=controller, plant=plant, duration=duration)


def _native(controller, plant):
    key = (controller, plant)
    if key not in _RUNS:
        sc = _scenario(controller, plant)
        _RUNS[key] = (resolve_for(sc), native_run(sc))
    return _RUNS[key]


def _compiled(res, real, tmp_path):
    src = generate_sources(res, real)
    for name, text in src.files.items():
        (tmp_path / name).write_text(text)
    so = compile_shared([tmp_path / f"{src.prefix}.c"], tmp_path / f"{src.prefix}.so")
    return CController(so, src.prefix, real), src


@needs_cc
@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_c_step_equals_jax_step_in_closed_loop(controller, plant, tmp_path):
    """float64: every step's command within 1e-12 of the run's peak command (the JAX step's
    own compiled programs, a jitted step and the loop's scan, differ at that level:
    docs/deploy.md); float32: within 1e-3 of the peak (measured in the docs)."""
    res, run = _native(controller, plant)
    assert run.u.shape == (int(DURATION / res.traced.dt),)
    peak = np.abs(run.u).max()
    assert peak > 1.0  # the loop moved
    c64, _ = _compiled(res, "double", tmp_path)
    err = command_error(c64.run(run.inputs, run.theta0_meas), run.u)
    print(f"{controller} {plant} float64 {err}")
    assert err["max_abs"] <= 1e-12 * peak, err
    c32, _ = _compiled(res, "float", tmp_path)
    err32 = command_error(c32.run(run.inputs, run.theta0_meas), run.u)
    print(f"{controller} {plant} float32 {err32}")
    assert err32["max_abs"] <= 1e-3 * peak, err32
    assert err32["max_abs"] > err["max_abs"]  # the float32 variant is float32


@needs_cc
def test_learning_memory_sized_from_the_period_and_reset(tmp_path):
    """IBSOC's memory is the period's samples; reset gives the run of a fresh init."""
    res, run = _native("ibsoc", "design")
    c, src = _compiled(res, "double", tmp_path)
    state = dict((n, s) for n, s, _ in src.state)
    n_period = int(round(res.period / res.traced.dt))
    assert state["ctrl_ilc_ff"] == (n_period,)
    first = c.run(run.inputs[:500], run.theta0_meas)
    c.reset(run.theta0_meas)
    again = np.array([c.step(*row) for row in run.inputs[:500]])
    np.testing.assert_array_equal(first, again)


def test_generated_c_needs_only_math_h(tmp_path):
    """The .c includes its header and <math.h>; the header the freestanding <stddef.h>,
    <stdint.h>; no allocation anywhere."""
    res, _ = _native("ibsoc", "design")
    for real in ("double", "float"):
        src = generate_sources(res, real)
        assert re.findall(r"#include\s*(\S+)", src.source) == [f'"{src.prefix}.h"', "<math.h>"]
        assert re.findall(r"#include\s*(\S+)", src.header) == ["<stddef.h>", "<stdint.h>"]
        for text in (src.source, src.header):
            assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", text)


@needs_cc
def test_generated_c_is_strict_c99(tmp_path):
    res, _ = _native("fsmc", "design")
    src = generate_sources(res, "double")
    for name, text in src.files.items():
        (tmp_path / name).write_text(text)
    proc = subprocess.run([find_compiler(), "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-c",
                           str(tmp_path / f"{src.prefix}.c"), "-o", str(tmp_path / "x.o")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# -- a user's controller with an operation the translator lacks ---------------------------


@params_dataclass
class _SortGains:
    k: float = param(1.0, "-", 0.0)


class _SortParams(NamedTuple):
    k: float


def _sort_step(state, obs, ref, params):
    u = params.k * jnp.sort(jnp.stack([ref.r - obs.theta, state]))[0]
    return u, u


SORT_SPEC = ControllerSpec(
    name="test_sorting", gains_cls=_SortGains, make_params=lambda rig, g, period=None: _SortParams(g.k),
    init=lambda p: jnp.asarray(0.0), step=_sort_step,
)


def test_unsupported_primitive_is_named(rig):
    register(SORT_SPEC)
    with pytest.raises(UnsupportedPrimitive, match=r"'sort'"):
        res = resolve_export("test_sorting", rig)
        generate_sources(res, "double")


# -- the controller FMU -------------------------------------------------------------------


@pytest.fixture(scope="module")
def ibsoc_fmu(tmp_path_factory):
    if find_compiler() is None:
        pytest.skip("no C compiler")
    from ehra.deploy.fmu import build_fmu

    res, _ = _native("ibsoc", "hifi")
    return build_fmu(res, tmp_path_factory.mktemp("fmu") / "ibsoc_controller.fmu"), res


def test_controller_fmu_passes_fmpy_validation_and_simulates(ibsoc_fmu, tmp_path):
    fmpy = pytest.importorskip("fmpy")
    from fmpy.validation import validate_fmu

    path, res = ibsoc_fmu
    assert validate_fmu(str(path)) == []
    md = fmpy.read_model_description(str(path))
    assert float(md.defaultExperiment.stepSize) == res.traced.dt
    units = {v.name: v.unit for v in md.modelVariables}
    assert units["u"] == "rad/s" and units["theta"] == "rad" and units["p1"] == "Pa"
    out = fmpy.simulate_fmu(str(path), stop_time=0.005, start_values={"r1": 0.1, "p1": 5e6, "p2": 5e6})
    # the same inputs through ctypes: the FMU is that C code (u after doStep(t_k) is sample k's)
    c, _ = _compiled(res, "double", tmp_path)
    c.init(0.0)
    expected = [c.step(0.0, 5e6, 5e6, 0.0, 0.1, 0.0, 0.0) for _ in range(len(out) - 1)]
    np.testing.assert_array_equal(out["u"][1:], expected)


def test_closed_loop_with_controller_fmu_equals_native(ibsoc_fmu):
    """ehra's hifi plant with the IBSOC FMU: the native angle trace to 1e-9 rad (2 s)."""
    from ehra.deploy.loop import simulate_controller_fmu
    from ehra.sim import simulate

    path, _ = ibsoc_fmu
    sc = _scenario("ibsoc", "hifi", duration=2.0)
    fmu = simulate_controller_fmu(sc, path)
    nat = simulate(sc)
    assert fmu.status == "ok"
    assert np.abs(nat.signals["theta"]).max() > 0.1
    np.testing.assert_allclose(fmu.signals["theta"], nat.signals["theta"], rtol=0, atol=1e-9)
    assert abs(fmu.metrics["rmse_rad"] - nat.metrics["rmse_rad"]) <= 1e-9


def test_closed_loop_with_controller_fmu_honours_the_scenarios_delay(ibsoc_fmu):
    """The controller-FMU loop is the one period (ehra.sim.step.period) with the FMU
    acting: a scenario's transport delay is applied as in the native loop."""
    from ehra.deploy.loop import simulate_controller_fmu
    from ehra.sim import simulate

    path, _ = ibsoc_fmu
    sc = _scenario("ibsoc", "hifi", duration=1.0).replace(delay_steps=3)
    fmu, nat = simulate_controller_fmu(sc, path), simulate(sc)
    undelayed = simulate(sc.replace(delay_steps=0))
    assert np.abs(nat.signals["theta"] - undelayed.signals["theta"]).max() > 1e-6  # the delay matters
    np.testing.assert_allclose(fmu.signals["theta"], nat.signals["theta"], rtol=0, atol=1e-9)
    assert fmu.meta["delay_steps"] == 3


def test_cli_export_controller_c(tmp_path):
    out = tmp_path / "exp"
    proc = subprocess.run([sys.executable, "-m", "ehra.cli", "export-controller", "--controller", "pid",
                           "--format", "c", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["ehra_pid.c", "ehra_pid.h", "ehra_pid_f32.c", "ehra_pid_f32.h", "export.json", "manifest.json"]
    header = (out / "ehra_pid.h").read_text()
    assert "double ehra_pid_step(ehra_pid_state *s, const ehra_pid_inputs *in);" in header
    assert "float ehra_pid_f32_step(" in (out / "ehra_pid_f32.h").read_text()


def test_cli_run_with_controller_fmu(ibsoc_fmu, tmp_path):
    import json

    path, _ = ibsoc_fmu
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "ehra.cli", "run", "--controller", "ibsoc", "--duration", "0.1",
                           "--controller-fmu", str(path), "--no-plots", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((out / "meta.json").read_text())
    assert meta["controller"] == "fmu:ehra_ibsoc_controller"
    assert meta["controller_fmu"]["path"] == str(path.resolve())


def test_controller_fmu_runs_in_the_c_test_host(ibsoc_fmu, tmp_path):
    """tests/fixtures/fmu_host.c (FMI 2.0, dlopen, no Python) runs the FMU's binary on a
    closed-loop input record: the commands of the ctypes-driven C, to the last bit."""
    import zipfile
    from pathlib import Path

    import fmpy

    from ehra.deploy.fmu import _fmi_headers, platform_dir

    path, res = ibsoc_fmu
    md = fmpy.read_model_description(str(path))
    with zipfile.ZipFile(path) as z:
        z.extractall(tmp_path / "fmu")
    binary = tmp_path / "fmu" / "binaries" / platform_dir() / f"{md.coSimulation.modelIdentifier}.so"
    host = tmp_path / "fmu_host"
    src = Path(__file__).parent / "fixtures" / "fmu_host.c"
    proc = subprocess.run([find_compiler(), "-std=c99", "-O2", f"-I{_fmi_headers()}", str(src), "-o", str(host),
                           "-ldl"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    _, run = _native("ibsoc", "hifi")
    rows = run.inputs[:3000]
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in rows) + "\n"
    proc = subprocess.run([str(host), str(binary), md.guid, repr(res.traced.dt), repr(run.theta0_meas)],
                          input=text, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    u_host = np.array([float(v) for v in proc.stdout.split()])
    c, _ = _compiled(res, "double", tmp_path)
    np.testing.assert_array_equal(u_host, c.run(rows, run.theta0_meas))


def test_controller_fmu_sources_build_with_fmpy(ibsoc_fmu, tmp_path):
    """The FMU's sources/ alone (binaries removed) build with FMPy's own builder
    (fmpy.build, CMake) into an FMU that simulates as the shipped binary does."""
    import shutil
    import zipfile

    import fmpy

    if shutil.which("cmake") is None:
        pytest.skip("no cmake (FMPy's source-FMU builder needs it)")
    from fmpy.build import build_platform_binary

    path, _ = ibsoc_fmu
    unz = tmp_path / "src"
    with zipfile.ZipFile(path) as z:
        z.extractall(unz)
    shutil.rmtree(unz / "binaries")
    build_platform_binary(unz)  # its own temporary build folder
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as z:
        for f in sorted(unz.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(unz).as_posix())
    kw = dict(stop_time=0.01, start_values={"r1": 0.1, "p1": 5e6, "p2": 5e6})
    np.testing.assert_allclose(fmpy.simulate_fmu(str(rebuilt), **kw)["u"], fmpy.simulate_fmu(str(path), **kw)["u"],
                               rtol=1e-13, atol=1e-12)


@needs_cc
def test_users_registered_controller_exports(tmp_path):
    """The custom controller of docs/controllers.md (registered as 'pff') exports and its C
    equals its JAX step in a closed loop (2 s, design plant)."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "controllers.md").read_text()
    block = re.findall(r"```python\n(.*?)```", text, flags=re.S)[0]
    exec(compile(block, "docs/controllers.md", "exec"), {})
    sc = _scenario("pff", "design", duration=2.0)
    res, run = resolve_for(sc), native_run(sc)
    c, _ = _compiled(res, "double", tmp_path)
    err = command_error(c.run(run.inputs, run.theta0_meas), run.u)
    assert err["max_abs"] <= 1e-12 * np.abs(run.u).max(), err
