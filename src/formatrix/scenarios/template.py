"""Scenario documents written back as TOML a person can read and edit (``formatrix show --toml``,
``formatrix new``).

:func:`dumps` writes a document table by table with each array on one line, and, with
``comments=True``, the meaning and unit of every key the schema knows as a comment beside it.
:func:`new_scenario_text` is what ``formatrix new`` writes: the built-in ``four-robots`` file as
it stands (hand-commented), or any scenario fully resolved and commented.

Values are formatted by tomli-w (a well-kept TOML writer); only the layout is written here,
because tomli-w puts every array element on its own line (a 6 x 2 position table becomes 30 lines).
"""

from __future__ import annotations

import tomllib

import tomli_w

__all__ = ["HELP", "dumps", "new_scenario_text", "TEMPLATE"]

#: The scenario ``formatrix new`` copies when no ``--from`` is given.
TEMPLATE = "four-robots"

#: One line of meaning (and unit) per scenario key, by key path; ``dumps(comments=True)`` writes them.
HELP = {
    "name": "the scenario's name (default: the file name)",
    "description": "one line shown by `formatrix list` and in reports",
    "agents.names": "agent names; edges, the leader and events refer to agents by name",
    "agents.count": "number of agents (when there are no names)",
    "agents.model": '"point_mass" or "omni" (three omni-wheels, rigid body)',
    "agents.mass": "[kg] point mass, one number or one per agent",
    "agents.dimension": "2 (plane) or 3 (space), point masses only",
    "agents.base_mass": "m_b [kg] omni base",
    "agents.arm": "L [m] centre to wheel",
    "agents.wheel_radius": "R [m]",
    "agents.base_inertia": "I_b [kg m^2]",
    "agents.wheel_inertia": "J_r [kg m^2]",
    "agents.radius": "[m] body radius: contacts and near misses are measured between bodies",
    "agents.ground_height": "[m] robots in space: a ground, where a standing robot's centre is (no key: no ground)",
    "agents.ground_rate": "[1/s] the ground contact's rate omega (an impact at v0 sinks at most v0 / (e omega))",
    "agents.ground_clearance": "[m] quadrotors fly level below ground_height + this (take-off, landing)",
    "initial.positions": "[m] one row per agent",
    "initial.velocities": "[m/s] one row per agent",
    "initial.angles_deg": "[deg] headings (omni)",
    "initial.angular_velocities": "[rad/s] (omni)",
    "initial.zt": "[m] the dynamic law's spring states",
    "graph.edges": "ECB pairs [i, j], i the positive end",
    "graph.generator": '"complete", "lattice" or "henneberg"',
    "graph.seed": "seed of the Henneberg generator",
    "shape.positions": "[m] the desired formation (or VRS), one row per agent",
    "ecb.hamiltonian": '"barrier" (mu) or "quadratic" (stiffness)',
    "ecb.mu": "[N] barrier strength",
    "ecb.stiffness": "[N/m] quadratic spring",
    "ecb.damping": "[N s/m] damper b",
    "ecb.z_star": '[m] rest lengths, or "shape"',
    "ecb.law": '"static" or "dynamic"',
    "controller.type": '"leader", "position" or "none"',
    "controller.leader.agent": "the leader",
    "controller.leader.neighbour": "the other end of the leader edge",
    "controller.leader.KPa": "proportional gain (number, 3 diagonal entries or 3x3)",
    "controller.leader.KIa": "integral gain (number, 3 diagonal entries or 3x3)",
    "controller.leader.angle_deg": "[deg] direction of r_L - r_j (default: the shape's)",
    "controller.leader.check_target": "check that T(r*) is nonsingular",
    "controller.position.KPs": "[N/m] proportional gain",
    "controller.position.KDs": "[N s/m] derivative gain",
    "controller.position.rho": "[N] sliding gain (0: no sliding term)",
    "controller.position.eps": "boundary layer of the sliding term",
    "controller.position.P": "Lyapunov right-hand side P = p I",
    "controller.position.frame_angle_deg": "[deg] phi_S of the structure frame",
    "orientation.KP": "[1/s^2] orientation PD",
    "orientation.KD": "[1/s] orientation PD",
    "orientation.target_deg": "[deg] headings to hold",
    "orientation.wrap": "turn the short way",
    "simulation.t_end": "[s] horizon",
    "simulation.method": "DOP853, RK45, RK23, Radau, BDF, LSODA or discrete-gradient",
    "simulation.rtol": "relative tolerance",
    "simulation.atol": "absolute tolerance",
    "simulation.max_step": "[s] largest solver step",
    "simulation.step_limit": "most solver steps of a run (numpy engine); reached: solver_failure",
    "simulation.output_dt": "[s] sample interval of the saved result",
    "simulation.collision_distance": "[m] stop when two bodies come this close",
    "simulation.near_distance": "[m] record near misses closer than this (between bodies)",
    "outputs.snapshots": "[s] times of the plane figures",
    "outputs.figures": "write figures/",
    "outputs.animation": "write the animation",
    "outputs.animation_fps": "[1/s] frames per second of the animation",
    "outputs.animation_speed": "simulated seconds per second of the animation",
    "outputs.animation_dpi": "[dots per inch] resolution of the animation",
    "deployment.rate": "[Hz] controller sample rate",
    "deployment.delay": "[s] measurement-to-actuation delay",
    "deployment.seed": "seed of the deployment's noise and losses",
}


