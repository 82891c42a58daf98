"""CPU time of a CSV reference of 40,001 rows (40 s at 1 kHz): fit, fit with a given
smoothing, and the cached load that every later run of the same file gets.

    python benchmarks/csv_reference.py [--rows 40001]

Prints CPU seconds (process time) and the ratios; uses a private cache folder.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=40_001)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["EHRA_CACHE_DIR"] = str(Path(tmp) / "cache")
        from ehra.references import load_csv

        t = np.arange(args.rows) * 1e-3
        y = 0.5 * np.sin(np.pi * t) + 1e-4 * np.random.default_rng(0).standard_normal(t.size)
        path = Path(tmp) / "ref.csv"
        np.savetxt(path, np.c_[t, y], delimiter=",", header="time,angle", comments="")

        def cpu(fn):
            t0 = time.process_time()
            fn()
            return time.process_time() - t0

        gcv = cpu(lambda: load_csv(path))  # fits (GCV) and stores the fit
        cached = cpu(lambda: load_csv(path))
        fixed = cpu(lambda: load_csv(path, smoothing=1e-9, cache=False))
    print(f"{args.rows} rows: fit with GCV {gcv:.3f} s CPU, with a given smoothing {fixed:.3f} s, "
          f"cached {cached:.4f} s ({gcv / max(cached, 1e-9):.0f}x less than the GCV fit)")
    return 0


if __name__ == "__main__":
    from ehra import configure_xla_cpu

    configure_xla_cpu()  # as the `ehra` command runs (docs/performance.md, item 1)
    raise SystemExit(main())
