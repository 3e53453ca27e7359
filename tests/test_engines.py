"""The engines compute the same model: the literal dense equations of the paper (oracle), the
vectorised numpy closed loop (batched or not), the real-time torque law and the JAX engine.

JAX tests skip cleanly when the optional extra is not installed; they are kept short (a few
seconds simulated, few compiled programs) because compilation counts."""

import dataclasses
import functools

import numpy as np
import pytest

import formatrix as fx
from formatrix._literal import LiteralModel
from formatrix.control import make_torque_law

SCENARIOS = ["paper-leader", "paper-position", "paper-position-no-omega", "lattice-position"]


@functools.cache
def _loops():
    """The closed loops the tests below compare, by name (:data:`LOOP_NAMES`), built at the first test
    that reads them, once per process: collecting this file (every xdist worker does) cost 0.9 CPU-s
    when they were built at its import."""
    loops = {}
    for name in SCENARIOS:
        loops[name] = fx.load_scenario(name).problem
    sc = fx.load_scenario("paper-leader")
    cl = sc.problem.closed_loop
    fl = dataclasses.replace(cl.formation, dynamic=True)
    loops["leader-dynamic-law"] = dataclasses.replace(sc.problem,
                                                      closed_loop=fx.ClosedLoop(plant=cl.plant, formation=fl,
                                                                                external=cl.external,
                                                                                orientation=cl.orientation))
    pm = fx.PointMass(masses=cl.plant.translational_mass, n=6)
    loops["leader-point-mass"] = dataclasses.replace(sc.problem,
                                                     closed_loop=fx.ClosedLoop(plant=pm, formation=cl.formation,
                                                                               external=cl.external))
    sp = fx.load_scenario("paper-position")
    ext = dataclasses.replace(sp.problem.closed_loop.external,
                              frame_angle=fx.WaypointSpline(times=[0, 10, 30], points=[[0.0], [0.5], [1.0]]))
    cl2 = sp.problem.closed_loop
    loops["position-rotating-frame"] = dataclasses.replace(sp.problem,
                                                           closed_loop=fx.ClosedLoop(plant=cl2.plant,
                                                                                     formation=cl2.formation,
                                                                                     external=ext,
                                                                                     orientation=cl2.orientation))
    g = cl.graph
    comp = fx.CompositeCoupling(m=g.m, parts=[(list(range(5)), fx.BarrierSpring(z_star=1.5, mu=10.0, m=5)),
                                      (list(range(5, 9)), fx.QuadraticSpring(z_star=1.5, k=7.0, m=4))])
    fl2 = fx.FormationLaw(graph=g, coupling=comp, damping=20.0)
    loops["leader-composite-springs"] = dataclasses.replace(sc.problem,
                                                            closed_loop=fx.ClosedLoop(plant=cl.plant, formation=fl2,
                                                                                      external=cl.external,
                                                                                      orientation=cl.orientation))
    return loops


#: The names of :func:`_loops` (the tests' parameters; test_rhs_matches_literal_oracle checks the list).
LOOP_NAMES = sorted(SCENARIOS + ["leader-dynamic-law", "leader-point-mass", "position-rotating-frame",
                                 "leader-composite-springs"])


def _states(problem, k, rng, spread=0.3):
    y0 = problem.y0()
    cl = problem.closed_loop
    out = []
    while len(out) < k:
        y = y0 + spread * rng.standard_normal(y0.shape)
        r = cl.layout.unpack(y)[0]
        if fx.min_pair_distance(r)[0] > 0.2:
            out.append((float(rng.uniform(0, 80)), y))
    return out


def _close(a, b, rtol):
    scale = max(np.max(np.abs(b)), 1e-300)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("name", LOOP_NAMES)
def test_rhs_matches_literal_oracle(name):
    """The vectorised right-hand side is the paper's dense equations, at random states."""
    assert sorted(_loops()) == LOOP_NAMES
    problem = _loops()[name]
    cl = problem.closed_loop
    lit = LiteralModel(cl)
    rng = np.random.default_rng(11)
    for t, y in _states(problem, 8, rng):
        _close(cl.rhs(t, y), lit.rhs(t, y), 1e-10)


@pytest.mark.parametrize("name", ["paper-leader", "paper-position", "leader-dynamic-law", "leader-composite-springs",
                                  "position-rotating-frame"])
