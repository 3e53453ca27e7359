"""Batch-last vectorisation of a one-run JAX function: the runs as the minor, contiguous axis.

:func:`batch_last` turns ``f(args, t (), y (S,))`` (one run) into ``F(args, t (N,), Y (S, N))``
(N runs, the run index last). It is ``jax.vmap(f, in_axes=(None, 0, -1), out_axes=-1)`` with one
difference that matters on a CPU: every intermediate keeps the runs as its last axis. vmap's
batching rules move the batch axis to the front as soon as a batched array meets an unbatched
one (a law's parameter, say), so for formatrix's laws (arrays (..., n, d), d = 2 the minor axis)
XLA's loops then run over axes of 2 or 3 and vectorise poorly. Here the one-run function is
traced once to a jaxpr and re-emitted primitive by primitive on arrays shaped
``one_run_shape + (N,)``: elementwise primitives broadcast their unbatched operands along the
new last axis; structural ones (slices, reshapes, concatenations, broadcasts, transposes,
reductions) get the last axis appended to their parameters; nested jaxprs (``jit``,
``custom_jvp_call``) are entered; any other primitive falls back to ``jax.vmap`` of that one
primitive with the runs last (correct for every primitive, only its speed is vmap's).

The arithmetic is the one-run function's, primitive for primitive, so each run gets what the
one-run function gives it (to XLA's rounding choices). The laws stay written once, batch-first
and array-API generic; only the JAX engine's solver uses this.

Two re-emissions shape the program for XLA:CPU without changing the arithmetic (paper-leader's
batched right-hand side of 64 runs: 29 -> 13 us of CPU per call; the batch 13 % less CPU per run):

* a stack whose operands were all made by one cheap elementwise primitive from rows of one array
  (a small graph's edge differences ``x[j] - x[i]``, written edge by edge on static slices) is
  emitted as that primitive on the stacked rows, one fused loop instead of one per edge
  (:func:`_stack_hoisted`; bit for bit the same numbers);
* sines and cosines are computed once per value, inside a conditional (:func:`_trig`): XLA fuses
  an elementwise producer into each loop that reads it and evaluates it there again, which for
  paper-leader's headings was three times per evaluation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core as jcore

__all__ = ["batch_last"]

#: Primitives applied element by element to operands of one shape (and one output of it).
ELEMENTWISE = frozenset("""
    abs acos acosh add and asin asinh atan atan2 atanh cbrt ceil clamp convert_element_type copy copy_p cos cosh
    div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow is_finite le log log1p logistic lt max min
    mul ne neg nextafter not or pow real reduce_precision rem round rsqrt select_n sign sin sinh sqrt square
    stop_gradient sub tan tanh xor
