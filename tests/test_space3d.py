"""Leader and position control in space (issue 12 items 2, 3, 5): the 6-row leader matrix A(r),
T(r) = [F; A] square and nonsingular at the target (the 3D analogue of Proposition 3, see
``docs/leader3d.md``), its singular cases, position control against a VRS with an attitude, the
helix reference, and the built-in point-mass scenarios ``space-octahedron-leader`` and
``space-cube-position``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import formatrix as fx
from formatrix._literal import LiteralModel
from formatrix.analysis import summary
from formatrix.exceptions import DegenerateConfigurationError, FormatrixValueError, GraphError, RigidityError, ScenarioError
from formatrix.geometry import place_shape

from strategies import FEW, SETTINGS, numerical_jacobian, random_positions, seeds

SPACE = ("space-octahedron-leader", "space-cube-position")


def angles_oracle(r, L, j, k):
    """(azimuth, elevation, twist) written from the definition, without the library's helper:
    the twist is the angle of (r_k - r_L) projected on the plane normal to e = r_L - r_j, from the
    horizontal normal e_psi = z x e / |z x e| towards e_theta = e x e_psi / |e|."""
    e = r[L] - r[j]
    psi = math.atan2(e[1], e[0])
    theta = math.atan2(e[2], math.hypot(e[0], e[1]))
    e_hat = e / np.linalg.norm(e)
    e_psi = np.cross([0.0, 0.0, 1.0], e_hat)
    e_psi /= np.linalg.norm(e_psi)
    e_theta = np.cross(e_hat, e_psi)
    w = r[k] - r[L]
    return np.array([psi, theta, math.atan2(w @ e_theta, w @ e_psi)])


# --- the leader matrix in space --------------------------------------------------------------

@SETTINGS
@given(seeds, st.integers(3, 8))
def test_leader_matrix_in_space_is_the_jacobian_of_the_leader_coordinates(seed, n):
    """adot = A(r) rdot: A's six rows are the gradients of (r_L, psi, theta, gamma)."""
    rng = np.random.default_rng(seed)
    r = random_positions(rng, n, 3, min_separation=0.5)
    L, j, k = rng.choice(n, size=3, replace=False).tolist()
    A = fx.leader_matrix(r, L, j, k)
    assert A.shape == (6, 3 * n)
    np.testing.assert_allclose(fx.leader_attitude(r, L, j, k), angles_oracle(r, L, j, k), atol=1e-12)

    def a_of(x):
        x = x.reshape(n, 3)
        return np.r_[x[L], angles_oracle(x, L, j, k)]

    np.testing.assert_allclose(A, numerical_jacobian(a_of, r.ravel()), atol=2e-6)
    # the angles do not change under a translation of the team: their rows sum to zero per axis
    np.testing.assert_allclose(A[3:].reshape(3, n, 3).sum(axis=1), 0.0, atol=1e-12)


@FEW
@given(seeds, st.integers(4, 9))
def test_T_is_square_and_nonsingular_for_3d_henneberg_graphs_at_random_placements(seed, n):
    """Proposition 3 in space: m = 3n - 6 and rank T(r) = 3n at generic positions, any leader edge."""
    rng = np.random.default_rng(seed)
    g = fx.henneberg_graph(n, rng, d=3)
    r = random_positions(rng, n, 3, min_separation=0.5)
    L, j = (int(v) for v in g.edges[rng.integers(g.m)])
    k = int(rng.choice([v for v in range(n) if v not in (L, j)]))
    T = fx.transformation_matrix(r, g.edges, L, j, k)
    assert T.shape == (3 * n, 3 * n)
    assert np.linalg.matrix_rank(T) == 3 * n


