"""The JAX engine: formatrix's one closed-loop vector field, compiled with JAX.

Install with ``pip install formatrix[jax]``. Use through ``formatrix.simulate(problem,
engine="jax")`` or ``formatrix.simulate_batch(..., engine="jax")``.

This module only solves. What it integrates is :meth:`formatrix.closedloop.ClosedLoop.rhs`,
the same function the numpy engine integrates: every law, plant and reference is a pytree of
parameters whose methods are array-API code, so ``jax.jit`` traces the closed loop passed as
an argument (one compiled program per structure and shape; the parameters are arguments, not
constants). Floats are 64-bit.

* Integration: method "DOP853" (the default, as in the numpy engine) is scipy's DOP853
  algorithm as a batched loop (:mod:`formatrix.engines.dop853`, runs along a batch axis, each
  with its own time, step and status; one run with a small state by :func:`dop853.single`, the
  same algorithm laid out for one run), so a single run takes the numpy engine's steps;
  "Dopri8", "Tsit5", "Dopri5"/"RK45" are diffrax's ``diffeqsolve`` with a
  ``PIDController(rtol, atol)``, ``SaveAt`` on the output grid and an ``Event`` for contact.
  Why DOP853 is the default, with measurements: ``docs/performance.md``.
* Programs are compiled ahead of time once per structure and shape and kept
  (:func:`compile_time`); the output grid is padded to a power of two so that one program
  serves many horizons. Results are built by the numpy engine's ``Result.from_run``, and
  statuses, messages and contact location use the helpers of :mod:`formatrix.simulation`.
* Agents meeting stops a run: for n <= ``EVENT_AGENTS`` the all-pairs minimum distance is the
  event function (tested at every output sample and step end; the contact time is then found
  on the dense output by the same root search as the numpy engine's); larger teams are
  checked on the output samples afterwards.
* A batch (:func:`simulate_many`) splits the runs over the JAX devices: one CPU device per core
  (``jax_num_cpu_devices``, set when this module is imported before JAX starts; override with
  ``FORMATRIX_JAX_CPU_DEVICES``), or the GPU; each device runs its own loop over its share
  (``shard_map``). Without ``full`` at most :data:`SLOTS` runs per device step at once and a run
  that stops hands its slot to the next one waiting (a work queue in the loop), so no device
  keeps stepping finished runs while its slowest run ends.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np

try:
    import jax
except ImportError as exc:  # pragma: no cover - the extra is missing
    import sys

    if "_pytest" in sys.modules:     # pytest's doctest collection without the extra: skip this module
        import pytest

        pytest.skip("the jax extra is not installed", allow_module_level=True)
    raise ImportError("the jax engine needs JAX and diffrax (the optional extra formatrix[jax])") from exc

jax.config.update("jax_enable_x64", True)


def compilation_cache_dir() -> str | None:
    """Where compiled JAX programs are kept between processes: ``$FORMATRIX_JAX_CACHE`` if set
    (``"off"`` disables the cache), else ``$XDG_CACHE_HOME/formatrix/jax`` (``~/.cache/formatrix/jax``).
    A second run of a scenario with the same structure (team size, graph, laws, solver) then loads
    its program instead of compiling it; the programs depend on parameter *shapes*, not values."""
    env = os.environ.get("FORMATRIX_JAX_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else os.path.abspath(os.path.expanduser(env))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "formatrix", "jax")


_CACHE = compilation_cache_dir()
if _CACHE is not None:
    try:
        os.makedirs(_CACHE, exist_ok=True)
    except OSError:          # an unwritable location: run without the cache rather than fail
        _CACHE = None
if _CACHE is not None and jax.config.jax_compilation_cache_dir is None:
    # JAX's persistent compilation cache (keyed by the program and the compile options); only
    # programs that took over a second to compile are written, unless JAX's own setting
    # $JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise (the test suite: 0, every program)
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _cpu_devices_wanted() -> int:
    env = os.environ.get("FORMATRIX_JAX_CPU_DEVICES")
    if env:
        return max(1, int(env))
    return max(1, min(os.cpu_count() or 1, 16))


try:  # one CPU device per core (only possible before JAX initialises its backends)
    if _cpu_devices_wanted() > 1:
        jax.config.update("jax_num_cpu_devices", _cpu_devices_wanted())
except RuntimeError:  # JAX already started: keep its devices
    pass

import jax.numpy as jnp  # noqa: E402

from .. import _backend  # noqa: E402
from ..exceptions import FormatrixValueError  # noqa: E402
from ..simulation import (Problem, Result, _Progress, collision_message, failure_message, locate_contact,  # noqa: E402
                          min_pair_distance, non_finite_message, output_grid)
from ..simulation.stiffness import resolve_method  # noqa: E402
from . import dop853  # noqa: E402

_backend.register_all()

__all__ = ["simulate", "simulate_many", "compile_time", "vector_field", "EVENT_AGENTS", "SOLVERS"]

#: Up to this many agents a run stops exactly where two agents meet (all pairs in the compiled loop).
EVENT_AGENTS = 256
#: The methods by name, each with the name of its diffrax solver class; "DOP853" is the DOP853 loop of
#: :mod:`formatrix.engines.dop853` (no diffrax); "Kvaerno5" is implicit (ESDIRK, order 5: stiff teams; what
#: method "auto" takes for them on this engine). diffrax (with equinox and optimistix) is imported at the
#: first run that uses it: importing this module without it costs 0.3-0.45 s of CPU less (every process
#: that runs the DOP853 loop: a CLI run, a study's Dask worker).
SOLVERS = {"Dopri8": "Dopri8", "DOP853": "Dopri8", "Tsit5": "Tsit5", "RK45": "Dopri5", "Dopri5": "Dopri5",
           "Kvaerno5": "Kvaerno5"}
MAX_STEPS = 5_000_000


# ====================================================================== the model, as the solvers see it
def vector_field(closed_loop, t, y):
    """``dy/dt`` of a closed loop for JAX: :meth:`ClosedLoop.rhs` itself (y (size,) or (B, size))."""
    return closed_loop.rhs(t, y)


def _runs(args, t, y):
    """The vector field of one run for the DOP853 loop, y (S,), t () (the loop batches it)."""
    return args[0].rhs(t, y)


#: Up to this many pairs the all-pairs distance is written out pair by pair (fused, no gathers).
UNROLL_PAIRS = 256


def _min_pair(closed_loop, Y):
    """Smallest distance over all pairs of agents, Y (..., S) -> (...) [m].

    The event function of every run, evaluated at every output sample and step end: for small
    teams written out pair by pair on the state's coordinates (one fused loop; gathers of agent
    pairs and a reduction over a short minor axis are each slower than the whole law). Array-API
    code: numpy samples (a single run's, checked on the host: :func:`_contact_host`) take the same
    sums of squares, minimum and square root."""
    xp = _backend.namespace(Y)
    n, d = closed_loop.graph.n, closed_loop.plant.d
    i, j = np.triu_indices(n, 1)
    if i.size <= UNROLL_PAIRS:
        out = None
        for a, b in zip(i.tolist(), j.tolist()):
            d2 = None
            for k in range(d):
                diff = Y[..., d * a + k] - Y[..., d * b + k]
                d2 = diff * diff if d2 is None else d2 + diff * diff
            out = d2 if out is None else xp.minimum(out, d2)
        return xp.sqrt(out)
    r = xp.reshape(Y[..., :n * d], Y.shape[:-1] + (n, d))
    diff = xp.take(r, i, axis=-2) - xp.take(r, j, axis=-2)
    return xp.sqrt(xp.min(_backend.sum_last(diff * diff), axis=-1))


def _contact(args, Y):
    """The event function: smallest pair distance minus the collision distance, Y (..., S) -> (...) [m]."""
    return _min_pair(args[0], Y) - args[1]


def _contact_host(args, Y):
    """:func:`_contact` of numpy samples Y (W, S) (the samples of a single run, checked on the host),
    in blocks of at most 2^18 pair distances."""
    pairs = max(1, math.comb(args[0].graph.n, 2))
    rows = max(1, (1 << 18) // pairs)
    Y = np.asarray(Y)
    return np.concatenate([_min_pair(args[0], Y[w0:w0 + rows]) for w0 in range(0, Y.shape[0], rows)]
                          or [np.empty(0)]) - float(args[1])


# ====================================================================== compiled programs
def _padded(grid):
    """The grid padded with +inf to a power of two (>= 64): one compiled program serves many horizons."""
    size = max(64, 1 << int(math.ceil(math.log2(max(grid.size, 1)))))
    return jnp.asarray(np.concatenate([grid, np.full(size - grid.size, np.inf)]))


def compile_time() -> float:
    """Seconds spent compiling programs in this process so far (each structure and shape once)."""
    return float(sum(v[0] for v in _compiled.values()))


_compiled: dict = {}


def _call(name, fn, args):
    """Run a jitted function, compiling it ahead of time once per program, structure and shape."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = (name, treedef, tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__))) for x in leaves))
    if key not in _compiled:
        t0 = time.perf_counter()
        exe = fn.lower(*args).compile()
        _compiled[key] = (time.perf_counter() - t0, exe)
        fresh = _compiled[key][0]
    else:
        fresh = 0.0
    exe = _compiled[key][1]
    t0 = time.perf_counter()
    out = jax.tree_util.tree_map(np.asarray, exe(*args))
    return out, time.perf_counter() - t0, fresh


_jitted: dict = {}


#: Single runs with states of up to this many numbers use the loop made for them (:func:`dop853.single`:
#: paper-leader 2-3x faster); larger ones, whose steps cost arithmetic rather than overhead, the batched loop.
SINGLE_STATE = 4096
#: Batches of at least this many runs use the DOP853 loop with every stage written out: it compiles
#: 3-5x longer (paper-leader: 22-23 s against 5 s) and then runs 10-18 % faster (1,024 runs: 7.1-7.3 s
#: against 7.9-8.5 s, measured alternately on the 2-core machine), which pays from about 18,000 runs on.
#: Single runs and smaller batches (study chunks) use the rolled loop.
UNROLLED_BATCH_RUNS = 16384
#: Runs stepping at once per device in a batch without trajectories (a work queue refills a slot when its run
#: stops: ``dop853.program(slots=)``), and the runs per compiled call then (``chunk``'s default).
#: Fewer slots keep the 16 stages in the core's L2 cache: 1,024 paper-leader runs took 3.70 ms of CPU
#: per run with 48 slots, 3.68 with 64, 3.74 with 96, 5.2-5.4 with 128 (loaded 2-core machine, session 8).
SLOTS = 64
QUEUE_CHUNK = 16384


def _observed(args, t, y):
    """The observation of one run at one sample: the observer (the third argument) of the closed loop."""
    return args[2](args[0], t, y)


def _observer_argument(observe):
    """``observe`` as an argument of the compiled program: a pytree (e.g. a ``formatrix.pytree``
    dataclass with ``__call__``) as it is, so its data (a tolerance) changes without compiling
    again; a plain function wrapped as a static ``jax.tree_util.Partial``."""
    return jax.tree_util.Partial(observe) if jax.tree_util.all_leaves([observe]) else observe


def _dop853_jitted(mode, check, rolled=True, slots=None, ndev=1):
    """The compiled DOP853 loop; ``slots`` per device (a work queue, :func:`dop853.program`);
    with ``ndev`` > 1 devices the runs are split evenly and each device runs its own loop
    (``shard_map``: no device waits for another between steps)."""
    key = ("dop853", mode, check, rolled, slots, ndev)
    if key not in _jitted:
        obs = _observed if mode == "observe" else None
        run = dop853.program(_runs, _contact if check else None, mode, rolled, observe=obs, slots=slots)
        _jitted[key] = jax.jit(run if ndev == 1 else _per_device(run, ndev))
    return _jitted[key]


def _dop853_single(check):
    """The DOP853 loop of one run (:func:`dop853.single`) and its compiled program."""
    key = ("dop853-single", check)
    if key not in _jitted:
        # the first step on the host: _runs is array-API code, numpy runs it (the program then holds
        # the vector field once)
        one = dop853.single(_runs, _contact if check else None, host_event=_contact_host if check else None,
                            host_fun=_runs)
        _jitted[key] = (one, jax.jit(one.program))
    return _jitted[key]


def _per_device(run, ndev):
    """``run(args, Y0 (N, S), grid, *scalars)`` with the runs split over the first ``ndev`` JAX
    devices, one independent loop per device (the outputs' run axes: 0, or 1 for (k, N, ...))."""
    from jax.sharding import Mesh, PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()[:ndev]), ("run",))

    def split(args, Y0, grid, t_end, rtol, atol):
        local = jax.ShapeDtypeStruct((Y0.shape[0] // ndev,) + Y0.shape[1:], Y0.dtype)
        keys = jax.eval_shape(run, args, local, grid, t_end, rtol, atol)
        specs = {k: P(None, "run") if k in ("hit_F", "out") else P("run") for k in keys}
        f = jax.shard_map(run, mesh=mesh, in_specs=(P(), P("run"), P(), P(), P(), P()), out_specs=specs,
                          check_vma=False)
        return f(args, Y0, grid, t_end, rtol, atol)

    return split


def _diffrax_jitted(solver_name, check):
    key = ("diffrax", solver_name, check)
    if key in _jitted:
        return _jitted[key]
    import diffrax
    import optimistix as optx

    if solver_name == "Kvaerno5":
        # Newton with a fresh Jacobian each iteration: diffrax's default (a chord method whose
        # Jacobian is kept over the step) rejects every other step on the stiff teams and takes
        # 11x the steps (measured: paper-leader, mu = 1e5 N, damping = 1e4 N s/m, 0.3 s:
        # 6,727 steps and 4.8 s, with Newton 621 steps and 2.9 s, same result to 1e-9)
        # (the Newton tolerances are the step-size controller's, as for diffrax's default)
        solver = diffrax.Kvaerno5(root_finder=diffrax.with_stepsize_controller_tols(optx.Newton)())
    else:
        solver = getattr(diffrax, SOLVERS[solver_name])()
    term = diffrax.ODETerm(lambda t, y, args: vector_field(args[0], t, y))

    def run(args, y0, ts, t_end, rtol, atol):
        ev = None
        if check:
            ev = diffrax.Event(lambda t, y, args, **kw: _contact(args, y[None])[0],
                               root_finder=optx.Newton(rtol=1e-12, atol=1e-12))
        save = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)])
        sol = diffrax.diffeqsolve(
            term, solver, 0.0, t_end, None, y0, args=args, saveat=save,
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            adjoint=diffrax.ForwardMode(), event=ev, max_steps=MAX_STEPS, throw=False)
        (ts_out, t1), (ys_out, y1) = sol.ts, sol.ys
        return {"ts": ts_out, "ys": ys_out, "t1": t1[0], "y1": y1[0], "result": sol.result._value,
                "steps": sol.stats["num_steps"], "accepted": sol.stats["num_accepted_steps"]}

    _jitted[key] = jax.jit(run)
    return _jitted[key]


