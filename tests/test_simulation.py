"""The closed loops of Sections V-VIII simulated: exactness of the inverse dynamics, Lyapunov
functions, power balance, Casimir, an analytic oscillator, collisions, NetCDF round trip."""

import numpy as np
import pytest
import xarray as xr

import formatrix as fx
from formatrix.agents import omni_input_matrix, omni_input_matrix_inverse

from paper_data import G1_EDGES as G1, MASS, H, Q0, QD0, ROBOT, SHAPE  # noqa: F401
FAST = fx.SolverOptions(output_dt=0.05)


def _robot(n=6):
    return fx.OmniRobot(**ROBOT, n=n)


def _leader_loop(plant, reference=None, dynamic=False):
    g = fx.Graph(6, G1)
    fl = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=9), damping=20.0, dynamic=dynamic)
    ref = reference or fx.StackedReference(parts=(fx.PaperPath(), fx.ConstantReference(value=[np.pi / 3])))
    ext = fx.LeaderControl(graph=g, leader=0, neighbour=1, KPa=20.0, KIa=20.0, reference=ref, target=SHAPE)
    ori = fx.OrientationControl(inertia=plant.rotational_inertia, KP=16.0, KD=8.0) if plant.rigid_body else None
    return fx.ClosedLoop(plant=plant, formation=fl, external=ext, orientation=ori)


def _initial(rigid=True, zt=None):
    return fx.InitialState(positions=Q0[:, :2], velocities=QD0[:, :2],
                           angles=Q0[:, 2] if rigid else None, angular_velocities=QD0[:, 2] if rigid else None, zt=zt)


@pytest.fixture(scope="module")
def rigid_leader_run():
    """The paper's leader loop on omni robots, 10 s (shared by the tests that only read it)."""
    return fx.simulate(fx.Problem(closed_loop=_leader_loop(_robot()), initial=_initial(), t_end=10.0, solver=FAST))


@pytest.fixture(scope="module")
def point_leader_run():
    """The same loop on point masses of the robots' translational mass, static law, 10 s."""
    pm = fx.PointMass(masses=_robot().translational_mass, n=6)
    return fx.simulate(fx.Problem(closed_loop=_leader_loop(pm), initial=_initial(False), t_end=10.0, solver=FAST))


def test_cos_sin_of_a_team_is_each_offsets_own_cos_and_sin():
    """``_backend.cos_sin`` evaluates every offset of an array of headings in one numpy call: the
    values are those of ``cos(phi + o)``, ``sin(phi + o)`` offset by offset, bit for bit (what the
    omni plant's G and G^-1 read), for a team and a batch of teams, over many turns."""
    from formatrix._backend import cos_sin

    rng = np.random.default_rng(12)
    offsets = (np.pi / 3, 0.0, -np.pi / 3, np.pi / 6, np.pi)
    for phi in (rng.uniform(-60.0, 60.0, 6), rng.uniform(-1e3, 1e3, (50, 7)), np.array([0.0, np.pi, -np.pi / 3])):
        got = cos_sin(phi, offsets)
        assert len(got) == len(offsets)
        for (c, s), o in zip(got, offsets):
            assert c.shape == phi.shape and np.array_equal(c, np.cos(phi + o)) and np.array_equal(s, np.sin(phi + o))
    c, s = cos_sin(np.float64(0.25), (0.0,))[0]          # one heading: numpy scalars, as before
    assert c == np.cos(0.25) and s == np.sin(0.25) and np.ndim(c) == 0


