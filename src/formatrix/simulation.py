"""Simulation: the only place that integrates. :func:`simulate` and the :class:`Result`.

The integrator is one of scipy's ``OdeSolver`` classes (those behind ``solve_ivp``:
DOP853 by default, RK45, RK23, Radau, BDF, LSODA) driven step by step here rather than
through ``solve_ivp`` itself, so that a run can report progress, stop cleanly on a
collision, a solver failure, a non-finite or degenerate state or Ctrl-C, and still
return everything it computed up to that point. Outputs are sampled from each step's
dense output on a uniform grid.
"""

from __future__ import annotations

import json
import math
import os
import time as _time
from dataclasses import dataclass, field

import numpy as np
import scipy.integrate as si
import xarray as xr
from scipy.optimize import brentq
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from . import _validate
from .closedloop import ClosedLoop
from .exceptions import DegenerateConfigurationError, FormatrixError, FormatrixTypeError, FormatrixValueError

__all__ = ["SolverOptions", "InitialState", "Problem", "Result", "simulate", "min_pair_distance"]

METHODS = {"DOP853": si.DOP853, "RK45": si.RK45, "RK23": si.RK23, "Radau": si.Radau, "BDF": si.BDF, "LSODA": si.LSODA}

#: Engines: name -> module providing ``simulate(problem, progress=None) -> Result``.
ENGINES = {"numpy": __name__, "jax": "formatrix.engines.jax_engine"}

#: Largest number of output samples and of forced solver steps one run may ask for.
MAX_SAMPLES = 1e6
MAX_STEPS = 1e8

#: Above this many agents, pair distances use a k-d tree instead of all pairs.
PAIRWISE_LIMIT = 1500


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """Integrator settings.

    method : one of DOP853 (default: explicit 8th order, the loops are non-stiff), RK45,
        RK23, Radau, BDF, LSODA.
    rtol, atol : tolerances (defaults 1e-8, 1e-10: final errors of 1e-6 m need atol << 1e-6).
    max_step : float [s], largest step (default inf).
    output_dt : float [s], spacing of the sampled output (default 0.02 s).
    """

    method: str = "DOP853"
    rtol: float = 1e-8
    atol: float = 1e-10
    max_step: float = math.inf
    output_dt: float = 0.02

    def __post_init__(self):
        if self.method not in METHODS:
            from .exceptions import suggest
            raise FormatrixValueError(f"`method` must be one of {sorted(METHODS)}, got {self.method!r}{suggest(self.method, METHODS)}")
        _validate.scalar(self.rtol, "rtol", positive=True)
        _validate.scalar(self.atol, "atol", positive=True)
        if not (isinstance(self.max_step, (int, float)) and self.max_step > 0):
            raise FormatrixValueError(f"`max_step` must be > 0 s, got {self.max_step!r}")
        _validate.scalar(self.output_dt, "output_dt", positive=True, unit="s")
        if self.rtol < 1e-13:
            raise FormatrixValueError(f"`rtol` must be >= 1e-13 (below that it is beneath double precision), got {self.rtol}")


@dataclass(frozen=True, kw_only=True)
class InitialState:
    """Initial condition: positions (n, d) [m], velocities (n, d) [m/s], and for rigid
    bodies angles (n,) [rad] and angular velocities (n,) [rad/s]; ``zt`` (m,) [m] for the
    dynamic formation law (default: on the Casimir leaf)."""

    positions: np.ndarray
    velocities: np.ndarray
    angles: np.ndarray | None = None
    angular_velocities: np.ndarray | None = None
    zt: np.ndarray | None = None


