"""The design holds: imports go one way, engines only solve, and a new coupling is one class
in one file that every engine runs (the worked example of docs/architecture.md, executed)."""

import ast
import pathlib
import re

import numpy as np
import pytest

import formatrix as fx

SRC = pathlib.Path(fx.__file__).parent
DOCS = SRC.parent.parent / "docs"

#: The layers of the package docstring and docs/architecture.md, lowest first.
LAYERS = [
    {"exceptions", "_validate", "_backend", "_io"},
    {"graph"},
    {"geometry", "rigidity"},
    {"couplings", "agents", "diffdrive", "quadrotor", "references", "porthamiltonian"},
    {"controllers"},
    {"closedloop", "_literal"},
    {"simulation", "engines", "batch", "control"},
    {"scenarios"},
    {"analysis", "linearization", "margins", "plots", "plots3d", "animation", "report", "bondgraph", "studies", "drives"},
    {"cli"},
]
RANK = {name: k for k, layer in enumerate(LAYERS) for name in layer}


def _modules():
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).with_suffix("")
        parts = rel.parts
        if parts == ("__init__",):
            continue
        yield path, parts


def _imports(path, parts):
    """Top-level formatrix modules imported by a module (relative or absolute, at any depth)."""
    tree = ast.parse(path.read_text())
    package = list(parts[:-1])          # the module's package inside formatrix
    if parts[-1] == "__init__":
        package = list(parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
                target = base + (node.module.split(".") if node.module else [])
                if target:
                    out.add(target[0])
                else:                                   # from . import x
                    out.update(a.name.split(".")[0] for a in node.names)
            elif node.module and node.module.split(".")[0] == "formatrix":
                mod = node.module.split(".")
                if len(mod) > 1:
                    out.add(mod[1])
                else:
                    out.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            for a in node.names:
                mod = a.name.split(".")
                if mod[0] == "formatrix" and len(mod) > 1:
                    out.add(mod[1])
    return out


def test_every_module_has_a_layer():
    top = {parts[0] for _, parts in _modules()}
    assert top <= set(RANK), f"modules without a layer: {sorted(top - set(RANK))}"


@pytest.mark.parametrize("path,parts", list(_modules()), ids=lambda v: "/".join(v) if isinstance(v, tuple) else "")
def test_imports_go_one_way(path, parts):
    own = RANK[parts[0]]
    for name in _imports(path, parts):
        if name == parts[0] or name not in RANK:    # within the same subpackage, or a name of __init__
            continue
        assert RANK[name] <= own, (f"{'/'.join(parts)} (layer {own}) imports {name} (layer {RANK[name]}): "
                                   "a lower layer must not import a higher one")


@pytest.mark.parametrize("package", ["engines", "control"])
def test_engines_and_the_controller_alone_do_not_know_the_laws(package):
    """The engines and the controller alone import no law, plant or reference: they only
    integrate ClosedLoop.rhs or evaluate ClosedLoop.commands."""
    for path in sorted((SRC / package).glob("*.py")):
        imported = _imports(path, (package, path.stem))
        laws = imported & {"couplings", "agents", "references", "controllers", "geometry"}
        assert not laws, f"{package}/{path.name} imports {sorted(laws)}"


def test_no_private_scipy_import():
    for path, parts in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else (
                [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for name in names:
                mod = name.split(".")
                assert not (mod[0] == "scipy" and any(m.startswith("_") for m in mod)), \
                    f"{'/'.join(parts)} imports the private module {name}"


def _example_code():
    text = (DOCS / "architecture.md").read_text()
    head = text.index("## Worked example")
    block = re.search(r"```python\n(.*?)```", text[head:], re.S)
    return block.group(1)


def test_worked_example_adds_a_coupling_in_one_file(leader_result):
    """docs/architecture.md's new coupling: one class, run by the numpy engine and, with the
    extra, the JAX engine, which agree; its force is the derivative of its energy; the run is
    not the paper's (``leader_result``: the barrier springs, the session's shared 3 s run; the example
    runs the same 3 s, all that this comparison reads)."""
    pytest.importorskip("jax")
    ns = {}
    exec(compile(_example_code(), "docs/architecture.md", "exec"), ns)
    a, b = ns["with_numpy"], ns["with_jax"]
    assert a.status == b.status == "success"
    assert b.solver_stats["nsteps"] == a.solver_stats["nsteps"]
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-8)
    spring = ns["springs"]
    zt = np.linspace(-0.9, 2.0, 9)[:, None] * np.ones(spring.m)
    h = 1e-6
    np.testing.assert_allclose(spring.force(zt), (spring.energy(zt + h) - spring.energy(zt - h)) / (2 * h),
                               rtol=1e-6, atol=1e-8)
    assert np.all(spring.energy(np.zeros(spring.m)) == 0.0)
    # the new law is not the paper's barrier: the run differs from paper-leader's (same start)
    np.testing.assert_allclose(leader_result.positions[0], a.positions[0])
    t = 3.0
    assert np.abs(leader_result.positions[leader_result.at(t)] - a.positions[a.at(t)]).max() > 1e-3
    assert leader_result.t[leader_result.at(t)] == a.t[a.at(t)] == t
