"""Builders: the paper's IPS bond graph (Fig. BG_IF_2) and small textbook examples.

The IPS bond graph of a formation graph with n agents and m edges (``d``-dimensional
multibonds on the agent side)::

    Se:nu_i --> 1_v{i} --> I:m{i}                  (per agent i: common flow rdot_i)
                  |
                  v   (side 1, n bonds of dim d)
               MTF:F^T    e_agents = F(r)^T f,  zeta = F(r) rdot
                  |   (side 2, m bonds of dim 1)
                  v
                1_z{k} --> C:H{k}  (state zt_k, e = dH_k/dzt_k)   (per edge k: flow zeta_k)
                  `------> R:b{k}  (e = b_k zeta_k)

Power flows from the agents' junctions into the MTF and on into the ECBs, so the
1-junction of agent i reads ``pdot_i = nu_i - (F^T f)_i``: exactly eq. sigma_I,
``pdot = -F(r)^T f + nu`` and ``zeta = F(r) rdot``, without a sign in the MTF itself.
The MTF is modulated by the positions ``r``, displacements of the agents' junctions
(``dr_i/dt = rdot_i = p_i / m_i``).

Names use the paper's 1-based numbering: element ``I1`` is agent index 0, ``C1`` edge 0.
"""

from __future__ import annotations

import numpy as np

from .. import _validate
from ..exceptions import FormatrixTypeError
from ..graph import Graph
from .model import BondGraph, BondGraphBuilder, BondGraphError, Displacement

__all__ = ["ips_bond_graph", "ips_junction_structure", "ips_symbols", "mass_spring_damper"]

_AXES = "xyz"


def _axes(d: int) -> str:
    if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not 1 <= d <= 3:
        raise BondGraphError(f"`d` (dimension of space) must be 1, 2 or 3, got {d!r}")
    return _AXES[: int(d)]


def ips_symbols(n: int, m: int, d: int = 2) -> dict[str, list]:
    """The symbol names of the IPS bond graph, in the state order of :class:`~formatrix.porthamiltonian.IPSModel`.

    Returns a dict with ``"r"``, ``"p"``, ``"nu"``, ``"v"`` (velocity) lists of length
    ``d n`` (agent-major, axis-minor, like ``positions.ravel()``), ``"zt"``, ``"H"``,
    ``"b"``, ``"z"`` lists of length m and ``"m"`` of length n.

    >>> s = ips_symbols(2, 1)
    >>> s["r"], s["p"][:2], s["zt"], s["m"]
    (['r1_x', 'r1_y', 'r2_x', 'r2_y'], ['p1_x', 'p1_y'], ['zt1'], ['m1', 'm2'])
    """
    ax = _axes(d)
    agents = [str(i + 1) for i in range(n)]
    edges = [str(k + 1) for k in range(m)]
    return {
        "r": [f"r{t}_{a}" for t in agents for a in ax],
        "p": [f"p{t}_{a}" for t in agents for a in ax],
        "nu": [f"nu{t}_{a}" for t in agents for a in ax],
        "v": [f"v{t}_{a}" for t in agents for a in ax],
        "m": [f"m{t}" for t in agents],
        "zt": [f"zt{k}" for k in edges],
        "H": [f"H{k}" for k in edges],
        "b": [f"b{k}" for k in edges],
        "z": [f"z{k}" for k in edges],
    }


def _unit_names(k: str, d: int) -> list[str]:
    return [f"c{k}", f"s{k}"] if d == 2 else [f"u{k}_{a}" for a in _axes(d)]


