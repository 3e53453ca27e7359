"""Every bad input of docs/errors.md: how it is provoked, the exception type, the exact message.

``python tests/error_cases.py`` rewrites docs/errors.md from this list; test_errors.py checks
each row and that the document is up to date.
"""

from __future__ import annotations

import copy
import dataclasses
import pathlib
import sys

import numpy as np

import formatrix as fx
from formatrix import exceptions as E
from formatrix.bondgraph import BondGraphError, formation_layout
from formatrix.scenarios import scenario_from_dict
from formatrix.studies import study_from_dict
from paper_data import G1_EDGES_1BASED

TINY = {
    "name": "tiny", "agents": {"count": 3, "model": "point_mass", "mass": 1.0},
    "initial": {"positions": [[0, 0], [2, 0], [1, 2]]},
    "graph": {"edges": [[1, 2], [2, 3], [1, 3]]},
    "ecb": {"mu": 5.0, "damping": 2.0, "z_star": 1.0},
    "simulation": {"t_end": 1.0},
}


def tiny(**changes):
    """The small valid scenario with ``section={key: value}`` changes merged in."""
    d = copy.deepcopy(TINY)
    for section, upd in changes.items():
        if isinstance(upd, dict) and isinstance(d.get(section), dict):
            d[section].update(upd)
        else:
            d[section] = upd
    return lambda: scenario_from_dict(d)


def leader(**overrides):
    return lambda: fx.load_scenario("paper-leader", overrides=overrides)


def study(**changes):
    """A small valid study document with top-level ``changes``."""
    d = {"runs": 10, "seed": 1, "scenario": {"extends": "paper-leader"}}
    d.update(changes)
    return lambda: study_from_dict(d)


def diffdrive(**agents):
    """The small scenario with three TurtleBot3s (hand points 0.05 m ahead), ``agents`` changed
    (None removes a key)."""
    a = {"count": 3, "model": "diffdrive", "robot": "turtlebot3-burger", "mass": 1.0, "hand_offset": 0.05}
    a.update(agents)
    return tiny(agents={k: v for k, v in a.items() if v is not None})


def position(**overrides):
    return lambda: fx.load_scenario("paper-position", overrides=overrides)


def space_leader(**leader_keys):
    return lambda: fx.load_scenario("space-octahedron-leader", overrides={"controller": {"leader": leader_keys}})


def space_without(name, section, key, **extra):
    """A built-in spatial scenario with ``[controller.<section>].<key>`` removed and ``extra`` keys set there."""
    def thunk():
        doc = copy.deepcopy(fx.load_scenario(name).config)
        del doc["controller"][section][key]
        doc["controller"][section].update(extra)
        return scenario_from_dict(doc, label=name)
    return thunk


def space_position(**position_keys):
    return lambda: fx.load_scenario("space-cube-position", overrides={"controller": {"position": position_keys}})


QUAD = {
    "name": "quad", "agents": {"count": 3, "model": "quadrotor"},
    "initial": {"positions": [[0, 0, 1], [0.5, 0, 1], [0, 0.5, 1]]},
    "graph": {"generator": "complete"},
    "ecb": {"mu": 0.02, "damping": 0.03, "z_star": [0.5, 0.5, 0.5 * 2 ** 0.5]},
    "simulation": {"t_end": 1.0},
}


def quad(**changes):
    """A small valid team of three quadrotors with ``section={key: value}`` changes merged in."""
    d = copy.deepcopy(QUAD)
    for section, upd in changes.items():
        d.setdefault(section, {}).update(upd)
    return lambda: scenario_from_dict(d)


G1 = G1_EDGES_1BASED


@fx.pytree(data=("value",))
@dataclasses.dataclass(frozen=True, eq=False, init=False, kw_only=True)
class CumulativeReference(fx.ConstantReference):
    """A (made-up) reference whose value is the running sum of its components: a JAX primitive
    (cumsum) that the C exporter does not write."""

    def evaluate(self, t):
        v, z, _ = super().evaluate(t)
        return fx.namespace(v).cumulative_sum(v, axis=-1), z, z


def cumulative_reference_loop():
    cl = fx.load_scenario("paper-position").problem.closed_loop
    return dataclasses.replace(cl, external=dataclasses.replace(cl.external, frame_position=CumulativeReference(value=[0.0, 0.0])))

