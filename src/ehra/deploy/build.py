"""Compile the generated C with the machine's compiler and call it through ctypes."""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from pathlib import Path

from ..errors import EhraError
from .trace import INPUTS

__all__ = ["BuildError", "find_compiler", "compile_shared", "CController"]


class BuildError(EhraError, RuntimeError):
    """The C compiler is missing or failed."""


def find_compiler() -> str | None:
    """The C compiler: ``$CC``, else ``gcc``, else ``cc`` (None when there is none)."""
    for cand in (os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    return None


def run_compiler(args: list, what: str) -> None:
    cc = find_compiler()
    if cc is None:
        raise BuildError(f"{what}: no C compiler found (set CC, or install gcc)")
    proc = subprocess.run([cc, *args], capture_output=True, text=True)
    if proc.returncode:
        raise BuildError(f"{what}: {Path(cc).name} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")


def compile_shared(sources, out, opt: str = "-O2", include=()) -> Path:
    """``sources`` compiled into the shared library ``out`` (C99, ``-fPIC``, ``-lm``)."""
    out = Path(out)
    args = ["-std=c99", *opt.split(), "-fPIC", "-shared", "-Wall", "-Werror=implicit-function-declaration"]
    args += [f"-I{p}" for p in include]
    run_compiler([*args, *map(str, sources), "-o", str(out), "-lm"], f"building {out.name}")
    return out


class CController:
    """A compiled exported controller, driven through ctypes.

    Parameters
    ----------
    library : path
        Shared library of the generated ``.c`` (:func:`compile_shared`).
    prefix : str
        Its symbol prefix (``ehra_<controller>`` or ``ehra_<controller>_f32``).
    real : {"double", "float"}
    """

    def __init__(self, library, prefix: str, real: str = "double"):
        self.lib = ctypes.CDLL(str(Path(library).absolute()))
        self.prefix = prefix
        t = ctypes.c_double if real == "double" else ctypes.c_float
        self._t = t

        class In(ctypes.Structure):
            _fields_ = [(n, t) for n, _, _ in INPUTS]

        self._In = In
        fn = lambda name: getattr(self.lib, f"{prefix}_{name}")  # noqa: E731
        fn("state_size").restype = ctypes.c_size_t
        self.state_size = int(fn("state_size")())
        fn("params_size").restype = ctypes.c_size_t
        self.params_size = int(fn("params_size")())
        self._state = ctypes.create_string_buffer(self.state_size)
        self._params = ctypes.c_char.in_dll(self.lib, f"{prefix}_default_params")
        self._init = fn("init")
        self._init.argtypes = [ctypes.c_void_p, ctypes.c_void_p, t]
        self._reset = fn("reset")
        self._reset.argtypes = [ctypes.c_void_p, t]
        self._step = fn("step")
        self._step.restype = t
        self._step.argtypes = [ctypes.c_void_p, ctypes.POINTER(In)]
        self._inp = In()

    def init(self, theta0: float = 0.0) -> None:
        """``PFX_init`` with the export's default parameters at measured angle ``theta0``."""
        self._init(ctypes.addressof(self._state), ctypes.addressof(self._params), theta0)

    def reset(self, theta0: float = 0.0) -> None:
        self._reset(ctypes.addressof(self._state), theta0)

    def step(self, theta, p1, p2, r, r1, r2, r3) -> float:
        """One step: the pump speed command [rad/s]."""
        inp = self._inp
        inp.theta, inp.p1, inp.p2, inp.r, inp.r1, inp.r2, inp.r3 = theta, p1, p2, r, r1, r2, r3
        return float(self._step(ctypes.addressof(self._state), ctypes.byref(inp)))

    def run(self, inputs, theta0: float = 0.0):
        """Commands for a sequence of inputs (array (n, 7), columns as :data:`INPUTS`), from init."""
        import numpy as np

        self.init(theta0)
        arr = np.asarray(inputs, float)
        return np.array([self.step(*row) for row in arr])
