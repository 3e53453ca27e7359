"""A self-contained HTML report: figures embedded, the paper's claims checked.

:func:`write_report` writes one HTML5 page, every figure embedded as a base64 ``data:``
URI (the page needs no other file), one section per scenario with a table
"what the paper claims / what formatrix measured / holds?". :func:`paper_claims` computes
those rows for the paper's scenarios (Section IX) from a :class:`~formatrix.simulation.Result`.
"""

from __future__ import annotations

import base64
import html
import math
import os
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from ._io import write_text
from .exceptions import FormatrixTypeError, FormatrixValueError

__all__ = ["Claim", "ReportEntry", "paper_claims", "space_claims", "write_report", "entry_from_folder",
           "scenario_entry", "parameter_rows", "PAPER_SCENARIOS", "PARAMETER_LABELS", "SUMMARY_LABELS"]

#: The scenarios :func:`paper_claims` knows.
PAPER_SCENARIOS = ("paper-leader", "paper-position", "paper-position-no-omega")

# acceptance thresholds (units in the names)
LEADER_ZT_M = 1e-3          # final max |zt| [m]
LEADER_AT_XY_M = 1e-3       # final |at_xy| [m]
LEADER_AT_ALPHA_DEG = 0.1   # final |alpha error| [deg]
STOP_SPEED_M_S = 1e-3       # largest agent speed at t_end [m/s]
LEADER_FORMATION_M = 1e-3
ORIENTATION_DEG = 0.1       # final max |phi* - phi| [deg]
POSITION_FINAL_M = 1e-6     # final |rt| and max |zt| [m]
TOPOLOGY_TIME_S = 10.0      # "formed by t = 10 s"
TOPOLOGY_RT_M = 1e-2        # |rt(10 s)| [m]
OMEGA_AFTER_S = 20.0        # |omega| small after this time [s]
OMEGA_SMALL_N = 1e-3        # max |omega| after OMEGA_AFTER_S [N]
PAPER_MIN_DISTANCE_M = 0.9  # the paper's figure (position control with omega)
RECON_MIN_DISTANCE_M = 0.7  # what this reconstruction guarantees
NO_OMEGA_WRONG_RT_M = 1.0   # a "wrong" equilibrium: final |rt| above this [m]
NO_OMEGA_MIN_DISTANCE_M = 0.99  # "above 1 m"; the initial condition has a pair exactly 1.0 m apart
LYAPUNOV_REL_TOL = 1e-9     # V "never increases": per-sample rise below this x V(0) [J/J]
SPACE_FORMATION_M = 1e-3    # a run in space: final distance to the desired formation / VRS points [m]
SPACE_MIN_DISTANCE_M = 0.25 # a run in space: no two agents closer than this [m]


@dataclass(frozen=True)
class Claim:
    """One row of the claims table: what the paper claims, what was measured, whether it holds.

    >>> Claim("paper-leader", "the MAS stops", "max speed 1e-5 m/s", True).holds
    True
    """

    scenario: str
    claim: str
    measured: str
    holds: bool

    def __post_init__(self):
        if isinstance(self.holds, (bool, np.bool_)):
            object.__setattr__(self, "holds", bool(self.holds))
        else:
            raise FormatrixTypeError(f"`holds` must be a bool, got {type(self.holds).__name__} ({self.holds!r})")
        for name in ("scenario", "claim", "measured"):
            if not isinstance(getattr(self, name), str):
                raise FormatrixTypeError(f"`{name}` must be a str, got {type(getattr(self, name)).__name__}")


@dataclass(frozen=True)
class ReportEntry:
    """One section of the report (one scenario or run).

    name : short id (the section's anchor), title : heading, description : a paragraph
    (shown once; not when it repeats the title), figures : paths of PNG/GIF/JPEG/SVG files to
    embed, claims : :class:`Claim` rows, summary : key -> value (shown as a table of labelled
    quantities with units, :data:`SUMMARY_LABELS`), links : ``(text, relative_href)`` pairs
    (e.g. the animation or the result file next to the page), parameters : ``(group,
    quantity, value with unit)`` rows (:func:`parameter_rows`), bondgraph : the path of the
    bond-graph picture (embedded, like the figures).

    >>> ReportEntry("paper-leader", "Leader agent control").figures
    ()
    """

    name: str
    title: str
    description: str = ""
    figures: tuple = ()
    claims: tuple = ()
    summary: dict = field(default_factory=dict)
    links: tuple = ()
    parameters: tuple = ()
    bondgraph: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise FormatrixValueError(f"`name` must be a non-empty str, got {self.name!r}")
        object.__setattr__(self, "figures", tuple(os.fspath(f) for f in self.figures))
        claims = tuple(self.claims)
        for c in claims:
            if not isinstance(c, Claim):
                raise FormatrixTypeError(f"`claims` must hold Claim rows, got {type(c).__name__}")
        object.__setattr__(self, "claims", claims)
        object.__setattr__(self, "summary", dict(self.summary))
        links = []
        for link in self.links:
            if not (isinstance(link, (tuple, list)) and len(link) == 2):
                raise FormatrixValueError(f"`links` must hold (text, relative_href) pairs, got {link!r}")
            links.append((str(link[0]), str(link[1])))
        object.__setattr__(self, "links", tuple(links))
        rows = []
        for row in self.parameters:
            if not (isinstance(row, (tuple, list)) and len(row) == 3):
                raise FormatrixValueError(f"`parameters` must hold (group, quantity, value) rows, got {row!r}")
            rows.append(tuple(str(x) for x in row))
        object.__setattr__(self, "parameters", tuple(rows))
        if self.bondgraph is not None:
            object.__setattr__(self, "bondgraph", os.fspath(self.bondgraph))


