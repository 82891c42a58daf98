"""ehra's speed figures, measured against compiled C in the same run.

    python benchmarks/run.py [--quick] [--json FILE] [--only NAME ...]

Prints every figure with the machine and the versions, and writes them as one JSON
object (figure name -> number, plus ``meta`` and ``notes``) with ``--json``. The C
reference of benchmark P0 (``../shared/bench-reference/p0.c``) is built with gcc into a
temporary directory and timed interleaved with ehra, so that every ratio compares the
two under the same machine load. ``--quick`` shortens every horizon (the ratios keep
their meaning; the absolute figures do not) and skips the slowest anchors.

Figures (``docs/performance.md`` has the anchors and what limits each one):

====================== ==============================================================
p0_single_s            one 100-s P0 run through ``ehra.sim.simulate``, after compile,
                       median of >= 5 (full-rate signals stored)
p0_compile_s           first call minus a steady call (trace + XLA compile)
p0_single_vs_c         median over the repetitions of ehra / C, each pair timed back
                       to back
p0_batch1000_s         1000 runs (TL uniform in [10, 30] N m), ``simulate_batch``,
                       scores and final states only, in ``--batch-procs`` processes
p0_batch1000_vs_c1t    over the C one-thread batch (the C loop over scenarios)
p0_batch_vs_jax_minimal
                       ``simulate_batch`` (P0, 1000 load torques, scores and final
                       states only) over ``../shared/bench-reference/p0_jax_vmap.py``
                       (plain JAX, vmap over the load torque, XLA's default flags, its
                       own process), same horizon and batch, timed interleaved
                       (``p0_batch_float32_vs_jax_minimal``: the same with
                       ``dtype="float32"``, no target)
p0_batch_whole_call_vs_jax_minimal
                       the whole ``simulate_batch`` call for P0, 1000 x 1 s, the batch
                       set up in the call (``p0.run_batch``: the rig family built,
                       checked, stacked; scores and final states only), over the
                       yardstick's call, same horizon and batch, timed interleaved
p0_batch_setup_share   the part of that call outside the compiled loop (set-up before
                       ``ehra.sim.loop.run_batch``, the result after it) over the call
p0_batch1000_peak_rss_gb
                       peak resident memory of a child process that runs the P0 batch
                       of 1000 (scores and final states only) once, compile included
montecarlo10k_s        ``benchmarks/montecarlo10k.py --jobs 2`` (10,000 IBSOC scenarios
                       of 20 s, hifi plant, rig-tolerance draws); ``--quick``: 500
                       scenarios, extrapolated to 10,000 (stated in the notes)
montecarlo10k_substeps5_s
                       the same with ``rig.control.substeps = 5`` (RK4 x 5, the setting
                       offered for Monte Carlo and tuning; docs/performance.md)
ibsoc_hifi_single_s    IBSOC on ``ehra-rig-v1``, hifi plant, 100-s sinusoidal case with
                       the study's disturbances, after compile, median of 3
reproduce_cold_s       ``ehra reproduce`` in a subprocess with an empty compilation cache
reproduce_warm_s       the same again with the cache the cold run filled
python_control_vs_ehra P0 in python-control (10 s, x10) over ``p0_single_s``
ibsoc_c_us_per_step    the exported IBSOC step (``ehra export-controller``, float64 C,
                       gcc -O2) per call, best of 5 passes over 20,000 steps
                       (``benchmarks/controller_c.py``: every controller, state and code
                       size, the JAX step for comparison; ``<name>_c_us_per_step``)
====================== ==============================================================
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402

import p0  # noqa: E402

TARGETS = {
    "p0_single_vs_c": 2.0,
    "p0_batch1000_vs_c1t": 0.25,
    "p0_batch_vs_jax_minimal": 1.3,
    "p0_batch_whole_call_vs_jax_minimal": 1.5,
    "p0_batch_setup_share": 0.10,
    "p0_batch1000_peak_rss_gb": 0.5,
    "montecarlo10k_s": 240.0,
    "montecarlo10k_substeps5_s": 240.0,
    "ibsoc_hifi_single_s": 0.3,
    "p0_compile_s": 3.0,
    "reproduce_cold_s": 30.0,
    "ibsoc_c_us_per_step": 2.0,
}
ANCHORS = {
    "p0_single_s": "C -O2 0.041 s, numba 0.038 s, plain jax scan 0.10 s",
    "p0_batch1000_s": "C 1 thread 46 s, C SIMD 7.4 s (1 core) / 4.5 s (2), jax vmap 11.8 s",
    "python_control_vs_ehra": "python-control 13.5 s per 100-s run",
}
FIGURES = (
    "p0_single",
    "p0_batch",
    "p0_jax",
    "p0_whole",
    "p0_rss",
    "montecarlo",
    "ibsoc",
    "python_control",
    "reproduce",
    "controller_c",
)


# ---------------------------------------------------------------------------
# machine and versions
# ---------------------------------------------------------------------------


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(mod: str) -> str:
    try:
        return __import__(mod).__version__
    except Exception:
        return "missing"


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def machine_info() -> dict:
    import jax
    import jaxlib

    import ehra

    gcc = "missing"
    if shutil.which("gcc"):
        gcc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "ehra": ehra.__version__,
        "git_commit": _git_commit(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "jax_backend": jax.default_backend(),
        "numpy": np.__version__,
        "control": _version("control"),
        "gcc": gcc,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "loadavg_start": list(os.getloadavg()),
    }


# ---------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------


def _timed(fn):
    t0 = time.perf_counter()
    c0 = time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def fig_p0_single(exe, workdir, horizon: float, reps: int, out: dict, notes: dict):
    """P0 single run: compile, steady time, ratio to C, and the trajectory check."""
    wall_first, _, res = _timed(lambda: p0.run_single(horizon))
    ref = p0.c_trajectory(exe, workdir, horizon)
    diff = float(np.max(np.abs(res.signals["theta"] - ref["theta"][:-1])))
    e_wall, e_cpu, c_wall, c_cpu, ratios = [], [], [], [], []
    for _ in range(reps):
        w, c, _res = _timed(lambda: p0.run_single(horizon))
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cw = p0.run_c(exe, "single", horizon, 1)["times_s"][0]
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        e_wall.append(w)
        e_cpu.append(c)
        c_wall.append(cw)
        c_cpu.append((ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime))
        ratios.append(w / cw)
    steady = statistics.median(e_wall)
    out["p0_single_s"] = steady
    out["p0_single_cpu_s"] = statistics.median(e_cpu)
    out["p0_single_min_s"] = min(e_wall)
    out["c_single_s"] = statistics.median(c_wall)
    out["c_single_min_s"] = min(c_wall)
    out["c_single_cpu_s"] = statistics.median(c_cpu)  # whole process, start-up included
    out["p0_single_vs_c_cpu"] = out["p0_single_cpu_s"] / out["c_single_cpu_s"]
    out["p0_compile_s"] = wall_first - steady
    out["p0_single_vs_c"] = statistics.median(ratios)
    out["p0_single_vs_c_min"] = min(e_wall) / min(c_wall)
    out["p0_max_angle_diff_rad"] = diff
    notes["p0_single"] = f"{reps} interleaved repetitions of a {horizon:g}-s run; trajectory max |dtheta| vs C {diff:.2e} rad"
    if diff >= 1e-9:
        notes["p0_single"] += " (ABOVE the 1e-9 rad tolerance)"


def _batch_worker(n_procs: int, tl, horizon: float) -> float:
    """Time one P0 batch split over ``n_procs`` processes (each compiles first, then all
    start together); returns the wall time of the slowest."""
    if n_procs <= 1:
        p0.run_batch(tl, horizon)  # compile (the batch size is part of the program) and warm up
        w, _, _ = _timed(lambda: p0.run_batch(tl, horizon))
        return w
    chunks = np.array_split(np.asarray(tl), n_procs)
    procs = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, ch in enumerate(chunks):
            f = Path(tmp) / f"tl{i}.npy"
            np.save(f, ch)
            procs.append(
                subprocess.Popen(
                    [sys.executable, str(HERE / "run.py"), "--_batch-worker", str(f), repr(horizon)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                )
            )
        for p in procs:  # wait until every worker has compiled
            line = p.stdout.readline()
            if line.strip() != "ready":
                raise RuntimeError(f"batch worker failed to start: {line!r}")
        t0 = time.perf_counter()
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        for p in procs:
            p.stdout.readline()
            p.wait()
        return time.perf_counter() - t0


def _worker_main(tl_file: str, horizon: float) -> int:
    tl = np.load(tl_file)
    p0.run_batch(tl, horizon)  # compile + warm
    print("ready", flush=True)
    sys.stdin.readline()
    w, _, _ = _timed(lambda: p0.run_batch(tl, horizon))
    print(f"{w:.6f}", flush=True)
    return 0


def fig_p0_batch(exe, workdir, n: int, horizon: float, n_procs: int, c_n: int, out: dict, notes: dict):
    tl = p0.batch_torques(n)
    wall = _batch_worker(n_procs, tl, horizon)
    if n_procs > 1:
        out["p0_batch1000_1proc_s"] = _batch_worker(1, tl, horizon)
    tl_file = Path(workdir) / "tl.bin"
    tl[:c_n].astype(np.float64).tofile(tl_file)
    c = p0.run_c(exe, "batch", horizon, 1, tl_file=tl_file)
    c_total = c["times_s"][0] * n / c_n
    out["p0_batch1000_s"] = wall
    out["c_batch1000_1t_s"] = c_total
    out["p0_batch1000_vs_c1t"] = wall / c_total
    notes["p0_batch"] = (
        f"{n} runs of {horizon:g} s in {n_procs} process(es); C one-thread batch timed on {c_n} "
        f"scenarios and scaled to {n} (the C batch is a plain loop over scenarios)"
    )


def _default_xla_env() -> dict:
    """The environment without the XLA option ``ehra.configure_xla_cpu`` adds (``p0`` calls it) (the yardstick runs
    with XLA's default flags, as written)."""
    from ehra._cache import _SMALL_LOOP_OPTION

    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if _SMALL_LOOP_OPTION not in f]
    env["XLA_FLAGS"] = " ".join(flags)
    if not env["XLA_FLAGS"]:
        env.pop("XLA_FLAGS")
    return env