def test_batched_step_equals_one_state_at_a_time(name):
    """ClosedLoop.rhs / diagnostics over a batch of states (B, size) equal the per-state values."""
    problem = _loops()[name]
    cl = problem.closed_loop
    rng = np.random.default_rng(5)
    states = _states(problem, 5, rng)
    t = np.array([s[0] for s in states])
    Y = np.array([s[1] for s in states])
    batch = cl.rhs(t, Y)
    diag = cl.diagnostics_batch(t, Y)
    for k, (tk, yk) in enumerate(states):
        _close(batch[k], cl.rhs(tk, yk), 1e-13)
        one = cl.diagnostics(tk, yk)
        for key, val in one.items():
            if key == "power_balance_residual":      # a rounding-level quantity: compare absolutely
                assert abs(diag[key][k] - val) < 1e-9
            else:
                _close(np.asarray(diag[key][k]), np.asarray(val), 1e-12)


def test_closed_loop_torques_are_the_plant_methods():
    """The closed loop's batched inverse dynamics is OmniRobot.torques / .acceleration."""
    problem = _loops()["paper-leader"]
    cl = problem.closed_loop
    rng = np.random.default_rng(2)
    for t, y in _states(problem, 4, rng):
        s = cl._step(t, y)
        r, v, phi, w, _ = cl.layout.unpack(y)
        q, qd = np.column_stack([r, phi]), np.column_stack([v, w])
        wrench = np.column_stack([s["u_r"], s["orientation"]["u_phi"]]) + cl.plant.coriolis_force(qd)
        tau = cl.plant.torques(q, wrench)
        _close(s["torques"], tau, 1e-14)
        _close(s["acc"], cl.plant.acceleration(q, qd, tau)[:, :2], 1e-14)


def _engines():
    from formatrix.engines import available

    return available()


@pytest.mark.parametrize("engine", _engines())
@pytest.mark.parametrize("name", ["paper-leader", "paper-position", "paper-position-no-omega", "leader-composite-springs",
                                  "position-rotating-frame"])
def test_realtime_torque_law_matches_simulator(name, engine):
    """The controller alone is ClosedLoop.commands: the simulator's torques, numpy or compiled."""
    problem = _loops()[name]
    cl = problem.closed_loop
    law = make_torque_law(problem, engine=engine)
    rng = np.random.default_rng(8)
    for t, y in _states(problem, 10, rng):
        r, v, phi, w, _ = cl.layout.unpack(y)
        tau = law(t, np.column_stack([r, phi]), np.column_stack([v, w]))
        _close(tau, cl._step(t, y)["torques"], 1e-12)


def test_realtime_torque_law_rejects_point_masses():
    with pytest.raises(fx.FormatrixValueError, match="omni"):
        make_torque_law(_loops()["lattice-position"])


def test_unknown_engine_is_an_error():
    with pytest.raises(fx.FormatrixValueError, match="engine"):
        fx.simulate(fx.load_scenario("paper-leader"), engine="numba")


# ------------------------------------------------------------------------------ JAX
@pytest.fixture(scope="module")
def je():
    pytest.importorskip("jax")
    pytest.importorskip("diffrax")
    from formatrix.engines import jax_engine

    return jax_engine


@pytest.mark.parametrize("name", LOOP_NAMES)
def test_jax_rhs_matches_literal_oracle(je, name):
    """The closed loop traced by JAX (a pytree argument of the compiled program) is the paper's
    dense equations, one state at a time and batch-first with a time per state."""
    import jax
    import jax.numpy as jnp

    problem = _loops()[name]
    cl = problem.closed_loop
    rhs = jax.jit(je.vector_field)
    lit = LiteralModel(cl)
    rng = np.random.default_rng(3)
    states = _states(problem, 4, rng)
    for t, y in states:
        _close(np.asarray(rhs(cl, t, jnp.asarray(y))), lit.rhs(t, y), 1e-10)
    T = np.array([s[0] for s in states])
    Y = np.array([s[1] for s in states])
    out = np.asarray(rhs(cl, jnp.asarray(T), jnp.asarray(Y)))
    for k, (t, y) in enumerate(states):
        _close(out[k], cl.rhs(t, y), 1e-10)


