"""Studies: the outcome rules on constructed states whose answer is known, reproducible run
plans, and real executions on a ``distributed.LocalCluster`` of two worker processes."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pandas as pd
import pytest

import formatrix as fx
from formatrix.studies import (Tolerances, classify, convergence_time, load_study, run_metrics, shape_errors,
                               study_from_dict)
from formatrix.studies.execute import COLUMNS, chunk_path, read_table, run_chunk, run_study

from paper_data import G1_EDGES, SHAPE


def _turn(points, angle, offset):
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, s], [-s, c]]) + offset


def _edge_errors(positions):
    return fx.distances(positions, G1_EDGES) - 1.5


def _reflect(point, a, b):
    """``point`` reflected in the line through ``a`` and ``b``."""
    u = (b - a) / np.linalg.norm(b - a)
    p = point - a
    return a + 2 * (p @ u) * u - p


# ---------------------------------------------------------------- outcome rules
def test_target_moved_and_turned_is_converged():
    r = _turn(SHAPE, 0.7, [3.0, -2.0])
    e = np.max(np.abs(_edge_errors(r)))
    se, me = shape_errors(r, SHAPE)
    assert e < 1e-12 and se < 1e-12 and me > 0.5
    assert classify("success", e, se, me) == "converged"


def test_exact_mirror_image_of_the_paper_target_is_mirror():
    mirror = _turn(SHAPE * [-1.0, 1.0], -0.3, [1.0, 5.0])       # reflected in the y axis, then moved
    e = np.max(np.abs(_edge_errors(mirror)))
    se, me = shape_errors(mirror, SHAPE)
    assert e < 1e-12 and me < 1e-12 and se > 0.5
    assert classify("success", e, se, me) == "mirror"


def test_fold_over_an_edge_is_folded_and_puts_two_agents_on_one_point():
    # agent 4 (index 3) flipped over edge (2, 5) lands on agent 3 (index 2): every edge length is kept
    r = SHAPE.copy()
    r[3] = _reflect(SHAPE[3], SHAPE[1], SHAPE[4])
    assert np.max(np.abs(_edge_errors(r))) < 1e-12
    assert np.linalg.norm(r[3] - r[2]) < 1e-12 and {2, 3} not in [set(e) for e in G1_EDGES]
    se, me = shape_errors(r, SHAPE)
    assert se > 0.1 and me > 0.1
    assert classify("success", 0.0, se, me) == "folded"
    # a run heading there stops on the contact of 3 and 4: folded, not a collision
    assert classify("collision", 0.02, se, me, contact_adjacent=False) == "folded"
    # agent 6 folded over edge (3, 5) onto agent 2, at t_end: folded once the edges are right,
    # stalled while they are not (a transient is not a fold)
    r2 = SHAPE.copy()
    r2[5] = _reflect(SHAPE[5], SHAPE[2], SHAPE[4])
    assert np.linalg.norm(r2[5] - r2[1]) < 1e-12
    se2, me2 = shape_errors(r2, SHAPE)
    assert classify("success", 0.005, se2, me2) == "folded"
    assert classify("success", 0.05, se2, me2) == "stalled"


def test_collision_stalled_failed_invalid():
    tol = Tolerances()
    assert classify("collision", 0.8, 1.0, 1.0, contact_adjacent=False) == "collision"   # edges far from z*
    assert classify("collision", 0.01, 1.0, 1.0, contact_adjacent=True) == "collision"   # an edge's agents met
    assert classify("success", 0.5, 0.3, 0.9) == "stalled"
    assert classify("success", 0.05, 0.01, 0.9) == "stalled"              # right shape, edges not yet right
    assert classify("success", 2 * tol.distance, 0.01, 0.9) == "stalled"
    assert classify("success", 2 * tol.distance, 0.01, 0.9, tolerances=Tolerances(distance=0.05)) == "converged"
    for st in ("solver_failure", "non_finite", "degenerate"):
        assert classify(st, np.nan, np.nan, np.nan) == "failed"
    assert classify("invalid", np.nan, np.nan, np.nan) == "invalid"
    with pytest.raises(fx.FormatrixValueError, match="fold"):
        Tolerances(distance=0.2, fold=0.1)


def test_outcome_columns_of_a_stack_are_the_per_run_rules():
    """The columns of many runs at once (``_columns``: one stacked SVD, one broadcast for the
    closest pairs, the rules as array masks) are those of each run through the per-run functions
    (``classify``, ``shape_errors``, ``min_pair_distance``), on constructed final states."""
    from formatrix.simulation.problem import min_pair_distance
    from formatrix.studies.outcome import _columns, closest_pairs

    rng = np.random.default_rng(11)
    fold = SHAPE.copy()
    fold[3] = _reflect(SHAPE[3], SHAPE[1], SHAPE[4])                   # 4 on 3: a non-adjacent contact
    edge_hit = SHAPE.copy()
    edge_hit[1] = edge_hit[0] + [0.01, 0.0]                            # 1 and 2 (an edge) meet
    finals = [_turn(SHAPE, 0.7, [3.0, -2.0]), _turn(SHAPE * [-1.0, 1.0], -0.3, [1.0, 5.0]), fold, fold,
              edge_hit, SHAPE + rng.normal(0, 0.4, SHAPE.shape), SHAPE, fold]
    status = ["success", "success", "success", "collision", "collision", "success", "non_finite", "collision"]
    e = [1e-4, 2e-3, 0.0, 0.02, 0.01, 0.3, np.nan, 0.8]
    mins = [SHAPE + rng.normal(0, 0.3, SHAPE.shape) for _ in finals]
    names = [str(k + 1) for k in range(6)]
    cols = _columns(status=status, final_max_abs_zt=e, convergence_time=np.arange(8.0), final_positions=finals,
                    shape=SHAPE, names=names, edges=G1_EDGES, min_pair=closest_pairs(mins),
                    min_pair_time=np.arange(8.0) / 2, peak_command=np.ones(8), final_energy=np.zeros(8),
                    nsteps=np.arange(8), tolerances=Tolerances())
    edge_set = [set(ed) for ed in G1_EDGES.tolist()]
    for q in range(8):
        se, me = shape_errors(finals[q], SHAPE)
        d, i, j = min_pair_distance(mins[q])
        adjacent = None
        if status[q] == "collision":
            _, i, j = min_pair_distance(finals[q])
            adjacent = {i, j} in edge_set
        assert cols["outcome"][q] == classify(status[q], e[q], se, me, adjacent), q
        assert cols["min_pair_distance"][q] == d and cols["min_pair_agents"][q] == f"{names[i]}-{names[j]}"
        np.testing.assert_allclose([cols["shape_error"][q], cols["mirror_shape_error"][q]], [se, me],
                                   rtol=1e-12, atol=1e-15)
    assert list(cols["outcome"]) == ["converged", "mirror", "folded", "folded", "collision", "stalled", "failed",
                                     "collision"]


def test_closest_pairs_of_a_stack_are_min_pair_distance_of_each_run():
    """``closest_pairs``: one broadcast over the runs for small stacks, ``min_pair_distance`` run
    by run for large ones; both give each run's own closest pair and distance."""
    from formatrix.simulation.problem import min_pair_distance
    from formatrix.studies.outcome import closest_pairs

    rng = np.random.default_rng(2)
    for shape in ((5, 6, 2), (1, 1100, 2), (2, 1100, 3)):          # the last: over 2^20 pairs in all, run by run
        r = rng.uniform(-10, 10, shape)
        d, i, j = closest_pairs(r)
        want = np.array([min_pair_distance(x) for x in r])
        np.testing.assert_array_equal(np.c_[d, i, j], want)