@dataclass(frozen=True, kw_only=True, eq=False)
class Problem:
    """Everything one run needs: the closed loop, the initial state, the horizon and options.

    collision_distance : float [m]
        The run stops when two agents come closer than this ("agents meet").
    near_distance : float [m] or None
        Record an event each time a pair comes closer than this.
    config : dict
        The configuration that produced the problem (kept in the result).
    """

    closed_loop: ClosedLoop
    initial: InitialState
    t_end: float
    solver: SolverOptions = field(default_factory=SolverOptions)
    collision_distance: float = 0.05
    near_distance: float | None = None
    snapshot_times: tuple = ()
    name: str = "run"
    config: dict = field(default_factory=dict)

    def __post_init__(self):
        _validate.scalar(self.t_end, "t_end", positive=True, unit="s")
        _validate.scalar(self.collision_distance, "collision_distance", nonnegative=True, unit="m")
        if self.near_distance is not None:
            _validate.scalar(self.near_distance, "near_distance", positive=True, unit="m")
        samples = self.t_end / self.solver.output_dt
        if samples > MAX_SAMPLES:
            raise FormatrixValueError(
                f"`output_dt` = {self.solver.output_dt} s gives {samples:.3g} samples over t_end = {self.t_end} s; "
                f"at most {MAX_SAMPLES:.0e} are kept (raise output_dt)")
        if self.t_end / self.solver.max_step > MAX_STEPS:
            raise FormatrixValueError(
                f"`max_step` = {self.solver.max_step} s needs more than {MAX_STEPS:.0e} steps over t_end = {self.t_end} s")

    def y0(self) -> np.ndarray:
        cl = self.closed_loop
        n, d = cl.graph.n, cl.plant.d
        ini = self.initial
        r = _validate.positions(ini.positions, "initial positions", n=n)
        if r.shape[1] != d:
            raise FormatrixValueError(f"initial positions must be ({n}, {d}), got {r.shape}")
        v = _validate.float_array(ini.velocities, "initial velocities", shape=(n, d))
        phi = w = None
        if cl.plant.rigid_body:
            phi = np.zeros(n) if ini.angles is None else _validate.float_array(ini.angles, "initial angles", shape=(n,))
            w = np.zeros(n) if ini.angular_velocities is None else _validate.float_array(ini.angular_velocities, "initial angular velocities", shape=(n,))
        zt = None if ini.zt is None else _validate.float_array(ini.zt, "initial zt", shape=(cl.graph.m,))
        dmin, i, j = min_pair_distance(r)
        if dmin <= self.collision_distance:
            raise DegenerateConfigurationError(
                f"initial positions of agents {cl.graph.label(i)} and {cl.graph.label(j)} are {dmin:.6g} m apart, "
                f"at or below the collision distance {self.collision_distance} m"
                + (" (they coincide)" if dmin == 0 else "")
            )
        return cl.initial_state(r, v, phi, w, zt)


