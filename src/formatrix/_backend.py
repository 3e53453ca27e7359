"""The array backend of the one model: namespaces, edge gathers and scatter-adds, pytrees.

Every law of formatrix (couplings, references, controllers, robot models, the closed loop)
is written once against the Python array API standard: a law asks :func:`namespace` for the
namespace of its state (``numpy`` or ``jax.numpy``, through ``array_api_compat``) and uses only
what the standard offers. Two things the standard lacks live here, each a small helper with a
numpy and a JAX branch:

* :func:`edge_difference` / :func:`scatter_edges`: the gather of agent quantities onto edges
  (``x_j - x_i``) and the scatter-add of edge vectors back onto agents (``F(r)^T f``);
* :func:`pytree`: parameter dataclasses become JAX pytrees (array fields are leaves, the rest
  is static structure) so that a whole closed loop is an argument of a compiled program.

Nothing here imports JAX unless JAX is already imported (the engines import it); numpy users
never pay for it.
"""

from __future__ import annotations

import sys

import array_api_compat
import numpy as np

__all__ = ["namespace", "is_numpy", "as_float", "stack", "matrix", "matvec", "edge_difference", "scatter_edges", "agent_rows", "pytree", "Static",
           "register_all"]

#: Up to this many edges the JAX branch writes edge sums out edge by edge with static indices
#: (XLA fuses them into one loop); larger graphs use a dense incidence product or segment sums.
UNROLL_EDGES = 64
#: Larger graphs with n * m up to this use dense incidence matmuls for the edge sums (JAX).
DENSE_INCIDENCE = 20_000


_NUMPY_TYPES = (np.ndarray, np.generic)
_SCALARS = (int, float, complex, bool)
_FAST = _NUMPY_TYPES + _SCALARS
_FAST_TYPES = frozenset({np.ndarray, np.float64, float, int})


def namespace(*xs):
    """The array namespace of the arrays among ``xs`` (Python scalars and None are ignored):
    ``numpy`` for numpy arrays (numpy 2 implements the standard in its main namespace),
    ``jax.numpy`` for JAX arrays and tracers, through ``array_api_compat``.

    numpy when there is no array at all (a law evaluated at a float time, say). The numpy
    case is decided by a type check first: laws call this on every evaluation.

    >>> namespace(np.ones(2), 1.0).__name__
    'numpy'
    """
    for x in xs:
        if x is None or type(x) in _FAST_TYPES or isinstance(x, _FAST):
            continue
        arrays = [x for x in xs if x is not None and not isinstance(x, _SCALARS)]
        return array_api_compat.array_namespace(*arrays, use_compat=False)
    return np


def is_numpy(x) -> bool:
    """True for numpy arrays and scalars (values one can inspect), False for JAX arrays and tracers."""
    return type(x) in _FAST_TYPES or isinstance(x, (np.ndarray, np.generic, float, int))


def as_float(x):
    """Plain input (a number, a list, a numpy array) as a float numpy array; arrays of another
    namespace (JAX, tracers) are returned unchanged. Laws call this on their arguments."""
    if type(x) is np.ndarray and x.dtype == np.float64:
        return x
    if isinstance(x, (np.ndarray, np.generic, list, tuple, int, float)):
        return np.asarray(x, dtype=float)
    return x


def stack(xs, axis: int = -1):
    """``xp.stack(xs, axis)``; for numpy along the last axis by filling one array (small arrays
    are stacked in a third of ``np.stack``'s time, and the laws stack on every evaluation).

    >>> stack([np.array([1.0, 2.0]), np.array([3.0, 4.0])])
    array([[1., 3.],
           [2., 4.]])
    """
    # the arrays of one law come from one state: the first tells the namespace
    if axis == -1 and isinstance(xs[0], _NUMPY_TYPES):
        out = np.empty(np.broadcast(*xs).shape + (len(xs),))
        for i, x in enumerate(xs):
            out[..., i] = x
        return out
    return namespace(*xs).stack(xs, axis=axis)


