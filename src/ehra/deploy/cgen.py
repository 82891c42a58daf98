"""A small jaxpr -> C99 translator (the primitives of ehra's controllers).

:func:`emit_function` writes the body of one C function from a closed jaxpr: every
jaxpr variable becomes a local scalar or a fixed-size local array, every equation one
statement or one loop nest; nested ``jit`` / ``custom_jvp_call`` jaxprs are inlined.
No heap, no library beyond ``<math.h>`` (and the freestanding ``<stdint.h>``).

Semantics follow XLA's: ``max``/``min`` propagate NaN, ``sign`` keeps zeros and NaN,
``round`` is to-nearest-even (``nearbyint``) or away from zero (``round``), dynamic
slice and update-slice starts are clamped into the operand, integer ``div``/``rem``
truncate (C's ``/`` and ``%``), float ``rem`` is ``fmod``.

A ``dynamic_update_slice`` whose operand is not used afterwards updates that operand's
storage in place (the learning memory of the ILC is written one sample per step, not
copied). An equation of any other primitive raises :class:`UnsupportedPrimitive`
naming it.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from jax.extend import core as jcore

from ..errors import EhraError

__all__ = ["UnsupportedPrimitive", "CType", "Storage", "emit_function", "SUPPORTED", "ctype_of"]


class UnsupportedPrimitive(EhraError, ValueError):
    """A traced step uses an operation the C translator does not know."""


class CType:
    """C spelling of the floating type (``double`` or ``float``)."""

    def __init__(self, real: str = "double"):
        if real not in ("double", "float"):
            raise ValueError(f"real = {real!r}: expected 'double' or 'float'")
        self.real = real
        self.suffix = "" if real == "double" else "f"

    def of(self, dtype) -> str:
        return ctype_of(dtype, self.real)

    def fn(self, name: str) -> str:
        return name + self.suffix


def ctype_of(dtype, real: str = "double") -> str:
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return real
    if dt == np.bool_:
        return "uint8_t"
    if dt.kind in "iu":
        return f"{'u' if dt.kind == 'u' else ''}int{dt.itemsize * 8}_t"
    raise UnsupportedPrimitive(f"dtype {dt}: no C type (expected float, int or bool)")


class Storage:
    """Where a value lives: a C lvalue ``name`` (scalar) or array ``name`` of ``shape``."""

    def __init__(self, name: str, shape: tuple, dtype, owner: str | None = None):
        self.name, self.shape, self.dtype = name, tuple(shape), np.dtype(dtype)
        self.owner = owner  # "state:<i>" for the state struct's storage

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def at(self, flat: str) -> str:
        return self.name if not self.shape else f"{self.name}[{flat}]"


def _is_lit(atom) -> bool:
    return isinstance(atom, jcore.Literal)


def _strides(shape):
    st, acc = [], 1
    for d in reversed(shape):
        st.append(acc)
        acc *= d
    return list(reversed(st))


def _lit(val, dtype, ct: CType) -> str:
    dt = np.dtype(dtype)
    v = np.asarray(val).item()
    if dt.kind == "f":
        v = float(v)
        if math.isnan(v):
            return f"({ct.real})NAN"
        if math.isinf(v):
            return f"({'-' if v < 0 else ''}({ct.real})INFINITY)"
        s = repr(v)
        if "e" not in s and "." not in s:
            s += ".0"
        return f"{s}{'f' if ct.real == 'float' else ''}"
    if dt == np.bool_:
        return "1" if v else "0"
    if dt.itemsize == 8:
        return f"INT64_C({int(v)})" if dt.kind == "i" else f"UINT64_C({int(v)})"
    return str(int(v))


_BINARY = {"add": "({a} + {b})", "sub": "({a} - {b})", "mul": "({a} * {b})", "div": "({a} / {b})",
           "eq": "({a} == {b})", "ne": "({a} != {b})", "lt": "({a} < {b})", "le": "({a} <= {b})",
           "gt": "({a} > {b})", "ge": "({a} >= {b})"}
_UNARY_F = {"exp": "exp", "log": "log", "sin": "sin", "cos": "cos", "tan": "tan", "tanh": "tanh", "sqrt": "sqrt",
            "floor": "floor", "ceil": "ceil", "expm1": "expm1", "log1p": "log1p", "atan": "atan", "asin": "asin",
            "acos": "acos", "sinh": "sinh", "cosh": "cosh", "cbrt": "cbrt"}
_ELEMENTWISE = set(_BINARY) | set(_UNARY_F) | {
    "neg", "abs", "sign", "max", "min", "and", "or", "not", "xor", "select_n", "convert_element_type", "integer_pow",
    "pow", "rem", "round", "is_finite", "atan2", "clamp", "rsqrt", "square", "copy", "copy_p", "logistic",
    "stop_gradient",
}
_STRUCTURAL = {"broadcast_in_dim", "reshape", "squeeze", "expand_dims", "slice", "dynamic_slice",
               "dynamic_update_slice", "concatenate", "stack", "dot_general", "iota", "transpose",
               "reduce_sum", "reduce_max", "reduce_min"}
_CALLS = {"jit", "pjit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr",
          "remat", "checkpoint"}
SUPPORTED = tuple(sorted(_ELEMENTWISE | _STRUCTURAL | _CALLS))


class _Emitter:
    def __init__(self, ct: CType, lines: list, prefix: str):
        self.ct, self.lines, self.prefix, self.n = ct, lines, prefix, 0
        self.indent = 1
        self.pinned: set = set()  # ids of storage an inlined call must not update in place
        self.dest: dict = {}  # jaxpr var -> the output storage it is computed into

    def fresh(self, shape, dtype) -> Storage:
        self.n += 1
        st = Storage(f"{self.prefix}{self.n}", shape, dtype)
        t = self.ct.of(dtype)
        self.w(f"{t} {st.name};" if not shape else f"{t} {st.name}[{st.size}];")
        return st

    def out_for(self, var) -> Storage:
        """Storage for the result ``var``: its destination when one was given (a function
        output written in place, :func:`emit_function` ``direct``), else a fresh local."""
        dst = self.dest.pop(var, None)
        if dst is not None:
            return dst
        return self.fresh(var.aval.shape, var.aval.dtype)

    def w(self, line: str):
        self.lines.append("    " * self.indent + line)

    # -- operands -------------------------------------------------------------------
    def read(self, env, atom):
        """Storage or a literal string for a jaxpr atom."""
        if _is_lit(atom):
            return _lit(atom.val, atom.aval.dtype, self.ct)
        return env[atom]

    @staticmethod
    def elem(x, flat: str) -> str:
        if isinstance(x, str):
            return x
        return x.at(flat) if x.shape else x.name

    # -- loops ---------------------------------------------------------------------
    def loop_nest(self, shape, body: Callable[[list], None]):
        """``for`` loops over ``shape`` (row-major); ``body(index_vars)`` writes the statements."""
        idx = []
        for d, n in enumerate(shape):
            v = f"i{self.indent}_{d}"
            self.w(f"for (int {v} = 0; {v} < {n}; ++{v}) {{")
            self.indent += 1
            idx.append(v)
        body(idx)
        for _ in shape:
            self.indent -= 1
            self.w("}")

    def flat_of(self, idx, shape, offsets=None) -> str:
        st = _strides(shape)
        terms = []
        for d, v in enumerate(idx):
            term = v if offsets is None or offsets[d] in (None, "0", 0) else f"({offsets[d]} + {v})"
            terms.append(term if st[d] == 1 else f"{term} * {st[d]}")
        return " + ".join(terms) if terms else "0"

    # -- the jaxpr -------------------------------------------------------------------
    def run(self, jaxpr, env, live_outs=None):
        """Emit ``jaxpr``; equations none of whose results reach a live output are
        left out (``live_outs``: one flag per outvar, default all)."""
        live_outs = [True] * len(jaxpr.outvars) if live_outs is None else live_outs
        live = {v for v, keep in zip(jaxpr.outvars, live_outs) if keep and not _is_lit(v)}
        kept = []
        for eqn in reversed(jaxpr.eqns):
            if any(o in live for o in eqn.outvars):
                kept.append(eqn)
                live.update(v for v in eqn.invars if not _is_lit(v))
        kept.reverse()
        uses = {}
        for i, eqn in enumerate(kept):
            for v in eqn.invars:
                if not _is_lit(v):
                    uses[v] = i
        for v in jaxpr.outvars:
            if not _is_lit(v):
                uses[v] = len(kept)
        for i, eqn in enumerate(kept):
            self.eqn(eqn, env, uses, i, live)

    def eqn(self, eqn, env, uses, i, live=None):
        name = eqn.primitive.name
        outs = eqn.outvars
        if name in _CALLS:
            sub = eqn.params.get("jaxpr") or eqn.params.get("call_jaxpr") or eqn.params.get("fun_jaxpr")
            if sub is None:
                raise UnsupportedPrimitive(f"primitive {name!r}: no inner jaxpr to inline")
            closed = sub if hasattr(sub, "consts") else None
            inner = sub.jaxpr if hasattr(sub, "jaxpr") else sub
            sub_env = {}
            if closed is not None:
                for cv, c in zip(inner.constvars, closed.consts):
                    sub_env[cv] = self.const(c)
            n_in = len(inner.invars)
            operands = eqn.invars[len(eqn.invars) - n_in:]
            # storage that a value living on after the call holds (or an operand passed
            # twice): not updated in place inside
            pinned = {id(s) for v, s in env.items() if isinstance(s, Storage) and uses.get(v, -1) > i}
            for a in operands:
                if not _is_lit(a) and sum(b is a for b in operands) > 1:
                    pinned.add(id(env[a]))
            pinned -= self.pinned
            self.pinned |= pinned
            for v, a in zip(inner.invars, operands):
                r = self.read(env, a)
                if isinstance(r, str):
                    s = self.fresh((), a.aval.dtype)
                    self.w(f"{s.name} = {r};")
                    r = s
                sub_env[v] = r
            # an operand of the call may be updated in place inside only if it dies here
            live_outs = [live is None or o in live for o in outs]
            self.run(inner, sub_env, live_outs)
            self.pinned -= pinned
            for o, io, keep in zip(outs, inner.outvars, live_outs):
                if not keep:
                    continue
                r = self.read(sub_env, io)
                if isinstance(r, str):
                    s = self.fresh((), o.aval.dtype)
                    self.w(f"{s.name} = {r};")
                    r = s
                env[o] = r
            return
        if name in _ELEMENTWISE:
            self.elementwise(eqn, env)
            return
        if name in _STRUCTURAL:
            getattr(self, "op_" + name)(eqn, env, uses, i)
            return
        raise UnsupportedPrimitive(
            f"primitive {name!r} is not supported by the C translator (ehra.deploy.cgen); supported: "
            f"{', '.join(SUPPORTED)}"
        )

    def const(self, c) -> Storage:
        c = np.asarray(c)
        self.n += 1
        st = Storage(f"{self.prefix}c{self.n}", c.shape, c.dtype)
        t = self.ct.of(c.dtype)
        vals = ", ".join(_lit(x, c.dtype, self.ct) for x in c.ravel()) if c.size else "0"
        if c.shape:
            self.w(f"static const {t} {st.name}[{c.size}] = {{{vals}}};")
        else:
            self.w(f"const {t} {st.name} = {vals};")
        return st

    # -- elementwise -----------------------------------------------------------------
    def elementwise(self, eqn, env):
        (o,) = eqn.outvars
        shape = o.aval.shape
        ins = [self.read(env, a) for a in eqn.invars]
        out = self.out_for(o)

        def body(idx):
            flat = self.flat_of(idx, shape)
            args = [self.elem(x, flat) for x in ins]
            self.w(f"{out.at(flat)} = {self.expr(eqn, args)};")

        self.loop_nest(shape, body)
        env[o] = out

    def expr(self, eqn, a) -> str:
        name, ct = eqn.primitive.name, self.ct
        in_dt = np.dtype(eqn.invars[0].aval.dtype) if eqn.invars else None
        out_dt = np.dtype(eqn.outvars[0].aval.dtype)
        is_f = in_dt is not None and in_dt.kind == "f"
        if name in _BINARY:
            return _BINARY[name].format(a=a[0], b=a[1])
        if name in _UNARY_F:
            return f"{ct.fn(_UNARY_F[name])}({a[0]})"
        if name == "neg":
            return f"(-{a[0]})"
        if name == "abs":
            return f"{ct.fn('fabs')}({a[0]})" if is_f else f"(({a[0]}) < 0 ? -({a[0]}) : ({a[0]}))"
        if name == "sign":
            one = _lit(1, in_dt, ct)
            return f"(({a[0]}) > 0 ? {one} : (({a[0]}) < 0 ? -{one} : ({a[0]})))"
        if name in ("max", "min"):
            op = ">" if name == "max" else "<"
            if is_f:  # XLA: NaN propagates
                return f"(({a[0]}) {op} ({a[1]}) || isnan({a[0]}) ? ({a[0]}) : ({a[1]}))"
            return f"(({a[0]}) {op} ({a[1]}) ? ({a[0]}) : ({a[1]}))"
        if name == "clamp":  # clamp(lo, x, hi)
            lo, x, hi = a
            return f"(({x}) < ({lo}) ? ({lo}) : (({x}) > ({hi}) ? ({hi}) : ({x})))"
        if name in ("and", "or", "xor"):
            op = {"and": "&", "or": "|", "xor": "^"}[name]
            return f"({a[0]} {op} {a[1]})"
        if name == "not":
            return f"(!{a[0]})" if in_dt == np.bool_ else f"(~{a[0]})"
        if name == "select_n":
            pred, cases = a[0], a[1:]
            if len(cases) == 2:
                return f"(({pred}) ? ({cases[1]}) : ({cases[0]}))"
            expr = cases[-1]
            for j in range(len(cases) - 2, -1, -1):
                expr = f"(({pred}) == {j} ? ({cases[j]}) : {expr})"
            return expr
        if name == "convert_element_type":
            if out_dt == np.bool_:
                return f"(({a[0]}) != 0)"
            return f"(({ct.of(out_dt)})({a[0]}))"
        if name == "integer_pow":
            y = int(eqn.params["y"])
            if y == 0:
                return _lit(1, out_dt, ct)
            base = "*".join([f"({a[0]})"] * abs(y))
            return f"({base})" if y > 0 else f"({_lit(1, out_dt, ct)} / ({base}))"
        if name == "square":
            return f"(({a[0]}) * ({a[0]}))"
        if name == "pow":
            return f"{ct.fn('pow')}({a[0]}, {a[1]})"
        if name == "atan2":
            return f"{ct.fn('atan2')}({a[0]}, {a[1]})"
        if name == "rsqrt":
            return f"({_lit(1, out_dt, ct)} / {ct.fn('sqrt')}({a[0]}))"
        if name == "logistic":
            return f"({_lit(1, out_dt, ct)} / ({_lit(1, out_dt, ct)} + {ct.fn('exp')}(-({a[0]}))))"
        if name == "rem":
            return f"{ct.fn('fmod')}({a[0]}, {a[1]})" if is_f else f"(({a[0]}) % ({a[1]}))"
        if name == "round":
            method = int(getattr(eqn.params["rounding_method"], "value", eqn.params["rounding_method"]))
            return f"{ct.fn('nearbyint' if method == 1 else 'round')}({a[0]})"
        if name == "is_finite":
            return f"(isfinite({a[0]}) != 0)"
        if name in ("copy", "copy_p", "stop_gradient"):
            return a[0]
        raise UnsupportedPrimitive(f"primitive {name!r}: no C expression")  # pragma: no cover

    # -- structural -----------------------------------------------------------------
    def _copy_map(self, out: Storage, src, out_shape, src_index: Callable[[list], str]):
        def body(idx):
            self.w(f"{out.at(self.flat_of(idx, out_shape))} = {self.elem(src, src_index(idx))};")

        self.loop_nest(out_shape, body)

    def op_broadcast_in_dim(self, eqn, env, uses, i):
        (o,), x = eqn.outvars, self.read(env, eqn.invars[0])
        shape = o.aval.shape
        out = self.out_for(o)
        bd = eqn.params["broadcast_dimensions"]
        in_shape = eqn.invars[0].aval.shape
        st = _strides(in_shape)

        def src(idx):
            terms = [f"{idx[bd[d]]} * {st[d]}" for d in range(len(in_shape)) if in_shape[d] != 1]
            return " + ".join(terms) if terms else "0"

        self._copy_map(out, x, shape, src)
        env[o] = out

    def _flatcopy(self, eqn, env):
        (o,), x = eqn.outvars, self.read(env, eqn.invars[0])
        out = self.out_for(o)
        self._copy_map(out, x, (out.size,) if o.aval.shape else (), lambda idx: idx[0] if idx else "0")
        env[o] = out

    def op_reshape(self, eqn, env, uses, i):
        self._flatcopy(eqn, env)

    def op_squeeze(self, eqn, env, uses, i):
        self._flatcopy(eqn, env)

    def op_expand_dims(self, eqn, env, uses, i):
        self._flatcopy(eqn, env)

    def op_slice(self, eqn, env, uses, i):
        (o,), x = eqn.outvars, self.read(env, eqn.invars[0])
        in_shape = eqn.invars[0].aval.shape
        start = eqn.params["start_indices"]
        strides = eqn.params["strides"] or (1,) * len(in_shape)
        st = _strides(in_shape)
        out = self.out_for(o)
        self._copy_map(out, x, o.aval.shape, lambda idx: " + ".join(
            f"({start[d]} + {idx[d]} * {strides[d]}) * {st[d]}" for d in range(len(in_shape))) or "0")
        env[o] = out

    def _starts(self, env, atoms, in_shape, size_shape):
        """Clamped start indices (XLA semantics) as C expressions."""
        starts = []
        for d, a in enumerate(atoms):
            s = self.read(env, a)
            s = self.elem(s, "0")
            hi = in_shape[d] - size_shape[d]
            v = self.fresh((), np.int64)
            self.w(f"{v.name} = (int64_t)({s});")
            self.w(f"{v.name} = {v.name} < 0 ? 0 : ({v.name} > {hi} ? {hi} : {v.name});")
            starts.append(v.name)
        return starts

    def op_dynamic_slice(self, eqn, env, uses, i):
        (o,), x = eqn.outvars, self.read(env, eqn.invars[0])
        in_shape = eqn.invars[0].aval.shape
        sizes = eqn.params["slice_sizes"]
        starts = self._starts(env, eqn.invars[1:], in_shape, sizes)
        out = self.out_for(o)
        st = _strides(in_shape)
        self._copy_map(out, x, o.aval.shape, lambda idx: " + ".join(
            f"({starts[d]} + {idx[d]}) * {st[d]}" for d in range(len(in_shape))) or "0")
        env[o] = out

    def op_dynamic_update_slice(self, eqn, env, uses, i):
        (o,) = eqn.outvars
        x, upd = self.read(env, eqn.invars[0]), self.read(env, eqn.invars[1])
        in_shape = eqn.invars[0].aval.shape
        up_shape = eqn.invars[1].aval.shape
        starts = self._starts(env, eqn.invars[2:], in_shape, up_shape)
        # in place when no value alive after this equation holds the operand's storage
        dies = (isinstance(x, Storage) and id(x) not in self.pinned
                and not any(s is x and uses.get(v, -1) > i for v, s in env.items()))
        if dies:
            out = x  # in place: the operand is not read again
        else:
            out = self.out_for(o)
            self._copy_map(out, x, (out.size,), lambda idx: idx[0])
        st = _strides(in_shape)

        def body(idx):
            dst = " + ".join(f"({starts[d]} + {idx[d]}) * {st[d]}" for d in range(len(in_shape))) or "0"
            self.w(f"{out.at(dst)} = {self.elem(upd, self.flat_of(idx, up_shape))};")

        self.loop_nest(up_shape, body)
        env[o] = out

    def _concat(self, eqn, env, dim):
        (o,) = eqn.outvars
        shape = o.aval.shape
        out = self.out_for(o)
        off = 0
        for a in eqn.invars:
            x = self.read(env, a)
            sh = a.aval.shape
            offs = [None] * len(shape)
            offs[dim] = off if off else None

            def body(idx, x=x, sh=sh, offs=offs):
                self.w(f"{out.at(self.flat_of(idx, shape, offs))} = {self.elem(x, self.flat_of(idx, sh))};")

            self.loop_nest(sh, body)
            off += sh[dim]
        env[o] = out

    def op_concatenate(self, eqn, env, uses, i):
        self._concat(eqn, env, eqn.params["dimension"])

    def op_stack(self, eqn, env, uses, i):
        (o,) = eqn.outvars
        axis = eqn.params["axis"]
        shape = o.aval.shape
        out = self.out_for(o)
        in_shape = eqn.invars[0].aval.shape
        for j, a in enumerate(eqn.invars):
            x = self.read(env, a)
            offs = [None] * len(shape)
            offs[axis] = j

            def body(idx, x=x, offs=offs):
                full = list(idx[:axis]) + ["0"] + list(idx[axis:])
                self.w(f"{out.at(self.flat_of(full, shape, offs))} = {self.elem(x, self.flat_of(idx, in_shape))};")

            self.loop_nest(in_shape, body)
        env[o] = out

    def op_iota(self, eqn, env, uses, i):
        (o,) = eqn.outvars
        shape, dim = o.aval.shape, eqn.params["dimension"]
        out = self.out_for(o)
        t = self.ct.of(o.aval.dtype)

        def body(idx):
            self.w(f"{out.at(self.flat_of(idx, shape))} = ({t}){idx[dim]};")

        self.loop_nest(shape, body)
        env[o] = out

    def op_transpose(self, eqn, env, uses, i):
        (o,), x = eqn.outvars, self.read(env, eqn.invars[0])
        perm = eqn.params["permutation"]
        in_shape = eqn.invars[0].aval.shape
        st = _strides(in_shape)
        out = self.out_for(o)
        self._copy_map(out, x, o.aval.shape, lambda idx: " + ".join(
            f"{idx[k]} * {st[perm[k]]}" for k in range(len(perm))) or "0")
        env[o] = out

    def op_dot_general(self, eqn, env, uses, i):
        (o,) = eqn.outvars
        (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
        if lb or rb:
            raise UnsupportedPrimitive("primitive 'dot_general' with batch dimensions is not supported")
        a, b = self.read(env, eqn.invars[0]), self.read(env, eqn.invars[1])
        ash, bsh = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
        afree = [d for d in range(len(ash)) if d not in lc]
        bfree = [d for d in range(len(bsh)) if d not in rc]
        cshape = tuple(ash[d] for d in lc)
        out = self.out_for(o)
        sa, sb = _strides(ash), _strides(bsh)
        zero = _lit(0, o.aval.dtype, self.ct)

        def body(idx):
            oi = self.flat_of(idx, o.aval.shape)
            acc = self.fresh((), o.aval.dtype)
            self.w(f"{acc.name} = {zero};")

            def inner(cidx):
                ai = [None] * len(ash)
                bi = [None] * len(bsh)
                for k, d in enumerate(afree):
                    ai[d] = idx[k]
                for k, d in enumerate(bfree):
                    bi[d] = idx[len(afree) + k]
                for k, (da, db) in enumerate(zip(lc, rc)):
                    ai[da] = bi[db] = cidx[k]
                af = " + ".join(f"{ai[d]} * {sa[d]}" for d in range(len(ash))) or "0"
                bf = " + ".join(f"{bi[d]} * {sb[d]}" for d in range(len(bsh))) or "0"
                self.w(f"{acc.name} += {self.elem(a, af)} * {self.elem(b, bf)};")

            self.loop_nest(cshape, inner)
            self.w(f"{out.at(oi)} = {acc.name};")

        self.indent += 1
        self.w("{")
        self.loop_nest(o.aval.shape, body)
        self.w("}")
        self.indent -= 1
        env[o] = out

    def _reduce(self, eqn, env, op):
        (o,), x = eqn.outvars, self.read(env, eqn.invars[0])
        axes = tuple(eqn.params["axes"])
        in_shape = eqn.invars[0].aval.shape
        out = self.out_for(o)
        kept = [d for d in range(len(in_shape)) if d not in axes]
        red_shape = tuple(in_shape[d] for d in axes)
        st = _strides(in_shape)
        dt = o.aval.dtype
        init = {"sum": _lit(0, dt, self.ct), "max": f"(-({self.ct.real})INFINITY)",
                "min": f"(({self.ct.real})INFINITY)"}[op]

        def body(idx):
            oi = self.flat_of(idx, o.aval.shape)
            self.w(f"{out.at(oi)} = {init};")

            def inner(ridx):
                full = [None] * len(in_shape)
                for k, d in enumerate(kept):
                    full[d] = idx[k]
                for k, d in enumerate(axes):
                    full[d] = ridx[k]
                xi = self.elem(x, " + ".join(f"{full[d]} * {st[d]}" for d in range(len(in_shape))) or "0")
                if op == "sum":
                    self.w(f"{out.at(oi)} += {xi};")
                else:
                    cmp = ">" if op == "max" else "<"
                    self.w(f"if ({xi} {cmp} {out.at(oi)} || isnan({xi})) {out.at(oi)} = {xi};")

            self.loop_nest(red_shape, inner)

        self.loop_nest(o.aval.shape, body)
        env[o] = out

    def op_reduce_sum(self, eqn, env, uses, i):
        self._reduce(eqn, env, "sum")

    def op_reduce_max(self, eqn, env, uses, i):
        self._reduce(eqn, env, "max")

    def op_reduce_min(self, eqn, env, uses, i):
        self._reduce(eqn, env, "min")


def primitives(jaxpr) -> set:
    """Every primitive name in ``jaxpr`` and its nested jaxprs."""
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for p in eqn.params.values():
            inner = getattr(p, "jaxpr", None)
            if inner is not None:
                out |= primitives(inner if hasattr(inner, "eqns") else inner.jaxpr)
            elif hasattr(p, "eqns"):
                out |= primitives(p)
    return out


def check_supported(closed, what: str) -> None:
    """Raise :class:`UnsupportedPrimitive` naming every primitive of ``closed`` the
    translator lacks."""
    missing = sorted(primitives(closed.jaxpr) - set(SUPPORTED))
    if missing:
        raise UnsupportedPrimitive(
            f"{what}: primitive(s) {', '.join(map(repr, missing))} not supported by the C translator "
            f"(ehra.deploy.cgen); supported: {', '.join(SUPPORTED)}"
        )


def emit_function(closed, in_storage: list, out_storage: list, ct: CType, prefix: str = "v",
                  direct: bool = False) -> list[str]:
    """C statements computing ``closed`` (a ClosedJaxpr) from ``in_storage`` into
    ``out_storage`` (one :class:`Storage` per invar / outvar; an output may alias an
    input of the same storage, then it is updated in place or left alone).

    ``direct``: compute each output of a top-level equation straight into its output
    storage (no local copy; no stack for an initial memory). Only valid when no input
    reads an output's storage (``init``, whose inputs are the parameters).

    Returns the lines of the function body (indented one level)."""
    check_supported(closed, "traced function")
    lines: list = []
    em = _Emitter(ct, lines, prefix)
    jaxpr = closed.jaxpr
    if direct:
        produced = {o for e in jaxpr.eqns for o in e.outvars}
        seen = set()
        for v, dst in zip(jaxpr.outvars, out_storage):
            if _is_lit(v):
                continue
            if v in produced and v not in seen:
                em.dest[v] = dst
            seen.add(v)
    env = {}
    for cv, c in zip(jaxpr.constvars, closed.consts):
        env[cv] = em.const(c)
    for v, s in zip(jaxpr.invars, in_storage):
        env[v] = s
    em.run(jaxpr, env)
    # write back: an output whose value lives in another output's storage is staged first
    results = [em.read(env, v) for v in jaxpr.outvars]
    targets = {id(s) for s in out_storage}
    staged = []
    for r, dst in zip(results, out_storage):
        if isinstance(r, Storage) and r is not dst and id(r) in targets:
            tmp = em.fresh(r.shape, r.dtype)
            em._copy_map(tmp, r, (tmp.size,) if r.shape else (), lambda idx: idx[0] if idx else "0")
            r = tmp
        staged.append(r)
    for r, dst in zip(staged, out_storage):
        if r is dst:
            continue
        if dst.shape:
            em._copy_map(dst, r, (dst.size,), lambda idx: idx[0])
        else:
            em.w(f"{dst.name} = {em.elem(r, '0')};")
    return lines
