"""The bond-graph data model, the IPS builder, JSON / DOT / picture export."""

from __future__ import annotations

import json

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from formatrix.bondgraph import (
    Bond,
    BondGraph,
    BondGraphBuilder,
    BondGraphError,
    Element,
    assign_causality,
    from_json,
    ips_bond_graph,
    mass_spring_damper,
    to_dot,
    to_json,
    write_bondgraph_outputs,
    write_picture,
)
from formatrix.couplings import BarrierSpring
from formatrix.exceptions import FormatrixTypeError, FormatrixValueError
from formatrix.graph import Graph, complete_graph
from paper_data import G1_EDGES, MASS


@pytest.fixture(scope="module")
def g1():
    return Graph(6, G1_EDGES)


@pytest.fixture(scope="module")
def g2():
    return complete_graph(6)


# --- counts -------------------------------------------------------------------------------
@pytest.mark.parametrize("with_input", [False, True])
@pytest.mark.parametrize("which", ["g1", "g2", "pair", "triangle"])
def test_ips_counts(which, with_input, request):
    graph = {"pair": Graph(2, [(0, 1)]), "triangle": Graph(3, [(0, 1), (1, 2), (0, 2)])}.get(which)
    graph = graph or request.getfixturevalue(which)
    n, m = graph.n, graph.m
    bg = ips_bond_graph(graph, with_input=with_input)
    counts = bg.counts()
    assert counts["I"] == n and counts["C"] == m and counts["R"] == m and counts["MTF"] == 1
    assert counts["1"] == n + m
    assert counts.get("Se", 0) == (n if with_input else 0)
    assert set(counts) <= {"I", "C", "R", "MTF", "1", "Se"}
    assert len(bg.bonds) == (3 if with_input else 2) * n + 3 * m
    assert bg.scalar_bond_count() == (3 if with_input else 2) * 2 * n + 3 * m
    # one vector I per agent with a 2-dimensional multibond
    assert all(e.dim == 2 and len(e.state) == 2 for e in bg.elements_of("I"))
    mtf = bg.elements_of("MTF")[0]
    assert (len(mtf.modulus), len(mtf.modulus[0])) == (2 * n, m)


def test_ips_modulus_is_formation_matrix_transpose(g1):
    """The MTF's modulus, evaluated at a configuration, is F(r)^T from geometry."""
    import sympy

    from formatrix.geometry import formation_matrix

    bg = ips_bond_graph(g1)
    rng = np.random.default_rng(3)
    r = rng.normal(size=(6, 2))
    sub = {sympy.Symbol(f"r{i + 1}_{a}"): float(r[i, k]) for i in range(6) for k, a in enumerate("xy")}
    defs = {}
    for name, expr in bg.definitions:
        defs[sympy.Symbol(name)] = sympy.sympify(expr, locals={**{str(s): s for s in sub}, **{str(s): s for s in defs}}).xreplace(defs)
    mtf = bg.elements_of("MTF")[0]
    N = np.array([[float(sympy.sympify(v, locals={str(s): s for s in defs}).xreplace(defs).xreplace(sub)) for v in row]
                  for row in mtf.modulus])
    np.testing.assert_allclose(N, formation_matrix(r, g1.edges).T, rtol=1e-13, atol=1e-15)


def test_ips_names_and_values():
    bg = ips_bond_graph(Graph(2, [(0, 1)]), with_input=True, masses=[1.0, 2.0], damping=3.0)
    assert dict(bg.values) == {"m1": 1.0, "m2": 2.0, "b1": 3.0}
    assert [e.display for e in bg.elements_of("I")] == ["I:m1", "I:m2"]
    assert [e.display for e in bg.elements_of("C")] == ["C:H1"]
    assert [e.display for e in bg.elements_of("R")] == ["R:b1"]
    assert bg.elements_of("MTF")[0].display == "MTF:F^T"
    assert bg.element("I2").state == ("p2_x", "p2_y")
    assert [d.names for d in bg.displacements] == [("r1_x", "r1_y"), ("r2_x", "r2_y")]


def test_ips_other_dimensions():
    bg = ips_bond_graph(Graph(3, [(0, 1), (1, 2)]), d=3)
    assert bg.element("I1").dim == 3
    assert len(bg.elements_of("MTF")[0].modulus) == 9
    with pytest.raises(BondGraphError, match="`d`"):
        ips_bond_graph(Graph(2, [(0, 1)]), d=4)
    with pytest.raises(FormatrixTypeError, match="Graph"):
        ips_bond_graph([(0, 1)])
    with pytest.raises(FormatrixValueError, match="masses"):
        ips_bond_graph(Graph(2, [(0, 1)]), masses=[1.0, -1.0])