def test_convergence_time_is_the_last_entry_below_tolerance():
    t = np.linspace(0, 10, 11)
    e = np.array([1, 0.5, 0.001, 0.02, 0.009, 0.008, 0.001, 0, 0, 0, 0])
    assert convergence_time(t, e, 0.01) == 4.0
    assert convergence_time(t, np.zeros(11), 0.01) == 0.0
    assert np.isnan(convergence_time(t, np.r_[np.zeros(10), np.nan], 0.01))


# ---------------------------------------------------------------- study plans
def _doc(runs=6, t_end=0.3, chunk=2, **extra):
    doc = {"name": "tiny-study", "runs": runs, "seed": 3,
           "scenario": {"extends": "paper-leader",
                        "simulation": {"t_end": t_end, "output_dt": 0.05, "rtol": 1e-6, "atol": 1e-8}},
           "perturb": {"positions": 0.2, "velocities": 0.05, "angles_deg": 5.0},
           "vary": [{"key": "ecb.mu", "uniform": [5, 20]}, {"key": "ecb.damping", "choice": [10.0, 20.0]}],
           "execution": {"engine": "numpy", "chunk_size": chunk}}
    doc.update(extra)
    return doc


def test_run_plans_depend_only_on_seed_and_run_index():
    a = study_from_dict(_doc(runs=20, chunk=3))
    b = study_from_dict(_doc(runs=20, chunk=7))
    for q in (19, 0, 11, 3):                       # any order
        (va, ra), (vb, rb) = a.run_plan(q), b.run_plan(q)
        assert va == vb
        ia = a.initial_state(a.scenario_for(va), ra, va)
        ib = b.initial_state(b.scenario_for(vb), rb, vb)
        np.testing.assert_array_equal(ia.positions, ib.positions)
        np.testing.assert_array_equal(ia.angles, ib.angles)
    assert a.hash == b.hash                        # chunking is not part of what the runs are
    assert a.run_plan(1)[0] != a.run_plan(2)[0]
    assert study_from_dict(_doc(runs=20, seed=4)).hash != a.hash


