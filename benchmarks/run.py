"""formatrix benchmarks: every figure of docs/performance.md, measured side by side in one run.

    python benchmarks/run.py            # everything (about 6-10 minutes on 2 cores)
    python benchmarks/run.py --quick    # fewer repeats, a 2,000-run batch
    python benchmarks/run.py --only single,latency

Prints a table and writes benchmarks/results.json (machine, versions, every timing, the
ratios). Times are medians of repeated runs (wall clock, ``time.perf_counter``); compilation
is reported apart. Nothing here is asserted: the tests check correctness, this measures.

Rows
----
single     paper-leader, 80 s, rtol 1e-6 / atol 1e-9: the literal dense baseline, python-control,
           the numpy engine, the JAX engine (after compilation), and their trajectory agreement.
batch      10,000 perturbed starts of paper-leader (positions + N(0, 0.3^2) m, velocities +
           N(0, 0.1^2) m/s, seed 2024): the JAX batch against the numpy engine looped over a
           subset (scaled to all runs) and the literal baseline's time per run, beside the
           per-run arithmetic floor (rhs per run x flops and transcendentals per rhs / the
           machine's rates; `arithmetic_floor`).
rhs60k     one right-hand-side evaluation, n = 60,000 point masses on a triangular lattice
           (about 180,000 edges), position control: the numpy engine's rhs (the whole rhs in the
           fused numba kernels when numba is installed), the same rhs unfused, the formation
           law's forces alone (fused), each fused pass alone, and JAX, against the memory-bandwidth
           bound (bytes the evaluation must move at least: the state in, dy/dt out and the edge
           list as int32 / bandwidth of a 1 GiB array copy) and against the bound that also counts
           the model's per-edge and per-agent parameter arrays, measured alternately in one
           process (minima).
run100k    a whole run, n = 100,000, position control, 10 s, in a subprocess: wall time and
           peak RSS (resource.getrusage); JAX, the numpy engine, and the numpy engine unfused.
latency    torques from a measured state, 6-robot paper team: the controller alone per call
           (ClosedLoop.commands, AOT-compiled with JAX, and with numpy).
solvers    the DOP853 loop against diffrax's Dopri8 + PIDController over 256 runs: throughput,
           compile time, steps (why DOP853 is the JAX default).
sweep      how cost grows with n (rhs, numpy fused and unfused, JAX) up to 10^6 agents (the largest
           in a subprocess, with peak RSS per agent for one rhs and a short run) and with the
           number of runs (JAX batch, 256 to 4,096 runs).
batch100k  (not in the default list: many minutes; 4,096 runs took 189 s on a loaded machine) JAX batches of
           paper-leader runs up to 10^5 runs, 5 s each: wall time against runs.
c_latency  the exported C controller (formatrix export-c, cc -O2) per call for the 6-robot paper teams,
           beside the JAX and numpy controllers in the same run (benchmarks/c_latency.py).
stiff      the stiff team of issue 17 (paper-leader, mu = 1e5 N, damping = 1e4 N s/m, 5 s): the
           default method = "auto" (the stiffness estimate picks Radau) against DOP853, one run each.
study      a study of paper-leader (perturbed starts) on a LocalCluster of 1 and 2 worker processes
           against simulate_batch on the same runs: the 1 -> 2 scaling and the machinery's
           overhead (benchmarks/study.py); with JAX the overhead on 256 runs in chunks of 32 and
           at a study's usual size, 2,048 runs in the default chunks of 256.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
# compile times are measured, not loaded from the persistent cache (child processes inherit this)
os.environ.setdefault("FORMATRIX_JAX_CACHE", "off")

import numpy as np  # noqa: E402

import formatrix as fx  # noqa: E402
from c_latency import bench_c_latency  # noqa: E402
from study import bench_study  # noqa: E402

TOL = {"simulation": {"rtol": 1e-6, "atol": 1e-9}}
SEED = 2024


# ---------------------------------------------------------------------------- helpers
def median_time(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def machine():
    info = {"python": platform.python_version(), "platform": platform.platform(), "cores": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        info["cpu"] = platform.processor()
    try:
        with open("/proc/meminfo") as fh:
            kb = int(fh.readline().split()[1])
        info["memory_gib"] = round(kb / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    versions = {}
    for mod in ("numpy", "scipy", "xarray", "jax", "jaxlib", "diffrax", "equinox", "control", "formatrix"):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - not installed
            versions[mod] = None
    info["versions"] = versions
    try:
        from formatrix.engines import jax_engine  # noqa: F401
        import jax

        info["jax_devices"] = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001
        info["jax_devices"] = None
    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "XLA_FLAGS", "FORMATRIX_JAX_CPU_DEVICES"):
        if os.environ.get(var):
            info.setdefault("environment", {})[var] = os.environ[var]
    return info


def have_jax():
    try:
        from formatrix.engines import jax_engine  # noqa: F401
    except ImportError:
        return False
    return True


def state_of(res):
    """The flat state samples of a Result, (n_t, size)."""
    parts = [res.positions.reshape(res.t.size, -1), res.velocities.reshape(res.t.size, -1)]
    if "angles" in res.dataset:
        parts += [res.angles, res.dataset["angular_velocities"].values]
    return np.concatenate(parts, axis=1)


# ---------------------------------------------------------------------------- rows
def bench_single(repeats, out):
    from literal import run_literal, run_python_control

    sc = fx.load_scenario("paper-leader", overrides=TOL)
    p = sc.problem
    n = p.closed_loop.graph.n
    row = {"scenario": "paper-leader", "t_end_s": p.t_end, "rtol": p.solver.rtol, "atol": p.solver.atol}
    lit_t, lit_times, (_, tl, Yl, nfev) = median_time(lambda: run_literal(p), repeats)
    row["literal_s"], row["literal_nfev"], row["literal_runs_s"] = lit_t, nfev, lit_times
    try:
        ct_t, _, (_, tc, Yc) = median_time(lambda: run_python_control(p), 1)
        row["python_control_s"] = ct_t
        row["python_control_vs_literal_m"] = float(np.max(np.abs(Yc[:, :2 * n] - Yl[:, :2 * n])))
    except ImportError:
        row["python_control_s"] = None
    np_t, _, rn = median_time(lambda: fx.simulate(sc), repeats)
    row["numpy_s"] = np_t
    row["numpy_vs_literal_m"] = float(np.max(np.abs(state_of(rn)[:, :2 * n] - Yl[:, :2 * n])))
    row["numpy_nfev"] = rn.solver_stats["nfev"]
    if have_jax():
        from formatrix.engines import jax_engine as je

        t0 = time.perf_counter()
        first = fx.simulate(sc, engine="jax")
        row["jax_first_call_s"] = time.perf_counter() - t0
        row["jax_compile_s"] = first.solver_stats["compile_time_s"]
        jx_t, jx_times, rj = median_time(lambda: fx.simulate(sc, engine="jax"), 3 * repeats)
        row["jax_s"], row["jax_runs_s"] = jx_t, jx_times
        row["jax_integration_s"] = rj.solver_stats["wall_time_s"]
        row["jax_vs_literal_m"] = float(np.max(np.abs(state_of(rj)[:, :2 * n] - Yl[:, :2 * n])))
        row["jax_vs_numpy_m"] = float(np.max(np.abs(rj.positions - rn.positions)))
        row["speedup_jax_vs_literal"] = lit_t / jx_t
        try:   # diffrax's own Dopri8 (PIDController) on the same problem, for the record
            je.simulate(p, method="Dopri8")
            dx_t, _, rd = median_time(lambda: je.simulate(p, method="Dopri8"), 3)
            row["jax_diffrax_dopri8_s"] = dx_t
            row["jax_diffrax_dopri8_steps"] = rd.solver_stats["nsteps"]
            row["jax_diffrax_dopri8_vs_literal_m"] = float(np.max(np.abs(state_of(rd)[:, :2 * n] - Yl[:, :2 * n])))
        except Exception as exc:  # noqa: BLE001 - optional comparison
            row["jax_diffrax_dopri8_error"] = repr(exc)
        del je
    row["speedup_numpy_vs_literal"] = lit_t / np_t
    out["single"] = row
    return row


#: The batch benchmarks' perturbed starts (N(0, 0.3^2) m) keep the agents' centres apart, as they were
#: measured before robots had bodies: points (radius 0), so the workload stays comparable.
POINTS = {**TOL, "agents": {"radius": 0.0}}


def perturbed(p, N, seed=SEED):
    rng = np.random.default_rng(seed)
    ini = p.initial
    n = p.closed_loop.graph.n
    return {"positions": ini.positions + 0.3 * rng.standard_normal((N, n, 2)),
            "velocities": ini.velocities + 0.1 * rng.standard_normal((N, n, 2))}


def flat_starts(p, ics, k):
    """The first ``k`` perturbed starts as flat states (k, size), headings and turn rates as in ``p``."""
    ini = p.initial
    return np.stack([dataclasses.replace(p, initial=dataclasses.replace(ini, positions=ics["positions"][q],
                                                                        velocities=ics["velocities"][q])).y0()
                     for q in range(k)])


#: Transcendental operations the floor counts at the rate of a sine, as XLA names them in an optimized HLO
#: module (square roots and divisions are flops).
TRIG = ("sine", "cosine", "tan", "atan2", "exponential", "exponential-minus-one", "log", "log-plus-one", "power",
        "tanh")
_HLO_OP = re.compile(r"= [a-z]\d+\[([\d,]*)\]\S* ([a-z0-9-]+)\(")


def trig_elements(hlo_text):
    """Elements computed by the TRIG operations of an optimized HLO module (its text: every
    instruction once, fused computations included), after XLA's common-subexpression elimination:
    what the compiled program evaluates, not what the traced laws wrote (the omni bases' headings
    appear in both the inverse dynamics and the plant; XLA computes their sines and cosines once)."""
    total = 0
    for dims, op in _HLO_OP.findall(hlo_text):
        if op in TRIG:
            total += int(np.prod([int(x) for x in dims.split(",") if x])) if dims else 1
    return total


def trig_rate(width=64, rows=6, iterations=20_000):
    """Sines and cosines per second of process CPU time, on the layout the batched loop evaluates them:
    a (rows, width) float64 array with the runs as its contiguous minor axis (one device's slots), in
    cache, inside a compiled loop; the cost of the same loop with a multiply-add instead subtracted."""
    import jax
    import jax.numpy as jnp

    y0 = jnp.asarray(np.random.default_rng(0).uniform(-3.0, 3.0, (rows, width)))

    def loop(op):
        return jax.jit(lambda y: jax.lax.fori_loop(0, iterations, lambda i, y: op(y), y))

    trig = loop(lambda y: jnp.sin(y) + jnp.cos(y))           # two transcendentals per element (|y| <= 1.5)
    plain = loop(lambda y: 0.5 * y + 0.25)                    # the loop and an add alone (bounded too)

    def cpu(fn):
        fn(y0).block_until_ready()
        best = np.inf
        for _ in range(5):
            c0 = time.process_time()
            fn(y0).block_until_ready()
            best = min(best, time.process_time() - c0)
        return best

    return 2 * rows * width * iterations / max(cpu(trig) - cpu(plain), 1e-9)


def arithmetic_floor(p, Y0):
    """The per-run arithmetic floor of a batch: rhs per run x (flops / flop rate + trigonometric
    functions / their rate). Flops of one right-hand side: XLA's cost analysis of the compiled
    one-run ``ClosedLoop.rhs``; its sines, cosines and arctangents (elements): counted in the same
    compiled program's HLO (after XLA's common-subexpression elimination: each heading's sine and
    cosine once, though the inverse dynamics and the plant both write them); rhs per run: scipy's
    count (12 per attempted DOP853 step, 3 per accepted one, 2 to start; the loop evaluates 15 per
    attempt) over ``Y0``'s runs; the machine's rates: a 3,000 x 3,000 float64 matrix product
    (numpy's BLAS), and XLA's float64 sine and cosine on the batched loop's layout (a (6, 64)
    array, the runs contiguous, in cache, in a compiled loop: :func:`trig_rate`; over 2^24 floats
    in memory it is 4-5x slower, bound by the memory traffic, which the session-6 floor measured),
    each per second of process CPU time (so that other load on the shared machine does not lower
    them) times the cores. A lower bound: the stage sums, the error norm, the dense output and the
    contact checks add arithmetic of their own."""
    import jax
    import jax.numpy as jnp
    from formatrix.engines import jax_engine as je

    args = (p.closed_loop, jnp.asarray(je._centre_contact(p)))
    compiled = jax.jit(je._runs).lower(args, 0.0, jnp.asarray(p.y0())).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost["flops"])
    trans = float(trig_elements(compiled.as_text()))
    traced = sum(int(np.prod(v.aval.shape)) for e in _eqns(jax.make_jaxpr(je._runs)(args, 0.0, jnp.asarray(p.y0())).jaxpr)
                 if e.primitive.name in ("sin", "cos", "tan", "atan2", "exp", "expm1", "log", "log1p", "pow", "tanh")
                 for v in e.outvars)

    def cpu_time(fn):
        c0 = time.process_time()
        fn()
        return time.process_time() - c0

    rng = np.random.default_rng(0)
    a = rng.standard_normal((3000, 3000))
    t_mm = min(cpu_time(lambda: a @ a) for _ in range(5))
    nfev = float(np.mean(je.simulate_many(p, Y0)["nfev"]))
    cores = os.cpu_count() or 1
    flop_rate, trans_rate = 2 * 3000**3 / t_mm * cores, trig_rate() * cores
    return {"rhs_flops": flops, "rhs_trig": trans, "rhs_trig_traced": traced, "rhs_per_run": nfev,
            "runs_counted": len(Y0), "cores": cores, "flop_rate_GFLOPs": flop_rate / 1e9,
            "trig_rate_G_per_s": trans_rate / 1e9,
            "floor_ms_per_run": nfev * (flops / flop_rate + trans / trans_rate) * 1e3}


def _eqns(jaxpr):
    """Every equation of a jaxpr, nested calls entered."""
    for e in jaxpr.eqns:
        inner = next((e.params[k] for k in ("jaxpr", "call_jaxpr", "fun_jaxpr") if k in e.params), None)
        if inner is not None:
            yield from _eqns(getattr(inner, "jaxpr", inner))
        else:
            yield e


def bench_batch(N, subset, out):
    sc = fx.load_scenario("paper-leader", overrides=POINTS)
    p = sc.problem
    ics = perturbed(p, N)
    row = {"runs": N, "t_end_s": p.t_end, "rtol": p.solver.rtol, "atol": p.solver.atol, "seed": SEED,
           "load_average_1min": os.getloadavg()[0]}
    sub = {k: v[:subset] for k, v in ics.items()}
    t0 = time.perf_counter()
    loop = fx.simulate_batch(sc, sub)
    loop_t = time.perf_counter() - t0
    row["numpy_loop_subset_runs"] = subset
    row["numpy_loop_subset_s"] = loop_t
    row["numpy_loop_estimated_s"] = loop_t / subset * N
    if have_jax():
        fx.simulate_batch(sc, {k: v[:4] for k, v in ics.items()}, engine="jax", t_end=1.0)   # warm JAX itself
        t0, c0 = time.perf_counter(), os.times()
        b = fx.simulate_batch(sc, ics, engine="jax")
        total, c1 = time.perf_counter() - t0, os.times()
        row["jax_total_s"] = total
        row["jax_cpu_s"] = (c1.user + c1.system) - (c0.user + c0.system)     # compile included
        row["jax_compile_s"] = b.compile_time_s
        row["jax_after_compile_s"] = total - b.compile_time_s
        row["jax_ms_per_run"] = row["jax_after_compile_s"] / N * 1e3
        row["status_counts"] = b.status_counts()
        row["speedup_vs_numpy_loop"] = row["numpy_loop_estimated_s"] / row["jax_after_compile_s"]
        lit = (out.get("single") or {}).get("literal_s")
        if lit is None:             # `--only batch`: one literal run of the nominal scenario
            from literal import run_literal

            lit = median_time(lambda: run_literal(fx.load_scenario("paper-leader", overrides=TOL).problem), 1)[0]
        row["literal_s"] = lit
        row["speedup_vs_literal"] = lit / (row["jax_after_compile_s"] / N)
        floor = arithmetic_floor(p, flat_starts(p, ics, 256))
        row["floor"] = floor
        row["floor_ms_per_run"] = floor["floor_ms_per_run"]
        row["jax_vs_floor"] = row["jax_ms_per_run"] / floor["floor_ms_per_run"]
        # the subset agrees run by run with the numpy loop
        agree = [abs(a["min_pair_distance"] - c["min_pair_distance"]) for a, c in zip(loop.summaries, b.summaries[:subset])]
        row["subset_max_min_pair_diff_m"] = float(max(agree))
        row["subset_max_final_position_diff_m"] = float(np.max(np.abs(loop.final["positions"] - b.final["positions"][:subset])))
        row["mean_steps"] = float(np.mean([s["solver"]["nsteps"] for s in b.summaries]))
    out["batch"] = row
    return row


def lattice_problem(rows, cols, t_end=10.0, output_dt=0.5):
    return fx.load_scenario("lattice-position", overrides={
        "agents": {"count": rows * cols}, "shape": {"rows": rows, "cols": cols},
        "simulation": {"t_end": t_end, "output_dt": output_dt}}).problem


def copy_bandwidth():
    """Bytes per second of a 1 GiB array copy (read + write counted), best of 5."""
    a = np.ones(2**27)
    b = np.ones_like(a)
    best = min(median_time(lambda: np.copyto(b, a), 1)[0] for _ in range(5))
    return 2 * a.nbytes / best


def rhs_bytes(p):
    """Bytes one evaluation must move at least (read the state, write dy/dt, read the edge list as int32)."""
    cl = p.closed_loop
    size = cl.layout.size
    return 8 * size * 2 + 4 * 2 * cl.graph.m


def loadavg():
    """The 1-minute load average (the machine is shared: figures are noisy when it is high)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def rhs_calls(p, jax_ok):
    """The right-hand sides to time, as zero-argument callables: ``numpy`` (ClosedLoop.rhs, the
    numpy engine's: the fused kernel for large graphs when numba is installed), ``numpy_unfused``
    (the same model through ``_step``, which evaluates every edge quantity: the unfused law),
    ``kernel`` (the formation law's forces alone, fused) and ``jax`` (jit of the vector field)."""
    cl = p.closed_loop
    y = p.y0()
    r, v, *_ = cl.layout.unpack(y)
    calls = {"numpy": lambda: cl.rhs(0.3, y), "numpy_unfused": lambda: cl._step(0.3, y)["ydot"]}
    if cl.formation.evaluate(r, v, forces_only=True).keys() == {"u"}:       # the kernel serves (and is compiled)
        calls["kernel"] = lambda: cl.formation.evaluate(r, v, forces_only=True)
    if jax_ok:
        import jax
        import jax.numpy as jnp

        from formatrix.engines import jax_engine as je

        f = jax.jit(je.vector_field)             # the closed loop itself is the compiled program's argument
        yj = jnp.asarray(y)
        f(cl, 0.3, yj).block_until_ready()
        calls["jax"] = lambda: f(cl, 0.3, yj).block_until_ready()
    for fn in calls.values():
        fn()
    return calls


