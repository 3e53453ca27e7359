"""The ground under robots in space (formatrix.Ground, docs/quadrotor.md "The ground"): a landed
robot rests exactly, an impact is caught within the stated penetration and without energy gain,
hover thrust plus a margin lifts a robot off, the attitude loop holds landed robots level, the
scenario keys are checked, and the numpy and JAX engines run the one definition alike."""

import numpy as np
import pytest
import scipy.integrate as si

import formatrix as fx
from hypothesis import given, settings
from hypothesis import strategies as st
from formatrix.quadrotor import GRAVITY, Quadrotor, quaternion_from_euler

RATE = 100.0


def _pair(ground=None, spacing=0.3, mu=0.02):
    """Two Crazyflies on a ground at z = 0, closer than their rest length 0.5 m (a compressed ECB)."""
    quad = Quadrotor.crazyflie2(n=2, ground=fx.Ground() if ground is None else ground)
    g = fx.complete_graph(2)
    form = fx.FormationLaw(graph=g, coupling=fx.BarrierSpring(z_star=np.array([0.5]), mu=mu, m=1), damping=0.03)
    r0 = np.array([[0.0, 0.0, 0.0], [spacing, 0.0, 0.0]])
    return fx.ClosedLoop(plant=quad, formation=form), r0


def _solve(fun, y0, t_end, **kw):
    return si.solve_ivp(fun, (0.0, t_end), y0, method="DOP853", rtol=1e-9, atol=1e-12, dense_output=True, **kw)


def test_landed_quadrotor_below_its_weight_rests_exactly_and_the_ground_carries_the_rest():
    cl, r0 = _pair()
    quad, lay = cl.plant, cl.layout
    q, w = quad.hover_attitude()
    v = np.zeros((2, 3))
    weight = quad.mass * GRAVITY
    for T in (0.0, 0.3 * weight[0], 0.999 * weight[0]):
        commands = np.array([[T, 0.0, 0.0, 0.0], [T, 1e-4, -2e-4, 1e-5]])     # moments too: the legs take them
        acc, alpha = quad.dynamics(q, v, w, commands, positions=r0)
        assert np.all(acc == 0.0) and np.all(alpha == 0.0)
        free, _ = Quadrotor.crazyflie2(n=2).dynamics(q, v, w, commands)
        applied = quad.mixer(quad.rotor_thrusts(commands))[:, 0]                   # the clipped rotors' thrust
        assert applied[0] == T and applied[1] < weight[1]
        np.testing.assert_allclose(quad.ground.normal_force(r0, v, free, quad.mass), weight - applied, rtol=1e-12)
        # a second of it: the state does not move at all
        y0 = lay.pack(r0, v, q, w)
        sol = _solve(lambda t, y: cl.plant_rhs(t, y, commands), y0, 1.0)
        np.testing.assert_array_equal(sol.y[:, -1], y0)
    with pytest.raises(fx.FormatrixValueError, match="need the `positions`"):
        quad.dynamics(q, v, w, np.zeros((2, 4)))


def test_landed_robots_under_horizontal_formation_forces_neither_slide_nor_tilt():
    # the compressed ECB pushes the two apart (a desired tilt of tens of degrees); on the ground
    # the attitude loop asks for no moment (nothing winds up) and the closed loop rests exactly
    cl, r0 = _pair(spacing=0.2, mu=0.05)
    quad, lay = cl.plant, cl.layout
    q, w = quad.hover_attitude()
    y0 = lay.pack(r0, np.zeros((2, 3)), q, w)
    s = cl._step(0.0, y0)
    assert np.abs(s["u_r"][:, 0]).min() > 0.5 * quad.mass[0] * GRAVITY       # a strong horizontal push
    assert quad.attitude_error(q, s["u_r"]).min() > np.radians(20.0)
    np.testing.assert_array_equal(s["commands"][:, 1:], 0.0)                     # no moment demand
    np.testing.assert_array_equal(s["commands"][:, 0], quad.mass * GRAVITY)      # thrust f_des . e3 = m g
    sol = _solve(cl.rhs, y0, 2.0)
    np.testing.assert_array_equal(sol.y[:, -1], y0)


