"""The scenario schema: a TOML document checked for structure and read into typed configuration.

:func:`parse` turns a resolved document (after ``extends``) into a :class:`ScenarioConfig`,
one frozen dataclass per section, with every number a ``float`` (TOML numbers and ``"p/q"``
strings), every list a tuple and every choice checked. The checks made here are the
structural ones: unknown keys (with the closest allowed key suggested), types, choices,
required keys, keys that exclude each other, and the rules that join two sections
(``[graph].generator = 'lattice'`` needs a lattice ``[shape]``). Sizes that depend on the
built graph and every physical value (masses > 0, gains positive definite, ...) are checked
once, by the constructors, when :mod:`formatrix.scenarios.build` makes the model.

>>> cfg = parse({"agents": {"count": 3, "mass": "3/2"}, "initial": {"positions": [[0, 0], [2, 0], [1, 2]]},
...              "graph": {"generator": "complete"}, "ecb": {"mu": 5, "damping": 2, "z_star": 1},
...              "simulation": {"t_end": 1}}, label="tiny.toml")
>>> cfg.name, cfg.agents.mass, cfg.ecb.hamiltonian, cfg.controller.type
('tiny', 1.5, 'barrier', 'none')
"""

from __future__ import annotations

import fractions
import math
import os
from dataclasses import dataclass

from ..exceptions import ScenarioError, suggest

__all__ = ["SCHEMA", "MAX_AGENTS", "QUADROTOR_KEYS", "parse", "ScenarioConfig", "AgentsConfig", "ShapeConfig", "InitialConfig",
           "FromShapeConfig", "GraphConfig", "EcbConfig", "OverrideConfig", "ReferenceConfig", "LeaderConfig",
           "PositionConfig", "ControllerConfig", "OrientationConfig", "SimulationConfig", "OutputsConfig",
           "EventConfig", "DeploymentConfig"]

_ANY = object()

#: Largest team a scenario file may describe.
MAX_AGENTS = 1_000_000

# --------------------------------------------------------------------------------------
# For every table, the keys it may hold and what each must be. Kinds:
#   "number", "int", "str", "bool", "numbers" (number or list of numbers),
#   "matrix" (list of lists of numbers), "list", "table", or a tuple of allowed strings.
# --------------------------------------------------------------------------------------
SCHEMA = {
    "": {"name": "str", "description": "str", "extends": "str", "agents": "table", "initial": "table",
         "graph": "table", "shape": "table", "ecb": "table", "controller": "table", "orientation": "table",
         "simulation": "table", "outputs": "table", "events": "list", "deployment": "table", "unset": "list"},
    "agents": {"names": "list", "count": "int",
               "model": ("omni", "point_mass", "diffdrive", "diffdrive_kinematic", "quadrotor"),
               "dimension": "int", "mass": "numbers", "base_mass": "numbers", "arm": "numbers",
               "wheel_radius": "numbers", "base_inertia": "numbers", "wheel_inertia": "numbers",
               "robot": ("turtlebot3-burger", "gritsbot", "crazyflie2"), "yaw_inertia": "numbers", "track_width": "numbers",
               "hand_offset": "numbers", "max_wheel_speed": "numbers", "max_wheel_torque": "numbers",
               "saturation": "bool", "radius": "numbers", "inertia": _ANY, "thrust_coefficient": "numbers",
               "torque_coefficient": "numbers", "max_thrust": "numbers", "min_thrust": "numbers",
               "ground_height": "number", "ground_rate": "number", "ground_clearance": "number"},
    "initial": {"positions": _ANY, "velocities": "matrix", "angles_deg": "numbers",
                "angular_velocities": "numbers", "zt": "numbers", "attitude_deg": _ANY, "body_rates": _ANY},
    "initial.positions": {"from_shape": "bool", "scale": "number", "rotation_deg": "number", "offset": "numbers",
                          "noise": "number", "seed": "int"},
    "graph": {"edges": "list", "generator": ("complete", "lattice", "henneberg"), "seed": "int"},
    "shape": {"positions": "matrix", "generator": ("lattice",), "rows": "int", "cols": "int", "spacing": "number"},
    "ecb": {"hamiltonian": ("barrier", "quadratic"), "mu": "numbers", "stiffness": "numbers",
            "damping": "numbers", "z_star": _ANY, "law": ("static", "dynamic"), "override": "list"},
    "ecb.override": {"edges": "list", "hamiltonian": ("barrier", "quadratic"), "mu": "numbers",
                     "stiffness": "numbers", "z_star": "numbers"},
    "controller": {"type": ("leader", "position", "none"), "leader": "table", "position": "table"},
    "controller.leader": {"agent": _ANY, "neighbour": _ANY, "KPa": _ANY, "KIa": _ANY, "angle_deg": "number",
                          "reference": "table", "check_target": "bool", "third": _ANY, "azimuth_deg": "number",
                          "elevation_deg": "number", "twist_deg": "number"},
    "controller.position": {"KPs": _ANY, "KDs": _ANY, "rho": "number", "eps": "number", "P": "number",
                            "reference": "table", "frame_angle_deg": "number", "frame_rpy_deg": "numbers",
                            "frame_quaternion": "numbers"},
    "reference": {"type": ("paper_path", "constant", "waypoints", "helix"), "start": "numbers", "displacement": "numbers",
                  "amplitude": "number", "duration": "number", "value": "numbers", "times": "numbers",
                  "points": "matrix", "center": "numbers", "radius": "number", "turns": "number", "climb": "number",
                  "phase_deg": "number"},
    "orientation": {"KP": "numbers", "KD": "numbers", "target_deg": "numbers", "wrap": "bool"},
    "simulation": {"t_end": "number", "method": ("auto", "DOP853", "RK45", "RK23", "Radau", "BDF", "LSODA", "discrete-gradient"),
                   "rtol": "number", "atol": "number", "max_step": "number", "output_dt": "number",
                   "step_limit": "int", "collision_distance": "number", "near_distance": "number"},
    "outputs": {"snapshots": "numbers", "figures": "bool", "animation": "bool", "animation_fps": "int",
                "animation_speed": "number", "animation_dpi": "int"},
    "deployment": {"rate": "number", "delay": "number", "noise_position": "number", "noise_velocity": "number",
                   "noise_angle_deg": "number", "loss": "number", "saturation": "number", "seed": "int"},
    "events": {"at": "number", "remove_edges": "list", "add_edges": "list", "fail_agents": "list",
               "on_loss": ("stop", "continue"), "sensing_range": "number"},
}

