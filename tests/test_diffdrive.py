"""Differential-drive robots (issue 13): the no-side-slip constraint, the feedback linearisation
of the hand points, the wheel limits, the paper scenarios and the kinematic circle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

import formatrix as fx
from formatrix.diffdrive import ROBOT_PRESETS, DiffDriveRobot, KinematicDiffDrive

FAST = {"rtol": 1e-6, "atol": 1e-8, "output_dt": 0.5}


def _load(name, **simulation):
    return fx.load_scenario(name, overrides={"simulation": {**FAST, **simulation}})


def _random_states(cl, count, rng):
    """States near the initial one of each closed loop, with speeds and yaw rates."""
    y0 = cl.initial_state(np.zeros((cl.graph.n, 2)) + rng.normal(0, 2, (cl.graph.n, 2)),
                          rng.normal(0, 0.5, (cl.graph.n, 2)), rng.uniform(-np.pi, np.pi, cl.graph.n))
    return y0[None] + 0.1 * rng.standard_normal((count, y0.size))


def test_the_vector_field_has_no_side_velocity():
    """xdot sin theta - ydot cos theta = 0 for the axle centres, at any state (rounding level),
    and along a simulated trajectory."""
    res = fx.simulate(_load("turtlebot-square", t_end=2.0))
    v, th = res.velocities, res.angles
    assert np.abs(v[..., 0] * np.sin(th) - v[..., 1] * np.cos(th)).max() < 1e-15
    cl = _load("paper-position-diffdrive").problem.closed_loop
    Y = _random_states(cl, 6, np.random.default_rng(1))
    ydot = cl.rhs(np.zeros(6), Y)
    r, rdot = cl.layout.unpack(Y), cl.layout.unpack(ydot)
    side = rdot[0][..., 0] * np.sin(r[2]) - rdot[0][..., 1] * np.cos(r[2])
    assert np.abs(side).max() < 1e-15 * max(1.0, np.abs(rdot[0]).max())


def test_hand_points_obey_the_point_mass_dynamics():
    """Without wheel limits the hand points of the linearised robots follow the point-mass closed
    loop of the same law (masses M_v, started at the hand points) to 1e-8."""
    sc = fx.load_scenario("paper-leader-diffdrive", overrides={
        "agents": {"saturation": False}, "simulation": {"t_end": 0.5, "rtol": 1e-10, "atol": 1e-12, "output_dt": 0.05}})
    robots = fx.simulate(sc.problem)
    masses = fx.simulate(sc.problem.as_point_masses())
    assert robots.status == masses.status == "success"
    np.testing.assert_allclose(robots.hand_positions, masses.positions, rtol=0, atol=1e-8)
    np.testing.assert_allclose(robots.hand_velocities, masses.velocities, rtol=0, atol=1e-8)
    assert np.abs(robots.dataset["power_balance_residual"].values).max() < 1e-9


@settings(max_examples=30, deadline=None)
@given(st.floats(-3, 3), st.floats(-1, 1), st.floats(-2, 2), st.floats(-5, 5), st.floats(-5, 5), st.floats(0.02, 0.5))
def test_the_linearising_law_inverts_the_hand_kinematics(theta, v, w, fx_, fy, l):
    """pddot of the plant under inverse_dynamics(u) is u / M_v, for both models (no limits)."""
    u = np.array([[fx_, fy]])
    th, vv, ww = np.array([theta]), np.array([v]), np.array([w])
    for robot in (DiffDriveRobot(mass=1.2, yaw_inertia=0.01, wheel_radius=0.03, track_width=0.2,
                                 wheel_inertia=1e-5, hand_offset=l, n=1),
                  KinematicDiffDrive(mass=0.8, wheel_radius=0.03, track_width=0.2, hand_offset=l, n=1)):
        acc, alpha = robot.dynamics(th, vv, ww, robot.inverse_dynamics(th, vv, ww, u))
        pdd = robot.point_accelerations(th, vv, ww, acc, alpha)
        np.testing.assert_allclose(pdd, u / robot.translational_mass[:, None], rtol=1e-10, atol=1e-10)
        # and an external force on a kinematic robot's hand point acts as on its point mass
        if isinstance(robot, KinematicDiffDrive):
            acc, alpha = robot.dynamics(th, vv, ww, robot.inverse_dynamics(th, vv, ww, 0.0 * u), u)
            np.testing.assert_allclose(robot.point_accelerations(th, vv, ww, acc, alpha), u / 0.8, rtol=1e-10, atol=1e-10)


def test_wheel_limits_are_never_exceeded():
    """The TurtleBot3s reach their wheel-speed limit (0.22 m/s) and stay within it to the solver's
    tolerance (the scenario's rtol = 1e-8: the governor brakes the wheels to zero acceleration at the
    limit, an integration error past it is pulled back); the torques are clipped at 1.4 N m."""
    res = fx.simulate(_load("turtlebot-square", t_end=2.0, output_dt=0.02, rtol=1e-8, atol=1e-10))
    spec = ROBOT_PRESETS["turtlebot3-burger"]
    peak = np.abs(res.wheel_speeds).max()
    assert peak > 0.99 * spec["max_wheel_speed"]                        # the limit acts
    assert peak <= spec["max_wheel_speed"] * (1 + 1e-7)
    assert np.abs(res.dataset["wheel_torques"].values).max() <= spec["max_wheel_torque"]
    # the commands themselves, at states past the limits: clipped
    cl = _load("paper-position-diffdrive").problem.closed_loop
    Y = _random_states(cl, 5, np.random.default_rng(2))
    Y[:, 12:18] *= 100.0                                                  # speeds far past the limit
    tau = cl.commands(np.zeros(5), Y)
    assert np.abs(tau).max() <= cl.plant.max_wheel_torque.max()


def test_paper_scenarios_converge_with_differential_drives():
    """Position control: |zt| and |rt| below 1e-3 m by t = 10 s (the omni robots: 1.1e-4 m).
    Leader control tracks the moving a*(t): |zt| < 0.01 m and |at| < 0.03 at t = 15 s (the omni
    robots: 6.5e-3, 2.0e-2), with the default wheel limits on. The full 80 s runs: docs/diffdrive.md."""
    pos = fx.simulate(_load("paper-position-diffdrive", t_end=10.0))
    assert pos.status == "success"
    assert np.abs(pos.distance_errors[-1]).max() < 1e-3 and np.abs(pos.position_error[-1]).max() < 1e-3
    lead = fx.simulate(_load("paper-leader-diffdrive", t_end=15.0))
    assert lead.status == "success"
    assert np.abs(lead.distance_errors[-1]).max() < 1e-2 and np.abs(lead.leader_error[-1]).max() < 3e-2


@pytest.mark.parametrize("wheels", [(2.0, 5.0), (-1.0, 3.0), (4.0, -1.5)])
def test_kinematic_robot_drives_the_exact_circle(wheels):
    """Constant wheel speeds (zero wheel accelerations): the axle centre runs on the circle of
    radius v / omega about r0 + (v / omega) e_perp(theta0), period 2 pi / omega."""
    R, b = 0.033, 0.16
    robot = KinematicDiffDrive(mass=1.0, wheel_radius=R, track_width=b, hand_offset=0.05, n=2)
    g = fx.Graph(n=2, edges=[(0, 1)])
    cl = fx.ClosedLoop(plant=robot, formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=1.0, m=1),
                                                               damping=0.0))
    wl, wr = wheels
    v, w = R * (wl + wr) / 2, R * (wr - wl) / b
    r0, th0 = np.array([[0.3, -0.2], [5.0, 5.0]]), np.array([0.4, 0.0])
    y0 = cl.layout.pack(r0, np.array([v, 0.0]), th0, np.array([w, 0.0]))
    np.testing.assert_allclose(robot.wheel_speeds(np.array([v, v]), np.array([w, w]))[0], [wl, wr])
    period = 2 * np.pi / abs(w)
    t = np.linspace(0.0, period, 9)
    sol = solve_ivp(lambda t, y: cl.plant_rhs(t, y, np.zeros((2, 2))), (0.0, period), y0, method="DOP853",
                    t_eval=t, rtol=1e-12, atol=1e-12)
    r, s, th, om, _ = cl.layout.unpack(sol.y.T)
    rho = v / w
    centre = r0[0] + rho * np.array([-np.sin(th0[0]), np.cos(th0[0])])
    np.testing.assert_allclose(th[:, 0], th0[0] + w * t, atol=1e-9)
    np.testing.assert_allclose(r[:, 0], centre + rho * np.stack([np.sin(th[:, 0]), -np.cos(th[:, 0])], axis=-1), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(r[:, 0] - centre, axis=-1), abs(rho), atol=1e-9)
    np.testing.assert_allclose(r[-1, 0], r0[0], atol=1e-9)              # back after one period
    np.testing.assert_allclose(s[:, 0], v) and np.testing.assert_allclose(om[:, 0], w)


def test_robot_presets_and_orientation_refused():
    """The presets build (TurtleBot3: 0.22 m/s at the wheel limit) and a differential drive takes no
    orientation control."""
    tb = DiffDriveRobot(**ROBOT_PRESETS["turtlebot3-burger"], hand_offset=0.05, n=1)
    assert tb.max_wheel_speed[0] * tb.wheel_radius[0] == pytest.approx(0.22)
    gb = DiffDriveRobot(**ROBOT_PRESETS["gritsbot"], hand_offset=0.03, n=1)
    assert gb.max_wheel_speed[0] * gb.wheel_radius[0] == pytest.approx(0.2)
    cl = fx.load_scenario("turtlebot-square").problem.closed_loop
    ori = fx.OrientationControl(inertia=np.ones(4), KP=1.0, KD=1.0)
    with pytest.raises(fx.exceptions.FormatrixValueError, match="internal dynamics"):
        dataclasses.replace(cl, orientation=ori)


def test_jax_engine_runs_the_same_rhs():
    """The JAX-traced vector field is the numpy one (1e-12, at states past the wheel limits too) and
    a short run of three TurtleBot3s agrees with the numpy engine's to ~1e-9 (their steps differ a
    little: the wheel limits' clips meet rounding differently)."""
    pytest.importorskip("jax")
    import jax
    import jax.numpy as jnp

    from formatrix.engines import jax_engine
    from formatrix.scenarios import scenario_from_dict

    cl = fx.load_scenario("paper-position-diffdrive").problem.closed_loop
    Y = _random_states(cl, 4, np.random.default_rng(3))
    Y[:2, 12:18] *= 50.0
    T = np.array([0.0, 1.0, 7.0, 60.0])
    out = np.asarray(jax.jit(jax_engine.vector_field)(cl, jnp.asarray(T), jnp.asarray(Y)))
    np.testing.assert_allclose(out, cl.rhs(T, Y), rtol=1e-12, atol=1e-12)
    sc = scenario_from_dict({
        "name": "three-turtlebots", "agents": {"count": 3, "model": "diffdrive", "robot": "turtlebot3-burger",
                                               "hand_offset": 0.05},
        "initial": {"positions": [[0, 0], [0.5, 0], [0.2, 0.6]], "angles_deg": [0, 120, -90]},
        "graph": {"edges": [[1, 2], [2, 3], [1, 3]]}, "ecb": {"mu": 1.0, "damping": 2.0, "z_star": 0.4},
        "simulation": {"t_end": 1.0, "rtol": 1e-10, "atol": 1e-12, "output_dt": 0.25}})
    a, b = fx.simulate(sc.problem), fx.simulate(sc.problem, engine="jax")
    assert a.status == b.status == "success"
    assert np.abs(a.wheel_speeds).max() > 0.99 * ROBOT_PRESETS["turtlebot3-burger"]["max_wheel_speed"]
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9)
    np.testing.assert_allclose(b.angles, a.angles, atol=1e-8)