def alternate_minima(calls, rounds, per_round):
    """Minimum wall time of each callable, the callables taking turns ``rounds`` times (a loaded
    machine slows whatever runs while it is busy: turns and minima compare like with like)."""
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(rounds):
        for name, fn in calls.items():
            for _ in range(per_round):
                t0 = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t0)
    return best


def rhs_times(p, repeats, jax_ok):
    calls = rhs_calls(p, jax_ok)
    return alternate_minima(calls, max(2, repeats // 2), 3)


def fused_pass_calls(p):
    """The fused rhs's passes alone, as zero-argument callables (empty without numba or below its
    threshold): ``edges`` (each edge once: length, rate, force law, w = (f / z) e), ``norm`` (the
    sliding term's sum of lambda^2) and ``tail`` (w gathered onto the agents, position control,
    F / m, dy/dt), ``edges_1thread``, and ``edges_norm``, the rhs's first parallel region (the
    edges and the norm, chunk by chunk: the rhs is ``edges_norm`` then ``tail``); with the bytes
    each moves at least (the edges': r, v gathered once, heads and tails, the per-edge parameter
    arrays, w written)."""
    import formatrix._backend as be

    cl = p.closed_loop
    if cl._fused_rhs is None:
        return {}, {}
    import numba

    fo, ext = cl.formation, cl.external
    n, d, m = cl.graph.n, cl.plant.d, cl.graph.m
    f = fo.fused_edges
    y = p.y0()
    cl.rhs(0.3, y)                                          # compiles; the scratch arrays exist
    k = n * d
    r, v = y[:k].reshape(n, d), y[k:].reshape(n, d)
    laws = cl._fused_rhs[0]
    _, edges, _, agent_force, _, _ = be._edge_kernels(type(fo.coupling).force_law, fo.effort, len(f["params"]), d)
    _, norm, tail, _ = be._agent_kernels(type(ext).target_law, type(ext).sliding_variable, type(ext).command,
                                      cl.plant.fused_acceleration, agent_force, d)
    _, first = be._rhs_kernel(laws, len(f["params"]), d)
    params = tuple(f["params"]) + (0.0,) * (4 - len(f["params"]))
    pos, fr, out = ext.fused_terms, ext.frame_values(0.3), np.empty(2 * k)
    q = [pos[key] for key in ("m2", "KP", "KD", "cp", "cd")]
    masses = be.uniform_or_array(cl.plant.masses, n)
    edge_args = (r, v, f["heads"], f["tails"], f["z_star"], f["damping"], *params, f["w"])

    def one_thread():
        t = numba.get_num_threads()
        numba.set_num_threads(1)
        try:
            edges(*edge_args)
        finally:
            numba.set_num_threads(t)

    calls = {"edges": lambda: edges(*edge_args),
             "edges_1thread": one_thread,
             "norm": lambda: norm(r, v, pos["S"], fr, pos["cp"], pos["cd"]),
             "tail": lambda: tail(r, v, *f["incidence"], f["w"], out, masses, pos["S"], fr, 0.3, *q),
             "edges_norm": lambda: first(*edge_args, pos["S"], fr, pos["cp"], pos["cd"])}
    arrays = lambda *xs: sum(8 * np.size(x) for x in xs if isinstance(x, np.ndarray))   # noqa: E731
    ints = lambda *xs: sum(4 * np.size(x) for x in xs)       # noqa: E731
    moved = {"edges": 8 * 2 * k + 4 * 2 * m + arrays(*{id(x): x for x in (f["z_star"], f["damping"], *f["params"])}.values())
             + 8 * d * m,
             "norm": 8 * 2 * k + arrays(pos["S"], pos["cp"], pos["cd"]),
             "tail": 8 * 2 * k + ints(*f["incidence"]) + 8 * d * m + 8 * 2 * k + arrays(masses, pos["S"], *q)}
    return calls, moved


def bench_rhs60k(repeats, out):
    p = lattice_problem(200, 300)
    g = p.closed_loop.graph
    nbytes = rhs_bytes(p)
    load0 = loadavg()
    calls = rhs_calls(p, have_jax())
    parts, moved = fused_pass_calls(p)
    calls.update({"pass_" + k: fn for k, fn in parts.items()})
    cl = p.closed_loop
    fused = cl._fused_call if parts else None
    if fused is not None:       # the rhs's pieces outside the two regions, timed in the same turns
        call, frame_values = fused
        y, frame = p.y0(), frame_values(0.3)
        calls["part_frame_values"] = lambda: frame_values(0.3)
        calls["part_fused_call"] = lambda: call(y, frame)
    a = np.ones(2**27)
    b = np.ones_like(a)
    calls["copy_1GiB"] = lambda: np.copyto(b, a)       # the bandwidth, taking turns with the kernels
    best = alternate_minima(calls, max(4, repeats), 3)
    bw = 2 * a.nbytes / best.pop("copy_1GiB")
    del a, b
    bound = nbytes / bw
    # the parameters the law reads as per-edge / per-agent arrays (z*, mu, b; VRS, masses, gains, Q)
    param_bytes = 8 * (3 * g.m + 2 * g.n * 6 + g.n)
    t_np, t_jx, t_k = best["numpy"], best.get("jax"), best.get("kernel")
    # the kernel alone must at least read r, v (n, d), the edge list (int32) and z*, b, mu, and write u (n, d)
    kernel_bytes = 8 * 3 * g.n * 2 + 4 * 2 * g.m + 8 * 3 * g.m
    import formatrix._backend as be

    try:
        import numba

        threads = numba.get_num_threads()
    except ImportError:
        threads = None
    row = {"n": g.n, "m": g.m, "copy_bandwidth_GBps": bw / 1e9, "bytes_min": nbytes, "bound_s": bound,
           "bytes_with_parameters": nbytes + param_bytes, "bound_with_parameters_s": (nbytes + param_bytes) / bw,
           "numpy_s": t_np, "numpy_over_bound": t_np / bound, "numpy_unfused_s": best["numpy_unfused"],
           "numpy_unfused_over_bound": best["numpy_unfused"] / bound,
           "kernel_s": t_k, "kernel_bytes_min": kernel_bytes, "kernel_over_its_bound": None if t_k is None else t_k / (kernel_bytes / bw),
           "kernel_over_bound": None if t_k is None else t_k / bound, "numba_threads": threads,
           "fused_edges_threshold": be.FUSED_EDGES, "jax_s": t_jx,
           "jax_over_bound": None if t_jx is None else t_jx / bound,
           "jax_over_bound_with_parameters": None if t_jx is None else t_jx / ((nbytes + param_bytes) / bw),
           "load_average_1min": [load0, loadavg()]}
    # added keys: the ratios against the bound that counts the parameter arrays too, and the
    # fused rhs's passes alone (what each moves at least, its time, the bandwidth that makes)
    row["numpy_over_bound_with_parameters"] = t_np / ((nbytes + param_bytes) / bw)
    row["edge_list_in_bytes_min"] = 4 * 2 * g.m
    if parts:
        row["fused_passes_s"] = {k: best["pass_" + k] for k in parts}
        row["fused_passes_bytes_min"] = moved
        row["fused_passes_GBps"] = {k: moved[k] / best["pass_" + k] / 1e9 for k in moved}
        row["fused_passes_sum_s"] = sum(best["pass_" + k] for k in moved)
        row["edge_pass_ns_per_edge_one_thread"] = best["pass_edges_1thread"] / g.m * 1e9
        row["fused_bytes_moved"] = sum(moved.values())
        row["numpy_over_fused_bytes_moved_bound"] = t_np / (sum(moved.values()) / bw)
        # the rhs's two parallel regions (edges and norm chunk by chunk, then tail) and the edge
        # pass per edge on both threads
        row["fused_regions_s"] = {k: best["pass_" + k] for k in ("edges_norm", "tail")}
        row["fused_regions_sum_s"] = sum(row["fused_regions_s"].values())
        row["edge_pass_ns_per_edge"] = best["pass_edges"] / g.m * 1e9
        row["rhs_outside_regions_s"] = t_np - row["fused_regions_sum_s"]
    if fused is not None:
        # what the numpy rhs spends outside the regions, by piece (minima, so roughly): the frame's
        # reference at t (frame_values, alone), the kernel call with the frame given less its two
        # regions (allocation, lock, dispatch, the sliding gain), and ClosedLoop.rhs less both
        # (its checks, and frame_values in the rhs's own cache state rather than alone)
        t_call, t_frame = best["part_fused_call"], best["part_frame_values"]
        row["fused_call_s"] = t_call
        row["rhs_outside_parts_s"] = {"frame_values_alone": t_frame,
                                      "kernel_call_less_regions": t_call - row.get("fused_regions_sum_s", 0.0),
                                      "rhs_less_kernel_call": t_np - t_call}
    out["rhs60k"] = row
    return row


def bench_run100k(engine, out):
    cmd = [sys.executable, os.path.abspath(__file__), "--child-run100k", engine]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    wall = time.perf_counter() - t0
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    row = json.loads(line[-1]) if line else {"error": proc.stderr[-2000:]}
    row["subprocess_wall_s"] = wall
    out.setdefault("run100k", {})[engine] = row
    return row


def child_run100k(engine):
    if engine == "numpy-unfused":            # the numpy engine without the fused kernel (before it)
        import formatrix._backend as be

        be.FUSED_EDGES = 0
    t0 = time.perf_counter()
    p = lattice_problem(250, 400)
    t1 = time.perf_counter()
    res = fx.simulate(p, engine=engine.split("-")[0])
    t2 = time.perf_counter()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024   # Linux: KiB
    # ru_maxrss keeps the parent's high-water mark across fork + exec on Linux (the row runs first,
    # while the parent is small); VmHWM is this process's own peak, read as a cross-check
    hwm = None
    try:
        with open("/proc/self/status") as fh:
            hwm = next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("VmHWM"))
    except (OSError, StopIteration):
        pass
    print(json.dumps({"engine": engine, "fused": engine == "numpy" and bool(p.closed_loop.formation._fused), "n": p.closed_loop.graph.n, "m": p.closed_loop.graph.m, "t_end_s": p.t_end,
                      "rtol": p.solver.rtol, "atol": p.solver.atol, "output_dt_s": p.solver.output_dt,
                      "build_s": t1 - t0, "simulate_s": t2 - t1, "total_s": t2 - t0, "status": res.status,
                      "nsteps": res.solver_stats["nsteps"], "nfev": res.solver_stats["nfev"],
                      "integration_s": res.solver_stats["wall_time_s"],
                      "compile_s": res.solver_stats.get("compile_time_s", 0.0), "peak_rss_bytes": rss,
                      "vm_hwm_bytes": hwm}))


def bench_latency(out):
    """The controller alone, measured in a fresh process (as a control loop runs it: JAX's CPU
    client is set up for one-state calls before anything else uses it)."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child-latency", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    row = json.loads(line[-1]) if line else {"error": proc.stderr[-2000:]}
    out["latency"] = row
    return row


def child_latency():
    from formatrix.control import make_torque_law

    row = {}
    for name in ("paper-leader", "paper-position"):
        sc = fx.load_scenario(name)
        cl = sc.problem.closed_loop
        y = sc.problem.y0()
        r, v, phi, w, _ = cl.layout.unpack(y)
        q, qd = np.column_stack([r, phi]), np.column_stack([v, w])
        row[name] = {}
        for engine in ("jax", "numpy") if have_jax() else ("numpy",):
            law = make_torque_law(sc, engine=engine)
            calls = 5000 if engine == "jax" else 1000
            per = [median_time(lambda: [law(1.3, q, qd) for _ in range(calls)], 1)[0] / calls for _ in range(7)]
            err = float(np.max(np.abs(law(1.3, q, qd) - cl._step(1.3, y)["torques"])))
            key = "realtime_us" if engine == "jax" or not have_jax() else "realtime_numpy_us"
            row[name][key] = 1e6 * statistics.median(per)
            row[name]["max_abs_torque_diff_Nm" + ("" if key == "realtime_us" else "_numpy")] = err
        sim = [median_time(lambda: [cl._step(1.3, y)["torques"] for _ in range(500)], 1)[0] / 500 for _ in range(3)]
        row[name]["closed_loop_step_us"] = 1e6 * statistics.median(sim)
    print(json.dumps(row))


def bench_solvers(out, N=256):
    """The DOP853 loop against diffrax's Dopri8 (PIDController), both over N perturbed runs of
    paper-leader in one compiled program: throughput, compile time, steps."""
    import jax
    import jax.numpy as jnp

    from formatrix.engines import jax_engine as je

    sc = fx.load_scenario("paper-leader", overrides=POINTS)
    p = sc.problem
    ics = perturbed(p, N, seed=SEED + 2)
    lay = p.closed_loop.layout
    Y0 = np.array([lay.pack(ics["positions"][k], ics["velocities"][k], p.initial.angles, p.initial.angular_velocities)
                   for k in range(N)])
    row = {"runs": N}
    # DOP853: the engine's batch (compile apart)
    je._compiled.clear()
    t0 = time.perf_counter()
    res = je.simulate_many(p, Y0, chunk=N)
    row["dop853_first_s"] = time.perf_counter() - t0
    row["dop853_compile_s"] = res["compile_time_s"]
    t0 = time.perf_counter()
    res = je.simulate_many(p, Y0, chunk=N)
    row["dop853_s"] = time.perf_counter() - t0
    row["dop853_mean_steps"] = float(np.mean(res["nsteps"]))
    # diffrax Dopri8 vmapped over the same starts
    run = je._diffrax_jitted("Dopri8", True)
    grid = jnp.asarray(je.output_grid(p))
    many = jax.jit(jax.vmap(run.__wrapped__ if hasattr(run, "__wrapped__") else run,
                            in_axes=(None, 0, None, None, None, None)))
    args = ((p.closed_loop, jnp.asarray(float(p.collision_distance))), jnp.asarray(Y0), grid) + je._scalars(p)
    t0 = time.perf_counter()
    exe = many.lower(*args).compile()
    row["diffrax_compile_s"] = time.perf_counter() - t0
    jax.block_until_ready(exe(*args))
    t0 = time.perf_counter()
    c = jax.block_until_ready(exe(*args))
    row["diffrax_s"] = time.perf_counter() - t0
    row["diffrax_mean_steps"] = float(np.mean(np.asarray(c["accepted"])))
    row["dop853_speedup"] = row["diffrax_s"] / row["dop853_s"]
    out["solvers"] = row
    return row


def bench_stiff(out, t_end=5.0):
    """The stiff team with the default ``method = "auto"`` and with DOP853 named: wall time, steps,
    the method auto chose and why, and the largest position difference of the two runs."""
    sc = fx.load_scenario("paper-leader", overrides={"ecb": {"mu": 1e5, "damping": 1e4},
                                                     "simulation": {"t_end": t_end}})
    t0 = time.perf_counter()
    auto = fx.simulate(sc)
    t1 = time.perf_counter()
    dop = fx.simulate(sc, method="DOP853")
    t2 = time.perf_counter()
    row = {"t_end_s": t_end, "auto_s": t1 - t0, "auto_method": auto.solver_stats["method"],
           "auto_choice": auto.method_choice, "auto_nsteps": auto.solver_stats["nsteps"],
           "dop853_s": t2 - t1, "dop853_nsteps": dop.solver_stats["nsteps"],
           "speedup_auto_vs_dop853": (t2 - t1) / (t1 - t0),
           "max_position_difference_m": float(np.max(np.abs(auto.positions - dop.positions)))}
    out["stiff"] = row
    return row


def fit_exponent(xs, ys):
    xs, ys = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    return float(np.polyfit(xs, ys, 1)[0])


def bench_sweep(quick, out):
    jax_ok = have_jax()
    sizes = [(20, 25), (40, 50), (80, 100), (160, 200)] + ([] if quick else [(250, 400)])
    pts = []
    for rows, cols in sizes:
        p = lattice_problem(rows, cols)
        t = rhs_times(p, 5, jax_ok)
        pts.append({"n": rows * cols, "m": p.closed_loop.graph.m, "numpy_s": t["numpy"], "numpy_unfused_s": t["numpy_unfused"],
                    "jax_s": t.get("jax")})
    row = {"rhs_vs_n": pts, "load_average_1min": loadavg()}
    if not quick:     # 10^6 agents in a fresh process: its peak RSS is the team's
        big = child_json(["--child-million", "1"], timeout=1800)
        row["million"] = big
        if "numpy_s" in big:
            pts.append({k: big[k] for k in ("n", "m", "numpy_s", "numpy_unfused_s", "jax_s")})
    for key in ("numpy", "numpy_unfused", "jax"):
        if all(q.get(key + "_s") for q in pts[1:]):
            row[key + "_exponent"] = fit_exponent([q["n"] for q in pts[1:]], [q[key + "_s"] for q in pts[1:]])
    if jax_ok:
        sc = fx.load_scenario("paper-leader", overrides=POINTS)
        runs = [256, 1024] + ([] if quick else [4096])
        bt = []
        for N in runs:
            ics = perturbed(sc.problem, N, seed=SEED + 1)
            b = fx.simulate_batch(sc, ics, engine="jax", chunk=N)
            b = fx.simulate_batch(sc, ics, engine="jax", chunk=N) if b.compile_time_s > 0 else b
            bt.append({"runs": N, "s": b.wall_time_s - b.compile_time_s})
        row["batch_vs_runs"] = bt
        row["batch_exponent"] = fit_exponent([q["runs"] for q in bt], [q["s"] for q in bt])
    out["sweep"] = row
    return row


def child_json(args, timeout):
    """Run this script with ``args`` in a fresh process; its last JSON line."""
    proc = subprocess.run([sys.executable, os.path.abspath(__file__)] + args, capture_output=True, text=True,
                          timeout=timeout)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    return json.loads(line[-1]) if line else {"error": proc.stderr[-2000:]}


def _rss():
    """(current RSS, peak RSS) of this process [bytes] (VmRSS, VmHWM)."""
    with open("/proc/self/status") as fh:
        vals = {ln.split(":")[0]: int(ln.split()[1]) * 1024 for ln in fh if ln.startswith(("VmRSS", "VmHWM"))}
    return vals["VmRSS"], vals["VmHWM"]


def model_bytes(cl):
    """Bytes of the closed loop's arrays, split into per-agent and per-edge ones (first axis n or
    d n, or m), and those of the fused kernels' incidence and scratch (if built)."""
    import dataclasses

    n, m, d = cl.graph.n, cl.graph.m, cl.plant.d
    per = {"agent": 0, "edge": 0, "other": 0}
    seen = set()

    def walk(obj):
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            lead = obj.shape[0] if obj.ndim else 0
            kind = ("edge" if lead in (m, 2 * m) or (obj.ndim == 2 and obj.shape[1] == m) else
                    "agent" if lead in (n, d * n, n + 1) else "other")
            per[kind] += obj.nbytes
        elif dataclasses.is_dataclass(obj):
            for f in dataclasses.fields(obj):
                walk(getattr(obj, f.name, None))
            for v in vars(obj).values():     # cached properties (the kernel's incidence and table)
                walk(v)
        elif isinstance(obj, (tuple, list)):
            for v in obj:
                walk(v)
        elif isinstance(obj, dict):          # the fused kernels' edge data and scratch
            for v in obj.values():
                walk(v)
        elif hasattr(obj, "__dict__") and type(obj).__module__.startswith("formatrix"):
            for v in vars(obj).values():
                walk(v)

    walk(cl)
    return {"per_agent_bytes": per["agent"] / n, "per_edge_bytes": per["edge"] / m, "other_bytes": per["other"]}


