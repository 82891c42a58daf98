"""The custom-controller example of docs/controllers.md runs as written."""

import re
from pathlib import Path

import numpy as np

from ehra.sim import simulate

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_custom_controller_example_runs():
    text = (DOCS / "controllers.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "no python example in docs/controllers.md"
    namespace: dict = {}
    exec(compile(blocks[0], "docs/controllers.md", "exec"), namespace)
    res = simulate(None, "pff", "sinusoidal", "paper", duration=2.0)
    assert res.success
    # proportional + velocity feed-forward tracks the 0.5 rad sine to within a few percent
    assert res.metrics["rmse_rad"] < 0.1
    assert np.all(np.abs(res.signals["u"]) <= 314.0)


# --------------------------------------------------------------------------- commands

ROOT = DOCS.parent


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
