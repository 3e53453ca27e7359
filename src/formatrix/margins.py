"""Robustness margins of the sampled controller: how much delay, how low a rate, how much position
noise and how much message loss a design tolerates, one factor at a time.

Each factor is varied with the others at the scenario's ``[deployment]`` values (or those of
:data:`BASE` when it has none). A run **converges** when its study outcome
(:mod:`formatrix.studies.outcome`) is ``converged`` under :data:`TOLERANCES`: it reaches t_end,
its largest final edge error ``|zt|`` is at most :data:`TOLERANCE_M` and its shape error after
the best rotation and translation is at most :data:`TOLERANCE_M` (the edges alone without a
``[shape]``). The rate is searched as its period ``1 / rate``, so that every factor is a "largest
value that converges".

The search runs on the study machinery: every candidate value is a run of a real
:class:`~formatrix.studies.Study` (the scenario with the sampled deployment in ``[scenario]``
and a ``[grid]`` over ``deployment.<factor>``), executed by :func:`~formatrix.studies.run_chunk`
as a task on one Dask client, all factors and rounds on the same client. A round of a factor
evaluates ``candidates`` (k) values of it at once; each factor starts its next round as soon as
its own round is done, so the factors run side by side without waiting for each other:

* the **base** run (the scenario's deployment itself) goes out with the first rounds: when it
  does not converge there is no margin;
* **bracketing**: the ``k`` values ``x 2, x 4, ..., x 2^k`` above the largest value seen to
  converge (from :data:`FACTORS`' start value when the base has 0), until one fails;
* **k-section**: ``k`` equally spaced values inside the bracket [converging, failing], which
  narrows it by ``k + 1`` a round, until its width is at most ``resolution`` times its upper
  end (for the rate: ``(good - bad) <= resolution * good``).

The margin is the largest value (lowest rate) seen to converge below the smallest value seen to
fail. Every run has ``[simulation].step_limit`` = 2 :data:`STEPS_PER_PERIOD` solver steps per
sample period of the base rate over t_end (at least :data:`MIN_STEP_LIMIT`; a sampled run takes one
to three steps per period and per delayed arrival): a run that reaches it stops with status
``solver_failure`` and does not converge (an unstable sampled loop can make the solver crawl). The
limit is a count, so the verdicts do not depend on the machine's load.

``k`` (``candidates``) defaults, at each round, to the workers shared among the factors still
searching (at least 1: with as many factors as workers every factor is bisected, the factors side
by side; the last factor left gets every worker): every run costs about the same, so candidates
beyond what idle workers can take would only add runs.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time

from .exceptions import FormatrixTypeError, FormatrixValueError
from .simulation import Deployment
from .studies.outcome import Tolerances, run_metrics

__all__ = ["converges", "margins", "FACTORS", "BASE", "TOLERANCE_M", "TOLERANCES", "STEPS_PER_PERIOD",
           "MIN_STEP_LIMIT", "LOSS_MAX"]

#: The deployment used when the scenario gives none: a 50 Hz controller, everything else ideal.
BASE = Deployment(rate=50.0)
#: Convergence tolerance [m] on the final edge errors and on the shape error.
TOLERANCE_M = 0.05
#: The study outcome rules' thresholds the margins use (``converged`` is the criterion).
TOLERANCES = Tolerances(distance=TOLERANCE_M, shape=TOLERANCE_M)
#: The factors, each with its direction ("max": the largest value that converges, "min": the lowest)
#: and the value the bracket search starts from when the base has none (0).
FACTORS = {"delay": ("max", 0.01), "rate": ("min", None), "noise_position": ("max", 0.01), "loss": ("max", 0.05)}
#: A run may take this many solver steps per sample period of the base rate (a sampled run takes one
#: to three per period and per delayed arrival: the step limit is twice this per period) ...
STEPS_PER_PERIOD = 20
#: ... and at least this many.
MIN_STEP_LIMIT = 1000
#: The largest loss probability tried (a loss of 1 would send nothing).
LOSS_MAX = 0.999


def converges(result, closed_loop, tolerance: float = TOLERANCE_M) -> bool:
    """Whether a run converges: its study outcome (:func:`~formatrix.studies.run_metrics`) is
    ``converged`` with the distance and shape tolerances ``tolerance`` [m].

    Parameters
    ----------
    result : Result
        A finished run.
    closed_loop : ClosedLoop
        The closed loop it ran (``problem.closed_loop``).
    tolerance : float [m]
        Largest final edge error and shape error.
    """
    tol = Tolerances(distance=tolerance, shape=tolerance)
    return run_metrics(result, tol, closed_loop=closed_loop)["outcome"] == "converged"


def _round(x: float) -> float:
    """``x`` to 12 significant digits (0.6, not 0.6000000000000001, in margins.json)."""
    return float(f"{x:.12g}")


class _Search:
    """The bracket of one factor, in the searched coordinate ``x`` (the value, or the period
    ``1 / rate``), and every run it took."""

    def __init__(self, name, base):
        self.name = name
        self.direction, self.start = FACTORS[name]
        b = getattr(base, name)
        self.good = 1.0 / b if name == "rate" else float(b)      # the base converges (checked first)
        self.bad = None
        self.runs, self.outcomes, self.rounds, self.ks = [], [], 0, []
        self.done, self.note = False, None

    def value(self, x):
        return _round(1.0 / x if self.name == "rate" else x)

    def candidates(self, k, resolution):
        """The next round's x values (empty: the search is over)."""
        if self.bad is None:
            xs = ([self.good * 2.0 ** j for j in range(1, k + 1)] if self.good > 0
                  else [self.start * 2.0 ** j for j in range(k)])
            if self.name == "loss":
                xs = sorted({min(x, LOSS_MAX) for x in xs if x > self.good})
            return xs
        lo, hi = self.good, self.bad
        if hi - lo <= resolution * hi:
            return []
        return [_round(lo + (hi - lo) * i / (k + 1)) for i in range(1, k + 1)]

    def record(self, xs, verdicts):
        """Narrow the bracket with one round's verdicts (x, converged)."""
        self.rounds += 1
        self.ks.append(len(xs))
        fails = [x for x, ok in zip(xs, verdicts) if not ok]
        if fails:
            self.bad = min(fails + ([self.bad] if self.bad is not None else []))
        oks = [x for x, ok in zip(xs, verdicts) if ok and (self.bad is None or x < self.bad)]
        if oks:
            self.good = max([self.good] + oks)
        if self.name == "loss" and self.bad is None and self.good >= LOSS_MAX:
            self.done, self.note = True, f"converges up to the largest loss tried, {LOSS_MAX}"

    @property
    def monotone(self) -> bool:
        """No run above a failing value converged (in x)."""
        worst = min((x for x, ok, _ in self.runs if not ok), default=math.inf)
        return not any(ok and x > worst for x, ok, _ in self.runs)

    def report(self):
        conv = lambda x: None if x is None else float(self.value(x))    # noqa: E731
        runs = [[float(self.value(x)), ok, err] for x, ok, err in self.runs]
        out = {"margin": conv(self.good), "bracket": [conv(self.good), conv(self.bad)], "runs": runs,
               "outcomes": list(self.outcomes), "direction": self.direction, "rounds": self.rounds, "candidates": list(self.ks),
               "n_runs": len(runs), "monotone": self.monotone}
        if self.note:
            out["note"] = self.note
        return out


