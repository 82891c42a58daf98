"""Atomic outputs: a command's folder appears complete or not at all.

Every command that writes a folder of results (``ehra run``, ``ehra reproduce``) writes
into a temporary sibling folder ``.<name>.ehra-tmp-<pid>`` and, once every file and the
manifest (written last) are there, swaps it into place:

1. the previous output ``<name>`` (if any) is renamed to ``.<name>.ehra-old-<pid>``;
2. the temporary folder is renamed to ``<name>``;
3. the previous output is deleted.

SIGINT and SIGTERM are blocked during the two renames. A process killed (SIGKILL,
power loss) between steps 1 and 2 leaves the previous output under its ``-old-`` name;
the next command on that folder moves it back first (:func:`recover`). So an interrupted
or failed command leaves the previous complete output untouched, or nothing, never a mix.

Write errors (a full disk, a file-size limit, a read-only folder) raise
:class:`OutputError` naming the file and the cause, and the previous output stays.
JSON is written strictly (:func:`write_json`): NaN and infinities become ``null``.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import re
import shutil
import signal
from pathlib import Path

import numpy as np

from .errors import EhraError

__all__ = [
    "OutputError",
    "check_out_dir",
    "atomic_dir",
    "atomic_file",
    "write_json",
    "write_text",
    "jsonable",
    "sha256",
    "write_manifest",
    "pid_alive",
    "describe_os_error",
]

MANIFEST = "manifest.json"


class OutputError(EhraError):
    """An output could not be written (disk full, file-size limit, permissions)."""


def describe_os_error(exc: OSError) -> str:
    """A short human cause for a write error."""
    hints = {
        errno.ENOSPC: "no space left on the device (disk full)",
        errno.EFBIG: "file too large (disk full or a file-size limit, ulimit -f)",
        errno.EDQUOT: "disk quota exceeded",
        errno.EACCES: "permission denied",
        errno.EPERM: "operation not permitted",
        errno.EROFS: "read-only file system",
    }
    return hints.get(exc.errno, exc.strerror or str(exc))


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _tmp_name(out: Path, tag: str, pid: int | None = None) -> Path:
    return out.with_name(f".{out.name}.ehra-{tag}-{os.getpid() if pid is None else pid}")


_SIBLING = re.compile(r"^\.(?P<name>.+)\.ehra-(?P<tag>tmp|old)-(?P<pid>\d+)$")


def recover(out: Path) -> None:
    """Clean up after a killed predecessor writing ``out``.

    A ``-old-`` folder of a dead process is moved back to ``out`` when ``out`` is missing
    (the kill fell between the two renames) and deleted otherwise; ``-tmp-`` folders of
    dead processes are deleted. Folders of live processes are left alone.
    """
    parent = out.parent
    if not parent.is_dir():
        return
    for entry in parent.iterdir():
        m = _SIBLING.match(entry.name)
        if not m or m["name"] != out.name or pid_alive(int(m["pid"])):
            continue
        if m["tag"] == "old" and not out.exists():
            os.replace(entry, out)
        else:
            shutil.rmtree(entry, ignore_errors=True)


def check_out_dir(out, what: str = "--out", owned=None) -> Path:
    """Check that ``out`` can be an output folder *before* any work is done.

    Raises :class:`OutputError` when ``out`` is empty, the current folder or one above
    it, an existing file or a read-only folder, when its parent cannot be created or
    written to, or (``owned`` given: glob patterns of the files the command
    writes) when ``out`` is a non-empty folder without an ehra ``manifest.json`` holding
    files that do not match ``owned`` (replacing it would delete the user's files).
    """
    text = str(out)
    if not text.strip():
        raise OutputError(f"{what} {text!r}: expected a folder name (the output replaces the whole folder)")
    out = Path(out)
    here = Path.cwd().resolve()
    if out.resolve() in (here, *here.parents) or out.name in ("", ".", ".."):
        raise OutputError(f"{what} {text!r} is the current folder or one above it, which the output would replace "
                          "as a whole: expected a new folder, e.g. ./out")
    if out.exists() and not out.is_dir():
        raise OutputError(f"{what} {str(out)!r} is a file: expected a folder (or a path that does not exist)")
    if out.is_dir() and (not out.stat().st_mode & 0o200 or not os.access(out, os.W_OK | os.X_OK)):  # root too
        raise OutputError(f"{what} {str(out)!r} is a read-only folder, which the output would replace: make it "
                          "writable (chmod u+w) to replace it, or choose another folder")
    if owned is not None and out.is_dir() and not (out / MANIFEST).is_file():
        foreign = sorted(p.name for p in out.iterdir() if not any(p.match(g) for g in owned))
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise OutputError(
                f"{what} {str(out)!r} holds files that ehra did not write ({shown}); the output replaces the "
                "whole folder: expected a new or empty folder or a previous output of this command"
            )
    parent = out.absolute().parent
    for above in (parent, *parent.parents):
        if above.exists():
            if not above.is_dir():
                raise OutputError(f"{what} {str(out)!r}: {str(above)!r} is a file: expected a folder")
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{what} {str(out)!r}: cannot create {str(parent)!r} ({describe_os_error(exc)})") from None
    if not parent.is_dir():
        raise OutputError(f"{what} {str(out)!r}: {str(parent)!r} is not a folder")
    probe = _tmp_name(out, "probe")
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as exc:
        raise OutputError(f"{what} {str(out)!r}: cannot write in {str(parent)!r} ({describe_os_error(exc)})") from None
    return out


@contextlib.contextmanager
def _signals_blocked():
    sigs = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not on this platform
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def atomic_dir(out, what: str = "--out", owned=None):
    """Context manager: yield a fresh temporary sibling folder of ``out``; on a clean
    exit, swap it into place (module docstring); on an exception, delete it and leave
    ``out`` as it was.

    Write errors inside the block (``OSError``) are re-raised as :class:`OutputError`.
    """
    out = Path(out)
    if out.is_symlink():  # swap the folder the link points to, keep the link
        out = out.resolve()
    recover(out)
    out = check_out_dir(out, what, owned)
    tmp = _tmp_name(out, "tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        keep = f"the previous output in {str(out)!r} is untouched" if out.exists() else f"nothing was written to {str(out)!r}"
        try:
            yield tmp
        except OutputError as exc:
            raise OutputError(f"{exc}; {keep}") from None
        except OSError as exc:
            name = getattr(exc, "filename", None) or "an output file"
            raise OutputError(f"could not write {name}: {describe_os_error(exc)}; {keep}") from None
        old = _tmp_name(out, "old")
        with _signals_blocked():
            if out.exists():
                os.replace(out, old)
            os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path, mode: str = "w", **kwargs):
    """Open a temporary sibling of ``path`` for writing; on a clean exit, flush, fsync and
    rename it to ``path``; on an exception, delete it (``path`` stays as it was)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.ehra-tmp-{os.getpid()}")
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"could not write {str(path)!r}: {describe_os_error(exc)}") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def jsonable(obj):
    """``obj`` with NumPy scalars/arrays as plain Python values and every non-finite
    float as ``None`` (strict JSON has no NaN or Infinity)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def dumps(data, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of ``data`` (see :func:`jsonable`)."""
    return json.dumps(jsonable(data), indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n"


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_file(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def write_json(path, data, sort_keys: bool = False) -> None:
    """Write ``data`` as strict JSON (NaN/inf -> null) to ``path`` atomically."""
    write_text(path, dumps(data, sort_keys=sort_keys))


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_entries(folder, names) -> list[dict]:
    """``[{path, bytes, sha256}]`` of the files ``names`` (relative to ``folder``)."""
    folder = Path(folder)
    return [{"path": n, "bytes": (folder / n).stat().st_size, "sha256": sha256(folder / n)} for n in names]


def write_manifest(folder, data: dict, names=None) -> None:
    """Write ``folder/manifest.json`` (last): ``data`` plus the size and SHA-256 of every
    file in ``names`` (default: every file under ``folder``)."""
    folder = Path(folder)
    if names is None:
        names = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)
    write_json(folder / MANIFEST, {**data, "files": file_entries(folder, names)})


def verify_manifest(folder) -> list[str]:
    """Problems of ``folder`` against its manifest (empty: complete and intact)."""
    folder = Path(folder)
    try:
        man = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        return [f"{MANIFEST}: {exc}"]
    problems = []
    for f in man.get("files", []):
        p = folder / f["path"]
        if not p.is_file():
            problems.append(f"{f['path']}: missing")
        elif p.stat().st_size != f["bytes"] or sha256(p) != f["sha256"]:
            problems.append(f"{f['path']}: checksum mismatch")
    return problems