def child_million():
    """10^6 agents (1,000 x 1,000 lattice, 2,997,001 edges): build, one rhs (numpy fused, unfused,
    JAX) and a short numpy-engine run, with the process's RSS after each."""
    row = {}
    base = _rss()[0]
    row["rss_after_import_bytes"] = base
    t0 = time.perf_counter()
    p = lattice_problem(1000, 1000, t_end=0.2, output_dt=0.1)
    row["build_s"] = time.perf_counter() - t0
    cl = p.closed_loop
    n, m = cl.graph.n, cl.graph.m
    row.update(n=n, m=m, rss_after_build_bytes=_rss()[0])
    print(json.dumps(row), flush=True)             # partial rows: a slow machine still leaves figures
    y = p.y0()
    t0 = time.perf_counter()
    cl.rhs(0.3, y)
    row["first_rhs_s"] = time.perf_counter() - t0          # the kernel's compilation and incidence included
    t = alternate_minima({"numpy": lambda: cl.rhs(0.3, y)}, 3, 1)
    row["numpy_s"] = t["numpy"]
    row["rss_after_rhs_bytes"], row["peak_rss_rhs_bytes"] = _rss()
    row["numpy_unfused_s"] = alternate_minima({"u": lambda: cl._step(0.3, y)["ydot"]}, 2, 1)["u"]
    row["peak_rss_unfused_rhs_bytes"] = _rss()[1]
    row.update(model_bytes(cl))
    print(json.dumps(row), flush=True)             # partial rows: a slow machine still leaves figures
    t0 = time.perf_counter()
    res = fx.simulate(p, method="DOP853")
    row["run"] = {"t_end_s": p.t_end, "wall_s": time.perf_counter() - t0, "status": res.status,
                  "nsteps": res.solver_stats["nsteps"], "nfev": res.solver_stats["nfev"]}
    row["peak_rss_run_bytes"] = _rss()[1]
    print(json.dumps(row), flush=True)             # partial rows: a slow machine still leaves figures
    del res
    if have_jax():
        import jax
        import jax.numpy as jnp

        from formatrix.engines import jax_engine as je

        f = jax.jit(je.vector_field)
        yj = jnp.asarray(y)
        t0 = time.perf_counter()
        f(cl, 0.3, yj).block_until_ready()
        row["jax_first_s"] = time.perf_counter() - t0
        row["jax_s"] = alternate_minima({"j": lambda: f(cl, 0.3, yj).block_until_ready()}, 3, 1)["j"]
        row["peak_rss_jax_bytes"] = _rss()[1]
    for key in ("rhs", "run"):
        row[f"peak_rss_{key}_per_agent_bytes"] = (row[f"peak_rss_{key}_bytes"] - base) / n
    print(json.dumps(row))


