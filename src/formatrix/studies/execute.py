"""Running a study: chunks of runs through :func:`formatrix.simulate_batch` as Dask tasks, each
finished chunk written atomically as one Parquet file of ``DIR/runs/``.

``run_study(study, out, client=None)`` starts a ``distributed.LocalCluster`` (processes, one
thread each) unless it is given a client or a scheduler address. A rerun on the same folder
resumes: chunk files whose metadata carries the study's hash are kept, the others run. A chunk
is the unit of work, retried by Dask when its worker dies.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
import uuid
from collections import Counter
from dataclasses import dataclass

import numpy as np

from .._io import atomic_path, write_text
from ..batch import simulate_batch
from ..exceptions import FormatrixError, StudyError
from .outcome import FLOAT_COLUMNS, OUTCOMES, SampleObservables, batch_metrics, held_peak_command, invalid_columns
from .spec import Study, load_study

__all__ = ["COLUMNS", "UNITS", "run_chunk", "run_study", "read_table", "StudyRun", "chunk_path", "local_cluster",
           "QUIET_DASK"]

#: The columns of the run table, in order (the factor columns follow, named by key path).
COLUMNS = ("run", "status", "outcome", "final_max_abs_distance_error", "shape_error", "mirror_shape_error",
           "convergence_time", "min_pair_distance", "min_pair_time", "min_pair_agents", "peak_command",
           "final_energy", "nsteps", "wall_time_s", "message", "final_positions")

#: Units of the columns (stored in the Parquet metadata).
UNITS = {"final_max_abs_distance_error": "m", "shape_error": "m", "mirror_shape_error": "m",
         "convergence_time": "s", "min_pair_distance": "m", "min_pair_time": "s",
         "peak_command": "N m (omni wheel torque) or N (point-mass force)", "final_energy": "J",
         "wall_time_s": "s", "final_positions": "m, (n d) flattened row-major"}

_FLOATS = FLOAT_COLUMNS + ("wall_time_s",)


def _numeric(factor) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in factor.params)


def schema(study: Study):
    """The pyarrow schema of every chunk file of ``study`` (with the hash and units as metadata)."""
    import pyarrow as pa

    fields = [pa.field("run", pa.int64()), pa.field("status", pa.string()), pa.field("outcome", pa.string())]
    fields += [pa.field(c, pa.float64()) for c in _FLOATS[:6]]
    fields += [pa.field("min_pair_agents", pa.string()), pa.field("peak_command", pa.float64()),
               pa.field("final_energy", pa.float64()), pa.field("nsteps", pa.int64()),
               pa.field("wall_time_s", pa.float64()), pa.field("message", pa.string()),
               pa.field("final_positions", pa.list_(pa.float64()))]
    for f in study.grid + study.factors:
        fields.append(pa.field(f.key, pa.float64() if _numeric(f) else pa.string()))
    sc = study.base_scenario()
    n, d = np.shape(sc.problem.initial.positions)
    meta = {"formatrix.study_hash": study.hash, "formatrix.study_name": study.name,
            "formatrix.units": json.dumps(UNITS), "formatrix.agents": json.dumps([n, d]),
            "formatrix.agent_names": json.dumps(list(sc.graph.names)),
            "formatrix.edges": json.dumps(np.asarray(sc.graph.edges).tolist()),
            "formatrix.shape": json.dumps(None if sc.shape is None else np.asarray(sc.shape).tolist()),
            "formatrix.factors": json.dumps(study.factor_keys)}
    return pa.schema(fields, metadata=meta)


def _invalid_rows(count, message, positions) -> dict:
    """The columns of ``count`` invalid runs with their ``message`` and start ``positions`` (count, n, d)."""
    cols = invalid_columns(count)
    cols["message"] = np.array(message, dtype=object) if np.ndim(message) else np.full(count, message, dtype=object)
    cols["final_positions"] = np.asarray(positions, dtype=float).reshape(count, -1)
    cols["wall_time_s"] = np.full(count, np.nan)
    return cols


def run_chunk(study: Study, index: int):
    """Run chunk ``index`` of ``study`` and return its rows as a ``pyarrow.Table`` sorted by run.

    Runs with the same factor values share one :func:`simulate_batch` call; each call's columns
    are arrays over its runs (:func:`~formatrix.studies.outcome.batch_metrics`), put together in
    one table.

    >>> from formatrix.studies import study_from_dict
    >>> st = study_from_dict({"runs": 2, "scenario": {"extends": "paper-leader",
    ...                       "simulation": {"t_end": 0.1, "rtol": 1e-6, "atol": 1e-8}},
    ...                       "perturb": {"positions": 0.1}, "execution": {"engine": "numpy"}})
    >>> table = run_chunk(st, 0)
    >>> table.num_rows, table.column("run").to_pylist(), table.column("outcome").to_pylist()
    (2, [0, 1], ['stalled', 'stalled'])
    """
    import pyarrow as pa

    plans = [(q, *study.run_plan(q)) for q in study.chunk_runs(index)]
    groups = {}
    for q, values, rng in plans:
        groups.setdefault(json.dumps(values, sort_keys=True), []).append((q, values, rng))
    parts = []          # (runs, factor values, columns) of each group
    for members in groups.values():
        values = members[0][1]
        runs = [q for q, _, _ in members]
        try:
            sc = study.scenario_for(values)
        except FormatrixError as exc:
            base = np.asarray(study.base_scenario().problem.initial.positions, dtype=float)
            parts.append((runs, values, _invalid_rows(len(runs), f"invalid scenario: {exc}",
                                                      np.broadcast_to(base, (len(runs),) + base.shape))))
            continue
        initials = [study.initial_state(sc, rng, vals) for _, vals, rng in members]
        t0 = time.perf_counter()
        # the observables at the integrator's accepted points, reduced over them (JAX: inside the compiled
        # loop, from the vector field's evaluation at each step end), the metrics over all runs at once
        observe = SampleObservables(distance=study.tolerances.distance)
        held = study.engine == "numpy" and sc.problem.deployment is not None     # the commands the robots held
        batch = simulate_batch(sc, initials, engine=study.engine, observe=observe, full_results=held)
        lay = batch.problem.closed_loop.layout
        start = np.stack([np.asarray(ini.positions, dtype=float) for ini in initials])
        if batch.observed is None:
            cols = _invalid_rows(len(runs), [s["message"] for s in batch.summaries], start)
        else:
            cols = batch_metrics(batch.problem, batch, study.tolerances)
            valid = cols["status"] != "invalid"
            if held:
                for p in np.flatnonzero(valid):
                    cols["peak_command"][p] = held_peak_command(batch.results[p], lay)
            cols["message"] = np.array([s["message"] for s in batch.summaries], dtype=object)
            last = np.asarray(lay.unpack(batch.observed["y_last"])[0]).reshape(len(runs), -1)
            cols["final_positions"] = np.where(valid[:, None], last, start.reshape(len(runs), -1))
        cols["wall_time_s"] = np.full(len(runs), (time.perf_counter() - t0) / len(runs))
        parts.append((runs, values, cols))
    return _table(study, plans, parts)


def _table(study: Study, plans, parts):
    """One Arrow table of the groups' columns, rows in the order of ``plans`` (by run)."""
    import pyarrow as pa

    sch = schema(study)
    where = {q: k for k, (q, _, _) in enumerate(plans)}
    runs = np.concatenate([np.asarray(r, dtype=np.int64) for r, _, _ in parts])
    order = np.argsort([where[q] for q in runs.tolist()], kind="stable")
    text = {f.name for f in sch if pa.types.is_string(f.type)}
    factors = set(study.factor_keys)
    arrays = []
    for f in sch:
        if f.name == "run":
            col = runs
        elif f.name in factors:
            col = np.concatenate([np.full(len(r), values.get(f.name), dtype=object) for r, values, _ in parts])
        else:
            col = np.concatenate([cols[f.name] for _, _, cols in parts])
        col = col[order]
        if f.name in text:
            col = [None if v is None else str(v) for v in col.tolist()]
        elif f.name == "final_positions":
            col = col.tolist()
        arrays.append(pa.array(col, type=f.type))
    return pa.Table.from_arrays(arrays, schema=sch)