def test_jax_torques_match_simulator(je):
    import jax
    import jax.numpy as jnp

    problem = _loops()["paper-leader"]
    cl = problem.closed_loop
    commands = jax.jit(lambda c, t, y: c.commands(t, y))
    for t, y in _states(problem, 3, np.random.default_rng(4)):
        _close(np.asarray(commands(cl, t, jnp.asarray(y))), cl._step(t, y)["torques"], 1e-12)


def test_jax_engine_reproduces_numpy_engine(je):
    """Same DOP853 algorithm: same steps, trajectories to rounding, identical diagnostics layout."""
    sc = fx.load_scenario("paper-leader", overrides={"simulation": {"rtol": 1e-6, "atol": 1e-9}})
    a = fx.simulate(sc, t_end=4.0)
    b = fx.simulate(sc, t_end=4.0, engine="jax")
    assert b.status == a.status == "success"
    assert b.solver_stats["nsteps"] == a.solver_stats["nsteps"]
    assert b.solver_stats["nfev"] == a.solver_stats["nfev"]
    np.testing.assert_allclose(b.t, a.t)
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9)
    np.testing.assert_allclose(b.wheel_torques, a.wheel_torques, rtol=1e-6, atol=1e-8)
    assert set(b.dataset.data_vars) == set(a.dataset.data_vars)


def test_jax_engine_stops_where_agents_meet(je):
    sc = fx.load_scenario("paper-leader", overrides={"simulation": {"rtol": 1e-6, "atol": 1e-9}})
    ini = sc.problem.initial
    rng = np.random.default_rng(3)
    dp, dv = 0.3 * rng.standard_normal((6, 6, 2)), 0.1 * rng.standard_normal((6, 6, 2))
    start = dataclasses.replace(ini, positions=ini.positions + dp[5], velocities=ini.velocities + dv[5])
    problem = dataclasses.replace(sc.problem, initial=start, t_end=4.0)   # two agents meet at 2.53 s
    a = fx.simulate(problem)
    b = fx.simulate(problem, engine="jax")
    assert a.status == b.status == "collision"
    assert abs(a.t[-1] - b.t[-1]) < 1e-9
    assert b.message.split(" met at")[0] == a.message.split(" met at")[0]


def test_jax_diffrax_solver_agrees(je):
    sc = fx.load_scenario("paper-leader", overrides={"simulation": {"rtol": 1e-8, "atol": 1e-10, "method": "RK45"}})
    a = fx.simulate(sc, t_end=3.0)
    b = fx.simulate(sc, t_end=3.0, engine="jax")
    assert b.success and "diffrax" in b.solver_stats["solver"]
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-6)


def test_jax_engine_refuses_what_it_cannot_run(je):
    sc = fx.load_scenario("paper-leader", overrides={"simulation": {"method": "Radau"}})
    with pytest.raises(fx.FormatrixValueError, match="methods"):
        fx.simulate(sc, engine="jax")


# ------------------------------------------------------------------------------ JAX, large graphs
def _lattice_problem(n_edges_over: int = 0, n_times_m_over: int = 0):
    """The lattice-position scenario on the smallest square-ish lattice with more than
    ``n_edges_over`` edges and more than ``n_times_m_over`` agent-edge pairs."""
    for size in range(2, 40):
        for rows, cols in ((size, size), (size, size + 1)):
            n, m = rows * cols, 3 * rows * cols - 2 * (rows + cols) + 1
            if m > n_edges_over and n * m > n_times_m_over:
                return fx.load_scenario("lattice-position", overrides={
                    "agents": {"count": n}, "shape": {"rows": rows, "cols": cols}}).problem
    raise AssertionError("no lattice large enough")


@pytest.fixture(scope="module")
def large_graphs():
    """Lattices just past the JAX branch thresholds of _backend (whatever their values)."""
    from formatrix import _backend

    return {"dense-incidence": _lattice_problem(n_edges_over=_backend.UNROLL_EDGES),
            "segment-sum": _lattice_problem(n_times_m_over=_backend.DENSE_INCIDENCE)}


