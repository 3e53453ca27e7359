"""Scenario files: the built-ins encode docs/paper_scenarios.md exactly; validation names the key."""

import numpy as np
import pytest

import formatrix as fx
from formatrix.exceptions import ScenarioError
from formatrix.scenarios import scenario_from_dict
from paper_data import G1_EDGES, G1_EDGES_1BASED, Q0, SHAPE


def test_catalogue_lists_the_paper_scenarios():
    names = fx.list_scenarios()
    assert {"paper-leader", "paper-position", "paper-position-no-omega"} <= set(names)
    assert all(desc for desc in names.values())
    assert not any(n.startswith("_") for n in names)


@pytest.mark.parametrize("name", sorted(fx.list_scenarios()))
def test_every_builtin_scenario_smoke_runs(name):
    sc = fx.load_scenario(name, overrides={"simulation": {"t_end": 1.0}})
    res = fx.simulate(sc)
    assert res.success, res.message
    assert np.all(np.isfinite(res.positions))
    assert res.t[-1] == pytest.approx(1.0)


def test_paper_leader_encodes_the_page():
    sc = fx.load_scenario("paper-leader")
    pb = sc.problem
    cl = pb.closed_loop
    assert sc.graph.names == tuple("123456")
    assert sc.graph.edges.tolist() == G1_EDGES.tolist()
    np.testing.assert_allclose(cl.formation.z_star, 1.5)
    np.testing.assert_allclose(cl.formation.coupling.mu, 10.0)
    np.testing.assert_allclose(cl.formation.damping, 20.0)
    robot = cl.plant
    assert robot.translational_mass[0] == pytest.approx(1.531875)
    assert robot.rotational_inertia[0] == pytest.approx(0.0216 + 3 * 12.24e-6 * 0.04 / (2 * 0.024**2))
    np.testing.assert_allclose(sc.shape, SHAPE, atol=1e-15)
    ini = pb.initial
    np.testing.assert_array_equal(ini.positions, Q0[:, :2])
    np.testing.assert_allclose(ini.angles, [np.pi / 6, 0, np.pi / 4, np.pi / 2, 3 * np.pi / 2, np.pi / 4], rtol=1e-15)
    np.testing.assert_array_equal(ini.velocities, [[1 / 4, 1 / 13], [1 / 5, 1 / 5], [1 / 10, 3 / 20], [1 / 50, 1 / 70], [1 / 7, 1 / 5], [1 / 4, 1 / 30]])
    ext = cl.external
    assert (ext.leader, ext.neighbour) == (0, 1)
    np.testing.assert_array_equal(ext.KPa, 20 * np.eye(3))
    np.testing.assert_array_equal(ext.KIa, 20 * np.eye(3))
    a, _, _ = ext.reference(0.0)
    np.testing.assert_allclose(a, [-6, 5, np.pi / 3])
    np.testing.assert_allclose(ext.reference(50.0)[0][:2], [6, 1], atol=1e-12)
    np.testing.assert_allclose(cl.orientation.KP, 16.0)
    np.testing.assert_allclose(cl.orientation.KD, 8.0)
    assert pb.t_end == 80.0
    assert pb.snapshot_times == (2.5, 10.0, 30.0, 60.0)


def test_paper_position_encodes_the_page():
    sc = fx.load_scenario("paper-position")
    cl = sc.problem.closed_loop
    i, j = np.triu_indices(6, 1)
    assert sc.graph.edges.tolist() == np.column_stack([i, j]).tolist()
    vrs = SHAPE.copy()
    vrs[[3, 5]] = vrs[[5, 3]]
    np.testing.assert_allclose(sc.shape, vrs, atol=1e-15)
    np.testing.assert_allclose(cl.formation.z_star, fx.distances(vrs, sc.graph.edges))
    ext = cl.external
    np.testing.assert_array_equal(ext.KPs, np.full(12, 5.0))
    np.testing.assert_array_equal(ext.KDs, np.full(12, 10.0))
    assert (ext.rho, ext.eps) == (50.0, 0.1)
    np.testing.assert_allclose(ext.target(0.0)[0], vrs + [-6, 5])
    assert fx.load_scenario("paper-position-no-omega").problem.closed_loop.external.rho == 0.0
    assert sc.problem.snapshot_times == (4.0, 10.0, 30.0, 80.0)


