"""The discrete-gradient integrator: the energy balance of every step, its order, agreement with
DOP853, and what it refuses."""

import dataclasses

import numpy as np
import pytest

import formatrix as fx
from formatrix.simulation.discrete_gradient import DiscreteGradient


def _point_masses(name, t_end):
    """A paper scenario with its robots replaced by point masses of the same translational mass."""
    return fx.load_scenario(name).problem.as_point_masses(t_end=t_end)


def _solver(problem, **kw):
    cl = problem.closed_loop
    y0 = problem.y0()
    return DiscreteGradient(lambda t, y: cl.rhs(t, y), 0.0, y0, problem.t_end, closed_loop=cl, **kw)


@pytest.mark.parametrize("name", ["paper-leader", "paper-position", "paper-position-no-omega"])
def test_energy_change_of_every_step_is_dissipation_plus_supply(name):
    # 0.25 s: 265-350 steps, W moves by 17-47 J; the largest residual is that of the first, fast steps:
    # the same to the last digit over 0.25, 0.5, 1 and 2 s (1 s: 540-740 steps, 2.5x the CPU)
    problem = _point_masses(name, 0.25)
    s = _solver(problem, rtol=1e-6, atol=1e-8)
    W0 = s._energy(s.y)
    while s.status == "running":
        s.step()
    assert s.status == "finished" and len(s.energy_residuals) > 50
    # W moves by joules over the run (dissipation and supply are real) ...
    assert abs(s._energy(s.y) - W0) > 1.0
    # ... and every step's change equals h (supplied - dissipated) to rounding
    assert s.energy_residual_max <= 1e-10


def test_runs_through_simulate_and_agrees_with_dop853():
    # 1.25 s: the two runs 4.2e-7 m apart at most, the same largest energy residual and power balance as
    # over 2.5 s (4.3e-7 m there): the difference is made in the first, fast second
    problem = _point_masses("paper-leader", 1.25)
    ref = fx.simulate(problem, method="DOP853", rtol=1e-11, atol=1e-12)
    dg = fx.simulate(problem, method="discrete-gradient", rtol=1e-7, atol=1e-9)
    assert dg.success and dg.solver_stats["method"] == "discrete-gradient"
    assert dg.solver_stats["energy_residual_max"] <= 1e-10
    assert np.max(np.abs(dg.positions - ref.positions)) < 1e-5
    # the run's own pH power balance diagnostic is unaffected by the integrator
    assert np.max(np.abs(dg.power_balance_residual)) < 1e-8


def test_second_order_at_fixed_steps():
    # a pair of point masses, quadratic ECB and damper: halving h divides the error by 4
    g = fx.Graph(2, [(0, 1)])
    law = fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=4.0), damping=0.5)
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=2), formation=law)
    start = fx.InitialState(positions=[[0.0, 0.0], [1.6, 0.3]], velocities=[[0.1, 0.0], [0.0, -0.2]])
    problem = fx.Problem(closed_loop=loop, initial=start, t_end=2.0)
    exact = fx.simulate(problem, rtol=1e-12, atol=1e-13).positions[-1]
    errs = []
    for h in (0.02, 0.01, 0.005):
        s = _solver(problem, rtol=1e3, atol=1e3, max_step=h, first_step=h)
        while s.status == "running":
            s.step()
        errs.append(np.max(np.abs(s.y[:4].reshape(2, 2) - exact)))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((3.6 < ratios) & (ratios < 4.4)), (errs, ratios)


def test_omni_robots_keep_the_translational_balance():
    pr = fx.load_scenario("paper-leader").problem
    problem = dataclasses.replace(pr, t_end=0.25)      # 250 steps; the largest residual as over 1 s (514 steps)
    s = _solver(problem, rtol=1e-6, atol=1e-8)
    while s.status == "running":
        s.step()
    assert s.status == "finished" and s.energy_residual_max <= 1e-10


def test_refuses_what_it_does_not_cover():
    pr = _point_masses("paper-leader", 1.0)
    cl = pr.closed_loop
    dyn = dataclasses.replace(cl, formation=dataclasses.replace(cl.formation, dynamic=True))
    with pytest.raises(fx.FormatrixValueError, match="static formation law"):
        _solver(dataclasses.replace(pr, closed_loop=dyn))
    with pytest.raises(fx.FormatrixValueError, match="takes no options"):
        _solver(pr, jac=None)
    with pytest.raises(fx.FormatrixValueError, match="discrete-gradient"):
        fx.SolverOptions(method="discrete-gradien")


def test_as_point_masses_keeps_the_translational_motion():
    # omni bases under inverse dynamics move their centres exactly as point masses of mass m
    pr = dataclasses.replace(fx.load_scenario("paper-leader").problem, t_end=2.0)
    omni = fx.simulate(pr, rtol=1e-10, atol=1e-12)
    pm = fx.simulate(pr.as_point_masses(), rtol=1e-10, atol=1e-12)
    assert pm.dataset.attrs["plant"] == "point_mass"
    assert np.max(np.abs(omni.positions - pm.positions)) < 1e-7
