"""Fault injection: interrupted, killed, disk-full and concurrent commands, and bad input.

Every check is against the files left behind: an output folder is either the previous
complete one or a new complete one (its manifest's checksums match), never a mix; a study
folder always finishes (failed scenarios are rows), detects chunks it cannot reuse, and a
killed driver leaves no worker process. Runs are 1 s (PID, high-fidelity plant), the
studies a few scenarios, so most programs come from the compilation cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pandas as pd
import psutil
import pytest

from ehra import _atomic
from ehra.errors import ConfigError, EhraError

PY = sys.executable
ENV = dict(os.environ)
ENV.setdefault("EHRA_CACHE_DIR", str(Path.home() / ".cache" / "ehra" / "jax"))
ENV["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1] / "src"), ENV.get("PYTHONPATH", "")])


def _cli(*args):
    from ehra.cli import main

    return main([str(a) for a in args])


def _popen(args, env=None, **kw):
    return subprocess.Popen([PY, "-m", "ehra.cli", *map(str, args)], env=env or ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(pred, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def _assert_complete(folder: Path):
    assert (folder / "manifest.json").is_file(), sorted(os.listdir(folder))
    assert _atomic.verify_manifest(folder) == []
    names = {f["path"] for f in _manifest(folder)["files"]} | {"manifest.json"}
    on_disk = {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}
    assert on_disk == names, "files that the manifest does not list: a mix of two outputs"


def _tmp_siblings(out: Path):
    return [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.ehra-")]


# --------------------------------------------------------------------------- ehra run


@pytest.fixture(scope="module")
def previous_run(tmp_path_factory):
    """A complete `ehra run` output (1 s, PID) to be protected by the later commands."""
    root = tmp_path_factory.mktemp("faults")
    out = root / "run"
    # pidff: the default PID does not track in 1 s (poor_tracking, exit 8)
    assert _cli("run", "--controller", "pidff", "--duration", "1", "--out", out) == 0
    _assert_complete(out)
    return out


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_run_writes_strict_json_and_a_manifest_last(previous_run):
    m = json.loads((previous_run / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert m["status"] == "ok" and m["success"] is True
    assert _manifest(previous_run)["ehra_output"] == "run"
    assert not _tmp_siblings(previous_run)


def test_strict_json_writes_null_for_non_finite_values(tmp_path):
    p = tmp_path / "m.json"
    _atomic.write_json(p, {"rmse_rad": float("nan"), "peak": float("inf"), "a": [1.0, -float("inf")]})
    assert json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(c)) == {"rmse_rad": None, "peak": None,
                                                                                   "a": [1.0, None]}


def _slow_savefig_env(folder: Path) -> dict:
    """The CLI's environment with every ``Figure.savefig`` followed by a 1-s pause (a
    ``sitecustomize`` on the child's path): the PNG phase then lasts seconds, so a signal
    sent once the first PNG is seen arrives while the others are written, however fast
    the machine writes them. The same file gives the child Python's own SIGINT handler:
    a suite started in the background by a shell without job control inherits SIGINT
    ignored, and so would the child (measured: under `nohup bash -c '...' &` the child's
    SIGINT was SIG_IGN and the run finished through the signal)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(
        "import signal\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "import time\n"
        "import matplotlib.figure as _f\n"
        "_save = _f.Figure.savefig\n"
        "def _slow(self, *a, **k):\n"
        "    out = _save(self, *a, **k)\n"
        "    time.sleep(1.0)\n"
        "    return out\n"
        "_f.Figure.savefig = _slow\n"
    )
    return {**ENV, "PYTHONPATH": os.pathsep.join([str(folder), ENV["PYTHONPATH"]])}


@pytest.mark.parametrize("point, sig", [("csv", signal.SIGKILL), ("png", signal.SIGINT), ("png", signal.SIGTERM)],
                         ids=["csv-SIGKILL", "png-SIGINT", "png-SIGTERM"])