# ---------------------------------------------------------------------- the paper's claims
def _g(v, unit="", digits=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{float(v):.{digits}g}{(' ' + unit) if unit else ''}"


def _max_speed(result, k=-1) -> float:
    return float(np.max(np.linalg.norm(result.velocities[k], axis=-1)))


def paper_claims(name: str, result) -> list[Claim]:
    """The paper's claims for scenario ``name``, measured on ``result``.

    ``"paper-leader"``: distances reach z*, at -> 0 once a* is constant, the MAS stops,
    the orientation is reached. ``"paper-position-no-omega"``: it settles at a wrong
    equilibrium, distances stay above 1 m, V_p never increases. ``"paper-position"``: rt
    and zt -> 0, topology formed by 10 s, |omega| -> 0 without chattering, distances above
    0.9 m (the paper's figure) and above 0.7 m (this reconstruction). Any other name: no
    claims (an empty list), except a run in space, which gets :func:`space_claims`. A run that
    stopped early verifies nothing about its end: every
    row then holds False and says why.

    >>> paper_claims("my-own-run", None)
    []
    """
    if name not in PAPER_SCENARIOS:
        return space_claims(name, result) if result is not None and result.positions.shape[2] == 3 else []
    rows = []
    t = result.t
    t_last = float(t[-1])
    complete = result.status == "success"
    stopped = "" if complete else f" (run stopped at t = {t_last:.4g} s: {result.status})"

    def add(claim, measured, ok):
        rows.append(Claim(name, claim, measured + stopped, bool(ok) and complete))

    at_end = f"at t = {t_last:.4g} s"
    if name == "paper-leader":
        zt = float(np.max(np.abs(result.distance_errors[-1])))
        add("the distances between agents reach their desired values",
            f"max |z̃| = {_g(zt, 'm')} {at_end} (need < {_g(LEADER_ZT_M, 'm')})", zt < LEADER_ZT_M)
        at = result.leader_error[-1]
        axy = float(np.hypot(at[0], at[1]))
        aal = float(abs(np.degrees(at[2])))
        add("the error ã tends to zero once a* is constant (t ≥ 50 s)",
            f"|ã_xy| = {_g(axy, 'm')}, |α̃| = {_g(aal, 'deg')} {at_end} "
            f"(need < {_g(LEADER_AT_XY_M, 'm')}, < {_g(LEADER_AT_ALPHA_DEG, 'deg')})",
            axy < LEADER_AT_XY_M and aal < LEADER_AT_ALPHA_DEG)
        v = _max_speed(result)
        add("the MAS comes to a stop", f"largest agent speed {_g(v, 'm/s')} {at_end} (need < {_g(STOP_SPEED_M_S, 'm/s')})",
            v < STOP_SPEED_M_S)
        if "angle_error" in result.dataset:
            ang = float(np.degrees(np.max(np.abs(result.dataset["angle_error"].values[-1]))))
            add("the desired orientation is reached",
                f"max |φ̃| = {_g(ang, 'deg')} {at_end} (need < {_g(ORIENTATION_DEG, 'deg')})", ang < ORIENTATION_DEG)
        else:
            add("the desired orientation is reached", "no angles in this run (point masses)", False)
        from .analysis import leader_formation_target

        form = leader_formation_target(result)
        if form is not None:
            dev = float(np.max(np.linalg.norm(result.positions[-1] - form[-1], axis=1)))
            add("the MAS takes the desired topology and orientation (not a mirror image, Remark 7)",
                f"largest distance to the shape placed at a* {_g(dev, 'm')} {at_end} (need < {_g(LEADER_FORMATION_M, 'm')})",
                dev < LEADER_FORMATION_M)
    elif name == "paper-position-no-omega":
        rt = float(result.position_error_norm[-1])
        zt = float(np.max(np.abs(result.distance_errors[-1])))
        v = _max_speed(result)
        add("without ω the MAS settles at an equilibrium that is not the desired one",
            f"|r̃| = {_g(rt, 'm')}, max |z̃| = {_g(zt, 'm')}, largest speed {_g(v, 'm/s')} {at_end} "
            f"(need |r̃| > {_g(NO_OMEGA_WRONG_RT_M, 'm')}, speed < {_g(STOP_SPEED_M_S, 'm/s')})",
            rt > NO_OMEGA_WRONG_RT_M and v < STOP_SPEED_M_S)
        dmin, tmin = result.min_pair_distance, result.min_pair_distance_time
        add("collisions are avoided: all distances stay above 1 m",
            f"min distance over all pairs {dmin:.3f} m at t = {tmin:.4g} s "
            f"(need ≥ {_g(NO_OMEGA_MIN_DISTANCE_M, 'm')}: the initial condition has a pair exactly 1.0 m apart)",
            dmin >= NO_OMEGA_MIN_DISTANCE_M)
        V = result.lyapunov
        rise = float(np.max(np.diff(V))) if V.size > 1 else 0.0
        tol = LYAPUNOV_REL_TOL * max(1.0, abs(float(V[0])))
        add("V_p never increases (Lyapunov stability)",
            f"largest change of V_p between samples {_g(rise, 'J')} (a rise must stay below {_g(tol, 'J')})", rise <= tol)
    elif name == "paper-position":
        rt = float(result.position_error_norm[-1])
        zt = float(np.max(np.abs(result.distance_errors[-1])))
        add("with ω, r̃ and z̃ tend to zero",
            f"|r̃| = {_g(rt, 'm')}, max |z̃| = {_g(zt, 'm')} {at_end} (need both < {_g(POSITION_FINAL_M, 'm')})",
            rt < POSITION_FINAL_M and zt < POSITION_FINAL_M)
        if t_last >= TOPOLOGY_TIME_S - 1e-9:
            k = result.at(TOPOLOGY_TIME_S)
            r10 = float(result.position_error_norm[k])
            add("the desired topology is formed by t = 10 s",
                f"|r̃(10 s)| = {_g(r10, 'm')} (need < {_g(TOPOLOGY_RT_M, 'm')})", r10 < TOPOLOGY_RT_M)
        else:
            add("the desired topology is formed by t = 10 s", f"the run ends at t = {t_last:.4g} s, before 10 s", False)
        late = t >= OMEGA_AFTER_S
        if np.any(late):
            w = float(np.max(result.omega_norm[late]))
            add("|ω| tends to zero without chattering",
                f"max |ω| for t ≥ {OMEGA_AFTER_S:g} s = {_g(w, 'N')} (need < {_g(OMEGA_SMALL_N, 'N')})", w < OMEGA_SMALL_N)
        else:
            add("|ω| tends to zero without chattering", f"the run ends at t = {t_last:.4g} s, before {OMEGA_AFTER_S:g} s", False)
        dmin, tmin = result.min_pair_distance, result.min_pair_distance_time
        where = f"min distance over all pairs {dmin:.3f} m at t = {tmin:.4g} s"
        add("distances stay above 0.9 m (the paper's figure)", f"{where} (need ≥ {PAPER_MIN_DISTANCE_M:g} m)",
            dmin >= PAPER_MIN_DISTANCE_M)
        add("distances stay above 0.7 m (this reconstruction's threshold)", f"{where} (need ≥ {RECON_MIN_DISTANCE_M:g} m)",
            dmin >= RECON_MIN_DISTANCE_M)
        if "rho_margin" in result.dataset:
            margin = result.rho_margin
            bad = np.flatnonzero(margin <= 0)
            until = f"violated until t = {t[bad[-1]]:.3g} s" if bad.size else "holds at every sample"
            add("the hypothesis ρ > ‖Fᵀf‖ of Proposition 6 holds along the run",
                f"min (ρ − ‖Fᵀf‖) = {_g(float(np.min(margin)), 'N')}; {until}", not bad.size)
    return rows


def space_claims(name: str, result) -> list[Claim]:
    """The claims checked for a run in space (leader or position control, ``docs/leader3d.md``):
    the team converges to the desired formation (leader control: the shape placed at a*; position
    control: the VRS points) within :data:`SPACE_FORMATION_M`, the distances reach z*, and no two
    agents come closer than :data:`SPACE_MIN_DISTANCE_M` (min pair distance over the run); for
    quadrotors, the rotor thrusts the plant applied stay within their limits.

    Parameters
    ----------
    name : str
        The scenario's name (the rows' first column).
    result : Result
        A run in d = 3.
    """
    from .analysis import summary

    rows = []
    t_last = float(result.t[-1])
    complete = result.status == "success"
    stopped = "" if complete else f" (run stopped at t = {t_last:.4g} s: {result.status})"
    at_end = f"at t = {t_last:.4g} s"

    def add(claim, measured, ok):
        rows.append(Claim(name, claim, measured + stopped, bool(ok) and complete))

    s = summary(result)
    err = s.get("final_formation_error") if result.controller == "leader" else s.get("final_position_error_norm")
    if err is not None:
        leader = result.controller == "leader"
        what = "the formation placed at a*" if leader else "the VRS points r*"
        measure = "largest distance to it" if leader else "position error norm |r̃|"
        add(f"the team converges to {what} in space", f"{measure} {_g(err, 'm')} {at_end} "
            f"(need < {_g(SPACE_FORMATION_M, 'm')})", err < SPACE_FORMATION_M)
    zt = s["final_max_abs_distance_error"]
    add("the distances between agents reach their desired values",
        f"max |z̃| = {_g(zt, 'm')} {at_end} (need < {_g(SPACE_FORMATION_M, 'm')})", zt is not None and zt < SPACE_FORMATION_M)
    dmin, tmin = result.min_pair_distance, result.min_pair_distance_time
    add("no two agents come close (min pair distance)",
        f"min distance over all pairs {dmin:.3f} m at t = {tmin:.4g} s (need ≥ {SPACE_MIN_DISTANCE_M:g} m)",
        dmin >= SPACE_MIN_DISTANCE_M)
    if "rotor_thrusts_within_limits" in s:
        ds = result.dataset
        lo, hi = float(np.min(ds["min_thrust"].values)), float(np.max(ds["max_thrust"].values))
        add("the rotor thrusts stay within their limits (quadrotors)",
            f"rotor thrusts {s['min_rotor_thrust']:.4g} to {s['max_rotor_thrust']:.4g} N (limits {lo:g} to {hi:g} N), "
            f"some rotor at a limit for {s['time_at_rotor_limits']:.3g} s", s["rotor_thrusts_within_limits"])
    if "takeoff_time" in s:
        up = s["takeoff_time"]
        add("the team takes off from the ground",
            ("some robot never left the ground" if up is None else
             f"every robot above the ground's clearance by t = {up:.3g} s") +
            f"; deepest sinking into the ground {s['max_ground_penetration'] * 1e3:.3g} mm", up is not None)
    return rows


# ---------------------------------------------------------------------- labels and units
#: Scenario keys (paths in the scenario file) -> (group, quantity, unit) for the parameter
#: table; unit None: not a number (a name or a choice), "1": dimensionless. The reference's
#: keys are under ``reference.*`` (for the leader's and the position control's reference alike).
PARAMETER_LABELS = {
    "agents.model": ("robots", "robot model", None),
    "agents.count": ("robots", "number of robots", "1"),
    "agents.names": ("robots", "robot names", None),
    "agents.dimension": ("robots", "dimension of space", "1"),
    "agents.mass": ("robots", "mass m", "kg"),
    "agents.base_mass": ("robots", "base mass", "kg"),
    "agents.arm": ("robots", "arm L (centre to wheel)", "m"),
    "agents.wheel_radius": ("robots", "wheel radius", "m"),
    "agents.base_inertia": ("robots", "base inertia", "kg m²"),
    "agents.wheel_inertia": ("robots", "wheel inertia", "kg m²"),
    "agents.robot": ("robots", "robot preset", None),
    "agents.yaw_inertia": ("robots", "yaw inertia", "kg m²"),
    "agents.track_width": ("robots", "track width b", "m"),
    "agents.hand_offset": ("robots", "hand-point offset l", "m"),
    "agents.max_wheel_speed": ("robots", "wheel-speed limit", "rad/s"),
    "agents.max_wheel_torque": ("robots", "wheel-torque limit", "N m"),
    "agents.saturation": ("robots", "wheel limits enforced", None),
    "agents.radius": ("robots", "body radius", "m"),
    "agents.inertia": ("robots", "quadrotor inertia J1, J2, J3", "kg m²"),
    "agents.thrust_coefficient": ("robots", "rotor thrust coefficient k_F", "N s²/rad²"),
    "agents.torque_coefficient": ("robots", "rotor drag-torque coefficient k_M", "N m s²/rad²"),
    "agents.max_thrust": ("robots", "largest rotor thrust", "N"),
    "agents.min_thrust": ("robots", "smallest rotor thrust", "N"),
    "agents.ground_height": ("robots", "ground: height of a standing robot's centre", "m"),
    "agents.ground_rate": ("robots", "ground: contact rate ω", "1/s"),
    "agents.ground_clearance": ("robots", "ground: clearance flown level", "m"),
    "shape.positions": ("formation", "target shape r*", "m"),
    "shape.generator": ("formation", "target shape generator", None),
    "shape.rows": ("formation", "lattice rows", "1"),
    "shape.cols": ("formation", "lattice columns", "1"),
    "shape.spacing": ("formation", "lattice spacing", "m"),
    "graph.edges": ("formation", "edges (i, j)", None),
    "graph.generator": ("formation", "graph generator", None),
    "graph.seed": ("formation", "graph generator seed", None),
    "ecb.hamiltonian": ("ECBs", "Hamiltonian H_k", None),
    "ecb.mu": ("ECBs", "barrier gain μ", "N"),
    "ecb.stiffness": ("ECBs", "stiffness k", "N/m"),
    "ecb.damping": ("ECBs", "damping b", "N s/m"),
    "ecb.z_star": ("ECBs", "rest lengths z*", "m"),
    "ecb.law": ("ECBs", "formation law", None),
    "ecb.override": ("ECBs", "per-edge overrides", None),
    "controller.type": ("controller", "controller", None),
    "controller.leader.agent": ("controller", "leader agent", None),
    "controller.leader.neighbour": ("controller", "leader's neighbour", None),
    "controller.leader.KPa": ("controller", "leader gain K_Pa (on x̃', ỹ')", "N s/m"),
    "controller.leader.KIa": ("controller", "leader gain K_Ia (on x̃, ỹ)", "N/m"),
    "controller.leader.angle_deg": ("controller", "leader edge angle α*", "deg"),
    "controller.leader.third": ("controller", "third agent (twist about the leader edge)", None),
    "controller.leader.azimuth_deg": ("controller", "leader edge azimuth ψ*", "deg"),
    "controller.leader.elevation_deg": ("controller", "leader edge elevation θ*", "deg"),
    "controller.leader.twist_deg": ("controller", "twist γ* about the leader edge", "deg"),
    "controller.leader.check_target": ("controller", "check T(r*) nonsingular", None),
    "controller.position.KPs": ("controller", "position gain K_Ps", "N/m"),
    "controller.position.KDs": ("controller", "position gain K_Ds", "N s/m"),
    "controller.position.rho": ("controller", "sliding gain ρ", "N"),
    "controller.position.eps": ("controller", "boundary layer ε of the sliding term", "(in the unit of λ = 2 Dᵀ Q ξ)"),
    "controller.position.P": ("controller", "Lyapunov weight P", "1"),
    "controller.position.frame_angle_deg": ("controller", "structure frame angle φ_S", "deg"),
    "controller.position.frame_rpy_deg": ("controller", "structure frame roll, pitch, yaw", "deg"),
    "controller.position.frame_quaternion": ("controller", "structure frame attitude (unit quaternion x, y, z, w)", "1"),
    "reference.type": ("reference", "reference", None),
    "reference.start": ("reference", "path start", "m"),
    "reference.displacement": ("reference", "path displacement", "m"),
    "reference.amplitude": ("reference", "path amplitude", "m"),
    "reference.duration": ("reference", "path duration T (a* constant after it)", "s"),
    "reference.value": ("reference", "constant value", "m"),
    "reference.center": ("reference", "helix centre", "m"),
    "reference.radius": ("reference", "helix radius", "m"),
    "reference.turns": ("reference", "helix turns", "1"),
    "reference.climb": ("reference", "helix climb", "m"),
    "reference.phase_deg": ("reference", "helix start phase", "deg"),
    "reference.times": ("reference", "waypoint times", "s"),
    "reference.points": ("reference", "waypoints", "m"),
    "orientation.KP": ("orientation", "orientation gain K_P", "1/s²"),
    "orientation.KD": ("orientation", "orientation gain K_D", "1/s"),
    "orientation.target_deg": ("orientation", "target heading φ*", "deg"),
    "orientation.wrap": ("orientation", "wrap angle errors to (-π, π]", None),
    "initial.positions": ("initial state", "positions r(0)", "m"),
    "initial.positions.from_shape": ("initial state", "positions from the shape", None),
    "initial.positions.scale": ("initial state", "shape scale", "1"),
    "initial.positions.rotation_deg": ("initial state", "shape rotation", "deg"),
    "initial.positions.offset": ("initial state", "shape offset", "m"),
    "initial.positions.noise": ("initial state", "position noise (std)", "m"),
    "initial.positions.seed": ("initial state", "noise seed", None),
    "initial.velocities": ("initial state", "velocities ṙ(0)", "m/s"),
    "initial.angles_deg": ("initial state", "headings φ(0)", "deg"),
    "initial.angular_velocities": ("initial state", "angular velocities φ̇(0)", "rad/s"),
    "initial.zt": ("initial state", "ECB states z̃(0)", "m"),
    "initial.attitude_deg": ("initial state", "quadrotor roll, pitch, yaw (Z-Y-X)", "deg"),
    "initial.body_rates": ("initial state", "quadrotor body rates Ω(0)", "rad/s"),
    "simulation.t_end": ("solver", "horizon t_end", "s"),
    "simulation.method": ("solver", "integrator", None),
    "simulation.rtol": ("solver", "relative tolerance rtol", "1"),
    "simulation.atol": ("solver", "absolute tolerance atol", "(each state coordinate in its unit: m, m/s, rad, ...)"),
    "simulation.max_step": ("solver", "largest step", "s"),
    "simulation.step_limit": ("solver", "most solver steps", "1"),
    "simulation.output_dt": ("solver", "output interval", "s"),
    "simulation.collision_distance": ("solver", "contact distance", "m"),
    "simulation.near_distance": ("solver", "near-miss distance", "m"),
    "deployment.rate": ("deployment", "sample rate", "Hz"),
    "deployment.delay": ("deployment", "delay", "s"),
    "deployment.noise_position": ("deployment", "position noise (std)", "m"),
    "deployment.noise_velocity": ("deployment", "velocity noise (std)", "m/s"),
    "deployment.noise_angle_deg": ("deployment", "heading noise (std)", "deg"),
    "deployment.loss": ("deployment", "message loss probability", "1"),
    "deployment.saturation": ("deployment", "actuator saturation", "N or N m"),
    "deployment.seed": ("deployment", "noise seed", None),
}
#: Not parameters of the model (names, the figures' options, file structure): left out of the table.
_NOT_PARAMETERS = ("name", "description", "extends", "unset", "outputs", "events")

#: Summary keys -> (quantity, unit); unit None: not a number, "1": dimensionless.
SUMMARY_LABELS = {
    "scenario": ("scenario", None), "status": ("status", None), "message": ("message", None),
    "controller": ("controller", None), "t_end": ("time reached", "s"), "final_kinetic_energy": ("final kinetic energy", "J"), "method_choice": ("solver method and why", None),
    "final_max_abs_distance_error": ("final largest distance error |z̃|", "m"),
    "min_pair_distance": ("smallest distance between two robots", "m"),
    "min_pair_distance_time": ("time of the smallest distance", "s"),
    "min_pair_agents": ("robots of the smallest distance", None),
    "final_max_speed": ("final largest robot speed", "m/s"),
    "final_leader_position_error": ("final leader position error |ã_xy|", "m"),
    "final_leader_angle_error": ("final leader angle error |α̃|", "rad"),
    "position_error_norm_at_10s": ("position error |r̃| at t = 10 s", "m"),
    "final_position_error_norm": ("final position error |r̃|", "m"),
    "max_omega_norm_after_20s": ("largest sliding term |ω| after t = 20 s", "N"),
    "max_power_balance_residual": ("largest power-balance residual", "W"),
    "lyapunov_max_increase": ("largest rise of the Lyapunov function between samples", "J"),
    "events": ("events", None), "topology_changes": ("topology changes", None),
    "solver": ("solver", None), "wall_time_s": ("simulation wall time", "s"),
    "final_max_abs_angle_error": ("final largest heading error |φ̃|", "rad"),
    "max_rotor_thrust": ("largest rotor thrust (quadrotors)", "N"),
    "min_rotor_thrust": ("smallest rotor thrust (quadrotors)", "N"),
    "rotor_thrusts_within_limits": ("rotor thrusts within their limits", None),
    "time_at_rotor_limits": ("time with some rotor at a limit", "s"),
    "final_max_attitude_error": ("final largest attitude error ∠(R_dᵀR)", "rad"),
    "takeoff_time": ("every robot off the ground by", "s"),
    "max_ground_penetration": ("deepest sinking into the ground", "m"),
    "final_formation_error": ("final distance to the shape placed at a*", "m"),
    "min_rho_margin": ("smallest margin ρ − ‖Fᵀf‖", "N"),
    "rho_condition_violated_until_s": ("ρ > ‖Fᵀf‖ violated until", "s"),
    "convergence": ("convergence (linearisation at the target)", None),
    "predicted_decay_rate": ("predicted decay rate", "1/s"),
    "predicted_settling_time_s": ("predicted settling time (2 %)", "s"),
    "slowest_eigenvalue": ("slowest eigenvalue (re, im)", "1/s"),
    "slowest_damping_ratio": ("damping ratio of the slowest mode", "1"),
    "neutral_modes": ("neutral modes", "1"),
    "linearized_at_t": ("linearised at", "s"),
    "jacobian": ("Jacobian from", None),
    "measured_decay_rate": ("measured decay rate", "1/s"),
    "measured_settling_time_s": ("measured settling time (2 %)", "s"),
    "method": ("method", None), "rtol": ("rtol", "1"), "atol": ("atol", "(each state in its unit)"),
    "nfev": ("right-hand-side evaluations", "1"), "nsteps": ("steps", "1"),
    "time": ("time", "s"), "distance": ("distance", "m"), "at": ("at", "s"),
}


def _label(key: str) -> tuple[str, str | None]:
    """``(quantity, unit)`` of a summary key: from :data:`SUMMARY_LABELS`, else the key in words
    (a trailing ``_s`` / ``_m`` / ``_deg`` read as the unit)."""
    if key in SUMMARY_LABELS:
        return SUMMARY_LABELS[key]
    words, unit = str(key), None
    for suffix, u in (("_s", "s"), ("_m", "m"), ("_deg", "deg"), ("_hz", "Hz"), ("_j", "J"), ("_n", "N")):
        if words.lower().endswith(suffix):
            words, unit = words[: -len(suffix)], u
            break
    return words.replace("_", " "), unit


def _with_unit(v, unit) -> str:
    """A value as text with its unit: numbers to 6 digits, lists of numbers joined (all equal:
    once, with the count), matrices as rows of tuples."""
    tail = f" {unit}" if unit and unit != "1" else ""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return "yes" if v is True else "no" if v is False else "none" if v is None else f"{v}{tail if _numeric(v) else ''}"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return f"{_g(float(v), digits=6) if isinstance(v, (float, np.floating)) else int(v)}{tail}"
    if isinstance(v, (list, tuple, np.ndarray)):
        v = list(v)
        if v and all(isinstance(x, (list, tuple, np.ndarray)) for x in v):
            return ", ".join("(" + ", ".join(_plain(x) for x in row) + ")" for row in v) + tail
        if len(v) > 1 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v) and len(set(v)) == 1:
            return f"{_plain(v[0])}{tail} (all {len(v)})"
        return ", ".join(_plain(x) for x in v) + (tail if all(_numeric(x) for x in v) else "")
    return str(v)


