"""The study row of the benchmarks: a study of paper-leader from perturbed starts run on a
``distributed.LocalCluster`` of 1 and of 2 worker processes (throughput, the 1 -> 2 ratio), and
the same runs through :func:`formatrix.simulate_batch` in this process (the overhead of the
study machinery: Dask, the full results the outcome needs, the metrics, Parquet).

    python benchmarks/study.py [--runs 32] [--t-end 5] [--engine numpy]

Workers are started and warmed up (formatrix imported, the scenario built, one run done)
before the clock starts, so the figures are steady-state rates.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time


def _study(runs, t_end, engine, chunk):
    from formatrix.studies import study_from_dict

    return study_from_dict({"name": "bench-study", "runs": runs, "seed": 2024,
                            "scenario": {"extends": "paper-leader", "simulation": {"t_end": t_end}},
                            "perturb": {"positions": 0.3, "velocities": 0.1},
                            "execution": {"engine": engine, "chunk_size": chunk}})


def _warm_worker(study):
    from formatrix.studies import run_chunk

    run_chunk(study, 0)


def _cpu_s():
    return time.process_time()


def _rss_bytes():
    import psutil

    return psutil.Process().memory_info().rss


def _warm(client, study, t_end):
    # the study's horizon: the JAX program is compiled per output-grid length
    client.run(_warm_worker, _study(1, t_end, study.engine, 1))


def _direct_inputs(study):
    sc = study.base_scenario()
    initials = []
    for q in range(study.n_runs):
        values, rng = study.run_plan(q)
        initials.append(study.initial_state(sc, rng, values))
    return sc, initials


def bench_study(out, runs=32, t_end=5.0, engine="numpy", chunk=2, repeats=1, jax_runs=256, jax_t_end=20.0,
                jax_repeats=5, jax_large_runs=2048, jax_large_repeats=2):
    """The study row; with ``repeats`` > 1 every figure is the minimum over that many rounds,
    the study on the cluster and ``simulate_batch`` directly alternating (machine noise).
    With JAX installed (and ``jax_runs``), ``study_jax``: :func:`bench_study_jax`; with
    ``jax_large_runs`` also ``study_jax_large``, the same at a study's usual size (2,048 runs in
    the default chunks of 256: the built-in studies have 2,000), ``jax_large_repeats`` rounds
    after a warm-up of one chunk each."""
    from distributed import Client

    import formatrix as fx
    from formatrix.studies.execute import local_cluster

    study = _study(runs, t_end, engine, chunk)
    row = {"runs": runs, "t_end_s": t_end, "engine": engine, "chunk_size": chunk, "repeats": repeats}
    # the same runs, directly: one simulate_batch over the same perturbed initial states
    sc, initials = _direct_inputs(study)
    fx.simulate_batch(sc, initials[:1], engine=engine, t_end=0.2)            # warm (jit for jax)
    fx.simulate_batch(sc, initials[:1], engine=engine)
    direct = []

    direct_cpu = []
    # the JAX engine's cost per run depends on the batch size (the loop runs until the batch's
    # slowest run ends): the direct call takes the study's batches, chunks of `chunk` runs
    kw = {"chunk": chunk} if engine == "jax" else {}
    if kw:
        fx.simulate_batch(sc, initials[:chunk], engine=engine, **kw)         # warm that shape

    def run_direct():
        t0, c0 = time.perf_counter(), time.process_time()
        fx.simulate_batch(sc, initials, engine=engine, **kw)
        direct.append(time.perf_counter() - t0)
        direct_cpu.append(time.process_time() - c0)

    for workers in (1, 2):
        cluster = local_cluster(workers)           # the cluster run_study starts itself
        client = Client(cluster)
        try:
            _warm(client, study, t_end)
            times, cpu = [], []
            for _ in range(repeats):
                folder = tempfile.mkdtemp(prefix="formatrix-bench-study-")
                try:
                    c0 = sum(client.run(_cpu_s).values()) + time.process_time()
                    t0 = time.perf_counter()
                    res = fx.run_study(study, client, out=folder)
                    times.append(time.perf_counter() - t0)
                    # CPU time of the workers and of this process (the client writes the chunks)
                    cpu.append(sum(client.run(_cpu_s).values()) + time.process_time() - c0)
                finally:
                    shutil.rmtree(folder, ignore_errors=True)
                if workers == 1:
                    run_direct()
            row[f"workers{workers}_s"] = min(times)
            row[f"workers{workers}_all_s"] = times
            row[f"workers{workers}_cpu_s"] = min(cpu)
            row[f"workers{workers}_runs_per_s"] = runs / row[f"workers{workers}_s"]
            row[f"workers{workers}_counts"] = res.counts
            row[f"workers{workers}_rss_bytes"] = max(client.run(_rss_bytes).values())
        finally:
            client.close()
            cluster.close()
    row["direct_s"] = min(direct)
    row["direct_all_s"] = direct
    row["direct_cpu_s"] = min(direct_cpu)
    row["overhead_cpu_vs_direct"] = row["workers1_cpu_s"] / row["direct_cpu_s"] - 1.0
    row["scaling_1_to_2"] = row["workers1_s"] / row["workers2_s"]
    row["overhead_vs_direct"] = row["workers1_s"] / row["direct_s"] - 1.0
    if engine == "numpy" and jax_runs and _jax_installed():
        # the study's default engine when JAX is installed: its overhead is the figure that counts
        row["study_jax"] = bench_study_jax(jax_runs, jax_t_end, jax_repeats)
        if jax_large_runs:
            row["study_jax_large"] = bench_study_jax(jax_large_runs, jax_t_end, jax_large_repeats, warm_round=False)
    out["study"] = row
    return row


def _jax_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("jax") is not None


def bench_study_jax(runs=256, t_end=20.0, repeats=5, warm_round=True):
    """The study's own engine when JAX is installed: the same study through one local worker
    (``run_study``), its chunks through ``run_chunk`` in this process (no Dask), the same
    chunks through ``simulate_batch`` in this process (the bare program: same runs, same batches,
    so the same compiled shapes) and through ``simulate_batch(..., observe=SampleObservables(...))``
    (the observe program ``run_chunk`` calls, without the rest of ``run_chunk``), alternating, ``repeats`` rounds after a warm-up round of each
    (every chunk shape compiled; ``warm_round=False``: the first chunk of each, in the worker
    too, which compiles the one shape of chunks of 129-256 runs); minima of wall and CPU time
    (workers + this process)."""
    from distributed import Client

    import formatrix as fx
    from formatrix.studies import run_chunk
    from formatrix.studies.execute import local_cluster
    from formatrix.studies.outcome import SampleObservables
    from formatrix.studies.spec import default_chunk_size
    import numpy as np

    chunk = default_chunk_size(runs, "jax")
    study = _study(runs, t_end, "jax", chunk)
    sc = study.base_scenario()
    inputs = []
    for i in range(study.n_chunks):
        inputs.append([study.initial_state(sc, rng, values)
                       for values, rng in (study.run_plan(q) for q in study.chunk_runs(i))])
    times = {"direct": [], "observe": [], "inprocess": [], "study": []}
    observer = SampleObservables(distance=study.tolerances.distance)      # run_chunk's own
    cpu = {k: [] for k in times}
    worker = []          # of the study's CPU time, the worker's (the rest: client + scheduler, this process)

    def timed(name, fn, cpu_of=None):
        w0, c0 = (cpu_of() if cpu_of else 0.0), time.process_time()
        t0 = time.perf_counter()
        fn()
        times[name].append(time.perf_counter() - t0)
        w = (cpu_of() - w0) if cpu_of else 0.0
        cpu[name].append(w + time.process_time() - c0)
        if cpu_of:
            worker.append(w)

    def direct():
        for ini in inputs:
            fx.simulate_batch(sc, ini, engine="jax")

    def observed():
        for ini in inputs:
            fx.simulate_batch(sc, ini, engine="jax", observe=observer)

    def inprocess():
        for i in range(study.n_chunks):
            run_chunk(study, i)

    cluster = local_cluster(1)                     # the cluster run_study starts itself
    client = Client(cluster)
    counts = None
    try:
        folders = []

        def on_cluster():
            nonlocal counts
            folders.append(tempfile.mkdtemp(prefix="formatrix-bench-study-"))
            counts = fx.run_study(study, client, out=folders[-1]).counts

        def worker_cpu():
            return sum(client.run(_cpu_s).values())

        if not warm_round:
            fx.simulate_batch(sc, inputs[0], engine="jax")
            run_chunk(study, 0)
            client.run(_warm_worker, study)
        for r in range(repeats + int(warm_round)):    # round 0 warms every compiled shape up
            timed("direct", direct)
            timed("observe", observed)
            timed("inprocess", inprocess)
            try:
                timed("study", on_cluster, worker_cpu)
            finally:        # removing the study's folder is the bench's business, outside the clock
                while folders:
                    shutil.rmtree(folders.pop(), ignore_errors=True)
            if r == 0 and warm_round:
                for k in times:
                    times[k].clear()
                    cpu[k].clear()
                worker.clear()
    finally:
        client.close()
        cluster.close()
    row = {"runs": runs, "t_end_s": t_end, "chunk_size": chunk, "chunks": study.n_chunks, "repeats": repeats,
           "counts": counts, "load_average_after": list(os.getloadavg()), "measured": time.strftime("%Y-%m-%d %H:%M:%S")}
    for k in times:
        row[f"{k}_s"], row[f"{k}_all_s"], row[f"{k}_cpu_s"] = min(times[k]), times[k], min(cpu[k])
    row["study_worker_cpu_s"] = worker[int(np.argmin(cpu["study"]))]
    row["study_client_cpu_s"] = row["study_cpu_s"] - row["study_worker_cpu_s"]
    row["overhead"] = row["study_s"] / row["direct_s"] - 1.0
    row["overhead_cpu"] = row["study_cpu_s"] / row["direct_cpu_s"] - 1.0
    # each round runs the three back to back: the median of the rounds' ratios is less at the mercy of
    # the load changing between rounds than the ratio of minima
    row["overhead_paired_median"] = float(np.median(np.array(times["study"]) / np.array(times["direct"]))) - 1.0
    row["overhead_cpu_paired_median"] = float(np.median(np.array(cpu["study"]) / np.array(cpu["direct"]))) - 1.0
    # where it goes: the observe program, the study's observation and metrics (run_chunk in one process)
    # and Dask
    row["overhead_observe"] = row["observe_s"] / row["direct_s"] - 1.0
    row["overhead_observe_cpu"] = row["observe_cpu_s"] / row["direct_cpu_s"] - 1.0
    row["overhead_inprocess"] = row["inprocess_s"] / row["direct_s"] - 1.0
    row["overhead_inprocess_cpu"] = row["inprocess_cpu_s"] / row["direct_cpu_s"] - 1.0
    return row


def table_row(s) -> str:
    return (f"| study: {s['runs']} paper-leader runs, {s['t_end_s']:g} s ({s['engine']}) | simulate_batch directly "
            f"{s['direct_s']:.1f} s | 1 worker {s['workers1_runs_per_s']:.3g} runs/s, 2 workers "
            f"{s['workers2_runs_per_s']:.3g} runs/s | {s['scaling_1_to_2']:.2f}x from 1 to 2, overhead "
            f"{100 * s['overhead_vs_direct']:+.0f} % | >= 1.8x, <= 10 % | "
            f"{'yes' if s['scaling_1_to_2'] >= 1.8 and s['overhead_vs_direct'] <= 0.10 else 'no'} |"
            + "".join("\n" + table_row_jax(s[k]) for k in ("study_jax", "study_jax_large") if k in s))


def table_row_jax(j) -> str:
    return (f"| study (jax): {j['runs']} paper-leader runs, {j['t_end_s']:g} s, chunks of {j['chunk_size']} | "
            f"simulate_batch on the same chunks {j['direct_s']:.2f} s | 1 worker {j['study_s']:.2f} s (in one "
            f"process {j['inprocess_s']:.2f} s; the observe program alone {j['observe_s']:.2f} s, "
            f"{100 * j['overhead_observe_cpu']:+.1f} % CPU) | overhead {100 * j['overhead']:+.1f} % wall, "
            f"{100 * j['overhead_cpu']:+.1f} % CPU (median of rounds {100 * j['overhead_paired_median']:+.1f} %) | "
            f"<= 10 % | {'yes' if j['overhead'] <= 0.10 else 'no'} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--t-end", type=float, default=5.0)
    ap.add_argument("--engine", default="numpy", choices=("numpy", "jax"))
    ap.add_argument("--chunk-size", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1, help="rounds, alternating study and direct; the minimum counts")
    ap.add_argument("--jax-runs", type=int, default=256, help="runs of the JAX study (0: none)")
    ap.add_argument("--jax-t-end", type=float, default=20.0)
    ap.add_argument("--jax-repeats", type=int, default=5)
    ap.add_argument("--jax-large-runs", type=int, default=2048, help="runs of the study-sized JAX study (0: none)")
    ap.add_argument("--jax-large-repeats", type=int, default=2)
    args = ap.parse_args(argv)
    out = {}
    bench_study(out, args.runs, args.t_end, args.engine, args.chunk_size, args.repeats, args.jax_runs, args.jax_t_end,
                args.jax_repeats, args.jax_large_runs, args.jax_large_repeats)
    print(json.dumps(out["study"], indent=2))
    print(table_row(out["study"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
