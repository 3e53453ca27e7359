"""Robots have bodies: contacts and near misses are measured between bodies (centre distance minus
the two radii), the radius defaults from the robot model, near misses are on by default; plane
snapshots default to the start, the quarter times and the end."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formatrix as fx
from formatrix.scenarios import scenario_from_dict
from formatrix.simulation.problem import NEAR_DISTANCE, min_body_gap


def _pair(radius=None, engine_ok=True, **kw):
    g = fx.Graph(2, [(0, 1)])
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=2),
                         formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=1.0), damping=0.0))
    ini = fx.InitialState(positions=[[0, 0], [2.0, 0.001]], velocities=[[1, 0], [-1, 0]])
    return fx.Problem(closed_loop=loop, initial=ini, t_end=3.0, collision_distance=0.05, body_radius=radius, **kw)


def test_bodies_touch_at_the_sum_of_the_radii():
    res = fx.simulate(_pair(radius=[0.2, 0.3]))
    assert res.status == "collision"
    # the run stops where the gap between the bodies is the collision distance: centres 0.2 + 0.3 + 0.05 apart
    assert res.min_pair_distance == pytest.approx(0.55, abs=1e-6)
    assert "gap between their bodies 0.05 m (centres 0.55 m apart, radii 0.2 and 0.3 m)" in res.message
    near = [e for e in res.events if e["kind"] == "near_miss"]
    assert near and near[0]["gap"] < NEAR_DISTANCE and near[0]["distance"] == pytest.approx(near[0]["gap"] + 0.5)
    # points (the point mass's default radius 0) meet at the collision distance between centres
    assert fx.simulate(_pair()).min_pair_distance == pytest.approx(0.05, abs=1e-6)


def test_jax_engine_measures_between_bodies_too():
    a, b = fx.simulate(_pair(radius=0.25)), fx.simulate(_pair(radius=0.25), engine="jax")
    assert a.status == b.status == "collision"
    assert a.t[-1] == pytest.approx(b.t[-1], abs=1e-6) and b.min_pair_distance == pytest.approx(0.55, abs=1e-6)
    with pytest.raises(fx.FormatrixValueError, match="the jax engine needs one body radius for the whole team"):
        fx.simulate(_pair(radius=[0.2, 0.3]), engine="jax")


def test_radius_defaults_from_the_robot_model_and_the_file():
    sc = fx.load_scenario("paper-leader")
    np.testing.assert_allclose(sc.problem.body_radius, 0.2 + 0.024)          # omni: arm L + wheel radius R
    assert sc.problem.near_distance == NEAR_DISTANCE                          # near misses on by default
    assert fx.load_scenario("lattice-position").problem.body_radius.tolist() == [0.0] * 20   # point masses
    assert fx.load_scenario("four-robots").problem.body_radius.tolist() == [0.2] * 4
    radii = fx.load_scenario("four-robots", overrides={"agents": {"radius": [0.1, 0.2, 0.3, 0.4]}}).problem.body_radius
    assert radii.tolist() == [0.1, 0.2, 0.3, 0.4]
    with pytest.raises(fx.ScenarioError, match=r"\[agents\].radius must be a number or a list of 4 numbers"):
        fx.load_scenario("four-robots", overrides={"agents": {"radius": [0.1, 0.2]}})
    with pytest.raises(fx.ScenarioError, match=r"\[agents\].radius must be >= 0 m"):
        fx.load_scenario("four-robots", overrides={"agents": {"radius": -0.1}})
    # bodies that overlap at the start are bad input, naming the bodies
    with pytest.raises(fx.DegenerateConfigurationError, match="between their bodies"):
        fx.load_scenario("four-robots", overrides={"agents": {"radius": 1.5}})


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 7).flatmap(lambda n: st.tuples(
    st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=n, max_size=n),
    st.lists(st.floats(0, 1), min_size=n, max_size=n))))
def test_min_body_gap_is_the_smallest_pair_gap(data):
    r, radii = np.array(data[0]), np.array(data[1])
    gap, i, j = min_body_gap(r, radii)
    brute = min(np.linalg.norm(r[a] - r[b]) - radii[a] - radii[b] for a in range(len(r)) for b in range(a + 1, len(r)))
    assert gap == pytest.approx(brute, abs=1e-12) and i < j
    assert gap == pytest.approx(np.linalg.norm(r[i] - r[j]) - radii[i] - radii[j], abs=1e-12)


def test_snapshots_default_to_start_quarters_and_end():
    doc = fx.load_scenario("four-robots").to_document()
    del doc["outputs"]["snapshots"]
    doc["simulation"]["t_end"] = 8.0
    assert scenario_from_dict(doc).problem.snapshot_times == (0.0, 2.0, 4.0, 6.0, 8.0)
    doc["outputs"]["snapshots"] = []          # an empty list: no plane figures
    assert scenario_from_dict(doc).problem.snapshot_times == ()