def _yardstick(script, horizon: float, n: int, env) -> float:
    """The median of the yardstick's 3 timed calls, in its own process."""
    proc = subprocess.run([sys.executable, str(script), repr(horizon), str(n)], env=env,
                          capture_output=True, text=True, check=True)
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    return statistics.median(json.loads(line[len("RESULT "):])["times_s"])


def fig_p0_jax(n: int, horizon: float, reps: int, out: dict, notes: dict):
    """ehra's batch against the plain-JAX yardstick, interleaved: one ehra measurement
    (median of 3 calls), one yardstick process (median of its 3 calls), ..."""
    script = p0.SHARED / "bench-reference" / "p0_jax_vmap.py"
    if not script.is_file():
        out["p0_batch_vs_jax_minimal"] = None
        notes["p0_jax"] = f"missing: {script}"
        return
    tl = p0.batch_torques(n)
    rigs = p0.rig(tl)  # the rig family, built beforehand
    p0.run_batch(tl, horizon, rigs=rigs)  # compile
    p0.run_batch(tl, horizon, rigs=rigs, dtype="float32")
    env = _default_xla_env()
    e_med, j_med, ratios, r32 = [], [], [], []
    for _ in range(reps):
        e = statistics.median(_timed(lambda: p0.run_batch(tl, horizon, rigs=rigs))[0] for _ in range(3))
        e32 = statistics.median(
            _timed(lambda: p0.run_batch(tl, horizon, rigs=rigs, dtype="float32"))[0] for _ in range(3))
        j = _yardstick(script, horizon, n, env)
        e_med.append(e)
        j_med.append(j)
        ratios.append(e / j)
        r32.append(e32 / j)
    out["p0_batch_jax_ehra_s"] = statistics.median(e_med)
    # the optional float32 batch (simulate_batch(dtype="float32")) against the same
    # float64 yardstick: informational, no target
    out["p0_batch_float32_vs_jax_minimal"] = statistics.median(r32)
    out["p0_batch_jax_minimal_s"] = statistics.median(j_med)
    out["p0_batch_vs_jax_minimal"] = statistics.median(ratios)
    notes["p0_jax"] = (
        f"{n} scenarios x {horizon:g} s, {reps} interleaved rounds (ehra: median of 3 calls of simulate_batch "
        f"with scores and final states only, the rig family built beforehand; yardstick: p0_jax_vmap.py in its own "
        f"process, XLA default flags, median of its 3 calls); ratio = median over rounds"
    )


