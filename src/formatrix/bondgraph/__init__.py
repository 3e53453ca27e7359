"""Bond graphs of the interconnected physical structure (paper Sections III-V, Fig. BG_IF_2).

* :mod:`.model` — the data model (elements I, C, R, Se, Sf, TF, GY, MTF, 0, 1; bonds with
  power direction; multibonds);
* :mod:`.build` — :func:`ips_bond_graph`, the paper's IPS for any formation graph;
* :mod:`.causality` — SCAP (:func:`assign_causality`, :class:`CausalityReport`);
* :mod:`.equations` — state equations with sympy (:func:`derive_equations`,
  :func:`control_law`) and the pH reference (:func:`ips_ph_rhs`);
* :mod:`.export` — JSON, DOT, pictures, ``equations.md`` (:func:`write_bondgraph_outputs`).

See ``docs/bondgraph.md``.
"""

from .build import ips_bond_graph, ips_junction_structure, ips_symbols, mass_spring_damper
from .causality import CausalConflict, CausalityReport, assign_causality
from .equations import (
    ControlLaw,
    StateEquations,
    control_law,
    derive_equations,
    ips_numeric,
    ips_ph_rhs,
    latex_symbol_names,
)
from .export import (
    draw_bond_graph,
    draw_formation_bond_graph,
    equations_markdown,
    formation_layout,
    from_json,
    layout,
    to_dot,
    to_json,
    write_bondgraph_outputs,
    write_formation_picture,
    write_picture,
)
from .model import ELEMENT_KINDS, Bond, BondGraph, BondGraphBuilder, BondGraphError, Displacement, Element

__all__ = [
    "ELEMENT_KINDS",
    "Bond",
    "BondGraph",
    "BondGraphBuilder",
    "BondGraphError",
    "CausalConflict",
    "CausalityReport",
    "ControlLaw",
    "Displacement",
    "Element",
    "StateEquations",
    "assign_causality",
    "control_law",
    "derive_equations",
    "draw_bond_graph",
    "draw_formation_bond_graph",
    "equations_markdown",
    "formation_layout",
    "from_json",
    "ips_bond_graph",
    "ips_junction_structure",
    "ips_numeric",
    "ips_ph_rhs",
    "ips_symbols",
    "latex_symbol_names",
    "layout",
    "mass_spring_damper",
    "to_dot",
    "to_json",
    "write_bondgraph_outputs",
    "write_formation_picture",
    "write_picture",
]
