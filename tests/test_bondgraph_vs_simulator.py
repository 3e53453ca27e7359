"""The bond graph's equations and read-off law equal what the simulator integrates
(FormationLaw, ClosedLoop.rhs), not only an independent pH transcription."""

import numpy as np
import pytest

import formatrix as fx
from formatrix.bondgraph import control_law, derive_equations, ips_bond_graph, ips_numeric
from paper_data import G1_EDGES

G1 = fx.Graph(6, G1_EDGES)
G2 = fx.complete_graph(6)


def _parts(graph, seed):
    rng = np.random.default_rng(seed)
    coupling = fx.BarrierSpring(z_star=rng.uniform(1.0, 2.0, graph.m), mu=rng.uniform(5, 15, graph.m))
    damping = rng.uniform(0.5, 20.0, graph.m)
    masses = rng.uniform(1.0, 2.0, graph.n)
    return coupling, damping, masses, rng


@pytest.mark.parametrize("graph", [G1, G2], ids=["G1", "G2"])
def test_read_off_law_equals_formation_law(graph):
    coupling, damping, masses, rng = _parts(graph, 3)
    model = fx.IPSModel(graph=graph, coupling=coupling, damping=damping, masses=masses)
    u = control_law(ips_bond_graph(graph, with_input=True)).lambdify(*ips_numeric(model))
    law = fx.FormationLaw(graph=graph, coupling=coupling, damping=damping)
    for _ in range(5):
        r = rng.normal(scale=3.0, size=(graph.n, 2))
        v = rng.normal(size=(graph.n, 2))
        nu = rng.normal(size=(graph.n, 2))
        ev = law.evaluate(r, v)
        np.testing.assert_allclose(u(r.ravel(), v.ravel(), ev["zt"], nu.ravel()), (ev["u"] + nu).ravel(),
                                   rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("graph", [G1, G2], ids=["G1", "G2"])
def test_bond_graph_equations_equal_closed_loop_rhs(graph):
    """Dynamic formation law on point masses: y = (r, rdot, zt), the bond graph's x = (r, p, zt)."""
    coupling, damping, masses, rng = _parts(graph, 5)
    model = fx.IPSModel(graph=graph, coupling=coupling, damping=damping, masses=masses)
    f = derive_equations(ips_bond_graph(graph)).lambdify(*ips_numeric(model))
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=masses, n=graph.n),
                         formation=fx.FormationLaw(graph=graph, coupling=coupling, damping=damping, dynamic=True))
    lay = loop.layout
    n = graph.n
    for _ in range(5):
        r = rng.normal(scale=3.0, size=(n, 2))
        v = rng.normal(size=(n, 2))
        zt = rng.uniform(-0.3, 0.3, graph.m)
        ydot = loop.rhs(0.0, lay.pack(r, v, zt=zt))
        rd, vd, _, _, ztd = lay.unpack(ydot)
        xdot = f(model.pack(r, v * masses[:, None], zt))
        np.testing.assert_allclose(xdot[:2 * n], rd.ravel(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(xdot[2 * n:4 * n], (vd * masses[:, None]).ravel(), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(xdot[4 * n:], ztd, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(model.vector_field(model.pack(r, v * masses[:, None], zt)), xdot, rtol=1e-10, atol=1e-10)
