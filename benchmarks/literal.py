"""The literal baseline: the paper's equations as written (dense Kronecker products, F rebuilt
from beta^T (D^T kron I_2) at every call, G(q) solved per robot with np.linalg.solve),
integrated by scipy's ``solve_ivp`` on the same output grid and tolerances.

The model itself is :class:`formatrix._literal.LiteralModel` (it doubles as the tests' oracle);
this file only drives it.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from formatrix._literal import LiteralModel
from formatrix.simulation.stiffness import resolve_method

__all__ = ["LiteralModel", "run_literal", "run_python_control"]


def _grid(problem):
    opts = problem.solver
    t_end = float(problem.t_end)
    grid = np.arange(0.0, t_end + 0.5 * opts.output_dt, opts.output_dt)
    return np.union1d(grid[grid <= t_end], [t for t in problem.snapshot_times if 0 <= t <= t_end] + [t_end])


def run_literal(problem):
    """Integrate the literal model: ``(seconds, t (n_t,), Y (n_t, size), nfev)`` (a method "auto"
    resolved as the engines resolve it)."""
    problem, _ = resolve_method(problem)
    model = LiteralModel(problem.closed_loop)
    grid = _grid(problem)
    y0 = problem.y0()
    t0 = time.perf_counter()
    sol = solve_ivp(model.rhs, (0.0, float(problem.t_end)), y0, method=problem.solver.method, t_eval=grid,
                    rtol=problem.solver.rtol, atol=problem.solver.atol)
    wall = time.perf_counter() - t0
    return wall, sol.t, sol.y.T, int(sol.nfev)


def run_python_control(problem):
    """The same closed loop as a python-control ``nlsys`` and ``input_output_response``.

    Returns ``(seconds, t, Y)``. The update function is formatrix's own right-hand side, so this
    row measures python-control's machinery around the same model.
    """
    import control as ct

    problem, _ = resolve_method(problem)

    cl = problem.closed_loop
    size = cl.layout.size
    sys = ct.nlsys(lambda t, x, u, params: cl.rhs(t, x), None, inputs=0, outputs=size, states=size,
                   name="formation")
    grid = _grid(problem)
    y0 = problem.y0()
    t0 = time.perf_counter()
    resp = ct.input_output_response(sys, grid, 0, X0=y0, solve_ivp_method=problem.solver.method,
                                    solve_ivp_kwargs={"rtol": problem.solver.rtol, "atol": problem.solver.atol})
    wall = time.perf_counter() - t0
    return wall, np.asarray(resp.time), np.asarray(resp.states).T
