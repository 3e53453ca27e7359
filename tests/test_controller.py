"""The controller alone: fx.controller(scenario).step(t, measurement) equals the simulator's law."""

import dataclasses

import numpy as np
import pytest

import formatrix as fx


def _measurement(res, k):
    m = {"positions": res.positions[k], "velocities": res.velocities[k]}
    if "angles" in res.dataset:
        m.update(angles=res.angles[k], angular_velocities=res.dataset["angular_velocities"].values[k])
    return m


@pytest.mark.parametrize("engine", ["numpy", "jax"])
@pytest.mark.parametrize("name", ["paper-leader", "paper-position"])
def test_steps_give_the_simulators_commands(name, engine, request):
    sc = fx.load_scenario(name, overrides={"simulation": {"t_end": 2.0}})
    res = fx.simulate(sc)
    ctl = fx.controller(sc, engine=engine)
    assert ctl.commands_kind == "wheel_torques" and ctl.commands_shape == (6, 3)
    cl = sc.problem.closed_loop
    for k in range(0, res.t.size, 25):
        y = cl.layout.pack(res.positions[k], res.velocities[k], res.angles[k],
                           res.dataset["angular_velocities"].values[k])
        np.testing.assert_allclose(ctl.step(res.t[k], _measurement(res, k)), cl.commands(res.t[k], y),
                                   rtol=1e-12, atol=1e-12)


def test_point_masses_get_forces_and_the_dynamic_law_keeps_its_state():
    pr = fx.load_scenario("paper-leader").problem.as_point_masses(t_end=3.0)
    cl = pr.closed_loop
    dyn = dataclasses.replace(cl, formation=dataclasses.replace(cl.formation, dynamic=True))
    pr = dataclasses.replace(pr, closed_loop=dyn)
    res = fx.simulate(pr, rtol=1e-10, atol=1e-12)
    ctl = fx.controller(pr, engine="numpy")
    assert ctl.commands_kind == "forces" and ctl.commands_shape == (6, 2)
    zt_sim = res.dataset["controller_zt"].values[-1]
    errs = []
    for every in (1, 2):                  # a 50 Hz and a 25 Hz loop on the run's samples
        ctl.reset()
        for k in range(0, res.t.size, every):
            u = ctl.step(res.t[k], _measurement(res, k))
        errs.append(np.max(np.abs(ctl.state["zt"] - zt_sim)))
    # the controller's zt, integrated from its own measurements, follows the simulator's, with the
    # trapezoid rule's second order in the loop's period
    assert errs[0] < 5e-3 and 3.0 < errs[1] / errs[0] < 5.0, errs
    y = dyn.layout.pack(res.positions[-1], res.velocities[-1], zt=ctl.state["zt"])
    np.testing.assert_allclose(u, dyn.commands(res.t[-1], y), rtol=1e-12, atol=1e-12)
    ctl.reset()
    assert ctl.state == {"t": None, "zt": None}


def test_bad_measurements_are_named():
    sc = fx.load_scenario("paper-leader")
    ctl = fx.controller(sc, engine="numpy")
    ini = sc.problem.initial
    good = {"positions": ini.positions, "velocities": ini.velocities, "angles": ini.angles,
            "angular_velocities": np.zeros(6)}
    with pytest.raises(fx.FormatrixValueError, match=r"`positions` must have shape \(6, 2\) \[m\], got \(5, 2\)"):
        ctl.step(0.0, {**good, "positions": ini.positions[:5]})
    with pytest.raises(fx.FormatrixValueError, match="need `angles`"):
        ctl.step(0.0, positions=ini.positions, velocities=ini.velocities)
    with pytest.raises(fx.FormatrixValueError, match="non-finite"):
        ctl.step(0.0, {**good, "velocities": np.full((6, 2), np.nan)})
    with pytest.raises(fx.FormatrixValueError, match="unknown measurement 'speed'"):
        ctl.step(0.0, {**good, "speed": 1.0})
    ctl.step(1.0, good)
    with pytest.raises(fx.FormatrixValueError, match="before the last step"):
        ctl.step(0.5, good)
