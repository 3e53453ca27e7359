"""Numbers drawn from a :class:`~formatrix.simulation.Result`: the run summary.

``summary(result)`` gives the keys of ``summary.json`` (SI units, radians).
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import place_shape

__all__ = ["summary", "leader_index", "leader_target", "leader_formation_target", "takeoff_times"]


def takeoff_times(result) -> np.ndarray | None:
    """For runs with a ground (``attrs["ground_height"]``): the first sample time [s] (n,) at which
    each robot is above the ground's height plus its clearance (NaN: it never took off), else None."""
    attrs = result.dataset.attrs
    if "ground_height" not in attrs:
        return None
    up = result.positions[..., 2] > float(attrs["ground_height"]) + float(attrs["ground_clearance"])
    return np.where(up.any(axis=0), result.t[np.argmax(up, axis=0)], np.nan)


def leader_index(result) -> int:
    """The leader agent (0-based), from the result's own metadata (``attrs["leader"]``); agent 0
    (the paper's agent 1) for results written before the metadata existed."""
    return int(result.dataset.attrs.get("leader", 0))


def leader_formation_target(result) -> np.ndarray | None:
    """The desired formation of leader control (n_t, n, d) [m], or None when the run has no
    target shape: the shape placed so that the leader sits at a*(t) and the leader edge
    points at alpha*(t) (the angle of r_L - r_j; in space the attitude (psi*, theta*, gamma*)
    with the third agent ``attrs["third"]``), from the result's metadata.
    """
    ds = result.dataset
    if "shape" not in ds or "neighbour" not in ds.attrs or "leader_reference" not in ds:
        return None
    third = int(ds.attrs["third"]) if "third" in ds.attrs else None
    return place_shape(ds["shape"].values, leader_index(result), int(ds.attrs["neighbour"]),
                       ds["leader_reference"].values, third=third)


def leader_target(result) -> np.ndarray:
    """``a*(t)`` (n_t, 3) (in space (n_t, 6)): leader position and leader-edge angle targets (the
    stored reference; reconstructed from the error ``at`` for older result files)."""
    ds = result.dataset
    if "leader_reference" in ds:
        return ds["leader_reference"].values
    L = leader_index(result)
    at = result.leader_error
    out = np.empty_like(at)
    out[:, :2] = result.positions[:, L, :] + at[:, :2]
    out[:, 2] = at[:, 2]  # alpha* itself is not stored in older files; the error is
    return out


