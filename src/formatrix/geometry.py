"""Geometry of a formation: edge vectors, distances, the Formation Matrix F(r), A(r), T(r).

Shapes (one convention, see ``docs/notation.md``): positions ``(n, d)``, edge vectors
``(m, d)``, distances ``(m,)``. The paper's stacked vector ``r`` (length ``d n``) is
``positions.reshape(-1)``: agent ``i`` occupies entries ``d i .. d i + d - 1``.

Two ways to use F:

* :func:`formation_matrix` builds the dense ``(m, d n)`` matrix ``beta^T (D^T kron I_d)``
  (small teams, tests, the literal baseline);
* :func:`formation_product` / :func:`formation_transpose_product` compute ``F v`` and
  ``F^T f`` in O(m) time and memory, never forming F; :func:`formation_operator` wraps
  them as a :class:`scipy.sparse.linalg.LinearOperator` and :func:`formation_sparse`
  gives a CSR matrix with ``2 d m`` entries.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import LinearOperator

from . import _backend, _validate
from .exceptions import DegenerateConfigurationError, FormatrixValueError, GraphError
from .graph import as_edges, incidence_matrix

__all__ = [
    "edge_vectors",
    "distances",
    "unit_vectors",
    "beta_matrix",
    "formation_matrix",
    "formation_product",
    "formation_transpose_product",
    "formation_operator",
    "formation_sparse",
    "leader_angle",
    "leader_attitude",
    "leader_frame",
    "leader_matrix",
    "place_shape",
    "transformation_matrix",
    "wrap_angle",
]


def _prepare(positions, edges):
    r = _validate.positions(positions)
    e = as_edges(edges, r.shape[0])
    return r, e


def edge_vectors(positions, edges) -> np.ndarray:
    """Edge vectors ``dr_k = r_j - r_i`` for edges ``(i, j)``, shape (m, d) [m].

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> edge_vectors([[0, 0], [3, 4]], [(0, 1)])
    array([[3., 4.]])
    """
    r, e = _prepare(positions, edges)
    return r[e[:, 1]] - r[e[:, 0]]


def distances(positions, edges) -> np.ndarray:
    """Edge lengths ``z_k = |r_j - r_i|`` (paper eq. distance), shape (m,) [m].

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> distances([[0, 0], [3, 4], [0, 4]], [(0, 1), (1, 2)])
    array([5., 3.])
    """
    return np.linalg.norm(edge_vectors(positions, edges), axis=1)


def _units(dr, edges: np.ndarray, names=None):
    """Lengths (..., m) and unit vectors (..., m, d) of edge vectors dr (..., m, d).

    Any array namespace (numpy, jax.numpy); coincident coupled agents raise
    :class:`DegenerateConfigurationError` where the values can be inspected (numpy), and give
    non-finite unit vectors under tracing (the engines stop on non-finite states).
    """
    xp = _backend.namespace(dr)
    z = xp.sqrt(_backend.sum_last(dr * dr))
    if _backend.is_numpy(z) and not z.all():
        k = int(np.flatnonzero(z == 0)[0]) % edges.shape[0]
        i, j = (int(v) for v in edges[k])
        raise DegenerateConfigurationError(
            f"agents {i} and {j} (edge {k}) coincide: the edge has length 0 and no direction; "
            "F(r) is undefined where two coupled agents meet"
        )
    return z, dr / z[..., None]


def unit_vectors(positions, edges) -> np.ndarray:
    """Unit edge directions ``(c_k, s_k[, ...]) = dr_k / z_k``, shape (m, d).

    Raises :class:`DegenerateConfigurationError` if two coupled agents coincide.

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> unit_vectors([[0, 0], [3, 4]], [(0, 1)])
    array([[0.6, 0.8]])
    """
    r, e = _prepare(positions, edges)
    return _units(r[e[:, 1]] - r[e[:, 0]], e)[1]


def beta_matrix(positions, edges) -> np.ndarray:
    """The paper's block-diagonal ``beta(r)``, shape (d m, m): column k holds ``u_k`` in rows ``d k..``.

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> beta_matrix([[0, 0], [3, 4]], [(0, 1)])
    array([[0.6],
           [0.8]])
    """
    u = unit_vectors(positions, edges)
    m, d = u.shape
    B = np.zeros((d * m, m))
    B[np.arange(d * m), np.repeat(np.arange(m), d)] = u.ravel()
    return B


def formation_matrix(positions, edges) -> np.ndarray:
    """The Formation Matrix ``F(r) = beta(r)^T (D^T kron I_d)``, dense, shape (m, d n).

    Row k has ``-u_k`` in the columns of its positive end i and ``+u_k`` in those of j,
    so that ``F(r) r = z`` (paper eq. distance_2) and ``F(r) rdot = zdot`` (eq. dot_z).
    Use :func:`formation_product` for large teams.

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> F = formation_matrix([[0, 0], [3, 4]], [(0, 1)])
    >>> F
    array([[-0.6, -0.8,  0.6,  0.8]])
    >>> F @ np.array([0, 0, 3, 4.0])
    array([5.])
    """
    r, e = _prepare(positions, edges)
    n, d = r.shape
    _, u = _units(r[e[:, 1]] - r[e[:, 0]], e)
    m = e.shape[0]
    F = np.zeros((m, d * n))
    rows = np.arange(m)[:, None]
    cols = np.arange(d)[None, :]
    F[rows, d * e[:, 0][:, None] + cols] = -u
    F[rows, d * e[:, 1][:, None] + cols] = u
    return F


def formation_product(units: np.ndarray, edges: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``F(r) v`` without forming F: ``(F v)_k = u_k . (v_j - v_i)``, O(m).

    Parameters
    ----------
    units : (m, d) unit edge vectors (from :func:`unit_vectors`)
    edges : (m, 2) validated edges
    v : (n, d) per-agent vectors (velocities, say)

    Leading batch axes are allowed: units (..., m, d), v (..., n, d) give (..., m).

    Returns
    -------
    (m,) array.

    >>> e = np.array([[0, 1]]); u = unit_vectors([[0, 0], [3, 4]], e)
    >>> formation_product(u, e, np.array([[0, 0], [1.0, 0]]))
    array([0.6])
    """
    return np.einsum("...kd,...kd->...k", units, v[..., edges[:, 1], :] - v[..., edges[:, 0], :])


