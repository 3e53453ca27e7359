"""What a study found, from its Parquet table alone: ``summary.json`` (outcome counts and rates
with Wilson 95 % intervals, quantiles, per-factor rates), the figures and ``report.html``."""

from __future__ import annotations

import json
import os

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.stats import binomtest

from .._io import write_text
from ..plots import _STYLE, _figure, _save
from .execute import read_table
from .outcome import OUTCOMES

__all__ = ["wilson_interval", "summarize", "write_study_figures", "write_study_outputs", "format_summary",
           "OUTCOME_COLORS"]

#: One colour per outcome, the same in every figure.
OUTCOME_COLORS = {"converged": "#2ca02c", "mirror": "#1f77b4", "folded": "#ff7f0e", "collision": "#d62728",
                  "stalled": "#7f7f7f", "failed": "#000000", "invalid": "#9467bd"}

#: Units of common factor key paths (axis labels).
KEY_UNITS = {"ecb.mu": "N", "ecb.damping": "N s/m", "ecb.stiffness": "N/m", "ecb.z_star": "m",
             "controller.position.rho": "N", "controller.position.eps": "m/s", "controller.leader.KPa": "1/s",
             "controller.leader.KIa": "1/s^2", "controller.leader.angle_deg": "deg", "simulation.t_end": "s",
             "agents.mass": "kg", "agents.base_mass": "kg", "perturb.positions": "m", "perturb.velocities": "m/s",
             "perturb.angles_deg": "deg", "orientation.KP": "N m/rad", "orientation.KD": "N m s/rad"}

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)