def test_free_fall_onto_the_ground_comes_to_rest_without_energy_gain():
    # rotors off, tilted and spinning, from 0.3 m: the contact catches it within v0 / (e omega)
    cl, _ = _pair()
    quad, lay = cl.plant, cl.layout
    h0 = 0.3
    r0 = np.array([[0.0, 0.0, h0], [0.5, 0.0, h0]])
    v0 = np.array([[0.4, -0.2, 0.0], [0.0, 0.0, -1.0]])
    q0 = quaternion_from_euler(np.array([0.3, 0.0]), np.array([-0.2, 0.1]), np.array([0.0, 1.0]))
    w0 = np.array([[2.0, -1.0, 3.0], [0.0, 0.5, -0.5]])
    off = np.zeros((2, 4))
    sol = _solve(lambda t, y: cl.plant_rhs(t, y, off), lay.pack(r0, v0, q0, w0), 0.8)
    ts = np.linspace(0.0, 0.8, 4001)
    r, v, q, w, _ = lay.unpack(sol.sol(ts).T)
    impact = np.sqrt(v0[:, 2] ** 2 + 2.0 * GRAVITY * h0)                     # [m/s]
    depth = -r[..., 2].min(axis=0)
    assert np.all(depth > 0.0) and np.all(depth <= impact / (np.e * RATE) * (1 + 1e-3))   # 6.1 mm, 6.9 mm
    # at rest: no speed, no rates, the horizontal slide stopped at a few cm
    assert np.abs(v[-1]).max() < 1e-9 and np.abs(w[-1]).max() < 1e-9
    assert np.abs(r[-1, :, :2] - r0[:, :2]).max() < 0.15
    # energy: kinetic + rotational + m g z + the contact's storage m (1/2 omega^2 delta^2 + g delta)
    m, J = quad.mass, quad.inertia
    delta = np.maximum(-r[..., 2], 0.0)
    E = (0.5 * m * np.sum(v**2, axis=-1) + 0.5 * np.sum(J * w**2, axis=-1) + m * GRAVITY * r[..., 2]
         + m * (0.5 * RATE**2 * delta**2 + GRAVITY * delta))
    assert np.all(np.diff(E, axis=0) <= 1e-12)
    assert np.all(E[-1] < 1e-9)                                                 # all of it dissipated


def test_hover_thrust_plus_a_margin_lifts_off_straight_up():
    cl, r0 = _pair()
    quad, lay = cl.plant, cl.layout
    q, w = quad.hover_attitude()
    lift = 1.1 * quad.mass * GRAVITY
    commands = np.column_stack([lift, np.zeros((2, 3))])
    sol = _solve(lambda t, y: cl.plant_rhs(t, y, commands), lay.pack(r0, np.zeros((2, 3)), q, w), 1.0)
    ts = np.linspace(0.0, 1.0, 11)
    r, v, _, _, _ = lay.unpack(sol.sol(ts).T)
    np.testing.assert_allclose(r[..., 2], 0.5 * 0.1 * GRAVITY * ts[:, None] ** 2 * np.ones(2), rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(r[..., :2], np.broadcast_to(r0[:, :2], r[..., :2].shape))
    # in the closed loop: a landed robot pulled up by its command climbs level through the clearance
    quad2 = Quadrotor.crazyflie2(n=2, ground=fx.Ground(clearance=0.05))
    cl2 = fx.ClosedLoop(plant=quad2, formation=cl.formation)
    y0 = cl2.layout.pack(r0, np.zeros((2, 3)), q, w)
    up = np.array([[0.2, 0.0, 0.05], [-0.2, 0.0, 0.05]])                        # [N], up and apart
    res = _solve(lambda t, y: cl2.rhs(t, y, up), y0, 0.3)
    r, _, q2, _, _ = cl2.layout.unpack(res.y.T)
    assert r[-1, :, 2].min() > 0.0
    low = r[..., 2] < 0.05
    np.testing.assert_allclose(q2[low][:, 1:], 0.0, atol=1e-12)                  # level while below the clearance


def test_point_mass_on_the_ground():
    pm = fx.PointMass(masses=2.0, n=3, d=3, ground=fx.Ground(height=0.5))
    r = np.array([[0.0, 0.0, 0.5], [1.0, 0.0, 0.5], [0.0, 1.0, 0.5]])
    v = np.zeros((3, 3))
    u = np.array([[3.0, -1.0, -5.0], [2.0, 0.0, 0.0], [0.0, 1.0, 4.0]])           # [N]
    acc, _ = pm.dynamics(None, v, None, u, positions=r)
    np.testing.assert_array_equal(acc[:2], 0.0)                                   # held, horizontal pushes too
    np.testing.assert_array_equal(acc[2], [0.0, -0.0, 2.0])                       # lifts off: the horizontal part still held
    np.testing.assert_allclose(pm.ground.normal_force(r, v, u / 2.0, pm.masses), [5.0, 0.0, 0.0])
    acc, _ = pm.dynamics(None, v, None, u, positions=r + np.array([0.0, 0.0, 1e-9]))
    np.testing.assert_allclose(acc, u / 2.0)                                      # above it: free
    with pytest.raises(fx.FormatrixValueError, match="a `ground` needs robots in space"):
        fx.PointMass(masses=1.0, n=2, d=2, ground=fx.Ground())
    with pytest.raises(fx.FormatrixValueError, match="`rate` must be > 0"):
        fx.Ground(rate=0.0)


def test_numpy_and_jax_engines_agree_on_the_ground():
    # one robot lands at 1 m/s beside one standing; their ECB then pulls the standing one up
    pytest.importorskip("jax")
    cl, r0 = _pair(spacing=0.4)
    q, _ = cl.plant.hover_attitude()
    ini = fx.InitialState(positions=r0 + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.03]]),
                          velocities=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), angles=q)
    problem = fx.Problem(closed_loop=cl, initial=ini, t_end=0.2, solver=fx.SolverOptions(rtol=1e-8, atol=1e-11,
                                                                                           output_dt=0.01))
    a, b = fx.simulate(problem), fx.simulate(problem, engine="jax")
    assert a.success and b.success
    assert a.positions[:, 1, 2].min() < -1e-3                                   # the impact
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-7)
    np.testing.assert_allclose(b.attitude, a.attitude, atol=1e-7)