def test_the_numpy_helpers_written_out_give_numpys_own_values():
    """The numpy branches that write a small operation out (for the per-call cost of a small team's
    rhs) give the values of the plain numpy expression they replace, bit for bit: ``matvec`` of
    3 x 3 entries is einsum of the assembled matrices, ``cos_sin``'s factors and divisor are the
    products offset by offset, ``scatter_edges``'s flat bincount is one bincount per coordinate,
    ``wrap_angle`` of a float is that of an array, ``concat_last`` is a concatenation, ``clip`` is
    numpy's."""
    from formatrix._backend import clip, concat_last, cos_sin, matrix, matvec, scatter_edges
    from formatrix.geometry import wrap_angle

    rng = np.random.default_rng(3)
    for shape in [(1,), (6,), (7,), (5, 6), ()]:
        A = [[rng.standard_normal(shape) * 10.0 ** rng.uniform(-4, 4) for _ in range(3)] for _ in range(3)]
        x = rng.standard_normal(shape + (3,)) * 10.0 ** rng.uniform(-4, 4, 3)
        want = np.einsum("...ij,...j->...i", matrix(A), x)
        assert np.array_equal(matvec(A, x), want) and np.array_equal(matvec(A, [x[..., j] for j in range(3)]), want)
        phi, R = rng.uniform(-50.0, 50.0, shape), rng.uniform(0.01, 1.0, shape)
        offsets = (np.pi / 3, np.pi, -np.pi / 3)
        for (c, s), o in zip(cos_sin(phi, offsets, scale=(2.0 / 3.0, R)), offsets):
            assert np.array_equal(c, ((2.0 / 3.0) * np.cos(phi + o)) * R) and np.array_equal(s, ((2.0 / 3.0) * np.sin(phi + o)) * R)
        for (c, s), o in zip(cos_sin(phi, offsets, divisor=R), offsets):
            assert np.array_equal(c, np.cos(phi + o) / R) and np.array_equal(s, np.sin(phi + o) / R)
    for n, m, d in [(6, 9, 2), (8, 18, 3), (3, 1, 2)]:
        heads = rng.integers(0, n, m)
        tails = (heads + rng.integers(1, n, m)) % n
        w = rng.standard_normal((m, d)) * 10.0 ** rng.uniform(-5, 5, (m, d))
        want = np.stack([np.bincount(heads, w[:, a], minlength=n) - np.bincount(tails, w[:, a], minlength=n)
                         for a in range(d)], axis=-1)
        assert np.array_equal(scatter_edges(w, heads, tails, n), want)
        assert np.array_equal(scatter_edges(w[None], heads, tails, n)[0], want)
    angles = np.concatenate([rng.standard_normal(2000) * 10.0 ** rng.uniform(-8, 3, 2000),
                             [0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi]])
    wrapped = wrap_angle(angles)
    assert wrapped.max() <= np.pi and wrapped.min() > -np.pi
    assert np.array_equal([wrap_angle(float(a)) for a in angles], wrapped)
    x = np.concatenate([rng.standard_normal(500) * 10.0 ** rng.uniform(-5, 5, 500), [np.nan, np.inf, -np.inf, -0.0]])
    lo, hi = rng.standard_normal(x.size) - 1.0, rng.standard_normal(x.size) + 1.0
    lo[::7] = hi[::7] + 0.5                          # crossed bounds: numpy's clip gives hi
    assert np.array_equal(clip(x, lo, hi), np.clip(x, lo, hi), equal_nan=True)
    parts = [rng.standard_normal((4, 2)), rng.standard_normal((4, 3))]
    assert np.array_equal(concat_last(parts), np.concatenate(parts, axis=-1))
    assert np.array_equal(concat_last([np.ones((2, 1)), np.zeros(3)]), [[1.0, 0, 0, 0], [1.0, 0, 0, 0]])   # broadcast


def test_one_state_on_plain_values_is_the_batch_bit_for_bit():
    """Every built-in's rhs and commands at one state and a float time (the numpy engine's call: the
    references, the leader laws and the sliding gain then run on plain floats) equal those of the
    same states as a batch (arrays throughout), bit for bit."""
    from formatrix.scenarios.loader import list_scenarios

    rng = np.random.default_rng(8)
    for name in list_scenarios():
        problem = fx.load_scenario(name).problem
        cl = problem.closed_loop
        y0 = problem.y0()
        Y = y0 + 0.05 * rng.standard_normal((3, y0.size))
        T = np.array([0.0, 7.3, 31.0])
        batch, commands = cl.rhs(T, Y), cl.commands(T, Y)
        for k in range(3):
            assert np.array_equal(cl.rhs(float(T[k]), Y[k]), batch[k]), name
            assert np.array_equal(cl.commands(float(T[k]), Y[k]), commands[k]), name


