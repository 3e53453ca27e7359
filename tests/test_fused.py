"""The fused numba kernels of large graphs: the formation law's forces ``-F(r)^T f`` in two passes
(``formatrix._backend.fused_formation_forces``) and the whole right-hand side of point masses
(``fused_rhs``), compiled from the model's own plain-value laws (the couplings' ``force_law``,
``FormationLaw.effort``, ``PositionControl.target_law`` ...): the same numbers as the unfused
numpy model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
    assert cl.formation._fused and cl.graph.m > EDGES and cl._fused_rhs is not None
    assert cl.formation.fused_edges["damping"] == 20.0 and cl.external.fused_terms["KP"] == 5.0   # read once
    for t, y in _states(p, 3, 1):
        r, v, *_ = cl.layout.unpack(y)
        assert set(cl.formation.evaluate(r, v, forces_only=True)) == {"u"}        # the kernel answered
        _close(cl.rhs(t, y), cl._step(t, y)["ydot"])
    a = cl.rhs(t, y)
    kept = a.copy()
    b = cl.rhs(np.float64(t), np.repeat(y, 2)[::2])      # a numpy time and a strided state: the same path
    assert b is not a and np.array_equal(a, kept) and np.array_equal(a, b)    # each call its own dy/dt
    # the JAX engine traces the same rhs: a traced state (and loop) never reaches the kernels
    import jax
    import jax.numpy as jnp

    from formatrix.engines import jax_engine  # noqa: F401  (registers the pytrees)

    shape = jax.eval_shape(lambda loop, yy: loop.rhs(0.3, yy), cl, jnp.asarray(y))
    assert shape.shape == y.shape
    import pickle                       # a loop that has run the kernels still pickles (Dask studies)

    _close(pickle.loads(pickle.dumps(cl)).rhs(0.3, y), cl.rhs(0.3, y))


def test_leader_law_rhs_takes_the_kernel_with_the_models_numbers(fused):
    """Leader control on a random minimally rigid graph of 1,500 point masses (2,997 edges): per-edge
    z*, uniform mu and damping, the lattice's parameter kinds, so that the test shares its forces
    kernel (each kind of parameter, a float or an array, compiles its own; per-edge damping in the
    plane: ``test_fused_rhs_of_the_formation_law_alone``)."""
    g = fx.henneberg_graph(1500, 3)
    rng = np.random.default_rng(5)
    pos = 20.0 * rng.random((g.n, 2))
    z_star = np.linalg.norm(pos[g.heads] - pos[g.tails], axis=1)
    leader = fx.LeaderControl(graph=g, leader=0, neighbour=1, KPa=2.0, KIa=1.0, require_rigidity=False,
                              reference=fx.ConstantReference(value=[1.0, 2.0, 0.3]))
    cl = fx.ClosedLoop(plant=fx.PointMass(masses=1.5, n=g.n),
                       formation=fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=z_star, mu=10.0, m=g.m),
                                                 damping=3.0),
                       external=leader)
    assert cl.formation._fused
    assert {type(x) for x in (cl.formation.fused_edges["z_star"], *cl.formation.fused_edges["params"])} == {np.ndarray, float}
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


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 12).flatmap(lambda n: st.tuples(st.just(n), st.lists(
    st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).filter(lambda e: e[0] != e[1]), min_size=1, max_size=40))))
def test_agent_order_gives_each_agent_its_edges(graph):
    """``agent_order``: the edges sorted by tail; agent a is the tail of the contiguous edges
    ``tail_offsets[a]:tail_offsets[a + 1]`` and the head of ``head_edges[head_offsets[a]:...]``,
    each edge once at each end (what the kernels sum: ``F(r)^T`` as gathers)."""
    n, edges = graph
    heads, tails = (np.array([e[k] for e in edges]) for k in (1, 0))
    order, (to, ho, he) = _backend.agent_order(heads, tails, n)
    hs, ts = heads[order], tails[order]
    assert sorted(order.tolist()) == list(range(len(edges))) and np.all(np.diff(ts) >= 0)
    for a in range(n):
        assert np.all(ts[to[a]:to[a + 1]] == a) and to[a + 1] - to[a] == np.sum(tails == a)
        mine = he[ho[a]:ho[a + 1]]
        assert np.all(hs[mine] == a) and len(mine) == np.sum(heads == a) and np.all(np.diff(mine) > 0)
    assert {x.dtype for x in (to, ho, he)} == {np.dtype(np.int32)}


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


# ---------------------------------------------------------------------------- the fused right-hand side
def _space_team(rng, n=700, angle=True, rotation=True, quadratic=False):
    """Point masses in space on a random minimally rigid graph, position control against a VRS that
    turns (a yaw spline) after a constant attitude, per-agent masses and per-edge parameters
    (``quadratic``: linear springs with per-edge k and a uniform damping, the parameter kinds of
    ``test_quadratic_springs_in_space_take_the_kernel``, whose forces kernel it then shares)."""
    g = fx.henneberg_graph(n, 4, d=3)
    shape = 10.0 * rng.random((n, 3))
    z_star = np.linalg.norm(shape[g.heads] - shape[g.tails], axis=1)
    masses = rng.uniform(0.5, 2.0, n)
    yaw = fx.WaypointSpline(times=[0.0, 2.0, 5.0], points=[[0.0], [0.7], [-0.4]]) if angle else None
    R0 = None
    if rotation:
        from scipy.spatial.transform import Rotation

        R0 = Rotation.from_euler("xyz", [10.0, -5.0, 30.0], degrees=True).as_matrix()
    pos = fx.PositionControl(shape=shape, masses=masses, KPs=rng.uniform(2, 6, 3 * n), KDs=rng.uniform(5, 9, 3 * n),
                             rho=30.0, eps=0.1, frame_position=fx.HelixPath(radius=2.0, climb=1.0, duration=5.0),
                             frame_angle=yaw, frame_rotation=R0)
    mu = rng.uniform(5, 15, g.m)
    if quadratic:
        law = fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=z_star, k=mu), damping=2.0)
    else:
        law = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=z_star, mu=mu, m=g.m),
                              damping=rng.uniform(1, 5, g.m))
    return fx.ClosedLoop(plant=fx.PointMass(masses=masses, n=n, d=3), formation=law, external=pos), shape


def test_fused_rhs_in_space_is_the_models(fused):
    """The whole right-hand side fused (``ClosedLoop._fused_rhs``: edges once, the sliding norm, the
    per-agent laws) against the laws on arrays (``_step``), to 1e-12, in space with a turning VRS
    after a constant attitude and per-agent / per-edge parameters (the lattice above has uniform
    ones, which the kernels read once)."""
    rng = np.random.default_rng(11)
    cl, shape = _space_team(rng)
    assert cl._fused_rhs is not None and cl.graph.m > EDGES
    assert {type(x) for x in cl.formation.fused_edges["params"][1:] + (cl.formation.fused_edges["damping"],)} == {np.ndarray}
    for t in (0.0, 1.3, 4.1):
        y = cl.initial_state(shape + 0.4 * rng.standard_normal(shape.shape), rng.standard_normal(shape.shape))
        _close(cl.rhs(t, y), cl._step(t, y)["ydot"])


def test_fused_rhs_of_the_formation_law_alone(fused):
    """No external law: dy/dt = (v, -F^T f / m), fused, in the plane, per-edge damping."""
    rng = np.random.default_rng(3)
    g = fx.henneberg_graph(1200, 6)
    pos = 30.0 * rng.random((g.n, 2))
    z_star = np.linalg.norm(pos[g.heads] - pos[g.tails], axis=1) * rng.uniform(0.8, 1.2, g.m)
    cl = fx.ClosedLoop(plant=fx.PointMass(masses=rng.uniform(1, 2, g.n), n=g.n),
                       formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=z_star, k=3.0),
                                                 damping=rng.uniform(1, 3, g.m)))
    assert cl._fused_rhs is not None and isinstance(cl.formation.fused_edges["damping"], np.ndarray)
    y = cl.initial_state(pos, rng.standard_normal(pos.shape))
    _close(cl.rhs(0.0, y), cl._step(0.0, y)["ydot"])


def test_what_the_fused_rhs_leaves_to_the_laws_on_arrays(fused):
    """Leader control, a ground, dense gains, failed agents and external forces keep the laws on
    arrays (the formation law's own kernel may still serve); each gives the model's numbers."""
    import dataclasses

    rng = np.random.default_rng(4)
    cl, shape = _space_team(rng, n=500, angle=False, rotation=False, quadratic=True)
    y = cl.initial_state(shape + 0.3 * rng.standard_normal(shape.shape), rng.standard_normal(shape.shape))
    ground = dataclasses.replace(cl, plant=fx.PointMass(masses=cl.masses, n=cl.graph.n, d=3, ground=fx.Ground()))
    stopped = dataclasses.replace(cl, stopped=(3,))
    for loop in (ground, stopped):
        assert loop._fused_rhs is None
        _close(loop.rhs(0.5, y), loop._step(0.5, y)["ydot"])
    push = rng.standard_normal(shape.shape)
    assert cl._fused_rhs is not None
    _close(cl.rhs(0.5, y, push), cl._step(0.5, y, push)["ydot"])
    g = fx.henneberg_graph(1500, 3)
    leader = fx.LeaderControl(graph=g, leader=0, neighbour=1, KPa=2.0, KIa=1.0, require_rigidity=False,
                              reference=fx.ConstantReference(value=[1.0, 2.0, 0.3]))
    law = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=2.0, mu=10.0, m=g.m), damping=1.0)
    assert fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=g.n), formation=law, external=leader)._fused_rhs is None
