"""Hypothesis fuzzing: the scenario loader (random TOML documents, random mutations of the
built-ins) and the public functions. Every outcome is a valid result or a formatrix error,
never another exception, never a hang (each example has a deadline)."""

import copy
import math
import os
import tempfile
import tomllib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import formatrix as fx
from formatrix.scenarios import SCHEMA, scenario_from_dict

FUZZ = settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
TRIED = {"toml": 0, "mutation": 0, "functions": 0, "valid": 0}

KEYS = sorted({k for spec in SCHEMA.values() for k in spec} | set(SCHEMA) | {"foo", "Name", "t_end "})
scalars = st.one_of(
    st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=12), st.sampled_from(["1/13", "0/0", "pi/6", "shape", "barrier", "omni", "leader", "paper_path", "1e400"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                        st.dictionaries(st.sampled_from(KEYS), inner, max_size=6)),
                      max_leaves=25)
documents = st.dictionaries(st.sampled_from(KEYS), values, max_size=10)


def _outcome(doc, simulate=True):
    """Load (and briefly run) a document: a valid result or a formatrix error."""
    try:
        sc = scenario_from_dict(doc)
    except fx.FormatrixError:
        return "error"
    if simulate:
        d = copy.deepcopy(sc.config)
        d.setdefault("simulation", {}).update(t_end=0.05, output_dt=0.05)
        d["simulation"].pop("max_step", None)
        try:
            sc = scenario_from_dict(d)
        except fx.FormatrixError:
            return "error"
        res = fx.simulate(sc)
        assert res.status in {"success", "collision", "solver_failure", "non_finite", "degenerate"}
        assert np.all(np.isfinite(res.positions))
    TRIED["valid"] += 1
    return "valid"


@FUZZ
@given(documents)
def test_random_documents(doc):
    TRIED["toml"] += 1
    _outcome(doc)


TEXT_DIR = tempfile.mkdtemp(prefix="formatrix-fuzz-")


@FUZZ
@given(st.one_of(st.text(max_size=200), st.binary(max_size=100).map(lambda b: b.decode("latin-1"))))
def test_random_toml_text(text):
    TRIED["toml"] += 1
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


@FUZZ
@given(st.sampled_from(sorted(BASES)), st.data())
def test_mutated_builtins(name, data):
    TRIED["mutation"] += 1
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
    TRIED["functions"] += 1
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
    TRIED["functions"] += 1
    try:
        s = fx.BarrierSpring(z_star=z_star, mu=mu)
    except fx.FormatrixError:
        return
    assert np.all(s.z_star > 0) and np.all(s.mu > 0)
    assert np.all(np.isfinite(s.energy(np.zeros(s.m))))


def test_report_counts():
    """Runs last (file order): prints how many generated inputs were tried."""
    print(f"\nfuzzing tried: {TRIED}")
    assert sum(TRIED.values()) > 0


def test_toml_of_builtins_parse():
    from importlib import resources

    for entry in resources.files("formatrix.scenarios").iterdir():
        if entry.name.endswith(".toml"):
            tomllib.loads(entry.read_text())
