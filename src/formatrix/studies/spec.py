"""Study files: TOML documents describing many runs of one scenario, validated into a
:class:`Study`.

A study is data, read with :mod:`tomllib` and checked key by key like a scenario file
(``docs/studies.md``)::

    name = "leader-robustness"
    runs = 2000                  # sampled runs (per grid point when there is a [grid])
    seed = 42
    [scenario]                   # a scenario document, exactly as in scenario files
    extends = "paper-leader"     # built-in name or a path relative to this file
    [perturb]                    # Gaussian perturbations of the initial state (std dev)
    positions = 0.3              # m, per coordinate
    [[vary]]                     # a factor: a scenario key path and a distribution
    key = "ecb.mu"
    uniform = [5, 20]            # or loguniform = [lo, hi], normal = [mean, std], choice = [...]
    [grid]                       # full-factorial grid
    "controller.position.rho" = [0, 10, 25]

Run ``q`` (0-based) draws its factors and perturbations, in that order, from
``numpy.random.default_rng(SeedSequence(seed, spawn_key=(q,)))``: every run is reproducible
from (seed, q) alone, whatever the chunking and the number of workers.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import importlib.util
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ..exceptions import FormatrixError, StudyError, suggest
from ..scenarios import SCHEMA as SCENARIO_SCHEMA
from ..scenarios import Scenario, list_scenarios, load_scenario, scenario_from_dict
from ..simulation import InitialState
from .outcome import Tolerances

__all__ = ["Study", "Factor", "load_study", "study_from_dict", "list_studies", "MAX_RUNS", "default_chunk_size"]

#: Largest number of runs a study may ask for.
MAX_RUNS = 10_000_000

_DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice")

SCHEMA = {
    "": {"name": "str", "description": "str", "runs": "int", "seed": "int", "scenario": "table",
         "perturb": "table", "vary": "list", "grid": "table", "outcome": "table", "execution": "table"},
    "perturb": {"positions": "number", "velocities": "number", "angles_deg": "number"},
    "vary": {"key": "str", **{d: "list" for d in _DISTRIBUTIONS}},
    "outcome": {"distance_tolerance": "number", "shape_tolerance": "number", "fold_tolerance": "number"},
    "execution": {"chunk_size": "int", "engine": ("auto", "numpy", "jax")},
}
_UNITS = {"positions": "m", "velocities": "m/s", "angles_deg": "deg", "distance_tolerance": "m",
          "shape_tolerance": "m", "fold_tolerance": "m"}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check(table, section, where):
    """Every key of ``table`` known to ``SCHEMA[section]`` and of the right kind."""
    spec = SCHEMA[section]
    for key, value in table.items():
        if key not in spec:
            raise StudyError(f"{where}unknown key {key!r}{suggest(key, spec)}; allowed here: {', '.join(sorted(spec))}")
        kind, at = spec[key], f"{where}{key}"
        if isinstance(kind, tuple):
            if value not in kind:
                raise StudyError(f"{at} must be one of {', '.join(map(repr, kind))}, got {value!r}"
                                 + (suggest(value, kind) if isinstance(value, str) else ""))
        elif kind == "number" and not _is_number(value):
            raise StudyError(f"{at} must be a finite number, got {value!r}")
        elif kind == "int" and (isinstance(value, bool) or not isinstance(value, int)):
            raise StudyError(f"{at} must be an integer, got {value!r}")
        elif kind == "str" and not isinstance(value, str):
            raise StudyError(f"{at} must be a string, got {value!r}")
        elif kind == "list" and not isinstance(value, list):
            raise StudyError(f"{at} must be a list, got {value!r}")
        elif kind == "table" and not isinstance(value, dict):
            raise StudyError(f"{at} must be a table, got {value!r}")


def _key_path(path, where):
    """Check that ``path`` ("ecb.mu") names a value of a scenario document, or is a
    perturbation scale ("perturb.positions")."""
    parts = path.split(".")
    if parts[0] == "perturb":
        if len(parts) != 2 or parts[1] not in SCHEMA["perturb"]:
            raise StudyError(f"{where} = {path!r}: unknown key path: [perturb] has no key {'.'.join(parts[1:])!r}"
                             f"{suggest(parts[-1], SCHEMA['perturb'])}; allowed there: {', '.join(SCHEMA['perturb'])}")
        return
    if not all(parts):
        raise StudyError(f"{where} must be a dotted scenario key path like 'ecb.mu', got {path!r}")
    section = ""
    for k, part in enumerate(parts):
        spec = SCENARIO_SCHEMA[section]
        allowed = sorted(s for s in spec if section or s not in ("name", "description", "extends"))
        table = f"[{'.'.join(parts[:k])}]" if k else "the scenario's top level"
        if part not in allowed:
            raise StudyError(f"{where} = {path!r}: unknown key path: {table} has no key {part!r}"
                             f"{suggest(part, allowed)}; allowed there: {', '.join(allowed)}")
        child = next((s for s in (f"{section}.{part}" if section else part, part) if s in SCENARIO_SCHEMA), None)
        if k == len(parts) - 1:
            if spec[part] == "table":
                raise StudyError(f"{where} = {path!r} names the table [{path}], not a value in it")
            return
        if child is None or spec[part] == "list":
            raise StudyError(f"{where} = {path!r}: {'.'.join(parts[:k + 1])!r} is a value, not a table of values")
        section = child


def _set(doc, path, value):
    """``doc`` with ``path`` ("a.b.c") set to ``value`` (a copy; tables created on the way)."""
    out = copy.deepcopy(doc)
    node = out
    *head, leaf = path.split(".")
    for part in head:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[leaf] = value
    return out


def _plain(v):
    """A numpy scalar as a plain Python value (TOML / JSON / Parquet friendly)."""
    return v.item() if isinstance(v, np.generic) else v


@dataclass(frozen=True)
class Factor:
    """One varied scenario value: its key path, how it is drawn and its parameters.

    ``kind`` is "uniform" (low, high), "loguniform" (low, high), "normal" (mean, std),
    "choice" (values...) or "grid" (values...: set by the run's grid point, not drawn).

    >>> rng = np.random.default_rng(0)
    >>> f = Factor("ecb.mu", "uniform", (5.0, 20.0))
    >>> 5.0 <= f.sample(rng) <= 20.0
    True
    """

    key: str
    kind: str
    params: tuple

    def sample(self, rng: np.random.Generator):
        a = self.params
        if self.kind == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if self.kind == "loguniform":
            return float(np.exp(rng.uniform(np.log(a[0]), np.log(a[1]))))
        if self.kind == "normal":
            return float(rng.normal(a[0], a[1]))
        if self.kind == "choice":
            return _plain(a[int(rng.integers(len(a)))])
        raise StudyError(f"factor {self.key!r} is a grid axis; its value comes from the grid point, not a draw")

    def probes(self) -> list:
        """Values checked when the study is loaded (the ends of a range, every choice)."""
        return list(self.params) if self.kind in ("choice", "grid", "uniform", "loguniform") else [self.params[0]]


@dataclass(frozen=True, eq=False)
class Study:
    """A validated study: the base scenario, the factors, the perturbations, the run count.

    Attributes
    ----------
    name, description, source : str
    scenario_config : dict, the resolved scenario document (after ``extends``).
    runs : int, runs per grid point (the total is :attr:`n_runs`).
    seed : int
    perturb : dict, standard deviations ``positions`` [m], ``velocities`` [m/s], ``angles_deg`` [deg].
    factors : tuple of :class:`Factor` (the ``[[vary]]`` entries, in file order).
    grid : tuple of :class:`Factor` of kind "grid" (the ``[grid]`` axes, in file order).
    tolerances : :class:`~formatrix.studies.outcome.Tolerances`
    chunk_size : int, runs per task.
    engine : "numpy" or "jax".
    """

    name: str
    description: str
    source: str
    scenario_config: dict = field(repr=False)
    runs: int
    seed: int
    perturb: dict
    factors: tuple
    grid: tuple
    tolerances: Tolerances
    chunk_size: int
    engine: str

    @property
    def n_cells(self) -> int:
        """Number of grid points (1 without a grid)."""
        return math.prod(len(g.params) for g in self.grid)

    @property
    def n_runs(self) -> int:
        """Total number of runs: ``runs`` x the number of grid points."""
        return self.runs * self.n_cells

    @property
    def n_chunks(self) -> int:
        """Number of chunks (tasks) of ``chunk_size`` runs."""
        return -(-self.n_runs // self.chunk_size)

    @property
    def factor_keys(self) -> list[str]:
        """The factor columns of the table: grid axes, then sampled factors."""
        return [g.key for g in self.grid] + [f.key for f in self.factors]

    def chunk_runs(self, index: int) -> range:
        """Run indices of chunk ``index``.

        Parameters
        ----------
        index : int
            The chunk (0-based).
        """
        return range(index * self.chunk_size, min(self.n_runs, (index + 1) * self.chunk_size))

    def to_dict(self) -> dict:
        """Everything that determines the runs' results (JSON-ready)."""
        return {"name": self.name, "runs": self.runs, "seed": self.seed, "n_runs": self.n_runs,
                "scenario": self.scenario_config, "perturb": self.perturb,
                "vary": [{"key": f.key, f.kind: list(f.params)} for f in self.factors],
                "grid": {g.key: list(g.params) for g in self.grid},
                "outcome": {"distance_tolerance": self.tolerances.distance, "shape_tolerance": self.tolerances.shape,
                            "fold_tolerance": self.tolerances.fold},
                "engine": self.engine}

    @functools.cached_property
    def hash(self) -> str:
        """SHA-256 of :meth:`to_dict` (canonical JSON): what a resumed study must match."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()

    def base_scenario(self) -> Scenario:
        """The ``[scenario]`` document built (cached per process)."""
        return _scenario_of(json.dumps(self.scenario_config, sort_keys=True))

    def rng(self, run: int) -> np.random.Generator:
        """The generator of run ``run``: ``SeedSequence(seed, spawn_key=(run,))``.

        Parameters
        ----------
        run : int
            The run index (0-based).
        """
        return np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(int(run),)))

    def run_plan(self, run: int) -> tuple[dict, np.random.Generator]:
        """(factor values by key path, the run's generator after drawing them).

        Parameters
        ----------
        run : int
            The run index (0-based).
        """
        if not 0 <= run < self.n_runs:
            raise StudyError(f"run {run} is out of range: the study has runs 0..{self.n_runs - 1}")
        values = {}
        cell = run // self.runs
        for g in reversed(self.grid):
            cell, k = divmod(cell, len(g.params))
            values[g.key] = _plain(g.params[k])
        values = {g.key: values[g.key] for g in self.grid}
        rng = self.rng(run)
        for f in self.factors:
            values[f.key] = f.sample(rng)
        return values, rng

    def scenario_for(self, values: dict) -> Scenario:
        """The scenario with the factor ``values`` set (raises a FormatrixError if invalid).

        Parameters
        ----------
        values : dict
            Factor values by scenario key path.
        """
        doc = self.scenario_config
        for key, v in values.items():
            if not key.startswith("perturb."):
                doc = _set(doc, key, v)
        return _scenario_of(json.dumps(doc, sort_keys=True))

    def initial_state(self, scenario: Scenario, rng: np.random.Generator, values: dict | None = None) -> InitialState:
        """The scenario's initial state plus this run's Gaussian perturbations (standard
        deviations from ``[perturb]``, or from factors ``perturb.*`` in ``values``).

        Parameters
        ----------
        scenario : Scenario
            The run's scenario.
        rng : numpy.random.Generator
            The run's generator (:meth:`run_plan`).
        values : dict, optional
            The run's factor values.
        """
        ini = scenario.problem.initial
        r = np.array(ini.positions, dtype=float)
        v = np.zeros_like(r) if ini.velocities is None else np.array(ini.velocities, dtype=float)
        p = dict(self.perturb)
        p.update({k.removeprefix("perturb."): float(x) for k, x in (values or {}).items() if k.startswith("perturb.")})
        r = r + p["positions"] * rng.standard_normal(r.shape)
        v = v + p["velocities"] * rng.standard_normal(v.shape)
        phi = ini.angles
        if phi is not None:
            phi = np.asarray(phi, dtype=float) + np.radians(p["angles_deg"]) * rng.standard_normal(np.shape(phi))
        return InitialState(positions=r, velocities=v, angles=phi, angular_velocities=ini.angular_velocities,
                            zt=ini.zt)


@functools.lru_cache(maxsize=64)
def _scenario_of(doc_json: str) -> Scenario:
    return scenario_from_dict(json.loads(doc_json), label="[scenario]")


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------
def _builtin_dir():
    return resources.files("formatrix.studies")


def list_studies() -> dict[str, str]:
    """Built-in study names and their one-line descriptions.

    >>> "paper-leader-robustness" in list_studies()
    True
    """
    out = {}
    for entry in sorted(_builtin_dir().iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".toml"):
            doc = tomllib.loads(entry.read_text(encoding="utf-8"))
            out[entry.name[:-5]] = str(doc.get("description", "")).strip()
    return out


def default_chunk_size(n_runs: int, engine: str) -> int:
    """Runs per task when the study does not say: 16 on the numpy engine (a run is its own
    solve); on JAX an eighth of the runs, between 16 and 256 (a chunk is one compiled batch whose
    work queue steps 64 runs per device at once: 1,000 paper-leader runs took 44.4 s in chunks of
    256 against 53.3 s in chunks of 16 on 2 workers; at least eight tasks keep both workers busy
    and the progress moving).

    >>> default_chunk_size(100_000, "jax"), default_chunk_size(200, "jax"), default_chunk_size(100_000, "numpy")
    (256, 25, 16)
    """
    if engine != "jax":
        return 16
    return max(16, min(256, -(-n_runs // 8)))


def load_study(name_or_path, *, engine: str | None = None, chunk_size: int | None = None) -> Study:
    """Load a built-in study by name, or a study TOML file by path, validated.

    Parameters
    ----------
    name_or_path : str or path
        A built-in study (:func:`list_studies`) or a study TOML file.
    engine : "auto", "numpy" or "jax", optional
        Replaces the file's ``[execution].engine``.
    chunk_size : int, optional
        Replaces the file's ``[execution].chunk_size`` (runs per task).

    >>> st = load_study("paper-leader-robustness")
    >>> st.n_runs, st.factor_keys
    (400, ['perturb.positions'])
    """
    s = os.fspath(name_or_path)
    if os.path.isfile(s):
        with open(s, "rb") as fh:
            raw = fh.read()
        label, base_dir = s, os.path.dirname(os.path.abspath(s))
    else:
        entry = _builtin_dir() / f"{s}.toml"
        if "/" in s or os.sep in s or not entry.is_file():
            names = list(list_studies())
            raise StudyError(f"no study {s!r}: not a file, and not a built-in study{suggest(s, names)}; "
                             f"built-ins: {', '.join(names)}")
        raw, label, base_dir = entry.read_bytes(), s, None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise StudyError(f"{label}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{label}: invalid TOML: {exc}") from None
    return study_from_dict(doc, label=label, base_dir=base_dir, engine=engine, chunk_size=chunk_size)


def _scenario(doc, label, base_dir):
    sdoc = copy.deepcopy(doc)
    parent = sdoc.pop("extends", None)
    try:
        if parent is None:
            return scenario_from_dict(sdoc, label="[scenario]")
        if not isinstance(parent, str):
            raise StudyError(f"[scenario].extends must be a scenario name or a path, got {parent!r}")
        if base_dir is not None and not os.path.isabs(parent) and os.path.isfile(os.path.join(base_dir, parent)):
            parent = os.path.join(base_dir, parent)
        return load_scenario(parent, overrides=sdoc)
    except FormatrixError as exc:
        msg = str(exc)
        raise StudyError(f"{label}: {msg if msg.startswith('[scenario]') else '[scenario]: ' + msg}") from None


def _distribution(entry, i, label):
    where = f"{label}: [[vary]][{i}]"
    if not isinstance(entry, dict):
        raise StudyError(f"{where} must be a table (key = ..., and one distribution), got {entry!r}")
    _check(entry, "vary", f"{where}.")
    if "key" not in entry:
        raise StudyError(f"{where} needs `key`, the scenario key path it varies (e.g. \"ecb.mu\")")
    given = [d for d in _DISTRIBUTIONS if d in entry]
    if len(given) != 1:
        raise StudyError(f"{where} ({entry['key']}) needs exactly one distribution of {', '.join(_DISTRIBUTIONS)}, "
                         f"got {len(given)}" + (f" ({', '.join(given)})" if given else ""))
    kind = given[0]
    a = entry[kind]
    at = f"{where}.{kind}"
    if kind == "choice":
        if not a:
            raise StudyError(f"{at} must list at least one value, got []")
        return Factor(entry["key"], kind, tuple(a))
    if len(a) != 2 or not all(_is_number(v) for v in a):
        raise StudyError(f"{at} must be two finite numbers, got {a!r}")
    lo, hi = (float(v) for v in a)
    if kind in ("uniform", "loguniform") and not lo < hi:
        raise StudyError(f"{at} = [{lo:g}, {hi:g}] must have low < high")
    if kind == "loguniform" and lo <= 0:
        raise StudyError(f"{at} = [{lo:g}, {hi:g}] must have 0 < low (a log scale)")
    if kind == "normal" and hi <= 0:
        raise StudyError(f"{at} = [mean, std] must have std > 0, got std = {hi:g}")
    return Factor(entry["key"], kind, (lo, hi))


def study_from_dict(doc: dict, *, label: str = "<dict>", base_dir=None, engine: str | None = None,
                    chunk_size: int | None = None) -> Study:
    """Validate a parsed study document (see the module docstring) into a :class:`Study`.

    Parameters
    ----------
    doc : dict
        The parsed TOML document.
    label : str
        Names the document in error messages (the file path).
    base_dir : str, optional
        The folder a relative ``[scenario].extends`` path is read from.
    engine, chunk_size : optional
        Replace the document's ``[execution]`` values (see :func:`load_study`).
    """
    if not isinstance(doc, dict):
        raise StudyError(f"{label}: a study must be a table, got {type(doc).__name__}")
    _check(doc, "", f"{label}: ")
    for sect in ("perturb", "outcome", "execution"):
        _check(doc.get(sect, {}), sect, f"{label}: [{sect}].")
    if "scenario" not in doc:
        raise StudyError(f"{label}: a study needs a [scenario] table (e.g. extends = \"paper-leader\")")
    grid_doc = doc.get("grid", {})
    for key, values in grid_doc.items():
        if not isinstance(values, list) or not values:
            raise StudyError(f"{label}: [grid].{key!r} must be a non-empty list of values, got {values!r}")
    if "runs" not in doc and not grid_doc:
        raise StudyError(f"{label}: `runs` is required (the number of sampled runs) unless a [grid] gives the runs")
    runs = doc.get("runs", 1)
    if runs <= 0:
        raise StudyError(f"{label}: `runs` must be a positive integer, got {runs}")
    seed = doc.get("seed", 0)
    if seed < 0:
        raise StudyError(f"{label}: `seed` must be >= 0, got {seed}")
    perturb = {"positions": 0.0, "velocities": 0.0, "angles_deg": 0.0}
    for k, v in doc.get("perturb", {}).items():
        if v < 0:
            raise StudyError(f"{label}: [perturb].{k} is a standard deviation, it must be >= 0 {_UNITS[k]}, got {v}")
        perturb[k] = float(v)
    oc = doc.get("outcome", {})
    try:
        tol = Tolerances(**{k.removesuffix("_tolerance"): float(v) for k, v in oc.items()})
    except FormatrixError as exc:
        raise StudyError(f"{label}: [outcome]: {exc}") from None
    factors = tuple(_distribution(e, i, label) for i, e in enumerate(doc.get("vary", [])))
    grid = tuple(Factor(k, "grid", tuple(v)) for k, v in grid_doc.items())
    seen = {}
    for f, where in [(f, f"[[vary]][{i}]") for i, f in enumerate(factors)] + [(g, "[grid]") for g in grid]:
        _key_path(f.key, f"{label}: {where}" + (".key" if where != "[grid]" else ""))
        if f.key in seen:
            raise StudyError(f"{label}: {where} varies {f.key!r}, which {seen[f.key]} varies already; vary a key once")
        seen[f.key] = where
    n_runs = runs * math.prod(len(g.params) for g in grid)
    if n_runs > MAX_RUNS:
        raise StudyError(f"{label}: the study asks for {n_runs:,} runs ({runs:,} x a grid of "
                         f"{' x '.join(str(len(g.params)) for g in grid) or '1'}); at most {MAX_RUNS:,}")
    sc = _scenario(doc["scenario"], label, base_dir)
    ex = doc.get("execution", {})
    chunk = chunk_size if chunk_size is not None else ex.get("chunk_size")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk <= 0):
        raise StudyError(f"{label}: [execution].chunk_size must be a positive integer (runs per task), got {chunk!r}")
    eng = engine if engine is not None else ex.get("engine", "auto")
    if eng not in ("auto", "numpy", "jax"):
        raise StudyError(f"{label}: the engine must be 'auto', 'numpy' or 'jax', got {eng!r}")
    has_jax = importlib.util.find_spec("jax") is not None
    method = sc.problem.solver.method
    if method == "auto":          # what the batch will run: DOP853, or Radau for a stiff team
        from ..simulation.stiffness import choose_method

        method = choose_method(sc.problem, "numpy")[0]
    # a sampled controller ([deployment], or a factor of it) runs on the numpy engine only
    sampled = sc.problem.deployment is not None or any(f.key.startswith("deployment.") for f in factors + grid)
    if sampled and sc.problem.deployment is None:
        f = next(f for f in factors + grid if f.key.startswith("deployment."))
        if f.key != "deployment.rate":
            raise StudyError(f"{label}: {f.key!r} varies the sampled controller, but the scenario has no [deployment]; "
                             "give [scenario.deployment] at least `rate` (the controller's sample rate [Hz])")
    if eng == "auto":
        eng = "jax" if has_jax and method == "DOP853" and not sampled else "numpy"
    elif eng == "jax" and sampled:
        raise StudyError(f"{label}: engine 'jax' does not run a sampled controller ([deployment]); "
                         "use engine 'numpy' (or 'auto')")
    elif eng == "jax" and not has_jax:
        raise StudyError(f"{label}: engine 'jax' is not installed; install it with `pip install formatrix[jax]`, "
                         "or use engine 'numpy'")
    elif eng == "jax" and method != "DOP853":
        asked = sc.problem.solver.method
        raise StudyError(f"{label}: engine 'jax' integrates with DOP853, the scenario asks for "
                         f"[simulation].method = {asked!r}" + (f" (a stiff team: {method})" if asked == "auto" else "")
                         + "; use engine 'numpy' or method 'DOP853'")
    if chunk is None:
        chunk = default_chunk_size(n_runs, eng)
    if perturb["angles_deg"] and sc.problem.initial.angles is None:
        raise StudyError(f"{label}: [perturb].angles_deg perturbs headings; the scenario's robots "
                         f"({sc.config.get('agents', {}).get('model', 'point_mass')}) have none")
    study = Study(name=str(doc.get("name") or os.path.splitext(os.path.basename(label))[0]),
                  description=str(doc.get("description", "")), source=label, scenario_config=sc.config,
                  runs=runs, seed=seed, perturb=perturb, factors=factors, grid=grid, tolerances=tol,
                  chunk_size=chunk, engine=eng)
    places = [f"[[vary]][{i}].{f.kind}" for i, f in enumerate(factors)] + [f"[grid].{g.key!r}" for g in grid]
    for f, where in zip(factors + grid, places):
        if f.key.startswith("perturb."):
            bad = [v for v in f.probes() if not _is_number(v) or v < 0]
            if bad or f.kind == "normal":
                raise StudyError(f"{label}: {where}: {f.key} is a standard deviation: its values must be numbers >= 0 "
                                 f"{_UNITS[f.key[8:]]}" + (", not a normal draw" if f.kind == "normal" else f", got {bad[0]!r}"))
            continue
        for v in f.probes():
            try:
                study.scenario_for({f.key: _plain(v)})
            except FormatrixError as exc:
                raise StudyError(f"{label}: {where}: {f.key} = {v!r} makes the scenario invalid: {exc}") from None
    return study
