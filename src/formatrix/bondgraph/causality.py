"""SCAP: Karnopp's Sequential Causality Assignment Procedure, with diagnostics.

A causal stroke sits at the end of a bond that *receives* the effort (the element at
the other end receives the flow). Constraints:

* ``Se`` sends effort (stroke at the far end); ``Sf`` receives effort (stroke at Sf);
* ``I`` prefers integral causality (receives effort: stroke at I), ``C`` prefers integral
  causality (receives flow: stroke at the far end); ``R`` accepts either (resistance form
  ``e = R f`` with the stroke at the far end, conductance form ``f = e / R``);
* a ``0``-junction takes its common effort from exactly one bond (exactly one stroke at
  the junction), a ``1``-junction its common flow from exactly one bond (exactly one
  stroke away from it): the *strong bond*;
* ``TF`` / ``MTF``: forward form (flow in on side 1, effort in on side 2:
  ``e1 = N e2``, ``f2 = N^T f1``) or, when the modulus is invertible, the inverse form;
  ``GY``: impedance form (flow in on both ports) or, when invertible, admittance form.
  A non-invertible (e.g. non-square) MTF has fixed causality and acts like a source.

Procedure: (1) sources and fixed-causality multiports, each propagated through the
junction and TF/GY/MTF constraints; (2) every storage element still free gets integral
causality, propagated (an I or C forced the other way is in *derivative* causality);
(3) every R still free gets an arbitrary (resistance) causality, propagated; (4) any
bond still free gets an arbitrary causality. A choice that would break a constraint is
tried the other way first; what cannot be satisfied is a *conflict*.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

from ..exceptions import FormatrixTypeError
from .model import JUNCTIONS, MULTIPORTS, BondGraph, BondGraphError

__all__ = ["CausalConflict", "CausalityReport", "assign_causality"]


@dataclass(frozen=True, kw_only=True)
class CausalConflict:
    """A causal constraint that cannot be met.

    Attributes
    ----------
    element : str
        Where the constraint is broken (a junction, a TF/GY/MTF, or a bond's name).
    bonds : tuple of str
        The bonds involved.
    involved : tuple of str
        The elements involved (e.g. the junction and the two flow sources on it).
    message : str
        A sentence naming them.
    """

    element: str
    bonds: tuple[str, ...]
    involved: tuple[str, ...]
    message: str

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True, kw_only=True)
class CausalityReport:
    """The result of :func:`assign_causality`.

    Attributes
    ----------
    strokes : tuple of (bond, element) pairs
        For every bond (bond order), the element at the stroke end, which receives the effort.
    modes : tuple of (element, kind, mode, detail) tuples
        The causality of every element: ``"integral"`` / ``"derivative"`` (I, C),
        ``"resistance"`` / ``"conductance"`` (R), ``"effort out"`` / ``"flow out"``
        (sources), ``"forward"`` / ``"inverse"`` (TF, MTF), ``"impedance"`` /
        ``"admittance"`` (GY), ``"flow from <kind>"`` / ``"effort from <kind>"``
        (junctions; detail: the strong bond), ``"conflict"``.
    conflicts : tuple of CausalConflict
    derivative : tuple of str
        Storage elements in derivative causality.
    integral : tuple of str
        Storage elements in integral causality.
    arbitrary : tuple of str
        R elements, then bonds, whose causality SCAP had to choose freely (a sign of
        algebraic loops).
    steps : tuple of str
        A log of the procedure.

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> rep = assign_causality(mass_spring_damper())
    >>> rep.stroke_at("1->C"), rep.by_kind()["C"]
    ('1', {'integral': 1})
    >>> print(rep.summary().splitlines()[0])
    SCAP: all storage elements in integral causality, no conflicts
    """

    strokes: tuple[tuple[str, str], ...]
    modes: tuple[tuple[str, str, str, str], ...]
    conflicts: tuple[CausalConflict, ...]
    derivative: tuple[str, ...]
    integral: tuple[str, ...]
    arbitrary: tuple[str, ...]
    steps: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True when there is no conflict and every storage element is in integral causality."""
        return not self.conflicts and not self.derivative

    @property
    def causal(self) -> bool:
        """True when there is no conflict (derivative causality allowed)."""
        return not self.conflicts

    def stroke_at(self, bond: str) -> str:
        """The element that receives the effort of ``bond`` (where the stroke is drawn)."""
        for b, r in self.strokes:
            if b == bond:
                return r
        raise BondGraphError(f"no bond named {bond!r} in the causality report")

    def mode(self, element: str) -> str:
        """The causality of ``element`` (see :attr:`modes`)."""
        for name, _, mode, _ in self.modes:
            if name == element:
                return mode
        raise BondGraphError(f"no element named {element!r} in the causality report")

    def by_kind(self) -> dict[str, dict[str, int]]:
        """``{kind: {mode: count}}``, e.g. ``{"I": {"integral": 6}, "R": {"resistance": 9}, ...}``."""
        out: dict[str, Counter] = {}
        for _, kind, mode, _ in self.modes:
            out.setdefault(kind, Counter())[mode] += 1
        return {k: dict(v) for k, v in out.items()}

    def summary(self) -> str:
        """A few lines for people: verdict, causality per kind, conflicts, derivative elements."""
        verdict = ("all storage elements in integral causality, no conflicts" if self.ok else
                   f"{len(self.conflicts)} conflict(s), {len(self.derivative)} element(s) in derivative causality")
        lines = [f"SCAP: {verdict}"]
        for kind, modes in self.by_kind().items():
            lines.append(f"  {kind}: " + ", ".join(f"{c} {m}" for m, c in modes.items()))
        if self.derivative:
            lines.append("  derivative causality: " + ", ".join(self.derivative))
        if self.arbitrary:
            lines.append("  chosen arbitrarily: " + ", ".join(self.arbitrary))
        for c in self.conflicts:
            lines.append(f"  conflict: {c.message}")
        return "\n".join(lines)


class _Scap:
    def __init__(self, bg: BondGraph):
        self.bg = bg
        self.el = {e.name: e for e in bg.elements}
        self.ports = {e.name: bg.ports(e.name) for e in bg.elements}
        self.bonds = {b.name: b for b in bg.bonds}
        self.forms = {e.name: self._forms(e) for e in bg.elements if e.kind in MULTIPORTS}

    # forms of a multiport: dict bond -> "stroke at the element?"
    def _forms(self, e):
        ins = [b.name for b in self.ports[e.name] if b.head == e.name]
        outs = [b.name for b in self.ports[e.name] if b.tail == e.name]
        if e.kind == "GY":
            first = {b: False for b in ins + outs}  # impedance: flow in on both ports
        else:
            first = {**{b: False for b in ins}, **{b: True for b in outs}}  # forward
        forms = [first]
        if e.allows_inverse:
            forms.append({b: not v for b, v in first.items()})
        return forms

    def _rule(self, x: str, assign: dict):
        e = self.el[x]
        if e.kind in JUNCTIONS:
            target = e.kind == "0"  # the setting bond has its stroke at a 0-junction, away from a 1-junction
            setting = [b for b in self.ports[x] if b.name in assign and (assign[b.name] == x) == target]
            free = [b for b in self.ports[x] if b.name not in assign]
            var = "effort" if e.kind == "0" else "flow"
            if len(setting) > 1:
                desc = ", ".join(f"{b.name!r} from {b.other(x)!r}" for b in setting)
                # the junction is over-determined already: every free bond must at least not add to it
                return [(b.name, b.other(x) if target else x) for b in free], CausalConflict(
                    element=x, bonds=tuple(b.name for b in setting),
                    involved=(x,) + tuple(b.other(x) for b in setting),
                    message=(f"{e.kind}-junction {x!r} has its {var} set by {len(setting)} bonds ({desc}); "
                             f"a {e.kind}-junction takes its common {var} from exactly one bond"))
            if len(setting) == 1:
                return [(b.name, b.other(x) if target else x) for b in free], None
            if len(free) == 1:
                b = free[0]
                return [(b.name, x if target else b.other(x))], None
            if not free:
                ports = self.ports[x]
                return [], CausalConflict(
                    element=x, bonds=tuple(b.name for b in ports), involved=(x,) + tuple(b.other(x) for b in ports),
                    message=(f"{e.kind}-junction {x!r} has no bond that sets its {var}: every bond "
                             f"({', '.join(repr(b.name) for b in ports)}) takes its {var} from the junction"))
            return [], None
        if e.kind in MULTIPORTS:
            forms = self.forms[x]
            given = {b.name: assign[b.name] == x for b in self.ports[x] if b.name in assign}
            ok = [f for f in forms if all(f[b] == v for b, v in given.items())]
            if not ok:
                bad = [b for b, v in given.items() if forms[0][b] != v]
                names = ("forward", "inverse") if e.kind != "GY" else ("impedance", "admittance")
                need = (f"its modulus is not invertible, so only the {names[0]} form is allowed"
                        if len(forms) == 1 else f"the bonds mix the {names[0]} and {names[1]} forms")
                return [], CausalConflict(
                    element=x, bonds=tuple(bad), involved=(x,) + tuple(self.bonds[b].other(x) for b in bad),
                    message=(f"{e.kind} {x!r} cannot take the causal strokes on bond(s) "
                             f"{', '.join(repr(b) for b in bad)}: {need}"))
            if len(ok) == 1:
                return [(b, x if at else self.bonds[b].other(x)) for b, at in ok[0].items() if b not in given], None
            return [], None
        return [], None

    def propagate(self, assign: dict, seeds, origin: str) -> list[CausalConflict]:
        conflicts = []
        queue = deque()

        def put(bname, receiver, why):
            prev = assign.get(bname)
            if prev is None:
                assign[bname] = receiver
                b = self.bonds[bname]
                queue.extend((b.tail, b.head))
            elif prev != receiver:
                b = self.bonds[bname]
                conflicts.append(CausalConflict(
                    element=bname, bonds=(bname,), involved=(b.tail, b.head),
                    message=(f"bond {bname!r} between {b.tail!r} and {b.head!r}: {why} needs the effort to go to "
                             f"{receiver!r}, but it already goes to {prev!r}")))

        for bname, receiver in seeds:
            put(bname, receiver, origin)
        while queue:
            x = queue.popleft()
            forced, conflict = self._rule(x, assign)
            if conflict is not None:
                conflicts.append(conflict)
            for bname, receiver in forced:
                put(bname, receiver, f"{self.el[x].kind} {x!r}")
        return conflicts

    def trial(self, assign: dict, options, origin: str):
        """Try each (bond, receiver) option in turn; return (assign, chosen index, conflicts of the first)."""
        first = None
        for k, (bname, receiver) in enumerate(options):
            trial = dict(assign)
            c = self.propagate(trial, [(bname, receiver)], origin)
            if not c:
                return trial, k, []
            if first is None:
                first = (trial, c)
        return first[0], 0, first[1]

    def final_conflicts(self, assign):
        out = []
        for e in self.bg.elements:
            if e.kind in JUNCTIONS or e.kind in MULTIPORTS:
                _, c = self._rule(e.name, assign)
                if c is not None:
                    out.append(c)
            elif e.kind in ("Se", "Sf"):
                b = self.ports[e.name][0]
                want = b.other(e.name) if e.kind == "Se" else e.name
                if assign.get(b.name) != want:
                    out.append(CausalConflict(
                        element=e.name, bonds=(b.name,), involved=(e.name, b.other(e.name)),
                        message=(f"{e.kind} {e.name!r} must {'send' if e.kind == 'Se' else 'receive'} the effort on "
                                 f"bond {b.name!r}, but {b.other(e.name)!r} "
                                 f"{'imposes' if e.kind == 'Se' else 'takes'} it")))
        return out


def _mode(scap: _Scap, e, assign) -> tuple[str, str]:
    x = e.name
    if e.kind in JUNCTIONS:
        target = e.kind == "0"
        setting = [b for b in scap.ports[x] if (assign[b.name] == x) == target]
        if len(setting) != 1:
            return "conflict", ""
        other = scap.el[setting[0].other(x)]
        return f"{'effort' if e.kind == '0' else 'flow'} from {other.kind}", setting[0].name
    if e.kind in MULTIPORTS:
        given = {b.name: assign[b.name] == x for b in scap.ports[x]}
        names = ("impedance", "admittance") if e.kind == "GY" else ("forward", "inverse")
        first = scap._forms(e)[0]
        if given == first:
            return names[0], ""
        if given == {b: not v for b, v in first.items()}:
            return (names[1], "") if e.allows_inverse else ("conflict", "")
        return "conflict", ""
    b = scap.ports[x][0]
    at = assign[b.name] == x
    if e.kind == "Se":
        return ("effort out", b.name) if not at else ("conflict", b.name)
    if e.kind == "Sf":
        return ("flow out", b.name) if at else ("conflict", b.name)
    if e.kind == "I":
        return ("integral" if at else "derivative"), b.name
    if e.kind == "C":
        return ("integral" if not at else "derivative"), b.name
    return ("resistance" if not at else "conductance"), b.name  # R


def assign_causality(bg: BondGraph) -> CausalityReport:
    """Assign causality with Karnopp's SCAP (preferred integral causality) and report.

    Parameters
    ----------
    bg : BondGraph

    Returns
    -------
    CausalityReport
        Strokes of every bond, causality of every element, conflicts (naming the
        elements involved), storage elements in derivative causality.

    >>> from formatrix.bondgraph.build import mass_spring_damper
    >>> rep = assign_causality(mass_spring_damper())
    >>> rep.ok, rep.mode("I"), rep.mode("C"), rep.mode("R")
    (True, 'integral', 'integral', 'resistance')
    """
    if not isinstance(bg, BondGraph):
        raise FormatrixTypeError(f"`bg` must be a BondGraph, got {type(bg).__name__}")
    scap = _Scap(bg)
    assign: dict[str, str] = {}
    conflicts: list[CausalConflict] = []
    steps: list[str] = []
    derivative_notes = []
    arbitrary: list[str] = []
    # (1) sources and fixed-causality multiports
    seeds = []
    fixed = []
    for e in bg.elements:
        if e.kind in ("Se", "Sf"):
            b = scap.ports[e.name][0]
            seeds.append((b.name, b.other(e.name) if e.kind == "Se" else e.name))
        elif e.kind in MULTIPORTS and len(scap.forms[e.name]) == 1:
            fixed.append(e.name)
            for bname, at in scap.forms[e.name][0].items():
                seeds.append((bname, e.name if at else scap.bonds[bname].other(e.name)))
    conflicts += scap.propagate(assign, seeds, "a source or fixed-causality multiport")
    steps.append(f"1. sources and fixed-causality multiports ({len(seeds)} strokes"
                 + (f"; fixed: {', '.join(fixed)}" if fixed else "") + f"): {len(assign)} of {len(bg.bonds)} bonds assigned")
    # (2) storage elements, preferred integral causality
    chosen = 0
    for e in bg.elements:
        if e.kind not in ("I", "C"):
            continue
        b = scap.ports[e.name][0]
        if b.name in assign:
            continue
        integral = e.name if e.kind == "I" else b.other(e.name)
        derivative = b.other(e.name) if e.kind == "I" else e.name
        assign, k, c = scap.trial(assign, [(b.name, integral), (b.name, derivative)], f"integral causality of {e.name!r}")
        chosen += 1
        if c:
            conflicts += c
        elif k == 1:
            derivative_notes.append(f"integral causality of {e.name!r} would break a constraint; derivative instead")
    steps.append(f"2. storage elements: {chosen} chosen in integral causality, {len(assign)} bonds assigned")
    steps += [f"   {s}" for s in derivative_notes]
    # (3) R elements, arbitrary (resistance first)
    for e in bg.elements:
        if e.kind != "R":
            continue
        b = scap.ports[e.name][0]
        if b.name in assign:
            continue
        assign, _, c = scap.trial(assign, [(b.name, b.other(e.name)), (b.name, e.name)], f"causality of {e.name!r}")
        conflicts += c
        arbitrary.append(e.name)
    steps.append(f"3. resistors chosen arbitrarily: {', '.join(arbitrary) or 'none'}")
    # (4) any remaining bond
    rest = []
    for b in bg.bonds:
        if b.name in assign:
            continue
        assign, _, c = scap.trial(assign, [(b.name, b.head), (b.name, b.tail)], f"causality of bond {b.name!r}")
        conflicts += c
        rest.append(b.name)
    arbitrary += rest
    steps.append(f"4. bonds chosen arbitrarily: {', '.join(rest) or 'none'}")
    # final check and classification
    final = scap.final_conflicts(assign)
    seen = set()
    unique = []
    for c in conflicts + final:
        key = (c.element, c.bonds)
        if key not in seen and (c in final or c.element in scap.bonds):
            seen.add(key)
            unique.append(c)
    modes = []
    for e in bg.elements:
        mode, detail = _mode(scap, e, assign)
        modes.append((e.name, e.kind, mode, detail))
    deriv = tuple(n for n, k, m, _ in modes if k in ("I", "C") and m == "derivative")
    integ = tuple(n for n, k, m, _ in modes if k in ("I", "C") and m == "integral")
    return CausalityReport(
        strokes=tuple((b.name, assign[b.name]) for b in bg.bonds), modes=tuple(modes), conflicts=tuple(unique),
        derivative=deriv, integral=integ, arbitrary=tuple(arbitrary), steps=tuple(steps))
