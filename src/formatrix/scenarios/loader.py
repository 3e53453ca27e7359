"""Scenario files: TOML documents (read with :mod:`tomllib`) turned into a validated
:class:`Scenario` that builds the closed loop and the simulation problem.

A scenario is data. Nothing in it is evaluated: numbers are TOML numbers, or strings of
the form ``"p/q"`` (read with :class:`fractions.Fraction`) where a rational is exact
(the paper's initial velocities 1/13, 1/70, ...). Angles are given in degrees
(``*_deg`` keys). Output file names are fixed by formatrix, so a scenario cannot
write anywhere.

``extends = "other"`` (a built-in name or a path relative to the file) merges this
file over another: tables merge key by key, every other value replaces.
"""

from __future__ import annotations

import copy
import fractions
import math
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ..agents import OmniRobot, PointMass
from ..closedloop import ClosedLoop
from ..controllers import FormationLaw, LeaderControl, OrientationControl, PositionControl
from ..couplings import BarrierSpring, CompositeCoupling, QuadraticSpring
from ..exceptions import FormatrixError, FormatrixTypeError, FormatrixValueError, ScenarioError, suggest
from ..graph import Graph, complete_graph, henneberg_graph, triangular_lattice
from ..references import ConstantReference, PaperPath, StackedReference, WaypointSpline
from ..simulation import Deployment, InitialState, Problem, SolverOptions, TopologyChange
from ..simulation.problem import check_topology_changes

__all__ = ["Scenario", "load_scenario", "list_scenarios", "scenario_from_dict", "SCHEMA"]

_ANY = object()

#: Largest team a scenario file may describe.
MAX_AGENTS = 1_000_000

# --------------------------------------------------------------------------------------
# Schema: for every table, the keys it may hold and what each must be. Kinds:
#   "number", "int", "str", "bool", "numbers" (number or list of numbers),
#   "matrix" (list of lists of numbers), "list", "table", or a tuple of allowed strings.
# --------------------------------------------------------------------------------------
SCHEMA = {
    "": {"name": "str", "description": "str", "extends": "str", "agents": "table", "initial": "table",
         "graph": "table", "shape": "table", "ecb": "table", "controller": "table", "orientation": "table",
         "simulation": "table", "outputs": "table", "events": "list", "deployment": "table"},
    "agents": {"names": "list", "count": "int", "model": ("omni", "point_mass"), "dimension": "int",
               "mass": "numbers", "base_mass": "numbers", "arm": "numbers", "wheel_radius": "numbers",
               "base_inertia": "numbers", "wheel_inertia": "numbers"},
    "initial": {"positions": _ANY, "velocities": "matrix", "angles_deg": "numbers",
                "angular_velocities": "numbers", "zt": "numbers"},
    "initial.positions": {"from_shape": "bool", "scale": "number", "rotation_deg": "number", "offset": "numbers",
                          "noise": "number", "seed": "int"},
    "graph": {"edges": "list", "generator": ("complete", "lattice", "henneberg"), "seed": "int"},
    "shape": {"positions": "matrix", "generator": ("lattice",), "rows": "int", "cols": "int", "spacing": "number"},
    "ecb": {"hamiltonian": ("barrier", "quadratic"), "mu": "numbers", "stiffness": "numbers",
            "damping": "numbers", "z_star": _ANY, "law": ("static", "dynamic"), "override": "list"},
    "ecb.override": {"edges": "list", "hamiltonian": ("barrier", "quadratic"), "mu": "numbers",
                     "stiffness": "numbers", "z_star": "numbers"},
    "controller": {"type": ("leader", "position", "none"), "leader": "table", "position": "table"},
    "controller.leader": {"agent": _ANY, "neighbour": _ANY, "KPa": _ANY, "KIa": _ANY, "angle_deg": "number",
                          "reference": "table", "check_target": "bool"},
    "controller.position": {"KPs": _ANY, "KDs": _ANY, "rho": "number", "eps": "number", "P": "number",
                            "reference": "table", "frame_angle_deg": "number"},
    "reference": {"type": ("paper_path", "constant", "waypoints"), "start": "numbers", "displacement": "numbers",
                  "amplitude": "number", "duration": "number", "value": "numbers", "times": "numbers",
                  "points": "matrix"},
    "orientation": {"KP": "numbers", "KD": "numbers", "target_deg": "numbers", "wrap": "bool"},
    "simulation": {"t_end": "number", "method": ("DOP853", "RK45", "RK23", "Radau", "BDF", "LSODA", "discrete-gradient"),
                   "rtol": "number", "atol": "number", "max_step": "number", "output_dt": "number",
                   "collision_distance": "number", "near_distance": "number"},
    "outputs": {"snapshots": "numbers", "figures": "bool", "animation": "bool", "animation_fps": "int"},
    "deployment": {"rate": "number", "delay": "number", "noise_position": "number", "noise_velocity": "number",
                   "noise_angle_deg": "number", "loss": "number", "saturation": "number", "seed": "int"},
    "events": {"at": "number", "remove_edges": "list", "add_edges": "list", "fail_agents": "list",
               "on_loss": ("stop", "continue"), "sensing_range": "number"},
}


