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
  cluster (:func:`dask_client`) is the alternative of the sweeps and ``ehra compare``.
* :func:`run_tasks`: the one task runner of the studies: ``fn(task)`` for every task, in
  this process, on a :func:`process_pool` or on a Dask client, results as they finish;
  the pool stopped (the Dask tasks cancelled) on Ctrl-C, SIGTERM or an error.
* :func:`progress_bar`: the one progress bar (tqdm) of the long commands.

Exit codes of the ``ehra`` commands: 0 done, 1 done but runs failed (or every run of a
study failed), 2 bad input or an output that cannot be written, 70 internal error (a bug;
``ehra.cli.main``), 130 interrupted (SIGINT,
Ctrl-C), 143 terminated (SIGTERM).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from urllib.parse import urlsplit

from .errors import ConfigError, short

__all__ = [
    "Terminated", "worker_setup", "stop_pool", "install_sigterm", "process_pool", "run_tasks", "progress_bar",
    "dask_client", "check_scheduler_address", "DASK_CONNECT_TIMEOUT_S",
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
    return ProcessPoolExecutor(
        max_workers=jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_pool_worker_init,
        initargs=(os.getpid(), initializer, tuple(initargs)),
    )


def run_tasks(fn, tasks, jobs: int = 1, progress=None, *, initializer=None, initargs: tuple = (),
              catch: bool = False, client=None, key=None):
    """Run ``fn(task)`` for every task; yield ``(task, result)`` as each finishes.

    Parameters
    ----------
    fn : callable
        A picklable function of one task (a module-level function or a
        :func:`functools.partial` of one) when ``jobs > 1``.
    tasks : iterable
    jobs : int
        ``<= 1``: in this process, in order (``initializer(*initargs)`` is called here
        first); else a :func:`process_pool` of ``min(jobs, len(tasks))`` workers, the
        tasks submitted in order, results in the order they finish.
    progress : callable, optional
        ``progress(running)`` with the list of the tasks running now (the first ``jobs``
        unfinished ones: a pool starts tasks in submission order), called before the
        first task and after each one finishes (``[]`` at the end).
    catch : bool
        ``True``: a task's exception (``BrokenProcessPool`` of a worker that died
        included) is yielded as its result; ``False``: raised.
    client : distributed.Client, optional
        Run the tasks on this Dask cluster (:func:`dask_client`) instead; ``jobs``,
        ``initializer`` and ``progress``'s running list do not apply (the scheduler
        decides), ``progress([])`` after each finished task.
    key : callable, optional
        ``key(task)``: the Dask key of a task (default: Dask's own).

    On Ctrl-C, SIGTERM (:func:`install_sigterm`), a raised task error or a consumer that
    stops iterating, every worker is stopped at once (:func:`stop_pool`).
    """
    tasks = list(tasks)
    if client is not None:
        yield from _run_on_client(fn, tasks, client, progress, catch, key)
        return
    if jobs <= 1:
        if initializer is not None:
            initializer(*initargs)
        for i, task in enumerate(tasks):
            if progress is not None:
                progress([task])
            yield task, _outcome(lambda: fn(task), catch)
        if progress is not None:
            progress([])
        return
    pool = process_pool(min(jobs, len(tasks)), initializer, initargs)
    try:
        futures = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
        done: set = set()

        def running():
            return [t for i, t in enumerate(tasks) if i not in done][:jobs]

        if progress is not None:
            progress(running())
        for fut in as_completed(futures):
            i = futures[fut]
            done.add(i)
            yield tasks[i], _outcome(fut.result, catch)
            if progress is not None:
                progress(running())
    except BaseException:  # Ctrl-C, SIGTERM, a failed task, the consumer gone: stop every worker now
        stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def _outcome(get, catch: bool):
    """``get()``, or with ``catch`` the exception it raised (a task's result in :func:`run_tasks`)."""
    try:
        return get()
    except Exception as exc:
        if not catch:
            raise
        return exc


def _run_on_client(fn, tasks, client, progress, catch, key):
    from distributed import as_completed as dask_completed

    futures = {}
    for i, task in enumerate(tasks):
        kw = {} if key is None else {"key": key(task)}
        futures[client.submit(fn, task, pure=False, **kw)] = i
    try:
        for fut in dask_completed(list(futures)):
            yield tasks[futures[fut]], _outcome(fut.result, catch)
            if progress is not None:
                progress([])
    except BaseException:  # Ctrl-C, a failed task, the consumer gone: nothing left queued
        client.cancel(list(futures))
        raise


DASK_CONNECT_TIMEOUT_S = 10


def check_scheduler_address(address: str) -> None:
    """A :class:`ConfigError` unless ``address`` reads as a Dask scheduler address."""
    if not isinstance(address, str) or "://" not in address:
        raise ConfigError(
            f"--scheduler {short(address)}: expected a Dask scheduler address such as tcp://HOST:PORT, "
            "tls://HOST:PORT (or inproc://...)"
        )
    parts = urlsplit(address)
    if parts.scheme not in ("tcp", "tls", "ucx", "ws", "wss", "inproc"):
        raise ConfigError(f"--scheduler {short(address)}: unknown protocol {parts.scheme!r}: expected tcp:// or tls://")
    if parts.scheme != "inproc":
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise ConfigError(f"--scheduler {short(address)}: expected HOST:PORT after {parts.scheme}://")


def dask_client(address: str):
    """A Dask client (the optional ``dask`` extra) of ``address``, with a bounded connection time and a clear error for
    an unreachable address or a service that is not a Dask scheduler. ``tls://`` uses
    the Dask security configuration (``distributed.comm.tls.*``, see docs/security.md)."""
    check_scheduler_address(address)
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            f"--scheduler {address}: Dask is not installed; install the optional extra: pip install 'ehra[dask]'"
        ) from None
    import dask
    from distributed.security import Security

    security = Security()  # from the Dask configuration (distributed.comm.tls.*, docs/security.md)
    if address.startswith("tls://") and security.get_connection_args("client").get("ssl_context") is None:
        raise ConfigError(
            f"--scheduler {address}: tls:// needs a Dask TLS configuration: set distributed.comm.tls.ca-file, "
            "distributed.comm.tls.client.cert and .key (e.g. DASK_DISTRIBUTED__COMM__TLS__CA_FILE=...; docs/security.md)"
        )
    with dask.config.set({"distributed.comm.timeouts.connect": f"{DASK_CONNECT_TIMEOUT_S}s"}):
        try:
            return Client(address, timeout=f"{DASK_CONNECT_TIMEOUT_S}s", security=security)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {address}: cannot connect to a Dask scheduler ({short(str(exc), 300)})") from None
        except (MemoryError, ValueError, TypeError, EOFError) as exc:
            raise ConfigError(
                f"--scheduler {address}: the service there does not speak the Dask protocol "
                f"({type(exc).__name__}): expected a Dask distributed scheduler"
            ) from None
        except Exception as exc:  # distributed raises its own comm errors
            raise ConfigError(
                f"--scheduler {address}: cannot use it as a Dask scheduler ({type(exc).__name__}: {short(str(exc), 300)})"
            ) from None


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
