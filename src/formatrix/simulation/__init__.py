"""Simulation: where formatrix integrates, and the results.

* :mod:`.problem` - ``Problem``, ``SolverOptions``, ``InitialState``;
* :mod:`.events` - the output grid, contact checks, stop messages, progress (every engine);
* :mod:`.solvers` - the numpy engine (scipy's ``OdeSolver`` stepped by hand);
* :mod:`.topology` - runs whose graph changes (segments, rigidity re-checked, repairs);
* :mod:`.deployment` - the controller sampled, delayed, noisy, saturated, lossy;
* :mod:`.result` - ``Result``;
* :mod:`.simulate` - :func:`simulate`, which hands a problem to an engine
  (``formatrix.engines.jax_engine`` is the other).
"""

from .events import collision_message, contact_gap, failure_message, locate_contact, non_finite_message, output_grid
from .problem import MAX_SAMPLES, MAX_STEPS, METHODS, PAIRWISE_LIMIT, InitialState, Problem, SolverOptions, TopologyChange, min_pair_distance
from .result import PATH_SAMPLES, Result
from .deployment import Deployment
from .simulate import ENGINES, SOLVER_KEYS, resolve_problem, simulate
from .events import _Progress  # noqa: F401 - the JAX engine reports progress the same way

__all__ = ["SolverOptions", "InitialState", "TopologyChange", "Deployment", "Problem", "Result", "simulate", "min_pair_distance", "output_grid",
           "contact_gap", "locate_contact", "collision_message", "failure_message", "non_finite_message",
           "resolve_problem", "ENGINES", "METHODS", "SOLVER_KEYS", "MAX_SAMPLES", "MAX_STEPS", "PAIRWISE_LIMIT",
           "PATH_SAMPLES"]