def test_the_law_in_space_is_A_transpose_times_the_pi_term():
    """LeaderControl in space: adot = A(r) rdot and nu = A^T (K_Pa at' + K_Ia at), without forming A."""
    lc = _octahedron_leader(np.radians([170.0, 40.0, -140.0]))
    rng = np.random.default_rng(2)
    _, S = fx.polyhedron("octahedron", edge=1.5)
    r, v = S + 0.2 * rng.standard_normal(S.shape), rng.standard_normal(S.shape)
    A = fx.leader_matrix(r, 2, 0, 1)
    a, adot, dv, z2 = lc.state(r, v)
    np.testing.assert_allclose(adot, A @ v.ravel(), atol=1e-12)
    np.testing.assert_allclose(a[3:], fx.leader_attitude(r, 2, 0, 1), atol=1e-15)
    out = lc.evaluate(1.0, r, v)
    w = lc.KPa @ out["leader_error_rate"] + lc.KIa @ out["leader_error"]
    np.testing.assert_allclose(out["nu"].ravel(), A.T @ w, atol=1e-12)
    batch = lc.evaluate(np.array([1.0, 1.0]), np.stack([r, r]), np.stack([v, v]))
    np.testing.assert_allclose(batch["nu"][1], out["nu"], atol=1e-15)


@FEW
@given(seeds, st.sampled_from(["octahedron", "cube", "icosahedron"]))
def test_T_is_nonsingular_for_the_polyhedron_graphs_at_random_placements(seed, kind):
    rng = np.random.default_rng(seed)
    g, _ = fx.polyhedron(kind)
    r = random_positions(rng, g.n, 3, min_separation=0.5)
    L, j = (int(v) for v in g.edges[rng.integers(g.m)])
    k = int(rng.choice([v for v in range(g.n) if v not in (L, j)]))
    assert np.linalg.matrix_rank(fx.transformation_matrix(r, g.edges, L, j, k)) == 3 * g.n


@pytest.mark.parametrize("kind", ["octahedron", "cube", "icosahedron"])
def test_T_is_nonsingular_at_the_polyhedra_for_every_leader_edge(kind):
    """At the polyhedron itself (a special, symmetric placement), for every leader edge and a third
    agent off its line, turned to a generic attitude (the vertical axis is special for A)."""
    g, S = fx.polyhedron(kind, edge=1.5)
    for L, j in g.edges.tolist():
        k = next(v for v in range(g.n) if v not in (L, j)
                 and np.linalg.norm(np.cross(S[v] - S[L], S[L] - S[j])) > 1e-6)
        placed = place_shape(S, L, j, [0.3, -0.2, 2.0, 0.4, 0.3, -1.0], third=k)
        T = fx.transformation_matrix(placed, g.edges, L, j, k)
        assert T.shape == (3 * g.n, 3 * g.n)
        assert np.linalg.matrix_rank(T) == 3 * g.n, (L, j, k)


def test_A_is_injective_on_the_rigid_motions_the_kernel_of_F():
    """Why T is nonsingular: A maps the 6 trivial motions (kernel of F at an infinitesimally rigid
    configuration) one to one onto the 6 leader coordinates."""
    g, S = fx.polyhedron("octahedron", edge=1.5)
    motions = fx.trivial_motions(S)                       # (6, 3n)
    assert np.allclose(fx.formation_matrix(S, g.edges) @ motions.T, 0.0, atol=1e-12)
    A = fx.leader_matrix(S, 2, 0, 1)
    assert np.linalg.matrix_rank(A @ motions.T) == 6


def test_place_shape_in_space_reaches_the_attitude_and_moves_rigidly():
    g, S = fx.polyhedron("cube", edge=1.5)
    a = np.array([1.0, 2.0, 3.0, 0.3, -0.4, 1.1])
    P = place_shape(S, 0, 1, a, third=2)
    np.testing.assert_allclose(P[0], a[:3], atol=1e-12)
    np.testing.assert_allclose(fx.leader_attitude(P, 0, 1, 2), a[3:], atol=1e-12)
    np.testing.assert_allclose(fx.distances(P, g.edges), fx.distances(S, g.edges), atol=1e-12)
    adot = np.array([0.1, -0.2, 0.3, 0.05, -0.07, 0.11])
    _, V = place_shape(S, 0, 1, a, adot, third=2)
    h = 1e-6
    fd = (place_shape(S, 0, 1, a + h * adot, third=2) - place_shape(S, 0, 1, a - h * adot, third=2)) / (2 * h)
    np.testing.assert_allclose(V, fd, atol=1e-8)
    # the frame of the angles: columns e_hat, the third agent's projection, their cross product
    R = fx.leader_frame(a[3:])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    e = P[0] - P[1]
    np.testing.assert_allclose(R[:, 0], e / np.linalg.norm(e), atol=1e-12)


