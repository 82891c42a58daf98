"""Fuzzy rule bases, their offline compilation to lookup surfaces, and the jnp lookup.

Fuzzy inference per control step (scikit-fuzzy) is far too slow and is not JAX code, so
each two-input rule base is evaluated **offline** by scikit-fuzzy on a regular grid of
its normalised inputs and the controllers interpolate that surface bilinearly in pure
``jax.numpy`` (:func:`lookup`), which runs under ``jit``, ``vmap`` and ``grad``.

Fuzzy system (the same for every rule base here):

* inputs ``x`` (rows of a table) and ``y`` (columns), both normalised to ``[-1, 1]``
  (the caller divides by a scale and the lookup clips to the grid);
* seven labels ``NB NM NS ZO PS PM PB`` per variable, triangular membership functions
  with peaks at ``k/3`` (``k = -3 .. 3``) and feet at the neighbouring peaks (a strong
  partition: memberships sum to one everywhere in ``[-1, 1]``);
* Mamdani inference as scikit-fuzzy does it: ``and`` = min, implication = min,
  aggregation = max, centroid defuzzification; output universe ``[-1, 1]`` with the
  same seven labels.

A rule base is a 7x7 table of output labels (:class:`RuleBase`); the tables of the
controllers are module constants (``FPID_KP``, ``FPID_KI``, ``FPID_KD``, ``FSMC_SWITCH``)
and are printed in ``docs/controllers-fuzzy.md`` (regenerate them with
``python -m ehra.controllers.fuzzy --tables``).

Caching: :func:`surface` is ``lru_cache``-d per process and backed by a small shipped
file ``fuzzy_surfaces.npz`` next to this module, keyed by a hash of the rule table, the
grid size and this module's fuzzy-system version, so building controller parameters is
fast. An entry whose key does not match is recompiled with scikit-fuzzy (about 3 s per
surface). Regenerate the file with ``python -m ehra.controllers.fuzzy --write``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
from dataclasses import dataclass
from functools import lru_cache

import jax.numpy as jnp
import numpy as np

__all__ = [
    "LABELS",
    "RuleBase",
    "FPID_KP",
    "FPID_KI",
    "FPID_KD",
    "FSMC_SWITCH",
    "RULE_BASES",
    "GRID_SIZE",
    "skfuzzy_infer",
    "compile_surface",
    "surface",
    "lookup",
    "table_markdown",
]

LABELS = ("NB", "NM", "NS", "ZO", "PS", "PM", "PB")
GRID_SIZE = 81
_SYSTEM_VERSION = "tri7-minmax-centroid-v1"
_CACHE_FILE = os.path.join(os.path.dirname(__file__), "fuzzy_surfaces.npz")


@dataclass(frozen=True)
class RuleBase:
    """A 7x7 Mamdani rule base ``IF x is row AND y is col THEN out is table[row][col]``.

    Attributes
    ----------
    name : str
        Identifier (also the key in the surface cache).
    x_name, y_name, out_name : str
        Names of the inputs (rows, columns) and the output, for tables and docs.
    table : tuple of 7 str
        Rows ``NB .. PB`` of ``x``; each row holds 7 labels separated by spaces, for
        ``y = NB .. PB``.
    """

    name: str
    x_name: str
    y_name: str
    out_name: str
    table: tuple

    def __post_init__(self):
        from ..errors import ConfigError

        if len(self.table) != 7:
            raise ConfigError(f"RuleBase {self.name!r}: table has {len(self.table)} rows, expected 7")
        for i, row in enumerate(self.table):
            cells = row.split()
            if len(cells) != 7 or any(c not in LABELS for c in cells):
                raise ConfigError(
                    f"RuleBase {self.name!r}: row {LABELS[i]} = {row!r}: expected 7 labels of {LABELS}"
                )

    def labels(self) -> list[list[str]]:
        """The table as a 7x7 list of labels (``[row][col]``)."""
        return [row.split() for row in self.table]

    def indices(self) -> np.ndarray:
        """The table as a (7, 7) int array of label indices in ``-3 .. 3``."""
        return np.array([[LABELS.index(c) - 3 for c in row] for row in self.labels()])

    def key(self, n: int) -> str:
        h = hashlib.sha1(f"{_SYSTEM_VERSION}|{n}|{self.x_name}|{self.y_name}|{'/'.join(self.table)}".encode())
        return f"{self.name}-{h.hexdigest()[:12]}"


# ---------------------------------------------------------------------------
# Rule tables (rows: first input NB..PB, columns: second input NB..PB)
# ---------------------------------------------------------------------------

# FPID gain corrections on (e, de), e = r - theta normalised, de its rate normalised.
# All three are symmetric under (e, de) -> (-e, -de): the actuator has no preferred
# direction, so a gain must not depend on the sign of the error alone (the tables often
# reprinted in the fuzzy-PID literature are not, see docs/controllers-fuzzy.md).
FPID_KP = RuleBase(
    "fpid_kp", "e", "de", "dkp",
    (
        "NS ZO PM PB PM ZO NS",
        "NB NS PS PM PS NS NB",
        "NB NB NS ZO NS NB NB",
        "NB NB NB NM NB NB NB",
        "NB NB NS ZO NS NB NB",
        "NB NS PS PM PS NS NB",
        "NS ZO PM PB PM ZO NS",
    ),
)
FPID_KI = RuleBase(
    "fpid_ki", "e", "de", "dki",
    (
        "NB NB NM NM NM NB NB",
        "NM NM NS ZO NS NM NM",
        "NS ZO PS PM PS ZO NS",
        "ZO PS PM PB PM PS ZO",
        "NS ZO PS PM PS ZO NS",
        "NM NM NS ZO NS NM NM",
        "NB NB NM NM NM NB NB",
    ),
)
FPID_KD = RuleBase(
    "fpid_kd", "e", "de", "dkd",
    (
        "ZO NS NM NB NM NS ZO",
        "PS ZO NS NM NS ZO PS",
        "PM PS ZO NS ZO PS PM",
        "PB PM PS ZO PS PM PB",
        "PM PS ZO NS ZO PS PM",
        "PS ZO NS NM NS ZO PS",
        "ZO NS NM NB NM NS ZO",
    ),
)
# FSMC switching term on (s, s_dot): a fuzzy, odd "sign" function that is zero on the
# surface and grows with the distance to it and with the speed of leaving it.
FSMC_SWITCH = RuleBase(
    "fsmc_switch", "s", "sd", "usw",
    (
        "NB NB NB NB NM NS ZO",
        "NB NB NB NM NS ZO PS",
        "NB NB NM NS ZO PS PM",
        "NB NM NS ZO PS PM PB",
        "NM NS ZO PS PM PB PB",
        "NS ZO PS PM PB PB PB",
        "ZO PS PM PB PB PB PB",
    ),
)

RULE_BASES = {rb.name: rb for rb in (FPID_KP, FPID_KI, FPID_KD, FSMC_SWITCH)}


# ---------------------------------------------------------------------------
# scikit-fuzzy: the reference inference
# ---------------------------------------------------------------------------


def _universe():
    return np.linspace(-1.0, 1.0, 201)


@lru_cache(maxsize=None)
def _control_system(rule_base: RuleBase):
    import skfuzzy as fuzz
    from skfuzzy import control as ctrl

    u = _universe()
    x = ctrl.Antecedent(u, rule_base.x_name)
    y = ctrl.Antecedent(u, rule_base.y_name)
    out = ctrl.Consequent(u, rule_base.out_name, defuzzify_method="centroid")
    used = {lab for row in rule_base.labels() for lab in row}
    for var in (x, y, out):
        for k, lab in enumerate(LABELS):
            # output labels that no rule uses are left out (they would contribute
            # nothing to the aggregate, and scikit-fuzzy refuses unused terms)
            if var is out and lab not in used:
                continue
            c = (k - 3) / 3.0
            var[lab] = fuzz.trimf(u, [c - 1.0 / 3.0, c, c + 1.0 / 3.0])
    rules = [
        ctrl.Rule(x[LABELS[i]] & y[LABELS[j]], out[lab])
        for i, row in enumerate(rule_base.labels())
        for j, lab in enumerate(row)
    ]
    return ctrl.ControlSystem(rules)


def skfuzzy_infer(rule_base: RuleBase, x, y) -> np.ndarray:
    """Crisp output of ``rule_base`` at ``(x, y)`` by scikit-fuzzy's own inference.

    Parameters
    ----------
    rule_base : RuleBase
    x, y : array_like, same shape
        Normalised inputs; clipped to ``[-1, 1]``.

    Returns
    -------
    ndarray, shape of ``x``
        Defuzzified output in ``[-1, 1]``.
    """
    from skfuzzy import control as ctrl

    x = np.clip(np.asarray(x, float), -1.0, 1.0)
    y = np.clip(np.asarray(y, float), -1.0, 1.0)
    x, y = np.broadcast_arrays(x, y)
    sim = ctrl.ControlSystemSimulation(_control_system(rule_base))
    sim.input[rule_base.x_name] = x.ravel().copy()
    sim.input[rule_base.y_name] = y.ravel().copy()
    sim.compute()
    return np.asarray(sim.output[rule_base.out_name], float).reshape(x.shape)


def compile_surface(rule_base: RuleBase, n: int = GRID_SIZE) -> np.ndarray:
    """Evaluate ``rule_base`` with scikit-fuzzy on the ``n x n`` grid of ``[-1, 1]^2``.

    Returns
    -------
    ndarray, shape (n, n)
        ``S[i, j]`` = output at ``x = grid[i], y = grid[j]``, ``grid = linspace(-1, 1, n)``.
    """
    g = np.linspace(-1.0, 1.0, n)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    return skfuzzy_infer(rule_base, xx, yy)


def _load_cache() -> dict:
    try:
        with np.load(_CACHE_FILE) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError):
        return {}


@lru_cache(maxsize=None)
def surface(rule_base: RuleBase, n: int = GRID_SIZE) -> np.ndarray:
    """Compiled surface of ``rule_base`` (shipped cache, else scikit-fuzzy; memoised).

    Returns
    -------
    ndarray, shape (n, n), read-only
    """
    key = rule_base.key(n)
    cached = _load_cache().get(key)
    s = cached if cached is not None and cached.shape == (n, n) else compile_surface(rule_base, n)
    s = np.array(s, dtype=float)
    s.setflags(write=False)
    return s


def write_cache(n: int = GRID_SIZE, path: str = _CACHE_FILE) -> list[str]:
    """Compile every rule base of :data:`RULE_BASES` with scikit-fuzzy and write ``path``."""
    arrays = {rb.key(n): compile_surface(rb, n) for rb in RULE_BASES.values()}
    np.savez_compressed(path, **arrays)
    return sorted(arrays)


# ---------------------------------------------------------------------------
# The jnp lookup used inside the control step
# ---------------------------------------------------------------------------


def lookup(table, x, y):
    """Bilinear interpolation of a surface on the regular grid of ``[-1, 1]^2``.

    Parameters
    ----------
    table : array, shape (n, n)
        ``table[i, j]`` at ``x = -1 + 2 i/(n-1)``, ``y = -1 + 2 j/(n-1)``.
    x, y : float or array (same shape)
        Normalised inputs; clipped to ``[-1, 1]`` (the fuzzy system saturates there).

    Returns
    -------
    jax array, shape of ``x``
    """
    table = jnp.asarray(table)
    n = table.shape[0]
    h = 2.0 / (n - 1)
    fx = (jnp.clip(x, -1.0, 1.0) + 1.0) / h
    fy = (jnp.clip(y, -1.0, 1.0) + 1.0) / h
    i = jnp.clip(jnp.floor(fx), 0, n - 2).astype(jnp.int32)
    j = jnp.clip(jnp.floor(fy), 0, n - 2).astype(jnp.int32)
    tx = fx - i
    ty = fy - j
    s00 = table[i, j]
    s10 = table[i + 1, j]
    s01 = table[i, j + 1]
    s11 = table[i + 1, j + 1]
    return (1 - tx) * (1 - ty) * s00 + tx * (1 - ty) * s10 + (1 - tx) * ty * s01 + tx * ty * s11


def table_markdown(rule_base: RuleBase) -> str:
    """The rule table as a Markdown table (rows ``x``, columns ``y``)."""
    head = f"| {rule_base.x_name} \\ {rule_base.y_name} | " + " | ".join(LABELS) + " |"
    sep = "|---" * 8 + "|"
    rows = [f"| **{LABELS[i]}** | " + " | ".join(r) + " |" for i, r in enumerate(rule_base.labels())]
    return "\n".join([f"`{rule_base.name}` ({rule_base.out_name}):", "", head, sep, *rows])


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ehra.controllers.fuzzy", description=__doc__.split("\n")[0])
    ap.add_argument("--write", action="store_true", help=f"recompile every surface into {_CACHE_FILE}")
    ap.add_argument("--tables", action="store_true", help="print the rule tables as Markdown")
    ap.add_argument("-n", type=int, default=GRID_SIZE, help="grid points per axis")
    a = ap.parse_args(argv)
    if a.write:
        for k in write_cache(a.n):
            print("wrote", k)
    if a.tables:
        for rb in RULE_BASES.values():
            print(table_markdown(rb) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())
