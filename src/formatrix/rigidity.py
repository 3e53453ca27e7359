"""Rigidity of a formation: Laman (generic) rigidity and infinitesimal rigidity at a configuration.

* Generic (combinatorial) rigidity in the plane is decided by the (2, 3) pebble game of
  PyRigi (``pyrigi.Graph.is_min_rigid`` / ``is_rigid``). In other dimensions no
  combinatorial test is known and PyRigi's randomized rank test is used.
* Infinitesimal rigidity at a configuration r: ``rank F(r) = d n - d (d + 1) / 2``
  (for ``n >= d``). The null space of F(r) holds the infinitesimal motions; the trivial
  ones (translations and rotations) always lie in it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.linalg as sla

from . import _validate
from .geometry import formation_matrix
from .graph import Graph, as_edges

__all__ = ["RigidityReport", "rigidity_report", "is_minimally_rigid", "is_rigid", "expected_rank",
           "trivial_motions"]

#: Largest ``d n`` for which the report computes the rank of a dense F(r) by SVD.
DENSE_RANK_LIMIT = 6000


def expected_rank(n: int, d: int) -> int:
    """Rank of F(r) for an infinitesimally rigid configuration: ``d n - d (d + 1) / 2`` (n >= d).

    >>> expected_rank(6, 2), expected_rank(4, 3), expected_rank(2, 3)
    (9, 6, 1)
    """
    if n >= d:
        return d * n - d * (d + 1) // 2
    return n * (n - 1) // 2


def _pyrigi_graph(n: int, edges: np.ndarray):
    from pyrigi import Graph as RigiGraph  # imported lazily: PyRigi pulls IPython widgets (~1 s)

    g = RigiGraph()
    g.add_nodes_from(range(n))
    g.add_edges_from(map(tuple, edges.tolist()))
    return g


@lru_cache(maxsize=256)
def _combinatorial(n: int, edges_key: bytes, d: int) -> tuple[bool, bool]:
    edges = np.frombuffer(edges_key, dtype=np.int64).reshape(-1, 2)
    g = _pyrigi_graph(n, edges)
    if d == 2:
        return bool(g.is_rigid(dim=2)), bool(g.is_min_rigid(dim=2))
    return bool(g.is_rigid(dim=d, algorithm="randomized")), bool(g.is_min_rigid(dim=d, algorithm="randomized"))


def _key(graph_or_n, edges):
    if isinstance(graph_or_n, Graph):
        return graph_or_n.n, graph_or_n.edges
    n = int(graph_or_n)
    return n, as_edges(edges, n)


def is_rigid(graph_or_n, edges=None, *, d: int = 2) -> bool:
    """Generic rigidity of the graph in dimension d (pebble game for d = 2).

    Parameters
    ----------
    graph_or_n : Graph or int
        A graph, or the number of agents n (then ``edges`` is required).
    edges : (m, 2) int array, optional
        The edges when ``graph_or_n`` is a count.
    d : int
        Dimension (default 2).

    >>> is_rigid(4, [(0, 1), (1, 2), (2, 3), (3, 0)])
    False
    """
    n, e = _key(graph_or_n, edges)
    return _combinatorial(n, np.ascontiguousarray(e).tobytes(), d)[0]


def is_minimally_rigid(graph_or_n, edges=None, *, d: int = 2) -> bool:
    """Generic minimal rigidity (Laman: ``m = 2n - 3`` and every subset of n' nodes spans <= 2n' - 3 edges).

    Parameters
    ----------
    graph_or_n : Graph or int
        A graph, or the number of agents n (then ``edges`` is required).
    edges : (m, 2) int array, optional
        The edges when ``graph_or_n`` is a count.
    d : int
        Dimension (default 2).

    >>> is_minimally_rigid(3, [(0, 1), (1, 2), (0, 2)])
    True
    >>> is_minimally_rigid(4, [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
    False
    """
    n, e = _key(graph_or_n, edges)
    return _combinatorial(n, np.ascontiguousarray(e).tobytes(), d)[1]


def trivial_motions(positions) -> np.ndarray:
    """Orthonormal basis of the trivial infinitesimal motions (translations, rotations), shape (k, d n).

    k = d (d + 1) / 2 for a configuration that spans the space; fewer when it does not
    (e.g. collinear points in 3D have no rotation about their own line).

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.

    >>> trivial_motions([[0, 0], [1, 0], [0, 1]]).shape
    (3, 6)
    """
    r = _validate.positions(positions)
    n, d = r.shape
    c = r - r.mean(axis=0)
    basis = []
    for a in range(d):
        t = np.zeros((n, d))
        t[:, a] = 1.0
        basis.append(t.ravel())
    for a in range(d):
        for b in range(a + 1, d):
            w = np.zeros((n, d))
            w[:, a] = -c[:, b]
            w[:, b] = c[:, a]
            basis.append(w.ravel())
    Bm = np.array(basis)
    # orthonormalise and drop dependent directions (degenerate configurations)
    U, s, _ = np.linalg.svd(Bm.T, full_matrices=False)
    keep = s > 1e-10 * max(1.0, s.max())
    return U[:, keep].T


@dataclass(frozen=True)
class RigidityReport:
    """What holds and what fails for a graph at a configuration.

    Attributes
    ----------
    n, m, d : sizes
    rigid : bool
        Generically rigid graph.
    minimally_rigid : bool
        Generically minimally rigid (Laman in 2D).
    rank : int or None
        Numerical rank of F(r) (None when ``d n`` exceeds ``DENSE_RANK_LIMIT``).
    expected_rank : int
        ``d n - d (d + 1) / 2``.
    infinitesimally_rigid : bool or None
        ``rank == expected_rank``.
    independent : bool or None
        The rows of F(r) are independent (``rank == m``): F has full row rank.
    singular_values : ndarray
        Singular values of F(r), descending.
    flexes : ndarray, shape (k, d n)
        Non-trivial infinitesimal motions (null space of F minus the trivial motions).
    messages : tuple of str
        Findings in words.
    """

    n: int
    m: int
    d: int
    rigid: bool
    minimally_rigid: bool
    rank: int | None
    expected_rank: int
    infinitesimally_rigid: bool | None
    independent: bool | None
    singular_values: np.ndarray = field(repr=False)
    flexes: np.ndarray = field(repr=False)
    messages: tuple[str, ...] = ()

    def __str__(self) -> str:
        head = f"Rigidity of a formation with n = {self.n} agents, m = {self.m} edges, d = {self.d}:"
        return "\n".join([head] + [f"  - {s}" for s in self.messages])

    def to_dict(self) -> dict:
        """Plain-JSON summary (no arrays)."""
        return {
            "n": self.n, "m": self.m, "d": self.d, "rigid": self.rigid,
            "minimally_rigid": self.minimally_rigid, "rank": self.rank,
            "expected_rank": self.expected_rank, "infinitesimally_rigid": self.infinitesimally_rigid,
            "independent": self.independent, "flexes": int(self.flexes.shape[0]),
            "messages": list(self.messages),
        }


def rigidity_report(positions, edges, *, tol: float | None = None) -> RigidityReport:
    """Analyse the rigidity of the graph ``edges`` at the configuration ``positions``.

    Parameters
    ----------
    positions : (n, d) array [m]
        The configuration (typically the target shape r*).
    edges : (m, 2) edge list, or a :class:`~formatrix.graph.Graph`
    tol : float, optional
        Singular values of F(r) below ``tol`` count as zero (default: numpy's
        ``matrix_rank`` tolerance ``s.max() * max(shape) * eps``).

    >>> h = np.sqrt(3) / 2
    >>> rep = rigidity_report([[0, 0], [1, 0], [0.5, h]], [(0, 1), (1, 2), (0, 2)])
    >>> rep.minimally_rigid, rep.rank, rep.expected_rank, rep.infinitesimally_rigid
    (True, 3, 3, True)
    >>> rep = rigidity_report([[0, 0], [1, 0], [2, 0]], [(0, 1), (1, 2), (0, 2)])
    >>> rep.minimally_rigid, rep.infinitesimally_rigid
    (True, False)
    """
    r = _validate.positions(positions)
    n, d = r.shape
    if isinstance(edges, Graph):
        if edges.n != n:
            from .exceptions import GraphError
            raise GraphError(f"`positions` has {n} rows but the graph has {edges.n} agents")
        e = edges.edges
    else:
        e = as_edges(edges, n)
    m = e.shape[0]
    rigid, minimal = _combinatorial(n, np.ascontiguousarray(e).tobytes(), d)
    exp = expected_rank(n, d)
    msgs = []
    what = "minimally rigid" if minimal else ("rigid but not minimally rigid (it has redundant edges)" if rigid else "not rigid (it has a generic flex)")
    crit = "Laman / pebble game" if d == 2 else "randomized rank test"
    msgs.append(f"the graph is generically {what} in {d}D ({crit}); m = {m} edges {'=' if m == exp else ('>' if m > exp else '<')} d n - d(d+1)/2 = {exp}")
    if d * n <= DENSE_RANK_LIMIT:
        F = formation_matrix(r, e)
        s = sla.svdvals(F) if m else np.zeros(0)
        cut = tol if tol is not None else (s.max() * max(F.shape) * np.finfo(float).eps if s.size else 0.0)
        rank = int(np.sum(s > cut))
        inf_rigid = rank == exp
        independent = rank == m
        # null space of F minus the trivial motions
        _, _, Vt = np.linalg.svd(F, full_matrices=True) if m else (None, None, np.eye(d * n))
        null = Vt[rank:]
        T = trivial_motions(r)
        proj = null - (null @ T.T) @ T
        U, sv, _ = np.linalg.svd(proj.T, full_matrices=False) if proj.size else (np.zeros((d * n, 0)), np.zeros(0), None)
        flexes = U[:, sv > 1e-8].T if sv.size else np.zeros((0, d * n))
        msgs.append(f"rank F(r) = {rank} (expected {exp} for an infinitesimally rigid configuration)")
        if inf_rigid:
            msgs.append("the configuration is infinitesimally rigid: only translations and rotations leave every edge length unchanged")
        else:
            msgs.append(f"the configuration is NOT infinitesimally rigid: {flexes.shape[0]} non-trivial infinitesimal motion(s) keep every edge length to first order")
            if rigid:
                msgs.append("the graph is generically rigid but this configuration is degenerate (collinear or otherwise special points); F(r) loses rank here")
        if independent:
            msgs.append("the rows of F(r) are independent (full row rank m): every edge length can be driven independently")
        else:
            msgs.append(f"the rows of F(r) are dependent (rank {rank} < m = {m}): some edge lengths are determined by others")
    else:
        s = np.zeros(0)
        rank = inf_rigid = independent = None
        flexes = np.zeros((0, d * n))
        msgs.append(f"rank F(r) not computed: d n = {d * n} exceeds the dense limit {DENSE_RANK_LIMIT}")
    return RigidityReport(n=n, m=m, d=d, rigid=rigid, minimally_rigid=minimal, rank=rank, expected_rank=exp,
                          infinitesimally_rigid=inf_rigid, independent=independent, singular_values=s,
                          flexes=flexes, messages=tuple(msgs))