def formation_transpose_product(units: np.ndarray, edges: np.ndarray, f: np.ndarray, n: int) -> np.ndarray:
    """``F(r)^T f`` without forming F, as per-agent vectors, shape (n, d), O(n + m).

    Agent i (positive end) receives ``-u_k f_k``, agent j receives ``+u_k f_k``.
    The ECB forces on the agents are ``-F^T f`` (eq. fuerzas_ECB). Leading batch axes are
    allowed: units (..., m, d) and f (..., m) give (..., n, d).

    Parameters
    ----------
    units : (..., m, d) array
        Unit edge vectors ``u_k`` (:func:`unit_vectors`).
    edges : (m, 2) int array
        Oriented edges ``(i, j)``, 0-based.
    f : (..., m) array [N]
        One effort per edge.
    n : int
        Number of agents.

    >>> e = np.array([[0, 1]]); u = unit_vectors([[0, 0], [3, 4]], e)
    >>> formation_transpose_product(u, e, np.array([1.0]), 2)
    array([[-0.6, -0.8],
           [ 0.6,  0.8]])
    """
    return _backend.scatter_edges(units * f[..., None], edges[:, 1], edges[:, 0], n)


def formation_operator(positions, edges) -> LinearOperator:
    """F(r) as a matrix-free :class:`~scipy.sparse.linalg.LinearOperator` of shape (m, d n).

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> op = formation_operator([[0, 0], [3, 4]], [(0, 1)])
    >>> op @ np.array([0, 0, 3, 4.0])
    array([5.])
    """
    r, e = _prepare(positions, edges)
    n, d = r.shape
    _, u = _units(r[e[:, 1]] - r[e[:, 0]], e)
    m = e.shape[0]

    def matvec(v):
        return formation_product(u, e, np.asarray(v, dtype=float).reshape(n, d))

    def rmatvec(f):
        return formation_transpose_product(u, e, np.asarray(f, dtype=float).reshape(m), n).ravel()

    return LinearOperator((m, d * n), matvec=matvec, rmatvec=rmatvec, dtype=float)


