"""``simulate``: resolve what the caller gave into a :class:`Problem` and hand it to an engine."""

from __future__ import annotations

import importlib

from ..closedloop import ClosedLoop
from ..exceptions import FormatrixTypeError, FormatrixValueError
from .problem import InitialState, Problem

__all__ = ["simulate", "resolve_problem", "ENGINES", "SOLVER_KEYS"]

#: Engines: name -> module providing ``simulate(problem, progress=None) -> Result``.
ENGINES = {"numpy": "formatrix.simulation.solvers", "jax": "formatrix.engines.jax_engine"}

#: Solver options that simulate() and simulate_batch() take directly (fields of SolverOptions).
SOLVER_KEYS = ("method", "rtol", "atol", "max_step", "output_dt", "step_limit")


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
            from ..exceptions import suggest
            raise FormatrixTypeError(f"unknown {caller}() option {unknown[0]!r}; options: "
                                     f"{', '.join(sorted(fields - {'closed_loop', 'config'}) + list(SOLVER_KEYS))}"
                                     f"{suggest(unknown[0], list(fields) + list(SOLVER_KEYS))}")
        problem = dataclasses.replace(problem, **overrides)
    if engine not in ENGINES:
        from ..exceptions import suggest
        raise FormatrixValueError(f"`engine` must be one of {', '.join(repr(e) for e in ENGINES)}, got {engine!r}"
                                  f"{suggest(engine, ENGINES)}")
    if problem.deployment is not None and engine != "numpy":
        raise FormatrixValueError(f"a sampled deployment runs on the numpy engine: {caller}(engine={engine!r}) "
                                  "does not take it; use engine='numpy'")
    if problem.topology_changes and (engine != "numpy" or caller != "simulate"):
        raise FormatrixValueError(f"topology changes ([[events]]) run on the numpy engine, one run at a time: "
                                  f"{caller}(engine={engine!r}) does not take them")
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
        Solver options ``method``, ``rtol``, ``atol``, ``max_step``, ``output_dt``, ``step_limit`` and fields of
        :class:`Problem` (``t_end=10``, ``collision_distance=...``); anything else is an error.

    The run stops cleanly (``result.status`` says why) when two agents meet, the solver
    fails, the state becomes non-finite or degenerate, or on KeyboardInterrupt; the result
    then holds everything up to that moment.
    """
    problem = resolve_problem(problem, overrides, engine, "simulate", initial)
    try:
        mod = importlib.import_module(ENGINES[engine])
    except ImportError as exc:
        raise FormatrixValueError(f"engine {engine!r} is not installed ({exc}); install it with `pip install formatrix[{engine}]`") from None
    return mod.simulate(problem, progress=progress)
