"""State equations derived from the causal bond graph against the pH model and the static law."""

from __future__ import annotations

import numpy as np
import pytest
import sympy
from hypothesis import given, settings
from hypothesis import strategies as st

from formatrix.bondgraph import (
    BondGraphBuilder,
    BondGraphError,
    control_law,
    derive_equations,
    ips_bond_graph,
    ips_numeric,
    ips_ph_rhs,
    mass_spring_damper,
)
from formatrix.couplings import BarrierSpring, QuadraticSpring
from formatrix.geometry import distances, formation_matrix
from formatrix.graph import Graph, complete_graph, henneberg_graph
from formatrix.porthamiltonian import IPSModel


from bondgraph_examples import build as _build, two_mass_chain  # noqa: E402
from paper_data import G1_EDGES  # noqa: E402

G1 = Graph(6, G1_EDGES)
G2 = complete_graph(6)
S = sympy.Symbol


# --- textbook systems -------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["causal", "linear"])
def test_mass_spring_damper_equations(method):
    eqs = derive_equations(mass_spring_damper(), method=method)
    p, q, F, m, C, R = (S(x) for x in ("p", "q", "F", "m", "Cs", "Rd"))
    assert eqs.states == (p, q) and eqs.inputs == (F,)
    expected = [F - q / C - R * p / m, p / m]
    assert [sympy.simplify(a - b) for a, b in zip(eqs.rhs, expected)] == [0, 0]
    assert eqs.method == method


@pytest.mark.parametrize("method", ["causal", "linear"])
def test_two_mass_chain_equations(method):
    eqs = derive_equations(two_mass_chain(), method=method)
    p1, q, p2, F, m1, m2, C, b = (S(x) for x in ("p1", "q", "p2", "F", "m1", "m2", "Ck", "b"))
    assert eqs.states == (p1, q, p2)
    expected = [F - q / C, p1 / m1 - p2 / m2, q / C - b * p2 / m2]
    assert [sympy.simplify(a - e) for a, e in zip(eqs.rhs, expected)] == [0, 0, 0]


def test_gyrator_equations():
    bg = _build([("Se", "V", dict(inputs=("u",))), ("1", "1e", {}), ("R", "Ra", dict(parameter="Ra")),
                 ("I", "L", dict(parameter="La", state=("lam",))), ("GY", "K", dict(parameter="K")),
                 ("1", "1m", {}), ("I", "J", dict(parameter="Jm", state=("h",))), ("R", "bm", dict(parameter="bm"))],
                [("V", "1e"), ("1e", "Ra"), ("1e", "L"), ("1e", "K"), ("K", "1m"), ("1m", "J"), ("1m", "bm")])
    eqs = derive_equations(bg)
    lam, h, u, Ra, La, K, Jm, bm = (S(x) for x in ("lam", "h", "u", "Ra", "La", "K", "Jm", "bm"))
    expected = [u - Ra * lam / La - K * h / Jm, K * lam / La - bm * h / Jm]
    assert [sympy.simplify(a - e) for a, e in zip(eqs.rhs, expected)] == [0, 0]
    lin = derive_equations(bg, method="linear")
    assert [sympy.simplify(a - e) for a, e in zip(lin.rhs, expected)] == [0, 0]


def test_algebraic_loop_is_solved_linearly():
    bg = _build([("Se", "Se", dict(inputs=("E",))), ("1", "1", {}), ("R", "R1", dict(parameter="R1")),
                 ("0", "0", {}), ("R", "R2", dict(parameter="R2")), ("1", "1b", {}),
                 ("R", "R3", dict(parameter="R3")), ("I", "I", dict(parameter="m", state=("p",)))],
                [("Se", "1"), ("1", "R1"), ("1", "0"), ("0", "R2"), ("0", "1b"), ("1b", "R3"), ("1b", "I")])
    with pytest.raises(BondGraphError, match="algebraic loop"):
        derive_equations(bg, method="causal")
    eqs = derive_equations(bg)
    assert eqs.method == "linear"
    E, R1, R2, R3, m, p = (S(x) for x in ("E", "R1", "R2", "R3", "m", "p"))
    e0 = (E - R1 * p / m) / (1 + R1 / R2)
    assert sympy.simplify(eqs.rhs[0] - (e0 - R3 * p / m)) == 0


def test_lambdify_errors():
    eqs = derive_equations(mass_spring_damper())
    with pytest.raises(BondGraphError, match=r"no value given for parameter\(s\) Cs, Rd"):
        eqs.lambdify({"m": 1.0})
    with pytest.raises(BondGraphError, match=r"'mm'.*did you mean 'm'"):
        eqs.lambdify({"mm": 1.0, "m": 1.0, "Cs": 1.0, "Rd": 1.0})
    eqs = derive_equations(ips_bond_graph(Graph(2, [(0, 1)])))
    with pytest.raises(BondGraphError, match="energy laws; pass `efforts`"):
        eqs.lambdify({"m1": 1.0, "m2": 1.0, "b1": 1.0})