# ====================================================================== runs
class _Opts:
    """SolverOptions with a method name that only the jax engine knows (e.g. diffrax's "Dopri8")."""

    def __init__(self, base, method):
        self.__dict__.update({k: getattr(base, k) for k in ("rtol", "atol", "max_step", "output_dt", "step_limit")})
        self.method = method


def _check_options(problem):
    opts = problem.solver
    if opts.method not in SOLVERS:
        raise FormatrixValueError(f"the jax engine offers the methods {sorted(SOLVERS)}, got {opts.method!r}; "
                                  "use engine='numpy' for scipy's implicit solvers (Radau, BDF, LSODA); Kvaerno5 is this "
                                  "engine's implicit one")
    if not math.isinf(opts.max_step):
        raise FormatrixValueError("the jax engine does not support `max_step`; use engine='numpy'")
    if opts.step_limit is not None:
        raise FormatrixValueError("the jax engine does not support `step_limit` (it stops at its own limit of "
                                  f"{MAX_STEPS} steps); use engine='numpy'")


def _finish(problem, c, k, grid):
    """(t, status, message, (tc, yc) or None) of run k of a DOP853 program output."""
    code = int(c["status"][k])
    gi = int(c["gi"][k])
    t = grid[:gi]
    if code == dop853.DONE:
        return t, "success", "the run reached t_end", None
    if code == dop853.EVENT:
        sol = dop853.dense_output(float(c["hit_t"][k]), float(c["hit_h"][k]), np.array(c["hit_y"][k]),
                                  np.array(c["hit_F"][:, k]))
        tc = locate_contact(problem, sol, float(c["hit_a"][k]), float(c["hit_b"][k]))
        yc = sol(tc)
        return t[t < tc], "collision", collision_message(problem, yc, tc), (tc, yc)
    tt = float(c["t"][k])
    if code == dop853.STEP_TOO_SMALL:
        return t, "solver_failure", failure_message("DOP853", tt, "Required step size is less than spacing between "
                                                                  "numbers."), None
    return t, "non_finite", non_finite_message(tt), None


