"""A self-contained HTML report: figures embedded, the paper's claims checked.

:func:`write_report` writes one HTML5 page, every figure embedded as a base64 ``data:``
URI (the page needs no other file), one section per scenario with a table
"what the paper claims / what formatrix measured / holds?". :func:`paper_claims` computes
those rows for the paper's scenarios (Section IX) from a :class:`~formatrix.simulation.Result`.
"""

from __future__ import annotations

import base64
import html
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ._io import write_text
from .exceptions import FormatrixTypeError, FormatrixValueError

__all__ = ["Claim", "ReportEntry", "paper_claims", "space_claims", "write_report", "entry_from_folder", "PAPER_SCENARIOS"]

#: The scenarios :func:`paper_claims` knows.
PAPER_SCENARIOS = ("paper-leader", "paper-position", "paper-position-no-omega")

# acceptance thresholds (units in the names)
LEADER_ZT_M = 1e-3          # final max |zt| [m]
LEADER_AT_XY_M = 1e-3       # final |at_xy| [m]
LEADER_AT_ALPHA_DEG = 0.1   # final |alpha error| [deg]
STOP_SPEED_M_S = 1e-3       # largest agent speed at t_end [m/s]
LEADER_FORMATION_M = 1e-3
ORIENTATION_DEG = 0.1       # final max |phi* - phi| [deg]
POSITION_FINAL_M = 1e-6     # final |rt| and max |zt| [m]
TOPOLOGY_TIME_S = 10.0      # "formed by t = 10 s"
TOPOLOGY_RT_M = 1e-2        # |rt(10 s)| [m]
OMEGA_AFTER_S = 20.0        # |omega| small after this time [s]
OMEGA_SMALL_N = 1e-3        # max |omega| after OMEGA_AFTER_S [N]
PAPER_MIN_DISTANCE_M = 0.9  # the paper's figure (position control with omega)
RECON_MIN_DISTANCE_M = 0.7  # what this reconstruction guarantees
NO_OMEGA_WRONG_RT_M = 1.0   # a "wrong" equilibrium: final |rt| above this [m]
NO_OMEGA_MIN_DISTANCE_M = 0.99  # "above 1 m"; the initial condition has a pair exactly 1.0 m apart
LYAPUNOV_REL_TOL = 1e-9     # V "never increases": per-sample rise below this x V(0) [J/J]
SPACE_FORMATION_M = 1e-3    # a run in space: final distance to the desired formation / VRS points [m]
SPACE_MIN_DISTANCE_M = 0.25 # a run in space: no two agents closer than this [m]


@dataclass(frozen=True)
class Claim:
    """One row of the claims table: what the paper claims, what was measured, whether it holds.

    >>> Claim("paper-leader", "the MAS stops", "max speed 1e-5 m/s", True).holds
    True
    """

    scenario: str
    claim: str
    measured: str
    holds: bool

    def __post_init__(self):
        if isinstance(self.holds, (bool, np.bool_)):
            object.__setattr__(self, "holds", bool(self.holds))
        else:
            raise FormatrixTypeError(f"`holds` must be a bool, got {type(self.holds).__name__} ({self.holds!r})")
        for name in ("scenario", "claim", "measured"):
            if not isinstance(getattr(self, name), str):
                raise FormatrixTypeError(f"`{name}` must be a str, got {type(getattr(self, name)).__name__}")