# --- the singular cases -----------------------------------------------------------------------

def test_the_singular_configurations_of_the_spatial_leader_matrix_raise():
    with pytest.raises(DegenerateConfigurationError, match="vertical"):
        fx.leader_matrix([[0, 0, 1.0], [0, 0, 0], [1, 0, 0]], 0, 1, 2)
    with pytest.raises(DegenerateConfigurationError, match="line of the leader edge"):
        fx.leader_matrix([[1.0, 0, 0], [0, 0, 0], [2, 0, 0]], 0, 1, 2)
    with pytest.raises(FormatrixValueError, match="needs a `third` agent"):
        fx.leader_matrix(np.eye(3), 0, 1)
    with pytest.raises(FormatrixValueError, match="applies to the leader matrix in space"):
        fx.leader_matrix([[0, 0], [1, 0], [0, 1]], 0, 1, 2)
    with pytest.raises(GraphError, match="must differ"):
        fx.leader_matrix(np.eye(3), 0, 1, 1)


def _octahedron_leader(angles, third=1, target=True):
    g, S = fx.polyhedron("octahedron", edge=1.5)
    ref = fx.StackedReference(parts=(fx.ConstantReference(value=[0.0, 0.0, 3.0]), fx.ConstantReference(value=angles)))
    return fx.LeaderControl(graph=g, leader=2, neighbour=0, third=third, KPa=10.0, KIa=10.0, reference=ref,
                            target=S if target else None)


def test_a_target_near_a_singular_case_is_refused_at_load_time():
    ok = _octahedron_leader(np.radians([180.0, 45.0, -144.7]))
    assert ok.size == 6 and ok.dimension == 3
    with pytest.raises(RigidityError, match="within 1 deg of vertical"):
        _octahedron_leader(np.radians([180.0, 89.5, 0.0]))
    _octahedron_leader(np.radians([180.0, 88.0, 0.0]))      # 2 deg from vertical is allowed
    with pytest.raises(GraphError, match="must differ"):
        _octahedron_leader(np.radians([180.0, 45.0, 0.0]), third=0)
    # a third agent (nearly) on the line of the leader edge
    L, j, k = 0, 1, 2
    r = np.array([[0.0, 0, 0], [-1.0, 0, 0], [1.0, 0.005, 0], [0.0, 1.0, 0.3], [0.2, 0.3, 1.0]])
    edges = [(a, b) for a in range(5) for b in range(a + 1, 5) if (a, b) != (1, 2)]
    g = fx.Graph(n=5, edges=edges)
    assert fx.is_minimally_rigid(g, d=3)
    ref = fx.StackedReference(parts=(fx.ConstantReference(value=[0.0, 0.0, 1.0]),
                                     fx.ConstantReference(value=[0.2, 0.3, 0.1])))
    with pytest.raises(RigidityError, match="off the line of the leader edge"):
        fx.LeaderControl(graph=g, leader=L, neighbour=j, third=k, KPa=1.0, KIa=1.0, reference=ref, target=r)


def test_spatial_leader_control_needs_a_minimally_rigid_graph_in_space():
    g = fx.complete_graph(6)           # rigid with redundant edges in 3D (15 > 3n - 6 = 12)
    ref = fx.StackedReference(parts=(fx.ConstantReference(value=[0.0, 0.0, 3.0]),
                                     fx.ConstantReference(value=[0.1, 0.2, 0.3])))
    with pytest.raises(RigidityError, match="3n - 6 = 12 edges.*redundant"):
        fx.LeaderControl(graph=g, leader=0, neighbour=1, third=2, KPa=1.0, KIa=1.0, reference=ref)
    with pytest.raises(FormatrixValueError, match="6 components"):
        fx.LeaderControl(graph=fx.polyhedron("octahedron")[0], leader=2, neighbour=0, third=1, KPa=1.0, KIa=1.0,
                         reference=fx.ConstantReference(value=[0.0, 0.0, 1.0]))