def test_controller_alone_gives_wheel_commands():
    """fx.controller: a dynamic team's wheel torques (n, 2) are ClosedLoop.commands; a kinematic
    team's wheel speeds come from the commanded speeds it integrates (explicit Euler between steps)."""
    sc = fx.load_scenario("turtlebot-square")
    cl, y0 = sc.problem.closed_loop, sc.problem.y0()
    r, s, th, w, _ = cl.layout.unpack(y0)
    ctl = fx.controller(sc, engine="numpy")
    assert (ctl.commands_kind, ctl.commands_shape) == ("wheel_torques", (4, 2))
    tau = ctl.step(0.0, {"positions": r, "angles": th, "speeds": s, "angular_velocities": w})
    np.testing.assert_array_equal(tau, cl.commands(0.0, y0))
    with pytest.raises(fx.FormatrixValueError, match="speeds"):
        ctl.step(0.1, positions=r, angles=th, velocities=np.zeros((4, 2)), angular_velocities=w)
    kin = fx.load_scenario("turtlebot-square", overrides={"agents": {"model": "diffdrive_kinematic"}})
    kl, k0 = kin.problem.closed_loop, kin.problem.y0()
    kc = fx.controller(kin, engine="numpy")
    assert (kc.commands_kind, kc.commands_shape) == ("wheel_speeds", (4, 2))
    np.testing.assert_array_equal(kc.step(0.0, positions=r, angles=th), np.zeros((4, 2)))
    dt = 0.02
    y1 = k0 + dt * kl.rhs(0.0, k0)
    _, s1, _, w1, _ = kl.layout.unpack(y1)
    np.testing.assert_allclose(kc.step(dt, positions=r, angles=th), kl.plant.wheel_speeds(s1, w1), rtol=1e-12, atol=1e-15)


