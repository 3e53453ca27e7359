"""Small textbook bond graphs shared by the bond-graph tests."""

from formatrix.bondgraph import BondGraphBuilder


def build(elements, bonds, name="test"):
    """A bond graph from ``(kind, name, kwargs)`` elements and ``(tail, head)`` bonds."""
    b = BondGraphBuilder(name)
    for kind, nm, kw in elements:
        b.add(kind, nm, **kw)
    for t, h in bonds:
        b.bond(t, h)
    return b.build()


def two_mass_chain():
    """F -> m1 -- spring -- m2 -- friction: Se, 1a(I1), 0(C), 1b(I2, R)."""
    return build(
        [("Se", "Se", dict(inputs=("F",))), ("1", "1a", {}), ("I", "I1", dict(parameter="m1", state=("p1",))),
         ("0", "0", {}), ("C", "C", dict(parameter="Ck", state=("q",))), ("1", "1b", {}),
         ("I", "I2", dict(parameter="m2", state=("p2",))), ("R", "R", dict(parameter="b"))],
        [("Se", "1a"), ("1a", "I1"), ("1a", "0"), ("0", "C"), ("0", "1b"), ("1b", "I2"), ("1b", "R")])
