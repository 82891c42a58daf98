"""The docs' examples run as written and print what the docs say they print.

Every ```python block of README.md and docs/*.md runs here (in a temporary folder that
sees the repository's tests/, as from the repository root), in order, one namespace per
file, unless a ``<!-- doc-test: not run (reason) -->`` line comes right before it. A
block followed by ``prints`` and a ```text block must print that text: the words as
written, every number to the digits written (one unit of the last digit; integers
exactly), ``...`` for what varies between machines (timings).
"""

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest

from ehra.sim import simulate

DOCS = Path(__file__).resolve().parents[1] / "docs"
ROOT = DOCS.parent
SKIP = "<!-- doc-test: not run"
_NUM = r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?"


def _python_blocks(path: Path):
    """``(line, code, expected or None, skipped)`` of each ```python block of ``path``."""
    lines = path.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip() != "```python":
            i += 1
            continue
        start = i + 1
        end = lines.index("```", start)
        skipped = any(lines[j].startswith(SKIP) for j in range(max(0, i - 2), i))
        j, expected = end + 1, None
        while j < len(lines) and not lines[j].strip():
            j += 1
        if j < len(lines) and lines[j].strip().startswith("prints"):
            j += 1
            while j < len(lines) and not lines[j].strip():
                j += 1
            if j < len(lines) and lines[j].strip() == "```text":
                stop = lines.index("```", j + 1)
                expected = "\n".join(lines[j + 1:stop])
        out.append((start, "\n".join(lines[start:end]) + "\n", expected, skipped))
        i = end + 1
    return out


def check_printed(actual: str, expected: str, where: str) -> None:
    """``actual`` is ``expected`` (module docstring: words as written, numbers to their digits)."""
    pattern, numbers = [], []
    for k, part in enumerate(re.split(rf"(\.\.\.|{_NUM})", expected.strip())):
        if k % 2 == 0:
            pattern.append(r"\s+".join(re.escape(w) for w in re.split(r"\s+", part)))
        elif part == "...":
            pattern.append(r".*?")
        else:
            pattern.append(f"({_NUM})")
            numbers.append(part)
    m = re.fullmatch("".join(pattern), actual.strip(), flags=re.S)
    assert m, f"{where}: printed\n{actual}\nbut the docs say\n{expected}"
    for want, got in zip(numbers, m.groups()):
        mantissa, _, exp = want.lower().partition("e")
        if "." not in mantissa and not exp:
            assert int(got) == int(want), f"{where}: printed {got}, the docs say {want}\n{actual}"
            continue
        decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
        unit = 10.0 ** (int(exp or 0) - decimals)
        assert abs(float(got) - float(want)) <= unit * (1 + 1e-9), (
            f"{where}: printed {got}, the docs say {want} (to {unit:g})\n{actual}")


def test_check_printed_holds_words_and_digits():
    check_printed("rmse 0.30436837 rad, (4, 7) float32 took 12.3 s", "rmse 0.3044 rad, (4, 7) float32 took ... s", "x")
    for wrong in ("rmse 0.3046 rad, (4, 7) float32 took ... s", "rmse 0.3044 rad, (4, 8) float32 took ... s",
                  "rmse 0.3044 deg, (4, 7) float32 took ... s"):
        with pytest.raises(AssertionError):
            check_printed("rmse 0.30436837 rad, (4, 7) float32 took 12.3 s", wrong, "x")


_NEEDS = {"interop.md": ("fmpy", "pythonfmu", "gymnasium", "control")}


def _with_blocks():
    paths = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
    return [p.name for p in paths if _python_blocks(p)]