def test_grid_runs_are_cells_times_runs_in_file_order():
    st = study_from_dict(_doc(runs=2, vary=[], grid={"controller.leader.KPa": [10.0, 20.0, 30.0],
                                                      "perturb.positions": [0.0, 0.5]}))
    assert st.n_runs == 12 and st.factor_keys == ["controller.leader.KPa", "perturb.positions"]
    cells = [tuple(st.run_plan(q)[0].values()) for q in range(12)]
    assert cells[:4] == [(10.0, 0.0), (10.0, 0.0), (10.0, 0.5), (10.0, 0.5)]
    assert cells[-1] == (30.0, 0.5)
    v, rng = st.run_plan(0)
    ini = st.initial_state(st.scenario_for(v), rng, v)      # perturbation scale 0: the scenario's start
    np.testing.assert_array_equal(ini.positions, st.base_scenario().problem.initial.positions)
    assert st.scenario_for(st.run_plan(11)[0]).problem.closed_loop.external.KPa is not None


def test_built_in_studies_load():
    assert set(fx.studies.list_studies()) >= {"paper-leader-robustness", "paper-position-gains"}
    st = load_study("paper-position-gains", engine="numpy")
    assert st.n_runs == 4 * 15 and st.engine == "numpy"


def test_scenario_extends_a_path_relative_to_the_study_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mine.toml").write_text('extends = "paper-leader"\n[ecb]\nmu = 7.5\n')
    (tmp_path / "s.toml").write_text('runs = 2\n[scenario]\nextends = "sub/mine.toml"\n[scenario.ecb]\ndamping = 5.0\n')
    st = load_study(tmp_path / "s.toml")
    assert st.scenario_config["ecb"]["mu"] == 7.5 and st.scenario_config["ecb"]["damping"] == 5.0


# ---------------------------------------------------------------- execution on Dask
def _table(out):
    return read_table(out).drop(columns=["wall_time_s"])


def test_table_is_the_same_for_any_chunking_and_worker_count(client, tmp_path):
    serial = study_from_dict(_doc(runs=4, chunk=4))
    one = run_chunk(serial, 0).to_pandas().drop(columns=["wall_time_s"])     # one process, one chunk
    runs = {}
    for chunk in (2, 3):
        st = study_from_dict(_doc(runs=4, chunk=chunk))
        res = run_study(st, client, out=tmp_path / f"c{chunk}")
        assert res.chunks_run == st.n_chunks == 2 and sum(res.counts.values()) == 4
        runs[chunk] = _table(tmp_path / f"c{chunk}")
    for table in runs.values():
        pd.testing.assert_frame_equal(table, one.reset_index(drop=True))
    assert list(one.columns) == [c for c in COLUMNS if c != "wall_time_s"] + ["ecb.mu", "ecb.damping"]
    assert one["run"].tolist() == list(range(4))


