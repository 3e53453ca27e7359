"""Figures: every plotting function on real (short) runs of the three paper scenarios."""

from __future__ import annotations

import os

import matplotlib.colors as mcolors
import numpy as np
import pytest
from matplotlib.figure import Figure

from formatrix import analysis, plots
from formatrix.exceptions import FormatrixValueError
from formatrix.references import PaperPath
from formatrix.simulation import Result

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
COMMON = ["coordinate_x", "coordinate_y", "distance_errors", "distances", "energies", "lyapunov", "plane"]
ONLY = {"paper-leader": ["leader_error"], "paper-position": ["position_error_norm", "omega_norm"],
        "paper-position-no-omega": ["position_error_norm", "omega_norm"]}


def _make(kind, result):
    t_mid = float(result.t[len(result.t) // 2])
    return {
        "coordinate_x": lambda: plots.plot_coordinate(result, "x"),
        "coordinate_y": lambda: plots.plot_coordinate(result, axis="y"),
        "distance_errors": lambda: plots.plot_distance_errors(result),
        "distances": lambda: plots.plot_distances(result),
        "energies": lambda: plots.plot_energies(result),
        "lyapunov": lambda: plots.plot_lyapunov(result),
        "plane": lambda: plots.plot_plane(result, t_mid),
        "leader_error": lambda: plots.plot_leader_error(result),
        "position_error_norm": lambda: plots.plot_position_error_norm(result),
        "omega_norm": lambda: plots.plot_omega_norm(result),
    }[kind]()


CASES = [(name, kind) for name in ONLY for kind in COMMON + ONLY[name]]


@pytest.mark.parametrize("name,kind", CASES, ids=[f"{n}-{k}" for n, k in CASES])
def test_every_figure_has_units_legend_and_title(short_paper_results, name, kind):
    result = short_paper_results[name]
    fig = _make(kind, result)
    assert isinstance(fig, Figure)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    labelled = [ax for ax in axes if ax.get_xlabel()]
    assert labelled, "no x-axis label"
    for ax in labelled:
        assert "[s]" in ax.get_xlabel() or "[m]" in ax.get_xlabel()
    for ax in axes:
        assert ax.get_ylabel() and "[" in ax.get_ylabel() and "]" in ax.get_ylabel()
    assert fig.legends or any(ax.get_legend() for ax in axes)
    assert any(name in ax.get_title() for ax in axes)


def test_agent_colours_are_the_same_everywhere(leader_result, position_result):
    """Agent i is drawn in agent_color(i) in the time plots and in the plane."""
    for result in (leader_result, position_result):
        lines = [ln for ln in plots.plot_coordinate(result, "x").axes[0].get_lines()
                 if ln.get_label().startswith("agent ")]
        for i in range(6):
            assert mcolors.same_color(lines[i].get_color(), plots.agent_color(i))
        fig = plots.plot_plane(result, 1.0)
        bodies = [p for p in fig.axes[0].patches if p.get_facecolor()[3] > 0]
        assert len(bodies) == 6
        for i, body in enumerate(bodies):
            assert np.allclose(body.get_edgecolor()[:3], plots.agent_color(i))


def test_edge_labels_use_the_paper_numbering(leader_result):
    assert plots.edge_label(leader_result, 0) == "(1,2)"
    labels = [line.get_label() for line in plots.plot_distance_errors(leader_result).axes[0].get_lines()]
    assert labels[:9] == ["(1,2)", "(1,3)", "(2,3)", "(2,4)", "(2,5)", "(3,5)", "(3,6)", "(4,5)", "(5,6)"]


def test_leader_target_in_the_plane_is_the_paper_path(leader_result):
    """The drawn a*(t) = r_leader + at is the reference p(t): the error is a* - a exactly."""
    t = 2.5
    fig = plots.plot_plane(leader_result, t)
    marker = [ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "X"][0]
    xy = np.array([marker.get_xdata()[0], marker.get_ydata()[0]])
    assert np.allclose(xy, PaperPath()(t)[0], atol=1e-9)


def test_leader_desired_formation_is_the_shape_at_a_star(leader_result):
    """Leader control's desired formation: rigid copy of the shape, leader at a*, edge (1,2) at alpha*."""
    form = analysis.leader_formation_target(leader_result)
    a = analysis.leader_target(leader_result)
    assert form.shape == (leader_result.t.size, 6, 2)
    assert np.allclose(form[:, 0], a[:, :2])
    d = form[:, 0] - form[:, 1]
    assert np.allclose(np.arctan2(d[:, 1], d[:, 0]), np.pi / 3)
    e = leader_result.edges
    z = np.linalg.norm(form[:, e[:, 1]] - form[:, e[:, 0]], axis=-1)
    assert np.allclose(z, leader_result.z_star)


def test_vrs_rings_sit_at_the_target_positions(position_result):
    k = position_result.at(2.0)
    fig = plots.plot_plane(position_result, 2.0)
    rings = [p for p in fig.axes[0].patches if p.get_facecolor()[3] == 0]
    centres = np.array([r.center for r in rings])
    assert np.allclose(centres, position_result.dataset["target_positions"].values[k])


def test_wheels_sit_on_the_arm_and_push_tangentially(leader_result):
    """Each wheel segment is centred at distance L from the body centre, perpendicular to the arm."""
    fig = plots.plot_plane(leader_result, 1.0)
    k = leader_result.at(1.0)
    wheels = [c for c in fig.axes[0].collections if np.allclose(c.get_linewidths(), 2.2)][0]
    segs = np.array(wheels.get_segments()).reshape(6, 3, 2, 2)
    centre = segs.mean(axis=2)
    arm = centre - leader_result.positions[k][:, None, :]
    assert np.allclose(np.linalg.norm(arm, axis=-1), 0.2)
    along = segs[:, :, 1] - segs[:, :, 0]
    assert np.allclose(np.sum(arm * along, axis=-1), 0.0, atol=1e-12)


def test_reference_path_from_the_model_covers_t_end(leader_result):
    path = plots._reference_path(leader_result)
    assert np.allclose(path[0], [-6, 5]) and np.allclose(path[-1], PaperPath()(3.0)[0])


def test_write_figures_leader_set(leader_result, tmp_path):
    paths = plots.write_figures(leader_result, tmp_path, dpi=30)
    names = [os.path.basename(p) for p in paths]
    # paper default snapshots 2.5, 10, 30, 60 s: only 2.5 s lies inside a 3 s run
    assert names == ["x.png", "y.png", "distance_errors.png", "leader_error.png", "plane_t=2.5s.png",
                     "energies.png", "lyapunov.png"]
    for p in paths:
        with open(p, "rb") as fh:
            assert fh.read(8) == PNG_MAGIC
    assert sorted(os.listdir(tmp_path)) == sorted(names)  # no temporary files left


def test_write_figures_position_set(position_result, tmp_path):
    names = [os.path.basename(p) for p in plots.write_figures(position_result, tmp_path / "figs", dpi=30)]
    assert names == ["position_error_norm.png", "distance_errors.png", "distances.png", "omega_norm.png",
                     "plane_t=1s.png", "plane_t=2.5s.png", "energies.png", "lyapunov.png"]


def test_a_stopped_run_gets_every_figure_with_its_status(position_result, tmp_path):
    ds = position_result.dataset.isel(time=slice(0, 31)).copy()
    ds.attrs["status"] = "collision"
    partial = Result(ds)
    paths = plots.write_figures(partial, tmp_path, dpi=30)
    names = [os.path.basename(p) for p in paths]
    assert "plane_t=1s.png" in names and "plane_t=2.5s.png" not in names  # 2.5 s is after the stop (1.5 s)
    assert len(names) == 7
    assert "collision" in plots.plot_distances(partial).axes[0].get_title()


def test_time_outside_the_run_is_an_error(leader_result):
    with pytest.raises(FormatrixValueError, match="must lie in the run"):
        plots.plot_plane(leader_result, 10.0)


def test_bad_options_are_errors(leader_result, tmp_path):
    with pytest.raises(FormatrixValueError, match="'x' or 'y'"):
        plots.plot_coordinate(leader_result, "z")
    with pytest.raises(FormatrixValueError, match="did you mean 'leader'"):
        plots.write_figures(leader_result, tmp_path, kind="leaderr")
    with pytest.raises(FormatrixValueError, match="needs a position-control run"):
        plots.write_figures(leader_result, tmp_path, kind="position")


@pytest.mark.parametrize("values,scale,bottom", [
    (np.array([1.0, 1e-3, 1e-9]), "log", 5e-10),              # nine decades: log, down to the smallest / 2
    (np.array([1.0, 1e-20]), "log", 0.5e-14),                  # the floor stops 14 decades below the peak
    (np.array([1.0, 0.5, 0.02]), "linear", 0.0),               # under two decades: linear, from 0
    (np.array([0.0, -1.0, np.nan]), "linear", None),           # nothing positive: left alone
])
def test_log_axis_rule(values, scale, bottom):
    """The rule for log error axes, on values whose answer is known."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    lim = ax.get_ylim()
    plots._log_floor(ax, values)
    assert ax.get_yscale() == scale
    if bottom is None:
        assert ax.get_ylim() == lim
    else:
        assert ax.get_ylim()[0] == pytest.approx(bottom)
    plt.close(fig)


def test_log_and_linear_options(position_result, no_omega_result):
    # the rule itself is test_log_axis_rule; here: log=False is always linear
    assert plots.plot_position_error_norm(position_result, log=False).axes[0].get_yscale() == "linear"
    # under two decades a log axis shows nothing: it stays linear, from 0
    ax = plots.plot_position_error_norm(no_omega_result, log=True).axes[0]
    assert ax.get_yscale() == "linear" and ax.get_ylim()[0] == 0.0
    assert plots.plot_energies(position_result, log=False).axes[0].get_yscale() == "linear"
    ax = plots.plot_omega_norm(position_result, t_max=2.0).axes[0]
    assert ax.get_xlim()[1] == pytest.approx(2.0)


def test_overlapping_agents_stay_visible(leader_result):
    """x(t): every agent its own dash pattern and marker (agents 1 and 5 share x = 6 m at the end),
    markers at staggered samples, the leader's reference under the agents."""
    ax = plots.plot_coordinate(leader_result, "x").axes[0]
    agents = [ln for ln in ax.get_lines() if ln.get_label().startswith("agent ")]
    ref = [ln for ln in ax.get_lines() if "reference" in ln.get_label()][0]
    assert len({ln.get_marker() for ln in agents}) == 6
    assert len({str(plots.agent_style(i)["ls"]) for i in range(10)}) == 10        # ten distinct dash patterns
    marks = [set(np.arange(leader_result.t.size)[ln.get_markevery()[0]::ln.get_markevery()[1]]) for ln in agents]
    assert all(not (a & b) for k, a in enumerate(marks) for b in marks[k + 1:])
    assert all(ref.get_zorder() < ln.get_zorder() for ln in agents)


def test_plane_legend_tells_paths_and_edges_apart(position_result):
    fig = plots.plot_plane(position_result, 1.0)
    legend = fig.legends[0]
    entries = dict(zip([t.get_text() for t in legend.get_texts()], legend.legend_handles))
    edges = entries["ECB edges"]
    assert "paths travelled" in entries and "reference path $p(t)$" in entries
    # the edges: one solid dark grey line; the paths: the agents' colours (not grey)
    path_colours = {mcolors.to_hex(ln.get_color()) for ln in fig.axes[0].get_lines()[1:7]}
    assert mcolors.to_hex(edges.get_color()) not in path_colours
    assert path_colours == {mcolors.to_hex(plots.agent_color(i)) for i in range(6)}


def test_a_constant_reference_has_no_reference_path(position_result):
    ds = position_result.dataset.copy(deep=True)
    ds["reference_path"].values[:] = ds["reference_path"].values[0]
    texts = [t.get_text() for t in plots.plot_plane(Result(ds), 1.0).legends[0].get_texts()]
    assert "reference path $p(t)$" not in texts and "paths travelled" in texts


def test_reference_stop_time_from_the_reference_data(leader_result):
    """a* stops moving where the path ends (PaperPath(duration=T)): read off the samples, not fixed."""
    assert plots.reference_stop_time(leader_result) is None   # still moving at 3 s
    ds = leader_result.dataset.copy(deep=True)
    a = ds["leader_reference"].values
    k = leader_result.at(1.2)
    a[k:] = a[k]                                            # a reference that stops at 1.2 s
    stopped = Result(ds)
    assert plots.reference_stop_time(stopped) == pytest.approx(leader_result.t[k])
    ax = plots.plot_lyapunov(stopped).axes[0]
    assert any("constant from $t$ = 1.2 s" in ln.get_label() for ln in ax.get_lines())


def test_noise_floor_is_shaded_and_clipped(position_result):
    """Below sqrt(n d) atol the position error is the solver's noise: a shaded band, the curve clipped
    at the floor, the axis a decade below it; V's floor is the largest V inside that noise."""
    ds = position_result.dataset.copy(deep=True)
    atol = position_result.solver_stats["atol"]
    floor = np.sqrt(12) * atol
    k = ds.sizes["time"] // 2
    noise = np.random.default_rng(0).uniform(1e-3, 1.0, ds.sizes["time"] - k) * floor
    ds["position_error"].values[k:] *= (noise / np.linalg.norm(ds["position_error"].values[k:], axis=(1, 2)))[:, None, None]
    run = Result(ds)
    assert plots.position_floor(run) == pytest.approx(floor)
    ax = plots.plot_position_error_norm(run).axes[0]
    curve = [ln for ln in ax.get_lines() if ln.get_label().startswith(r"$\|")][0]
    assert np.min(curve.get_ydata()) == pytest.approx(floor)
    assert ax.get_ylim()[0] == pytest.approx(floor / 10)
    assert any("solver's resolution" in p.get_label() and "3.5e-" in p.get_label() for p in ax.patches)
    V = run.lyapunov
    assert plots.lyapunov_floor(run) == pytest.approx(np.max(V[k:][run.position_error_norm[k:] <= floor]))