def test_inverse_dynamics_equals_point_mass(rigid_leader_run, point_leader_run):
    """tau = G^-1 (u_r + u_phi + C qdot) cancels the base dynamics exactly: same r(t) as point masses."""
    rigid, point = rigid_leader_run, point_leader_run
    assert rigid.success and point.success
    np.testing.assert_allclose(rigid.positions, point.positions, atol=1e-7)
    assert np.all(np.isfinite(rigid.wheel_torques))


def test_orientation_error_obeys_linear_ode(rigid_leader_run):
    """phit'' + K_D phit' + K_P phit = 0: critically damped for K_P = 16, K_D = 8 (every sample of 10 s)."""
    res = rigid_leader_run
    e0 = fx.wrap_angle(0.0 - Q0[:, 2])
    de0 = -QD0[:, 2]
    t = res.t[:, None]
    expected = (e0 + (de0 + 4 * e0) * t) * np.exp(-4 * t)
    np.testing.assert_allclose(res.dataset["angle_error"].values, expected, atol=1e-7)


def test_G_inverse_exact():
    rng = np.random.default_rng(1)
    phi = rng.uniform(-10, 10, 50)
    R = rng.uniform(0.01, 0.1, 50)
    L = rng.uniform(0.1, 0.5, 50)
    prod = omni_input_matrix(phi, R, L) @ omni_input_matrix_inverse(phi, R, L)
    np.testing.assert_allclose(prod, np.broadcast_to(np.eye(3), prod.shape), atol=1e-13)


def test_leader_lyapunov_never_increases_constant_reference():
    """Proposition 4 (ii): dV/dt = -rdot^T T^T gamma T rdot <= 0 for constant a*."""
    ref = fx.ConstantReference(value=[-4.0, 4.0, np.pi / 3])
    loop = _leader_loop(fx.PointMass(masses=MASS, n=6), reference=ref)
    res = fx.simulate(fx.Problem(closed_loop=loop, initial=_initial(False), t_end=20.0, solver=FAST))
    V = res.lyapunov
    assert np.all(np.diff(V) <= 1e-9 * V[0])
    assert V[-1] < 1e-3 * V[0]


def _position_loop(rho=0.0, eps=0.1, reference=None, plant=None):
    vrs = SHAPE.copy()
    vrs[[3, 5]] = vrs[[5, 3]]
    g = fx.complete_graph(6)
    zs = fx.distances(vrs, g.edges)
    plant = plant or fx.PointMass(masses=MASS, n=6)
    fl = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=zs, mu=10.0), damping=20.0)
    ext = fx.PositionControl(shape=vrs, masses=plant.translational_mass,
                             frame_position=reference or fx.ConstantReference(value=[-4.0, 3.0]), KPs=5.0, KDs=10.0,
                             rho=rho, eps=eps)
    return fx.ClosedLoop(plant=plant, formation=fl, external=ext)


def test_position_lyapunov_never_increases_without_omega():
    """Proposition 5 (ii): dV_p/dt = -rt'^T Pi rt' <= 0 with omega = 0 and a constant reference."""
    res = fx.simulate(fx.Problem(closed_loop=_position_loop(rho=0.0), initial=_initial(False), t_end=20.0, solver=FAST))
    V = res.lyapunov
    assert np.all(np.diff(V) <= 1e-9 * V[0])