#: The keys each reference type takes (besides ``type``).
REFERENCE_KEYS = {"paper_path": ("start", "displacement", "amplitude", "duration"), "constant": ("value",),
                  "waypoints": ("times", "points"),
                  "helix": ("center", "radius", "turns", "climb", "phase_deg", "duration")}
#: The keys a helix reference requires (``phase_deg`` defaults to 0, ``climb`` to 0).
HELIX_REQUIRED = ("center", "radius", "turns", "duration")
OMNI_KEYS = ("base_mass", "arm", "wheel_radius", "base_inertia", "wheel_inertia")
#: The keys of each differential-drive model (``robot`` presets fill the physical ones).
DIFFDRIVE_KEYS = {"diffdrive": ("mass", "yaw_inertia", "wheel_radius", "track_width", "wheel_inertia", "hand_offset",
                                "max_wheel_speed", "max_wheel_torque"),
                  "diffdrive_kinematic": ("mass", "wheel_radius", "track_width", "hand_offset", "max_wheel_speed")}
#: The keys a differential drive needs when no ``robot`` preset is named.
DIFFDRIVE_REQUIRED = {"diffdrive": ("mass", "yaw_inertia", "wheel_radius", "track_width", "wheel_inertia"),
                      "diffdrive_kinematic": ("mass", "wheel_radius", "track_width")}
#: The quadrotor's parameters a file may override (the rest come from the ``robot`` preset).
QUADROTOR_KEYS = ("mass", "arm", "inertia", "thrust_coefficient", "torque_coefficient", "max_thrust", "min_thrust")
#: The ground's keys (robots in space: quadrotors, point masses in d = 3).
GROUND_KEYS = ("ground_height", "ground_rate", "ground_clearance")
#: The strength parameter of each Hamiltonian.
STRENGTH = {"barrier": "mu", "quadratic": "stiffness"}

# A number per item or one for all: a float, or a tuple of floats (a tuple of rows for a matrix).
Numbers = float | tuple
#: An agent as a file names it: a name from [agents].names, or a 0-based index.
AgentRef = str | int


# --------------------------------------------------------------------------------------
# The typed configuration, one dataclass per section
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class AgentsConfig:
    """``[agents]``: the team. A per-agent value is a float (all agents) or a tuple (one each).

    ``mass`` [kg] for point masses; ``base_mass`` [kg], ``arm`` L [m], ``wheel_radius`` R [m],
    ``base_inertia`` I_b [kg m^2], ``wheel_inertia`` J_r [kg m^2] for omni robots (the other
    model's keys are None). Differential drives (``diffdrive``, ``diffdrive_kinematic``):
    ``robot`` (a preset of published specifications), ``mass`` [kg], ``yaw_inertia`` [kg m^2],
    ``wheel_radius`` [m], ``track_width`` [m], ``wheel_inertia`` [kg m^2], ``hand_offset`` l [m],
    ``max_wheel_speed`` [rad/s], ``max_wheel_torque`` [N m] and ``saturation`` (the limits on,
    default True); ``radius`` [m] the body radius (None: the robot model's, L + R for
    omni robots, 0 for point masses).    Quadrotors: the ``robot`` preset ("crazyflie2") and any of ``mass``
    [kg], ``arm`` [m], ``inertia`` (J1, J2, J3) [kg m^2] (or one row per robot),
    ``thrust_coefficient`` [N s^2/rad^2], ``torque_coefficient`` [N m s^2/rad^2], ``max_thrust``
    and ``min_thrust`` [N] per rotor overriding it (None: the preset's). Robots in space (quadrotors,
    point masses in d = 3): ``ground_height`` [m], the height of a standing robot's centre above
    z = 0 (the ground plane plus the landing gear; None: no ground), ``ground_rate`` [1/s], the
    contact's rate, and ``ground_clearance`` [m], the height above it below which a quadrotor's
    attitude loop holds it level (None: :class:`formatrix.Ground`'s defaults).
    """

    names: tuple[str, ...] | None = None
    count: int | None = None
    model: str = "point_mass"
    dimension: int | None = None
    mass: Numbers | None = None
    base_mass: Numbers | None = None
    arm: Numbers | None = None
    wheel_radius: Numbers | None = None
    base_inertia: Numbers | None = None
    wheel_inertia: Numbers | None = None
    robot: str | None = None
    yaw_inertia: Numbers | None = None
    track_width: Numbers | None = None
    hand_offset: Numbers | None = None
    max_wheel_speed: Numbers | None = None
    max_wheel_torque: Numbers | None = None
    saturation: bool = True
    radius: Numbers | None = None
    inertia: Numbers | None = None
    thrust_coefficient: Numbers | None = None
    torque_coefficient: Numbers | None = None
    max_thrust: Numbers | None = None
    min_thrust: Numbers | None = None
    ground_height: float | None = None
    ground_rate: float | None = None
    ground_clearance: float | None = None


@dataclass(frozen=True, kw_only=True)
class ShapeConfig:
    """``[shape]``: the desired shape / VRS, as ``positions`` rows [m] or a triangular lattice."""

    positions: tuple | None = None
    generator: str | None = None
    rows: int | None = None
    cols: int | None = None
    spacing: float = 1.0

    @property
    def given(self) -> bool:
        return self.positions is not None or self.generator is not None