def test_interrupted_study_resumes_and_keeps_finished_chunks(client, tmp_path):
    st = study_from_dict(_doc(chunk=2))
    out = tmp_path / "s"
    seen = []

    def stop_after_first(info):
        seen.append(info["done"])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(st, client, out=out, progress=stop_after_first)
    kept = sorted(os.listdir(out / "runs"))
    assert len(kept) == 1 and not any(n.startswith(".") for n in kept)
    # a stale temporary file of a killed writer is ignored and does not count
    (out / "runs" / ".tmp-dead.parquet").write_bytes(b"half a file")
    res = run_study(st, client, out=out)
    assert res.chunks_kept == 1 and res.chunks_run == st.n_chunks - 1
    table = _table(out)
    assert table["run"].tolist() == list(range(st.n_runs))
    again = run_study(st, client, out=out)                      # all done: nothing runs
    assert again.chunks_run == 0 and again.counts == res.counts
    # another study refuses the folder
    with pytest.raises(fx.StudyError, match="another study"):
        run_study(study_from_dict(_doc(chunk=2, seed=9)), client, out=out)
    # the same study with another chunk size too
    with pytest.raises(fx.StudyError, match="chunk_size"):
        run_study(study_from_dict(_doc(chunk=3)), client, out=out)
    assert os.path.isfile(chunk_path(out, 0)) or os.path.isfile(chunk_path(out, 1))


def test_the_study_section_of_reproduce(client, tmp_path):
    from formatrix.cli import _Reporter, paper_study

    entry = paper_study(tmp_path / "study", _Reporter(True), 1, t_end=0.3, engine="numpy", client=client)
    assert ("summary.json", "study/summary.json") in entry.links
    assert json.loads((tmp_path / "study" / "summary.json").read_text())["runs"] == 4      # 4 perturbation scales
    assert [os.path.basename(f) for f in entry.figures][:2] == ["outcomes.png", "outcome_rate_vs_perturb.positions.png"]
    assert all(os.path.isfile(f) for f in entry.figures)


def test_a_killed_worker_is_replaced_and_every_run_finishes(client, tmp_path):
    st = study_from_dict(_doc(runs=6, chunk=1, t_end=0.6))
    killed = []

    def kill_a_busy_worker(info):
        if not killed:
            pid = sorted(client.run(os.getpid).values())[0]
            os.kill(pid, signal.SIGKILL)               # a worker process dies mid-study
            killed.append(pid)

    res = run_study(st, client, out=tmp_path / "k", progress=kill_a_busy_worker)
    assert killed and res.chunks_run == 6 and sum(res.counts.values()) == 6
    assert _table(tmp_path / "k")["run"].tolist() == list(range(6))
    serial = run_chunk(study_from_dict(_doc(runs=6, chunk=6, t_end=0.6)), 0).to_pandas().drop(columns=["wall_time_s"])
    pd.testing.assert_frame_equal(_table(tmp_path / "k"), serial)


def test_the_cluster_a_study_starts_itself_is_quiet(client):
    """``local_cluster`` (what run_study starts without a client; the ``client`` fixture): its workers'
    statistical profiler off, also in a worker that replaced a killed one (the test above), and the
    scheduler's watchdog at 1 s (``execute.QUIET_DASK``); the memory monitor and the heartbeats kept."""
    for callbacks in client.run(lambda dask_worker: sorted(dask_worker.periodic_callbacks)).values():
        assert "profile" not in callbacks and "memory_monitor" in callbacks and "heartbeat" in callbacks
    assert client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.periodic_callbacks["tick"].callback_time) == 1000


@pytest.mark.parametrize("doc", ["README.md", "docs/studies.md"])
def test_the_documented_study_files_are_valid(doc):
    import pathlib
    import re
    import tomllib

    text = (pathlib.Path(__file__).resolve().parents[1] / doc).read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert blocks
    for block in blocks:
        st = study_from_dict(tomllib.loads(block))
        assert st.n_runs >= 1


