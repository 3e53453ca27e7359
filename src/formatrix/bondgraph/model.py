"""The bond-graph data model: elements, (multi)bonds with power direction, the whole graph.

A :class:`BondGraph` is an immutable, validated description. It holds

* :class:`Element` objects: one-ports (``I``, ``C``, ``R``, ``Se``, ``Sf``), two-ports
  (``TF``, ``GY``), the multiport modulated transformer ``MTF`` and the junctions
  ``0`` (common effort) and ``1`` (common flow);
* :class:`Bond` objects: ``tail -> head`` is the direction of positive power (the half
  arrow is drawn at the head). A bond of dimension ``dim > 1`` is a multibond: a bundle of
  ``dim`` scalar bonds that share one causal stroke;
* :class:`Displacement` objects: integrated flows used as modulating signals (the agents'
  positions ``r_i = integral of rdot_i dt`` that modulate the Formation Matrix);
* ``definitions``: named auxiliary expressions (``z_k``, ``c_k``, ``s_k``) that moduli may use;
* ``values``: optional numerical parameter values (masses [kg], dampers [N s/m], ...).

Symbols are plain strings (valid Python identifiers) and become sympy symbols in
:mod:`formatrix.bondgraph.equations`.

Constitutive conventions (power positive along the bond, from tail to head):

==========  =====================================================================
``I``       flow ``f = p / m``; state ``p`` with ``dp/dt = e`` (power in)
``C``       ``law="linear"``: ``e = q / C``; ``law="energy"``: ``e = dH/dq``; ``dq/dt = f``
``R``       ``e = R f`` (resistance form) or ``f = e / R`` (conductance form)
``Se/Sf``   effort / flow imposed by the input symbols
``TF``      ``e1 = n e2``, ``f2 = n f1`` (port 1: the bond into the TF, port 2: out of it)
``GY``      ``e1 = r f2``, ``e2 = r f1``
``MTF``     ``e1 = N e2``, ``f2 = N^T f1`` with ``N`` of shape (sum dims in, sum dims out);
            side 1 = the bonds into the MTF, side 2 = the bonds out of it, each in bond order
``0``       equal efforts, ``sum_in f - sum_out f = 0``
``1``       equal flows, ``sum_in e - sum_out e = 0``
==========  =====================================================================
"""

from __future__ import annotations

import keyword
import math
from dataclasses import dataclass, field

from sympy.parsing.sympy_parser import parse_expr

from ..exceptions import FormatrixTypeError, FormatrixValueError, suggest

__all__ = [
    "BondGraphError",
    "ELEMENT_KINDS",
    "Element",
    "Bond",
    "Displacement",
    "BondGraph",
    "BondGraphBuilder",
]


class BondGraphError(FormatrixValueError):
    """A bond graph is malformed, or cannot be given causality / equations."""


#: Every element kind the model knows, with a short description.
ELEMENT_KINDS = {
    "I": "inertia (stores momentum)",
    "C": "capacitance (stores displacement)",
    "R": "resistance (dissipates)",
    "Se": "effort source",
    "Sf": "flow source",
    "TF": "transformer",
    "GY": "gyrator",
    "MTF": "modulated (multiport) transformer",
    "0": "0-junction (common effort)",
    "1": "1-junction (common flow)",
}
ONE_PORTS = frozenset({"I", "C", "R", "Se", "Sf"})
STORAGE = frozenset({"I", "C"})
SOURCES = frozenset({"Se", "Sf"})
JUNCTIONS = frozenset({"0", "1"})
TWO_PORTS = frozenset({"TF", "GY"})
MULTIPORTS = frozenset({"TF", "GY", "MTF"})
_LAWS = {"I": ("linear",), "C": ("linear", "energy"), "R": ("linear",)}
_ROLES = (None, "agent", "ecb", "input", "interconnection")


def _suggest_kind(kind) -> str:
    for k in ELEMENT_KINDS:
        if isinstance(kind, str) and kind.lower() == k.lower():
            return f" (did you mean {k!r}?)"
    return suggest(kind, ELEMENT_KINDS)