@pytest.mark.parametrize("branch", ["dense-incidence", "segment-sum"])
def test_jax_large_graph_branches_match_literal_oracle(je, large_graphs, branch):
    """Graphs with more edges than the JAX unroll threshold: edge gathers by ``take`` and the
    scatter-add as a dense incidence product (medium graphs) or ``segment_sum`` (large ones),
    traced inside the closed loop's right-hand side, against the paper's dense equations."""
    import jax
    import jax.numpy as jnp

    from formatrix import _backend

    problem = large_graphs[branch]
    cl = problem.closed_loop
    g = cl.graph
    assert g.m > _backend.UNROLL_EDGES
    assert (g.n * g.m <= _backend.DENSE_INCIDENCE) == (branch == "dense-incidence")
    lit = LiteralModel(cl)
    states = _states(problem, 3, np.random.default_rng(21), spread=0.1)
    rhs = jax.jit(je.vector_field)
    T = np.array([s[0] for s in states])
    Y = np.array([s[1] for s in states])
    out = np.asarray(rhs(cl, jnp.asarray(T), jnp.asarray(Y)))
    for k, (t, y) in enumerate(states):
        _close(out[k], lit.rhs(t, y), 1e-10)


@pytest.mark.parametrize("branch", ["dense-incidence", "segment-sum"])
def test_jax_edge_helpers_equal_numpy_on_large_graphs(je, large_graphs, branch):
    """_backend.edge_difference and scatter_edges, JAX branch for large graphs against numpy,
    batch-first (two leading axes) and for one state."""
    import jax.numpy as jnp

    from formatrix import _backend

    g = large_graphs[branch].closed_loop.graph
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2, 3, g.n, 2))
    w = rng.standard_normal((2, 3, g.m, 2))
    for xs, ws in ((x, w), (x[0, 0], w[0, 0])):
        np.testing.assert_allclose(np.asarray(_backend.edge_difference(jnp.asarray(xs), g.heads, g.tails)),
                                   _backend.edge_difference(xs, g.heads, g.tails), rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.asarray(_backend.scatter_edges(jnp.asarray(ws), g.heads, g.tails, g.n)),
                                   _backend.scatter_edges(ws, g.heads, g.tails, g.n), rtol=0, atol=1e-12)


def _cache_probe():
    """This process's persistent compilation cache: the folder (or None) its import of the engine gave
    JAX; with a folder, a program no process compiled before (a fresh constant in it) is written there.
    (Run as it is in this process and, from its source, in a second one.)"""
    import pathlib
    import uuid

    import jax

    from formatrix.engines import jax_engine as je

    folder = je.compilation_cache_dir()
    assert jax.config.jax_compilation_cache_dir == folder
    if folder is not None:
        old = jax.config.jax_persistent_cache_min_compile_time_secs
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)      # every program, however quick
        before = set(pathlib.Path(folder).iterdir())
        try:
            def persist_probe(x):
                return x * (uuid.uuid4().int / 2.0**128) + 1.0

            jax.jit(persist_probe)(1.0).block_until_ready()
        finally:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", old)
        assert any(p.name.startswith("jit_persist_probe-") for p in set(pathlib.Path(folder).iterdir()) - before)
    return folder


def test_compiled_programs_persist_between_processes(tmp_path):
    """The persistent compilation cache: importing the engine points JAX's cache at the folder
    $FORMATRIX_JAX_CACHE names, where every compiled program is written (a second process then loads
    it instead of compiling it); "off" disables it. The setting is read once, at the import: this
    process (the suite's setting) shows one case and a real second process the other. (Session 8's
    form ran two subprocesses, one of them compiling and running paper-leader, 7-9 CPU-s: the cache is
    JAX's, the same for every program, so a small one shows it.)"""
    import inspect
    import os
    import subprocess
    import sys

    here = _cache_probe()
    env = os.environ.get("FORMATRIX_JAX_CACHE")
    if env is not None:
        assert here == (None if env.strip().lower() in ("", "off", "0", "none") else os.path.abspath(env))
    # the other setting in a second process: "off" (or, when this process runs without the cache, a folder)
    other = None if here is not None else str(tmp_path / "jaxcache")
    out = subprocess.run([sys.executable, "-c", inspect.getsource(_cache_probe) + "\nprint(_cache_probe())"],
                         env={**os.environ, "FORMATRIX_JAX_CACHE": other or "off"}, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == str(other), out.stderr[-2000:]