def bench_batch100k(out, runs=(4096, 16384, 100_000), t_end=5.0):
    """JAX batches of perturbed paper-leader starts, t_end s each, up to 10^5 runs (the engine's
    default chunking): wall time (compilation apart) against runs, and the exponent."""
    sc = fx.load_scenario("paper-leader", overrides={**POINTS, "simulation": {**POINTS["simulation"], "t_end": t_end}})
    pts = []
    for N in runs:
        ics = perturbed(sc.problem, N, seed=SEED + 3)
        t0 = time.perf_counter()
        b = fx.simulate_batch(sc, ics, engine="jax")
        wall = time.perf_counter() - t0
        pts.append({"runs": N, "s": wall - b.compile_time_s, "compile_s": b.compile_time_s, "wall_s": wall,
                    "status_counts": b.status_counts(), "load_average_1min": loadavg()})
        print(f"[bench] batch100k: {json.dumps(pts[-1])}", file=sys.stderr, flush=True)
    row = {"t_end_s": t_end, "points": pts, "exponent": fit_exponent([q["runs"] for q in pts], [q["s"] for q in pts]),
           "per_run_ms": [1e3 * q["s"] / q["runs"] for q in pts]}
    out["batch100k"] = row
    return row


# ---------------------------------------------------------------------------- report
def fmt(x, unit="s"):
    if x is None:
        return "n/a"
    if unit == "s":
        return f"{x * 1e3:.1f} ms" if x < 1 else f"{x:.2f} s"
    return f"{x:.3g}"