def matrix(rows):
    """A stack of small matrices from their entries: ``rows[i][j]`` (...) -> (..., k, l).

    numpy fills one array (a tenth of the calls of stacking rows); other namespaces stack.

    >>> matrix([[np.array(1.0), np.array(2.0)], [np.array(3.0), np.array(4.0)]])
    array([[1., 2.],
           [3., 4.]])
    """
    flat = [x for row in rows for x in row]
    if isinstance(flat[0], _NUMPY_TYPES):
        out = np.empty(np.broadcast(*flat).shape + (len(rows), len(rows[0])))
        i = 0
        for row in rows:
            j = 0
            for x in row:
                out[..., i, j] = x
                j += 1
            i += 1
        return out
    xp = namespace(*flat)
    return xp.stack([xp.stack([xp.broadcast_to(x, np.broadcast_shapes(*(x.shape for x in flat))) for x in row], axis=-1)
                     for row in rows], axis=-2)


def matvec(A, x):
    """``A x`` over the last two axes, A (..., k, k), x (..., k) -> (..., k) (an einsum in both
    namespaces: the standard's ``matmul`` would need a trailing unit axis, and einsum keeps
    numpy's summation order).

    >>> matvec(np.eye(2)[None], np.array([[1.0, 2.0]]))
    array([[1., 2.]])
    """
    return namespace(A, x).einsum("...ij,...j->...i", A, x)


def _jax_branch(x) -> bool:
    return not is_numpy(x)


def edge_difference(x, heads: np.ndarray, tails: np.ndarray):
    """``x_j - x_i`` on every edge: x (..., n, d) -> (..., m, d) (heads j, tails i, static numpy indices).

    >>> edge_difference(np.array([[0.0, 0], [3, 4]]), np.array([1]), np.array([0]))
    array([[3., 4.]])
    """
    if _jax_branch(x) and heads.shape[0] <= UNROLL_EDGES:
        import jax.numpy as jnp

        return jnp.stack([x[..., int(a), :] - x[..., int(b), :] for a, b in zip(heads, tails)], axis=-2)
    xp = namespace(x)
    return xp.take(x, heads, axis=-2) - xp.take(x, tails, axis=-2)


def scatter_edges(w, heads: np.ndarray, tails: np.ndarray, n: int):
    """``sum_k (e_j - e_i) w_k`` onto the agents: w (..., m, d) -> (..., n, d).

    Agent j (the head of edge k) receives ``+w_k``, agent i (its tail) ``-w_k``; so with
    ``w_k = u_k f_k`` this is ``F(r)^T f`` as per-agent vectors (paper eq. fuerzas_ECB).
    numpy: ``np.bincount`` (the fastest scatter-add numpy has; within a sample the sums run in
    edge order). JAX: static per-edge sums for small graphs, a dense incidence product for
    medium ones, ``jax.ops.segment_sum`` for large ones (O(n + m) memory).

    >>> scatter_edges(np.array([[[0.6, 0.8]]])[0], np.array([1]), np.array([0]), 2)
    array([[-0.6, -0.8],
           [ 0.6,  0.8]])
    """
    m = heads.shape[0]
    if _jax_branch(w):
        return _scatter_jax(w, heads, tails, n)
    d = w.shape[-1]
    lead = w.shape[:-2]
    if not lead:
        out = np.empty((n, d))
        for a in range(d):
            out[:, a] = np.bincount(heads, w[:, a], minlength=n) - np.bincount(tails, w[:, a], minlength=n)
        return out
    # a batch: one bincount over all samples, agent indices offset by sample, so that each
    # sample is bit for bit the unbatched sum
    B = int(np.prod(lead))
    w = np.reshape(w, (B, m, d))
    base = (np.arange(B) * n)[:, None]
    hs, ts = (base + heads).ravel(), (base + tails).ravel()
    out = np.empty((B, n, d))
    for a in range(d):
        wa = w[:, :, a].ravel()
        out[:, :, a] = (np.bincount(hs, wa, minlength=B * n) - np.bincount(ts, wa, minlength=B * n)).reshape(B, n)
    return out.reshape(lead + (n, d))


