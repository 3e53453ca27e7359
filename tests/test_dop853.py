"""The JAX port of DOP853 (formatrix.engines.dop853) is scipy's DOP853, step for step.

On three standard non-stiff problems (the Arenstorf orbit, a Kepler orbit of eccentricity 0.5,
the Van der Pol oscillator with mu = 1) the loop takes exactly scipy's accepted and rejected
steps, ends at scipy's state to rounding and its dense output is scipy's. Several runs in one
batch are integrated independently (each its own steps).

The tolerances are the project's defaults (rtol 1e-8, atol 1e-10). The two implementations sum
the stages in different orders, so an error estimate that lands within rounding of 1 can be
accepted by one and rejected by the other: with atol = 1e-12 and state components starting at
exactly 0 (both orbits), that happens once in the first steps and the counts differ by one
accepted and three rejected steps, the trajectories by 1e-9."""

import functools

import numpy as np
import pytest
import scipy.integrate as si

jax = pytest.importorskip("jax")

from formatrix.engines import dop853, jax_engine  # noqa: E402,F401  (the engine enables float64)
import jax.numpy as jnp  # noqa: E402

MU_A = 0.012277471


def arenstorf(t, y, xp):
    mu, nu = MU_A, 1.0 - MU_A
    y1, y2, v1, v2 = (y[..., i] for i in range(4))
    d1 = ((y1 + mu) ** 2 + y2**2) ** 1.5
    d2 = ((y1 - nu) ** 2 + y2**2) ** 1.5
    a1 = y1 + 2 * v2 - nu * (y1 + mu) / d1 - mu * (y1 - nu) / d2
    a2 = y2 - 2 * v1 - nu * y2 / d1 - mu * y2 / d2
    return xp.stack([v1, v2, a1, a2], axis=-1)


def kepler(t, y, xp):
    q1, q2, p1, p2 = (y[..., i] for i in range(4))
    r3 = (q1**2 + q2**2) ** 1.5
    return xp.stack([p1, p2, -q1 / r3, -q2 / r3], axis=-1)


def van_der_pol(t, y, xp):
    x, v = y[..., 0], y[..., 1]
    return xp.stack([v, (1.0 - x**2) * v - x], axis=-1)


E = 0.5
PROBLEMS = {
    "arenstorf": (arenstorf, [[0.994, 0.0, 0.0, -2.00158510637908252240537862224]], 17.0652165601579625588917206249,
                  1e-8, 1e-10),
    "kepler": (kepler, [[1 - E, 0.0, 0.0, np.sqrt((1 + E) / (1 - E))]], 4 * np.pi, 1e-8, 1e-10),
    "van-der-pol": (van_der_pol, [[2.0, 0.0], [0.5, 1.0], [-1.0, 3.0]], 20.0, 1e-8, 1e-10),
}


def _field(f):
    return lambda args, t, Y: f(t, Y, jnp)


def _host_field(f):
    return lambda args, t, y: f(t, y, np)


#: What several tests below share, so that each compiled program is compiled once for the file (every
#: program here costs 1-2 s of CPU to compile, far more than it takes to run): the Van der Pol field,
#: an event (x < -1.5), 12 starts (runs stopped by the event at a sample, at a step end, and runs that
#: reach t_end = 3 s) and a grid of 61 samples. The programs depend on the shapes (runs, samples), not
#: on the values, so a test with other starts of the same number reuses them.
VDP = _field(van_der_pol)


def VDP_EVENT(args, Y):
    return Y[..., 0] + 1.5


_rng = np.random.default_rng(3)
VDP_STARTS = np.column_stack([_rng.uniform(-2.5, 2.5, 12), _rng.uniform(-3.0, 3.0, 12)])
VDP_GRID = np.linspace(0.0, 3.0, 61)
VDP_T_END = 3.0


@functools.cache
def _program(mode, event=True, rolled=True, observe=None, slots=None):
    """The compiled loop of the shared Van der Pol field (``event``: the shared event)."""
    return jax.jit(dop853.program(VDP, VDP_EVENT if event else None, mode, rolled, observe=observe, slots=slots))


@functools.cache
def _lock_step_full():
    """The shared starts in one lock-step batch, mode "full" (the reference of two tests)."""
    _, _, _, rtol, atol = PROBLEMS["van-der-pol"]
    c = _program("full")(None, jnp.asarray(VDP_STARTS), jnp.asarray(VDP_GRID), VDP_T_END, rtol, atol)
    return jax.tree_util.tree_map(np.asarray, c)


def _scipy(f, y0, t_end, rtol, atol, grid):
    solver = si.DOP853(lambda t, y: f(t, y, np), 0.0, np.array(y0), t_end, rtol=rtol, atol=atol)
    accepted, dense = 0, []
    while solver.status == "running":
        solver.step()
        accepted += 1
        sol = solver.dense_output()
        dense += [sol(t) for t in grid if solver.t_old < t <= solver.t]
    return solver, accepted, np.array(dense)


