"""The results folder: ``study.json``, one Parquet file per finished chunk (checked
against the study hash), the writer lock, reading the table back.

Part of :mod:`ehra.studies.sweep` (see its docstring for the study layout).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

from ...errors import ConfigError, short
from .spec import SweepStudy
from .scenarios import Chunk


def _results_dir(out: Path) -> Path:
    return out / "results"


def _chunk_file(out: Path, chunk_id: str) -> Path:
    return _results_dir(out) / f"chunk-{chunk_id}.parquet"


CHUNK_META_KEY = b"ehra.chunk"


def _rows_digest(df) -> str:
    """SHA-256 of a chunk's rows (strict JSON of its records: floats exact, NaN as null)."""
    from ..._atomic import dumps

    return hashlib.sha256(dumps(df.to_dict("records"), indent=None, sort_keys=True).encode()).hexdigest()


def _write_chunk(out: Path, chunk: Chunk, rows: list[dict], columns: list[str], study_hash: str = "") -> None:
    """Write a chunk's rows as Parquet with, in the file's metadata, the study hash, the
    ehra version, the chunk id, its row count and a checksum of the rows (temporary
    name, fsync, atomic rename)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ... import __version__

    df = pd.DataFrame(rows)
    df = df[[c for c in columns if c in df.columns]]
    info = {
        "study_hash": study_hash,
        "ehra_version": __version__,
        "chunk": chunk.id,
        "n_rows": len(df),
        "rows_sha256": _rows_digest(df),
    }
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), CHUNK_META_KEY: json.dumps(info).encode()})
    final = _chunk_file(out, chunk.id)
    tmp = final.with_name(f".tmp-{os.getpid()}-{final.name}")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except OSError as exc:
        from ..._atomic import OutputError, describe_os_error

        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(
            f"could not write {final}: {describe_os_error(exc)}"
        ) from None


def chunk_problem(path: Path, chunk_id: str, n_rows: int, study_hash: str) -> str | None:
    """Why the chunk file ``path`` cannot be reused (``None``: it is complete and ours).

    A chunk is redone when it is unreadable or truncated, was written by another study
    (its recorded study hash), by another ehra version, for another chunk or row count,
    or its rows do not match their checksum.
    """
    import pyarrow.parquet as pq

    from ... import __version__

    try:
        table = pq.read_table(path)
        info = json.loads((table.schema.metadata or {})[CHUNK_META_KEY])
    except KeyError:
        return "foreign (no ehra chunk record)"
    except Exception as exc:  # pyarrow raises several types for a truncated or garbled file
        return f"unreadable ({type(exc).__name__})"
    if info.get("study_hash") != study_hash:
        return f"foreign (study hash {info.get('study_hash')})"
    if info.get("ehra_version") != __version__:
        return f"stale (ehra {info.get('ehra_version')})"
    if info.get("chunk") != chunk_id or info.get("n_rows") != n_rows or table.num_rows != n_rows:
        return "wrong chunk or row count"
    if _rows_digest(table.to_pandas()) != info.get("rows_sha256"):
        return "checksum mismatch"
    return None


_LOCK = ".lock"


@contextlib.contextmanager
def study_lock(out: Path):
    """Hold an exclusive lock on study folder ``out`` (``fcntl.flock`` on ``out/.lock``,
    released by the kernel when the process dies), or raise :class:`ConfigError` naming
    the process that holds it."""
    import socket

    path = out / _LOCK
    fh = open(path, "a+")
    try:
        try:
            import fcntl

            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            raise ConfigError(
                f"{out} is being written by {holder}: expected one writer per study folder; wait for it to "
                "finish (or stop it), or use another --out"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"process {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        yield
    finally:
        fh.close()


def _study_info(study: SweepStudy) -> dict:
    from ... import __version__

    return {
        "name": study.name,
        "kind": study.kind,
        "hash": study.hash,
        "n_draws": study.n_draws,
        "n_scenarios": study.n_scenarios,
        "controllers": list(study.controllers),
        "axes": [a.name for a in study.axes],
        "params": [p.name for p in study.params],
        "ehra_version": __version__,
        "study": study.canonical(),
        "description": study.description,
    }


def _prepare_out(study: SweepStudy, out: Path, table) -> None:
    """Check ``out/study.json`` against ``study`` (or write it), and delete temporary
    files of dead processes. Called with the study lock held."""
    from ..._atomic import pid_alive, write_json

    _results_dir(out).mkdir(exist_ok=True)
    manifest = out / "study.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            raise ConfigError(
                f"{manifest}: unreadable ({short(str(exc))}); delete it to go on: every chunk records its study "
                "hash and is checked against it, so chunks of another study are redone, never reused"
            ) from None
        if old.get("hash") != study.hash:
            raise ConfigError(
                f"{out} holds results of another study (hash {short(old.get('hash'))}, name {short(old.get('name'))}, "
                f"{short(old.get('n_draws'))} draws); this one has hash {study.hash} ({study.n_draws} draws): "
                "use another --out directory or delete it"
            )
    if not manifest.exists() or not (out / "scenarios.parquet").exists():
        tmp = out / f".tmp-{os.getpid()}-scenarios.parquet"
        table.to_parquet(tmp, index=False)
        os.replace(tmp, out / "scenarios.parquet")
        write_json(manifest, _study_info(study))
    for folder in (out, _results_dir(out)):
        for stale in folder.glob(".tmp-*"):
            pid = stale.name.split("-")[1] if stale.name.count("-") >= 2 else ""
            if pid.isdigit() and pid_alive(int(pid)) and int(pid) != os.getpid():
                continue  # a live process's file (the lock makes this a process of another host or a leftover)
            with contextlib.suppress(OSError):
                stale.unlink()


def _columns(study: SweepStudy) -> list[str]:
    from ...metrics import METRIC_NAMES

    names = [it.name for it in study.items]
    return ["scenario", "draw", "grid", "seed", "controller", *names, "delay_steps", "chunk", "status",
            "reason", "first_bad_step", *METRIC_NAMES]


def read_results(out):
    """The results table of directory ``out`` (finished chunks of the study in
    ``out/study.json`` only: chunks recording another study hash, and unreadable ones,
    are left out), sorted by scenario and controller (in the study's order).

    Returns
    -------
    pandas.DataFrame
        One row per scenario x controller.
    """
    import pandas as pd

    import pyarrow.parquet as pq

    out = Path(out)
    info = json.loads((out / "study.json").read_text())
    frames = []
    for f in sorted(_results_dir(out).glob("chunk-*.parquet")):
        try:
            t = pq.read_table(f)
            rec = json.loads((t.schema.metadata or {}).get(CHUNK_META_KEY, b"{}"))
        except Exception:  # unreadable: redone by the next run
            continue
        if rec.get("study_hash") == info.get("hash"):  # never mix in another study's chunks
            frames.append(t.to_pandas())
    if not frames:
        return pd.DataFrame()
    df = pd.concat(frames, ignore_index=True)
    order = {c: i for i, c in enumerate(info["controllers"])}
    df["_c"] = df["controller"].map(order)
    df = df.sort_values(["scenario", "_c"], kind="stable").drop(columns="_c").reset_index(drop=True)
    return df
