"""Re-run the fault table of issue 27 against the installed ``ehra`` command.

    python scripts/fault_table.py              # every case, a table and the counts
    python scripts/fault_table.py --only S1,T4 # some cases

Each case is one command line (in a fresh temporary folder, with the setup it needs) and
the check of what a demanding user expects: a clear error (exit 2 naming the option or
value), an output that keeps to its limits, a previous output left intact. A case that
fails its check is counted in its issue category (data loss, silent wrong, unclear); a
case whose command prints a traceback or exits 70 counts as a traceback, one that is
killed by a signal or runs past its time limit as a hang/crash, whatever its category.
Every message is also checked for NumPy reprs (``np.float64(...)``), which count as
unclear.

The cases the script cannot re-run cheaply from a shell (interrupts at random times, an
ablation under a file-size limit, the montecarlo message under a file-size limit, a cut
compilation-cache write, the ``# reproduce:`` line of gains.toml) are listed at the end
with the test that holds each.
"""

from __future__ import annotations

import argparse
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

EHRA = [sys.executable, "-c", "import sys, ehra.cli; sys.exit(ehra.cli.main())"]  # the `ehra` command
TIMEOUT = 300
QUICK = 30.0  # a refusal of a bad input should come within this [s] (import + check)

# small valid tune settings, so that a case about tune's output folder finishes fast
TUNE_SMALL = ["--controller", "pid", "--budget", "4", "--popsize", "4", "--train-scenarios", "1",
              "--train-duration", "0.1", "--accept-duration", "0.1", "--eval-seeds", "1", "--eval-cases",
              "sinusoidal", "--eval-duration", "0.1", "--no-progress"]


SWEEP = """name = "faults"
kind = "sweep"
seed = 3
controllers = ["pid"]
repeats = 2
[base]
duration = 1.0
disturbance = "none"
[[axis]]
name = "inertia"
path = "rig.actuator.inertia"
linspace = [0.1, 0.2, 1000000000]
"""


def _log(tmp: Path) -> Path:
    """A short logged record (time, command, theta) for ``ehra identify``."""
    path = tmp / "log.csv"
    rows = ["time,command,theta"] + [f"{k * 1e-3:.3f},{10.0 if (k // 100) % 2 else -10.0},{0.0}" for k in range(400)]
    path.write_text("\n".join(rows) + "\n")
    return path


def _corrupt_fmu(tmp: Path) -> Path:
    """A zip whose one member fails its CRC."""
    path = tmp / "bad.fmu"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("modelDescription.xml", "<fmiModelDescription>" + "x" * 200 + "</fmiModelDescription>")
    data = bytearray(path.read_bytes())
    i = data.find(b"xxxx")
    data[i:i + 4] = b"yyyy"
    path.write_bytes(bytes(data))
    return path


def _map(tmp: Path) -> Path:
    """A variable map of the plant FMU (docs/interop.md)."""
    path = tmp / "map.toml"
    path.write_text('[fmu]\ninterface = "co-simulation"\n[inputs]\npump_speed = {name = "pump_speed"}\n'
                    '[outputs]\ntheta = {name = "theta"}\nomega = {name = "omega"}\np1 = {name = "p1"}\n'
                    'p2 = {name = "p2"}\n')
    return path


