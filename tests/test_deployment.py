"""The sampled-data controller: convergence to the continuous law, saturation, loss, seeds, errors."""

import dataclasses

import numpy as np
import pytest

import formatrix as fx


@pytest.fixture(scope="module")
def problem():
    return dataclasses.replace(fx.load_scenario("paper-leader").problem, t_end=3.0)


@pytest.fixture(scope="module")
def continuous(problem):
    return fx.simulate(problem)


def test_an_ideal_sampled_loop_converges_to_the_continuous_one_at_first_order(problem, continuous):
    errs = []
    for rate in (50.0, 100.0, 200.0):
        res = fx.simulate(dataclasses.replace(problem, deployment=fx.Deployment(rate=rate)))
        assert res.success
        errs.append(np.max(np.abs(res.positions - continuous.positions)))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert errs[-1] < 5e-3 and np.all((1.7 < ratios) & (ratios < 2.3)), (errs, ratios)   # zero-order hold: O(h)


def test_saturation_holds_and_every_draw_comes_from_the_seed(problem):
    dep = fx.Deployment(rate=50.0, delay=0.03, noise_position=0.01, noise_velocity=0.01, noise_angle_deg=0.5,
                        loss=0.2, saturation=0.05, seed=7)
    a = fx.simulate(dataclasses.replace(problem, deployment=dep))
    b = fx.simulate(dataclasses.replace(problem, deployment=dep))
    c = fx.simulate(dataclasses.replace(problem, deployment=dataclasses.replace(dep, seed=8)))
    u = a.dataset["sampled_commands"].values
    assert np.max(np.abs(u)) <= 0.05 and np.max(np.abs(u)) == pytest.approx(0.05)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert np.max(np.abs(a.positions - c.positions)) > 1e-6
    # commands are held: with a 50 Hz controller they change at most at the sample instants (+ delay)
    changes = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=(1, 2)))
    assert changes.size <= int(3.0 * 50) + 1
    assert a.solver_stats["deployment"]["loss"] == 0.2


def test_the_figure_draws_the_held_commands(problem, tmp_path):
    res = fx.simulate(dataclasses.replace(problem, deployment=fx.Deployment(rate=20.0, saturation=0.05)))
    from formatrix.plots import write_figures

    paths = write_figures(res, tmp_path)
    assert any(p.endswith("sampled_commands.png") for p in paths)


def test_bad_deployments_are_named(problem):
    with pytest.raises(fx.FormatrixValueError, match="rate"):
        fx.Deployment(rate=0.0)
    with pytest.raises(fx.FormatrixValueError, match=r"`loss` must be a probability in \[0, 1\)"):
        fx.Deployment(rate=10.0, loss=1.0)
    with pytest.raises(fx.FormatrixValueError, match="delay"):
        fx.Deployment(rate=10.0, delay=-0.1)
    with pytest.raises(fx.FormatrixValueError, match="runs on the numpy engine"):
        fx.simulate(dataclasses.replace(problem, deployment=fx.Deployment(rate=10.0)), engine="jax")
    with pytest.raises(fx.ScenarioError, match=r"\[deployment\] needs `rate`"):
        fx.load_scenario("paper-leader", overrides={"deployment": {"delay": 0.1}})
    with pytest.raises(fx.ScenarioError, match=r"\[deployment\]: `loss`"):
        fx.load_scenario("paper-leader", overrides={"deployment": {"rate": 10, "loss": 2}})
    sc = fx.load_scenario("paper-leader", overrides={"deployment": {"rate": 25, "delay": 0.01, "seed": 3}})
    assert sc.problem.deployment == fx.Deployment(rate=25.0, delay=0.01, seed=3)


def test_the_dynamic_law_sampled_converges_to_the_continuous_one():
    pr = fx.load_scenario("paper-leader").problem.as_point_masses(t_end=1.0)
    cl = pr.closed_loop
    pr = dataclasses.replace(pr, closed_loop=dataclasses.replace(cl, formation=dataclasses.replace(cl.formation, dynamic=True)))
    cont = fx.simulate(pr)
    errs, zerrs = [], []
    for rate in (50.0, 100.0):
        res = fx.simulate(dataclasses.replace(pr, deployment=fx.Deployment(rate=rate)))
        assert res.success
        errs.append(np.max(np.abs(res.positions - cont.positions)))
        # the controller's zt (held between samples) follows the continuous law's state
        zerrs.append(np.max(np.abs(res.dataset["controller_zt"].values[-1] - cont.dataset["controller_zt"].values[-1])))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert errs[-1] < 1e-2 and np.all((1.7 < ratios) & (ratios < 2.3)), (errs, ratios)   # zero-order hold: O(h)
    assert zerrs[-1] < zerrs[0] < 1e-2, zerrs


def _limited(problem, limit):
    """``problem`` with omni bases whose motors deliver at most ``limit`` [N m]."""
    p = problem.closed_loop.plant
    robot = fx.OmniRobot(base_mass=p.base_mass, arm=p.arm, wheel_radius=p.wheel_radius, base_inertia=p.base_inertia,
                         wheel_inertia=p.wheel_inertia, max_wheel_torque=limit, n=p.n)
    return dataclasses.replace(problem, closed_loop=dataclasses.replace(problem.closed_loop, plant=robot))


def test_saturation_defaults_to_the_robot_models_limit(problem):
    limited = _limited(problem, 0.05)
    # the plant delivers at most its limit: its motion under any torques is that under the clipped ones
    rng = np.random.default_rng(3)
    phi, w, v = rng.uniform(-3, 3, 6), rng.normal(size=6), rng.normal(size=(6, 2))
    tau = rng.normal(scale=0.2, size=(6, 3))
    got = limited.closed_loop.plant.dynamics(phi, v, w, tau)
    want = problem.closed_loop.plant.dynamics(phi, v, w, np.clip(tau, -0.05, 0.05))
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    res = fx.simulate(dataclasses.replace(limited, t_end=1.0, deployment=fx.Deployment(rate=50.0)))
    u = res.dataset["sampled_commands"].values
    assert np.max(np.abs(u)) == pytest.approx(0.05)          # the paper team's first commands exceed it
    assert res.solver_stats["deployment"]["saturation"] == 0.05
    # an explicit saturation takes precedence over the model's limit
    res = fx.simulate(dataclasses.replace(limited, t_end=0.2, deployment=fx.Deployment(rate=50.0, saturation=0.02)))
    assert np.max(np.abs(res.dataset["sampled_commands"].values)) == pytest.approx(0.02)
    with pytest.raises(fx.FormatrixValueError, match=r"`max_wheel_torque` must be > 0 N m"):
        _limited(problem, -1.0)
