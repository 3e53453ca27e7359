"""Numbers drawn from a :class:`~formatrix.simulation.Result`: the run summary.

``summary(result)`` gives the keys of ``summary.json`` (SI units, radians).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["summary"]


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
    (position control; None otherwise), ``final_max_speed``, ``final_max_abs_angle_error``,
    ``max_power_balance_residual``, ``lyapunov_max_increase``, ``events``, ``solver``
    (method, rtol, atol, nfev, nsteps) and ``wall_time_s``.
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
        "final_max_abs_distance_error": float(np.max(np.abs(result.distance_errors[-1]))),
        "min_pair_distance": result.min_pair_distance,
        "min_pair_distance_time": result.min_pair_distance_time,
        "min_pair_agents": [names[i], names[j]],
        "final_max_speed": float(np.max(np.linalg.norm(result.velocities[-1], axis=1))),
        "final_leader_position_error": None,
        "final_leader_angle_error": None,
        "position_error_norm_at_10s": None,
        "final_position_error_norm": None,
        "max_omega_norm_after_20s": None,
        "max_power_balance_residual": _finite_max(np.abs(result.power_balance_residual)),
        "lyapunov_max_increase": _finite_max(np.diff(result.lyapunov)) if t.size > 1 else 0.0,
        "events": result.events,
        "solver": {k: stats.get(k) for k in ("method", "rtol", "atol", "nfev", "nsteps")},
        "wall_time_s": float(stats.get("wall_time_s", math.nan)) if wall_time_s is None else float(wall_time_s),
    }
    if "angle_error" in ds:
        out["final_max_abs_angle_error"] = float(np.max(np.abs(ds["angle_error"].values[-1])))
    if result.controller == "leader":
        at = result.leader_error[-1]
        out["final_leader_position_error"] = float(np.hypot(at[0], at[1]))
        out["final_leader_angle_error"] = float(abs(at[2]))
    if result.controller == "position":
        nrm = result.position_error_norm
        out["position_error_norm_at_10s"] = float(nrm[result.at(10.0)]) if t[-1] >= 10.0 else None
        out["final_position_error_norm"] = float(nrm[-1])
        after = t >= 20.0
        out["max_omega_norm_after_20s"] = float(result.omega_norm[after].max()) if after.any() else None
    return out