# --- validation -----------------------------------------------------------------------------
def _se_r(**over):
    kw = dict(elements=[Element(name="Se", kind="Se", inputs=("u",)), Element(name="R", kind="R", parameter="b")],
              bonds=[Bond(name="Se->R", tail="Se", head="R")])
    kw.update(over)
    return BondGraph(**kw)


def test_bad_input_errors_name_the_culprit():
    with pytest.raises(BondGraphError, match=r"unknown kind 'Q'"):
        Element(name="X", kind="Q")
    with pytest.raises(BondGraphError, match=r"unknown kind 'Mtf'.*did you mean 'MTF'"):
        Element(name="X", kind="Mtf")
    with pytest.raises(BondGraphError, match=r"bond 'Se->Rx' has head 'Rx'.*did you mean 'R'"):
        _se_r(bonds=[Bond(name="Se->Rx", tail="Se", head="Rx")])
    with pytest.raises(BondGraphError, match=r"Se element 'Se' is a one-port and needs exactly one bond, got 0"):
        _se_r(bonds=[])
    with pytest.raises(BondGraphError, match=r"two elements are named 'R'"):
        _se_r(elements=[Element(name="R", kind="R", parameter="b"), Element(name="R", kind="R", parameter="c")])
    with pytest.raises(BondGraphError, match="needs 2 state symbol"):
        Element(name="I", kind="I", dim=2, parameter="m", state=("p",))
    with pytest.raises(BondGraphError, match="needs a `parameter`"):
        Element(name="C", kind="C", state=("q",))
    with pytest.raises(BondGraphError, match="unknown law"):
        Element(name="R", kind="R", parameter="b", law="energy")
    with pytest.raises(BondGraphError, match="joins element 'a' to itself"):
        Bond(name="x", tail="a", head="a")
    with pytest.raises(BondGraphError, match="valid identifier"):
        Element(name="I", kind="I", parameter="m 1", state=("p",))
    with pytest.raises(BondGraphError, match=r"`values` gives 'bb'.*did you mean 'b'"):
        _se_r(values={"bb": 1.0})
    with pytest.raises(BondGraphError, match="symbol 'u' is used as input of 'Se' and as parameter of 'R'"):
        _se_r(elements=[Element(name="Se", kind="Se", inputs=("u",)), Element(name="R", kind="R", parameter="u")])


def test_multiport_validation():
    b = BondGraphBuilder()
    b.add("Se", "Se", inputs=("u",))
    b.add("MTF", "M", modulus=(("k",), ("1",)))
    b.add("R", "R", parameter="k")
    b.bond("Se", "M")
    b.bond("M", "R")
    with pytest.raises(BondGraphError, match=r"modulus of MTF element 'M' has shape \(2, 1\), but its bonds need \(1, 1\)"):
        b.build()
    b = BondGraphBuilder()
    b.add("Se", "Se", inputs=("u",))
    b.add("MTF", "M", modulus=(("w",),))
    b.add("R", "R", parameter="k")
    b.bond("Se", "M")
    b.bond("M", "R")
    with pytest.raises(BondGraphError, match=r"undeclared symbol\(s\) 'w'"):
        b.build()
    b = BondGraphBuilder()
    b.add("Se", "Se", inputs=("u",))
    b.add("TF", "T", parameter="n")
    b.add("R", "R", parameter="k")
    b.add("R", "R2", parameter="k")
    b.bond("Se", "T")
    b.bond("T", "R")
    b.bond("T", "R2")
    with pytest.raises(BondGraphError, match="one bond in .* and one bond out"):
        b.build()


def test_from_dict_rejects_unknown_keys():
    d = mass_spring_damper().to_dict()
    d["elments"] = []
    with pytest.raises(BondGraphError, match=r"unknown key 'elments'.*did you mean 'elements'"):
        BondGraph.from_dict(d)
    d = mass_spring_damper().to_dict()
    d["elements"][0]["colour"] = "red"
    with pytest.raises(BondGraphError, match=r"unknown key 'colour' in `elements`\[0\]"):
        BondGraph.from_dict(d)


# --- JSON -------------------------------------------------------------------------------------
@pytest.mark.parametrize("make", [
    lambda: mass_spring_damper(),
    lambda: ips_bond_graph(Graph(6, G1_EDGES), with_input=True, masses=MASS, damping=20.0),
    lambda: ips_bond_graph(complete_graph(4), with_input=False, d=3),
])
def test_json_round_trip(make):
    bg = make()
    text = to_json(bg)
    back = from_json(text)
    assert back == bg
    assert to_json(back) == text
    assert json.loads(text)["format"] == "formatrix.bondgraph"


def test_json_errors():
    with pytest.raises(BondGraphError, match="not valid JSON"):
        from_json("{nope")
    with pytest.raises(BondGraphError, match="`format`"):
        from_json('{"format": "other", "elements": [], "bonds": []}')
    with pytest.raises(BondGraphError, match="version"):
        from_json('{"version": 99, "elements": [], "bonds": []}')


