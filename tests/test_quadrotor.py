"""The quadrotor (formatrix.quadrotor): rigid-body mechanics, the mixer and its limits, the
geometric attitude loop, and the one-model contract (numpy and JAX engines agree)."""

import numpy as np
import pytest
import scipy.integrate as si
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import formatrix as fx
from formatrix.quadrotor import CRAZYFLIE2, GRAVITY, Quadrotor, mixer_matrix, quaternion_from_euler, rotation_matrix

finite = st.floats(-1.0, 1.0, allow_nan=False)


def _team(n=2, spacing=0.5, **plant):
    """n Crazyflies on a line at their rest lengths (complete graph), soft barrier ECBs."""
    quad = Quadrotor.crazyflie2(n=n, **plant)
    g = fx.complete_graph(n)
    shape = np.column_stack([spacing * np.arange(n), np.zeros(n), np.zeros(n)])
    zs = np.linalg.norm(shape[g.edges[:, 1]] - shape[g.edges[:, 0]], axis=1)
    form = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=zs, mu=0.02, m=g.m), damping=0.03)
    return fx.ClosedLoop(plant=quad, formation=form), shape + np.array([0.0, 0.0, 1.0])


def _energy(quad, lay, Y):
    r, v, q, w, _ = lay.unpack(Y)
    return (0.5 * np.sum(quad.mass[:, None] * v**2, axis=(-2, -1)) + 0.5 * np.sum(quad.inertia * w**2, axis=(-2, -1))
            + quad.potential_energy(r))


def test_free_fall_at_g_conserves_energy_and_angular_momentum():
    # zero thrust (rotors off), a spinning start: the body falls at g and tumbles freely
    cl, r0 = _team(2)
    quad, lay = cl.plant, cl.layout
    v0 = np.array([[0.3, -0.2, 1.0], [0.0, 0.1, -0.5]])
    q0 = quaternion_from_euler(np.array([0.4, -1.0]), np.array([0.2, 0.7]), np.array([1.0, -2.0]))
    w0 = np.array([[3.0, -1.0, 7.0], [-5.0, 2.0, 0.5]])          # [rad/s], off the principal axes
    y0 = lay.pack(r0, v0, q0, w0)
    off = np.zeros((2, 4))
    sol = si.solve_ivp(lambda t, y: cl.plant_rhs(t, y, off), (0.0, 1.0), y0, method="DOP853", rtol=1e-11, atol=1e-12,
                       dense_output=True)
    ts = np.linspace(0.0, 1.0, 21)
    Y = sol.sol(ts).T
    r, v, q, w, _ = lay.unpack(Y)
    expected = r0 + v0 * ts[:, None, None] - 0.5 * GRAVITY * ts[:, None, None] ** 2 * np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(r, expected, atol=1e-10)
    E = _energy(quad, lay, Y)
    assert np.abs(E - E[0]).max() < 1e-9 * np.abs(E[0])
    # the angular momentum R J Omega is constant in the world frame, and |q| = 1 throughout
    L = np.einsum("...ij,...j->...i", rotation_matrix(q), quad.inertia * w)
    np.testing.assert_allclose(L, np.broadcast_to(L[0], L.shape), atol=1e-10 * np.abs(L[0]).max())
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-10)


def test_hover_total_thrust_is_n_m_g():
    # at the target shape, at rest and level: each robot hovers on m g, a quarter per rotor
    n = 4
    cl, r0 = _team(n)
    y = cl.initial_state(r0, np.zeros((n, 3)), quaternion_from_euler(0.0, 0.0, np.zeros(n)), np.zeros((n, 3)))
    d = cl.diagnostics(0.0, y)
    m = CRAZYFLIE2["mass"]
    assert d["thrust"].sum() == pytest.approx(n * m * GRAVITY, rel=1e-12)
    np.testing.assert_allclose(d["rotor_thrusts"], m * GRAVITY / 4, rtol=1e-12)
    np.testing.assert_allclose(d["thrust_torques"][:, 1:], 0.0, atol=1e-18)
    np.testing.assert_allclose(cl.rhs(0.0, y), 0.0, atol=1e-12)


