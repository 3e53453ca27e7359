"""The IPS as a port-Hamiltonian system (paper Sections IV-V): structure, power balance, Casimir."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from scipy.integrate import solve_ivp

import formatrix as fx
from formatrix.exceptions import FormatrixValueError

from strategies import FEW, SETTINGS, formations, g1_graph, desired_shape, ips_states, numerical_gradient, seeds


# --- structure matrices ---------------------------------------------------------------------

@SETTINGS
@given(ips_states())
def test_J_is_skew_and_R_is_symmetric_psd(case):
    model, x = case.model, case.x
    J, R = model.J(x), model.R(x)
    assert J.shape == R.shape == (model.size, model.size)
    np.testing.assert_allclose(J, -J.T, atol=0)
    np.testing.assert_allclose(R, R.T, atol=1e-12)
    assert np.linalg.eigvalsh(R).min() >= -1e-10 * max(1.0, np.abs(R).max())
    Jc, Rc = model.reduced_structure(model.unpack(x)[0])
    np.testing.assert_allclose(Jc, -Jc.T, atol=0)
    np.testing.assert_allclose(Rc, Rc.T, atol=1e-12)
    assert np.linalg.eigvalsh(Rc).min() >= -1e-10 * max(1.0, np.abs(Rc).max())


@SETTINGS
@given(formations(), seeds)
def test_interconnection_sigma_I_is_power_preserving(f, seed):
    """Sigma_I (eq. sigma_I): [pdot; zeta] = [[0, -F^T], [F, 0]] [rdot; f] + [nu; 0]; zeta^T f + rdot^T pdot = rdot^T nu."""
    rng = np.random.default_rng(seed)
    F = fx.formation_matrix(f.positions, f.edges)
    m, k = F.shape
    S = np.block([[np.zeros((k, k)), -F.T], [F, np.zeros((m, m))]])
    np.testing.assert_allclose(S, -S.T, atol=0)
    rdot, forces, nu = rng.normal(size=k), rng.normal(size=m), rng.normal(size=k)
    for ext in (np.zeros(k), nu):
        pdot_zeta = S @ np.r_[rdot, forces] + np.r_[ext, np.zeros(m)]
        pdot, zeta = pdot_zeta[:k], pdot_zeta[k:]
        scale = np.abs(rdot).sum() * (np.abs(forces).sum() + np.abs(ext).sum())
        assert zeta @ forces + rdot @ pdot == pytest.approx(rdot @ ext, abs=1e-12 * scale)
    # and the MTF is the same as the matrix-free ECB forces
    u = fx.unit_vectors(f.positions, f.edges)
    np.testing.assert_allclose(-F.T @ forces, -fx.formation_transpose_product(u, f.edges, forces, f.n).ravel(),
                               atol=1e-12)


# --- vector field ---------------------------------------------------------------------------

@SETTINGS
@given(ips_states())
def test_vector_field_equals_the_dense_port_hamiltonian_form(case):
    """xdot = (J - R) grad W + g nu (eq. dynamics_CbI_1), dense oracle against the matrix-free field."""
    model, x = case.model, case.x
    dense = (model.J(x) - model.R(x)) @ model.grad_W(x)
    scale = 1 + np.abs(dense).max()
    np.testing.assert_allclose(model.vector_field(x), dense, atol=1e-11 * scale)
    with_nu = dense + model.g() @ case.nu.ravel()
    np.testing.assert_allclose(model.vector_field(x, case.nu), with_nu, atol=1e-11 * scale)


@SETTINGS
@given(ips_states())
def test_grad_W_is_the_gradient_of_W(case):
    model, x = case.model, case.x
    g = model.grad_W(x)
    r, p, zt = model.unpack(x)
    # W does not depend on r: the r part of grad W is exactly 0 (and numerically so)
    assert np.all(model.unpack(g)[0] == 0)
    num = numerical_gradient(model.energy, x, 1e-6)
    np.testing.assert_allclose(num, g, rtol=1e-5, atol=1e-6 * (1 + np.abs(g).max()))


@SETTINGS
@given(ips_states())
def test_power_balance_holds_pointwise(case):
    """dW/dt = grad W . xdot = -rdot^T F^T B F rdot + rdot^T nu at every state (eq. Hp_e, Hc_e)."""
    model, x = case.model, case.x
    r, p, _ = model.unpack(x)
    rdot = (p / model.masses[:, None]).ravel()
    F = fx.formation_matrix(r, model.graph.edges)
    nu = case.nu.ravel()
    for ext in (None, case.nu):
        xdot = model.vector_field(x, ext)
        dWdt = model.grad_W(x) @ xdot
        supplied = 0.0 if ext is None else rdot @ nu
        want = -rdot @ F.T @ np.diag(model.damping) @ F @ rdot + supplied
        scale = 1 + np.abs(model.grad_W(x)).max() * np.abs(xdot).max()
        assert dWdt == pytest.approx(want, abs=1e-10 * scale)
        flows = model.power_flows(x, ext)
        assert flows["kinetic"] + flows["spring"] == pytest.approx(dWdt, abs=1e-10 * scale)
        assert flows["supplied"] - flows["dissipated"] == pytest.approx(dWdt, abs=1e-10 * scale)
        assert flows["dissipated"] >= 0.0
    # with no input the energy never rises
    assert model.grad_W(x) @ model.vector_field(x) <= 1e-10 * scale


@SETTINGS
@given(ips_states())
def test_energy_rate_by_finite_differences_along_the_field(case):
    """W(x + h xdot) - W(x - h xdot) / 2h matches the power balance: the field and grad W agree."""
    model, x = case.model, case.x
    xdot = model.vector_field(x, case.nu)
    h = 1e-6 / (1 + np.abs(xdot).max())
    _, p, zt = model.unpack(x)
    zt_step = h * np.abs(model.unpack(xdot)[2])
    if np.any(zt - zt_step <= -model.coupling.z_star * 0.999):
        return  # too close to a collision for a finite difference
    fd = (model.energy(x + h * xdot) - model.energy(x - h * xdot)) / (2 * h)
    flows = model.power_flows(x, case.nu)
    want = flows["supplied"] - flows["dissipated"]
    assert fd == pytest.approx(want, rel=1e-5, abs=1e-5 * (1 + abs(model.grad_W(x)) @ np.abs(xdot)))


# --- Casimir --------------------------------------------------------------------------------

@SETTINGS
@given(ips_states())
def test_casimir_is_invariant_along_the_field(case):
    """dK/dt = F(r) rdot - ztdot = 0 at every state (Proposition 4), analytically and by finite differences."""
    model, x = case.model, case.x
    r, p, zt = model.unpack(x)
    xdot = model.vector_field(x, case.nu)
    rdot, _, ztdot = model.unpack(xdot)
    F = fx.formation_matrix(r, model.graph.edges)
    np.testing.assert_allclose(F @ rdot.ravel() - ztdot, 0.0, atol=1e-12 * (1 + np.abs(ztdot).max()))
    h = 1e-6 / (1 + np.abs(rdot).max())
    Kdot = (model.casimir(x + h * xdot) - model.casimir(x - h * xdot)) / (2 * h)
    np.testing.assert_allclose(Kdot, 0.0, atol=1e-6 * (1 + np.abs(ztdot).max()))
    # K = z - zt, independent of the energy
    np.testing.assert_allclose(model.casimir(x), fx.distances(r, model.graph.edges) - zt, atol=1e-12)
    np.testing.assert_allclose(fx.casimir(r, model.graph.edges, zt), model.casimir(x), atol=0)


@FEW
@given(ips_states(on_leaf=True, d=2))
def test_casimir_leaf_is_invariant_along_an_integrated_trajectory(case):
    """On Omega_c (zt(0) = F r(0) - z*), K stays z* along a solution (integrated by scipy, not the model)."""
    model = case.model
    z_star = model.coupling.z_star

    def rhs(t, y):
        try:
            return model.vector_field(y)
        except fx.DegenerateConfigurationError:
            return np.full_like(y, np.nan)

    sol = solve_ivp(rhs, (0.0, 0.3), case.x, method="DOP853", rtol=1e-10, atol=1e-12)
    if not sol.success:
        return
    K = np.array([model.casimir(y) for y in sol.y.T])
    np.testing.assert_allclose(K, np.broadcast_to(z_star, K.shape), atol=1e-7)
    W = np.array([model.energy(y) for y in sol.y.T])
    assert np.all(np.diff(W) <= 1e-8 * (1 + W[0]))  # no input: the energy never rises


# --- reduced form on Omega_c ----------------------------------------------------------------

@SETTINGS
@given(ips_states(on_leaf=True))
def test_reduced_gradient_is_the_numerical_gradient_of_reduced_energy(case):
    """grad_r W_c = F(r)^T f_r(F r - z*) (Lemma 1) and grad_p W_c = M^-1 p."""
    model, x = case.model, case.x
    r, p, _ = model.unpack(x)
    g = model.reduced_grad_W(r, p)
    k = model.d * model.graph.n
    num_r = numerical_gradient(lambda rr: model.reduced_energy(rr, p), r, 1e-6)
    num_p = numerical_gradient(lambda pp: model.reduced_energy(r, pp), p, 1e-6)
    scale = 1 + np.abs(g).max()
    np.testing.assert_allclose(g[:k], num_r.ravel(), rtol=1e-5, atol=1e-6 * scale)
    np.testing.assert_allclose(g[k:], num_p.ravel(), rtol=1e-5, atol=1e-6 * scale)
    # on the leaf, W_c(r, p) = W(p, zt) and the reduced field equals the full one
    assert model.reduced_energy(r, p) == pytest.approx(model.energy(x), rel=1e-12, abs=1e-12)
    Jc, Rc = model.reduced_structure(r)
    reduced = (Jc - Rc) @ g
    full = model.vector_field(x)
    np.testing.assert_allclose(reduced, full[:2 * k], atol=1e-10 * (1 + np.abs(full).max()))


# --- a single spring-damper pair ------------------------------------------------------------

def test_single_spring_damper_pair_matches_the_analytic_solution():
    """Two masses, one quadratic ECB: the reduced-mass oscillator mu_r zt'' + b zt' + k zt = 0."""
    m1, m2, k, b, z_star = 1.0, 3.0, 12.0, 2.0, 1.5
    graph = fx.Graph(2, [(0, 1)])
    model = fx.IPSModel(graph=graph, coupling=fx.QuadraticSpring(z_star=z_star, k=k), damping=b, masses=[m1, m2])
    z0 = 2.0
    pos = np.array([[0.0, 0.0], [z0, 0.0]])
    x0 = model.pack(pos, np.zeros((2, 2)), [z0 - z_star])
    mu_r = m1 * m2 / (m1 + m2)
    wn, zeta = np.sqrt(k / mu_r), b / (2 * np.sqrt(k * mu_r))
    wd = wn * np.sqrt(1 - zeta**2)
    t = np.linspace(0.0, 5.0, 101)
    zt_exact = (z0 - z_star) * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))
    sol = solve_ivp(lambda _, y: model.vector_field(y), (0.0, 5.0), x0, t_eval=t, method="DOP853",
                    rtol=1e-11, atol=1e-12)
    assert sol.success
    r = sol.y[:4].T.reshape(-1, 2, 2)
    z = np.linalg.norm(r[:, 1] - r[:, 0], axis=1)
    np.testing.assert_allclose(z - z_star, zt_exact, atol=1e-8)
    np.testing.assert_allclose(sol.y[-1], zt_exact, atol=1e-8)  # the spring state follows the distance
    # the centre of mass stays put (internal forces only)
    com = (m1 * r[:, 0] + m2 * r[:, 1]) / (m1 + m2)
    np.testing.assert_allclose(com, np.broadcast_to(com[0], com.shape), atol=1e-9)


