"""Hypothesis fuzzing: the scenario loader (random TOML documents, random mutations of the
built-ins) and the public functions. Every outcome is a valid result or a formatrix error,
never another exception, never a hang (each example has a deadline). Beside them, two
deterministic checks: every single-key mutation of a built-in either builds or fails naming
the section, and every built-in written back to TOML builds the same model."""

import copy
import math
import os
import re
import tempfile
import time

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import formatrix as fx
from formatrix.scenarios import SCHEMA, list_scenarios, scenario_from_dict

FUZZ = settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.too_slow], derandomize=True)

KEYS = sorted({k for spec in SCHEMA.values() for k in spec} | set(SCHEMA) | {"foo", "Name", "t_end "})
scalars = st.one_of(
    st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=12), st.sampled_from(["1/13", "0/0", "pi/6", "shape", "barrier", "omni", "leader", "paper_path", "1e400"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                        st.dictionaries(st.sampled_from(KEYS), inner, max_size=6)),
                      max_leaves=25)
documents = st.dictionaries(st.sampled_from(KEYS), values, max_size=10)


def _stop_after(seconds):
    """A progress callback that interrupts a run (the Ctrl-C path, status 'interrupted') once
    it has taken ``seconds`` of wall time: a mutated team can be arbitrarily stiff
    (``KPa = 1e142``), and an explicit solver then needs practically forever even for 10 ms."""
    start = time.monotonic()
    fired = []

    def progress(t, t_end):
        if not fired and time.monotonic() - start > seconds:
            fired.append(t)
            raise KeyboardInterrupt
    return progress


def _outcome(doc, simulate=True):
    """Load (and briefly run) a document: a valid result or a formatrix error.

    The run is short (10 ms of simulated time), loosely toleranced and interrupted after
    about a second: a slow example made Hypothesis shrink it, run after run, for minutes."""
    try:
        sc = scenario_from_dict(doc)
    except fx.FormatrixError:
        return "error"
    if simulate:
        d = copy.deepcopy(sc.config)
        d.setdefault("simulation", {}).update(t_end=0.01, output_dt=0.01, rtol=1e-4, atol=1e-6)
        d["simulation"].pop("max_step", None)
        try:
            sc = scenario_from_dict(d)
        except fx.FormatrixError:
            return "error"
        try:
            res = fx.simulate(sc, progress=_stop_after(1.0))
        except KeyboardInterrupt:   # the budget ran out at the final progress report, after the run
            return "valid"
        assert res.status in {"success", "collision", "solver_failure", "non_finite", "degenerate", "interrupted"}
        assert np.all(np.isfinite(res.positions))
    return "valid"


@FUZZ
@given(documents)
def test_random_documents(doc):
    _outcome(doc)


TEXT_DIR = tempfile.mkdtemp(prefix="formatrix-fuzz-")


@FUZZ
@given(st.one_of(st.text(max_size=200), st.binary(max_size=100).map(lambda b: b.decode("latin-1"))))
def test_random_toml_text(text):
    f = os.path.join(TEXT_DIR, "s.toml")
    with open(f, "w", encoding="utf-8", errors="surrogateescape") as fh:
        fh.write(text)
    try:
        fx.load_scenario(f)
    except fx.FormatrixError:
        pass


BASES = {name: fx.load_scenario(name).config for name in ("paper-leader", "paper-position", "lattice-position")}


def _paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:8]):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


junk = st.one_of(scalars, st.lists(scalars, max_size=4), st.just([]), st.just({}),
                 st.floats(-1e3, 1e3), st.sampled_from([0, -1, 1e-300, 1e300, math.nan, math.inf, -0.0]))


# Each example builds (and briefly runs) a whole team: fewer examples, and no deadline (on a
# loaded machine a deadline turns a slow example into a failure that Hypothesis then shrinks).
MUTATE = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@MUTATE
@given(st.sampled_from(sorted(BASES)), st.data())
def test_mutated_builtins(name, data):
    doc = copy.deepcopy(BASES[name])
    paths = list(_paths(doc))
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        target = doc
        try:
            for key in path[:-1]:
                target = target[key]
            if data.draw(st.booleans()) or not isinstance(target, dict):
                target[path[-1]] = data.draw(junk)
            else:
                del target[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue
    _outcome(doc)


arrays = hnp.arrays(dtype=st.sampled_from([np.float64, np.int64, np.float32, np.bool_, np.complex128]),
                    shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=5),
                    elements=None)
edge_lists = st.one_of(hnp.arrays(np.int64, hnp.array_shapes(max_dims=3, max_side=5), elements=st.integers(-2, 6)),
                       st.lists(st.tuples(st.integers(-1, 6), st.integers(-1, 6)), max_size=8))


@settings(max_examples=300, deadline=2000, derandomize=True)
@given(arrays, edge_lists, st.sampled_from(["formation_matrix", "distances", "unit_vectors", "rigidity_report",
                                             "leader_matrix", "formation_sparse", "beta_matrix"]))