@pytest.mark.parametrize("tilt", [(60.0, 0.0, 0.0), (0.0, -60.0, 45.0), (40.0, 45.0, -120.0)])
def test_attitude_loop_turns_b3_to_the_commanded_force_from_tilted_starts(tilt):
    # the inner loop alone (plant + AttitudeControl) under a constant sideways force command
    quad = Quadrotor.crazyflie2(n=1, yaw=np.radians(30.0))
    u_r = np.array([[0.08, -0.04, 0.0]])                              # [N], beside m g = 0.265 N
    roll, pitch, yaw = np.radians(tilt)

    def rhs(t, y):
        v, q, w = y[0:3][None], y[3:7][None], y[7:10][None]
        acc, alpha = quad.dynamics(q, v, w, quad.inverse_dynamics(q, v, w, u_r))
        return np.concatenate([acc[0], quad.attitude_rate(q, w)[0], alpha[0]])

    y0 = np.concatenate([np.zeros(3), quaternion_from_euler(roll, pitch, yaw), [1.0, -2.0, 0.5]])
    sol = si.solve_ivp(rhs, (0.0, 3.0), y0, method="DOP853", rtol=1e-9, atol=1e-12, dense_output=True)
    Y = sol.sol(np.linspace(0.0, 3.0, 301)).T
    q, w = Y[:, 3:7], Y[:, 7:10]
    b3d = quad.desired_force(u_r)[0] / np.linalg.norm(quad.desired_force(u_r)[0])
    R = rotation_matrix(q[-1])
    np.testing.assert_allclose(R[:, 2], b3d, atol=1e-6)                         # b3 -> b3d
    assert quad.attitude_error(q[-1:], u_r)[0] < 1e-5           # and the heading (the slower yaw loop) too
    b2d = np.cross(b3d, [np.cos(np.radians(30.0)), np.sin(np.radians(30.0)), 0.0])
    np.testing.assert_allclose(R[:, 0], np.cross(b2d / np.linalg.norm(b2d), b3d), atol=1e-5)   # b1 -> b1d
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    # the rotor thrusts never leave their limits, and the 60 deg starts ask for more than they give
    cmd = quad.inverse_dynamics(q[:, None], Y[:, None, 0:3], w[:, None], np.broadcast_to(u_r, (len(q), 1, 3)))
    thr = quad.rotor_thrusts(cmd)
    assert thr.max() <= quad.max_thrust[0] and thr.min() >= quad.min_thrust[0]
    raw = quad.rotor_thrusts(cmd, clip=False)
    if 60.0 in np.abs(tilt):
        assert np.any((raw > quad.max_thrust[0]) | (raw < quad.min_thrust[0]))
    # the collective thrust then balances the commanded force: f R e3 = f_des
    np.testing.assert_allclose(thr[-1].sum() * R[:, 2], quad.desired_force(u_r)[0], rtol=1e-6)


def test_closed_loop_from_a_tilted_start_keeps_its_limits_and_unit_quaternions():
    cl, r0 = _team(2)
    ini = fx.InitialState(positions=r0, velocities=np.zeros((2, 3)),
                          angles=quaternion_from_euler(np.array([np.radians(60.0), 0.0]), 0.0, 0.0),
                          angular_velocities=np.array([[1.0, -2.0, 0.5], [0.0, 0.0, 0.0]]))
    res = fx.simulate(fx.Problem(closed_loop=cl, initial=ini, t_end=1.0, solver=fx.SolverOptions(output_dt=0.01)))
    assert res.success, res.message
    quad = cl.plant
    assert res.attitude_error[0, 0] == pytest.approx(np.radians(60.0)) and res.attitude_error[-1].max() < 0.05
    thr = res.rotor_thrusts
    assert thr.max() <= quad.max_thrust[0] and thr.min() == quad.min_thrust[0]      # a rotor held at its floor
    np.testing.assert_allclose(res.thrust, thr.sum(axis=-1), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(res.attitude, axis=-1), 1.0, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 0.2), min_size=4, max_size=4), st.floats(0.01, 0.3), st.floats(1e-3, 0.05))