@dataclass(frozen=True, kw_only=True)
class FromShapeConfig:
    """``[initial.positions]`` as a table: the shape scaled, rotated [deg], offset [m] and
    perturbed by seeded Gaussian noise of standard deviation ``noise`` [m]."""

    scale: float = 1.0
    rotation_deg: float = 0.0
    offset: Numbers = 0.0
    noise: float = 0.0
    seed: int = 0


@dataclass(frozen=True, kw_only=True)
class InitialConfig:
    """``[initial]``: positions (rows [m] or :class:`FromShapeConfig`), velocities (rows [m/s]),
    ``angles_deg`` [deg], ``angular_velocities`` [rad/s], ``zt`` [m]; for quadrotors
    ``attitude_deg`` (roll, pitch, yaw) [deg] (Z-Y-X: ``R = Rz(yaw) Ry(pitch) Rx(roll)``) and
    ``body_rates`` [rad/s], each one triple for every robot or one per robot; None where not given."""

    positions: tuple | FromShapeConfig
    velocities: tuple | None = None
    angles_deg: Numbers | None = None
    angular_velocities: Numbers | None = None
    zt: Numbers | None = None
    attitude_deg: Numbers | None = None
    body_rates: Numbers | None = None


@dataclass(frozen=True, kw_only=True)
class GraphConfig:
    """``[graph]``: ``edges`` as pairs of agent references, or a ``generator`` (with ``seed``)."""

    edges: tuple[tuple[AgentRef, AgentRef], ...] | None = None
    generator: str | None = None
    seed: int | None = None


@dataclass(frozen=True, kw_only=True)
class OverrideConfig:
    """One ``[[ecb.override]]``: another Hamiltonian (None: ``[ecb]``'s) on the listed edges."""

    edges: tuple[tuple[AgentRef, AgentRef], ...]
    hamiltonian: str | None = None
    mu: Numbers | None = None
    stiffness: Numbers | None = None
    z_star: Numbers | None = None


@dataclass(frozen=True, kw_only=True)
class EcbConfig:
    """``[ecb]``: Hamiltonian, strength (``mu`` [N] or ``stiffness`` [N/m]), ``damping`` [N s/m],
    ``z_star`` [m] (numbers, or ``"shape"`` / None: the distances in ``[shape]``), law, overrides."""

    hamiltonian: str = "barrier"
    mu: Numbers | None = None
    stiffness: Numbers | None = None
    damping: Numbers
    z_star: Numbers | str | None = None
    law: str = "static"
    overrides: tuple[OverrideConfig, ...] = ()

    def strength(self, kind: str):
        """The ``[ecb]`` value of the strength parameter of Hamiltonian ``kind``, or None."""
        return getattr(self, STRENGTH[kind])


@dataclass(frozen=True, kw_only=True)
class ReferenceConfig:
    """A reference table: ``type`` and only the keys of that type (None: the type's default)."""

    type: str
    start: Numbers | None = None
    displacement: Numbers | None = None
    amplitude: float | None = None
    duration: float | None = None
    value: Numbers | None = None
    times: Numbers | None = None
    points: tuple | None = None
    center: Numbers | None = None
    radius: float | None = None
    turns: float | None = None
    climb: float | None = None
    phase_deg: float | None = None


@dataclass(frozen=True, kw_only=True)
class LeaderConfig:
    """``[controller.leader]``: leader and neighbour, gains ``KPa``, ``KIa`` (number, diagonal or
    matrix), ``angle_deg`` alpha* [deg] (None: the shape's direction of the leader edge), the
    leader's path, and whether T(r*) is checked. In space: the ``third`` agent and the attitude
    targets ``azimuth_deg``, ``elevation_deg``, ``twist_deg`` [deg] (None: the shape's)."""

    agent: AgentRef
    neighbour: AgentRef
    KPa: Numbers
    KIa: Numbers
    angle_deg: float | None
    reference: ReferenceConfig
    check_target: bool = True
    third: AgentRef | None = None
    azimuth_deg: float | None = None
    elevation_deg: float | None = None
    twist_deg: float | None = None


@dataclass(frozen=True, kw_only=True)
class PositionConfig:
    """``[controller.position]``: gains ``KPs`` [N/m], ``KDs`` [N s/m], sliding ``rho`` [N], ``eps``,
    Lyapunov ``P`` (None: I), the frame path r_S(t) and ``frame_angle_deg`` phi_S [deg] (None: 0;
    the yaw in space); in space a constant attitude as ``frame_rpy_deg`` (roll, pitch, yaw) [deg]
    or ``frame_quaternion`` (x, y, z, w), unit."""

    KPs: Numbers
    KDs: Numbers
    rho: float = 0.0
    eps: float = 0.0
    P: float | None = None
    reference: ReferenceConfig
    frame_angle_deg: float | None = None
    frame_rpy_deg: Numbers | None = None
    frame_quaternion: Numbers | None = None


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """``[controller]``: ``type`` and the table of that type (the other is None)."""

    type: str = "none"
    leader: LeaderConfig | None = None
    position: PositionConfig | None = None


@dataclass(frozen=True, kw_only=True)
class OrientationConfig:
    """``[orientation]``: PD gains ``KP`` [1/s^2], ``KD`` [1/s], ``target_deg`` [deg], ``wrap``.

    For quadrotors the gains of the geometric attitude loop per unit inertia (``k_R = J KP``,
    ``k_Omega = J KD``; a number or a (b1, b2, b3) triple, None: the preset's) and ``target_deg``
    the desired yaw; ``wrap`` does not apply."""

    KP: Numbers | None = None
    KD: Numbers | None = None
    target_deg: Numbers = 0.0
    wrap: bool = True