def _numeric(x) -> bool:
    """Whether ``x`` is a number (or a number written as text, e.g. the fraction "1/4")."""
    if isinstance(x, bool):
        return False
    if isinstance(x, (int, float, np.integer, np.floating)):
        return True
    if isinstance(x, str):
        try:
            Fraction(x.strip())
        except (ValueError, ZeroDivisionError):
            return False
        return True
    return False


def _plain(x) -> str:
    return _g(float(x), digits=6) if isinstance(x, (float, np.floating)) and not isinstance(x, bool) else str(x)


def _walk(doc: dict, prefix: str = ""):
    for key, value in doc.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and not path.endswith("override"):
            if key == "reference":
                yield from _walk(value, "reference.")
            elif path == "initial.positions":
                yield from _walk(value, "initial.positions.")
            else:
                yield from _walk(value, path + ".")
        else:
            yield path, value


_GROUPS = ("robots", "formation", "ECBs", "controller", "reference", "orientation", "initial state", "solver",
           "deployment")
_REFERENCE_NAMES = {"paper_path": "the paper's path p(t)", "constant": "constant", "waypoints": "waypoint spline"}


def _with_reference_defaults(doc: dict) -> dict:
    """``doc`` with the paper path's default start, displacement, amplitude and duration written
    into each ``paper_path`` reference that leaves them out (the table shows what the run used)."""
    import copy
    import dataclasses

    from .references import PaperPath

    defaults = {f.name: f.default for f in dataclasses.fields(PaperPath) if f.default is not dataclasses.MISSING}
    doc = copy.deepcopy(doc)
    for kind in ("leader", "position"):
        ref = doc.get("controller", {}).get(kind, {}).get("reference")
        if isinstance(ref, dict) and ref.get("type") == "paper_path":
            for key in ("start", "displacement", "amplitude", "duration"):
                if key in defaults and key not in ref:
                    v = defaults[key]
                    ref[key] = list(v) if isinstance(v, tuple) else v
    return doc


