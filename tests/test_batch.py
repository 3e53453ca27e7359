"""simulate_batch: many initial states of one scenario, per-run summaries and final states, the
numpy loop and the JAX batch agreeing run by run."""

import dataclasses

import numpy as np
import pytest

import formatrix as fx
from formatrix.analysis import summary

T_END = 3.0


def _scenario():
    # points (radius 0): the perturbed starts below keep their centres apart, not the robots' 0.224 m bodies
    return fx.load_scenario("paper-leader", overrides={"simulation": {"rtol": 1e-6, "atol": 1e-9},
                                                       "agents": {"radius": 0.0}})


def _perturbed(sc, N, seed=3):
    ini = sc.problem.initial
    rng = np.random.default_rng(seed)
    return {"positions": ini.positions + 0.3 * rng.standard_normal((N, 6, 2)),
            "velocities": ini.velocities + 0.1 * rng.standard_normal((N, 6, 2))}


@pytest.fixture(scope="module")
def numpy_batch():
    """The numpy loop over 6 perturbed starts (run 5 has two agents meeting at 2.53 s), with the
    trajectories: checked against single runs, and the reference of the JAX batch."""
    sc = _scenario()
    ics = _perturbed(sc, 6)
    return sc, ics, fx.simulate_batch(sc, ics, t_end=T_END, full_results=True)


def test_numpy_batch_summaries_match_single_runs(numpy_batch):
    sc, ics, out = numpy_batch
    assert len(out) == 6 and out.engine == "numpy"
    for q in range(3):
        ini = dataclasses.replace(sc.problem.initial, positions=ics["positions"][q], velocities=ics["velocities"][q])
        one = fx.simulate(dataclasses.replace(sc.problem, initial=ini, t_end=T_END))
        s = out.summaries[q]
        assert s["status"] == one.status
        assert s["min_pair_distance"] == one.min_pair_distance
        np.testing.assert_allclose(out.final["positions"][q], one.positions[-1])
        np.testing.assert_allclose(s["final_max_abs_distance_error"], np.max(np.abs(one.distance_errors[-1])), rtol=1e-12)
        np.testing.assert_allclose(s["final_leader_position_error"], np.linalg.norm(one.leader_error[-1][:2]), rtol=1e-12)
        # the same keys, names and values as the single run's summary.json
        single = summary(one)
        assert set(s) - {"run"} <= set(single)
        for k in ("t_end", "min_pair_distance", "min_pair_distance_time", "final_max_abs_distance_error",
                  "final_leader_position_error", "final_max_abs_angle_error", "final_kinetic_energy"):
            assert s[k] == pytest.approx(single[k], rel=1e-12, abs=1e-15), k
        assert out.results[q].positions.shape == one.positions.shape


def test_batch_accepts_a_sequence_and_reports_invalid_starts():
    sc = _scenario()
    ini = sc.problem.initial
    bad = dataclasses.replace(ini, positions=np.repeat(ini.positions[:1], 6, axis=0))   # all agents at one point
    out = fx.simulate_batch(sc, [ini, bad], t_end=0.5)
    assert out.status.tolist() == ["success", "invalid"]
    assert "initial state" in out.summaries[1]["message"]
    ds = out.to_dataset()
    assert ds.sizes["run"] == 2 and "final_positions" in ds


def test_batch_rejects_unknown_keys_and_engines():
    sc = _scenario()
    with pytest.raises(fx.FormatrixValueError, match="unknown key"):
        fx.simulate_batch(sc, {"positions": np.zeros((1, 6, 2)), "speed": 1})
    with pytest.raises(fx.FormatrixValueError, match="engine"):
        fx.simulate_batch(sc, [sc.problem.initial], engine="gpu")
    with pytest.raises(fx.FormatrixTypeError):
        fx.simulate_batch(sc, 3)


def test_jax_batch_equals_numpy_loop(monkeypatch, numpy_batch):
    """The JAX batch, with the trajectories (lock-step) and as summaries through the work queue
    (one slot per device here: each run steps in a slot freed by the one before), is the numpy loop."""
    pytest.importorskip("jax")
    from formatrix.engines import jax_engine

    sc, ics, a = numpy_batch           # run 5 has two agents meeting at 2.53 s
    b = fx.simulate_batch(sc, ics, t_end=T_END, engine="jax", full_results=True)
    monkeypatch.setattr(jax_engine, "SLOTS", 1)
    q = fx.simulate_batch(sc, ics, t_end=T_END, engine="jax")
    for jx in (b, q):
        assert a.status.tolist() == jx.status.tolist()
        assert "collision" in a.status.tolist()
        for sa, sb in zip(a.summaries, jx.summaries):
            assert sa["solver"]["nsteps"] == sb["solver"]["nsteps"]
            assert abs(sa["t_end"] - sb["t_end"]) < 1e-9
            assert abs(sa["min_pair_distance"] - sb["min_pair_distance"]) < 1e-9
            assert abs(sa["final_max_abs_distance_error"] - sb["final_max_abs_distance_error"]) < 1e-9
        np.testing.assert_allclose(jx.final["positions"], a.final["positions"], atol=1e-9)
    res = b.results[5]
    assert res.status == "collision" and abs(res.t[-1] - a.summaries[5]["t_end"]) < 1e-9


def test_large_batches_take_the_unrolled_loop_with_the_same_runs(monkeypatch):
    """Batches of UNROLLED_BATCH_RUNS runs or more compile the DOP853 loop with every stage written
    out (a longer compilation, a faster loop): the same steps and ends as the rolled loop."""
    pytest.importorskip("jax")
    from formatrix.engines import jax_engine

    # a small team (a damped triangle of point masses): the unrolled program's compilation grows
    # with the vector field, and the equality of the two loops does not depend on its size
    g = fx.Graph(3, [(0, 1), (1, 2), (0, 2)])
    law = fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=4.0, m=3), damping=0.5)
    start = fx.InitialState(positions=[[0.0, 0.0], [1.6, 0.3], [0.4, 1.2]], velocities=np.zeros((3, 2)))
    problem = fx.Problem(closed_loop=fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=3), formation=law),
                         initial=start, t_end=4.0)
    rng = np.random.default_rng(3)
    ics = {"positions": start.positions + 0.3 * rng.standard_normal((3, 3, 2)),
           "velocities": 0.1 * rng.standard_normal((3, 3, 2))}
    rolled = fx.simulate_batch(problem, ics, engine="jax")
    monkeypatch.setattr(jax_engine, "UNROLLED_BATCH_RUNS", 2)
    unrolled = fx.simulate_batch(problem, ics, engine="jax")
    assert rolled.summaries[0]["solver"]["nsteps"] > 10
    for a, b in zip(rolled.summaries, unrolled.summaries):
        assert a["solver"]["nsteps"] == b["solver"]["nsteps"]
    np.testing.assert_allclose(rolled.final["positions"], unrolled.final["positions"], rtol=0, atol=1e-12)