@dataclass(frozen=True, kw_only=True)
class SimulationConfig:
    """``[simulation]``: horizon ``t_end`` [s]; solver options and distances [m] (None: the
    defaults of :class:`~formatrix.simulation.SolverOptions` and :class:`~formatrix.simulation.Problem`)."""

    t_end: float
    method: str | None = None
    rtol: float | None = None
    atol: float | None = None
    max_step: float | None = None
    output_dt: float | None = None
    step_limit: int | None = None
    collision_distance: float | None = None
    near_distance: float | None = None

    def solver_options(self) -> dict:
        """The solver keywords the file gives."""
        return {k: getattr(self, k) for k in ("method", "rtol", "atol", "max_step", "output_dt", "step_limit")
                if getattr(self, k) is not None}


@dataclass(frozen=True, kw_only=True)
class OutputsConfig:
    """``[outputs]``: snapshot times [s] (None when the file lists none: the builder takes the
    start, the quarter times and the end) and what ``formatrix run`` writes; the animation's
    frames per second, playback speed (simulated s per s of video; None: real time up to 20 s,
    else a factor that keeps it within 20 s) and resolution [dpi]."""

    snapshots: tuple[float, ...] | None = None
    figures: bool = True
    animation: bool = True
    animation_fps: int = 10
    animation_speed: float | None = None
    animation_dpi: int = 60


@dataclass(frozen=True, kw_only=True)
class EventConfig:
    """One ``[[events]]`` entry: a topology change at time ``at`` [s] (agents as the file names
    them); ``sensing_range`` [m] (None: any distance), ``on_loss`` "stop" or "continue"."""

    at: float
    remove_edges: tuple[tuple[AgentRef, AgentRef], ...] = ()
    add_edges: tuple[tuple[AgentRef, AgentRef], ...] = ()
    fail_agents: tuple[AgentRef, ...] = ()
    on_loss: str = "stop"
    sensing_range: float | None = None


@dataclass(frozen=True, kw_only=True)
class DeploymentConfig:
    """``[deployment]``: the sampled-data controller (rate [Hz], delay [s], noise, loss,
    saturation, seed), as the file gives it; None: :class:`~formatrix.simulation.Deployment`'s default."""

    rate: float
    delay: float | None = None
    noise_position: float | None = None
    noise_velocity: float | None = None
    noise_angle_deg: float | None = None
    loss: float | None = None
    saturation: float | None = None
    seed: int | None = None

    def given(self) -> dict:
        """The keys the file gives."""
        return {k: v for k, v in vars(self).items() if v is not None}


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    """A whole scenario document, parsed: one field per section.

    ``orientation`` is None when the file has no (or an empty) ``[orientation]`` table.
    """

    name: str
    description: str
    agents: AgentsConfig
    shape: ShapeConfig
    initial: InitialConfig
    graph: GraphConfig
    ecb: EcbConfig
    controller: ControllerConfig
    orientation: OrientationConfig | None
    simulation: SimulationConfig
    outputs: OutputsConfig
    events: tuple[EventConfig, ...] = ()
    deployment: DeploymentConfig | None = None


# --------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------
def _num(value, where):
    """A TOML number, or a 'p/q' string, as float."""
    if isinstance(value, bool):
        raise ScenarioError(f"{where} must be a number, got the boolean {value}")
    if isinstance(value, (int, float)):
        v = float(value)
    elif isinstance(value, str):
        try:
            v = float(fractions.Fraction(value.strip()))
        except (ValueError, ZeroDivisionError):
            raise ScenarioError(f"{where} must be a number or a fraction like \"1/13\", got {value!r}") from None
        except OverflowError:
            raise ScenarioError(f"{where} must be finite, got {value!r}") from None
    else:
        raise ScenarioError(f"{where} must be a number, got {type(value).__name__} {value!r}")
    if not math.isfinite(v):
        raise ScenarioError(f"{where} must be finite, got {value!r}")
    return v


def _short(v):
    s = repr(v)
    return s if len(s) < 60 else s[:57] + "..."


def _numbers(value, where):
    """A number, a list of numbers or a rectangular list of rows, as a float or (nested) tuple."""
    if not isinstance(value, list):
        return _num(value, where)
    if value and isinstance(value[0], list):
        if not all(isinstance(r, list) for r in value):
            raise ScenarioError(f"{where} must be a list of rows (a list of lists of numbers), got {_short(value)}")
        rows = tuple(tuple(_num(v, f"{where}[{i}][{j}]") for j, v in enumerate(r)) for i, r in enumerate(value))
        if len({len(r) for r in rows}) > 1:
            raise ScenarioError(f"{where} must be a rectangular matrix, got rows of lengths {sorted({len(r) for r in rows})}")
        return rows
    return tuple(_num(v, f"{where}[{i}]") for i, v in enumerate(value))


def _check_kind(value, kind, where):
    if kind is _ANY:
        return
    if isinstance(kind, tuple):
        if not isinstance(value, str) or value not in kind:
            raise ScenarioError(f"{where} must be one of {', '.join(repr(k) for k in kind)}, got {value!r}"
                                + (suggest(value, kind) if isinstance(value, str) else ""))
        return
    if kind == "number":
        _num(value, where)
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where} must be an integer, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str):
            raise ScenarioError(f"{where} must be a string, got {value!r}")
    elif kind == "bool":
        if not isinstance(value, bool):
            raise ScenarioError(f"{where} must be true or false, got {value!r}")
    elif kind == "numbers":
        if isinstance(value, list):
            for i, v in enumerate(value):
                _num(v, f"{where}[{i}]")
        else:
            _num(value, where)
    elif kind == "matrix":
        if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
            raise ScenarioError(f"{where} must be a list of rows (a list of lists of numbers), got {_short(value)}")
        for i, row in enumerate(value):
            for j, v in enumerate(row):
                _num(v, f"{where}[{i}][{j}]")
    elif kind == "list":
        if not isinstance(value, list):
            raise ScenarioError(f"{where} must be a list, got {_short(value)}")
    elif kind == "table":
        if not isinstance(value, dict):
            raise ScenarioError(f"{where} must be a table, got {_short(value)}")