def _centre_contact(problem) -> float:
    """The distance between centres [m] at which two bodies touch the collision distance: the
    collision distance plus twice the body radius (the compiled event compares centre distances,
    so the team's robots must share one body radius)."""
    R = problem.body_radius
    if R.max() != R.min():
        raise FormatrixValueError(f"the jax engine needs one body radius for the whole team, got radii from {R.min():g} "
                                  f"to {R.max():g} m; use the numpy engine (engine='numpy') for robots of different sizes")
    return float(problem.collision_distance) + 2.0 * float(R[0])


def _post_check(problem, t, Y):
    """Contact on the output samples (teams above EVENT_AGENTS): (t, Y, status, message) cut at the first."""
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    for k in range(t.size):
        if min_pair_distance(Y[k, :n * d].reshape(n, d))[0] <= _centre_contact(problem):
            return t[:k + 1], Y[:k + 1], "collision", collision_message(problem, Y[k], t[k], on_samples=True)
    return t, Y, None, None


def _scalars(problem):
    opts = problem.solver
    return float(problem.t_end), float(opts.rtol), float(opts.atol)


def simulate(problem: Problem, progress=None, *, method: str | None = None) -> Result:
    """Integrate ``problem`` with the JAX engine; the same :class:`Result` as the numpy engine.

    ``problem.solver.method`` (or ``method``): "DOP853" (default): scipy's DOP853 algorithm (same
    tableau, error estimate, step control and dense output) compiled with JAX; "Dopri8", "Tsit5",
    "Dopri5"/"RK45": diffrax's solvers with a ``PIDController(rtol, atol)``; "Kvaerno5": diffrax's
    implicit ESDIRK solver (stiff teams), with the same controller; "auto" (the default): DOP853,
    or Kvaerno5 when the stiffness estimate says the team is stiff
    (:func:`formatrix.simulation.stiffness.choose_method`, the choice in
    ``solver_stats["method_choice"]``). ``rtol``, ``atol`` and the output grid are the problem's.
    """
    problem, choice = resolve_method(problem, "jax")
    if method is not None:
        if method not in SOLVERS:
            raise FormatrixValueError(f"the jax engine offers the methods {sorted(SOLVERS)}, got {method!r}")
        problem = dataclasses.replace(problem, solver=_Opts(problem.solver, method))
    _check_options(problem)
    cl = problem.closed_loop
    opts = problem.solver
    check = cl.graph.n <= EVENT_AGENTS
    grid = output_grid(problem)
    y0 = problem.y0()
    prog = _Progress(progress, float(problem.t_end))
    prog(0.0, final=True)
    args = (cl, jnp.asarray(_centre_contact(problem)))
    if opts.method == "DOP853":
        if y0.size <= SINGLE_STATE:
            one, fn = _dop853_single(check)
            spent = [0.0, 0.0]

            def call(inputs):
                out, w, cp = _call("dop853-single", fn, inputs)
                spent[0] += w
                spent[1] += cp
                return out

            t0 = time.perf_counter()
            c = one.run(args, y0[None, :], grid, *_scalars(problem), call=call)
            comp = spent[1]
            wall = time.perf_counter() - t0 - comp       # the compiled calls and the samples on the host
        else:
            c, wall, comp = _call("dop853-full", _dop853_jitted("full", check),
                                  (args, jnp.asarray(y0[None, :]), _padded(grid)) + _scalars(problem))
        t, status, message, end = _finish(problem, c, 0, grid)
        Y = c["out"][:t.size, 0]
        if end is not None:
            t, Y = np.append(t, end[0]), np.vstack([Y, end[1][None]])
        nsteps = int(c["nacc"][0])
        nfev = dop853.nfev(nsteps, int(c["natt"][0]))
        solver = "DOP853 (JAX)"
    else:
        c, wall, comp = _call("diffrax-" + opts.method, _diffrax_jitted(opts.method, check),
                              (args, jnp.asarray(y0), jnp.asarray(grid)) + _scalars(problem))
        t1 = float(c["t1"])
        ts, ys = np.asarray(c["ts"]), np.asarray(c["ys"])
        keep = np.isfinite(ts) & (ts <= t1) & np.all(np.isfinite(ys), axis=1)
        t, Y = ts[keep], ys[keep]
        code = int(c["result"])
        status, message = "success", "the run reached t_end"
        import diffrax
        if code == int(diffrax.RESULTS.event_occurred._value):
            y1 = np.asarray(c["y1"])
            t, Y = np.append(t[t < t1], t1), np.vstack([Y[t < t1], y1[None]])
            status, message = "collision", collision_message(problem, y1, t1)
        elif code != int(diffrax.RESULTS.successful._value):
            status = "solver_failure"
            message = failure_message(f"diffrax {opts.method}", t1, f"it reached {MAX_STEPS} steps or could not keep "
                                      "the error below the tolerances")
        nsteps = int(c["accepted"])
        nfev = int(c["steps"]) * _STAGES[opts.method]
        solver = SOLVERS[opts.method] + " (diffrax)"
    if not check and status == "success":
        t, Y, st, msg = _post_check(problem, t, Y)
        if st:
            status, message = st, msg
    prog(float(t[-1]) if t.size else 0.0, final=True)
    stats = {"method": opts.method, "engine": "jax", "solver": solver, "rtol": opts.rtol, "atol": opts.atol,
             "nfev": int(nfev), "njev": 0, "nlu": 0, "nsteps": int(nsteps), "wall_time_s": float(wall),
             "compile_time_s": float(comp), **choice}
    return Result.from_run(problem, t, Y, status, message, stats)