def ips_bond_graph(graph: Graph, *, with_input: bool = False, d: int = 2, masses=None, damping=None,
                   name: str = "ips") -> BondGraph:
    """The bond graph of the interconnected physical structure (paper Fig. BG_IF_2).

    Per agent i: a 1-junction ``1_v{i}`` (dim d, common velocity ``rdot_i``) with an I
    element ``I{i}`` (mass ``m{i}`` [kg], state ``p{i}_x, p{i}_y``), and with
    ``with_input`` an Se element ``Se{i}`` (the external force ``nu_i`` [N]). One MTF
    (modulus ``F(r)^T``, shape (d n, m)) joins the n agent junctions (side 1) to the m
    ECB junctions (side 2). Per edge k: a 1-junction ``1_z{k}`` (flow ``zeta_k``) with
    ``C{k}`` (state ``zt{k}`` [m], energy ``H{k}``, effort ``dH_k/dzt_k``) and ``R{k}``
    (damper ``b{k}`` [N s/m]).

    Counts: n I, m C, m R, one MTF, n + m 1-junctions (and n Se with input); bonds:
    ``3 n + 3 m`` with input, ``2 n + 3 m`` without.

    Parameters
    ----------
    graph : Graph
        The formation graph (edge k = (i, j), i the positive end).
    with_input : bool
        Add the external signal nu as Se sources on the agents' junctions.
    d : int
        Dimension of space (2 in the paper).
    masses : float or (n,) array [kg], optional
    damping : float or (m,) array [N s/m], optional
        Numerical values stored in ``BondGraph.values`` (the model stays symbolic).
    name : str

    >>> from formatrix.graph import Graph
    >>> bg = ips_bond_graph(Graph(3, [(0, 1), (1, 2), (0, 2)]), with_input=True)
    >>> bg.counts()
    {'I': 3, 'C': 3, 'R': 3, 'Se': 3, 'MTF': 1, '1': 6}
    >>> len(bg.bonds)
    18
    """
    return _ips(graph, with_input=with_input, d=d, masses=masses, damping=damping, name=name, junctions=False)


def ips_junction_structure(graph: Graph, *, with_input: bool = False, d: int = 2, masses=None, damping=None,
                           name: str = "ips") -> BondGraph:
    """The IPS bond graph with its MTF written out as the junction structure it stands for.

    ``F(r)^T`` has one column per edge: ``-u_k`` in the rows of the positive end i and
    ``+u_k`` in those of j. So per edge k = (i, j) this bond graph has two MTFs of modulus
    ``-u_k`` (``MTF{k}_{i}``, on agent i's junction) and ``+u_k`` (``MTF{k}_{j}``), each
    projecting its agent's velocity onto the edge (``d`` -> 1), and a 0-junction ``0_e{k}``
    (common effort: the ECB force ``f_k``) that adds the two projections,
    ``zeta_k = u_k^T (rdot_j - rdot_i)``, and passes it on to the ECB's 1-junction ``1_z{k}``.
    Each agent's 1-junction ``1_v{i}`` (common velocity ``rdot_i``) adds the forces
    ``-/+ u_k f_k`` of its edges. Agents, sources and ECBs are those of :func:`ips_bond_graph`
    and the state equations are the same (tested). The formation picture draws this graph.

    Counts: n I, m C, m R, 2 m MTF, m 0-junctions, n + m 1-junctions (n Se with input);
    bonds ``3 n + 6 m`` with input, ``2 n + 6 m`` without.

    >>> from formatrix.graph import Graph
    >>> bg = ips_junction_structure(Graph(3, [(0, 1), (1, 2), (0, 2)]))
    >>> sorted(bg.counts().items())
    [('0', 3), ('1', 6), ('C', 3), ('I', 3), ('MTF', 6), ('R', 3)]
    >>> len(bg.bonds)
    24
    """
    return _ips(graph, with_input=with_input, d=d, masses=masses, damping=damping, name=name, junctions=True)


