"""Many runs of one scenario from different initial states: :func:`simulate_batch`.

The runs share the closed loop, horizon, tolerances and output grid; only the initial state
differs. ``engine="numpy"`` loops :func:`formatrix.simulate`; ``engine="jax"`` integrates all
runs at once (scipy's DOP853 algorithm compiled with JAX, the runs along a batch axis, over
every CPU core or on the GPU). Either way each run ends as :func:`formatrix.simulate` would end
it (t_end, agents meeting, solver failure) and gets the same summary, computed from its final
state and its output samples by the same code.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .exceptions import FormatrixError, FormatrixTypeError, FormatrixValueError
from .simulation import ENGINES, InitialState, Problem, Result, resolve_problem
from .simulation.solvers import simulate as simulate_numpy
from .simulation.stiffness import resolve_method

if TYPE_CHECKING:              # imported where first used: its import costs every process 0.2-0.5 s
    import xarray as xr

__all__ = ["simulate_batch", "BatchResult"]

_STATE_KEYS = ("positions", "velocities", "angles", "angular_velocities", "zt")


@dataclass(frozen=True, eq=False)
class BatchResult:
    """The outcome of :func:`simulate_batch`.

    Attributes
    ----------
    summaries : list of dict, one per run, with the keys, names and units of a single run's
        ``summary.json`` (:func:`formatrix.analysis.summary`, docs/simulation.md) that the final
        state and the output samples give: ``run`` (its index), ``status``, ``message``,
        ``t_end`` [s] (where the run ended), ``min_pair_distance`` [m] (over the output samples)
        and ``min_pair_distance_time`` [s], ``final_max_abs_distance_error`` [m],
        ``final_kinetic_energy`` [J], ``final_leader_position_error`` or
        ``final_position_error_norm`` [m] (by controller), ``final_max_abs_angle_error`` [rad]
        (omni robots), ``solver`` (``method``, ``rtol``, ``atol``, ``nsteps``).
    final : dict of stacked final states: ``t`` (N,), ``positions`` (N, n, d), ``velocities``,
        and ``angles``, ``angular_velocities`` (N, n) for omni robots (quadrotors: quaternions
        (N, n, 4) and body rates (N, n, 3)).
    results : list of Result, or None (``full_results=False``).
    engine, wall_time_s, compile_time_s : how it ran.
    method_choice : str
        The method the runs took and why (``method = "auto"``: the stiffness estimate's verdict).
    observed : dict or None
        With ``observe=``: ``t`` (n_t,) the output grid, ``n_samples`` (N,) the samples of each
        run (a collision's last sample is the contact, time ``final["t"]``); the observation at
        the integrator's accepted points of each run (t = 0, the end of every accepted step but
        the one in which the run stopped, and a contact), reduced over them (:func:`observe_points`):
        ``observed_max`` (N, k) the largest value (NaN ignored), ``observed_after`` (N, k) [s]
        the time of the point following the last one at which it was reached (NaN if that is
        the last point), ``observed_last`` (N, k) the value at the last point (NaN for invalid
        runs); ``y_last`` (N, size) the state at the last sample and ``y_min_pair`` (N, size)
        the state at ``min_pair_time``.
    """

    summaries: list
    final: dict
    results: list | None
    engine: str
    wall_time_s: float
    compile_time_s: float = 0.0
    problem: Problem | None = field(default=None, repr=False)
    method_choice: str = ""
    observed: dict | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.summaries)

    @property
    def status(self) -> np.ndarray:
        """Status of every run, (N,) str."""
        return np.array([s["status"] for s in self.summaries])

    def status_counts(self) -> dict:
        """How many runs ended each way, e.g. ``{"success": 97, "collision": 3}``."""
        keys, counts = np.unique(self.status, return_counts=True)
        return {str(k): int(c) for k, c in zip(keys, counts)}

    def to_dataset(self) -> xr.Dataset:
        """The summaries and final states as an ``xarray.Dataset`` over a ``run`` dimension."""
        N = len(self)
        dv = {}
        for key in self.summaries[0] if N else ():
            if key == "run":
                continue
            if key == "solver":
                dv["nsteps"] = (("run",), np.array([s["solver"]["nsteps"] for s in self.summaries]))
                continue
            dv[key] = (("run",), np.array([s[key] for s in self.summaries]))
        axes = ("agent", "axis")
        dv["final_positions"] = (("run",) + axes, self.final["positions"], {"units": "m"})
        dv["final_velocities"] = (("run",) + axes, self.final["velocities"], {"units": "m/s"})
        if "angles" in self.final and np.ndim(self.final["angles"]) == 3:      # quadrotors
            dv["final_attitude"] = (("run", "agent", "quaternion"), self.final["angles"], {"units": "1"})
            dv["final_body_rates"] = (("run", "agent", "body_axis"), self.final["angular_velocities"], {"units": "rad/s"})
        elif "angles" in self.final:
            dv["final_angles"] = (("run", "agent"), self.final["angles"], {"units": "rad"})
            dv["final_angular_velocities"] = (("run", "agent"), self.final["angular_velocities"], {"units": "rad/s"})
        import xarray as xr     # at first use (see simulation/result.py)

        return xr.Dataset(dv, coords={"run": np.arange(N)}, attrs={"engine": self.engine,
                                                                      "wall_time_s": self.wall_time_s})


def _stacked_initials(problem: Problem, initial_conditions) -> list[InitialState]:
    if isinstance(initial_conditions, dict):
        unknown = set(initial_conditions) - set(_STATE_KEYS)
        if unknown:
            k = sorted(unknown)[0]
            raise FormatrixValueError(f"`initial_conditions` has the unknown key {k!r}; keys: {', '.join(_STATE_KEYS)}")
        if "positions" not in initial_conditions:
            raise FormatrixValueError("`initial_conditions` as a dict needs `positions` (N, n, d)")
        arrs = {k: np.asarray(v, dtype=float) for k, v in initial_conditions.items()}
        N = arrs["positions"].shape[0]
        for k, v in arrs.items():
            if v.shape[0] != N:
                raise FormatrixValueError(f"`initial_conditions[{k!r}]` holds {v.shape[0]} runs, `positions` holds {N}")
        base = problem.initial
        out = []
        for q in range(N):
            kw = {k: getattr(base, k) for k in _STATE_KEYS}
            kw.update({k: v[q] for k, v in arrs.items()})
            if "velocities" not in arrs and kw["velocities"] is None:
                kw["velocities"] = np.zeros_like(arrs["positions"][q])
            out.append(InitialState(**kw))
        return out
    try:
        items = list(initial_conditions)
    except TypeError:
        raise FormatrixTypeError("`initial_conditions` must be a sequence of InitialState or a dict of stacked "
                                 f"arrays, got {type(initial_conditions).__name__}") from None
    for k, it in enumerate(items):
        if not isinstance(it, InitialState):
            raise FormatrixTypeError(f"`initial_conditions[{k}]` must be an InitialState, got {type(it).__name__}")
    return items


def _summaries(problem: Problem, t_final, Y_final, status, message, mp, mpt, nsteps):
    """Per-run summary dicts from the final states (vectorised diagnostics)."""
    cl = problem.closed_loop
    N = len(status)
    opts = problem.solver
    out = [{"run": q, "status": str(status[q]), "message": str(message[q]), "t_end": float(t_final[q]),
            "min_pair_distance": float(mp[q]), "min_pair_distance_time": float(mpt[q]),
            "solver": {"method": opts.method, "rtol": opts.rtol, "atol": opts.atol, "nsteps": int(nsteps[q])}}
           for q in range(N)]
    ok = [q for q in range(N) if np.all(np.isfinite(Y_final[q]))]
    diag = {}
    if ok:
        with np.errstate(all="ignore"):
            try:
                diag = cl.diagnostics_batch(np.asarray(t_final)[ok], np.asarray(Y_final)[ok])
            except FormatrixError:
                diag = {}
    nan = float("nan")
    for p, q in enumerate(ok if diag else ()):
        s = out[q]
        s["final_max_abs_distance_error"] = float(np.max(np.abs(diag["distance_errors"][p])))
        s["final_kinetic_energy"] = float(diag["kinetic_energy"][p])
        if "leader_error" in diag:
            s["final_leader_position_error"] = float(np.linalg.norm(diag["leader_error"][p][:2]))
        if "position_error" in diag:
            s["final_position_error_norm"] = float(np.linalg.norm(diag["position_error"][p]))
        if "angle_error" in diag:
            s["final_max_abs_angle_error"] = float(np.max(np.abs(diag["angle_error"][p])))
    keys = {"final_max_abs_distance_error", "final_kinetic_energy"} | {k for s in out for k in s}
    for s in out:
        for k in keys:
            s.setdefault(k, nan)
    return out


def flat_states(layout, result, index=slice(None)):
    """The flat states (``ClosedLoop.initial_state`` layout) of a :class:`Result`'s samples
    ``index`` (all: (n_t, size); one index: (size,))."""
    lay, res = layout, result
    return lay.pack(res.positions[index], (res.speeds if lay.nonholonomic else res.velocities)[index],
                    (res.attitude if lay.attitude else res.angles)[index] if lay.rigid else None,
                    (res.body_rates if lay.attitude else res.angular_velocities)[index] if lay.rigid else None,
                    res.dataset["controller_zt"].values[index] if lay.m_dynamic else None)


def observe_points(observe, closed_loop, t, Y):
    """``observe(closed_loop, t, Y)`` with numpy at the points ``t`` (P,), ``Y`` (P, size) of one
    run, reduced as the JAX engine's compiled loop reduces them: ``(largest (k,) (NaN ignored),
    after (k,), last (k,))``, ``after`` the time of the point following the last one at which
    the largest value was reached (NaN if that is the last point, or every value is NaN). A
    point where the model cannot be evaluated (a degenerate state) gives NaN.

    >>> top, after, last = observe_points(lambda cl, t, y: y, None, np.arange(4.0), np.c_[[3.0, 1, 3, 2]])
    >>> top.tolist(), after.tolist(), last.tolist()
    ([3.0], [3.0], [2.0])
    """
    t = np.asarray(t, dtype=float)
    V = observe_each(observe, closed_loop, t, Y)
    with np.errstate(all="ignore"):
        top = np.fmax.reduce(V, axis=0)
    after = np.full(V.shape[1], np.nan)
    for j in range(V.shape[1]):
        hits = np.flatnonzero(V[:, j] == top[j])
        if hits.size and hits[-1] + 1 < t.size:
            after[j] = t[hits[-1] + 1]
    return top, after, V[-1]


def observe_each(observe, closed_loop, t, Y, width: int | None = None) -> np.ndarray:
    """``observe(closed_loop, t, Y)`` with numpy on all the states ``Y`` (P, size) at once, (P, k);
    if the model cannot be evaluated at some state (a degenerate one), state by state with NaN
    rows there (``width``: k if known)."""
    t = np.asarray(t, dtype=float)
    with np.errstate(all="ignore"):
        try:
            V = np.asarray(observe(closed_loop, t, Y), dtype=float)
            if V.shape[0] == t.size:
                return V
        except (FormatrixError, FloatingPointError):
            pass
        rows = []
        for k in range(t.size):
            try:
                rows.append(np.asarray(observe(closed_loop, float(t[k]), Y[k]), dtype=float))
            except (FormatrixError, FloatingPointError):
                rows.append(None)
    width = next((r.shape[-1] for r in rows if r is not None), width or 1)
    return np.array([np.full(width, np.nan) if r is None else r for r in rows])


def _observed_numpy(problem, observe, Y0, valid):
    """The ``BatchResult.observed`` arrays of a numpy batch before its runs (NaN for invalid runs)."""
    from .simulation import output_grid

    N = Y0.shape[0]
    q0 = int(np.flatnonzero(valid)[0]) if valid.any() else None
    k = 1 if q0 is None else np.shape(observe(problem.closed_loop, 0.0, Y0[q0]))[-1]
    out = {"t": output_grid(problem), "n_samples": np.zeros(N, np.int64), "y_last": Y0.copy(), "y_min_pair": Y0.copy()}
    for key in ("observed_max", "observed_after", "observed_last"):
        out[key] = np.full((N, k), np.nan)
    return out


def _observe_run(observed, q, observe, closed_loop, res, y0, points):
    """Run ``q``'s observation at its accepted points: t = 0, the step ends its step loop recorded
    (``points``), and its contact (a collision's last sample)."""
    lay = closed_loop.layout
    t = [0.0] + [p[0] for p in points]
    Y = [y0] + [p[1] for p in points]
    if res.status == "collision":
        t.append(float(res.t[-1]))
        Y.append(flat_states(lay, res, -1))
    top, after, last = observe_points(observe, closed_loop, np.array(t), np.array(Y))
    observed["observed_max"][q], observed["observed_after"][q], observed["observed_last"][q] = top, after, last
    observed["n_samples"][q] = res.t.size
    observed["y_last"][q] = flat_states(lay, res, -1)
    observed["y_min_pair"][q] = flat_states(lay, res, int(np.argmin(np.abs(res.t - res.min_pair_distance_time))))


def simulate_batch(scenario, initial_conditions, *, engine: str = "numpy", full_results: bool = False,
                   progress=None, chunk: int | None = None, observe=None, **overrides) -> BatchResult:
    """Run one scenario from many initial states.

    Parameters
    ----------
    scenario : Scenario or Problem
        The model, horizon, tolerances and output grid shared by every run.
    initial_conditions : sequence of InitialState, or dict of stacked arrays
        ``positions`` (N, n, d) [m], ``velocities`` (N, n, d) [m/s], for omni robots ``angles`` and
        ``angular_velocities`` (N, n); keys left out take the scenario's initial values.
    engine : "numpy" (a loop over :func:`formatrix.simulate`) or "jax" (all runs at once).
    full_results : bool
        Also keep every run's full :class:`~formatrix.simulation.Result` (memory grows with N).
    progress : callable ``(done, total)``, optional: after each run (numpy) or each compiled
        chunk of runs (jax).
    chunk : int, optional
        jax engine: at most this many runs per compiled call (default 4096; the runs go in equal chunks).
    observe : callable ``observe(closed_loop, t, y) -> (..., k)``, optional
        A few numbers of the state (array API, batch-first; a module-level function, or a pytree
        such as :class:`formatrix.studies.outcome.SampleObservables`, whose data are arguments
        of the JAX engine's compiled program) evaluated at the integrator's accepted points of
        every run (t = 0 and every accepted step's end: the JAX engine with the vector field's
        evaluation there, inside its compiled loop; the numpy engine on the points its step loop
        records) and reduced over them (largest value, the point after the last where it was
        reached, last value), returned in ``BatchResult.observed`` (what a study needs per run;
        on JAX instead of the trajectories).
    **overrides
        Fields of the Problem to replace (e.g. ``t_end=10``).

    Returns
    -------
    BatchResult

    A run whose initial state is invalid (agents in contact, wrong shapes) is reported with
    status ``"invalid"`` and not integrated.

    >>> import formatrix as fx
    >>> sc = fx.load_scenario("paper-leader")
    >>> ini = sc.problem.initial
    >>> shifted = fx.InitialState(positions=ini.positions + 0.1, velocities=ini.velocities,
    ...                           angles=ini.angles, angular_velocities=ini.angular_velocities)
    >>> out = fx.simulate_batch(sc, [ini, shifted], t_end=0.5)
    >>> len(out), out.status_counts()
    (2, {'success': 2})
    """
    problem = resolve_problem(scenario, overrides, engine, "simulate_batch")
    # "auto" is resolved once, at the scenario's own initial state: every run takes the same method
    problem, choice = resolve_method(problem, "jax" if engine == "jax" else "numpy")
    if observe is not None and engine != "numpy" and full_results:
        raise FormatrixValueError("`observe` runs inside the JAX engine's compiled loop instead of the trajectories: "
                                  "it needs full_results=False there")
    if engine == "numpy" and chunk is not None:
        raise FormatrixValueError("`chunk` (runs per compiled call) applies to engine='jax'; the numpy engine "
                                  "runs one start at a time")
    initials = _stacked_initials(problem, initial_conditions)
    N = len(initials)
    cl = problem.closed_loop
    lay = cl.layout
    size = lay.size
    Y0 = np.full((N, size), np.nan)
    valid = np.zeros(N, bool)
    bad_msg = {}
    for q, ini in enumerate(initials):
        try:
            Y0[q] = dataclasses.replace(problem, initial=ini).y0()
            valid[q] = True
        except FormatrixError as exc:
            bad_msg[q] = f"invalid initial state: {exc}"
    status = np.array(["invalid"] * N, dtype=object)
    message = np.array([bad_msg.get(q, "") for q in range(N)], dtype=object)
    t_final = np.zeros(N)
    Y_final = Y0.copy()
    mp = np.full(N, np.nan)
    mpt = np.full(N, np.nan)
    nsteps = np.zeros(N, np.int64)
    results = [None] * N if full_results else None
    observed = None
    compile_s = 0.0
    wall0 = time.perf_counter()
    idx = np.flatnonzero(valid)
    if engine == "numpy":
        if observe is not None:
            observed = _observed_numpy(problem, observe, Y0, valid)
        for c, q in enumerate(idx):
            points = [] if observe is not None else None
            res = simulate_numpy(dataclasses.replace(problem, initial=initials[q]), step_points=points)
            if observe is not None:
                _observe_run(observed, q, observe, cl, res, Y0[q], points)
            status[q], message[q] = res.status, res.message
            t_final[q] = res.t[-1]
            Y_final[q] = flat_states(lay, res, -1)
            mp[q], mpt[q] = res.min_pair_distance, res.min_pair_distance_time
            nsteps[q] = res.solver_stats["nsteps"]
            if full_results:
                results[q] = res
            if progress is not None:
                progress(c + 1, idx.size)
    else:
        import importlib

        try:
            mod = importlib.import_module(ENGINES[engine])
        except ImportError as exc:
            raise FormatrixValueError(f"engine {engine!r} is not installed ({exc}); install it with "
                                      f"`pip install formatrix[{engine}]`") from None
        if idx.size:
            kw = {} if observe is None else {"observe": observe}
            out = mod.simulate_many(problem, Y0[idx], full=full_results, chunk=chunk, progress=progress, **kw)
            if observe is not None:
                observed = {"t": out["t"], "n_samples": np.zeros(N, np.int64), "y_last": Y0.copy(),
                            "y_min_pair": Y0.copy()}
                for key in ("n_samples", "y_last", "y_min_pair", "observed_max", "observed_after", "observed_last"):
                    if key not in observed:
                        observed[key] = np.zeros((N,) + out[key].shape[1:], out[key].dtype)
                        if out[key].dtype.kind == "f":
                            observed[key][:] = np.nan
                    observed[key][idx] = out[key]
            compile_s = float(out["compile_time_s"])
            status[idx], message[idx] = out["status"], out["message"]
            t_final[idx], Y_final[idx] = out["t_final"], out["y_final"]
            mp[idx], mpt[idx], nsteps[idx] = out["min_pair_distance"], out["min_pair_time"], out["nsteps"]
            if full_results:
                for p, q in enumerate(idx):
                    k = int(out["n_samples"][p])
                    t = out["t"][:k].copy()
                    if status[q] == "collision":
                        t[-1] = out["t_final"][p]
                    stats = {"method": problem.solver.method, "engine": engine, "rtol": problem.solver.rtol,
                             "atol": problem.solver.atol, "nsteps": int(out["nsteps"][p])}
                    results[q] = Result.from_run(dataclasses.replace(problem, initial=initials[q]), t,
                                                 out["ys"][p, :k], str(status[q]), str(message[q]), stats)
    wall = time.perf_counter() - wall0
    summaries = _summaries(problem, t_final, Y_final, status, message, mp, mpt, nsteps)
    r, v, phi, w, _ = lay.unpack(Y_final)
    final = {"t": t_final, "positions": np.array(r), "velocities": np.array(cl.plant.position_rates(phi, v))}
    if lay.rigid:
        final["angles"], final["angular_velocities"] = np.array(phi), np.array(w)
    return BatchResult(summaries=summaries, final=final, results=results, engine=engine, wall_time_s=wall,
                       compile_time_s=compile_s, problem=problem,
                       method_choice=choice.get("method_choice") or f"{problem.solver.method} (named)",
                       observed=observed)