def parameter_rows(config: dict, closed_loop=None) -> list[tuple[str, str, str]]:
    """The parameter and gains table of a scenario: ``(group, quantity, value with unit)`` per
    key of the (resolved) scenario ``config`` (:data:`PARAMETER_LABELS`; names, descriptions and
    output options left out), then, with the ``closed_loop``, the masses and inertias the
    model derived from them.

    >>> rows = parameter_rows({"ecb": {"mu": 10.0, "damping": 20.0}, "controller": {"type": "position",
    ...                        "position": {"KPs": 5.0, "rho": 50.0}}})
    >>> for row in rows:
    ...     print(" | ".join(row))
    ECBs | barrier gain μ | 10 N
    ECBs | damping b | 20 N s/m
    controller | controller | position
    controller | position gain K_Ps | 5 N/m
    controller | sliding gain ρ | 50 N
    """
    if not isinstance(config, dict):
        raise FormatrixTypeError(f"`config` must be a dict (a scenario's configuration), got {type(config).__name__}")
    rows = []
    for path, value in _walk(_with_reference_defaults({k: v for k, v in config.items() if k not in _NOT_PARAMETERS})):
        group, quantity, unit = PARAMETER_LABELS.get(path, (path.split(".")[0], _label(path.split(".")[-1])[0], None))
        if path == "reference.type":
            value = _REFERENCE_NAMES.get(value, value)
        if path == "ecb.z_star" and value == "shape":
            value, unit = "from the target shape", None
        if path == "graph.edges" and isinstance(value, list):
            value = f"{len(value)} edges: " + ", ".join("(" + ", ".join(str(x) for x in e) + ")" for e in value)
            unit = None
        rows.append((group, quantity, _with_unit(value, unit)))
    order = {g: k for k, g in enumerate(_GROUPS)}
    rows.sort(key=lambda r: order.get(r[0], len(order)))         # stable: the file's order within a group
    if closed_loop is not None:
        masses = np.asarray(closed_loop.masses, dtype=float)
        rows.append(("robots (derived)", "translational mass M_i (base and wheels)", _with_unit(masses.tolist(), "kg")))
        ori = getattr(closed_loop, "orientation", None)
        if ori is not None:
            rows.append(("robots (derived)", "rotational inertia I_i", _with_unit(np.asarray(ori.inertia).tolist(), "kg m²")))
    return rows