def _ips(graph, *, with_input, d, masses, damping, name, junctions: bool) -> BondGraph:
    """The IPS bond graph: one MTF (``junctions=False``) or its junction structure."""
    if not isinstance(graph, Graph):
        raise FormatrixTypeError(f"`graph` must be a formatrix Graph, got {type(graph).__name__}")
    if not isinstance(with_input, bool):
        raise FormatrixTypeError(f"`with_input` must be True or False, got {with_input!r}")
    ax = _axes(d)
    d = int(d)
    n, m = graph.n, graph.m
    sym = ips_symbols(n, m, d)
    b = BondGraphBuilder(name)
    mtf = "MTF"
    agent_bonds = []
    for i in range(n):
        t = str(i + 1)
        junction = f"1_v{t}"
        b.add("1", junction, dim=d, role="agent", index=i)
        b.add("I", f"I{t}", dim=d, parameter=f"m{t}", state=tuple(f"p{t}_{a}" for a in ax), role="agent", index=i)
        if with_input:
            b.add("Se", f"Se{t}", dim=d, inputs=tuple(f"nu{t}_{a}" for a in ax), role="input", index=i,
                  label=f"Se:nu{t}")
        b.displacements.append(Displacement(names=tuple(f"r{t}_{a}" for a in ax), of=junction))
    # definitions: distance z_k and unit vector components u_k = (r_j - r_i) / z_k
    for k, (i, j) in enumerate(graph.edges.tolist()):
        tk = str(k + 1)
        diffs = [f"(r{j + 1}_{a} - r{i + 1}_{a})" for a in ax]
        b.definitions.append((f"z{tk}", "sqrt(" + " + ".join(f"{x}**2" for x in diffs) + ")"))
        for u, x in zip(_unit_names(tk, d), diffs):
            b.definitions.append((u, f"{x}/z{tk}"))
    edges = graph.edges.tolist()
    if not junctions:
        # modulus N = F(r)^T, shape (d n, m): -u_k at the positive end i, +u_k at j
        N = [["0"] * m for _ in range(d * n)]
        for k, (i, j) in enumerate(edges):
            for a, u in enumerate(_unit_names(str(k + 1), d)):
                N[d * i + a][k] = f"-{u}"
                N[d * j + a][k] = u
        b.add("MTF", mtf, parameter="F^T", modulus=tuple(tuple(r) for r in N), invertible=False,
              role="interconnection", label="MTF:F^T")
    for i in range(n):
        t = str(i + 1)
        if with_input:
            b.bond(f"Se{t}", f"1_v{t}", dim=d)
        b.bond(f"1_v{t}", f"I{t}", dim=d)
        if not junctions:
            agent_bonds.append(b.bond(f"1_v{t}", mtf, dim=d))
    for k in range(m):
        tk = str(k + 1)
        junction = f"1_z{tk}"
        b.add("1", junction, role="ecb", index=k)
        b.add("C", f"C{tk}", parameter=f"H{tk}", law="energy", state=(f"zt{tk}",), role="ecb", index=k)
        b.add("R", f"R{tk}", parameter=f"b{tk}", role="ecb", index=k)
        if junctions:
            # the column k of F(r)^T: -u_k on agent i, +u_k on agent j, joined by a 0-junction (effort f_k)
            zero = f"0_e{tk}"
            b.add("0", zero, role="interconnection", index=k)
            units = _unit_names(tk, d)
            for agent, sign in ((edges[k][0], "-"), (edges[k][1], "")):
                t = str(agent + 1)
                name_k = f"MTF{tk}_{t}"
                b.add("MTF", name_k, parameter=f"u{tk}", modulus=tuple((f"{sign}{u}",) for u in units),
                      invertible=False, role="interconnection", index=k, label=f"MTF:{sign or '+'}u{tk}")
                b.bond(f"1_v{t}", name_k, dim=d)
                b.bond(name_k, zero)
            b.bond(zero, junction)
        else:
            b.bond(mtf, junction)
        b.bond(junction, f"C{tk}")
        b.bond(junction, f"R{tk}")
    if masses is not None:
        mv = _validate.per_item(masses, "masses", n, positive=True, unit="kg")
        b.values.update(zip(sym["m"], map(float, mv)))
    if damping is not None:
        bv = _validate.per_item(damping, "damping", m, nonnegative=True, unit="N s/m")
        b.values.update(zip(sym["b"], map(float, bv)))
    return b.build()


def mass_spring_damper(*, name: str = "mass-spring-damper") -> BondGraph:
    """The textbook mass-spring-damper driven by a force: Se, I, C, R on one 1-junction.

    ``dp/dt = F - q / C - R p / m``, ``dq/dt = p / m``.

    >>> mass_spring_damper().counts()
    {'I': 1, 'C': 1, 'R': 1, 'Se': 1, '1': 1}
    """
    b = BondGraphBuilder(name)
    b.add("Se", "Se", inputs=("F",), label="Se:F")
    b.add("1", "1")
    b.add("I", "I", parameter="m", state=("p",))
    b.add("C", "C", parameter="Cs", state=("q",), label="C:Cs")
    b.add("R", "R", parameter="Rd", label="R:Rd")
    b.bond("Se", "1")
    b.bond("1", "I")
    b.bond("1", "C")
    b.bond("1", "R")
    return b.build()
