"""The controller alone as dependency-free C99 for firmware: :func:`generate_c`, :func:`export_c`.

How the code is made (nothing here restates a law): :meth:`ClosedLoop.commands`, the one
definition every engine integrates, is traced by ``jax.make_jaxpr`` with the closed loop's
parameters as arguments, and the jaxpr is then evaluated once more, primitive by primitive, on
numpy *object* arrays whose entries are nodes of an expression graph (:class:`_Graph`): every
scalar of every intermediate array becomes one node, with common subexpressions shared and the
array bookkeeping (slices, reshapes, broadcasts, concatenations) resolved at generation time.
The graph is written out as straight-line C (one ``const double`` per node), with the
parameters as named constants. The laws are written against the array API and, for small
graphs, their JAX branches use static slices only (``formatrix._backend``), so a jaxpr of a
team is a few hundred scalar operations: unrolled code is the natural C for it (no loops, no
allocations, no libraries besides ``<math.h>``).

Why a jaxpr and not sympy: the laws already run on JAX tracers (the JAX engine traces the same
methods), while a sympy object namespace would need every ``_backend`` helper and every
``xp`` call to grow a third branch. Why not a hand-written C template: it would be a copy of
the law. The C is checked against the Python law to 1e-12 in the tests (compiled with
``cc -std=c99 -Wall -Wextra -Werror`` and called through ctypes).

Table look-ups are written too: a ``scan`` of static length is unrolled, a gather with one
dynamic index becomes a chain of comparisons (the waypoint spline's segment search). A
primitive the emitter does not write (a ``while_loop``, a ``cumsum``) is an error naming it, and
the reference when the reference is where it comes from.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from ..exceptions import FormatrixValueError
from ..simulation.deployment import model_limit
from .controller import closed_loop_of

__all__ = ["CCode", "generate_c", "export_c", "function_c", "c_law", "SUPPORTED_PRIMITIVES"]


class _Ref:
    """A node of the expression graph (an entry of an object array)."""

    __slots__ = ("id",)

    def __init__(self, i: int):
        self.id = i

    def __repr__(self):
        return f"v{self.id}"


def _key(a):
    return ("r", a.id) if isinstance(a, _Ref) else (type(a).__name__, repr(a))


_CTYPE = {"float64": "double", "bool": "int", "int32": "long", "int64": "long", "int8": "long", "uint8": "long",
          "uint32": "long", "int16": "long", "uint16": "long"}


def _ctype(dtype) -> str:
    name = np.dtype(dtype).name
    if name not in _CTYPE:
        raise FormatrixValueError(f"the C exporter writes float64, integer and boolean values; the law has {name} "
                                  "(JAX runs formatrix in float64: import formatrix.engines.jax_engine first)")
    return _CTYPE[name]


def _number(x, dtype):
    name = np.dtype(dtype).name
    if name == "bool":
        return bool(x)
    if name.startswith(("int", "uint")):
        return int(x)
    return float(x)


# Element-wise primitives: name -> (C template, value on constants). Templates take C
# expressions of the arguments; every argument is a variable, a constant or a literal, so a
# template needs no parentheses around its arguments.
_UNARY = {
    "neg": ("-{0}", np.negative), "sin": ("sin({0})", np.sin), "cos": ("cos({0})", np.cos),
    "tan": ("tan({0})", np.tan), "asin": ("asin({0})", np.arcsin), "acos": ("acos({0})", np.arccos),
    "atan": ("atan({0})", np.arctan), "sinh": ("sinh({0})", np.sinh), "cosh": ("cosh({0})", np.cosh),
    "tanh": ("tanh({0})", np.tanh), "exp": ("exp({0})", np.exp), "log": ("log({0})", np.log),
    "log1p": ("log1p({0})", np.log1p), "expm1": ("expm1({0})", np.expm1), "sqrt": ("sqrt({0})", np.sqrt),
    "rsqrt": ("1.0 / sqrt({0})", lambda a: 1.0 / np.sqrt(a)), "cbrt": ("cbrt({0})", np.cbrt),
    "floor": ("floor({0})", np.floor), "ceil": ("ceil({0})", np.ceil), "abs": ("fabs({0})", np.abs),
    "sign": ("(double)(({0} > 0.0) - ({0} < 0.0))", np.sign),
    "square": ("{0} * {0}", lambda a: a * a), "not": ("!{0}", np.logical_not),
    "logistic": ("1.0 / (1.0 + exp(-{0}))", lambda a: 1.0 / (1.0 + np.exp(-a))),
}
_BINARY = {
    "add": ("{0} + {1}", np.add), "sub": ("{0} - {1}", np.subtract),
    "mul": ("{0} * {1}", np.multiply), "div": ("{0} / {1}", np.divide),
    "max": ("fmax({0}, {1})", np.maximum), "min": ("fmin({0}, {1})", np.minimum),
    "atan2": ("atan2({0}, {1})", np.arctan2), "pow": ("pow({0}, {1})", np.power),
    "rem": ("fmod({0}, {1})", np.fmod),
    "lt": ("{0} < {1}", np.less), "le": ("{0} <= {1}", np.less_equal),
    "gt": ("{0} > {1}", np.greater), "ge": ("{0} >= {1}", np.greater_equal),
    "eq": ("{0} == {1}", np.equal), "ne": ("{0} != {1}", np.not_equal),
    "and": ("{0} && {1}", np.logical_and), "or": ("{0} || {1}", np.logical_or),
    # the total orders differ from < and <= only on NaN and on -0 vs +0
    "lt_to": ("{0} < {1}", np.less), "le_to": ("{0} <= {1}", np.less_equal),
}
#: Units of the plants' command kinds.
_UNITS = {"forces": "N", "wheel_torques": "N m", "wheel_speeds": "rad/s"}
_COMMUTATIVE = {"add", "mul", "max", "min", "eq", "ne", "and", "or"}
_STRUCTURAL = {"slice", "reshape", "squeeze", "broadcast_in_dim", "concatenate", "stack",
               "transpose", "rev", "copy", "iota", "split", "pad"}
_OTHER = {"integer_pow", "convert_element_type", "select_n", "clamp", "dot_general", "reduce_sum", "scan", "gather",
          "reduce_max", "reduce_min", "jit", "pjit", "custom_jvp_call"}
#: The JAX primitives the C exporter writes.
SUPPORTED_PRIMITIVES = tuple(sorted(set(_UNARY) | set(_BINARY) | _STRUCTURAL | _OTHER))


class UnsupportedPrimitive(FormatrixValueError):
    """A primitive of the traced law that the C exporter does not write."""

    def __init__(self, name: str):
        self.primitive = name
        super().__init__(name)


class _Graph:
    """Scalar expression graph with common subexpressions shared (one node per distinct expression).

    Leaves are inputs and parameters (``("input", c_name_key)``), numbers are Python constants
    (folded on the spot, IEEE double arithmetic as in C). Simplifications for finite values only:
    ``x + 0``, ``x - 0``, ``x * 1``, ``x / 1`` give x and ``x * 0`` gives 0 (what agent_rows'
    0/1 masks need), a constant ``select_n`` predicate picks its case.
    """

    def __init__(self):
        self.nodes: list[tuple] = []    # (op, args, ctype)
        self.memo: dict = {}

    def node(self, op, args, ctype):
        key = (op, tuple(_key(a) for a in args))
        ref = self.memo.get(key)
        if ref is None:
            ref = _Ref(len(self.nodes))
            self.nodes.append((op, tuple(args), ctype))
            self.memo[key] = ref
        return ref

    def leaf(self, kind, name, ctype="double"):
        return self.node(kind, (name,), ctype)

    def apply(self, op, args, dtype):
        const = all(not isinstance(a, _Ref) for a in args)
        if const and op in ("div", "rem") and _ctype(dtype) == "long":   # C's integer division: toward zero
            a, b = (int(x) for x in args)
            q = abs(a) // abs(b) * (1 if (a >= 0) == (b >= 0) else -1)
            return q if op == "div" else a - b * q
        if const:       # folded with C's IEEE semantics (NaN or inf, no exception)
            with np.errstate(all="ignore"):
                vals = [np.float64(a) if isinstance(a, float) else a for a in args]
                return _number((_UNARY if op in _UNARY else _BINARY)[op][1](*vals), dtype)
        if op in _UNARY:
            a = args[0]
            if op == "neg" and isinstance(a, _Ref) and self.nodes[a.id][0] == "neg":
                return self.nodes[a.id][1][0]
            return self.node(op, args, _ctype(dtype))
        a, b = args
        if op == "add":
            if _is(b, 0):
                return a
            if _is(a, 0):
                return b
        elif op == "sub":
            if _is(b, 0):
                return a
            if _is(a, 0):
                return self.apply("neg", (b,), dtype)
        elif op == "mul":
            if _is(a, 0) or _is(b, 0):
                return _number(0.0, dtype)
            if _is(b, 1):
                return a
            if _is(a, 1):
                return b
            if _is(b, -1):
                return self.apply("neg", (a,), dtype)
            if _is(a, -1):
                return self.apply("neg", (b,), dtype)
        elif op == "div" and _is(b, 1):
            return a
        if op in _COMMUTATIVE and str(_key(a)) > str(_key(b)):
            a, b = b, a
        return self.node(op, (a, b), _ctype(dtype))

    def select(self, pred, cases, dtype):
        if not isinstance(pred, _Ref):
            return cases[int(pred)]
        if len(cases) == 2 and _key(cases[0]) == _key(cases[1]):
            return cases[0]
        return self.node("select_n", (pred,) + tuple(cases), _ctype(dtype))

    def convert(self, x, dtype):
        ct = _ctype(dtype)
        if not isinstance(x, _Ref):
            return _number(x, dtype)
        if self.nodes[x.id][2] == ct:
            return x
        return self.node("convert", (x,), ct)


def _is(a, value) -> bool:
    return not isinstance(a, _Ref) and not isinstance(a, bool) and a == value


# ---------------------------------------------------------------------------- the jaxpr, element by element
def _objects(value) -> np.ndarray:
    """A numeric array (a jaxpr constant or literal) as an object array of Python numbers."""
    a = np.asarray(value)
    out = np.empty(a.shape, dtype=object)
    flat = a.reshape(-1)
    for i in range(flat.size):
        out.reshape(-1)[i] = _number(flat[i], a.dtype)
    return out


def _elementwise(fn, *arrays):
    arrays = [np.asarray(a, dtype=object) for a in arrays]
    shape = np.broadcast_shapes(*(a.shape for a in arrays))
    arrays = [np.broadcast_to(a, shape) for a in arrays]
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        out[idx] = fn(*(a[idx] for a in arrays))
    return out


def _fold(g, op, items, dtype):
    acc = items[0]
    for x in items[1:]:
        acc = g.apply(op, (acc, x), dtype)
    return acc


def _reduce(g, op, x, axes, dtype):
    axes = tuple(int(a) for a in axes)
    keep = [i for i in range(x.ndim) if i not in axes]
    moved = np.transpose(x, keep + list(axes))
    lead = tuple(x.shape[i] for i in keep)
    flat = moved.reshape(lead + (-1,))
    out = np.empty(lead, dtype=object)
    for idx in np.ndindex(*lead):
        out[idx] = _fold(g, op, list(flat[idx]), dtype)
    return out


def _dot_general(g, lhs, rhs, params, dtype):
    (lc, rc), (lb, rb) = params["dimension_numbers"]
    lf = [i for i in range(lhs.ndim) if i not in lc and i not in lb]
    rf = [i for i in range(rhs.ndim) if i not in rc and i not in rb]
    L = np.transpose(lhs, list(lb) + lf + list(lc))
    R = np.transpose(rhs, list(rb) + rf + list(rc))
    bs = tuple(lhs.shape[i] for i in lb)
    ls, rs = tuple(lhs.shape[i] for i in lf), tuple(rhs.shape[i] for i in rf)
    L = L.reshape(bs + (int(np.prod(ls)), -1))
    R = R.reshape(bs + (int(np.prod(rs)), -1))
    out = np.empty(bs + (L.shape[-2], R.shape[-2]), dtype=object)
    for b in np.ndindex(*bs):
        for i in range(L.shape[-2]):
            for j in range(R.shape[-2]):
                prods = [g.apply("mul", (L[b + (i, k)], R[b + (j, k)]), dtype) for k in range(L.shape[-1])]
                out[b + (i, j)] = _fold(g, "add", prods, dtype) if prods else _number(0, dtype)
    return out.reshape(bs + ls + rs)


def _gather(g, operand, indices, params, dtype):
    """A gather whose indices hold at most one dynamic value (a table look-up, ``xp.take(x, i)``):
    JAX's own gather, applied to the operand's element labels for each value the index can take,
    says which element each output picks; the output is the select chain over those values. The
    chain gives clip semantics outside the table (JAX's fill mode gives the fill value there: the
    laws clamp their indices first)."""
    import jax

    dyn = {x.id: x for x in indices.reshape(-1) if isinstance(x, _Ref)}
    if len(dyn) > 1:
        raise UnsupportedPrimitive("gather with several dynamic indices")
    labels = np.arange(operand.size, dtype=np.float64).reshape(operand.shape)
    flat = operand.reshape(-1)
    kw = dict(params)
    kw["fill_value"] = np.nan

    def picks(value):
        ind = np.array([value if isinstance(x, _Ref) else x for x in indices.reshape(-1)],
                       dtype=np.int64).reshape(indices.shape)
        return np.asarray(jax.lax.gather_p.bind(labels, ind, **kw))

    def chosen(lab):
        return flat[int(lab)] if np.isfinite(lab) else _number(params.get("fill_value") or np.nan, dtype)

    if not dyn:
        lab = picks(0)
        return _elementwise(chosen, _objects(lab))
    (r,) = dyn.values()
    options = [picks(v) for v in range(max(operand.shape))]
    out = np.empty(options[0].shape, dtype=object)
    for idx in np.ndindex(*out.shape):
        acc = chosen(options[-1][idx])
        for v in range(len(options) - 2, -1, -1):
            pred = g.apply("le" if v == 0 else "eq", (r, v), np.bool_)
            acc = g.select(pred, (acc, chosen(options[v][idx])), dtype)
        out[idx] = acc
    return out


def _scan(g, eqn, xs):
    """``lax.scan`` of a static length, unrolled: the body evaluated once per step on the carry."""
    p = eqn.params
    body, nc, nk, length = p["jaxpr"], p["num_consts"], p["num_carry"], p["length"]
    consts, carry, seqs = list(xs[:nc]), list(xs[nc:nc + nk]), xs[nc + nk:]
    steps = range(length - 1, -1, -1) if p["reverse"] else range(length)
    ys = []
    for i in steps:
        out = _interpret(g, body.jaxpr, body.consts, consts + carry + [x[i] for x in seqs])
        carry, y = out[:nk], out[nk:]
        ys.append(y)
    if p["reverse"]:
        ys = ys[::-1]
    stacked = [np.stack([y[j] for y in ys]) if ys else np.empty(v.aval.shape, dtype=object)
               for j, v in enumerate(eqn.outvars[nk:])]
    return carry + stacked


def _sub_jaxpr(params):
    for name in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        j = params.get(name)
        if j is not None:
            return (j.jaxpr, j.consts) if hasattr(j, "consts") else (j, ())
    return None


def _interpret(g: _Graph, jaxpr, consts, args):
    env = {}

    def read(v):
        if type(v).__name__ == "Literal":
            return _objects(v.val)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = _objects(c)
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        outs = _primitive(g, eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            if type(v).__name__ != "DropVar":
                env[v] = np.asarray(o, dtype=object).reshape(v.aval.shape)
    return [read(v) for v in jaxpr.outvars]


def _primitive(g: _Graph, eqn, xs):
    name, p = eqn.primitive.name, eqn.params
    dtype = eqn.outvars[0].aval.dtype
    if name in _UNARY:
        return [_elementwise(lambda a: g.apply(name, (a,), dtype), xs[0])]
    if name in _BINARY:
        return [_elementwise(lambda a, b: g.apply(name, (a, b), dtype), xs[0], xs[1])]
    if name == "integer_pow":
        y = int(p["y"])

        def power(a):
            acc = 1.0
            for _ in range(abs(y)):
                acc = g.apply("mul", (acc, a), dtype)
            return g.apply("div", (1.0, acc), dtype) if y < 0 else acc
        return [_elementwise(power, xs[0])]
    if name == "convert_element_type":
        return [_elementwise(lambda a: g.convert(a, p["new_dtype"]), xs[0])]
    if name == "select_n":
        return [_elementwise(lambda pr, *cs: g.select(pr, cs, dtype), *xs)]
    if name == "clamp":
        return [_elementwise(lambda lo, x, hi: g.apply("min", (g.apply("max", (x, lo), dtype), hi), dtype), *xs)]
    if name == "dot_general":
        return [_dot_general(g, xs[0], xs[1], p, dtype)]
    if name == "gather":
        return [_gather(g, xs[0], xs[1], p, dtype)]
    if name == "scan":
        return _scan(g, eqn, xs)
    if name in ("reduce_sum", "reduce_max", "reduce_min"):
        return [_reduce(g, {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min"}[name], xs[0], p["axes"], dtype)]
    if name == "slice":
        idx = tuple(slice(s, e, st) for s, e, st in zip(p["start_indices"], p["limit_indices"],
                                                          p["strides"] or (1,) * len(p["start_indices"])))
        return [xs[0][idx]]
    if name == "reshape":
        if p.get("dimensions") is not None:
            raise UnsupportedPrimitive("reshape with dimensions")
        return [np.reshape(xs[0], p["new_sizes"])]
    if name == "squeeze":
        return [np.squeeze(xs[0], axis=tuple(p["dimensions"]))]
    if name == "broadcast_in_dim":
        shape = list(p["shape"])
        tmp = [1] * len(shape)
        for src, dst in enumerate(p["broadcast_dimensions"]):
            tmp[dst] = xs[0].shape[src]
        return [np.broadcast_to(np.reshape(xs[0], tmp), shape).copy()]
    if name == "concatenate":
        return [np.concatenate(xs, axis=p["dimension"])]
    if name == "stack":
        return [np.stack(xs, axis=p["axis"])]
    if name == "transpose":
        return [np.transpose(xs[0], p["permutation"])]
    if name == "rev":
        return [np.flip(xs[0], axis=tuple(p["dimensions"]))]
    if name == "copy":
        return [xs[0]]
    if name == "iota":
        shape, dim = tuple(p["shape"]), p["dimension"]
        vals = np.broadcast_to(np.arange(shape[dim]).reshape([-1 if i == dim else 1 for i in range(len(shape))]), shape)
        return [_objects(vals.astype(p["dtype"]))]
    if name == "split":
        cuts = np.cumsum(p["sizes"])[:-1]
        return list(np.split(xs[0], cuts, axis=p["axis"]))
    if name == "pad":
        x, pad = xs
        cfg = p["padding_config"]
        if any(lo < 0 or hi < 0 or mid for lo, hi, mid in cfg):
            raise UnsupportedPrimitive("pad (negative or interior)")
        return [np.pad(x, [(lo, hi) for lo, hi, _ in cfg], constant_values=pad.item())]
    sub = _sub_jaxpr(p)
    if sub is not None and name in _OTHER:
        return _interpret(g, sub[0], sub[1], xs)
    raise UnsupportedPrimitive(name)


# ---------------------------------------------------------------------------- C text
def _literal(x) -> str:
    if isinstance(x, bool):
        return "1" if x else "0"
    if isinstance(x, int):
        return f"{x}L" if x >= 0 else f"({x}L)"
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "INFINITY" if x > 0 else "(-INFINITY)"
    s = repr(float(x))
    return s if x >= 0 and not s.startswith("-") else f"({s})"


def _body(g: _Graph, outputs, names) -> list[str]:
    """Straight-line C computing ``outputs`` (list of (lvalue, element)); ``names`` maps a leaf's
    key to its C expression. Only the nodes the outputs need are written (topological order is
    the graph's creation order)."""
    need = set()
    stack = [o.id for _, o in outputs if isinstance(o, _Ref)]
    while stack:
        i = stack.pop()
        if i in need:
            continue
        need.add(i)
        stack.extend(a.id for a in g.nodes[i][1] if isinstance(a, _Ref))
    expr = {}
    lines = []
    for i in sorted(need):
        op, args, ctype = g.nodes[i]
        if op in ("input", "param"):
            expr[i] = names[args[0]]
            continue
        cs = [expr[a.id] if isinstance(a, _Ref) else _literal(a) for a in args]
        if op in _UNARY:
            text = _UNARY[op][0].format(*cs)
        elif op == "rem" and ctype == "long":
            text = f"{cs[0]} % {cs[1]}"
        elif op in _BINARY:
            text = _BINARY[op][0].format(*cs)
        elif op == "select_n":      # select_n(p, case0, case1, ...): case p
            text = cs[-1]
            for k in range(len(cs) - 2, 0, -1):
                text = f"{cs[0]} == {k - 1} ? {cs[k]} : ({text})"
        elif op == "convert":
            text = f"({ctype}){cs[0]}"
        else:   # pragma: no cover - every node op is one of the above
            raise UnsupportedPrimitive(op)
        lines.append(f"    const {ctype} v{i} = {text};")
        expr[i] = f"v{i}"
    for lhs, o in outputs:
        lines.append(f"    {lhs} = {expr[o.id] if isinstance(o, _Ref) else _literal(float(o))};")
    return lines


# ---------------------------------------------------------------------------- the team's law
def _named_leaves(obj, path=()):
    """(name, value) of the pytree leaves of a parameter object, in JAX's flattening order."""
    fields = getattr(type(obj), "_pytree_fields", None)
    if fields is not None:
        for f in fields[0]:
            yield from _named_leaves(getattr(obj, f), path + (f,))
    elif isinstance(obj, (tuple, list)):
        for i, x in enumerate(obj):
            yield from _named_leaves(x, path + (str(i),))
    elif obj is not None:
        yield "_".join(path), obj


def _c_name(text: str) -> str:
    s = re.sub(r"[^0-9A-Za-z_]", "_", text).strip("_").lower() or "fx"
    return s if not s[0].isdigit() else "fx_" + s


@dataclass(frozen=True, kw_only=True)
class CCode:
    """The generated C of a team's controller (see :func:`generate_c`).

    Parameters
    ----------
    prefix : str
        Prefix of every C name and of the file names (``PREFIX.h``, ``PREFIX.c``).
    header, source, readme : str
        The texts of ``PREFIX.h``, ``PREFIX.c`` and ``README.md``.
    n, d, m : int
        Robots, dimension, edges.
    commands_kind : str
        The plant's command kind: ``"forces"`` [N] (n, d), ``"wheel_torques"`` [N m] (n, 3), ...
    commands_per_robot : int
        Commands per robot (d for forces, 3 for omni wheel torques).
    measurement : tuple of str
        The per-robot measurement's entries, in order (``x``, ``y``, ``vx``, ``vy``[, ``phi``, ``omega``]).
    neighbours : tuple of tuples, or None
        Robot i's neighbours (0-based), in the order the per-robot function takes them; None
        when the law is not local (no per-robot functions).
    not_local : str
        Why there are no per-robot functions ("" when there are).
    dynamic : bool
        Whether the law has the controller state zt (m,) [m] (dynamic formation law).
    files : dict
        File name -> path of the written files (:func:`export_c`; empty before writing).
    """

    prefix: str
    header: str
    source: str
    readme: str
    n: int
    d: int
    m: int
    commands_kind: str
    commands_per_robot: int
    measurement: tuple
    neighbours: tuple | None
    not_local: str = ""
    dynamic: bool = False
    files: dict = field(default_factory=dict)

    def write(self, folder) -> dict:
        """Write ``PREFIX.h``, ``PREFIX.c`` and ``README.md`` into ``folder`` (created); returns their paths.

        Parameters
        ----------
        folder : str or path
            The output folder.
        """
        from .._io import write_text

        os.makedirs(folder, exist_ok=True)
        paths = {}
        for name, text in ((f"{self.prefix}.h", self.header), (f"{self.prefix}.c", self.source),
                           ("README.md", self.readme)):
            paths[name] = os.path.join(folder, name)
            write_text(paths[name], text)
        return paths


def _trace(cl):
    """The jaxpr of the team's commands and of the dynamic law's zt rate, with the parameters as arguments."""
    from ..engines import jax_engine  # noqa: F401 - float64, pytrees
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree_util.tree_flatten(cl)
    lay = cl.layout

    def commands(params, t, r, v, phi, w, zt):
        loop = jax.tree_util.tree_unflatten(treedef, params)
        return loop.commands(t, loop.layout.pack(r, v, phi, w, zt))

    def zt_rate(params, t, *blocks):
        # the zt block of the one vector field (the plant's part is not reached by it, so not written)
        loop = jax.tree_util.tree_unflatten(treedef, params)
        return loop.layout.unpack(loop.rhs(t, loop.layout.pack(*blocks)))[4]

    f64 = jnp.float64
    spec = [None if b is None else jax.ShapeDtypeStruct(b.shape, f64) for b in lay.unpack(np.zeros(lay.size))]
    pos = spec[0]
    out = {"commands": jax.make_jaxpr(commands)(leaves, jax.ShapeDtypeStruct((), f64), *spec)}
    if lay.m_dynamic:
        out["zt_rate"] = jax.make_jaxpr(zt_rate)(leaves, jax.ShapeDtypeStruct((), f64), *spec)
        # zt on the Casimir leaf: the static law's zt (same leaves: `dynamic` is static structure)
        static_def = jax.tree_util.tree_structure(
            dataclasses.replace(cl, formation=dataclasses.replace(cl.formation, dynamic=False)))

        def zt_initial(params, r):
            loop = jax.tree_util.tree_unflatten(static_def, params)
            return loop.formation.evaluate(r, jnp.zeros_like(r))["zt"]
        out["zt_initial"] = jax.make_jaxpr(zt_initial)(leaves, pos)
    return leaves, out


def function_c(fn, shapes, name: str = "f") -> str:
    """C99 source of ``void NAME(const double in0[], ..., double out[])`` for a JAX-traceable
    function of float64 arrays with the given shapes (flat row-major in and out): the emitter
    :func:`generate_c` uses, for any function (tests check every supported primitive with it).

    Parameters
    ----------
    fn : callable
        ``fn(*arrays) -> array``, written with ``jax.numpy`` or the array API.
    shapes : sequence of tuples
        The shape of each argument.
    name : str
        The C function's name.

    >>> import jax.numpy as jnp
    >>> print(function_c(lambda x: jnp.sum(x * x), [(2,)], "sq"))   # doctest: +NORMALIZE_WHITESPACE
    #include <math.h>
    void sq(const double in0[], double out[])
    {
        (void)in0;
        const double v2 = in0[0] * in0[0];
        const double v3 = in0[1] * in0[1];
        const double v4 = v2 + v3;
        out[0] = v4;
    }
    <BLANKLINE>
    """
    from ..engines import jax_engine  # noqa: F401 - float64
    import jax
    import jax.numpy as jnp

    jx = jax.make_jaxpr(fn)(*[jax.ShapeDtypeStruct(tuple(sh), jnp.float64) for sh in shapes])
    g = _Graph()
    args, names = [], {}
    for k, sh in enumerate(shapes):
        obj = np.empty(tuple(sh), dtype=object)
        for j, idx in enumerate(np.ndindex(*sh)):
            obj[idx] = g.leaf("input", (f"in{k}", idx))
            names[(f"in{k}", idx)] = f"in{k}[{j}]"
        args.append(obj)
    (out,) = _interpret(g, jx.jaxpr, jx.consts, args)
    sig = ", ".join([f"const double in{k}[]" for k in range(len(shapes))] + ["double out[]"])
    outs = [(f"out[{j}]", out[idx]) for j, idx in enumerate(np.ndindex(*out.shape))]
    return "\n".join(["#include <math.h>", f"void {name}({sig})", "{"] + _unused(sig) + _body(g, outs, names) + ["}"]) + "\n"


def _unsupported_message(cl, prim: str) -> str:
    """The error for a primitive the emitter does not write, naming the reference when it is the
    reference's (each reference traced alone, its parameters as arguments, like the law)."""
    import jax
    import jax.numpy as jnp

    what = "the law"
    ext = cl.external
    refs = [getattr(ext, a) for a in ("reference", "frame_position", "frame_angle") if getattr(ext, a, None) is not None]
    for r in refs:
        leaves, treedef = jax.tree_util.tree_flatten(r)
        jx = jax.make_jaxpr(lambda ls, t: jax.tree_util.tree_unflatten(treedef, ls).evaluate(t))(leaves, jnp.float64(0.0))
        g = _Graph()
        args = [_objects(np.asarray(x, dtype=float)) for x in leaves] + [np.array(g.leaf("input", "t"), dtype=object)]
        try:
            _interpret(g, jx.jaxpr, jx.consts, args)
        except UnsupportedPrimitive:
            what = f"the reference {type(r).__name__}"
            break
    return (f"cannot export {what} to C: it uses the JAX primitive {prim!r}, which the C exporter does not write "
            "(formatrix.control.export_c.SUPPORTED_PRIMITIVES lists those it writes; the references ConstantReference, "
            "PaperPath and WaypointSpline are written)")


def generate_c(scenario_or_loop, *, prefix: str | None = None) -> CCode:
    """The team's control law as dependency-free C99 (see the module docstring for how it is made).

    Parameters
    ----------
    scenario_or_loop : Scenario, Problem or ClosedLoop
        Any team of point masses or omni-wheel bases, static or dynamic formation law, leader,
        position or no external control; references ConstantReference, PaperPath, WaypointSpline.
    prefix : str, optional
        Prefix of every C name and of the files (default: the scenario's name, as a C name).

    Returns
    -------
    CCode
        The header, the source and the README (``CCode.write(folder)`` writes them).

    >>> import formatrix as fx
    >>> code = fx.generate_c(fx.load_scenario("paper-leader"))
    >>> code.prefix, code.commands_kind, code.neighbours[0]
    ('paper_leader', 'wheel_torques', (1, 2))
    >>> "void paper_leader_team_commands(" in code.header
    True
    """
    cl = closed_loop_of(scenario_or_loop, "export_c")
    name = getattr(scenario_or_loop, "name", None)
    if prefix is None:
        prefix = _c_name(name) if isinstance(name, str) and name else "fx"
    elif not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise FormatrixValueError(f"`prefix` must be a C identifier (letters, digits, _), got {prefix!r}")
    p = prefix
    from .._backend import UNROLL_EDGES

    if cl.graph.m > UNROLL_EDGES:
        raise FormatrixValueError(f"export-c writes unrolled code for teams of at most {UNROLL_EDGES} edges (where the "
                                  f"laws' JAX form uses static slices); this team has {cl.graph.m}")
    leaves, traced = _trace(cl)
    lay = cl.layout
    n, d, m = lay.n, lay.d, cl.graph.m
    dynamic = bool(lay.m_dynamic)
    kind = getattr(cl.plant, "commands_kind", "wheel_torques" if cl.plant.rigid_body else "forces")
    # the measurement blocks, as the state layout has them: (name, shape, unit, per-robot labels)
    shapes = [None if b is None else b.shape for b in lay.unpack(np.zeros(lay.size))]
    xyz = ["x", "y", "z"][:d]
    blocks = [(nm, sh, u, lab) for nm, sh, u, lab in (
        ("positions", shapes[0], "m", xyz),
        ("velocities", shapes[1], "m/s", ["v" + c for c in xyz] if len(shapes[1]) == 2 else ["v"]),
        # headings (n,) and turn rates, or a quadrotor's quaternions (n, 4) and body rates (n, 3)
        ("angles", shapes[2], "rad" if shapes[2] is None or len(shapes[2]) == 1 else "1",
         ["phi"] if shapes[2] is None or len(shapes[2]) == 1 else ["qw", "qx", "qy", "qz"]),
        ("angular_velocities", shapes[3], "rad/s",
         ["omega"] if shapes[3] is None or len(shapes[3]) == 1 else ["wx", "wy", "wz"])) if sh is not None]

    g = _Graph()
    # parameters: one named constant per pytree leaf
    named = list(_named_leaves(cl))
    if len(named) != len(leaves) or any(np.shape(a) != np.shape(b) for (_, a), b in zip(named, leaves)):
        named = [(f"param{k}", x) for k, x in enumerate(leaves)]    # pragma: no cover - a pytree of another shape
    params, param_args, param_names = [], [], {}
    for (pname, value), _ in zip(named, leaves):
        cname = f"{p}_{_c_name(pname)}"
        arr = np.asarray(value, dtype=float)
        obj = np.empty(arr.shape, dtype=object)
        for k, idx in enumerate(np.ndindex(*arr.shape)):
            key = f"{cname}[{k}]" if arr.ndim else cname
            obj[idx] = g.leaf("param", key)
            param_names[key] = key
        params.append((cname, arr, pname))
        param_args.append(obj)

    def inputs(block, shape):
        obj = np.empty(shape, dtype=object)
        for k, idx in enumerate(np.ndindex(*shape)):
            key = (block, idx) if shape else (block, ())
            obj[idx] = g.leaf("input", key)
        return obj

    t = inputs("t", ())
    measured = [inputs(nm, sh) for nm, sh, _, _ in blocks]
    r, v = measured[0], measured[1]
    zt = inputs("zt", (m,)) if dynamic else None
    jx = traced["commands"]
    args = list(param_args) + [t] + measured + ([zt] if dynamic else [])
    try:
        (U,) = _interpret(g, jx.jaxpr, jx.consts, args)
        K = U.shape[-1]
        extra = {}
        if dynamic:
            jr = traced["zt_rate"]
            (extra["zt_rate"],) = _interpret(g, jr.jaxpr, jr.consts, args)
            ji = traced["zt_initial"]
            (extra["zt_initial"],) = _interpret(g, ji.jaxpr, ji.consts, list(param_args) + [r])
    except UnsupportedPrimitive as exc:
        raise FormatrixValueError(_unsupported_message(cl, exc.primitive)) from None

    # which robots' measurements each node needs (a bit per robot)
    deps = [0] * len(g.nodes)
    for i, (op, a, _) in enumerate(g.nodes):
        if op == "input":
            block, idx = a[0]
            if block not in ("t", "zt"):
                deps[i] = 1 << int(idx[0])
            continue
        for x in a:
            if isinstance(x, _Ref):
                deps[i] |= deps[x.id]
    graph = cl.graph
    nbrs = [sorted({int(b) for a_, b in graph.edges if a_ == i} | {int(a_) for a_, b in graph.edges if b == i})
            for i in range(n)]
    not_local = ""
    for i in range(n):
        need = 0
        for k in range(K):
            o = U[i, k]
            if isinstance(o, _Ref):
                need |= deps[o.id]
        outside = [j for j in range(n) if need >> j & 1 and j != i and j not in nbrs[i]]
        if outside:
            not_local = (f"robot {graph.label(i)}'s commands need the measurements of robot {graph.label(outside[0])}, "
                         "which is not its neighbour")
            break
    if dynamic and not not_local:
        not_local = "the dynamic law's state zt lives on the edges, shared by two robots: use the team function"

    meas = tuple(label for _, _, _, labels in blocks for label in labels)
    S = len(meas)

    def team_names():
        names = dict(param_names)
        names[("t", ())] = "t"
        for nm, sh, _, _ in blocks + ([("zt", (m,), "", ())] if dynamic else []):
            for k, idx in enumerate(np.ndindex(*sh)):
                names[(nm, idx)] = f"{nm}[{k}]"
        return names

    def robot_names(i):
        names = dict(param_names)
        names[("t", ())] = "t"
        for j in [i] + nbrs[i]:
            base = "own[{}]" if j == i else "neighbours[" + str(nbrs[i].index(j) * S) + " + {}]"
            o = 0
            for nm, sh, _, labels in blocks:
                for a in range(len(labels)):
                    names[(nm, (j, a) if len(sh) == 2 else (j,))] = base.format(o + a)
                o += len(labels)
        return names

    P = p.upper()
    unit = _UNITS.get(kind, "model units")
    team_args = ("double t, " + ", ".join(f"const double {nm}[]" for nm, _, _, _ in blocks)
                 + (", const double zt[]" if dynamic else "") + ", double commands[]")
    H = [f"/* {p}.h: the controller of formatrix scenario {name or p!r}, generated by `formatrix export-c`.",
         " * Generated from the one model definition (ClosedLoop.commands traced by JAX); do not edit.",
         " * Units: SI. Arrays are flat, row-major. See README.md. */",
         f"#ifndef {P}_H", f"#define {P}_H", "",
         f"#define {P}_N {n}            /* robots */", f"#define {P}_D {d}            /* dimension */",
         f"#define {P}_M {m}            /* edges (ECBs) */",
         f"#define {P}_COMMANDS {K}     /* commands per robot: {kind.replace('_', ' ')} [{unit}] */",
         f"#define {P}_MEASUREMENT {S}  /* per-robot measurement: {', '.join(meas)} */",
         f"#define {P}_DYNAMIC {int(dynamic)}      /* 1: the law has the state zt[{P}_M] [m] */",
         f"#define {P}_LOCAL {int(not not_local)}        /* 1: per-robot functions exist */", "",
         "/* the scenario's parameters (the closed loop's, as the simulator uses them) */"]
    C = [f"/* {p}.c: generated by `formatrix export-c` from the one model definition; do not edit. */",
         f'#include "{p}.h"', "#include <math.h>", "",
         f"const int {p}_edges[{m}][2] = {{{', '.join(f'{{{int(a_)}, {int(b)}}}' for a_, b in graph.edges)}}};"]
    H.append(f"extern const int {p}_edges[{m}][2];   /* (tail i, head j), 0-based: z_k = |r_j - r_i| */")
    for cname, arr, pname in params:
        shape = "x".join(map(str, arr.shape)) or "scalar"
        if arr.ndim:
            H.append(f"extern const double {cname}[{arr.size}];   /* {pname}, shape {shape} */")
            C.append(f"const double {cname}[{arr.size}] = {{{', '.join(_literal(float(x)) for x in arr.ravel())}}};")
        else:
            H.append(f"extern const double {cname};   /* {pname} */")
            C.append(f"const double {cname} = {_literal(float(arr))};")
    limit = model_limit(cl.plant)
    if limit is not None:       # the motors' limit: the law's commands are not clipped, the driver clips
        H.append(f"extern const double {p}_command_limit[{n}];   /* the robot model's actuator limit [{unit}], per robot */")
        C.append(f"const double {p}_command_limit[{n}] = {{{', '.join(_literal(float(x)) for x in limit)}}};")
    H += ["", "/* The whole team: t [s]; " + "; ".join(f"{nm}[{int(np.prod(sh))}] [{u}]" for nm, sh, u, _ in blocks)
          + (f"; zt[{m}] [m] (the controller state)" if dynamic else "")
          + f";\n   commands [{P}_N * {P}_COMMANDS] {kind.replace('_', ' ')} [{unit}]. */",
          f"void {p}_team_commands({team_args});"]
    outs = [(f"commands[{i * K + k}]", U[i, k]) for i in range(n) for k in range(K)]
    C += ["", f"void {p}_team_commands({team_args})", "{"] + _unused(team_args)
    C += _body(g, outs, team_names()) + ["}"]
    if dynamic:
        zargs = team_args.replace("double commands[]", "double zt_rate[]")
        sargs = team_args.replace(", const double zt[]", "")
        call = "t, " + ", ".join(nm for nm, _, _, _ in blocks) + ", s->zt, "
        H += ["", "/* The dynamic law's state: zt_rate[M] = dzt/dt [m/s] = F(r) rdot; zt_initial: zt on the",
              "   Casimir leaf (|r_j - r_i| - z*), the state at the first step. */",
              f"void {p}_zt_rate({zargs});", f"void {p}_zt_initial(const double positions[], double zt[]);",
              "", "/* A stateful controller, as fx.controller: zt starts on the Casimir leaf at the first step",
              "   and is integrated by the trapezoid rule between steps. */",
              f"typedef struct {{ int started; double t; double zt[{m}]; double zt_rate[{m}]; }} {p}_state;",
              f"void {p}_reset({p}_state *s);",
              f"void {p}_step({p}_state *s, {sargs});"]
        C += ["", f"void {p}_zt_rate({zargs})", "{"] + _unused(zargs)
        C += _body(g, [(f"zt_rate[{k}]", extra["zt_rate"][k]) for k in range(m)], team_names()) + ["}"]
        C += ["", f"void {p}_zt_initial(const double positions[], double zt[])", "{"]
        C += _body(g, [(f"zt[{k}]", extra["zt_initial"][k]) for k in range(m)], team_names()) + ["}"]
        C += ["", f"void {p}_reset({p}_state *s) {{ s->started = 0; }}", "",
              f"void {p}_step({p}_state *s, {sargs})", "{", f"    double rate[{m}];", "    int k;",
              "    if (!s->started) {", f"        {p}_zt_initial(positions, s->zt);",
              f"        {p}_zt_rate({call}rate);", "    } else {",
              f"        {p}_zt_rate({call}rate);",
              f"        for (k = 0; k < {m}; k++) s->zt[k] += 0.5 * (t - s->t) * (s->zt_rate[k] + rate[k]);",
              "    }", f"    for (k = 0; k < {m}; k++) s->zt_rate[k] = rate[k];",
              "    s->started = 1;", "    s->t = t;",
              f"    {p}_team_commands({call}commands);", "}"]
    neighbours = None
    if not not_local:
        neighbours = tuple(tuple(x) for x in nbrs)
        rargs = "double t, const double own[], const double neighbours[], double commands[]"
        H += ["", f"/* One robot: own[{P}_MEASUREMENT] its measurement ({', '.join(meas)}); neighbours[k * {P}_MEASUREMENT + .]",
              f"   those of its neighbours in the order of {p}_neighbours_I; commands[{P}_COMMANDS] [{unit}]. */",
              f"extern const int {p}_neighbour_count[{n}];"]
        C += ["", f"const int {p}_neighbour_count[{n}] = {{{', '.join(str(len(x)) for x in nbrs)}}};"]
        for i in range(n):
            if nbrs[i]:
                H.append(f"extern const int {p}_neighbours_{i}[{len(nbrs[i])}];   /* robot {graph.label(i)} */")
                C.append(f"const int {p}_neighbours_{i}[{len(nbrs[i])}] = {{{', '.join(map(str, nbrs[i]))}}};")
        for i in range(n):
            H.append(f"void {p}_robot_{i}_commands({rargs});")
            C += ["", f"void {p}_robot_{i}_commands({rargs})", "{"] + _unused(rargs)
            C += _body(g, [(f"commands[{k}]", U[i, k]) for k in range(K)], robot_names(i)) + ["}"]
        H += [f"/* robot 0..{n - 1}: returns 0, or -1 for another index */",
              f"int {p}_robot_commands(int robot, {rargs});"]
        C += ["", f"int {p}_robot_commands(int robot, {rargs})", "{", "    switch (robot) {"]
        C += [f"    case {i}: {p}_robot_{i}_commands(t, own, neighbours, commands); return 0;" for i in range(n)]
        C += ["    default: return -1;", "    }", "}"]
    H += ["", f"#endif /* {P}_H */", ""]
    C.append("")
    code = CCode(prefix=p, header="\n".join(H), source="\n".join(C), readme="", n=n, d=d, m=m,
                 commands_kind=kind, commands_per_robot=K, measurement=meas, neighbours=neighbours,
                 not_local=not_local, dynamic=dynamic)
    return dataclasses.replace(code, readme=_readme(code, name or p, graph, blocks, cl.kind == "leader"))


def _unused(args: str) -> list[str]:
    """``(void)x;`` for every input parameter of a C signature: a law need not read all of them
    (the formation law alone ignores t), and -Wextra would flag it."""
    names = [a.split()[-1].rstrip("[]") for a in args.split(",")]
    return [f"    (void){x};" for x in names if x not in ("commands", "zt_rate", "out")]


def _readme(code: CCode, name: str, graph, blocks, leader: bool) -> str:
    p, n, d, m = code.prefix, code.n, code.d, code.m
    K = code.commands_per_robot
    unit = _UNITS.get(code.commands_kind, "model units")
    names = ", ".join(nm for nm, _, _, _ in blocks)
    labels = ", ".join(f"{i} = {graph.label(i)}" for i in range(n))
    lines = [f"# C controller of `{name}`", "",
             "Generated by `formatrix export-c` from the one model definition (`ClosedLoop.commands`, traced by",
             "JAX and written out scalar by scalar); the same law the simulator integrates. Do not edit: export again.",
             "Plain C99, no dependency but `<math.h>`:", "", "```sh",
             f"cc -std=c99 -O2 -c {p}.c        # link with -lm", "```", "",
             "## Shapes and units", "",
             f"* {n} robots ({labels}), dimension {d}, {m} edges (`{p}_edges`: tail, head, 0-based).",
             "* Arrays are flat and row-major: "
             + ", ".join(f"`{nm}[{'i * ' + str(sh[1]) + ' + a' if len(sh) == 2 else 'i'}]` [{u}]" for nm, sh, u, _ in blocks) + ".",
             f"* `commands[i * {K} + k]`: robot i's {code.commands_kind.replace('_', ' ')} [{unit}], {K} per robot.",
             "* `t` [s]: the time since the start of the manoeuvre (time-varying references read it).", "",
             "## The team in one call", "", "```c", f'#include "{p}.h"',
             "double " + ", ".join(f"{nm}[{int(np.prod(sh))}]" for nm, sh, _, _ in blocks)
             + f", commands[{n * K}];", "/* ... fill in the measurement ... */"]
    if code.dynamic:
        lines += [f"{p}_state s;", f"{p}_reset(&s);", "/* every sample: */",
                  f"{p}_step(&s, t, {names}, commands);", "```", "",
                  "The dynamic formation law keeps the state `zt` (one per edge, [m]): `"
                  f"{p}_step` starts it on the Casimir leaf (`{p}_zt_initial`) and integrates `zt' = F(r) rdot`",
                  f"(`{p}_zt_rate`) by the trapezoid rule between steps, as `fx.controller` does;",
                  f"`{p}_team_commands(t, {names}, zt, commands)` is the law at a given zt."]
    else:
        lines += [f"{p}_team_commands(t, {names}, commands);", "```", "",
                  "The law has no state of its own: the call depends only on `t` and the measurement"
                  + (" (the leader's integral term `K_Ia at` acts on the measured position error)." if leader else ".")]
    lines += [""]
    if code.neighbours is not None:
        lines += ["## One robot", "",
                  f"The law is local: robot i's commands need only its own measurement and its neighbours'.",
                  f"`own[{len(code.measurement)}]` = ({', '.join(code.measurement)}); `neighbours[k * {len(code.measurement)} + .]`"
                  f" the same for its neighbours, in the order of `{p}_neighbours_i` (`{p}_neighbour_count[i]` of them):", "",
                  "```c", f"{p}_robot_commands(i, t, own, neighbours, commands);   /* or {p}_robot_<i>_commands */", "```", "",
                  "| robot | neighbours (0-based) |", "|---|---|"]
        lines += [f"| {i} ({graph.label(i)}) | {', '.join(map(str, nb)) or '-'} |" for i, nb in enumerate(code.neighbours)]
        lines.append("")
    else:
        lines += ["## One robot", "", f"No per-robot functions: {code.not_local}.", ""]
    lines += ["## Parameters", "",
              f"The scenario's parameters are the constants `{p}_...` of `{p}.h` (named after the closed loop's fields:",
              "formation coupling, damping, external and orientation gains, references); the events of a scenario",
              "(failures, topology changes) are not part of the exported law.",
              "The commands are the law's, not clipped: the motor driver enforces its limits"
              + (f" (the robot model's, `{p}_command_limit[i]` [{unit}])." if "_command_limit[" in code.header else "."), ""]
    return "\n".join(lines)


def export_c(scenario_or_loop, out, *, prefix: str | None = None) -> CCode:
    """Write the team's controller as C99 into the folder ``out``: ``PREFIX.h``, ``PREFIX.c``, ``README.md``.

    Parameters
    ----------
    scenario_or_loop : Scenario, Problem or ClosedLoop
        As in :func:`generate_c`.
    out : str or path
        The output folder (created).
    prefix : str, optional
        As in :func:`generate_c`.

    >>> import tempfile
    >>> import formatrix as fx
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     sorted(fx.export_c(fx.load_scenario("paper-position"), folder).files)
    ['README.md', 'paper_position.c', 'paper_position.h']
    """
    code = generate_c(scenario_or_loop, prefix=prefix)
    files = code.write(out)
    return dataclasses.replace(code, files=files)


def c_law(closed_loop):
    """``law(t, y) -> commands``: the team function of :func:`generate_c`, compiled by the system C
    compiler (``cc -std=c99 -O2``) and called through ctypes (``fx.controller(..., engine="c")``).

    Parameters
    ----------
    closed_loop : ClosedLoop
        The team; ``y`` is its flat state (:class:`~formatrix.closedloop.StateLayout`), zt included
        under the dynamic law.
    """
    import ctypes
    import shutil
    import subprocess
    import tempfile

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise FormatrixValueError("engine='c' needs a C compiler (cc or gcc) on the PATH")
    code = generate_c(closed_loop, prefix="fx_law")
    with tempfile.TemporaryDirectory(prefix="formatrix-c-") as folder:
        files = code.write(folder)
        lib_path = os.path.join(folder, "libfx_law.so")
        done = subprocess.run([cc, "-std=c99", "-O2", "-shared", "-fPIC", "-o", lib_path, files["fx_law.c"], "-lm"],
                              capture_output=True, text=True)
        if done.returncode:
            raise FormatrixValueError(f"the C compiler failed on the generated code: {done.stderr.strip()[:2000]}")
        lib = ctypes.CDLL(lib_path)      # mapped: the file may go
    fn = lib.fx_law_team_commands
    lay = closed_loop.layout
    n_args = sum(b is not None for b in lay.unpack(np.zeros(lay.size)))
    fn.argtypes = [ctypes.c_double] + [ctypes.c_void_p] * (n_args + 1)
    fn.restype = None
    shape = (code.n, code.commands_per_robot)

    def law(t, y):
        blocks = [np.ascontiguousarray(b, dtype=np.float64) for b in lay.unpack(np.asarray(y, dtype=np.float64))
                  if b is not None]
        out = np.empty(shape)
        fn(float(t), *[b.ctypes.data for b in blocks], out.ctypes.data)
        return out

    law.library = lib        # keeps the library loaded as long as the law lives
    return law