""".split())
_CALL_KEYS = ("jaxpr", "call_jaxpr", "fun_jaxpr")


def batch_last(f):
    """``F(args, t, Y)``: ``f(args, t, y)`` of one run applied to N runs, t (N,), Y (S, N) -> (..., N).

    ``f`` returns one array (any shape); ``F`` returns it with a last axis of N. The one-run
    jaxpr is traced once per structure and shapes of ``args`` (kept with ``F``).
    ``F.fallbacks`` names the primitives that went through ``jax.vmap`` (none for formatrix's
    closed loops).
    """
    cache: dict = {}
    fallbacks: set = set()

    def F(args, t, Y):
        N = Y.shape[-1]
        if N == 1:       # one run: the function itself (XLA compiles it as written)
            t1 = jnp.reshape(jnp.asarray(t, Y.dtype), (-1,))[0]
            return f(args, t1, Y[..., 0])[..., None]
        leaves, treedef = jax.tree_util.tree_flatten(args)
        key = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves), Y.shape[:-1], Y.dtype)
        if key not in cache:
            def one(leaves_, t_, y_):
                return f(jax.tree_util.tree_unflatten(treedef, leaves_), t_, y_)
            specs = [jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)) for x in leaves]
            cache[key] = jax.make_jaxpr(one)(specs, jax.ShapeDtypeStruct((), Y.dtype),
                                             jax.ShapeDtypeStruct(Y.shape[:-1], Y.dtype))
        closed = cache[key]
        t = jnp.broadcast_to(jnp.asarray(t, Y.dtype), (N,))
        vals = [(x, False) for x in leaves] + [(t, True), (Y, True)]
        memo = {"pred": t[0] > 0}       # the conditionals' predicate (:func:`_trig`): any value will do
        (out,) = _interpret(closed.jaxpr, closed.consts, vals, N, fallbacks, memo)
        x, batched = out
        return x if batched else _bcast(x, N)

    F.fallbacks = fallbacks
    return F


def _bcast(x, N, memo=None):
    """An unbatched value (shape s) as a batched one (s + (N,)), once per value (``memo``)."""
    if memo is not None and id(x) in memo:
        return memo[id(x)][1]
    out = lax.broadcast_in_dim(jnp.asarray(x), jnp.shape(x) + (N,), tuple(range(jnp.ndim(x))))
    if memo is not None:
        memo[id(x)] = (x, out)          # x kept alive: its id stays its own
    return out


def _interpret(jaxpr, consts, args, N, fallbacks, memo=None):
    """Evaluate ``jaxpr`` on (value, batched) pairs; returns the outputs as pairs.

    ``memo`` keeps the broadcasts of unbatched values (each is broadcast once per call)."""
    memo = {} if memo is None else memo
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return v.val, False
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = (c, False)
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        if not any(b for _, b in ins):
            outs = eqn.primitive.bind(*[x for x, _ in ins], **eqn.params)
            outs = outs if eqn.primitive.multiple_results else [outs]
            outs = [(o, False) for o in outs]
        else:
            outs = _batched(eqn, ins, N, fallbacks, memo)
            if len(outs) == 1 and outs[0][1] and eqn.primitive.name in _HOISTED | {"slice", "squeeze"}:
                memo[("made", id(outs[0][0]))] = (outs[0][0], eqn, ins)      # how it was made (:func:`_stack_hoisted`)
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


#: Elementwise primitives computed in a loop of their own (:func:`_trig`), not fused into their users.
MATERIALISED = frozenset({"sin", "cos"})


def _trig(name, x, memo):
    """``sin(x)`` or ``cos(x)`` of a batched array, both computed once per value in a conditional.

    XLA:CPU fuses an elementwise producer into every fused loop that reads it, and into every part
    of a fused concatenation, and computes it there again for each: in paper-leader's right-hand
    side each heading's sine and cosine were evaluated three times per run (in the loops of the
    two acceleration components and of the angular acceleration), a third of the right-hand
    side's time. A conditional's branch is a computation XLA does not fuse across, so the sine and
    cosine are computed once into a buffer, and their users read it. Both branches are the same
    function (the predicate is any value of the data, one per call), so the result does not depend on it.
    """
    key = ("trig", id(x))
    if key not in memo:
        both = lambda v: (lax.sin(v), lax.cos(v))       # noqa: E731
        pred = memo["pred"] if "pred" in memo else jnp.reshape(x, (-1,))[0] > 0
        memo[key] = (x, lax.cond(pred, both, both, x))
    s, c = memo[key][1]
    return s if name == "sin" else c


def _batched(eqn, ins, N, fallbacks, memo):
    """One equation with at least one batched input: a list of (value, batched) outputs."""
    prim, params = eqn.primitive, dict(eqn.params)
    name = prim.name
    xs = [x for x, _ in ins]
    if name in MATERIALISED and not params.get("accuracy"):
        return [(_trig(name, xs[0], memo), True)]
    if name in ELEMENTWISE and not prim.multiple_results:
        shape = eqn.outvars[0].aval.shape
        ops = [x if b else _bcast(lax.broadcast_in_dim(jnp.asarray(x), shape, ()) if jnp.ndim(x) == 0 and shape
                                  else x, N, memo) for x, b in ins]
        return [(prim.bind(*ops, **params), True)]
    for key in _CALL_KEYS:
        inner = params.get(key)
        if isinstance(inner, jcore.ClosedJaxpr) and name in ("jit", "pjit", "closed_call", "core_call",
                                                            "custom_jvp_call", "custom_vjp_call",
                                                            "custom_vjp_call_jaxpr", "remat", "checkpoint"):
            return _interpret(inner.jaxpr, inner.consts, ins, N, fallbacks, memo)
    if name == "stack":
        return [_stack_hoisted(ins, params["axis"], eqn.outvars[0].aval.shape, N, memo)]
    if len(ins) == 1 or name in ("concatenate", "stack"):
        rule = _STRUCTURAL.get(name)
        if rule is not None:
            ops = [x if b else _bcast(x, N) for x, b in ins]
            return [(rule(ops, params, N), True)]
    fallbacks.add(name)
    return _fallback(eqn, ins)


#: Elementwise primitives that :func:`_stack_hoisted` moves after a stack (cheap: no transcendentals).
_HOISTED = frozenset({"add", "sub", "mul", "neg"})


def _stack_hoisted(ins, axis, shape, N, memo):
    """``stack(ins, axis)`` (one-run output shape ``shape``) as a (value, batched) pair, with the
    stack moved before the elementwise operations that made its operands.

    A law that writes a short vector component by component, such as the m edge differences
    ``x[j] - x[i]`` of a small graph as static slices, gives XLA m tiny loops of its own (18 loops of
    2 x 64 numbers for paper-leader's positions and velocities, each a kernel launch) and a
    concatenation. When every operand of the stack was made by the same cheap elementwise
    primitive (:data:`_HOISTED`, same parameters), the primitive is applied once to the stacked
    operands instead: ``stack(x[j_k] - x[i_k]) = stack(x[j_k]) - stack(x[i_k])``, and a stack of
    single-index slices of one array is that array's rows in one concatenation of slices. The
    arithmetic is the same, element by element (the same operations on the same numbers), so the
    result is bit for bit that of the plain stack."""
    axis = axis % len(shape)
    made = [memo.get(("made", id(x))) if b else None for x, b in ins]
    rows = _rows_of(made, memo)
    if rows is not None:
        X, a, idx = rows
        if idx == list(range(idx[0], idx[0] + len(idx))):
            out = lax.slice_in_dim(X, idx[0], idx[0] + len(idx), axis=a)
        else:
            out = lax.concatenate([lax.slice_in_dim(X, k, k + 1, axis=a) for k in idx], a)
        if a != axis:
            out = jnp.moveaxis(out, a, axis)
        return out, True
    if all(m is not None for m in made):
        eqns = [m[1] for m in made]
        e0 = eqns[0]
        one = e0.outvars[0].aval.shape
        if (e0.primitive.name in _HOISTED and all(e.primitive is e0.primitive and e.params == e0.params for e in eqns)
                and all(e.outvars[0].aval.shape == one for e in eqns)
                and all(len(e.invars) == len(e0.invars) for e in eqns)):
            cols = []
            for j in range(len(e0.invars)):
                col = [m[2][j] for m in made]
                if any(b for _, b in col):
                    leaf = _rows_of([memo.get(("made", id(x))) if b else None for x, b in col], memo)
                    if leaf is None or any(e.invars[j].aval.shape != one for e in eqns):
                        break
                    cols.append((_stack_hoisted(col, axis, shape, N, memo)[0], True))
                else:
                    cols.append((jnp.stack([jnp.broadcast_to(jnp.asarray(x), one) for x, _ in col], axis=axis), False))
            else:
                ops = [x if b else _bcast(x, N, memo) for x, b in cols]
                return e0.primitive.bind(*ops, **e0.params), True
    ops = [x if b else _bcast(x, N) for x, b in ins]
    return lax.stack_p.bind(*ops, axis=axis), True


def _rows_of(made, memo):
    """``(X, a, [k...])`` when every stacked operand is ``X[..., k, ...]`` (a slice of one index along
    axis a of one batched array X, that axis squeezed), else None."""
    leaves = []
    for m in made:
        if m is None or m[1].primitive.name != "squeeze" or len(m[1].params["dimensions"]) != 1:
            return None
        (x, b), = m[2]
        sl = ("made", id(x))
        if not b or sl not in memo or memo[sl][1].primitive.name != "slice":
            return None
        _, seq, (src,) = memo[sl]
        a = m[1].params["dimensions"][0]
        start, limit, strides = seq.params["start_indices"], seq.params["limit_indices"], seq.params.get("strides")
        full = [d for d in range(len(start)) if d != a]
        shape = src[0].shape
        if (strides not in (None, (1,) * len(start))) or limit[a] - start[a] != 1 or not src[1] \
                or any(start[d] != 0 or limit[d] != shape[d] for d in full):
            return None
        leaves.append((src[0], a, start[a]))
    if not leaves or any(X is not leaves[0][0] or a != leaves[0][1] for X, a, _ in leaves):
        return None
    return leaves[0][0], leaves[0][1], [k for _, _, k in leaves]


def _fallback(eqn, ins):
    """``jax.vmap`` of one primitive with the runs last (any primitive)."""
    prim, params = eqn.primitive, eqn.params

    def one(*a):
        out = prim.bind(*a, **params)
        return tuple(out) if prim.multiple_results else (out,)

    outs = jax.vmap(one, in_axes=tuple(-1 if b else None for _, b in ins), out_axes=-1)(*[x for x, _ in ins])
    return [(o, True) for o in outs]


def _broadcast_in_dim(ops, p, N):
    (x,) = ops
    shape = tuple(p["shape"]) + (N,)
    dims = tuple(p["broadcast_dimensions"]) + (len(p["shape"]),)
    return lax.broadcast_in_dim(x, shape, dims)


def _reshape(ops, p, N):
    (x,) = ops
    if p.get("dimensions") is not None:
        x = lax.transpose(x, tuple(p["dimensions"]) + (x.ndim - 1,))
    return lax.reshape(x, tuple(p["new_sizes"]) + (N,))


def _slice(ops, p, N):
    (x,) = ops
    strides = p.get("strides")
    return lax.slice(x, tuple(p["start_indices"]) + (0,), tuple(p["limit_indices"]) + (N,),
                     None if strides is None else tuple(strides) + (1,))


def _squeeze(ops, p, N):
    (x,) = ops
    return lax.squeeze(x, tuple(d % (x.ndim - 1) for d in p["dimensions"]))


def _concatenate(ops, p, N):
    return lax.concatenate(ops, p["dimension"])


def _stack(ops, p, N):
    return lax.stack_p.bind(*ops, **p)


def _transpose(ops, p, N):
    (x,) = ops
    return lax.transpose(x, tuple(p["permutation"]) + (x.ndim - 1,))


def _reduce(name):
    fn = {"reduce_sum": lax.reduce_sum_p, "reduce_max": lax.reduce_max_p, "reduce_min": lax.reduce_min_p,
          "reduce_prod": lax.reduce_prod_p, "reduce_and": lax.reduce_and_p, "reduce_or": lax.reduce_or_p}[name]

    def rule(ops, p, N):
        (x,) = ops
        return fn.bind(x, **p)
    return rule


def _rev(ops, p, N):
    (x,) = ops
    return lax.rev(x, tuple(p["dimensions"]))


_STRUCTURAL = {"broadcast_in_dim": _broadcast_in_dim, "reshape": _reshape, "slice": _slice, "squeeze": _squeeze,
               "concatenate": _concatenate, "stack": _stack, "transpose": _transpose, "rev": _rev,
               **{k: _reduce(k) for k in ("reduce_sum", "reduce_max", "reduce_min", "reduce_prod", "reduce_and",
                                          "reduce_or")}}