@dataclass(frozen=True)
class ReportEntry:
    """One section of the report (one scenario or run).

    name : short id (the section's anchor), title : heading, description : a paragraph,
    figures : paths of PNG/GIF/JPEG/SVG files to embed, claims : :class:`Claim` rows,
    summary : key -> value (shown as a table), links : ``(text, relative_href)`` pairs
    (e.g. the animation or the result file next to the page).

    >>> ReportEntry("paper-leader", "Leader agent control").figures
    ()
    """

    name: str
    title: str
    description: str = ""
    figures: tuple = ()
    claims: tuple = ()
    summary: dict = field(default_factory=dict)
    links: tuple = ()

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise FormatrixValueError(f"`name` must be a non-empty str, got {self.name!r}")
        object.__setattr__(self, "figures", tuple(os.fspath(f) for f in self.figures))
        claims = tuple(self.claims)
        for c in claims:
            if not isinstance(c, Claim):
                raise FormatrixTypeError(f"`claims` must hold Claim rows, got {type(c).__name__}")
        object.__setattr__(self, "claims", claims)
        object.__setattr__(self, "summary", dict(self.summary))
        links = []
        for link in self.links:
            if not (isinstance(link, (tuple, list)) and len(link) == 2):
                raise FormatrixValueError(f"`links` must hold (text, relative_href) pairs, got {link!r}")
            links.append((str(link[0]), str(link[1])))
        object.__setattr__(self, "links", tuple(links))


