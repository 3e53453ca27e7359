"""Scenario files: TOML documents (read with :mod:`tomllib`) turned into a validated
:class:`Scenario` that builds the closed loop and the simulation problem.

A scenario is data. Nothing in it is evaluated: numbers are TOML numbers, or strings of
the form ``"p/q"`` (read with :class:`fractions.Fraction`) where a rational is exact
(the paper's initial velocities 1/13, 1/70, ...). Angles are given in degrees
(``*_deg`` keys). Output file names are fixed by formatrix, so a scenario cannot
write anywhere.

``extends = "other"`` (a built-in name or a path relative to the file) merges this
file over another: tables merge key by key, every other value replaces.

Loading runs in three steps: this module reads the file and resolves ``extends``;
:func:`formatrix.scenarios.schema.parse` checks the document's structure and reads it into
typed configuration (:class:`~formatrix.scenarios.schema.ScenarioConfig`, one dataclass per
section); :func:`formatrix.scenarios.build.build` makes the model from that configuration,
one function per section, leaving the physical checks to the constructors.
"""

from __future__ import annotations

import copy
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ..exceptions import FormatrixError, ScenarioError, suggest
from ..graph import Graph
from ..simulation import Problem
from .build import build
from .schema import SCHEMA, ScenarioConfig, _short, parse

__all__ = ["Scenario", "load_scenario", "list_scenarios", "scenario_from_dict", "SCHEMA"]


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
    unset = doc.pop("unset", [])
    if unset and not parent:
        raise ScenarioError(f"{label}: `unset` removes keys inherited through `extends`, and there is no `extends`")
    if parent:
        base, _ = _resolve(parent, folder, chain + (label,))
        base.pop("name", None)
        base.pop("description", None)
        _unset(base, unset, label)
        doc = _merge(base, doc)
    return doc, label


def _unset(doc, paths, label):
    """Remove inherited keys: ``unset = ["agents.base_mass", "controller.leader.angle_deg"]``."""
    if not isinstance(paths, list) or not all(isinstance(p, str) and p for p in paths):
        raise ScenarioError(f"{label}: `unset` must be a list of key paths like \"agents.base_mass\", got {_short(paths)}")
    for path in paths:
        *tables, key = path.split(".")
        t = doc
        for name in tables:
            t = t.get(name) if isinstance(t, dict) else None
        if not isinstance(t, dict) or key not in t:
            raise ScenarioError(f"{label}: `unset` names {path!r}, which the extended scenario does not have")
        del t[key]


def parse_assignment(text: str) -> dict:
    """``"ecb.mu=12"`` -> ``{"ecb": {"mu": 12}}``: a scenario key path and a TOML value (a bare word
    that is not TOML is taken as a string), for ``--set`` on the command line.

    >>> parse_assignment("controller.leader.KPa=[10, 10, 5]")
    {'controller': {'leader': {'KPa': [10, 10, 5]}}}
    >>> parse_assignment("simulation.method=RK45")
    {'simulation': {'method': 'RK45'}}
    """
    if "=" not in text:
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE with KEY a scenario key path like ecb.mu")
    key, _, value = text.partition("=")
    parts = key.strip().split(".")
    if not all(parts) or len(parts) < 2:
        raise ScenarioError(f"--set {text!r}: KEY must be a path like section.key (e.g. ecb.mu), got {key.strip()!r}")
    try:
        val = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = value.strip()
    out = cur = {}
    for name in parts[:-1]:
        cur = cur.setdefault(name, {})
    cur[parts[-1]] = val
    return out


#: The random parts of a scenario and the key that seeds each (``--seed`` sets those the scenario has).
SEED_KEYS = {"graph.seed": "the Henneberg graph generator ([graph].generator = 'henneberg')",
             "initial.positions.seed": "the noise of initial positions drawn from the shape ([initial.positions].noise)",
             "deployment.seed": "the sampled controller's measurement noise and packet losses ([deployment])"}