def formation_sparse(positions, edges) -> sp.csr_matrix:
    """F(r) as a CSR matrix with ``2 d m`` stored entries.

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.

    >>> formation_sparse([[0, 0], [3, 4]], [(0, 1)]).toarray()
    array([[-0.6, -0.8,  0.6,  0.8]])
    """
    r, e = _prepare(positions, edges)
    n, d = r.shape
    _, u = _units(r[e[:, 1]] - r[e[:, 0]], e)
    m = e.shape[0]
    rows = np.repeat(np.arange(m), 2 * d)
    cols = np.concatenate([d * e[:, [0]] + np.arange(d), d * e[:, [1]] + np.arange(d)], axis=1).ravel()
    vals = np.concatenate([-u, u], axis=1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(m, d * n))


def wrap_angle(a):
    """Wrap angles to (-pi, pi] [rad].

    Parameters
    ----------
    a : float or array [rad]
        Angles, any shape.

    >>> float(wrap_angle(3 * np.pi / 2))
    -1.5707963267948966
    >>> float(wrap_angle(np.pi))
    3.141592653589793
    """
    if type(a) is float:        # one plain value (a law on one state): Python's % is numpy's mod, bit for bit
        w = (a + np.pi) % (2 * np.pi) - np.pi
        return np.pi if w == -np.pi else w
    a = _backend.as_float(a)
    if type(a) is np.ndarray and a.ndim:
        w = np.mod(a + np.pi, 2 * np.pi) - np.pi
        w[w == -np.pi] = np.pi          # our own new array: set in place (a third of where's time)
        return w
    xp = _backend.namespace(a)
    w = _backend.remainder(a + np.pi, 2 * np.pi) - np.pi
    return xp.where(w == -np.pi, np.pi, w)


def _leader_pair(r: np.ndarray, leader, neighbour, third=None):
    n, d = r.shape
    named = (("leader", leader), ("neighbour", neighbour)) + ((("third", third),) if third is not None else ())
    for name, v in named:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise GraphError(f"`{name}` must be an agent index (int), got {v!r}")
        if not 0 <= v < n:
            raise GraphError(f"`{name}` = {v} is out of range; agents are 0..{n - 1}")
    if leader == neighbour:
        raise GraphError(f"`leader` and `neighbour` must differ, both are {leader}")
    if d == 3 and third is None:
        raise FormatrixValueError("the leader matrix in space (d = 3) needs a `third` agent: it fixes the rotation "
                                  "about the leader edge (in the plane, d = 2, the leader edge alone suffices)")
    if d == 3 and third in (leader, neighbour):
        raise GraphError(f"`third` = {third} must differ from the leader ({leader}) and its neighbour ({neighbour})")
    if d == 2 and third is not None:
        raise FormatrixValueError(f"`third` = {third} applies to the leader matrix in space (d = 3); the plane has d = 2")
    if d not in (2, 3):
        raise FormatrixValueError(f"the leader matrix is defined in the plane (d = 2) or in space (d = 3), got d = {d}")
    dv = r[leader] - r[neighbour]
    z = float(np.hypot(*dv)) if d == 2 else float(np.linalg.norm(dv))
    if z == 0:
        raise DegenerateConfigurationError(
            f"leader {leader} and neighbour {neighbour} coincide: the leader edge has no direction"
        )
    return int(leader), int(neighbour), dv, z