def _tune_dir(tmp: Path, corrupt: str) -> Path:
    """A finished small tuning whose ``corrupt`` file is then cut short."""
    out = tmp / "t"
    subprocess.run(EHRA + ["tune", *TUNE_SMALL, "--out", str(out)], capture_output=True, timeout=TIMEOUT)
    f = out / corrupt
    if f.is_file():
        f.write_bytes(f.read_bytes()[: max(1, f.stat().st_size // 2)])
    return out


def _rejects(*needles):
    """Exit 2 with every needle in the message."""
    def check(rc, err, tmp):
        return rc == 2 and all(n.lower() in err.lower() for n in needles)
    return check


def _excite_within_limits(rc, err, tmp):
    import json

    if rc == 2:
        return True
    if rc != 0:
        return False
    lim = json.loads((tmp / "o" / "excite.json").read_text())["limits"]
    return (lim["peak_pump_speed_rad_s"] <= lim["speed_limit_rad_s"] * (1 + 1e-9)
            and lim["peak_pressure_difference_pa"] <= lim["pressure_limit_pa"] * (1 + 1e-9))


def _not_ok_or_refused(rc, err, tmp):
    return rc != 0 and rc != 70


def _refused_or_restarted(rc, err, tmp):
    """A cut file in a tuning folder: a clear error or a fresh tuning, never a traceback."""
    return rc == 2 or (rc == 0 and (tmp / "t" / "gains.toml").is_file())


def _previous_kept(rc, err, tmp):
    return rc == 2 and (tmp / "ro" / "keep.txt").is_file()


# id, category, setup(tmp) -> argv tail, check(rc, stderr, tmp), what
CASES = [
    ("S1", "silent wrong", lambda t: ["excite", "--amplitude", "-1", "--duration", "2", "--out", str(t / "o")],
     _excite_within_limits, "excite --amplitude -1"),
    ("S2", "silent wrong", lambda t: ["excite", "--amplitude", "nan", "--duration", "2", "--out", str(t / "o")],
     _rejects("--amplitude"), "excite --amplitude nan"),
    ("S3", "silent wrong", lambda t: ["excite", "--f-max", "2000", "--duration", "2", "--out", str(t / "o")],
     _rejects("--f-max"), "excite --f-max 2000 (above Nyquist)"),
    ("S4", "silent wrong", lambda t: ["tune", "--controller", "pid", "--refine-steps", "-3", "--out", str(t / "o")],
     _rejects("refine"), "tune --refine-steps -3"),
    ("S5", "silent wrong", lambda t: ["identify", str(_log(t)), "--params", "actuator.inertia", "--f-scale", "-1",
                                      "--out", str(t / "o"), "--no-plots"],
     _rejects("f-scale"), "identify --f-scale -1"),
    ("S6", "silent wrong", lambda t: ["run", "--duration", "0.5", "--set", "delay_steps=100000", "--no-plots",
                                      "--out", str(t / "o")],
     _not_ok_or_refused, "delay_steps 100000 on a 500-step run"),
] + [
    (f"S7{chr(97 + i)}", "silent wrong",
     (lambda key, value: lambda t: ["run", "--duration", "0.05", "--set", f"rig.{key}={value}", "--no-plots",
                                    "--out", str(t / "o")])(key, value),
     (lambda key: _rejects(key.split(".")[-1]))(key), f"--set rig.{key}={value}")
    for i, (key, value) in enumerate([
        ("valves.laminar_pressure", 2 ** 63), ("sensors.pressure_full_scale", 2.5e13), ("pump.rated_speed", 1e-320),
        ("sensors.velocity_filter_hz", 2e32), ("actuator.volume_1", 1e6), ("pump.rated_pressure", 1e308),
        ("fluid.bulk_modulus_liquid", 2 ** 63)])
] + [
    ("T1", "traceback", lambda t: ["run", "--duration", "0.05", "--set", "rig.actuator.inertia=1e308", "--no-plots",
                                   "--out", str(t / "o")], _rejects("inertia"), "--set rig.actuator.inertia=1e308"),
    ("T2", "traceback", lambda t: (_tune_dir(t, "history.parquet"), ["tune", *TUNE_SMALL, "--out", str(t / "t")])[1],
     _refused_or_restarted, "tune --out over a truncated history.parquet"),
    ("T3", "traceback", lambda t: (_tune_dir(t, "tune.json"), ["tune", *TUNE_SMALL, "--out", str(t / "t")])[1],
     _refused_or_restarted, "tune --out over a corrupt tune.json"),
    ("T4", "traceback", lambda t: ["identify", str(_log(t)), "--params", "actuator.inertia", "--max-nfev", "0",
                                   "--out", str(t / "o"), "--no-plots"], _rejects("max-nfev"),
     "identify --max-nfev 0"),
    ("T5", "traceback", lambda t: ["excite", "--duration", "1e9", "--out", str(t / "o")], _rejects("shorten the run"),
     "excite --duration 1e9"),
    ("T6", "traceback", lambda t: ["excite", "--kind", "steps", "--seed", "-5", "--duration", "2",
                                   "--out", str(t / "o")], lambda rc, err, t: rc in (0, 2), "excite --kind steps --seed -5"),
    ("T7a", "traceback", lambda t: ["run", "--duration", "0.05", "--no-plots", "--out", ""], _rejects("--out"),
     "--out ''"),
    ("T7b", "traceback", lambda t: ["run", "--duration", "0.05", "--no-plots", "--out", "."], _rejects("--out"),
     "--out . (cwd)"),
    ("T8", "traceback", lambda t: (t.joinpath("ref.csv").write_text(
        "time,angle\n" + "".join(f"{k * 1e-4:.4f},0.0\n" for k in range(1_000_000))),
        ["run", "--duration", "1", "--no-plots", "--set", "reference.kind='csv'", "--set",
         f"reference.path='{t / 'ref.csv'}'", "--out", str(t / "o")])[1], _rejects("samples"),
     "a 1e6-row CSV reference"),
    ("T9", "traceback", lambda t: (t.joinpath("s.toml").write_text(SWEEP), ["sweep", str(t / "s.toml"), "--out",
                                                                          str(t / "o")])[1], _rejects("linspace"),
     "a sweep linspace of 1e9 points"),
    ("T10", "traceback", lambda t: ["run", "--duration", "0.05", "--no-plots", "--plant-fmu", str(_corrupt_fmu(t)),
                                    "--map", str(_map(t)), "--out", str(t / "o")], _rejects("CRC"),
     "an FMU with a bad member CRC"),
    ("U1", "unclear", lambda t: ["tune", "--controller", "pid", "--train-scenarios", "0", "--out", str(t / "o")],
     _rejects("train-scenarios"), "tune --train-scenarios 0 names the option"),
    ("U2", "unclear", lambda t: ["tune", "--controller", "pid", "--eval-cases", "nosuch", "--out", str(t / "o")],
     _rejects("nosuch"), "tune --eval-cases nosuch refused before tuning"),
    ("U3", "unclear", lambda t: (t.joinpath("f").write_text("x"), ["tune", "--controller", "pid", "--out",
                                                                  str(t / "f")])[1],
     lambda rc, err, t: rc == 2 and "File exists" not in err and "--out" in err, "tune --out FILE"),
    ("U4a", "unclear", lambda t: ["run", "--config", str(t), "--out", str(t / "o")], _rejects("folder"),
     "a folder as --config"),
    ("U4b", "unclear", lambda t: ["run", "--gains", str(t), "--out", str(t / "o")], _rejects("folder"),
     "a folder as --gains"),
    ("U4c", "unclear", lambda t: ["identify", str(t), "--params", "actuator.inertia", "--out", str(t / "o")],
     _rejects("folder"), "a folder as identify DATA"),
    ("U6", "unclear", lambda t: (t.joinpath("ro").mkdir(), t.joinpath("ro", "keep.txt").write_text("mine"),
                                 os.chmod(t / "ro", stat.S_IRUSR | stat.S_IXUSR),
                                 ["run", "--duration", "0.05", "--no-plots", "--out", str(t / "ro")])[-1],
     _previous_kept, "a read-only --out folder"),
    ("U7", "unclear", lambda t: (t.joinpath("big.toml").write_text("a = 1\n" + "#" * 80_000_000 + "\n"),
                                 ["run", "--config", str(t / "big.toml"), "--out", str(t / "o")])[1],
     lambda rc, err, t: rc == 2, "an 80-MB config"),
]

COVERED_BY_TESTS = [
    ("ablation under a file-size limit / interrupted ablation resumes", "data loss",
     "tests/test_faults.py::test_ablation_is_atomic_keeps_the_previous_output_and_resumes, "
     "::test_ablation_failing_while_writing_leaves_the_previous_output"),
    ("ablation --out checked before the simulation", "data loss", "tests/test_faults.py::test_ablation_out_is_checked_before_any_work"),
    ("gains.toml '# reproduce:' line re-run gives the same gains", "silent wrong", "tests/test_tune.py::test_reproduce_line_of_the_gains_file_redoes_the_tuning"),
    ("Ctrl-C lost / SIGSEGV after interrupt (>= 50 random trials)", "hang/crash",
     "tests/test_faults.py::test_ctrl_c_at_random_times_is_never_lost_and_never_crashes, "
     "::test_an_interrupt_swallowed_by_a_gc_callback_is_delivered_again"),
    ("excite --f-max 1e6 runs for minutes", "hang/crash", "case S3 here (refused above Nyquist)"),
    ("montecarlo under a file-size limit says what was kept", "unclear",
     "tests/test_faults.py::test_a_study_whose_first_chunk_cannot_be_written_says_nothing_was_kept"),
    ("warnings without source lines", "unclear", "tests/test_errors.py::test_warnings_print_as_one_ehra_line_without_source"),
    ("truncated compilation-cache entries", "unclear", "tests/test_faults.py::test_a_cache_write_cut_short_leaves_no_truncated_entry"),
]


def run_case(case, env) -> dict:
    cid, category, setup, check, what = case
    tmp = Path(tempfile.mkdtemp(prefix=f"ehra-fault-{cid}-"))
    try:
        argv = setup(tmp)
        t0 = time.perf_counter()
        try:
            res = subprocess.run(EHRA + argv, capture_output=True, text=True, timeout=TIMEOUT, cwd=tmp, env=env)
            rc, err = res.returncode, res.stderr
        except subprocess.TimeoutExpired:
            rc, err = None, ""
        wall = time.perf_counter() - t0
        if rc is None or rc < 0 or rc >= 128:
            outcome = "hang/crash"
        elif rc == 70 or "Traceback" in err:
            outcome = "traceback"
        elif not check(rc, err, tmp) or "np.float64(" in err or "np.int64(" in err:
            # a case filed as a traceback that no longer is one, but misses its check, is unclear
            outcome = "unclear" if category == "traceback" else category
        elif rc == 2 and wall > QUICK:
            outcome = "unclear"  # refused, but only after the work
        else:
            outcome = "fixed"
        last = err.strip().splitlines()[-1] if err.strip() else ""
        return {"id": cid, "category": category, "what": what, "rc": rc, "wall_s": wall, "outcome": outcome,
                "message": last[:160]}
    finally:
        for p in tmp.rglob("*"):
            if p.is_dir():
                os.chmod(p, stat.S_IRWXU)
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="re-run the fault table of issue 27")
    ap.add_argument("--only", default="", help="comma-separated case ids")
    args = ap.parse_args(argv)
    only = {c for c in args.only.split(",") if c}
    env = dict(os.environ)
    env.pop("EHRA_DEBUG", None)  # as a user runs it: a bug is the one-paragraph report, exit 70
    rows = [run_case(c, env) for c in CASES if not only or c[0] in only]
    print("| case | category | what | exit | s | outcome | message |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        msg = r["message"].replace("|", "\\|")
        print(f"| {r['id']} | {r['category']} | {r['what']} | {r['rc']} | {r['wall_s']:.1f} | {r['outcome']} | {msg} |")
    counts = {k: sum(r["outcome"] == k for r in rows)
              for k in ("fixed", "data loss", "silent wrong", "hang/crash", "traceback", "unclear")}
    print(f"\n{len(rows)} cases re-run: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if not only:
        print("\nHeld by tests instead of re-run here:")
        for what, category, where in COVERED_BY_TESTS:
            print(f"- {what} ({category}): {where}")
    return 0 if counts["fixed"] == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