def _document(scenario, base: Deployment) -> dict:
    """The scenario's document with the base deployment written out and "auto" resolved (once:
    every run then takes the same method without its own stiffness estimate)."""
    from .simulation.stiffness import choose_method

    doc = copy.deepcopy(scenario.config)
    for key in ("extends", "name", "description"):
        doc.pop(key, None)
    doc["deployment"] = {k: v for k, v in dataclasses.asdict(base).items() if v is not None}
    sim = doc.setdefault("simulation", {})
    if scenario.problem.solver.method == "auto":
        sim["method"] = choose_method(scenario.problem, "numpy")[0]
    return doc


def _study(doc, name, factor=None, values=(), step_limit=None):
    from .studies import study_from_dict

    d = copy.deepcopy(doc)
    if step_limit is not None:
        d["simulation"]["step_limit"] = int(step_limit)
    spec = {"name": f"margins-{name}", "runs": 1, "seed": 0, "scenario": d,
            "outcome": {"distance_tolerance": TOLERANCES.distance, "shape_tolerance": TOLERANCES.shape,
                        "fold_tolerance": TOLERANCES.fold},
            "execution": {"engine": "numpy", "chunk_size": 1}}
    if factor is not None:
        spec["grid"] = {f"deployment.{factor}": [float(v) for v in values]}
    return study_from_dict(spec, label=f"margins of {name}")


def _row(table) -> dict:
    row = table.to_pylist()[0]
    row.pop("final_positions", None)
    return row