def fig_p0_whole(n: int, horizon: float, reps: int, out: dict, notes: dict):
    """The whole batch call (set-up included) against the yardstick, interleaved rounds
    (ehra: median of 3 calls; the time inside ``run_batch`` recorded for each)."""
    import ehra.sim as sim

    script = p0.SHARED / "bench-reference" / "p0_jax_vmap.py"
    if not script.is_file():
        out["p0_batch_whole_call_vs_jax_minimal"] = out["p0_batch_setup_share"] = None
        notes["p0_whole"] = f"missing: {script}"
        return
    tl = p0.batch_torques(n)
    loop_s = []
    run_batch = sim.run_batch

    def timed_loop(*a, **k):
        t0 = time.perf_counter()
        res = run_batch(*a, **k)
        loop_s.append(time.perf_counter() - t0)
        return res

    env = _default_xla_env()
    sim.run_batch = timed_loop  # the name simulate_batch calls
    try:
        p0.run_batch(tl, horizon)  # compile
        rounds: dict = {"p0_batch_whole_call_s": [], "p0_batch_whole_call_jax_minimal_s": [],
                        "p0_batch_whole_call_vs_jax_minimal": [], "p0_batch_setup_share": []}
        for _ in range(reps):
            calls = []
            for _ in range(3):
                w, _, _ = _timed(lambda: p0.run_batch(tl, horizon))
                calls.append((w, loop_s[-1]))
            w, loop = sorted(calls)[1]
            j = _yardstick(script, horizon, n, env)
            for k, v in zip(rounds, (w, j, w / j, (w - loop) / w)):
                rounds[k].append(v)
    finally:
        sim.run_batch = run_batch
    out.update({k: statistics.median(v) for k, v in rounds.items()})
    notes["p0_whole"] = (
        f"{n} scenarios x {horizon:g} s, {reps} interleaved rounds; ehra: median of 3 whole calls of p0.run_batch "
        f"(one rig whose load torque is the array of the {n} torques, built and checked in the call; "
        f"simulate_batch with scores and final states only), set-up share = (call - time in run_batch) / call; "
        f"yardstick: p0_jax_vmap.py in its own process, median of its 3 calls; ratios = medians over rounds"
    )