def test_public_functions(positions, edges, fname):
    f = getattr(fx, fname)
    try:
        out = f(positions, 0, 1) if fname == "leader_matrix" else f(positions, edges)
    except fx.FormatrixError:
        return
    if isinstance(out, np.ndarray):
        assert np.all(np.isfinite(out))
    elif hasattr(out, "toarray"):
        assert np.all(np.isfinite(out.toarray()))


@settings(max_examples=200, deadline=1000, derandomize=True)
@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.lists(st.floats(), max_size=4), st.text(max_size=3)),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.lists(st.floats(), max_size=4)))
def test_spring_constructors(z_star, mu):
    try:
        s = fx.BarrierSpring(z_star=z_star, mu=mu)
    except fx.FormatrixError:
        return
    assert np.all(s.z_star > 0) and np.all(s.mu > 0)
    assert np.all(np.isfinite(s.energy(np.zeros(s.m))))


def _leaves(obj, prefix=()):
    """Paths to the scalar leaves of a document (the first element of each list)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, prefix + (k,))
    elif isinstance(obj, list) and obj:
        yield prefix
        yield from _leaves(obj[0], prefix + (0,))
    else:
        yield prefix


SECTION = re.compile(r"\[\[?[a-z_.]+\]")


@pytest.mark.parametrize("name", sorted(BASES))
def test_each_single_mutation_builds_or_names_the_section(name):
    """Every leaf of a built-in set to -1 or "abc", or deleted: a scenario, or an error that
    starts with the source label and names a section (the top-level keys by name)."""
    outcomes = {"valid": 0, "error": 0}
    for path in _leaves(BASES[name]):
        for junk in (-1, "abc", None):
            doc = copy.deepcopy(BASES[name])
            target = doc
            for key in path[:-1]:
                target = target[key]
            if junk is None:
                if not isinstance(target, dict):
                    continue
                del target[path[-1]]
            else:
                target[path[-1]] = junk
            try:
                scenario_from_dict(doc)
            except fx.FormatrixError as exc:
                outcomes["error"] += 1
                msg = str(exc)
                assert isinstance(exc, (ValueError, TypeError)), msg
                assert msg.startswith("<dict>: "), (path, junk, msg)
                assert SECTION.search(msg) or (len(path) == 1 and msg.startswith(f"<dict>: {path[0]} ")), (path, junk, msg)
            else:
                outcomes["valid"] += 1
    # the mutations reach the builder: some still build (a harmless value), most are refused
    assert outcomes["valid"] > 0 and outcomes["error"] > outcomes["valid"], outcomes


def _fingerprint(sc):
    """What defines the model: the graph, the shape, y0 and the vector field at two states."""
    p = sc.problem
    y0 = p.y0()
    y1 = y0 + 0.01 * np.sin(np.arange(y0.size))
    return {"edges": sc.graph.edges.tolist(), "names": sc.graph.names, "t_end": p.t_end, "solver": p.solver,
            "collision": p.collision_distance, "near": p.near_distance, "snapshots": p.snapshot_times,
            "shape": None if sc.shape is None else sc.shape.tolist(), "y0": y0.tolist(),
            "f0": p.closed_loop.rhs(0.0, y0).tolist(), "f1": p.closed_loop.rhs(7.5, y1).tolist()}


@pytest.mark.parametrize("name", sorted(list_scenarios()))
def test_builtins_round_trip_through_toml(name, tmp_path):
    """A built-in's resolved document (after `extends`), written as TOML and loaded from the
    file, is the same document, the same typed configuration and the same model."""
    sc = fx.load_scenario(name)
    f = tmp_path / f"{name}.toml"
    f.write_text(tomli_w.dumps(sc.config))
    again = fx.load_scenario(str(f))
    assert again.config == sc.config
    assert again.typed_config == sc.typed_config
    assert again.name == sc.name and again.description == sc.description
    assert _fingerprint(again) == _fingerprint(sc)


EXTREMES = (1e-320, 1e300, 1e308)


def _numeric_leaves(doc):
    """Paths to every number of a document (the first element of each list of numbers) and the key
    the user wrote for it (the innermost table key)."""
    for path in _leaves(doc):
        target = doc
        for key in path:
            target = target[key]
        if isinstance(target, (int, float)) and not isinstance(target, bool):
            yield path, next(k for k in reversed(path) if isinstance(k, str))


@pytest.mark.parametrize("name", sorted(list_scenarios()))
def test_extreme_magnitudes_load_or_name_the_key(name):
    """Every number of every built-in set to 1e-320 (subnormal), 1e300 and 1e308: the scenario
    loads, or a ScenarioError names the key the user wrote; never a numpy warning (warnings are
    errors here) and never an error about a key the file does not have."""
    import warnings

    base = fx.load_scenario(name).config
    for path, key in _numeric_leaves(base):
        for value in EXTREMES:
            doc = copy.deepcopy(base)
            target = doc
            for k in path[:-1]:
                target = target[k]
            target[path[-1]] = value
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                try:
                    scenario_from_dict(doc)
                except fx.FormatrixError as exc:
                    assert isinstance(exc, (ValueError, TypeError)), (path, value, exc)
                    assert key in str(exc), (path, value, str(exc))
