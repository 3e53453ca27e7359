"""The fused numba kernel of large graphs: the formation law's forces ``-F(r)^T f`` in one pass
(``formatrix._backend.fused_formation_forces``), compiled from the couplings' own ``force_law``
and ``FormationLaw.effort``: the same numbers as the unfused numpy model."""

from __future__ import annotations

import numpy as np
import pytest

import formatrix as fx
from formatrix import _backend

# numba is the `fast` extra; CI installs it (Makefile), and without it the kernel is not used (last test)

#: Team sizes here sit between the kernel's threshold, lowered for the tests, and a few thousand.
EDGES = 1_000


@pytest.fixture
def fused(monkeypatch):
    monkeypatch.setattr(_backend, "FUSED_EDGES", EDGES)


def _lattice(rows, cols):
    return fx.load_scenario("lattice-position", overrides={"agents": {"count": rows * cols},
                                                           "shape": {"rows": rows, "cols": cols}}).problem


def _states(problem, k, seed):
    rng = np.random.default_rng(seed)
    y0 = problem.y0()
    n, d = problem.closed_loop.graph.n, problem.closed_loop.plant.d
    out = []
    for _ in range(k):
        y = y0.copy()
        y[:n * d] += 0.2 * rng.standard_normal(n * d)          # stretched and compressed edges
        y[n * d:2 * n * d] = rng.standard_normal(n * d)
        out.append((float(rng.uniform(0, 10)), y))
    return out


def _close(a, b, rtol=1e-12):
    scale = np.max(np.abs(b))
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * scale)


def test_position_law_rhs_takes_the_kernel_with_the_models_numbers(fused):
    """lattice-position with 2,000 point masses (5,761 edges): ``ClosedLoop.rhs`` (the fused
    kernel) against the full evaluation of the same law (``_step``, unfused numpy)."""
    p = _lattice(40, 50)
    cl = p.closed_loop
    assert cl.formation._fused and cl.graph.m > EDGES
    for t, y in _states(p, 3, 1):
        r, v, *_ = cl.layout.unpack(y)
        assert set(cl.formation.evaluate(r, v, forces_only=True)) == {"u"}        # the kernel answered
        _close(cl.rhs(t, y), cl._step(t, y)["ydot"])


def test_leader_law_rhs_takes_the_kernel_with_the_models_numbers(fused):
    """Leader control on a random minimally rigid graph of 1,500 point masses (2,997 edges)."""
    g = fx.henneberg_graph(1500, 3)
    rng = np.random.default_rng(5)
    pos = 20.0 * rng.random((g.n, 2))
    z_star = np.linalg.norm(pos[g.heads] - pos[g.tails], axis=1)
    leader = fx.LeaderControl(graph=g, leader=0, neighbour=1, KPa=2.0, KIa=1.0, require_rigidity=False,
                              reference=fx.ConstantReference(value=[1.0, 2.0, 0.3]))
    cl = fx.ClosedLoop(plant=fx.PointMass(masses=1.5, n=g.n),
                       formation=fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=z_star, mu=10.0, m=g.m),
                                                 damping=rng.uniform(1.0, 5.0, g.m)),
                       external=leader)
    assert cl.formation._fused
    for k in range(3):
        y = cl.initial_state(pos + 0.3 * rng.standard_normal(pos.shape), rng.standard_normal(pos.shape))
        _close(cl.rhs(0.1 * k, y), cl._step(0.1 * k, y)["ydot"])


def test_quadratic_springs_in_space_take_the_kernel(fused):
    """A linear spring (one law parameter) in d = 3, on a random graph with both edge orientations:
    the kernel's forces against the unfused law."""
    rng = np.random.default_rng(8)
    n = 800
    g = fx.henneberg_graph(n, 2, d=3)
    pos, vel = 10.0 * rng.random((n, 3)), rng.standard_normal((n, 3))
    law = fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=rng.uniform(0.5, 2.0, g.m), k=rng.uniform(1, 9, g.m)),
                          damping=2.0)
    assert law._fused and g.m > EDGES
    fast = law.evaluate(pos, vel, forces_only=True)
    assert set(fast) == {"u"}
    _close(fast["u"], law.evaluate(pos, vel)["u"])


def test_barrier_force_law_is_the_force_on_floats_and_arrays():
    """``force_law`` on floats with a scalar ``where`` (how the kernel calls it) gives the
    coupling's ``force`` on arrays, bit for bit, across traction, compression and contact."""
    s = fx.BarrierSpring(z_star=np.array([1.5, 1.5, 1.5, 1.5]), mu=np.array([10.0, 3.0, 10.0, 7.0]))
    zt = np.array([0.4, -0.7, 0.0, -1.5])
    with np.errstate(divide="ignore", invalid="ignore"):       # z = 0: the law's own -inf
        scalar = [s.force_law(_backend._scalar_where, float(a), float(b), float(c)) for a, b, c in zip(zt[:3], s.z_star, s.mu)]
        assert scalar == s.force(zt)[:3].tolist()
        assert s.force(zt)[3] == -np.inf


def test_coincident_agents_still_name_the_edge(fused):
    """Two coupled agents at one point: the kernel steps aside and the unfused law raises its error."""
    p = _lattice(40, 50)
    cl = p.closed_loop
    y = p.y0().copy()
    r, v, *_ = cl.layout.unpack(y)
    i, j = (int(x) for x in cl.graph.edges[7])
    r[j] = r[i]
    with pytest.raises(fx.DegenerateConfigurationError, match=f"agents {i} and {j}"):
        cl.rhs(0.0, y)


def test_numpy_engine_runs_large_teams_on_the_kernel(fused, monkeypatch):
    """A short numpy-engine run of 600 agents (1,681 edges) with the kernel and without it: the same run."""
    fast_problem = _lattice(20, 30)
    assert fast_problem.closed_loop.formation._fused
    fast = fx.simulate(fast_problem, t_end=0.3, method="DOP853")
    monkeypatch.setattr(_backend, "FUSED_EDGES", 0)
    slow_problem = _lattice(20, 30)
    assert not slow_problem.closed_loop.formation._fused
    slow = fx.simulate(slow_problem, t_end=0.3, method="DOP853")
    assert fast.solver_stats["nfev"] == slow.solver_stats["nfev"]
    np.testing.assert_allclose(fast.positions, slow.positions, rtol=0, atol=1e-12)


def test_without_numba_the_unfused_law_serves(fused, monkeypatch):
    """numba not installed (the `fast` extra left out): the same law, unfused, with the same forces."""
    import sys

    p = _lattice(30, 40)
    y = p.y0()
    with_kernel = p.closed_loop.rhs(0.0, y)
    monkeypatch.setitem(sys.modules, "numba", None)          # `import numba` raises ImportError
    cl = _lattice(30, 40).closed_loop
    assert not cl.formation._fused
    _close(cl.rhs(0.0, y), with_kernel)