# --- DOT and pictures ---------------------------------------------------------------------------
def test_dot_contains_every_element_and_bond(g1):
    bg = ips_bond_graph(g1, with_input=True)
    rep = assign_causality(bg)
    dot = to_dot(bg, rep)
    assert dot.startswith('digraph "ips" {') and dot.rstrip().endswith("}")
    for e in bg.elements:
        assert f'"{e.name}" [label="{e.display}"' in dot
    for b in bg.bonds:
        line = next(ln for ln in dot.splitlines() if f'bond="{b.name}"' in ln)
        assert line.strip().startswith(f'"{b.tail}" -> "{b.head}"')
        receiver = rep.stroke_at(b.name)
        assert f'causality="effort to {receiver}"' in line
        assert ('arrowhead="teelvee"' in line) == (receiver == b.head)
        assert ('arrowtail="tee"' in line) == (receiver == b.tail)
        assert "lvee" in line  # half arrow at the power-receiving end


@pytest.mark.parametrize("suffix", [".png", ".svg"])
def test_picture_matplotlib(tmp_path, g2, suffix):
    bg = ips_bond_graph(g2, with_input=True)
    path = write_picture(bg, tmp_path / f"bg{suffix}", engine="matplotlib")
    assert path.exists() and path.stat().st_size > 1000
    if suffix == ".png":
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    else:
        assert b"<svg" in path.read_bytes()[:1000]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"bg{suffix}"]  # no temporary left behind


def test_picture_errors(tmp_path):
    import shutil

    with pytest.raises(BondGraphError, match="format '.gif'"):
        write_picture(mass_spring_damper(), tmp_path / "x.gif")
    with pytest.raises(BondGraphError, match="engine"):
        write_picture(mass_spring_damper(), tmp_path / "x.png", engine="graphviz")
    if shutil.which("dot") is None:
        with pytest.raises(BondGraphError, match="`dot` program"):
            write_picture(mass_spring_damper(), tmp_path / "x.png", engine="dot")


def test_write_bondgraph_outputs(tmp_path, g1):
    out = tmp_path / "out"
    paths = write_bondgraph_outputs(g1, out, coupling=BarrierSpring(z_star=1.5, mu=10.0, m=g1.m), damping=20.0,
                                    masses=MASS, with_input=True, name="paper-G1")
    assert {"json", "dot", "png", "equations"} <= set(paths)
    for p in paths.values():
        assert p.exists() and p.stat().st_size > 0 and p.parent == out
    assert {p.name for p in out.iterdir()} == {p.name for p in paths.values()}  # nothing temporary left
    assert from_json(paths["json"].read_text()) == ips_bond_graph(g1, with_input=True, masses=MASS,
                                                                  damping=20.0, name="paper-G1")
    md = paths["equations"].read_text()
    assert "# Bond graph `paper-G1`" in md
    assert "| I | 6 |" in md and "| C | 9 |" in md and "| R | 9 |" in md and "| MTF | 1 |" in md
    assert "all storage elements in integral causality, no conflicts" in md
    assert r"$$ \dot{p}_{1x} = " in md and r"$$ \dot{\tilde{z}}_{9} = \zeta_{9} $$" in md
    checks = [ln for ln in md.splitlines() if "max relative difference" in ln]
    assert len(checks) == 2 and all(float(ln.rsplit(": ", 1)[1]) < 1e-10 for ln in checks)


def test_write_bondgraph_outputs_errors(tmp_path):
    with pytest.raises(FormatrixTypeError, match="Graph"):
        write_bondgraph_outputs([(0, 1)], tmp_path)
    with pytest.raises(BondGraphError, match="coupling"):
        write_bondgraph_outputs(Graph(2, [(0, 1)]), tmp_path, coupling=BarrierSpring(z_star=1.0, mu=1.0, m=2))


def test_outputs_without_graphviz(tmp_path, monkeypatch):
    import formatrix.bondgraph.export as export

    monkeypatch.setattr(export.shutil, "which", lambda name: None)
    paths = write_bondgraph_outputs(Graph(3, [(0, 1), (1, 2), (0, 2)]), tmp_path, with_input=False)
    assert set(paths) == {"json", "dot", "png", "equations"}
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"
    md = paths["equations"].read_text()
    assert "Checks" not in md  # no numbers given, nothing to check numerically
    assert "1: 3 flow from I, 3 flow from MTF" in md


@pytest.mark.skipif(__import__("shutil").which("dot") is None, reason="Graphviz `dot` is not installed")
def test_outputs_with_graphviz(tmp_path):
    paths = write_bondgraph_outputs(Graph(2, [(0, 1)]), tmp_path)
    assert paths["svg"].read_bytes().lstrip().startswith(b"<?xml") or b"<svg" in paths["svg"].read_bytes()
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"


