"""Runs whose graph changes: edges removed or added, agents failing, at given times.

The run is integrated segment by segment (the numpy engine's loop, :func:`.solvers._integrate`);
at each change the graph and the laws are rebuilt (:meth:`ClosedLoop.with_topology
<formatrix.ClosedLoop.with_topology>`: the formation law on the new edges, leader control on the
new graph), the rigidity the controller needs is re-checked on the agents still in the team
(:data:`formatrix.rigidity.NEEDS`) and a smallest repair is computed among the pairs within the
change's sensing range (:func:`formatrix.rigidity_repair`). If the change breaks what the
controller needs, the run stops with status ``topology`` (``on_loss = "stop"``, the default) or
goes on with the laws built without their hypotheses (``on_loss = "continue"``). Every change is
listed in ``Result.topology_changes`` and among the events.
"""

from __future__ import annotations

import time as _time

import numpy as np

from ..exceptions import FormatrixError
from ..graph import Graph
from ..rigidity import NEEDS, rigidity_repair
from .problem import Problem
from .result import Result

__all__ = ["simulate_with_changes", "apply_change"]


def _key(a, b):
    return (min(a, b), max(a, b))


def apply_change(closed_loop, change, positions, union):
    """The closed loop after ``change`` at ``positions`` (n, d) [m], and the record of it.

    ``union`` (list of edge pairs, extended in place) is every edge the run has had; returns
    ``(new_closed_loop or None, record, edge_index into union, broken)``. The change has been
    checked against the graph (:func:`.problem.check_topology_changes`, when the Problem was made)."""
    cl = closed_loop
    g = cl.graph
    label = g.label
    failed = set(cl.stopped) | set(change.fail_agents)
    gone = {_key(a, b) for a, b in change.remove_edges}
    kept = [(k, (a, b)) for k, (a, b) in enumerate(g.edges.tolist())
            if _key(a, b) not in gone and a not in failed and b not in failed]
    edges = [e for _, e in kept] + [tuple(e) for e in change.add_edges]
    keep = np.array([k for k, _ in kept] + [-1] * len(change.add_edges), dtype=np.int64)
    z_new = np.concatenate([np.zeros(len(kept)), np.asarray(change.add_z_star, dtype=float)])
    active = [i for i in range(g.n) if i not in failed]
    needed = NEEDS[cl.kind]
    rep = rigidity_repair(positions, edges, active=active, needed=needed, sensing_range=change.sensing_range,
                          exclude=change.remove_edges)
    broken = not rep["ok"]
    reason = rep["reason"]
    if cl.kind == "leader" and failed & {cl.external.leader, cl.external.neighbour}:
        broken, reason = True, "the leader or its neighbour failed"
    elif cl.kind == "leader" and cl.external.third is not None and cl.external.third in failed:
        broken, reason = True, "the third agent of leader control in space failed"
    graph = Graph(g.n, np.array(edges, dtype=np.int64), names=g.names, allow_disconnected=True)
    new = None
    if not broken:
        try:
            new = cl.with_topology(graph, keep, z_new, stopped=change.fail_agents)
        except FormatrixError as exc:
            broken, reason = True, str(exc)
    if broken and change.on_loss == "continue":
        new = cl.with_topology(graph, keep, z_new, stopped=change.fail_agents, require_rigidity=False)
    for e in edges:
        if _key(*e) not in {_key(*u) for u in union}:
            union.append(tuple(e))
    index = {_key(*u): k for k, u in enumerate(union)}
    edge_index = np.array([index[_key(*e)] for e in edges], dtype=np.int64)
    parts = ([f"remove {', '.join(f'({label(a)}, {label(b)})' for a, b in change.remove_edges)}"] if change.remove_edges else []) \
        + ([f"add {', '.join(f'({label(a)}, {label(b)})' for a, b in change.add_edges)}"] if change.add_edges else []) \
        + ([f"fail {', '.join(label(i) for i in change.fail_agents)}"] if change.fail_agents else [])
    record = {"time": float(change.at), "change": "; ".join(parts), "needed": needed, "rigid": rep["rigid"],
              "minimally_rigid": rep["minimally_rigid"], "ok": not broken,
              "repair": None if rep["repair"] is None else [[label(a), label(b)] for a, b in rep["repair"]],
              "reason": reason, "on_loss": change.on_loss}
    return new, record, edge_index, broken


def simulate_with_changes(problem: Problem, progress=None, choice=None) -> Result:
    """The numpy engine over a run with topology changes (see the module docstring)."""
    import dataclasses

    from .solvers import _begin, _integrate, _stats

    cl = problem.closed_loop
    lay = cl.layout
    y, t_end, grid, prog, counters, wall0 = _begin(problem, progress, static_law_for="topology changes")
    counters.update(choice or {})
    union = [tuple(e) for e in cl.graph.edges.tolist()]
    edge_index = np.arange(cl.graph.m)
    ts, ys, segments, records = [0.0], [y.copy()], [], []
    status, message, solver = "success", "the run reached t_end", None
    t0 = 0.0
    stops = [c.at for c in problem.topology_changes] + [t_end]
    for k, t1 in enumerate(stops):
        seg = dataclasses.replace(problem, closed_loop=cl, topology_changes=())
        start = len(ts) - 1
        inside = grid[(grid > t0) & (grid <= t1)]
        if t1 < t_end and (inside.size == 0 or inside[-1] != t1):
            inside = np.append(inside, t1)       # every change is a sample
        new_t, new_y, status, message, solver = _integrate(seg, y, t0, t1, inside, prog, counters)
        ts += new_t
        ys += new_y
        segments.append((slice(start, len(ts)), cl, edge_index))
        if status != "success" or t1 >= t_end:
            break
        change = problem.topology_changes[k]
        y = np.array(ys[-1], dtype=float)
        r = lay.unpack(y)[0]
        new, record, edge_index, broken = apply_change(cl, change, np.asarray(r), union)
        records.append(record)
        if new is None:
            status = "topology"
            message = (f"the topology change at t = {change.at:g} s ({record['change']}) broke what "
                       f"{cl.kind} control needs ({record['needed'] or 'nothing'}): {record['reason']}")
            break
        # failed agents stop where they are
        if change.fail_agents:
            n, d = lay.n, lay.d
            for i in change.fail_agents:
                y[n * d + d * i:n * d + d * (i + 1)] = 0.0
                if lay.rigid:
                    o, k = 2 * n * d + n * lay.attitude_size, lay.rate_size
                    y[o + k * i:o + k * (i + 1)] = 0.0
        # the sample at the change shows the state the next segment starts from
        ys[-1] = y.copy()
        cl, t0 = new, t1
    prog(ts[-1], final=True)
    stats = _stats(problem, counters, solver, _time.perf_counter() - wall0)
    g = problem.closed_loop.graph
    union_graph = Graph(g.n, np.array(union, dtype=np.int64), names=g.names, allow_disconnected=True)
    return Result.from_run(problem, np.array(ts), np.array(ys), status, message, stats, segments=segments,
                           graph=union_graph, topology_changes=records)