#: Right-hand-side evaluations per step (for Kvaerno5 its 7 stages; the Newton iterations are not counted).
_STAGES = {"Dopri8": 13, "Tsit5": 6, "Dopri5": 6, "RK45": 6, "Kvaerno5": 7}


def simulate_many(problem: Problem, Y0, *, full: bool = False, chunk: int | None = None, progress=None,
                  observe=None):
    """Integrate many initial states of one problem at once (DOP853, runs along a batch axis).

    Parameters
    ----------
    problem : Problem
        The model, horizon, tolerances (``solver.method`` must be "DOP853") and output grid.
    Y0 : (N, size) flat initial states (the ``ClosedLoop.initial_state`` layout).
    full : bool
        True: also return every sampled trajectory (memory N x n_t x size; for small N).
    chunk : int, optional
        At most this many runs per compiled call (default 4096 with ``full``, where all runs of
        a chunk step together; 16,384 otherwise, stepping :data:`SLOTS` at a time per device
        from a work queue): the N runs go in equal chunks (10,000 runs with ``full``: three of
        3,334), each split evenly over the JAX devices. Without ``full`` a chunk's compiled shape
        is the power of two at or above its runs (at least 16, at most ``chunk``), the places left
        filled with inert runs that cost no steps: batches whose sizes differ a little (a study's
        chunks, with their varying numbers of valid runs) share one compiled program.
    progress : callable ``(done, total)``, optional
        Called after each chunk.
    observe : callable ``observe(closed_loop, t, y) -> (..., k)``, optional
        A few numbers of a state, array-API and batch-first like the laws: a module-level
        function (the compiled program is kept per function) or a pytree with ``__call__`` (a
        ``formatrix.pytree`` dataclass: its data fields are arguments of the program, so changing
        them compiles nothing). Evaluated inside the compiled loop at every run's accepted points
        (t = 0 and every accepted step's end, beside the vector field there; a collision's contact
        on the host) and reduced over them, instead of returning the trajectories (not with
        ``full``).

    Returns
    -------
    dict: ``t`` (n_t,) the grid; per run ``status`` (N,) str, ``message`` (N,) str,
    ``t_final`` (N,) [s], ``y_final`` (N, size), ``min_pair_distance`` (N,) [m] over the output
    samples and ``min_pair_time`` (N,) [s], ``nsteps`` (N,), ``nfev`` (N,) (right-hand sides as
    scipy counts them, :func:`dop853.nfev`), ``n_samples`` (N,) and with ``full``
    ``ys`` (N, n_t, size) (rows past ``n_samples`` are unused; a collision's last sample is at
    ``t_final``); with ``observe`` also, over each run's accepted points (a collision's last
    point is the contact), ``observed_max`` (N, k) the largest value of each observable (NaN
    ignored), ``observed_after`` (N, k) the time of the point after the last one at which it was
    reached (NaN if that is the last point), ``observed_last`` (N, k) the values at the last
    point, ``y_last`` (N, size) the state at the
    last sample and ``y_min_pair`` (N, size) the state at ``min_pair_time``; ``compile_time_s``,
    ``wall_time_s``.
    """
    problem, choice = resolve_method(problem, "jax")
    _check_options(problem)
    if problem.solver.method != "DOP853":
        why = f" ({choice['method_choice']})" if choice else ""
        raise FormatrixValueError(f"batched runs use DOP853; got method {problem.solver.method!r}{why}; "
                                  "run a stiff team with engine='numpy' (Radau) or one run at a time")
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    check = n <= EVENT_AGENTS
    if not check and not full:
        raise FormatrixValueError(f"batched summaries need n <= {EVENT_AGENTS} agents (all-pairs distances in the "
                                  f"compiled program), got {n}; pass full=True or loop over simulate()")
    Y0 = np.asarray(Y0, dtype=float)
    N, S = Y0.shape
    grid = output_grid(problem)
    ndev = len(jax.devices())
    if observe is not None and (full or not check):
        raise FormatrixValueError(f"`observe` needs full=False and n <= {EVENT_AGENTS} agents")
    mode = "full" if full else ("observe" if observe is not None else "summary")
    queue = mode != "full"        # summaries and observations: a few numbers per run, cheap to move
    if not np.all(np.isfinite(Y0)):
        bad = np.flatnonzero(~np.all(np.isfinite(Y0), axis=1))
        raise FormatrixValueError(f"initial states must be finite; rows {bad[:5].tolist()} are not")
    size = max(1, chunk or (QUEUE_CHUNK if queue else 4096))
    per = -(-N // -(-N // size))        # equal chunks of at most `size` runs
    if queue:
        # the compiled shape is the power of two at or above (at least 16, at most `size`): a
        # study's chunks, whose valid runs vary in number, share one or two programs instead of
        # compiling one per count; the places no run fills hold inert runs (NaN states, stopped
        # from the start: a work queue hands them through its slots at no cost)
        per = min(size, max(16, 1 << (per - 1).bit_length()))
    ndev = max(1, min(ndev, per))
    per = -(-per // ndev) * ndev
    block = per // ndev                  # the runs of each device: run k of a chunk is on device k % ndev
    rolled = N < UNROLLED_BATCH_RUNS
    slots = SLOTS if queue and per // ndev > SLOTS else None
    fn = _dop853_jitted(mode, check, rolled=rolled, slots=slots, ndev=ndev)
    gp = _padded(grid)
    contact = _centre_contact(problem)
    args = (cl, jnp.asarray(contact)) + (() if observe is None else (_observer_argument(observe),))
    res = {"t": grid, "status": np.empty(N, dtype=object), "message": np.empty(N, dtype=object),
           "t_final": np.empty(N), "y_final": np.empty((N, S)), "min_pair_distance": np.empty(N),
           "min_pair_time": np.empty(N), "nsteps": np.empty(N, np.int64), "n_samples": np.empty(N, np.int64),
           "nfev": np.empty(N, np.int64)}
    if full:
        res["ys"] = np.full((N, grid.size, S), np.nan)
    if observe is not None:
        res["y_last"], res["y_min_pair"] = np.empty((N, S)), np.empty((N, S))
    comp = wall = 0.0
    for i0 in range(0, N, per):
        cnt = min(per, N - i0)
        at = (np.arange(cnt) % ndev) * block + np.arange(cnt) // ndev      # the runs spread evenly
        Yc = np.full((per, S), np.nan)
        Yc[at] = Y0[i0:i0 + cnt]
        c, w, cp = _call(f"dop853-{mode}{'' if rolled else '-unrolled'}-{slots}-{ndev}", fn,
                         (args, jnp.asarray(Yc), gp) + _scalars(problem))
        comp += cp
        wall += w
        if observe is not None and "observed_max" not in res:
            for key in ("observed_max", "observed_after", "observed_last"):
                res[key] = np.empty((N, c["obs_max"].shape[-1]))
        contacts = []
        for q, k in zip(range(i0, i0 + cnt), at.tolist()):
            t, status, message, end = _finish(problem, c, k, grid)
            res["status"][q], res["message"][q] = status, message
            res["nsteps"][q] = int(c["nacc"][k])
            res["nfev"][q] = dop853.nfev(int(c["nacc"][k]), int(c["natt"][k]))
            if end is not None:
                res["t_final"][q], res["y_final"][q] = end
            else:
                res["t_final"][q], res["y_final"][q] = float(c["t"][k]), c["y"][k]
            if full:
                Y = c["out"][:t.size, k]
                if end is not None:
                    Y = np.vstack([Y, end[1][None]])
                res["ys"][q, :Y.shape[0]] = Y
                res["n_samples"][q] = Y.shape[0]
                mp = [min_pair_distance(yy[:n * d].reshape(n, d))[0] for yy in Y] if check else [np.inf]
                kk = int(np.argmin(mp))
                tt = np.append(t, end[0]) if end is not None else t
                res["min_pair_distance"][q], res["min_pair_time"][q] = mp[kk], tt[kk]
            else:
                res["n_samples"][q] = t.size + (1 if end is not None else 0)
                mp, tk = float(c["gmin"][k]) + contact, float(grid[int(c["gmin_index"][k])])
                closer = False
                if end is not None:
                    dend = min_pair_distance(end[1][:n * d].reshape(n, d))[0]
                    if dend < mp:
                        mp, tk, closer = dend, end[0], True
                res["min_pair_distance"][q], res["min_pair_time"][q] = mp, tk
                if observe is not None:
                    res["observed_max"][q], res["observed_after"][q], res["observed_last"][q] = \
                        c["obs_max"][k], c["obs_after"][k], c["obs_last"][k]
                    res["y_last"][q] = c["ylast"][k] if end is None else end[1]
                    res["y_min_pair"][q] = end[1] if closer else c["gmin_y"][k]
                    if end is not None:
                        contacts.append((q, end[0], end[1]))
        if contacts:
            # the loop saw the step points before the step holding the contact; the contact is the
            # last point (the observer with numpy, on every contact of the chunk at once)
            q, tc, yc = (np.array(v) for v in zip(*contacts))
            last = np.asarray(observe(cl, tc, yc), dtype=float)
            top = np.fmax(res["observed_max"][q], last)
            after = res["observed_after"][q]
            follows = np.isnan(after) & ~np.isnan(top)
            res["observed_after"][q] = np.where(last >= top, np.nan, np.where(follows, tc[:, None], after))
            res["observed_max"][q], res["observed_last"][q] = top, last
        if progress is not None:
            progress(min(i0 + per, N), N)
    res["compile_time_s"], res["wall_time_s"] = comp, wall
    return res