def test_run_interrupted_while_writing_leaves_the_previous_output(previous_run, tmp_path, point, sig):
    pattern = "timeseries.csv" if point == "csv" else "*.png"
    env = _slow_savefig_env(tmp_path / "slow") if point == "png" else None
    for attempt in range(5):
        out = _copy(previous_run, tmp_path / f"try{attempt}" / "run")
        before = _manifest(out)
        proc = _popen(["run", "--duration", "2", "--out", out], env=env)
        tmp = out.with_name(f".run.ehra-tmp-{proc.pid}")
        hit = _wait_for(lambda: tmp.is_dir() and any(tmp.glob(pattern)), proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        assert hit, f"the {point} write was not seen: {err}"
        if proc.returncode != 0:
            break
        # the run wrote its last files and swapped them in before the signal arrived (a
        # loaded machine): nothing was interrupted, so this attempt tests nothing; again
        _assert_complete(out)
    else:
        pytest.fail("the run finished before the signal in 5 attempts")
    assert proc.returncode == {signal.SIGKILL: -9, signal.SIGINT: 130, signal.SIGTERM: 143}[sig], err
    if sig != signal.SIGKILL:
        assert "interrupted" in err or "terminated" in err
        assert not _tmp_siblings(out), "a clean stop removes its temporary folder"
    _assert_complete(out)
    assert _manifest(out) == before, "the previous output must be untouched"
    # the next command cleans up after a killed one and replaces the output whole
    assert _cli("run", "--controller", "pidff", "--duration", "2", "--out", out, "--no-plots") == 0
    _assert_complete(out)
    assert not _tmp_siblings(out)
    assert not list(out.glob("*.png")), "the old plots are not mixed into the new output"


def test_kill_between_the_two_renames_is_recovered(previous_run, tmp_path):
    out = tmp_path / "run"
    dead = subprocess.run([PY, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    # a killed process had moved the previous output aside and not yet moved the new one in
    _copy(previous_run, tmp_path / f".run.ehra-old-{dead}")
    (tmp_path / f".run.ehra-tmp-{dead}").mkdir()
    _atomic.recover(out)
    _assert_complete(out)
    assert _manifest(out) == _manifest(previous_run)
    assert not _tmp_siblings(out)


def _fsize_limit(nbytes):
    def pre():
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return pre


@pytest.mark.filterwarnings("ignore:os.fork")
def test_disk_full_gives_a_clear_error_and_keeps_the_previous_output(previous_run, tmp_path):
    out = _copy(previous_run, tmp_path / "run")
    before = _manifest(out)
    # 2 s of signals are about 0.5 MB of CSV: a 100 kB file-size limit stops the write
    proc = _popen(["run", "--duration", "2", "--out", out, "--no-plots"], preexec_fn=_fsize_limit(100_000))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert "ehra run: error:" in err and "file too large" in err and "Traceback" not in err
    assert "previous output" in err
    assert _manifest(out) == before
    assert not _tmp_siblings(out)


def test_out_is_checked_before_simulating(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    t0 = time.perf_counter()
    assert _cli("run", "--duration", "1", "--out", f) == 2
    assert "is a file" in capsys.readouterr().err
    assert _cli("run", "--duration", "1", "--out", f / "sub" / "x") == 2
    assert "file' is a file: expected a folder" in capsys.readouterr().err
    if sys.platform.startswith("linux"):  # a folder nobody may write in (even root)
        assert _cli("run", "--duration", "1", "--out", "/proc/ehra-test-out") == 2
        assert "cannot write in '/proc'" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 30  # (no simulation ran: a sanity bound, not a timing)
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("precious")
    assert _cli("run", "--duration", "1", "--out", user) == 2
    assert "did not write" in capsys.readouterr().err
    assert (user / "thesis.tex").read_text() == "precious"


# --------------------------------------------------------------------------- ehra reproduce

TINY_STUDY = """
schema = 2
id = "tiny-faults"
version = 1
title = "one controller, one case"
seed = 5
controllers = ["pid"]
featured = "pid"
[base]
preset = "ehra-rig-v1"
plant = "hifi"
duration = 1.0
[base.disturbance]
step_times = [0.5]
step_values = [20.0]
[gains]
[[cases]]
name = "sinusoidal"
[cases.reference]
kind = "Sine"
amplitude = 0.5
frequency = 0.5
[claims]
position_error_pct = 0.5
position_skip_s = 0.2
load_step_exclusion_s = 0.1
estimation_error_pct = 1.0
estimation_skip_s = 0.2
"""


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    study = root / "tiny.toml"
    study.write_text(TINY_STUDY)
    out = root / "out"
    assert _cli("reproduce", "--study", study, "--out", out, "--jobs", "1", "--quiet") == 0
    _assert_complete(out)
    return study, out


def test_reproduce_failing_in_its_write_phase_leaves_the_previous_output(reproduced, tmp_path, monkeypatch):
    from ehra.report import figures

    study, prev = reproduced
    out = _copy(prev, tmp_path / "out")
    before = _manifest(out)

    def broken(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(figures, "study_figures", broken)
    assert _cli("reproduce", "--study", study, "--out", out, "--jobs", "1", "--quiet", "--seed", "6") == 130
    _assert_complete(out)
    assert _manifest(out) == before
    assert not _tmp_siblings(out)


def test_reproduce_killed_in_its_write_phase_leaves_the_previous_output(reproduced, tmp_path):
    study, prev = reproduced
    out = _copy(prev, tmp_path / "out")
    before = _manifest(out)
    proc = _popen(["reproduce", "--study", study, "--out", out, "--jobs", "1", "--quiet", "--seed", "7"])
    tmp = out.with_name(f".out.ehra-tmp-{proc.pid}")
    hit = _wait_for(lambda: (tmp / "claims.json").exists(), proc)
    proc.kill()
    _, err = proc.communicate(timeout=60)
    assert hit, err
    _assert_complete(out)
    assert _manifest(out) == before


# --------------------------------------------------------------------------- studies

STUDY = """
name = "faults"
kind = "{kind}"
seed = 3
controllers = {controllers}
chunk_size = 2
{count}
[base]
duration = 1.0
disturbance = "none"
[base.reference]
kind = "Sine"
amplitude = 0.3
frequency = 0.5
{items}
"""

AXIS_J = """
[[axis]]
name = "inertia"
path = "rig.actuator.inertia"
values = [0.1, 0.12]
"""


def _study_file(tmp_path, name="s.toml", kind="sweep", controllers='["pid"]', count="repeats = 2", items=AXIS_J):
    f = tmp_path / name
    f.write_text(STUDY.format(kind=kind, controllers=controllers, count=count, items=items))
    return f


@pytest.fixture
def fragile_controller():
    """PID whose controller design fails for kp above 500 (like a drawn bound above its
    upper bound): the design failure must be a failed row, never a failed chunk."""
    from ehra.controllers import base, get_controller

    pid = get_controller("pid")

    def make_params(rig, gains, period):
        if gains.kp is not None and gains.kp > 500:
            raise ConfigError(f"gains.kp = {gains.kp}: the design needs kp <= 500")
        return pid.make_params(rig, gains, period)

    spec = dataclasses.replace(pid, name="pidfragile", make_params=make_params)
    base.register(spec)
    yield spec
    base._REGISTRY.pop("pidfragile", None)


def test_design_failure_is_a_failed_row_and_the_study_finishes(tmp_path, fragile_controller, capsys):

    axis = '[[axis]]\nname = "kp"\npath = "gains.pidfragile.kp"\nvalues = [60.0, 900.0]\n'
    f = _study_file(tmp_path, controllers='["pidfragile"]', items=axis)
    assert _cli("sweep", f, "--out", tmp_path / "o", "--jobs", "1", "--no-progress", "--no-summary") == 0
    from ehra.studies.sweep import read_results

    df = read_results(tmp_path / "o")
    assert len(df) == 4
    bad = df[df["kp"] == 900.0]
    assert (bad["status"] == "failed").all() and bad["reason"].str.contains("controller design failed").all()
    # the others ran: healthy (kp = 60 with the other default gains does not track in 1 s:
    # poor_tracking, the verdict's status; not a failure), with their scores
    good = df[df["kp"] != 900.0]
    assert good["status"].isin(["ok", "poor_tracking"]).all() and good["rmse_rad"].notna().all()


def test_all_failed_sweep_exits_non_zero(tmp_path, capsys):
    # an inertia of 1e-7 kg m^2 makes the explicit integrator diverge in every run
    axis = '[[axis]]\nname = "inertia"\npath = "rig.actuator.inertia"\nvalues = [1e-7]\n'
    f = _study_file(tmp_path, items=axis)
    assert _cli("sweep", f, "--out", tmp_path / "o", "--jobs", "1", "--no-progress") == 1
    assert "every run failed" in capsys.readouterr().err
    assert (tmp_path / "o" / "summary.md").is_file()


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory):
    from ehra.studies.sweep import load_study, run_study

    root = tmp_path_factory.mktemp("study")
    f = _study_file(root)
    df = run_study(load_study(f), root / "o", jobs=1, progress=False)
    return f, root / "o", df


def _fresh(finished_study, tmp_path):
    f, out, df = finished_study
    return f, _copy(out, tmp_path / "o"), df


def test_truncated_chunk_is_redone(finished_study, tmp_path):
    from ehra.studies.sweep import load_study, run_study

    f, out, df = _fresh(finished_study, tmp_path)
    chunk = sorted((out / "results").glob("chunk-*.parquet"))[0]
    chunk.write_bytes(chunk.read_bytes()[:200])
    msgs = []
    got = run_study(load_study(f), out, jobs=1, progress=False, log=msgs.append)
    assert any("1 unreadable" in m for m in msgs), msgs
    pd.testing.assert_frame_equal(got, df, check_exact=True)


def test_corrupt_study_json_way_forward_cannot_mix_studies(finished_study, tmp_path):
    from ehra.studies.sweep import load_study, read_results, run_study

    f, out, df = _fresh(finished_study, tmp_path)
    (out / "study.json").write_text("{not json")
    with pytest.raises(ConfigError, match="delete it to go on"):
        run_study(load_study(f), out, jobs=1, progress=False)
    (out / "study.json").unlink()  # the advised way forward
    other = _study_file(tmp_path, "other.toml", items=AXIS_J.replace("0.12", "0.13"))
    msgs = []
    got = run_study(load_study(other), out, jobs=1, progress=False, log=msgs.append)
    assert any("foreign" in m for m in msgs), msgs
    assert sorted(got["inertia"].unique()) == [0.1, 0.13]
    assert len(got) == len(df) and len(read_results(out)) == len(df)


def test_chunk_with_a_wrong_checksum_or_an_old_version_is_redone(finished_study, tmp_path, monkeypatch):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ehra.studies import sweep

    f, out, df = _fresh(finished_study, tmp_path)
    chunks = sorted((out / "results").glob("chunk-*.parquet"))
    t = pq.read_table(chunks[0])
    rows = t.to_pandas()
    rows["rmse_rad"] *= 0.5  # silently changed data under an intact record
    pq.write_table(pa.Table.from_pandas(rows, preserve_index=False).replace_schema_metadata(t.schema.metadata), chunks[0])
    msgs = []
    got = sweep.run_study(sweep.load_study(f), out, jobs=1, progress=False, log=msgs.append)
    assert any("1 checksum mismatch" in m for m in msgs), msgs
    pd.testing.assert_frame_equal(got, df, check_exact=True)
    monkeypatch.setattr("ehra.__version__", "0.0.0-other")
    msgs = []
    got = sweep.run_study(sweep.load_study(f), out, jobs=1, progress=False, log=msgs.append)
    assert any(f"{len(chunks)} stale" in m for m in msgs), msgs
    pd.testing.assert_frame_equal(got, df, check_exact=True)


def test_second_writer_is_refused_and_live_temp_files_survive(finished_study, tmp_path):
    from ehra.studies.sweep import load_study, run_study

    f, out, df = _fresh(finished_study, tmp_path)
    live = out / "results" / f".tmp-{os.getppid()}-chunk-x.parquet"  # a live process (our parent)
    live.write_bytes(b"partial")
    # another process holds the study folder
    code = (
        "import sys, time; from pathlib import Path; from ehra.studies.sweep import study_lock\n"
        "with study_lock(Path(sys.argv[1])):\n    print('locked', flush=True); time.sleep(30)\n"
    )
    child = subprocess.Popen([PY, "-c", code, str(out)], env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(ConfigError, match="being written by process"):
            run_study(load_study(f), out, jobs=1, progress=False)
    finally:
        child.kill()
        child.wait()
    assert live.exists(), "a refused start must not touch the other writer's files"
    got = run_study(load_study(f), out, jobs=1, progress=False)  # the lock died with its process
    pd.testing.assert_frame_equal(got, df, check_exact=True)
    assert live.exists(), "a live process's temporary file is not deleted"
    live.unlink()


def test_failed_start_leaves_nothing_behind(tmp_path, capsys):
    f = _study_file(tmp_path)
    out = tmp_path / "never"
    assert _cli("sweep", f, "--out", out, "--scheduler", "notaurl", "--no-progress") == 2
    assert "expected a Dask scheduler address" in capsys.readouterr().err
    assert not out.exists()


def _workers_with(marker, workers_only=False):
    """Live processes started with EHRA_FAULT_MARK = marker (pool workers only: spawned
    ones)."""
    found = []
    for p in psutil.process_iter(["pid", "environ", "cmdline", "status"]):
        try:
            if (p.info["environ"] or {}).get("EHRA_FAULT_MARK") != marker or p.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            if not workers_only or "spawn_main" in " ".join(p.info["cmdline"] or []):
                found.append(p)
        except (psutil.Error, OSError):
            continue
    return found


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killing_the_montecarlo_driver_leaves_no_worker(tmp_path, sig):
    f = _study_file(tmp_path, kind="montecarlo", count="n = 8", items="""
[[param]]
name = "J"
path = "rig.actuator.inertia"
op = "scale"
dist = "uniform"
low = 0.9
high = 1.1
""")
    marker = uuid.uuid4().hex
    env = dict(ENV, EHRA_FAULT_MARK=marker)
    out = tmp_path / "mc"
    proc = _popen(["montecarlo", f, "--out", out, "--jobs", "2", "--no-progress", "--no-summary"], env=env)
    seen = _wait_for(lambda: len(_workers_with(marker, workers_only=True)) >= 2, proc, timeout=120)
    time.sleep(1.0)  # the workers are busy (importing, compiling or running a chunk)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert seen, err
    if sig == signal.SIGTERM:
        assert proc.returncode == 143 and "terminated" in err, err
    deadline = time.monotonic() + 20
    while _workers_with(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _workers_with(marker), "a worker survived its driver"
    # what was saved is complete and valid (a rerun resumes from it: tests/test_sweep.py)
    from ehra.studies.sweep import chunk_problem, load_study

    study_hash = load_study(f).hash
    for chunk in (out / "results").glob("chunk-*.parquet"):
        n_rows = len(pd.read_parquet(chunk))
        assert chunk_problem(chunk, chunk.name[len("chunk-"):-len(".parquet")], n_rows, study_hash) is None


# --------------------------------------------------------------------------- bad input


def _garbage_server():
    """A TCP service that answers every connection with garbage (not Dask)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            c.sendall(b"\xff" * 64 + b"HTTP/1.1 200 OK\r\n\r\nhello")
            c.close()

    threading.Thread(target=serve, daemon=True).start()
    return srv


def test_scheduler_that_is_not_dask_gives_a_clear_bounded_error(tmp_path, capsys):
    pytest.importorskip("distributed")
    srv = _garbage_server()
    try:
        f = _study_file(tmp_path)
        port = srv.getsockname()[1]
        t0 = time.monotonic()
        rc = _cli("sweep", f, "--out", tmp_path / "o", "--scheduler", f"tcp://127.0.0.1:{port}", "--no-progress")
        took = time.monotonic() - t0
    finally:
        srv.close()
    err = capsys.readouterr().err
    assert rc == 2 and "--scheduler" in err and "Traceback" not in err, err
    assert took < 120  # bounded (connect timeout 10 s), a sanity bound only
    assert not (tmp_path / "o").exists()


def _run_err(capsys, *args):
    rc = _cli("run", "--duration", "1", "--no-plots", *args)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("ehra run: error: ") and "Traceback" not in err
    return err


@pytest.mark.parametrize("args, needle", [
    (["--seed", str(2**63)], "[0, 2^63)"),
    (["--seed", "-1"], "[0, 2^63)"),
    (["--set", "rig.control.substeps=0"], "Control.substeps"),
    (["--set", "rig.sensors.encoder_bits=0"], "Sensors.encoder_bits"),
    (["--set", "rig.sensors.encoder_bits=2000"], "Sensors.encoder_bits"),
    (["--set", 'disturbance.step_times=["soon"]'], "disturbance.step_times[0]"),
    (["--set", "disturbance.step_times=[0.2, 0.4, 0.6]"], "same number"),
    (["--case", "multistep", "--set", 'reference.levels=[0.1, "high"]'], "reference.levels[1]"),
    (["--set", "a=" + "[" * 5000 + "]" * 5000], "nested too deeply"),
    (["--duration", "1e6"], "--allow-large"),
    (["--set", "delay_steps=1000000000"], "never reach the plant"),
    (["--set", "delay_steps=100000"], "delay_steps = 100000 is not shorter than the run (1000 control steps)"),
    (["--set", "rig.control.substeps=100000000"], "integrator steps"),
    (["--set", f"rig.valves.laminar_pressure={2**63}"], "ValveBlock.laminar_pressure = 9.223372036854776e+18 Pa is "
                                                         "implausible"),
    (["--set", "rig.sensors.pressure_full_scale=2.5e13"], "Sensors.pressure_full_scale = 25000000000000.0 Pa is "
                                                          "implausible"),
    (["--set", "rig.pump.rated_speed=1e-320"], "Pump.rated_speed = 1e-320 rad/s is implausible"),
    (["--set", "rig.sensors.velocity_filter_hz=2e32"], "Sensors.velocity_filter_hz = 2e+32 Hz is implausible"),
    (["--set", "rig.actuator.volume_1=1e6"], "Actuator.volume_1 = 1000000.0 m^3 is implausible"),
    (["--set", "rig.pump.rated_pressure=1e308"], "Pump.rated_pressure = 1e+308 Pa is implausible"),
    (["--set", f"rig.fluid.bulk_modulus_liquid={2**63}"], "Fluid.bulk_modulus_liquid = 9.223372036854776e+18 Pa is "
                                                          "implausible"),
], ids=["seed-2^63", "seed-neg", "substeps-0", "bits-0", "bits-2000", "step-times-text", "steps-mismatch",
        "levels-text", "deep", "duration-1e6", "delay-1e9", "delay-longer-than-run", "substeps-1e8",
        "laminar-2^63", "full-scale-2.5e13", "rated-speed-1e-320", "filter-2e32", "volume-1e6", "rated-p-1e308",
        "bulk-2^63"])
def test_bad_run_inputs_are_clear_errors(tmp_path, capsys, args, needle):
    err = _run_err(capsys, "--out", tmp_path / "o", *args)
    assert needle in err
    assert not (tmp_path / "o").exists()


def test_bad_config_files_are_clear_errors(tmp_path, capsys):
    cases = {
        "binary.toml": b"\x00\x01\x02ELF",
        "latin1.toml": "controller = 'pid' # caf\xe9".encode("latin-1"),
        "deep.toml": ("a = " + "[" * 5000 + "]" * 5000).encode(),
        "huge.toml": ("seed = [" + ", ".join(["1.5"] * 200_000) + "]").encode(),
    }
    needles = {"binary.toml": "binary", "latin1.toml": "not UTF-8", "deep.toml": "nested too deeply",
               "huge.toml": "expected int"}
    for name, data in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        err = _run_err(capsys, "--out", tmp_path / "o", "--config", p)
        assert needles[name] in err, err
        assert len(err) < 600, "a huge value is not echoed whole"


def test_set_changes_one_field_of_the_preset_disturbance():
    from ehra.config import apply_override, parse_override
    from ehra.params import to_dict
    from ehra.scenario import parse_scenario

    t = {}
    apply_override(t, *parse_override("disturbance.noise_std=0.25"))
    got, paper = to_dict(parse_scenario(t)[0].disturbance), to_dict(parse_scenario({})[0].disturbance)
    assert got["noise_std"] == 0.25
    assert {k: v for k, v in got.items() if k != "noise_std"} == {k: v for k, v in paper.items() if k != "noise_std"}
    t = {}
    apply_override(t, *parse_override("reference.amplitude=0.2"))
    ref = parse_scenario(t)[0].reference
    assert ref.amplitude == 0.2 and ref.frequency == parse_scenario({})[0].reference.frequency


def test_csv_reference_must_cover_the_run_or_say_how_it_is_extended(tmp_path, capsys):
    import numpy as np

    p = tmp_path / "ref.csv"
    t = np.linspace(0.0, 0.5, 51)
    p.write_text("t,theta\n" + "\n".join(f"{a},{0.1 * np.sin(a)}" for a in t))
    err = _run_err(capsys, "--out", tmp_path / "o", "--reference-csv", p)
    assert "covers [0, 0.5] s but the run is [0, 1] s" in err and 'extend = "hold"' in err
    from ehra.scenario import parse_scenario

    sc, _ = parse_scenario({"duration": 1.0, "reference": {"kind": "csv", "path": str(p), "extend": "hold"}})
    assert sc.reference.x[-1] == 0.5


FMU_MAP = {
    "inputs": {"pump_speed": {"name": "pump_speed"}},
    "outputs": {"theta": {"name": "theta"}, "omega": {"name": "omega"}, "p1": {"name": "p1"}, "p2": {"name": "p2"}},
}


def test_fmu_members_with_absolute_paths_or_a_huge_size_are_refused(tmp_path, monkeypatch):
    import zipfile

    pytest.importorskip("fmpy", reason="FMPy is not installed (extra ehra[fmi])")
    from ehra.interop.fmu_plant import FmuError

    def inspect_fmu(path, _):
        from ehra.interop.fmu_plant import inspect_fmu as inspect

        return inspect(path, FMU_MAP)

    evil = tmp_path / "evil.fmu"
    with zipfile.ZipFile(evil, "w") as zf:
        zf.writestr("modelDescription.xml", "<fmiModelDescription/>")
        zf.writestr("/etc/ehra-owned", "x")
    with pytest.raises(FmuError, match="absolute path"):
        inspect_fmu(evil, {})
    bomb = tmp_path / "bomb.fmu"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("modelDescription.xml", "<fmiModelDescription/>")
        zf.writestr("binaries/blob", b"\0" * 3_000_000)
    monkeypatch.setenv("EHRA_FMU_MAX_BYTES", "1000000")
    with pytest.raises(FmuError, match="above the limit"):
        inspect_fmu(bomb, {})
    corrupt = tmp_path / "crc.fmu"
    with zipfile.ZipFile(corrupt, "w") as zf:
        zf.writestr("modelDescription.xml", "<fmiModelDescription/>" + "x" * 100)
    data = bytearray(corrupt.read_bytes())
    i = data.find(b"xxxx")
    data[i] = ord("y")
    corrupt.write_bytes(bytes(data))
    with pytest.raises(FmuError, match="CRC|corrupt"):
        inspect_fmu(corrupt, {})
    deflated = tmp_path / "zlib.fmu"  # a deflated member whose compressed stream is broken (zlib.error)
    with zipfile.ZipFile(deflated, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("modelDescription.xml", "<fmiModelDescription/>")
        zf.writestr("binaries/blob", bytes(range(256)) * 400)
    data = bytearray(deflated.read_bytes())
    start = data.find(b"binaries/blob") + len("binaries/blob") + 20
    data[start:start + 40] = b"\xff" * 40
    deflated.write_bytes(bytes(data))
    with pytest.raises(FmuError, match="corrupt"):
        inspect_fmu(deflated, {})


def test_unmapped_fmu_disturbance_inputs_are_warned_about():
    from ehra.disturbances import Disturbance, paper_disturbance
    from ehra.interop.fmu_plant import _warn_unmapped

    with pytest.warns(UserWarning, match="leakage_factor.*load_torque|leakage drift"):
        _warn_unmapped(["pump_speed"], paper_disturbance(40.0, 10.0), "x.fmu")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _warn_unmapped(["pump_speed"], Disturbance(), "x.fmu")
        _warn_unmapped(["pump_speed", "load_torque", "leakage_factor"], paper_disturbance(40.0, 10.0), "x.fmu")


def test_fmu_run_records_the_fmu_and_map_in_the_replayable_config(tmp_path):
    from ehra.config import dump_toml
    from ehra.scenario import parse_scenario

    fmu, mp = tmp_path / "p.fmu", tmp_path / "map.toml"
    fmu.write_bytes(b"PK fake")
    mp.write_text("")
    table = {"plant": "fmu", "fmu": {"path": str(fmu), "map": str(mp), "sha256": _atomic.sha256(fmu)}}
    sc, cfg = parse_scenario(table)
    assert sc.plant == "fmu" and "[fmu]" in dump_toml(cfg)
    fmu.write_bytes(b"PK other")
    with pytest.raises(ConfigError, match="has changed"):
        parse_scenario(table)
    with pytest.raises(ConfigError, match="plant = \"fmu\""):
        parse_scenario({"fmu": {"path": str(fmu), "map": str(mp)}})


def test_world_writable_compilation_cache_is_not_used(tmp_path):
    from ehra._cache import unsafe_cache_reason

    d = tmp_path / "cache"
    d.mkdir()
    os.chmod(d, 0o777)
    assert "writable by group or others" in unsafe_cache_reason(d)
    os.chmod(d, 0o700)
    assert unsafe_cache_reason(d) == ""


def test_cost_guard_names_the_numbers_and_the_override():
    from ehra._guard import CostError, check_cost, estimate_cost

    est = estimate_cost(n_steps=10_000, substeps=10)
    assert est["steps"] == 1e5 and est["bytes"] == 8 * (10_000 * 24 + 1)
    with pytest.raises(CostError, match=r"1e\+10 integrator steps.*--allow-large"):
        check_cost(10**9, 10)
    assert check_cost(10**9, 10, allow_large=True)["steps"] == 1e10
    assert isinstance(CostError("x"), EhraError)


def test_sweep_over_a_tls_scheduler_with_the_dask_security_configuration(finished_study, tmp_path):
    import shutil

    distributed = pytest.importorskip("distributed")
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make a test certificate")
    import dask
    from distributed.security import Security

    from ehra.studies.sweep import load_study, run_study

    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", cert,
                    "-days", "2", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
                   check=True, capture_output=True)
    c, k = str(cert), str(key)
    sec = Security(tls_ca_file=c, tls_scheduler_cert=c, tls_scheduler_key=k, tls_worker_cert=c, tls_worker_key=k,
                   tls_client_cert=c, tls_client_key=k, require_encryption=True)
    f, _, df = finished_study
    with distributed.LocalCluster(n_workers=1, processes=False, threads_per_worker=1, host="127.0.0.1",
                                  protocol="tls://", security=sec, dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tls://")
        with pytest.raises(ConfigError, match="needs a Dask TLS configuration"):
            run_study(load_study(f), tmp_path / "no-tls", scheduler=cluster.scheduler_address, progress=False)
        assert not (tmp_path / "no-tls").exists()
        conf = {"distributed.comm.tls.ca-file": c, "distributed.comm.tls.client.cert": c,
                "distributed.comm.tls.client.key": k, "distributed.comm.require-encryption": True}
        with dask.config.set(conf):
            got = run_study(load_study(f), tmp_path / "tls", scheduler=cluster.scheduler_address, progress=False)
    pd.testing.assert_frame_equal(got, df, check_exact=True)


def test_summary_markdown_cells_are_escaped():
    from ehra.studies.summary import _md_table

    table = _md_table(["reason"], [["a | b\nc"]])
    assert table.splitlines()[2] == "| a \\| b c |"
    assert len(table.splitlines()) == 3


def test_study_seeds_are_checked_like_run_seeds(reproduced, capsys):
    study, _ = reproduced
    assert _cli("reproduce", "--study", study, "--out", study.parent / "x", "--seed", str(2**63), "--quiet") == 2
    assert "[0, 2^63)" in capsys.readouterr().err


# --------------------------------------------------------------------------- ehra excite


@pytest.mark.parametrize("args, needle", [
    (["--amplitude", "-1"], "--amplitude -1.0: expected a positive finite number"),
    (["--amplitude", "nan"], "--amplitude nan"),
    (["--f-max", "2000"], "Nyquist frequency 500 Hz"),
    (["--f-max", "1e6"], "Nyquist frequency 500 Hz"),
    (["--duration", "1e9"], "--allow-large"),
    (["--kind", "steps", "--seed", "-5"], "--seed -5: expected an integer in [0, 2^63)"),
    (["--kind", "steps", "--hold", "1e-9"], "--hold 1e-09 s is shorter than the sample time"),
    (["--lead-in", "nan"], "--lead-in nan"),
    (["--period", "1e9"], "--period 1000000000.0 s: expected at most"),
], ids=["amp-neg", "amp-nan", "fmax-2000", "fmax-1e6", "duration-1e9", "seed-neg", "hold-tiny", "lead-nan",
        "period-huge"])
def test_bad_excite_inputs_are_clear_errors(tmp_path, capsys, args, needle):
    rc = _cli("excite", "--out", tmp_path / "o", *args)
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ehra excite: error: ") and needle in err, err
    assert not (tmp_path / "o").exists()


def test_excite_amplitude_within_the_limits_is_what_the_summary_says(tmp_path, capsys):
    """The peak pump speed and pressure that ``excite.json`` reports for a given amplitude
    are within the rig's limits (with the amplitude's sign fixed, they are |A| times the
    unit shape's)."""
    out = tmp_path / "o"
    assert _cli("excite", "--out", out, "--duration", "3", "--amplitude", "0.05", "--f-max", "2") == 0
    lim = json.loads((out / "excite.json").read_text())["limits"]
    assert lim["peak_pump_speed_rad_s"] <= lim["speed_limit_rad_s"]
    assert 0 < lim["peak_pressure_difference_pa"] <= lim["pressure_limit_pa"]


def test_plausibility_bounds_in_the_docs_are_the_code_s():
    import re

    from ehra.params import PLAUSIBLE

    text = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text()
    rows = dict((m[1], (float(m[2]), float(m[3]))) for m in re.finditer(r"^\| `(\w+\.\w+)` \| (\S+) \| (\S+) \|$",
                                                                       text.split("## 7. Plausibility bounds")[1], re.M))
    assert rows == PLAUSIBLE
    from ehra.presets import get_preset  # every preset lies within the bounds (constructing it checks)

    get_preset("ehra-rig-v1")


@pytest.mark.parametrize("out, needle", [
    ("", "--out '': expected a folder name"),
    (".", "--out '.' is the current folder or one above it"),
    ("..", "--out '..' is the current folder or one above it"),
], ids=["empty", "dot", "dotdot"])
def test_out_that_is_empty_or_the_current_folder_is_refused(tmp_path, monkeypatch, capsys, out, needle):
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    for cmd in (["excite", "--duration", "3"], ["run", "--duration", "1", "--no-plots"]):
        rc = _cli(*cmd, "--out", out)
        err = capsys.readouterr().err
        assert rc == 2 and needle in err and "Traceback" not in err, err
    assert sorted(os.listdir(tmp_path)) == ["here"] and os.listdir(tmp_path / "here") == []


def test_a_read_only_out_folder_is_not_replaced(tmp_path, capsys):
    out = tmp_path / "o"
    assert _cli("excite", "--out", out, "--duration", "3") == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    out.chmod(0o555)
    try:
        rc = _cli("excite", "--out", out, "--duration", "3", "--f-max", "4")
        err = capsys.readouterr().err
    finally:
        out.chmod(0o755)
    assert rc == 2 and "is a read-only folder" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before and _tmp_siblings(out) == []


def test_a_folder_given_as_an_input_file_is_named_a_folder(tmp_path, capsys):
    d = tmp_path / "adir"
    d.mkdir()
    for args, what in [(["run", "--config", d], "config file"), (["run", "--gains", d], "config file"),
                       (["identify", d, "--params", "actuator.inertia"], "record")]:
        rc = _cli(*args, "--out", tmp_path / "o")
        err = capsys.readouterr().err
        assert rc == 2 and f"{what} {str(d)!r} is a folder: expected a file" in err, err
    assert not (tmp_path / "o").exists()


def test_a_huge_config_file_is_refused_before_it_is_parsed(tmp_path, capsys):
    from ehra.config import MAX_BYTES

    p = tmp_path / "huge.toml"
    with open(p, "w") as fh:  # valid TOML, over the size limit: refused by its size, not parsed
        fh.write("# " + "x" * (MAX_BYTES + 10) + "\n")
    rc = _cli("run", "--config", p, "--out", tmp_path / "o")
    err = capsys.readouterr().err
    assert rc == 2 and "MiB: expected at most 8 MiB" in err, err


_COMPILE_ONE = """
import signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a file-size limit: the write fails (EFBIG) instead of a kill
from ehra._cache import enable_compilation_cache
enable_compilation_cache(sys.argv[1])
import jax, jax.numpy as jnp
print(float(jax.jit(lambda x: jnp.sin(x) * 3.0 + jnp.cos(2.0 * x))(jnp.arange(7.0)).sum()))
"""


@pytest.mark.filterwarnings("ignore:os.fork")
def test_a_cache_write_cut_short_leaves_no_truncated_entry(tmp_path):
    """Under a file-size limit JAX's cache entry cannot be written whole; ehra's atomic
    cache writes leave no entry then, so the next run reads nothing broken (and does not
    warn about a cache entry it cannot read)."""
    cache = tmp_path / "cache"
    cmd = [PY, "-c", _COMPILE_ONE, str(cache)]
    first = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300, preexec_fn=_fsize_limit(2000))
    assert first.returncode == 0, first.stderr
    assert [p.name for p in cache.iterdir() if p.name.endswith("-cache") and p.stat().st_size <= 2000] == []
    assert [p.name for p in cache.iterdir() if ".ehra-tmp-" in p.name] == []
    second = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0 and second.stdout == first.stdout, second.stderr
    assert "Error reading persistent compilation cache" not in second.stderr, second.stderr


def test_a_sweep_linspace_with_a_billion_points_is_refused_before_allocating(tmp_path, capsys):
    from ehra.studies.sweep.parse import MAX_AXIS_POINTS

    items = AXIS_J.replace("values = [0.1, 0.12]", "linspace = [0.1, 0.2, 1000000000]")
    rc = _cli("sweep", _study_file(tmp_path, items=items), "--out", tmp_path / "o")
    err = capsys.readouterr().err
    assert rc == 2 and "linspace[2]" in err and f"{MAX_AXIS_POINTS}" in err, err
    assert not (tmp_path / "o").exists()


def test_a_csv_reference_with_a_million_rows_is_refused_while_it_is_read(tmp_path, capsys):
    from ehra.references import MAX_CSV_ROWS

    p = tmp_path / "ref.csv"
    n = 1_000_000
    t = [f"{i * 1e-4:.4f},0.0" for i in range(n)]
    p.write_text("time,angle\n" + "\n".join(t) + "\n")
    rc = _cli("run", "--set", "reference.kind='csv'", "--set", f"reference.path='{p}'", "--duration", "1",
              "--out", tmp_path / "o", "--no-plots")
    err = capsys.readouterr().err
    assert rc == 2 and f"more than {MAX_CSV_ROWS} samples" in err, err
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- ehra ablation


@pytest.fixture
def fake_ablation_batches(monkeypatch):
    """``run_batch_rows`` replaced by rows computed from (case, variant, seed) at once:
    the output contract is under test here, not IBSOC. ``calls`` lists the pairs run;
    ``fail_at`` (a number of calls) makes that call raise ``fail_with``."""
    import zlib

    from ehra.studies import fair

    state = {"calls": [], "fail_at": None, "fail_with": KeyboardInterrupt}

    def fake(rig, controller, reference, disturbance, seeds, gain_list, study, *, case, labels, label_key):
        if state["fail_at"] is not None and len(state["calls"]) == state["fail_at"]:
            raise state["fail_with"]()
        state["calls"].append((case, labels[0]))
        rows = []
        for i, s in enumerate(seeds):
            h = zlib.crc32(f"{case}/{labels[0]}/{int(s)}".encode()) / 2**32
            rows.append({"case": case, label_key: labels[0], "scenario": i, "seed": int(s), "status": "ok",
                         "reason": "", "rmse_rad": 1e-3 * (1 + h), "nare_pct": 1 + h})
        return rows

    monkeypatch.setattr(fair, "run_batch_rows", fake)
    return state


_ABL = ["ablation", "--seeds", "2", "--duration", "1", "--variants", "full,plain,-dob,+dob", "--quiet"]


def test_ablation_out_is_checked_before_any_work(tmp_path, capsys, fake_ablation_batches):
    f = tmp_path / "file"
    f.write_text("x")
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("x")
    for out, needle in ((f, "is a file"), (foreign, "holds files that ehra did not write")):
        assert _cli(*_ABL, "--out", out) == 2
        assert needle in capsys.readouterr().err
    assert fake_ablation_batches["calls"] == [] and (foreign / "thesis.tex").read_text() == "x"


def test_ablation_is_atomic_keeps_the_previous_output_and_resumes(tmp_path, capsys, fake_ablation_batches):
    from ehra.cli.ablation import partial_dir

    out = tmp_path / "abl"
    assert _cli(*_ABL, "--out", out) == 0
    _assert_complete(out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    n_pairs = len(fake_ablation_batches["calls"])
    assert n_pairs == 5 * 4 and not partial_dir(out).exists()  # 5 cases x 4 variants
    # a second run with other seeds, interrupted after 7 pairs: the previous output stays whole
    fake_ablation_batches.update(calls=[], fail_at=7)
    args = [a if a != "2" else "3" for a in _ABL]
    assert _cli(*args, "--out", out) == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _tmp_siblings(out) == [partial_dir(out)]  # no temporary output folder, the finished pairs
    assert len(list(partial_dir(out).glob("*.parquet"))) == 7
    # the same command again: only the 13 missing pairs are simulated; the result equals a fresh run's
    fake_ablation_batches.update(calls=[], fail_at=None)
    assert _cli(*args, "--out", out) == 0
    assert len(fake_ablation_batches["calls"]) == n_pairs - 7
    _assert_complete(out)
    resumed = pd.read_csv(out / "ablation_runs.csv")
    fresh = tmp_path / "fresh"
    assert _cli(*args, "--out", fresh) == 0
    pd.testing.assert_frame_equal(resumed, pd.read_csv(fresh / "ablation_runs.csv"))
    assert (out / "ablation.md").read_text() == (fresh / "ablation.md").read_text()
    assert not partial_dir(out).exists()


def test_ablation_failing_while_writing_leaves_the_previous_output(tmp_path, capsys, fake_ablation_batches,
                                                                    monkeypatch):
    from ehra import _atomic as atomic

    out = tmp_path / "abl"
    assert _cli(*_ABL, "--out", out) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = atomic.write_text

    def full_disk(path, text):
        if Path(path).name == "ablation.md":
            raise OSError(28, "No space left on device", str(path))
        return real(path, text)

    monkeypatch.setattr(atomic, "write_text", full_disk)
    assert _cli(*_ABL, "--out", out) == 2
    err = capsys.readouterr().err
    assert "no space left" in err and "previous output" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    from ehra.cli.ablation import partial_dir

    assert _tmp_siblings(out) == [partial_dir(out)]  # the simulated pairs, for the rerun


# --------------------------------------------------------------------------- interrupts


def test_an_interrupt_arriving_while_the_redelivery_hook_runs_is_scheduled_again():
    """The redelivery itself can be late on a busy machine: an interrupt that arrives
    while the hook still runs (raised there it would be swallowed again, "Exception
    ignored in sys.unraisablehook", and the run would finish with exit 0) is not raised
    in the hook but delivered once the hook has returned."""
    from ehra import _interrupt

    previous = signal.signal(signal.SIGINT, _interrupt._on_sigint)
    try:
        _interrupt._state["in_hook"] += 1
        try:
            _interrupt._on_sigint(signal.SIGINT, None)  # no exception inside the hook
            time.sleep(5 * _interrupt.REDELIVER_DELAY_S)  # still inside: nothing delivered yet
        finally:
            _interrupt._state["in_hook"] -= 1
        with pytest.raises(KeyboardInterrupt):
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:  # the hook has returned: the interrupt arrives
                time.sleep(0.001)
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_interrupt_swallowed_by_a_gc_callback_is_delivered_again(monkeypatch, capsys):
    """JAX's ``_xla_gc_callback`` runs inside the garbage collector, where Python cannot
    raise; a Ctrl-C that lands there was printed as "Exception ignored in ..." and lost
    (the run finished and exited 0). The CLI delivers it again: exit 130."""
    import gc
    import types

    from ehra import cli

    def swallowing_callback(phase, info, _fired=[]):
        if not _fired:
            _fired.append(1)
            raise KeyboardInterrupt  # what a SIGINT arriving inside the callback does

    def entry(args):
        gc.callbacks.append(swallowing_callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(swallowing_callback)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # the rest of a long run
            time.sleep(0.01)
        return 0

    mod = types.ModuleType("ehra_test_gc")
    mod.configure = lambda p: None
    mod.main = entry
    monkeypatch.setitem(sys.modules, "ehra_test_gc", mod)
    monkeypatch.setitem(cli.COMMANDS, "gcrun", ("ehra_test_gc", "a run whose interrupt lands in a gc callback"))
    # an interactive process: Python's SIGINT handler in force (a suite started in the
    # background, `nohup ... &`, inherits SIGINT ignored, and interrupt_main then does nothing)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        t0 = time.monotonic()
        code = cli.main(["gcrun"])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert code == 130
    assert time.monotonic() - t0 < 4.0  # interrupted, not finished (a bound, not a timing)
    assert capsys.readouterr().err.strip().endswith("ehra gcrun: interrupted")


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Python installs its KeyboardInterrupt handler then


_STRESS = [
    ["run", "--duration", "2", "--no-plots"],
    ["run", "--duration", "1", "--plant", "design", "--no-plots"],
    ["excite", "--duration", "30", "--f-max", "50"],
    ["excite", "--duration", "5", "--kind", "steps", "--target", "pump"],
    ["presets", "--show", "ehra-rig-v1"],
]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:os.fork")
def test_ctrl_c_at_random_times_is_never_lost_and_never_crashes(tmp_path):
    """50 Ctrl-C trials at random times (0-2.5 s after JAX starts to load: while JAX,
    SciPy and the subcommand are imported, while compiling, simulating or writing)
    across subcommands. Each interrupt
    that reaches a running process ends it with 130 and "interrupted" (or the command
    had finished: exit 0 before the signal); never a lost interrupt (exit 0 after it), a
    crash (SIGSEGV, 139) or a traceback, and the output folder is absent or complete."""
    import random
    from concurrent.futures import ThreadPoolExecutor

    rng = random.Random(27)
    trials = [(i, _STRESS[i % len(_STRESS)], rng.uniform(0.0, 2.5)) for i in range(50)]

    def one(trial):
        i, args, delay = trial
        out = tmp_path / f"o{i}"
        cmd = args + (["--out", str(out)] if args[0] != "presets" else [])
        proc = _popen(cmd, preexec_fn=_default_sigint)
        maps = Path(f"/proc/{proc.pid}/maps")
        # the window starts once ehra runs (JAX's extension loads, from ehra/__init__): a
        # Ctrl-C during Python's own start-up (site, runpy; the first ~0.2 s) is Python's
        _wait_for(lambda: maps.exists() and "jaxlib" in maps.read_text(errors="replace"), proc, timeout=60)
        time.sleep(delay)
        running = proc.poll() is None
        if running:
            proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            return i, args, delay, "hang", ""
        rc = proc.returncode
        if "Traceback" in err:
            return i, args, delay, "traceback", err[-2000:]
        if rc == 130 and "interrupted" in err:
            verdict = "interrupted"
        elif rc == 0 and not running:
            verdict = "finished first"
        elif rc == 0:
            verdict = "lost"
        else:
            verdict = f"crash rc={rc}"
        if out.exists():
            _assert_complete(out)
        return i, args, delay, verdict, err[-500:]

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(one, trials))
    bad = [r for r in results if r[3] not in ("interrupted", "finished first")]
    assert bad == [], "\n\n".join(f"{r[:4]}: {r[4]}" for r in bad)
    assert sum(r[3] == "interrupted" for r in results) >= 25  # most trials did interrupt a running command


def test_a_study_whose_first_chunk_cannot_be_written_says_nothing_was_kept(tmp_path, capsys, monkeypatch):
    """A file-size limit on the first chunk: the folder is removed (a failed start leaves
    nothing), and the message says so instead of "the finished chunks are kept"."""
    import errno

    import pyarrow.parquet as pq

    real = pq.write_table

    def efbig(table, where, *a, **k):
        if "chunk-" not in str(where):
            return real(table, where, *a, **k)
        raise OSError(errno.EFBIG, "File too large", str(where))

    monkeypatch.setattr(pq, "write_table", efbig)
    out = tmp_path / "mc"
    items = '[[param]]\nname = "J"\npath = "rig.actuator.inertia"\nop = "scale"\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n'
    rc = _cli("montecarlo", _study_file(tmp_path, kind="montecarlo", count="n = 2", items=items), "--out", out,
              "--no-progress", "--jobs", "1")
    err = capsys.readouterr().err
    assert rc == 2 and "file too large" in err and "no chunk had finished: nothing was left" in err, err
    assert "kept" not in err and not out.exists()


def test_the_fault_table_script_runs_its_cases():
    """scripts/fault_table.py (the re-run of issue 27's table, docs/security.md): unique
    case ids, and two of its cases re-run through the `ehra` command, both fixed."""
    import importlib.util
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "fault_table.py"
    spec = importlib.util.spec_from_file_location("fault_table", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ids = [c[0] for c in mod.CASES]
    assert len(ids) == len(set(ids)) >= 30
    out = subprocess.run([sys.executable, str(script), "--only", "S3,T9"], capture_output=True, text=True,
                         timeout=300, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 cases re-run: fixed 2, data loss 0, silent wrong 0, hang/crash 0, traceback 0, unclear 0" in out.stdout
