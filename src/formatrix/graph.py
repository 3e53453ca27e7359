"""Formation graphs: agents, ordered edges and the incidence matrix D.

Conventions (written once, used everywhere; see ``docs/conventions.md``):

* agents are ``0 .. n-1`` in the Python API (scenario files may name them);
* edge ``k`` is the ordered pair ``(i, j)``; node ``i`` is its *positive end*:
  ``D[i, k] = -1`` and ``D[j, k] = +1``, so ``(D^T kron I_d) r`` gives
  ``dr_k = r_j - r_i`` (the paper's definition of D; its prose says ``r_i - r_j``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .exceptions import FormatrixTypeError, FormatrixValueError, GraphError

if TYPE_CHECKING:              # imported where first used: its import costs every process 0.2-0.5 s
    import networkx as nx

__all__ = [
    "remap_edge_values",
    "polyhedron",
    "POLYHEDRA",
    "Graph",
    "as_edges",
    "incidence_matrix",
    "incidence_sparse",
    "complete_graph",
    "triangular_lattice",
    "henneberg_graph",
    "from_networkx",
]


def _count(value, name: str, minimum: int = 0) -> int:
    """An integer count (not a bool, not a float), at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise FormatrixTypeError(f"`{name}` must be an integer, got {value!r}")
    if value < minimum:
        raise FormatrixValueError(f"`{name}` must be >= {minimum}, got {value}")
    return int(value)