def test_mixer_inverse_round_trip(thrusts, arm, kappa):
    quad = Quadrotor.crazyflie2(n=1, arm=arm, torque_coefficient=kappa * CRAZYFLIE2["thrust_coefficient"],
                                max_thrust=1.0)
    f = np.array([thrusts])
    wrench = quad.mixer(f)
    np.testing.assert_allclose(wrench, f @ mixer_matrix(arm, kappa)[None].transpose(0, 2, 1)[0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(quad.rotor_thrusts(wrench, clip=False), f, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(quad.rotor_thrusts(wrench), f, rtol=1e-10, atol=1e-14)    # inside the limits
    assert wrench[0, 0] == pytest.approx(sum(thrusts))


def test_rotor_limits_clip_and_speeds():
    quad = Quadrotor.crazyflie2(n=1)
    big = np.array([[2.0, 0.01, -0.01, 0.001]])            # far beyond what four 0.15 N rotors give
    np.testing.assert_array_equal(quad.rotor_thrusts(big), 0.15)
    roll = np.array([[0.3, 0.02, 0.0, 0.0]])               # 0.02 N m of roll: rotors 1, 2 would push down
    t = quad.rotor_thrusts(roll)
    assert quad.rotor_thrusts(roll, clip=False).min() < 0 and t.min() == 0.0 and t.max() == 0.15
    w = quad.rotor_speeds(np.array([[0.15, 0.15, 0.15, 0.15]]))
    np.testing.assert_allclose(w * 60 / (2 * np.pi), np.sqrt(0.15 / 3.16e-10), rtol=1e-12)   # rpm of k_F = 3.16e-10 N/rpm^2


@settings(max_examples=40, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_rotation_matrix_is_scipys(q):
    q = np.array(q)
    np.testing.assert_allclose(rotation_matrix(q), Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.lists(finite, min_size=3, max_size=3))
def test_quaternion_kinematics_give_rdot_is_r_hat_omega(q, w):
    # d/dt R(q(t)) = R [Omega]_x for qdot = 1/2 q (x) (0, Omega); the norm term keeps R(q) unchanged
    quad = Quadrotor.crazyflie2(n=1)
    q = np.array([q]) / np.linalg.norm(q)
    w = 5.0 * np.array([w])
    qdot = quad.attitude_rate(q, w)
    h = 1e-6
    Rdot = (rotation_matrix(q + h * qdot) - rotation_matrix(q - h * qdot)) / (2 * h)
    hat = np.array([[0, -w[0, 2], w[0, 1]], [w[0, 2], 0, -w[0, 0]], [-w[0, 1], w[0, 0], 0]])
    np.testing.assert_allclose(Rdot[0], rotation_matrix(q)[0] @ hat, atol=1e-7)
    # off the unit sphere the norm term points back to it
    assert np.dot(quad.attitude_rate(2 * q, 0 * w)[0], q[0]) < 0


def test_attitude_errors_are_lees():
    quad = Quadrotor.crazyflie2(n=1, yaw=0.4)
    q = quaternion_from_euler(0.3, -0.5, 2.0)[None]
    force = np.array([[0.1, -0.05, 0.2]])
    out = quad.attitude.evaluate(q, np.array([[0.5, -1.0, 2.0]]), force, quad.inertia)
    b3 = force[0] / np.linalg.norm(force[0])
    b2 = np.cross(b3, [np.cos(0.4), np.sin(0.4), 0.0])
    b2 /= np.linalg.norm(b2)
    Rd = np.column_stack([np.cross(b2, b3), b2, b3])
    R = rotation_matrix(q)[0]
    E = Rd.T @ R - R.T @ Rd
    np.testing.assert_allclose(out["rotation_error"][0], 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]]), atol=1e-14)
    assert out["thrust"][0] == pytest.approx(force[0] @ R[:, 2])
    w = np.array([0.5, -1.0, 2.0])
    J = quad.inertia[0]
    M = -quad.attitude.kR[0] * out["rotation_error"][0] - quad.attitude.kOmega[0] * w + np.cross(w, J * w)
    np.testing.assert_allclose(out["moments"][0], M, rtol=1e-12)


def test_jax_engine_is_the_numpy_engine():
    pytest.importorskip("jax")
    cl, r0 = _team(2)
    ini = fx.InitialState(positions=r0 * 1.2, velocities=np.zeros((2, 3)),
                          angles=quaternion_from_euler(np.array([0.5, 0.0]), np.array([0.0, -0.3]), 0.0))
    problem = fx.Problem(closed_loop=cl, initial=ini, t_end=0.3, solver=fx.SolverOptions(rtol=1e-10, atol=1e-12))
    a, b = fx.simulate(problem), fx.simulate(problem, engine="jax")
    assert a.success and b.success
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9)
    np.testing.assert_allclose(b.attitude, a.attitude, atol=1e-9)
    np.testing.assert_allclose(b.rotor_thrusts, a.rotor_thrusts, atol=1e-9)


