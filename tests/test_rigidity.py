"""Rigidity: Proposition 2 (rank F = 2n - 3), Laman / pebble game, reports at configurations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formatrix as fx
from formatrix.rigidity import expected_rank, trivial_motions

from strategies import SETTINGS, desired_shape, formations, g1_graph, random_positions, seeds


# --- Proposition 2 --------------------------------------------------------------------------

@SETTINGS
@given(st.integers(2, 14), seeds)
def test_rank_F_is_2n_minus_3_for_minimally_rigid_graphs_in_generic_position(n, seed):
    """Proposition 2, for generic configurations (the only ones where it holds)."""
    rng = np.random.default_rng(seed)
    g = fx.henneberg_graph(n, rng)
    pos = random_positions(rng, n, 2)
    F = fx.formation_matrix(pos, g.edges)
    assert F.shape == (2 * n - 3, 2 * n)
    assert np.linalg.matrix_rank(F) == 2 * n - 3
    rep = fx.rigidity_report(pos, g)
    assert rep.minimally_rigid and rep.rigid
    assert rep.rank == rep.expected_rank == 2 * n - 3
    assert rep.infinitesimally_rigid and rep.independent
    assert rep.flexes.shape == (0, 2 * n)


@SETTINGS
@given(st.integers(3, 12), seeds)
def test_rank_F_drops_at_a_collinear_configuration(n, seed):
    """Proposition 2 fails at degenerate configurations: on a line, rank F <= n - 1 < 2n - 3."""
    rng = np.random.default_rng(seed)
    g = fx.henneberg_graph(n, rng)
    x = np.sort(rng.uniform(-5, 5, size=n)) + 0.3 * np.arange(n)  # distinct abscissae
    direction = rng.normal(size=2)
    pos = np.outer(x, direction / np.linalg.norm(direction)) + rng.normal(size=2)
    rank = np.linalg.matrix_rank(fx.formation_matrix(pos, g.edges))
    assert rank <= n - 1 < 2 * n - 3
    rep = fx.rigidity_report(pos, g.edges)
    assert rep.minimally_rigid  # the graph is still generically minimally rigid...
    assert rep.infinitesimally_rigid is False  # ...but not at this configuration
    assert rep.flexes.shape[0] == rep.expected_rank - rep.rank


@SETTINGS
@given(formations())
def test_flexes_are_non_trivial_null_vectors_of_F(f):
    rep = fx.rigidity_report(f.positions, f.edges)
    F = fx.formation_matrix(f.positions, f.edges)
    T = trivial_motions(f.positions)
    if rep.flexes.size:
        np.testing.assert_allclose(F @ rep.flexes.T, 0.0, atol=1e-9)
        np.testing.assert_allclose(T @ rep.flexes.T, 0.0, atol=1e-9)
    # rank-nullity: trivial motions + flexes span the null space
    assert rep.rank + T.shape[0] + rep.flexes.shape[0] == f.d * f.n
    np.testing.assert_allclose(rep.singular_values, np.linalg.svd(F, compute_uv=False), atol=1e-12)


@SETTINGS
@given(formations())
def test_trivial_motions_are_orthonormal(f):
    T = trivial_motions(f.positions)
    np.testing.assert_allclose(T @ T.T, np.eye(T.shape[0]), atol=1e-12)


def test_trivial_motions_of_collinear_points_in_3d_lose_one_rotation():
    pos = np.column_stack([np.arange(4.0), np.zeros(4), np.zeros(4)])
    assert trivial_motions(pos).shape == (5, 12)


# --- reports on named graphs --------------------------------------------------------------

def test_paper_g1_at_the_desired_shape_is_minimally_rigid_with_rank_9():
    rep = fx.rigidity_report(desired_shape(), g1_graph())
    assert (rep.n, rep.m, rep.d) == (6, 9, 2)
    assert rep.rigid and rep.minimally_rigid
    assert rep.rank == 9 == rep.expected_rank
    assert rep.infinitesimally_rigid and rep.independent
    assert any("generically minimally rigid" in s for s in rep.messages)
    assert any("infinitesimally rigid" in s and "NOT" not in s for s in rep.messages)
    d = rep.to_dict()
    assert d["rank"] == 9 and d["flexes"] == 0 and d["minimally_rigid"] is True
    assert str(rep).startswith("Rigidity of a formation with n = 6 agents, m = 9 edges")


def test_g1_desired_shape_has_unit_edges_of_1_5_m():
    np.testing.assert_allclose(fx.distances(desired_shape(), g1_graph().edges), 1.5, rtol=1e-12)


def test_complete_graph_k6_is_rigid_but_not_minimally_rigid():
    g = fx.complete_graph(6)
    rep = fx.rigidity_report(desired_shape(), g)
    assert rep.rigid and not rep.minimally_rigid
    assert rep.rank == 9 and rep.infinitesimally_rigid
    assert rep.independent is False  # 15 rows, rank 9
    assert any("redundant" in s for s in rep.messages)
    assert any("dependent" in s for s in rep.messages)


def test_triangle_on_collinear_points_reports_a_degenerate_configuration():
    rep = fx.rigidity_report([[0.0, 0.0], [1.0, 0.0], [2.5, 0.0]], [(0, 1), (1, 2), (0, 2)])
    assert rep.rigid and rep.minimally_rigid
    assert rep.rank == 2 and rep.expected_rank == 3
    assert rep.infinitesimally_rigid is False
    assert rep.flexes.shape == (1, 6)
    text = " ".join(rep.messages)
    assert "NOT infinitesimally rigid" in text
    assert "generically rigid but this configuration is degenerate" in text
    # the flex moves the middle agent off the line
    flex = rep.flexes[0].reshape(3, 2)
    assert abs(flex[1, 1]) > 0.1


def test_four_cycle_is_not_rigid():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    edges = [(0, 1), (1, 2), (2, 3), (3, 0)]
    assert not fx.is_rigid(4, edges)
    assert not fx.is_minimally_rigid(4, edges)
    rep = fx.rigidity_report(square, edges)
    assert not rep.rigid and not rep.minimally_rigid
    assert rep.rank == 4 < rep.expected_rank == 5
    assert rep.flexes.shape[0] == 1
    assert any("not rigid" in s for s in rep.messages)
    # with a diagonal it becomes minimally rigid
    assert fx.is_minimally_rigid(4, edges + [(0, 2)])


@pytest.mark.parametrize("rows,cols", [(2, 2), (2, 3), (3, 3), (3, 5)])
def test_triangular_lattice_is_rigid(rows, cols):
    g, pos = fx.triangular_lattice(rows, cols)
    assert fx.is_rigid(g)
    rep = fx.rigidity_report(pos, g)
    assert rep.rigid and rep.infinitesimally_rigid
    assert rep.minimally_rigid == (rows == 2)  # a strip of triangles has exactly 2n - 3 edges


@pytest.mark.parametrize("n", [2, 3, 4, 6, 8])
def test_complete_graph_is_rigid(n):
    rng = np.random.default_rng(11)
    g = fx.complete_graph(n)
    assert fx.is_rigid(g)
    assert fx.is_minimally_rigid(g) == (n <= 3)
    rep = fx.rigidity_report(random_positions(rng, n, 2), g)
    assert rep.infinitesimally_rigid


def test_tetrahedron_is_minimally_rigid_in_3d_with_rank_6():
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, np.sqrt(3) / 2, 0.0], [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]])
    g = fx.complete_graph(4)
    np.testing.assert_allclose(fx.distances(pos, g.edges), 1.0, rtol=1e-12)
    rep = fx.rigidity_report(pos, g)
    assert rep.d == 3
    assert rep.rigid and rep.minimally_rigid
    assert rep.rank == 6 == rep.expected_rank
    assert rep.infinitesimally_rigid and rep.independent
    assert any("3D" in s for s in rep.messages)
    assert fx.is_minimally_rigid(g, d=3)
    # the same graph is rigid but not minimally rigid in the plane
    assert fx.is_rigid(g) and not fx.is_minimally_rigid(g)


def test_flat_tetrahedron_is_degenerate_in_3d():
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.3, 0.0]])
    rep = fx.rigidity_report(pos, fx.complete_graph(4))
    assert rep.rigid and rep.rank < 6 and rep.infinitesimally_rigid is False


def test_k5_in_3d_is_rigid_not_minimally_rigid():
    g = fx.complete_graph(5)
    assert fx.is_rigid(g, d=3) and not fx.is_minimally_rigid(g, d=3)


@pytest.mark.parametrize("n,d,want", [(2, 2, 1), (3, 2, 3), (6, 2, 9), (2, 3, 1), (3, 3, 3), (4, 3, 6), (10, 3, 24)])
def test_expected_rank(n, d, want):
    assert expected_rank(n, d) == want


def test_report_rejects_a_graph_of_the_wrong_size():
    with pytest.raises(fx.GraphError, match="6 agents"):
        fx.rigidity_report(np.zeros((5, 2)), g1_graph())
