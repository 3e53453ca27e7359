"""Omni-wheel bases against differential drives on the same scenario (issue 13): the formation
error against time, the time to converge and the peak wheel speed.

``formatrix reproduce`` runs ``paper-leader-diffdrive`` and ``paper-position-diffdrive`` beside
the paper's omni runs and adds this comparison to its report (``--no-diffdrive`` skips it);
``benchmarks/diffdrive_comparison.py`` writes the same table as JSON. The quantities:

* formation error: ``max_k |zt_k|`` [m] (the edges between the hand points for differential
  drives);
* time to converge [s]: the first time after which the formation error and the controller's own
  error (leader ``max |at|``, position ``max_i |rt_i|``) both stay below :data:`TOLERANCE_M`
  (:func:`formatrix.studies.outcome.convergence_time`); None if they do not by the end;
* peak wheel speed [rad/s]: omni wheels ``G(q)^T qdot`` (the power dual of the torque map G),
  differential drives ``(v -+ omega b / 2) / R``, the largest over robots, wheels and samples.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .agents import omni_input_matrix
from .plots import _clipped_log, _floor_band, distance_floor
from .studies.outcome import convergence_time

__all__ = ["TOLERANCE_M", "drive_metrics", "plot_drive_comparison"]

#: Convergence tolerance of the comparison [m].
TOLERANCE_M = 1e-2


def _errors(result):
    """The formation error (n_t,) [m] and the controller's own error (n_t,) [m, rad]."""
    zt = np.nanmax(np.abs(result.distance_errors), axis=1)
    if result.controller == "leader":
        own = np.abs(result.leader_error).max(axis=1)
    elif result.controller == "position":
        own = np.linalg.norm(result.position_error, axis=2).max(axis=1)
    else:
        own = np.zeros_like(zt)
    return zt, own


def peak_wheel_speed(result, plant) -> float:
    """The largest wheel speed of the run [rad/s] (omni bases from ``G(q)^T qdot``; differential
    drives from the result's ``wheel_speeds``); NaN for point masses.

    Parameters
    ----------
    result : Result
    plant : the run's robot model (``problem.closed_loop.plant``)
    """
    if "wheel_speeds" in result.dataset:
        return float(np.abs(result.wheel_speeds).max())
    if getattr(plant, "arm", None) is None:
        return math.nan
    G = omni_input_matrix(result.angles, plant.wheel_radius, plant.arm)          # (n_t, n, 3, 3)
    qdot = np.concatenate([result.velocities, result.angular_velocities[..., None]], axis=-1)
    return float(np.abs(np.einsum("...ij,...i->...j", G, qdot)).max())


def drive_metrics(result, plant) -> dict:
    """The comparison's row of one run: ``status``, ``time_to_converge_s``,
    ``final_formation_error_m``, ``final_controller_error``, ``peak_wheel_speed_rad_s``,
    ``peak_speed_m_s`` (the robots' (hand points') speed), ``min_pair_distance_m``.

    Parameters
    ----------
    result : Result
    plant : the run's robot model (``problem.closed_loop.plant``)
    """
    zt, own = _errors(result)
    t_conv = convergence_time(result.t, np.maximum(zt, own), TOLERANCE_M)
    speed = result.speeds if "speeds" in result.dataset else np.linalg.norm(result.velocities, axis=2)
    return {"status": result.status, "time_to_converge_s": None if math.isnan(t_conv) else t_conv,
            "final_formation_error_m": float(zt[-1]), "final_controller_error": float(own[-1]),
            "peak_wheel_speed_rad_s": peak_wheel_speed(result, plant), "peak_speed_m_s": float(np.abs(speed).max()),
            "min_pair_distance_m": float(result.min_pair_distance)}


def plot_drive_comparison(pairs) -> Figure:
    """The formation error against time of each ``(title, omni result, differential-drive result)``
    of ``pairs``, one panel per pair, on a log scale with the tolerance marked.

    Parameters
    ----------
    pairs : sequence of (str, Result, Result)
    """
    pairs = list(pairs)
    fig = Figure(figsize=(6.4, 2.7 * len(pairs)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(len(pairs), 1, sharex=True))
    for ax, (title, omni, dd) in zip(axes, pairs):
        floors = [f for f in (distance_floor(omni), distance_floor(dd)) if f is not None]
        floor = max(floors) if floors else 1e-14
        errors = [(res, _errors(res)[0]) for res in (omni, dd)]
        _clipped_log(ax, np.concatenate([e for _, e in errors]), floor)
        if floors:
            _floor_band(ax, floor, floor / 10.0, f"below the solver's resolution $\\sqrt{{2d}}\\,$atol = {floor:.2g} m")
        for (res, zt), style, label in zip(errors, ("-", "--"), ("omni-wheel bases", "differential drives (hand points)")):
            ax.plot(res.t, np.maximum(zt, floor), ls=style, label=label)
        ax.axhline(TOLERANCE_M, color="0.3", ls=":", lw=0.9, label=f"tolerance {TOLERANCE_M:g} m")
        ax.set_ylabel(r"max$_k |\tilde z_k|$ [m]")
        ax.set_title(f"{title}: formation error, omni against differential drive", fontsize=10)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("time $t$ [s]")
    return fig