# ---------------------------------------------------------------------- HTML
_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}

_CAPTIONS = {
    "x": "x-coordinate of every agent", "y": "y-coordinate of every agent", "altitude": "altitude z of every agent",
    "distance_errors": "distance errors z̃", "distances": "distances z", "leader_error": "leader error ã",
    "position_error_norm": "position error norm |r̃|", "omega_norm": "sliding term |ω|",
    "energies": "energies", "lyapunov": "Lyapunov function and power balance residual",
    "thrust": "thrust per quadrotor against the rotor limits",
    "attitude_error": "attitude error of the quadrotors' inner loop",
}

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1200px; padding: 0 1.2em; color: #222; line-height: 1.45; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; } h2 { border-bottom: 2px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
table { border-collapse: collapse; margin: 0.8em 0 1.2em; font-size: 0.93em; }
th, td { border: 1px solid #ccc; padding: 0.35em 0.7em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td.holds { background: #d8f3dc; color: #1b5e20; font-weight: 600; text-align: center; }
td.fails { background: #ffdede; color: #8b0000; font-weight: 600; text-align: center; }
.figures { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; flex: 1 1 460px; max-width: 100%; }
figure.bondgraph { max-width: 900px; }
figure img { width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.88em; color: #555; text-align: center; }
.muted { color: #666; font-size: 0.9em; }
"""


def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _caption(path: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    if stem.startswith("plane_t=") and stem.endswith("s"):
        return f"the plane at t = {stem[len('plane_t='):-1]} s"
    if stem.startswith("space_t=") and stem.endswith("s"):
        return f"the team in space at t = {stem[len('space_t='):-1]} s (3D view, top and side projections)"
    return _CAPTIONS.get(stem, stem.replace("_", " "))


def _data_uri(path: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in _MIME:
        raise FormatrixValueError(f"figure {path!r}: expected one of {sorted(_MIME)}, got {ext!r}")
    if not os.path.isfile(path):
        raise FormatrixValueError(f"figure {path!r} does not exist")
    with open(path, "rb") as fh:
        data = base64.b64encode(fh.read()).decode("ascii")
    return f"data:{_MIME[ext]};base64,{data}"


def _claims_table(claims, *, with_scenario=False) -> list[str]:
    head = ("<th>scenario</th>" if with_scenario else "") + \
        "<th>what the paper claims</th><th>what formatrix measured</th><th>holds?</th>"
    out = ['<table class="claims">', f"<thead><tr>{head}</tr></thead>", "<tbody>"]
    for c in claims:
        cls, word = ("holds", "yes") if c.holds else ("fails", "no")
        scen = f"<td>{_esc(c.scenario)}</td>" if with_scenario else ""
        out.append(f'<tr>{scen}<td>{_esc(c.claim)}</td><td>{_esc(c.measured)}</td><td class="{cls}">{word}</td></tr>')
    out += ["</tbody>", "</table>"]
    return out


def _summary_value(v, unit=None) -> str:
    """HTML for one summary value with its unit: dicts as ``quantity value unit`` pairs (their
    keys labelled), short lists inline, long ones (e.g. near-miss events) folded in a <details>."""
    if isinstance(v, dict):
        return _esc("; ".join(_summary_value_text(x, *_label(k)) for k, x in v.items() if x is not None))
    if isinstance(v, (list, tuple)) and any(isinstance(x, (dict, list, tuple)) for x in v):
        items = "".join(f"<li>{_summary_value(x, unit)}</li>" for x in v)
        return f"<details><summary>{len(v)} items</summary><ul>{items}</ul></details>"
    if isinstance(v, (list, tuple)) and not v:
        return "none"
    return _esc(_with_unit(v, unit))


def _summary_value_text(v, quantity, unit) -> str:
    if isinstance(v, dict):
        return f"{quantity}: " + ", ".join(_summary_value_text(x, *_label(k)) for k, x in v.items() if x is not None)
    return f"{quantity} {_with_unit(v, unit)}"


def scenario_entry(name: str, result, *, config: dict | None = None, summary: dict | None = None, figures=(),
                   links=(), bondgraph=None, closed_loop=None, anchor: str | None = None) -> ReportEntry:
    """The report section of a run of scenario ``name``: titled by the name, described once by
    the scenario's description, with the parameter and gains table (:func:`parameter_rows` of
    ``config``, default the configuration the result keeps; ``closed_loop`` adds the derived
    masses and inertias), the paper's claims (paper scenarios), the ``summary``, the
    ``figures`` and the ``bondgraph`` picture embedded, and ``links``."""
    import json

    if config is None:
        raw = result.dataset.attrs.get("config")
        config = json.loads(raw) if isinstance(raw, str) and raw else {}
    return ReportEntry(name=anchor or name, title=name, description=str(config.get("description", "") or ""),
                       figures=tuple(figures), claims=tuple(paper_claims(name, result)), summary=summary or {},
                       links=tuple(links), parameters=tuple(parameter_rows(config, closed_loop)),
                       bondgraph=bondgraph)


def entry_from_folder(folder, *, report_dir=None) -> ReportEntry:
    """A report section from a run's output folder alone (``formatrix run`` / ``plot`` wrote it):
    its ``result.nc``, ``summary.json`` (recomputed from the result when absent), the PNG
    figures in ``figures/``, the bond graph ``bondgraph/bondgraph.png`` when there is one, the
    parameter table from the configuration the result keeps, and the paper's claims when the
    run is one of the paper's scenarios. ``report_dir``: where the report will be written
    (links are relative to it)."""
    import glob
    import json

    from .analysis import summary
    from .simulation import Result

    folder = os.fspath(folder)
    path = os.path.join(folder, "result.nc")
    if not os.path.isfile(path):
        raise FormatrixValueError(f"{folder!r} holds no result.nc; give folders that `formatrix run` or "
                                  "`formatrix plot` wrote")
    result = Result.load(path)
    name = str(result.dataset.attrs.get("name", os.path.basename(os.path.abspath(folder))))
    spath = os.path.join(folder, "summary.json")
    if os.path.isfile(spath):
        with open(spath, encoding="utf-8") as fh:
            summ = json.load(fh)
    else:
        summ = summary(result)
    figures = sorted(glob.glob(os.path.join(folder, "figures", "*.png")))
    bg = os.path.join(folder, "bondgraph", "bondgraph.png")
    base = os.path.abspath(report_dir or folder)
    links = [(f, os.path.relpath(os.path.join(folder, f), base)) for f in ("result.nc", "summary.json")
             if os.path.isfile(os.path.join(folder, f))]
    anchor = os.path.basename(os.path.abspath(folder)) or name
    return scenario_entry(name, result, summary=summ, figures=figures, links=links,
                          bondgraph=bg if os.path.isfile(bg) else None, anchor=anchor)


def write_report(entries, path, *, title: str = "formatrix: the paper's simulations reproduced") -> str:
    """Write a self-contained HTML5 page for ``entries`` (:class:`ReportEntry`) to ``path``
    (atomically); returns the path.

    The page opens with an overview (one row per entry: claims holding), then one
    section per entry: description, claims table, summary table, links, and its figures
    embedded as base64 ``data:`` URIs.

    >>> import os, tempfile
    >>> entry = ReportEntry("demo", "Demo", claims=[Claim("demo", "it runs", "it ran", True)])
    >>> page = write_report([entry], os.path.join(tempfile.mkdtemp(), "report.html"))
    >>> open(page, encoding="utf-8").read().count('<td class="holds">')
    2
    """
    entries = list(entries)
    for e in entries:
        if not isinstance(e, ReportEntry):
            raise FormatrixTypeError(f"`entries` must hold ReportEntry items, got {type(e).__name__}")
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise FormatrixValueError(f"two report entries are named {dup!r}; names must be distinct (they are anchors)")
    from . import __version__

    lines = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_esc(title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
             f"<h1>{_esc(title)}</h1>",
             f'<p class="muted">Generated by formatrix {_esc(__version__)}. '
             "Every figure is embedded in this page.</p>"]
    if entries:
        lines += ["<h2>Overview</h2>", "<table>",
                  "<thead><tr><th>scenario</th><th>status</th><th>paper's claims that hold</th></tr></thead>", "<tbody>"]
        for e in entries:
            n_ok = sum(c.holds for c in e.claims)
            cls = "" if not e.claims else (' class="holds"' if n_ok == len(e.claims) else ' class="fails"')
            count = f"{n_ok} / {len(e.claims)}" if e.claims else "no claims"
            status = e.summary.get("status", "")
            lines.append(f'<tr><td><a href="#{_esc(e.name)}">{_esc(e.title or e.name)}</a></td>'
                         f"<td>{_esc(status)}</td><td{cls}>{count}</td></tr>")
        lines += ["</tbody>", "</table>"]
    for e in entries:
        lines += [f'<section id="{_esc(e.name)}">', f"<h2>{_esc(e.title or e.name)}</h2>"]
        if e.description and e.description.strip() != (e.title or "").strip():   # said once
            lines.append(f'<p class="description">{_esc(e.description)}</p>')
        if e.parameters:
            lines += ["<h3>Parameters and gains</h3>", '<table class="parameters">',
                      "<thead><tr><th>group</th><th>quantity</th><th>value</th></tr></thead>", "<tbody>"]
            lines += [f"<tr><td>{_esc(g)}</td><td>{_esc(q)}</td><td>{_esc(v)}</td></tr>" for g, q, v in e.parameters]
            lines += ["</tbody>", "</table>"]
        if e.claims:
            lines.append("<h3>The paper's claims</h3>")
            lines += _claims_table(e.claims)
        if e.summary:
            lines += ["<h3>Summary</h3>", '<table class="summary">',
                      "<thead><tr><th>quantity</th><th>value</th></tr></thead>", "<tbody>"]
            for k, v in e.summary.items():
                if v is None or k in ("scenario", "description"):
                    continue
                quantity, unit = _label(k)
                lines.append(f"<tr><th>{_esc(quantity)}</th><td>{_summary_value(v, unit)}</td></tr>")
            lines += ["</tbody>", "</table>"]
        if e.links:
            lines += ["<ul>"] + [f'<li><a href="{_esc(href)}">{_esc(text)}</a></li>' for text, href in e.links] + ["</ul>"]
        if e.bondgraph:
            lines += ["<h3>Bond graph</h3>",
                      f'<figure class="bondgraph"><img src="{_data_uri(e.bondgraph)}" alt="{_esc(e.name)}: bond graph">'
                      "<figcaption>the interconnected physical structure as a bond graph, drawn on the formation "
                      "(agents' I elements at the target shape, each ECB's C and R on its edge)</figcaption></figure>"]
        if e.figures:
            lines += ["<h3>Figures</h3>", '<div class="figures">']
            for f in e.figures:
                cap = _caption(f)
                lines.append(f'<figure><img src="{_data_uri(f)}" alt="{_esc(e.name)}: {_esc(cap)}">'
                             f"<figcaption>{_esc(cap)}</figcaption></figure>")
            lines.append("</div>")
        lines.append("</section>")
    lines += ["</body>", "</html>", ""]
    write_text(path, "\n".join(lines))
    return os.fspath(path)