def _check_table(table, schema_key, where):
    """Every key of ``table`` is allowed by ``SCHEMA[schema_key]`` and of its kind."""
    spec = SCHEMA[schema_key]
    for key, value in table.items():
        if key not in spec:
            raise ScenarioError(f"unknown key {where}{key!r}{suggest(key, spec)}; allowed here: {', '.join(sorted(spec))}")
        _check_kind(value, spec[key], f"{where}{key}")


def _opt(table, key, where, read=_numbers):
    """``table[key]`` read with ``read``, or None when absent."""
    return read(table[key], f"{where}.{key}") if key in table else None


def _seed(table, where):
    """A random seed: an integer >= 0 (numpy's SeedSequence takes no negative entropy)."""
    seed = table.get("seed", 0)
    if seed < 0:
        raise ScenarioError(f"{where}.seed must be an integer >= 0, got {seed}")
    return seed


def _agent_ref(value, where):
    if isinstance(value, bool):
        raise ScenarioError(f"{where} must name an agent, got {value!r}")
    return value


def _pairs(items, where):
    """A list of ``[i, j]`` agent pairs."""
    out = []
    for q, e in enumerate(items):
        if not isinstance(e, list) or len(e) != 2:
            raise ScenarioError(f"{where}[{q}] must be a pair [i, j], got {_short(e)}")
        out.append((_agent_ref(e[0], f"{where}[{q}][0]"), _agent_ref(e[1], f"{where}[{q}][1]")))
    return tuple(out)


# --------------------------------------------------------------------------------------
# One parser per section
# --------------------------------------------------------------------------------------
def _parse_agents(t: dict) -> AgentsConfig:
    _check_table(t, "agents", "[agents].")
    names = None
    if "names" in t:
        names = tuple(str(x) for x in t["names"])
        if len(set(names)) != len(names):
            raise ScenarioError(f"[agents].names must be distinct, got {t['names']}")
    if "count" in t and names is not None and t["count"] != len(names):
        raise ScenarioError(f"[agents].count = {t['count']} but [agents].names lists {len(names)} agents")
    model = t.get("model", "point_mass")
    for k in GROUND_KEYS[1:]:
        if k in t and "ground_height" not in t:
            raise ScenarioError(f"[agents].{k} needs [agents].ground_height (the height [m] of a standing robot's "
                                "centre): without it there is no ground")
    if model not in ("quadrotor", "point_mass"):
        for k in GROUND_KEYS:
            if k in t:
                raise ScenarioError(f"[agents].{k} applies to robots in space (model 'quadrotor', or 'point_mass' "
                                    f"with dimension 3), not to model {model!r}")
    ground = {k: (_num(t[k], f"[agents].{k}") if k in t else None) for k in GROUND_KEYS}
    if model == "quadrotor":
        for k in sorted(set(t) - set(QUADROTOR_KEYS) - set(GROUND_KEYS) - {"names", "count", "model", "robot",
                                                                            "dimension", "radius"}) + \
                (["dimension"] if t.get("dimension", 3) != 3 else []):
            raise ScenarioError(f"[agents].{k} does not apply to model 'quadrotor' (it takes robot, "
                                f"{', '.join(QUADROTOR_KEYS + GROUND_KEYS)}, radius; quadrotors fly in d = 3)")
        if "inertia" in t:
            _check_kind(t["inertia"], "numbers" if not (isinstance(t["inertia"], list) and t["inertia"]
                                                        and isinstance(t["inertia"][0], list)) else "matrix",
                        "[agents].inertia")
        if t.get("robot", "crazyflie2") != "crazyflie2":
            raise ScenarioError(f"[agents].robot = {t['robot']!r} is a differential drive; quadrotors have the preset 'crazyflie2'")
        return AgentsConfig(names=names, count=t.get("count"), model=model, dimension=3,
                            robot=t.get("robot", "crazyflie2"), **ground,
                            **{k: _opt(t, k, "[agents]") for k in QUADROTOR_KEYS + ("radius",)})
    for k in set(QUADROTOR_KEYS) - set(OMNI_KEYS) - {"mass"}:
        if k in t:
            raise ScenarioError(f"[agents].{k} applies to model 'quadrotor' only")
    dd = DIFFDRIVE_KEYS.get(model, ())
    for k in set(SCHEMA["agents"]) - {"names", "count", "model", "dimension"} - set(OMNI_KEYS) - {"mass", "radius"} \
            - set(QUADROTOR_KEYS) - set(GROUND_KEYS):
        if k in t and not dd and not (k == "max_wheel_torque" and model == "omni"):
            raise ScenarioError(f"[agents].{k} applies to the differential drives only (model = 'diffdrive' or "
                                f"'diffdrive_kinematic'), not to model {model!r}")
    if dd:
        if t.get("robot") == "crazyflie2":
            raise ScenarioError(f"[agents].robot = 'crazyflie2' is a quadrotor; model {model!r} takes "
                                "'turtlebot3-burger' or 'gritsbot'")
        for k in sorted(set(t) - set(dd) - {"names", "count", "model", "robot", "saturation", "radius"}):
            raise ScenarioError(f"[agents].{k} does not apply to model {model!r} (its keys: robot, "
                                f"{', '.join(dd)}, saturation)")
        if "hand_offset" not in t:
            raise ScenarioError("[agents].hand_offset is required: the distance l [m] of the controlled hand point "
                                "ahead of the axle (docs/diffdrive.md)")
        if "robot" not in t:
            for k in DIFFDRIVE_REQUIRED[model]:
                if k not in t:
                    raise ScenarioError(f"[agents].{k} is required (or name a `robot` preset: "
                                        f"{', '.join(SCHEMA['agents']['robot'])})")
        return AgentsConfig(names=names, count=t.get("count"), model=model, robot=t.get("robot"),
                            saturation=t.get("saturation", True), **{k: _opt(t, k, "[agents]") for k in dd + ("radius",)})
    if model == "omni":
        for k in ("mass", "dimension"):
            if k in t:
                raise ScenarioError(f"[agents].{k} does not apply to model 'omni' (give base_mass, arm, wheel_radius, base_inertia, wheel_inertia)")
        for k in OMNI_KEYS:
            if k not in t:
                raise ScenarioError(f"[agents].{k} is required")
    else:
        for k in OMNI_KEYS:
            if k in t:
                raise ScenarioError(f"[agents].{k} applies to model 'omni' only; a point mass has `mass`")
        if "mass" not in t:
            raise ScenarioError("[agents].mass is required")
    return AgentsConfig(names=names, count=t.get("count"), model=model, dimension=t.get("dimension"), **ground,
                        **{k: _opt(t, k, "[agents]") for k in ("mass", "radius", "max_wheel_torque") + OMNI_KEYS})


