"""SCAP on textbook bond graphs and on the paper's IPS."""

from __future__ import annotations

import pytest

from formatrix.bondgraph import (
    BondGraph,
    BondGraphBuilder,
    BondGraphError,
    assign_causality,
    derive_equations,
    from_json,
    ips_bond_graph,
    to_json,
)
from formatrix.bondgraph.build import mass_spring_damper
from formatrix.graph import Graph, complete_graph


from bondgraph_examples import build as _build, two_mass_chain  # noqa: E402
from paper_data import G1_EDGES  # noqa: E402


def test_mass_spring_damper():
    rep = assign_causality(mass_spring_damper())
    assert rep.ok and rep.causal and not rep.conflicts and not rep.derivative
    assert {n: rep.mode(n) for n in ("Se", "I", "C", "R", "1")} == {
        "Se": "effort out", "I": "integral", "C": "integral", "R": "resistance", "1": "flow from I"}
    # strokes: effort from Se into 1, into I; C and R send effort into the junction
    assert dict(rep.strokes) == {"Se->1": "1", "1->I": "I", "1->C": "1", "1->R": "1"}
    assert rep.arbitrary == ()


def test_two_mass_chain():
    rep = assign_causality(two_mass_chain())
    assert rep.ok
    assert rep.integral == ("I1", "C", "I2")
    assert rep.mode("0") == "effort from C"
    assert rep.mode("1a") == "flow from I" and rep.mode("1b") == "flow from I"
    assert rep.mode("R") == "resistance"


def test_two_inertias_on_one_junction_give_derivative_causality():
    bg = _build([("Se", "Se", dict(inputs=("F",))), ("1", "1", {}),
                 ("I", "I1", dict(parameter="m1", state=("p1",))), ("I", "I2", dict(parameter="m2", state=("p2",)))],
                [("Se", "1"), ("1", "I1"), ("1", "I2")])
    rep = assign_causality(bg)
    assert rep.causal and not rep.ok
    assert rep.derivative == ("I2",) and rep.integral == ("I1",)
    assert "derivative causality: I2" in rep.summary()
    with pytest.raises(BondGraphError, match=r"'I2'.*derivative causality"):
        derive_equations(bg, rep)
    with pytest.raises(BondGraphError, match="derivative causality"):
        derive_equations(bg, method="linear")


def test_rigid_transformer_gives_derivative_causality():
    bg = _build([("Se", "Se", dict(inputs=("T",))), ("1", "1a", {}), ("I", "I1", dict(parameter="J1", state=("h1",))),
                 ("TF", "TF", dict(parameter="n")), ("1", "1b", {}), ("I", "I2", dict(parameter="J2", state=("h2",)))],
                [("Se", "1a"), ("1a", "I1"), ("1a", "TF"), ("TF", "1b"), ("1b", "I2")])
    rep = assign_causality(bg)
    assert rep.derivative == ("I2",) and rep.mode("TF") == "forward" and not rep.conflicts


def test_two_flow_sources_on_a_1_junction_conflict():
    bg = _build([("Sf", "Sf1", dict(inputs=("v1",))), ("Sf", "Sf2", dict(inputs=("v2",))), ("1", "1", {}),
                 ("R", "R", dict(parameter="b"))],
                [("Sf1", "1"), ("Sf2", "1"), ("1", "R")])
    rep = assign_causality(bg)
    assert not rep.ok and not rep.causal
    assert len(rep.conflicts) == 1
    c = rep.conflicts[0]
    assert c.element == "1" and set(c.involved) == {"1", "Sf1", "Sf2"}
    assert "1-junction '1' has its flow set by 2 bonds" in c.message
    assert "'Sf1'" in c.message and "'Sf2'" in c.message
    with pytest.raises(BondGraphError, match="causal conflicts"):
        derive_equations(bg, rep)


def test_two_effort_sources_on_a_0_junction_conflict():
    bg = _build([("Se", "Se1", dict(inputs=("u1",))), ("Se", "Se2", dict(inputs=("u2",))), ("0", "0", {}),
                 ("C", "C", dict(parameter="Ck", state=("q",)))],
                [("Se1", "0"), ("Se2", "0"), ("0", "C")])
    rep = assign_causality(bg)
    assert [c.element for c in rep.conflicts] == ["0"]
    assert "0-junction '0' has its effort set by 2 bonds" in rep.conflicts[0].message
    # the C is forced into derivative causality by the sources as well
    assert rep.mode("C") == "derivative"