# (bad input, how it is provoked, thunk, exception type)
CASES = [
    ("unknown key", "`dampin = 1` in [ecb]", tiny(ecb={"dampin": 1.0}), E.ScenarioError),
    ("misspelt section", "a [simulaton] table", tiny(simulaton={}), E.ScenarioError),
    ("wrong type", "`mu = \"abc\"` in [ecb]", tiny(ecb={"mu": "abc"}), E.ScenarioError),
    ("wrong choice", "`model = \"omnii\"` in [agents]", tiny(agents={"count": 3, "model": "omnii", "mass": 1.0}), E.ScenarioError),
    ("wrong shape (file)", "[initial].velocities with one row for 3 agents", tiny(initial={"velocities": [[0, 0]]}), E.ScenarioError),
    ("wrong shape (API)", "formation_matrix(positions of shape (3,), ...)", lambda: fx.formation_matrix([1.0, 2.0, 3.0], [(0, 1)]), E.FormatrixValueError),
    ("wrong type (API)", "formation_matrix(\"abc\", ...)", lambda: fx.formation_matrix("abc", [(0, 1)]), E.FormatrixTypeError),
    ("agent index out of range (file)", "edge [2, 7] with 3 agents", tiny(graph={"edges": [[1, 2], [2, 7]]}), E.ScenarioError),
    ("integer reference with names (file)", "`names = [\"A\", \"B\", \"C\"]` and `edges = [[1, 2], ...]`",
     tiny(agents={"names": ["A", "B", "C"], "model": "point_mass", "mass": 1.0}), E.ScenarioError),
    ("agent index out of range (API)", "Graph(3, [(0, 1), (1, 3)])", lambda: fx.Graph(3, [(0, 1), (1, 3)]), E.GraphError),
    ("self-loop", "Graph(3, [(0, 1), (1, 1)])", lambda: fx.Graph(3, [(0, 1), (1, 1), (1, 2)]), E.GraphError),
    ("duplicate edge", "Graph(3, [(0, 1), (1, 0), (1, 2)])", lambda: fx.Graph(3, [(0, 1), (1, 0), (1, 2)]), E.GraphError),
    ("disconnected graph", "Graph(4, [(0, 1), (2, 3)])", lambda: fx.Graph(4, [(0, 1), (2, 3)]), E.GraphError),
    ("z* <= 0 (file)", "`z_star = 0` in [ecb]", tiny(ecb={"z_star": 0.0}), E.ScenarioError),
    ("z* <= 0 (API)", "BarrierSpring(z_star=-1, mu=10)", lambda: fx.BarrierSpring(z_star=-1.0, mu=10.0), E.FormatrixValueError),
    ("mu <= 0", "`mu = -1` in [ecb]", tiny(ecb={"mu": -1.0}), E.ScenarioError),
    ("mass <= 0", "`mass = 0` in [agents]", tiny(agents={"count": 3, "model": "point_mass", "mass": 0.0}), E.ScenarioError),
    ("inertia <= 0", "`base_inertia = -0.01` in paper-leader", leader(agents={"base_inertia": -0.01}), E.ScenarioError),
    ("wheel radius <= 0", "`wheel_radius = 0` in paper-leader", leader(agents={"wheel_radius": 0.0}), E.ScenarioError),
    ("negative damping", "`damping = -2` in [ecb]", tiny(ecb={"damping": -2.0}), E.ScenarioError),
    ("negative gain", "`KPa = -20` in [controller.leader]", leader(controller={"leader": {"KPa": -20.0}}), E.ScenarioError),
    ("non-symmetric gain matrix", "KIa = [[20, 1, 0], [0, 20, 0], [0, 0, 20]]", leader(controller={"leader": {"KIa": [[20, 1, 0], [0, 20, 0], [0, 0, 20]]}}), E.ScenarioError),
    ("non-PD gain matrix", "KIa = [[20, 0, 0], [0, -1, 0], [0, 0, 20]]", leader(controller={"leader": {"KIa": [[20, 0, 0], [0, -1, 0], [0, 0, 20]]}}), E.ScenarioError),
    ("rho < 0", "`rho = -5` in paper-position", position(controller={"position": {"rho": -5.0}}), E.ScenarioError),
    ("eps < 0", "`eps = -0.1` in paper-position", position(controller={"position": {"eps": -0.1}}), E.ScenarioError),
    ("t_end <= 0", "`t_end = 0` in [simulation]", tiny(simulation={"t_end": 0.0}), E.ScenarioError),
    ("NaN (file)", "`mu = nan` in [ecb]", tiny(ecb={"mu": float("nan")}), E.ScenarioError),
    ("inf (file)", "`t_end = inf` in [simulation]", tiny(simulation={"t_end": float("inf")}), E.ScenarioError),
    ("NaN (API)", "distances with a NaN coordinate", lambda: fx.distances([[0, 0], [np.nan, 1]], [(0, 1)]), E.FormatrixValueError),
    ("coincident initial positions", "agents 1 and 2 both at (0, 0)", tiny(initial={"positions": [[0, 0], [0, 0], [1, 2]]}), E.DegenerateConfigurationError),
    ("extreme wheel radius (file)", "`wheel_radius = 1e-320` in [agents] of paper-leader", leader(agents={"wheel_radius": 1e-320}), E.ScenarioError),
    ("extreme lattice spacing (file)", "`spacing = 1e308` in [shape] of lattice-position",
     lambda: fx.load_scenario("lattice-position", overrides={"shape": {"spacing": 1e308}}), E.ScenarioError),
    ("bodies in contact at the start", "`radius = 1.5` in [agents] of four-robots",
     lambda: fx.load_scenario("four-robots", overrides={"agents": {"radius": 1.5}}), E.DegenerateConfigurationError),
    ("coincident agents (API)", "formation_matrix with r_0 = r_1", lambda: fx.formation_matrix([[0, 0], [0, 0], [1, 1]], [(0, 1), (1, 2)]), E.DegenerateConfigurationError),
    ("leader graph not minimally rigid", "paper-leader on G1 plus edge (1, 5)", leader(graph={"edges": G1 + [[1, 5]]}, ecb={"z_star": "shape"}), E.RigidityError),
    ("leader edge not incident", "neighbour = \"6\" (no edge (1, 6) in G1)", leader(controller={"leader": {"neighbour": "6"}}), E.GraphError),
    ("F(r*) rank deficient", "leader control with a collinear target shape", leader(shape={"positions": [[0, 0], [1.5, 0], [3, 0], [4.5, 0], [6, 0], [7.5, 0]]}, ecb={"z_star": "shape"}), E.RigidityError),
    ("3D leader: no third agent", "`third` missing in space-octahedron-leader",
     space_without("space-octahedron-leader", "leader", "third"), E.ScenarioError),
    ("3D leader: planar angle", "`angle_deg = 60` in space-octahedron-leader", space_leader(angle_deg=60.0), E.ScenarioError),
    ("3D leader: elevation out of range", "`elevation_deg = 90`", space_leader(elevation_deg=90.0), E.ScenarioError),
    ("3D leader: edge near vertical", "`elevation_deg = 89.5` (gimbal-like singularity of A)", space_leader(elevation_deg=89.5), E.RigidityError),
    ("3D leader: third agent on the leader edge", "`third = \"top\"` (the leader)", space_leader(third="top"), E.ScenarioError),
    ("3D leader key in the plane", "`third = \"3\"` in paper-leader", leader(controller={"leader": {"third": "3"}}), E.ScenarioError),
    ("3D leader: singular twist (API)", "leader_matrix with r_k on the line of the leader edge",
     lambda: fx.leader_matrix([[1.0, 0, 0], [0, 0, 0], [2, 0, 0]], 0, 1, 2), E.DegenerateConfigurationError),
    ("VRS attitude: both forms", "`frame_rpy_deg` and `frame_quaternion` in space-cube-position",
     space_position(frame_quaternion=[0.0, 0.0, 0.0, 1.0]), E.ScenarioError),
    ("VRS attitude: not a unit quaternion", "`frame_quaternion = [0, 0, 0, 2]`",
     space_without("space-cube-position", "position", "frame_rpy_deg", frame_quaternion=[0.0, 0.0, 0.0, 2.0]),
     E.ScenarioError),
    ("VRS attitude in the plane", "`frame_rpy_deg = [0, 0, 30]` in paper-position", position(controller={"position": {"frame_rpy_deg": [0.0, 0.0, 30.0]}}), E.ScenarioError),
    ("VRS contradicts z*", "`z_star = 1.5` for the complete graph on the VRS", position(ecb={"z_star": 1.5}), E.ScenarioError),
    ("unknown scenario", "load_scenario(\"paper-leadr\")", lambda: fx.load_scenario("paper-leadr"), E.ScenarioError),
    ("unknown solver", "`method = \"RK99\"` in [simulation]", tiny(simulation={"method": "RK99"}), E.ScenarioError),
    ("extends cycle", "a.toml extends b.toml extends a.toml", None, E.ScenarioError),
    ("topology change: no such edge", "`remove_edges = [[\"1\", \"4\"]]` in [[events]] of paper-leader",
     leader(events=[{"at": 1.0, "remove_edges": [["1", "4"]]}]), E.ScenarioError),
    ("topology change: no time", "an [[events]] entry without `at`",
     leader(events=[{"remove_edges": [["2", "3"]]}]), E.ScenarioError),
    ("topology change: after t_end", "`at = 90` in [[events]] of paper-leader (t_end = 80 s)",
     leader(events=[{"at": 90.0, "remove_edges": [["2", "3"]]}]), E.ScenarioError),
    ("study: unknown key", "`run = 10` in a study file", study(run=10), E.StudyError),
    ("study: runs <= 0", "`runs = 0`", study(runs=0), E.StudyError),
    ("study: unknown key path", "`key = \"ecb.muu\"` in [[vary]]", study(vary=[{"key": "ecb.muu", "uniform": [5, 20]}]), E.StudyError),
    ("study: key path of a table", "`key = \"ecb\"` in [[vary]]", study(vary=[{"key": "ecb", "uniform": [5, 20]}]), E.StudyError),
    ("study: bad distribution", "`uniform = [20, 5]` in [[vary]]", study(vary=[{"key": "ecb.mu", "uniform": [20, 5]}]), E.StudyError),
    ("study: two distributions", "`uniform` and `normal` in one [[vary]]", study(vary=[{"key": "ecb.mu", "uniform": [5, 20], "normal": [10, 1]}]), E.StudyError),
    ("study: loguniform from 0", "`loguniform = [0, 1]`", study(vary=[{"key": "ecb.damping", "loguniform": [0, 1]}]), E.StudyError),
    ("study: factor value invalid", "`choice = [10, -1]` for ecb.mu", study(vary=[{"key": "ecb.mu", "choice": [10, -1]}]), E.StudyError),
    ("study: key varied twice", "ecb.mu in [[vary]] and in [grid]", study(vary=[{"key": "ecb.mu", "uniform": [5, 20]}], grid={"ecb.mu": [5, 10]}), E.StudyError),
    ("study: grid too large", "a [grid] of 10^4 x 10^4 points, runs = 10", study(grid={"ecb.mu": list(range(1, 10001)), "ecb.damping": list(range(1, 10001))}), E.StudyError),
    ("study: scenario error", "`mu = -1` in [scenario.ecb]", study(scenario={"extends": "paper-leader", "ecb": {"mu": -1.0}}), E.StudyError),
    ("study: negative perturbation", "`positions = -0.3` in [perturb]", study(perturb={"positions": -0.3}), E.StudyError),
    ("study: engine and method", "engine = \"jax\" with `method = \"RK45\"`", study(execution={"engine": "jax"}, scenario={"extends": "paper-leader", "simulation": {"method": "RK45"}}), E.StudyError),
    ("unknown study", "load_study(\"paper-leader-robustnes\")", lambda: fx.studies.load_study("paper-leader-robustnes"), E.StudyError),
    ("study: sampled factor without [deployment]", "[grid] `\"deployment.delay\" = [0, 0.01]` on paper-leader (no [deployment])", study(grid={"deployment.delay": [0.0, 0.01]}), E.StudyError),
    ("study: engine jax and a sampled controller", "engine = \"jax\" with a [scenario.deployment]", study(execution={"engine": "jax"}, scenario={"extends": "paper-leader", "deployment": {"rate": 50.0}}), E.StudyError),
    ("sampled run on the jax engine", "`simulate(problem with a Deployment, engine=\"jax\")`", lambda: fx.simulate(dataclasses.replace(fx.load_scenario("paper-position").problem, deployment=fx.Deployment(rate=50.0)), engine="jax"), E.FormatrixValueError),
    ("[simulation].step_limit <= 0", "`step_limit = 0` in [simulation]", position(simulation={"step_limit": 0}), E.ScenarioError),
    ("margins: unknown factor", "`fx.margins(scenario, factors=[\"jitter\"])`", lambda: fx.margins(fx.load_scenario("paper-position"), factors=["jitter"]), E.FormatrixValueError),
    ("margins: resolution <= 0", "`fx.margins(scenario, resolution=0)`", lambda: fx.margins(fx.load_scenario("paper-position"), resolution=0), E.FormatrixValueError),
    ("margins: not a scenario", "`fx.margins(scenario.problem)`", lambda: fx.margins(fx.load_scenario("paper-position").problem), E.FormatrixTypeError),
    ("export-c: reference not written in C", "paper-position's VRS path replaced by a reference that uses `xp.cumulative_sum`",
     lambda: fx.generate_c(cumulative_reference_loop()), E.FormatrixValueError),
    ("export-c: team too large", "`formatrix export-c lattice-position` on a 6 x 6 lattice (85 edges)",
     lambda: fx.generate_c(fx.load_scenario("lattice-position", overrides={"agents": {"count": 36}, "shape": {"rows": 6, "cols": 6}})),
     E.FormatrixValueError),
    ("export-c: bad prefix", "`--prefix 2-bad`", lambda: fx.generate_c(fx.load_scenario("paper-leader"), prefix="2-bad"),
     E.FormatrixValueError),
    ("differential drive without hand point", "`model = \"diffdrive\"` with no `hand_offset` in [agents]",
     diffdrive(hand_offset=None), E.ScenarioError),
    ("differential drive: missing parameter", "`model = \"diffdrive\"`, no `robot` preset, no `yaw_inertia`",
     diffdrive(robot=None), E.ScenarioError),
    ("differential drive: key of another model", "`arm = 0.2` with `model = \"diffdrive\"`",
     lambda: fx.load_scenario("turtlebot-square", overrides={"agents": {"arm": 0.2}}), E.ScenarioError),
    ("differential-drive key on another model", "`hand_offset = 0.1` with `model = \"point_mass\"`",
     tiny(agents={"count": 3, "model": "point_mass", "mass": 1.0, "hand_offset": 0.1}), E.ScenarioError),
    ("unknown robot preset", "`robot = \"turtlebot4\"` in [agents]",
     lambda: fx.load_scenario("turtlebot-square", overrides={"agents": {"robot": "turtlebot4"}}), E.ScenarioError),
    ("hand offset <= 0", "`hand_offset = 0` in turtlebot-square",
     lambda: fx.load_scenario("turtlebot-square", overrides={"agents": {"hand_offset": 0.0}}), E.ScenarioError),
    ("wheel-speed limit <= 0", "`max_wheel_speed = -1` in turtlebot-square",
     lambda: fx.load_scenario("turtlebot-square", overrides={"agents": {"max_wheel_speed": -1.0}}), E.ScenarioError),
    ("orientation targets for differential drives", "an [orientation] table with `model = \"diffdrive\"`",
     lambda: fx.load_scenario("turtlebot-square", overrides={"orientation": {"KP": 1.0, "KD": 1.0}}), E.ScenarioError),
    ("linearising a differential drive", "fx.linearize(turtlebot-square)",
     lambda: fx.linearize(fx.load_scenario("turtlebot-square")), E.FormatrixValueError),
    ("discrete gradient for differential drives", "`method = \"discrete-gradient\"` in turtlebot-square",
     lambda: fx.simulate(fx.load_scenario("turtlebot-square", overrides={"simulation": {"method": "discrete-gradient"}})),
     E.FormatrixValueError),
    ("initial yaw rate of a differential drive", "`angular_velocities = 1` in [initial] of turtlebot-square",
     lambda: fx.load_scenario("turtlebot-square", overrides={"initial": {"angular_velocities": 1.0}}), E.ScenarioError),
    ("bond-graph picture: wrong shape", "formation_layout(Graph(3, ...), a shape of 2 agents)",
     lambda: formation_layout(fx.Graph(3, [(0, 1), (1, 2)]), np.zeros((2, 2))), BondGraphError),
    ("quadrotor: unknown preset", "`robot = \"crazyflie\"` in [agents]", quad(agents={"robot": "crazyflie"}), E.ScenarioError),
    ("quadrotor: key of another model", "`wheel_radius = 0.02` for quadrotors", quad(agents={"wheel_radius": 0.02}), E.ScenarioError),
    ("quadrotor key on a point mass", "`inertia = [1e-5, 1e-5, 2e-5]` for point masses", tiny(agents={"inertia": [1e-5, 1e-5, 2e-5]}), E.ScenarioError),
    ("quadrotor: cannot hover", "`max_thrust = 0.05` [N] per rotor (m g / 4 = 0.066 N)", quad(agents={"max_thrust": 0.05}), E.ScenarioError),
    ("quadrotor: inertia shape", "`inertia = [1.7e-5, 1.7e-5]`", quad(agents={"inertia": [1.7e-5, 1.7e-5]}), E.ScenarioError),
    ("quadrotor: attitude gain <= 0", "`KP = [400, -1, 100]` in [orientation]", quad(orientation={"KP": [400, -1, 100]}), E.ScenarioError),
    ("quadrotor: headings", "`angles_deg = 30` in [initial] for quadrotors", quad(initial={"angles_deg": 30}), E.ScenarioError),
    ("quadrotor: attitude shape", "`attitude_deg = [[10, 0, 0]]` for 3 quadrotors", quad(initial={"attitude_deg": [[10, 0, 0]]}), E.ScenarioError),
    ("ground: rate <= 0", "`ground_rate = 0` in [agents]", quad(agents={"ground_height": 0.0, "ground_rate": 0.0}), E.ScenarioError),
    ("ground: rate without a height", "`ground_rate = 50` without `ground_height`", quad(agents={"ground_rate": 50.0}),
     E.ScenarioError),
    ("ground: clearance <= 0", "`ground_clearance = -0.01` in [agents]",
     quad(agents={"ground_height": 0.0, "ground_clearance": -0.01}), E.ScenarioError),
    ("ground: not a number", "`ground_height = \"low\"` in [agents]", quad(agents={"ground_height": "low"}), E.ScenarioError),
    ("ground under robots in the plane", "`ground_height = 0` for point masses in d = 2", tiny(agents={"ground_height": 0.0}),
     E.ScenarioError),
    ("ground under omni robots", "`ground_height = 0` for model 'omni'",
     leader(agents={"ground_height": 0.0}), E.ScenarioError),
    ("quadrotor: wrap", "`wrap = false` in [orientation] for quadrotors", quad(orientation={"wrap": False}), E.ScenarioError),
]


