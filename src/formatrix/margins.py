"""Robustness margins of the sampled controller: how much delay, how low a rate, how much position
noise and how much message loss a design tolerates, one factor at a time.

Each factor is varied with the others at the scenario's ``[deployment]`` values (or the defaults
of :data:`BASE`), and the run is judged by :func:`converges`. The margin is found by bracketing
(the factor doubled, or the rate halved, from the base until a run fails) and then bisection
until the bracket is narrower than ``resolution`` times its upper end; the answer is the largest
value (lowest rate) seen to converge. Each evaluation is one sampled run on the numpy engine; a
run that takes more than ten times the wall time of the base run (at least 5 s) is stopped and
counts as not converging (an unstable sampled loop spins its robots ever faster and the solver
crawls).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from .exceptions import FormatrixValueError
from .simulation import Deployment, simulate

__all__ = ["converges", "margins", "FACTORS", "BASE", "TOLERANCE_M"]

#: The deployment used when the scenario gives none: a 50 Hz controller, everything else ideal.
BASE = Deployment(rate=50.0)
#: Convergence criterion [m]: the run reaches t_end and ends within this distance of its target.
TOLERANCE_M = 0.05
#: The factors, each with its direction ("max": the largest value that converges, "min": the lowest)
#: and the value the bracket search starts from when the base has none (0).
FACTORS = {"delay": ("max", 0.01), "rate": ("min", None), "noise_position": ("max", 0.01), "loss": ("max", 0.05)}


def final_error(result) -> float:
    """The distance of the run's end to its target [m]: the largest robot distance to the VRS
    (position control) or to the shape placed at a* (leader control), the largest |zt| otherwise."""
    from .analysis import leader_formation_target

    if result.controller == "position":
        return float(np.max(np.linalg.norm(result.dataset["position_error"].values[-1], axis=1)))
    form = leader_formation_target(result) if result.controller == "leader" else None
    if form is not None:
        return float(np.max(np.linalg.norm(result.positions[-1] - form[-1], axis=1)))
    return float(np.nanmax(np.abs(result.distance_errors[-1])))


def converges(result, tolerance: float = TOLERANCE_M) -> bool:
    """The run reached t_end without a stop and ended within ``tolerance`` [m] of its target."""
    return bool(result.success and final_error(result) <= tolerance)


class _Budget:
    """A progress callback that stops a run (as Ctrl-C would: status ``interrupted``) once it has
    taken ``seconds`` of wall time: an unstable sampled loop can spin its robots ever faster, and
    the solver then crawls; such a run does not converge."""

    def __init__(self, seconds):
        self.seconds = seconds
        self.t0 = time.perf_counter()
        self.fired = False

    def __call__(self, t, t_end):
        if not self.fired and time.perf_counter() - self.t0 > self.seconds:
            self.fired = True          # once: the run's own final progress report must not stop again
            raise KeyboardInterrupt


def _run(problem, dep, budget):
    t0 = time.perf_counter()
    res = simulate(dataclasses.replace(problem, deployment=dep), progress=_Budget(budget))
    return converges(res), (final_error(res) if res.success else math.inf), time.perf_counter() - t0


def margins(scenario_or_problem, *, factors=tuple(FACTORS), resolution: float = 0.05, max_runs: int = 12,
            progress=None) -> dict:
    """Margins of the sampled controller, one factor at a time.

    Parameters
    ----------
    scenario_or_problem : Scenario or Problem
        Its ``deployment`` (or :data:`BASE`) gives the other factors' values.
    factors : sequence of str
        Among ``delay`` [s], ``rate`` [Hz], ``noise_position`` [m], ``loss`` (probability).
    resolution : float
        Relative width of the final bracket (default 5 %).
    max_runs : int
        Largest number of runs per factor.
    progress : callable ``(factor, value, converged)``, optional
        Called after each run.

    Returns
    -------
    dict: per factor ``margin`` (the largest value, or lowest rate, seen to converge; None when the
    base itself does not), ``bracket`` [converging, failing], ``runs`` (value, converged, final error
    [m]) and ``direction``; plus ``base`` (the deployment) and ``tolerance_m``.
    """
    problem = scenario_or_problem.problem if hasattr(scenario_or_problem, "problem") else scenario_or_problem
    base = problem.deployment or BASE
    unknown = [f for f in factors if f not in FACTORS]
    if unknown:
        raise FormatrixValueError(f"unknown factor {unknown[0]!r}; factors: {', '.join(FACTORS)}")
    if not (0 < resolution < 1):
        raise FormatrixValueError(f"`resolution` must be in (0, 1), got {resolution!r}")
    out = {"base": dataclasses.asdict(base), "tolerance_m": TOLERANCE_M, "resolution": resolution}
    budget = [math.inf]
    for name in factors:
        direction, start = FACTORS[name]
        runs = []

        def trial(value):
            if name == "rate":
                dep = dataclasses.replace(base, rate=value)
            elif name == "loss":
                dep = dataclasses.replace(base, loss=min(value, 0.999))
            else:
                dep = dataclasses.replace(base, **{name: value})
            ok, err, wall = _run(problem, dep, budget[0])
            if math.isinf(budget[0]):
                budget[0] = max(5.0, 10.0 * wall)     # the first (base) run sets the budget of the others
            runs.append([float(value), ok, err])
            if progress is not None:
                progress(name, value, ok)
            return ok

        b = getattr(base, name)
        # "min" (the rate) works on the period: a longer period is the harder direction
        good = b if trial(b) else None
        if good is None:
            out[name] = {"margin": None, "bracket": None, "runs": runs, "direction": direction,
                         "note": "the base deployment itself does not converge"}
            continue
        bad = None
        step = (b if b > 0 else start)
        value = b
        while len(runs) < max_runs:
            value = value / 2 if direction == "min" else (value * 2 if value > 0 else step)
            if name == "loss" and value >= 0.999:
                value = 0.999
            if trial(value):
                good = value
                if name == "loss" and value >= 0.999:
                    break
            else:
                bad = value
                break
        while bad is not None and len(runs) < max_runs:
            lo, hi = sorted((good, bad))
            if (hi - lo) <= resolution * hi:
                break
            mid = math.sqrt(lo * hi) if direction == "min" else 0.5 * (lo + hi)
            if trial(mid):
                good = mid
            else:
                bad = mid
        out[name] = {"margin": float(good), "bracket": [float(good), None if bad is None else float(bad)],
                     "runs": runs, "direction": direction}
    return out