class _ctx:
    """Re-raise a lower-layer error with the scenario section that caused it.

    Generic value / type errors become ScenarioError; specific ones (GraphError,
    RigidityError, DegenerateConfigurationError) keep their type.
    """

    def __init__(self, where):
        self.where = where

    def __enter__(self):
        return self

    def __exit__(self, et, exc, tb):
        if exc is None or isinstance(exc, ScenarioError) or not isinstance(exc, FormatrixError):
            return False
        cls = type(exc) if type(exc) not in (FormatrixValueError, FormatrixTypeError) else ScenarioError
        raise cls(f"{self.where}: {exc}") from None


def _num(value, where):
    """A TOML number, or a 'p/q' string, as float."""
    if isinstance(value, bool):
        raise ScenarioError(f"{where} must be a number, got the boolean {value}")
    if isinstance(value, (int, float)):
        v = float(value)
    elif isinstance(value, str):
        try:
            v = float(fractions.Fraction(value.strip()))
        except (ValueError, ZeroDivisionError):
            raise ScenarioError(f"{where} must be a number or a fraction like \"1/13\", got {value!r}") from None
        except OverflowError:
            raise ScenarioError(f"{where} must be finite, got {value!r}") from None
    else:
        raise ScenarioError(f"{where} must be a number, got {type(value).__name__} {value!r}")
    if not math.isfinite(v):
        raise ScenarioError(f"{where} must be finite, got {value!r}")
    return v


def _check_kind(value, kind, where):
    if kind is _ANY:
        return
    if isinstance(kind, tuple):
        if not isinstance(value, str) or value not in kind:
            raise ScenarioError(f"{where} must be one of {', '.join(repr(k) for k in kind)}, got {value!r}"
                                + (suggest(value, kind) if isinstance(value, str) else ""))
        return
    if kind == "number":
        _num(value, where)
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where} must be an integer, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str):
            raise ScenarioError(f"{where} must be a string, got {value!r}")
    elif kind == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(f"{where} must be true or false, got {value!r}")
    elif kind == "numbers":
        if isinstance(value, list):
            for i, v in enumerate(value):
                _num(v, f"{where}[{i}]")
        else:
            _num(value, where)
    elif kind == "matrix":
        if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
            raise ScenarioError(f"{where} must be a list of rows (a list of lists of numbers), got {_short(value)}")
        for i, row in enumerate(value):
            for j, v in enumerate(row):
                _num(v, f"{where}[{i}][{j}]")
    elif kind == "list":
        if not isinstance(value, list):
            raise ScenarioError(f"{where} must be a list, got {_short(value)}")
    elif kind == "table":
        if not isinstance(value, dict):
            raise ScenarioError(f"{where} must be a table, got {_short(value)}")


def _short(v):
    s = repr(v)
    return s if len(s) < 60 else s[:57] + "..."


def _check_table(table, schema_key, where):
    spec = SCHEMA[schema_key]
    for key, value in table.items():
        if key not in spec:
            raise ScenarioError(f"unknown key {where}{key!r}{suggest(key, spec)}; allowed here: {', '.join(sorted(spec))}")
        _check_kind(value, spec[key], f"{where}{key}")


def _validate_structure(doc):
    _check_table(doc, "", "")
    for sect in ("agents", "initial", "graph", "shape", "ecb", "controller", "orientation", "simulation", "outputs",
                 "deployment"):
        if sect in doc:
            _check_table(doc[sect], sect, f"[{sect}].")
    pos = doc.get("initial", {}).get("positions")
    if isinstance(pos, dict):
        _check_table(pos, "initial.positions", "[initial.positions].")
    elif pos is not None:
        _check_kind(pos, "matrix", "[initial].positions")
    for i, ov in enumerate(doc.get("ecb", {}).get("override", [])):
        if not isinstance(ov, dict):
            raise ScenarioError(f"[[ecb.override]] entry {i} must be a table, got {_short(ov)}")
        _check_table(ov, "ecb.override", f"[[ecb.override]][{i}].")
    events = doc.get("events", [])
    for i, ev in enumerate(events if isinstance(events, list) else []):
        if not isinstance(ev, dict):
            raise ScenarioError(f"[[events]] entry {i} must be a table, got {_short(ev)}")
        _check_table(ev, "events", f"[[events]][{i}].")
    ctl = doc.get("controller", {})
    for sub in ("leader", "position"):
        if sub in ctl:
            _check_table(ctl[sub], f"controller.{sub}", f"[controller.{sub}].")
            if "reference" in ctl[sub]:
                _check_table(ctl[sub]["reference"], "reference", f"[controller.{sub}.reference].")


