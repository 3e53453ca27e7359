"""formatrix: energy-based formation control of multi-robot systems.

Built on Crespo, Junco and Nacusse, "Formation Matrix and Energy-based Control of
Multi-Agent Systems". Layers (a lower one never imports a higher one; a test checks it)::

    exceptions / _validate / _backend
      -> graph -> geometry / rigidity
        -> couplings / agents / quadrotor / references / porthamiltonian
          -> controllers -> closedloop
            -> simulation / engines / batch / control -> scenarios
              -> analysis / linearization / margins / plots / animation / report / bondgraph / studies -> cli

Every law, robot model and reference is written once, against the array API, and every
engine (numpy, JAX) and the controller alone evaluate that one definition; see
``docs/architecture.md``.
"""

from ._backend import namespace, pytree
from .agents import Ground, OmniRobot, PointMass
from .diffdrive import DiffDriveRobot, KinematicDiffDrive
from .closedloop import ClosedLoop, StateLayout
from .controllers import FormationLaw, LeaderControl, OrientationControl, PositionControl, lyapunov_matrix, sliding_term
from .couplings import BarrierSpring, CompositeCoupling, Coupling, QuadraticSpring
from .exceptions import (
    DegenerateConfigurationError,
    FormatrixError,
    FormatrixTypeError,
    FormatrixValueError,
    GraphError,
    RigidityError,
    ScenarioError,
    SimulationError,
    StiffnessWarning,
    StudyError,
)
from .geometry import (
    beta_matrix,
    distances,
    edge_vectors,
    formation_matrix,
    formation_operator,
    formation_product,
    formation_sparse,
    formation_transpose_product,
    leader_angle,
    leader_attitude,
    leader_frame,
    leader_matrix,
    transformation_matrix,
    unit_vectors,
    wrap_angle,
)
from .graph import (
    Graph,
    complete_graph,
    from_networkx,
    henneberg_graph,
    polyhedron,
    incidence_matrix,
    incidence_sparse,
    triangular_lattice,
)
from .porthamiltonian import IPSModel, casimir
from .quadrotor import AttitudeControl, Quadrotor
from .references import ConstantReference, HelixPath, PaperPath, Reference, StackedReference, WaypointSpline
from .rigidity import (RigidityReport, generic_rank, is_minimally_rigid, is_rigid, rigidity_repair, rigidity_report,
                       trivial_motions)
from .simulation import Deployment, InitialState, Problem, Result, SolverOptions, TopologyChange, min_pair_distance, simulate
from .linearization import ConvergencePrediction, Linearization, linearization, linearize, predict_convergence
from .scenarios import Scenario, list_scenarios, load_scenario
from .batch import simulate_batch
from .control import CCode, Controller, controller, export_c, generate_c, make_torque_law
from . import studies
from .studies import Study, load_study, run_study
from .margins import margins

__version__ = "0.1.0"

__all__ = [name for name in dir() if not name.startswith("_")]