@pytest.mark.parametrize("rolled", [True, False], ids=["rolled", "unrolled"])
@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_dop853_takes_scipys_steps(name, rolled):
    f, starts, t_end, rtol, atol = PROBLEMS[name]
    grid = np.linspace(0.0, t_end, 41)
    run = jax.jit(dop853.program(_field(f), None, "full", rolled))
    c = run(None, jnp.asarray(np.array(starts, dtype=float)), jnp.asarray(grid), t_end, rtol, atol)
    c = jax.tree_util.tree_map(np.asarray, c)
    for k, y0 in enumerate(starts):
        solver, accepted, dense = _scipy(f, y0, t_end, rtol, atol, grid)
        assert int(c["status"][k]) == dop853.DONE
        assert int(c["nacc"][k]) == accepted                         # accepted steps, one by one
        # and the rejected ones: scipy counts 2 + 12 per attempted step + 3 per dense output
        assert dop853.nfev(accepted, int(c["natt"][k])) == solver.nfev
        assert int(c["natt"][k]) > accepted or name == "kepler"
        # the Arenstorf orbit amplifies rounding (its close approaches to the Moon): 1e-8 there
        tol = 1e-8 if name == "arenstorf" else 1e-11
        np.testing.assert_allclose(c["y"][k], solver.y, rtol=0, atol=tol)
        np.testing.assert_allclose(c["out"][1:, k], dense, rtol=0, atol=tol)


def test_dop853_event_stops_at_the_first_zero():
    """An event function stops a run at the step holding its first zero (x of Van der Pol from
    (2, 0) < -1.5, at 2.77 s), the shared starts' program in mode "summary" (the other runs of the
    batch are those of the work-queue test)."""
    f, _, _, rtol, atol = PROBLEMS["van-der-pol"]
    starts = VDP_STARTS.copy()
    starts[0] = [2.0, 0.0]
    run = _program("summary")
    c = jax.tree_util.tree_map(np.asarray, run(None, jnp.asarray(starts), jnp.asarray(VDP_GRID), VDP_T_END, rtol,
                                               atol))
    assert int(c["status"][0]) == dop853.EVENT
    sol = dop853.dense_output(float(c["hit_t"][0]), float(c["hit_h"][0]), c["hit_y"][0], c["hit_F"][:, 0])
    from scipy.optimize import brentq

    t0 = brentq(lambda t: sol(t)[0] + 1.5, float(c["hit_a"][0]), float(c["hit_b"][0]), xtol=1e-12)
    ref = si.solve_ivp(lambda t, y: f(t, y, np), (0, VDP_T_END), [2.0, 0.0], method="DOP853", rtol=rtol, atol=atol,
                       events=lambda t, y: y[0] + 1.5)
    assert abs(t0 - ref.t_events[0][0]) < 1e-7


def _xv(args, t, y):
    return y[:1] * y[1:]                                                            # x v


@pytest.mark.parametrize("mode", ["summary", "observe", "full"])
def test_dop853_work_queue_gives_every_run_its_own_result(mode):
    """With ``slots`` fewer than the runs, a run that stops hands its slot to the next one waiting:
    every run ends as in one lock-step batch (status, steps, state, event bracket, samples), runs
    stopped early by the event (x < -1.5 before t_end = 3) and runs that reach t_end alike."""
    _, _, _, rtol, atol = PROBLEMS["van-der-pol"]
    out = {}
    for slots in (None, 3):
        if mode == "full" and slots is None:
            out[slots] = _lock_step_full()
            continue
        run = _program(mode, observe=_xv if mode == "observe" else None, slots=slots)
        c = run(None, jnp.asarray(VDP_STARTS), jnp.asarray(VDP_GRID), VDP_T_END, rtol, atol)
        out[slots] = jax.tree_util.tree_map(np.asarray, c)
    lock, queued = out[None], out[3]
    assert set(lock["status"]) == {dop853.DONE, dop853.EVENT}                     # both kinds of ending
    assert sorted(lock) == sorted(queued)
    for key in ("status", "nacc", "natt", "gi"):
        np.testing.assert_array_equal(queued[key], lock[key], err_msg=key)
    for key in sorted(lock):
        np.testing.assert_allclose(queued[key], lock[key], rtol=0, atol=1e-12, err_msg=key)


def test_dop853_observe_mode_steps_the_runs_of_the_summary_mode():
    """The observation comes after the stage loop, which is the summary mode's own: the observed
    runs are the summary runs bit for bit (statuses, steps, states, event values), so a study's
    table holds the runs that ``simulate_batch`` gives."""
    _, _, _, rtol, atol = PROBLEMS["van-der-pol"]
    args = (None, jnp.asarray(VDP_STARTS), jnp.asarray(VDP_GRID), VDP_T_END, rtol, atol)
    summary = jax.tree_util.tree_map(np.asarray, _program("summary", slots=3)(*args))
    observed = jax.tree_util.tree_map(np.asarray, _program("observe", observe=_xv, slots=3)(*args))
    assert set(summary["status"]) == {dop853.DONE, dop853.EVENT}
    for key in sorted(summary):
        np.testing.assert_array_equal(observed[key], summary[key], err_msg=key)


