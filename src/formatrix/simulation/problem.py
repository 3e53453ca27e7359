"""The problem of one run: solver options, the initial state, the horizon and the contact distance."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.integrate as si
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from .. import _validate
from ..closedloop import ClosedLoop
from ..exceptions import DegenerateConfigurationError, FormatrixValueError
from .discrete_gradient import DiscreteGradient

__all__ = ["SolverOptions", "InitialState", "Problem", "min_pair_distance", "METHODS"]

METHODS = {"DOP853": si.DOP853, "RK45": si.RK45, "RK23": si.RK23, "Radau": si.Radau, "BDF": si.BDF, "LSODA": si.LSODA,
           "discrete-gradient": DiscreteGradient}

#: Largest number of output samples and of forced solver steps one run may ask for.
MAX_SAMPLES = 1e6
MAX_STEPS = 1e8

#: Above this many agents, pair distances use a k-d tree instead of all pairs.
PAIRWISE_LIMIT = 1500


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """Integrator settings.

    method : one of DOP853 (default: explicit 8th order, the loops are non-stiff), RK45,
        RK23, Radau, BDF, LSODA (scipy's), or "discrete-gradient" (the energy-preserving
        scheme of :mod:`formatrix.simulation.discrete_gradient`, numpy engine).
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
            from ..exceptions import suggest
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
    dynamic formation law (default: on the Casimir leaf).

    Parameters
    ----------
    positions : (n, d) array [m]
        Initial positions.
    velocities : (n, d) array [m/s]
        Initial velocities.
    angles : (n,) array [rad], optional
        Initial headings (rigid bodies only).
    angular_velocities : (n,) array [rad/s], optional
        Initial turn rates (rigid bodies only).
    zt : (m,) array [m], optional
        Initial controller state of the dynamic law (default: on the Casimir leaf).
    """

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

    Parameters
    ----------
    closed_loop : ClosedLoop
        The plant and its controllers.
    initial : InitialState
        The state at t = 0.
    t_end : float [s], > 0
        The horizon.
    solver : SolverOptions
        Integrator settings (default ``SolverOptions()``).
    snapshot_times : tuple of float [s]
        Times at which figures show the formation (sampled as well).
    name : str
        Name of the run (results, figures, messages).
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

    def as_point_masses(self, **changes) -> "Problem":
        """The same problem with its robots replaced by point masses of their translational mass
        (no headings, no orientation control); ``changes`` replace further fields (``t_end=...``).
        For omni bases under inverse dynamics the positions then follow the same law."""
        import dataclasses

        from ..agents import PointMass

        cl = self.closed_loop
        loop = dataclasses.replace(cl, plant=PointMass(masses=cl.masses, n=cl.graph.n, d=cl.plant.d), orientation=None)
        ini = dataclasses.replace(self.initial, angles=None, angular_velocities=None)
        return dataclasses.replace(self, closed_loop=loop, initial=ini, **changes)

    def y0(self) -> np.ndarray:
        """The flat initial state (size,) of the closed loop, checked against its shapes."""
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

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions (n >= 2).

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


