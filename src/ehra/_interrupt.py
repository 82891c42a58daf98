"""Ctrl-C (SIGINT) in the ``ehra`` command: never lost, never a traceback.

* While ``import ehra`` runs in the ``ehra`` command's process (JAX, NumPy and SciPy
  load C extensions for a few seconds), a SIGINT is *deferred* (:func:`defer_during_import`):
  a KeyboardInterrupt raised inside an extension's initialisation turns into an
  ``ImportError`` traceback. The command checks it first thing (:func:`command_handler`)
  and exits 130. A library user's ``import ehra`` is not changed.
* While the command runs, SIGINT raises ``KeyboardInterrupt`` as usual and is also
  recorded (:func:`interrupted`), so an exception that an interrupt caused inside a C
  extension (an ``ImportError``, a failed callback) is still reported as an interrupt.
"""

from __future__ import annotations

import os
import signal
import sys

__all__ = ["defer_during_import", "command_handler", "interrupted", "restore"]

_state = {"pending": False, "interrupted": False}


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
    raise KeyboardInterrupt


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