# --- layout and validation ------------------------------------------------------------------

def test_pack_unpack_round_trip_and_size():
    g = g1_graph()
    model = fx.IPSModel(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=g.m), damping=20.0, masses=1.5)
    assert model.size == 2 * 2 * 6 + 9
    rng = np.random.default_rng(0)
    p = rng.normal(size=(6, 2))
    zt = rng.normal(size=9)
    x = model.pack(desired_shape(), p, zt)
    r2, p2, zt2 = model.unpack(x)
    np.testing.assert_array_equal(r2, desired_shape())
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_array_equal(zt2, zt)
    with pytest.raises(FormatrixValueError, match=r"shape \(33,\)"):
        model.unpack(np.zeros(32))
    # at the desired shape with zero momenta the state is an equilibrium
    x_eq = model.pack(desired_shape(), np.zeros((6, 2)), np.zeros(9))
    np.testing.assert_allclose(model.vector_field(x_eq), 0.0, atol=1e-12)
    assert model.energy(x_eq) == 0.0


def test_ips_model_validates_its_parameters():
    g = g1_graph()
    with pytest.raises(FormatrixValueError, match="`coupling` is defined on 3 edges"):
        fx.IPSModel(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=3), damping=20.0, masses=1.5)
    with pytest.raises(FormatrixValueError, match="`damping` must be >= 0"):
        fx.IPSModel(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=9), damping=-1.0, masses=1.5)
    with pytest.raises(FormatrixValueError, match="`masses` must be > 0"):
        fx.IPSModel(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=9), damping=1.0, masses=[1.0] * 5 + [0.0])
    with pytest.raises(FormatrixValueError, match="`masses`"):
        fx.IPSModel(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=9), damping=1.0, masses=[1.0] * 5)


def test_mass_matrix_and_input_matrix():
    g = fx.Graph(3, [(0, 1), (1, 2)])
    model = fx.IPSModel(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=1.0, m=2), damping=0.0,
                        masses=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(np.diag(model.mass_matrix()), [1, 1, 2, 2, 3, 3])
    G = model.g()
    assert G.shape == (model.size, 6)
    np.testing.assert_array_equal(G[6:12], np.eye(6))
    assert np.linalg.matrix_rank(G) == 6