# --- position control in space ----------------------------------------------------------------

def test_the_vrs_in_space_turns_about_z_after_its_constant_attitude_with_exact_derivatives():
    from scipy.spatial.transform import Rotation

    _, S = fx.polyhedron("cube", edge=1.5)
    R0 = Rotation.from_euler("xyz", [10.0, -20.0, 30.0], degrees=True).as_matrix()
    yaw = fx.WaypointSpline(times=[0.0, 5.0], points=[[0.0], [1.3]])
    frame = fx.HelixPath(center=(1.0, 2.0, 3.0), radius=2.0, turns=0.5, climb=1.0, duration=5.0)
    pc = fx.PositionControl(shape=S, masses=1.0, frame_position=frame, frame_angle=yaw, frame_rotation=R0,
                            KPs=5.0, KDs=10.0)
    t = 2.2
    r, v, a = pc.target(t)
    phi = yaw(t)[0][0]
    Rz = Rotation.from_euler("z", phi).as_matrix()
    np.testing.assert_allclose(r, frame(t)[0] + S @ (Rz @ R0).T, atol=1e-12)
    h = 1e-5
    np.testing.assert_allclose(v, (pc.target(t + h)[0] - pc.target(t - h)[0]) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(a, (pc.target(t + h)[1] - pc.target(t - h)[1]) / (2 * h), atol=1e-7)
    # the Lyapunov matrix of the error dynamics, Q (6n x 6n), solves H^T Q + Q H = -P
    Q, H = pc.Q_matrix(), pc.H_matrix()
    assert Q.shape == (48, 48)
    np.testing.assert_allclose(H.T @ Q + Q @ H, -np.eye(48), atol=1e-10)
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    with pytest.raises(FormatrixValueError, match="rotation matrix"):
        fx.PositionControl(shape=S, masses=1.0, frame_position=frame, frame_rotation=2 * R0, KPs=5.0, KDs=10.0)
    with pytest.raises(FormatrixValueError, match="3 components"):
        fx.PositionControl(shape=S, masses=1.0, frame_position=fx.PaperPath(), KPs=5.0, KDs=10.0)


@SETTINGS
@given(st.floats(0.0, 12.0))
def test_the_helix_derivatives_are_exact(t):
    h = fx.HelixPath(center=(1.0, -1.0, 2.0), radius=3.0, turns=1.5, climb=4.0, phase_deg=30.0, duration=10.0)
    p, v, a = h(t)
    assert abs(np.hypot(p[0] - 1.0, p[1] + 1.0) - 3.0) < 1e-12
    eps = 1e-6
    if eps < t < 10.0 - eps:
        np.testing.assert_allclose(v, (h(t + eps)[0] - h(t - eps)[0]) / (2 * eps), atol=1e-6)
        np.testing.assert_allclose(a, (h(t + eps)[1] - h(t - eps)[1]) / (2 * eps), atol=1e-6)
    np.testing.assert_allclose(h(np.array([t, t]))[0][1], p)


# --- the closed loops -------------------------------------------------------------------------

@pytest.mark.parametrize("name", SPACE)
def test_space_scenarios_match_the_literal_oracle(name):
    """The vectorised law (one sample and a batch) is the dense ``A^T (...)`` / ``M r*'' + ...`` of the oracle."""
    problem = fx.load_scenario(name).problem
    cl = problem.closed_loop
    lit = LiteralModel(cl)
    rng = np.random.default_rng(1)
    y0 = problem.y0()
    Y = y0 + 0.05 * rng.standard_normal((3, y0.size))
    T = np.array([0.0, 3.0, 17.0])
    batch = cl.rhs(T, Y)
    for k in range(3):
        np.testing.assert_allclose(cl.rhs(T[k], Y[k]), lit.rhs(T[k], Y[k]), rtol=1e-11, atol=1e-11)
        np.testing.assert_array_equal(batch[k], cl.rhs(T[k], Y[k]))


def test_leader_control_in_space_converges_and_V_decreases():
    """From the built-in loose cluster near the ground, with the reference held at the helix's start."""
    sc = fx.load_scenario("space-octahedron-leader", overrides={
        "simulation": {"t_end": 12.0, "rtol": 1e-5, "atol": 1e-7, "output_dt": 0.1},
        "controller": {"leader": {"reference": {"turns": 0.0, "climb": 0.0}}}})
    res = fx.simulate(sc)
    s = summary(res)
    assert res.status == "success"
    assert s["final_formation_error"] < 1e-2 and s["final_max_abs_distance_error"] < 1e-2
    assert s["min_pair_distance"] > 0.5
    V = res.lyapunov
    assert np.all(np.diff(V) <= 1e-6 * V[0]) and V[-1] < 1e-3 * V[0]


def test_position_control_in_space_converges_and_Vp_decreases():
    sc = fx.load_scenario("space-cube-position", overrides={"simulation": {"t_end": 8.0, "rtol": 1e-5, "atol": 1e-7,
                                                                              "output_dt": 0.1}})
    res = fx.simulate(sc)
    s = summary(res)
    assert res.status == "success"
    assert s["final_position_error_norm"] < 1e-3 and s["min_pair_distance"] > 1.0
    V = res.lyapunov
    assert np.all(np.diff(V) <= 1e-9 * V[0]) and V[-1] < 1e-6 * V[0]
    # the VRS's attitude (roll 10, yaw 30 deg) is what the team takes
    r_end = res.positions[-1]
    from scipy.spatial.transform import Rotation

    R0 = Rotation.from_euler("xyz", [10.0, 0.0, 30.0], degrees=True).as_matrix()
    _, S = fx.polyhedron("cube", edge=1.5)
    np.testing.assert_allclose(r_end - r_end.mean(axis=0), S @ R0.T, atol=1e-3)


def test_jax_engine_equals_numpy_on_a_space_scenario():
    pytest.importorskip("jax")
    import jax
    import jax.numpy as jnp

    from formatrix.engines import jax_engine

    sc = fx.load_scenario("space-octahedron-leader", overrides={"simulation": {"t_end": 0.5}})
    a, b = fx.simulate(sc), fx.simulate(sc, engine="jax")
    assert a.status == b.status == "success" and a.solver_stats["nsteps"] == b.solver_stats["nsteps"]
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9)
    # position control in space: the traced vector field is the numpy one
    problem = fx.load_scenario("space-cube-position").problem
    cl = problem.closed_loop
    y = problem.y0() + 0.01
    out = np.asarray(jax.jit(jax_engine.vector_field)(cl, 2.0, jnp.asarray(y)))
    np.testing.assert_allclose(out, cl.rhs(2.0, y), rtol=1e-10, atol=1e-10)


