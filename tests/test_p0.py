"""Benchmark problem P0 through ehra's public API against its C reference.

The C reference (``../shared/bench-reference/p0.c``) is compiled with gcc into a
temporary directory; the tests skip, saying why, when gcc or the shared folder is
missing. Also checks the ``x0`` option of the simulation API used to start P0 with
equal chamber pressures, and the compilation settings of :mod:`ehra._cache`.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest

import ehra
from ehra import _cache
from ehra.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
C_SOURCE = SHARED / "bench-reference" / "p0.c"


def _load_p0():
    spec = importlib.util.spec_from_file_location("ehra_bench_p0", REPO / "benchmarks" / "p0.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


p0 = _load_p0()


@pytest.fixture(scope="module")
def c_exe(tmp_path_factory):
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found on PATH: cannot build the C reference of P0")
    if not C_SOURCE.is_file():
        pytest.skip(f"C reference not found at {C_SOURCE} (expected ../shared beside the repository)")
    return p0.build_c(tmp_path_factory.mktemp("p0c"))


def test_p0_single_matches_c_trajectory(c_exe, tmp_path):
    ref = p0.c_trajectory(c_exe, tmp_path, horizon=100.0)
    res = p0.run_single(100.0)
    # P0's fixed gains (KP 40) track the 0.5-rad sine with an RMSE of 0.164 rad, 0.46 of the
    # reference's RMS motion: the verdict says poor_tracking, and nothing else is wrong
    assert res.status == "poor_tracking" and res.verdict.healthy, res.message
    theta = res.signals["theta"]
    assert theta.shape == (100_000,)
    # samples at t_k, k = 0 .. n-1; the C file has one more (the final state)
    assert np.max(np.abs(theta - ref["theta"][:-1])) < 1e-9
    assert abs(res.final_state[0] - ref["theta"][-1]) < 1e-9
    # pressures too (relative to their scale, ~1e7 Pa)
    for name in ("p1", "p2"):
        assert np.max(np.abs(res.signals[name] - ref[name][:-1])) < 1e-9 * np.max(np.abs(ref[name]))
    # the run is nontrivial: it tracks a 0.5 rad sine and ends where the README says
    assert np.max(np.abs(theta)) > 0.4
    assert abs(ref["result"]["final_theta"] - p0.FINAL_THETA_README) < 1e-9
    # P0 starts with equal chamber pressures (not the load-holding default)
    assert res.signals["p1"][0] == res.signals["p2"][0] == 1.0e6


def test_p0_batch_matches_c_batch(c_exe, tmp_path):
    tl = np.array([20.0, 10.0, 27.5, 13.25])
    tl_file = tmp_path / "tl.bin"
    tl.astype(np.float64).tofile(tl_file)
    out = tmp_path / "out.bin"
    horizon = 20.0
    c = p0.run_c(c_exe, "batch", horizon, 1, tl_file=tl_file, out_file=out)
    n = int(round(horizon / 1e-3))
    final_c = np.fromfile(out, dtype=np.float64)[3 * n + 3 :].reshape(len(tl), 4)
    res = p0.run_batch(tl, duration=horizon)
    assert res.final_state.shape == (len(tl), 5)
    assert np.max(np.abs(res.final_state[:, 0] - final_c[:, 0])) < 1e-9
    dp_e = res.final_state[:, 2] - res.final_state[:, 3]
    dp_c = final_c[:, 2] - final_c[:, 3]
    assert np.max(np.abs(dp_e - dp_c)) < 1e-9 * np.max(np.abs(dp_c))
    # the load torques differ, so do the pressure differences holding them (~1e6 Pa apart)
    assert np.ptp(dp_c) > 5e5
    assert c["n_batch"] == len(tl)


def test_x0_is_validated():
    with pytest.raises(ConfigError, match="x0"):
        p0.simulate(p0.rig(), "pid", p0.REFERENCE, plant="hifi", duration=0.01, x0=[0.0, 0.0, 1e6])
    with pytest.raises(ConfigError, match="x0"):
        p0.simulate(p0.rig(), "pid", p0.REFERENCE, plant="hifi", duration=0.01, x0=[0.0, 0.0, np.nan, 1e6, 0.0])


def test_configure_xla_cpu_keeps_user_flags(monkeypatch):
    monkeypatch.delenv("EHRA_XLA_DEFAULTS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false --xla_backend_extra_options=foo=1")
    assert _cache.configure_xla_cpu(123)
    flags = _cache.os.environ["XLA_FLAGS"].split()
    assert flags == [
        "--xla_cpu_enable_fast_math=false",
        "--xla_backend_extra_options=foo=1,xla_cpu_small_while_loop_byte_threshold=123",
    ]
    # a value the user set is left alone
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=7")
    assert not _cache.configure_xla_cpu(123)
    assert _cache.os.environ["XLA_FLAGS"].endswith("=7")
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("EHRA_XLA_DEFAULTS", "1")
    assert not _cache.configure_xla_cpu(123)
    assert _cache.os.environ["XLA_FLAGS"] == ""


def test_import_leaves_xla_flags_and_the_command_sets_them():
    """``import ehra`` switches on float64 and nothing else: ``XLA_FLAGS`` stays as found and
    no JAX backend has started, so the ``ehra`` command (``ehra.cli.main`` with
    ``sys.argv``), which adds the loop option first thing, still has it take effect."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "EHRA_XLA_DEFAULTS")}
    code = (
        "import os, sys\n"
        "import jax, ehra, ehra.cli\n"
        "from jax._src import xla_bridge\n"
        "print('x64', jax.config.jax_enable_x64)\n"
        "print('import', os.environ.get('XLA_FLAGS'), xla_bridge.backends_are_initialized())\n"
        "sys.argv = ['ehra', 'presets']\n"
        "code = ehra.cli.main()\n"
        "print('command', code, os.environ.get('XLA_FLAGS'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = {ln.split()[0]: ln.split()[1:] for ln in out.stdout.splitlines() if ln.split()}
    assert lines["x64"] == ["True"]
    assert lines["import"] == ["None", "False"]
    assert lines["command"][0] == "0"
    assert _cache._SMALL_LOOP_OPTION in " ".join(lines["command"][1:])


def test_cache_dir_and_enable(monkeypatch, tmp_path):
    import jax

    monkeypatch.setenv("EHRA_CACHE_DIR", str(tmp_path / "c"))
    assert _cache.cache_dir() == tmp_path / "c"
    monkeypatch.delenv("EHRA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _cache.cache_dir() == tmp_path / "xdg" / "ehra" / "jax"
    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    saved = {k: getattr(jax.config, k) for k in names}
    try:
        d = _cache.enable_compilation_cache(tmp_path / "jaxcache")
        assert d == tmp_path / "jaxcache" and d.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(d)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
        assert jax.config.jax_persistent_cache_min_entry_size_bytes == -1
    finally:
        for k, v in saved.items():
            jax.config.update(k, v)
    assert ehra.__version__
