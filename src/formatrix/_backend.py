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

import math
import sys
import threading

import array_api_compat
import numpy as np

__all__ = ["namespace", "is_numpy", "as_float", "components", "all_nonzero", "cos_sin", "clip", "remainder", "stack", "sum_last", "matrix", "matvec", "linear", "edge_difference", "scatter_edges", "agent_rows", "pytree", "Static",
           "register_all", "fused_available", "agent_order", "uniform_or_array", "fused_formation_forces", "fused_rhs", "FusedRhs"]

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
    ``jax.numpy`` for JAX arrays and tracers, through ``array_api_compat`` (numpy arrays beside
    JAX ones are constants of a JAX program: the namespace is then JAX's).

    numpy when there is no array at all (a law evaluated at a float time, say). The numpy
    case is decided by a type check first: laws call this on every evaluation.

    Parameters
    ----------
    *xs : arrays, scalars or None
        The values whose namespace is wanted.

    >>> namespace(np.ones(2), 1.0).__name__
    'numpy'
    """
    for x in xs:
        if x is None or type(x) in _FAST_TYPES or isinstance(x, _FAST):
            continue
        # numpy arrays among JAX ones are constants of the JAX program: the namespace is JAX's
        others = [x for x in xs if x is not None and not isinstance(x, _FAST)]
        return array_api_compat.array_namespace(*others, use_compat=False)
    return np


def _all_numpy(xs) -> bool:
    for x in xs:
        if type(x) not in _FAST_TYPES and not isinstance(x, _FAST):
            return False
    return True


def is_numpy(x) -> bool:
    """True for numpy arrays and scalars (values one can inspect), False for JAX arrays and tracers."""
    return type(x) in _FAST_TYPES or isinstance(x, (np.ndarray, np.generic, float, int))


def cos_sin(phi, offsets, *, scale=(), divisor=None):
    """``[(cos(phi + o), sin(phi + o)) for o in offsets]`` for static offsets o [rad], each value
    times the factors of ``scale`` in turn, then divided by ``divisor`` when given:
    ``((cos(phi + o) * f1) * f2) / divisor`` (arrays that broadcast with phi).

    numpy evaluates each offset in one cos and one sin of (k, ...) and scales all k at once; JAX
    evaluates cos(phi) and sin(phi) once and the rest by the angle-sum formulas (XLA's
    trigonometric functions are the most expensive operations of a right-hand side; the two agree
    to rounding), and scales each.

    >>> [(round(float(c), 6), round(float(s), 6)) for c, s in cos_sin(np.array(0.0), (0.0, np.pi / 2))]
    [(1.0, 0.0), (0.0, 1.0)]
    >>> [(c.tolist(), s.tolist()) for c, s in cos_sin(np.array([0.0]), (0.0,), scale=(2.0,), divisor=np.array([4.0]))]
    [([0.5], [0.0])]
    """
    if is_numpy(phi):
        if type(phi) is np.ndarray and phi.ndim:
            # every offset in one cos and one sin of (k, ...): the same sums phi + o and the same
            # values bit for bit, in 4 numpy calls instead of 3 k (the omni plant's G and G^-1 of 6
            # robots, 4 and 3 offsets: 6.5 and 4.7 us -> 3.6 and 3.3 us); the factors too, for all k
            # at once (the same products, value by value)
            o = _OFFSETS.get(offsets)
            if o is None:           # the callers' offsets are constants: a few tuples in all
                o = _OFFSETS.setdefault(offsets, np.array(offsets, dtype=float))
            a = np.add.outer(o, phi)
            c, s = np.cos(a), np.sin(a)
            for f in scale:
                c, s = c * f, s * f
            if divisor is not None:
                c, s = c / divisor, s / divisor
            return list(zip(c, s))
        pairs = [(np.cos(phi + o), np.sin(phi + o)) for o in offsets]
    else:
        xp = namespace(phi)
        c, s = xp.cos(phi), xp.sin(phi)
        pairs = []
        for o in offsets:
            co, so = math.cos(o), math.sin(o)
            pairs.append((c * co - s * so, s * co + c * so))
    for f in scale:
        pairs = [(c * f, s * f) for c, s in pairs]
    if divisor is not None:
        pairs = [(c / divisor, s / divisor) for c, s in pairs]
    return pairs


#: :func:`cos_sin`'s static offsets as arrays, one per tuple of offsets
_OFFSETS: dict = {}


def clip(x, lo, hi):
    """``clip(x, lo, hi)`` of the namespace; numpy as ``minimum(maximum(x, lo), hi)``, numpy's own
    definition of clip, the same values (NaN included) at half its per-call cost on small arrays.

    >>> clip(np.array([-2.0, 0.5, 3.0]), -1.0, 1.0)
    array([-1. ,  0.5,  1. ])
    """
    if isinstance(x, np.ndarray) and is_numpy(lo) and is_numpy(hi):
        return np.minimum(np.maximum(x, lo), hi)
    return namespace(x, lo, hi).clip(x, lo, hi)


def remainder(a, b: float):
    """``a mod b`` with the sign of b (numpy's ``np.mod``); JAX as ``a - b floor(a / b)`` (jnp's
    remainder adds sign corrections that cost as much as the rest of a small law).

    >>> float(remainder(np.array(-1.0), 3.0))
    2.0
    """
    if is_numpy(a):
        return np.mod(a, b)
    return a - b * namespace(a).floor(a / b)


def as_float(x):
    """Plain input (a number, a list, a numpy array) as a float numpy array; arrays of another
    namespace (JAX, tracers) are returned unchanged. Laws call this on their arguments."""
    if type(x) is np.ndarray and x.dtype == np.float64:
        return x
    if isinstance(x, (np.ndarray, np.generic, list, tuple, int, float)):
        return np.asarray(x, dtype=float)
    return x


_PLAIN_FLOATS = (float, np.float64)


def components(x):
    """The components of x (..., k) along its last axis, as a list of k values: Python floats for
    one numpy vector (k,) (a law on one state then runs on plain values, the same IEEE operations
    as numpy's on each element at a tenth of their per-call cost), ``x[..., j]`` otherwise.

    >>> components(np.array([1.0, 2.0]))
    [1.0, 2.0]
    >>> components(np.ones((2, 2)))[1]
    array([1., 1.])
    """
    if type(x) is np.ndarray and x.ndim == 1:
        return x.tolist()
    return [x[..., j] for j in range(x.shape[-1])]


def all_nonzero(x) -> bool:
    """Whether every value of x (an array, or one plain value) is nonzero (numpy and plain values only)."""
    return bool(x.all()) if isinstance(x, np.ndarray) else bool(x)


def stack(xs, axis: int = -1):
    """``xp.stack(xs, axis)`` of xs broadcast to one shape; for numpy along the last axis by
    filling one array (small arrays are stacked in a third of ``np.stack``'s time, with no
    broadcast copies, and the laws stack on every evaluation).

    >>> stack([np.array([1.0, 2.0]), np.array([3.0, 4.0])])
    array([[1., 3.],
           [2., 4.]])
    >>> stack([np.array([1.0, 2.0]), 5.0])
    array([[1., 5.],
           [2., 5.]])
    """
    if axis == -1 and _all_numpy(xs):
        if type(xs[0]) in _PLAIN_FLOATS and all(type(x) in _PLAIN_FLOATS for x in xs):   # numbers: one small array
            return np.array(xs, dtype=float)
        out = np.empty(np.broadcast(*xs).shape + (len(xs),))
        for i, x in enumerate(xs):
            out[..., i] = x
        return out
    xp = namespace(*xs)
    shapes = [tuple(getattr(x, "shape", ())) for x in xs]
    if len(set(shapes)) > 1:
        shape = np.broadcast_shapes(*shapes)
        xs = [xp.broadcast_to(xp.asarray(x), shape) for x in xs]
    return xp.stack(xs, axis=axis)


def concat_last(xs):
    """``xp.concat(xs, axis=-1)`` of arrays (..., k_i) of one leading shape (numpy: float64; leading
    shapes that only broadcast together are filled into one array part by part).

    >>> concat_last([np.array([[1.0], [2.0]]), np.array([[3.0, 4.0], [5.0, 6.0]])])
    array([[1., 3., 4.],
           [2., 5., 6.]])
    """
    if _all_numpy(xs):
        try:
            # numpy's own concatenation: a third of the time of filling an array part by part
            out = np.concatenate(xs, axis=-1)
            if out.dtype == np.float64:
                return out
        except ValueError:      # leading shapes that only broadcast: filled below
            pass
        out = np.empty(tuple(xs[0].shape[:-1]) + (sum(x.shape[-1] for x in xs),))
        a = 0
        for x in xs:
            b = a + x.shape[-1]
            out[..., a:b] = x
            a = b
        return out
    return namespace(*xs).concat(xs, axis=-1)


def reshape(x, shape):
    """``xp.reshape(x, shape)``; numpy's method (a view where it can be), without the wrapper
    function's cost, a third of a small law's per-call time."""
    if type(x) is np.ndarray:
        return x.reshape(shape)
    return namespace(x).reshape(x, shape)


#: Sums over a last axis up to this long are written out as additions in the JAX branch.
UNROLL_SUM = 16


def sum_last(x):
    """``sum(x, axis=-1)``: numpy's sum; for JAX, a short last axis (d = 2 or 3 coordinates) as
    explicit additions (XLA on CPU runs a reduction over a minor axis of 2 as a separate,
    unvectorised loop: 3x slower than the additions, which fuse with their neighbours).

    >>> sum_last(np.array([[1.0, 2.0], [3.0, 4.0]]))
    array([3., 7.])
    """
    if isinstance(x, _NUMPY_TYPES):
        return x.sum(axis=-1)           # the method: np.sum's wrapper doubles the cost of a small sum
    k = x.shape[-1]
    if k > UNROLL_SUM:
        return namespace(x).sum(x, axis=-1)
    out = x[..., 0]
    for j in range(1, k):
        out = out + x[..., j]
    return out


def matrix(rows):
    """A stack of small matrices from their entries: ``rows[i][j]`` (...) -> (..., k, l).

    numpy fills one array (a tenth of the calls of stacking rows); other namespaces stack.

    >>> matrix([[np.array(1.0), np.array(2.0)], [np.array(3.0), np.array(4.0)]])
    array([[1., 2.],
           [3., 4.]])
    """
    flat = [x for row in rows for x in row]
    if _all_numpy(flat):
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
    """``A x`` over the last axes: A (..., k, l) or its entries ``A[i][j]`` (...) as nested lists,
    x (..., l) or its components ``x[j]`` (...) as a list; returns (..., k).

    numpy: one einsum over the assembled arrays (its summation order is the library's).
    JAX: the products summed entry by entry, so that nothing is assembled (XLA turns a batched
    dot of tiny matrices into a slow library call, and stacks into select chains; the sums
    fuse with their neighbours).

    >>> matvec(np.eye(2)[None], np.array([[1.0, 2.0]]))
    array([[1., 2.]])
    >>> matvec([[np.array(2.0), np.array(0.0)], [np.array(0.0), np.array(3.0)]], [np.array(1.0), np.array(1.0)])
    array([2., 3.])
    """
    if _all_numpy([x for row in A for x in row] if isinstance(A, list) else [A]) and \
            _all_numpy(x if isinstance(x, list) else [x]):
        if isinstance(A, list) and len(A[0]) == 3:
            # entries given: the sums written out in einsum's order for three terms, (0 + 2) + 1
            # (bit for bit its values; without assembling A and x: 40 % less time for 3 x 3 of 6 robots)
            c0, c1, c2 = x if isinstance(x, list) else (x[..., 0], x[..., 1], x[..., 2])
            out = np.empty(np.broadcast(*[a for row in A for a in row], c0, c1, c2).shape + (len(A),))
            for i, (a0, a1, a2) in enumerate(A):
                out[..., i] = (a0 * c0 + a2 * c2) + a1 * c1
            return out
        A = matrix(A) if isinstance(A, list) else A
        x = stack(x) if isinstance(x, list) else x
        return np.einsum("...ij,...j->...i", A, x)
    rows = A if isinstance(A, list) else [[A[..., i, j] for j in range(A.shape[-1])] for i in range(A.shape[-2])]
    comps = x if isinstance(x, list) else [x[..., j] for j in range(x.shape[-1])]
    out = []
    for row in rows:
        acc = row[0] * comps[0]
        for a, c in zip(row[1:], comps[1:]):
            acc = acc + a * c
        out.append(acc)
    return stack(out)


def linear(x, K):
    """``x K^T``: a gain matrix K (k, l) applied to x (..., l) -> (..., k).

    numpy: matmul. JAX: for small K the products summed entry by entry (a batched product with a
    3 x 3 matrix is otherwise a library call that does not fuse).

    >>> linear(np.array([[1.0, 2.0]]), np.array([[1.0, 0.0], [1.0, 1.0]]))
    array([[1., 3.]])
    """
    if _all_numpy((x, K)):
        return x @ K.T
    if K.shape[0] * K.shape[1] > UNROLL_SUM * UNROLL_SUM:
        return x @ K.T
    return matvec([[K[i, j] for j in range(K.shape[1])] for i in range(K.shape[0])],
                  [x[..., j] for j in range(K.shape[1])])


def edge_difference(x, heads: np.ndarray, tails: np.ndarray):
    """``x_j - x_i`` on every edge: x (..., n, d) -> (..., m, d) (heads j, tails i, static numpy indices).

    numpy: two gathers. JAX: for small graphs the m differences of static slices, stacked (XLA
    fuses them into its consumers; a gather with a batch axis in front comes out transposed and
    is copied back, three kernels per gather inside the solver loop); gathers for large ones.

    >>> edge_difference(np.array([[0.0, 0], [3, 4]]), np.array([1]), np.array([0]))
    array([[3., 4.]])
    """
    if not is_numpy(x) and heads.shape[0] <= UNROLL_EDGES:
        import jax.numpy as jnp

        return jnp.stack([x[..., int(a), :] - x[..., int(b), :] for a, b in zip(heads, tails)], axis=-2)
    if isinstance(x, np.ndarray):       # the method: without np.take's wrapper
        return x.take(heads, axis=-2) - x.take(tails, axis=-2)
    xp = namespace(x)
    return xp.take(x, heads, axis=-2) - xp.take(x, tails, axis=-2)


def edge_lists(heads: np.ndarray, tails: np.ndarray, n: int):
    """The edge lists as a (2, m) int32 array for a law to hold as DATA, or None to keep them static.

    Small and medium graphs use the static numpy index arrays (static slices, a dense incidence
    matrix). For a large graph, the gather / ``segment_sum`` branches, a static index array would
    be embedded in the compiled program as a literal: at n = 100,000 (m = 298,701) that made the
    program text 10 MB and its compilation 400 MB larger than with the indices as arguments. A law
    that holds this array as a pytree leaf passes it to the program as an argument instead; numpy
    takes the same values (bit for bit the same sums).

    >>> edge_lists(np.array([1]), np.array([0]), 2) is None
    True
    """
    m = heads.shape[0]
    if m <= UNROLL_EDGES or n * m <= DENSE_INCIDENCE:
        return None
    return np.stack([heads, tails]).astype(np.int32)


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
    if not is_numpy(w):
        return _scatter_jax(w, heads, tails, n)
    d = w.shape[-1]
    lead = w.shape[:-2]
    if not lead:
        # one bincount per end over the flat (m d,) values, bin ``d agent + coordinate``: each bin
        # sums its edges in edge order, as a bincount per coordinate did (bit for bit; 3x faster)
        wf = np.ascontiguousarray(w).reshape(-1)
        return (np.bincount(_flat_bins(heads, d), wf, minlength=n * d)
                - np.bincount(_flat_bins(tails, d), wf, minlength=n * d)).reshape(n, d)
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


#: :func:`_flat_bins` of the graphs in use: id(index array) -> (the array, d, bins); the array is
#: kept, so its id stays its own; a few graphs at a time (topology changes make new ones)
_FLAT_BINS: dict = {}


def _flat_bins(idx: np.ndarray, d: int) -> np.ndarray:
    """``d idx_k + a`` for every edge k and coordinate a, edge-major (m d,): the bins of a flat scatter."""
    hit = _FLAT_BINS.get(id(idx))
    if hit is not None and hit[0] is idx and hit[1] == d:
        return hit[2]
    bins = (np.asarray(idx, dtype=np.intp)[:, None] * d + np.arange(d)).reshape(-1)
    if idx.base is not None:        # a view made per call (a large graph's edge lists): not kept
        return bins
    if len(_FLAT_BINS) >= 64:
        _FLAT_BINS.clear()
    _FLAT_BINS[id(idx)] = (idx, d, bins)
    return bins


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


# ---------------------------------------------------------------------------- the fused kernels
#: From this many edges the numpy branch of a large team's right-hand side (the formation law's
#: forces, and for point masses the whole dy/dt) runs as fused, multi-threaded numba kernels when
#: numba is installed (the ``fast`` extra). Per call the kernels are faster at every size
#: measured; the threshold is where their compilation (a few seconds once per process and law)
#: is repaid within one run of a few thousand right-hand sides (docs/performance.md, "Large
#: teams"). 0 disables the kernels.
FUSED_EDGES = 5_000

#: From this many edges the fused kernels run on all of numba's threads (``NUMBA_NUM_THREADS``,
#: default one per core), below it on one: a parallel call waits for every thread, and on a
#: machine whose cores are busy a thread may wait milliseconds for a core (measured on the loaded
#: 2-core project machine: 600 agents, median 19 us on two threads against 32 us on one, but a
#: mean of 5.7 ms against 0.13 ms).
PARALLEL_EDGES = 20_000

#: The fused kernels take force laws with up to this many per-edge parameters.
FUSED_PARAMETERS = 4

#: numba's default threading layer (workqueue) must not be entered by two threads at once
#: (a Dask worker may run two simulations in threads): one kernel call at a time.
_KERNEL_LOCK = threading.Lock()


def fused_available(m: int) -> bool:
    """Whether the fused numba kernels serve a formation law on ``m`` edges: numba importable
    and ``m >= FUSED_EDGES`` (``FUSED_EDGES = 0`` turns them off)."""
    if not FUSED_EDGES or m < FUSED_EDGES:
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _scalar_where(condition, a, b):
    """``where`` of one value: the numba kernels' namespace for a law written on plain values."""
    return a if condition else b


def _scalar_maximum(a, b):
    """``maximum`` of two plain values."""
    return max(a, b)


def _scalar_sqrt(x):
    """``sqrt`` of one plain value."""
    return math.sqrt(x)


def _scalar_minimum(a, b):
    """``minimum`` of two plain values."""
    return min(a, b)


class ScalarNamespace:
    """The few namespace functions a law on plain values may call: ``where``, ``maximum``,
    ``minimum``, ``sqrt``, ``sin``, ``cos``, for Python floats (numpy's functions on 0-d values cost
    microseconds each: a reference evaluated at one time, once per fused right-hand side) and, the
    first three, as numba compiles them into the fused kernels (:func:`_rhs_kernel`).

    >>> ScalarNamespace.where(2.0 > 1.0, 3.0, 4.0), ScalarNamespace.maximum(1.0, 2.5), ScalarNamespace.sqrt(4.0)
    (3.0, 2.5, 2.0)
    >>> ScalarNamespace.minimum(1.0, 2.5), ScalarNamespace.sin(0.0), ScalarNamespace.cos(0.0)
    (1.0, 0.0, 1.0)
    """

    where = staticmethod(_scalar_where)
    maximum = staticmethod(_scalar_maximum)
    minimum = staticmethod(_scalar_minimum)
    sqrt = staticmethod(_scalar_sqrt)
    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)


def uniform_or_array(x, size: int):
    """A per-item parameter for the fused kernels: a float when every item has the same value
    (the kernel then reads it once: numba compiles the kernel for that case apart), else the
    contiguous float array (size,).

    >>> uniform_or_array(np.full(3, 2.0), 3), uniform_or_array([1.0, 2.0], 2)
    (2.0, array([1., 2.]))
    """
    a = np.asarray(x, dtype=float)
    if a.shape != (size,):
        a = np.broadcast_to(a, (size,))
    if size and np.all(a == a[0]):
        return float(a[0])
    return np.ascontiguousarray(a)          # the model's own array when it is one already


def _value_at(x, k):
    """``x[k]`` of a per-item array, or x itself for a value shared by every item (a float)."""
    return x if isinstance(x, float) else x[k]


_VALUE_AT_REGISTERED = []


def _register_value_at():
    """Teach numba :func:`_value_at`: a float argument compiles to the value, an array to ``x[k]``."""
    if _VALUE_AT_REGISTERED:
        return
    from numba.core import types
    from numba.extending import overload

    # not inlined at the numba IR level: an inlined ``x[k]`` rebinds its index, and a parallel
    # loop refuses an assignment to its own index (LLVM inlines the call anyway)
    @overload(_value_at)
    def _impl(x, k):
        if isinstance(x, types.Float):
            return lambda x, k: x
        return lambda x, k: x[k]

    _VALUE_AT_REGISTERED.append(True)


def agent_order(heads: np.ndarray, tails: np.ndarray, n: int):
    """The edges sorted by agent, for the fused kernels: ``(order, (tail_offsets, head_offsets,
    head_edges))``. ``order`` (m,) sorts the edges by their tail (stable: edge order within an
    agent); in that order agent a is the tail of the contiguous edges
    ``tail_offsets[a]:tail_offsets[a + 1]`` and the head of the edges
    ``head_edges[head_offsets[a]:head_offsets[a + 1]]`` (sorted-order indices, increasing), all
    int32. An agent's forces are then a contiguous sum and a gather, without signs to test.

    >>> order, (to, ho, he) = agent_order(np.array([1, 2]), np.array([2, 0]), 3)
    >>> order.tolist(), to.tolist(), ho.tolist(), he.tolist()
    ([1, 0], [0, 1, 1, 2], [0, 0, 1, 2], [1, 0])
    """
    order = np.argsort(tails, kind="stable")
    hs = heads[order]
    offsets = []
    for ends in (tails, hs):
        o = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(ends, minlength=n), out=o[1:])
        offsets.append(o.astype(np.int32))
    return order, (offsets[0], offsets[1], np.argsort(hs, kind="stable").astype(np.int32))


_EDGE_KERNELS: dict = {}
_AGENT_KERNELS: dict = {}

#: The fused passes split their edges and agents into this many chunks per numba thread (the
#: chunks of one parallel region; a few per thread balance a thread that starts late).
CHUNKS_PER_THREAD = 4


def _edge_kernels(force_law, effort, npar: int, d: int):
    """``(edge_range, edges, gather, agent_force, edge_pass, gather_pass)``: the formation law's forces for one force law,
    its parameter count and dimension d (compiled on first use, kept per key), on the edges sorted
    by tail (:func:`agent_order`).

    Hand-written because they are the gather / scatter loops themselves; the formulas inside are
    the model's own plain-value laws (the coupling's ``force_law``, ``FormationLaw.effort``),
    compiled by numba:

    * ``edge_range(k0, k1, r, v, ...)`` (serial, a loop LLVM vectorises; r, v flat (n d,)): each
      edge k0 <= k < k1 once,
      ``e = x_j - x_i``, ``z = |e|``, ``zdot = e . (v_j - v_i) / z``, the ECB effort
      ``f = effort(force_law(where, z - z*, *p), b, zdot)`` and ``w_k = (f / z) e`` (d, m); it
      returns the number of zero-length edges; ``edges``: all of them, parallel over chunks;
    * ``agent_force(a, ...)``: ``u_a = -sum (+-w_k)``, agent a's forces (a contiguous sum over the
      edges it is the tail of, less a gather over those it is the head of): the scatter-add of
      :func:`scatter_edges` as a gather, without write conflicts; ``gather``: every agent's,
      parallel over agents;
    * ``edge_pass``, ``gather_pass``: the parallel loops of ``edges`` and ``gather``, inlined
      into the one compiled call that runs them (:func:`_forces_kernel`, :func:`_rhs_kernel`).

    Compile time (numba's own passes, in Python, are most of it; a kernel is compiled once per
    process, law and kind of each parameter): ``edge_range`` is compiled once per key and
    parameter kinds and called, not inlined by numba, from every parallel loop that runs it
    (at the same speed), and each compiled call runs its parallel loops
    itself instead of calling parallel functions (each one more numba compilation of its loop
    body). ``agent_force`` stays inlined by numba: called per agent (with it left to LLVM as
    well, the forces took 0.63 instead of 0.40 ms at n = 60,000).
    """
    key = (force_law, effort, npar, d)
    if key in _EDGE_KERNELS:
        return _EDGE_KERNELS[key]
    import numba

    _register_value_at()
    jit = numba.njit(error_model="numpy", inline="always")
    law_nb, effort_nb, where_nb = jit(force_law), jit(effort), jit(_scalar_where)
    space = d == 3
    at = _value_at
    chunks = CHUNKS_PER_THREAD
    one, two, dim = np.uint64(1), np.uint64(2), np.uint64(d)

    @numba.njit(inline="always")
    def spring(zt, p0, p1, p2, p3, k):
        # one call per parameter count (npar is a constant of the kernel: numba keeps one branch);
        # the parameters as four arguments, not a tuple: a tuple argument stops LLVM vectorising
        if npar == 0:
            return law_nb(where_nb, zt)
        if npar == 1:
            return law_nb(where_nb, zt, at(p0, k))
        if npar == 2:
            return law_nb(where_nb, zt, at(p0, k), at(p1, k))
        if npar == 3:
            return law_nb(where_nb, zt, at(p0, k), at(p1, k), at(p2, k))
        return law_nb(where_nb, zt, at(p0, k), at(p1, k), at(p2, k), at(p3, k))

    @numba.njit(error_model="numpy", boundscheck=False)
    def edge_range(k0, k1, r, v, heads, tails, z_star, damping, p0, p1, p2, p3, w):
        zero = 0
        # an unsigned index: numba then drops its negative-index wraparound, which kept LLVM from
        # vectorising a loop that does not start at a constant
        for k in range(np.uint64(k0), np.uint64(k1)):
            # r, v flat (n d,): index arithmetic by a constant, unsigned (no wraparound selects)
            h, t = np.uint64(heads[k]) * dim, np.uint64(tails[k]) * dim
            h1, t1, h2, t2 = h + one, t + one, h + two, t + two
            ex, ey = r[h] - r[t], r[h1] - r[t1]
            ez = r[h2] - r[t2] if space else 0.0
            z = np.sqrt(ex * ex + ey * ey + ez * ez)
            zero += z == 0.0
            iz = 1.0 / z
            zd = (ex * (v[h] - v[t]) + ey * (v[h1] - v[t1]) + (ez * (v[h2] - v[t2]) if space else 0.0)) * iz
            sk = effort_nb(spring(z - at(z_star, k), p0, p1, p2, p3, k), at(damping, k), zd) * iz
            w[0, k] = sk * ex           # (d, m): one contiguous row per coordinate, vector stores
            w[1, k] = sk * ey
            if space:
                w[2, k] = sk * ez
        return zero

    @numba.njit(inline="always")
    def edge_pass(rf, vf, heads, tails, z_star, damping, p0, p1, p2, p3, w):      # rf, vf flat (n d,)
        m = heads.shape[0]
        P = chunks * numba.get_num_threads()
        zero = 0
        for c in numba.prange(P):
            zero += edge_range(c * m // P, (c + 1) * m // P, rf, vf, heads, tails, z_star, damping, p0, p1, p2, p3, w)
        return zero

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def edges(r, v, heads, tails, z_star, damping, p0, p1, p2, p3, w):
        return edge_pass(r.reshape(r.size), v.reshape(v.size), heads, tails, z_star, damping, p0, p1, p2, p3, w)

    @numba.njit(error_model="numpy", boundscheck=False, inline="always")
    def agent_force(a, tail_offsets, head_offsets, head_edges, w):
        ux = uy = uz = 0.0
        for k in range(np.uint64(tail_offsets[a]), np.uint64(tail_offsets[a + one])):     # a is the tail: +w_k
            ux += w[0, k]
            uy += w[1, k]
            if space:
                uz += w[2, k]
        for q in range(np.uint64(head_offsets[a]), np.uint64(head_offsets[a + one])):     # a is the head: -w_k
            k = np.uint64(head_edges[q])
            ux -= w[0, k]
            uy -= w[1, k]
            if space:
                uz -= w[2, k]
        return ux, uy, uz

    @numba.njit(inline="always")
    def gather_pass(tail_offsets, head_offsets, head_edges, w, u):
        for a in numba.prange(u.shape[0]):
            ux, uy, uz = agent_force(np.uint64(a), tail_offsets, head_offsets, head_edges, w)
            u[a, 0] = ux
            u[a, 1] = uy
            if space:
                u[a, 2] = uz

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def gather(tail_offsets, head_offsets, head_edges, w, u):
        gather_pass(tail_offsets, head_offsets, head_edges, w, u)

    _EDGE_KERNELS[key] = (edge_range, edges, gather, agent_force, edge_pass, gather_pass)
    return _EDGE_KERNELS[key]


def _agent_kernels(target_law, sliding, command, accel, agent_force, d: int):
    """``(norm_range, norm, tail, tail_pass)``: the per-agent passes of the fused right-hand side of point
    masses, for the plain-value laws of position control (``target_law``, ``sliding_variable``,
    ``command``; None: no external law) and of the plant (``acceleration_law``), with the edge
    forces' ``agent_force`` (:func:`_edge_kernels`), in dimension d.

    * ``norm_range(a0, a1, ...)``: ``sum lambda^2`` over every coordinate of agents a0 <= a < a1,
      the sliding term's global norm; numba may sum in any order here (``fastmath``
      reassociation, this function's only: a vectorised reduction); ``norm``: all agents, parallel
      over chunks;
    * ``tail`` (parallel over chunks of agents, a few per thread, ``agent_range`` each): the agent's
      edge forces ``u_a`` (``agent_force``, in the same pass: u is never stored), then the VRS
      target once and per coordinate ``nu = command(...)`` with the gain of the norm, and
      ``dy/dt = (v, acceleration_law(u + nu, m))`` written once; ``tail_pass``: its parallel loop,
      inlined into the rhs's one compiled call (:func:`_rhs_kernel`).

    Agent indices are unsigned: a signed index makes numba wrap negative values around, and those
    selects kept LLVM from vectorising the norm (0.14 against 0.09 ms at n = 60,000 on one thread)
    and cost the agents' pass 10 %.
    """
    key = (target_law, sliding, command, accel, agent_force, d)
    if key in _AGENT_KERNELS:
        return _AGENT_KERNELS[key]
    import numba

    _register_value_at()
    jit = numba.njit(error_model="numpy", inline="always")
    position = target_law is not None
    accel_nb = jit(accel)
    target_nb, sliding_nb, command_nb = (jit(f) if position else None for f in (target_law, sliding, command))
    space = d == 3
    at = _value_at
    chunks = CHUNKS_PER_THREAD
    one, two, dim = np.uint64(1), np.uint64(2), np.uint64(d)

    @numba.njit(inline="always")
    def target(S, fr, i):           # S flat (n d,), i = a d: index arithmetic by a constant
        return target_nb(S[i], S[i + one], S[i + two] if space else 0.0, fr[0], fr[1], fr[2], fr[3], fr[4], fr[5],
                         fr[6], fr[7], fr[8], fr[9], fr[10], fr[11], fr[12])

    # not inlined at numba's level: the reassociation stays on this function's instructions
    @numba.njit(error_model="numpy", boundscheck=False, fastmath={"reassoc"})
    def norm_range(a0, a1, r, v, S, fr, cp, cd):        # r, v, S flat (n d,)
        sq = 0.0
        if position:
            for a in range(np.uint64(a0), np.uint64(a1)):
                i, i1, i2 = a * dim, a * dim + one, a * dim + two
                g = target(S, fr, i)
                lx = sliding_nb(g[0] - r[i], g[3] - v[i], at(cp, i), at(cd, i))
                ly = sliding_nb(g[1] - r[i1], g[4] - v[i1], at(cp, i1), at(cd, i1))
                lz = sliding_nb(g[2] - r[i2], g[5] - v[i2], at(cp, i2), at(cd, i2)) if space else 0.0
                sq += lx * lx + ly * ly + lz * lz
        return sq

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def norm(r, v, S, fr, cp, cd):
        n = r.shape[0]
        P = chunks * numba.get_num_threads()
        rf, vf, Sf = r.reshape(r.size), v.reshape(v.size), S.reshape(S.size)
        sq = 0.0
        for c in numba.prange(P):
            sq += norm_range(c * n // P, (c + 1) * n // P, rf, vf, Sf, fr, cp, cd)
        return sq

    @numba.njit(inline="always")
    def acceleration(r, v, g, j, c, u, mass, gain, m2, KP, KD, cp, cd):
        rt, rtd = g[c] - r[j], g[3 + c] - v[j]
        lam = sliding_nb(rt, rtd, at(cp, j), at(cd, j))
        return accel_nb(u + command_nb(at(m2, j), g[6 + c], at(KD, j) * rtd, at(KP, j) * rt, gain * lam), mass)

    @numba.njit(error_model="numpy", boundscheck=False)
    def agent_range(a0, a1, r, v, tail_offsets, head_offsets, head_edges, w, out, masses, S, fr, gain, m2, KP, KD,
                    cp, cd):
        k0 = np.uint64(r.shape[0])                      # r, v, S flat (n d,)
        fv = (fr[0], fr[1], fr[2], fr[3], fr[4], fr[5], fr[6], fr[7], fr[8], fr[9], fr[10], fr[11], fr[12])
        for a in range(np.uint64(a0), np.uint64(a1)):
            ux, uy, uz = agent_force(a, tail_offsets, head_offsets, head_edges, w)
            i, j = a * dim, k0 + a * dim
            mass = at(masses, a)
            out[i] = v[i]
            out[i + one] = v[i + one]
            if space:
                out[i + two] = v[i + two]
            if position:
                g = target(S, fv, i)
                out[j] = acceleration(r, v, g, i, 0, ux, mass, gain, m2, KP, KD, cp, cd)
                out[j + one] = acceleration(r, v, g, i + one, 1, uy, mass, gain, m2, KP, KD, cp, cd)
                if space:
                    out[j + two] = acceleration(r, v, g, i + two, 2, uz, mass, gain, m2, KP, KD, cp, cd)
            else:
                out[j] = accel_nb(ux, mass)
                out[j + one] = accel_nb(uy, mass)
                if space:
                    out[j + two] = accel_nb(uz, mass)

    @numba.njit(inline="always")
    def tail_pass(n, rf, vf, tail_offsets, head_offsets, head_edges, w, out, masses, Sf, fr, gain, m2, KP, KD, cp, cd):
        P = chunks * numba.get_num_threads()
        for c in numba.prange(P):
            agent_range(c * n // P, (c + 1) * n // P, rf, vf, tail_offsets, head_offsets, head_edges, w, out, masses, Sf,
                        fr, gain, m2, KP, KD, cp, cd)

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def tail(r, v, tail_offsets, head_offsets, head_edges, w, out, masses, S, fr, gain, m2, KP, KD, cp, cd):
        tail_pass(r.shape[0], r.reshape(r.size), v.reshape(v.size), tail_offsets, head_offsets, head_edges, w, out,
                  masses, S.reshape(S.size), fr, gain, m2, KP, KD, cp, cd)

    _AGENT_KERNELS[key] = (norm_range, norm, tail, tail_pass)
    return _AGENT_KERNELS[key]


_RHS_KERNELS: dict = {}


def _rhs_kernel(laws, npar: int, d: int):
    """``(whole, first)``: the fused right-hand side of point masses as one compiled call (compiled on first
    use, kept per key) in two parallel regions, its own loops (``first_pass``: each chunk its edges,
    ``edge_range`` of :func:`_edge_kernels`, and its agents' ``sum lambda^2``, ``norm_range`` of
    :func:`_agent_kernels`), the sliding term's factor (the model's ``sliding_gain_law``, compiled
    by numba too), then ``tail_pass`` (:func:`_agent_kernels`); no Python runs between them.
    Returns False when two coupled agents coincide. ``first``: the first region alone (compiled
    only where called: the benchmark times the regions apart)."""
    key = (laws, npar, d)
    if key in _RHS_KERNELS:
        return _RHS_KERNELS[key]
    import numba

    force_law, effort, target_law, sliding, command, gain_law, accel = laws
    edge_range, _, _, agent_force, _, _ = _edge_kernels(force_law, effort, npar, d)
    norm_range, _, _, tail_pass = _agent_kernels(target_law, sliding, command, accel, agent_force, d)
    position = target_law is not None
    jit = numba.njit(error_model="numpy", inline="always")
    where_nb, maximum_nb, sqrt_nb = (jit(q) for q in (_scalar_where, _scalar_maximum, _scalar_sqrt))   # ScalarNamespace
    gain_nb = jit(gain_law) if position else None
    chunks = CHUNKS_PER_THREAD

    @numba.njit(inline="always")
    def first_pass(n, rf, vf, heads, tails, z_star, damping, p0, p1, p2, p3, w, Sf, fr, cp, cd):   # flat (n d,)
        m = heads.shape[0]
        P = chunks * numba.get_num_threads()
        zero = 0
        sq = 0.0
        for c in numba.prange(P):
            zero += edge_range(c * m // P, (c + 1) * m // P, rf, vf, heads, tails, z_star, damping, p0, p1, p2, p3, w)
            if position:
                sq += norm_range(c * n // P, (c + 1) * n // P, rf, vf, Sf, fr, cp, cd)
        return zero, sq

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def first(r, v, heads, tails, z_star, damping, p0, p1, p2, p3, w, S, fr, cp, cd):
        return first_pass(r.shape[0], r.reshape(r.size), v.reshape(v.size), heads, tails, z_star, damping, p0, p1, p2,
                          p3, w, S.reshape(S.size), fr, cp, cd)

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def whole(y, out, fr, serial, heads, tails, z_star, damping, p0, p1, p2, p3, w, tail_offsets, head_offsets,
              head_edges, masses, S, rho, eps, m2, KP, KD, cp, cd):
        n = tail_offsets.shape[0] - 1
        k = n * d
        rf, vf, Sf = y[:k], y[k:2 * k], S.reshape(S.size)
        threads = numba.get_num_threads()
        if serial:                  # this thread's numba thread count, set here: 5 us less than from Python
            numba.set_num_threads(1)
        zero, sq = first_pass(n, rf, vf, heads, tails, z_star, damping, p0, p1, p2, p3, w, Sf, fr, cp, cd)
        if not zero:
            g = gain_nb(where_nb, maximum_nb, sqrt_nb, sq, rho, eps) if position else 0.0
            tail_pass(n, rf, vf, tail_offsets, head_offsets, head_edges, w, out, masses, Sf, fr, g, m2, KP, KD, cp, cd)
        if serial:
            numba.set_num_threads(threads)
        return not zero

    _RHS_KERNELS[key] = (whole, first)
    return _RHS_KERNELS[key]


_FORCES_KERNELS: dict = {}


def _forces_kernel(force_law, effort, npar: int, d: int):
    """The formation law's forces as one compiled call (kept per key): the edge pass, then the
    agents' gather (:func:`_edge_kernels`), on one numba thread when ``serial`` (set inside the call:
    5 us a call less than from Python). Returns False when two coupled agents coincide."""
    key = (force_law, effort, npar, d)
    if key in _FORCES_KERNELS:
        return _FORCES_KERNELS[key]
    import numba

    _, _, _, _, edge_pass, gather_pass = _edge_kernels(force_law, effort, npar, d)

    @numba.njit(parallel=True, error_model="numpy", boundscheck=False)
    def forces(r, v, serial, heads, tails, z_star, damping, p0, p1, p2, p3, w, tail_offsets, head_offsets, head_edges,
               u):
        threads = numba.get_num_threads()
        if serial:
            numba.set_num_threads(1)
        zero = edge_pass(r.reshape(r.size), v.reshape(v.size), heads, tails, z_star, damping, p0, p1, p2, p3, w)
        if not zero:
            gather_pass(tail_offsets, head_offsets, head_edges, w, u)
        if serial:
            numba.set_num_threads(threads)
        return not zero

    _FORCES_KERNELS[key] = forces
    return forces


def fused_formation_forces(positions, velocities, formation: dict, force_law, effort):
    """The formation law's agent forces ``-F(r)^T f`` (n, d) [N] of one state in two fused,
    multi-threaded numba passes (:func:`_edge_kernels`): the gather of :func:`edge_difference`,
    the law and the scatter-add of :func:`scatter_edges`. numpy arrays of one state only.

    Returns None when two coupled agents coincide (the caller's unfused path raises the error
    that names them).

    Parameters
    ----------
    positions, velocities : (n, d) arrays [m], [m/s]
        One state.
    formation : dict
        ``heads``, ``tails`` (m,) int32 sorted by tail, ``incidence`` (:func:`agent_order`), ``z_star``,
        ``damping`` and ``params`` (the p values of ``force_law``), each a float or an (m,) array
        (:func:`uniform_or_array`): ``FormationLaw.fused_edges``.
    force_law : callable
        ``force_law(where, zt, *params)``: the coupling's ``force_law``.
    effort : callable
        ``effort(f_r, b, zdot)``: the ECB effort (``FormationLaw.effort``).
    """
    f = formation
    r, v = np.ascontiguousarray(positions, dtype=float), np.ascontiguousarray(velocities, dtype=float)
    u = np.empty(r.shape)
    forces = _forces_kernel(force_law, effort, len(f["params"]), r.shape[1])
    m = f["heads"].shape[0]
    if "w" not in f:            # reused under the lock: fresh (d, m) pages cost more than the pass
        f["w"] = np.empty((r.shape[1], m))
    with _KERNEL_LOCK:          # on one thread below PARALLEL_EDGES
        if not forces(r, v, m < PARALLEL_EDGES, f["heads"], f["tails"], f["z_star"], f["damping"], *f["params"],
                      *_PAD[len(f["params"])], f["w"], *f["incidence"], u):
            return None
    return u


def fused_rhs(y, n: int, d: int, laws, formation: dict, masses, position: dict | None, frame=None):
    """``dy/dt`` of point masses under the formation law (and position control) in two fused,
    multi-threaded numba regions (the edges and the sliding norm, then the agents:
    :func:`_edge_kernels`, :func:`_agent_kernels`) run by one compiled call (:func:`_rhs_kernel`): the state y = (r, v) (2 n d,) of one sample in, dy/dt
    written once. Returns None when two coupled agents coincide (the caller's unfused path raises
    the error that names them). :class:`FusedRhs` is the same bound to its arguments once (what
    ``ClosedLoop.rhs`` calls).

    Parameters
    ----------
    y : (2 n d,) float array
        The flat state (positions, then velocities).
    n, d : int
        Agents and coordinates.
    laws : tuple
        ``(force_law, effort, target_law, sliding_variable, command, sliding_gain_law,
        acceleration_law)``: the model's plain-value laws (the four of position control None
        without it).
    formation : dict
        :attr:`FormationLaw.fused_edges`, as for :func:`fused_formation_forces`.
    masses : float or (n,) array [kg]
    position : dict or None
        Position control: ``S`` (n, d) the VRS points, ``rho``, ``eps`` (floats), ``m2``, ``KP``,
        ``KD``, ``cp``, ``cd`` (floats or (n d,) arrays).
    frame : (13,) array
        ``r_S``, ``r_S'``, ``r_S''`` (3 each, z 0 in the plane), ``cos phi_S``, ``sin phi_S``,
        ``phi_S'``, ``phi_S''`` at the time.
    """
    return FusedRhs(n, d, laws, formation, masses, position)(y, frame)


class FusedRhs:
    """:func:`fused_rhs` bound to one closed loop's laws and arrays: the compiled kernel looked up
    and its arguments gathered once, so that a call is an allocation, a lock and one compiled
    call (the Python around the kernels runs with caches the kernels have just filled with their
    own data, at several times its speed in a loop: every statement saved counts). A fresh
    dy/dt array per call (the caller keeps it); pickled as its arguments."""

    __slots__ = ("args", "whole", "size", "m", "static")

    def __init__(self, n: int, d: int, laws, formation: dict, masses, position: dict | None):
        f = formation
        self.args = (n, d, laws, formation, masses, position)
        self.whole = None           # the kernel, looked up (numba imported) on the first call
        if "w" not in f:            # reused under the lock: fresh (d, m) pages cost more than the pass
            f["w"] = np.empty((d, f["heads"].shape[0]))
        if position is None:
            S, terms = _NO_POSITION[d], (0.0,) * 7
        else:
            S, terms = position["S"], tuple(position[q] for q in ("rho", "eps", "m2", "KP", "KD", "cp", "cd"))
        self.size, self.m = 2 * n * d, f["heads"].shape[0]
        self.static = (f["heads"], f["tails"], f["z_star"], f["damping"], *f["params"], *_PAD[len(f["params"])], f["w"],
                       *f["incidence"], masses, S, *terms)

    def __reduce__(self):
        return FusedRhs, self.args

    def __call__(self, y, frame=None):
        """dy/dt (2 n d,) at the flat state y, or None when two coupled agents coincide; ``frame``
        (13,): the reference frame's values (:func:`fused_rhs`), None without position control."""
        if y.dtype != np.float64 or not y.flags.c_contiguous:
            y = np.ascontiguousarray(y, dtype=float)
        if self.whole is None:
            self.whole = _rhs_kernel(self.args[2], len(self.args[3]["params"]), self.args[1])[0]
        out = np.empty(self.size)
        with _KERNEL_LOCK:      # on one thread below PARALLEL_EDGES (set inside the kernel)
            if not self.whole(y, out, _NO_FRAME if frame is None else frame, self.m < PARALLEL_EDGES, *self.static):
                return None
        return out


_NO_POSITION = {2: np.zeros((1, 2)), 3: np.zeros((1, 3))}
_NO_FRAME = np.zeros(13)
_PAD = [(0.0,) * (FUSED_PARAMETERS - i) for i in range(FUSED_PARAMETERS + 1)]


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
    if _all_numpy(values):
        shapes = {v.shape[:-1] for v in values}
        lead = shapes.pop() if len(shapes) == 1 else np.broadcast_shapes(*shapes)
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

    Parameters
    ----------
    data : tuple of str
        Names of the fields that are children (arrays, floats, nested parameter objects, None).
    static : tuple of str
        Names of the fields that are static structure (ints, flags, graphs, index arrays).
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
