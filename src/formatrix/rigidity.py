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
from .exceptions import RigidityError
from .geometry import formation_matrix
from .graph import Graph, as_edges

__all__ = ["RigidityReport", "rigidity_report", "is_minimally_rigid", "is_rigid", "expected_rank", "generic_rank",
           "trivial_motions", "rigidity_repair", "NEEDS"]

#: What each controller needs of its graph: leader control a minimally rigid one (T(r) square and
#: invertible, Proposition 3), the formation law alone a rigid one (a unique shape up to rigid
#: motion), position control nothing (each agent is pinned to its VRS point).
NEEDS = {"leader": "minimally rigid", "formation": "rigid", "position": None}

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


#: Random configurations tried by the generic rank test (a rank-deficient draw has probability 0;
#: two guard against an unlucky one that is merely ill-conditioned).
GENERIC_DRAWS = 2


def generic_rank(n: int, edges, d: int, *, seed: int = 0) -> int:
    """The generic rank of the rigidity matrix: rank F(r) at random (Gaussian) positions, the
    largest over :data:`GENERIC_DRAWS` draws. Equals ``d n - d (d + 1) / 2`` exactly when the graph
    is generically rigid in d dimensions (n > d); in 3D no counting rule decides this (Laman's
    theorem has no 3D analogue), the rank does.

    Parameters
    ----------
    n : int
        Number of agents.
    edges : (m, 2) edge list
    d : int
        Dimension.
    seed : int
        Seed of the random positions.

    >>> generic_rank(4, [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)], 3)
    6
    """
    e = as_edges(edges, n) if len(edges) else np.zeros((0, 2), dtype=np.int64)
    if not len(e):
        return 0
    rng = np.random.default_rng(seed)
    best = 0
    for _ in range(GENERIC_DRAWS):
        F = formation_matrix(rng.standard_normal((n, d)), e)
        best = max(best, int(np.linalg.matrix_rank(F)))
    return best


@lru_cache(maxsize=256)
def _combinatorial(n: int, edges_key: bytes, d: int) -> tuple[bool, bool]:
    """(generically rigid, generically minimally rigid): PyRigi's pebble game in the plane (exact,
    Laman), the generic rank of F in 3D and above (the count m = d n - d (d+1)/2 necessary only)."""
    edges = np.frombuffer(edges_key, dtype=np.int64).reshape(-1, 2)
    if d == 2:
        g = _pyrigi_graph(n, edges)
        return bool(g.is_rigid(dim=2)), bool(g.is_min_rigid(dim=2))
    if n <= d:   # a simplex or less: rigid iff complete
        rigid = edges.shape[0] == n * (n - 1) // 2
        return rigid, rigid
    rank = generic_rank(n, edges, d)
    rigid = rank == expected_rank(n, d)
    return rigid, bool(rigid and edges.shape[0] == expected_rank(n, d))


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