def test_bad_parameters_are_named():
    with pytest.raises(fx.FormatrixValueError, match="cannot hover"):
        Quadrotor.crazyflie2(n=1, max_thrust=0.05)
    with pytest.raises(fx.FormatrixValueError, match="`inertia` must be a number, 3 numbers"):
        Quadrotor.crazyflie2(n=2, inertia=[1e-5, 1e-5])
    with pytest.raises(fx.FormatrixValueError, match="unknown quadrotor parameter 'masss'.*mass"):
        Quadrotor.crazyflie2(n=1, masss=0.03)
    with pytest.raises(fx.FormatrixValueError, match="`min_thrust` must be below `max_thrust`"):
        Quadrotor.crazyflie2(n=1, min_thrust=0.2)
    cl, r0 = _team(2)
    with pytest.raises(fx.FormatrixValueError, match="quaternions must have norm 1"):
        fx.Problem(closed_loop=cl, initial=fx.InitialState(positions=r0, velocities=np.zeros((2, 3)),
                                                           angles=np.ones((2, 4))), t_end=1.0).y0()


def test_controller_alone_gives_thrust_and_torques():
    cl, r0 = _team(3)
    ctl = fx.controller(cl, engine="numpy")
    assert ctl.commands_kind == "thrust_torques" and ctl.commands_shape == (3, 4)
    q = quaternion_from_euler(np.array([0.2, 0.0, -0.1]), 0.1, 0.3)
    w = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, -0.3]])
    v = np.full((3, 3), 0.05)
    out = ctl.step(0.0, {"positions": 1.1 * r0, "velocities": v, "angles": q, "angular_velocities": w})
    np.testing.assert_array_equal(out, cl.commands(0.0, cl.initial_state(1.1 * r0, v, q, w)))
    with pytest.raises(fx.FormatrixValueError, match="shape \\(3, 4\\)"):
        ctl.step(0.1, positions=r0, velocities=v, angles=np.zeros(3), angular_velocities=w)
    with pytest.raises(fx.FormatrixValueError, match="wheel torques exist for omni-wheel robots only; this team is quadrotors"):
        fx.make_torque_law(cl)


def _within_limits(res):
    ds = res.dataset
    thr = res.rotor_thrusts
    return bool(np.all(thr <= ds["max_thrust"].values[None, :, None]) and
                np.all(thr >= ds["min_thrust"].values[None, :, None]))