# --- the IPS against the pH model, symbolically ----------------------------------------------------
def _ph_oracle(graph):
    """eq. dynamics_CbI_1 written out by hand: F from c_k = (x_j - x_i)/z_k, s_k = (y_j - y_i)/z_k."""
    n, m = graph.n, graph.m
    x = [S(f"r{i + 1}_x") for i in range(n)]
    y = [S(f"r{i + 1}_y") for i in range(n)]
    p = sympy.Matrix([S(f"p{i + 1}_{a}") for i in range(n) for a in "xy"])
    nu = sympy.Matrix([S(f"nu{i + 1}_{a}") for i in range(n) for a in "xy"])
    zt = [S(f"zt{k + 1}") for k in range(m)]
    F = sympy.zeros(m, 2 * n)
    for k, (i, j) in enumerate(graph.edges.tolist()):
        z = sympy.sqrt((x[j] - x[i]) ** 2 + (y[j] - y[i]) ** 2)
        c, s = (x[j] - x[i]) / z, (y[j] - y[i]) / z
        F[k, 2 * i], F[k, 2 * i + 1], F[k, 2 * j], F[k, 2 * j + 1] = -c, -s, c, s
    Minv = sympy.diag(*[1 / S(f"m{i + 1}") for i in range(n) for _ in "xy"])
    B = sympy.diag(*[S(f"b{k + 1}") for k in range(m)])
    fr = sympy.Matrix([sympy.Derivative(sympy.Function(f"H{k + 1}")(zt[k]), zt[k]) for k in range(m)])
    v = Minv * p
    states = tuple(s for i in range(n) for s in (x[i], y[i])) + tuple(p) + tuple(zt)
    rhs = sympy.Matrix.vstack(v, -F.T * B * F * v - F.T * fr + nu, F * v)
    return states, rhs


@pytest.mark.parametrize("graph", [Graph(2, [(0, 1)]), Graph(3, [(0, 1), (1, 2), (0, 2)])], ids=["pair", "triangle"])
def test_equations_equal_ph_model_symbolically(graph):
    eqs = derive_equations(ips_bond_graph(graph, with_input=True))
    states, rhs = _ph_oracle(graph)
    assert eqs.states == states
    diff = [sympy.simplify(sympy.expand(a - b)) for a, b in zip(eqs.rhs_expanded, rhs)]
    assert diff == [0] * len(states)
    # the library's own pH reference agrees with the oracle (no input)
    st0, rhs0 = ips_ph_rhs(graph)
    eq0 = derive_equations(ips_bond_graph(graph))
    nu0 = {s: 0 for s in rhs.free_symbols if str(s).startswith("nu")}
    assert st0 == states
    assert [sympy.expand(a - b.xreplace(nu0)) for a, b in zip(rhs0, rhs)] == [0] * len(states)
    assert [sympy.expand(a - b) for a, b in zip(eq0.rhs_expanded, rhs0)] == [0] * len(states)


def test_mtf_is_power_conserving():
    bg = ips_bond_graph(Graph(3, [(0, 1), (1, 2), (0, 2)]))
    eqs = derive_equations(bg)
    side1 = [b for b in bg.bonds if b.head == "MTF"]
    side2 = [b for b in bg.bonds if b.tail == "MTF"]
    p_in = sum(((eqs.efforts[b.name].T * eqs.flows[b.name])[0] for b in side1), sympy.S.Zero)
    p_out = sum(((eqs.efforts[b.name].T * eqs.flows[b.name])[0] for b in side2), sympy.S.Zero)
    assert sympy.expand(p_in - p_out) == 0


# --- numerically, on the paper's graphs ------------------------------------------------------------
def _model(graph, seed, coupling="barrier"):
    rng = np.random.default_rng(seed)
    zs = rng.uniform(1.0, 2.0, graph.m)
    c = BarrierSpring(z_star=zs, mu=rng.uniform(5, 15, graph.m)) if coupling == "barrier" else QuadraticSpring(z_star=zs, k=3.0)
    return IPSModel(graph=graph, coupling=c, damping=rng.uniform(0.0, 25.0, graph.m),
                    masses=rng.uniform(0.5, 2.0, graph.n))


def _state(model, rng, d=2):
    n = model.graph.n
    r = rng.normal(scale=3.0, size=(n, d))
    p = rng.normal(size=(n, d))
    zt = rng.uniform(-0.4, 0.6, model.graph.m) * model.coupling.z_star
    return r, p, zt