def test_gyrator_dc_motor():
    bg = _build([("Se", "V", dict(inputs=("u",))), ("1", "1e", {}), ("R", "Ra", dict(parameter="Ra")),
                 ("I", "L", dict(parameter="La", state=("lam",))), ("GY", "K", dict(parameter="K")),
                 ("1", "1m", {}), ("I", "J", dict(parameter="Jm", state=("h",))), ("R", "bm", dict(parameter="bm"))],
                [("V", "1e"), ("1e", "Ra"), ("1e", "L"), ("1e", "K"), ("K", "1m"), ("1m", "J"), ("1m", "bm")])
    rep = assign_causality(bg)
    assert rep.ok and rep.mode("K") == "impedance"
    assert rep.mode("Ra") == "resistance" and rep.mode("bm") == "resistance"


def test_resistive_loop_is_reported_arbitrary():
    bg = _build([("Se", "Se", dict(inputs=("E",))), ("1", "1", {}), ("R", "R1", dict(parameter="R1")),
                 ("0", "0", {}), ("R", "R2", dict(parameter="R2")), ("1", "1b", {}),
                 ("R", "R3", dict(parameter="R3")), ("I", "I", dict(parameter="m", state=("p",)))],
                [("Se", "1"), ("1", "R1"), ("1", "0"), ("0", "R2"), ("0", "1b"), ("1b", "R3"), ("1b", "I")])
    rep = assign_causality(bg)
    assert rep.ok and rep.arbitrary == ("R1",)
    assert rep.mode("R1") == "resistance" and rep.mode("R2") == "conductance"


@pytest.mark.parametrize("with_input", [False, True])
@pytest.mark.parametrize("graph", [Graph(6, G1_EDGES),
                                   complete_graph(6), complete_graph(5), Graph(2, [(0, 1)])])
def test_paper_ips(graph, with_input):
    """All agents and springs in integral causality, dampers in resistance form, MTF forward."""
    bg = ips_bond_graph(graph, with_input=with_input)
    rep = assign_causality(bg)
    n, m = graph.n, graph.m
    assert rep.ok and rep.arbitrary == ()
    kinds = rep.by_kind()
    assert kinds["I"] == {"integral": n}
    assert kinds["C"] == {"integral": m}
    assert kinds["R"] == {"resistance": m}
    assert kinds["MTF"] == {"forward": 1}
    assert kinds["1"] == {"flow from I": n, "flow from MTF": m}
    if with_input:
        assert kinds["Se"] == {"effort out": n}
    # the agents' bond: the controller gets rdot from I and returns pdot (stroke at I)
    for i in range(n):
        assert rep.stroke_at(f"1_v{i + 1}->I{i + 1}") == f"I{i + 1}"
        assert rep.stroke_at(f"1_v{i + 1}->MTF") == f"1_v{i + 1}"
    for k in range(m):
        assert rep.stroke_at(f"MTF->1_z{k + 1}") == "MTF"


@pytest.mark.parametrize("kind", ["TF", "MTF"])
def test_inverse_transformer_form(kind):
    """A flow source on side 2 forces the inverse form: f1 = f2 / n, e2 = e1 / n."""
    import sympy

    extra = dict(parameter="n") if kind == "TF" else dict(modulus=(("n",),), parameter="N")
    b = BondGraphBuilder()
    b.add("C", "C", parameter="Ck", state=("q",))
    b.add("0", "0")
    b.add(kind, "T", **extra)
    b.add("Sf", "Sf", inputs=("v",))
    b.bond("0", "C")
    b.bond("0", "T")
    b.bond("T", "Sf")
    if kind == "MTF":  # an MTF's modulus symbols are declared as bond-graph parameters
        b.parameters.append("n")
    bg = b.build()
    rep = assign_causality(bg)
    assert rep.ok and rep.mode("T") == "inverse" and rep.mode("C") == "integral"
    eqs = derive_equations(bg)
    q, v, n, C = (sympy.Symbol(x) for x in ("q", "v", "n", "Ck"))
    assert sympy.simplify(eqs.rhs[0] + v / n) == 0
    assert sympy.simplify(eqs.efforts["T->Sf"][0] - q / C / n) == 0
    assert sympy.simplify(derive_equations(bg, method="linear").rhs[0] + v / n) == 0
    assert from_json(to_json(bg)) == bg and isinstance(bg, BondGraph)


def test_non_invertible_mtf_conflict_names_it():
    bg = _build([("C", "C", dict(parameter="Ck", state=("q",))), ("0", "0", {}),
                 ("MTF", "T", dict(modulus=(("2",),), invertible=False)), ("Sf", "Sf", dict(inputs=("v",)))],
                [("0", "C"), ("0", "T"), ("T", "Sf")])
    rep = assign_causality(bg)
    assert not rep.causal
    assert any("MTF 'T'" in c.message or "'T->Sf'" in c.message for c in rep.conflicts)
    assert any("T" in c.involved and "Sf" in c.involved for c in rep.conflicts)
