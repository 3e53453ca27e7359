"""The numpy engine: one of scipy's ``OdeSolver`` classes (those behind ``solve_ivp``: DOP853
by default, RK45, RK23, Radau, BDF, LSODA) driven step by step here rather than through
``solve_ivp`` itself, so that a run can report progress, stop cleanly on a collision, a solver
failure, a non-finite or degenerate state or Ctrl-C, and still return everything it computed
up to that point. Outputs are sampled from each step's dense output on the output grid."""

from __future__ import annotations

import time as _time

import numpy as np

from ..exceptions import DegenerateConfigurationError
from .events import (_ContactGuard, _Progress, collision_message, failure_message, locate_contact,
                     non_finite_message, output_grid)
from .discrete_gradient import DiscreteGradient
from .problem import METHODS, Problem
from .result import Result

__all__ = ["simulate"]


def simulate(problem: Problem, progress=None) -> Result:
    """Integrate ``problem`` with scipy's ``OdeSolver`` (``problem.solver.method``)."""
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
    contact = problem.collision_distance
    gap = _ContactGuard(cl.graph.n, cl.plant.d, contact)

    try:
        with np.errstate(divide="raise", invalid="raise", over="raise"):
            cls = METHODS[opts.method]
            extra = {"closed_loop": cl} if cls is DiscreteGradient else {}
            solver = cls(fun, 0.0, y0, t_end, rtol=opts.rtol, atol=opts.atol, max_step=opts.max_step, **extra)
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
    if isinstance(solver, DiscreteGradient):
        # the energy balance of every step, W+ - W - h (supplied - dissipated) [J]
        stats["energy_residual_max"] = float(solver.energy_residual_max)
    return Result.from_run(problem, np.array(ts), np.array(ys), status, message, stats)