def _rss_worker_main(n: int, horizon: float) -> int:
    tl = p0.batch_torques(n)
    t0 = time.perf_counter()
    res = p0.run_batch(tl, horizon)
    wall = time.perf_counter() - t0
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"peak_rss_gb": rss_kb / 1024**2, "wall_s": wall,
                      "final_theta_0": float(res.final_state[0, 0])}), flush=True)
    return 0


def fig_p0_rss(n: int, horizon: float, out: dict, notes: dict):
    proc = subprocess.run([sys.executable, str(HERE / "run.py"), "--_rss-worker", str(n), repr(horizon)],
                          capture_output=True, text=True, check=True)
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    out["p0_batch1000_peak_rss_gb"] = res["peak_rss_gb"]
    out["p0_batch1000_rss_run_s"] = res["wall_s"]
    notes["p0_rss"] = (
        f"peak RSS (ru_maxrss) of a child process running {n} x {horizon:g} s P0 once (scores and final "
        f"states only; Python, JAX and the compile included): {res['peak_rss_gb']:.3f} GB in {res['wall_s']:.1f} s"
    )


def fig_montecarlo(quick: bool, jobs: int, out: dict, notes: dict):
    """``montecarlo10k_s`` at the rig's integrator (RK4 x 10) and
    ``montecarlo10k_substeps5_s`` at the cheaper setting offered for Monte Carlo and tuning
    (``rig.control.substeps = 5``; its accuracy table in docs/performance.md)."""
    n = 500 if quick else 10_000
    for key, extra in (("montecarlo10k", []), ("montecarlo10k_substeps5", ["--substeps", "5"])):
        cmd = [sys.executable, str(HERE / "montecarlo10k.py"), "--n", str(n), "--jobs", str(jobs), *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            out[f"{key}_s"] = None
            notes[key] = f"failed (rc {proc.returncode}): {proc.stderr.strip()[-400:]}"
            continue
        res = json.loads(proc.stdout[proc.stdout.index("{"):])
        out[f"{key}_s"] = res["montecarlo10k_s"]
        out[f"{key}_cpu_s_per_scenario"] = res["cpu_s_per_scenario"]
        # the CPU-time model (start-up and compilations once per worker, then the steady cost
        # per scenario): what an otherwise idle machine needs; no target of its own
        out[f"{key}_idle_model_s"] = res.get("idle_model_10k_s")
        notes[key] = (
            f"`montecarlo10k.py --n {n} --jobs {jobs}{' ' + ' '.join(extra) if extra else ''}`: {res['how']}; "
            f"measured {res['measured_s']} s for {n}, {res['failed_runs']} failed runs, chunk size {res['chunk_size']}"
            + (" (QUICK: extrapolated from 500 scenarios)" if quick else "")
            + (f"; idle model: {res['idle_model_how']}" if res.get("idle_model_how") else "")
        )


def fig_ibsoc(horizon: float, out: dict, notes: dict):
    from ehra.controllers import get_controller, list_controllers
    from ehra.sim import simulate

    if "ibsoc" not in list_controllers():
        out["ibsoc_hifi_single_s"] = None
        notes["ibsoc"] = "missing: controller 'ibsoc' is not registered (controllers/backstepping.py)"
        return
    get_controller("ibsoc")

    def go():
        return simulate("ehra-rig-v1", "ibsoc", "sinusoidal", "paper", plant="hifi", duration=horizon)

    first, _, _ = _timed(go)
    walls = [_timed(go)[0] for _ in range(3)]
    out["ibsoc_hifi_single_s"] = statistics.median(walls)
    out["ibsoc_compile_s"] = first - out["ibsoc_hifi_single_s"]
    notes["ibsoc"] = f"{horizon:g}-s sinusoidal case, paper disturbances (noise on), hifi plant, median of 3"


def fig_python_control(horizon: float, out: dict, notes: dict):
    try:
        import pyctrl_p0
    except ImportError as exc:  # pragma: no cover
        out["python_control_vs_ehra"] = None
        notes["python_control"] = f"missing: {exc}"
        return
    _, wall = pyctrl_p0.run(horizon)
    per_100 = wall * (100.0 / horizon)
    out["python_control_100s_est_s"] = per_100
    base = out.get("p0_single_s_100")
    if base is None:
        out["python_control_vs_ehra"] = None
        notes["python_control"] = "missing: needs p0_single_s"
        return
    out["python_control_vs_ehra"] = per_100 / base
    notes["python_control"] = f"python-control P0 run for {horizon:g} s, scaled to 100 s"


def fig_controller_c(quick: bool, out: dict, notes: dict):
    import controller_c

    try:
        figs = controller_c.measure(None, 5000 if quick else 20000, 5, with_jax=not quick)
    except SystemExit as exc:
        out["ibsoc_c_us_per_step"] = None
        notes["controller_c"] = f"missing: {exc}"
        return
    for name, f in figs.items():
        out[f"{name}_c_us_per_step"] = f["c_us_per_step"]
        out[f"{name}_c_state_bytes"] = f["state_bytes"]
        if "jax_scan_us" in f:
            out[f"{name}_jax_scan_us_per_step"] = f["jax_scan_us"]
    notes["controller_c"] = "benchmarks/controller_c.py: float64 C, gcc -O2, synthetic inputs" + (
        " (quick: 5,000 steps, no JAX)" if quick else "")


def _ehra_cmd() -> list[str]:
    return [sys.executable, "-m", "ehra.cli"]


def fig_reproduce(workdir, quick: bool, out: dict, notes: dict):
    from ehra.cli import _load

    if _load("reproduce") is None:
        out["reproduce_cold_s"] = None
        notes["reproduce"] = "missing: `ehra reproduce` is not available (ehra.studies.reproduce)"
        return
    cache = Path(workdir) / "jaxcache"
    cache.mkdir()
    env = dict(os.environ, EHRA_CACHE_DIR=str(cache))
    cmd = _ehra_cmd() + ["reproduce", "--out", str(Path(workdir) / "repro"), "--cache-dir", str(cache), "--quiet"]
    if quick:
        cmd += ["--duration", "5"]
    times = []
    for label in ("cold", "warm"):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
        times.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            out[f"reproduce_{label}_s"] = None
            notes["reproduce"] = f"failed ({label}, rc {proc.returncode}): {proc.stderr.strip()[-400:]}"
            return
    out["reproduce_cold_s"], out["reproduce_warm_s"] = times
    n_files = sum(1 for _ in cache.rglob("*") if _.is_file())
    notes["reproduce"] = (
        f"`{' '.join(cmd[3:])}` twice; cold: empty cache dir, warm: the {n_files} cache entries of the cold run"
        + (" (quick: --duration 5)" if quick else "")
    )


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------


def _fmt(v) -> str:
    if v is None:
        return "missing"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def report(figs: dict, notes: dict, meta: dict) -> str:
    lines = ["ehra benchmarks", "=" * 15]
    for k in ("cpu", "cores", "platform", "python", "ehra", "git_commit", "jax", "jaxlib", "numpy", "control", "gcc"):
        lines.append(f"{k:>12}: {meta.get(k)}")
    lines.append(f"{'load':>12}: {meta.get('loadavg_start')} -> {meta.get('loadavg_end')} (1/5/15-min load averages)")
    lines.append(f"{'mode':>12}: {'quick' if meta.get('quick') else 'full'}")
    lines.append("")
    lines.append(f"{'figure':<36} {'value':>10}  {'target':>8}  status")
    for k, v in figs.items():
        tgt = TARGETS.get(k)
        status = ""
        if tgt is not None:
            status = "missing" if v is None else ("met" if v <= tgt else "NOT met")
        lines.append(f"{k:<36} {_fmt(v):>10}  {_fmt(tgt) if tgt else '':>8}  {status}")
    for k, tgt in TARGETS.items():  # the whole table: a target not measured in this run says so
        if k not in figs:
            lines.append(f"{k:<36} {'-':>10}  {_fmt(tgt):>8}  not measured (--only)")
    lines.append("")
    for k, v in notes.items():
        lines.append(f"- {k}: {v}")
    for k, v in ANCHORS.items():
        lines.append(f"- anchor {k}: {v}")
    return "\n".join(lines)


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--_batch-worker":
        return _worker_main(argv[1], float(argv[2]))
    if argv and argv[0] == "--_rss-worker":
        return _rss_worker_main(int(argv[1]), float(argv[2]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short horizons and small batches (ratios only)")
    ap.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    ap.add_argument("--only", nargs="+", choices=FIGURES, help="measure only these groups")
    ap.add_argument("--reps", type=int, default=None, help="repetitions of the single run (default 7, quick 5)")
    ap.add_argument("--batch-procs", type=int, default=min(2, os.cpu_count() or 1),
                    help="processes for the batch figure (default: 2, the cores of the reference machine)")
    ap.add_argument("--c-batch-n", type=int, default=None,
                    help="scenarios of the timed C batch, scaled to 1000 (default 1000, quick 100)")
    args = ap.parse_args(argv)

    quick = args.quick
    only = set(args.only or FIGURES)
    h_single = 10.0 if quick else 100.0
    reps = args.reps or (5 if quick else 7)
    n_batch, h_batch = (1000, 2.0) if quick else (1000, 100.0)
    c_batch_n = args.c_batch_n or (100 if quick else 1000)
    meta = machine_info()
    meta["quick"] = quick
    meta["horizons_s"] = {"p0_single": h_single, "p0_batch": h_batch, "ibsoc": h_single,
                          "python_control": 1.0 if quick else 10.0}
    figs: dict = {}
    notes: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        exe = None
        try:
            exe = p0.build_c(tmp)
        except (FileNotFoundError, subprocess.CalledProcessError) as exc:
            notes["c_reference"] = f"missing: {exc}"
        if "p0_single" in only and exe is not None:
            fig_p0_single(exe, tmp, h_single, reps, figs, notes)
            figs["p0_single_s_100"] = figs["p0_single_s"] * (100.0 / h_single)
        if "p0_batch" in only and exe is not None:
            fig_p0_batch(exe, tmp, n_batch, h_batch, args.batch_procs, c_batch_n, figs, notes)
        if "p0_jax" in only:
            fig_p0_jax(1000, 1.0 if quick else 10.0, 3, figs, notes)
        if "p0_whole" in only:
            fig_p0_whole(1000, 1.0, 3 if quick else 5, figs, notes)
        if "p0_rss" in only:
            fig_p0_rss(1000, 10.0 if quick else 100.0, figs, notes)
            if quick:
                notes["p0_rss"] += " (QUICK: 10 s instead of 100 s; memory does not grow with the horizon)"
        if "montecarlo" in only:
            fig_montecarlo(quick, args.batch_procs, figs, notes)
        if "ibsoc" in only:
            fig_ibsoc(h_single, figs, notes)
        if "python_control" in only:
            fig_python_control(1.0 if quick else 10.0, figs, notes)
        if "reproduce" in only:
            fig_reproduce(tmp, quick, figs, notes)
        if "controller_c" in only:
            fig_controller_c(quick, figs, notes)
    if not quick:
        figs.pop("p0_single_s_100", None)
    meta["loadavg_end"] = list(os.getloadavg())
    print(report(figs, notes, meta))
    if args.json:
        Path(args.json).write_text(json.dumps({**figs, "meta": meta, "notes": notes, "targets": TARGETS}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