@pytest.mark.parametrize("with_input", [False, True])
@pytest.mark.parametrize("graph", [G1, G2], ids=["G1", "G2"])
def test_equations_equal_ips_vector_field_numerically(graph, with_input):
    model = _model(graph, 7)
    eqs = derive_equations(ips_bond_graph(graph, with_input=with_input))
    f = eqs.lambdify(*ips_numeric(model))
    rng = np.random.default_rng(11)
    for _ in range(5):
        r, p, zt = _state(model, rng)
        x = model.pack(r, p, zt)
        nu = rng.normal(size=2 * graph.n) if with_input else None
        np.testing.assert_allclose(f(x, nu), model.vector_field(x, nu), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("graph", [G1, G2], ids=["G1", "G2"])
def test_read_off_control_law_equals_static_law(graph):
    model = _model(graph, 5)
    bg = ips_bond_graph(graph, with_input=True)
    law = control_law(bg)
    assert law.agents == tuple(f"I{i + 1}" for i in range(graph.n))
    u = law.lambdify(*ips_numeric(model))
    eqs = law.equations
    f = eqs.lambdify(*ips_numeric(model))
    rng = np.random.default_rng(2)
    n = graph.n
    for _ in range(5):
        r = rng.normal(scale=3.0, size=(n, 2))
        v = rng.normal(size=2 * n)
        zt = distances(r, graph.edges) - model.coupling.z_star  # on the Casimir leaf
        nu = rng.normal(size=2 * n)
        F = formation_matrix(r, graph.edges)
        static = -F.T @ (model.coupling.force(zt) + model.damping * (F @ v)) + nu
        np.testing.assert_allclose(u(r.ravel(), v, zt, nu), static, rtol=1e-10, atol=1e-10)
        # and it is what the state equations give for pdot at p = M v
        p = (v.reshape(n, 2) * model.masses[:, None])
        xdot = f(model.pack(r, p, zt), nu)
        np.testing.assert_allclose(xdot[2 * n:4 * n], static, rtol=1e-10, atol=1e-10)


def test_control_law_symbolic_pair():
    law = control_law(ips_bond_graph(Graph(2, [(0, 1)]), with_input=True))
    x1, y1, x2, y2 = (S(s) for s in ("r1_x", "r1_y", "r2_x", "r2_y"))
    v = sympy.Matrix(law.velocities)
    z = sympy.sqrt((x2 - x1) ** 2 + (y2 - y1) ** 2)
    c, s = (x2 - x1) / z, (y2 - y1) / z
    F = sympy.Matrix([[-c, -s, c, s]])
    fr = sympy.Derivative(sympy.Function("H1")(S("zt1")), S("zt1"))
    nu = sympy.Matrix([S(f"nu{i}_{a}") for i in (1, 2) for a in "xy"])
    static = -F.T * (sympy.Matrix([fr]) + S("b1") * F * v) + nu
    assert [sympy.expand(a - b) for a, b in zip(law.equations.expand(law.u), static)] == [0] * 4


def test_energy_balance_along_derived_equations():
    """dW/dt = -zeta^T B zeta + rdot^T nu with the derived equations (passivity of the IPS)."""
    model = _model(G1, 3, coupling="quadratic")
    f = derive_equations(ips_bond_graph(G1, with_input=True)).lambdify(*ips_numeric(model))
    rng = np.random.default_rng(4)
    r, p, zt = _state(model, rng)
    nu = rng.normal(size=12)
    xdot = f(model.pack(r, p, zt), nu)
    v, pdot, ztdot = model.unpack(xdot)
    dW = np.sum(v * pdot) + model.coupling.force(zt) @ ztdot
    expected = -ztdot @ (model.damping * ztdot) + v.ravel() @ nu
    assert dW == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("d", [1, 3])
def test_other_dimensions_numerically(d):
    graph = complete_graph(4)
    rng = np.random.default_rng(d)
    model = IPSModel(graph=graph, coupling=BarrierSpring(z_star=1.5, mu=10.0, m=graph.m), damping=4.0,
                     masses=rng.uniform(1, 2, 4), d=d)
    f = derive_equations(ips_bond_graph(graph, d=d, with_input=True)).lambdify(*ips_numeric(model))
    r, p, zt = _state(model, rng, d)
    x = model.pack(r, p, zt)
    nu = rng.normal(size=4 * d)
    np.testing.assert_allclose(f(x, nu), model.vector_field(x, nu), rtol=1e-10, atol=1e-10)


@settings(max_examples=6, deadline=None)
@given(n=st.integers(2, 5), seed=st.integers(0, 2**16))
def test_random_minimally_rigid_graphs(n, seed):
    graph = henneberg_graph(n, seed)
    model = _model(graph, seed)
    f = derive_equations(ips_bond_graph(graph, with_input=True)).lambdify(*ips_numeric(model))
    rng = np.random.default_rng(seed)
    r, p, zt = _state(model, rng)
    x = model.pack(r, p, zt)
    nu = rng.normal(size=2 * n)
    np.testing.assert_allclose(f(x, nu), model.vector_field(x, nu), rtol=1e-10, atol=1e-10)


def test_builder_symbols_do_not_collide():
    b = BondGraphBuilder()
    b.add("Se", "Se", inputs=("v1_x",))
    b.add("1", "1")
    b.add("I", "I", parameter="m", state=("p1_x",))
    b.bond("Se", "1")
    b.bond("1", "I")
    law = control_law(b.build())
    assert [str(v) for v in law.velocities] == ["v1_x_"]
