"""Figures of a run: the paper's plots (Section IX), one PNG per panel.

Every function takes a :class:`~formatrix.simulation.Result` and returns a
:class:`matplotlib.figure.Figure` built directly (no pyplot, no global state, safe under
any backend). Agent ``i`` has the same colour (:func:`agent_color`, the tab10 palette) in
every figure and in the animation; titles name the scenario (``dataset.attrs["name"]``) and,
for a run that stopped early, its status.

:func:`write_figures` writes the paper's set of figures for a controller kind:

* leader control: ``x(t)``, ``y(t)``, ``zt(t)``, ``at(t)``, the plane at 2.5, 10, 30, 60 s;
* position control: ``|rt|(t)``, ``zt(t)``, ``z(t)``, ``|omega|(t)``, the plane at 4, 10, 30, 80 s;
* quadrotors: thrust per robot against the limits, attitude error (their altitude: every team in space);
* every run: energies and the Lyapunov function; differential drives: the wheel speeds (and
  torques) against their limits.

(The snapshot times come from ``dataset.attrs["snapshot_times"]`` when the run set them.)
"""

from __future__ import annotations

import json
import math
import os

import matplotlib
import numpy as np
from matplotlib import patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.mathtext import MathTextParser
from matplotlib.patches import Circle

from ._io import atomic_path
from .exceptions import FormatrixValueError, suggest
from .analysis import leader_formation_target, leader_index, leader_target, takeoff_times

__all__ = [
    "agent_color",
    "edge_label",
    "plot_coordinate",
    "plot_distance_errors",
    "plot_distances",
    "plot_leader_error",
    "plot_position_error_norm",
    "plot_omega_norm",
    "plot_energies",
    "plot_lyapunov",
    "plot_plane",
    "plot_thrust",
    "plot_attitude_error",
    "plot_slowest_mode",
    "plot_sampled_commands",
    "plot_wheel_speeds",
    "plot_margins",
    "write_figures",
    "DEFAULT_SNAPSHOTS",
]

#: The qualitative palette of the agents (agent i -> colour i mod 10).
AGENT_COLORS = tuple(matplotlib.colormaps["tab10"].colors)
#: Edge palette (edges are not agents: a different, 20-colour palette).
EDGE_COLORS = tuple(matplotlib.colormaps["tab20"].colors)
_EDGE_STYLES = ("-", "--", ":", "-.")
#: Per-agent dash patterns and markers of the time plots (with the colour, agent i -> entry
#: i mod 10): two agents on the same curve stay visible, each through the other's gaps.
AGENT_DASHES = ("-", (0, (6, 2)), (0, (1.5, 1.5)), (0, (7, 2, 1.5, 2)), (0, (3.5, 2)),
                (0, (9, 2.5, 1.5, 2.5, 1.5, 2.5)), (0, (1.5, 3)), (0, (5, 1.5, 5, 4)), (0, (2.5, 1, 1, 1)), (0, (11, 3)))
AGENT_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">", "*")
#: Markers per line in a time plot (placed at staggered samples, so they never coincide).
_MARKS_PER_LINE = 7

#: The paper's snapshot times [s] per controller kind (Figs. Sim_D_BM_plane, Sim_H_2).
DEFAULT_SNAPSHOTS = {"leader": (2.5, 10.0, 30.0, 60.0), "position": (4.0, 10.0, 30.0, 80.0)}

#: Arm L of the paper's omni base [m]: the drawn body radius.
BODY_RADIUS = 0.2

_STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 8.5,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "lines.linewidth": 1.4,
    "legend.frameon": False,
    "figure.dpi": 100,
}

_TIME_LABEL = "time $t$ [s]"


def agent_color(i: int) -> tuple:
    """RGB colour of agent ``i`` (0-based), the same in every figure.

    >>> agent_color(0) == agent_color(10)
    True
    """
    return AGENT_COLORS[int(i) % len(AGENT_COLORS)]