def min_pair_distance(positions) -> tuple[float, int, int]:
    """Smallest distance over ALL pairs of agents and the pair, ``(d [m], i, j)``.

    >>> min_pair_distance(np.array([[0.0, 0], [3, 0], [0, 1]]))
    (1.0, 0, 2)
    """
    r = np.asarray(positions, dtype=float)
    n = r.shape[0]
    if n <= PAIRWISE_LIMIT:
        dist = pdist(r)
        k = int(np.argmin(dist))
        # invert the condensed index k -> (i, j)
        i = int(n - 2 - np.floor(np.sqrt(-8 * k + 4 * n * (n - 1) - 7) / 2.0 - 0.5))
        j = int(k + i + 1 - n * (n - 1) // 2 + (n - i) * ((n - i) - 1) // 2)
        return float(dist[k]), i, j
    dd, ii = cKDTree(r).query(r, k=2)
    a = int(np.argmin(dd[:, 1]))
    b = int(ii[a, 1])
    return float(dd[a, 1]), min(a, b), max(a, b)


def _near_pairs(r, radius):
    n = r.shape[0]
    if n <= PAIRWISE_LIMIT:
        i, j = np.triu_indices(n, 1)
        dist = np.linalg.norm(r[i] - r[j], axis=1)
        sel = dist < radius
        return set(zip(i[sel].tolist(), j[sel].tolist()))
    return cKDTree(r).query_pairs(radius)


# ---------------------------------------------------------------------------- shared by every engine
def output_grid(problem: "Problem") -> np.ndarray:
    """The output samples of a run [s]: every ``output_dt``, the snapshot times and t_end."""
    opts = problem.solver
    t_end = float(problem.t_end)
    grid = np.arange(0.0, t_end + 0.5 * opts.output_dt, opts.output_dt)
    return np.union1d(grid[grid <= t_end], [t for t in problem.snapshot_times if 0 <= t <= t_end] + [t_end])


def contact_gap(problem: "Problem", y) -> float:
    """The smallest pair distance minus the collision distance [m] at the flat state y."""
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    return min_pair_distance(np.asarray(y)[:n * d].reshape(n, d))[0] - problem.collision_distance


def locate_contact(problem: "Problem", sol, a: float, b: float) -> float:
    """The time in [a, b] [s] at which agents meet on the dense output ``sol`` (brentq to 1e-12 s;
    b when they are already in contact at a)."""
    gap = lambda tt: contact_gap(problem, sol(tt))  # noqa: E731
    return brentq(gap, a, b, xtol=1e-12) if gap(a) > 0 else b


def collision_message(problem: "Problem", y, t: float, *, on_samples: bool = False) -> str:
    """The message of a run that stopped because two agents met at time t [s], state y."""
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    dmin, i, j = min_pair_distance(np.asarray(y)[:n * d].reshape(n, d))
    where = f"by t = {t:.6g} s" if on_samples else f"at t = {t:.6g} s"
    return (f"agents {cl.graph.label(i)} and {cl.graph.label(j)} met {where} (distance {dmin:.4g} m <= collision "
            f"distance {problem.collision_distance} m" + (", found on the output samples)" if on_samples else ")"))


def failure_message(method: str, t: float, reason: str) -> str:
    """The message of a run whose solver failed at time t [s]."""
    return f"the {method} solver failed at t = {t:.6g} s: {reason}"


def non_finite_message(t: float) -> str:
    return f"the state became non-finite at t = {t:.6g} s"


class _ContactGuard:
    """``gap(y)``: the smallest pair distance minus the contact distance [m], or a positive
    lower bound of it when that suffices to show no pair is in contact.

    After an exact (all-pairs) check at positions r0 with minimum d0, every pair distance at
    positions r is at least ``d0 - 2 max_i |r_i - r0_i|`` (triangle inequality). While that bound
    stays above the contact distance the O(n log n) check is skipped; the sign of the returned
    value is always the sign of the exact gap, so collisions are found exactly as before.
    """

    def __init__(self, n: int, d: int, contact: float):
        self.k, self.shape, self.contact = n * d, (n, d), float(contact)
        self.r0 = None
        self.d0 = 0.0

    def __call__(self, y) -> float:
        r = y[:self.k].reshape(self.shape)
        if self.r0 is not None:
            dr = r - self.r0
            bound = self.d0 - 2.0 * math.sqrt(float(np.max(np.einsum("ij,ij->i", dr, dr))))
            if bound > self.contact:
                return bound - self.contact
        dmin = min_pair_distance(r)[0]
        self.r0, self.d0 = r.copy(), dmin
        return dmin - self.contact


class _Progress:
    def __init__(self, callback, t_end):
        self.callback, self.t_end, self.last = callback, t_end, -1.0

    def __call__(self, t, final=False):
        if self.callback is None:
            return
        now = _time.monotonic()
        if final or now - self.last >= 0.5:
            self.last = now
            self.callback(t, self.t_end)


#: Solver options that simulate() and simulate_batch() take directly (fields of SolverOptions).
SOLVER_KEYS = ("method", "rtol", "atol", "max_step", "output_dt")


def resolve_problem(problem, overrides: dict, engine: str, caller: str, initial=None) -> Problem:
    """The :class:`Problem` behind ``problem`` (a Problem, a scenario, or a ClosedLoop with its
    ``initial`` state and ``t_end`` among the overrides) with ``overrides`` applied: solver
    options (``method``, ``rtol``, ...) replace those of ``problem.solver``, the rest are fields
    of the Problem; the engine name is checked. Shared by :func:`simulate` and ``simulate_batch``."""
    import dataclasses

    overrides = dict(overrides)
    solver = {k: overrides.pop(k) for k in SOLVER_KEYS if k in overrides}
    if isinstance(problem, ClosedLoop):
        if initial is None:
            raise FormatrixTypeError(f"{caller}(closed_loop, initial, t_end=...) needs the initial state "
                                     "(an InitialState) as its second argument")
        if "t_end" not in overrides:
            raise FormatrixTypeError(f"{caller}(closed_loop, initial, t_end=...) needs `t_end` [s]")
        if not isinstance(initial, InitialState):
            raise FormatrixTypeError(f"`initial` must be an InitialState, got {type(initial).__name__}")
        problem = Problem(closed_loop=problem, initial=initial, t_end=overrides.pop("t_end"))
        initial = None
    if hasattr(problem, "to_problem") and not isinstance(problem, Problem):
        problem = problem.to_problem()
    if not isinstance(problem, Problem):
        raise FormatrixTypeError(f"{caller}() needs a Problem, a scenario or a ClosedLoop, got {type(problem).__name__}")
    if initial is not None:
        if not isinstance(initial, InitialState):
            raise FormatrixTypeError(f"`initial` must be an InitialState, got {type(initial).__name__}")
        overrides["initial"] = initial
    if solver:
        try:
            overrides["solver"] = dataclasses.replace(problem.solver, **solver)
        except TypeError as exc:  # pragma: no cover - SOLVER_KEYS are its fields
            raise FormatrixTypeError(f"unknown {caller}() solver option: {exc}") from None
    if overrides:
        fields = {f.name for f in dataclasses.fields(Problem)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            from .exceptions import suggest
            raise FormatrixTypeError(f"unknown {caller}() option {unknown[0]!r}; options: "
                                     f"{', '.join(sorted(fields - {'closed_loop', 'config'}) + list(SOLVER_KEYS))}"
                                     f"{suggest(unknown[0], list(fields) + list(SOLVER_KEYS))}")
        problem = dataclasses.replace(problem, **overrides)
    if engine not in ENGINES:
        from .exceptions import suggest
        raise FormatrixValueError(f"`engine` must be one of {', '.join(repr(e) for e in ENGINES)}, got {engine!r}"
                                  f"{suggest(engine, ENGINES)}")
    return problem


def simulate(problem, initial=None, *, engine: str = "numpy", progress=None, **overrides):
    """Integrate a closed loop and return its :class:`Result`.

    Parameters
    ----------
    problem : Problem, a scenario (any object with ``to_problem()``) or a ClosedLoop
        A ClosedLoop needs ``initial`` and ``t_end``: ``simulate(loop, initial, t_end=20)``.
    initial : InitialState, optional
        The initial state (replaces the problem's).
    engine : str
        ``"numpy"`` (default: scipy's integrators, vectorised over edges, O(n + m) memory)
        or ``"jax"`` (the optional extra ``formatrix[jax]``: JAX + diffrax, jit-compiled).
    progress : callable ``(t, t_end)``, optional
        Called at most twice a second during the run.
    **overrides
        Solver options ``method``, ``rtol``, ``atol``, ``max_step``, ``output_dt`` and fields of
        :class:`Problem` (``t_end=10``, ``collision_distance=...``); anything else is an error.

    The run stops cleanly (``result.status`` says why) when two agents meet, the solver
    fails, the state becomes non-finite or degenerate, or on KeyboardInterrupt; the result
    then holds everything up to that moment.
    """
    problem = resolve_problem(problem, overrides, engine, "simulate", initial)
    if engine != "numpy":
        import importlib

        try:
            mod = importlib.import_module(ENGINES[engine])
        except ImportError as exc:
            raise FormatrixValueError(f"engine {engine!r} is not installed ({exc}); install it with `pip install formatrix[{engine}]`") from None
        return mod.simulate(problem, progress=progress)
    cl = problem.closed_loop
    opts = problem.solver
    y0 = problem.y0()
    t_end = float(problem.t_end)
    grid = output_grid(problem)
    prog = _Progress(progress, t_end)

    nfev = [0]

    def fun(t, y):
        nfev[0] += 1
        ydot = cl.rhs(t, y)
        if not np.isfinite(ydot).all():
            raise FloatingPointError(f"the right-hand side is not finite at t = {t:.6g} s")
        return ydot

    wall0 = _time.perf_counter()
    status, message = "success", "the run reached t_end"
    ts, ys = [0.0], [y0.copy()]
    nsteps = 0
    solver = None
    lay = cl.layout
    contact = problem.collision_distance
    gap = _ContactGuard(cl.graph.n, cl.plant.d, contact)

    try:
        with np.errstate(divide="raise", invalid="raise", over="raise"):
            solver = METHODS[opts.method](fun, 0.0, y0, t_end, rtol=opts.rtol, atol=opts.atol, max_step=opts.max_step)
            idx = 1
            while solver.status == "running":
                msg = solver.step()
                nsteps += 1
                if solver.status == "failed":
                    status, message = "solver_failure", failure_message(opts.method, solver.t, msg)
                    break
                t_old, t_new = solver.t_old, solver.t
                sol = solver.dense_output()
                j = int(np.searchsorted(grid, t_new, side="right"))
                new_t = grid[idx:j]
                new_y = [sol(t) for t in new_t]
                if not np.all(np.isfinite(solver.y)) or any(not np.all(np.isfinite(y)) for y in new_y):
                    status, message = "non_finite", non_finite_message(t_new)
                    break
                # agents meeting: check at the samples and at the step end
                checks = list(zip(new_t, new_y)) + [(t_new, solver.y)]
                hit = None
                t_prev = t_old
                for tc, yc in checks:
                    if gap(yc) <= 0:
                        hit = (t_prev, tc)
                        break
                    t_prev = tc
                if hit is not None:
                    tc = locate_contact(problem, sol, *hit)
                    keep = new_t < tc
                    ts += list(new_t[keep])
                    ys += [y for y, kk in zip(new_y, keep) if kk]
                    ts.append(float(tc))
                    ys.append(sol(tc))
                    status, message = "collision", collision_message(problem, ys[-1], tc)
                    break
                ts += list(new_t)
                ys += new_y
                idx = j
                prog(t_new)
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted by the user at t = {ts[-1]:.6g} s"
    except (DegenerateConfigurationError, FloatingPointError) as exc:
        status, message = ("degenerate" if isinstance(exc, DegenerateConfigurationError) else "non_finite",
                           f"the run stopped at t = {ts[-1]:.6g} s: {exc}")
    prog(ts[-1], final=True)
    wall = _time.perf_counter() - wall0
    stats = {
        "method": opts.method, "rtol": opts.rtol, "atol": opts.atol,
        "nfev": int(nfev[0]), "njev": int(getattr(solver, "njev", 0) or 0), "nlu": int(getattr(solver, "nlu", 0) or 0),
        "nsteps": int(nsteps), "wall_time_s": float(wall),
    }
    return Result.from_run(problem, np.array(ts), np.array(ys), status, message, stats)


def _series(cl: ClosedLoop, t, Y):
    """Per-sample diagnostics stacked time-first.

    Evaluated for many samples at once (:meth:`ClosedLoop.diagnostics_batch`, in chunks that
    bound the memory); a chunk holding a degenerate state falls back to one sample at a time,
    and the samples that fail are NaN.
    """
    t = np.asarray(t, dtype=float)
    Y = np.asarray(Y, dtype=float)
    nt = t.shape[0]
    width = max(cl.graph.m, cl.graph.n * cl.plant.d, 1)
    chunk = max(1, min(nt, 1_000_000 // width))
    pieces = []
    with np.errstate(all="ignore"):
        for i0 in range(0, nt, chunk):
            sl = slice(i0, min(nt, i0 + chunk))
            try:
                pieces.append((sl, cl.diagnostics_batch(t[sl], Y[sl])))
                continue
            except (FormatrixError, FloatingPointError):
                pass
            rows = []
            for i in range(sl.start, sl.stop):
                try:
                    rows.append(cl.diagnostics(float(t[i]), Y[i]))
                except (FormatrixError, FloatingPointError):
                    rows.append(None)
            tpl = next((r for r in rows if r is not None), None)
            if tpl is not None:
                pieces.append((sl, {k: np.array([np.full(np.shape(v), np.nan) if r is None else r[k] for r in rows])
                                    for k, v in tpl.items()}))
    if not pieces:
        return {}
    template = pieces[0][1]
    out = {k: np.full((nt,) + np.shape(v)[1:], np.nan) for k, v in template.items()}
    for sl, d in pieces:
        for k in out:
            out[k][sl] = d[k]
    return out


#: Up to this many agents, per-sample pair distances are computed for all samples at once.
_VECTOR_PAIRS = 64


def _pair_table(R):
    """All pair distances of every sample, ``(i, j, dist (n_t, pairs))``, pairs in pdist order."""
    i, j = np.triu_indices(R.shape[1], 1)
    diff = R[:, i] - R[:, j]
    return i, j, np.sqrt(np.einsum("tpd,tpd->tp", diff, diff))


def _pair_minima(R):
    """``min_pair_distance`` of every sample of R (n_t, n, d): (n_t, 3) rows ``(d, i, j)``."""
    nt, n = R.shape[0], R.shape[1]
    if nt and n <= _VECTOR_PAIRS:
        i, j, dist = _pair_table(R)
        k = np.argmin(dist, axis=1)
        return np.column_stack([dist[np.arange(nt), k], i[k], j[k]])
    return np.array([min_pair_distance(r) for r in R]).reshape(nt, 3)


def _near_miss_events(graph, t, R, radius):
    """A ``near_miss`` event each time a pair comes closer than ``radius`` [m] (at the samples)."""
    events = []
    if R.shape[0] and R.shape[1] <= _VECTOR_PAIRS:
        i, j, dist = _pair_table(R)
        inside = dist < radius
        entered = inside & ~np.vstack([np.zeros((1, inside.shape[1]), bool), inside[:-1]])
        for k, p in zip(*np.nonzero(entered)):        # time-major, pairs in (a, b) order
            a, b = int(i[p]), int(j[p])
            events.append({"kind": "near_miss", "time": float(t[k]), "agents": [graph.label(a), graph.label(b)],
                           "distance": float(dist[k, p])})
        return events
    inside = set()
    for ti, r in zip(t, R):
        now = _near_pairs(r, radius)
        for (a, b) in sorted(now - inside):
            events.append({"kind": "near_miss", "time": float(ti), "agents": [graph.label(a), graph.label(b)],
                           "distance": float(np.linalg.norm(r[a] - r[b]))})
        inside = now
    return events


class Result:
    """The outcome of a run, with named, time-first views over an ``xarray.Dataset``.

    Views: ``t`` (n_t,), ``positions``/``velocities`` (n_t, n, d), ``angles``
    (n_t, n), ``distances``/``distance_errors`` (n_t, m), ``min_pair_distance`` (float,
    over all pairs) and ``min_pair_distance_time``, ``leader_error`` (n_t, 3) or
    ``position_error`` (n_t, n, 2) and ``position_error_norm``, ``omega`` and
    ``omega_norm``, ``wheel_torques`` (n_t, n, 3), ``kinetic_energy``, ``spring_energy``,
    ``total_energy`` (W), ``lyapunov``, ``power_balance_residual``, ``events``,
    ``status``/``message``, ``solver_stats`` and ``config``.
    """

    def __init__(self, dataset: xr.Dataset):
        self.dataset = dataset

    # ------------------------------------------------------------------ building
    @classmethod
    def from_run(cls, problem: Problem, t, Y, status, message, stats) -> "Result":
        cl = problem.closed_loop
        g = cl.graph
        lay = cl.layout
        n, d = g.n, cl.plant.d
        axes = ["x", "y", "z"][:d] if d <= 3 else [f"x{i}" for i in range(d)]
        t = np.asarray(t, dtype=float)
        Y = np.asarray(Y, dtype=float).reshape(len(t), lay.size)
        R_, V_, phi_, w_, zt_ = lay.unpack(Y)
        R, V = np.array(R_), np.array(V_)
        coords = {"time": ("time", t, {"units": "s"}), "agent": ("agent", np.arange(n)),
                  "axis": ("axis", axes), "edge": ("edge", np.arange(g.m)),
                  "agent_name": ("agent", [g.label(i) for i in range(n)]),
                  "edge_tail": ("edge", g.edges[:, 0]), "edge_head": ("edge", g.edges[:, 1])}
        dv = {"positions": (("time", "agent", "axis"), R, {"units": "m"}),
              "velocities": (("time", "agent", "axis"), V, {"units": "m/s"})}
        if lay.rigid:
            dv["angles"] = (("time", "agent"), np.array(phi_), {"units": "rad"})
            dv["angular_velocities"] = (("time", "agent"), np.array(w_), {"units": "rad/s"})
        if lay.m_dynamic:
            dv["controller_zt"] = (("time", "edge"), np.array(zt_), {"units": "m"})
        ser = _series(cl, t, Y)
        units = {"kinetic_energy": "J", "spring_energy": "J", "total_energy": "J", "lyapunov": "J",
                 "rotational_energy": "J", "power_dissipated": "W", "power_supplied": "W",
                 "power_balance_residual": "W", "rho_margin": "N"}
        for key in ("kinetic_energy", "spring_energy", "total_energy", "lyapunov", "rotational_energy",
                    "power_dissipated", "power_supplied", "power_balance_residual", "rho_margin"):
            if key in ser:
                dv[key] = (("time",), ser[key], {"units": units[key]})
        for key, u in (("distances", "m"), ("distance_errors", "m"), ("spring_forces", "N"), ("ecb_forces", "N")):
            if key in ser:
                dv[key] = (("time", "edge"), ser[key], {"units": u})
        if "nu" in ser:
            dv["nu"] = (("time", "agent", "axis"), ser["nu"], {"units": "N"})
        if "wheel_torques" in ser:
            coords["wheel"] = ("wheel", [1, 2, 3])
            dv["wheel_torques"] = (("time", "agent", "wheel"), ser["wheel_torques"], {"units": "N m"})
            dv["angle_error"] = (("time", "agent"), ser["angle_error"], {"units": "rad"})
        if "leader_error" in ser:
            coords["leader_component"] = ("leader_component", ["x", "y", "alpha"])
            dv["leader_error"] = (("time", "leader_component"), ser["leader_error"], {"units": "m, m, rad"})
        if "position_error" in ser:
            dv["position_error"] = (("time", "agent", "axis"), ser["position_error"], {"units": "m"})
            dv["omega"] = (("time", "agent", "axis"), ser["omega"], {"units": "N"})
            dv["target_positions"] = (("time", "agent", "axis"), ser["target_positions"], {"units": "m"})
        meta = _typed_metadata(cl, t, float(problem.t_end), coords, dv)
        # all-pairs minimum distance per sample
        mp = _pair_minima(R)
        dv["pair_distance_min"] = (("time",), mp[:, 0], {"units": "m"})
        dv["pair_distance_min_agents"] = (("time", "pair"), mp[:, 1:].astype(np.int64))
        events = []
        if problem.near_distance is not None:
            events = _near_miss_events(g, t, R, problem.near_distance)
        if status == "collision":
            a, b = (int(x) for x in mp[-1, 1:])
            events.append({"kind": "collision", "time": float(t[-1]), "agents": [g.label(a), g.label(b)],
                           "distance": float(mp[-1, 0])})
        attrs = {
            "name": problem.name, "status": status, "message": message, "controller": cl.kind,
            "plant": "omni" if lay.rigid else "point_mass", "dynamic_formation_law": int(bool(lay.m_dynamic)),
            "t_end_requested": float(problem.t_end), "collision_distance": float(problem.collision_distance),
            "events": json.dumps(events), "solver_stats": json.dumps(stats),
            "config": json.dumps(problem.config, default=_json_default),
            "snapshot_times": json.dumps([float(s) for s in problem.snapshot_times]),
            "z_star": json.dumps(cl.formation.z_star.tolist()),
            "formatrix_version": __import__("formatrix").__version__,
            **meta,
        }
        ds = xr.Dataset(dv, coords=coords, attrs=attrs)
        return cls(ds)

    # ------------------------------------------------------------------ views
    def _get(self, name):
        if name not in self.dataset:
            raise AttributeError(f"this result has no `{name}` (controller: {self.dataset.attrs['controller']}, "
                                 f"plant: {self.dataset.attrs['plant']})")
        return self.dataset[name].values

    t = property(lambda self: self.dataset["time"].values)
    positions = property(lambda self: self._get("positions"))
    velocities = property(lambda self: self._get("velocities"))
    angles = property(lambda self: self._get("angles"))
    angular_velocities = property(lambda self: self._get("angular_velocities"))
    distances = property(lambda self: self._get("distances"))
    distance_errors = property(lambda self: self._get("distance_errors"))
    leader_error = property(lambda self: self._get("leader_error"))
    position_error = property(lambda self: self._get("position_error"))
    omega = property(lambda self: self._get("omega"))
    wheel_torques = property(lambda self: self._get("wheel_torques"))
    kinetic_energy = property(lambda self: self._get("kinetic_energy"))
    spring_energy = property(lambda self: self._get("spring_energy"))
    total_energy = property(lambda self: self._get("total_energy"))
    lyapunov = property(lambda self: self._get("lyapunov"))
    power_balance_residual = property(lambda self: self._get("power_balance_residual"))
    rho_margin = property(lambda self: self._get("rho_margin"))
    pair_distance_min = property(lambda self: self._get("pair_distance_min"))

    @property
    def position_error_norm(self) -> np.ndarray:
        """``|rt|`` over the whole team, (n_t,) [m]."""
        e = self.position_error
        return np.sqrt(np.sum(e.reshape(e.shape[0], -1) ** 2, axis=1))

    @property
    def omega_norm(self) -> np.ndarray:
        """``|omega|``, (n_t,) [N]."""
        w = self.omega
        return np.sqrt(np.sum(w.reshape(w.shape[0], -1) ** 2, axis=1))

    @property
    def min_pair_distance(self) -> float:
        """Smallest distance between any two agents over the run [m]."""
        return float(np.min(self.pair_distance_min))

    @property
    def min_pair_distance_time(self) -> float:
        """When :attr:`min_pair_distance` happened [s]."""
        return float(self.t[int(np.argmin(self.pair_distance_min))])

    @property
    def min_pair_agents(self) -> tuple[int, int]:
        k = int(np.argmin(self.pair_distance_min))
        return tuple(int(v) for v in self.dataset["pair_distance_min_agents"].values[k])

    @property
    def status(self) -> str:
        return self.dataset.attrs["status"]

    @property
    def success(self) -> bool:
        return self.status == "success"

    @property
    def message(self) -> str:
        return self.dataset.attrs["message"]

    @property
    def events(self) -> list:
        return json.loads(self.dataset.attrs["events"])

    @property
    def solver_stats(self) -> dict:
        return json.loads(self.dataset.attrs["solver_stats"])

    @property
    def config(self) -> dict:
        return json.loads(self.dataset.attrs["config"])

    @property
    def controller(self) -> str:
        return self.dataset.attrs["controller"]

    @property
    def z_star(self) -> np.ndarray:
        return np.array(json.loads(self.dataset.attrs["z_star"]))

    @property
    def edges(self) -> np.ndarray:
        return np.column_stack([self.dataset["edge_tail"].values, self.dataset["edge_head"].values])

    @property
    def agent_names(self) -> list[str]:
        return [str(s) for s in self.dataset["agent_name"].values]

    def at(self, time: float) -> int:
        """Index of the sample nearest to ``time`` [s]."""
        return int(np.argmin(np.abs(self.t - time)))

    def __repr__(self) -> str:
        return (f"Result({self.dataset.attrs['name']!r}, status={self.status!r}, t=[0, {self.t[-1]:.4g}] s, "
                f"{self.t.size} samples)")

    # ------------------------------------------------------------------ I/O
    def save(self, path) -> str:
        """Write NetCDF (h5netcdf engine) atomically: a temporary file, then rename."""
        from ._io import atomic_path

        with atomic_path(path, suffix=".nc") as tmp:
            self.dataset.to_netcdf(tmp, engine="h5netcdf")
        return os.fspath(path)

    @classmethod
    def load(cls, path) -> "Result":
        """Read a result written by :meth:`save` (bit for bit)."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FormatrixValueError(f"no result file at {path!r}")
        try:
            ds = xr.load_dataset(path, engine="h5netcdf")
        except Exception as exc:  # noqa: BLE001 - any reader failure means "not a result file"
            raise FormatrixValueError(f"{path!r} is not a formatrix result (NetCDF): {exc}") from None
        if "status" not in ds.attrs or "positions" not in ds:
            raise FormatrixValueError(f"{path!r} is a NetCDF file but not a formatrix result")
        return cls(ds)


#: Samples of the reference path kept with a result (for its figures), over [0, t_end].
PATH_SAMPLES = 801


def _typed_metadata(cl: ClosedLoop, t, t_end: float, coords: dict, dv: dict) -> dict:
    """What analysis, figures and the report need to know of the model, from the model itself
    (never from a configuration): adds data variables to ``dv`` and returns the attributes.

    * ``leader``, ``neighbour`` (attributes, 0-based) and ``leader_reference`` a*(t) (time, 3)
      for leader control; ``shape`` (agent, axis) [m]: the leader control's target shape, or the
      VRS of position control;
    * ``reference_path`` (path_sample, axis) [m]: the leader's a*(t) or the VRS frame origin
      r_S(t) on ``PATH_SAMPLES`` times over [0, t_end] (coordinate ``path_time``);
    * ``body_radius`` (agent,) [m]: the omni base's arm L (the robot's size in the figures).
    """
    from .controllers import LeaderControl, PositionControl

    attrs = {"plant_d": int(cl.plant.d)}
    ext = cl.external
    ts = np.linspace(0.0, t_end, PATH_SAMPLES)
    plane = ["x", "y", "z"][:cl.plant.d]
    if isinstance(ext, LeaderControl):
        attrs["leader"], attrs["neighbour"] = int(ext.leader), int(ext.neighbour)
        dv["leader_reference"] = (("time", "leader_component"), np.asarray(ext.reference.evaluate(t)[0]),
                                  {"units": "m, m, rad"})
        path = np.asarray(ext.reference.evaluate(ts)[0])[:, :2]
        if ext.target is not None:
            dv["shape"] = (("agent", "axis"), np.asarray(ext.target, dtype=float), {"units": "m"})
    elif isinstance(ext, PositionControl):
        dv["shape"] = (("agent", "axis"), np.asarray(ext.shape, dtype=float), {"units": "m"})
        path = np.asarray(ext.frame_position.evaluate(ts)[0])
    else:
        path = None
    if path is not None:
        coords["path_time"] = ("path_time", ts, {"units": "s"})
        dv["reference_path"] = (("path_time", "plane"), path, {"units": "m"})
        coords["plane"] = ("plane", plane[:path.shape[1]])
    if cl.plant.rigid_body:
        dv["body_radius"] = (("agent",), np.asarray(cl.plant.arm, dtype=float), {"units": "m"})
    return attrs


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