def _search(client, doc, searches, k, n_workers, resolution, max_runs, limit, progress):
    """Run the searches on ``client``: the base run and every factor's first round at once, then
    each factor's next round as soon as its own round is done (the factors do not wait for each
    other), with ``k`` values a round, or (``k`` None) the workers shared among the factors still
    searching. Returns (the base run's row, the number of runs)."""
    from distributed import as_completed

    from .studies import run_chunk

    ac = as_completed()
    pending = {}                     # future key -> search
    rounds = {}                      # search -> (xs, futures)
    n_runs = 0

    def submit(s):
        active = sum(not t.done for t in searches)
        xs = [] if s.done else s.candidates(k or max(1, math.ceil(n_workers / max(1, active))), resolution)
        if xs and len(s.runs) >= max_runs:
            s.note, xs = f"stopped at max_runs = {max_runs} before the resolution was reached", []
        xs = xs[:max_runs - len(s.runs)]
        if not xs:
            s.done = True
            return 0
        st = _study(doc, s.name, s.name, [s.value(x) for x in xs], limit)
        futs = [client.submit(run_chunk, st, i, pure=False, retries=1) for i in range(len(xs))]
        rounds[s] = (xs, futs)
        for f in futs:
            pending[f.key] = s
            ac.add(f)
        return len(futs)

    def finish(s):
        xs, futs = rounds.pop(s)
        got = [_row(f.result()) for f in futs]
        verdicts = [r["outcome"] == "converged" for r in got]
        for x, v, r in zip(xs, verdicts, got):
            s.runs.append((x, v, _metric(r)))
            s.outcomes.append(r["outcome"])
            if progress is not None:
                progress(s.name, s.value(x), v)
        s.record(xs, verdicts)
        return submit(s)

    base = client.submit(run_chunk, _study(doc, "base", step_limit=limit), 0, pure=False, retries=1)
    ac.add(base)
    n_runs = 1 + sum(submit(s) for s in searches)
    base_row, ready = None, []
    try:
        for fut in ac:
            if fut.key == base.key:
                base_row = _row(fut.result())
                ok = base_row["outcome"] == "converged"
                if progress is not None:
                    progress("base", None, ok)
                if not ok:
                    for s in searches:
                        s.done = True
                        s.note = f"the base deployment itself does not converge (outcome {base_row['outcome']})"
                    break
                for s in ready:
                    n_runs += finish(s)
                ready = []
                continue
            s = pending.pop(fut.key)
            if s in rounds and all(f.done() for f in rounds[s][1]):
                if base_row is None:           # a factor's verdicts count once the base converged
                    ready.append(s)
                else:
                    n_runs += finish(s)
    finally:
        left = [f for _, futs in rounds.values() for f in futs if not f.done()]
        if left:
            client.cancel(left)
    return base_row, n_runs


def _metric(row) -> float | None:
    e = row["final_max_abs_distance_error"]
    return None if e is None or not math.isfinite(e) else float(e)