def test_jax_chunk_metrics_from_the_compiled_loop_match_the_numpy_results():
    """The JAX engine's study path (per-sample series inside the compiled loop, metrics over
    all runs at once, no trajectories) against the numpy engine's (full results, run_metrics),
    with a run that stops on a contact."""
    pytest.importorskip("jax")
    doc = _doc(runs=4, t_end=1.0, chunk=4, vary=[], perturb={"positions": 0.02, "velocities": 1.0})
    # agent 6 starts 0.54 m from agent 4 (bodies 0.09 m apart), moving towards it: contacts in some runs
    doc["scenario"]["initial"] = {"positions": [[-6, 5], [-7, 3], [-5, 3], [-7, 2], [-6, 1], [-6.8, 1.5]],
                                  "velocities": [[0, 0]] * 5 + [[-1, 2]]}
    doc["scenario"]["simulation"]["collision_distance"] = 0.08      # between the bodies (0.09 m at the start)
    jx = study_from_dict({**doc, "execution": {"engine": "jax", "chunk_size": 4}})
    npy = study_from_dict(doc)
    a, b = run_chunk(npy, 0).to_pandas(), run_chunk(jx, 0).to_pandas()
    assert list(a["status"]) == list(b["status"]) and list(a["outcome"]) == list(b["outcome"])
    assert "collision" in set(a["status"])
    assert list(a["min_pair_agents"]) == list(b["min_pair_agents"])
    for col in ("final_max_abs_distance_error", "shape_error", "convergence_time", "min_pair_distance",
                "min_pair_time", "peak_command", "final_energy"):
        np.testing.assert_allclose(b[col], a[col], rtol=1e-6, atol=1e-8, err_msg=col)
    np.testing.assert_array_equal(b["nsteps"], a["nsteps"])
    # each row of the batched columns is what the per-run functions give for that run
    from formatrix.simulation.problem import min_pair_distance

    edge_set = [set(ed) for ed in G1_EDGES.tolist()]
    for table in (a, b):
        for _, row in table[table["status"] != "invalid"].iterrows():
            final = np.reshape(row["final_positions"], (6, 2))
            se, me = shape_errors(final, SHAPE)
            _, i, j = min_pair_distance(final)
            adjacent = {i, j} in edge_set if row["status"] == "collision" else None
            assert row["outcome"] == classify(row["status"], row["final_max_abs_distance_error"], se, me, adjacent)
            np.testing.assert_allclose([row["shape_error"], row["mirror_shape_error"]], [se, me], rtol=1e-12)
            if row["status"] == "collision":
                assert row["min_pair_agents"] == f"{i + 1}-{j + 1}"
    # the tolerance is data of the observer, an argument of the compiled program: no new compile
    from formatrix.engines.jax_engine import compile_time

    before = compile_time()
    tol = 1.5 * float(np.min(a["final_max_abs_distance_error"]))    # a run ends within it
    loose = {"outcome": {"distance_tolerance": tol, "fold_tolerance": max(tol, 0.25)}}
    c = run_chunk(study_from_dict({**doc, **loose, "execution": {"engine": "jax", "chunk_size": 4}}), 0).to_pandas()
    assert compile_time() == before
    d = run_chunk(study_from_dict({**doc, **loose}), 0).to_pandas()
    np.testing.assert_allclose(c["convergence_time"], d["convergence_time"], rtol=1e-6, atol=1e-8)
    assert np.isfinite(c["convergence_time"]).any() and not np.allclose(c["convergence_time"], b["convergence_time"],
                                                                        equal_nan=True)
    np.testing.assert_array_equal(c["peak_command"], b["peak_command"])


def test_shape_errors_of_a_stack_are_those_of_each_run():
    """The stacked SVD (every run of a chunk at once) gives each run's own Kabsch errors."""
    rng = np.random.default_rng(5)
    r = SHAPE[None] + rng.normal(0.0, 0.5, (7,) + np.shape(SHAPE))
    r[3] = SHAPE * [1, -1]                                     # one mirror image
    se, me = shape_errors(r, SHAPE)
    one = np.array([shape_errors(x, SHAPE) for x in r])
    np.testing.assert_allclose(np.c_[se, me], one, rtol=1e-12, atol=1e-15)
    assert me[3] < 1e-12 < se[3]


