"""Export a bond graph: JSON (round-trips), Graphviz DOT text, a picture, and a report.

Pictures go through the ``dot`` program when ``shutil.which("dot")`` finds it, otherwise
through matplotlib (a layered layout for the IPS: agents left, MTF in the middle, ECBs
right; networkx's Kamada-Kawai layout for any other bond graph). Bonds are lines with a
half arrow at the power-receiving end (the head) and a short causal stroke across the
end that receives the effort.

Every file is written atomically: to a temporary file in the same folder, then
``os.replace``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from ..exceptions import FormatrixTypeError, suggest
from .causality import CausalityReport, assign_causality
from .model import BondGraph, BondGraphError

__all__ = [
    "to_json",
    "from_json",
    "to_dot",
    "layout",
    "formation_layout",
    "draw_bond_graph",
    "draw_formation_bond_graph",
    "write_picture",
    "write_formation_picture",
    "equations_markdown",
    "write_bondgraph_outputs",
]

_FORMAT = "formatrix.bondgraph"
_VERSION = 1


# --- JSON --------------------------------------------------------------------------------
def to_json(bg: BondGraph, *, indent: int | None = 2) -> str:
    """The bond graph as JSON text; :func:`from_json` gives back an equal model.

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> bg = mass_spring_damper()
    >>> from_json(to_json(bg)) == bg
    True
    """
    if not isinstance(bg, BondGraph):
        raise FormatrixTypeError(f"`bg` must be a BondGraph, got {type(bg).__name__}")
    return json.dumps({"format": _FORMAT, "version": _VERSION, **bg.to_dict()}, indent=indent)


def from_json(text: str) -> BondGraph:
    """A :class:`BondGraph` from :func:`to_json` text (validated; unknown keys are errors).

    >>> from_json('{"format": "formatrix.bondgraph", "version": 1, "elements": [], "bonds": []}')
    Traceback (most recent call last):
    ...
    formatrix.bondgraph.model.BondGraphError: a bond graph needs at least one element
    """
    if not isinstance(text, (str, bytes)):
        raise FormatrixTypeError(f"`text` must be JSON text, got {type(text).__name__}")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BondGraphError(f"the bond graph is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise BondGraphError(f"the bond graph JSON must be an object, got {type(data).__name__}")
    fmt = data.pop("format", _FORMAT)
    if fmt != _FORMAT:
        raise BondGraphError(f"`format` must be {_FORMAT!r}, got {fmt!r}")
    version = data.pop("version", _VERSION)
    if version != _VERSION:
        raise BondGraphError(f"`version` {version!r} is not supported (this formatrix reads version {_VERSION})")
    return BondGraph.from_dict(data)


# --- DOT -----------------------------------------------------------------------------------
def _q(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


def to_dot(bg: BondGraph, report: CausalityReport | None = None) -> str:
    """Graphviz DOT text: one node per element, one edge per bond (tail -> head = power).

    Arrowheads: ``lvee`` (half arrow) at the head; ``tee`` (causal stroke) at the end
    that receives the effort, so ``arrowhead="teelvee"`` or ``arrowtail="tee"``. Each
    edge also carries ``causality="effort to <element>"`` and ``dim``.

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> print(to_dot(mass_spring_damper()).splitlines()[5])
      "Se" [label="Se:F", kind="Se"];
    """
    if not isinstance(bg, BondGraph):
        raise FormatrixTypeError(f"`bg` must be a BondGraph, got {type(bg).__name__}")
    if report is None:
        report = assign_causality(bg)
    recv = dict(report.strokes)
    lines = [f"digraph {_q(bg.name)} {{",
             "  // bond graph: half arrow at the power-receiving end, causal stroke (tee) where the effort is received",
             '  graph [rankdir=LR, nodesep=0.2, ranksep=0.5, fontname="Helvetica"];',
             '  node [shape=plaintext, fontname="Helvetica", fontsize=12];',
             "  edge [dir=both, arrowsize=0.8];"]
    for e in bg.elements:
        lines.append(f"  {_q(e.name)} [label={_q(e.display)}, kind={_q(e.kind)}];")
    for b in bg.bonds:
        r = recv.get(b.name)
        head = "teelvee" if r == b.head else "lvee"
        tail = "tee" if r == b.tail else "none"
        attrs = [f"arrowhead={_q(head)}", f"arrowtail={_q(tail)}", f"causality={_q('effort to ' + str(r))}",
                 f"bond={_q(b.name)}"]
        if b.dim > 1:
            attrs += [f"dim={b.dim}", "penwidth=2"]
        lines.append(f"  {_q(b.tail)} -> {_q(b.head)} [{', '.join(attrs)}];")
    lines.append("}")
    return "\n".join(lines) + "\n"


# --- layout and matplotlib picture ------------------------------------------------------------
def layout(bg: BondGraph) -> dict[str, tuple[float, float]]:
    """Positions of the elements for drawing, ``{name: (x, y)}``.

    A layered layout when every element carries a role (the IPS: sources and agents
    left, the MTF in the middle, the ECBs right, rows in agent / edge order), otherwise
    networkx's Kamada-Kawai layout.

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> sorted(layout(mass_spring_damper()))
    ['1', 'C', 'I', 'R', 'Se']
    """
    import networkx as nx

    if all(e.role is not None for e in bg.elements):
        agents = [e for e in bg.elements if e.role == "agent" and e.kind == "1"]
        edges = [e for e in bg.elements if e.role == "ecb" and e.kind == "1"]
        n, m = max(len(agents), 1), max(len(edges), 1)
        height = float(max(n, m))
        sa, se = height / n, height / m
        pos = {}
        for e in bg.elements:
            k = e.index or 0
            ya, ye = -(k + 0.5) * sa, -(k + 0.5) * se
            if e.role == "agent":
                pos[e.name] = (1.8, ya) if e.kind == "1" else (1.8, ya + 0.5 * min(sa, 1.5))
            elif e.role == "input":
                pos[e.name] = (0.0, ya)
            elif e.role == "ecb":
                if e.kind == "1":
                    pos[e.name] = (6.4, ye)
                else:
                    pos[e.name] = (7.8, ye + (0.28 if e.kind == "C" else -0.28) * min(se, 1.5))
            else:
                pos[e.name] = (4.0, -height / 2)
        return pos
    g = nx.Graph()
    g.add_nodes_from(e.name for e in bg.elements)
    g.add_edges_from((b.tail, b.head) for b in bg.bonds)
    raw = nx.kamada_kawai_layout(g) if g.number_of_nodes() > 1 else {bg.elements[0].name: np.zeros(2)}
    span = max(np.ptp(np.array(list(raw.values())), axis=0).max(), 1e-9)
    scale = 1.6 * np.sqrt(len(bg.elements)) / span
    return {k: (float(v[0]) * scale, float(v[1]) * scale) for k, v in raw.items()}


#: Shortest edge of the formation picture [in]: the shape is scaled to it.
FORMATION_EDGE_IN = 3.4


def _bezier(p0, c, p1, t):
    """Points of the quadratic Bezier curve p0 -> p1 with control point c at parameters t."""
    t = np.asarray(t, dtype=float)[..., None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t ** 2 * p1


def _seg_distance(pts, a, b):
    """Distance of each point (k, 2) to the segment a-b."""
    ab = b - a
    t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)


def _overlap(a, b, c, e, tol=1e-6) -> bool:
    """Whether segment c-e lies along segment a-b over a stretch longer than ``tol`` x |ab|."""
    d = b - a
    L2 = float(d @ d)

    def cross(v):
        return float(d[0] * v[1] - d[1] * v[0])

    if abs(cross(c - a)) > tol * L2 or abs(cross(e - a)) > tol * L2:
        return False
    s0, s1 = sorted((float((c - a) @ d) / L2, float((e - a) @ d) / L2))
    return min(s1, 1.0) - max(s0, 0.0) > tol


def formation_layout(graph, shape=None, *, with_input: bool = True) -> dict[str, tuple[float, float]]:
    """Positions [in] of the elements of :func:`~formatrix.bondgraph.build.ips_junction_structure`
    that make the formation's graph visible.

    * Agent i: ``I{i}`` at the agent's place in the target ``shape`` (n, 2) [m], scaled so
      that the shortest edge is ``FORMATION_EDGE_IN`` long (without a shape: networkx's
      Kamada-Kawai layout of the graph); its 1-junction ``1_v{i}`` a little inside, towards
      its edges; the source ``Se{i}`` (``with_input``) beside it, in the widest free angle around the agent.
    * Edge k = (i, j): a curve from agent i to agent j (straight, or bent away from the
      centroid when it would pass through another agent or lie on another edge), with
      ``MTF{k}_{i}`` near i, ``MTF{k}_{j}`` near j and the 0-junction ``0_e{k}`` between them,
      where the curve is farthest from the other edges (its midpoint on a clear edge); the
      ECB ``1_z{k}`` beside the 0-junction, ``C{k}`` and ``R{k}`` beyond it, on the side with
      more room.

    >>> import numpy as np
    >>> from formatrix.graph import Graph
    >>> pos = formation_layout(Graph(3, [(0, 1), (1, 2), (0, 2)]), np.array([[0, 0], [2, 0], [1, 1.7]]))
    >>> round(pos["I2"][0] - pos["I1"][0], 3), pos["I1"][1] == pos["I2"][1]
    (3.4, True)
    """
    n, edges = graph.n, np.asarray(graph.edges, dtype=int).reshape(-1, 2)
    if shape is None:
        import networkx as nx       # only for a team without a shape (0.2 s to import)

        g = nx.Graph()
        g.add_nodes_from(range(n))
        g.add_edges_from(edges.tolist())
        raw = nx.kamada_kawai_layout(g) if n > 1 else {0: np.zeros(2)}
        shape = np.array([raw[i] for i in range(n)], dtype=float)
    shape = np.asarray(shape, dtype=float)
    if shape.ndim != 2 or shape.shape[0] != n or shape.shape[1] < 2:
        raise BondGraphError(f"`shape` must be an (n, 2) array with n = {n} agents, got shape {shape.shape}")
    shape = shape[:, :2]
    lengths = np.linalg.norm(shape[edges[:, 1]] - shape[edges[:, 0]], axis=1) if len(edges) else np.ones(1)
    if not np.all(np.isfinite(shape)) or np.min(lengths) <= 0:
        raise BondGraphError("`shape` must hold finite, distinct positions for the agents of every edge")
    # more edges than a minimally rigid graph's 2n - 3: longer edges, room for their ECBs
    L = FORMATION_EDGE_IN * max(1.0, (len(edges) / max(2 * n - 3, 1)) ** 0.75)
    P = shape * (L / float(np.min(lengths)))
    centre = P.mean(axis=0)
    pos = {f"I{i + 1}": (float(P[i, 0]), float(P[i, 1])) for i in range(n)}
    # edge curves: bent when straight would pass (near) another agent or lie along another edge
    ctrl = []
    for k, (i, j) in enumerate(edges.tolist()):
        a, b = P[i], P[j]
        mid, d = 0.5 * (a + b), b - a
        nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        others = np.delete(P, [i, j], axis=0)
        through = others.size and np.min(_seg_distance(others, a, b)) < 0.22 * L
        along = any(_overlap(a, b, P[p], P[q]) for q_k, (p, q) in enumerate(edges.tolist()) if q_k != k)
        side = 1.0 if float(nrm @ (mid - centre)) >= 0 else -1.0
        bend = 0.32 * float(np.linalg.norm(d)) if (through or along) else 0.0
        ctrl.append(mid + side * bend * nrm)
    ts = np.linspace(0.0, 1.0, 41)
    curves = [_bezier(P[i], ctrl[k], P[j], ts) for k, (i, j) in enumerate(edges.tolist())]

    def clearance(pt, skip):
        near = [np.min(np.linalg.norm(c - pt, axis=1)) for q, c in enumerate(curves) if q != skip]
        placed = np.array(list(pos.values()))
        return min(near + [float(np.min(np.linalg.norm(placed - pt, axis=1)))])

    # how far from its agent each edge's MTF sits [in]: 1.1, staggered by 0.8 where two edges leave
    # an agent within 0.75 rad of each other (their MTFs' labels would overlap)
    depth = np.full((len(edges), 2), 1.1)
    for i in range(n):
        ends = [(k, e) for k in range(len(edges)) for e in (0, 1) if edges[k, e] == i]
        angle = [float(np.arctan2(*(_bezier(P[edges[k, 0]], ctrl[k], P[edges[k, 1]], 0.15 if e == 0 else 0.85)
                                    - P[i])[::-1])) for k, e in ends]
        order = np.argsort(angle)
        for a, b in zip(order[:-1], order[1:]):
            if angle[b] - angle[a] < 0.75 and depth[ends[b]] <= depth[ends[a]]:
                depth[ends[b]] = depth[ends[a]] + 0.8
    t_zero = []
    for k, (i, j) in enumerate(edges.tolist()):
        tk = str(k + 1)
        cands = np.linspace(0.36, 0.64, 15)
        score = [clearance(_bezier(P[i], ctrl[k], P[j], t), k) - 0.3 * abs(t - 0.5) for t in cands]
        t0 = float(cands[int(np.argmax(score))])
        t_zero.append(t0)
        chord = float(np.linalg.norm(P[j] - P[i]))
        reach_i, reach_j = (min(0.55, depth[k, e] / chord) for e in (0, 1))   # the MTFs ~1.1 in from their agents
        for name, t in ((f"0_e{tk}", t0), (f"MTF{tk}_{i + 1}", reach_i * t0 / 0.5),
                        (f"MTF{tk}_{j + 1}", 1.0 - reach_j * (1.0 - t0) / 0.5)):
            pt = _bezier(P[i], ctrl[k], P[j], t)
            pos[name] = (float(pt[0]), float(pt[1]))
    for k, (i, j) in enumerate(edges.tolist()):  # the ECBs, once every edge's junctions are placed
        tk = str(k + 1)
        t0 = t_zero[k]
        z0 = np.array(pos[f"0_e{tk}"])
        tan = _bezier(P[i], ctrl[k], P[j], t0 + 0.01) - _bezier(P[i], ctrl[k], P[j], t0 - 0.01)
        tan /= np.linalg.norm(tan)
        nrm = np.array([-tan[1], tan[0]])

        def ecb(side):  # the ECB's 1-junction beside the 0-junction, C and R beyond it
            junction = z0 + side * 0.5 * nrm
            return {f"1_z{tk}": junction, f"C{tk}": junction + side * 0.5 * nrm + 0.45 * tan,
                    f"R{tk}": junction + side * 0.5 * nrm - 0.45 * tan}

        best = max((ecb(1.0), ecb(-1.0)), key=lambda c: min(clearance(pt, k) for pt in c.values()))
        pos.update({name: (float(pt[0]), float(pt[1])) for name, pt in best.items()})
    # each agent's junction towards its edges, the source in the widest free angle around it
    for i in range(n):
        t = str(i + 1)
        dirs = [(_bezier(P[p], ctrl[k], P[q], 0.2) - P[i]) for k, (p, q) in enumerate(edges.tolist()) if p == i]
        dirs += [(_bezier(P[p], ctrl[k], P[q], 0.8) - P[i]) for k, (p, q) in enumerate(edges.tolist()) if q == i]
        if dirs:
            ang = np.sort(np.arctan2([d[1] for d in dirs], [d[0] for d in dirs]))
            gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
            w = int(np.argmax(gaps))
            free = ang[w] + gaps[w] / 2
            inward = -np.array([np.cos(free), np.sin(free)])
            width = float(gaps[w])
        else:
            inward, width = np.array([0.0, -1.0]), 2 * np.pi
        junction = P[i] + 0.5 * inward
        pos[f"1_v{t}"] = (float(junction[0]), float(junction[1]))
        turn = min(width / 2 - 0.35, 1.9) if width > 1.2 else 0.0
        out = -inward
        tries = [P[i] + 0.7 * np.array([np.cos(a) * out[0] - np.sin(a) * out[1], np.sin(a) * out[0] + np.cos(a) * out[1]])
                 for a in (turn, -turn)]
        if with_input:
            se = max(tries, key=lambda pt: clearance(pt, -1))
            pos[f"Se{t}"] = (float(se[0]), float(se[1]))
    return pos


def draw_formation_bond_graph(graph, shape=None, *, with_input: bool = True, report: CausalityReport | None = None,
                              ax=None, name: str = "ips"):
    """Draw the IPS bond graph on the formation: :func:`~formatrix.bondgraph.build.ips_junction_structure`
    at the places of :func:`formation_layout` (agents' I elements on the target shape, each
    edge's MTF pair and 0-junction along the edge, the ECB's C and R beside it). Bonds as in
    :func:`draw_bond_graph`: a half arrow at the end that receives power, a causal stroke
    across the end that receives the effort (SCAP of that bond graph). Returns the Axes.

    >>> import matplotlib; matplotlib.use("Agg")
    >>> from formatrix.graph import Graph
    >>> ax = draw_formation_bond_graph(Graph(2, [(0, 1)]), [[0, 0], [1.5, 0]])
    >>> len(ax.texts), [t.get_text() for t in ax.texts if t.get_text().startswith("agent")]   # 12 elements, 2 agents
    (14, ['agent 1', 'agent 2'])
    >>> import matplotlib.pyplot as plt; plt.close(ax.figure)
    """
    from .build import ips_junction_structure

    import matplotlib

    bg = ips_junction_structure(graph, with_input=with_input, name=name)
    report = assign_causality(bg) if report is None else report
    pos = formation_layout(graph, shape, with_input=with_input)
    if ax is None:  # about an inch per data unit (the layout's unit): labels keep their room on large teams
        import matplotlib.pyplot as plt

        xy = np.array(list(pos.values()))
        w, h = np.ptp(xy, axis=0) + 1.6
        k = min(1.2, 30.0 / max(w, h))
        _, ax = plt.subplots(figsize=(max(4.0, w * k), max(3.0, h * k + 0.8)))
    ax = draw_bond_graph(bg, report, ax=ax, pos=pos)
    # the formation underneath: each agent a disc of its colour (the figures' palette), each edge
    # a wide pale band through its MTF pair and 0-junction
    colours = matplotlib.colormaps["tab10"].colors
    for k, (i, j) in enumerate(np.asarray(graph.edges, dtype=int).reshape(-1, 2).tolist()):
        tk = str(k + 1)
        pts = np.array([pos[f"I{i + 1}"], pos[f"MTF{tk}_{i + 1}"], pos[f"0_e{tk}"], pos[f"MTF{tk}_{j + 1}"],
                        pos[f"I{j + 1}"]])
        ax.plot(pts[:, 0], pts[:, 1], color="0.88", lw=7.0, solid_capstyle="round", solid_joinstyle="round", zorder=0)
    for i in range(graph.n):
        x, y = pos[f"I{i + 1}"]
        ax.add_patch(matplotlib.patches.Circle((x, y), 0.32, facecolor=(*colours[i % 10], 0.25),
                                               edgecolor=colours[i % 10], lw=1.2, zorder=0.5))
        out = np.array([x, y]) - np.array(pos[f"1_v{i + 1}"])
        out /= max(float(np.linalg.norm(out)), 1e-12)
        se = np.array(pos.get(f"Se{i + 1}", (x + out[1], y - out[0]))) - np.array([x, y])
        where = np.array([x, y]) + 0.75 * (2 * float(se @ out) * out - se)     # mirror of Se about the outward line
        label = str(i + 1) if graph.names is None or list(graph.names) == [str(q) for q in range(graph.n)] \
            else graph.names[i]                     # the elements' numbering (I1 is agent 1) unless the team names them
        ax.text(where[0], where[1], f"agent {label}", ha="center", va="center", fontsize=8,
                color=colours[i % 10], fontweight="bold", zorder=3)
    ax.set_title(ax.get_title() + "\nthe MTF F(r)$^T$ as its junction structure: per edge k, MTF:$\\mp$u$_k$ on its agents' "
                 "1-junctions,\na 0-junction (the ECB force $f_k$) and the ECB's 1-junction with C and R\n"
                 "half arrow: direction of positive power; red stroke: the end that receives the effort (SCAP)",
                 fontsize=8)
    return ax


_COLOURS = {"I": "#1f4e9c", "C": "#2f7d32", "R": "#a0522d", "Se": "#7b1fa2", "Sf": "#7b1fa2",
            "MTF": "#b71c1c", "TF": "#b71c1c", "GY": "#b71c1c", "0": "black", "1": "black"}


def draw_bond_graph(bg: BondGraph, report: CausalityReport | None = None, *, ax=None, pos=None):
    """Draw the bond graph with matplotlib and return the Axes.

    Bonds are lines (thicker for multibonds) with a half arrow at the head and a causal
    stroke across the end that receives the effort; elements are text labels
    (``"I:m1"``, ``"C:H1"``, ``"R:b1"``, ``"MTF:F^T"``, ``"1"``, ``"0"``).

    >>> import matplotlib; matplotlib.use("Agg")
    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> ax = draw_bond_graph(mass_spring_damper())
    >>> len(ax.texts)
    5
    """
    import matplotlib.pyplot as plt

    if report is None:
        report = assign_causality(bg)
    recv = dict(report.strokes)
    pos = layout(bg) if pos is None else pos
    xy = np.array(list(pos.values()))
    lo, hi = xy.min(axis=0) - 0.8, xy.max(axis=0) + 0.8
    if ax is None:
        w, h = hi - lo
        s = min(1.2, 13.0 / max(w, 1e-9), 15.0 / max(h, 1e-9))
        fig, ax = plt.subplots(figsize=(max(4.0, w * s), max(3.0, h * s + 0.4)))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    fs = 7 if len(bg.elements) > 40 else 9
    # clearance around a label, in data units: an ellipse sized by the label
    inch = _data_per_inch(ax)
    char_w, char_h = 0.6 * fs / 72 * inch, 1.2 * fs / 72 * inch
    tick, stroke = 1.1 * char_h, 0.8 * char_h

    n_bonds = {e.name: 0 for e in bg.elements}
    for b in bg.bonds:
        n_bonds[b.tail] += 1
        n_bonds[b.head] += 1

    def clearance(name, u):  # a many-port MTF (the IPS's one) gets room for its bonds' strokes
        big = 1.6 if bg.element(name).kind in ("MTF", "TF", "GY") and n_bonds[name] > 4 else 1.0
        rx = big * (0.5 * char_w * len(bg.element(name).display) + 0.6 * char_h)
        ry = big * (0.5 * char_h + 0.5 * char_h)
        return 1.0 / np.sqrt((u[0] / rx) ** 2 + (u[1] / ry) ** 2)

    for b in bg.bonds:
        p, q = np.array(pos[b.tail], float), np.array(pos[b.head], float)
        d = q - p
        L = float(np.hypot(*d))
        if L == 0:
            continue
        u = d / L
        nrm = np.array([-u[1], u[0]])
        ct, ch = clearance(b.tail, u), clearance(b.head, u)
        if ct + ch > 0.8 * L:
            ct, ch = ct * 0.8 * L / (ct + ch), ch * 0.8 * L / (ct + ch)
        a, z = p + ct * u, q - ch * u
        lw = 1.8 if b.dim > 1 else 1.0
        # each bond once: its line, the half arrow at the head (power direction), the causal stroke
        # across the end whose element receives the effort; gids name them (bond:, half-arrow:, stroke:)
        ax.plot([a[0], z[0]], [a[1], z[1]], color="0.25", lw=lw, solid_capstyle="butt", zorder=1, gid=f"bond:{b.name}")
        barb = z - tick * np.cos(0.6) * u + tick * np.sin(0.6) * nrm  # half arrow at the head
        ax.plot([z[0], barb[0]], [z[1], barb[1]], color="0.25", lw=lw, zorder=1, gid=f"half-arrow:{b.name}")
        end = z if recv.get(b.name) == b.head else a
        s1, s2 = end + stroke * nrm, end - stroke * nrm
        ax.plot([s1[0], s2[0]], [s1[1], s2[1]], color="#c62828", lw=lw + 0.6, zorder=2, gid=f"stroke:{b.name}")
    for e in bg.elements:
        x, y = pos[e.name]
        ax.text(x, y, e.display, ha="center", va="center", fontsize=fs, color=_COLOURS.get(e.kind, "black"),
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.9), zorder=3)
    ax.set_axis_off()
    verdict = "all storage in integral causality" if report.ok else (
        f"{len(report.conflicts)} conflict(s), {len(report.derivative)} derivative")
    ax.set_title(f"{bg.name}: {len(bg.elements)} elements, {len(bg.bonds)} bonds; SCAP: {verdict}", fontsize=fs + 1)
    return ax


def _data_per_inch(ax) -> float:
    """Data units per inch of the (equal-aspect) axes."""
    fig = ax.figure
    bbox = ax.get_window_extent().transformed(fig.dpi_scale_trans.inverted())
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    return max((x1 - x0) / max(bbox.width, 1e-9), (y1 - y0) / max(bbox.height, 1e-9))


def _atomic(path: Path, write: Callable[[Path], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _atomic_text(path: Path, text: str) -> Path:
    return _atomic(path, lambda t: t.write_text(text, encoding="utf-8"))


def write_picture(bg: BondGraph, path, *, report: CausalityReport | None = None, engine: str = "auto") -> Path:
    """Write a picture (format from the suffix: .png, .svg, .pdf) and return its path.

    ``engine``: ``"dot"`` (Graphviz, needs the ``dot`` program), ``"matplotlib"``, or
    ``"auto"`` (dot when ``shutil.which("dot")`` finds it).

    >>> import matplotlib, tempfile, pathlib; matplotlib.use("Agg")
    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = write_picture(mass_spring_damper(), pathlib.Path(d) / "msd.png", engine="matplotlib")
    ...     p.stat().st_size > 0
    True
    """
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("png", "svg", "pdf"):
        raise BondGraphError(f"picture format {path.suffix!r} is not supported; use .png, .svg or .pdf")
    if engine not in ("auto", "dot", "matplotlib"):
        raise BondGraphError(f"`engine` must be 'auto', 'dot' or 'matplotlib', got {engine!r}"
                             f"{suggest(engine, ['auto', 'dot', 'matplotlib'])}")
    if report is None:
        report = assign_causality(bg)
    dot = shutil.which("dot")
    if engine == "dot" and dot is None:
        raise BondGraphError("engine='dot' needs the Graphviz `dot` program, which is not on PATH")
    if engine == "dot" or (engine == "auto" and dot is not None):
        text = to_dot(bg, report)

        def run(tmp: Path):
            res = subprocess.run([dot, f"-T{fmt}", "-o", str(tmp)], input=text.encode(), capture_output=True, timeout=120)
            if res.returncode != 0:
                raise BondGraphError(f"`dot -T{fmt}` failed ({res.returncode}): {res.stderr.decode(errors='replace')[:500]}")

        return _atomic(path, run)
    import matplotlib.pyplot as plt

    ax = draw_bond_graph(bg, report)
    fig = ax.figure
    try:
        _atomic(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


def write_formation_picture(graph, path, shape=None, *, with_input: bool = True, name: str = "ips") -> Path:
    """Write :func:`draw_formation_bond_graph` as a picture (.png, .svg or .pdf, from the suffix)
    and return its path (written atomically)."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("png", "svg", "pdf"):
        raise BondGraphError(f"picture format {path.suffix!r} is not supported; use .png, .svg or .pdf")
    fig = draw_formation_bond_graph(graph, shape, with_input=with_input, name=name).figure
    try:
        _atomic(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


# --- report -----------------------------------------------------------------------------------
def equations_markdown(bg: BondGraph, report: CausalityReport | None = None, eqs=None, *, law=None,
                       checks: dict | None = None, notes: list[str] | None = None) -> str:
    """The derived state equations (LaTeX in markdown), the SCAP result and the counts.

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> "\\\\dot{p} = " in equations_markdown(mass_spring_damper())
    True
    """
    import sympy

    from .equations import derive_equations, latex_symbol_names

    if report is None:
        report = assign_causality(bg)
    out = [f"# Bond graph `{bg.name}`", ""]
    out += notes or []
    if notes:
        out.append("")
    counts = bg.counts()
    out += ["## Elements and bonds", "", "| kind | count | meaning |", "|---|---|---|"]
    from .model import ELEMENT_KINDS

    out += [f"| {k} | {c} | {ELEMENT_KINDS[k]} |" for k, c in counts.items()]
    out += ["", f"Bonds: {len(bg.bonds)} ({bg.scalar_bond_count()} scalar bonds; multibonds of dimension > 1 "
            "bundle one scalar bond per axis).", ""]
    out += ["## Causality (SCAP)", "", "```", report.summary(), "```", "", "| kind | causality | count |", "|---|---|---|"]
    for kind, modes in report.by_kind().items():
        for mode, c in modes.items():
            out.append(f"| {kind} | {mode} | {c} |")
    out += ["", "Steps:", ""] + [f"    {s}" for s in report.steps] + [""]
    if not report.ok:
        out += ["No state equations: the causal assignment is not complete and integral.", ""]
        return "\n".join(out)
    if eqs is None:
        eqs = derive_equations(bg, report)
    rhs, aux, extra = _compact(bg, eqs)
    out += ["## State equations", "",
            f"Derived from the causal bond graph ({eqs.method} evaluation of the strokes), state "
            f"({', '.join(str(x) for x in eqs.states[:4])}{', ...' if len(eqs.states) > 4 else ''})."]
    if eqs.energies:
        out.append("`H_k'` stands for dH_k/dzt_k, the spring force f_r,k of ECB k.")
    if aux:
        out.append("`f_k` and `zeta_k` are the effort and flow on the MTF's bond to ECB k (the ECB's force and "
                   "the rate of change of its length).")
    out.append("")
    out += [f"$$ {line} $$" for line in eqs.latex(rhs, extra=extra)]
    if aux:
        out += ["", "with the ECB bond variables", ""]
        out += [f"$$ {lhs} = {eqs.latex_expr(x, extra=extra)} $$" for lhs, x in aux]
    if eqs.definitions:
        names = latex_symbol_names([str(x) for x in (*eqs.states, *eqs.parameters, *(d for d, _ in eqs.definitions))])
        out += ["", "and the definitions (F(r) enters through them)", ""]
        out += [f"$$ {names.get(d, sympy.latex(d))} = {sympy.latex(x, symbol_names=names)} $$" for d, x in eqs.definitions]
    if law is not None:
        names = {v: f"u_{{{str(v)[1:].replace('_', '')}}}" for v in law.velocities}
        out += ["", "## Control law read off the agents' bonds", "",
                "The effort into each I element, with its flow (the velocity rdot, here `\\dot{r}`) as input: "
                "u = -F(r)^T (f_r(zt) + B F(r) rdot) + nu (paper eq. feedback_control_law).", ""]
        vel_rep = _velocity_compact(bg, eqs, law)
        for v, row in zip(law.velocities, law.u):
            out.append(f"$$ {names[v]} = {eqs.latex_expr(row.xreplace(vel_rep[0]), extra=vel_rep[1])} $$")
        if vel_rep[2]:
            out += ["", "with", ""]
            out += [f"$$ {lhs} = {eqs.latex_expr(x, extra=vel_rep[1] + [str(v) for v in law.velocities])} $$"
                    for lhs, x in vel_rep[2]]
    if bg.values:
        out += ["", "## Parameter values", "", "| symbol | value |", "|---|---|"]
        out += [f"| {k} | {v:.10g} |" for k, v in bg.values]
    if checks:
        out += ["", "## Checks", ""]
        out += [f"- {k}: {v}" for k, v in checks.items()]
    return "\n".join(out) + "\n"


def _ecb_bonds(bg):
    mtf = [e for e in bg.elements if e.kind == "MTF" and e.role == "interconnection"]
    if len(mtf) != 1:
        return []
    return [b for b in bg.ports(mtf[0].name) if b.tail == mtf[0].name and bg.element(b.head).role == "ecb"]


def _compact(bg, eqs):
    """The rhs with the ECB bond variables f_k, zeta_k named (IPS only), their definitions, the new names."""
    import sympy

    bonds = _ecb_bonds(bg)
    if not bonds:
        return eqs.rhs, [], []
    rep_f, rep_z, aux, extra = {}, {}, [], []
    for b in bonds:
        k = bg.element(b.head).index + 1
        fk, zk = sympy.Symbol(f"f{k}"), sympy.Symbol(f"zeta{k}")
        rep_z[eqs.flows[b.name][0]] = zk
        rep_f[eqs.efforts[b.name][0]] = fk
        extra += [str(fk), str(zk)]
    for b in bonds:
        k = bg.element(b.head).index + 1
        aux.append((f"f_{{{k}}}", eqs.efforts[b.name][0].xreplace(rep_z)))
    for b in bonds:
        k = bg.element(b.head).index + 1
        aux.append((rf"\zeta_{{{k}}}", eqs.flows[b.name][0]))
    rhs = eqs.rhs.xreplace(rep_f).xreplace(rep_z)
    return rhs, aux, extra


def _velocity_compact(bg, eqs, law):
    """As :func:`_compact`, for the control law (flows in terms of the velocities)."""
    import sympy

    from .equations import _derive

    bonds = _ecb_bonds(bg)
    if not bonds:
        return {}, [], []
    over = {}
    for e, k0 in zip(law.agents, range(len(law.agents))):
        b = bg.ports(e)[0]
        dim = b.dim
        over[b.name] = sympy.Matrix(law.velocities[k0 * dim:(k0 + 1) * dim])
    _, _, _, efforts, flows, _ = _derive(bg, None, "auto", flow_overrides=over)
    rep_f, rep_z, extra, aux = {}, {}, [], []
    for b in bonds:
        k = bg.element(b.head).index + 1
        fk, zk = sympy.Symbol(f"f{k}"), sympy.Symbol(f"zeta{k}")
        rep_z[flows[b.name][0]] = zk
        rep_f[efforts[b.name][0]] = fk
        extra += [str(fk), str(zk)]
        aux.append((f"f_{{{k}}}", efforts[b.name][0].xreplace({flows[b.name][0]: zk})))
    for b in bonds:
        k = bg.element(b.head).index + 1
        aux.append((rf"\zeta_{{{k}}}", flows[b.name][0]))
    return {**rep_f}, extra, aux


def write_bondgraph_outputs(graph, out_dir, *, coupling=None, damping=None, masses=None, with_input: bool = True,
                            name: str = "ips", shape=None) -> dict[str, Path]:
    """Write the IPS bond graph of ``graph``: JSON, DOT, picture(s) and ``equations.md``.

    Files in ``out_dir`` (created if missing): ``bondgraph.json``, ``bondgraph.dot``,
    ``bondgraph.png`` (the bond graph drawn on the formation, :func:`draw_formation_bond_graph`,
    agents at their places in the target ``shape`` (n, 2) [m], or in a layout of the graph
    without one), ``bondgraph.svg`` when Graphviz's ``dot`` exists (its drawing of the DOT file),
    ``equations.md`` (state equations, SCAP result, counts; with ``coupling``,
    ``damping`` [N s/m] and ``masses`` [kg] all given, also a numerical check of the
    derived equations against :class:`~formatrix.porthamiltonian.IPSModel` and of the
    read-off control law against the static law at a random state).

    Returns ``{"json": path, "dot": path, "png": path, ["svg": path,] "equations": path}``.

    >>> import matplotlib, tempfile; matplotlib.use("Agg")
    >>> from formatrix.graph import Graph
    >>> with tempfile.TemporaryDirectory() as d:
    ...     sorted(write_bondgraph_outputs(Graph(2, [(0, 1)]), d))[:4]
    ['dot', 'equations', 'json', 'png']
    """
    from ..couplings import Coupling
    from ..graph import Graph
    from .build import ips_bond_graph
    from .equations import control_law, derive_equations

    if not isinstance(graph, Graph):
        raise FormatrixTypeError(f"`graph` must be a formatrix Graph, got {type(graph).__name__}")
    if coupling is not None:
        if not isinstance(coupling, Coupling):
            raise FormatrixTypeError(f"`coupling` must be a formatrix Coupling, got {type(coupling).__name__}")
        if coupling.m != graph.m:
            raise BondGraphError(f"`coupling` is defined on {coupling.m} edges, the graph has {graph.m}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bg = ips_bond_graph(graph, with_input=with_input, masses=masses, damping=damping, name=name)
    report = assign_causality(bg)
    eqs = derive_equations(bg, report)
    law = control_law(bg, report, equations=eqs)
    checks = {}
    if coupling is not None and damping is not None and masses is not None:
        checks.update(_numeric_checks(graph, bg, eqs, law, coupling, damping, masses, with_input))
    edges = ", ".join(f"{k + 1}: ({i + 1}, {j + 1})" for k, (i, j) in enumerate(graph.edges.tolist()))
    notes = [f"Interconnected physical structure (paper Fig. BG_IF_2) of a formation graph with {graph.n} agents "
             f"and {graph.m} edges (1-based, edge k = (i, j), i the positive end): {edges}.",
             "",
             "Port convention: power flows from each agent's 1-junction into the MTF (side 1) and from the MTF to "
             "each ECB's 1-junction (side 2); the MTF has modulus N = F(r)^T with e_agents = N f and "
             "zeta = N^T rdot = F(r) rdot, so the agents' junctions give pdot = nu - F(r)^T f (eq. sigma_I).",
             "",
             "The picture (bondgraph.png) draws the same bond graph on the formation, with the MTF written out "
             "as the junction structure it stands for: per edge k = (i, j), an MTF of modulus -u_k on agent i's "
             "1-junction, one of +u_k on agent j's, and a 0-junction (common effort f_k) that passes "
             "zeta_k = u_k^T (rdot_j - rdot_i) to the ECB's 1-junction (the same state equations).",
             "",
             f"Counts: {graph.n} I (one per agent, {2}-dimensional multibonds), {graph.m} C, {graph.m} R, "
             f"{bg.counts().get('MTF', 0)} MTF" + (f", {graph.n} Se (the input nu)" if with_input else "") + "."]
    if coupling is not None:
        notes += ["", f"Coupling: {coupling!r} ({coupling.params().get('type', type(coupling).__name__)})."]
    paths = {}
    paths["json"] = _atomic_text(out_dir / "bondgraph.json", to_json(bg))
    paths["dot"] = _atomic_text(out_dir / "bondgraph.dot", to_dot(bg, report))
    paths["png"] = write_formation_picture(graph, out_dir / "bondgraph.png", shape, with_input=with_input, name=name)
    if shutil.which("dot"):
        paths["svg"] = write_picture(bg, out_dir / "bondgraph.svg", report=report, engine="dot")
    md = equations_markdown(bg, report, eqs, law=law, checks=checks, notes=notes)
    paths["equations"] = _atomic_text(out_dir / "equations.md", md)
    return paths


def _numeric_checks(graph, bg, eqs, law, coupling, damping, masses, with_input) -> dict:
    from ..controllers import FormationLaw
    from ..geometry import distances
    from ..porthamiltonian import IPSModel
    from .equations import ips_numeric

    model = IPSModel(graph=graph, coupling=coupling, damping=damping, masses=masses)
    values, efforts = ips_numeric(model)
    rng = np.random.default_rng(0)
    n, m = graph.n, graph.m
    r = rng.normal(scale=2.0, size=(n, 2))
    p = rng.normal(size=(n, 2))
    zt = distances(r, graph.edges) - coupling.z_star  # on the Casimir leaf: zt = F(r) r - z*
    nu = rng.normal(size=2 * n) if with_input else None
    x = model.pack(r, p, zt)
    f = eqs.lambdify(values, efforts)
    a, b = f(x, nu), model.vector_field(x, nu)
    err = float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))
    v = (p / model.masses[:, None]).ravel()
    # the library's formation law (not a copy of it), at the bond graph's zt
    law_u = FormationLaw(graph=graph, coupling=coupling, damping=model.damping, dynamic=True).evaluate(
        r, v.reshape(n, 2), zt)["u"]
    static = law_u.ravel() + (nu if nu is not None else 0.0)
    u = law.lambdify(values, efforts)(r.ravel(), v, zt, nu)
    err_u = float(np.max(np.abs(u - static) / np.maximum(1.0, np.abs(static))))
    return {
        "derived equations vs IPSModel.vector_field at a random state (max relative difference)": f"{err:.3g}",
        "read-off control law vs static law u = -F^T (f_r + B F rdot) + nu (max relative difference)": f"{err_u:.3g}",
    }
