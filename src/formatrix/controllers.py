"""Control laws of the paper (Sections V-VIII), each a thin object holding its gains.

* :class:`FormationLaw` - the static CbI law ``u = -F^T (f_r(zt) + B F rdot)`` (eq.
  feedback_control_law, without nu), and its dynamic form with zt as controller state.
* :class:`LeaderControl` - ``nu = A^T (K_Pa d(at)/dt + K_Ia at)`` (eq. v_leaderagent).
* :class:`PositionControl` - ``nu = M r*'' + K_Ds rt' + K_Ps rt + omega`` (eq.
  v_positioncontrol) with the sliding term ``omega = rho lambda / max(|lambda|, eps)``.
* :class:`OrientationControl` - ``u_phi = I (phi*'' + K_Dphi phit' + K_Pphi phit)``.
* inverse dynamics ``tau = G(q)^-1 (u_r + u_phi + C qdot)`` is
  :meth:`formatrix.agents.OmniRobot.torques` applied by the closed loop.

Each law is evaluated at ``(t, positions, velocities)``, vectorised over edges and agents,
batch-first (leading batch axes on every state array, a time per sample), and written once
against the array API: the numpy engine, the JAX engine (the objects are pytrees) and the
controller alone all call these methods.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property

import math

import numpy as np
import scipy.linalg as sla

from . import _validate
from ._backend import (FUSED_PARAMETERS, ScalarNamespace, agent_order, agent_rows, concat_last, edge_difference, edge_lists, fused_available,
                       fused_formation_forces, is_numpy, linear, namespace, pytree, reshape, scatter_edges, stack, sum_last,
                       uniform_or_array)
from .couplings import Coupling
from .exceptions import DegenerateConfigurationError, FormatrixValueError, GraphError, RigidityError
from .geometry import _leader_geometry3, _units, place_shape, transformation_matrix, wrap_angle
from .graph import Graph
from .references import Reference
from .rigidity import is_minimally_rigid, is_rigid, rigidity_report

__all__ = [
    "FormationLaw",
    "LeaderControl",
    "PositionControl",
    "OrientationControl",
    "lyapunov_matrix",
    "sliding_term",
]


@pytree(data=("coupling", "damping", "edge_index"), static=("graph", "dynamic"))
@dataclass(frozen=True, eq=False, kw_only=True)
class FormationLaw:
    """The CbI formation law on a graph with ECBs (spring ``coupling``, dampers ``damping``).

    Parameters
    ----------
    graph : Graph
    coupling : Coupling
        Spring Hamiltonians on the m edges (rest lengths ``coupling.z_star``).
    damping : float or (m,) [N s/m], >= 0
        Damper coefficients b_k.
    dynamic : bool
        False: the static law, ``zt = F(r) r - z*`` (on the Casimir leaf Omega_c).
        True: zt is a controller state integrated as ``ztdot = F(r) rdot`` (Remark 5);
        it equals the static law when ``zt(0) = F(r(0)) r(0) - z*``.
    """

    graph: Graph
    coupling: Coupling
    damping: np.ndarray
    dynamic: bool = False
    edge_index: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        _require(self.graph, Graph, "graph")
        _require(self.coupling, Coupling, "coupling")
        if self.coupling.m != self.graph.m:
            raise FormatrixValueError(f"`coupling` is defined on {self.coupling.m} edges, the graph has {self.graph.m}")
        object.__setattr__(self, "damping", _validate.per_item(self.damping, "damping", self.graph.m,
                                                                 nonnegative=True, unit="N s/m"))
        object.__setattr__(self, "edge_index", edge_lists(self.graph.heads, self.graph.tails, self.graph.n))

    def on_graph(self, graph: Graph, keep, z_star_new) -> "FormationLaw":
        """The law on another graph of the same agents (a topology change): new edge k is old
        edge ``keep[k]`` or an added one (-1) with rest length ``z_star_new[k]`` [m]; the springs
        and dampers of kept edges are unchanged, added ones take the values the old edges share.

        Parameters
        ----------
        graph : Graph
            The new graph (same agents).
        keep : (m_new,) int array
            For each new edge, the index of the old edge it was, or -1 for an added edge.
        z_star_new : (m_new,) array [m]
            Rest lengths of the new edges (those of added edges are used).
        """
        from .graph import remap_edge_values

        return FormationLaw(graph=graph, coupling=self.coupling.on_edges(keep, z_star_new),
                            damping=remap_edge_values(self.damping, keep, "damping"), dynamic=self.dynamic)

    @property
    def z_star(self) -> np.ndarray:
        """The rest lengths z* (m,) [m] of the coupling."""
        return self.coupling.z_star

    @staticmethod
    def effort(f_r, damping, zdot):
        """The ECB effort ``f = f_r + b zdot`` [N] per edge (paper eq. model_ECBk), from plain
        values (arrays of any namespace, or floats in the fused kernel).

        Parameters
        ----------
        f_r : array or float [N]
            Spring forces.
        damping : array or float [N s/m]
            Damper coefficients b.
        zdot : array or float [m/s]
            Length rates.
        """
        return f_r + damping * zdot

    def evaluate(self, positions, velocities, zt=None, *, forces_only=False) -> dict:
        """Forces and edge quantities at a state.

        Returns a dict with ``u`` (n, d) [N] (``-F^T f``), ``z``, ``zt``, ``zdot`` (m,),
        ``f_r`` (spring force, m,), ``f`` (total ECB effort ``f_r + B zdot``), ``units`` (m, d).
        For the dynamic law ``zt`` must be given (the controller state). Leading batch axes
        are allowed (positions, velocities (..., n, d); every output gains the same axes).

        Parameters
        ----------
        positions : (..., n, d) array [m]
            Agent positions.
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        zt : (..., m) array [m], optional
            The controller state (dynamic law; the static law computes it).
        forces_only : bool
            Only ``u`` is wanted (the right-hand side): a large graph (``m >=
            formatrix._backend.FUSED_EDGES``) with numpy arrays of one state, the static law and a
            coupling with a ``force_law`` then gets ``{"u": ...}`` from the fused numba kernel
            (the same law, compiled; ``docs/performance.md``), otherwise the full dict.
        """
        g = self.graph
        if forces_only and zt is None and is_numpy(positions) and is_numpy(velocities) and positions.ndim == 2 \
                and self._fused:
            u = fused_formation_forces(positions, velocities, self.fused_edges, type(self.coupling).force_law,
                                       FormationLaw.effort)
            if u is not None:
                return {"u": u}
        heads, tails = (g.heads, g.tails) if self.edge_index is None else (self.edge_index[0], self.edge_index[1])
        z, u = _units(edge_difference(positions, heads, tails), g.edges)
        zdot = sum_last(u * edge_difference(velocities, heads, tails))
        if zt is None:
            zt = z - self.coupling.z_star
        f_r = self.coupling.force(zt)
        f = self.effort(f_r, self.damping, zdot)
        forces = -scatter_edges(u * f[..., None], heads, tails, g.n)
        return {"u": forces, "z": z, "zt": zt, "zdot": zdot, "f_r": f_r, "f": f, "units": u}

    @cached_property
    def _fused(self) -> bool:
        """Whether :meth:`evaluate` may take the fused kernel (large graph, numba, a ``force_law``)."""
        return (type(self.coupling).force_law is not None and len(self.coupling.law_parameters) <= FUSED_PARAMETERS
                and fused_available(self.graph.m))

    @cached_property
    def fused_edges(self) -> dict:
        """What the fused kernels read per edge (``formatrix._backend.fused_formation_forces``,
        ``fused_rhs``): the edge lists (int32) sorted by tail, the agents' edges
        (``formatrix._backend.agent_order``), z*, b and the coupling's ``law_parameters``, each
        a float when every edge has the same value (read once) or an (m,) array; the kernels keep
        their scratch arrays here."""
        g = self.graph
        m = g.m
        order, incidence = agent_order(g.heads, g.tails, g.n)       # the kernels' own edge order
        sorted_ = {}        # one array per array of the model (z* is a parameter of the force law too)

        def per_edge(x):
            if id(x) not in sorted_:
                u = uniform_or_array(x, m)
                sorted_[id(x)] = (x, u if isinstance(u, float) else u[order])
            return sorted_[id(x)][1]

        return {"heads": g.heads[order].astype(np.int32), "tails": g.tails[order].astype(np.int32),
                "incidence": incidence, "z_star": per_edge(self.coupling.z_star), "damping": per_edge(self.damping),
                "params": tuple(per_edge(q) for q in self.coupling.law_parameters)}


#: Leader control in space refuses a target within this angle [deg] of a singular case of
#: A(r): the leader edge within 1 deg of vertical, or the third agent within 1 deg of the line
#: of the leader edge (seen from the leader) (``docs/leader3d.md``).
SINGULAR_MARGIN_DEG = 1.0


def _spatial_target_check(graph: Graph, L: int, j: int, k: int, target) -> None:
    """Raise RigidityError if the spatial leader coordinates are singular (or nearly) at the target."""
    e = target[L] - target[j]
    w = target[k] - target[L]
    elevation = math.degrees(math.atan2(abs(e[2]), math.hypot(e[0], e[1])))
    if elevation > 90.0 - SINGULAR_MARGIN_DEG:
        raise RigidityError(
            f"the leader edge ({graph.label(L)}, {graph.label(j)}) is {elevation:.3g} deg from horizontal at the "
            f"target, within {SINGULAR_MARGIN_DEG:g} deg of vertical: its azimuth is undefined there (a gimbal-like "
            "singularity of A(r)); choose a target elevation between -89 and 89 deg or another leader edge")
    nw, ne = float(np.linalg.norm(w)), float(np.linalg.norm(e))
    if nw == 0.0:
        raise RigidityError(f"the third agent {graph.label(k)} coincides with the leader {graph.label(L)} at the target")
    off = math.degrees(math.asin(min(1.0, float(np.linalg.norm(np.cross(w, e))) / (nw * ne))))
    if off < SINGULAR_MARGIN_DEG:
        raise RigidityError(
            f"the third agent {graph.label(k)} is {off:.3g} deg off the line of the leader edge ({graph.label(L)}, "
            f"{graph.label(j)}) at the target, less than {SINGULAR_MARGIN_DEG:g} deg: the rotation about the leader "
            "edge is (nearly) undefined; choose a third agent off that line")


def _target_check(graph: Graph, leader: int, neighbour: int, target, third: int | None = None) -> None:
    """Raise RigidityError if F(r*) or T(r*) = [F(r*); A(r*)] is rank deficient at the target."""
    rep = rigidity_report(target, graph.edges)
    if rep.rank is not None and rep.rank < graph.m:
        raise RigidityError(
            f"F(r*) is rank deficient at the target: rank {rep.rank} < m = {graph.m} "
            f"(expected {rep.expected_rank} for an infinitesimally rigid configuration); "
            "the target shape is degenerate for this graph (collinear or otherwise special points)"
        )
    d = target.shape[1]
    if third is not None:
        _spatial_target_check(graph, leader, neighbour, third, target)
    T = transformation_matrix(target, graph.edges, leader, neighbour, third)
    rank = int(np.linalg.matrix_rank(T))
    if rank < T.shape[0]:
        raise RigidityError(
            f"T(r*) = [F(r*); A(r*)] is singular at the target (rank {rank} < {d}n = {d * graph.n}) although "
            f"rank F(r*) = {rep.rank}: the leader edge ({graph.label(leader)}, {graph.label(neighbour)}) "
            "adds no independent direction at this target"
        )


@pytree(data=("KPa", "KIa", "reference"), static=("graph", "leader", "neighbour", "target", "require_rigidity", "third"))
@dataclass(frozen=True, eq=False, kw_only=True)
class LeaderControl:
    """Leader-agent control (Section VII): place the formation by its leader and one leader edge.

    In the plane ``a = (x_L, y_L, alpha)`` with alpha the direction of ``r_L - r_j`` (j the
    neighbour); in space (``third`` k given) ``a = (x_L, y_L, z_L, psi, theta, gamma)``: the
    azimuth and elevation of ``r_L - r_j`` and the twist about it fixed by agent k
    (:func:`~formatrix.geometry.leader_attitude`, ``docs/leader3d.md``). ``at = a* - a``
    (angles wrapped to (-pi, pi]) and ``nu = A(r)^T (K_Pa d(at)/dt + K_Ia at)``,
    ``d(at)/dt = a*' - A(r) rdot``.

    Parameters
    ----------
    graph : Graph
        Must be minimally rigid (Proposition 3 needs T(r) square and full rank).
    leader, neighbour : int
        The leader agent and its neighbour on the leader edge (an edge of the graph).
    KPa, KIa : scalar, (p,) or (p, p), symmetric positive definite [N/m, N/m / N/rad ...]
        p = 3 in the plane, 6 in space.
    reference : Reference of size 3 (plane) or 6 (space)
        ``a*(t)`` with exact derivatives.
    target : (n, d) array, optional [m]
        The desired shape r*; if given, T(r*) must be nonsingular (in space: at the shape
        placed at the attitude ``a*(0)``, which must keep 1 deg from the singular cases).
    third : int, optional
        The third agent k (space only, required there; any agent but L and j).
    require_rigidity : bool
        True (default): the graph must be minimally rigid, the leader edge one of its edges and
        T(r*) nonsingular (Proposition 3's hypotheses). False: the law is built without them,
        for a run that goes on after a topology change broke them (``on_loss = "continue"``).
    """

    graph: Graph
    leader: int
    neighbour: int
    KPa: np.ndarray
    KIa: np.ndarray
    reference: Reference
    target: np.ndarray | None = None
    require_rigidity: bool = True
    third: int | None = None

    def __post_init__(self):
        _require(self.graph, Graph, "graph")
        _require(self.reference, Reference, "reference")
        g = self.graph
        for name in ("leader", "neighbour") + (("third",) if self.third is not None else ()):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise GraphError(f"`{name}` must be an agent index, got {v!r}")
            if not 0 <= v < g.n:
                raise GraphError(f"`{name}` = {v} is out of range; agents are 0..{g.n - 1}")
        L, j = int(self.leader), int(self.neighbour)
        pair = {(L, j), (j, L)}
        if not self.require_rigidity:
            pass
        elif not any(tuple(e) in pair for e in g.edges.tolist()):
            inc = [tuple(e) for e in g.edges.tolist() if L in e]
            raise GraphError(
                f"the leader edge ({g.label(L)}, {g.label(j)}) is not an edge of the graph; "
                f"edges incident to the leader {g.label(L)}: {[(g.label(a), g.label(b)) for a, b in inc]}"
            )
        d, p = self.dimension, self.size
        if d == 3 and int(self.third) in (L, j):
            raise GraphError(f"the third agent {g.label(int(self.third))} must differ from the leader "
                             f"{g.label(L)} and its neighbour {g.label(j)}")
        if self.require_rigidity and not is_minimally_rigid(g, d=d):
            m_min = d * g.n - d * (d + 1) // 2
            raise RigidityError(
                f"leader control needs a minimally rigid graph (m = {d}n - {d * (d + 1) // 2} = {m_min} edges, "
                + ("Laman" if d == 2 else "generic rank in space") + f"), got n = {g.n}, m = {g.m}, which is "
                + ("rigid with redundant edges" if g.m > m_min and is_rigid(g, d=d) else "not rigid")
                + "; T(r) = [F; A] must be square and invertible (Proposition 3)"
            )
        object.__setattr__(self, "KPa", _validate.gain_matrix(self.KPa, "KPa", p))
        object.__setattr__(self, "KIa", _validate.gain_matrix(self.KIa, "KIa", p))
        if self.reference.size != p:
            what = "(x, y, alpha)" if d == 2 else "(x, y, z, azimuth, elevation, twist) in space"
            raise FormatrixValueError(f"the leader reference a*(t) must have {p} components {what}, got {self.reference.size}")
        if self.target is not None:
            tgt = _validate.positions(self.target, "target", n=g.n)
            if tgt.shape[1] != d:
                raise FormatrixValueError(f"`target` has {tgt.shape[1]} coordinates per agent; leader control "
                                          + ("without a `third` agent is planar (d = 2)" if d == 2 else "with a `third` agent is spatial (d = 3)"))
            object.__setattr__(self, "target", tgt)
            if self.require_rigidity:
                if d == 3:
                    # the vertical axis is special: check T at the shape turned to the attitude a*(0)
                    # (with the leader at the origin: a translation changes no rank, and a far
                    # reference point would only cost digits)
                    a0 = np.asarray(self.reference.evaluate(0.0)[0], dtype=float)
                    tgt = place_shape(tgt, L, j, np.concatenate([np.zeros(3), a0[3:]]), third=int(self.third))
                _target_check(g, L, j, tgt, None if d == 2 else int(self.third))

    @property
    def dimension(self) -> int:
        """2 (plane) or 3 (space: a `third` agent is given)."""
        return 2 if self.third is None else 3

    @property
    def size(self) -> int:
        """Number of leader coordinates: 3 in the plane, 6 in space."""
        return 3 if self.third is None else 6

    def state(self, positions, velocities):
        """``a`` (..., p) and ``adot = A(r) rdot`` (..., p), without forming A, and the leader
        edge vector ``r_L - r_j`` (..., d) with its squared length (...); p = 3 in the plane,
        6 in space.

        Parameters
        ----------
        positions : (..., n, d) array [m]
            Agent positions.
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        """
        if self.third is not None:
            a, adot, _ = self._state3(positions, velocities)
            dv = positions[..., self.leader, :] - positions[..., self.neighbour, :]
            return a, adot, dv, sum_last(dv * dv)
        L, j = self.leader, self.neighbour
        xp = namespace(positions)
        pL, vL = positions[..., L, :], velocities[..., L, :]
        dv = pL - positions[..., j, :]
        dx, dy = dv[..., 0], dv[..., 1]
        z2 = dx * dx + dy * dy
        if is_numpy(z2) and not z2.all():
            raise DegenerateConfigurationError(f"leader {L} and neighbour {j} coincide: the leader angle is undefined")
        dvel = vL - velocities[..., j, :]
        a = stack([pL[..., 0], pL[..., 1], xp.atan2(dy, dx)])
        adot = stack([vL[..., 0], vL[..., 1], (dx * dvel[..., 1] - dy * dvel[..., 0]) / z2])
        return a, adot, dv, z2

    def evaluate(self, t, positions, velocities) -> dict:
        """``nu`` (..., n, d) [N], the error ``at`` (..., p) and its rate ``atdot`` (..., p)
        (p = 3 in the plane, 6 in space).

        A batch: t (B,), positions and velocities (B, n, d) give nu (B, n, d), at (B, p).

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        positions : (..., n, d) array [m]
            Agent positions.
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        """
        if self.third is not None:
            return self._evaluate3(t, positions, velocities)
        a_ref, a_ref_dot, _ = self.reference.evaluate(t)
        a, adot, dv, z2 = self.state(positions, velocities)
        at = a_ref - a
        at = concat_last([at[..., :2], wrap_angle(at[..., 2:])])
        atdot = a_ref_dot - adot
        w = linear(atdot, self.KPa) + linear(at, self.KIa)
        w2 = w[..., 2] / z2
        # w_alpha d alpha / d r_L = w_alpha (-dy, dx) / z^2; at the neighbour r_j, minus that
        gx, gy = -dv[..., 1] * w2, dv[..., 0] * w2
        nu = agent_rows(self.graph.n, [(self.leader, stack([w[..., 0] + gx, w[..., 1] + gy])),
                                       (self.neighbour, stack([-gx, -gy]))])
        return {"nu": nu, "leader_error": at, "leader_error_rate": atdot}

    def _state3(self, positions, velocities):
        """``a``, ``adot = A(r) rdot`` (..., 6) in space, and the gradients of the angles."""
        xp = namespace(positions)
        L, j, k = self.leader, self.neighbour, self.third
        angles, g = _leader_geometry3(positions[..., L, :], positions[..., j, :], positions[..., k, :])
        vL, vj, vk = velocities[..., L, :], velocities[..., j, :], velocities[..., k, :]
        dvel = vL - vj
        rates = stack([sum_last(g["psi_L"] * dvel), sum_last(g["theta_L"] * dvel),
                       sum_last(g["gamma_L"] * vL + g["gamma_j"] * vj + g["gamma_k"] * vk)])
        return xp.concat([positions[..., L, :], angles], axis=-1), xp.concat([vL, rates], axis=-1), g

    def _evaluate3(self, t, positions, velocities) -> dict:
        """:meth:`evaluate` in space: ``nu = A^T w`` with ``w = K_Pa at' + K_Ia at`` (6 rows)."""
        L, j, k = self.leader, self.neighbour, self.third
        a_ref, a_ref_dot, _ = self.reference.evaluate(t)
        a, adot, g = self._state3(positions, velocities)
        at = a_ref - a
        at = concat_last([at[..., :3], wrap_angle(at[..., 3:])])
        atdot = a_ref_dot - adot
        w = linear(atdot, self.KPa) + linear(at, self.KIa)
        turn = w[..., 3:4] * g["psi_L"] + w[..., 4:5] * g["theta_L"]
        wg = w[..., 5:6]
        nu = agent_rows(self.graph.n, [(L, w[..., :3] + turn + wg * g["gamma_L"]), (j, wg * g["gamma_j"] - turn),
                                       (k, wg * g["gamma_k"])])
        return {"nu": nu, "leader_error": at, "leader_error_rate": atdot}

    def lyapunov_extra(self, at):
        """``at^T K_Ia at / 2`` [J], the term that V adds to W (eq. lyap_leader); per sample for a batch.

        Parameters
        ----------
        at : (..., p) array [m, ..., rad]
            The leader error.
        """
        v = 0.5 * np.einsum("...i,ij,...j->...", at, self.KIa, at)
        return float(v) if np.ndim(v) == 0 else v


def _require(value, cls, name):
    if not isinstance(value, cls):
        from .exceptions import FormatrixTypeError

        raise FormatrixTypeError(f"`{name}` must be a {cls.__name__}, got {type(value).__name__} {value!r}"[:160])


def lyapunov_matrix(H, P) -> np.ndarray:
    """Solve ``H^T Q + Q H = -P`` for Q with scipy's Bartels-Stewart solver.

    Parameters
    ----------
    H : (k, k) array
        A Hurwitz matrix.
    P : (k, k) array
        Symmetric positive definite right-hand side.

    >>> H = np.array([[0.0, 1.0], [-2.0, -3.0]])
    >>> Q = lyapunov_matrix(H, np.eye(2))
    >>> bool(np.allclose(H.T @ Q + Q @ H, -np.eye(2)))
    True
    """
    H = _validate.float_array(H, "H", ndim=2)
    if H.shape[0] != H.shape[1]:
        raise FormatrixValueError(f"`H` must be square, got shape {H.shape}")
    P = _validate.float_array(P, "P", shape=H.shape)
    eig = np.linalg.eigvals(H)
    if np.any(eig.real >= 0):
        raise FormatrixValueError(f"H must be Hurwitz for the Lyapunov equation to have a PD solution; max Re(eig) = {eig.real.max():.3g}")
    # scipy warns (and perturbs the equation) when it is numerically singular, and extreme entries
    # overflow: both are an error here, not a warning and an inaccurate or infinite Q
    with warnings.catch_warnings(), np.errstate(over="raise", invalid="raise", divide="raise"):
        warnings.simplefilter("error", RuntimeWarning)
        try:
            Q = sla.solve_continuous_lyapunov(H.T, -np.asarray(P, dtype=float))
            Q = 0.5 * (Q + Q.T)
        except (RuntimeWarning, FloatingPointError) as exc:
            raise FormatrixValueError(f"the Lyapunov equation H^T Q + Q H = -P has no accurate solution: {exc}") from None
    if not np.all(np.isfinite(Q)):
        raise FormatrixValueError("the Lyapunov equation H^T Q + Q H = -P has no finite solution")
    return Q


def sliding_term(lam, rho: float, eps: float) -> np.ndarray:
    """``omega = rho lambda / max(|lambda|, eps)`` (eq. omega with a boundary layer eps >= 0).

    eps = 0 is the paper's discontinuous law (omega = 0 at lambda = 0). The norm is over
    all entries of ``lam``.

    Parameters
    ----------
    lam : array
        The sliding variable lambda (any shape; one norm over all entries).
    rho : float [N], >= 0
        Sliding gain.
    eps : float, >= 0
        Boundary layer (0: the discontinuous law).

    >>> sliding_term(np.array([3.0, 4.0]), 10.0, 0.0)
    array([6., 8.])
    >>> sliding_term(np.array([0.03, 0.04]), 10.0, 0.1)
    array([3., 4.])
    """
    if rho < 0 or eps < 0:
        raise FormatrixValueError(f"`rho` and `eps` must be >= 0, got rho = {rho}, eps = {eps}")
    lam = np.asarray(lam, dtype=float)
    return _sliding(lam.ravel(), rho, eps).reshape(lam.shape)


#: Up to this many coordinates the numpy sliding term's norm is a BLAS dot (``vecdot``).
SLIDING_BLAS = 4096


def _sliding(lam, rho, eps):
    """The sliding term per sample, lam (..., k): the norm is over the last axis."""
    xp = namespace(lam)
    # numpy: vecdot is the old single-state dot, bit for bit; JAX: additions that fuse. A large
    # team's (k > SLIDING_BLAS) by einsum's own loop: vecdot calls a BLAS dot, whose threads then
    # spin on the cores that the fused kernel's threads want next (a 4x slower rhs at n = 8,000)
    if is_numpy(lam):
        sq = xp.vecdot(lam, lam, axis=-1) if lam.shape[-1] <= SLIDING_BLAS else np.einsum("...i,...i->...", lam, lam)
        if lam.ndim == 1 and np.ndim(rho) == 0 and np.ndim(eps) == 0:
            # one state: the gain on plain values (the same IEEE operations, a tenth of the calls' cost)
            return _sliding_gain(ScalarNamespace, float(sq), float(rho), float(eps)) * lam
    else:
        sq = sum_last(lam * lam)
    return _sliding_gain(xp, sq, rho, eps)[..., None] * lam


def _sliding_gain(xp, sq, rho, eps):
    """``rho / max(|lambda|, eps)`` (0 where that is 0/0) from ``sq = |lambda|^2`` per sample: the
    factor of the sliding term ``omega = gain lambda`` (:func:`sliding_gain_law` on the namespace's
    functions)."""
    return sliding_gain_law(xp.where, xp.maximum, xp.sqrt, sq, rho, eps)


def sliding_gain_law(where, maximum, sqrt, sq, rho, eps):
    """The sliding term's factor ``rho / max(|lambda|, eps)`` (0 where that is 0/0) from
    ``sq = |lambda|^2``, written once on the namespace functions it needs (arrays through
    :func:`_sliding_gain`; numba compiles it into the fused right-hand side of large teams, which
    sums sq itself).

    Parameters
    ----------
    where, maximum, sqrt : callables
        The namespace's ``where``, ``maximum`` and ``sqrt`` (numpy's, JAX's or
        :class:`formatrix._backend.ScalarNamespace`'s plain-value ones).
    sq : array or float [m^2/s^2]
        ``|lambda|^2``, the squared norm of the sliding variable over every coordinate.
    rho : float [N]
        The sliding gain.
    eps : float [m/s]
        The floor of ``|lambda|`` (the boundary layer; 0 gives the pure sliding term).

    >>> from formatrix._backend import ScalarNamespace as xp
    >>> sliding_gain_law(xp.where, xp.maximum, xp.sqrt, 4.0, 3.0, 0.5)
    1.5
    """
    # |lambda| through a safe sqrt: the same values, and a finite derivative at lambda = 0
    # (the linearisation differentiates the law there; d sqrt(s) at s = 0 would give 0 * inf)
    den = maximum(where(sq > 0.0, sqrt(where(sq > 0.0, sq, 1.0)), 0.0), eps)
    safe = where(den == 0.0, 1.0, den)
    return where(den == 0.0, 0.0, rho / safe)


def _as_diag_or_matrix(value, name, size):
    """Gains as a diagonal vector when diagonal (the common case, O(n)) else a dense matrix."""
    arr = _validate.float_array(value, name)
    if arr.ndim == 0:
        if arr <= 0:
            raise FormatrixValueError(f"`{name}` must be positive definite, got {float(arr)}")
        return np.full(size, float(arr))
    if arr.ndim == 1:
        if arr.shape != (size,):
            raise FormatrixValueError(f"`{name}` as a diagonal must have shape ({size},), got {arr.shape}")
        if np.any(arr <= 0):
            raise FormatrixValueError(f"`{name}` must be positive definite, got diagonal entry {arr.min()}")
        return arr
    M = _validate.gain_matrix(arr, name, size)
    if np.count_nonzero(M - np.diag(np.diag(M))) == 0:
        return np.diag(M).copy()
    return M


def _apply(gain, x):
    return gain * x if gain.ndim == 1 else linear(x, gain)


@pytree(data=("shape", "masses", "frame_position", "KPs", "KDs", "rho", "eps", "frame_angle", "P", "frame_rotation",
              "_S", "_Q_data", "_m2", "_cp", "_cd"), static=("_Q_kind",))
@dataclass(frozen=True, eq=False, kw_only=True)
class PositionControl:
    """Position control against a Virtual Reference Structure (Section VIII).

    ``r*_i(t) = r_S(t) + R(phi_S(t)) R_0 r_i^S``, ``rt = r* - r`` and
    ``nu = M r*'' + K_Ds rt' + K_Ps rt + omega``, with the sliding term
    ``omega = rho lambda / max(|lambda|, eps)``, ``lambda = 2 D^T Q xi``, ``xi = (rt, rt')``,
    where Q solves ``H^T Q + Q H = -P`` for ``H = [[0, I], [-M^-1 K_Ps, -M^-1 K_Ds]]``.
    In the plane (d = 2) R is the rotation by phi_S; in space (d = 3) it turns about the
    vertical z axis (the yaw of the frame) after a constant attitude ``R_0``
    (``frame_rotation``; from roll / pitch / yaw or a unit quaternion with
    :func:`scipy.spatial.transform.Rotation`, see ``docs/leader3d.md``).

    Parameters
    ----------
    shape : (n, d) [m]
        VRS points ``r_i^S`` in the structure frame (d = 2 or 3).
    masses : (n,) [kg]
        Translational masses (M in the feed-forward and in H).
    frame_position : Reference of size d
        ``r_S(t)`` [m].
    frame_angle : Reference of size 1, optional
        ``phi_S(t)`` [rad] (default constant 0): the frame's angle in the plane, its yaw in space.
    frame_rotation : (3, 3) array, optional
        A constant rotation ``R_0`` of the VRS (space only; default the identity).
    KPs, KDs : scalar, (dn,) diagonal or (dn, dn) SPD [N/m], [N s/m]
    rho : float [N], >= 0
        Sliding gain (0 disables omega; the paper's stability condition is rho > |F^T f|).
    eps : float [N s/m ...], >= 0
        Boundary layer of the sliding term (0: the paper's discontinuous law).
    P : scalar or (2dn, 2dn) SPD, optional
        Right-hand side of the Lyapunov equation (default I).

    When the gains and P are diagonal per coordinate (the usual case), Q decouples into
    2x2 blocks, one per coordinate; each distinct block is solved with scipy and the
    cost stays O(n). Otherwise the dense 2dn x 2dn equation is solved.
    """

    shape: np.ndarray
    masses: np.ndarray
    frame_position: Reference
    KPs: np.ndarray
    KDs: np.ndarray
    rho: float = 0.0
    eps: float = 0.0
    frame_angle: Reference | None = None
    P: np.ndarray | float | None = None
    frame_rotation: np.ndarray | None = None
    _S: np.ndarray = field(init=False, repr=False)
    _Q_kind: str = field(init=False, repr=False)
    _Q_data: np.ndarray = field(init=False, repr=False)
    _m2: np.ndarray = field(init=False, repr=False)
    _cp: np.ndarray = field(init=False, repr=False)
    _cd: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        _require(self.frame_position, Reference, "frame_position")
        if self.frame_angle is not None:
            _require(self.frame_angle, Reference, "frame_angle")
        shape = _validate.positions(self.shape, "shape")
        if shape.shape[1] not in (2, 3):
            raise FormatrixValueError(f"the VRS `shape` must be (n, 2) in the plane or (n, 3) in space, got {shape.shape}")
        n, d = shape.shape
        object.__setattr__(self, "shape", shape)
        if self.frame_rotation is None:
            object.__setattr__(self, "_S", shape)
        else:
            if d != 3:
                raise FormatrixValueError("`frame_rotation` (a constant attitude of the VRS) applies in space (d = 3); "
                                          "in the plane use `frame_angle`")
            R0 = _validate.float_array(self.frame_rotation, "frame_rotation", shape=(3, 3))
            if not np.allclose(R0 @ R0.T, np.eye(3), atol=1e-9) or np.linalg.det(R0) < 0:
                raise FormatrixValueError("`frame_rotation` must be a rotation matrix (orthonormal, det +1), got "
                                          f"det {np.linalg.det(R0):.6g} and |R R^T - I| = {np.abs(R0 @ R0.T - np.eye(3)).max():.3g}")
            object.__setattr__(self, "frame_rotation", R0)
            object.__setattr__(self, "_S", shape @ R0.T)
        object.__setattr__(self, "masses", _validate.per_item(self.masses, "masses", n, positive=True, unit="kg"))
        object.__setattr__(self, "KPs", _as_diag_or_matrix(self.KPs, "KPs", d * n))
        object.__setattr__(self, "KDs", _as_diag_or_matrix(self.KDs, "KDs", d * n))
        object.__setattr__(self, "rho", _validate.scalar(self.rho, "rho", nonnegative=True, unit="N"))
        object.__setattr__(self, "eps", _validate.scalar(self.eps, "eps", nonnegative=True))
        if self.frame_position.size != d:
            raise FormatrixValueError(f"`frame_position` r_S(t) must have {d} components (one per coordinate of the "
                                      f"VRS), got {self.frame_position.size}")
        if self.frame_angle is not None and self.frame_angle.size != 1:
            raise FormatrixValueError(f"`frame_angle` phi_S(t) must have 1 component, got {self.frame_angle.size}")
        kind, data = self._solve_Q()
        object.__setattr__(self, "_Q_kind", kind)
        object.__setattr__(self, "_Q_data", data)
        # lambda = 2 D^T Q xi = 2 M^-1 (Q21 rt + Q22 rt') as lambda = c_p rt + c_d rt' per
        # coordinate (diagonal Q) or two dense (2n, 2n) products
        minv = self._minv()
        object.__setattr__(self, "_m2", np.repeat(self.masses, d))
        if kind == "diag":
            object.__setattr__(self, "_cp", 2.0 * minv * data[:, 1, 0])
            object.__setattr__(self, "_cd", 2.0 * minv * data[:, 1, 1])
        else:
            k = d * n
            object.__setattr__(self, "_cp", 2.0 * minv[:, None] * data[k:, :k])
            object.__setattr__(self, "_cd", 2.0 * minv[:, None] * data[k:, k:])

    @property
    def n(self) -> int:
        """Number of agents (VRS points)."""
        return int(self.shape.shape[0])

    @property
    def d(self) -> int:
        """Dimension of the VRS (2 or 3)."""
        return int(self.shape.shape[1])

    def _minv(self):
        return 1.0 / np.repeat(self.masses, self.d)

    def H_matrix(self) -> np.ndarray:
        """The dense ``(2dn, 2dn)`` matrix H of Proposition 6 (analysis / tests)."""
        k = self.d * self.n
        Minv = np.diag(self._minv())
        KP = np.diag(self.KPs) if self.KPs.ndim == 1 else self.KPs
        KD = np.diag(self.KDs) if self.KDs.ndim == 1 else self.KDs
        return np.block([[np.zeros((k, k)), np.eye(k)], [-Minv @ KP, -Minv @ KD]])

    def _P_dense(self):
        k = 2 * self.d * self.n
        if self.P is None:
            return np.eye(k)
        P = _validate.float_array(self.P, "P")
        if P.ndim == 0:
            if P <= 0:
                raise FormatrixValueError(f"`P` must be positive definite, got {float(P)}")
            return float(P) * np.eye(k)
        return _validate.gain_matrix(P, "P", k)

    def _solve_Q(self):
        try:
            with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
                return self._solve_Q_unchecked()
        except (FormatrixValueError, FloatingPointError) as exc:
            raise FormatrixValueError(f"{exc}; H = [[0, I], [-M^-1 K_Ps, -M^-1 K_Ds]] and P come from `KPs`, `KDs`, "
                                      "`masses` and `P`, which are out of range") from None

    def _solve_Q_unchecked(self):
        k = self.d * self.n
        P_scalar = None
        if self.P is None:
            P_scalar = 1.0
        elif np.ndim(self.P) == 0:
            P_scalar = _validate.scalar(self.P, "P", positive=True)
        if self.KPs.ndim == 1 and self.KDs.ndim == 1 and P_scalar is not None:
            minv = self._minv()
            a, b = self.KPs * minv, self.KDs * minv
            # the distinct (a, b) pairs in lexicographic order: one complex sort (numpy orders
            # complex numbers by real, then imaginary part) rather than a unique over rows
            if np.all(a == a[0]) and np.all(b == b[0]):         # one gain and one mass: one block
                pairs, inverse = np.array([[a[0], b[0]]]), np.zeros(a.shape[0], dtype=np.intp)
            else:
                keys = np.empty(a.shape, dtype=complex)
                keys.real, keys.imag = a, b
                uniq, inverse = np.unique(keys, return_inverse=True)
                pairs = np.column_stack([uniq.real, uniq.imag])
            blocks = np.array([lyapunov_matrix(np.array([[0.0, 1.0], [-pa, -pb]]), P_scalar * np.eye(2)) for pa, pb in pairs])
            blk = blocks[inverse.ravel()]
            # lambda = 2 M^-1 (Q21 rt + Q22 rt'); per coordinate Q21 = blk[:,1,0], Q22 = blk[:,1,1]
            return ("diag", blk)
        if k > 2000:
            raise FormatrixValueError(
                f"a dense Lyapunov solve for dn = {k} is too large; use diagonal KPs, KDs and a scalar P"
            )
        Q = lyapunov_matrix(self.H_matrix(), self._P_dense())
        return ("dense", Q)

    @property
    def _Q(self) -> tuple:
        """``(kind, data)``: ``("diag", blocks (dn, 2, 2))`` or ``("dense", Q (2dn, 2dn))``."""
        return self._Q_kind, self._Q_data

    def Q_matrix(self) -> np.ndarray:
        """The dense Lyapunov solution Q, (2dn, 2dn)."""
        kind, data = self._Q
        if kind == "dense":
            return data
        k = self.d * self.n
        Q = np.zeros((2 * k, 2 * k))
        idx = np.arange(k)
        Q[idx, idx] = data[:, 0, 0]
        Q[idx, k + idx] = data[:, 0, 1]
        Q[k + idx, idx] = data[:, 1, 0]
        Q[k + idx, k + idx] = data[:, 1, 1]
        return Q

    def target(self, t):
        """``r*(t)``, ``r*'(t)``, ``r*''(t)``, each (..., n, d) [m, m/s, m/s^2] for t (...).

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        """
        p, v, acc = self.frame_position.evaluate(t)
        xp = namespace(p, v, acc)    # a constant r_S is numpy, its zero rates JAX's under a JAX time
        S = self._S
        p, v, acc = p[..., None, :], v[..., None, :], acc[..., None, :]
        if self.frame_angle is None:
            full = tuple(p.shape[:-2]) + tuple(S.shape)
            return p + S, xp.broadcast_to(v, full), xp.broadcast_to(acc, full)
        ph, w, al = (x[..., 0:1] for x in self.frame_angle.evaluate(t))   # each (..., 1)
        if type(ph) is np.ndarray and ph.shape == (1,) and type(w) is np.ndarray and type(al) is np.ndarray:
            # one time: plain values (math's sine and cosine are numpy's, bit for bit: references.py)
            ph, w, al = ph.item(), w.item(), al.item()
            c, s = math.cos(ph), math.sin(ph)
        else:
            c, s = xp.cos(ph), xp.sin(ph)
        d = S.shape[1]
        z = (S[:, 2], p[..., 2], v[..., 2], acc[..., 2]) if d == 3 else (0.0,) * 4
        out = self.target_law(S[:, 0], S[:, 1], z[0], p[..., 0], p[..., 1], z[1], v[..., 0], v[..., 1], z[2],
                              acc[..., 0], acc[..., 1], z[3], c, s, w, al)
        # stack broadcasts the components to their common shape (numpy: filled, no broadcast copies)
        return stack(out[0:d]), stack(out[3:3 + d]), stack(out[6:6 + d])

    #: the sliding term's factor from ``sum lambda^2`` on plain values (the fused right-hand side)
    sliding_gain_law = staticmethod(sliding_gain_law)

    @staticmethod
    def target_law(sx, sy, sz, px, py, pz, vx, vy, vz, ax, ay, az, c, s, w, al):
        """``r*``, ``r*'``, ``r*''`` of a VRS point, component by component ``(x, y, z)`` (9 values)
        [m, m/s, m/s^2], from plain values (arrays of any namespace, or floats in the fused kernel
        of large teams): ``r* = r_S + R r^S``, ``r*' = r_S' + w J R r^S``,
        ``r*'' = r_S'' + al J R r^S - w^2 R r^S``, R the turn by phi about the vertical axis
        (in the plane: the rotation; the z components are then unused).

        Parameters
        ----------
        sx, sy, sz : arrays or floats [m]
            The VRS point ``r^S`` (after the constant attitude ``R_0``).
        px, py, pz, vx, vy, vz, ax, ay, az : arrays or floats [m, m/s, m/s^2]
            ``r_S``, ``r_S'`` and ``r_S''``.
        c, s : arrays or floats
            ``cos(phi_S)``, ``sin(phi_S)``.
        w, al : arrays or floats [rad/s], [rad/s^2]
            ``phi_S'`` and ``phi_S''``.
        """
        x, y = sx * c - sy * s, sx * s + sy * c                  # R(phi) r^S; J R r^S = (-y, x, 0)
        return (px + x, py + y, pz + sz, vx + w * -y, vy + w * x, vz + w * 0.0,
                ax + al * -y - w**2 * x, ay + al * x - w**2 * y, az + al * 0.0 - w**2 * 0.0)

    @staticmethod
    def sliding_variable(rt, rtd, cp, cd):
        """``lambda = 2 D^T Q xi`` per coordinate for a diagonal Q: ``c_p rt + c_d rt'`` [N s/m ...],
        from plain values (arrays, or floats in the fused kernel).

        Parameters
        ----------
        rt, rtd : arrays or floats [m], [m/s]
            Position error and its rate.
        cp, cd : arrays or floats
            ``2 M^-1 Q21`` and ``2 M^-1 Q22`` per coordinate.
        """
        return cp * rt + cd * rtd

    @staticmethod
    def command(m2, acc, kd_rtd, kp_rt, omega):
        """``nu = M r*'' + K_Ds rt' + K_Ps rt + omega`` [N] (eq. v_positioncontrol) from plain
        values: the masses, the reference acceleration, the two gain terms and the sliding term.

        Parameters
        ----------
        m2 : arrays or floats [kg]
            The mass of each coordinate.
        acc : arrays or floats [m/s^2]
            ``r*''``.
        kd_rtd, kp_rt : arrays or floats [N]
            ``K_Ds rt'`` and ``K_Ps rt``.
        omega : arrays or floats [N]
            The sliding term.
        """
        return m2 * acc + kd_rtd + kp_rt + omega

    @property
    def _coefficients(self):
        """Per coordinate (dn,): the masses, and lambda = c_p rt + c_d rt' (diagonal Q)."""
        if self._Q_kind == "diag":
            return self._m2, self._cp, self._cd
        return self._m2, None, None

    def evaluate(self, t, positions, velocities) -> dict:
        """``nu`` (..., n, d) [N] and the errors ``rt``, ``rtdot``, the sliding term ``omega``, ``lambda``.

        A batch: t (B,), positions and velocities (B, n, d) give every output with a leading B.

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        positions : (..., n, d) array [m]
            Agent positions.
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        """
        rs, vs, acc = self.target(t)
        lead = tuple(positions.shape[:-2])
        k = self.d * self.n
        rt = reshape(rs - positions, lead + (k,))
        rtd = reshape(vs - velocities, lead + (k,))
        if self._Q_kind == "diag":
            lam = self.sliding_variable(rt, rtd, self._cp, self._cd)
        else:
            lam = linear(rt, self._cp) + linear(rtd, self._cd)
        omega = _sliding(lam, self.rho, self.eps)
        nu = self.command(self._m2, reshape(acc, lead + (k,)), _apply(self.KDs, rtd), _apply(self.KPs, rt), omega)
        shp = lead + (self.n, self.d)
        return {"nu": reshape(nu, shp), "position_error": reshape(rt, shp),
                "position_error_rate": reshape(rtd, shp), "omega": reshape(omega, shp),
                "lambda": reshape(lam, shp), "target": rs}

    @cached_property
    def fused_terms(self) -> dict | None:
        """What the fused right-hand side of large teams reads per agent (``formatrix._backend.fused_rhs``):
        the VRS points and, per coordinate, the masses, the gains and the coefficients of lambda (each
        a float when uniform); None unless the gains and Q are diagonal (the dense case stays unfused)."""
        if self._Q_kind != "diag" or self.KPs.ndim != 1 or self.KDs.ndim != 1 or np.ndim(self.rho) or np.ndim(self.eps):
            return None
        k = self.d * self.n
        return {"S": np.ascontiguousarray(self._S), "rho": float(self.rho), "eps": float(self.eps), **{name: uniform_or_array(value, k) for name, value in
                (("m2", self._m2), ("KP", self.KPs), ("KD", self.KDs), ("cp", self._cp), ("cd", self._cd))}}

    def frame_values(self, t: float) -> np.ndarray:
        """``(r_S, r_S', r_S'', cos phi_S, sin phi_S, phi_S', phi_S'')`` at one time t [s] as 13
        floats (3 per vector, z = 0 in the plane): the arguments of :meth:`target_law` that all
        agents share (the fused right-hand side).

        Parameters
        ----------
        t : float [s]
            Time.
        """
        out, d = np.zeros(13), self.d
        # r_S, r_S', r_S'' of one time: (d,) each (the Python around the fused kernels is slow
        # after them, with the caches full of their data: a few statements here)
        out[0:d], out[3:3 + d], out[6:6 + d] = self.frame_position.evaluate(t)
        if self.frame_angle is None:
            out[9] = 1.0
        else:
            ph, w, al = (float(np.asarray(x, dtype=float).reshape(-1)[0]) for x in self.frame_angle.evaluate(t))
            out[9:] = np.cos(ph), np.sin(ph), w, al
        return out

    def lyapunov(self, rt, rtd, spring_energy):
        """``V_p = rt'^T M rt' / 2 + rt^T K_Ps rt / 2 + H_c(zt)`` [J] (eq. Lyapunov_function_2).

        A batch (rt, rtd (B, n, d), spring_energy (B,)) gives (B,).

        Parameters
        ----------
        rt, rtd : (..., n, d) arrays [m], [m/s]
            Position error and its rate.
        spring_energy : float or (...) array [J]
            H_c(zt).
        """
        rt, rtd = np.asarray(rt, dtype=float), np.asarray(rtd, dtype=float)
        lead = rt.shape[:-2] if rt.ndim > 2 else ()
        rt, rtd = rt.reshape(lead + (-1,)), rtd.reshape(lead + (-1,))
        m2 = self._m2
        v = 0.5 * np.sum(rtd * (m2 * rtd), axis=-1) + 0.5 * np.sum(rt * _apply(self.KPs, rt), axis=-1) + spring_energy
        return float(v) if np.ndim(v) == 0 else v


@pytree(data=("inertia", "KP", "KD", "reference"), static=("wrap",))
@dataclass(frozen=True, eq=False, kw_only=True)
class OrientationControl:
    """Orientation PD per robot: ``u_phi = I (phi*'' + K_Dphi phit' + K_Pphi phit)``, ``phit = phi* - phi``.

    Closed with the inverse dynamics it gives ``phit'' + K_D phit' + K_P phit = 0``.

    Parameters
    ----------
    inertia : (n,) [kg m^2]
        ``I = I_b + 3 J_r L^2 / (2 R^2)``.
    KP, KD : float or (n,) [1/s^2], [1/s], > 0
    reference : Reference of size n, optional
        ``phi*(t)`` per robot (default constant 0).
    wrap : bool
        Wrap phit to (-pi, pi] so each robot turns the short way (default True).
    """

    inertia: np.ndarray
    KP: np.ndarray
    KD: np.ndarray
    reference: Reference | None = None
    wrap: bool = True

    def __post_init__(self):
        n = np.size(self.inertia)
        object.__setattr__(self, "inertia", _validate.per_item(self.inertia, "inertia", n, positive=True, unit="kg m^2"))
        object.__setattr__(self, "KP", _validate.per_item(self.KP, "K_Pphi", n, positive=True, unit="1/s^2"))
        object.__setattr__(self, "KD", _validate.per_item(self.KD, "K_Dphi", n, positive=True, unit="1/s"))
        if self.reference is not None and self.reference.size != n:
            raise FormatrixValueError(f"the orientation reference must have {n} components (one per robot), got {self.reference.size}")

    def evaluate(self, t, angles, angular_velocities) -> dict:
        """``u_phi`` (..., n) [N m] and the error ``phit`` (..., n) [rad].

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        angles : (..., n) array [rad]
            Headings.
        angular_velocities : (..., n) array [rad/s]
            Turn rates.
        """
        if self.reference is None:
            ref, dref, ddref = 0.0, 0.0, 0.0
        else:
            ref, dref, ddref = self.reference.evaluate(t)
        err = ref - angles
        if self.wrap:
            err = wrap_angle(err)
        derr = dref - angular_velocities
        return {"u_phi": self.inertia * (ddref + self.KD * derr + self.KP * err), "angle_error": err,
                "angle_error_rate": derr}