def test_figures_draw_the_differential_drives(tmp_path):
    """write_figures adds the wheel-speed figure; the plane draws hand points and two wheels per robot."""
    import formatrix.plots as fp

    res = fx.simulate(_load("turtlebot-square", t_end=2.0))
    paths = fp.write_figures(res, tmp_path, dpi=40)
    assert any(p.endswith("wheel_speeds.png") for p in paths) and any("plane_t=2s" in p for p in paths)
    fig = fp.plot_plane(res, 2.0)
    ax = fig.axes[0]
    wheels = [c for c in ax.collections if c.get_linewidth()[0] == 2.2][0]
    assert len(wheels.get_segments()) == 2 * 4
    np.testing.assert_allclose(np.linalg.norm(np.diff(wheels.get_segments()[0], axis=0)), 2 * 0.033)
    with pytest.raises(fx.FormatrixValueError, match="no differential-drive"):
        fp.plot_wheel_speeds(fx.simulate(fx.load_scenario("paper-leader", overrides={"simulation": {"t_end": 0.2}})))


def test_reproduce_section_compares_differential_drives_with_omni_bases(tmp_path):
    """``formatrix reproduce``'s differential-drive section: both diff-drive paper scenarios run and
    compared with the omni runs saved beside them (short horizons here)."""
    import json

    from formatrix.cli import _Reporter, drive_section

    short = {"simulation": {"t_end": 1.0}}
    for name in ("paper-leader", "paper-position"):
        (tmp_path / name).mkdir()
        fx.simulate(fx.load_scenario(name, overrides=short).problem).save(tmp_path / name / "result.nc")
    entry = drive_section(str(tmp_path), str(tmp_path / "diffdrive"), _Reporter(True), short)
    assert entry.title == "Differential drives against omni-wheel bases"
    assert [c.scenario for c in entry.claims] == ["paper-leader-diffdrive", "paper-position-diffdrive"]
    assert all(not c.holds for c in entry.claims)              # 1 s is too short to converge
    table = json.loads((tmp_path / "diffdrive" / "comparison.json").read_text())["runs"]
    assert set(table) == {"paper-leader", "paper-leader-diffdrive", "paper-position", "paper-position-diffdrive"}
    for row in table.values():
        assert row["time_to_converge_s"] is None and row["peak_wheel_speed_rad_s"] > 0
    for omni in ("paper-leader", "paper-position"):
        # the hand points need faster wheels than the omni bases (b / 2l > 1), within the limit
        dd = table[f"{omni}-diffdrive"]
        assert dd["status"] == "success"
        assert table[omni]["peak_wheel_speed_rad_s"] < dd["peak_wheel_speed_rad_s"] <= 100.0 * (1 + 1e-7)
    assert (tmp_path / "diffdrive" / "comparison.png").stat().st_size > 0