def _leader_geometry3(pL, pj, pk):
    """The spatial leader coordinates and their gradients, array API, batch-first.

    pL, pj, pk (..., 3) [m]: leader L, neighbour j, third agent k. With the leader edge
    ``e = r_L - r_j`` (length |e|, horizontal length rho), its azimuth ``psi``, elevation
    ``theta``, the unit vectors ``e_psi = (-sin psi, cos psi, 0)`` and
    ``e_theta = (-sin theta cos psi, -sin theta sin psi, cos theta)`` spanning the plane normal to
    e, and ``w = r_k - r_L``, the twist is ``gamma = atan2(w . e_theta, w . e_psi)``
    (``docs/leader3d.md``). Returns the angles (..., 3) [rad] and the gradients (..., 3)
    [1/m] ``psi_L`` (d psi / d r_L; d psi / d r_j is minus it), ``theta_L`` (likewise) and
    ``gamma_L``, ``gamma_j``, ``gamma_k`` (d gamma / d r_L, r_j, r_k; they sum to zero).
    Singular where the leader edge is vertical (rho = 0) or k lies on the line of the
    leader edge (w . e_psi = w . e_theta = 0): :class:`DegenerateConfigurationError` on
    numpy arrays, non-finite values under tracing.
    """
    xp = _backend.namespace(pL, pj, pk)
    # component by component: plain floats for one numpy state (``components``), the same operations
    (Lx, Ly, Lz), (jx, jy, jz), (kx, ky, kz) = (_backend.components(x) for x in (pL, pj, pk))
    ex, ey, ez = Lx - jx, Ly - jy, Lz - jz
    wx, wy, wz = kx - Lx, ky - Ly, kz - Lz
    rho2 = ex * ex + ey * ey
    z2 = rho2 + ez * ez
    qx, qy = -ey, ex                                     # rho e_psi
    if _backend.is_numpy(rho2) and not _backend.all_nonzero(rho2 > 0):
        raise DegenerateConfigurationError(
            "the leader edge r_L - r_j is vertical: its azimuth is undefined (a gimbal-like alignment of the "
            "leader matrix in space; keep the leader edge away from the z axis)")
    plain = type(rho2) is float
    sqrt = math.sqrt if plain else xp.sqrt                # math's sqrt is numpy's, bit for bit (IEEE)
    col = (lambda x: x) if plain else (lambda x: x[..., None])   # noqa: E731  (a value per sample on (..., 3))
    rho = sqrt(rho2)
    zn = sqrt(z2)
    # w . e_psi and w . e_theta (e_theta = (-ez ex, -ez ey, rho^2) / (rho |e|))
    q = (qx * wx + qy * wy) / rho
    p = (-ez * (ex * wx + ey * wy) + rho2 * wz) / (rho * zn)
    s2 = p * p + q * q
    if _backend.is_numpy(s2) and not _backend.all_nonzero(s2 > 1e-300):
        raise DegenerateConfigurationError(
            "the third agent lies on the line of the leader edge: the rotation about the leader edge is undefined")
    angles = _backend.stack([xp.atan2(ey, ex), xp.atan2(ez, rho), xp.atan2(p, q)])
    e_psi = _backend.stack([qx / rho, qy / rho, 0.0 if plain else xp.zeros_like(rho)])
    e_th = _backend.stack([-ez * ex / (rho * zn), -ez * ey / (rho * zn), rho / zn])
    n_g = (col(q) * e_th - col(p) * e_psi) / col(s2)
    c = (ex * wx + ey * wy + ez * wz) / z2               # (w . e_hat) / |e|
    t = ez / (rho * zn)                                  # tan(theta) / |e|
    g_j = col(c) * n_g + col(t) * e_psi
    grads = {"psi_L": e_psi / col(rho), "theta_L": e_th / col(zn),
             "gamma_L": -(n_g + g_j), "gamma_j": g_j, "gamma_k": n_g}
    return angles, grads


def leader_angle(positions, leader: int, neighbour: int) -> float:
    """The leader-edge angle ``alpha``: direction of ``r_L - r_j`` from the x axis [rad], in (-pi, pi].

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    leader, neighbour : int
        The leader agent L and its neighbour j on the leader edge (0-based).

    >>> round(float(np.degrees(leader_angle([[0, 0], [-0.5, -np.sqrt(3) / 2]], 0, 1))), 9)
    60.0
    """
    r = _validate.positions(positions)
    _, _, dv, _ = _leader_pair(r, leader, neighbour)
    return float(np.arctan2(dv[1], dv[0]))


def leader_attitude(positions, leader: int, neighbour: int, third: int) -> np.ndarray:
    """The spatial leader angles ``(psi, theta, gamma)`` [rad] of a configuration (d = 3).

    ``psi`` (azimuth) and ``theta`` (elevation) give the direction of the leader edge
    ``r_L - r_j``; ``gamma`` (twist) the rotation about it: the angle of ``r_k - r_L``
    projected on the plane normal to the edge, from ``e_psi`` (horizontal) towards
    ``e_theta`` (``docs/leader3d.md``). Raises :class:`DegenerateConfigurationError` where
    the edge is vertical or k lies on its line.

    Parameters
    ----------
    positions : (n, 3) array [m]
        Agent positions, one row per agent.
    leader, neighbour, third : int
        The leader L, its neighbour j on the leader edge and the third agent k (0-based).

    >>> np.degrees(leader_attitude([[1, 0, 1], [0, 0, 0], [1, 1, 1]], 0, 1, 2)).round(9) + 0.0
    array([ 0., 45.,  0.])
    """
    r = _validate.positions(positions)
    L, j, _, _ = _leader_pair(r, leader, neighbour, third)
    return _leader_geometry3(r[L], r[j], r[int(third)])[0]


