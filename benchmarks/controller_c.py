"""Cost of the exported controllers: microseconds per step of the generated C, state and code size.

    python benchmarks/controller_c.py [--steps 20000] [--reps 5] [--only ibsoc ...]

For every registered controller on ``ehra-rig-v1`` (learning memory from the sinusoidal
case's period): the float64 C (``ehra export-controller``) compiled with ``gcc -O2`` into
a small timing host (``clock_gettime``, the step called on a recorded input sequence, the
best of ``--reps`` passes), ``sizeof`` the state struct, the ``.text`` size of the
object file (``size``), the size of the generated source; and the same step through
Python/JAX: a jitted step called per sample from Python, and the step inside
``jax.lax.scan`` over the whole sequence (per step: the scan's wall time over the steps).

Inputs: a synthetic sequence, not a closed loop (cost does not depend on the values
except through the saturation branches): the reference of the sinusoidal case, the
measured angle lagging it by 5 ms, pressures 5 +- 1 MPa. Prints the machine load.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HOST = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "@P@.h"
static @P@_state s;
int main(int argc, char **argv) {
    long n = atol(argv[2]); int reps = atoi(argv[3]);
    FILE *f = fopen(argv[1], "rb");
    static double buf[7 * 200000];
    if (!f || n > 200000 || fread(buf, sizeof(double), 7 * n, f) != (size_t)(7 * n)) return 2;
    fclose(f);
    double best = 1e30, sink = 0.0;
    for (int r = 0; r < reps; ++r) {
        struct timespec a, b;
        @P@_init(&s, &@P@_default_params, buf[0]);
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (long k = 0; k < n; ++k) {
            const double *x = buf + 7 * k;
            @P@_inputs in = {x[0], x[1], x[2], x[3], x[4], x[5], x[6]};
            sink += @P@_step(&s, &in);
        }
        clock_gettime(CLOCK_MONOTONIC, &b);
        double us = ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / 1e3 / n;
        if (us < best) best = us;
    }
    printf("%.6f %zu %.17g\n", best, sizeof(@P@_state) - sizeof(void *), sink);
    return 0;
}
"""


def inputs(rig, reference, n):
    import jax
    import jax.numpy as jnp

    from ehra.references import evaluate

    dt = float(rig.control.sample_time)
    t = np.arange(n) * dt
    rr = jax.vmap(lambda tt: evaluate(reference, tt))(jnp.asarray(t))
    lag = jax.vmap(lambda tt: evaluate(reference, tt))(jnp.asarray(np.maximum(t - 0.005, 0.0)))
    p = 5e6 + 1e6 * np.sin(2 * np.pi * 3 * t)
    return np.column_stack([np.asarray(lag.r), p, 10e6 - p, np.asarray(rr.r), np.asarray(rr.r1),
                            np.asarray(rr.r2), np.asarray(rr.r3)])


def text_size(obj: Path) -> int | None:
    try:
        out = subprocess.run(["size", "-A", str(obj)], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    for line in out.splitlines():
        parts = line.split()
        if parts and parts[0] == ".text":
            return int(parts[1])
    return None


def jax_costs(res, xs):
    import jax
    import jax.numpy as jnp

    from ehra.controllers import get_controller
    from ehra.deploy import trace as T

    spec = get_controller(res.controller)
    crig = T.controller_rig(res.rig)
    init, step = T.make_functions(spec, crig)
    cs0 = init(res.cparams, crig, jnp.asarray(xs[0, 0]))
    stepj = jax.jit(step)
    rows = [T.Inputs(*[jnp.asarray(v) for v in row]) for row in xs[:2000]]
    cs = cs0
    u, cs = stepj(cs, rows[0], res.cparams, crig)
    jax.block_until_ready(u)
    t0 = time.perf_counter()
    for row in rows:
        u, cs = stepj(cs, row, res.cparams, crig)
    jax.block_until_ready(u)
    per_call = (time.perf_counter() - t0) / len(rows)

    @jax.jit
    def scan(cs, xs, cparams, crig):
        def body(c, x):
            u, c = step(c, T.Inputs(*[x[i] for i in range(7)]), cparams, crig)
            return c, u

        return jax.lax.scan(body, cs, xs)[1]

    xa = jnp.asarray(xs)
    jax.block_until_ready(scan(cs0, xa, res.cparams, crig))
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(scan(cs0, xa, res.cparams, crig))
        walls.append(time.perf_counter() - t0)
    return 1e6 * per_call, 1e6 * min(walls) / xs.shape[0]


def measure(controllers=None, steps: int = 20000, reps: int = 5, with_jax: bool = True) -> dict:
    """``{controller: {c_us_per_step, state_bytes, text_bytes, source_bytes, jax_call_us, jax_scan_us}}``."""
    import ehra  # noqa: F401
    from ehra.controllers import list_controllers
    from ehra.deploy.build import find_compiler, run_compiler
    from ehra.deploy.export import generate_sources, resolve_export
    from ehra.references import paper_case
    from ehra.scenario import resolve_rig

    if find_compiler() is None:
        raise SystemExit("no C compiler")
    rig = resolve_rig("ehra-rig-v1")
    ref = paper_case("sinusoidal")
    xs = inputs(rig, ref, steps)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "inputs.bin"
        xs.astype("<f8").tofile(data)
        for name in controllers or [c for c in list_controllers() if c in ("pid", "fpid", "fsmc", "ibsc", "ibsoc", "pidff")]:
            res = resolve_export(name, rig, None, getattr(ref, "period", None))
            src = generate_sources(res, "double")
            for fn, text in src.files.items():
                (tmp / fn).write_text(text)
            (tmp / f"host_{name}.c").write_text(HOST.replace("@P@", src.prefix))
            run_compiler(["-std=c99", "-O2", "-c", str(tmp / f"{src.prefix}.c"), "-o", str(tmp / f"{name}.o")], name)
            exe = tmp / f"host_{name}"
            run_compiler(["-std=gnu99", "-O2", f"-I{tmp}", str(tmp / f"host_{name}.c"), str(tmp / f"{name}.o"),
                          "-o", str(exe), "-lm"], name)
            line = subprocess.run([str(exe), str(data), str(steps), str(reps)], capture_output=True, text=True,
                                  check=True).stdout.split()
            fig = {"c_us_per_step": float(line[0]), "state_bytes": int(line[1]),
                   "text_bytes": text_size(tmp / f"{name}.o"), "source_bytes": len(src.source.encode())}
            if with_jax:
                fig["jax_call_us"], fig["jax_scan_us"] = jax_costs(res, xs)
            out[name] = fig
            print(name, fig, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--only", nargs="+")
    ap.add_argument("--no-jax", action="store_true")
    a = ap.parse_args(argv)
    print("load", os.getloadavg())
    figs = measure(a.only, a.steps, a.reps, not a.no_jax)
    print("load", os.getloadavg())
    print(f"{'controller':<10} {'C us/step':>10} {'state B':>9} {'.text B':>8} {'source B':>9} {'JAX call us':>12} {'JAX scan us':>12}")
    for k, f in figs.items():
        print(f"{k:<10} {f['c_us_per_step']:>10.3f} {f['state_bytes']:>9} {f['text_bytes'] or 0:>8} {f['source_bytes']:>9} "
              f"{f.get('jax_call_us', float('nan')):>12.1f} {f.get('jax_scan_us', float('nan')):>12.3f}")
    return 0


if __name__ == "__main__":
    from ehra import configure_xla_cpu

    configure_xla_cpu()  # as the `ehra` command runs (docs/performance.md, item 1)
    sys.exit(main())