# --- scenario keys ----------------------------------------------------------------------------

def test_the_attitude_targets_default_to_the_shape_and_are_validated():
    cl = fx.load_scenario("space-octahedron-leader").problem.closed_loop
    att = cl.external.reference(0.0)[0][3:]
    np.testing.assert_allclose(np.degrees(att), [180.0, 45.0, np.degrees(fx.leader_attitude(
        np.asarray(cl.external.target), 2, 0, 1)[2])], atol=1e-9)
    given = fx.load_scenario("space-octahedron-leader", overrides={"controller": {"leader": {
        "azimuth_deg": 90.0, "elevation_deg": 30.0, "twist_deg": 10.0}}}).problem.closed_loop
    np.testing.assert_allclose(np.degrees(given.external.reference(0.0)[0][3:]), [90.0, 30.0, 10.0])
    for key, value, match in (("elevation_deg", 90.0, "strictly between -90 and 90"),
                              ("elevation_deg", 89.5, "within 1 deg of vertical"),
                              ("twist_deg", 400.0, "between -360 and 360"),
                              ("angle_deg", 60.0, "in space give azimuth_deg"),
                              ("third", "top", "must differ")):
        with pytest.raises((ScenarioError, RigidityError), match=match):
            fx.load_scenario("space-octahedron-leader", overrides={"controller": {"leader": {key: value}}})