def test_power_balance_along_trajectory():
    """dW/dt (finite differences of the simulated W) equals -zdot^T B zdot + rdot^T nu.

    Central differences are second order: the gap must be small and shrink ~4x when the
    sampling step halves (checked away from t = 0, where the transient is sharpest)."""
    gaps = []
    for dt in (0.002, 0.001):
        opts = fx.SolverOptions(output_dt=dt, rtol=1e-10, atol=1e-12)
        res = fx.simulate(fx.Problem(closed_loop=_position_loop(rho=50.0), initial=_initial(False), t_end=2.0, solver=opts))
        dWdt = np.gradient(res.total_energy, res.t, edge_order=2)
        balance = res.dataset["power_supplied"].values - res.dataset["power_dissipated"].values
        sel = res.t > 0.1
        gaps.append(np.abs(dWdt - balance)[sel].max())
        scale = np.abs(balance).max()
        assert np.abs(res.power_balance_residual).max() < 1e-9 * scale
    assert gaps[1] < 1e-4 * scale
    assert gaps[1] < gaps[0] / 2.5


def test_dynamic_law_on_casimir_leaf_equals_static(point_leader_run):
    pm = fx.PointMass(masses=MASS, n=6)
    static = point_leader_run
    dyn = fx.simulate(fx.Problem(closed_loop=_leader_loop(pm, dynamic=True), initial=_initial(False), t_end=10.0, solver=FAST))
    np.testing.assert_allclose(dyn.positions, static.positions, atol=1e-7)


def test_dynamic_law_off_leaf_keeps_casimir_offset(point_leader_run):
    """Remark 5: off Omega_c the Casimir K = F r - zt keeps its initial offset from z*."""
    pm = fx.PointMass(masses=MASS, n=6)
    z0 = fx.distances(Q0[:, :2], G1)
    delta = np.linspace(-0.2, 0.2, 9)
    dyn = fx.simulate(fx.Problem(closed_loop=_leader_loop(pm, dynamic=True), initial=_initial(False, zt=z0 - 1.5 + delta),
                                 t_end=10.0, solver=FAST))
    K = dyn.distances - dyn.dataset["controller_zt"].values
    np.testing.assert_allclose(K, np.broadcast_to(1.5 - delta, K.shape), atol=1e-7)
    assert np.abs(dyn.positions - point_leader_run.positions).max() > 1e-2  # it drifts from the static law


def test_two_agents_quadratic_spring_damped_oscillator():
    """Two masses, one ECB (k, b), no leader: the length obeys mu z'' + b z' + k (z - z*) = 0, mu = m / 2."""
    m, k, b, zs = 2.0, 8.0, 1.0, 1.0
    g = fx.Graph(2, [(0, 1)])
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=m, n=2),
                         formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=zs, k=k), damping=b))
    z0 = 1.5
    ini = fx.InitialState(positions=[[0, 0], [z0, 0]], velocities=[[0, 0], [0, 0]])
    res = fx.simulate(fx.Problem(closed_loop=loop, initial=ini, t_end=10.0,
                                 solver=fx.SolverOptions(output_dt=0.01, rtol=1e-10, atol=1e-12)))
    mu = m / 2
    wn, zeta = np.sqrt(k / mu), b / (2 * np.sqrt(k * mu))
    wd = wn * np.sqrt(1 - zeta**2)
    t = res.t
    x0 = z0 - zs
    analytic = zs + x0 * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))
    np.testing.assert_allclose(res.distances[:, 0], analytic, atol=1e-8)
    np.testing.assert_allclose(res.positions.mean(axis=1), np.broadcast_to([[z0 / 2, 0]], (t.size, 2)), atol=1e-10)


def test_lyapunov_equation_residual_machine_precision():
    ctl = _position_loop(rho=50.0).external
    Hm, Q = ctl.H_matrix(), ctl.Q_matrix()
    resid = Hm.T @ Q + Q @ Hm + np.eye(Hm.shape[0])
    assert np.abs(resid).max() < 1e-12
    assert np.linalg.eigvalsh(Q).min() > 0
    # the dense solve (non-diagonal gains) agrees with the decoupled one
    KP = 5.0 * np.eye(12)
    KP[0, 1] = KP[1, 0] = 1e-3
    dense = fx.PositionControl(shape=ctl.shape, masses=ctl.masses,
                               frame_position=fx.ConstantReference(value=[0.0, 0.0]), KPs=KP, KDs=10.0, rho=1.0, eps=0.1)
    Hd, Qd = dense.H_matrix(), dense.Q_matrix()
    assert np.abs(Hd.T @ Qd + Qd @ Hd + np.eye(24)).max() < 1e-12