def test_controller_alone_and_its_c_export_hold_landed_robots_level():
    pytest.importorskip("jax")
    cl, r0 = _pair(spacing=0.35)
    r = r0 + np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.4]])                       # one standing, one flying
    q = quaternion_from_euler(np.array([0.0, 0.2]), np.array([0.0, -0.1]), np.array([0.0, 0.3]))
    w, v = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1]]), np.array([[0.0, 0.0, 0.0], [0.1, 0.0, -0.2]])
    want = cl.commands(0.0, cl.initial_state(r, v, q, w))
    np.testing.assert_array_equal(want[0, 1:], 0.0)                              # standing: no tilt demand
    assert np.abs(want[1, 1:3]).min() > 1e-6                                      # flying: the loop turns it
    for engine in ("numpy", "c"):
        out = fx.controller(cl, engine=engine).step(0.0, positions=r, velocities=v, angles=q, angular_velocities=w)
        np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-15)


def test_point_masses_in_space_on_a_ground_from_a_scenario():
    # space-octahedron-leader with a ground under its lowest robot: it stands until its ECBs lift it
    sc = fx.load_scenario("space-octahedron-leader", overrides={"agents": {"ground_height": 0.55, "ground_rate": 300.0},
                                                                "simulation": {"t_end": 0.5, "output_dt": 0.05}})
    ground = sc.problem.closed_loop.plant.ground
    assert (ground.height, ground.rate, ground.clearance) == (0.55, 300.0, 0.02)
    uav = fx.load_scenario("uav-octahedron-leader", overrides={"agents": {"ground_clearance": 0.05}})
    assert uav.problem.closed_loop.plant.ground.clearance == 0.05
    assert fx.load_scenario("space-octahedron-leader").problem.closed_loop.plant.ground is None
    res = fx.simulate(sc)
    assert res.success and res.positions[:, 5, 2].min() == 0.55          # held on it (without: down to 0.23 m)
    assert res.positions[:, :5, 2].min() > 0.7 and "ground_height" in res.dataset.attrs


@settings(max_examples=200, deadline=None)
@given(z=st.floats(-0.05, 0.05), v=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       a=st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3), rate=st.floats(1.0, 1e3))
def test_contact_pushes_never_pulls_and_stores_no_energy_it_did_not_get(z, v, a, rate):
    g = fx.Ground(rate=rate)
    r, v, a = np.array([[0.0, 0.0, z]]), np.array([v]), np.array([a])
    out = g.translational(r, v, a)
    N = g.normal_force(r, v, a, np.ones(1))
    assert N[0] >= 0.0
    if z > 0.0:
        np.testing.assert_array_equal(out, a)                                   # off the ground: untouched
        return
    np.testing.assert_allclose(out[0, :2], -2.0 * rate * v[0, :2])              # friction
    if a[0, 2] <= 0.0:
        # under a vertical force m a <= 0 alone, dE/dt of E = 1/2 |v|^2 - a z + 1/2 omega^2 delta^2 - a delta
        # (unit mass) is never positive
        az, delta, zdot = a[0, 2], -z, v[0, 2]
        acc = g.translational(r, v, np.array([[0.0, 0.0, az]]))[0]
        dE = v[0] @ acc - az * zdot + (rate**2 * delta - az) * (-zdot)
        assert dE <= 1e-9 * (1.0 + rate**2 * abs(delta * zdot) + abs(az * zdot) + rate * v[0] @ v[0])


def test_stiffness_estimate_on_the_ground_reads_the_contact_not_its_switch():
    # standing robots pressed down (leader control pushes two of them): a step up leaves the ground
    # and would read the push's end as a rate of ~2e4 1/s; the one-sided Jacobian takes the other side
    from formatrix.simulation import stiffness

    sc = fx.load_scenario("uav-octahedron-leader")
    ratio, rho = stiffness.stiffness_ratio(sc.problem.closed_loop, 0.0, sc.problem.y0())
    assert rho == pytest.approx(2.0 * RATE, rel=1e-3) and ratio < 2.0                  # the contact's 2 omega
    assert stiffness.choose_method(sc.problem)[0] == "DOP853"