def leader_matrix(positions, leader: int, neighbour: int, third: int | None = None) -> np.ndarray:
    """The Leader matrix ``A(r)`` (Section VII), shape (3, 2 n) in the plane, (6, 3 n) in space,
    with ``adot = A(r) rdot``.

    Plane: ``a = [x_L, y_L, alpha]``; rows 1-2 select the leader's velocity, row 3 is the
    gradient of ``alpha`` (the direction of ``r_L - r_j``): ``(-s/z, c/z)`` at the leader,
    ``(s/z, -c/z)`` at the neighbour. Space (``third`` k given): ``a = [x_L, y_L, z_L, psi,
    theta, gamma]`` (:func:`leader_attitude`); rows 4-6 are the gradients of the three angles
    (``docs/leader3d.md``).

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent (d = 2 or 3).
    leader, neighbour : int
        The leader agent L and its neighbour j on the leader edge (0-based).
    third : int, optional
        The third agent k that fixes the rotation about the leader edge (d = 3 only).

    >>> leader_matrix([[0, 0], [-1, 0]], 0, 1)
    array([[ 1.,  0.,  0.,  0.],
           [ 0.,  1.,  0.,  0.],
           [-0.,  1.,  0., -1.]])
    >>> leader_matrix([[0, 0, 0], [-1, 0, 0], [0, 1, 0]], 0, 1, 2).shape
    (6, 9)
    """
    r = _validate.positions(positions)
    L, j, dv, z = _leader_pair(r, leader, neighbour, third)
    if r.shape[1] == 3:
        k = int(third)
        _, g = _leader_geometry3(r[L], r[j], r[k])
        A = np.zeros((6, 3 * r.shape[0]))
        A[0:3, 3 * L:3 * L + 3] = np.eye(3)
        for row, key in ((3, "psi_L"), (4, "theta_L")):
            A[row, 3 * L:3 * L + 3] = g[key]
            A[row, 3 * j:3 * j + 3] = -g[key]
        for agent, key in ((L, "gamma_L"), (j, "gamma_j"), (k, "gamma_k")):
            A[5, 3 * agent:3 * agent + 3] = g[key]
        return A
    c, s = dv / z
    A = np.zeros((3, 2 * r.shape[0]))
    A[0, 2 * L] = 1.0
    A[1, 2 * L + 1] = 1.0
    A[2, 2 * L : 2 * L + 2] = (-s / z, c / z)
    A[2, 2 * j : 2 * j + 2] = (s / z, -c / z)
    return A


def leader_frame(angles) -> np.ndarray:
    """The rotation ``Rz(psi) Ry(-theta) Rx(gamma)`` (..., 3, 3) of spatial leader angles
    (..., 3) [rad]: its columns are the leader edge's direction, the direction of the third
    agent's projection and their cross product.

    Parameters
    ----------
    angles : (..., 3) array [rad]
        Azimuth psi, elevation theta and twist gamma (:func:`leader_attitude`).

    >>> leader_frame([0.0, 0.0, 0.0])
    array([[1., 0., 0.],
           [0., 1., 0.],
           [0., 0., 1.]])
    """
    from scipy.spatial.transform import Rotation

    ang = np.asarray(angles, dtype=float)
    flat = ang.reshape(-1, 3) * np.array([1.0, -1.0, 1.0])
    return Rotation.from_euler("ZYX", flat).as_matrix().reshape(ang.shape[:-1] + (3, 3))


def _frame_of(S, L, j, k):
    """The leader frame (3, 3) of a configuration, from its vectors (defined for a vertical edge too)."""
    e = S[L] - S[j]
    e = e / np.linalg.norm(e)
    w = S[k] - S[L]
    w = w - (w @ e) * e
    nw = np.linalg.norm(w)
    if nw <= 1e-12 * max(1.0, np.linalg.norm(S[k] - S[L])):
        raise DegenerateConfigurationError(
            f"the third agent {k} lies on the line of the leader edge ({L}, {j}) in the shape: "
            "the rotation about the leader edge is undefined")
    w = w / nw
    return np.column_stack([e, w, np.cross(e, w)])