def test_peak_command_of_point_masses_is_the_largest_force_on_an_agent():
    """``peak_command`` for point masses: the largest |u_i| [N] of ``ClosedLoop.commands`` over
    the samples, each sample evaluated on its own here (the dataset-based rule it replaced added
    the per-edge ECB forces (time, edge) to nu (time, agent, axis) and failed to broadcast)."""
    import formatrix as fx
    from formatrix.batch import flat_states

    sc = fx.load_scenario("four-robots", overrides={"simulation": {"t_end": 0.3, "rtol": 1e-6, "atol": 1e-8}})
    cl = sc.problem.closed_loop
    res = fx.simulate(sc.problem)
    row = run_metrics(res, closed_loop=cl)
    forces = [np.linalg.norm(cl.commands(float(t), y), axis=-1).max() for t, y in zip(res.t, flat_states(cl.layout, res))]
    assert row["peak_command"] == pytest.approx(max(forces), rel=1e-12)
    assert row["final_max_abs_distance_error"] == pytest.approx(np.abs(res.distance_errors[-1]).max(), rel=1e-12)


def test_peak_command_of_a_sampled_controller_is_what_the_robots_held():
    """A study of a sampled controller ([scenario.deployment]) runs on the numpy engine; its peak
    command is the largest force the robots held (the sampled, delayed commands)."""
    import formatrix as fx

    doc = {"agents": {"count": 3, "model": "point_mass", "mass": 1.0},
           "initial": {"positions": [[0, 0], [1.6, 0], [0.9, 1.5]]}, "graph": {"edges": [[1, 2], [2, 3], [1, 3]]},
           "ecb": {"mu": 2.0, "damping": 1.0, "z_star": 1.0}, "deployment": {"rate": 20.0, "delay": 0.01},
           "simulation": {"t_end": 0.4, "output_dt": 0.05, "rtol": 1e-6, "atol": 1e-8}}
    st = study_from_dict({"runs": 1, "scenario": doc})
    assert st.engine == "numpy"
    row = run_chunk(st, 0).to_pylist()[0]
    u = fx.simulate(st.base_scenario()).dataset["sampled_commands"].values
    assert row["peak_command"] == pytest.approx(np.max(np.linalg.norm(u, axis=-1)), rel=1e-12)


def test_the_table_observes_the_integrators_accepted_points():
    """``peak_command`` is the largest command and ``convergence_time`` the first point after
    which max |zt| stays within the tolerance, over the numpy step loop's accepted points
    (t = 0 and every step end, ``simulate(step_points=...)``), not over the output samples."""
    from formatrix.simulation.solvers import simulate

    doc = {"runs": 1, "scenario": {"extends": "four-robots", "simulation": {"t_end": 0.4, "output_dt": 0.1,
                                                                            "rtol": 1e-6, "atol": 1e-8}},
           "execution": {"engine": "numpy"}}
    tol = 1.2                                      # max |zt| falls from 1.35 m to 1.01 m in 0.4 s
    st = study_from_dict({**doc, "outcome": {"distance_tolerance": tol, "fold_tolerance": tol}})
    row = run_chunk(st, 0).to_pylist()[0]
    problem = st.base_scenario().problem
    cl, points = problem.closed_loop, []
    res = simulate(problem, step_points=points)
    t = np.r_[0.0, [p[0] for p in points]]
    Y = np.vstack([problem.y0()] + [p[1] for p in points])
    assert len(t) == row["nsteps"] + 1 and len(t) != len(res.t) and t[-1] == pytest.approx(0.4)
    forces = np.linalg.norm(cl.commands(t, Y), axis=-1).max(axis=-1)
    assert row["peak_command"] == pytest.approx(forces.max(), rel=1e-12)
    zt = [fx.distances(r, cl.graph.edges) - cl.formation.z_star for r in cl.layout.unpack(Y)[0]]
    worst = np.abs(zt).max(axis=-1)
    assert row["convergence_time"] == convergence_time(t, worst, tol)
    assert 0 < row["convergence_time"] < 0.4 and row["convergence_time"] not in res.t      # a step point
