"""Linearisation of the closed loop: analytic eigenvalues, exact vs checked Jacobians, the
StateSpace it returns, and predicted against measured decay on a lightly perturbed paper run."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import formatrix as fx
from formatrix.linearization import (convergence_summary, linearization, measured_convergence,
                                     predict_convergence, target_state)


def _pair(d, m, k, b, z=1.5):
    g = fx.Graph(2, [(0, 1)])
    law = fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=z, k=k), damping=b)
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=m, n=2, d=d), formation=law)
    shape = np.zeros((2, d))
    shape[1, 0] = z
    y = loop.initial_state(shape, np.zeros((2, d)))
    return loop, y


@settings(max_examples=15, deadline=None)
@given(d=st.sampled_from([2, 3]), m=st.floats(0.2, 5.0), k=st.floats(0.1, 50.0), b=st.floats(0.05, 20.0))
@example(d=2, m=0.2, k=0.1, b=0.2)          # critical damping: a double root (found by hypothesis)
def test_two_masses_one_quadratic_ecb_have_the_analytic_eigenvalues(d, m, k, b):
    # relative motion along the edge: (m/2) x'' + b x' + k x = 0; the rest are trivial motions
    loop, y = _pair(d, m, k, b)
    p = predict_convergence(loop, y, exact=False)
    expected = np.roots([m / 2, b, k])
    got = p.eigenvalues[np.abs(p.eigenvalues) > 1e-6 * np.max(np.abs(expected))]
    # the two modes of the edge: their sum and product (Vieta) are well conditioned everywhere
    assert got.size == 2
    assert np.sum(got).real == pytest.approx(-2 * b / m, rel=1e-6)
    assert np.prod(got).real == pytest.approx(2 * k / m, rel=1e-6)
    # the roots themselves: a double root (critical damping, b^2 = 2 m k) splits by the square root of
    # the Jacobian's error (central differences, ~1e-9 relative), so near it they agree to ~1e-4 only
    near_double = abs(b * b - 2 * m * k) < 1e-3 * b * b
    tol = 1e-4 if near_double else 1e-6
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(expected), rtol=tol, atol=tol * abs(expected[0]))
    # 2D: 2 translations + 1 rotation; 3D: 3 translations + 2 rotations (the pair is a line)
    assert p.neutral == 2 * (3 if d == 2 else 5)
    assert p.decay_rate == pytest.approx(-max(expected.real), rel=tol)
    assert p.settling_time == pytest.approx(math.log(50) / p.decay_rate)
    # the slowest mode stretches the edge: the two agents move apart along it
    mode = p.mode
    assert np.allclose(mode[:, 1:], 0, atol=1e-6) and mode[0, 0] * mode[1, 0] < 0


def test_input_and_output_matrices():
    loop, y = _pair(2, 2.0, 3.0, 1.0)
    lin = linearization(loop, y, exact=False)
    nd = 4
    np.testing.assert_allclose(lin.B[:nd], 0, atol=1e-12)
    np.testing.assert_allclose(lin.B[nd:], np.eye(nd) / 2.0, rtol=1e-9)
    np.testing.assert_allclose(lin.C[:nd, :nd], np.eye(nd))
    np.testing.assert_allclose(lin.C[nd:, :nd], fx.formation_matrix(y[:nd].reshape(2, 2), [(0, 1)]))
    assert lin.D.shape == (nd + 1, nd) and not lin.D.any()
    assert lin.input_names == ("fx_0", "fy_0", "fx_1", "fy_1") or lin.input_names[0].startswith("fx_")


@pytest.mark.parametrize("name", ["paper-leader", "paper-position"])
def test_exact_and_finite_difference_jacobians_agree(name):
    sc = fx.load_scenario(name)
    exact = linearization(sc, exact=True)
    fd = linearization(sc, exact=False)
    assert exact.jacobian == "jax" and fd.jacobian == "finite-difference"
    # the estimate bounds the actual difference (O(h) at the barrier spring's zt = 0, where its
    # force's second derivative jumps), and the eigenvalues agree
    assert 0 < np.max(np.abs(exact.A - fd.A)) <= fd.jacobian_error
    assert fd.jacobian_error <= 1e-4 * np.max(np.abs(exact.A))
    pe, pf = predict_convergence(exact), predict_convergence(fd)
    np.testing.assert_allclose(pf.eigenvalues, pe.eigenvalues, rtol=1e-4)
    np.testing.assert_allclose(exact.B, fd.B, atol=1e-9)
    # the target of both paper scenarios is a trajectory of the closed loop
    assert exact.residual < 1e-9


def test_linearize_returns_a_named_statespace():
    control = pytest.importorskip("control")  # the `linear` extra; installed by `make test`
    sc = fx.load_scenario("paper-leader")
    sys = fx.linearize(sc)
    assert isinstance(sys, control.StateSpace)
    assert (sys.nstates, sys.ninputs, sys.noutputs) == (36, 12, 6 * 2 + 9)
    assert sys.input_labels[0] == "fx_1" and sys.output_labels[-1] == "z_(5,6)"
    p = predict_convergence(sc)
    np.testing.assert_allclose(np.sort_complex(sys.poles()), np.sort_complex(p.eigenvalues), rtol=1e-9)
    # the DC gain from a force on one agent to the edge lengths is finite (the loop is stable)
    assert p.decay_rate > 0 and np.all(np.isfinite(sys.dcgain()))


def test_predicted_and_measured_decay_agree_on_a_lightly_perturbed_paper_run():
    sc = fx.load_scenario("paper-position")
    p = predict_convergence(sc)
    cl = sc.problem.closed_loop
    y = target_state(cl, 0.0)
    r, v, phi, w, _ = cl.layout.unpack(y)
    rng = np.random.default_rng(3)
    start = fx.InitialState(positions=r + 0.01 * rng.standard_normal(r.shape), velocities=v,
                            angles=phi, angular_velocities=w)
    res = fx.simulate(sc, start, t_end=14.0)
    m = measured_convergence(res)
    assert m["measured_decay_rate"] == pytest.approx(p.decay_rate, rel=0.05)
    both = convergence_summary(p, res)
    assert both["predicted_decay_rate"] == p.decay_rate and both["measured_decay_rate"] == m["measured_decay_rate"]


def test_formation_law_alone_splits_off_the_trivial_motions_on_the_lattice():
    sc = fx.load_scenario("lattice-position")
    cl = sc.problem.closed_loop
    free = fx.ClosedLoop(plant=cl.plant, formation=cl.formation, orientation=cl.orientation)
    p = predict_convergence(free, target_state(free, 0.0, sc.shape), exact=False)
    assert p.neutral == 6 and p.decay_rate > 0


def test_bad_input_is_named():
    loop, y = _pair(2, 1.0, 1.0, 1.0)
    with pytest.raises(fx.FormatrixValueError, match=r"flat state of shape \(8,\)"):
        linearization(loop, y[:3])
    with pytest.raises(fx.FormatrixValueError, match="no target position"):
        linearization(loop)
    with pytest.raises(fx.FormatrixValueError, match="non-finite"):
        linearization(loop, np.full(8, np.nan))
    with pytest.raises(fx.FormatrixValueError, match="Scenario, a Problem or a ClosedLoop"):
        linearization("paper-leader")
