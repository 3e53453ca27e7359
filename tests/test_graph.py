"""Graphs: incidence matrix D, built-in families, networkx round trip, input errors."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formatrix as fx
from formatrix.exceptions import FormatrixTypeError, GraphError
from formatrix.geometry import distances

from strategies import SETTINGS, formations, graphs, seeds


# --- incidence matrix ---------------------------------------------------------------------

@SETTINGS
@given(formations())
def test_incidence_columns_sum_to_zero_and_follow_the_sign_convention(f):
    g = f.graph
    D = fx.incidence_matrix(g.n, g.edges)
    assert D.shape == (g.n, g.m)
    np.testing.assert_array_equal(D.sum(axis=0), np.zeros(g.m))
    k = np.arange(g.m)
    # D[i, k] = -1 at the positive end i, +1 at the negative end j, two non-zeros per column
    np.testing.assert_array_equal(D[g.tails, k], -np.ones(g.m))
    np.testing.assert_array_equal(D[g.heads, k], np.ones(g.m))
    np.testing.assert_array_equal(np.count_nonzero(D, axis=0), np.full(g.m, 2))
    np.testing.assert_array_equal(g.incidence(), D)


@SETTINGS
@given(formations())
def test_sparse_incidence_equals_dense(f):
    g = f.graph
    S = fx.incidence_sparse(g.n, g.edges)
    assert S.shape == (g.n, g.m)
    assert S.nnz == 2 * g.m
    np.testing.assert_array_equal(S.toarray(), fx.incidence_matrix(g.n, g.edges))


@SETTINGS
@given(formations())
def test_incidence_gives_edge_vectors_r_j_minus_r_i(f):
    """(D^T kron I_d) r stacks dr_k = r_j - r_i (the D definition wins over the paper's prose)."""
    g = f.graph
    D = fx.incidence_matrix(g.n, g.edges)
    dr = (np.kron(D.T, np.eye(f.d)) @ f.r).reshape(g.m, f.d)
    np.testing.assert_allclose(dr, f.positions[g.heads] - f.positions[g.tails], atol=1e-12)
    np.testing.assert_allclose(dr, fx.edge_vectors(f.positions, g.edges), atol=1e-12)
    # D^T 1 = 0: translations do not change any edge vector
    np.testing.assert_allclose(D.T @ np.ones(g.n), 0.0)


@SETTINGS
@given(graphs(min_n=2, max_n=12))
def test_rank_of_incidence_of_a_connected_graph_is_n_minus_1(g):
    assert np.linalg.matrix_rank(g.incidence()) == g.n - 1


# --- families -----------------------------------------------------------------------------

@pytest.mark.parametrize("n", [2, 3, 4, 6, 9])
def test_complete_graph_edges_are_lexicographic(n):
    g = fx.complete_graph(n)
    want = [[i, j] for i in range(n) for j in range(i + 1, n)]
    assert g.edges.tolist() == want
    assert g.m == n * (n - 1) // 2
    assert all(i < j for i, j in g.edges.tolist())


@pytest.mark.parametrize("rows,cols", [(1, 2), (1, 5), (2, 2), (2, 3), (3, 3), (3, 4), (4, 3), (5, 6)])
def test_triangular_lattice_edge_count_and_lengths(rows, cols):
    spacing = 0.7
    g, pos = fx.triangular_lattice(rows, cols, spacing=spacing)
    assert g.n == rows * cols
    assert pos.shape == (rows * cols, 2)
    assert g.m == 3 * rows * cols - 2 * (rows + cols) + 1
    np.testing.assert_allclose(distances(pos, g.edges), spacing, rtol=1e-12)
    # every nearest pair at distance `spacing` is coupled (no lattice edge is missing)
    dist = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
    close = {(i, j) for i, j in zip(*np.nonzero(np.isclose(dist, spacing))) if i < j}
    assert close == {tuple(sorted(e)) for e in g.edges.tolist()}


def test_triangular_lattice_rejects_too_small_patch():
    with pytest.raises(GraphError, match="at least 2 agents"):
        fx.triangular_lattice(1, 1)
    with pytest.raises(GraphError, match="rows, cols >= 1"):
        fx.triangular_lattice(0, 3)


@SETTINGS
@given(st.integers(2, 30), seeds)
def test_henneberg_graph_is_minimally_rigid(n, seed):
    g = fx.henneberg_graph(n, np.random.default_rng(seed))
    assert g.n == n
    assert g.m == 2 * n - 3
    assert fx.is_minimally_rigid(g)
    assert fx.is_rigid(g)


def test_henneberg_graph_is_reproducible_from_a_seed():
    a = fx.henneberg_graph(12, 7)
    b = fx.henneberg_graph(12, np.random.default_rng(7))
    np.testing.assert_array_equal(a.edges, b.edges)


# --- networkx round trip ------------------------------------------------------------------

@SETTINGS
@given(formations())
def test_networkx_round_trip_preserves_edge_order_and_orientation(f):
    g = f.graph
    back = fx.from_networkx(g.to_networkx())
    assert back.n == g.n
    np.testing.assert_array_equal(back.edges, g.edges)
    np.testing.assert_array_equal(back.incidence(), g.incidence())


def test_networkx_round_trip_keeps_names():
    g = fx.Graph(3, [(2, 0), (1, 2)], names=["a", "b", "c"])
    back = fx.from_networkx(g.to_networkx())
    assert back.names == ("a", "b", "c")
    assert back.edges.tolist() == [[2, 0], [1, 2]]


def test_from_networkx_relabels_nodes_and_keeps_labels_as_names():
    h = nx.Graph()
    h.add_edges_from([("x", "y"), ("y", "z"), ("x", "z")])
    g = fx.from_networkx(h)
    assert g.n == 3 and g.m == 3
    assert g.names == ("x", "y", "z")
    assert g.edges.tolist() == [[0, 1], [0, 2], [1, 2]]


def test_from_networkx_rejects_non_graphs():
    with pytest.raises(FormatrixTypeError, match="networkx.Graph"):
        fx.from_networkx([(0, 1)])


# --- errors -------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "n,edges,message",
    [
        (3, [(0, 1), (1, 1)], "self-loop"),
        (3, [(0, 1), (1, 2), (0, 1)], "twice"),
        (3, [(0, 1), (1, 2), (1, 0)], "twice"),  # the reversed pair is the same coupling
        (3, [(0, 1), (1, 3)], "refers to agent 3, but there are 3 agents"),
        (3, [(0, 1), (-1, 2)], "refers to agent -1"),
        (4, [(0, 1), (2, 3)], "disconnected"),
        (3, [(0, 1)], "disconnected"),
        (1, [], "at least 2 agents"),
        (0, [], "at least 2 agents"),
        (3, [(0, 1, 2)], r"shape \(m, 2\)"),
    ],
)
def test_graph_rejects_malformed_input_with_a_named_problem(n, edges, message):
    with pytest.raises(GraphError, match=message):
        fx.Graph(n, edges)