def test_agents_driven_at_each_other_collide_cleanly():
    g = fx.Graph(2, [(0, 1)])
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=2),
                         formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=1.0), damping=0.0))
    ini = fx.InitialState(positions=[[0, 0], [1.0, 0.001]], velocities=[[5, 0], [-5, 0]])
    res = fx.simulate(fx.Problem(closed_loop=loop, initial=ini, t_end=5.0, collision_distance=0.05))
    assert res.status == "collision"
    assert res.events[-1]["kind"] == "collision"
    assert np.all(np.isfinite(res.positions))
    assert res.min_pair_distance == pytest.approx(0.05, abs=1e-6)
    assert res.t[-1] < 0.2


def test_result_netcdf_roundtrip_bit_for_bit(tmp_path, rigid_leader_run):
    res = rigid_leader_run
    path = res.save(tmp_path / "r.nc")
    back = fx.Result.load(path)
    xr.testing.assert_identical(back.dataset, res.dataset)
    assert back.events == res.events and back.solver_stats == res.solver_stats
    assert [p.name for p in tmp_path.iterdir()] == ["r.nc"]


def test_near_miss_events_recorded():
    res = fx.simulate(fx.Problem(closed_loop=_leader_loop(_robot()), initial=_initial(), t_end=3.0, solver=FAST,
                                 near_distance=1.2))
    assert any(e["kind"] == "near_miss" for e in res.events)
    # measured between bodies: the centre distance minus the two radii (L + R = 0.224 m each)
    assert all(e["gap"] < 1.2 and e["distance"] == pytest.approx(e["gap"] + 2 * 0.224) for e in res.events)


def test_min_pair_distance_over_all_pairs():
    rng = np.random.default_rng(3)
    r = rng.normal(size=(40, 2))
    d, i, j = fx.min_pair_distance(r)
    full = np.linalg.norm(r[:, None] - r[None], axis=2) + np.eye(40) * 1e9
    assert d == pytest.approx(full.min())
    assert full[i, j] == pytest.approx(d)


# ------------------------------------------------------------------------------ the public call
def test_simulate_takes_a_hand_built_closed_loop_and_solver_options():
    """simulate(closed_loop, initial, t_end=...) as the README builds it; solver options directly."""
    sc = fx.load_scenario("paper-leader")
    p = sc.problem
    a = fx.simulate(p.closed_loop, p.initial, t_end=1.0, method="RK45", rtol=1e-7)
    b = fx.simulate(sc, t_end=1.0, method="RK45", rtol=1e-7)
    assert a.solver_stats["method"] == "RK45" and a.solver_stats["rtol"] == 1e-7
    np.testing.assert_array_equal(a.positions, b.positions)


def test_simulate_rejects_what_it_does_not_know():
    sc = fx.load_scenario("paper-leader")
    with pytest.raises(fx.FormatrixTypeError, match="unknown simulate\\(\\) option 'rtoll'.*rtol"):
        fx.simulate(sc, rtoll=1e-6)
    with pytest.raises(fx.FormatrixTypeError, match="initial state"):
        fx.simulate(sc.problem.closed_loop, t_end=1.0)
    with pytest.raises(fx.FormatrixTypeError, match="t_end"):
        fx.simulate(sc.problem.closed_loop, sc.problem.initial)
    with pytest.raises(fx.FormatrixValueError, match="method"):
        fx.simulate(sc, method="Euler")
    with pytest.raises(fx.FormatrixValueError, match="chunk"):
        fx.simulate_batch(sc, [sc.problem.initial], chunk=8)