def rigidity_repair(positions, edges, *, active=None, needed: str | None = "rigid",
                    sensing_range: float = np.inf, exclude=(), seed: int = 0) -> dict:
    """Is the graph on the ``active`` agents (default all) what a controller ``needed``
    ("minimally rigid", "rigid" or None), and which smallest set of edges restores it?

    Candidates are the missing pairs of active agents within ``sensing_range`` [m] of each other
    at ``positions`` (n, d) [m], nearest first, except the pairs in ``exclude`` (e.g. the links
    that just failed). Generic rigidity is a matroid (the rows of F at
    generic positions), so adding, greedily, every candidate that raises the generic rank of F
    reaches full rank with the fewest edges there are (any two maximal independent extensions
    have the same size); the result is checked with PyRigi's pebble game (d = 2) or the generic
    rank (d >= 3). Returns ``rigid``, ``minimally_rigid``, ``ok`` (the need is met), ``repair`` (a
    list of agent pairs, [] when ok, None when no set of candidates restores it) and ``reason``.

    Parameters
    ----------
    positions : (n, d) array [m]
        Where the agents are (the candidates' distances are measured there).
    edges : (m, 2) edge list
        The graph after the change.
    active : sequence of int, optional
        The agents still in the team (default all).
    needed : "minimally rigid", "rigid" or None
        What the controller needs (``NEEDS[kind]``).
    sensing_range : float [m]
        Largest distance of a repair pair (default any).
    exclude : sequence of pairs
        Pairs a repair may not use.
    seed : int
        Seed of the generic positions of the rank test.

    >>> square = [[0, 0], [1, 0], [1, 1], [0, 1]]
    >>> rigidity_repair(square, [(0, 1), (1, 2), (2, 3), (3, 0)], needed="minimally rigid")["repair"]
    [(0, 2)]
    """
    r = _validate.positions(positions)
    n, d = r.shape
    act = np.arange(n) if active is None else np.unique(np.asarray(active, dtype=np.int64))
    e = as_edges(edges, n) if len(edges) else np.zeros((0, 2), dtype=np.int64)
    inside = np.isin(e[:, 0], act) & np.isin(e[:, 1], act)
    e = e[inside]
    relabel = {int(a): k for k, a in enumerate(act)}
    sub = np.array([[relabel[int(a)], relabel[int(b)]] for a, b in e], dtype=np.int64).reshape(-1, 2)
    n_act = act.size

    def flags(ed):
        if n_act < 2:
            return False, False
        return is_rigid(n_act, ed, d=d), is_minimally_rigid(n_act, ed, d=d)

    rigid, minimal = flags(sub)
    ok = needed is None or (needed == "rigid" and rigid) or (needed == "minimally rigid" and minimal)
    out = {"rigid": bool(rigid), "minimally_rigid": bool(minimal), "ok": bool(ok), "repair": [], "reason": ""}
    if ok:
        return out
    out["reason"] = (f"the graph on the {n_act} agents of the team ({sub.shape[0]} edges; a minimally rigid one has "
                     f"{expected_rank(n_act, d)}) is not {needed}")
    generic = np.random.default_rng(seed).standard_normal((n_act, d))
    target = expected_rank(n_act, d)

    def rank(ed):
        return int(np.linalg.matrix_rank(formation_matrix(generic, ed))) if len(ed) else 0

    current = rank(sub)
    if needed == "minimally rigid" and current < sub.shape[0]:
        out.update(repair=None, reason=out["reason"] + f"; {sub.shape[0] - current} redundant edge(s): adding "
                                       "edges cannot make it minimally rigid")
        return out
    have = {tuple(sorted(p)) for p in sub.tolist()}
    have |= {tuple(sorted((relabel[int(a)], relabel[int(b)]))) for a, b in exclude
             if int(a) in relabel and int(b) in relabel}
    cand = [(float(np.linalg.norm(r[act[a]] - r[act[b]])), a, b) for a in range(n_act) for b in range(a + 1, n_act)
            if (a, b) not in have]
    cand = sorted(c for c in cand if c[0] <= sensing_range)
    added = []
    ed = sub
    for _, a, b in cand:
        if current == target:
            break
        trial = np.vstack([ed, [[a, b]]])
        k = rank(trial)
        if k > current:
            ed, current = trial, k
            added.append((int(act[a]), int(act[b])))
    if current < target:
        out.update(repair=None, reason=out["reason"] + f"; no set of pairs within the sensing range "
                                       f"{sensing_range:g} m restores it (rank {current} < {target})")
        return out
    rigid2, minimal2 = flags(ed)
    if not rigid2 or (needed == "minimally rigid" and not minimal2):   # generic rank and pebble game disagree
        raise RigidityError(f"internal: the repair {added} was not confirmed by PyRigi; please report it")
    out["repair"] = added
    return out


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
    crit = "Laman / pebble game" if d == 2 else "rank of F at generic positions"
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
