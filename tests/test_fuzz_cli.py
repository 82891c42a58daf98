"""Property-based fuzzing of the subcommands' options and input files, through
``ehra.cli.main`` itself: every command line ends with an exit code of the documented set
(``docs/security.md``: 0, 1, 2), never a traceback (the tests set ``EHRA_DEBUG``, so an
unexpected exception fails the example), leaves no output folder when it exits 2, and an
excitation it writes keeps to the limits it reports. ``tune``, ``compare``,
``export-controller``, ``margins``, ``reproduce`` and ``export-fmu`` check every option
before their work starts (the
work is replaced by a sentinel: an example either is refused or reaches it).

Bounded for CI: a few dozen examples per command (``derandomize``: the same examples on
every run), on options that fail fast or on short signals; the run configurations are
fuzzed in ``tests/test_fuzz_config.py``.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehra.cli import main
from ehra.verdict import EXIT_CODES

CLI = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                      HealthCheck.function_scoped_fixture],
               derandomize=True)
# 3: `ehra identify` done but not converged (issue 24); `ehra run`: its verdict's code
# (ehra.verdict.EXIT_CODES, 8 = poor_tracking since issue 23); never 70 (a bug)
DOCUMENTED = {0, 1, 2, 3} | set(EXIT_CODES.values())

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(min_value=-(10**12), max_value=10**12),
    st.sampled_from([0, -1, 1e-320, 1e308, 2**63, 0.5, 3, 20]),
)
texts = st.one_of(numbers.map(str), st.text(alphabet="0123456789.-+einfa", max_size=6))


def _run(capsys, argv, out: Path):
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse: an unknown option or a value of the wrong type (exit 2, usage)
        rc = exc.code
    err = capsys.readouterr().err
    assert rc in DOCUMENTED, (rc, argv, err)
    assert "Traceback" not in err
    if rc == 2:
        assert f"ehra {argv[0]}: error: " in err or "ehra: error: unrecognized arguments" in err, err
        assert not out.exists(), f"exit 2 left {out}"
    return rc, err


def _fresh():
    return Path(tempfile.mkdtemp(prefix="ehra-fuzz-"))


EXCITE_OPTIONS = {
    "--duration": st.one_of(texts, st.floats(0.01, 4.0).map(str)),
    "--f-min": texts, "--f-max": st.one_of(texts, st.floats(0.5, 600).map(str)),
    "--period": texts, "--hold": texts, "--amplitude": st.one_of(texts, st.floats(1e-4, 0.5).map(str)),
    "--stroke-fraction": texts, "--speed-fraction": texts, "--pressure-fraction": texts,
    "--lead-in": texts, "--seed": texts,
    "--kind": st.sampled_from(["multisine", "prbs", "chirp", "steps", "nosuch"]),
    "--set": st.sampled_from(["rig.actuator.inertia=-1", "rig.load.torque=1e12", "rig.control.sample_time=0.01",
                              "rig.drive.speed_limit=1e-4", "nosuch=1", "rig.actuator.volume_1=1e6"]),
}


@CLI
@given(st.dictionaries(st.sampled_from(sorted(EXCITE_OPTIONS)), st.just(None), max_size=4).flatmap(
    lambda keys: st.fixed_dictionaries({k: EXCITE_OPTIONS[k] for k in keys})))
def test_excite_options(capsys, opts):
    tmp = _fresh()
    try:
        out = tmp / "o"
        argv = ["excite", "--out", out, "--target", "reference"]
        for k, v in opts.items():
            argv += [k, v] if not v.startswith("-") else [f"{k}={v}"]
        if "--duration" not in opts:
            argv += ["--duration", "3"]
        rc, err = _run(capsys, argv, out)
        if rc == 0:  # what it wrote keeps to the limits it reports
            lim = json.loads((out / "excite.json").read_text())["limits"]
            assert lim["peak_pump_speed_rad_s"] <= lim["speed_limit_rad_s"] * (1 + 1e-9)
            assert lim["peak_pressure_difference_pa"] <= lim["pressure_limit_pa"] * (1 + 1e-9)
            assert lim["peak_angle_rad"] <= lim["half_stroke_rad"] * (1 + 1e-9)
            assert all(math.isfinite(float(line.split(",")[1]))
                       for line in (out / "excitation.csv").read_text().splitlines()[1:])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# input files: configs, gains, CSV records and study files of hostile content
file_contents = st.one_of(
    st.binary(max_size=64),
    st.text(max_size=80),
    st.sampled_from([
        "", "controller = 'pid'\n[gains]\nkp = 'x'\n", "[rig.actuator]\ninertia = -1\n", "a = [[[[[[1]]]]]]\n",
        "time,theta\n0,0\n1,nan\n", "time,command,theta\n0,0,0\n0,0,0\n", "schema = 2\nkind = 'sweep'\n",
        "kind = 'montecarlo'\nn = -3\n", "[base]\nduration = 1e9\n", "preset = 'nosuch'\n",
    ]),
)


@CLI
@given(file_contents, st.sampled_from(["run-config", "run-gains", "identify", "sweep", "montecarlo"]))
def test_hostile_input_files(capsys, content, where):
    tmp = _fresh()
    try:
        f = tmp / ("in.csv" if where == "identify" else "in.toml")
        f.write_bytes(content if isinstance(content, bytes) else content.encode())
        out = tmp / "o"
        argv = {
            "run-config": ["run", "--config", f, "--duration", "0.05", "--no-plots", "--plant", "design"],
            "run-gains": ["run", "--gains", f, "--duration", "0.05", "--no-plots", "--plant", "design"],
            "identify": ["identify", f, "--params", "actuator.inertia", "--max-nfev", "2", "--no-plots"],
            "sweep": ["sweep", f],
            "montecarlo": ["montecarlo", f, "--n", "2"],
        }[where] + ["--out", out]
        _run(capsys, argv, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@CLI
@given(st.sampled_from(["ablation", "presets", "sweep", "montecarlo"]),
       st.lists(st.sampled_from(["--seeds", "--duration", "--variants", "--show", "--preset", "--n", "--jobs",
                                 "--budget"]), max_size=2, unique=True), st.lists(texts, min_size=2, max_size=2))
def test_bad_options_fail_fast(capsys, command, flags, vals):
    """Options of the other commands with hostile values, none of which names a valid
    input file: an error (exit 2) or a quick listing, never a traceback."""
    tmp = _fresh()
    try:
        out = tmp / "o"
        argv = [command]
        if command in ("sweep", "montecarlo"):
            argv.append(tmp / "missing.toml")
        for flag, v in zip(flags, vals):
            argv += [f"{flag}={v}"]
        if command in ("ablation",):
            argv += ["--variants=nosuch"]  # refused before any tuning or simulation
        if command != "presets":
            argv += ["--out", out]
        _run(capsys, argv, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class Reached(Exception):
    """The command got past every check of its options to the work itself."""


# the work each command does once its inputs are checked (replaced by Reached below)
WORK = {"tune": ("ehra.tune", "tune"), "compare": ("ehra.tune.compare", "compare"),
        "export-controller": ("ehra.deploy.export", "resolve_export"), "margins": ("ehra.margins", "margins"),
        "reproduce": ("ehra.cli.reproduce", "reproduce"), "export-fmu": ("pythonfmu", "FmuBuilder.build_FMU")}
WORK_FLAGS = {
    "tune": ["--controller", "--budget", "--seed", "--popsize", "--train-scenarios", "--train-duration",
             "--accept-duration", "--eval-seeds", "--eval-cases", "--eval-duration", "--fields", "--bound",
             "--refine-steps", "--optimiser", "--space"],
    "compare": ["--controllers", "--budget", "--repeats", "--seed", "--eval-seeds", "--eval-duration", "--cases",
                "--train-duration", "--accept-duration", "--jobs", "--scheduler", "--optimiser", "--space"],
    "export-controller": ["--controller", "--preset", "--case", "--period", "--set", "--format"],
    "margins": ["--controller", "--preset", "--theta", "--delay-steps", "--set", "--plant"],
    "reproduce": ["--study", "--seed", "--duration", "--jobs", "--gains", "--seeds"],
    "export-fmu": ["--preset"],
}
work_values = st.one_of(
    texts,
    st.integers(min_value=-3, max_value=10**7).map(str),
    st.sampled_from(["0", "-1", "1", "2", "3", "0.5", "1e308", "nan", "inf", "-inf", "1e-320", "1e9", ""]),
    st.sampled_from(["pid", "ibsoc,pid", "pid,pid", "nosuch", "kp=0:1", "kp=1:0:log", "kp=-1:2", "kp=0:nan", "kp",
                     "sinusoidal", "sinusoidal,nosuch", "chirp,chirp", "rig.load.torque=1e12",
                     "rig.actuator.inertia=1e308", "rig.control.sample_time=0", "rig.nosuch=1", "c", "fmu", "rig",
                     "declared", "cmaes", "random", "lhs-cmaes", "design", "design+drive", "ehra-rig-v1", "ehra-rig-v1-design",
                     "ehra-paper-v1", "paper-robustness", "tuned", "none"]),
)


@pytest.mark.parametrize("command", sorted(WORK))
@settings(CLI, max_examples=25)
@given(st.data())
def test_work_commands_check_every_option_before_work(capsys, command, data):
    """``tune``, ``compare``, ``export-controller``, ``margins``, ``reproduce`` and
    ``export-fmu`` with hostile option values: each is refused (exit 2, the option named, no output) before any tuning,
    simulation or code generation starts, or the command reaches its work with every
    value valid; never a traceback."""
    import importlib

    flags = data.draw(st.lists(st.sampled_from(WORK_FLAGS[command]), min_size=1, max_size=3, unique=True))
    vals = data.draw(st.lists(work_values, min_size=len(flags), max_size=len(flags)))
    tmp = _fresh()
    try:
        out = tmp / "o"
        base = ["--controller", "pid"] if command == "tune" else []  # required; a fuzzed one comes later and wins
        argv = [command] + base + [f"{flag}={v}" for flag, v in zip(flags, vals)]
        if command != "margins":
            argv += ["--out", out]
        module, name = WORK[command]
        owner = pytest.importorskip(module) if command == "export-fmu" else importlib.import_module(module)
        *parents, name = name.split(".")
        for parent in parents:
            owner = getattr(owner, parent)

        def reached(*args, **kwargs):
            raise Reached(command)

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(owner, name, staticmethod(reached) if parents else reached)
            try:
                _run(capsys, argv, out)
            except Reached:
                pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