#: Resolution of the study figures [dots per inch].
DPI = 130


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a rate ``k / n`` (scipy's ``binomtest``); (nan, nan) for n = 0.

    >>> [round(v, 4) for v in wilson_interval(5, 10)]
    [0.2366, 0.7634]
    """
    if n == 0:
        return float("nan"), float("nan")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _rates(outcomes: pd.Series) -> dict:
    n = int(outcomes.size)
    out = {}
    for o in OUTCOMES:
        k = int((outcomes == o).sum())
        lo, hi = wilson_interval(k, n)
        out[o] = {"rate": k / n if n else float("nan"), "low": lo, "high": hi}
    return out


def _quantiles(values: pd.Series) -> dict:
    v = values.to_numpy(dtype=float)
    finite = v[np.isfinite(v)]
    q = {f"q{int(round(100 * p)):02d}": float(np.quantile(finite, p)) if finite.size else None for p in QUANTILES}
    return {**q, "n": int(finite.size), "n_nan": int(v.size - finite.size)}


def _label(key: str) -> str:
    unit = KEY_UNITS.get(key)
    return f"{key} [{unit}]" if unit else key


def _groups(df: pd.DataFrame, key: str):
    """(label, x position, sub-frame) per value of a factor, or per quintile bin of a continuous one."""
    col = df[key]
    if pd.api.types.is_numeric_dtype(col) and col.nunique() > 12:
        bins = pd.qcut(col, q=5, duplicates="drop")
        for interval, sub in df.groupby(bins, observed=True):
            yield f"[{interval.left:.4g}, {interval.right:.4g}]", float(sub[key].median()), sub
    else:
        for value, sub in df.groupby(col, sort=True):
            yield (f"{value:g}" if isinstance(value, float) else str(value)), value, sub


def summarize(df: pd.DataFrame) -> dict:
    """The summary of a run table (:func:`~formatrix.studies.read_table`): ``runs``, ``counts``
    and ``rates`` per outcome (``rate``, Wilson 95 % ``low`` / ``high``), quantiles of
    ``convergence_time`` [s] and ``min_pair_distance`` [m], ``folded_pairs`` (which agents met
    in folded runs), ``runs_per_s`` of the workers and, per factor, the outcome rates by value
    (or by quintile bin).

    >>> import pandas as pd
    >>> df = pd.DataFrame({"run": [0, 1, 2], "outcome": ["converged", "converged", "folded"],
    ...                    "convergence_time": [40.0, 42.0, float("nan")], "min_pair_distance": [0.9, 0.8, 0.05],
    ...                    "min_pair_agents": ["1-2", "2-4", "3-4"], "wall_time_s": [1.0, 1.0, 1.0]})
    >>> s = summarize(df)
    >>> s["counts"]["converged"], round(s["rates"]["folded"]["rate"], 3), s["folded_pairs"]
    (2, 0.333, {'3-4': 1})
    >>> s["convergence_time_s"]["q50"], s["convergence_time_s"]["n_nan"]
    (41.0, 1)
    """
    counts = {o: int((df["outcome"] == o).sum()) for o in OUTCOMES}
    factors = list(df.attrs.get("factors", []))
    per_factor = {}
    for key in factors:
        per_factor[key] = [{"value": label, "runs": int(len(sub)),
                            "rates": {o: r["rate"] for o, r in _rates(sub["outcome"]).items()}}
                           for label, _, sub in _groups(df, key)]
    folded = df[(df["outcome"] == "folded") & (df["min_pair_agents"] != "")]
    return {"study": df.attrs.get("study_name", ""), "hash": df.attrs.get("study_hash", ""),
            "runs": int(len(df)), "counts": counts, "rates": _rates(df["outcome"]),
            "convergence_time_s": _quantiles(df["convergence_time"]),
            "min_pair_distance_m": _quantiles(df["min_pair_distance"]),
            "folded_pairs": {str(k): int(v) for k, v in folded["min_pair_agents"].value_counts().items()},
            "worker_time_per_run_s": float(df["wall_time_s"].mean()) if len(df) else float("nan"),
            "per_factor": per_factor}


def format_summary(summary: dict) -> str:
    """The outcome table printed at the end of ``formatrix study``."""
    n = summary["runs"]
    lines = [f"{summary['study']}: {n} runs", f"{'outcome':10s} {'runs':>7s} {'rate':>7s}  95 % interval"]
    for o in OUTCOMES:
        r = summary["rates"][o]
        k = summary["counts"][o]
        if k or o in ("converged",):
            lines.append(f"{o:10s} {k:7d} {100 * r['rate']:6.1f}%  [{100 * r['low']:.1f}, {100 * r['high']:.1f}] %")
    ct = summary["convergence_time_s"]
    if ct["n"]:
        lines.append(f"convergence time [s]: median {ct['q50']:.3g}, 5-95 % [{ct['q05']:.3g}, {ct['q95']:.3g}] "
                     f"({ct['n_nan']} runs never)")
    mp = summary["min_pair_distance_m"]
    if mp["n"]:
        lines.append(f"min pair distance [m]: median {mp['q50']:.3g}, 5-95 % [{mp['q05']:.3g}, {mp['q95']:.3g}]")
    return "\n".join(lines)


# ---------------------------------------------------------------------- figures
def _png(fig, path):
    return _save(fig, path, DPI)


def _present(df):
    return [o for o in OUTCOMES if (df["outcome"] == o).any()]


def _bars(df, summary, title):
    fig, ax = _figure()
    present = _present(df)
    r = [summary["rates"][o] for o in present]
    rate = np.array([x["rate"] for x in r]) * 100
    err = np.array([[x["rate"] - x["low"], x["high"] - x["rate"]] for x in r]).T * 100
    ax.bar(present, rate, color=[OUTCOME_COLORS[o] for o in present], yerr=err, capsize=4)
    for k, o in enumerate(present):
        ax.annotate(f"{summary['counts'][o]} runs", (k, rate[k] + err[1, k]), xytext=(0, 3),
                    textcoords="offset points", ha="center", fontsize=8)
    ax.set_ylabel("runs [%] (Wilson 95 % interval)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{title}: outcomes of {len(df)} runs")
    return fig


def _rate_vs(df, key, title):
    fig, ax = _figure()
    groups = list(_groups(df, key))
    numeric = all(isinstance(x, (int, float, np.integer, np.floating)) for _, x, _ in groups)
    xs = [x for _, x, _ in groups] if numeric else list(range(len(groups)))
    for o in _present(df):
        k = np.array([(sub["outcome"] == o).sum() for _, _, sub in groups])
        n = np.array([len(sub) for _, _, sub in groups])
        ci = np.array([wilson_interval(a, b) for a, b in zip(k, n)])
        rate = 100 * k / n
        ax.errorbar(xs, rate, yerr=[rate - 100 * ci[:, 0], 100 * ci[:, 1] - rate], marker="o", capsize=3,
                    color=OUTCOME_COLORS[o], label=o)
    if not numeric:
        ax.set_xticks(xs, [lab for lab, _, _ in groups])
    ax.set_xlabel(_label(key) + ("" if len(groups) == df[key].nunique() else " (quintile bins, median)"))
    ax.set_ylabel("runs [%]")
    ax.set_ylim(-3, 103)
    ax.set_title(f"{title}: outcome rate against {key}")
    ax.legend(loc="best", fontsize=8)
    return fig


def _histogram(df, column, xlabel, title):
    fig, ax = _figure()
    v = df[column].to_numpy(dtype=float)
    finite = np.isfinite(v)
    edges = np.histogram_bin_edges(v[finite], bins=30) if finite.any() else np.linspace(0, 1, 2)
    present = [o for o in _present(df) if (finite & (df["outcome"] == o).to_numpy()).any()]
    if present:
        ax.hist([v[finite & (df["outcome"] == o).to_numpy()] for o in present], bins=edges, stacked=True,
                color=[OUTCOME_COLORS[o] for o in present], label=present)
    else:
        ax.text(0.5, 0.5, f"no run has a {column.replace('_', ' ')}", transform=ax.transAxes, ha="center")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("runs")
    missing = int((~finite).sum())
    ax.set_title(f"{title}: {column.replace('_', ' ')}" + (f" ({missing} runs have none)" if missing else ""))
    if present:
        ax.legend(fontsize=8)
    return fig


def _map(df, a, b, title):
    fig, ax = _figure((5.6, 4.4))
    present = _present(df)
    discrete = df[a].nunique() <= 12 and df[b].nunique() <= 12
    if discrete:
        # a grid: one marker per (cell, outcome), its area the number of runs, outcomes side by side
        span = float(df[a].max() - df[a].min()) or 1.0
        counts = df.groupby([a, b, "outcome"]).size()
        top = counts.max()
        for k, o in enumerate(present):
            sub = counts.xs(o, level="outcome") if o in counts.index.get_level_values("outcome") else None
            if sub is None:
                continue
            x = sub.index.get_level_values(a).to_numpy(float) + (k - (len(present) - 1) / 2) * 0.025 * span
            ax.scatter(x, sub.index.get_level_values(b), s=20 + 180 * sub.to_numpy() / top, color=OUTCOME_COLORS[o],
                       label=f"{o} ({int(sub.sum())})", alpha=0.85)
    else:
        for o in present:
            sub = df[df["outcome"] == o]
            ax.scatter(sub[a], sub[b], s=14, color=OUTCOME_COLORS[o], label=f"{o} ({len(sub)})", alpha=0.8)
    ax.set_xlabel(_label(a))
    ax.set_ylabel(_label(b))
    ax.set_title(f"{title}: outcome over two factors" + ("\n(marker area: runs at the grid point)" if discrete else ""))
    ax.legend(fontsize=8, loc="best")
    return fig


def _gallery(df, title, per=3):
    present = _present(df)
    n, d = df.attrs.get("agents", [0, 2])
    edges = np.asarray(df.attrs.get("edges", []), dtype=int).reshape(-1, 2)
    names = df.attrs.get("agent_names", [str(i + 1) for i in range(n)])
    fig = Figure(figsize=(2.6 * per, 2.5 * max(1, len(present)) + 0.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(max(1, len(present)), per, squeeze=False)
    for row, o in enumerate(present):
        sub = df[df["outcome"] == o].head(per)
        for col in range(per):
            ax = axes[row, col]
            if col >= len(sub):
                ax.set_axis_off()
                continue
            rec = sub.iloc[col]
            r = np.asarray(rec["final_positions"], dtype=float).reshape(n, d)[:, :2]
            for i, j in edges:
                ax.plot(r[[i, j], 0], r[[i, j], 1], color="0.6", lw=1.0, zorder=1)
            ax.scatter(r[:, 0], r[:, 1], s=30, color=OUTCOME_COLORS[o], zorder=2)
            for k in range(n):
                ax.annotate(names[k], r[k], xytext=(3, 3), textcoords="offset points", fontsize=7)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{o}: run {int(rec['run'])}" + (f", {rec['min_pair_agents']} met" if o == "folded"
                                                           and rec["status"] == "collision" else ""), fontsize=8)
            ax.tick_params(labelsize=7)
            if row == len(present) - 1:
                ax.set_xlabel("x [m]", fontsize=8)
            if col == 0:
                ax.set_ylabel("y [m]", fontsize=8)
    fig.suptitle(f"{title}: final shapes by outcome (edges grey)", fontsize=10)
    return fig


def write_study_figures(df: pd.DataFrame, summary: dict, folder) -> list[str]:
    """Write the study's figures as PNGs in ``folder``; returns their paths in order:
    ``outcomes.png``, ``outcome_rate_vs_<key>.png`` per factor, ``min_pair_distance.png``,
    ``convergence_time.png``, ``map_<a>_vs_<b>.png`` for (up to three) pairs of factors, ``gallery.png``."""
    title = summary.get("study") or "study"
    factors = list(df.attrs.get("factors", []))
    paths = []
    with matplotlib.rc_context(_STYLE):
        paths.append(_png(_bars(df, summary, title), os.path.join(folder, "outcomes.png")))
        for key in factors:
            paths.append(_png(_rate_vs(df, key, title), os.path.join(folder, f"outcome_rate_vs_{key}.png")))
        paths.append(_png(_histogram(df, "min_pair_distance", "smallest distance between two agents [m]", title),
                           os.path.join(folder, "min_pair_distance.png")))
        paths.append(_png(_histogram(df, "convergence_time", "convergence time: max |zt| stays below the "
                                      "tolerance [s]", title), os.path.join(folder, "convergence_time.png")))
        numeric = [k for k in factors if pd.api.types.is_numeric_dtype(df[k])]
        for a, b in list(zip(numeric, numeric[1:]))[:3]:
            paths.append(_png(_map(df, a, b, title), os.path.join(folder, f"map_{a}_vs_{b}.png")))
        paths.append(_png(_gallery(df, title), os.path.join(folder, "gallery.png")))
    return paths


def _finite(obj):
    """NaN as null (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_study_outputs(out, *, figures: bool = True, link_prefix: str = ""):
    """Read ``out/runs/`` and write ``out/summary.json``, ``out/figures/*.png`` and
    ``out/report.html`` (self-contained); returns (summary, the report's
    :class:`~formatrix.report.ReportEntry`, its links prefixed by ``link_prefix`` for a page
    elsewhere, e.g. ``"study/"``)."""
    from ..report import ReportEntry, write_report

    out = os.fspath(out)
    df = read_table(out)
    summary = summarize(df)
    write_text(os.path.join(out, "summary.json"), json.dumps(_finite(summary), indent=2, allow_nan=False) + "\n")
    paths = write_study_figures(df, summary, os.path.join(out, "figures")) if figures else []
    brief = {"runs": summary["runs"], "counts": summary["counts"],
             "rates [%]": {o: round(100 * r["rate"], 2) for o, r in summary["rates"].items() if summary["counts"][o]},
             "convergence time [s]": summary["convergence_time_s"],
             "min pair distance [m]": summary["min_pair_distance_m"],
             "agents that met in folded runs": summary["folded_pairs"] or None,
             "worker time per run [s]": summary["worker_time_per_run_s"], "study hash": summary["hash"][:12]}
    name = summary["study"] or "study"

    def entry(prefix):
        return ReportEntry(name=name, title=f"study {name}",
                           description=f"{summary['runs']} runs; the table is {prefix}runs/ (Parquet), one row per run.",
                           figures=tuple(paths), summary=brief,
                           links=tuple((text, prefix + text) for text in ("summary.json", "study.json", "runs/")))

    write_report([entry("")], os.path.join(out, "report.html"), title=f"formatrix study: {name}")
    return summary, entry(link_prefix)