def _parse_shape(t: dict) -> ShapeConfig:
    _check_table(t, "shape", "[shape].")
    if "positions" in t and "generator" in t:
        raise ScenarioError("[shape] gives both `positions` and `generator`; choose one")
    if t.get("generator") == "lattice":
        for k in ("rows", "cols"):
            if k not in t:
                raise ScenarioError(f"[shape].generator = 'lattice' needs `{k}`")
        rows, cols = t["rows"], t["cols"]
        if rows * cols > MAX_AGENTS:
            raise ScenarioError(f"[shape] lattice must have rows, cols >= 1 and 2..{MAX_AGENTS:,} agents, got {rows} x {cols}")
    return ShapeConfig(positions=_opt(t, "positions", "[shape]"), generator=t.get("generator"), rows=t.get("rows"),
                       cols=t.get("cols"), spacing=_num(t.get("spacing", 1.0), "[shape].spacing"))


def _parse_initial(t: dict) -> InitialConfig:
    _check_table(t, "initial", "[initial].")
    pos = t.get("positions")
    if pos is None:
        raise ScenarioError("[initial].positions is required (a list of rows, or a table with from_shape = true)")
    if isinstance(pos, dict):
        _check_table(pos, "initial.positions", "[initial.positions].")
        if not pos.get("from_shape", False):
            raise ScenarioError("[initial.positions] as a table needs from_shape = true and a [shape]")
        w = "[initial.positions]"
        pos = FromShapeConfig(scale=_num(pos.get("scale", 1.0), f"{w}.scale"),
                              rotation_deg=_num(pos.get("rotation_deg", 0.0), f"{w}.rotation_deg"),
                              offset=_numbers(pos.get("offset", 0.0), f"{w}.offset"),
                              noise=_num(pos.get("noise", 0.0), f"{w}.noise"), seed=_seed(pos, w))
    else:
        _check_kind(pos, "matrix", "[initial].positions")
        pos = _numbers(pos, "[initial].positions")
    for k in ("attitude_deg", "body_rates"):
        if k in t:
            v = t[k]
            _check_kind(v, "matrix" if isinstance(v, list) and v and isinstance(v[0], list) else "numbers",
                        f"[initial].{k}")
    return InitialConfig(positions=pos, **{k: _opt(t, k, "[initial]") for k in
                                           ("velocities", "angles_deg", "angular_velocities", "zt", "attitude_deg",
                                            "body_rates")})


def _parse_graph(t: dict) -> GraphConfig:
    _check_table(t, "graph", "[graph].")
    if "edges" in t and "generator" in t:
        raise ScenarioError("[graph] gives both `edges` and `generator`; choose one")
    if "edges" not in t and "generator" not in t:
        raise ScenarioError("[graph] needs `edges` (a list of [i, j] pairs) or `generator` ('complete', 'lattice', 'henneberg')")
    if t.get("generator") == "henneberg" and "seed" not in t:
        raise ScenarioError("[graph].generator = 'henneberg' needs an integer `seed`")
    edges = _pairs(t["edges"], "[graph].edges") if "edges" in t else None
    return GraphConfig(edges=edges, generator=t.get("generator"), seed=_seed(t, "[graph]") if "seed" in t else None)


def _parse_ecb(t: dict) -> EcbConfig:
    _check_table(t, "ecb", "[ecb].")
    hamiltonian = t.get("hamiltonian", "barrier")
    overrides = []
    for o, ov in enumerate(t.get("override", [])):
        if not isinstance(ov, dict):
            raise ScenarioError(f"[[ecb.override]] entry {o} must be a table, got {_short(ov)}")
        where = f"[[ecb.override]][{o}]"
        _check_table(ov, "ecb.override", f"{where}.")
        if not ov.get("edges"):
            raise ScenarioError(f"{where} needs a non-empty `edges` list")
        _check_strength(ov, ov.get("hamiltonian", hamiltonian), where)
        overrides.append(OverrideConfig(edges=_pairs(ov["edges"], f"{where}.edges"), hamiltonian=ov.get("hamiltonian"),
                                        **{k: _opt(ov, k, where) for k in ("mu", "stiffness", "z_star")}))
    _check_strength(t, hamiltonian, "[ecb]")
    if "damping" not in t:
        raise ScenarioError("[ecb].damping is required")
    z_star = t.get("z_star")
    if not isinstance(z_star, str) and z_star is not None:
        z_star = _numbers(z_star, "[ecb].z_star")
    return EcbConfig(hamiltonian=hamiltonian, mu=_opt(t, "mu", "[ecb]"), stiffness=_opt(t, "stiffness", "[ecb]"),
                     damping=_numbers(t["damping"], "[ecb].damping"), z_star=z_star, law=t.get("law", "static"),
                     overrides=tuple(overrides))