@pytest.mark.parametrize("name", _with_blocks())
def test_python_blocks_run_and_print_what_the_docs_say(name, tmp_path, monkeypatch):
    from ehra.controllers import base

    path = ROOT / name if name == "README.md" else DOCS / name
    blocks = _python_blocks(path)
    for module in _NEEDS.get(name, ()):
        pytest.importorskip(module, reason=f"{module} is not installed (the examples of {name} use it)")
    if name == "interop.md":
        import importlib.util

        spec = importlib.util.spec_from_file_location("fmu_fixture_build", ROOT / "tests/fixtures/fmu/build.py")
        build = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(build)
        if build.compiler() is None:
            pytest.skip("gcc not found: the FMU examples build a C FMU")
    (tmp_path / "tests").symlink_to(ROOT / "tests")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    try:
        for line, code, expected, skipped in blocks:
            if skipped:
                continue
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                exec(compile(code, f"{path.name}:{line}", "exec"), namespace)
            if expected is not None:
                check_printed(buf.getvalue(), expected, f"{path.name}:{line}")
    finally:
        for added in [k for k, v in base._REGISTRY.items() if getattr(v.step, "__module__", "") == "__docs__"]:
            del base._REGISTRY[added]  # a controller an example registered (docs/controllers.md)
    # nothing written outside out/ (the examples, run from the repository root, leave
    # nothing git tracks or does not ignore)
    assert {p.name for p in tmp_path.iterdir()} <= {"tests", "out"}, sorted(p.name for p in tmp_path.iterdir())


def test_custom_controller_example_runs():
    text = (DOCS / "controllers.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "no python example in docs/controllers.md"
    from ehra.controllers import base

    namespace: dict = {}
    try:
        exec(compile(blocks[0], "docs/controllers.md", "exec"), namespace)
        res = simulate(None, "pff", "sinusoidal", "paper", duration=2.0)
    finally:
        base._REGISTRY.pop("pff", None)
    assert res.success
    # proportional + velocity feed-forward tracks the 0.5 rad sine to within a few percent
    assert res.metrics["rmse_rad"] < 0.1
    assert np.all(np.abs(res.signals["u"]) <= 314.0)


# --------------------------------------------------------------------------- commands


def _command_lines():
    """``ehra ...`` command lines in the code of README.md and docs/*.md (fenced or
    indented blocks; docs/cli.md is generated)."""
    import shlex

    files = [ROOT / "README.md"] + [p for p in sorted(DOCS.glob("*.md")) if p.name != "cli.md"]
    out = []
    for path in files:
        fenced = False
        for line in path.read_text().splitlines():
            if line.startswith("```"):
                fenced = not fenced
                continue
            if not (fenced or line.startswith("    ")):
                continue
            s = line.strip().removeprefix("$ ").removeprefix(".venv/bin/")
            if "&&" in s:  # the install line: its last command
                s = s.rsplit("&&", 1)[1].strip().removeprefix(".venv/bin/")
            if not s.startswith("ehra ") or ":" in s.split()[1]:
                continue  # prose, or an error message quoted ("ehra run: error: ...")
            out.append((path.name, shlex.split(s.split(" #")[0])[1:]))
    return out


def test_every_documented_command_parses():
    from ehra.cli import COMMANDS, build_parser

    lines = _command_lines()
    assert len(lines) >= 10, lines
    parser = build_parser()
    for where, argv in lines:
        assert argv[0] in COMMANDS, (where, argv)
        parser.parse_args(argv)  # argparse exits (SystemExit) on an unknown option or a bad value


def test_readme_run_and_replay_commands_run_as_written(tmp_path, monkeypatch):
    """README's first two commands, in a fresh folder: a run and its exact replay."""
    import json

    from ehra.cli import main

    readme = [argv for where, argv in _command_lines() if where == "README.md" and argv[0] == "run"]
    monkeypatch.chdir(tmp_path)
    assert main(readme[0]) == 0
    assert main(readme[1]) == 0
    a = json.loads((tmp_path / "out/x/metrics.json").read_text())
    b = json.loads((tmp_path / "out/y/metrics.json").read_text())
    assert a == b and a["status"] == "ok"


def test_study_example_of_docs_robustness_parses():
    import tomllib

    from ehra.studies.sweep import parse_study

    text = (DOCS / "robustness.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert blocks
    study = parse_study(tomllib.loads(blocks[0]), "docs/robustness.md")
    assert study.duration == 20.0 and study.base_disturbance().noise_std == 1.0  # [base] disturbance = "paper"
    assert study.base_reference.frequency == 0.5  # [base] case = "sinusoidal"