# ---------------------------------------------------------------------- the paper's claims
def _g(v, unit="", digits=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{float(v):.{digits}g}{(' ' + unit) if unit else ''}"


def _max_speed(result, k=-1) -> float:
    return float(np.max(np.linalg.norm(result.velocities[k], axis=-1)))


def paper_claims(name: str, result) -> list[Claim]:
    """The paper's claims for scenario ``name``, measured on ``result``.

    ``"paper-leader"``: distances reach z*, at -> 0 once a* is constant, the MAS stops,
    the orientation is reached. ``"paper-position-no-omega"``: it settles at a wrong
    equilibrium, distances stay above 1 m, V_p never increases. ``"paper-position"``: rt
    and zt -> 0, topology formed by 10 s, |omega| -> 0 without chattering, distances above
    0.9 m (the paper's figure) and above 0.7 m (this reconstruction). Any other name: no
    claims (an empty list), except a run in space, which gets :func:`space_claims`. A run that
    stopped early verifies nothing about its end: every
    row then holds False and says why.

    >>> paper_claims("my-own-run", None)
    []
    """
    if name not in PAPER_SCENARIOS:
        return space_claims(name, result) if result is not None and result.positions.shape[2] == 3 else []
    rows = []
    t = result.t
    t_last = float(t[-1])
    complete = result.status == "success"
    stopped = "" if complete else f" (run stopped at t = {t_last:.4g} s: {result.status})"

    def add(claim, measured, ok):
        rows.append(Claim(name, claim, measured + stopped, bool(ok) and complete))

    at_end = f"at t = {t_last:.4g} s"
    if name == "paper-leader":
        zt = float(np.max(np.abs(result.distance_errors[-1])))
        add("the distances between agents reach their desired values",
            f"max |z̃| = {_g(zt, 'm')} {at_end} (need < {_g(LEADER_ZT_M, 'm')})", zt < LEADER_ZT_M)
        at = result.leader_error[-1]
        axy = float(np.hypot(at[0], at[1]))
        aal = float(abs(np.degrees(at[2])))
        add("the error ã tends to zero once a* is constant (t ≥ 50 s)",
            f"|ã_xy| = {_g(axy, 'm')}, |α̃| = {_g(aal, 'deg')} {at_end} "
            f"(need < {_g(LEADER_AT_XY_M, 'm')}, < {_g(LEADER_AT_ALPHA_DEG, 'deg')})",
            axy < LEADER_AT_XY_M and aal < LEADER_AT_ALPHA_DEG)
        v = _max_speed(result)
        add("the MAS comes to a stop", f"largest agent speed {_g(v, 'm/s')} {at_end} (need < {_g(STOP_SPEED_M_S, 'm/s')})",
            v < STOP_SPEED_M_S)
        if "angle_error" in result.dataset:
            ang = float(np.degrees(np.max(np.abs(result.dataset["angle_error"].values[-1]))))
            add("the desired orientation is reached",
                f"max |φ̃| = {_g(ang, 'deg')} {at_end} (need < {_g(ORIENTATION_DEG, 'deg')})", ang < ORIENTATION_DEG)
        else:
            add("the desired orientation is reached", "no angles in this run (point masses)", False)
        from .analysis import leader_formation_target

        form = leader_formation_target(result)
        if form is not None:
            dev = float(np.max(np.linalg.norm(result.positions[-1] - form[-1], axis=1)))
            add("the MAS takes the desired topology and orientation (not a mirror image, Remark 7)",
                f"largest distance to the shape placed at a* {_g(dev, 'm')} {at_end} (need < {_g(LEADER_FORMATION_M, 'm')})",
                dev < LEADER_FORMATION_M)
    elif name == "paper-position-no-omega":
        rt = float(result.position_error_norm[-1])
        zt = float(np.max(np.abs(result.distance_errors[-1])))
        v = _max_speed(result)
        add("without ω the MAS settles at an equilibrium that is not the desired one",
            f"|r̃| = {_g(rt, 'm')}, max |z̃| = {_g(zt, 'm')}, largest speed {_g(v, 'm/s')} {at_end} "
            f"(need |r̃| > {_g(NO_OMEGA_WRONG_RT_M, 'm')}, speed < {_g(STOP_SPEED_M_S, 'm/s')})",
            rt > NO_OMEGA_WRONG_RT_M and v < STOP_SPEED_M_S)
        dmin, tmin = result.min_pair_distance, result.min_pair_distance_time
        add("collisions are avoided: all distances stay above 1 m",
            f"min distance over all pairs {dmin:.3f} m at t = {tmin:.4g} s "
            f"(need ≥ {_g(NO_OMEGA_MIN_DISTANCE_M, 'm')}: the initial condition has a pair exactly 1.0 m apart)",
            dmin >= NO_OMEGA_MIN_DISTANCE_M)
        V = result.lyapunov
        rise = float(np.max(np.diff(V))) if V.size > 1 else 0.0
        tol = LYAPUNOV_REL_TOL * max(1.0, abs(float(V[0])))
        add("V_p never increases (Lyapunov stability)",
            f"largest change of V_p between samples {_g(rise, 'J')} (a rise must stay below {_g(tol, 'J')})", rise <= tol)
    elif name == "paper-position":
        rt = float(result.position_error_norm[-1])
        zt = float(np.max(np.abs(result.distance_errors[-1])))
        add("with ω, r̃ and z̃ tend to zero",
            f"|r̃| = {_g(rt, 'm')}, max |z̃| = {_g(zt, 'm')} {at_end} (need both < {_g(POSITION_FINAL_M, 'm')})",
            rt < POSITION_FINAL_M and zt < POSITION_FINAL_M)
        if t_last >= TOPOLOGY_TIME_S - 1e-9:
            k = result.at(TOPOLOGY_TIME_S)
            r10 = float(result.position_error_norm[k])
            add("the desired topology is formed by t = 10 s",
                f"|r̃(10 s)| = {_g(r10, 'm')} (need < {_g(TOPOLOGY_RT_M, 'm')})", r10 < TOPOLOGY_RT_M)
        else:
            add("the desired topology is formed by t = 10 s", f"the run ends at t = {t_last:.4g} s, before 10 s", False)
        late = t >= OMEGA_AFTER_S
        if np.any(late):
            w = float(np.max(result.omega_norm[late]))
            add("|ω| tends to zero without chattering",
                f"max |ω| for t ≥ {OMEGA_AFTER_S:g} s = {_g(w, 'N')} (need < {_g(OMEGA_SMALL_N, 'N')})", w < OMEGA_SMALL_N)
        else:
            add("|ω| tends to zero without chattering", f"the run ends at t = {t_last:.4g} s, before {OMEGA_AFTER_S:g} s", False)
        dmin, tmin = result.min_pair_distance, result.min_pair_distance_time
        where = f"min distance over all pairs {dmin:.3f} m at t = {tmin:.4g} s"
        add("distances stay above 0.9 m (the paper's figure)", f"{where} (need ≥ {PAPER_MIN_DISTANCE_M:g} m)",
            dmin >= PAPER_MIN_DISTANCE_M)
        add("distances stay above 0.7 m (this reconstruction's threshold)", f"{where} (need ≥ {RECON_MIN_DISTANCE_M:g} m)",
            dmin >= RECON_MIN_DISTANCE_M)
        if "rho_margin" in result.dataset:
            margin = result.rho_margin
            bad = np.flatnonzero(margin <= 0)
            until = f"violated until t = {t[bad[-1]]:.3g} s" if bad.size else "holds at every sample"
            add("the hypothesis ρ > ‖Fᵀf‖ of Proposition 6 holds along the run",
                f"min (ρ − ‖Fᵀf‖) = {_g(float(np.min(margin)), 'N')}; {until}", not bad.size)
    return rows


def space_claims(name: str, result) -> list[Claim]:
    """The claims checked for a run in space (leader or position control, ``docs/leader3d.md``):
    the team converges to the desired formation (leader control: the shape placed at a*; position
    control: the VRS points) within :data:`SPACE_FORMATION_M`, the distances reach z*, and no two
    agents come closer than :data:`SPACE_MIN_DISTANCE_M` (min pair distance over the run).

    Parameters
    ----------
    name : str
        The scenario's name (the rows' first column).
    result : Result
        A run in d = 3.
    """
    from .analysis import summary

    rows = []
    t_last = float(result.t[-1])
    complete = result.status == "success"
    stopped = "" if complete else f" (run stopped at t = {t_last:.4g} s: {result.status})"
    at_end = f"at t = {t_last:.4g} s"

    def add(claim, measured, ok):
        rows.append(Claim(name, claim, measured + stopped, bool(ok) and complete))

    s = summary(result)
    err = s.get("final_formation_error") if result.controller == "leader" else s.get("final_position_error_norm")
    if err is not None:
        leader = result.controller == "leader"
        what = "the formation placed at a*" if leader else "the VRS points r*"
        measure = "largest distance to it" if leader else "position error norm |r̃|"
        add(f"the team converges to {what} in space", f"{measure} {_g(err, 'm')} {at_end} "
            f"(need < {_g(SPACE_FORMATION_M, 'm')})", err < SPACE_FORMATION_M)
    zt = s["final_max_abs_distance_error"]
    add("the distances between agents reach their desired values",
        f"max |z̃| = {_g(zt, 'm')} {at_end} (need < {_g(SPACE_FORMATION_M, 'm')})", zt is not None and zt < SPACE_FORMATION_M)
    dmin, tmin = result.min_pair_distance, result.min_pair_distance_time
    add("no two agents come close (min pair distance)",
        f"min distance over all pairs {dmin:.3f} m at t = {tmin:.4g} s (need ≥ {SPACE_MIN_DISTANCE_M:g} m)",
        dmin >= SPACE_MIN_DISTANCE_M)
    return rows


# ---------------------------------------------------------------------- HTML
_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}

