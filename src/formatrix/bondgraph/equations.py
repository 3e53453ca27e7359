"""State equations read from a causal bond graph, with sympy.

:func:`derive_equations` walks the causal strokes: every bond variable is computed by
the one element that outputs it (a source, a storage element from its state, an R from
its input, a junction from its strong bond, a TF/GY/MTF from the other side), then

* ``dp/dt`` of an I is the effort on its bond, ``dq/dt`` of a C the flow (signed by the
  power direction),
* a displacement (a modulating signal, e.g. the positions r) integrates its junction's flow.

For the IPS this gives ``(rdot, pdot, ztdot)`` in the state ``x = (r, p, zt)`` of
:class:`~formatrix.porthamiltonian.IPSModel`, with ``F(r)`` entering through the MTF's
modulus (``c_k = (x_j - x_i) / z_k`` ...). Algebraic loops (zero-order causal paths,
flagged by SCAP's arbitrary choices) are solved as one linear system instead.

:func:`control_law` reads the input-output relation on the agents' bonds (the I
elements' bonds, with the velocity ``rdot`` as input and the force ``u = pdot`` as
output), which for the IPS is the paper's static law
``u = -F(r)^T (f_r(zt) + B F(r) rdot) + nu``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import sympy
from sympy.parsing.sympy_parser import parse_expr

from ..exceptions import FormatrixTypeError, suggest
from .causality import CausalityReport, assign_causality
from .model import JUNCTIONS, BondGraph, BondGraphError

__all__ = [
    "StateEquations",
    "ControlLaw",
    "derive_equations",
    "control_law",
    "ips_ph_rhs",
    "ips_numeric",
    "latex_symbol_names",
]


class _AlgebraicLoop(Exception):
    pass


def _symbols(bg: BondGraph) -> tuple[dict, dict]:
    """(name -> Symbol for every declared symbol, energy-function name -> Function)."""
    roles = bg.symbol_roles()
    funcs = {e.parameter: sympy.Function(e.parameter) for e in bg.elements if e.kind == "C" and e.law == "energy"}
    syms = {s: sympy.Symbol(s) for s in roles if s not in funcs}
    return syms, funcs


def _sign_in(b, x) -> int:
    return 1 if b.head == x else -1


def _col(names, syms) -> sympy.Matrix:
    return sympy.Matrix([syms[s] for s in names])


class _Model:
    """Element constitutive relations shared by the causal and linear methods."""

    def __init__(self, bg: BondGraph, syms: dict, funcs: dict):
        self.bg, self.syms, self.funcs = bg, syms, funcs
        self._mod = {}

    def modulus(self, e) -> sympy.Matrix:
        if e.name not in self._mod:
            self._mod[e.name] = sympy.Matrix([[self._entry(v) for v in row] for row in e.modulus])
        return self._mod[e.name]

    def _entry(self, v: str):
        """One modulus entry. The IPS's MTF has an entry per agent coordinate and edge, almost all
        ``0``, ``c3`` or ``-s3``: those are read directly (the expression parse_expr gives them,
        without its tokenizer and ``exec``: a fifth of a team's bond-graph time); anything else is
        parsed."""
        t = v.strip()
        name = t[1:].lstrip() if t.startswith("-") else t
        if name in self.syms:
            x = self.syms[name]
        elif name.isdigit():
            x = sympy.Integer(name)
        else:
            return parse_expr(v, local_dict=dict(self.syms))
        return -x if t.startswith("-") else x

    def sides(self, e):
        ports = self.bg.ports(e.name)
        return [b for b in ports if b.head == e.name], [b for b in ports if b.tail == e.name]

    def storage_effort(self, e) -> sympy.Matrix:
        q = _col(e.state, self.syms)
        if e.law == "energy":
            H = self.funcs[e.parameter](*q)
            return sympy.Matrix([sympy.Derivative(H, qi) for qi in q])
        return q / self.syms[e.parameter]

    def inertia_flow(self, e) -> sympy.Matrix:
        return _col(e.state, self.syms) / self.syms[e.parameter]


def _split(vec: sympy.Matrix, bonds) -> dict:
    out, k = {}, 0
    for b in bonds:
        out[b.name] = vec[k:k + b.dim, :]
        k += b.dim
    return out


class _Causal:
    """Evaluate bond variables along the causal strokes (memoised, loop-detecting)."""

    def __init__(self, model: _Model, report: CausalityReport, flow_overrides: dict | None = None):
        self.m = model
        self.bg = model.bg
        self.recv = dict(report.strokes)
        self.memo: dict = {}
        self.active: set = set()
        self.over = flow_overrides or {}

    def var(self, bname: str, which: str) -> sympy.Matrix:
        key = (bname, which)
        if key in self.memo:
            return self.memo[key]
        if key in self.active:
            raise _AlgebraicLoop(key)
        self.active.add(key)
        b = self.bg.bond(bname)
        receiver = self.recv[bname]
        src = b.other(receiver) if which == "e" else receiver
        val = self.output(src, b, which)
        self.active.discard(key)
        self.memo[key] = val
        return val

    def output(self, x: str, b, which: str) -> sympy.Matrix:
        e = self.bg.element(x)
        m, syms = self.m, self.m.syms
        k = e.kind
        if k == "Se":
            return _col(e.inputs, syms)
        if k == "Sf":
            return _col(e.inputs, syms)
        if k == "I":
            if which != "f":
                raise BondGraphError(f"I element {x!r} is in derivative causality; the state equations would be implicit")
            return self.over.get(b.name, m.inertia_flow(e))
        if k == "C":
            if which != "e":
                raise BondGraphError(f"C element {x!r} is in derivative causality; the state equations would be implicit")
            return m.storage_effort(e)
        if k == "R":
            s, R = _sign_in(b, x), syms[e.parameter]
            return s * R * self.var(b.name, "f") if which == "e" else s * self.var(b.name, "e") / R
        if k in JUNCTIONS:
            ports = self.bg.ports(x)
            common = "e" if k == "0" else "f"
            strong = next(p for p in ports if (self.recv[p.name] == x) == (k == "0"))
            if which == common:
                return self.var(strong.name, common)
            total = sympy.zeros(b.dim, 1)
            for p in ports:
                if p.name != b.name:
                    total += _sign_in(p, x) * self.var(p.name, which)
            return -_sign_in(b, x) * total
        ins, outs = m.sides(e)
        if k == "GY":
            r = m.modulus(e)[0, 0]
            other = outs[0] if b in ins else ins[0]
            if which == "e":  # impedance form: e1 = r f2, e2 = r f1
                return r * self.var(other.name, "f")
            return self.var(other.name, "e") / r  # admittance form
        N = m.modulus(e)
        forward = all(self.recv[p.name] == x for p in outs)
        key = ("__side__", x, which)
        if key not in self.memo:
            if forward:
                if which == "e":  # e1 = N e2
                    vec = N * sympy.Matrix.vstack(*[self.var(p.name, "e") for p in outs])
                    self.memo[key] = _split(vec, ins)
                else:  # f2 = N^T f1
                    vec = N.T * sympy.Matrix.vstack(*[self.var(p.name, "f") for p in ins])
                    self.memo[key] = _split(vec, outs)
            else:
                if which == "e":  # e2 = N^-1 e1
                    vec = N.inv() * sympy.Matrix.vstack(*[self.var(p.name, "e") for p in ins])
                    self.memo[key] = _split(vec, outs)
                else:  # f1 = N^-T f2
                    vec = N.T.inv() * sympy.Matrix.vstack(*[self.var(p.name, "f") for p in outs])
                    self.memo[key] = _split(vec, ins)
        return self.memo[key][b.name]


def _linear_solve(model: _Model, flow_overrides: dict | None = None):
    """All bond efforts and flows from the acausal element equations, as one linear system."""
    bg = model.bg
    E = {b.name: sympy.Matrix([sympy.Dummy(f"e_{b.name}_{i}") for i in range(b.dim)]) for b in bg.bonds}
    F = {b.name: sympy.Matrix([sympy.Dummy(f"f_{b.name}_{i}") for i in range(b.dim)]) for b in bg.bonds}
    over = flow_overrides or {}
    eqs = []

    def add(lhs, rhs):
        eqs.extend(list(lhs - rhs))

    for e in bg.elements:
        ports = bg.ports(e.name)
        k = e.kind
        if k in ("Se", "Sf"):
            add(E[ports[0].name] if k == "Se" else F[ports[0].name], _col(e.inputs, model.syms))
        elif k == "I":
            add(F[ports[0].name], over.get(ports[0].name, model.inertia_flow(e)))
        elif k == "C":
            add(E[ports[0].name], model.storage_effort(e))
        elif k == "R":
            b = ports[0]
            add(E[b.name], _sign_in(b, e.name) * model.syms[e.parameter] * F[b.name])
        elif k in JUNCTIONS:
            common, other = (E, F) if k == "0" else (F, E)
            for p in ports[1:]:
                add(common[p.name], common[ports[0].name])
            add(sum((_sign_in(p, e.name) * other[p.name] for p in ports), sympy.zeros(e.dim, 1)), sympy.zeros(e.dim, 1))
        else:
            ins, outs = model.sides(e)
            N = model.modulus(e)
            if k == "GY":
                add(E[ins[0].name], N[0, 0] * F[outs[0].name])
                add(E[outs[0].name], N[0, 0] * F[ins[0].name])
            else:
                add(sympy.Matrix.vstack(*[E[p.name] for p in ins]), N * sympy.Matrix.vstack(*[E[p.name] for p in outs]))
                add(sympy.Matrix.vstack(*[F[p.name] for p in outs]), N.T * sympy.Matrix.vstack(*[F[p.name] for p in ins]))
    unknowns = [s for b in bg.bonds for s in list(E[b.name]) + list(F[b.name])]
    sol = sympy.linsolve(eqs, unknowns)
    if sol == sympy.S.EmptySet or not sol:
        raise BondGraphError("the element equations have no solution (over-determined: derivative causality or "
                             "a causal conflict); no explicit state equations exist")
    (values,) = tuple(sol)
    sub = dict(zip(unknowns, values))
    free = set().union(*[sympy.sympify(v).free_symbols for v in values]) & set(unknowns)
    if free:
        raise BondGraphError("the element equations do not determine every bond variable (under-determined: "
                             "a loop of bonds with no element to fix it)")
    return ({b: M.xreplace(sub) for b, M in E.items()}, {b: M.xreplace(sub) for b, M in F.items()})


def _bond_variables(bg, report, model, method, flow_overrides=None):
    if method not in ("auto", "causal", "linear"):
        raise BondGraphError(f"`method` must be 'auto', 'causal' or 'linear', got {method!r}{suggest(method, ['auto', 'causal', 'linear'])}")
    if report.conflicts:
        raise BondGraphError("the bond graph has causal conflicts, no state equations can be derived: "
                             + "; ".join(c.message for c in report.conflicts))
    if report.derivative:
        raise BondGraphError(
            f"storage element(s) {', '.join(map(repr, report.derivative))} are in derivative causality; their states "
            "are not independent and the state equations would be implicit (a DAE); derive_equations needs every "
            "I and C in integral causality")
    if method in ("auto", "causal"):
        ev = _Causal(model, report, flow_overrides)
        try:
            efforts = {b.name: ev.var(b.name, "e") for b in bg.bonds}
            flows = {b.name: ev.var(b.name, "f") for b in bg.bonds}
            return efforts, flows, "causal"
        except _AlgebraicLoop as loop:
            if method == "causal":
                raise BondGraphError(f"algebraic loop through the {'effort' if loop.args[0][1] == 'e' else 'flow'} "
                                     f"of bond {loop.args[0][0]!r} (arbitrary causality on "
                                     f"{', '.join(report.arbitrary) or 'none'}); use method='linear'") from None
    efforts, flows = _linear_solve(model, flow_overrides)
    return efforts, flows, "linear"


_LATEX_BASE = {"zt": r"\tilde{z}", "nu": r"\nu", "v": r"\dot{r}", "zeta": r"\zeta"}
_NAME_RE = re.compile(r"([A-Za-z]+?)(\d+)(?:_([A-Za-z0-9]+))?")


def latex_symbol_names(names) -> dict:
    """LaTeX for the bond-graph symbol names: ``zt3 -> \\tilde{z}_{3}``, ``p1_x -> p_{1x}``, ``v1_x -> \\dot{r}_{1x}``.

    Returns ``{sympy.Symbol: latex}`` for ``sympy.latex(..., symbol_names=...)``.

    >>> latex_symbol_names(["zt3", "p1_x", "nu2_y", "m1"])[sympy.Symbol("zt3")]
    '\\\\tilde{z}_{3}'
    """
    out = {}
    for n in names:
        mt = _NAME_RE.fullmatch(str(n))
        if mt:
            b, i, a = mt.groups()
            out[sympy.Symbol(str(n))] = f"{_LATEX_BASE.get(b, b)}_{{{i}{a or ''}}}"
    return out


def _dotted(sym) -> str:
    mt = _NAME_RE.fullmatch(str(sym))
    if mt:
        b, i, a = mt.groups()
        return rf"\dot{{{_LATEX_BASE.get(b, b)}}}_{{{i}{a or ''}}}"
    return rf"\dot{{{sympy.latex(sym)}}}"


def _display(eqs, extra=()):
    """(symbol_names for sympy.latex, replacement of dH/dq by display symbols)."""
    names = latex_symbol_names([str(s) for s in (*eqs.states, *eqs.inputs, *eqs.parameters,
                                                    *(d for d, _ in eqs.definitions), *extra)])
    rep = {}
    for _, H, q in eqs.energies:
        for qi in q:
            sym = sympy.Symbol(f"__dH_{H.__name__}_{qi}")
            rep[sympy.Derivative(H(*q), qi)] = sym
            mt = _NAME_RE.fullmatch(H.__name__)
            names[sym] = (f"{mt.group(1)}_{{{mt.group(2)}}}'" if mt and not mt.group(3) else f"{H.__name__}'")
    return names, rep


class _Numeric:
    """A lambdified sympy matrix; energy-law C efforts supplied by a callable.

    Two stages: the definitions (``z_k``, ``c_k``, ``s_k``) are evaluated first from the
    arguments, then the compact right-hand side from the arguments and the definitions.
    """

    def __init__(self, expr, groups, eqs, values, efforts):
        self.groups = [tuple(g) for g in groups]
        vals = dict(eqs.values)
        if values is not None:
            if not isinstance(values, Mapping):
                raise FormatrixTypeError(f"`values` must map parameter names to numbers, got {type(values).__name__}")
            vals.update(values)
        pnames = [str(p) for p in eqs.parameters]
        for key in vals:
            if key not in pnames:
                raise BondGraphError(f"`values` gives {key!r}, which is not a parameter{suggest(key, pnames)}; "
                                     f"parameters: {', '.join(pnames)}")
        argsyms = [s for g in self.groups for s in g]
        phis, where, rep = [], [], {}
        # the efforts dH/dq as plain symbols with fresh names, not Dummies: one Dummy among the
        # arguments makes lambdify replace every argument by a Dummy, each a substitution over the
        # whole expression (two thirds of the IPS checks' lambdify time)
        taken = {str(x) for x in (*argsyms, *expr.free_symbols, *(d for d, _ in eqs.definitions))}
        for name, H, q in eqs.energies:
            for j, qi in enumerate(q):
                fresh = "_dH_" + re.sub(r"\W", "_", f"{name}_{j}")
                while fresh in taken:
                    fresh = "_" + fresh
                taken.add(fresh)
                phi = sympy.Symbol(fresh)
                rep[sympy.Derivative(H(*q), qi)] = phi
                phis.append(phi)
                if qi not in argsyms:
                    raise BondGraphError(f"the effort of {name!r} depends on {qi}, which is not an argument")
                where.append(argsyms.index(qi))
        numbers = {sympy.Symbol(k): sympy.Float(v, 17) for k, v in vals.items()}
        expr = expr.xreplace(rep)
        defsyms = [d for d, _ in eqs.definitions]
        defs = [eqs.expand(x).xreplace(numbers) for _, x in eqs.definitions]
        used = expr.free_symbols
        missing = sorted(str(p) for p in eqs.parameters
                         if (p in used or any(p in x.free_symbols for x in defs)) and str(p) not in vals)
        if missing:
            raise BondGraphError(f"no value given for parameter(s) {', '.join(missing)}; pass them in `values`")
        expr = expr.xreplace(numbers)
        extra = (expr.free_symbols - set(argsyms) - set(phis) - set(defsyms)) | \
            set().union(*[x.free_symbols for x in defs]) - set(argsyms)
        if extra:
            raise BondGraphError(f"the expression still depends on {sorted(map(str, extra))}")
        if phis and efforts is None:
            raise BondGraphError(f"the C elements {', '.join(n for n, _, _ in eqs.energies)} have energy laws; pass "
                                 "`efforts`, a callable mapping their stacked states to dH/dq")
        self.efforts = efforts
        self.energy_names = [n for n, _, q in eqs.energies for _ in q]
        self.where = where
        self.f_defs = sympy.lambdify(argsyms, defs, modules="numpy", cse=True) if defs else None
        self.f = sympy.lambdify(argsyms + defsyms + phis, expr, modules="numpy", cse=True)
        self.sizes = [len(g) for g in self.groups]

    def __call__(self, *arrays):
        flat = []
        for k, (a, size) in enumerate(zip(arrays, self.sizes)):
            v = np.zeros(size) if a is None else np.asarray(a, dtype=float).ravel()
            if v.shape != (size,):
                raise BondGraphError(f"argument {k} must have {size} entries, got {v.size}")
            flat.append(v)
        args = np.concatenate(flat) if flat else np.zeros(0)
        if self.where:
            q = args[self.where]
            if isinstance(self.efforts, Mapping):
                phi = np.array([float(self.efforts[n](qi)) for n, qi in zip(self.energy_names, q)])
            else:
                phi = np.asarray(self.efforts(q), dtype=float).ravel()
            if phi.shape != (len(self.where),):
                raise BondGraphError(f"`efforts` must return {len(self.where)} values, got shape {phi.shape}")
        else:
            phi = np.zeros(0)
        dv = self.f_defs(*args) if self.f_defs is not None else []
        return np.asarray(self.f(*args, *dv, *phi), dtype=float).ravel()


@dataclass(frozen=True, eq=False, kw_only=True)
class StateEquations:
    """State equations ``dx/dt = rhs(x, u)`` derived from a causal bond graph.

    Attributes
    ----------
    states : tuple of sympy.Symbol
        Displacements first (for the IPS: r), then the storage states in element order
        (p, then zt): the layout of ``IPSModel.pack``.
    rhs : sympy.Matrix, shape (len(states), 1)
        In terms of states, inputs, parameters, definitions (``c_k``, ``s_k``, ``z_k``)
        and, for energy-law C elements, ``Derivative(H_k(q_k), q_k)``.
    inputs, parameters : tuple of sympy.Symbol
    energies : tuple of (element, sympy.Function, states)
    definitions : tuple of (sympy.Symbol, sympy.Expr)
    efforts, flows : dict bond name -> sympy.Matrix
        Every bond variable.
    values : tuple of (name, float)
        Parameter values stored in the bond graph.
    method : str
        ``"causal"`` or ``"linear"``.
    """

    states: tuple
    rhs: sympy.Matrix
    inputs: tuple
    parameters: tuple
    energies: tuple
    definitions: tuple
    efforts: dict
    flows: dict
    values: tuple = ()
    method: str = "causal"
    name: str = "bondgraph"
    _cache: dict = field(default_factory=dict, repr=False)

    def expand(self, expr):
        """``expr`` with every definition substituted (only states, inputs, parameters left).

        >>> from formatrix.graph import Graph
        >>> from formatrix.bondgraph.build import ips_bond_graph
        >>> eqs = derive_equations(ips_bond_graph(Graph(2, [(0, 1)])))
        >>> eqs.expand(eqs.symbol("c1"))
        (-r1_x + r2_x)/sqrt((-r1_x + r2_x)**2 + (-r1_y + r2_y)**2)
        """
        if "defs" not in self._cache:
            full = {}
            for s, d in self.definitions:
                full[s] = d.xreplace(full)
            self._cache["defs"] = full
        return expr.xreplace(self._cache["defs"])

    @property
    def rhs_expanded(self) -> sympy.Matrix:
        """:attr:`rhs` with the definitions substituted."""
        if "rhs" not in self._cache:
            self._cache["rhs"] = self.expand(self.rhs)
        return self._cache["rhs"]

    def symbol(self, name: str) -> sympy.Symbol:
        """The sympy symbol called ``name`` (states, inputs, parameters, definitions).

        >>> from formatrix.bondgraph.build import mass_spring_damper
        >>> eqs = derive_equations(mass_spring_damper())
        >>> eqs.rhs[1].subs(eqs.symbol("m"), 2)
        p/2
        """
        pool = {str(s): s for s in (*self.states, *self.inputs, *self.parameters, *(d for d, _ in self.definitions))}
        if name not in pool:
            raise BondGraphError(f"no symbol named {name!r}{suggest(name, pool)}")
        return pool[name]

    def lambdify(self, values: Mapping[str, float] | None = None, efforts=None) -> Callable:
        """A numpy function ``f(x, u=None) -> dx/dt`` (u = zeros when None).

        Parameters
        ----------
        values : mapping name -> float
            Parameter values (SI); defaults to the values stored in the bond graph.
        efforts : callable or mapping, needed when a C element has an energy law
            ``efforts(q) -> dH/dq`` on the stacked states of those elements (e.g.
            ``coupling.force``), or ``{element name: scalar callable}``.

        >>> from formatrix.bondgraph.build import mass_spring_damper
        >>> f = derive_equations(mass_spring_damper()).lambdify({"m": 2.0, "Cs": 0.5, "Rd": 1.0})
        >>> f([2.0, 1.0], [4.0])        # dp/dt = 4 - 1 * 2 / 2 - 1 / 0.5, dq/dt = 2 / 2
        array([1., 1.])
        """
        num = _Numeric(self.rhs, [self.states, self.inputs], self, values, efforts)
        return lambda x, u=None: num(x, u)

    def equations(self) -> list:
        """``(state, rhs)`` pairs: ``d state / dt = rhs``.

        >>> from formatrix.bondgraph.build import mass_spring_damper
        >>> derive_equations(mass_spring_damper()).equations()[1]
        (q, p/m)
        """
        return list(zip(self.states, list(self.rhs)))

    def latex(self, rhs=None, *, extra=()) -> list[str]:
        """One LaTeX line ``\\dot{x} = ...`` per state (energy efforts ``dH_k/dq_k`` shown as ``H_k'``).

        ``rhs`` replaces :attr:`rhs` (e.g. a compacted form), ``extra`` names further symbols in it.

        >>> from formatrix.bondgraph.build import mass_spring_damper
        >>> derive_equations(mass_spring_damper()).latex()[1]
        '\\\\dot{q} = \\\\frac{p}{m}'
        """
        names, rep = _display(self, extra)
        rhs = self.rhs if rhs is None else rhs
        return [f"{_dotted(s)} = " + sympy.latex(sympy.sympify(r).xreplace(rep), symbol_names=names)
                for s, r in zip(self.states, list(rhs))]

    def latex_expr(self, expr, *, extra=()) -> str:
        """LaTeX of any expression in this system's symbols (same names as :meth:`latex`)."""
        names, rep = _display(self, extra)
        return sympy.latex(sympy.sympify(expr).xreplace(rep), symbol_names=names)


@dataclass(frozen=True, eq=False, kw_only=True)
class ControlLaw:
    """The force law read off the agents' (I elements') bonds: ``u = e(r, rdot, q, nu)``.

    Attributes
    ----------
    agents : tuple of str
        The I elements, in element order.
    velocities : tuple of sympy.Symbol
        Their flows taken as inputs (``v1_x`` = rdot_1x ...).
    u : sympy.Matrix
        The efforts into the I elements (the forces on the agents, ``pdot``).
    displacements, storage, inputs : tuple of sympy.Symbol
        The other arguments: the positions r, the C states (zt), the sources (nu).
    """

    agents: tuple
    velocities: tuple
    u: sympy.Matrix
    displacements: tuple
    storage: tuple
    inputs: tuple
    equations: StateEquations

    def lambdify(self, values=None, efforts=None) -> Callable:
        """``f(r, v, q, nu=None) -> u`` with numpy arrays; see :meth:`StateEquations.lambdify`.

        >>> from formatrix.graph import Graph
        >>> from formatrix.bondgraph.build import ips_bond_graph
        >>> law = control_law(ips_bond_graph(Graph(2, [(0, 1)])))
        >>> f = law.lambdify({"m1": 1.0, "m2": 1.0, "b1": 2.0}, efforts=lambda zt: 3.0 * zt)
        >>> f([0, 0, 2, 0], [0, 0, 1, 0], [0.5])      # u_1 = +(1.5 + 2 * 1), u_2 = -u_1
        array([ 3.5,  0. , -3.5,  0. ])
        """
        num = _Numeric(self.u, [self.displacements, self.velocities, self.storage, self.inputs],
                       self.equations, values, efforts)
        return lambda r, v, q, nu=None: num(r, v, q, nu)


def _derive(bg, report, method, flow_overrides=None):
    if not isinstance(bg, BondGraph):
        raise FormatrixTypeError(f"`bg` must be a BondGraph, got {type(bg).__name__}")
    if report is None:
        report = assign_causality(bg)
    elif not isinstance(report, CausalityReport):
        raise FormatrixTypeError(f"`report` must be a CausalityReport, got {type(report).__name__}")
    syms, funcs = _symbols(bg)
    model = _Model(bg, syms, funcs)
    efforts, flows, used = _bond_variables(bg, report, model, method, flow_overrides)
    return report, syms, funcs, efforts, flows, used


def derive_equations(bg: BondGraph, report: CausalityReport | None = None, *, method: str = "auto") -> StateEquations:
    """Derive the state equations of a causal bond graph.

    Parameters
    ----------
    bg : BondGraph
    report : CausalityReport, optional
        From :func:`assign_causality` (computed when omitted).
    method : {"auto", "causal", "linear"}
        ``"causal"`` follows the strokes (fast, explicit); ``"linear"`` solves all element
        equations at once (handles algebraic loops); ``"auto"`` falls back to linear on a loop.

    Raises :class:`BondGraphError` for causal conflicts or derivative causality (naming
    the elements).

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> eqs = derive_equations(mass_spring_damper())
    >>> eqs.states, list(eqs.rhs)
    ((p, q), [F - Rd*p/m - q/Cs, p/m])
    """
    report, syms, funcs, efforts, flows, used = _derive(bg, report, method)
    states, rhs = [], []
    for dsp in bg.displacements:
        if dsp.of in {b.name for b in bg.bonds}:
            flow = flows[dsp.of]
        else:
            flow = flows[bg.ports(dsp.of)[0].name]
        states += [syms[s] for s in dsp.names]
        rhs += list(flow)
    for e in bg.elements:
        if e.kind in ("I", "C"):
            b = bg.ports(e.name)[0]
            var = efforts[b.name] if e.kind == "I" else flows[b.name]
            states += [syms[s] for s in e.state]
            rhs += list(_sign_in(b, e.name) * var)
    inputs = tuple(syms[s] for e in bg.elements if e.kind in ("Se", "Sf") for s in e.inputs)
    roles = bg.symbol_roles()
    params = []
    for p in [e.parameter for e in bg.elements] + list(bg.parameters):
        if p is not None and p in syms and roles.get(p) == "parameter" and syms[p] not in params:
            params.append(syms[p])
    energies = tuple((e.name, funcs[e.parameter], tuple(syms[s] for s in e.state))
                     for e in bg.elements if e.kind == "C" and e.law == "energy")
    defs = tuple((syms[n], parse_expr(x, local_dict=dict(syms))) for n, x in bg.definitions)
    return StateEquations(states=tuple(states), rhs=sympy.Matrix(rhs), inputs=inputs, parameters=tuple(params),
                          energies=energies, definitions=defs, efforts=efforts, flows=flows, values=bg.values,
                          method=used, name=bg.name)


def control_law(bg: BondGraph, report: CausalityReport | None = None, *, method: str = "auto",
                equations: StateEquations | None = None) -> ControlLaw:
    """Read the control law off the agents' bonds: the effort into every I element, with its flow as input.

    ``equations``: ``derive_equations(bg, report, method=method)`` when the caller has it already
    (it is not derived again).

    The I elements are the plant (the agents), the rest of the bond graph the
    controller; on each I bond the controller receives ``rdot`` and returns
    ``u = pdot``. For the IPS: ``u = -F(r)^T (f_r(zt) + B F(r) rdot) + nu``.

    >>> from formatrix.graph import Graph
    >>> from formatrix.bondgraph.build import ips_bond_graph
    >>> law = control_law(ips_bond_graph(Graph(2, [(0, 1)])))
    >>> law.velocities
    (v1_x, v1_y, v2_x, v2_y)
    """
    if not isinstance(bg, BondGraph):
        raise FormatrixTypeError(f"`bg` must be a BondGraph, got {type(bg).__name__}")
    eqs = derive_equations(bg, report, method=method) if equations is None else equations
    taken = set(bg.symbol_roles())
    agents, vel, over = [], [], {}
    for e in bg.elements_of("I"):
        b = bg.ports(e.name)[0]
        names = []
        for s in e.state:
            v = ("v" + s[1:]) if s.startswith("p") and len(s) > 1 else f"{s}_flow"
            while v in taken:
                v += "_"
            taken.add(v)
            names.append(sympy.Symbol(v))
        agents.append(e.name)
        vel += names
        over[b.name] = sympy.Matrix(names)
    _, syms, _, efforts, _, _ = _derive(bg, report, method, flow_overrides=over)
    u = []
    for e in bg.elements_of("I"):
        b = bg.ports(e.name)[0]
        u += list(_sign_in(b, e.name) * efforts[b.name])
    storage = tuple(syms[s] for e in bg.elements_of("C") for s in e.state)
    disp = tuple(syms[s] for d in bg.displacements for s in d.names)
    return ControlLaw(agents=tuple(agents), velocities=tuple(vel), u=sympy.Matrix(u), displacements=disp,
                      storage=storage, inputs=eqs.inputs, equations=eqs)


def ips_ph_rhs(graph, *, d: int = 2, with_input: bool = False) -> tuple[tuple, sympy.Matrix]:
    """The pH right-hand side of eq. dynamics_CbI_1, built symbolically from the paper's matrices.

    ``xdot = (J - R) grad W + g nu`` with ``J = [[0, I, 0], [-I, 0, -F^T], [0, F, 0]]``,
    ``R = diag(0, F^T B F, 0)``, ``grad W = (0, M^-1 p, dH/dzt)``, F(r) built entry by
    entry from the positions (``F[k, (i, a)] = -(r_j,a - r_i,a) / z_k``). Independent of
    the bond graph; same symbol names as :func:`~formatrix.bondgraph.build.ips_bond_graph`.

    Returns ``(states, rhs)``: states ``(r, p, zt)`` as sympy symbols, rhs a column.

    >>> from formatrix.graph import Graph
    >>> states, rhs = ips_ph_rhs(Graph(2, [(0, 1)]))
    >>> len(states), rhs.shape
    (9, (9, 1))
    """
    from ..graph import Graph
    from .build import ips_symbols

    if not isinstance(graph, Graph):
        raise FormatrixTypeError(f"`graph` must be a formatrix Graph, got {type(graph).__name__}")
    n, m = graph.n, graph.m
    names = ips_symbols(n, m, d)
    S = sympy.Symbol
    r = [S(s) for s in names["r"]]
    p = sympy.Matrix([S(s) for s in names["p"]])
    zt = [S(s) for s in names["zt"]]
    F = sympy.zeros(m, d * n)
    for k, (i, j) in enumerate(graph.edges.tolist()):
        diff = [r[d * j + a] - r[d * i + a] for a in range(d)]
        z = sympy.sqrt(sum(x**2 for x in diff))
        for a in range(d):
            F[k, d * i + a] = -diff[a] / z
            F[k, d * j + a] = diff[a] / z
    Minv = sympy.diag(*[1 / S(names["m"][i]) for i in range(n) for _ in range(d)])
    B = sympy.diag(*[S(s) for s in names["b"]])
    fr = sympy.Matrix([sympy.Derivative(sympy.Function(h)(q), q) for h, q in zip(names["H"], zt)])
    dn = d * n
    Z = sympy.zeros
    J = sympy.Matrix(sympy.BlockMatrix([[Z(dn, dn), sympy.eye(dn), Z(dn, m)],
                                        [-sympy.eye(dn), Z(dn, dn), -F.T],
                                        [Z(m, dn), F, Z(m, m)]]))
    R = sympy.diag(Z(dn, dn), F.T * B * F, Z(m, m))
    grad = sympy.Matrix.vstack(Z(dn, 1), Minv * p, fr)
    rhs = (J - R) * grad
    if with_input:
        nu = sympy.Matrix([S(s) for s in names["nu"]])
        rhs += sympy.Matrix.vstack(Z(dn, 1), nu, Z(m, 1))
    return tuple(r) + tuple(p) + tuple(zt), rhs


def ips_numeric(model) -> tuple[dict, Callable]:
    """``(values, efforts)`` for :meth:`StateEquations.lambdify` from an :class:`~formatrix.porthamiltonian.IPSModel`.

    ``values`` maps ``m{i}`` to the masses [kg] and ``b{k}`` to the dampers [N s/m];
    ``efforts`` is the coupling's force ``dH/dzt`` [N] on the stacked zt.

    >>> import numpy as np
    >>> from formatrix.graph import Graph
    >>> from formatrix.couplings import QuadraticSpring
    >>> from formatrix.porthamiltonian import IPSModel
    >>> model = IPSModel(graph=Graph(2, [(0, 1)]), coupling=QuadraticSpring(z_star=1.0, k=4.0), damping=[2.0],
    ...                  masses=[1.0, 3.0])
    >>> values, efforts = ips_numeric(model)
    >>> values
    {'m1': 1.0, 'm2': 3.0, 'b1': 2.0}
    """
    from ..porthamiltonian import IPSModel
    from .build import ips_symbols

    if not isinstance(model, IPSModel):
        raise FormatrixTypeError(f"`model` must be an IPSModel, got {type(model).__name__}")
    names = ips_symbols(model.graph.n, model.graph.m, model.d)
    values = {**dict(zip(names["m"], map(float, model.masses))), **dict(zip(names["b"], map(float, model.damping)))}
    return values, model.coupling.force
