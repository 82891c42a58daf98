"""Wall time of ``ehra compare`` (docs/tuning.md, README).

    python benchmarks/compare_wall.py                          # six controllers, budget 160
    python benchmarks/compare_wall.py --controllers pid,ibsoc --budget 48 --accept-duration 20

Prints the wall time, the load average before and after, and the ranking. The work
folder is a fresh temporary one (cold cells; the JAX compilation cache is whatever
``$EHRA_CACHE_DIR`` holds).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main(argv=None):
    from ehra.tune.compare import CONTROLLERS, CompareSettings, compare

    p = argparse.ArgumentParser()
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument("--budget", type=int, default=160)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--accept-duration", type=float, default=100.0)
    p.add_argument("--jobs", type=int, default=1)
    a = p.parse_args(argv)
    from ehra._cache import enable_compilation_cache
    from ehra.presets import get_preset

    enable_compilation_cache()
    st = CompareSettings(controllers=tuple(a.controllers.split(",")), budget=a.budget, repeats=a.repeats,
                         accept_duration=a.accept_duration)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = compare(get_preset("ehra-rig-v1"), st, out=Path(d) / "out", jobs=a.jobs, progress=True)
        wall = time.perf_counter() - t0
    print(f"ehra compare {a.controllers} budget {a.budget} x {a.repeats} repeat(s), accept {a.accept_duration:g} s, "
          f"jobs {a.jobs}: {wall:.0f} s wall; load {load0[0]:.1f} -> {os.getloadavg()[0]:.1f}")
    print(res["ranking"].to_string())


if __name__ == "__main__":
    from ehra import configure_xla_cpu

    configure_xla_cpu()  # as the `ehra` command runs (docs/performance.md, item 1)
    main()
