"""Files ehra writes: the resolved TOML configuration and the time-series CSV."""

from __future__ import annotations

import tomllib

import pytest

from ehra.config import dump_toml
from ehra.errors import ConfigError


def test_dump_toml_round_trips_awkward_strings_and_keys():
    table = {
        "note": 'two\nlines with "quotes" and a \\ backslash',
        "key with spaces": 1,
        "dotted.key": True,
        "seed": 3,
        "levels": (0.0, 0.5, -0.25),
        "skip": None,
        "rig": {"actuator": {"inertia": 0.12, "name": "é"}, "empty": {}},
    }
    text = dump_toml(table, header="first line\nsecond line")
    assert text.startswith("# first line\n# second line\n")
    back = tomllib.loads(text)
    expected = {k: v for k, v in table.items() if v is not None}
    expected["levels"] = list(table["levels"])
    assert back == expected


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), object()])
def test_dump_toml_rejects_what_toml_cannot_hold(bad):
    with pytest.raises(ConfigError, match=r"rig\.x = "):
        dump_toml({"rig": {"x": bad}})


def test_pyproject_license_is_a_pep639_expression():
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "MIT"  # SPDX expression, not the deprecated table
    assert "setuptools>=77" in meta["build-system"]["requires"]  # the first setuptools that reads it
    assert any(d.startswith("tomli-w") for d in meta["project"]["dependencies"])
