"""Rigidity in 3D: decided by the rank of F at generic positions (no counting rule decides it),
the count a necessary condition only; rank at the target for infinitesimal rigidity."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formatrix as fx
from formatrix.graph import POLYHEDRA


def double_banana():
    """Two triangular bipyramids sharing their poles (0, 1), without the pole-pole edge: 8
    agents and 18 = 3n - 6 edges, yet flexible (one banana turns about the poles' axis)."""
    edges = []
    for eq in ((2, 3, 4), (5, 6, 7)):
        a, b, c = eq
        edges += [(a, b), (b, c), (a, c)] + [(p, v) for p in (0, 1) for v in eq]
    return fx.Graph(8, edges)


@pytest.mark.parametrize("kind", POLYHEDRA)
def test_triangulated_polyhedra_are_minimally_rigid_and_lose_rank_when_flat(kind):
    g, p = fx.polyhedron(kind, edge=1.5)
    n = g.n
    assert g.m == 3 * n - 6 and fx.is_minimally_rigid(g, d=3)
    rep = fx.rigidity_report(p, g)
    assert rep.rank == 3 * n - 6 and rep.infinitesimally_rigid and rep.flexes.shape[0] == 0
    # the edges have the asked length (the cube's face diagonals sqrt(2) times it)
    z = np.linalg.norm(p[g.edges[:, 1]] - p[g.edges[:, 0]], axis=1)
    assert np.isclose(z.min(), 1.5)
    # random positions: full rank; a flat placement: F loses rank and has flexes
    rng = np.random.default_rng(7)
    assert np.linalg.matrix_rank(fx.formation_matrix(rng.standard_normal((n, 3)), g.edges)) == 3 * n - 6
    flat = p.copy()
    flat[:, 2] = 0.0
    rep = fx.rigidity_report(flat + 1e-3 * rng.standard_normal((n, 3)) * [1, 1, 0], g)
    assert rep.rank < 3 * n - 6 and not rep.infinitesimally_rigid and rep.flexes.shape[0] > 0


def test_the_double_banana_meets_the_count_and_is_flexible():
    g = double_banana()
    assert g.m == 3 * g.n - 6
    assert not fx.is_rigid(g, d=3) and not fx.is_minimally_rigid(g, d=3)
    assert fx.generic_rank(g.n, g.edges, 3) == 3 * g.n - 7
    rep = fx.rigidity_report(np.random.default_rng(1).standard_normal((8, 3)), g)
    assert not rep.rigid and "not rigid" in rep.messages[0] and "generic positions" in rep.messages[0]
    assert rep.flexes.shape[0] == 1


@settings(max_examples=20, deadline=None)
@given(n=st.integers(4, 14), seed=st.integers(0, 2**31 - 1), drop=st.integers(0, 1000))
def test_henneberg_3d_graphs_are_minimally_rigid_and_every_edge_is_needed(n, seed, drop):
    g = fx.henneberg_graph(n, seed, d=3)
    assert g.m == 3 * n - 6 and fx.is_minimally_rigid(g, d=3)
    assert fx.generic_rank(n, g.edges, 3) == 3 * n - 6
    edges = np.delete(g.edges, drop % g.m, axis=0)
    assert fx.generic_rank(n, edges, 3) == 3 * n - 7 and not fx.is_rigid(n, edges, d=3)


def test_complete_graphs_and_trivial_motions_in_3d():
    assert fx.is_minimally_rigid(fx.complete_graph(4), d=3)
    k6 = fx.complete_graph(6)
    assert fx.is_rigid(k6, d=3) and not fx.is_minimally_rigid(k6, d=3)
    assert fx.trivial_motions(np.random.default_rng(0).standard_normal((5, 3))).shape == (6, 15)
    line = np.column_stack([np.arange(4.0), np.zeros(4), np.zeros(4)])
    assert fx.trivial_motions(line).shape[0] == 5          # no rotation about the line itself


def test_two_dimensional_henneberg_graphs_are_unchanged():
    # the planar generator keeps its seeded output (scenarios with generator = "henneberg" rely on it)
    g = fx.henneberg_graph(6, np.random.default_rng(0))
    assert g.m == 9 and fx.is_minimally_rigid(g)
    assert g.edges.tolist() == fx.henneberg_graph(6, np.random.default_rng(0), d=2).edges.tolist()


def test_bad_polyhedron_input():
    with pytest.raises(fx.GraphError, match="octahedron, cube, icosahedron"):
        fx.polyhedron("tetrahedra")
    with pytest.raises(fx.FormatrixValueError, match="length > 0 m"):
        fx.polyhedron("cube", edge=0.0)
    with pytest.raises(fx.FormatrixValueError, match=">= 3"):
        fx.henneberg_graph(2, 0, d=3)