def test_paper_path_derivatives_exact():
    p = fx.PaperPath()
    t = np.linspace(0.5, 79.5, 400)
    v, dv, ddv = p(t)
    h = 1e-5
    np.testing.assert_allclose(dv, (p(t + h)[0] - p(t - h)[0]) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(ddv, (p(t + h)[1] - p(t - h)[1]) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(p(np.array([0.0, 50.0, 80.0]))[0], [[-6, 5], [6, 1], [6, 1]], atol=1e-12)


def _doc():
    return {
        "name": "tiny", "agents": {"count": 3, "model": "point_mass", "mass": 1.0},
        "initial": {"positions": [[0, 0], [2, 0], [1, 2]]},
        "graph": {"edges": [[1, 2], [2, 3], [1, 3]]},
        "ecb": {"mu": 5.0, "damping": 2.0, "z_star": 1.0},
        "simulation": {"t_end": 1.0},
    }


def test_scenario_from_dict_runs():
    res = fx.simulate(scenario_from_dict(_doc()))
    assert res.success


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["ecb"].update(dampin=1.0), r"unknown key \[ecb\].'dampin' \(did you mean 'damping'\?\)"),
    (lambda d: d.update(simulaton={}), r"unknown key 'simulaton' \(did you mean 'simulation'\?\)"),
    (lambda d: d["ecb"].update(mu=-1.0), r"`mu` must be > 0"),
    (lambda d: d["ecb"].update(z_star=0.0), r"\[ecb\]: `z_star` must be > 0"),
    (lambda d: d["simulation"].update(t_end=0.0), r"`t_end` must be > 0"),
    (lambda d: d["graph"].update(edges=[[1, 2], [2, 7]]), r"refers to agent 7, which is not one of the 3 agents \(1, 2, 3\)"),
    (lambda d: d["graph"].update(edges=[[0, 1], [1, 2]]), r"refers to agent 0, which is not one of the 3 agents"),
    (lambda d: d["agents"].update(names=["A", "B", "C"], count=None) or d["agents"].pop("count"),
     r"\[graph\].edges\[0\]\[0\] refers to agent 1, which is not one of the 3 agents \(A, B, C\): agents are referred to "
     r"by name: \[agents\].names, or 1..n when the file gives no names; an integer stands for the name it spells"),
    (lambda d: d["graph"].update(edges=[[1, 2], [2, 2]]), r"self-loop"),
    (lambda d: d["graph"].update(edges=[[1, 2], [2, 1], [2, 3]]), r"twice"),
    (lambda d: d["initial"].update(positions=[[0, 0], [0, 0], [1, 2]]), r"coincide"),
    (lambda d: d["agents"].update(model="omnii"), r"did you mean 'omni'"),
    (lambda d: d["ecb"].update(mu="abc"), r"\[ecb\].mu must be a number"),
    (lambda d: d["initial"].update(velocities=[[0, 0]]), r"velocities must have 3 rows"),
])
def test_bad_scenarios_name_the_key(mutate, match):
    d = _doc()
    mutate(d)
    with pytest.raises(fx.FormatrixError, match=match):
        scenario_from_dict(d)


def test_extends_overrides_without_copy(tmp_path):
    f = tmp_path / "variant.toml"
    f.write_text('extends = "paper-position"\nname = "variant"\n[controller.position]\nrho = 20.0\n')
    sc = fx.load_scenario(str(f))
    assert sc.name == "variant"
    assert sc.problem.closed_loop.external.rho == 20.0
    assert sc.problem.closed_loop.external.eps == 0.1  # inherited


def test_extends_cycle_is_an_error(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ScenarioError, match="cycle"):
        fx.load_scenario(str(tmp_path / "a.toml"))


def test_z_star_contradicting_vrs_is_an_error():
    with pytest.raises(ScenarioError, match="contradicts"):
        fx.load_scenario("paper-position", overrides={"ecb": {"z_star": 1.5}})


def test_leader_needs_minimally_rigid_graph():
    with pytest.raises(fx.RigidityError, match="minimally rigid"):
        fx.load_scenario("paper-leader", overrides={"graph": {"edges": G1_EDGES_1BASED + [[1, 5]]},
                                                   "ecb": {"z_star": "shape"}})


def test_leader_edge_must_be_incident():
    with pytest.raises(fx.GraphError, match="not an edge of the graph"):
        fx.load_scenario("paper-leader", overrides={"controller": {"leader": {"neighbour": "6"}}})


def test_invalid_toml_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[agents\n")
    with pytest.raises(ScenarioError, match="invalid TOML"):
        fx.load_scenario(str(f))


def test_ecb_override_mixes_hamiltonians():
    d = _doc()
    d["ecb"]["override"] = [{"edges": [[1, 2]], "hamiltonian": "quadratic", "stiffness": 3.0}]
    sc = scenario_from_dict(d)
    c = sc.problem.closed_loop.formation.coupling
    assert isinstance(c, fx.CompositeCoupling)
    np.testing.assert_allclose(c.force(np.array([0.5, 0.0, 0.0])), [1.5, 0.0, 0.0])
    assert fx.simulate(sc).success


def test_override_on_a_shape_scenario():
    sc = fx.load_scenario("paper-position", overrides={"ecb": {"override": [{"edges": [[1, 4]], "mu": 20.0}]}})
    c = sc.problem.closed_loop.formation.coupling
    np.testing.assert_allclose(c.z_star, fx.distances(sc.shape, sc.graph.edges))
    k = sc.graph.edges.tolist().index([0, 3])
    assert c.parts[0][1].mu[0] == 20.0 and list(c.parts[0][0]) == [k]
    assert all(np.all(p[1].mu == 10.0) for p in c.parts[1:])


def test_override_z_star_checked_against_shape():
    with pytest.raises(ScenarioError, match="contradicts"):
        fx.load_scenario("paper-leader", overrides={"ecb": {"override": [{"edges": [[1, 2]], "z_star": 1.0}]}})


def test_override_listing_an_edge_twice_is_an_error():
    with pytest.raises(ScenarioError, match=r"\[ecb\]: part 0 lists edge \d+ twice"):
        fx.load_scenario("paper-position", overrides={"ecb": {"override": [{"edges": [[1, 4], [4, 1]], "mu": 20.0}]}})


def test_omni_wheel_torque_limit_key_reaches_the_plant_and_round_trips():
    """``[agents].max_wheel_torque`` for omni bases: the plant's limit, kept by ``show --toml``."""
    import tomllib

    sc = fx.load_scenario("paper-leader", overrides={"agents": {"max_wheel_torque": 3.0}})
    assert np.all(sc.problem.closed_loop.plant.max_wheel_torque == 3.0)
    again = scenario_from_dict(tomllib.loads(sc.to_toml()))
    assert np.all(again.problem.closed_loop.plant.max_wheel_torque == 3.0)
