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