@pytest.mark.parametrize("rolled", [True, False])
def test_dop853_observe_mode_reduces_over_the_accepted_step_points(rolled):
    """``observe`` is reduced over t = 0 and every accepted step's end, the points scipy's DOP853
    stops at: the largest value, the time of the point after the last one reaching it, the
    value at the last point (t_end)."""
    f, starts, _, rtol, atol = PROBLEMS["van-der-pol"]
    t_end, grid = 6.0, np.linspace(0.0, 6.0, 13)
    observe = lambda args, t, y: jnp.stack([y[0], y[0] * y[1]])                  # noqa: E731  x, x v
    run = jax.jit(dop853.program(_field(f), None, "observe", rolled, observe=observe))
    c = jax.tree_util.tree_map(np.asarray, run(None, jnp.asarray(starts), jnp.asarray(grid), t_end, rtol, atol))
    for k, y0 in enumerate(starts):
        solver = si.DOP853(lambda t, y: f(t, y, np), 0.0, np.array(y0, float), t_end, rtol=rtol, atol=atol)
        ts, obs = [0.0], [[y0[0], y0[0] * y0[1]]]
        while solver.status == "running":
            solver.step()
            ts.append(solver.t)
            obs.append([solver.y[0], solver.y[0] * solver.y[1]])
        obs = np.array(obs)
        assert c["nacc"][k] == len(ts) - 1
        np.testing.assert_allclose(c["obs_max"][k], obs.max(axis=0), rtol=1e-6)         # trajectories to rounding
        np.testing.assert_allclose(c["obs_last"][k], obs[-1], rtol=1e-6)
        after = [ts[np.flatnonzero(obs[:, j] == obs[:, j].max())[-1] + 1] for j in range(2)]
        np.testing.assert_allclose(c["obs_after"][k], after, rtol=1e-6)


@pytest.mark.parametrize("host_first_step", [False, True])
def test_single_run_loop_is_the_batched_loop(monkeypatch, host_first_step):
    """``dop853.single`` (one run: the compiled program records the steps, here 3 per call, and the
    host interpolates their samples, here 2 at a time, and checks the event there) ends every run as ``program`` does: status, steps,
    samples and the event bracket, for runs stopped by the event at a sample (and steps recorded
    after it dropped), at a step end, and runs that reach t_end (to rounding: the stage sums are
    added in another order); without an event, scipy's steps and samples. With ``host_fun`` the
    first step is scipy's, on the host."""
    f, _, _, rtol, atol = PROBLEMS["van-der-pol"]
    starts, grid = VDP_STARTS, VDP_GRID
    ref = _lock_step_full()
    monkeypatch.setattr(dop853, "HOST_SAMPLES", 2)
    host = _host_field(f) if host_first_step else None
    one = dop853.single(VDP, VDP_EVENT, chunk=3, host_fun=host)
    kinds = set()
    for k, y0 in enumerate(starts):
        c = one.run(None, y0[None], grid, 3.0, rtol, atol)
        for key in ("status", "nacc", "natt", "gi"):
            assert int(c[key][0]) == int(ref[key][k]), key
        gi = int(c["gi"][0])
        np.testing.assert_allclose(c["out"][:gi, 0], ref["out"][:gi, k], rtol=0, atol=1e-9)
        if int(c["status"][0]) == dop853.EVENT:
            for key in ("hit_a", "hit_b", "hit_t", "hit_h"):
                assert float(c[key][0]) == pytest.approx(float(ref[key][k]), abs=1e-9), key
            np.testing.assert_allclose(c["hit_y"][0], ref["hit_y"][k], rtol=0, atol=1e-9)
            np.testing.assert_allclose(c["hit_F"][:, 0], ref["hit_F"][:, k], rtol=0, atol=1e-9)
            kinds.add("sample" if np.isin(float(c["hit_b"][0]), grid) else "step end")
        else:
            kinds.add("t_end")
            np.testing.assert_allclose(c["y"][0], ref["y"][k], rtol=0, atol=1e-9)
    assert kinds == {"sample", "step end", "t_end"}
    # without an event: scipy's steps and samples
    solver, accepted, dense = _scipy(f, starts[0], 3.0, rtol, atol, grid)
    c = dop853.single(VDP, None, chunk=3, host_fun=host).run(None, starts[:1], grid, 3.0, rtol, atol)
    assert int(c["status"][0]) == dop853.DONE and int(c["nacc"][0]) == accepted
    assert dop853.nfev(accepted, int(c["natt"][0])) == solver.nfev
    np.testing.assert_allclose(c["out"][1:, 0], dense, rtol=0, atol=1e-11)