def _scatter_jax(w, heads, tails, n):
    import jax
    import jax.numpy as jnp

    m = heads.shape[0]
    if m <= UNROLL_EDGES:
        acc = [None] * n
        for k, (a, b) in enumerate(zip(heads.tolist(), tails.tolist())):
            wk = w[..., k, :]
            acc[a] = wk if acc[a] is None else acc[a] + wk
            acc[b] = -wk if acc[b] is None else acc[b] - wk
        zero = jnp.zeros_like(w[..., 0, :])
        return jnp.stack([zero if x is None else x for x in acc], axis=-2)
    if n * m <= DENSE_INCIDENCE:
        D = np.zeros((n, m))
        D[heads, np.arange(m)] = 1.0
        D[tails, np.arange(m)] = -1.0
        return jnp.einsum("nm,...md->...nd", jnp.asarray(D), w)
    wk = jnp.moveaxis(w, -2, 0)
    out = jax.ops.segment_sum(wk, jnp.asarray(heads), n) - jax.ops.segment_sum(wk, jnp.asarray(tails), n)
    return jnp.moveaxis(out, 0, -2)


def agent_rows(n: int, rows):
    """An (..., n, d) array holding ``values`` at agent ``index`` for each ``(index, values)`` of
    ``rows`` (values (..., d), indices static) and zero elsewhere: the array-API form of
    ``out[..., index, :] += values`` for a few agents (a leader and its neighbour, say).

    >>> agent_rows(3, [(1, np.array([1.0, 2.0]))])
    array([[0., 0.],
           [1., 2.],
           [0., 0.]])
    """
    values = [v for _, v in rows]
    if all(isinstance(v, np.ndarray) for v in values):
        lead = np.broadcast_shapes(*(v.shape[:-1] for v in values))
        out = np.zeros(lead + (n, values[0].shape[-1]))
        for i, v in rows:
            out[..., i, :] += v
        return out
    xp = namespace(*values)
    out = None
    for i, v in rows:
        e = np.zeros((n, 1))
        e[i] = 1.0
        term = xp.asarray(e) * v[..., None, :]
        out = term if out is None else out + term
    return out


# ---------------------------------------------------------------------------- pytrees
class Static:
    """A static (non-array) field of a pytree node, compared and hashed by a value key.

    numpy arrays (edge lists, agent indices) are keyed by their bytes, so two closed loops
    with the same structure share one compiled program.
    """

    __slots__ = ("value", "key")

    def __init__(self, value):
        self.value = value
        self.key = _key(value)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, Static) and self.key == other.key

    def __repr__(self):
        return f"Static({self.value!r})"


def _key(v):
    if isinstance(v, np.ndarray):
        return ("nd", v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, (list, tuple)):
        return (type(v).__name__,) + tuple(_key(x) for x in v)
    if hasattr(v, "static_key"):
        return (type(v).__name__, v.static_key())
    return v


_PYTREES: list = []


def pytree(*, data: tuple, static: tuple = ()):
    """Class decorator: register a frozen parameter dataclass as a JAX pytree.

    ``data`` fields (arrays, floats, nested parameter objects or None) are the children,
    ``static`` fields (ints, bools, strings, graphs, index arrays) the static structure.
    Registration happens when JAX is first used by formatrix (:func:`register_all`), or at
    once if JAX is already imported. Unflattening bypasses ``__init__`` (its validation ran
    when the object was built; tracers could not pass it).
    """
    def wrap(cls):
        cls._pytree_fields = (tuple(data), tuple(static))
        _PYTREES.append(cls)
        if "jax" in sys.modules:
            _register(cls)
        return cls
    return wrap


_REGISTERED: set = set()


def _register(cls):
    if cls in _REGISTERED:
        return
    import jax

    data, static = cls._pytree_fields

    def flatten(obj):
        return tuple(getattr(obj, f) for f in data), tuple(Static(getattr(obj, f)) for f in static)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for f, v in zip(data, children):
            object.__setattr__(obj, f, v)
        for f, s in zip(static, aux):
            object.__setattr__(obj, f, s.value)
        return obj

    jax.tree_util.register_pytree_node(cls, flatten, unflatten)
    _REGISTERED.add(cls)


def register_all() -> None:
    """Register every parameter class as a JAX pytree (called by the JAX engine on import)."""
    for cls in _PYTREES:
        _register(cls)