def test_summary_from_the_model_not_the_configuration():
    """The same leader team, loaded from TOML and built in Python, with the leader at index 1:
    identical summaries (the result carries its own typed metadata; nothing reads the TOML)."""
    from formatrix.analysis import summary

    sc = fx.load_scenario("paper-leader", overrides={
        "controller": {"leader": {"agent": "2", "neighbour": "3", "angle_deg": 0.0}},
        "simulation": {"t_end": 3.0, "rtol": 1e-6, "atol": 1e-9}})
    p = sc.problem
    cl = p.closed_loop
    assert cl.external.leader == 1 and cl.external.neighbour == 2
    g = fx.Graph(6, cl.graph.edges, names=[str(k) for k in range(1, 7)])
    shape = p.closed_loop.external.target
    law = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=1.5, mu=10.0, m=g.m), damping=20.0)
    leader = fx.LeaderControl(graph=g, leader=1, neighbour=2, KPa=20.0, KIa=20.0, target=shape,
                              reference=fx.StackedReference(parts=(fx.PaperPath(), fx.ConstantReference(value=[0.0]))))
    robot = fx.OmniRobot(**ROBOT, n=6)
    loop = fx.ClosedLoop(plant=robot, formation=law, external=leader,
                         orientation=fx.OrientationControl(inertia=robot.rotational_inertia, KP=16.0, KD=8.0))
    by_hand = fx.simulate(loop, p.initial, t_end=3.0, rtol=1e-6, atol=1e-9, near_distance=0.5)
    from_toml = fx.simulate(sc)
    a, b = summary(from_toml), summary(by_hand)
    for s in (a, b):
        s.pop("scenario"), s.pop("wall_time_s")
    assert a["final_formation_error"] is not None
    assert a == b
    np.testing.assert_array_equal(from_toml.dataset["leader_reference"].values, by_hand.dataset["leader_reference"].values)
    assert from_toml.dataset.attrs["leader"] == by_hand.dataset.attrs["leader"] == 1


def test_result_builds_its_dataset_at_first_use_with_the_same_values():
    """``Result.from_run`` returns before the per-sample diagnostics are evaluated: the states, the
    status, the events and the attributes are there at once, and the dataset with every
    diagnostic is built at its first use (or before pickling), from copies of the samples, with
    the values ``ClosedLoop.diagnostics_batch`` gives for them."""
    import pickle

    sc = fx.load_scenario("four-robots", overrides={"simulation": {"t_end": 1.0}})
    p = sc.problem
    t = np.linspace(0.0, 0.5, 11)
    Y = np.tile(p.y0(), (t.size, 1))
    Y[:, 0] += 0.1 * t                                     # the samples need not be a trajectory here
    stats = {"method": "DOP853", "nsteps": 3}
    res = fx.Result.from_run(p, t, Y, "success", "the run reached t_end", stats)
    assert res._dataset is None                            # nothing built yet
    positions, status, events = res.positions.copy(), res.status, res.events
    assert (status, res.solver_stats, res.z_star.size) == ("success", stats, p.closed_loop.graph.m)
    assert res._dataset is None and res.min_pair_distance > 0
    Y[:] = np.nan                                          # the caller's array: the result holds a copy
    stats["nsteps"] = 99
    ds = res.dataset                                       # the first use builds it
    assert res._dataset is ds and res.solver_stats["nsteps"] == 3
    np.testing.assert_array_equal(res.positions, positions)
    assert res.events == events and not np.isnan(ds["positions"].values).any()
    Y[:] = np.tile(p.y0(), (t.size, 1))
    Y[:, 0] += 0.1 * t
    want = p.closed_loop.diagnostics_batch(t, Y)
    for key in ("kinetic_energy", "spring_energy", "lyapunov", "power_balance_residual", "distances", "leader_error"):
        np.testing.assert_array_equal(ds[key].values, want[key])
    # pickling a result not yet built builds it first: the copy has the same dataset
    again = pickle.loads(pickle.dumps(fx.Result.from_run(p, t, Y, "success", "the run reached t_end",
                                                         {"method": "DOP853", "nsteps": 3})))
    assert again.dataset.identical(ds)
