"""``ehra ablation``: the IBSOC ablation study (:mod:`ehra.studies.ablation`).

The output contract of every ``ehra`` command that writes a folder:

* ``--out`` is checked before anything is tuned or simulated (an existing file, a
  read-only folder, a folder holding files the ablation does not write are errors);
* the folder is written through :func:`ehra._atomic.atomic_dir` with ``manifest.json``
  last, so it holds the previous complete output or the new one, never a mix;
* every (case, variant) simulated is saved at once in ``.NAME.ehra-partial/`` beside
  ``--out``; the same command run again after an interrupt or a failure reuses them
  (only when the settings, gains and ehra version are the same: a different command
  starts afresh). The partial folder is deleted when the output is in place.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

from ..errors import ConfigError

__all__ = ["configure", "main", "ABLATION_FILES", "partial_dir"]

#: the files ``ehra ablation`` writes in ``--out``
ABLATION_FILES = ("ablation_runs.csv", "ablation_contributions.csv", "ablation.md", "ablation.json", "manifest.json")
_PAIR_SUFFIX = ".parquet"


def configure(p) -> None:
    """Options of ``ehra ablation``."""
    p.add_argument("--out", default="out/ablation",
                   help="output folder (default out/ablation; written atomically, an interrupted run resumes)")
    p.add_argument("--seeds", type=int, default=10, help="seeds per (case, variant) (default 10)")
    p.add_argument("--duration", type=float, default=None, help="run length [s] (default: the study's 100 s)")
    p.add_argument("--variants", default=None, help="comma-separated variants (default: all ten)")
    p.add_argument("--gains", default="shipped", help="folder of <variant>.toml (default: the shipped tuned gains)")
    p.add_argument("--tune", action="store_true",
                   help="(re)tune the variants first (budget 48 each) and write their gains into --gains "
                        "(shipped: the package's data folder)")
    p.add_argument("--budget", type=int, default=None, help="tuning budget with --tune (default 48)")
    p.add_argument("--work", default=None, help="with --tune: folder for the tunings' histories (resumable)")
    p.add_argument("--tune-only", action="store_true", help="with --tune: stop after tuning")
    p.add_argument("--quiet", action="store_true")


def partial_dir(out) -> Path:
    """The folder of the finished (case, variant) pairs of an unfinished ablation into ``out``."""
    out = Path(out).absolute()
    return out.with_name(f".{out.name}.ehra-partial")


def _key(args, gains: dict) -> str:
    from .. import __version__

    data = {"seeds": args.seeds, "duration": args.duration, "gains": gains, "ehra_version": __version__}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def _pair_file(folder: Path, case: str, variant: str) -> Path:
    return folder / f"{case}__{variant}{_PAIR_SUFFIX}"


def _load_done(folder: Path, key: str, log) -> dict:
    """The saved pairs of a previous run of the same command (``{}`` otherwise; the
    folder is then (re)created for this run's key)."""
    import pandas as pd

    key_file = folder / "key.json"
    try:
        same = json.loads(key_file.read_text()).get("key") == key
    except (OSError, ValueError, AttributeError):
        same = False
    if not same:
        if folder.exists():
            log(f"ablation: {folder} is from other settings: starting afresh")
            shutil.rmtree(folder)
        folder.mkdir()
        from .._atomic import write_json

        write_json(key_file, {"key": key})
        return {}
    done = {}
    for f in sorted(folder.glob(f"*__*{_PAIR_SUFFIX}")):
        case, _, variant = f.name[: -len(_PAIR_SUFFIX)].partition("__")
        try:
            done[(case, variant)] = pd.read_parquet(f).to_dict("records")
        except Exception:  # noqa: BLE001 - an unreadable pair file (cut short) is simulated again
            f.unlink(missing_ok=True)
    if done:
        log(f"ablation: resuming, {len(done)} (case, variant) pair(s) reused from {folder}")
    return done


def _save_pair(folder: Path, case: str, variant: str, rows) -> None:
    import pandas as pd

    from .._atomic import atomic_file

    with atomic_file(_pair_file(folder, case, variant), "wb") as fh:
        pd.DataFrame(rows).to_parquet(fh, index=False)


def main(args) -> int:
    """Entry point of ``ehra ablation``."""
    import dataclasses
    import sys

    from .. import __version__
    from .._atomic import atomic_dir, check_out_dir, write_json, write_manifest, write_text
    from ..studies.ablation import (ABLATION_SETTINGS, VARIANTS, ablation_markdown, contributions, run_ablation,
                                    tune_variants, variant_gains)

    variants = None if not args.variants else [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants or [] if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"--variants: unknown {unknown}; expected names from {list(VARIANTS)}")
    if not isinstance(args.seeds, int) or args.seeds < 2:
        raise ConfigError(f"--seeds {args.seeds}: expected an integer >= 2 (the CIs are over seeds)")
    if args.duration is not None and not (args.duration > 0 and args.duration < float("inf")):
        raise ConfigError(f"--duration {args.duration!r}: expected a positive number of seconds")
    if args.budget is not None and args.budget < 1:
        raise ConfigError(f"--budget {args.budget}: expected a positive integer")
    out = Path(args.out)
    if not args.tune_only:
        out = check_out_dir(out, "--out", owned=ABLATION_FILES)  # before anything is tuned or simulated
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    dest = None if args.gains == "shipped" else Path(args.gains)
    if args.tune:
        st = ABLATION_SETTINGS if args.budget is None else dataclasses.replace(ABLATION_SETTINGS, budget=args.budget)
        tune_variants(variants, settings=st, dest=dest, work=args.work, progress=not args.quiet,
                      log=lambda s: print(s, flush=True))
        if args.tune_only:
            return 0
    gains = variant_gains(args.gains, variants)
    t0 = time.perf_counter()
    partial = partial_dir(out)
    done = _load_done(partial, _key(args, gains), log)
    df = run_ablation(gains=gains, n_seeds=args.seeds, duration=args.duration, progress=not args.quiet,
                      done=done, on_pair=lambda case, v, rows: _save_pair(partial, case, v, rows))
    contrib = {s: contributions(df, s) for s in ("rmse_rad", "nare_pct")}
    import pandas as pd

    c = pd.concat(list(contrib.values()), ignore_index=True)
    md = ablation_markdown(df, c, args.seeds)
    with atomic_dir(out, "--out", owned=ABLATION_FILES) as tmp:
        write_text(tmp / "ablation_runs.csv", df.to_csv(index=False))
        write_text(tmp / "ablation_contributions.csv", c.to_csv(index=False))
        write_text(tmp / "ablation.md", md)
        write_json(tmp / "ablation.json", {"seeds": args.seeds, "duration": args.duration, "gains": str(args.gains),
                                           "wall_s": time.perf_counter() - t0, "resumed_pairs": len(done),
                                           "variants": {k: VARIANTS[k] for k in gains}})
        write_manifest(tmp, {"ehra_output": "ablation", "ehra_version": __version__})
    shutil.rmtree(partial, ignore_errors=True)
    if not args.quiet:
        print(md)
        print(f"wrote {out}/ablation.md, ablation_runs.csv, ablation_contributions.csv in "
              f"{time.perf_counter() - t0:.1f} s")
    return 0
