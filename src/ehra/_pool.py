"""Worker pools that leave nothing running.

* :func:`worker_setup` (call it in every worker's initializer): on Linux the worker asks
  the kernel to SIGKILL it when its parent dies (``PR_SET_PDEATHSIG``), so a driver
  killed by SIGKILL does not orphan workers holding gigabytes; the worker ignores SIGINT
  (a Ctrl-C reaches the whole process group, and the driver stops the pool itself).
* :func:`stop_pool`: terminate (then kill) every worker process of a
  :class:`concurrent.futures.ProcessPoolExecutor` and shut it down without waiting for
  the running tasks (``shutdown(cancel_futures=True)`` alone waits for them).
* :func:`install_sigterm`: SIGTERM in the driver raises :class:`Terminated`, so the same
  clean-up as for Ctrl-C runs; the CLI prints a message and exits with 143.
* :func:`process_pool`: the one task executor of the studies (sweeps, Monte Carlo, the
  reproduction): ``spawn`` worker processes that run :func:`worker_setup` and then the
  caller's initializer (typically :func:`ehra._cache.set_compilation_cache`); a Dask
  cluster is the alternative of the sweeps (:mod:`ehra.studies.sweep.execute`).
* :func:`progress_bar`: the one progress bar (tqdm) of the long commands.

Exit codes of the ``ehra`` commands: 0 done, 1 done but runs failed (or every run of a
study failed), 2 bad input or an output that cannot be written, 130 interrupted (SIGINT,
Ctrl-C), 143 terminated (SIGTERM).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys

__all__ = [
    "Terminated", "worker_setup", "stop_pool", "install_sigterm", "process_pool", "progress_bar",
    "EXIT_INTERRUPTED", "EXIT_TERMINATED",
]

EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
_PR_SET_PDEATHSIG = 1


class Terminated(BaseException):
    """SIGTERM received (a BaseException, like KeyboardInterrupt, so that no
    ``except Exception`` swallows it)."""


def worker_setup(parent_pid: int | None = None) -> None:
    """Die with the parent (Linux) and leave SIGINT to the driver."""
    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl
            return
    if parent_pid is not None and os.getppid() != parent_pid:  # the parent died before prctl
        os._exit(1)


def stop_pool(executor) -> None:
    """Terminate every worker of ``executor`` (SIGTERM, then SIGKILL after 2 s) and shut
    it down without waiting for running tasks."""
    procs = list((getattr(executor, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(2.0)
            if p.is_alive():
                p.kill()
                p.join(1.0)
    with contextlib.suppress(Exception):
        executor.shutdown(wait=False, cancel_futures=True)


def _on_sigterm(signum, frame):
    raise Terminated()


def install_sigterm() -> None:
    """Make SIGTERM raise :class:`Terminated` in the main thread (no-op elsewhere)."""
    with contextlib.suppress(ValueError, OSError):  # not the main thread
        signal.signal(signal.SIGTERM, _on_sigterm)


def _pool_worker_init(parent_pid, initializer, initargs):
    worker_setup(parent_pid)  # dies with the driver (SIGKILL included), leaves Ctrl-C to it
    if initializer is not None:
        initializer(*initargs)


def process_pool(jobs: int, initializer=None, initargs: tuple = ()):
    """A :class:`concurrent.futures.ProcessPoolExecutor` of ``jobs`` ``spawn`` workers that
    die with this process; each runs ``initializer(*initargs)`` (a module-level function)
    once. Stop it with :func:`stop_pool` on Ctrl-C or an error."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(
        max_workers=jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_pool_worker_init,
        initargs=(os.getpid(), initializer, tuple(initargs)),
    )


def progress_bar(total: int, desc: str, *, unit: str = "run", initial: int = 0, enabled: bool = True,
                 terminal_only: bool = False):
    """A tqdm progress bar on stderr (runs done, rate, time left), or None when not
    ``enabled``. ``terminal_only``: hidden when stderr is not a terminal."""
    if not enabled:
        return None
    from tqdm import tqdm

    # the time left is said as such ("ETA"): tqdm's default writes it as a bare "<04:12"
    fmt = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} {unit} [{elapsed} elapsed, ETA {remaining}, {rate_fmt}{postfix}]"
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                disable=None if terminal_only else False, smoothing=0.1 if terminal_only else 0.3, bar_format=fmt)