def _check_strength(table, kind, where):
    """A table gives the strength of its own Hamiltonian only."""
    if kind == "barrier" and "stiffness" in table:
        raise ScenarioError(f"{where}: `stiffness` belongs to the 'quadratic' Hamiltonian; the barrier has `mu`")
    if kind == "quadratic" and "mu" in table:
        raise ScenarioError(f"{where}: `mu` belongs to the 'barrier' Hamiltonian; the quadratic spring has `stiffness`")


def _parse_reference(t: dict, where: str) -> ReferenceConfig:
    _check_table(t, "reference", f"{where}.")
    kind = t.get("type")
    if kind is None:
        raise ScenarioError(f"{where}.type is required ('paper_path', 'constant', 'waypoints')")
    keys = REFERENCE_KEYS[kind]
    extra = set(t) - set(keys) - {"type"}
    if extra:
        k = sorted(extra)[0]
        raise ScenarioError(f"{where}.{k} does not apply to a {kind!r} reference{suggest(k, keys)}; it takes {', '.join(sorted(keys))}")
    if kind == "waypoints" and ("times" not in t or "points" not in t):
        raise ScenarioError(f"{where}: a 'waypoints' reference needs `times` and `points`")
    if kind == "helix":
        for k in HELIX_REQUIRED:
            if k not in t:
                raise ScenarioError(f"{where}: a 'helix' reference needs `{k}` ({', '.join(HELIX_REQUIRED)}; "
                                    "`climb` and `phase_deg` default to 0)")
    return ReferenceConfig(type=kind, **{k: _opt(t, k, where) for k in keys})


def _parse_leader(t: dict) -> LeaderConfig:
    w = "[controller.leader]"
    _check_table(t, "controller.leader", f"{w}.")
    for k in ("agent", "neighbour", "KPa", "KIa", "reference"):
        if k not in t:
            raise ScenarioError(f"{w}.{k} is required")
    return LeaderConfig(agent=_agent_ref(t["agent"], f"{w}.agent"), neighbour=_agent_ref(t["neighbour"], f"{w}.neighbour"),
                        KPa=_numbers(t["KPa"], f"{w}.KPa"), KIa=_numbers(t["KIa"], f"{w}.KIa"),
                        angle_deg=_opt(t, "angle_deg", w, _num),
                        reference=_parse_reference(t["reference"], "[controller.leader.reference]"),
                        check_target=t.get("check_target", True),
                        third=_agent_ref(t["third"], f"{w}.third") if "third" in t else None,
                        **{k: _opt(t, k, w, _num) for k in ("azimuth_deg", "elevation_deg", "twist_deg")})


def _parse_position(t: dict) -> PositionConfig:
    w = "[controller.position]"
    _check_table(t, "controller.position", f"{w}.")
    for k in ("KPs", "KDs", "reference"):
        if k not in t:
            raise ScenarioError(f"{w}.{k} is required")
    if "frame_rpy_deg" in t and "frame_quaternion" in t:
        raise ScenarioError(f"{w} gives both `frame_rpy_deg` and `frame_quaternion`; choose one attitude")
    return PositionConfig(KPs=_numbers(t["KPs"], f"{w}.KPs"), KDs=_numbers(t["KDs"], f"{w}.KDs"),
                          rho=_num(t.get("rho", 0.0), f"{w}.rho"), eps=_num(t.get("eps", 0.0), f"{w}.eps"),
                          P=_opt(t, "P", w, _num), reference=_parse_reference(t["reference"], "[controller.position.reference]"),
                          frame_angle_deg=_opt(t, "frame_angle_deg", w, _num),
                          frame_rpy_deg=_opt(t, "frame_rpy_deg", w), frame_quaternion=_opt(t, "frame_quaternion", w))


def _parse_controller(t: dict) -> ControllerConfig:
    _check_table(t, "controller", "[controller].")
    kind = t.get("type", "none")
    for other in ("leader", "position"):
        if other in t and other != kind:
            raise ScenarioError(f"[controller.{other}] is given but [controller].type = {kind!r}")
    if kind != "none" and kind not in t:
        raise ScenarioError(f"[controller].type = {kind!r} needs a [controller.{kind}] table")
    return ControllerConfig(type=kind, leader=_parse_leader(t["leader"]) if kind == "leader" else None,
                            position=_parse_position(t["position"]) if kind == "position" else None)


def _parse_orientation(t: dict) -> OrientationConfig | None:
    _check_table(t, "orientation", "[orientation].")
    if not t:
        return None
    return OrientationConfig(KP=_opt(t, "KP", "[orientation]"), KD=_opt(t, "KD", "[orientation]"),
                             target_deg=_numbers(t.get("target_deg", 0.0), "[orientation].target_deg"),
                             wrap=t.get("wrap", True))


def _parse_simulation(t: dict) -> SimulationConfig:
    _check_table(t, "simulation", "[simulation].")
    if "t_end" not in t:
        raise ScenarioError("[simulation].t_end is required (the horizon, in s)")
    return SimulationConfig(method=t.get("method"), step_limit=t.get("step_limit"), **{k: _opt(t, k, "[simulation]", _num) for k in
                                                       ("t_end", "rtol", "atol", "max_step", "output_dt",
                                                        "collision_distance", "near_distance")})


def _parse_outputs(t: dict) -> OutputsConfig:
    _check_table(t, "outputs", "[outputs].")
    snaps = _numbers(t["snapshots"], "[outputs].snapshots") if "snapshots" in t else None
    if snaps is not None and not isinstance(snaps, tuple):
        snaps = (snaps,)
    return OutputsConfig(snapshots=snaps, figures=t.get("figures", True),
                         animation=t.get("animation", True), animation_fps=t.get("animation_fps", 10),
                         animation_speed=_opt(t, "animation_speed", "[outputs]", _num),
                         animation_dpi=t.get("animation_dpi", 60))


def _parse_deployment(t: dict | None) -> DeploymentConfig | None:
    if t is None:
        return None
    _check_table(t, "deployment", "[deployment].")
    if "rate" not in t:
        raise ScenarioError("[deployment] needs `rate`, the controller's sample rate [Hz]")
    return DeploymentConfig(**{k: (v if k == "seed" else _num(v, f"[deployment].{k}")) for k, v in t.items()})