def message(thunk, exc_type) -> str:
    try:
        thunk()
    except exc_type as exc:
        return str(exc)
    raise AssertionError("no error raised")


def render(messages) -> str:
    lines = [
        "# Bad input and the errors it gets",
        "",
        "Every row is checked by `tests/test_errors.py` (type and exact message); this page is",
        "generated from `tests/error_cases.py` (`python tests/error_cases.py`). All these",
        "exceptions derive from `formatrix.FormatrixError` and from `ValueError` or `TypeError`.",
        "On the command line each is one line `formatrix: error: <message>` on stderr, exit code 2",
        "(`--debug` shows the traceback).",
        "",
        "T(r*) = [F(r*); A(r*)] can only be singular where F(r*) is: the null space of a full-rank",
        "F(r*) holds the trivial motions, on which A(r*) is always invertible; so the leader check",
        "reports the rank deficiency of F(r*) (row *F(r*) rank deficient*). In space A(r) has two",
        "singular cases of its own (a vertical leader edge, a third agent on the leader edge's line;",
        "`docs/leader3d.md`), refused within 1 deg (rows *3D leader*).",
        "",
        "Faults during a run are not exceptions: the run stops cleanly and `result.status` says why",
        "(`collision`, `solver_failure`, `non_finite`, `degenerate`, `interrupted`); the partial",
        "result is saved and plotted, and `formatrix run` exits 1 naming the file.",
        "",
        "| bad input | provoked by | exception | message |",
        "|---|---|---|---|",
    ]
    for (name, how, _, exc), msg in zip(CASES, messages):
        esc = msg.replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {name} | {how} | `{exc.__name__}` | {esc} |")
    return "\n".join(lines) + "\n"


def cycle_thunk(tmp):
    (tmp / "a.toml").write_text('extends = "b.toml"\n')
    (tmp / "b.toml").write_text('extends = "a.toml"\n')
    return lambda: fx.load_scenario(str(tmp / "a.toml"))


def all_messages(tmp: pathlib.Path):
    out = []
    for name, how, thunk, exc in CASES:
        if thunk is None:
            thunk = cycle_thunk(tmp)
        msg = message(thunk, exc)
        out.append(msg.replace(str(tmp), "<dir>"))
    return out


DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "errors.md"

if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        DOC.write_text(render(all_messages(pathlib.Path(d))))
    print(f"wrote {DOC}", file=sys.stderr)