def chunk_path(out, index: int) -> str:
    return os.path.join(out, "runs", f"chunk-{index:06d}.parquet")


def _write_chunk(out, index, table):
    import pyarrow.parquet as pq

    with atomic_path(chunk_path(out, index), suffix=".parquet") as tmp:
        pq.write_table(table, tmp)


def _done_chunks(study: Study, out) -> set[int]:
    """Chunks of ``out/runs`` already finished for this very study (hash and row count)."""
    import pyarrow.parquet as pq

    done = set()
    folder = os.path.join(out, "runs")
    if not os.path.isdir(folder):
        return done
    for name in os.listdir(folder):
        if not (name.startswith("chunk-") and name.endswith(".parquet")):
            continue
        try:
            index = int(name[6:-8])
            meta = pq.read_metadata(os.path.join(folder, name))
        except (ValueError, OSError):
            continue
        kv = meta.metadata or {}
        if (kv.get(b"formatrix.study_hash", b"").decode() == study.hash and 0 <= index < study.n_chunks
                and meta.num_rows == len(study.chunk_runs(index))):
            done.add(index)
    return done


def _versions() -> dict:
    return dict(_versions_once())


@functools.lru_cache(maxsize=1)
def _versions_once() -> tuple:
    # the installed versions do not change while a process runs; reading them from the package
    # metadata took 3.3 ms of CPU (importlib.metadata scans sys.path), at every run_study call
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("formatrix", "numpy", "scipy", "jax", "dask", "distributed", "pyarrow"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    import formatrix

    out["formatrix"] = formatrix.__version__
    return tuple(out.items())


def _check_folder(study: Study, out, force: bool):
    """Refuse a folder holding another study's results (``force``: remove them); write
    ``out/study.json``."""
    path = os.path.join(out, "study.json")
    runs = os.path.join(out, "runs")
    if force:
        for name in os.listdir(runs) if os.path.isdir(runs) else ():
            if name.startswith("chunk-") and name.endswith(".parquet"):
                os.unlink(os.path.join(runs, name))
    elif os.path.isfile(path):
        try:
            with open(path, encoding="utf-8") as fh:
                old = json.load(fh)
        except (OSError, ValueError):
            old = {}
        if old.get("hash") != study.hash:
            raise StudyError(f"{out} holds the results of another study (hash {str(old.get('hash'))[:12]}, this one "
                             f"{study.hash[:12]}); use another --out folder, or --force to start it over")
        if old.get("chunk_size") != study.chunk_size:
            raise StudyError(f"{out} was run with chunk_size {old.get('chunk_size')}, this run asks for "
                             f"{study.chunk_size}; resume with the same chunk size (the table does not depend on it)")
    elif os.path.isdir(out) and [n for n in os.listdir(out) if not n.startswith(".")]:
        raise StudyError(f"the output folder {out!r} exists, is not empty and holds no study.json; "
                         "use another folder, or --force to write into it")
    os.makedirs(os.path.join(out, "runs"), exist_ok=True)
    write_text(path, json.dumps({"hash": study.hash, "chunk_size": study.chunk_size, "n_chunks": study.n_chunks,
                                 "source": study.source, "versions": _versions(), "study": study.to_dict()},
                                indent=2, sort_keys=True) + "\n")


def read_table(out):
    """The run table of a study folder as a pandas DataFrame sorted by ``run`` (every finished chunk)."""
    import pyarrow.dataset as pds

    folder = os.path.join(os.fspath(out), "runs")
    if not os.path.isdir(folder) or not any(n.endswith(".parquet") for n in os.listdir(folder)):
        raise StudyError(f"{out}: no run table (no {os.path.join('runs', 'chunk-*.parquet')}); run the study first")
    table = pds.dataset(folder, format="parquet").to_table()
    df = table.to_pandas().sort_values("run", kind="stable").reset_index(drop=True)
    for k, v in (table.schema.metadata or {}).items():
        key = k.decode()
        if key.startswith("formatrix."):
            key = key.removeprefix("formatrix.")
            df.attrs[key] = v.decode() if key in ("study_hash", "study_name") else json.loads(v)
    return df


@dataclass(frozen=True)
class StudyRun:
    """What :func:`run_study` did: the folder, the runs and chunks run now and kept, the time."""

    out: str
    n_runs: int
    chunks_run: int
    chunks_kept: int
    wall_time_s: float
    counts: dict

    @property
    def runs_per_s(self) -> float:
        return self.n_runs / self.wall_time_s if self.wall_time_s > 0 else float("nan")


#: Dask settings of the cluster a study starts itself (:func:`local_cluster`): the periodic work of
#: every worker and of the scheduler slowed or off. On an idle 1-worker cluster the worker's standing
#: CPU drops from 0.035-0.045 to 0.013 CPU-s per s of wall time, and a round of 8 JAX chunks
#: (256 paper-leader runs of 20 s) costs the worker 1.51 instead of 1.61 CPU-s (minima of 6
#: alternating rounds on 2 cores; docs/studies.md). With work stealing off and the memory monitor
#: at 500 ms the calling process (scheduler, nanny, client) idles at 6.0-6.6 instead of 12.1-12.5 ms
#: of CPU per s and the worker at 3.5-4.2 instead of 8.1-9.7 (session 9, loaded machine). Kept:
#: heartbeats, the dashboard's system graphs (at 2 s).
QUIET_DASK = {
    # the statistical profiler samples each running task's stack every 10 ms (the dashboard's
    # "Profile" page only; JAX stacks are deep)
    "distributed.worker.profile.enabled": False,
    # the event-loop watchdog (a warning when the loop was blocked over 3 s), 20 ms by default
    "distributed.admin.tick.interval": "1s",
    # CPU / memory / network samples for the dashboard, 500 ms by default
    "distributed.admin.system-monitor.interval": "2s",
    # a study's tasks are alike and independent: the scheduler's queue hands each to the next free
    # worker, so there is nothing to steal; the balancing ran every 100 ms
    "distributed.scheduler.work-stealing": False,
    # the nanny's and the worker's memory checks (pause, spill, restart at the limits), 100 ms by
    # default: a study's chunk holds tens of MB, grown over seconds
    "distributed.worker.memory.monitor-interval": "500ms",
}


def local_cluster(workers: int):
    """The ``distributed.LocalCluster`` a study starts itself: ``workers`` processes, one thread each,
    with :data:`QUIET_DASK` (the scheduler reads it now; each nanny hands it to every worker process
    it starts, a replacement of a dead one too)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set(QUIET_DASK):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                            silence_logs=logging.ERROR, config=dict(QUIET_DASK))


def _client(scheduler, workers):
    from distributed import Client

    if scheduler is not None:
        return Client(scheduler, timeout="30s"), None
    n = workers or os.cpu_count() or 1
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise StudyError(f"`workers` must be a positive integer, got {workers!r}")
    cluster = local_cluster(n)
    return Client(cluster), cluster


def run_study(study, client=None, *, out=None, scheduler: str | None = None, workers: int | None = None,
              progress=None, force: bool = False) -> StudyRun:
    """Run every unfinished chunk of ``study`` on Dask and write ``out/runs/chunk-*.parquet``.

    Parameters
    ----------
    study : Study
        :func:`~formatrix.studies.load_study`'s result, or a built-in study name or file path.
    client : distributed.Client, optional
        The cluster to use (left running). Without one: a client of ``scheduler``, else a
        ``LocalCluster`` of ``workers`` processes, one thread each (:func:`local_cluster`), closed
        at the end.
    out : str or path, optional
        Folder of the results (``study.json``, ``runs/``); default ``./<study name>``.
    scheduler : str, optional
        Address of a running Dask scheduler, e.g. ``"tcp://10.0.0.5:8786"``.
    workers : int, optional
        Worker processes of the local cluster (default: one per core).
    progress : callable, optional
        ``progress(info)`` after each chunk; ``info`` holds ``done`` and ``total`` runs,
        ``rate`` [runs/s], ``eta_s`` [s] and the outcome ``counts`` so far.
    force : bool
        Start over: remove the finished chunks of another study in ``out`` first.
    """
    if not isinstance(study, Study):
        study = load_study(study)
    out = os.path.abspath(os.fspath(out if out is not None else study.name))
    _check_folder(study, out, force)
    done = _done_chunks(study, out)
    todo = [i for i in range(study.n_chunks) if i not in done]
    import pyarrow.parquet as pq

    counts = Counter()
    for i in done:
        counts.update(pq.read_table(chunk_path(out, i), columns=["outcome"]).column("outcome").to_pylist())
    kept_runs = sum(counts.values())
    t0 = time.perf_counter()
    if not todo:
        return StudyRun(out, study.n_runs, 0, len(done), 0.0, _ordered(counts))
    own = None
    if client is None:
        client, own = _client(scheduler, workers)
    futures = []
    try:
        from distributed import as_completed

        token = uuid.uuid4().hex[:8]           # a resubmitted chunk never meets a cancelled key
        futures = [client.submit(run_chunk, study, i, key=f"formatrix-study-{study.hash[:12]}-{token}-{i}",
                                 retries=2, pure=False) for i in todo]
        index = {f.key: i for f, i in zip(futures, todo)}
        ran = 0
        for fut, table in as_completed(futures, with_results=True):
            _write_chunk(out, index[fut.key], table)
            counts.update(table.column("outcome").to_pylist())
            ran += table.num_rows
            fut.release()
            if progress is not None:
                el = time.perf_counter() - t0
                rate = ran / el if el > 0 else math.nan
                left = study.n_runs - kept_runs - ran
                progress({"done": kept_runs + ran, "total": study.n_runs, "rate": rate,
                          "eta_s": left / rate if rate > 0 else math.nan, "counts": _ordered(counts)})
    finally:
        if futures:
            client.cancel([f for f in futures if not f.done()])
        if own is not None:
            client.close()
            own.close()
        elif scheduler is not None and client is not None:
            client.close()
    return StudyRun(out, study.n_runs, len(todo), len(done), time.perf_counter() - t0, _ordered(counts))


def _ordered(counts) -> dict:
    return {k: int(counts.get(k, 0)) for k in OUTCOMES}