def seed_overrides(doc: dict, seed: int) -> dict:
    """The overrides that give every random part of the resolved document ``doc`` the seed ``seed``
    (``formatrix run --seed``): ``graph.seed`` of a Henneberg graph, ``initial.positions.seed`` of
    positions drawn from the shape, ``deployment.seed`` of a sampled-data controller
    (:data:`SEED_KEYS`); empty when the scenario has nothing random.

    >>> seed_overrides({"graph": {"generator": "henneberg", "seed": 1}, "deployment": {"rate": 50}}, 7)
    {'graph': {'seed': 7}, 'deployment': {'seed': 7}}
    >>> seed_overrides({"graph": {"edges": [[1, 2]]}}, 7)
    {}
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"--seed must be an integer >= 0, got {seed!r}")
    out = {}
    if doc.get("graph", {}).get("generator") == "henneberg":
        out["graph"] = {"seed": seed}
    if isinstance(doc.get("initial", {}).get("positions"), dict):
        out["initial"] = {"positions": {"seed": seed}}
    if isinstance(doc.get("deployment"), dict):
        out["deployment"] = {"seed": seed}
    return out


def merge_overrides(*docs) -> dict:
    """Several override documents merged in order (later ones win)."""
    out = {}
    for d in docs:
        out = _merge(out, d)
    return out


def _plain(obj):
    """Numbers and containers TOML can hold (numpy scalars become Python ones)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated scenario: its resolved configuration and the problem it defines.

    ``config`` is the merged document (after ``extends``), ``typed_config`` the same document
    parsed (:class:`~formatrix.scenarios.schema.ScenarioConfig`: one frozen dataclass per
    section, numbers as floats, None where the constructor's default applies), ``problem`` the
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
    typed_config : ScenarioConfig
        ``config`` parsed and checked, one dataclass per section.

    >>> sc = load_scenario("paper-position")
    >>> sc.typed_config.controller.position.rho, sc.typed_config.agents.model
    (50.0, 'omni')
    """

    name: str
    description: str
    source: str
    config: dict
    graph: Graph
    shape: np.ndarray | None
    problem: Problem = field(repr=False)
    typed_config: ScenarioConfig = field(repr=False)

    def to_problem(self) -> Problem:
        """The :class:`~formatrix.simulation.Problem` this scenario defines."""
        return self.problem

    def to_document(self) -> dict:
        """The fully resolved scenario as a document that loads back to the same scenario: the merged
        configuration with every generated or defaulted value written out (edges by agent name, the
        shape, the initial state, the solver and output options), no ``extends``."""
        import copy as _copy
        import math as _math

        doc = _copy.deepcopy(self.config)
        doc.pop("extends", None)
        doc.pop("unset", None)
        doc["name"], doc["description"] = self.name, self.description
        g = self.graph
        names = [g.label(i) for i in range(g.n)]
        doc.setdefault("agents", {})["names"] = names
        doc["agents"].pop("count", None)
        doc["graph"] = {"edges": [[names[int(a)], names[int(b)]] for a, b in g.edges]}
        if self.shape is not None:
            doc["shape"] = {"positions": np.asarray(self.shape, dtype=float).tolist()}
        pr = self.problem
        ini = pr.initial
        init = {"positions": np.asarray(ini.positions, dtype=float).tolist(),
                "velocities": np.asarray(ini.velocities, dtype=float).tolist()}
        if pr.closed_loop.layout.attitude:
            # quadrotors: the file's own Euler angles and rates (a quaternion written back as angles
            # would not load back bit for bit); absent ones default to level and at rest again
            for key in ("attitude_deg", "body_rates"):
                if key in self.config.get("initial", {}):
                    init[key] = self.config["initial"][key]
        else:
            if ini.angles is not None:
                init["angles_deg"] = np.degrees(np.asarray(ini.angles, dtype=float)).tolist()
            if ini.angular_velocities is not None:
                init["angular_velocities"] = np.asarray(ini.angular_velocities, dtype=float).tolist()
        if ini.zt is not None:
            init["zt"] = np.asarray(ini.zt, dtype=float).tolist()
        doc["initial"] = init
        opts = pr.solver
        sim = dict(doc.get("simulation", {}))
        sim.update(t_end=float(pr.t_end), method=opts.method, rtol=opts.rtol, atol=opts.atol, output_dt=opts.output_dt,
                   collision_distance=float(pr.collision_distance))
        if _math.isfinite(opts.max_step):
            sim["max_step"] = float(opts.max_step)
        if opts.step_limit is not None:
            sim["step_limit"] = int(opts.step_limit)
        if pr.near_distance is not None:
            sim["near_distance"] = float(pr.near_distance)
        doc["simulation"] = sim
        doc["agents"]["radius"] = np.asarray(pr.body_radius, dtype=float).tolist()
        if len(set(doc["agents"]["radius"])) == 1:
            doc["agents"]["radius"] = doc["agents"]["radius"][0]
        doc["outputs"] = self.outputs
        return doc

    def to_toml(self, *, comments: bool = False) -> str:
        """:meth:`to_document` as TOML text, each array on one line
        (:func:`formatrix.scenarios.template.dumps`).

        Parameters
        ----------
        comments : bool
            Write the meaning and unit of every key beside it.
        """
        from .template import dumps

        return dumps(_plain(self.to_document()), comments=comments)

    @property
    def outputs(self) -> dict:
        """``[outputs]`` with its defaults: ``snapshots`` [s] (without the key: the start, the quarter
        times and the end), ``figures``, ``animation``, ``animation_fps``, ``animation_dpi`` and
        ``animation_speed`` (when given; docs/scenarios.md)."""
        o = self.typed_config.outputs
        out = {"snapshots": [float(t) for t in self.problem.snapshot_times], "figures": o.figures,
               "animation": o.animation, "animation_fps": o.animation_fps, "animation_dpi": o.animation_dpi}
        if o.animation_speed is not None:
            out["animation_speed"] = o.animation_speed
        return out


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


def _build(doc, label):
    cfg = parse(doc, label=label)
    graph, shape, problem = build(cfg, doc)
    return Scenario(name=cfg.name, description=cfg.description, source=label, config=doc, graph=graph, shape=shape,
                    problem=problem, typed_config=cfg)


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
