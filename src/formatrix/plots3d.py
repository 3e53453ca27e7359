"""Figures of a run in space (d = 3): a 3D view (matplotlib ``mplot3d``) with its top and side
projections, and the altitude of every agent.

:func:`plot_space` draws the team at one time: the agents (coloured as in every figure), the ECB
edges, the path travelled, the reference path (the leader's a*(t) or the VRS origin r_S(t))
dotted, and the desired shape (the VRS points r*(t), or leader control's formation placed at
a*(t)) as hollow markers; on the right the top view (x-y) and the side view (x-z) of the same
scene. :class:`_Space` holds the artists and moves them to any sample (the animation reuses
it). :func:`plot_altitude` draws z(t) [m].
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .analysis import leader_formation_target, leader_index, leader_target, takeoff_times
from .exceptions import FormatrixValueError
from .plots import _figure, _legend, _reference_path, _styled, _time_axis, _title, agent_color

__all__ = ["plot_space", "plot_altitude"]

#: The two projections drawn beside the 3D view: (axes indices, labels).
_PROJECTIONS = (((0, 1), "top view"), ((0, 2), "side view"))
_AXIS = ("$x$ [m]", "$y$ [m]", "$z$ [m]")


def _require_space(result):
    d = result.positions.shape[2]
    if d != 3:
        raise FormatrixValueError(f"the space figures draw a team in d = 3; this run has d = {d} (use plot_plane)")


def _desired(result):
    """The desired positions (n_t, n, 3) [m] and their legend label, or (None, None)."""
    if result.controller == "position":
        return result.dataset["target_positions"].values, r"VRS points $r^*(t)$"
    if result.controller == "leader":
        form = leader_formation_target(result)
        if form is not None:
            return form, "desired formation (from $a^*$)"
    return None, None


def _limits(*series, pad: float = 0.6):
    """Limits (3, 2) [m] of every finite point of ``series`` plus ``pad`` (each axis its own range;
    the views keep equal scales through their box aspect)."""
    pts = np.concatenate([np.asarray(v, dtype=float).reshape(-1, 3) for v in series if v is not None])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    return np.stack([lo, hi], axis=1)


class _Space:
    """The artists of the 3D view and its projections; :meth:`update` moves them to sample k."""

    def __init__(self, ax3, projections, result):
        self.result = result
        self.r = result.positions
        self.n = self.r.shape[1]
        self.edges = result.edges
        self.names = result.agent_names
        self.desired, desired_label = _desired(result)
        self.leader = leader_index(result) if result.controller == "leader" else None
        self.leader_ref = leader_target(result)[:, :3] if self.leader is not None else None
        path = _reference_path(result)
        lim = _limits(self.r, self.desired, path)
        colors = [agent_color(i) for i in range(self.n)]
        views = [(ax3, (0, 1, 2))] + [(ax, axes) for ax, (axes, _) in zip(projections, _PROJECTIONS)]
        self.views = views
        self.trails, self.edge_lines, self.bodies, self.rings, self.labels, self.leader_marks = [], [], [], [], [], []
        for ax, axes in views:
            three = len(axes) == 3
            for q, a in enumerate(axes):
                getattr(ax, "set_" + "xyz"[q] + "lim")(*lim[a])
                getattr(ax, "set_" + "xyz"[q] + "label")(_AXIS[a])
            if three:
                ax.set_box_aspect(tuple(lim[:, 1] - lim[:, 0]))   # equal scales on x, y and z
            else:
                ax.set_aspect("equal", adjustable="box")
            if path is not None:
                ax.plot(*(path[:, a] for a in axes), ls=":", color="k", lw=1.0, alpha=0.8)
            self.trails.append([ax.plot(*([[]] * len(axes)), color=colors[i], lw=0.9, alpha=0.45)[0]
                                for i in range(self.n)])
            self.edge_lines.append([ax.plot(*([[]] * len(axes)), color="0.5", lw=0.8)[0] for _ in range(len(self.edges))])
            self.rings.append([ax.plot(*([[]] * len(axes)), ls="", marker="o", ms=9, mfc="none", mec=colors[i], mew=1.1)[0]
                               for i in range(self.n)] if self.desired is not None else [])
            self.bodies.append([ax.plot(*([[]] * len(axes)), ls="", marker="o", ms=6, mfc=(*colors[i], 0.6),
                                        mec=colors[i])[0] for i in range(self.n)])
            self.leader_marks.append(ax.plot(*([[]] * len(axes)), ls="", marker="X", color="k", ms=7)[0]
                                     if self.leader_ref is not None else None)
            if three:
                self.labels = [ax.text(*self.r[0, i], f" {self.names[i]}", color=colors[i], fontsize=8, fontweight="bold")
                               for i in range(self.n)]
        handles = [(Line2D([], [], ls="", marker="o", ms=6, mfc=(*colors[i], 0.6), mec=colors[i]), f"agent {self.names[i]}")
                   for i in range(min(self.n, 10))]
        handles.append((Line2D([], [], color="0.5", lw=0.8), "ECB edges"))
        handles.append((Line2D([], [], color=colors[0], lw=0.9, alpha=0.45), "path travelled"))
        if path is not None:
            handles.append((Line2D([], [], ls=":", color="k"), "reference path"))
        if self.desired is not None:
            handles.append((Line2D([], [], ls="", marker="o", ms=9, mfc="none", mec="0.3"), desired_label))
        if self.leader_ref is not None:
            handles.append((Line2D([], [], ls="", marker="X", color="k", ms=7), r"leader target $a^*(t)$"))
        self.handles = handles

    def moving_artists(self) -> list:
        """Every artist :meth:`update` changes (drawn per frame in the animation)."""
        arts = list(self.labels)
        for q in range(len(self.views)):
            arts += self.trails[q] + self.edge_lines[q] + self.rings[q] + self.bodies[q]
            if self.leader_marks[q] is not None:
                arts.append(self.leader_marks[q])
        return arts

    def update(self, k: int) -> None:
        r = self.r[k]
        for q, (_, axes) in enumerate(self.views):
            three = len(axes) == 3

            def put(line, pts):
                cols = [pts[..., a] for a in axes]
                if three:
                    line.set_data_3d(*cols)
                else:
                    line.set_data(*cols)

            for i in range(self.n):
                put(self.trails[q][i], self.r[: k + 1, i])
                put(self.bodies[q][i], r[i:i + 1])
                if self.rings[q]:
                    put(self.rings[q][i], self.desired[k, i:i + 1])
            for e, (i, j) in enumerate(self.edges.tolist()):
                put(self.edge_lines[q][e], r[[i, j]])
            if self.leader_marks[q] is not None:
                put(self.leader_marks[q], self.leader_ref[k:k + 1])
        for i, label in enumerate(self.labels):
            label.set_position((r[i, 0], r[i, 1]))
            label.set_3d_properties(r[i, 2], None)


def space_title(result, t, fmt=None) -> str:
    """The title of the space view at time t [s]."""
    text = f"{round(float(t), 6):g}" if fmt is None else format(float(t), fmt)
    return _title(result, f"the team in space at $t$ = {text} s")


def _space_figure(result):
    """Figure, 3D axes, title artist and :class:`_Space`, with a fixed layout (the same for every frame)."""
    _require_space(result)
    fig = Figure(figsize=(11.0, 6.2))
    FigureCanvasAgg(fig)
    ax3 = fig.add_axes((0.0, 0.04, 0.54, 0.86), projection="3d", proj_type="ortho")
    ax3.view_init(elev=24, azim=-58)
    proj = [fig.add_axes((0.58, 0.55, 0.2, 0.36)), fig.add_axes((0.58, 0.08, 0.2, 0.36))]
    for ax, (_, name) in zip(proj, _PROJECTIONS):
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=8)
    space = _Space(ax3, proj, result)
    h, l = zip(*space.handles)
    fig.legend(list(h), list(l), loc="center left", bbox_to_anchor=(0.795, 0.5), fontsize=8)
    title = fig.suptitle(space_title(result, result.t[0]), x=0.42, y=0.975)
    return fig, ax3, title, space


@_styled
def plot_space(result, time: float) -> Figure:
    """The team in space at ``time`` [s]: a 3D view with the ECB edges, the path travelled, the
    reference path (dotted) and the desired shape (hollow markers), and its top (x-y) and side
    (x-z) projections. Equal scales on every axis, in m.

    Parameters
    ----------
    result : Result
        A run in d = 3.
    time : float [s]
        The time drawn (the nearest sample).
    """
    _require_space(result)
    t = result.t
    time = float(time)
    if not (t[0] - 1e-9 <= time <= t[-1] + 1e-9):
        raise FormatrixValueError(f"`time` must lie in the run, [{t[0]:g}, {t[-1]:g}] s, got {time:g} s")
    fig, _, title, space = _space_figure(result)
    k = result.at(time)
    space.update(k)
    title.set_text(space_title(result, t[k]))
    return fig


@_styled
def plot_altitude(result) -> Figure:
    """Altitude ``z(t)`` [m] of every agent; the leader's reference z* dashed (leader control), the
    VRS points' heights dotted (position control); on a ground, the ground and each robot's take-off.

    Parameters
    ----------
    result : Result
        A run in d = 3.
    """
    _require_space(result)
    fig, ax = _figure()
    t, r = result.t, result.positions
    desired, _ = _desired(result)
    for i, name in enumerate(result.agent_names):
        ax.plot(t, r[:, i, 2], color=agent_color(i), label=f"agent {name}")
        if result.controller == "position":
            ax.plot(t, desired[:, i, 2], color=agent_color(i), ls=":", lw=1.0)
    if result.controller == "leader":
        L = leader_index(result)
        ax.plot(t, leader_target(result)[:, 2], "k--", lw=1.1, label=f"leader reference $z_{{{result.agent_names[L]}}}^*$")
    elif result.controller == "position":
        ax.plot([], [], color="0.3", ls=":", lw=1.0, label="VRS point heights")
    up = takeoff_times(result)
    if up is not None:
        # the ground (robots standing at its height) and where each robot rose above its clearance
        h = float(result.dataset.attrs["ground_height"])
        top = max(float(np.max(r[..., 2])), h + 1.0)
        ax.axhspan(h - 0.04 * (top - h), h, color="tab:brown", alpha=0.35, lw=0, label="ground (standing height)")
        for i in np.flatnonzero(np.isfinite(up)):
            k = int(np.argmax(t >= up[i]))
            ax.plot(up[i], r[k, i, 2], "^", color=agent_color(i), ms=6, mec="k", mew=0.6)
        ax.plot([], [], "^", color="0.6", mec="k", mew=0.6, label=f"take-off (above {float(result.dataset.attrs['ground_clearance']) * 100:g} cm)")
    _time_axis(ax, result)
    ax.set_ylabel("altitude $z$ [m]")
    ax.set_title(_title(result, "altitude of the agents"))
    _legend(fig, ax)
    return fig