def place_shape(shape, leader: int, neighbour: int, a, adot=None, third: int | None = None):
    """The shape placed by leader coordinates: the leader at ``a[:2]`` and the leader edge
    ``r_L - r_j`` at the angle ``a[2]`` (the desired formation of leader control).

    shape (n, 2) [m]; a (..., 3) [m, m, rad] gives positions (..., n, 2) [m]. With ``adot``
    (..., 3) [m/s, m/s, rad/s] it returns ``(positions, velocities)``: the placed shape's
    rigid motion, ``v_i = adot[:2] + adot[2] J (r_i - r_L)``. In space (shape (n, 3),
    ``third`` k given) a (..., 6) is the leader position and the angles ``(psi, theta, gamma)``
    of :func:`leader_attitude`: the shape turned by ``leader_frame(a[3:]) F_S^T`` (F_S the
    shape's own leader frame), with ``v_i = adot[:3] + omega x (r_i - r_L)``,
    ``omega = psi' z - theta' e_psi + gamma' e_hat``.

    >>> S = [[0.0, 0.0], [-1.0, 0.0]]
    >>> np.round(place_shape(S, 0, 1, [2.0, 1.0, np.pi / 2]), 12) + 0.0
    array([[2., 1.],
           [2., 0.]])
    """
    S = _validate.positions(shape)
    L, j, dv, _ = _leader_pair(S, leader, neighbour, third)
    a = np.asarray(a, dtype=float)
    if S.shape[1] == 3:
        return _place_shape3(S, L, j, int(third), a, adot)
    th = a[..., 2] - np.arctan2(dv[1], dv[0])                  # rotation of the shape
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    rel = S - S[L]
    turned = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], axis=-1)
    placed = a[..., None, :2] + turned
    if adot is None:
        return placed
    adot = np.asarray(adot, dtype=float)
    w = adot[..., 2][..., None]
    vel = adot[..., None, :2] + w[..., None] * np.stack([-turned[..., 1], turned[..., 0]], axis=-1)
    return placed, vel


def _place_shape3(S, L, j, k, a, adot):
    R = leader_frame(a[..., 3:]) @ _frame_of(S, L, j, k).T            # (..., 3, 3)
    turned = np.einsum("...ab,nb->...na", R, S - S[L])
    placed = a[..., None, :3] + turned
    if adot is None:
        return placed
    adot = np.asarray(adot, dtype=float)
    psi, theta = a[..., 3], a[..., 4]
    e_hat = np.stack([np.cos(theta) * np.cos(psi), np.cos(theta) * np.sin(psi), np.sin(theta)], axis=-1)
    e_psi = np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=-1)
    omega = (adot[..., 3:4] * np.array([0.0, 0.0, 1.0]) - adot[..., 4:5] * e_psi + adot[..., 5:6] * e_hat)
    vel = adot[..., None, :3] + np.cross(omega[..., None, :], turned)
    return placed, vel


def transformation_matrix(positions, edges, leader: int, neighbour: int, third: int | None = None) -> np.ndarray:
    """``T(r) = [F(r); A(r)]``, shape (m + 3, 2 n) in the plane, (m + 6, 3 n) in space; square
    (d n x d n) for a minimally rigid graph.

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.
    leader, neighbour : int
        The leader agent L and its neighbour j on the leader edge (0-based).
    third : int, optional
        The third agent k of the spatial leader matrix (d = 3 only).

    >>> T = transformation_matrix([[0, 0], [1, 0]], [(0, 1)], 0, 1)
    >>> T.shape, int(np.linalg.matrix_rank(T))
    ((4, 4), 4)
    """
    return np.vstack([formation_matrix(positions, edges), leader_matrix(positions, leader, neighbour, third)])


def dense_incidence_kron(n: int, edges, d: int) -> np.ndarray:
    """``D^T kron I_d``, shape (d m, d n): the literal matrix of the paper (oracle only)."""
    return np.kron(incidence_matrix(n, edges).T, np.eye(d))