def table(out):
    lines = ["| figure | baseline | formatrix | ratio | target | met |", "|---|---|---|---|---|---|"]
    s = out.get("single")
    if s:
        jx = s.get("jax_s")
        lines.append(f"| paper-leader 80 s, rtol 1e-6 | literal dense {fmt(s['literal_s'])}; python-control "
                     f"{fmt(s.get('python_control_s'))}; numpy engine {fmt(s['numpy_s'])} | JAX {fmt(jx)} "
                     f"(+ {fmt(s.get('jax_compile_s'))} compile), agrees to {s.get('jax_vs_literal_m', float('nan')):.1e} m "
                     f"| {s['literal_s'] / jx:.0f}x vs literal | >= 100x, 1e-5 m | "
                     f"{'yes' if jx and s['literal_s'] / jx >= 100 and s['jax_vs_literal_m'] <= 1e-5 else 'no'} |"
                     if jx else f"| paper-leader | literal {fmt(s['literal_s'])} | numpy {fmt(s['numpy_s'])} | "
                     f"{s['speedup_numpy_vs_literal']:.1f}x | >= 50x | no (no JAX) |")
        first = s.get("jax_first_call_s")
        if first:       # issue 17 item 2: the first JAX run, compilation included, against one numpy run
            lines.append(f"| first JAX run of paper-leader (compile included) | numpy engine {fmt(s['numpy_s'])} | "
                         f"{fmt(first)} | {first / s['numpy_s']:.2f}x | <= 1x | {'yes' if first <= s['numpy_s'] else 'no'} |")
    b = out.get("batch")
    if b and "jax_after_compile_s" in b:
        lit = b.get("speedup_vs_literal")
        floor = b.get("floor_ms_per_run")
        lines.append(f"| batch {b['runs']:,} runs | numpy loop {fmt(b['numpy_loop_estimated_s'])} (from "
                     f"{b['numpy_loop_subset_runs']} runs); literal {fmt(b.get('literal_s'))} per run | JAX "
                     f"{fmt(b['jax_after_compile_s'])} (+ {fmt(b['jax_compile_s'])} compile), "
                     f"{b['jax_after_compile_s'] / b['runs'] * 1e3:.2f} ms per run"
                     + (f"; arithmetic floor {floor:.3f} ms per run" if floor else "") + " | "
                     f"{b['speedup_vs_numpy_loop']:.0f}x the loop" + (f", {lit:.0f}x literal" if lit else "") + " | "
                     f">= 500x the loop, >= 2000x literal | "
                     f"{'yes' if b['speedup_vs_numpy_loop'] >= 500 and (lit or 0) >= 2000 else 'no'} |")
    r = out.get("rhs60k")
    if r:
        best = min(x for x in (r["numpy_s"], r["jax_s"]) if x is not None)
        kern = (f"; the fused formation forces alone {fmt(r['kernel_s'])} ({r['kernel_over_bound']:.1f}x)"
                if r.get("kernel_s") else "")
        withp = (f"; {r['numpy_over_bound_with_parameters']:.1f}x the bound with the parameter arrays "
                 f"({r['bytes_with_parameters'] / 1e6:.1f} MB)" if r.get("numpy_over_bound_with_parameters") else "")
        lines.append(f"| one rhs, n = {r['n']:,}, m = {r['m']:,} | bound {fmt(r['bound_s'])} ({r['bytes_min'] / 1e6:.1f} MB at "
                     f"{r['copy_bandwidth_GBps']:.1f} GB/s: state, dy/dt, edge list) | numpy {fmt(r['numpy_s'])}{withp} "
                     f"(unfused {fmt(r.get('numpy_unfused_s'))}), "
                     f"JAX {fmt(r['jax_s'])}{kern} | "
                     f"{best / r['bound_s']:.1f}x the bound | <= 3x | {'yes' if best / r['bound_s'] <= 3 else 'no'} |")
    for eng, q in (out.get("run100k") or {}).items():
        if "total_s" in q:
            peak = max(q["peak_rss_bytes"], q.get("vm_hwm_bytes") or 0)
            lines.append(f"| whole run n = {q['n']:,}, 10 s ({eng}) | - | {fmt(q['total_s'])}, peak RSS "
                         f"{peak / 1e9:.2f} GB | - | < 120 s, < 4 GB | "
                         f"{'yes' if q['total_s'] < 120 and peak < 4e9 else 'no'} |")
    bb = out.get("batch100k")
    if bb:
        q = bb["points"][-1]
        lines.append(f"| JAX batches to {q['runs']:,} paper-leader runs, {bb['t_end_s']:g} s each | - | {q['runs']:,} runs "
                     f"{fmt(q['s'])} (+ {fmt(q['compile_s'])} compile) | exponent {bb['exponent']:.2f} | - | - |")
    lat = out.get("latency")
    if lat:
        q = lat["paper-leader"]
        lines.append(f"| torques, paper team (leader) | ClosedLoop step {q['closed_loop_step_us']:.0f} us | "
                     f"JAX {q['realtime_us']:.1f} us per call (diff {q['max_abs_torque_diff_Nm']:.1e} N m)"
                     + (f", numpy {q['realtime_numpy_us']:.0f} us" if "realtime_numpy_us" in q else "") + " | "
                     f"{q['closed_loop_step_us'] / q['realtime_us']:.0f}x | <= 50 us JAX, <= 250 us numpy | "
                     f"{'yes' if q['realtime_us'] <= 50 and q.get('realtime_numpy_us', 0) <= 250 else 'no'} |")
    sv = out.get("solvers")
    if sv:
        lines.append(f"| {sv['runs']} paper-leader runs, one program | diffrax Dopri8 + PID {fmt(sv['diffrax_s'])} "
                     f"({sv['diffrax_mean_steps']:.0f} steps, {fmt(sv['diffrax_compile_s'])} compile) | DOP853 loop "
                     f"{fmt(sv['dop853_s'])} ({sv['dop853_mean_steps']:.0f} steps, {fmt(sv['dop853_compile_s'])} compile) | "
                     f"{sv['dop853_speedup']:.1f}x | keep DOP853 only if faster | {'yes' if sv['dop853_speedup'] > 1 else 'no'} |")
    if out.get("c_latency"):
        from c_latency import table_row as c_row

        lines.append(c_row(out["c_latency"]))
    st = out.get("stiff")
    if st:
        lines.append(f"| stiff team (paper-leader, mu 1e5, damping 1e4), {st['t_end_s']:g} s | DOP853 "
                     f"{fmt(st['dop853_s'])} ({st['dop853_nsteps']:,} steps) | auto ({st['auto_method']}) "
                     f"{fmt(st['auto_s'])} ({st['auto_nsteps']:,} steps; diff {st['max_position_difference_m']:.1e} m) | "
                     f"{st['speedup_auto_vs_dop853']:.1f}x | default >= best named | "
                     f"{'yes' if st['speedup_auto_vs_dop853'] >= 1 else 'no'} |")
    if out.get("study"):
        from study import table_row

        lines.append(table_row(out["study"]))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and a 2,000-run batch")
    ap.add_argument("--only", default="single,batch,rhs60k,run100k,latency,c_latency,solvers,sweep,stiff,study")
    ap.add_argument("--runs", type=int, default=None, help="batch size (default 10,000; 2,000 with --quick)")
    ap.add_argument("--out", default=os.path.join(HERE, "results.json"))
    ap.add_argument("--child-run100k", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-latency", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-million", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_run100k:
        child_run100k(args.child_run100k)
        return 0
    if args.child_latency:
        child_latency()
        return 0
    if args.child_million:
        child_million()
        return 0
    only = set(args.only.split(","))
    repeats = 2 if args.quick else 3
    out = {"machine": machine(), "started": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick}
    t0 = time.perf_counter()
    steps = [("run100k", lambda: [bench_run100k(e, out) for e in (["jax"] if have_jax() else []) + ["numpy", "numpy-unfused"]]),   # first: small parent
             ("single", lambda: bench_single(repeats, out)),
             ("batch", lambda: bench_batch(args.runs or (2000 if args.quick else 10_000), 3 if args.quick else 5, out)),
             ("rhs60k", lambda: bench_rhs60k(10 if args.quick else 20, out)),
             ("latency", lambda: bench_latency(out)),
             ("c_latency", lambda: bench_c_latency(out)),
             ("solvers", lambda: bench_solvers(out) if have_jax() else None),
             ("sweep", lambda: bench_sweep(args.quick, out)),
             ("stiff", lambda: bench_stiff(out, t_end=2.0 if args.quick else 5.0)),
             ("study", lambda: bench_study(out, runs=16 if args.quick else 32, jax_runs=64 if args.quick else 256,
                                                  jax_large_runs=512 if args.quick else 2048)),
             ("batch100k", lambda: bench_batch100k(out, runs=(1024, 4096) if args.quick else (4096, 16384, 100_000)))]
    for name, fn in steps:
        if name not in only:
            continue
        s0 = time.perf_counter()
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        row = fn()
        print(f"[bench] {name}: {time.perf_counter() - s0:.1f} s  {json.dumps(row, default=str)[:400]}",
              file=sys.stderr, flush=True)
    out["total_s"] = time.perf_counter() - t0
    out["table"] = table(out)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=2, default=str)
    m = out["machine"]
    print(f"formatrix benchmarks on {m.get('cpu')} ({m.get('cores')} cores, {m.get('memory_gib')} GiB), "
          f"Python {m['python']}, numpy {m['versions']['numpy']}, scipy {m['versions']['scipy']}, "
          f"jax {m['versions']['jax']}, devices {m.get('jax_devices')}")
    print(out["table"])
    print(f"(total {out['total_s']:.0f} s; details in {os.path.relpath(args.out)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
