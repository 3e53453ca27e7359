"""The batch-last vectorisation of the JAX engine (formatrix.engines.batching) computes what
the one-run function computes, run by run: for every built-in closed loop (against the numpy
engine's batch-first rhs and against ``jax.vmap``), without falling back to vmap for any of
their primitives, and for functions whose primitives take the fallback (gathers, sorts, dot
products, loops)."""

import numpy as np
import pytest

jax = pytest.importorskip("jax")

import formatrix as fx  # noqa: E402
from formatrix.engines import batching, jax_engine  # noqa: E402,F401  (the engine enables float64)
import jax.numpy as jnp  # noqa: E402


@pytest.mark.parametrize("name", sorted(fx.list_scenarios()))
def test_closed_loop_rhs_batch_last_is_the_rhs_run_by_run(name):
    cl = fx.load_scenario(name).problem.closed_loop
    y0 = fx.load_scenario(name).problem.y0()
    rng = np.random.default_rng(7)
    N = 5
    Y = y0[None] + 0.05 * rng.standard_normal((N, y0.size))
    T = np.array([0.0, 0.7, 3.1, 12.5, 55.0])
    F = batching.batch_last(lambda a, t, y: a.rhs(t, y))
    out = np.asarray(jax.jit(F)(cl, jnp.asarray(T), jnp.asarray(Y.T)))       # (S, N)
    assert out.shape == (y0.size, N)
    assert F.fallbacks == set()                     # every primitive of the laws kept batch-last
    ref = cl.rhs(T, Y)                              # numpy, batch-first
    np.testing.assert_allclose(out.T, ref, rtol=1e-12, atol=1e-12)


def _odd(args, t, y):
    """Primitives without a batch-last rule: gather, sort, cumsum, dot, a loop; and constants."""
    w, idx = args
    g = jnp.take(y, idx)                                         # gather
    s = jnp.sort(y) * jnp.cumsum(y)                               # sort, cumsum
    d = w @ y                                                     # dot_general
    loop = jax.lax.fori_loop(0, 3, lambda i, v: v * 0.5 + t, y)   # scan
    c = jnp.arange(y.size, dtype=y.dtype)                         # unbatched only
    return jnp.concatenate([g, s + d, loop * c, jnp.clip(y, -0.5, 0.5), jnp.where(y > 0, y, t)[None, :].sum(0)])


def test_fallback_primitives_give_vmaps_answer():
    rng = np.random.default_rng(3)
    S, N = 4, 6
    w = jnp.asarray(rng.standard_normal((S, S)))
    idx = jnp.asarray([3, 0, 0, 2])
    Y = jnp.asarray(rng.standard_normal((S, N)))
    T = jnp.asarray(rng.standard_normal(N))
    F = batching.batch_last(_odd)
    out = jax.jit(F)((w, idx), T, Y)
    ref = jax.vmap(lambda t, y: _odd((w, idx), t, y), in_axes=(0, 1), out_axes=-1)(T, Y)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-14, atol=1e-14)
    assert {"gather", "sort", "cumsum", "dot_general", "scan"} <= F.fallbacks


def test_one_run_and_unbatched_outputs():
    """N = 1 is the function itself; an output that does not depend on the runs is broadcast."""
    F = batching.batch_last(lambda a, t, y: y * 2.0 + t)
    np.testing.assert_allclose(np.asarray(F(None, jnp.asarray([1.0]), jnp.ones((3, 1)))), 3.0)
    G = batching.batch_last(lambda a, t, y: a * 2.0)
    np.testing.assert_allclose(np.asarray(G(jnp.ones(2), jnp.zeros(4), jnp.zeros((3, 4)))), np.full((2, 4), 2.0))


def _edge_law(heads, tails):
    """A law written edge by edge on static indices, as ``_backend.edge_difference`` writes small
    graphs (positions (n, 2) in y), with a heading's sine and cosine used by two components."""
    def f(args, t, y):
        x = jnp.reshape(y, (-1, 2))
        z = jnp.stack([x[int(j)] - x[int(i)] for j, i in zip(heads, tails)], axis=-2)   # (m, 2)
        a = y[0] + t
        c, s = jnp.cos(a), jnp.sin(a)
        return jnp.concatenate([jnp.ravel(z * args), (c * y[1] - s * y[2])[None], (s * y[1] + c * y[2])[None]])
    return f



def _live(jaxpr):
    """The equations of a jaxpr that its outputs depend on (what XLA keeps)."""
    need = {v for v in jaxpr.outvars if not isinstance(v, jax.extend.core.Literal)}
    live = []
    for e in reversed(jaxpr.eqns):
        if any(v in need for v in e.outvars):
            live.append(e)
            need.update(v for v in e.invars if not isinstance(v, jax.extend.core.Literal))
    return live[::-1]


@pytest.mark.parametrize("edges", [[(1, 0)], [(1, 0), (2, 1), (3, 2)], [(0, 1), (2, 0), (2, 4), (3, 1), (4, 3), (2, 1)],
                                   [(4, 0), (4, 0), (3, 0)]])
def test_stacked_edge_differences_are_one_subtraction_and_exact(edges):
    """``stack(x[j_k] - x[i_k])`` of static slices is batched as ``stack(x[j_k]) - stack(x[i_k])``:
    one subtraction instead of m, and bit for bit the plain stack's numbers (vmap's); a sine and a
    cosine of one value are computed once, in one conditional (same values to rounding)."""
    heads, tails = np.array(edges).T
    f = _edge_law(heads, tails)
    rng = np.random.default_rng(len(edges))
    N = 3
    Y = jnp.asarray(rng.standard_normal((10, N)))
    T = jnp.asarray(rng.standard_normal(N))
    w = jnp.asarray(rng.uniform(0.5, 2.0, (len(edges), 2)))
    F = batching.batch_last(f)
    out = np.asarray(jax.jit(F)(w, T, Y))
    ref = np.asarray(jax.vmap(lambda t, y: f(w, t, y), in_axes=(0, 1), out_axes=-1)(T, Y))
    m2 = 2 * len(edges)
    np.testing.assert_array_equal(out[:m2], ref[:m2])
    np.testing.assert_allclose(out[m2:], ref[m2:], rtol=1e-15, atol=1e-15)
    eqns = _live(jax.make_jaxpr(F)(w, T, Y).jaxpr)
    names = [e.primitive.name for e in eqns]
    assert names.count("sub") == 2                     # the m differences, and c y1 - s y2
    (cond,) = [e for e in eqns if e.primitive.name == "cond"]
    inner = [e.primitive.name for br in cond.params["branches"] for e in br.jaxpr.eqns]
    assert sorted(inner) == ["cos", "cos", "sin", "sin"] and "sin" not in names and "cos" not in names
