"""Compilation settings: JAX's persistent compilation cache and the XLA:CPU loop setting.

* :func:`enable_compilation_cache` points JAX's persistent compilation cache at a user
  cache directory, so that a second ``ehra`` invocation loads the compiled closed loop
  from disk instead of compiling it again. The CLI calls it (``ehra.cli.main``);
  library users may call it themselves.
* :func:`configure_xla_cpu` asks XLA:CPU to compile each ``while`` loop (the closed loop's
  ``lax.scan`` and the integrator's ``fori_loop``) into one native kernel instead of
  dispatching every fused operation of the loop body separately. ``import ehra`` calls
  it. On a simulation loop of a few hundred scalar operations per step this is the
  difference between ~40x and ~1.5x the time of the same loop in C (measurements in
  ``docs/performance.md``).
* :func:`atomic_cache_writes` makes JAX write each cache entry to a temporary file and
  rename it into place, so a write cut short (a full disk, a file-size limit, a kill)
  leaves no truncated entry that every later run would fail to read and warn about.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache", "unsafe_cache_reason", "configure_xla_cpu", "SMALL_LOOP_BYTES",
           "atomic_cache_writes"]

#: Loops whose HLO cost analysis accesses fewer bytes than this are compiled into one
#: kernel by XLA:CPU (its default is 1 kB, which excludes every closed loop of ehra).
SMALL_LOOP_BYTES = 1_000_000_000
_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"


def cache_dir() -> Path:
    """Directory of the persistent compilation cache: ``$EHRA_CACHE_DIR`` if set, else
    ``$XDG_CACHE_HOME/ehra/jax`` (``~/.cache/ehra/jax``)."""
    env = os.environ.get("EHRA_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "ehra" / "jax"


def unsafe_cache_reason(directory: Path) -> str:
    """Why ``directory`` must not hold the compilation cache ("" when it may): it is
    writable by group or others, or owned by another user (whoever can write there can
    make ehra load and run their machine code)."""
    try:
        st = directory.stat()
    except OSError as exc:
        return f"cannot stat it ({exc.strerror})"
    if st.st_mode & 0o022:
        return f"it is writable by group or others (mode {st.st_mode & 0o777:o}); expected 700 or 755"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"it is owned by another user (uid {st.st_uid})"
    return ""


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Enable JAX's persistent compilation cache in ``path`` (default :func:`cache_dir`).

    Every compiled program is cached, however small or quick to compile (the minimum
    compile time and entry size thresholds are set to zero), because the CLI compiles
    a handful of loops whose compile time (1-5 s each) dominates a short run.

    Returns
    -------
    Path or None
        The cache directory, or ``None`` if it cannot be created (the cache then stays
        off and everything still works, only slower to start).
    """
    import jax

    directory = Path(path).expanduser() if path is not None else cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None
    problem = unsafe_cache_reason(directory)
    if problem:
        import warnings

        warnings.warn(
            f"compilation cache {str(directory)!r} is not used: {problem} (compiled programs from it run as "
            "native code; see docs/security.md)", stacklevel=2,
        )
        return None
    atomic_cache_writes()
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return directory


_TMP_MARK = ".ehra-tmp-"


def atomic_cache_writes() -> bool:
    """Make JAX's file cache (``jax._src.lru_cache.LRUCache``, a private class) write
    each entry atomically: the bytes go to ``.KEY-cache.ehra-tmp-PID`` in the cache
    folder, are flushed, and the file is renamed to ``KEY-cache``; on an error the
    temporary file is deleted and the error propagates (JAX then warns once and
    compiles without caching). Only the default, eviction-free local cache is changed.

    Returns whether the writes are atomic (False if this JAX has no such class)."""
    try:
        from jax._src import lru_cache
    except ImportError:  # pragma: no cover - another JAX layout
        return False
    cls = getattr(lru_cache, "LRUCache", None)
    if cls is None or not hasattr(cls, "put"):  # pragma: no cover
        return False
    if getattr(cls.put, "_ehra_atomic", False):
        return True
    plain_put = cls.put
    suffix = getattr(lru_cache, "_CACHE_SUFFIX", "-cache")

    def put(self, key: str, value: bytes) -> None:
        folder = getattr(self, "path", None)
        if getattr(self, "eviction_enabled", True) or not isinstance(folder, Path) or not key:
            return plain_put(self, key, value)
        final = folder / f"{key}{suffix}"
        if final.exists():
            return None
        tmp = folder / f".{final.name}{_TMP_MARK}{os.getpid()}"
        try:
            with open(tmp, "wb") as fh:
                fh.write(value)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, final)
        finally:
            if tmp.exists():
                tmp.unlink()
        return None

    put._ehra_atomic = True
    cls.put = put
    return True


def ensure_compilation_cache() -> None:
    """Turn on the persistent compilation cache (:func:`enable_compilation_cache`,
    ``$EHRA_CACHE_DIR``) unless a cache directory is set already: worker processes and
    later runs then reuse each other's compiled programs."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    enable_compilation_cache()


def set_compilation_cache(cache_dir) -> str | None:
    """Point JAX's persistent compilation cache at ``cache_dir``, or turn it off (None, False).

    Takes effect only before the first compilation of the process (the CLI's own default
    is replaced, since nothing has been compiled when a command starts).
    """
    import jax

    if cache_dir is None or cache_dir is False:
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    got = enable_compilation_cache(cache_dir)
    return None if got is None else str(got)


def configure_xla_cpu(threshold: int = SMALL_LOOP_BYTES) -> bool:
    """Add ``xla_cpu_small_while_loop_byte_threshold`` to ``XLA_FLAGS`` (unless the user
    set it already), so XLA:CPU compiles each ehra loop into one kernel.

    XLA reads ``XLA_FLAGS`` once, when JAX's backend starts; this has no effect if a JAX
    computation already ran in the process (results are identical either way, only
    slower). Set ``EHRA_XLA_DEFAULTS=1`` to leave ``XLA_FLAGS`` untouched.

    Returns
    -------
    bool
        Whether ``XLA_FLAGS`` was changed.
    """
    if os.environ.get("EHRA_XLA_DEFAULTS", "") not in ("", "0"):
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    if _SMALL_LOOP_OPTION in flags:
        return False
    option = f"{_SMALL_LOOP_OPTION}={int(threshold)}"
    parts = flags.split()
    for i, part in enumerate(parts):
        if part.startswith("--xla_backend_extra_options="):
            parts[i] = f"{part},{option}" if not part.endswith("=") else f"{part}{option}"
            break
    else:
        parts.append(f"--xla_backend_extra_options={option}")
    os.environ["XLA_FLAGS"] = " ".join(parts)
    return True