def _check_name(value, what: str) -> str:
    if not isinstance(value, str):
        raise FormatrixTypeError(f"{what} must be a string, got {type(value).__name__} {value!r}")
    if not value or value != value.strip():
        raise BondGraphError(f"{what} must be a non-empty string without surrounding spaces, got {value!r}")
    return value


def _check_symbol(value, what: str) -> str:
    _check_name(value, what)
    if not value.isidentifier() or keyword.iskeyword(value):
        raise BondGraphError(f"{what} must be a valid identifier (letters, digits, '_'), got {value!r}")
    return value


def _check_dim(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise FormatrixTypeError(f"{what} must be an integer, got {value!r}")
    if value < 1:
        raise BondGraphError(f"{what} must be >= 1, got {value}")
    return int(value)


def _symbols_tuple(value, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = (value,)
    try:
        out = tuple(value)
    except TypeError as exc:
        raise FormatrixTypeError(f"{what} must be a sequence of symbol names, got {value!r}") from exc
    return tuple(_check_symbol(s, f"{what}[{k}]") for k, s in enumerate(out))


@dataclass(frozen=True, kw_only=True)
class Element:
    """One bond-graph element.

    Parameters
    ----------
    name : str
        Unique name (``"I1"``, ``"1_v1"``, ``"MTF"``).
    kind : str
        One of :data:`ELEMENT_KINDS`.
    dim : int
        Dimension of the (multi)bond of a one-port or junction (every bond at it has
        this dimension). Must stay 1 for TF, GY, MTF (their bonds carry the dimensions).
    parameter : str, optional
        Symbol of the constitutive parameter: mass ``m`` [kg] (I), compliance ``C`` or
        energy function ``H`` (C), ``R`` (R), modulus (TF, GY). For an MTF it only names
        the modulus in labels (``"F^T"``); its entries are in ``modulus``.
    law : str, optional
        ``"linear"`` (default) or, for C, ``"energy"`` (``e = dH/dq``, H a function).
    state : tuple of str
        State symbols of a storage element, one per bond component (``p1_x``, ``p1_y``).
    inputs : tuple of str
        Input symbols of a source, one per bond component (``nu1_x``, ``nu1_y``).
    modulus : tuple of tuple of str
        Modulus matrix of a TF / GY (1 x 1) or MTF (rows: side-1 components, columns:
        side-2 components), entries as sympy expressions in declared symbols.
    invertible : bool, optional
        Whether a TF / GY / MTF may take its inverse causal form. Default: True for TF
        and GY, "modulus is square" for an MTF.
    label : str, optional
        Display label; default ``"kind:parameter"`` (``"I:m1"``) or the kind.
    role, index : optional
        Where the element comes from (``"agent"`` / ``"ecb"`` / ``"input"`` /
        ``"interconnection"`` and the 0-based agent or edge index); used for layouts.

    >>> Element(name="I1", kind="I", parameter="m1", state=("p1",)).display
    'I:m1'
    """

    name: str
    kind: str
    dim: int = 1
    parameter: str | None = None
    law: str | None = None
    state: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    modulus: tuple[tuple[str, ...], ...] = ()
    invertible: bool | None = None
    label: str | None = None
    role: str | None = None
    index: int | None = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        _check_name(self.name, "element `name`")
        who = f"element {self.name!r}"
        if not isinstance(self.kind, str) or self.kind not in ELEMENT_KINDS:
            raise BondGraphError(
                f"{who} has unknown kind {self.kind!r}{_suggest_kind(self.kind)}; "
                f"known kinds: {', '.join(ELEMENT_KINDS)}"
            )
        kind = self.kind
        set_("dim", _check_dim(self.dim, f"`dim` of {who}"))
        if kind in MULTIPORTS and self.dim != 1:
            raise BondGraphError(f"{who} ({kind}) takes its dimensions from its bonds; leave `dim` at 1, got {self.dim}")
        set_("state", _symbols_tuple(self.state, f"`state` of {who}"))
        set_("inputs", _symbols_tuple(self.inputs, f"`inputs` of {who}"))
        if self.parameter is not None:
            if kind == "MTF":
                _check_name(self.parameter, f"`parameter` of {who}")
            else:
                _check_symbol(self.parameter, f"`parameter` of {who}")
        if self.label is not None:
            _check_name(self.label, f"`label` of {who}")
        if self.role not in _ROLES:
            raise BondGraphError(f"{who} has unknown role {self.role!r}; known roles: {', '.join(r for r in _ROLES if r)}")
        if self.index is not None and (isinstance(self.index, bool) or not isinstance(self.index, int) or self.index < 0):
            raise BondGraphError(f"`index` of {who} must be a non-negative integer, got {self.index!r}")
        if self.invertible is not None and not isinstance(self.invertible, bool):
            raise FormatrixTypeError(f"`invertible` of {who} must be True, False or None, got {self.invertible!r}")
        # --- per-kind requirements -------------------------------------------------------
        if kind in STORAGE:
            if len(self.state) != self.dim:
                raise BondGraphError(f"{who} ({kind}, dim {self.dim}) needs {self.dim} state symbol(s), got {len(self.state)}")
        elif self.state:
            raise BondGraphError(f"`state` is only for I and C elements, got it on {kind} element {self.name!r}")
        if kind in SOURCES:
            if len(self.inputs) != self.dim:
                raise BondGraphError(f"{who} ({kind}, dim {self.dim}) needs {self.dim} input symbol(s), got {len(self.inputs)}")
        elif self.inputs:
            raise BondGraphError(f"`inputs` is only for Se and Sf elements, got it on {kind} element {self.name!r}")
        if kind in ("I", "C", "R") and self.parameter is None:
            raise BondGraphError(f"{who} ({kind}) needs a `parameter` symbol (mass, compliance/energy or resistance)")
        if kind in JUNCTIONS | SOURCES and self.parameter is not None:
            raise BondGraphError(f"{kind} element {self.name!r} takes no `parameter`, got {self.parameter!r}")
        if kind in _LAWS:
            law = "linear" if self.law is None else self.law
            if law not in _LAWS[kind]:
                raise BondGraphError(f"{who} ({kind}) has unknown law {law!r}; allowed: {', '.join(_LAWS[kind])}")
            set_("law", law)
        elif self.law is not None:
            raise BondGraphError(f"`law` is only for I, C and R elements, got it on {kind} element {self.name!r}")
        if kind in MULTIPORTS:
            mod = self.modulus
            if not mod and kind in TWO_PORTS and self.parameter is not None:
                mod = ((self.parameter,),)
            if isinstance(mod, str):
                mod = ((mod,),)
            try:
                mod = tuple(tuple(str(v) if isinstance(v, (int, float)) else v for v in row) for row in mod)
            except TypeError as exc:
                raise FormatrixTypeError(f"`modulus` of {who} must be a matrix (list of rows) of expressions") from exc
            if not mod or not mod[0]:
                raise BondGraphError(f"{who} ({kind}) needs a `modulus` (or, for TF/GY, a `parameter`)")
            if any(len(row) != len(mod[0]) for row in mod):
                raise BondGraphError(f"`modulus` of {who} must be rectangular, got row lengths {[len(r) for r in mod]}")
            for r, row in enumerate(mod):
                for c, v in enumerate(row):
                    if not isinstance(v, str) or not v.strip():
                        raise FormatrixTypeError(f"`modulus`[{r}][{c}] of {who} must be an expression string, got {v!r}")
            if kind in TWO_PORTS and (len(mod), len(mod[0])) != (1, 1):
                raise BondGraphError(f"{who} ({kind}) has a scalar modulus, got a {len(mod)} x {len(mod[0])} matrix")
            set_("modulus", mod)
        elif self.modulus:
            raise BondGraphError(f"`modulus` is only for TF, GY and MTF elements, got it on {kind} element {self.name!r}")
        if kind not in MULTIPORTS and self.invertible is not None:
            raise BondGraphError(f"`invertible` is only for TF, GY and MTF elements, got it on {kind} element {self.name!r}")

    @property
    def display(self) -> str:
        """The label drawn in pictures: ``label`` or ``"kind:parameter"`` or the kind."""
        if self.label is not None:
            return self.label
        return f"{self.kind}:{self.parameter}" if self.parameter is not None else self.kind

    @property
    def allows_inverse(self) -> bool:
        """Whether a TF / GY / MTF may take its inverse causal form (needs an invertible modulus)."""
        if self.invertible is not None:
            return self.invertible
        return len(self.modulus) == len(self.modulus[0]) if self.modulus else False

    def to_dict(self) -> dict:
        """Plain-data form (defaults left out), for JSON."""
        out = {"name": self.name, "kind": self.kind}
        for key in ("dim", "parameter", "law", "state", "inputs", "modulus", "invertible", "label", "role", "index"):
            v = getattr(self, key)
            default = _ELEMENT_DEFAULTS[key]
            if key == "law" and self.kind in _LAWS and v == "linear":
                continue
            if key == "modulus" and self.kind in TWO_PORTS and self.parameter is not None and v == ((self.parameter,),):
                continue
            if v != default:
                out[key] = [list(r) for r in v] if key == "modulus" else (list(v) if isinstance(v, tuple) else v)
        return out


_ELEMENT_DEFAULTS = {"dim": 1, "parameter": None, "law": None, "state": (), "inputs": (), "modulus": (),
                     "invertible": None, "label": None, "role": None, "index": None}


@dataclass(frozen=True, kw_only=True)
class Bond:
    """A (multi)bond: positive power flows from ``tail`` to ``head`` (half arrow at the head).

    Parameters
    ----------
    name : str
        Unique bond name (``"1_v1->I1"``).
    tail, head : str
        Names of the elements at the two ends.
    dim : int
        Number of scalar bonds bundled (2 for a planar agent's multibond).

    >>> Bond(name="a", tail="Se", head="1").dim
    1
    """

    name: str
    tail: str
    head: str
    dim: int = 1

    def __post_init__(self):
        _check_name(self.name, "bond `name`")
        _check_name(self.tail, f"`tail` of bond {self.name!r}")
        _check_name(self.head, f"`head` of bond {self.name!r}")
        object.__setattr__(self, "dim", _check_dim(self.dim, f"`dim` of bond {self.name!r}"))
        if self.tail == self.head:
            raise BondGraphError(f"bond {self.name!r} joins element {self.tail!r} to itself; a bond joins two elements")

    def other(self, name: str) -> str:
        """The element at the other end from ``name``."""
        return self.head if name == self.tail else self.tail

    def to_dict(self) -> dict:
        """Plain-data form, for JSON."""
        d = {"name": self.name, "tail": self.tail, "head": self.head}
        if self.dim != 1:
            d["dim"] = self.dim
        return d


@dataclass(frozen=True, kw_only=True)
class Displacement:
    """An integrated flow used as a modulating signal: ``d(names)/dt = common flow of ``of````.

    ``of`` names a 1-junction (its common flow) or a bond (its flow); ``names`` has one
    symbol per component. The IPS uses it for the positions: ``dr_i/dt = rdot_i``.

    >>> Displacement(names=("r1_x", "r1_y"), of="1_v1").names
    ('r1_x', 'r1_y')
    """

    names: tuple[str, ...]
    of: str

    def __post_init__(self):
        object.__setattr__(self, "names", _symbols_tuple(self.names, "displacement `names`"))
        _check_name(self.of, "displacement `of`")
        if not self.names:
            raise BondGraphError(f"the displacement of {self.of!r} needs at least one symbol")

    def to_dict(self) -> dict:
        """Plain-data form, for JSON."""
        return {"names": list(self.names), "of": self.of}


def _parse(expr: str, known: dict, what: str):
    try:
        out = parse_expr(expr, local_dict=dict(known))
    except Exception as exc:  # sympy raises SyntaxError, TokenError, TypeError...
        raise BondGraphError(f"{what} = {expr!r} is not a valid expression: {exc}") from exc
    unknown = sorted(str(s) for s in getattr(out, "free_symbols", ()) if str(s) not in known)
    if unknown:
        raise BondGraphError(
            f"{what} = {expr!r} uses undeclared symbol(s) {', '.join(map(repr, unknown))}"
            f"{suggest(unknown[0], known)}; declare them as states, displacements, parameters or definitions"
        )
    return out


@dataclass(frozen=True, kw_only=True)
class BondGraph:
    """A validated bond graph (see the module docstring for the conventions).

    Parameters
    ----------
    elements : sequence of Element
    bonds : sequence of Bond
    displacements : sequence of Displacement
    definitions : sequence of (name, expression) pairs
        Auxiliary symbols, each may use states, displacements, parameters and earlier
        definitions.
    values : mapping or sequence of (name, value) pairs
        Numerical values of parameters, in SI units (optional).
    parameters : sequence of str
        Further parameter symbols used only in moduli or definitions (e.g. the modulus
        ``n`` of an MTF); element parameters are declared by their elements.
    name : str

    Raises :class:`BondGraphError` naming the offending element or bond: duplicate
    names, a bond to a missing element, a one-port with no or two bonds, a multibond of
    the wrong dimension, a TF without one bond in and one out, an MTF modulus whose shape
    does not match its bonds, an undeclared symbol.

    >>> bg = BondGraph(elements=[Element(name="Se", kind="Se", inputs=("u",)),
    ...                          Element(name="R", kind="R", parameter="b")],
    ...                bonds=[Bond(name="Se->R", tail="Se", head="R")])
    >>> bg.counts()
    {'R': 1, 'Se': 1}
    >>> [b.name for b in bg.ports("R")], bg.element("R").display, bg.symbol_roles()
    (['Se->R'], 'R:b', {'u': 'input', 'b': 'parameter'})
    """

    elements: tuple[Element, ...]
    bonds: tuple[Bond, ...]
    displacements: tuple[Displacement, ...] = ()
    definitions: tuple[tuple[str, str], ...] = ()
    values: tuple[tuple[str, float], ...] = ()
    parameters: tuple[str, ...] = ()
    name: str = "bondgraph"
    _index: dict = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        _check_name(self.name, "bond graph `name`")
        for what, seq, cls in (("elements", self.elements, Element), ("bonds", self.bonds, Bond),
                               ("displacements", self.displacements, Displacement)):
            if isinstance(seq, (str, bytes)) or not hasattr(seq, "__iter__"):
                raise FormatrixTypeError(f"`{what}` must be a sequence of {cls.__name__}, got {type(seq).__name__}")
            seq = tuple(seq)
            for k, item in enumerate(seq):
                if not isinstance(item, cls):
                    raise FormatrixTypeError(f"`{what}`[{k}] must be a {cls.__name__}, got {type(item).__name__}")
            set_(what, seq)
        elements = {}
        for e in self.elements:
            if e.name in elements:
                raise BondGraphError(f"two elements are named {e.name!r}; element names must be unique")
            elements[e.name] = e
        if not elements:
            raise BondGraphError("a bond graph needs at least one element")
        ports = {name: [] for name in elements}
        seen = set()
        for b in self.bonds:
            if b.name in seen:
                raise BondGraphError(f"two bonds are named {b.name!r}; bond names must be unique")
            seen.add(b.name)
            for end in ("tail", "head"):
                target = getattr(b, end)
                if target not in elements:
                    raise BondGraphError(
                        f"bond {b.name!r} has {end} {target!r}, which is not an element of the bond graph"
                        f"{suggest(target, elements)}"
                    )
                ports[target].append(b)
        set_("_index", {"elements": elements, "ports": {k: tuple(v) for k, v in ports.items()},
                        "bonds": {b.name: b for b in self.bonds}})
        for e in self.elements:
            self._check_ports(e, ports[e.name])
        self._check_symbols()

    # --- validation helpers -------------------------------------------------------------
    def _check_ports(self, e: Element, bonds: list):
        who = f"{e.kind} element {e.name!r}"
        if e.kind in ONE_PORTS and len(bonds) != 1:
            raise BondGraphError(f"{who} is a one-port and needs exactly one bond, got {len(bonds)}"
                                 + (f" ({', '.join(b.name for b in bonds)})" if bonds else ""))
        if e.kind in JUNCTIONS and len(bonds) < 2:
            raise BondGraphError(f"{who} needs at least two bonds, got {len(bonds)}")
        if e.kind in ONE_PORTS | JUNCTIONS:
            for b in bonds:
                if b.dim != e.dim:
                    raise BondGraphError(f"bond {b.name!r} has dim {b.dim}, but {who} has dim {e.dim}")
        if e.kind in MULTIPORTS:
            ins = [b for b in bonds if b.head == e.name]
            outs = [b for b in bonds if b.tail == e.name]
            if e.kind in TWO_PORTS:
                if len(ins) != 1 or len(outs) != 1:
                    raise BondGraphError(f"{who} needs one bond in (port 1) and one bond out (port 2), "
                                         f"got {len(ins)} in and {len(outs)} out")
                if ins[0].dim != outs[0].dim:
                    raise BondGraphError(f"{who} joins bonds of different dims ({ins[0].dim} and {outs[0].dim})")
            else:
                if not ins or not outs:
                    raise BondGraphError(f"{who} needs at least one bond in (side 1) and one out (side 2), "
                                         f"got {len(ins)} in and {len(outs)} out")
                shape = (sum(b.dim for b in ins), sum(b.dim for b in outs))
                got = (len(e.modulus), len(e.modulus[0]))
                if got != shape:
                    raise BondGraphError(f"the modulus of {who} has shape {got}, but its bonds need "
                                         f"{shape} (side-1 components x side-2 components)")

    def _check_symbols(self):
        roles = {}

        def declare(sym, role, owner):
            prev = roles.get(sym)
            if prev is not None and (prev[0] != role or role != "parameter"):
                raise BondGraphError(f"symbol {sym!r} is used as {prev[0]} of {prev[1]!r} and as {role} of {owner!r}; "
                                     "each symbol has one role")
            roles[sym] = (role, owner)

        ports = self._index["ports"]
        for e in self.elements:
            for s in e.state:
                declare(s, "state", e.name)
            for s in e.inputs:
                declare(s, "input", e.name)
            if e.parameter is not None and e.kind != "MTF" and not (e.kind in TWO_PORTS and e.modulus != ((e.parameter,),)):
                declare(e.parameter, "parameter", e.name)
        object.__setattr__(self, "parameters", _symbols_tuple(self.parameters, "`parameters`"))
        for sym in self.parameters:
            declare(sym, "parameter", "parameters")
        for dsp in self.displacements:
            tgt = self._index["elements"].get(dsp.of)
            if tgt is not None:
                if tgt.kind != "1":
                    raise BondGraphError(f"displacement {dsp.names} integrates the flow of {dsp.of!r}, a {tgt.kind} "
                                         "element; name a 1-junction or a bond")
                dim = tgt.dim
            elif dsp.of in self._index["bonds"]:
                dim = self._index["bonds"][dsp.of].dim
            else:
                raise BondGraphError(f"displacement {dsp.names} integrates the flow of {dsp.of!r}, which is neither "
                                     f"an element nor a bond{suggest(dsp.of, list(self._index['elements']) + list(self._index['bonds']))}")
            if len(dsp.names) != dim:
                raise BondGraphError(f"displacement of {dsp.of!r} needs {dim} symbol(s), got {len(dsp.names)}")
            for s in dsp.names:
                declare(s, "displacement", dsp.of)
        import sympy

        known = {s: sympy.Symbol(s) for s in roles}
        defs = []
        for k, pair in enumerate(self.definitions):
            if isinstance(pair, (str, bytes)) or len(tuple(pair)) != 2:
                raise BondGraphError(f"`definitions`[{k}] must be a (name, expression) pair, got {pair!r}")
            name, expr = tuple(pair)
            _check_symbol(name, f"`definitions`[{k}] name")
            if not isinstance(expr, str):
                raise FormatrixTypeError(f"definition {name!r} must be an expression string, got {expr!r}")
            _parse(expr, known, f"definition {name!r}")
            declare(name, "definition", "definitions")
            known[name] = sympy.Symbol(name)
            defs.append((name, expr))
        object.__setattr__(self, "definitions", tuple(defs))
        for e in self.elements:
            if e.kind in MULTIPORTS:
                for r, row in enumerate(e.modulus):
                    for c, v in enumerate(row):
                        if v.strip() not in ("0", "1", "-1"):
                            _parse(v, known, f"modulus[{r}][{c}] of {e.kind} {e.name!r}")
        vals = self.values.items() if isinstance(self.values, dict) else self.values
        clean = []
        for pair in vals:
            if isinstance(pair, (str, bytes)) or len(tuple(pair)) != 2:
                raise BondGraphError(f"`values` must be (name, number) pairs, got {pair!r}")
            name, v = tuple(pair)
            if roles.get(name, ("",))[0] != "parameter":
                params = [s for s, r in roles.items() if r[0] == "parameter"]
                raise BondGraphError(f"`values` gives {name!r}, which is not a parameter of the bond graph{suggest(name, params)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise BondGraphError(f"value of {name!r} must be a finite number, got {v!r}")
            clean.append((name, float(v)))
        object.__setattr__(self, "values", tuple(clean))
        object.__setattr__(self, "_index", {**self._index, "roles": roles})

    # --- queries ------------------------------------------------------------------------
    def element(self, name: str) -> Element:
        """The element called ``name`` (error naming the closest match if there is none)."""
        try:
            return self._index["elements"][name]
        except KeyError:
            raise BondGraphError(f"no element named {name!r}{suggest(name, self._index['elements'])}") from None

    def bond(self, name: str) -> Bond:
        """The bond called ``name``."""
        try:
            return self._index["bonds"][name]
        except KeyError:
            raise BondGraphError(f"no bond named {name!r}{suggest(name, self._index['bonds'])}") from None

    def ports(self, name: str) -> tuple[Bond, ...]:
        """The bonds at element ``name``, in bond order."""
        self.element(name)
        return self._index["ports"][name]

    def symbol_roles(self) -> dict[str, str]:
        """Every declared symbol and its role (state, input, parameter, displacement, definition)."""
        return {s: r[0] for s, r in self._index["roles"].items()}

    def elements_of(self, kind: str) -> tuple[Element, ...]:
        """The elements of one kind, in element order."""
        if kind not in ELEMENT_KINDS:
            raise BondGraphError(f"unknown element kind {kind!r}{_suggest_kind(kind)}")
        return tuple(e for e in self.elements if e.kind == kind)

    def counts(self) -> dict[str, int]:
        """Number of elements of each kind present, ``{kind: count}`` in :data:`ELEMENT_KINDS` order."""
        out = {}
        for k in ELEMENT_KINDS:
            c = sum(1 for e in self.elements if e.kind == k)
            if c:
                out[k] = c
        return out

    def scalar_bond_count(self) -> int:
        """Number of scalar bonds (a multibond of dim d counts d)."""
        return sum(b.dim for b in self.bonds)

    # --- plain data -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain-data form (lists, dicts, strings, numbers) for JSON; see :meth:`from_dict`."""
        return {
            "name": self.name,
            "elements": [e.to_dict() for e in self.elements],
            "bonds": [b.to_dict() for b in self.bonds],
            "displacements": [d.to_dict() for d in self.displacements],
            "definitions": [list(p) for p in self.definitions],
            "values": dict(self.values),
            **({"parameters": list(self.parameters)} if self.parameters else {}),
        }

    @classmethod
    def from_dict(cls, data: dict) -> BondGraph:
        """Rebuild from :meth:`to_dict` output; unknown keys are errors.

        >>> bg = BondGraph(elements=[Element(name="Se", kind="Se", inputs=("u",)),
        ...                          Element(name="R", kind="R", parameter="b")],
        ...                bonds=[Bond(name="Se->R", tail="Se", head="R")])
        >>> BondGraph.from_dict(bg.to_dict()) == bg
        True
        """
        if not isinstance(data, dict):
            raise FormatrixTypeError(f"a bond graph description must be a dict, got {type(data).__name__}")
        top = ("name", "elements", "bonds", "displacements", "definitions", "values", "parameters")
        _no_unknown(data, top, "the bond graph")
        items = {"elements": (Element, tuple(_ELEMENT_DEFAULTS) + ("name", "kind")),
                 "bonds": (Bond, ("name", "tail", "head", "dim")),
                 "displacements": (Displacement, ("names", "of"))}
        built = {}
        for key, (klass, fields_) in items.items():
            seq = data.get(key, [])
            if not isinstance(seq, list):
                raise FormatrixTypeError(f"`{key}` must be a list, got {type(seq).__name__}")
            out = []
            for k, item in enumerate(seq):
                if not isinstance(item, dict):
                    raise FormatrixTypeError(f"`{key}`[{k}] must be a dict, got {type(item).__name__}")
                _no_unknown(item, fields_, f"`{key}`[{k}]")
                kw = dict(item)
                for t in ("state", "inputs", "names"):
                    if t in kw and isinstance(kw[t], list):
                        kw[t] = tuple(kw[t])
                if "modulus" in kw and isinstance(kw["modulus"], list):
                    kw["modulus"] = tuple(tuple(r) for r in kw["modulus"])
                try:
                    out.append(klass(**kw))
                except TypeError as exc:
                    raise BondGraphError(f"`{key}`[{k}] is incomplete: {exc}") from exc
            built[key] = tuple(out)
        defs = data.get("definitions", [])
        vals = data.get("values", {})
        if not isinstance(vals, dict):
            raise FormatrixTypeError(f"`values` must be a dict of name -> number, got {type(vals).__name__}")
        params = data.get("parameters", [])
        if not isinstance(params, list):
            raise FormatrixTypeError(f"`parameters` must be a list of symbol names, got {type(params).__name__}")
        return cls(**built, definitions=tuple(tuple(p) for p in defs), values=tuple(vals.items()),
                   parameters=tuple(params), name=data.get("name", "bondgraph"))


def _no_unknown(d: dict, allowed, where: str):
    for key in d:
        if key not in allowed:
            raise BondGraphError(f"unknown key {key!r} in {where}{suggest(key, allowed)}; allowed: {', '.join(allowed)}")


class BondGraphBuilder:
    """A small helper to assemble a :class:`BondGraph` element by element.

    >>> b = BondGraphBuilder("msd")
    >>> b.add("Se", "Se", inputs=("F",)); b.add("1", "1"); b.add("I", "I", parameter="m", state=("p",))
    >>> b.bond("Se", "1"); b.bond("1", "I")
    'Se->1'
    '1->I'
    >>> b.build().counts()
    {'I': 1, 'Se': 1, '1': 1}
    """

    def __init__(self, name: str = "bondgraph"):
        self.name = name
        self._elements: list[Element] = []
        self._bonds: list[Bond] = []
        self._bond_names: set[str] = set()
        self.displacements: list[Displacement] = []
        self.definitions: list[tuple[str, str]] = []
        self.values: dict[str, float] = {}
        self.parameters: list[str] = []

    def add(self, kind: str, name: str, **kw) -> None:
        """Add an element (keywords as for :class:`Element`)."""
        self._elements.append(Element(name=name, kind=kind, **kw))

    def bond(self, tail: str, head: str, *, dim: int = 1, name: str | None = None) -> str:
        """Add a bond with power from ``tail`` to ``head``; returns its name (``"tail->head"``)."""
        if name is None:
            name, k = f"{tail}->{head}", 2
            while name in self._bond_names:
                name, k = f"{tail}->{head}#{k}", k + 1
        self._bonds.append(Bond(name=name, tail=tail, head=head, dim=dim))
        self._bond_names.add(name)
        return name

    def build(self) -> BondGraph:
        """The validated :class:`BondGraph`."""
        return BondGraph(elements=tuple(self._elements), bonds=tuple(self._bonds),
                         displacements=tuple(self.displacements), definitions=tuple(self.definitions),
                         values=tuple(self.values.items()), parameters=tuple(self.parameters), name=self.name)