def margins(scenario, *, factors=tuple(FACTORS), resolution: float = 0.05, candidates: int | None = None,
            max_runs: int = 40, client=None, scheduler: str | None = None, workers: int | None = None,
            progress=None) -> dict:
    """Margins of the sampled controller, one factor at a time, on Dask (module docstring).

    Parameters
    ----------
    scenario : Scenario
        ``fx.load_scenario(...)``; its ``[deployment]`` (or :data:`BASE`) gives the other
        factors' values. Its document is the ``[scenario]`` of every run's study.
    factors : sequence of str
        Among ``delay`` [s], ``rate`` [Hz], ``noise_position`` [m], ``loss`` (probability).
    resolution : float
        Relative width of the final bracket, in (0, 1) (default 5 %).
    candidates : int, optional
        Values of a factor evaluated at once in each round (k; k = 1 is bisection). Default
        ("auto" in the result): at each round the workers shared among the factors still
        searching, at least 1.
    max_runs : int
        Largest number of runs per factor (besides the base run).
    client : distributed.Client, optional
        The cluster to use (left running). Without one: a client of ``scheduler``, else a
        ``LocalCluster`` of ``workers`` processes, closed at the end.
    scheduler : str, optional
        Address of a running Dask scheduler.
    workers : int, optional
        Worker processes of the local cluster (default: one per core).
    progress : callable ``(factor, value, converged)``, optional
        Called after each run (the base run as factor ``"base"``).

    Returns
    -------
    dict: per factor ``margin`` (the largest value, or lowest rate, seen to converge; None when the
    base itself does not), ``bracket`` [converging, failing (None: none failed)], ``runs`` (value,
    converged, final largest ``|zt|`` [m]: the convergence metric), ``outcomes`` (each run's
    study outcome), ``direction``, ``rounds``, ``candidates`` (values per round), ``n_runs``,
    ``monotone`` (no value beyond a
    failing one converged); plus ``base`` (the deployment), ``tolerance_m``, ``resolution``,
    ``criterion``, ``step_limit``, ``candidates``, ``workers``, ``n_runs`` (all runs, the base
    included), ``rounds``, ``wall_time_s`` [s] (all of it) and ``cluster_start_s`` [s] (of which
    starting the local cluster or connecting to the scheduler).

    >>> import formatrix as fx
    >>> sc = fx.load_scenario("paper-position", overrides={"simulation": {"t_end": 1.0}})
    >>> margins(sc, factors=["jitter"])
    Traceback (most recent call last):
    ...
    formatrix.exceptions.FormatrixValueError: unknown factor 'jitter'; factors: delay, rate, noise_position, loss
    """
    if not hasattr(scenario, "config") or not hasattr(scenario, "problem"):
        raise FormatrixTypeError("margins() needs a scenario (fx.load_scenario(...)): its document is the "
                                 f"[scenario] of the runs' studies; got {type(scenario).__name__}")
    factors = list(factors)
    unknown = [f for f in factors if f not in FACTORS]
    if unknown:
        raise FormatrixValueError(f"unknown factor {unknown[0]!r}; factors: {', '.join(FACTORS)}")
    if not factors or len(set(factors)) != len(factors):
        raise FormatrixValueError(f"`factors` must name each factor once, at least one, got {factors!r}")
    if isinstance(resolution, bool) or not isinstance(resolution, (int, float)) or not 0 < resolution < 1:
        raise FormatrixValueError(f"`resolution` (the final bracket's width relative to its upper end) must be "
                                  f"in (0, 1), got {resolution!r}")
    for name, v in (("candidates", candidates), ("max_runs", max_runs)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise FormatrixValueError(f"`{name}` must be a positive integer, got {v!r}")
    if client is not None and (scheduler is not None or workers is not None):
        raise FormatrixValueError("give `client`, or `scheduler`, or `workers` (the local cluster's size): "
                                  "`scheduler` and `workers` make the client that `client` already is")
    if scheduler is not None and workers is not None:
        raise FormatrixValueError("`workers` sizes a local cluster; with `scheduler` the cluster is yours: give one")
    base = scenario.problem.deployment or BASE
    if scenario.problem.topology_changes:
        raise FormatrixValueError("margins need a scenario without [[events]]: a run cannot have both topology "
                                  "changes and a sampled deployment (yet)")
    doc = _document(scenario, base)
    t0 = time.perf_counter()
    own = None
    if client is None:
        from .studies.execute import _client

        client, own = _client(scheduler, workers)
    started = time.perf_counter() - t0
    try:
        n_workers = max(1, sum(client.nthreads().values()))
        k = candidates
        out = {"base": dataclasses.asdict(base), "tolerance_m": TOLERANCE_M, "resolution": resolution,
               "criterion": (f"study outcome 'converged': reaches t_end, final max |zt| <= {TOLERANCES.distance} m "
                             f"and shape error <= {TOLERANCES.shape} m"),
               "candidates": k if k is not None else "auto", "workers": n_workers}
        limit = max(MIN_STEP_LIMIT, int(math.ceil(STEPS_PER_PERIOD * 2 * scenario.problem.t_end * base.rate)))
        out["step_limit"] = limit
        searches = [_Search(f, base) for f in factors]
        base_row, n_runs = _search(client, doc, searches, k, n_workers, resolution, max_runs, limit, progress)
        ok = base_row["outcome"] == "converged"
        out["base_run"] = {"outcome": base_row["outcome"], "final_max_abs_distance_error": _metric(base_row),
                           "nsteps": int(base_row["nsteps"]), "wall_time_s": base_row["wall_time_s"]}
        for s in searches:
            out[s.name] = s.report()
            if not ok:
                out[s.name].update(margin=None, bracket=None)
        out.update(n_runs=n_runs, rounds=max(s.rounds for s in searches), cluster_start_s=started,
                   wall_time_s=time.perf_counter() - t0)
        return out
    finally:
        if own is not None:
            client.close()
            own.close()
        elif scheduler is not None:
            client.close()