@pytest.mark.parametrize("name", SPACE)
def test_space_scenarios_are_listed_and_spatial(name):
    assert name in fx.list_scenarios()
    sc = fx.load_scenario(name)
    assert sc.problem.closed_loop.plant.d == 3
    # the TOML round trip of every built-in (these included) is tests/test_fuzz.py's
    assert sc.typed_config.agents.model == "point_mass"


# --- figures, animation and claims in space ---------------------------------------------------

@pytest.fixture(scope="module")
def space_runs():
    """Short runs of both spatial scenarios (2 s, coarse output)."""
    ov = {"simulation": {"t_end": 2.0, "rtol": 1e-5, "atol": 1e-7, "output_dt": 0.1}, "outputs": {"snapshots": [0.0, 2.0]}}
    return {name: fx.simulate(fx.load_scenario(name, overrides=ov)) for name in SPACE}


def test_space_figures_are_written(space_runs, tmp_path):
    from PIL import Image

    from formatrix.plots import write_figures

    res = space_runs["space-octahedron-leader"]
    paths = write_figures(res, tmp_path, dpi=40)
    names = [p.rsplit("/", 1)[1] for p in paths]
    assert "altitude.png" in names and "space_t=0s.png" in names and "space_t=2s.png" in names
    assert not any(n.startswith("plane_t=") for n in names)
    with Image.open(tmp_path / "space_t=2s.png") as im:
        assert im.size[0] > im.size[1]            # the 3D view and its projections side by side


def test_space_figure_draws_the_team_where_it_is(space_runs):
    from formatrix.plots3d import plot_altitude, plot_space

    res = space_runs["space-cube-position"]
    fig = plot_space(res, 2.0)
    ax3, top, side = fig.axes[:3]
    k = res.at(2.0)
    bodies = [ln for ln in ax3.get_lines() if ln.get_marker() == "o" and not isinstance(ln.get_markerfacecolor(), str)]
    got = np.array([np.asarray(ln.get_data_3d()).ravel() for ln in bodies])
    np.testing.assert_allclose(got, res.positions[k], atol=1e-12)
    assert (top.get_xlabel(), top.get_ylabel(), side.get_ylabel()) == ("$x$ [m]", "$y$ [m]", "$z$ [m]")
    alt = plot_altitude(res).axes[0]
    np.testing.assert_array_equal(alt.get_lines()[0].get_ydata(), res.positions[:, 0, 2])
    with pytest.raises(FormatrixValueError, match="d = 3"):
        plot_space(fx.simulate(fx.load_scenario("paper-leader", overrides={"simulation": {"t_end": 0.2}})), 0.1)


def test_space_animation_is_written(space_runs, tmp_path):
    from PIL import Image

    from formatrix.animation import frame_indices, write_animation

    res = space_runs["space-octahedron-leader"]
    path = write_animation(res, tmp_path / "space.gif", fps=4, duration=1.0, dpi=30)
    with Image.open(path) as im:
        assert im.n_frames == frame_indices(res.t, fps=4, duration=1.0).size


def test_space_claims_table(space_runs):
    from formatrix.report import paper_claims

    rows = paper_claims("space-cube-position", space_runs["space-cube-position"])
    assert [r.claim for r in rows] == ["the team converges to the VRS points r* in space",
                                       "the distances between agents reach their desired values",
                                       "no two agents come close (min pair distance)"]
    assert rows[2].holds and not rows[0].holds          # 2 s is too short to converge to 1 mm