def test_duplicate_message_names_the_agents_and_positions():
    with pytest.raises(GraphError) as info:
        fx.Graph(3, [(0, 1), (1, 2), (2, 1)])
    msg = str(info.value)
    assert "agents 1 and 2" in msg and "positions 1 and 2" in msg


def test_duplicate_message_when_the_pair_is_not_the_first_in_sorted_order():
    # (0, 1) sorts before the duplicated (0, 2): the message must still name (0, 2), not crash
    with pytest.raises(GraphError) as info:
        fx.Graph(3, [(0, 1), (0, 2), (2, 0), (1, 2)])
    msg = str(info.value)
    assert "agents 0 and 2" in msg and "positions 1 and 2" in msg


def test_graph_errors_are_value_errors():
    with pytest.raises(ValueError):
        fx.Graph(3, [(0, 0), (1, 2)])


def test_graph_rejects_non_integer_input():
    with pytest.raises(FormatrixTypeError):
        fx.Graph(2.5, [(0, 1)])
    with pytest.raises(FormatrixTypeError):
        fx.Graph(2, [(0, 0.5)])
    with pytest.raises(FormatrixTypeError):
        fx.Graph(2, "01")


def test_disconnected_graph_allowed_only_on_request():
    g = fx.Graph(4, [(0, 1), (2, 3)], allow_disconnected=True)
    assert g.m == 2


def test_graph_names_must_match_agents():
    with pytest.raises(GraphError, match="one name per agent"):
        fx.Graph(3, [(0, 1), (1, 2)], names=["a", "b"])
    with pytest.raises(GraphError, match="distinct"):
        fx.Graph(3, [(0, 1), (1, 2)], names=["a", "a", "b"])


def test_edges_are_read_only():
    g = fx.complete_graph(3)
    with pytest.raises(ValueError):
        g.edges[0, 0] = 2
