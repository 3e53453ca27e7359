"""Shared Hypothesis strategies and helpers for the formatrix test-suite.

Hypothesis draws small integers (sizes, seeds); the arrays themselves come from
``numpy.random.default_rng(seed)``, so every failing example is reproducible from the
seed Hypothesis prints.

* :func:`graphs` - random minimally rigid graphs (``henneberg_graph`` with a seed);
* :func:`generic_positions` - random positions with a minimum pairwise separation;
* :func:`formations` - a graph with generic positions, in d = 2 or 3;
* :func:`ips_states` - an :class:`~formatrix.IPSModel` with a random state and input;
* :func:`numerical_jacobian`, :func:`numerical_gradient` - central differences (oracles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hypothesis import settings
from hypothesis import strategies as st
from paper_data import G1_EDGES, SHAPE

import formatrix as fx

#: Settings for every property test: few examples (the suite must stay fast), no deadline
#: (the first call of a test pays numpy / PyRigi warm-up).
SETTINGS = settings(max_examples=30, deadline=None)
FEW = settings(max_examples=15, deadline=None)

seeds = st.integers(min_value=0, max_value=2**32 - 1)
dims = st.sampled_from([2, 3])

#: Smallest distance between two agents drawn by :func:`random_positions` [m].
MIN_SEPARATION = 0.2


def random_positions(rng: np.random.Generator, n: int, d: int = 2, *, scale: float = 3.0,
                     min_separation: float = MIN_SEPARATION) -> np.ndarray:
    """Uniform positions in ``[-scale, scale]^d`` with every pair at least ``min_separation`` apart, (n, d)."""
    for _ in range(1000):
        r = rng.uniform(-scale, scale, size=(n, d))
        diff = r[:, None, :] - r[None, :, :]
        dist = np.linalg.norm(diff, axis=-1) + np.eye(n) * 1e9
        if dist.min() >= min_separation:
            return r
    raise RuntimeError("could not draw well separated positions; enlarge `scale`")


@st.composite
def graphs(draw, min_n: int = 2, max_n: int = 10) -> fx.Graph:
    """A random minimally rigid (Laman) graph from :func:`formatrix.henneberg_graph`."""
    n = draw(st.integers(min_n, max_n))
    return fx.henneberg_graph(n, np.random.default_rng(draw(seeds)))


@st.composite
def generic_positions(draw, n: int, d: int = 2) -> np.ndarray:
    """Random well separated positions for n agents in d dimensions, (n, d) [m]."""
    return random_positions(np.random.default_rng(draw(seeds)), n, d)


@dataclass(frozen=True)
class Formation:
    """A graph, positions and a per-agent random vector (a velocity, say)."""

    graph: fx.Graph
    positions: np.ndarray  # (n, d) [m]
    velocity: np.ndarray  # (n, d) [m/s]
    rng_seed: int

    @property
    def n(self) -> int:
        return self.graph.n

    @property
    def d(self) -> int:
        return self.positions.shape[1]

    @property
    def edges(self) -> np.ndarray:
        return self.graph.edges

    @property
    def r(self) -> np.ndarray:
        """Flat position vector ``positions.reshape(-1)``, (d n,)."""
        return self.positions.reshape(-1)


@st.composite
def formations(draw, d=None, min_n: int = 2, max_n: int = 9, extra_edges: bool = True) -> Formation:
    """A connected graph (Henneberg, optionally with extra edges) at generic positions in d = 2 or 3."""
    d = draw(dims) if d is None else d
    seed = draw(seeds)
    rng = np.random.default_rng(seed)
    n = draw(st.integers(min_n, max_n))
    g = fx.henneberg_graph(n, rng)
    if extra_edges and draw(st.booleans()):
        have = {tuple(sorted(e)) for e in g.edges.tolist()}
        free = [(i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in have]
        if free:
            k = rng.integers(1, len(free) + 1)
            pick = [free[t] for t in rng.choice(len(free), size=k, replace=False)]
            # random orientation, so both signs of D are exercised
            pick = [(j, i) if rng.random() < 0.5 else (i, j) for i, j in pick]
            g = fx.Graph(n, np.concatenate([g.edges, np.array(pick, dtype=np.int64)]))
    pos = random_positions(rng, n, d)
    vel = rng.normal(size=(n, d))
    return Formation(g, pos, vel, seed)


@dataclass(frozen=True)
class IPSCase:
    """An IPS model with a random full state x = (r, p, zt) and a random external input nu."""

    model: fx.IPSModel
    x: np.ndarray
    nu: np.ndarray  # (n, d) [N]


@st.composite
def ips_states(draw, d=None, on_leaf: bool = False, quadratic=None) -> IPSCase:
    """A random :class:`~formatrix.IPSModel` (barrier or quadratic springs, random b, masses) and state.

    With ``on_leaf`` the state lies on the Casimir leaf Omega_c: ``zt = F(r) r - z*``.
    Otherwise ``zt`` is arbitrary in ``(-z*, 2 z*)`` (the Casimir K need not be z*).
    """
    f = draw(formations(d=d, max_n=7))
    rng = np.random.default_rng(f.rng_seed + 1)
    m, n = f.graph.m, f.graph.n
    z_star = rng.uniform(0.5, 2.0, size=m)
    use_quadratic = draw(st.booleans()) if quadratic is None else quadratic
    coupling = fx.QuadraticSpring(z_star=z_star, k=rng.uniform(0.5, 20.0, size=m)) if use_quadratic \
        else fx.BarrierSpring(z_star=z_star, mu=rng.uniform(0.5, 20.0, size=m))
    model = fx.IPSModel(graph=f.graph, coupling=coupling, damping=rng.uniform(0.0, 30.0, size=m),
                        masses=rng.uniform(0.5, 3.0, size=n), d=f.d)
    p = rng.normal(size=(n, f.d))
    if on_leaf:
        zt = fx.distances(f.positions, f.edges) - z_star
    else:
        zt = z_star * rng.uniform(-0.9, 2.0, size=m)
    x = model.pack(f.positions, p, zt)
    return IPSCase(model, x, rng.normal(size=(n, f.d)))


def numerical_jacobian(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian of ``fun: R^N -> R^M`` at x, shape (M, N)."""
    x = np.asarray(x, dtype=float)
    cols = []
    for a in range(x.size):
        e = np.zeros_like(x)
        e[a] = h
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def numerical_gradient(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central-difference gradient of a scalar function, same shape as x."""
    x = np.asarray(x, dtype=float)
    return numerical_jacobian(lambda y: np.array([fun(y.reshape(x.shape))]), x.ravel(), h)[0].reshape(x.shape)


def g1_graph() -> fx.Graph:
    """The paper's graph G1 (0-based): minimally rigid, 6 agents, 9 edges."""
    return fx.Graph(6, G1_EDGES)


def desired_shape() -> np.ndarray:
    """The desired shape of docs/paper_scenarios.md, (6, 2) [m]: side-1.5 m triangles, apex up."""
    return SHAPE.copy()