def _finite_max(x) -> float | None:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def summary(result, *, wall_time_s: float | None = None) -> dict:
    """The run's headline figures as a JSON-ready dict.

    Keys: ``scenario``, ``status``, ``message``, ``t_end``, ``final_max_abs_distance_error`` (edges),
    ``min_pair_distance`` / ``min_pair_distance_time`` / ``min_pair_agents`` (all pairs),
    ``final_leader_position_error`` / ``final_leader_angle_error`` (leader control),
    ``position_error_norm_at_10s`` / ``final_position_error_norm`` / ``max_omega_norm_after_20s``
    (position control; None otherwise), ``final_formation_error`` (leader control: largest
    distance to the shape placed at a*, which catches a mirrored formation),
    ``min_rho_margin`` and ``rho_condition_violated_until_s`` (position control: the
    condition rho > |F^T f| of Proposition 6), ``final_max_speed``, ``final_kinetic_energy``,
    ``final_max_abs_angle_error``, for quadrotors ``max_rotor_thrust`` / ``min_rotor_thrust`` [N],
    ``rotor_thrusts_within_limits``, ``time_at_rotor_limits`` [s] (some rotor at a limit) and
    ``final_max_attitude_error`` [rad], with a ground ``takeoff_time`` [s] (when the last robot rose
    above the ground's clearance; None if one never did) and ``max_ground_penetration`` [m] (the
    deepest any robot sank below the ground's height),
    ``max_power_balance_residual``, ``lyapunov_max_increase``, ``events``, ``topology_changes`` (time [s],
    change, needed, rigid, minimally_rigid, ok, repair: agent pairs or None, reason), ``solver``
    (method, rtol, atol, nfev, nsteps) and ``wall_time_s``. Units and meanings: the table
    *summary.json* of docs/simulation.md; :func:`formatrix.simulate_batch` gives each run the
    keys of this summary that its final state and samples determine, under the same names.
    """
    t = result.t
    ds = result.dataset
    stats = result.solver_stats
    names = result.agent_names
    i, j = result.min_pair_agents
    out = {
        "scenario": ds.attrs["name"],
        "status": result.status,
        "message": result.message,
        "controller": result.controller,
        "t_end": float(t[-1]),
        "final_max_abs_distance_error": _finite_max(np.abs(result.distance_errors[-1])),   # edges present at the end
        "min_pair_distance": result.min_pair_distance,
        "min_pair_distance_time": result.min_pair_distance_time,
        "min_pair_agents": [names[i], names[j]],
        "final_max_speed": float(np.max(np.linalg.norm(result.velocities[-1], axis=1))),
        "final_kinetic_energy": float(result.kinetic_energy[-1]),
        "final_leader_position_error": None,
        "final_leader_angle_error": None,
        "position_error_norm_at_10s": None,
        "final_position_error_norm": None,
        "max_omega_norm_after_20s": None,
        "max_power_balance_residual": _finite_max(np.abs(result.power_balance_residual)),
        "lyapunov_max_increase": _finite_max(np.diff(result.lyapunov)) if t.size > 1 else 0.0,
        "events": result.events,
        "topology_changes": result.topology_changes,
        "solver": {k: stats.get(k) for k in ("method", "rtol", "atol", "nfev", "nsteps")},
        "method_choice": result.method_choice,
        "wall_time_s": float(stats.get("wall_time_s", math.nan)) if wall_time_s is None else float(wall_time_s),
    }
    if "angle_error" in ds:
        out["final_max_abs_angle_error"] = float(np.max(np.abs(ds["angle_error"].values[-1])))
    if "rotor_thrusts" in ds:
        # quadrotors: the rotor thrusts the plant applied against their limits, and the attitude loop's error
        thr = ds["rotor_thrusts"].values
        hi, lo = ds["max_thrust"].values[None, :, None], ds["min_thrust"].values[None, :, None]
        at_limit = np.any((thr >= hi) | (thr <= lo), axis=(1, 2))
        out.update(max_rotor_thrust=float(thr.max()), min_rotor_thrust=float(thr.min()),
                   rotor_thrusts_within_limits=bool(np.all((thr <= hi) & (thr >= lo))),
                   time_at_rotor_limits=float(np.sum(np.diff(t)[at_limit[:-1]])) if t.size > 1 else 0.0,
                   final_max_attitude_error=float(np.max(ds["attitude_error"].values[-1])))
    takeoff = takeoff_times(result)
    if takeoff is not None:
        out["takeoff_time"] = None if np.any(np.isnan(takeoff)) else float(np.max(takeoff))
        out["max_ground_penetration"] = float(max(0.0, ds.attrs["ground_height"] - np.min(result.positions[..., 2])))
    if result.controller == "leader":
        at = result.leader_error[-1]
        d = result.positions.shape[2]
        # the leader's distance to a*, and the largest of its angle errors (one in the plane, three in space)
        out["final_leader_position_error"] = float(np.hypot(at[0], at[1]) if d == 2 else np.linalg.norm(at[:d]))
        out["final_leader_angle_error"] = float(abs(at[2]) if d == 2 else np.max(np.abs(at[d:])))
        form = leader_formation_target(result)
        # the formation may meet every z* and a* yet be a mirror image (paper Remark 7)
        out["final_formation_error"] = (None if form is None else
                                        float(np.max(np.linalg.norm(result.positions[-1] - form[-1], axis=1))))
    if result.controller == "position":
        nrm = result.position_error_norm
        out["position_error_norm_at_10s"] = float(nrm[result.at(10.0)]) if t[-1] >= 10.0 else None
        out["final_position_error_norm"] = float(nrm[-1])
        after = t >= 20.0
        out["max_omega_norm_after_20s"] = float(result.omega_norm[after].max()) if after.any() else None
        if "rho_margin" in ds:
            # Proposition 6 assumes rho > |F^T f| along the run
            margin = result.rho_margin
            out["min_rho_margin"] = _finite_max(-margin) and -_finite_max(-margin)
            bad = np.flatnonzero(margin <= 0)
            out["rho_condition_violated_until_s"] = float(t[bad[-1]]) if bad.size else None
    return out