def _parse_events(items: list) -> tuple[EventConfig, ...]:
    out = []
    for i, ev in enumerate(items):
        if not isinstance(ev, dict):
            raise ScenarioError(f"[[events]] entry {i} must be a table, got {_short(ev)}")
        where = f"[[events]][{i}]"
        _check_table(ev, "events", f"{where}.")
        if "at" not in ev:
            raise ScenarioError(f"{where} needs `at`, the time of the change [s]")
        pairs = {}
        for key in ("remove_edges", "add_edges"):
            val = ev.get(key, [])
            if not all(isinstance(p, list) and len(p) == 2 for p in val):
                raise ScenarioError(f"{where}.{key} must be a list of agent pairs like [[\"1\", \"2\"]], got {_short(val)}")
            pairs[key] = tuple((_agent_ref(a, f"{where}.{key}"), _agent_ref(b, f"{where}.{key}")) for a, b in val)
        out.append(EventConfig(at=_num(ev["at"], f"{where}.at"), **pairs,
                               fail_agents=tuple(_agent_ref(a, f"{where}.fail_agents") for a in ev.get("fail_agents", [])),
                               on_loss=ev.get("on_loss", "stop"), sensing_range=_opt(ev, "sensing_range", where, _num)))
    return tuple(out)


def _check_together(cfg: ScenarioConfig) -> None:
    """The rules that join two sections (in the order the builder meets the sections)."""
    shape = cfg.shape.given
    if cfg.graph.generator == "lattice" and cfg.shape.generator != "lattice":
        raise ScenarioError("[graph].generator = 'lattice' needs [shape].generator = 'lattice' (rows, cols)")
    if cfg.ecb.z_star in (None, "shape") and not shape:
        raise ScenarioError("[ecb].z_star is missing and there is no [shape] to take the distances from")
    if isinstance(cfg.initial.positions, FromShapeConfig) and not shape:
        raise ScenarioError("[initial.positions] as a table needs from_shape = true and a [shape]")
    omni = cfg.agents.model == "omni"
    diffdrive = cfg.agents.model in DIFFDRIVE_KEYS
    if diffdrive and cfg.orientation is not None:
        raise ScenarioError("[orientation] does not apply to differential drives: under hand-point control the "
                            "heading is internal dynamics, no orientation target can be held (docs/diffdrive.md); "
                            "remove [orientation] (`unset = [\"orientation\"]` in a file that extends one)")
    w0 = cfg.initial.angular_velocities
    if diffdrive and w0 is not None and any(w != 0.0 for w in (w0 if isinstance(w0, tuple) else (w0,))):
        raise ScenarioError("[initial].angular_velocities does not apply to differential drives: the yaw rate "
                            "follows from the hand point's velocity, give [initial].velocities of the hand points")
    if diffdrive:
        omni = True    # headings are states; the orientation PD is what they lack
    quad = cfg.agents.model == "quadrotor"
    if not omni and (cfg.initial.angles_deg is not None or cfg.initial.angular_velocities is not None):
        raise ScenarioError("[initial].angles_deg / angular_velocities need rigid-body robots ([agents].model = 'omni')"
                            + ("; a quadrotor's attitude is [initial].attitude_deg and body_rates" if quad else ""))
    if not quad and (cfg.initial.attitude_deg is not None or cfg.initial.body_rates is not None):
        raise ScenarioError("[initial].attitude_deg / body_rates need quadrotors ([agents].model = 'quadrotor')")
    if cfg.initial.zt is not None and cfg.ecb.law != "dynamic":
        raise ScenarioError("[initial].zt is the controller state of the dynamic law; set [ecb].law = 'dynamic'")
    if omni and not diffdrive:
        for k in ("KP", "KD"):
            if cfg.orientation is None or getattr(cfg.orientation, k) is None:
                raise ScenarioError(f"[orientation].{k} is required")
    elif cfg.orientation is not None and not diffdrive and not quad:
        raise ScenarioError("[orientation] needs rigid-body robots ([agents].model = 'omni' or 'quadrotor')")
    if cfg.controller.type == "position" and not shape:
        raise ScenarioError("position control needs the VRS: give [shape].positions")
    for i, ev in enumerate(cfg.events):
        if ev.add_edges and not shape:
            raise ScenarioError(f"[[events]][{i}].add_edges needs a [shape] to take the added edges' rest lengths from")


def parse(doc: dict, *, label: str = "<dict>") -> ScenarioConfig:
    """Check a resolved scenario document's structure and read it into a :class:`ScenarioConfig`.

    ``label`` (the file or scenario name) gives the default ``name``. Raises
    :class:`~formatrix.exceptions.ScenarioError` naming the section and key.
    """
    _check_table(doc, "", "")
    cfg = ScenarioConfig(
        name=doc.get("name") or os.path.splitext(os.path.basename(label))[0],
        description=str(doc.get("description", "")).strip(),
        agents=_parse_agents(doc.get("agents", {})), initial=_parse_initial(doc.get("initial", {})),
        graph=_parse_graph(doc.get("graph", {})), shape=_parse_shape(doc.get("shape", {})),
        ecb=_parse_ecb(doc.get("ecb", {})), controller=_parse_controller(doc.get("controller", {})),
        orientation=_parse_orientation(doc.get("orientation", {})),
        simulation=_parse_simulation(doc.get("simulation", {})), outputs=_parse_outputs(doc.get("outputs", {})),
        deployment=_parse_deployment(doc.get("deployment")), events=_parse_events(doc.get("events", [])))
    _check_together(cfg)
    if cfg.agents.model == "quadrotor" and "wrap" in doc.get("orientation", {}):
        raise ScenarioError("[orientation].wrap does not apply to quadrotors (their attitude loop is on SO(3))")
    return cfg