@pytest.mark.slow
def test_uav_octahedron_leader_converges_within_the_rotor_limits():
    """Six Crazyflies from the built-in loose cluster on the ground, the leader's reference held at the
    helix's start 3 m up: they take off (the leader first) and converge."""
    from formatrix.analysis import summary

    sc = fx.load_scenario("uav-octahedron-leader", overrides={
        "simulation": {"t_end": 20.0, "rtol": 1e-6, "atol": 1e-8, "output_dt": 0.05},
        "controller": {"leader": {"reference": {"turns": 0.0, "climb": 0.0}}}})
    res = fx.simulate(sc)
    assert res.success, res.message
    assert np.all(res.positions[0, :, 2] == 0.0) and np.all(res.velocities[0] == 0.0)       # standing, at rest
    s = summary(res)
    assert s["takeoff_time"] < 2.0 and s["max_ground_penetration"] < 1e-3                 # 1.4 s, 0.5 mm
    assert res.positions[-1, :, 2].min() > 0.5                                            # all of them flying
    assert np.abs(res.distance_errors[-1]).max() < 1e-2 and np.abs(res.leader_error[-1]).max() < 2e-2
    assert res.min_pair_distance > 0.5 and _within_limits(res)
    assert np.radians(30.0) < res.attitude_error[0].max() and res.attitude_error[-1].max() < 1e-3
    np.testing.assert_allclose(res.thrust[-1].sum(), 6 * CRAZYFLIE2["mass"] * GRAVITY, rtol=1e-3)   # hovering


@pytest.mark.slow
def test_uav_cube_position_tracks_the_moving_vrs_within_the_rotor_limits():
    sc = fx.load_scenario("uav-cube-position", overrides={"simulation": {"t_end": 10.0, "rtol": 1e-6, "atol": 1e-8,
                                                                            "output_dt": 0.05}})
    res = fx.simulate(sc)
    assert res.success, res.message
    assert res.position_error_norm[0] > 3.0 and res.position_error_norm[-1] < 2e-3      # while the VRS moves
    assert res.min_pair_distance > 1.0 and _within_limits(res)
    assert res.attitude_error[-1].max() < 1e-3
    assert np.any(res.rotor_thrusts[0] == 0.0) or np.any(res.rotor_thrusts[0] == 0.15)       # the start saturates


def test_summary_reports_the_rotor_limits():
    from formatrix.analysis import summary

    cl, r0 = _team(2)
    ini = fx.InitialState(positions=r0, velocities=np.zeros((2, 3)),
                          angles=quaternion_from_euler(np.array([np.radians(60.0), 0.0]), 0.0, 0.0))
    res = fx.simulate(fx.Problem(closed_loop=cl, initial=ini, t_end=0.5, solver=fx.SolverOptions(output_dt=0.01)))
    s = summary(res)
    assert s["rotor_thrusts_within_limits"] and s["min_rotor_thrust"] == 0.0 and s["max_rotor_thrust"] <= 0.15
    assert 0.0 < s["time_at_rotor_limits"] < 0.5 and s["final_max_attitude_error"] < 0.05
    from formatrix.report import SUMMARY_LABELS, space_claims

    assert set(s) <= set(SUMMARY_LABELS)                   # every key labelled for the report

    row = [c for c in space_claims("two", res) if "rotor thrusts" in c.claim]
    assert len(row) == 1 and row[0].holds and "limits 0 to 0.15 N" in row[0].measured


def test_c_export_of_the_quadrotor_law_is_the_numpy_law():
    pytest.importorskip("jax")
    cl, r0 = _team(2)
    ctl = fx.controller(cl, engine="c")
    q = quaternion_from_euler(np.array([0.3, -0.2]), np.array([0.1, 0.4]), np.array([0.0, 1.0]))
    w, v = np.array([[0.5, -1.0, 0.2], [0.0, 0.3, -0.4]]), np.full((2, 3), 0.1)
    out = ctl.step(0.0, positions=1.1 * r0, velocities=v, angles=q, angular_velocities=w)
    np.testing.assert_allclose(out, cl.commands(0.0, cl.initial_state(1.1 * r0, v, q, w)), rtol=1e-12, atol=1e-15)
