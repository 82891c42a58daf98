"""Ctrl-C (SIGINT) in the ``ehra`` command: never lost, never a traceback.

* While ``import ehra`` runs in the ``ehra`` command's process (JAX, NumPy and SciPy
  load C extensions for a few seconds), a SIGINT is *deferred* (:func:`defer_during_import`):
  a KeyboardInterrupt raised inside an extension's initialisation turns into an
  ``ImportError`` traceback. The command checks it first thing (:func:`command_handler`)
  and exits 130. A library user's ``import ehra`` is not changed.
* While the command runs, SIGINT raises ``KeyboardInterrupt`` as usual and is also
  recorded (:func:`interrupted`), so an exception that an interrupt caused inside a C
  extension (an ``ImportError``, a failed callback) is still reported as an interrupt.
* An interrupt that Python could not raise where it arrived (inside a garbage-collector
  callback or a ``__del__``: "Exception ignored in ...") is delivered again
  (:func:`redeliver_later`, called by the CLI's ``sys.unraisablehook``): from a helper
  thread, once the main thread has left the hook, a moment later. One that arrives while
  the hook itself runs (its thread start can wait on a busy machine) is not raised there,
  where it would be lost again, but scheduled once more.
"""

from __future__ import annotations

import _thread
import os
import signal
import sys
import threading
import time

__all__ = ["defer_during_import", "command_handler", "interrupted", "restore", "redeliver_later"]

_state = {"pending": False, "interrupted": False, "in_hook": 0}
#: seconds the redelivering thread waits after the hook has returned (the main thread
#: leaves the garbage collector's callbacks by then)
REDELIVER_DELAY_S = 0.01


def _is_command_process() -> bool:
    argv = list(getattr(sys, "orig_argv", []) or [])
    if "-m" in argv:
        i = argv.index("-m")
        return i + 1 < len(argv) and argv[i + 1] in ("ehra.cli", "ehra")
    return bool(argv[1:2]) and os.path.basename(argv[1]) in ("ehra", "ehra.exe") or (
        bool(sys.argv) and os.path.basename(sys.argv[0]) in ("ehra", "ehra.exe"))


def _defer(signum, frame):
    _state["pending"] = True


def defer_during_import() -> None:
    """In the ``ehra`` command's process (not a library import), hold a SIGINT that
    arrives during the imports until :func:`command_handler` (an ignored SIGINT stays ignored)."""
    try:
        if _is_command_process() and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _defer)
    except (ValueError, OSError, TypeError):  # not the main thread
        pass


def _on_sigint(signum, frame):
    _state["interrupted"] = True
    if _state["in_hook"]:  # raised here, it would be swallowed again: deliver it later
        _start_redelivery()
        return
    raise KeyboardInterrupt


def _redeliver():
    time.sleep(REDELIVER_DELAY_S)
    while _state["in_hook"]:  # the main thread is still in the hook (a busy machine)
        time.sleep(REDELIVER_DELAY_S)
    _thread.interrupt_main()


def _start_redelivery():
    threading.Thread(target=_redeliver, name="ehra-redeliver-sigint", daemon=True).start()


def redeliver_later() -> None:
    """Deliver a swallowed ``KeyboardInterrupt`` to the main thread again (module
    docstring): call it from ``sys.unraisablehook``."""
    _state["in_hook"] += 1
    try:
        _start_redelivery()
    finally:
        _state["in_hook"] -= 1


def command_handler():
    """Install the command's SIGINT handler (raise ``KeyboardInterrupt``, record it);
    raise ``KeyboardInterrupt`` at once if one arrived during the imports. Returns the
    previous handler, for :func:`restore` (``None``: nothing changed)."""
    try:
        previous = signal.getsignal(signal.SIGINT)
        if previous is signal.default_int_handler or previous is _defer:
            signal.signal(signal.SIGINT, _on_sigint)
        else:
            previous = None  # SIG_IGN (nohup) or a caller's own handler: left alone
    except (ValueError, OSError, TypeError):  # not the main thread
        previous = None
    _state["interrupted"] = False
    if _state["pending"]:
        _state["pending"] = False
        _state["interrupted"] = True
        raise KeyboardInterrupt
    return previous


def interrupted() -> bool:
    """Whether a SIGINT arrived since :func:`command_handler`."""
    return _state["interrupted"]


def restore(previous) -> None:
    if previous is None:
        return
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is _defer else previous)
    except (ValueError, OSError, TypeError):
        pass