# --------------------------------------------------------------------------------------
# Loading and merging
# --------------------------------------------------------------------------------------
def _builtin_dir():
    return resources.files("formatrix.scenarios")


def list_scenarios() -> dict[str, str]:
    """Built-in scenario names and their one-line descriptions.

    >>> "paper-leader" in list_scenarios()
    True
    """
    out = {}
    for entry in sorted(_builtin_dir().iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml") and not entry.name.startswith("_"):
            doc = tomllib.loads(entry.read_text(encoding="utf-8"))
            out[entry.name[:-5]] = str(doc.get("description", "")).strip().splitlines()[0] if doc.get("description") else ""
    return out


def _read(name_or_path, base_dir=None):
    """(document, source label, directory) for a built-in name or a file path."""
    text = None
    s = os.fspath(name_or_path)
    cand = s if os.path.isabs(s) or base_dir is None else os.path.join(base_dir, s)
    if os.path.isfile(cand):
        with open(cand, "rb") as fh:
            raw = fh.read()
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ScenarioError(f"{cand}: not a UTF-8 text file") from None
        label, folder = cand, os.path.dirname(os.path.abspath(cand))
    else:
        entry = _builtin_dir() / f"{s}.toml"
        if "/" not in s and os.sep not in s and entry.is_file():
            text, label, folder = entry.read_text(encoding="utf-8"), s, None
        else:
            names = list(list_scenarios())
            raise ScenarioError(f"no scenario {s!r}: not a file, and not a built-in scenario{suggest(s, names)}; "
                                f"built-ins: {', '.join(names)}")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{label}: invalid TOML: {exc}") from None
    return doc, label, folder


def _merge(base, over):
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _resolve(name_or_path, base_dir=None, chain=()):
    doc, label, folder = _read(name_or_path, base_dir)
    if label in chain:
        raise ScenarioError(f"{label}: `extends` makes a cycle: {' -> '.join(chain + (label,))}")
    if not isinstance(doc.get("extends", ""), str):
        raise ScenarioError(f"{label}: `extends` must be a scenario name or path, got {_short(doc['extends'])}")
    parent = doc.pop("extends", None)
    if parent:
        base, _ = _resolve(parent, folder, chain + (label,))
        base.pop("name", None)
        base.pop("description", None)
        doc = _merge(base, doc)
    return doc, label


# --------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------
def _arr(value, where):
    if isinstance(value, list):
        if value and isinstance(value[0], list):
            rows = [[_num(v, f"{where}[{i}][{j}]") for j, v in enumerate(r)] for i, r in enumerate(value)]
            if len({len(r) for r in rows}) > 1:
                raise ScenarioError(f"{where} must be a rectangular matrix, got rows of lengths {sorted({len(r) for r in rows})}")
            return np.array(rows, dtype=float)
        return np.array([_num(v, f"{where}[{i}]") for i, v in enumerate(value)], dtype=float)
    return np.array(_num(value, where))


def _per(value, where, count, default=None):
    if value is None:
        if default is None:
            raise ScenarioError(f"{where} is required")
        value = default
    a = _arr(value, where)
    if a.ndim == 0:
        return np.full(count, float(a))
    if a.shape != (count,):
        raise ScenarioError(f"{where} must be a number or a list of {count} numbers, got {a.size} values")
    return a


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario: its resolved configuration and the problem it defines.

    ``config`` is the merged document (after ``extends``), ``problem`` the
    :class:`~formatrix.simulation.Problem` ready for :func:`formatrix.simulate`.

    Parameters
    ----------
    name, description : str
        The scenario's name and one-line description.
    source : str
        Where it came from (file path or built-in name).
    config : dict
        The merged document (after ``extends`` and overrides).
    graph : Graph
        The communication graph.
    shape : (n, d) array [m] or None
        The target shape or VRS, if the scenario has one.
    problem : Problem
        The run it defines.
    """

    name: str
    description: str
    source: str
    config: dict
    graph: Graph
    shape: np.ndarray | None
    problem: Problem = field(repr=False)

    def to_problem(self) -> Problem:
        """The :class:`~formatrix.simulation.Problem` this scenario defines."""
        return self.problem

    @property
    def outputs(self) -> dict:
        """The ``[outputs]`` table with its defaults (snapshots, figures, animation, fps)."""
        o = {"snapshots": [], "figures": True, "animation": True, "animation_fps": 20}
        o.update(self.config.get("outputs", {}))
        return o


def _agent_index(ref, names, where):
    n = len(names)
    if isinstance(ref, bool):
        raise ScenarioError(f"{where} must name an agent, got {ref!r}")
    key = str(ref)
    if key in names:
        return names.index(key)
    if isinstance(ref, int) and names == [str(i) for i in range(n)] and 0 <= ref < n:
        return ref
    raise ScenarioError(f"{where} refers to agent {ref!r}, but the scenario has {n} agents "
                        f"({names[0]}..{names[-1]}){suggest(key, names)}")


def _build(doc, label):
    _validate_structure(doc)
    name = doc.get("name") or os.path.splitext(os.path.basename(label))[0]
    ag = doc.get("agents", {})
    ini = doc.get("initial", {})
    shp_t = doc.get("shape", {})

    # --- shape (desired formation / VRS, in the structure frame)
    shape = None
    if "positions" in shp_t and "generator" in shp_t:
        raise ScenarioError("[shape] gives both `positions` and `generator`; choose one")
    if "positions" in shp_t:
        shape = _arr(shp_t["positions"], "[shape].positions")
    elif shp_t.get("generator") == "lattice":
        for k in ("rows", "cols"):
            if k not in shp_t:
                raise ScenarioError(f"[shape].generator = 'lattice' needs `{k}`")
        rows, cols = shp_t["rows"], shp_t["cols"]
        if rows < 1 or cols < 1 or rows * cols < 2 or rows * cols > MAX_AGENTS:
            raise ScenarioError(f"[shape] lattice must have rows, cols >= 1 and 2..{MAX_AGENTS:,} agents, got {rows} x {cols}")
        spacing = _num(shp_t.get("spacing", 1.0), "[shape].spacing")
        if spacing <= 0:
            raise ScenarioError(f"[shape].spacing must be > 0 m, got {spacing}")
        _, shape = triangular_lattice(rows, cols, spacing=spacing)

    # --- agents: count and names
    n = None
    if "names" in ag:
        names = [str(x) for x in ag["names"]]
        if len(set(names)) != len(names):
            raise ScenarioError(f"[agents].names must be distinct, got {ag['names']}")
        n = len(names)
    if "count" in ag:
        if n is not None and ag["count"] != n:
            raise ScenarioError(f"[agents].count = {ag['count']} but [agents].names lists {n} agents")
        n = ag["count"]
    pos_cfg = ini.get("positions")
    if n is None:
        if isinstance(pos_cfg, list):
            n = len(pos_cfg)
        elif shape is not None:
            n = shape.shape[0]
        else:
            raise ScenarioError("the number of agents is unknown: give [agents].names, [agents].count or [initial].positions")
    if n < 2:
        raise ScenarioError(f"a formation needs at least 2 agents, got {n}")
    if n > MAX_AGENTS:
        raise ScenarioError(f"at most {MAX_AGENTS:,} agents are supported in a scenario file, got {n:,}")
    names = [str(x) for x in ag["names"]] if "names" in ag else [str(i) for i in range(n)]
    if shape is not None and shape.shape[0] != n:
        raise ScenarioError(f"[shape] has {shape.shape[0]} points but the scenario has {n} agents")

    model = ag.get("model", "point_mass")
    if model == "omni":
        for k in ("mass", "dimension"):
            if k in ag:
                raise ScenarioError(f"[agents].{k} does not apply to model 'omni' (give base_mass, arm, wheel_radius, base_inertia, wheel_inertia)")
        with _ctx("[agents]"):
            plant = OmniRobot(**{k: _per(ag.get(k), f"[agents].{k}", n) for k in
                                 ("base_mass", "arm", "wheel_radius", "base_inertia", "wheel_inertia")}, n=n)
        d = 2
    else:
        for k in ("base_mass", "arm", "wheel_radius", "base_inertia", "wheel_inertia"):
            if k in ag:
                raise ScenarioError(f"[agents].{k} applies to model 'omni' only; a point mass has `mass`")
        d = ag.get("dimension", shape.shape[1] if shape is not None else 2)
        if d < 1:
            raise ScenarioError(f"[agents].dimension must be >= 1, got {d}")
        masses = _per(ag.get("mass"), "[agents].mass", n)
        if np.any(masses <= 0):
            raise ScenarioError(f"[agents].mass must be > 0 kg, got {masses[np.argmax(masses <= 0)]}")
        with _ctx("[agents]"):
            plant = PointMass(masses=masses, n=n, d=d)
    if shape is not None and shape.shape[1] != d:
        raise ScenarioError(f"[shape] points have {shape.shape[1]} coordinates, the agents move in d = {d}")

    # --- graph
    gr = doc.get("graph", {})
    if "edges" in gr and "generator" in gr:
        raise ScenarioError("[graph] gives both `edges` and `generator`; choose one")
    gen = gr.get("generator")
    if gen == "complete":
        graph = complete_graph(n, names=names)
    elif gen == "lattice":
        sh = doc.get("shape", {})
        if sh.get("generator") != "lattice":
            raise ScenarioError("[graph].generator = 'lattice' needs [shape].generator = 'lattice' (rows, cols)")
        lat, _ = triangular_lattice(sh["rows"], sh["cols"])
        graph = Graph(n, lat.edges, names=names)
    elif gen == "henneberg":
        if "seed" not in gr:
            raise ScenarioError("[graph].generator = 'henneberg' needs an integer `seed`")
        graph = Graph(n, henneberg_graph(n, np.random.default_rng(gr["seed"])).edges, names=names)
    elif "edges" in gr:
        edges = []
        for k, e in enumerate(gr["edges"]):
            if not isinstance(e, list) or len(e) != 2:
                raise ScenarioError(f"[graph].edges[{k}] must be a pair [i, j], got {_short(e)}")
            edges.append((_agent_index(e[0], names, f"[graph].edges[{k}][0]"),
                          _agent_index(e[1], names, f"[graph].edges[{k}][1]")))
        with _ctx("[graph]"):
            graph = Graph(n, np.array(edges, dtype=np.int64).reshape(-1, 2), names=names)
    else:
        raise ScenarioError("[graph] needs `edges` (a list of [i, j] pairs) or `generator` ('complete', 'lattice', 'henneberg')")
    m = graph.m

    # --- ECBs
    ecb = doc.get("ecb", {})
    zs_cfg = ecb.get("z_star")
    if zs_cfg is None or zs_cfg == "shape":
        if shape is None:
            raise ScenarioError("[ecb].z_star is missing and there is no [shape] to take the distances from")
        z_star = np.linalg.norm(shape[graph.edges[:, 1]] - shape[graph.edges[:, 0]], axis=1)
        if np.any(z_star == 0):
            k = int(np.argmax(z_star == 0))
            raise ScenarioError(f"[shape]: agents {names[graph.edges[k, 0]]} and {names[graph.edges[k, 1]]} coincide, so edge {k} has z* = 0")
    elif isinstance(zs_cfg, str):
        raise ScenarioError(f"[ecb].z_star must be a number, a list of {m} numbers or \"shape\", got {zs_cfg!r}")
    else:
        z_star = _per(zs_cfg, "[ecb].z_star", m)
    if np.any(z_star <= 0):
        k = int(np.argmax(z_star <= 0))
        raise ScenarioError(f"[ecb].z_star must be > 0 m, got {z_star[k]} for edge {k}")

    def make(kind, table, idx, where):
        with _ctx(where):
            return _make(kind, table, idx, where)

    def _make(kind, table, idx, where):
        zs = z_star[idx] if "z_star" not in table or table is ecb else _per(table["z_star"], f"{where}.z_star", idx.size)
        if kind == "barrier":
            if "stiffness" in table and table is not ecb:
                raise ScenarioError(f"{where}: `stiffness` belongs to the 'quadratic' Hamiltonian; the barrier has `mu`")
            return BarrierSpring(z_star=zs, mu=_per(table.get("mu"), f"{where}.mu", idx.size), m=idx.size)
        if "mu" in table and table is not ecb:
            raise ScenarioError(f"{where}: `mu` belongs to the 'barrier' Hamiltonian; the quadratic spring has `stiffness`")
        return QuadraticSpring(z_star=zs, k=_per(table.get("stiffness"), f"{where}.stiffness", idx.size), m=idx.size)

    hamiltonian = ecb.get("hamiltonian", "barrier")
    all_idx = np.arange(m)
    overrides = ecb.get("override", [])
    if not overrides:
        coupling = make(hamiltonian, ecb, all_idx, "[ecb]")
    else:
        owner = np.full(m, -1)
        parts = []
        keyset = {tuple(sorted(e)): k for k, e in enumerate(graph.edges.tolist())}
        for o, ov in enumerate(overrides):
            where = f"[[ecb.override]][{o}]"
            idx = []
            for q, e in enumerate(ov.get("edges", [])):
                if not isinstance(e, list) or len(e) != 2:
                    raise ScenarioError(f"{where}.edges[{q}] must be a pair [i, j], got {_short(e)}")
                a = _agent_index(e[0], names, f"{where}.edges[{q}][0]")
                b = _agent_index(e[1], names, f"{where}.edges[{q}][1]")
                if tuple(sorted((a, b))) not in keyset:
                    raise ScenarioError(f"{where}.edges[{q}] = [{e[0]}, {e[1]}] is not an edge of the graph")
                idx.append(keyset[tuple(sorted((a, b)))])
            idx = np.array(idx, dtype=np.int64)
            if idx.size == 0:
                raise ScenarioError(f"{where} needs a non-empty `edges` list")
            if np.any(owner[idx] >= 0):
                raise ScenarioError(f"{where}: an edge is overridden twice")
            owner[idx] = o
            kind_o = ov.get("hamiltonian", hamiltonian)
            param = "mu" if kind_o == "barrier" else "stiffness"
            merged = {param: ecb[param]} if kind_o == hamiltonian and param in ecb and np.ndim(ecb[param]) == 0 else {}
            merged.update(ov)
            parts.append((idx, make(kind_o, merged, idx, where)))
        rest = np.flatnonzero(owner < 0)
        if rest.size:
            # the edges no override names keep [ecb]'s Hamiltonian, parameters and z* (restricted to them)
            param = "mu" if hamiltonian == "barrier" else "stiffness"
            base = {}
            if param in ecb:
                value = _per(ecb[param], f"[ecb].{param}", m)
                base[param] = value[rest].tolist()
            parts.append((rest, make(hamiltonian, base, rest, "[ecb]")))
        coupling = CompositeCoupling(m=m, parts=parts)
    if shape is not None:
        # every z* (from [ecb] or an override) must agree with the distances in [shape]
        zs_shape = np.linalg.norm(shape[graph.edges[:, 1]] - shape[graph.edges[:, 0]], axis=1)
        bad = np.flatnonzero(np.abs(zs_shape - coupling.z_star) > 1e-9 * np.maximum(1.0, zs_shape))
        if bad.size:
            k = int(bad[0])
            raise ScenarioError(
                f"[ecb].z_star contradicts [shape]: edge ({names[graph.edges[k, 0]]}, {names[graph.edges[k, 1]]}) "
                f"has z* = {coupling.z_star[k]:.6g} m but the shape puts the agents {zs_shape[k]:.6g} m apart "
                "(drop z_star or set it to \"shape\")")
    damping = _per(ecb.get("damping"), "[ecb].damping", m)
    law = ecb.get("law", "static")
    with _ctx("[ecb]"):
        formation = FormationLaw(graph=graph, coupling=coupling, damping=damping, dynamic=(law == "dynamic"))

    # --- initial state
    if pos_cfg is None:
        raise ScenarioError("[initial].positions is required (a list of rows, or a table with from_shape = true)")
    if isinstance(pos_cfg, dict):
        if not pos_cfg.get("from_shape", False) or shape is None:
            raise ScenarioError("[initial.positions] as a table needs from_shape = true and a [shape]")
        rng = np.random.default_rng(pos_cfg.get("seed", 0))
        sc = _num(pos_cfg.get("scale", 1.0), "[initial.positions].scale")
        th = math.radians(_num(pos_cfg.get("rotation_deg", 0.0), "[initial.positions].rotation_deg"))
        c, s = math.cos(th), math.sin(th)
        base = shape * sc
        if d == 2:
            base = base @ np.array([[c, s], [-s, c]])
        off = _per(pos_cfg.get("offset", 0.0), "[initial.positions].offset", d)
        noise = _num(pos_cfg.get("noise", 0.0), "[initial.positions].noise")
        if noise < 0:
            raise ScenarioError(f"[initial.positions].noise must be >= 0 m, got {noise}")
        positions = base + off + noise * rng.standard_normal(base.shape)
    else:
        positions = _arr(pos_cfg, "[initial].positions")
    if positions.shape != (n, d):
        raise ScenarioError(f"[initial].positions must have {n} rows of {d} coordinates, got shape {positions.shape}")
    velocities = _arr(ini["velocities"], "[initial].velocities") if "velocities" in ini else np.zeros((n, d))
    if velocities.shape != (n, d):
        raise ScenarioError(f"[initial].velocities must have {n} rows of {d} coordinates, got shape {velocities.shape}")
    angles = w0 = None
    if plant.rigid_body:
        angles = np.radians(_per(ini.get("angles_deg"), "[initial].angles_deg", n, default=0.0))
        w0 = _per(ini.get("angular_velocities"), "[initial].angular_velocities", n, default=0.0)
    elif "angles_deg" in ini or "angular_velocities" in ini:
        raise ScenarioError("[initial].angles_deg / angular_velocities need rigid-body robots ([agents].model = 'omni')")
    zt0 = None
    if "zt" in ini:
        if law != "dynamic":
            raise ScenarioError("[initial].zt is the controller state of the dynamic law; set [ecb].law = 'dynamic'")
        zt0 = _per(ini["zt"], "[initial].zt", m)

    # --- orientation
    orientation = None
    ori = doc.get("orientation", {})
    if plant.rigid_body:
        tgt = np.radians(_per(ori.get("target_deg"), "[orientation].target_deg", n, default=0.0))
        ref = ConstantReference(value=tgt)
        with _ctx("[orientation]"):
            orientation = OrientationControl(inertia=plant.rotational_inertia,
                                             KP=_per(ori.get("KP"), "[orientation].KP", n),
                                             KD=_per(ori.get("KD"), "[orientation].KD", n), reference=ref,
                                             wrap=ori.get("wrap", True))
    elif ori:
        raise ScenarioError("[orientation] needs rigid-body robots ([agents].model = 'omni')")

    # --- external controller
    ctl = doc.get("controller", {})
    kind = ctl.get("type", "none")
    for other in ("leader", "position"):
        if other in ctl and other != kind:
            raise ScenarioError(f"[controller.{other}] is given but [controller].type = {kind!r}")
    external = None

    def reference(table, where, size):
        t = table.get("type")
        if t is None:
            raise ScenarioError(f"{where}.type is required ('paper_path', 'constant', 'waypoints')")
        keys = {"paper_path": {"start", "displacement", "amplitude", "duration"}, "constant": {"value"},
                "waypoints": {"times", "points"}}[t]
        extra = set(table) - keys - {"type"}
        if extra:
            k = sorted(extra)[0]
            raise ScenarioError(f"{where}.{k} does not apply to a {t!r} reference{suggest(k, keys)}; it takes {', '.join(sorted(keys))}")
        if t == "paper_path":
            kw = {}
            for k in ("start", "displacement"):
                if k in table:
                    kw[k] = tuple(_per(table[k], f"{where}.{k}", 2))
            for k in ("amplitude", "duration"):
                if k in table:
                    kw[k] = _num(table[k], f"{where}.{k}")
            if kw.get("duration", 1.0) <= 0:
                raise ScenarioError(f"{where}.duration must be > 0 s, got {kw['duration']}")
            ref = PaperPath(**kw)
        elif t == "constant":
            ref = ConstantReference(value=_per(table.get("value"), f"{where}.value", size))
        else:
            if "times" not in table or "points" not in table:
                raise ScenarioError(f"{where}: a 'waypoints' reference needs `times` and `points`")
            ref = WaypointSpline(times=_arr(table["times"], f"{where}.times"),
                                 points=_arr(table["points"], f"{where}.points"))
        if ref.size != size:
            raise ScenarioError(f"{where} must have {size} components, got {ref.size}")
        return ref

    if kind == "leader":
        lt = ctl.get("leader")
        if lt is None:
            raise ScenarioError("[controller].type = 'leader' needs a [controller.leader] table")
        for k in ("agent", "neighbour", "KPa", "KIa", "angle_deg", "reference"):
            if k not in lt:
                raise ScenarioError(f"[controller.leader].{k} is required")
        L = _agent_index(lt["agent"], names, "[controller.leader].agent")
        j = _agent_index(lt["neighbour"], names, "[controller.leader].neighbour")
        ref = StackedReference(parts=(
            reference(lt["reference"], "[controller.leader.reference]", 2),
            ConstantReference(value=[math.radians(_num(lt["angle_deg"], "[controller.leader].angle_deg"))])))
        target = None
        if lt.get("check_target", True) and shape is not None:
            target = shape
        with _ctx("[controller.leader]"):
            external = LeaderControl(graph=graph, leader=L, neighbour=j,
                                     KPa=_gain(lt["KPa"], "[controller.leader].KPa"),
                                     KIa=_gain(lt["KIa"], "[controller.leader].KIa"), reference=ref, target=target)
    elif kind == "position":
        pt = ctl.get("position")
        if pt is None:
            raise ScenarioError("[controller].type = 'position' needs a [controller.position] table")
        if shape is None:
            raise ScenarioError("position control needs the VRS: give [shape].positions")
        if d != 2:
            raise ScenarioError(f"position control is planar; the agents move in d = {d}")
        for k in ("KPs", "KDs", "reference"):
            if k not in pt:
                raise ScenarioError(f"[controller.position].{k} is required")
        fa = pt.get("frame_angle_deg")
        with _ctx("[controller.position]"):
            external = PositionControl(
                shape=shape, masses=plant.translational_mass,
                frame_position=reference(pt["reference"], "[controller.position.reference]", 2),
                KPs=_gain(pt["KPs"], "[controller.position].KPs"), KDs=_gain(pt["KDs"], "[controller.position].KDs"),
                rho=_num(pt.get("rho", 0.0), "[controller.position].rho"), eps=_num(pt.get("eps", 0.0), "[controller.position].eps"),
                frame_angle=None if fa is None else ConstantReference(
                    value=[math.radians(_num(fa, "[controller.position].frame_angle_deg"))]),
                P=None if "P" not in pt else _num(pt["P"], "[controller.position].P"))

    with _ctx("scenario"):
        cl = ClosedLoop(plant=plant, formation=formation, external=external, orientation=orientation)

    sim = doc.get("simulation", {})
    if "t_end" not in sim:
        raise ScenarioError("[simulation].t_end is required (the horizon, in s)")
    sk = {k: (_num(sim[k], f"[simulation].{k}") if k != "method" else sim[k])
          for k in ("method", "rtol", "atol", "max_step", "output_dt") if k in sim}
    with _ctx("[simulation]"):
        solver = SolverOptions(**sk)
    outs = doc.get("outputs", {})
    snaps = tuple(float(x) for x in np.atleast_1d(_arr(outs.get("snapshots", []), "[outputs].snapshots"))) if outs.get("snapshots") else ()
    deployment = None
    if "deployment" in doc:
        dt = doc["deployment"]
        if "rate" not in dt:
            raise ScenarioError("[deployment] needs `rate`, the controller's sample rate [Hz]")
        with _ctx("[deployment]"):
            deployment = Deployment(**{k: (int(v) if k == "seed" else _num(v, f"[deployment].{k}")) for k, v in dt.items()})
    changes = _parse_events(doc.get("events", []), names, graph, shape)
    with _ctx("[[events]]"):
        check_topology_changes(graph, changes)
    with _ctx("[simulation]"):
        problem = Problem(closed_loop=cl, topology_changes=changes, deployment=deployment, initial=InitialState(positions=positions, velocities=velocities, angles=angles,
                                                               angular_velocities=w0, zt=zt0),
                          t_end=_num(sim["t_end"], "[simulation].t_end"), solver=solver,
                          collision_distance=_num(sim.get("collision_distance", 0.05), "[simulation].collision_distance"),
                          near_distance=None if "near_distance" not in sim else _num(sim["near_distance"], "[simulation].near_distance"),
                          snapshot_times=snaps, name=name, config=doc)
    with _ctx("[initial]"):
        problem.y0()  # validates the initial state now (coincident agents, shapes)
    return Scenario(name=name, description=str(doc.get("description", "")).strip(), source=label, config=doc,
                    graph=graph, shape=shape, problem=problem)


def _parse_events(events, names, graph, shape):
    """``[[events]]``: topology changes during the run (:class:`~formatrix.TopologyChange`)."""
    out = []
    for i, ev in enumerate(events):
        where = f"[[events]][{i}]"
        if "at" not in ev:
            raise ScenarioError(f"{where} needs `at`, the time of the change [s]")
        at = _num(ev["at"], f"{where}.at")

        def pairs(key):
            val = ev.get(key, [])
            if not all(isinstance(p, list) and len(p) == 2 for p in val):
                raise ScenarioError(f"{where}.{key} must be a list of agent pairs like [[\"1\", \"2\"]], got {_short(val)}")
            return [(_agent_index(a, names, f"{where}.{key}"), _agent_index(b, names, f"{where}.{key}")) for a, b in val]

        remove, add = pairs("remove_edges"), pairs("add_edges")
        fail = [_agent_index(a, names, f"{where}.fail_agents") for a in ev.get("fail_agents", [])]
        if add and shape is None:
            raise ScenarioError(f"{where}.add_edges needs a [shape] to take the added edges' rest lengths from")
        z_add = [float(np.linalg.norm(shape[b] - shape[a])) for a, b in add]
        rng = _num(ev["sensing_range"], f"{where}.sensing_range") if "sensing_range" in ev else math.inf
        with _ctx(where):
            out.append(TopologyChange(at=at, remove_edges=remove, add_edges=add, add_z_star=z_add, fail_agents=fail,
                                      on_loss=ev.get("on_loss", "stop"), sensing_range=rng))
    return tuple(out)


def _gain(value, where):
    if isinstance(value, list):
        return _arr(value, where)
    return _num(value, where)


def scenario_from_dict(doc: dict, *, label: str = "<dict>") -> Scenario:
    """Validate and build a scenario from an already-parsed document (no ``extends``)."""
    if not isinstance(doc, dict):
        raise ScenarioError(f"{label}: a scenario must be a table, got {type(doc).__name__}")
    doc = copy.deepcopy(doc)
    if "extends" in doc:
        parent = doc.pop("extends")
        if not isinstance(parent, str):
            raise ScenarioError(f"{label}: `extends` must be a scenario name or path")
        base, _ = _resolve(parent)
        base.pop("name", None)
        base.pop("description", None)
        doc = _merge(base, doc)
    return _wrap(doc, label)


def _wrap(doc, label):
    try:
        return _build(doc, label)
    except ScenarioError as exc:
        msg = str(exc)
        raise ScenarioError(msg if msg.startswith(label) else f"{label}: {msg}") from None
    except FormatrixError as exc:
        raise type(exc)(f"{label}: {exc}") from None


def load_scenario(name_or_path, overrides: dict | None = None) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path, validated.

    ``overrides`` is merged over the file (same rules as ``extends``).

    Parameters
    ----------
    name_or_path : str or path
        A built-in scenario's name (:func:`list_scenarios`) or a TOML file.
    overrides : dict, optional
        Tables and keys merged over the file.

    >>> sc = load_scenario("paper-leader")
    >>> sc.graph.n, sc.graph.m, sc.problem.t_end
    (6, 9, 80.0)
    """
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ScenarioError(f"load_scenario() needs a scenario name or a path, got {type(name_or_path).__name__}")
    if overrides is not None and not isinstance(overrides, dict):
        raise ScenarioError(f"`overrides` must be a dict of tables (like a scenario file), got {type(overrides).__name__}")
    doc, label = _resolve(name_or_path)
    if overrides:
        doc = _merge(doc, overrides)
    return _wrap(doc, label)
