"""The Formation Matrix F(r), the Leader matrix A(r) and T(r) (paper Sections II, III, VII).

Every identity is checked in d = 2 and d = 3 where the paper's definition extends.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formatrix as fx
from formatrix.exceptions import DegenerateConfigurationError, FormatrixValueError, GraphError
from formatrix.geometry import dense_incidence_kron
from formatrix.rigidity import trivial_motions

from strategies import SETTINGS, desired_shape, formations, numerical_jacobian, random_positions, seeds


def z_of(edges, n, d):
    """z(r) for a flat r: the oracle, computed without F."""
    return lambda r: np.linalg.norm(np.diff(r.reshape(n, d)[edges], axis=1)[:, 0], axis=1)


# --- definition -----------------------------------------------------------------------------

@SETTINGS
@given(formations())
def test_F_equals_beta_transpose_times_D_transpose_kron_I(f):
    """F(r) := beta(r)^T (D^T kron I_d), literally (paper eq. F)."""
    F = fx.formation_matrix(f.positions, f.edges)
    beta = fx.beta_matrix(f.positions, f.edges)
    Dk = dense_incidence_kron(f.n, f.edges, f.d)
    assert F.shape == (f.graph.m, f.d * f.n)
    assert beta.shape == (f.d * f.graph.m, f.graph.m)
    np.testing.assert_allclose(F, beta.T @ Dk, atol=1e-14)
    # beta stacks the unit vectors (c_k, s_k[, ...]) block-diagonally
    u = fx.unit_vectors(f.positions, f.edges)
    for k in range(f.graph.m):
        np.testing.assert_allclose(beta[f.d * k:f.d * k + f.d, k], u[k])
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0)


@SETTINGS
@given(formations())
def test_F_r_equals_z(f):
    """z = F(r) r (paper eq. distance_2)."""
    F = fx.formation_matrix(f.positions, f.edges)
    z = fx.distances(f.positions, f.edges)
    np.testing.assert_allclose(F @ f.r, z, rtol=1e-12)
    np.testing.assert_allclose(z, z_of(f.edges, f.n, f.d)(f.r), rtol=1e-12)
    assert np.all(z > 0)


@SETTINGS
@given(formations())
def test_F_rdot_equals_zdot_by_central_difference(f):
    """zdot = F(r) rdot (paper eq. dot_z), checked along r(t) = r0 + t v."""
    F = fx.formation_matrix(f.positions, f.edges)
    v = f.velocity
    h = 1e-6
    zdot_fd = (fx.distances(f.positions + h * v, f.edges) - fx.distances(f.positions - h * v, f.edges)) / (2 * h)
    np.testing.assert_allclose(F @ v.ravel(), zdot_fd, rtol=1e-6, atol=1e-7)


@SETTINGS
@given(formations())
def test_F_is_the_jacobian_of_z_lemma_1(f):
    """Lemma 1: (d (F(r) r) / d r)^T = F(r); compared against a numerical Jacobian."""
    F = fx.formation_matrix(f.positions, f.edges)
    Fr = lambda r: fx.formation_matrix(r.reshape(f.n, f.d), f.edges) @ r  # noqa: E731
    Jac = numerical_jacobian(Fr, f.r)
    np.testing.assert_allclose(Jac, F, atol=1e-7)
    # and of the F-free distances as well
    np.testing.assert_allclose(numerical_jacobian(z_of(f.edges, f.n, f.d), f.r), F, atol=1e-7)


@SETTINGS
@given(formations(), st.floats(-2.0, 2.0))
def test_pfaffian_constraint_of_proposition_1(f, t):
    """A(psi)^T psidot = F(r) rdot - zdot = 0, psi = (r, z), along r(t) = r0 + t v; h(psi) = F r - z = 0."""
    v = f.velocity
    r_t = lambda s: f.positions + s * v  # noqa: E731
    try:
        F = fx.formation_matrix(r_t(t), f.edges)
    except DegenerateConfigurationError:
        return  # the straight line passed through a coincidence; nothing to check there
    z = fx.distances(r_t(t), f.edges)
    if z.min() < 1e-3:
        return
    m = f.graph.m
    A = np.vstack([F.T, -np.eye(m)])  # (d n + m, m)
    h = 1e-6
    zdot = (fx.distances(r_t(t + h), f.edges) - fx.distances(r_t(t - h), f.edges)) / (2 * h)
    psidot = np.concatenate([v.ravel(), zdot])
    tol = 1e-6 * (1 + 1 / z.min() ** 2)
    np.testing.assert_allclose(A.T @ psidot, np.zeros(m), atol=tol)
    # the holonomic constraint it integrates to
    np.testing.assert_allclose(F @ r_t(t).ravel() - z, np.zeros(m), atol=1e-11 * (1 + np.abs(z).max()))


@SETTINGS
@given(formations(), seeds)
def test_F_does_not_depend_on_edge_orientation(f, seed):
    """Reversing edge k flips D[:, k], dr_k and u_k together; the row of F (and z, F^T f) stays the same.

    So the paper's conflicting signs for dr_k change no dynamics, only dr_k and alpha_k themselves.
    """
    rng = np.random.default_rng(seed)
    flip = rng.random(f.graph.m) < 0.5
    e2 = np.where(flip[:, None], f.edges[:, ::-1], f.edges)
    np.testing.assert_array_equal(fx.formation_matrix(f.positions, e2), fx.formation_matrix(f.positions, f.edges))
    np.testing.assert_allclose(fx.edge_vectors(f.positions, e2),
                               np.where(flip[:, None], -1, 1) * fx.edge_vectors(f.positions, f.edges), atol=0)
    D, D2 = fx.incidence_matrix(f.n, f.edges), fx.incidence_matrix(f.n, e2)
    np.testing.assert_array_equal(D2, D * np.where(flip, -1, 1))


@SETTINGS
@given(formations(), seeds)
def test_F_is_invariant_under_translation(f, seed):
    shift = np.random.default_rng(seed).normal(scale=10.0, size=f.d)
    F0 = fx.formation_matrix(f.positions, f.edges)
    F1 = fx.formation_matrix(f.positions + shift, f.edges)
    np.testing.assert_allclose(F1, F0, atol=1e-12)


@SETTINGS
@given(formations(), seeds)
def test_F_is_equivariant_under_rotation(f, seed):
    """F(Q r) = F(r) (I_n kron Q^T) for an orthogonal Q: rows rotate with the edges."""
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(f.d, f.d)))
    F0 = fx.formation_matrix(f.positions, f.edges)
    F1 = fx.formation_matrix(f.positions @ Q.T, f.edges)
    np.testing.assert_allclose(F1, F0 @ np.kron(np.eye(f.n), Q.T), atol=1e-12)


@SETTINGS
@given(formations())
def test_null_space_of_F_contains_the_trivial_motions(f):
    F = fx.formation_matrix(f.positions, f.edges)
    T = trivial_motions(f.positions)
    assert T.shape == (f.d * (f.d + 1) // 2, f.d * f.n) or f.n < f.d
    np.testing.assert_allclose(F @ T.T, 0.0, atol=1e-12)
    # rows of F sum to zero per coordinate (translations) - every row is (-u_k, +u_k)
    np.testing.assert_allclose(F.reshape(f.graph.m, f.n, f.d).sum(axis=1), 0.0, atol=1e-14)


@pytest.mark.parametrize("d", [2, 3])
def test_coincident_agents_on_an_edge_are_degenerate(d):
    r = np.zeros((3, d))
    r[1, 0] = 1.0
    r[2] = r[1]  # agents 1 and 2 coincide
    edges = [(0, 1), (1, 2), (0, 2)]
    for fun in (fx.formation_matrix, fx.unit_vectors, fx.beta_matrix, fx.formation_sparse, fx.formation_operator):
        with pytest.raises(DegenerateConfigurationError, match="agents 1 and 2 .edge 1. coincide"):
            fun(r, edges)
    # a coincidence between agents that are not coupled is fine
    F = fx.formation_matrix(r, [(0, 1), (0, 2)])
    assert np.all(np.isfinite(F))


def test_formation_matrix_rejects_bad_positions():
    with pytest.raises(FormatrixValueError, match="2-dimensional"):
        fx.formation_matrix([0.0, 1.0], [(0, 1)])
    with pytest.raises(FormatrixValueError, match="finite"):
        fx.formation_matrix([[0.0, 0.0], [np.nan, 1.0]], [(0, 1)])
    with pytest.raises(GraphError, match="refers to agent 2"):
        fx.formation_matrix([[0.0, 0.0], [1.0, 1.0]], [(0, 2)])


# --- matrix-free products -------------------------------------------------------------------

@SETTINGS
@given(formations(), seeds)
def test_matrix_free_products_equal_the_dense_ones(f, seed):
    rng = np.random.default_rng(seed)
    m = f.graph.m
    F = fx.formation_matrix(f.positions, f.edges)
    u = fx.unit_vectors(f.positions, f.edges)
    v = rng.normal(size=(f.n, f.d))
    w = rng.normal(size=m)
    np.testing.assert_allclose(fx.formation_product(u, f.edges, v), F @ v.ravel(), atol=1e-12)
    np.testing.assert_allclose(fx.formation_transpose_product(u, f.edges, w, f.n), (F.T @ w).reshape(f.n, f.d),
                               atol=1e-12)
    op = fx.formation_operator(f.positions, f.edges)
    assert op.shape == F.shape
    np.testing.assert_allclose(op.matvec(v.ravel()), F @ v.ravel(), atol=1e-12)
    np.testing.assert_allclose(op.rmatvec(w), F.T @ w, atol=1e-12)
    np.testing.assert_allclose(op @ np.eye(f.d * f.n), F, atol=1e-12)
    S = fx.formation_sparse(f.positions, f.edges)
    assert S.nnz == 2 * f.d * m
    np.testing.assert_allclose(S.toarray(), F, atol=0)


@SETTINGS
@given(formations(), seeds)
def test_forces_minus_F_transpose_f_attract_for_positive_f(f, seed):
    """-F^T f with f > 0 on one edge pulls its two agents together, and sums to zero (Newton's third law)."""
    m = f.graph.m
    k = int(np.random.default_rng(seed).integers(m))
    fvec = np.zeros(m)
    fvec[k] = 1.0
    forces = -(fx.formation_matrix(f.positions, f.edges).T @ fvec).reshape(f.n, f.d)
    i, j = f.edges[k]
    dr = f.positions[j] - f.positions[i]
    assert forces[i] @ dr > 0  # i is pulled towards j
    assert forces[j] @ dr < 0  # j is pulled towards i
    np.testing.assert_allclose(forces.sum(axis=0), 0.0, atol=1e-14)


# --- leader matrix, T ----------------------------------------------------------------------

@SETTINGS
@given(formations(d=2))
def test_leader_matrix_third_row_is_the_gradient_of_the_leader_angle(f):
    L, j = (int(v) for v in f.edges[0])
    A = fx.leader_matrix(f.positions, L, j)
    assert A.shape == (3, 2 * f.n)

    def alpha(r):
        return np.array([fx.leader_angle(r.reshape(f.n, 2), L, j)])

    grad = numerical_jacobian(alpha, f.r)[0]
    np.testing.assert_allclose(A[2], grad, atol=1e-7)


@SETTINGS
@given(formations(d=2), st.booleans())
def test_leader_matrix_rows_one_and_two_select_the_leader_velocity(f, swap):
    L, j = (int(v) for v in f.edges[0])
    if swap:
        L, j = j, L
    A = fx.leader_matrix(f.positions, L, j)
    rdot = f.velocity.ravel()
    np.testing.assert_allclose(A[:2] @ rdot, f.velocity[L], atol=1e-14)
    expected = np.zeros((2, 2 * f.n))
    expected[:, 2 * L:2 * L + 2] = np.eye(2)
    np.testing.assert_array_equal(A[:2], expected)
    # adot = A rdot along r0 + t v, checked by central differences of a = (x_L, y_L, alpha)
    h = 1e-6

    def a_of(pos):
        return np.r_[pos[L], fx.leader_angle(pos, L, j)]

    adot = (a_of(f.positions + h * f.velocity) - a_of(f.positions - h * f.velocity)) / (2 * h)
    np.testing.assert_allclose(A @ rdot, adot, atol=1e-6)


def test_leader_angle_is_the_direction_of_r_leader_minus_r_neighbour():
    r = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    assert fx.leader_angle(r, 0, 1) == pytest.approx(np.pi)  # r_0 - r_1 = (-1, 0)
    assert fx.leader_angle(r, 1, 0) == pytest.approx(0.0)
    assert fx.leader_angle(r, 2, 0) == pytest.approx(np.pi / 2)
    assert fx.leader_angle(r, 0, 2) == pytest.approx(-np.pi / 2)


def test_paper_leader_angle_at_the_desired_shape_is_60_degrees():
    """Scenario 1: leader agent 1, edge 1 = (1, 2) (0-based (0, 1)); a* has alpha* = 60 deg at the desired shape."""
    assert np.degrees(fx.leader_angle(desired_shape(), 0, 1)) == pytest.approx(60.0, abs=1e-12)
    # the reversed edge direction would give 60 - 180 = -120 deg: the convention matters
    assert np.degrees(fx.leader_angle(desired_shape(), 1, 0)) == pytest.approx(-120.0, abs=1e-12)


def test_leader_matrix_errors():
    r = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(DegenerateConfigurationError, match="coincide"):
        fx.leader_matrix(r, 1, 2)
    with pytest.raises(GraphError, match="must differ"):
        fx.leader_matrix(r, 1, 1)
    with pytest.raises(GraphError, match="out of range"):
        fx.leader_matrix(r, 0, 3)
    with pytest.raises(GraphError, match="agent index"):
        fx.leader_angle(r, 0.0, 1)
    with pytest.raises(FormatrixValueError, match="d = 2"):
        fx.leader_matrix(np.eye(3), 0, 1)


@SETTINGS
@given(st.integers(2, 12), seeds)
def test_rank_T_is_2n_for_minimally_rigid_graphs_proposition_3(n, seed):
    rng = np.random.default_rng(seed)
    g = fx.henneberg_graph(n, rng)
    pos = random_positions(rng, n, 2)
    k = int(rng.integers(g.m))
    L, j = (int(v) for v in g.edges[k])
    if rng.random() < 0.5:
        L, j = j, L
    T = fx.transformation_matrix(pos, g.edges, L, j)
    assert T.shape == (2 * n, 2 * n)
    assert np.linalg.matrix_rank(T) == 2 * n
    # T stacks F over A
    np.testing.assert_array_equal(T[:g.m], fx.formation_matrix(pos, g.edges))
    np.testing.assert_array_equal(T[g.m:], fx.leader_matrix(pos, L, j))


def test_rank_T_drops_at_a_collinear_configuration():
    g = fx.henneberg_graph(5, 3)
    pos = np.column_stack([np.arange(5.0) ** 1.3, np.zeros(5)])
    T = fx.transformation_matrix(pos, g.edges, 0, 1)
    assert np.linalg.matrix_rank(T) < 2 * 5


# --- angle wrap -----------------------------------------------------------------------------

@SETTINGS
@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_lands_in_minus_pi_pi_and_keeps_the_direction(a):
    w = float(fx.wrap_angle(a))
    assert -np.pi < w <= np.pi
    assert np.cos(w) == pytest.approx(np.cos(a), abs=1e-9)
    assert np.sin(w) == pytest.approx(np.sin(a), abs=1e-9)


def test_wrap_angle_boundaries_and_arrays():
    np.testing.assert_allclose(fx.wrap_angle([-np.pi, np.pi, 3 * np.pi, 0.0, -3 * np.pi / 2]),
                               [np.pi, np.pi, np.pi, 0.0, np.pi / 2])


@pytest.mark.parametrize("d", [1, 2, 3, 4])
def test_F_in_any_dimension(d):
    rng = np.random.default_rng(d)
    g = fx.complete_graph(5)
    pos = rng.normal(size=(5, d))
    F = fx.formation_matrix(pos, g.edges)
    np.testing.assert_allclose(F @ pos.ravel(), fx.distances(pos, g.edges), rtol=1e-12)
    np.testing.assert_allclose(F, fx.beta_matrix(pos, g.edges).T @ dense_incidence_kron(5, g.edges, d), atol=1e-14)