def test_markdown_for_a_derivative_case():
    from formatrix.bondgraph import equations_markdown

    b = BondGraphBuilder("rigid")
    b.add("Se", "Se", inputs=("F",))
    b.add("1", "1")
    b.add("I", "I1", parameter="m1", state=("p1",))
    b.add("I", "I2", parameter="m2", state=("p2",))
    b.bond("Se", "1")
    b.bond("1", "I1")
    b.bond("1", "I2")
    md = equations_markdown(b.build())
    assert "derivative causality: I2" in md and "No state equations" in md


# --- the picture on the formation (the MTF as its junction structure) ----------------------------
def test_junction_structure_has_the_same_equations():
    """Per edge: MTF -u_k on i, MTF +u_k on j, a 0-junction: the state equations of the one-MTF IPS."""
    import sympy as sp

    from formatrix.bondgraph import derive_equations, ips_junction_structure

    g = Graph(3, [(0, 1), (1, 2), (0, 2)])
    for with_input in (False, True):
        one, expanded = ips_bond_graph(g, with_input=with_input), ips_junction_structure(g, with_input=with_input)
        report = assign_causality(expanded)
        assert report.ok and not report.arbitrary and report.by_kind()["0"] == {"effort from 1": 3}
        a, b = derive_equations(one), derive_equations(expanded, report)
        assert a.states == b.states
        assert all(sp.simplify(x - y) == 0 for x, y in zip(a.rhs_expanded, b.rhs_expanded))
    assert expanded.counts() == {"I": 3, "Se": 3, "MTF": 6, "1": 6, "0": 3, "C": 3, "R": 3}
    assert len(expanded.bonds) == 3 * 3 + 6 * 3


def test_formation_picture_puts_the_agents_on_the_shape_and_draws_each_bond_once(g1):
    """I elements at the target shape (scaled), each bond drawn once with one half arrow at its head and
    one causal stroke at the end SCAP says receives the effort."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from formatrix.bondgraph import draw_formation_bond_graph, formation_layout, ips_junction_structure

    shape = np.array([[0.0, 0.0], [-0.75, -1.299], [0.75, -1.299], [-1.5, -2.598], [0.0, -2.598], [1.5, -2.598]])
    pos = formation_layout(g1, shape)
    I = np.array([pos[f"I{i + 1}"] for i in range(6)])
    scale = np.linalg.norm(I[1] - I[0]) / np.linalg.norm(shape[1] - shape[0])
    assert np.allclose(I - I.mean(axis=0), scale * (shape - shape.mean(axis=0)), atol=1e-9)
    bg = ips_junction_structure(g1, with_input=True)
    assert set(pos) == {e.name for e in bg.elements}
    for k, (i, j) in enumerate(g1.edges.tolist()):   # the 0-junction lies between its agents, near the edge
        z = np.array(pos[f"0_e{k + 1}"])
        assert np.linalg.norm(z - I[i]) > 1.0 and np.linalg.norm(z - I[j]) > 1.0
    ax = draw_formation_bond_graph(g1, shape)
    try:
        report = assign_causality(bg)
        drawn = {}
        for line in ax.get_lines():
            gid = line.get_gid() or ""
            if ":" in gid:
                drawn.setdefault(gid, []).append(np.column_stack(line.get_data()))
        for what in ("bond", "half-arrow", "stroke"):
            assert sorted(g.split(":", 1)[1] for g in drawn if g.startswith(what + ":")) == sorted(b.name for b in bg.bonds)
        assert all(len(v) == 1 for v in drawn.values())
        for b in bg.bonds:
            mid = drawn[f"stroke:{b.name}"][0].mean(axis=0)
            recv = report.stroke_at(b.name)
            other = b.tail if recv == b.head else b.head
            assert np.linalg.norm(mid - pos[recv]) < np.linalg.norm(mid - pos[other]), b.name
            tip = drawn[f"half-arrow:{b.name}"][0][0]
            assert np.linalg.norm(tip - pos[b.head]) < np.linalg.norm(tip - pos[b.tail]), b.name
    finally:
        plt.close(ax.figure)


def test_formation_layout_errors():
    from formatrix.bondgraph import formation_layout, ips_junction_structure

    with pytest.raises(BondGraphError, match=r"\(n, 2\) array with n = 3"):
        formation_layout(Graph(3, [(0, 1), (1, 2)]), np.zeros((2, 2)))
    with pytest.raises(BondGraphError, match="distinct"):
        formation_layout(Graph(2, [(0, 1)]), np.zeros((2, 2)))
    square = Graph(4, [(0, 1), (1, 2), (2, 3), (3, 0)])
    pos = formation_layout(square, with_input=False)        # no shape: the graph's own layout
    assert set(pos) == {e.name for e in ips_junction_structure(square).elements}