def agent_style(i: int, n_samples: int | None = None, n_agents: int = 1) -> dict:
    """Line keywords of agent ``i`` (0-based) in a time plot: its colour, dash pattern and
    marker; with ``n_samples`` (the line's length) markers at staggered samples, so the
    markers of agents that share a curve never coincide.

    >>> agent_style(0)["ls"], agent_style(1)["marker"]
    ('-', 's')
    """
    k = int(i) % len(AGENT_COLORS)
    style = {"color": agent_color(i), "ls": AGENT_DASHES[k], "marker": AGENT_MARKERS[k], "ms": 4.5,
             "mfc": "white", "mew": 1.0}
    if n_samples is not None:
        step = max(1, int(n_samples) // _MARKS_PER_LINE)
        style["markevery"] = (int(step * (0.5 + int(i) % max(1, n_agents)) / max(1, n_agents)) % step, step)
    return style


def edge_label(result, k: int) -> str:
    """``"(i,j)"`` for edge ``k`` with the agents' display names (the paper's numbering)."""
    names = result.agent_names
    i, j = (int(v) for v in result.edges[k])
    return f"({names[i]},{names[j]})"


# ---------------------------------------------------------------------- helpers
def _figure(figsize=(6.4, 3.8)) -> tuple[Figure, object]:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _styled(func):
    """Run a plotting function under the module's style (a local rc context)."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(_STYLE):
            return func(*args, **kwargs)

    return wrapper


def _scenario(result) -> str:
    return str(result.dataset.attrs.get("name", "run"))


def _title(result, what: str) -> str:
    text = f"{_scenario(result)}: {what}"
    if result.status != "success":
        text += f"\n[run stopped: {result.status} at t = {result.t[-1]:.4g} s]"
    return text


def _fmt_time(t: float) -> str:
    return f"{float(t):g}"


def _legend(fig, ax, *, ncol=1, handles=None, labels=None):
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right center", ncol=ncol, handlelength=1.8)


def _time_axis(ax, result, t_max=None):
    """Time limits and label; every topology change of the run marked by a dashed line and its
    description (every time plot calls this)."""
    t = result.t
    hi = float(t[-1]) if t_max is None else min(float(t_max), float(t[-1]))
    ax.set_xlim(float(t[0]), hi if hi > t[0] else float(t[0]) + 1.0)
    ax.set_xlabel(_TIME_LABEL)
    for ch in result.topology_changes:
        if float(t[0]) <= ch["time"] <= hi:
            ax.axvline(ch["time"], color="0.3", ls=(0, (4, 3)), lw=0.9, zorder=0.5)
            ax.annotate(f"{ch['change']}" + ("" if ch["ok"] else " (breaks the graph)"), (ch["time"], 0.98),
                        xycoords=("data", "axes fraction"), rotation=90, va="top", ha="right", fontsize=7,
                        color="0.3")


def _top(values, default: float = 1.0) -> float:
    """Largest finite value, or ``default`` when there is none (no NaN warnings)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else default


def _log_floor(ax, values, decades: float | None = 14.0):
    """Log y-axis whose bottom stops ``decades`` below the peak (solver noise is not data), or
    at the smallest positive value when ``decades`` is None (limits from the data alone);
    stays linear (from 0) when nothing is positive or the values span under two decades."""
    v = np.asarray(values, dtype=float)
    pos = v[np.isfinite(v) & (v > 0)]
    if not pos.size:
        return
    top = float(pos.max())
    if top < 100.0 * float(pos.min()):
        ax.set_ylim(0.0, 1.08 * top)
        return
    ax.set_yscale("log")
    low = float(pos.min()) if decades is None else max(float(pos.min()), top * 10.0 ** (-decades))
    ax.set_ylim(low / 2.0, top * 3.0)


def _body_radius(result) -> float:
    """The robots' size as drawn [m]: the omni base's arm L (where the wheels sit), else the body
    radius, from the result's metadata; else 0.2 m."""
    ds = result.dataset
    for key in ("arm", "body_radius"):
        if key in ds:
            arm = float(np.max(ds[key].values))
            if math.isfinite(arm) and arm > 0:
                return arm
    return BODY_RADIUS


def _reference_path(result) -> np.ndarray | None:
    """The reference path (k, 2) [m], or None: the path the result keeps (the leader's a*(t)
    or the VRS frame origin r_S(t) over [0, t_end]); for older files, the trajectory the data
    holds (the leader's target, or the VRS point of the first agent)."""
    ds = result.dataset
    if "reference_path" in ds:
        return ds["reference_path"].values
    if result.controller == "leader":
        return leader_target(result)[:, :2]
    if result.controller == "position":
        return ds["target_positions"].values[:, 0, :]
    return None


def _leader_reference(result) -> np.ndarray | None:
    """The leader's reference a*(t) (n_t, 3) [m, m, rad] on the result's time grid, or None."""
    if result.controller != "leader":
        return None
    ds = result.dataset
    if "leader_reference" in ds:
        return ds["leader_reference"].values
    return leader_target(result)


def reference_stop_time(result) -> float | None:
    """The time [s] from which the leader's reference a*(t) stays constant, read off the
    reference's own samples: the first sample after its last change (changes below
    1e-12 x the reference's range [m] or 1e-12 rad count as none). None when the run has no
    leader reference, when a* is constant from the start, or when it still moves at the end.

    For the paper's path (duration T = 50 s) this is 50 s on a grid that holds t = 50 s.
    """
    a = _leader_reference(result)
    if a is None or a.shape[0] < 2:
        return None
    t = result.t
    scale = np.ones(a.shape[1])
    scale[:2] = max(1.0, float(np.max(np.ptp(a[:, :2], axis=0))))
    moving = np.any(np.abs(np.diff(a, axis=0)) > 1e-12 * scale, axis=1)      # (n_t - 1,)
    if not np.any(moving):
        return None
    last = int(np.flatnonzero(moving)[-1]) + 1                              # first sample of the rest
    if last >= t.size - 1:
        return None
    return float(t[last])


def _mark_reference_stop(ax, result):
    """A vertical line where a*(t) stops moving (:func:`reference_stop_time`), in the legend."""
    ts = reference_stop_time(result)
    if ts is not None:
        ax.axvline(ts, color="tab:olive", ls=(0, (2, 2)), lw=1.1, zorder=0.6,
                   label=f"$a^*$ constant from $t$ = {ts:.4g} s")


# ---------------------------------------------------------------------- solver resolution
def _atol(result) -> float | None:
    """The run's absolute tolerance atol (from its solver statistics), or None."""
    stats = result.solver_stats or {}
    atol = stats.get("atol")
    try:
        atol = float(np.max(atol))
    except (TypeError, ValueError):
        return None
    return atol if math.isfinite(atol) and atol > 0 else None


def distance_floor(result) -> float | None:
    """The smallest edge-length error |z̃_k| [m] the solver resolves: ``sqrt(2 d) atol`` (the
    difference of two positions, each of d coordinates known to about atol; see
    :func:`position_floor`). None when the result does not record atol."""
    atol = _atol(result)
    return None if atol is None else math.sqrt(2 * result.positions.shape[2]) * atol


def position_floor(result) -> float | None:
    """The smallest team position error norm |rt| [m] the solver resolves: ``sqrt(n d) atol``.

    The solver keeps each step's error per state coordinate below ``atol + rtol |y|``; the
    errors rt = r* - r are differences of nearby positions, so once they are small the
    absolute part decides: each of the ``n d`` position coordinates is known to about atol,
    and |rt| to ``sqrt(n d) atol``. Below that the curve is integration noise (the paper's
    position run: atol = 1e-10, floor 3.5e-10 m; the noise lies between 1e-13 and 1e-10 m).
    None when the result does not record atol.
    """
    atol = _atol(result)
    if atol is None:
        return None
    n, d = result.positions.shape[1:]
    return math.sqrt(n * d) * atol


def _state_error(result):
    """``(e(t), floor)``: a norm of the controller's error that V is quadratic in near the target,
    and the smallest value of it the solver resolves [m] (see :func:`position_floor`):
    position control |rt| with ``sqrt(n d) atol``; otherwise the distance errors (and leader
    control's at_xy) as one norm, with ``sqrt(2 m (+ 2)) atol`` (each is a difference of positions)."""
    atol = _atol(result)
    if atol is None:
        return None, None
    if result.controller == "position":
        return result.position_error_norm, position_floor(result)
    parts = [np.asarray(result.distance_errors, dtype=float)]
    if result.controller == "leader":
        parts.append(np.asarray(result.leader_error, dtype=float)[:, :2])
    e = np.sqrt(sum(np.sum(p ** 2, axis=1) for p in parts))
    k = sum(2 * p.shape[1] for p in parts)
    return e, math.sqrt(k) * atol


def lyapunov_floor(result) -> float | None:
    """The level [J] below which the run's Lyapunov function is integration noise, from the data:
    the largest V at the samples where the state error e is below what the solver resolves
    (:func:`_state_error`: |rt| under ``sqrt(n d) atol`` for position control). None when e never
    gets there (or the result records no atol)."""
    e, fl = _state_error(result)
    if e is None or fl is None:
        return None
    V = np.asarray(result.lyapunov, dtype=float)
    noise = np.isfinite(e) & np.isfinite(V) & (e <= fl)
    if not np.any(noise):
        return None
    floor = float(np.max(V[noise]))
    return floor if floor > 0 else None


def _floor_band(ax, floor, bottom, label):
    """Shade the band below ``floor`` down to ``bottom`` (log axis) and name it in the legend."""
    ax.axhspan(bottom, floor, color="0.85", alpha=0.7, lw=0, zorder=0.4, label=label)
    ax.axhline(floor, color="0.5", lw=0.8, ls=(0, (1, 1.5)), zorder=0.45)


def _clipped_log(ax, values, floor):
    """Log y-axis from a decade below ``floor`` to above the peak; the values clipped at the
    floor (returned for plotting): what lies below it is not data."""
    v = np.asarray(values, dtype=float)
    top = _top(v[v > 0], 1.0) if np.any(v > 0) else 1.0
    ax.set_yscale("log")
    ax.set_ylim(floor / 10.0, max(top, floor * 10.0) * 3.0)
    return np.where(np.isfinite(v), np.maximum(v, floor), v)


# ---------------------------------------------------------------------- time plots
@_styled
def plot_coordinate(result, axis: str = "x") -> Figure:
    """``x(t)`` or ``y(t)`` [m] of every agent; the leader's reference dashed (leader control)."""
    comps = {"x": 0, "y": 1}
    if axis not in comps:
        raise FormatrixValueError(f"`axis` must be 'x' or 'y', got {axis!r}{suggest(str(axis), comps)}")
    c = comps[axis]
    fig, ax = _figure()
    t, r = result.t, result.positions
    n = r.shape[1]
    if result.controller == "leader":  # a wide pale band under the agents: the leader's line runs inside it
        L = leader_index(result)
        ax.plot(t, leader_target(result)[:, c], color="0.55", lw=5.0, alpha=0.45, solid_capstyle="butt", zorder=1.5,
                label=f"leader reference ${axis}_{{{result.agent_names[L]}}}^*$ [m]")
    for i, name in enumerate(result.agent_names):
        ax.plot(t, r[:, i, c], lw=1.3, zorder=2 + i / max(n, 1), label=f"agent {name}", **agent_style(i, t.size, n))
    _time_axis(ax, result)
    if result.controller == "leader":
        _mark_reference_stop(ax, result)
    ax.set_ylabel(f"${axis}$-coordinate [m]")
    ax.set_title(_title(result, f"${axis}$-coordinate of the agents"))
    _legend(fig, ax)
    return fig


def _edge_figure(result):
    """Figure for per-edge lines: legend at the right for few edges, below for many."""
    many = result.edges.shape[0] > 10
    fig, ax = _figure((6.4, 4.9) if many else (6.4, 3.8))
    return fig, ax, many


def _edge_legend(fig, ax, many):
    if many:
        h, l = ax.get_legend_handles_labels()
        fig.legend(h, l, loc="outside lower center", ncol=6, handlelength=1.8, columnspacing=1.2)
    else:
        _legend(fig, ax)


def _edge_lines(ax, result, values):
    t = result.t
    for k in range(values.shape[1]):
        ax.plot(t, values[:, k], color=EDGE_COLORS[k % len(EDGE_COLORS)],
                ls=_EDGE_STYLES[(k // len(EDGE_COLORS)) % len(_EDGE_STYLES)], lw=1.2,
                label=edge_label(result, k))


@_styled
def plot_distance_errors(result) -> Figure:
    """Distance errors ``zt_k(t) = z_k - z*_k`` [m], one line per edge ``(i,j)``."""
    fig, ax, many = _edge_figure(result)
    _edge_lines(ax, result, result.distance_errors)
    ax.axhline(0.0, color="k", lw=0.7)
    _time_axis(ax, result)
    ax.set_ylabel(r"distance error $\tilde z_k$ [m]")
    ax.set_title(_title(result, r"distance errors $\tilde z$"))
    _edge_legend(fig, ax, many)
    return fig


@_styled
def plot_distances(result) -> Figure:
    """Distances ``z_k(t)`` [m] per edge, the all-pairs minimum dashed, and its minimum level."""
    fig, ax, many = _edge_figure(result)
    _edge_lines(ax, result, result.distances)
    dmin = result.pair_distance_min
    ax.plot(result.t, dmin, "k--", lw=1.3, label="min over all pairs")
    lo, tlo = result.min_pair_distance, result.min_pair_distance_time
    ax.axhline(lo, color="tab:red", lw=0.9, ls=":", label=f"minimum {lo:.3g} m (t = {tlo:.3g} s)")
    ax.plot([tlo], [lo], "o", color="tab:red", ms=4)
    _time_axis(ax, result)
    top = _top(result.distances)
    ax.set_ylim(0.0, top * 1.05)
    ax.set_ylabel("distance $z_k$ [m]")
    ax.set_title(_title(result, "distances $z$"))
    _edge_legend(fig, ax, many)
    return fig


@_styled
def plot_leader_error(result) -> Figure:
    """Leader error ``at = a* - a``: x, y [m] on the left axis, alpha [deg] on a twin axis (in
    space x, y, z [m] and the azimuth, elevation and twist errors [deg])."""
    fig, ax = _figure()
    t, at = result.t, result.leader_error
    p = 2 if at.shape[1] == 3 else 3                     # position components
    for c, (name, color, ls) in enumerate((("x", "k", "-"), ("y", "0.5", "--"), ("z", "tab:blue", ":"))[:p]):
        ax.plot(t, at[:, c], color=color, ls=ls, label=rf"$\tilde {name}$ [m]")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_ylabel(r"position error $\tilde x$, $\tilde y$ [m]" if p == 2 else r"position error $\tilde x$, $\tilde y$, $\tilde z$ [m]")
    tw = ax.twinx()
    tw.grid(False)
    angles = ((r"\tilde\alpha", "-."),) if p == 2 else ((r"\tilde\psi", "-."), (r"\tilde\theta", "--"), (r"\tilde\gamma", ":"))
    for c, (sym, ls) in enumerate(angles):
        tw.plot(t, np.degrees(at[:, p + c]), color=("tab:red", "tab:orange", "tab:purple")[c], lw=1.2, ls=ls,
                label=f"${sym}$ [deg]")
    tw.set_ylabel(r"angle error $\tilde\alpha$ [deg]" if p == 2 else "angle errors [deg]", color="tab:red")
    tw.tick_params(axis="y", colors="tab:red")
    # zero on both axes at the same height
    for a, v in ((ax, at[:, :p]), (tw, np.degrees(at[:, p:]))):
        m = _top(np.abs(v), 1.0) or 1.0
        a.set_ylim(-1.1 * m, 1.1 * m)
    _time_axis(ax, result)
    _mark_reference_stop(ax, result)
    ax.set_title(_title(result, r"leader error $\tilde a = a^* - a$"))
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = tw.get_legend_handles_labels()
    _legend(fig, ax, handles=h1 + h2, labels=l1 + l2)
    return fig


@_styled
def plot_position_error_norm(result, *, log: bool = True) -> Figure:
    """Position error norm ``|rt|(t)`` [m] over the team (log y-axis by default)."""
    fig, ax = _figure()
    e = result.position_error_norm
    floor = position_floor(result) if log else None
    if floor is not None and np.nanmin(e) < floor:
        shown = _clipped_log(ax, e, floor)
        _floor_band(ax, floor, floor / 10.0,
                    f"below the solver's resolution\n$\\sqrt{{nd}}\\,$atol = {floor:.2g} m (curve clipped)")
        ax.plot(result.t, shown, color="k", label=r"$\|\tilde r\|$ [m]")
    else:
        ax.plot(result.t, e, color="k", label=r"$\|\tilde r\|$ [m]")
        if log:
            _log_floor(ax, e)
        else:
            ax.set_ylim(0.0, _top(e) * 1.05 or 1.0)
    _time_axis(ax, result)
    ax.set_ylabel(r"position error norm $\|\tilde r\|$ [m]")
    ax.set_title(_title(result, r"position error norm $\|\tilde r\|$"))
    ax.legend(loc="upper right", frameon=True, framealpha=0.9)
    return fig


@_styled
def plot_omega_norm(result, t_max: float | None = 30.0, *, log: bool = False) -> Figure:
    """Sliding control signal norm ``|omega|(t)`` [N], until ``t_max`` [s] (the paper: 30 s)."""
    fig, ax = _figure()
    w = result.omega_norm
    t = result.t
    ax.plot(t, w, color="k", label=r"$\|\omega\|$")
    if log:
        _log_floor(ax, w)
    else:
        top = _top(w, 1.0) or 1.0
        ax.set_ylim(-0.03 * top, 1.08 * top)
    _time_axis(ax, result, t_max)
    ax.set_ylabel(r"control signal norm $\|\omega\|$ [N]")
    until = "" if t_max is None else f" (until {_fmt_time(min(t_max, t[-1]))} s)"
    ax.set_title(_title(result, r"sliding term $\|\omega\|$" + until))
    _legend(fig, ax)
    return fig


@_styled
def plot_sampled_commands(result, *, t_max: float | None = 10.0) -> Figure:
    """The commands a sampled controller's robots held (zero-order hold, drawn as steps) until
    ``t_max`` [s]: each robot's largest actuator command magnitude, in the model's units, with
    the deployment's saturation limit when it has one."""
    if "sampled_commands" not in result.dataset:
        raise FormatrixValueError("this run has no sampled controller (no [deployment]): nothing to draw")
    fig, ax = _figure()
    t = result.t
    u = result.dataset["sampled_commands"].values                  # (n_t, n, k)
    unit = result.dataset["sampled_commands"].attrs.get("units", "")
    names = result.agent_names
    big = np.max(np.abs(u), axis=2)                                 # (n_t, n)
    for i in range(u.shape[1]):
        ax.plot(t, big[:, i], drawstyle="steps-post", color=agent_color(i), lw=1.0, label=f"robot {names[i]}")
    dep = result.solver_stats.get("deployment") or {}
    if dep.get("saturation"):
        ax.axhline(dep["saturation"], color="0.3", ls="--", lw=0.9, label="saturation")
    _time_axis(ax, result, t_max)
    ax.set_ylim(bottom=0.0)
    what = "wheel torque" if unit == "N m" else "force"
    ax.set_ylabel(f"largest |{what}| command [{unit}]")
    rate = dep.get("rate")
    ax.set_title(_title(result, f"sampled commands ({rate:g} Hz, held between samples)" if rate else "sampled commands"))
    _legend(fig, ax, ncol=1)
    return fig


@_styled
def plot_wheel_speeds(result) -> Figure:
    """A differential-drive team's wheel speeds [rad/s] against time, each robot's left (solid) and
    right (dashed) wheel, with the wheel-speed limit; below, the wheel torques [N m] and their
    limit (dynamic robots) or the commanded wheel accelerations [rad/s^2] (kinematic ones)."""
    ds = result.dataset
    if "wheel_speeds" not in ds:
        raise FormatrixValueError("this run has no differential-drive robots: no wheel speeds to draw")
    second = "wheel_torques" if "wheel_torques" in ds and "wheel_accelerations" not in ds else "wheel_accelerations"
    fig = Figure(figsize=(6.4, 5.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax, bx = fig.subplots(2, 1, sharex=True)
    t, names = result.t, result.agent_names
    for a, key, limit_key in ((ax, "wheel_speeds", "max_wheel_speed"), (bx, second, "max_wheel_torque")):
        values = ds[key].values
        for i in range(values.shape[1]):
            a.plot(t, values[:, i, 0], color=agent_color(i), lw=1.0, label=f"robot {names[i]} left")
            a.plot(t, values[:, i, 1], color=agent_color(i), lw=1.0, ls="--", label=f"robot {names[i]} right")
        if limit_key in ds and key != "wheel_accelerations":
            lim = float(np.max(ds[limit_key].values))
            for sign in (1.0, -1.0):
                a.axhline(sign * lim, color="0.2", ls=":", lw=1.1, label="limit" if sign > 0 else None)
        _time_axis(a, result)
    ax.set_xlabel("")
    ax.set_ylabel(r"wheel speed $\dot\varphi$ [rad/s]")
    bx.set_ylabel("wheel torque $\\tau$ [N m]" if second == "wheel_torques" else
                  r"wheel acceleration command [rad/s$^2$]")
    ax.set_title(_title(result, "wheel speeds and their limits"))
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) > 13:   # many robots: the styles, not every robot
        handles = [Line2D([], [], color="0.3", lw=1.0), Line2D([], [], color="0.3", lw=1.0, ls="--"),
                   Line2D([], [], color="0.2", ls=":", lw=1.1)]
        labels = ["left wheels (robot colours)", "right wheels", "limit"]
    fig.legend(handles, labels, loc="outside right center", handlelength=1.8, fontsize=7.5)
    return fig


_FACTOR_LABELS = {"delay": "delay [s]", "rate": "sample rate [Hz]", "noise_position": "position noise (std) [m]",
                  "loss": "message loss probability [1]"}


@_styled
def plot_margins(margins: dict, *, name: str = "") -> Figure:
    """The margins of :func:`formatrix.margins.margins`: per factor, every run's convergence metric
    (the final largest edge error |zt| [m]; at the contact for a run that stopped on one) against
    the factor's value (filled: converged, hollow: not; the base run as a square), the tolerance,
    the final bracket (shaded) and the margin found."""
    factors = [f for f in _FACTOR_LABELS if f in margins]
    width = max(5.2, 3.3 * len(factors))         # one factor: still room for the title
    fig = Figure(figsize=(width, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, max(1, len(factors)), squeeze=False)[0]
    tol = margins["tolerance_m"]
    base = margins.get("base_run") or {}
    for ax, f in zip(axes, factors):
        fm = margins[f]
        runs = np.array([(v, ok, np.nan if e is None or not np.isfinite(e) else e) for v, ok, e in fm["runs"]],
                        dtype=float).reshape(-1, 3)
        ok = runs[:, 1] > 0
        top = np.nanmax(runs[:, 2]) if np.any(np.isfinite(runs[:, 2])) else 10 * tol
        err = np.where(np.isfinite(runs[:, 2]), runs[:, 2], 3 * max(top, tol))     # no metric: drawn on top
        ax.plot(runs[ok, 0], err[ok], "o", color="tab:green", ms=5, label="converged")
        ax.plot(runs[~ok, 0], err[~ok], "o", mfc="none", color="tab:red", ms=5, label="did not")
        b = margins["base"][f]
        e0 = base.get("final_max_abs_distance_error")
        if e0 is not None:
            ax.plot([b], [e0], "s", color="tab:green" if base.get("outcome") == "converged" else "tab:red",
                    mfc="none", ms=7, label="base run")
        lo, hi = fm["bracket"] or (None, None)
        if lo is not None and hi is not None:
            ax.axvspan(min(lo, hi), max(lo, hi), color="tab:blue", alpha=0.12, lw=0, label="final bracket")
        ax.axhline(tol, color="0.3", ls="--", lw=0.9, label=f"tolerance {tol:g} m")
        m = fm["margin"]
        if m is not None:
            ax.axvline(m, color="tab:blue", lw=1.0, label=f"margin {m:.3g}")
        ax.set_yscale("log")
        if f == "rate":
            from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

            ax.set_xscale("log")
            ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(_FACTOR_LABELS[f])
        ax.set_ylabel("final max |edge error| [m]")
        ax.set_title(f"{len(fm['runs'])} runs, {fm.get('rounds', '?')} rounds", fontsize=8)
        ax.legend(loc="best", fontsize=6.5)
    import textwrap

    fig.suptitle(textwrap.fill(f"{name + ': ' if name else ''}robustness margins (one factor at a time)",
                               width=int(9 * width)))
    return fig


@_styled
def plot_energies(result, *, log: bool = True) -> Figure:
    """Kinetic, spring and total energy ``W`` [J] over time (log or linear y-axis)."""
    fig, ax = _figure()
    t = result.t
    W = result.total_energy
    ax.plot(t, result.kinetic_energy, color="tab:blue", label=r"kinetic $\frac{1}{2}\dot r^T M \dot r$")
    ax.plot(t, result.spring_energy, color="tab:green", ls="--", label=r"springs $H_c(\tilde z)$")
    ax.plot(t, W, color="k", label="total $W$")
    if "rotational_energy" in result.dataset:
        quad = "body_rates" in result.dataset
        ax.plot(t, result.dataset["rotational_energy"].values, color="0.55", ls=":", lw=1.2,
                label=r"rotational $\frac{1}{2}\Omega^T J \Omega$" if quad else
                r"rotational $\frac{1}{2}\dot\varphi^T I \dot\varphi$")
    if log:
        _log_floor(ax, W)
    else:
        ax.set_ylim(0.0, _top(W) * 1.05 or 1.0)
    _time_axis(ax, result)
    ax.set_ylabel("energy [J]")
    ax.set_title(_title(result, "energies"))
    _legend(fig, ax)
    return fig


_LYAPUNOV_NAMES = {
    "leader": (r"$V = W + \frac{1}{2}\tilde a^T K_{Ia} \tilde a$", "Lyapunov function $V$"),
    "position": (r"$V_p = \frac{1}{2}\dot{\tilde r}^T M \dot{\tilde r} + \frac{1}{2}\tilde r^T K_{Ps} \tilde r + H_c$",
                 "Lyapunov function $V_p$"),
    "formation": (r"$W$ (kinetic + springs)", "Lyapunov function $W$"),
}


@_styled
def plot_lyapunov(result, *, log: bool = True) -> Figure:
    """The controller's Lyapunov function (V, V_p or W) [J], and below it the residual of
    the power balance ``dW/dt = -zdot^T B zdot + rdot^T nu`` [W] (a check of the run)."""
    fig = Figure(figsize=(6.4, 4.8), layout="constrained")
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1.0))
    label, name = _LYAPUNOV_NAMES.get(result.controller, _LYAPUNOV_NAMES["formation"])
    V = result.lyapunov
    floor = lyapunov_floor(result) if log else None
    if floor is not None:
        shown = _clipped_log(ax, V, floor)
        _floor_band(ax, floor, floor / 10.0, f"below the solver's resolution\n({floor:.2g} J, curve clipped)")
        ax.plot(result.t, shown, color="k", label=label + " [J]")
    else:
        ax.plot(result.t, V, color="k", label=label + " [J]")
        if log:
            _log_floor(ax, V, decades=None)
    if result.controller == "leader":
        _mark_reference_stop(ax, result)
    ax.set_ylabel(f"{name.split()[-1]} [J]")
    ax.set_title(_title(result, name))
    res = result.power_balance_residual
    ax2.plot(result.t, res, color="tab:purple", lw=1.0, label="power balance residual")
    ax2.axhline(0.0, color="k", lw=0.6)
    ax2.set_ylabel("residual [W]")
    ax2.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    _time_axis(ax2, result)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    fig.legend(h1 + h2, l1 + l2, loc="outside lower center", ncol=2)
    return fig


# ---------------------------------------------------------------------- quadrotors
def _quadrotor_run(result, what):
    if "rotor_thrusts" not in result.dataset:
        raise FormatrixValueError(f"the {what} figure needs a quadrotor run; this run's plant is "
                                  f"{result.dataset.attrs.get('plant', '?')!r}")


@_styled
def plot_thrust(result) -> Figure:
    """Quadrotors: the collective thrust of each robot [N] against its weight and the limit
    ``4 f_max``, and below it the largest and smallest rotor thrust of each robot [N] against
    the rotor limits ``f_min``, ``f_max`` (the thrusts the plant applies, after clipping); a run
    from the ground adds an inset on the take-off."""
    _quadrotor_run(result, "thrust")
    ds = result.dataset
    fig = Figure(figsize=(6.4, 5.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(2, 1, sharex=True)
    t, rotors = result.t, ds["rotor_thrusts"].values
    fmax, fmin, weight = (ds[k].values for k in ("max_thrust", "min_thrust", "weight"))
    for i, name in enumerate(result.agent_names):
        ax.plot(t, rotors[:, i].sum(axis=-1), color=agent_color(i), label=f"agent {name}")
        ax2.plot(t, rotors[:, i].max(axis=-1), color=agent_color(i), lw=1.1)
        ax2.plot(t, rotors[:, i].min(axis=-1), color=agent_color(i), lw=1.1, ls="--")
    ax.axhline(float(np.max(4 * fmax)), color="tab:red", lw=1.0, ls="-.", label=r"limit $4 f_{max}$")
    ax.axhline(float(np.mean(weight)), color="k", lw=0.9, ls=":", label="weight $m g$")
    ax.set_ylim(0.0, 1.08 * float(np.max(4 * fmax)))
    ax.set_ylabel("collective thrust $f$ [N]")
    ax.set_title(_title(result, "thrust per robot"))
    ax2.axhline(float(np.max(fmax)), color="tab:red", lw=1.0, ls="-.", label=r"rotor limits $f_{min}$, $f_{max}$")
    ax2.axhline(float(np.min(fmin)), color="tab:red", lw=1.0, ls="-.")
    ax2.plot([], [], color="0.3", lw=1.1, label="largest rotor")
    ax2.plot([], [], color="0.3", lw=1.1, ls="--", label="smallest rotor")
    span = float(np.max(fmax) - np.min(fmin))
    ax2.set_ylim(float(np.min(fmin)) - 0.04 * span, float(np.max(fmax)) + 0.04 * span)
    ax2.set_ylabel("rotor thrust $f_i$ [N]")
    _time_axis(ax2, result)
    up = takeoff_times(result)
    if up is not None and np.any(np.isfinite(up)):
        _takeoff_inset(ax, result, rotors.sum(axis=-1), weight, up)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    fig.legend(h1 + h2, l1 + l2, loc="outside right center", handlelength=1.8)
    return fig


def _takeoff_inset(ax, result, thrust, weight, up):
    """The collective thrusts [N] over the take-off (to 1.5 times the last robot's take-off time),
    each robot's take-off marked: on the ground a robot's thrust below its weight is carried by the
    ground, and it lifts off once its thrust exceeds its weight."""
    t = result.t
    end = 1.5 * float(np.nanmax(up)) + 2.0 * float(t[1] - t[0])
    if end >= 0.5 * float(t[-1]):
        return                                  # the take-off fills the run: the main axes show it
    k = t <= end
    inset = ax.inset_axes([0.45, 0.5, 0.53, 0.36])
    for i in range(thrust.shape[1]):
        inset.plot(t[k], thrust[k, i], color=agent_color(i), lw=1.0)
        if np.isfinite(up[i]):
            inset.axvline(up[i], color=agent_color(i), lw=0.8, ls=":")
    inset.axhline(float(np.mean(weight)), color="k", lw=0.9, ls=":")
    inset.set_xlim(0.0, end)
    inset.set_ylim(ax.get_ylim())
    inset.text(0.98, 0.95, "take-off (dotted: leaves the ground)", transform=inset.transAxes, ha="right", va="top",
               fontsize=6.5)
    inset.set_xlabel("$t$ [s]", fontsize=7, labelpad=1)
    inset.tick_params(labelsize=6)


@_styled
def plot_attitude_error(result, *, log: bool = True) -> Figure:
    """Quadrotors: the angle [deg] of ``R_d^T R`` per robot, from the attitude the geometric loop
    asks for (the commanded force's direction, the desired yaw) to the robot's attitude."""
    _quadrotor_run(result, "attitude error")
    fig, ax = _figure()
    err = np.degrees(result.attitude_error)
    for i, name in enumerate(result.agent_names):
        ax.plot(result.t, err[:, i], color=agent_color(i), label=f"agent {name}")
    if log:
        _log_floor(ax, err, decades=8.0)
    _time_axis(ax, result)
    ax.set_ylabel(r"attitude error $\angle(R_d^T R)$ [deg]")
    ax.set_title(_title(result, "attitude error of the inner loop"))
    _legend(fig, ax)
    return fig


# ---------------------------------------------------------------------- the plane
class _Plane:
    """The artists of one plane view; :meth:`update` moves them to sample ``k`` (reused by
    the animation: set_data / set_offsets / set_segments, nothing recreated)."""

    def __init__(self, ax, result, *, body_radius: float | None = None, limits=None):
        self.ax, self.result = ax, result
        if body_radius is not None:
            self.R = float(body_radius)
        elif "angles" in result.dataset:
            self.R = _body_radius(result)
        else:  # point masses: a marker scaled to the formation, at most the omni base's size
            zs = result.z_star
            self.R = float(min(BODY_RADIUS, 0.12 * zs.min())) if zs.size and zs.min() > 0 else BODY_RADIUS
        self.r = result.positions
        self.n = self.r.shape[1]
        self.names = result.agent_names
        self.edges = result.edges
        self.phi = result.angles if "angles" in result.dataset else None
        ds = result.dataset
        # differential drives: the formation acts on the hand points (edges, targets), the wheels sit
        # on the axle at +-b/2
        self.hand = ds["hand_positions"].values if "hand_positions" in ds else None
        if self.hand is not None:
            self.track = ds["track_width"].values
            self.wheel_r = ds["wheel_radius"].values
        kind = result.controller
        self.targets = result.dataset["target_positions"].values if kind == "position" else None
        self.leader_target = leader_target(result)[:, :2] if kind == "leader" else None
        self.formation = leader_formation_target(result) if kind == "leader" else None
        path = _reference_path(result)
        colors = [agent_color(i) for i in range(self.n)]
        handles = []

        # limits fixed over the run (snapshots comparable, no rescaling in the animation)
        if limits is None:
            limits = _plane_limits(self.r, self.hand, self.targets, self.leader_target, self.formation, path)
        (x0, x1), (y0, y1) = limits
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("$x$ [m]")
        ax.set_ylabel("$y$ [m]")

        if path is not None and _moves(path):  # a constant reference has no path to draw (its rings show it)
            ax.plot(path[:, 0], path[:, 1], ls=":", color="k", lw=1.0, alpha=0.8, zorder=1)
            handles.append((Line2D([], [], ls=":", color="k", lw=1.0), "reference path $p(t)$"))
        # paths travelled: thin lines in the agents' colours; ECB edges: solid dark grey, thicker
        self.trails = [ax.plot([], [], color=colors[i], lw=1.0, alpha=0.55, zorder=1)[0] for i in range(self.n)]
        handles.append((tuple(Line2D([], [], color=colors[i], lw=1.0, alpha=0.8) for i in range(min(self.n, 3))),
                        "paths travelled"))
        self.edge_lines = LineCollection([], colors="0.3", linewidths=1.3, zorder=2)
        ax.add_collection(self.edge_lines)
        handles.append((Line2D([], [], color="0.3", lw=1.3), "ECB edges" + (" (hand points)" if self.hand is not None else "")))
        # hollow rings (data units, a little wider than a body: on target they circle it):
        # the VRS points of position control, or leader control's desired formation
        self.ring_pos = self.targets if self.targets is not None else self.formation
        self.rings = []
        if self.ring_pos is not None:
            for i in range(self.n):
                c = Circle(tuple(self.ring_pos[0, i]), 1.45 * self.R, facecolor="none", edgecolor=colors[i], lw=1.2,
                           zorder=3)
                ax.add_patch(c)
                self.rings.append(c)
            what = r"VRS points $r^*(t)$" if self.targets is not None else "desired formation (from $a^*$)"
            handles.append((Line2D([], [], ls="", marker="o", mfc="none", mec="0.3", ms=9), what))
        self.leader_art = None
        if self.leader_target is not None:
            self.leader_art = ax.plot([], [], ls="", marker="X", color="k", ms=7, mew=0.5, zorder=6)[0]
            handles.append((Line2D([], [], ls="", marker="X", color="k", ms=7), r"leader target $a^*(t)$"))
        self.bodies = []
        for i in range(self.n):
            c = Circle(tuple(self.r[0, i]), self.R, facecolor=(*colors[i], 0.35), edgecolor=colors[i], lw=1.2, zorder=4)
            ax.add_patch(c)
            self.bodies.append(c)
        self.headings = LineCollection([], colors="k", linewidths=1.1, zorder=5)
        self.wheels = LineCollection([], colors="k", linewidths=2.2, zorder=5, capstyle="butt")
        if self.phi is not None:
            ax.add_collection(self.headings)
            ax.add_collection(self.wheels)
        self.hand_art = None
        if self.hand is not None:
            self.hand_art = ax.plot([], [], ls="", marker="o", ms=3.5, color="k", zorder=6)[0]
            handles.append((Line2D([], [], ls="", marker="o", ms=3.5, color="k"), "hand points $p$ (controlled)"))
            handles.append((Line2D([], [], color="k", lw=2.2), "wheels (differential drive)"))
        stroke = [patheffects.withStroke(linewidth=2.5, foreground="white")]
        self.labels = [ax.annotate(self.names[i], tuple(self.r[0, i]), xytext=(6, 6), textcoords="offset points",
                                   color=colors[i], fontsize=9, fontweight="bold", zorder=7, path_effects=stroke,
                                   annotation_clip=False)
                       for i in range(self.n)]
        if self.n <= 10:
            agents = [(Line2D([], [], ls="", marker="o", ms=7, mfc=(*colors[i], 0.35), mec=colors[i]),
                       f"agent {self.names[i]}") for i in range(self.n)]
        else:  # a long list says nothing: the robots carry their numbers
            agents = [(Line2D([], [], ls="", marker="o", ms=7, mfc=(*colors[0], 0.35), mec=colors[0]),
                       f"agents ({self.n}, numbered)")]
        self.handles = agents + handles

    def moving_artists(self) -> list:
        """The artists that :meth:`update` changes (drawn per frame in the animation)."""
        arts = [*self.trails, self.edge_lines, *self.bodies, *self.labels]
        arts += self.rings
        if self.leader_art is not None:
            arts.append(self.leader_art)
        if self.phi is not None:
            arts += [self.headings, self.wheels]
        if self.hand_art is not None:
            arts.append(self.hand_art)
        return arts

    def update(self, k: int) -> None:
        r = self.r[k]
        for i in range(self.n):
            self.trails[i].set_data(self.r[: k + 1, i, 0], self.r[: k + 1, i, 1])
            self.bodies[i].center = (r[i, 0], r[i, 1])
            self.labels[i].xy = (r[i, 0], r[i, 1])
        ends = r if self.hand is None else self.hand[k]
        self.edge_lines.set_segments(np.stack([ends[self.edges[:, 0]], ends[self.edges[:, 1]]], axis=1))
        for i, ring in enumerate(self.rings):
            ring.center = (self.ring_pos[k, i, 0], self.ring_pos[k, i, 1])
        if self.leader_art is not None:
            self.leader_art.set_data([self.leader_target[k, 0]], [self.leader_target[k, 1]])
        if self.hand is not None:
            self._diffdrive(k, r)
        elif self.phi is not None:
            phi = self.phi[k]
            R = self.R
            head = np.stack([r, r + 1.35 * R * np.column_stack([np.cos(phi), np.sin(phi)])], axis=1)
            self.headings.set_segments(head)
            # wheel w pushes along phi + (pi/3, pi, -pi/3) (the columns of G(q)); it sits at the
            # arm's end a quarter turn behind its drive direction (positive moment L).
            drive = phi[:, None] + np.array([np.pi / 3, np.pi, -np.pi / 3])[None, :]
            pos = r[:, None, :] + R * np.stack([np.cos(drive - np.pi / 2), np.sin(drive - np.pi / 2)], axis=-1)
            half = 0.28 * R * np.stack([np.cos(drive), np.sin(drive)], axis=-1)
            self.wheels.set_segments(np.stack([pos - half, pos + half], axis=2).reshape(-1, 2, 2))

    def _diffdrive(self, k, r):
        """A differential drive: the heading from the axle centre to beyond the hand point, the hand
        point, two wheels of diameter 2 R along the heading at +-b/2 on the axle."""
        phi, hand = self.phi[k], self.hand[k]
        e = np.column_stack([np.cos(phi), np.sin(phi)])
        ep = np.column_stack([-e[:, 1], e[:, 0]])
        reach = np.maximum(np.linalg.norm(hand - r, axis=1), 1.35 * self.R)[:, None]
        self.headings.set_segments(np.stack([r, r + reach * e], axis=1))
        self.hand_art.set_data(hand[:, 0], hand[:, 1])
        half = (self.wheel_r[:, None] * e)[:, None, :]
        pos = r[:, None, :] + np.stack([0.5 * self.track[:, None] * ep, -0.5 * self.track[:, None] * ep], axis=1)
        self.wheels.set_segments(np.stack([pos - half, pos + half], axis=2).reshape(-1, 2, 2))


def _moves(path, tol: float = 1e-9) -> bool:
    """Whether a sampled path (k, 2) [m] leaves its start by more than ``tol`` [m]."""
    p = np.asarray(path, dtype=float)
    p = p[np.all(np.isfinite(p), axis=1)]
    return bool(p.size) and float(np.max(np.abs(p - p[0]))) > tol


def _plane_limits(*series, pad: float = 0.8):
    """``((x0, x1), (y0, y1))`` [m]: the box of every finite point of ``series`` plus ``pad``."""
    pts = [np.asarray(v, dtype=float).reshape(-1, 2) for v in series if v is not None]
    allp = np.concatenate(pts) if pts else np.zeros((0, 2))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if not allp.size:
        return (-1.0, 1.0), (-1.0, 1.0)
    lo, hi = allp.min(axis=0) - pad, allp.max(axis=0) + pad
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


# plane figure geometry [in]: margins around the axes, and the legend column at the right
_PLANE_LEFT, _PLANE_BOTTOM, _PLANE_TOP, _PLANE_LEGEND = 0.75, 0.55, 0.42, 2.25
_PLANE_AXES_W, _PLANE_AXES_H = (3.2, 5.5), (2.4, 5.6)  # (min, max) of the axes box


def _plane_geometry(result, limits):
    """Figure size and axes rectangle (fractions) whose box has the aspect of ``limits``;
    when the box hits its size bounds the limits widen (centred) to keep equal scales."""
    (x0, x1), (y0, y1) = limits
    dx, dy = x1 - x0, y1 - y0
    w = _PLANE_AXES_W[1]
    h = w * dy / dx
    if h > _PLANE_AXES_H[1]:  # tall: shorten, then narrow
        h = _PLANE_AXES_H[1]
        w = max(_PLANE_AXES_W[0], h * dx / dy)
    elif h < _PLANE_AXES_H[0]:
        h = _PLANE_AXES_H[0]
    # widen whichever range is short of the box's aspect
    if dx / dy < w / h:
        extra = (w / h * dy - dx) / 2
        x0, x1 = x0 - extra, x1 + extra
    else:
        extra = (h / w * dx - dy) / 2
        y0, y1 = y0 - extra, y1 + extra
    top = _PLANE_TOP + (0.2 if result.status != "success" else 0.0)
    W = _PLANE_LEFT + w + _PLANE_LEGEND
    H = _PLANE_BOTTOM + h + top
    rect = (_PLANE_LEFT / W, _PLANE_BOTTOM / H, w / W, h / H)
    return (W, H), rect, ((x0, x1), (y0, y1))


def _plane_title(result, t, fmt=None):
    text = _fmt_time(round(float(t), 6)) if fmt is None else format(float(t), fmt)
    return _title(result, f"the plane at $t$ = {text} s")


def _plane_figure(result, *, body_radius=None):
    """Figure, axes and :class:`_Plane` with a fixed layout (no layout engine: the axes box
    has the data's aspect, so the plane fills it; the same geometry for every frame)."""
    kind = result.controller
    ds = result.dataset
    limits = _plane_limits(result.positions, ds["hand_positions"].values if "hand_positions" in ds else None,
                           result.dataset["target_positions"].values if kind == "position" else None,
                           leader_target(result)[:, :2] if kind == "leader" else None,
                           leader_formation_target(result) if kind == "leader" else None,
                           _reference_path(result))
    size, rect, limits = _plane_geometry(result, limits)
    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    ax = fig.add_axes(rect)
    plane = _Plane(ax, result, body_radius=body_radius, limits=limits)
    h, l = zip(*plane.handles)
    fig.legend(list(h), list(l), loc="center left", bbox_to_anchor=(rect[0] + rect[2] + 0.12 / size[0], 0.5),
               handler_map={tuple: HandlerTuple(ndivide=None, pad=0.0)})
    return fig, ax, plane


@_styled
def plot_plane(result, time: float, *, body_radius: float | None = None) -> Figure:
    """The plane at ``time`` [s]: each robot as an oriented omni base with its number, the
    ECB edges (solid dark grey; the paths travelled in the agents' colours), the reference (the leader's target a*(t), or each agent's VRS
    point r*(t) as a hollow marker of its colour), the path travelled so far, and the
    reference path p(t) over [0, t_end] dotted. Equal aspect, axes in m.

    For leader control with the shape and leader edge in the run's configuration, the
    desired formation placed at a*(t) is drawn too (hollow markers). ``body_radius`` [m]:
    the drawn base (default: the configuration's arm L, else 0.2 m).
    """
    t = result.t
    time = float(time)
    if not (t[0] - 1e-9 <= time <= t[-1] + 1e-9):
        raise FormatrixValueError(f"`time` must lie in the run, [{t[0]:g}, {t[-1]:g}] s, got {time:g} s")
    fig, ax, plane = _plane_figure(result, body_radius=body_radius)
    k = result.at(time)
    plane.update(k)
    ax.set_title(_plane_title(result, t[k]))
    return fig


@_styled
def plot_slowest_mode(prediction, *, name: str = "") -> Figure:
    """The slowest mode of the linearised closed loop as arrows on the formation.

    ``prediction`` is a :class:`~formatrix.ConvergencePrediction`; the formation is drawn at
    its operating point (agents numbered, ECB edges grey) and each agent's share of the mode
    as an arrow (the largest a fifth of the formation's size; a mode is defined up to sign and
    scale). The title gives the eigenvalue [1/s], the decay rate and the predicted settling
    time; planar teams only (axes in m).
    """
    lin = prediction.linearization
    cl = lin.closed_loop
    r = np.asarray(cl.layout.unpack(lin.state)[0])
    if r.shape[1] != 2:
        raise FormatrixValueError(f"the slowest mode is drawn in the plane; the team moves in d = {r.shape[1]}")
    g = cl.graph
    mode = np.asarray(prediction.mode)
    size = float(np.max(np.ptp(r, axis=0))) or 1.0
    arrows = mode * (0.2 * size)
    fig, ax = _figure((6.4, 5.2))
    segs = np.stack([r[g.edges[:, 0]], r[g.edges[:, 1]]], axis=1)
    ax.add_collection(LineCollection(segs, colors="0.6", linewidths=1.0, zorder=1, label="ECB edges"))
    from .simulation.events import agent_labels

    for i, label in enumerate(agent_labels(g)):
        ax.plot(*r[i], "o", color=agent_color(i), ms=9, zorder=3)
        ax.annotate(label, r[i], xytext=(-10, 6), textcoords="offset points", fontsize=9)
    ax.quiver(r[:, 0], r[:, 1], arrows[:, 0], arrows[:, 1], angles="xy", scale_units="xy", scale=1.0,
              color="tab:red", width=0.006, zorder=4, label="slowest mode (positions)")
    lo = np.minimum(r, r + arrows).min(axis=0) - 0.15 * size
    hi = np.maximum(r, r + arrows).max(axis=0) + 0.15 * size
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("$x$ [m]")
    ax.set_ylabel("$y$ [m]")
    lam = prediction.slowest_eigenvalue
    eig = f"$\\lambda$ = {lam.real:.3g} {'+' if lam.imag >= 0 else '-'} {abs(lam.imag):.3g}j 1/s"
    if prediction.decay_rate > 0:
        tail = f"decay {prediction.decay_rate:.3g} 1/s, settles (2 %) in {prediction.settling_time:.3g} s"
    else:
        tail = "not asymptotically stable"
    head = f"{name}: " if name else ""
    ax.set_title(f"{head}slowest mode at the target (t = {lin.t:g} s)\n{eig}; {tail}")
    ax.legend(loc="best")
    return fig


# ---------------------------------------------------------------------- writing
def _snapshot_times(result, kind):
    raw = result.dataset.attrs.get("snapshot_times", "[]")
    times = json.loads(raw) if isinstance(raw, str) else list(np.atleast_1d(raw))
    if not times:
        times = DEFAULT_SNAPSHOTS.get(kind)
    if not times:
        t_end = float(result.dataset.attrs.get("t_end_requested", result.t[-1]))
        times = [t_end * f for f in (0.05, 0.25, 0.5, 1.0)]
    return [float(s) for s in times]


#: One mathtext parser for every figure of the process. matplotlib gives each renderer a parser of
#: its own, and the parse cache is keyed by the parser, so the same ``$10^{-3}$`` tick label or
#: ``time $t$ [s]`` was parsed again in every figure: 134 parses for the 20 figures of a paper-leader
#: and a paper-position run, 65 with the shared parser (the parse is a function of the text, the
#: font, the dpi and the hinting, all in the cache's key: the same pixels).
_MATHTEXT = MathTextParser("path")


def _save(fig, path, dpi):
    """Write ``fig`` as a PNG at ``dpi``, atomically.

    A figure with a layout engine (the time plots: constrained layout) is laid out once, here, at
    the output dpi, and then drawn: ``savefig`` itself would lay it out inside a full draw with
    the drawing switched off and then draw it again (the layout engine is set back afterwards). The
    same pixels as ``fig.savefig(path, dpi=dpi)`` (every figure kind compared pixel by pixel),
    10-15 % less CPU per time plot.
    """
    if not hasattr(fig.canvas, "get_renderer"):
        FigureCanvasAgg(fig)
    dpi0, engine = fig.dpi, fig.get_layout_engine()
    try:
        fig.set_dpi(dpi)
        fig.canvas.get_renderer().mathtext_parser = _MATHTEXT    # the renderer savefig draws with
        if engine is not None:
            engine.execute(fig)
            fig.set_layout_engine(None)
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        if engine is not None:
            fig.set_layout_engine(engine)
        fig.set_dpi(dpi0)
    return os.fspath(path)


_KINDS = ("leader", "position", "formation")


def write_figures(result, folder, *, kind: str | None = None, dpi: int = 150) -> list[str]:
    """Write the paper's figures for the controller ``kind`` (default: the run's) as PNGs
    in ``folder``; returns their paths in a stable order.

    Names: ``x.png``, ``y.png``, ``distance_errors.png``, ``leader_error.png`` (leader);
    ``position_error_norm.png``, ``distance_errors.png``, ``distances.png``,
    ``omega_norm.png`` (position); ``distance_errors.png``, ``distances.png`` (formation);
    then ``plane_t=<t>s.png`` per snapshot time inside the run (planar teams; a team in space gets
    ``altitude.png`` and ``space_t=<t>s.png``, :mod:`formatrix.plots3d`), ``thrust.png`` and
    ``attitude_error.png`` (quadrotors), ``energies.png`` and ``lyapunov.png`` for every run. A
    stopped run gets the same set (status in the titles).
    """
    kind = result.controller if kind is None else kind
    if kind not in _KINDS:
        raise FormatrixValueError(f"`kind` must be one of {_KINDS}, got {kind!r}{suggest(str(kind), _KINDS)}")
    if kind != result.controller and kind != "formation":
        raise FormatrixValueError(f"`kind` {kind!r} needs a {kind}-control run; this run is {result.controller!r}")
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    jobs = []
    if kind == "leader":
        jobs += [("x", lambda: plot_coordinate(result, "x")), ("y", lambda: plot_coordinate(result, "y")),
                 ("distance_errors", lambda: plot_distance_errors(result)),
                 ("leader_error", lambda: plot_leader_error(result))]
    elif kind == "position":
        jobs += [("position_error_norm", lambda: plot_position_error_norm(result)),
                 ("distance_errors", lambda: plot_distance_errors(result)),
                 ("distances", lambda: plot_distances(result)),
                 ("omega_norm", lambda: plot_omega_norm(result))]
    else:
        jobs += [("distance_errors", lambda: plot_distance_errors(result)),
                 ("distances", lambda: plot_distances(result))]
    t_last = float(result.t[-1])
    planar = result.positions.shape[2] == 2  # plane snapshots draw the x-y plane of a planar team
    if result.positions.shape[2] == 3:
        from .plots3d import plot_altitude, plot_space

        jobs.insert(2 if kind == "leader" else 1, ("altitude", lambda: plot_altitude(result)))
        for s in _snapshot_times(result, kind):
            if s <= t_last + 1e-9 and s >= result.t[0] - 1e-9:
                jobs.append((f"space_t={_fmt_time(s)}s", lambda s=s: plot_space(result, s)))
    for s in (_snapshot_times(result, kind) if planar else ()):
        if s <= t_last + 1e-9 and s >= result.t[0] - 1e-9:
            jobs.append((f"plane_t={_fmt_time(s)}s", lambda s=s: plot_plane(result, s)))
    if "rotor_thrusts" in result.dataset:        # quadrotors (their altitude: plots3d.plot_altitude)
        jobs += [("thrust", lambda: plot_thrust(result)), ("attitude_error", lambda: plot_attitude_error(result))]
    jobs += [("energies", lambda: plot_energies(result)), ("lyapunov", lambda: plot_lyapunov(result))]
    if "sampled_commands" in result.dataset:
        jobs.append(("sampled_commands", lambda: plot_sampled_commands(result)))
    if "wheel_speeds" in result.dataset:
        jobs.append(("wheel_speeds", lambda: plot_wheel_speeds(result)))
    paths = []
    for name, make in jobs:
        fig = make()
        paths.append(_save(fig, os.path.join(folder, f"{name}.png"), dpi))
    return paths