def _value(v) -> str:
    """One TOML value on one line (tomli-w formats the scalars)."""
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    return tomli_w.dumps({"v": v})[4:].rstrip("\n")


def _key(k: str) -> str:
    return tomli_w.dumps({k: 0}).split(" = ")[0]


def _is_tables(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(doc: dict, path: tuple, comments: bool, out: list) -> None:
    plain = [(k, v) for k, v in doc.items() if not isinstance(v, dict) and not _is_tables(v)]
    for k, v in plain:
        line = f"{_key(k)} = {_value(v)}"
        note = HELP.get(".".join(path + (k,))) if comments else None
        out.append(f"{line}  # {note}" if note else line)
    for k, v in doc.items():
        if isinstance(v, dict):
            out.append("")
            out.append(f"[{'.'.join(_key(p) for p in path + (k,))}]")
            _table(v, path + (k,), comments, out)
        elif _is_tables(v):
            for item in v:
                out.append("")
                out.append(f"[[{'.'.join(_key(p) for p in path + (k,))}]]")
                _table(item, path + (k,), comments, out)


def dumps(doc: dict, *, comments: bool = False) -> str:
    """``doc`` as TOML: plain keys first, then one ``[table]`` per sub-table; every array on one
    line; with ``comments``, each known key's meaning and unit beside it (:data:`HELP`).

    >>> print(dumps({"agents": {"mass": 1.5, "names": ["A", "B"]}}, comments=True))
    <BLANKLINE>
    [agents]
    mass = 1.5  # [kg] point mass, one number or one per agent
    names = ["A", "B"]  # agent names; edges, the leader and events refer to agents by name
    <BLANKLINE>
    """
    out: list[str] = []
    _table(doc, (), comments, out)
    text = "\n".join(out) + "\n"
    if tomllib.loads(text) != tomllib.loads(tomli_w.dumps(doc)):   # the layout never changes the data
        raise AssertionError("scenario TOML layout changed the document")  # pragma: no cover
    return text


def new_scenario_text(source: str | None = None) -> str:
    """What ``formatrix new FILE [--from SOURCE]`` writes: the commented ``four-robots`` file as it
    stands, or ``SOURCE`` (a built-in name or a file) fully resolved (no ``extends``, defaults and
    generated edges written out) with the meaning of every key beside it."""
    from importlib import resources

    from .loader import _plain, load_scenario

    if source is None:
        return (resources.files("formatrix.scenarios") / f"{TEMPLATE}.toml").read_text(encoding="utf-8")
    sc = load_scenario(source)
    head = (f"# {sc.name}, fully resolved by `formatrix new --from {source}`: every value written out, the meaning\n"
            "# and unit of each key beside it. It runs as is; the format is in docs/scenarios.md.\n")
    return head + dumps(_plain(sc.to_document()), comments=True)