_CAPTIONS = {
    "x": "x-coordinate of every agent", "y": "y-coordinate of every agent", "altitude": "altitude z of every agent",
    "distance_errors": "distance errors z̃", "distances": "distances z", "leader_error": "leader error ã",
    "position_error_norm": "position error norm |r̃|", "omega_norm": "sliding term |ω|",
    "energies": "energies", "lyapunov": "Lyapunov function and power balance residual",
}

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1200px; padding: 0 1.2em; color: #222; line-height: 1.45; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; } h2 { border-bottom: 2px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.8em 0 1.2em; font-size: 0.93em; }
th, td { border: 1px solid #ccc; padding: 0.35em 0.7em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td.holds { background: #d8f3dc; color: #1b5e20; font-weight: 600; text-align: center; }
td.fails { background: #ffdede; color: #8b0000; font-weight: 600; text-align: center; }
.figures { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; flex: 1 1 460px; max-width: 100%; }
figure img { width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.88em; color: #555; text-align: center; }
.muted { color: #666; font-size: 0.9em; }
"""


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _caption(path: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    if stem.startswith("plane_t=") and stem.endswith("s"):
        return f"the plane at t = {stem[len('plane_t='):-1]} s"
    if stem.startswith("space_t=") and stem.endswith("s"):
        return f"the team in space at t = {stem[len('space_t='):-1]} s (3D view, top and side projections)"
    return _CAPTIONS.get(stem, stem.replace("_", " "))


def _data_uri(path: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in _MIME:
        raise FormatrixValueError(f"figure {path!r}: expected one of {sorted(_MIME)}, got {ext!r}")
    if not os.path.isfile(path):
        raise FormatrixValueError(f"figure {path!r} does not exist")
    with open(path, "rb") as fh:
        data = base64.b64encode(fh.read()).decode("ascii")
    return f"data:{_MIME[ext]};base64,{data}"


def _claims_table(claims, *, with_scenario=False) -> list[str]:
    head = ("<th>scenario</th>" if with_scenario else "") + \
        "<th>what the paper claims</th><th>what formatrix measured</th><th>holds?</th>"
    out = ['<table class="claims">', f"<thead><tr>{head}</tr></thead>", "<tbody>"]
    for c in claims:
        cls, word = ("holds", "yes") if c.holds else ("fails", "no")
        scen = f"<td>{_esc(c.scenario)}</td>" if with_scenario else ""
        out.append(f'<tr>{scen}<td>{_esc(c.claim)}</td><td>{_esc(c.measured)}</td><td class="{cls}">{word}</td></tr>')
    out += ["</tbody>", "</table>"]
    return out


def _summary_value(v) -> str:
    """HTML for one summary value: numbers to 6 digits, dicts as ``key value`` pairs,
    lists inline, or folded in a <details> when long (e.g. near-miss events)."""
    if isinstance(v, bool) or v is None:
        return _esc(v)
    if isinstance(v, (float, np.floating)):
        return _esc(_g(float(v), digits=6))
    if isinstance(v, dict):
        return _esc(", ".join(f"{k} {_summary_value_text(x)}" for k, x in v.items()))
    if isinstance(v, (list, tuple)):
        if not v:
            return "none"
        if len(v) <= 4 and not any(isinstance(x, (dict, list)) for x in v):
            return _esc(", ".join(_summary_value_text(x) for x in v))
        items = "".join(f"<li>{_summary_value(x)}</li>" for x in v)
        return f"<details><summary>{len(v)} items</summary><ul>{items}</ul></details>"
    return _esc(v)


def _summary_value_text(v) -> str:
    if isinstance(v, (float, np.floating)) and not isinstance(v, bool):
        return _g(float(v), digits=6)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_summary_value_text(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_summary_value_text(x) for x in v) + "]"
    return str(v)


def entry_from_folder(folder, *, report_dir=None) -> ReportEntry:
    """A report section from a run's output folder alone (``formatrix run`` / ``plot`` wrote it):
    its ``result.nc``, ``summary.json`` (recomputed from the result when absent), the PNG
    figures in ``figures/`` and the paper's claims when the run is one of the paper's scenarios.
    ``report_dir``: where the report will be written (links are relative to it)."""
    import glob
    import json

    from .analysis import summary
    from .simulation import Result

    folder = os.fspath(folder)
    path = os.path.join(folder, "result.nc")
    if not os.path.isfile(path):
        raise FormatrixValueError(f"{folder!r} holds no result.nc; give folders that `formatrix run` or "
                                  "`formatrix plot` wrote")
    result = Result.load(path)
    name = str(result.dataset.attrs.get("name", os.path.basename(os.path.abspath(folder))))
    spath = os.path.join(folder, "summary.json")
    if os.path.isfile(spath):
        with open(spath, encoding="utf-8") as fh:
            summ = json.load(fh)
    else:
        summ = summary(result)
    figures = sorted(glob.glob(os.path.join(folder, "figures", "*.png")))
    base = os.path.abspath(report_dir or folder)
    links = [(f, os.path.relpath(os.path.join(folder, f), base)) for f in ("result.nc", "summary.json")
             if os.path.isfile(os.path.join(folder, f))]
    anchor = os.path.basename(os.path.abspath(folder)) or name
    return ReportEntry(name=anchor, title=name, description=f"{result.status}: {result.message}",
                       figures=tuple(figures), claims=tuple(paper_claims(name, result)), summary=summ,
                       links=tuple(links))


def write_report(entries, path, *, title: str = "formatrix: the paper's simulations reproduced") -> str:
    """Write a self-contained HTML5 page for ``entries`` (:class:`ReportEntry`) to ``path``
    (atomically); returns the path.

    The page opens with an overview (one row per entry: claims holding), then one
    section per entry: description, claims table, summary table, links, and its figures
    embedded as base64 ``data:`` URIs.

    >>> import os, tempfile
    >>> entry = ReportEntry("demo", "Demo", claims=[Claim("demo", "it runs", "it ran", True)])
    >>> page = write_report([entry], os.path.join(tempfile.mkdtemp(), "report.html"))
    >>> open(page, encoding="utf-8").read().count('<td class="holds">')
    2
    """
    entries = list(entries)
    for e in entries:
        if not isinstance(e, ReportEntry):
            raise FormatrixTypeError(f"`entries` must hold ReportEntry items, got {type(e).__name__}")
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise FormatrixValueError(f"two report entries are named {dup!r}; names must be distinct (they are anchors)")
    from . import __version__

    lines = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_esc(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
             f"<h1>{_esc(title)}</h1>",
             f'<p class="muted">Generated by formatrix {_esc(__version__)}. '
             "Every figure is embedded in this page.</p>"]
    if entries:
        lines += ["<h2>Overview</h2>", "<table>",
                  "<thead><tr><th>scenario</th><th>status</th><th>paper's claims that hold</th></tr></thead>", "<tbody>"]
        for e in entries:
            n_ok = sum(c.holds for c in e.claims)
            cls = "" if not e.claims else (' class="holds"' if n_ok == len(e.claims) else ' class="fails"')
            count = f"{n_ok} / {len(e.claims)}" if e.claims else "no claims"
            status = e.summary.get("status", "")
            lines.append(f'<tr><td><a href="#{_esc(e.name)}">{_esc(e.title or e.name)}</a></td>'
                         f"<td>{_esc(status)}</td><td{cls}>{count}</td></tr>")
        lines += ["</tbody>", "</table>"]
    for e in entries:
        lines += [f'<section id="{_esc(e.name)}">', f"<h2>{_esc(e.title or e.name)}</h2>"]
        if e.description:
            lines.append(f"<p>{_esc(e.description)}</p>")
        if e.claims:
            lines.append("<h3>The paper's claims</h3>")
            lines += _claims_table(e.claims)
        if e.summary:
            lines += ["<h3>Summary</h3>", '<table class="summary">', "<tbody>"]
            lines += [f"<tr><th>{_esc(str(k).replace('_', ' '))}</th><td>{_summary_value(v)}</td></tr>"
                      for k, v in e.summary.items() if v is not None]
            lines += ["</tbody>", "</table>"]
        if e.links:
            lines += ["<ul>"] + [f'<li><a href="{_esc(href)}">{_esc(text)}</a></li>' for text, href in e.links] + ["</ul>"]
        if e.figures:
            lines += ["<h3>Figures</h3>", '<div class="figures">']
            for f in e.figures:
                cap = _caption(f)
                lines.append(f'<figure><img src="{_data_uri(f)}" alt="{_esc(e.name)}: {_esc(cap)}">'
                             f"<figcaption>{_esc(cap)}</figcaption></figure>")
            lines.append("</div>")
        lines.append("</section>")
    lines += ["</body>", "</html>", ""]
    write_text(path, "\n".join(lines))
    return os.fspath(path)