def as_edges(edges, n: int | None = None, *, name: str = "edges", names=None) -> np.ndarray:
    """Validate an edge list and return it as a read-only ``(m, 2)`` int64 array.

    Rejects non-integer entries, indices outside ``0..n-1``, self-loops and duplicate
    edges (``(i, j)`` and ``(j, i)`` are the same coupling).

    >>> as_edges([(0, 1), (1, 2)], 3)
    array([[0, 1],
           [1, 2]])
    """
    if isinstance(edges, (str, bytes)):
        raise FormatrixTypeError(f"`{name}` must be a list of (i, j) pairs, got a string")
    arr = np.asarray(edges)
    if arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise GraphError(f"`{name}` must be a list of (i, j) pairs, shape (m, 2), got shape {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise FormatrixTypeError(f"`{name}` must hold integer agent indices, got non-integer values")
        arr = arr.astype(np.int64)
    elif arr.dtype.kind not in "iu":
        raise FormatrixTypeError(f"`{name}` must hold integer agent indices, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    lab = (lambda i: str(names[i])) if names is not None else str
    if arr.shape[0]:
        lo = arr.min()
        if lo < 0:
            k = int(np.argwhere(arr < 0)[0, 0])
            raise GraphError(f"`{name}`[{k}] = {tuple(arr[k])} refers to agent {lo}; agents are 0..{(n or 1) - 1}")
        if n is not None and arr.max() >= n:
            k = int(np.argwhere(arr >= n)[0, 0])
            raise GraphError(
                f"`{name}`[{k}] = {tuple(int(v) for v in arr[k])} refers to agent {int(arr[k].max())}, "
                f"but there are {n} agents (0..{n - 1})"
            )
        loops = np.flatnonzero(arr[:, 0] == arr[:, 1])
        if loops.size:
            k = int(loops[0])
            raise GraphError(f"`{name}`[{k}] = ({lab(arr[k, 0])}, {lab(arr[k, 1])}) is a self-loop; an edge joins two different agents")
        # each unordered pair as one integer min * N + max: a 1-d sort (np.unique over rows
        # sorts structured records, 10x slower at a million edges); sorted keys run in the rows'
        # lexicographic order, so the first duplicate is the smallest pair
        lo, hi = np.minimum(arr[:, 0], arr[:, 1]), np.maximum(arr[:, 0], arr[:, 1])
        key = lo * (int(arr.max()) + 1) + hi
        sk = np.sort(key)
        rep = np.flatnonzero(sk[1:] == sk[:-1])
        if rep.size:
            k0 = sk[rep[0]]
            dup = (int(lo[key == k0][0]), int(hi[key == k0][0]))
            ks = np.flatnonzero(key == k0)
            raise GraphError(
                f"`{name}` holds the edge between agents {lab(dup[0])} and {lab(dup[1])} twice "
                f"(at positions {int(ks[0])} and {int(ks[1])}); each pair may be coupled once"
            )
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Graph:
    """An undirected formation graph with ordered (oriented) edges.

    Parameters
    ----------
    n : int
        Number of agents (>= 2).
    edges : array_like, shape (m, 2)
        Ordered pairs ``(i, j)``, 0-based; ``i`` is the positive end of the edge.
    names : sequence of str, optional
        Display names of the agents (the paper's are ``"1" .. "6"``).
    allow_disconnected : bool
        A formation needs a connected graph; set True only for analysis of parts.

    >>> g = Graph(3, [(0, 1), (1, 2), (0, 2)])
    >>> g.n, g.m
    (3, 3)
    """

    n: int
    edges: np.ndarray
    names: tuple[str, ...] | None = None
    allow_disconnected: bool = field(default=False, repr=False)

    def __post_init__(self):
        if isinstance(self.n, bool) or not isinstance(self.n, (int, np.integer)):
            raise FormatrixTypeError(f"`n` (number of agents) must be an integer, got {self.n!r}")
        if self.n < 2:
            raise GraphError(f"a formation needs at least 2 agents, got n = {self.n}")
        object.__setattr__(self, "n", int(self.n))
        if self.names is not None:
            if isinstance(self.names, (str, bytes)):
                raise FormatrixTypeError(f"`names` must be a sequence of agent names, got a string {self.names!r}")
            names = tuple(str(s) for s in self.names)
            if len(names) != self.n:
                raise GraphError(f"`names` must give one name per agent ({self.n}), got {len(names)}")
            if len(set(names)) != len(names):
                raise GraphError(f"`names` must be distinct, got {names}")
            object.__setattr__(self, "names", names)
        object.__setattr__(self, "edges", as_edges(self.edges, self.n, names=self.names))
        # contiguous copies of the two ends: gathers and bincounts on them are faster
        object.__setattr__(self, "_tails", np.ascontiguousarray(self.edges[:, 0]))
        object.__setattr__(self, "_heads", np.ascontiguousarray(self.edges[:, 1]))
        if not self.allow_disconnected:
            # each edge once, as a directed graph's weak components: the undirected components
            # (the same labels, in agent order), from half the entries of the symmetric adjacency
            one_way = sp.csr_matrix((np.ones(self.m), (self.tails, self.heads)), shape=(self.n, self.n))
            ncomp, labels = connected_components(one_way, directed=True, connection="weak")
            if ncomp > 1:
                parts = [np.flatnonzero(labels == c) for c in range(ncomp)]
                show = "; ".join("{" + ", ".join(self.label(i) for i in p[:6]) + ("..." if p.size > 6 else "") + "}" for p in parts[:3])
                raise GraphError(f"the graph is disconnected: {ncomp} components ({show}); a formation needs a connected graph")

    @property
    def m(self) -> int:
        """Number of edges."""
        return int(self.edges.shape[0])

    @property
    def tails(self) -> np.ndarray:
        """Positive ends ``i`` of the edges, shape (m,)."""
        return self._tails

    @property
    def heads(self) -> np.ndarray:
        """Negative ends ``j`` of the edges, shape (m,)."""
        return self._heads

    def static_key(self) -> tuple:
        """A hashable value identifying the graph (agents, edges, names): compiled programs are
        shared between closed loops on equal graphs."""
        return (self.n, self.edges.tobytes(), self.names)

    def label(self, i: int) -> str:
        """Display name of agent ``i``: its name, else its 1-based number (``"1"`` for index 0).

        Parameters
        ----------
        i : int
            Agent index (0-based).
        """
        return self.names[i] if self.names is not None else str(i + 1)

    def adjacency(self) -> sp.csr_matrix:
        """Symmetric 0/1 adjacency matrix, sparse ``(n, n)``."""
        m = self.m
        data = np.ones(2 * m)
        rows = np.concatenate([self.tails, self.heads])
        cols = np.concatenate([self.heads, self.tails])
        return sp.csr_matrix((data, (rows, cols)), shape=(self.n, self.n))

    def incidence(self) -> np.ndarray:
        """Dense incidence matrix D, shape (n, m); see :func:`incidence_matrix`."""
        return incidence_matrix(self.n, self.edges)

    def to_networkx(self) -> nx.Graph:
        """An undirected ``networkx.Graph``; each edge keeps ``index`` and ``tail`` attributes."""
        import networkx as nx       # at first use: networkx costs every process 0.2 s to import

        g = nx.Graph()
        g.add_nodes_from(range(self.n))
        if self.names is not None:
            nx.set_node_attributes(g, dict(enumerate(self.names)), "name")
        for k, (i, j) in enumerate(self.edges.tolist()):
            g.add_edge(i, j, index=k, tail=i)
        return g

    def __repr__(self) -> str:
        return f"Graph(n={self.n}, m={self.m})"


def incidence_matrix(n: int, edges) -> np.ndarray:
    """The incidence matrix D of the paper, shape (n, m).

    ``D[i, k] = -1`` if agent i is the positive end (first entry) of edge k,
    ``+1`` if it is the negative end, 0 otherwise. Every column sums to zero.

    Parameters
    ----------
    n : int
        Number of agents.
    edges : (m, 2) int array
        Oriented edges ``(i, j)``, 0-based.

    >>> incidence_matrix(3, [(0, 1), (1, 2)])
    array([[-1.,  0.],
           [ 1., -1.],
           [ 0.,  1.]])
    """
    n = _count(n, "n")
    e = as_edges(edges, n)
    m = e.shape[0]
    D = np.zeros((n, m))
    k = np.arange(m)
    D[e[:, 0], k] = -1.0
    D[e[:, 1], k] = 1.0
    return D


def incidence_sparse(n: int, edges) -> sp.csr_matrix:
    """Sparse CSR incidence matrix, same entries as :func:`incidence_matrix`, O(m) memory.

    Parameters
    ----------
    n : int
        Number of agents.
    edges : (m, 2) int array
        Oriented edges ``(i, j)``, 0-based.

    >>> incidence_sparse(3, [(0, 1), (1, 2)]).toarray()[:, 1]
    array([ 0., -1.,  1.])
    """
    n = _count(n, "n")
    e = as_edges(edges, n)
    m = e.shape[0]
    k = np.arange(m)
    return sp.csr_matrix(
        (np.r_[-np.ones(m), np.ones(m)], (np.r_[e[:, 0], e[:, 1]], np.r_[k, k])), shape=(n, m)
    )


def complete_graph(n: int, names=None) -> Graph:
    """The complete graph K_n: edges ``(i, j)``, ``i < j``, in lexicographic order.

    Parameters
    ----------
    n : int
        Number of agents (>= 2).
    names : sequence of str, optional
        Agent names (default ``"0".."n-1"``).

    >>> complete_graph(4).edges.tolist()
    [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    """
    n = _count(n, "n", minimum=2)
    i, j = np.triu_indices(n, k=1)
    return Graph(n, np.column_stack([i, j]), names=names)


def triangular_lattice(rows: int, cols: int, *, spacing: float = 1.0) -> tuple[Graph, np.ndarray]:
    """A patch of the triangular lattice: ``rows x cols`` agents, every nearest pair coupled.

    Row ``r`` is shifted by half a spacing when ``r`` is odd. The result is rigid
    (every triangle is), with ``3 rows cols - 2 (rows + cols) + 1`` edges for
    ``rows, cols >= 2``.

    Parameters
    ----------
    rows, cols : int
        Size of the patch (each >= 1, at least 2 agents).
    spacing : float [m]
        Distance between nearest neighbours (default 1).

    Returns
    -------
    graph : Graph
    positions : ndarray, shape (rows * cols, 2) [m]
        The lattice points (a natural target shape; all edges have length ``spacing``).

    >>> g, p = triangular_lattice(2, 3)
    >>> g.n, g.m
    (6, 9)
    """
    edges, pos = lattice_arrays(rows, cols, spacing=spacing)
    return Graph(int(pos.shape[0]), edges), pos


def lattice_arrays(rows: int, cols: int, *, spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The edges (m, 2) and points (rows * cols, 2) [m] of :func:`triangular_lattice` (the same
    ``rows``, ``cols`` and ``spacing`` [m]) without building and checking the graph: what a
    scenario takes for its shape or its edges alone.

    >>> e, p = lattice_arrays(2, 3)
    >>> e.shape, p.shape
    ((9, 2), (6, 2))
    """
    rows, cols = _count(rows, "rows"), _count(cols, "cols")
    if rows < 1 or cols < 1 or rows * cols < 2:
        raise GraphError(f"a lattice patch needs rows, cols >= 1 and at least 2 agents, got {rows} x {cols}")
    idx = np.arange(rows * cols).reshape(rows, cols)
    r, c = np.divmod(np.arange(rows * cols), cols)
    pos = np.column_stack([(c + 0.5 * (r % 2)) * spacing, r * spacing * np.sqrt(3) / 2])
    parts = [np.column_stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()])]  # along rows
    # between row r and r+1: each node connects to the two nodes above it
    # even row r (unshifted) -> row r+1 (shifted right): above-left = same column, above-right = column-1
    for lower, upper, shift in ((idx[0:-1:2], idx[1::2], -1), (idx[1:-1:2], idx[2::2], +1)):
        k = min(lower.shape[0], upper.shape[0])
        lo, up = lower[:k], upper[:k]
        parts.append(np.column_stack([lo.ravel(), up.ravel()]))
        if shift == -1:
            parts.append(np.column_stack([lo[:, 1:].ravel(), up[:, :-1].ravel()]))
        else:
            parts.append(np.column_stack([lo[:, :-1].ravel(), up[:, 1:].ravel()]))
    return np.concatenate(parts, axis=0), pos


def henneberg_graph(n: int, rng: np.random.Generator | int | None = None, *, d: int = 2) -> Graph:
    """A random minimally rigid graph in d dimensions, grown by Henneberg type-I steps
    (vertex additions).

    In the plane it starts from the edge (0, 1) and agent ``v`` (v = 2 .. n-1) is joined to two
    distinct agents chosen uniformly among ``0 .. v-1``: ``2n - 3`` edges, generically minimally
    rigid (Laman). In d dimensions it starts from the complete graph on d agents and joins each
    new agent to d distinct earlier ones: ``d n - d (d + 1) / 2`` edges; a vertex addition keeps
    generic minimal rigidity in every dimension.

    Parameters
    ----------
    n : int
        Number of agents, >= d.
    rng : numpy.random.Generator or int seed
        Source of randomness (seeded for reproducibility).
    d : int
        Dimension (default 2; 3 for aerial teams).

    >>> g = henneberg_graph(6, np.random.default_rng(0))
    >>> g.m == 2 * 6 - 3
    True
    >>> henneberg_graph(7, 1, d=3).m == 3 * 7 - 6
    True
    """
    d = _count(d, "d", minimum=1)
    n = _count(n, "n", minimum=max(2, d))
    if not (rng is None or isinstance(rng, (np.random.Generator, int, np.integer))) or isinstance(rng, bool):
        raise FormatrixTypeError(f"`rng` must be a numpy.random.Generator or an integer seed, got {rng!r}")
    rng = np.random.default_rng(rng)
    if d != 2:
        i, j = np.triu_indices(d, k=1)
        parts = [np.column_stack([i, j])]
        for v in range(d, n):
            parts.append(np.column_stack([np.sort(rng.choice(v, size=d, replace=False)), np.full(d, v)]))
        return Graph(n, np.concatenate(parts).astype(np.int64))
    v = np.arange(2, n)
    # two distinct earlier agents for each new v, vectorised: a in [0, v), b in [0, v-1) shifted past a
    a = np.floor(rng.random(v.size) * v).astype(np.int64)
    b = np.floor(rng.random(v.size) * (v - 1)).astype(np.int64)
    b = b + (b >= a)
    edges = np.concatenate([[[0, 1]], np.column_stack([a, v]), np.column_stack([b, v])])
    return Graph(n, edges)


POLYHEDRA = ("octahedron", "cube", "icosahedron")


def polyhedron(kind: str, *, edge: float = 1.0) -> tuple[Graph, np.ndarray]:
    """A triangulated convex polyhedron as a formation: its graph and its vertices (the target shape).

    ``"octahedron"`` (6 agents, 12 edges), ``"cube"`` with one diagonal per face (8 agents,
    12 + 6 edges), ``"icosahedron"`` (12 agents, 30 edges): each has ``3n - 6`` edges and is
    minimally rigid in 3D (Cauchy-Dehn-Gluck: a triangulated convex polyhedron is rigid). The
    vertices are centred on the origin and scaled so that the polyhedron's edges are ``edge`` [m]
    long (the cube's face diagonals are ``sqrt(2) edge``).

    Parameters
    ----------
    kind : str
        ``"octahedron"``, ``"cube"`` or ``"icosahedron"``.
    edge : float [m], > 0
        Length of the polyhedron's edges.

    >>> g, p = polyhedron("octahedron")
    >>> g.n, g.m, round(float(np.linalg.norm(p[g.edges[0, 1]] - p[g.edges[0, 0]])), 12)
    (6, 12, 1.0)
    """
    if kind not in POLYHEDRA:
        from .exceptions import suggest

        raise GraphError(f"`kind` must be one of {', '.join(POLYHEDRA)}, got {kind!r}{suggest(str(kind), POLYHEDRA)}")
    if not (isinstance(edge, (int, float)) and not isinstance(edge, bool) and np.isfinite(edge) and edge > 0):
        raise FormatrixValueError(f"`edge` must be a length > 0 m, got {edge!r}")
    if kind == "octahedron":
        pts = np.concatenate([np.eye(3), -np.eye(3)])              # opposite vertices i and i + 3
        side = np.sqrt(2.0)
        pairs = [(i, j) for i in range(6) for j in range(i + 1, 6) if j != i + 3]
    elif kind == "cube":
        pts = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)]) - 0.5
        side = 1.0
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        pairs = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.isclose(dist[i, j], 1.0)]
        # one diagonal per face: on each face the one through its vertex with the smallest index
        for axis in range(3):
            for side_value in (-0.5, 0.5):
                face = [i for i in range(8) if pts[i, axis] == side_value]
                a = face[0]
                b = next(k for k in face if np.isclose(dist[a, k], np.sqrt(2.0)))
                pairs.append((a, b))
    else:
        phi = (1.0 + np.sqrt(5.0)) / 2.0
        pts = np.array([p for s1 in (-1.0, 1.0) for s2 in (-phi, phi)
                        for p in ((0.0, s1, s2), (s1, s2, 0.0), (s2, 0.0, s1))])
        side = 2.0
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        pairs = [(i, j) for i in range(12) for j in range(i + 1, 12) if np.isclose(dist[i, j], 2.0)]
    return Graph(pts.shape[0], np.array(pairs, dtype=np.int64)), pts * (float(edge) / side)


def from_networkx(g: nx.Graph, *, names_attr: str = "name") -> Graph:
    """A :class:`Graph` from a networkx graph.

    Nodes are relabelled ``0..n-1`` in the graph's node order (their original labels
    become the names unless a ``names_attr`` attribute is set on every node). If every
    edge carries an ``index`` attribute (as :meth:`Graph.to_networkx` writes), the
    edge order and orientation (``tail``) are restored.

    Parameters
    ----------
    g : networkx.Graph
        The graph; its nodes become agents ``0..n-1`` in node order.
    names_attr : str
        Node attribute holding the agent names (default ``"name"``).

    >>> g = complete_graph(3)
    >>> from_networkx(g.to_networkx()).edges.tolist()
    [[0, 1], [0, 2], [1, 2]]
    """
    import networkx as nx

    if not isinstance(g, nx.Graph):
        raise FormatrixTypeError(f"expected a networkx.Graph, got {type(g).__name__}")
    if g.is_directed():
        g = g.to_undirected(as_view=False)
    nodes = list(g.nodes)
    pos = {u: k for k, u in enumerate(nodes)}
    data = list(g.edges(data=True))
    if data and all("index" in d for _, _, d in data):
        data.sort(key=lambda e: e[2]["index"])
    edges = []
    for u, v, d in data:
        tail = d.get("tail", u)
        i, j = (pos[u], pos[v]) if tail == u else (pos[v], pos[u])
        edges.append((i, j))
    names_map = nx.get_node_attributes(g, names_attr)
    if len(names_map) == len(nodes):
        names = [names_map[u] for u in nodes]
    elif nodes != list(range(len(nodes))):
        names = [str(u) for u in nodes]
    else:
        names = None
    return Graph(len(nodes), np.array(edges, dtype=np.int64).reshape(-1, 2), names=names)


def remap_edge_values(values, keep, name: str, fill=None) -> np.ndarray:
    """Per-edge values carried over to another edge list (a topology change).

    ``keep[k]`` is the old index of new edge k, or -1 for an added edge, which takes ``fill[k]``
    when given, else the value every old edge shares (an error when they differ: the value of an
    added edge would be a guess).

    >>> remap_edge_values(np.array([5.0, 5.0, 5.0]), np.array([2, -1]), "mu").tolist()
    [5.0, 5.0]
    """
    values = np.asarray(values, dtype=float)
    keep = np.asarray(keep, dtype=np.int64)
    out = np.empty(keep.shape[0])
    old = keep >= 0
    out[old] = values[keep[old]]
    if np.any(~old):
        if fill is not None:
            out[~old] = np.asarray(fill, dtype=float)[~old]
        elif values.size and np.all(values == values[0]):
            out[~old] = values[0]
        else:
            raise GraphError(f"an added edge needs its `{name}`: the existing edges have different values "
                             f"({values.min():g} .. {values.max():g})")
    return out

