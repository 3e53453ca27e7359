"""The closed loop: a plant (point masses or omni-wheel bases) driven by the formation law,
an optional external law (leader or position control) and, for rigid bodies, the
orientation PD through the inverse-dynamics torque law.

The flat solver state is packed and unpacked here and nowhere else
(:class:`StateLayout`): ``y = (r, rdot[, phi, phidot][, zt])``.

:meth:`ClosedLoop.rhs` is the one vector field of formatrix: written against the array API
and batch-first, it is what the numpy engine integrates, what the JAX engine compiles (a
closed loop is a JAX pytree) and, through :meth:`ClosedLoop.commands`, what the controller
alone evaluates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._backend import concat_last, is_numpy, pytree, reshape
from .agents import OmniRobot, PointMass, check_plant
from .diffdrive import DiffDrive
from .quadrotor import Quadrotor
from .controllers import FormationLaw, LeaderControl, OrientationControl, PositionControl
from .exceptions import FormatrixTypeError, FormatrixValueError

__all__ = ["StateLayout", "ClosedLoop"]


@dataclass(frozen=True, kw_only=True)
class StateLayout:
    """Where each block sits in the flat state vector.

    ``r`` (n, d) [m], ``v = rdot`` (n, d) [m/s], optionally ``phi`` (n,) [rad],
    ``w = phidot`` (n,) [rad/s] (rigid bodies) and ``zt`` (m,) [m] (dynamic formation law).
    Nonholonomic robots (differential drives) keep a forward speed ``v`` (n,) [m/s] instead of
    the velocity (n, d): their axle centres cannot move sideways. Rigid bodies with a larger
    attitude (quadrotors) have ``phi`` (n, *attitude), a quaternion (n, 4), and ``w`` (n, *rate),
    the body rates (n, 3).

    Parameters
    ----------
    n : int
        Number of agents.
    d : int
        Dimension.
    rigid : bool
        Whether angles and turn rates are states (rigid bodies).
    m_dynamic : int
        Number of zt states (m for the dynamic law, else 0).
    nonholonomic : bool
        Whether the velocity block is a forward speed per agent (n,) (differential drives).
    attitude, rate : tuple of int
        Per-robot shapes of the attitude and rate blocks of rigid bodies (default ``()``: one
        heading and one turn rate; quadrotors ``(4,)`` and ``(3,)``).
    """

    n: int
    d: int
    rigid: bool
    m_dynamic: int = 0
    nonholonomic: bool = False
    attitude: tuple = ()
    rate: tuple = ()

    @property
    def _kv(self) -> int:
        """Size of the velocity block."""
        return self.n if self.nonholonomic else self.n * self.d

    @property
    def attitude_size(self) -> int:
        """Attitude entries per robot (1 for a heading, 4 for a quaternion)."""
        return math.prod(self.attitude)      # (the rhs asks on every evaluation: no numpy call)

    @property
    def rate_size(self) -> int:
        """Rate entries per robot (1 for a turn rate, 3 for body rates)."""
        return math.prod(self.rate)

    @property
    def size(self) -> int:
        """Length of the flat state vector."""
        rigid = self.n * (self.attitude_size + self.rate_size) if self.rigid else 0
        return self.n * self.d + self._kv + rigid + self.m_dynamic

    def pack(self, r, v, phi=None, w=None, zt=None) -> np.ndarray:
        """The flat state (size,); blocks with leading batch axes give (..., size).

        Parameters
        ----------
        r, v : (..., n, d) arrays [m], [m/s]
            Positions and velocities (v (..., n) forward speeds for nonholonomic robots).
        phi, w : (..., n) arrays [rad], [rad/s], optional
            Headings and turn rates (rigid bodies).
        zt : (..., m) array [m], optional
            The dynamic law's controller state.
        """
        blocks = [r, v] + ([phi, w] if self.rigid else []) + ([zt] if self.m_dynamic else [])
        blocks = [np.asarray(b, dtype=float) if isinstance(b, (list, tuple, int, float)) else b for b in blocks]
        lead = tuple(blocks[0].shape[:-2])
        # concat_last: numpy fills one array (the rhs packs on every evaluation)
        return concat_last([reshape(b, lead + (-1,)) for b in blocks])

    def unpack(self, y):
        """``(r, v, phi, w, zt)``; absent blocks are None. Views into ``y`` (no copies, numpy).

        y may carry leading batch axes (..., size): every block then has them too.

        Parameters
        ----------
        y : (..., size) array
            A flat state (or a batch).
        """
        n, d = self.n, self.d
        k = n * d
        lead = tuple(y.shape[:-1])
        r = reshape(y[..., :k], lead + (n, d))
        o = k + self._kv
        v = y[..., k:o] if self.nonholonomic else reshape(y[..., k:o], lead + (n, d))
        phi = w = zt = None
        if self.rigid:
            a, b = n * self.attitude_size, n * self.rate_size
            phi, w = y[..., o:o + a], y[..., o + a:o + a + b]
            if self.attitude:
                phi = reshape(phi, lead + (n,) + tuple(self.attitude))
            if self.rate:
                w = reshape(w, lead + (n,) + tuple(self.rate))
            o += a + b
        if self.m_dynamic:
            zt = y[..., o:o + self.m_dynamic]
        return r, v, phi, w, zt


@pytree(data=("plant", "formation", "external", "orientation"), static=("stopped",))
@dataclass(frozen=True, eq=False, kw_only=True)
class ClosedLoop:
    """Plant + controllers, giving the right-hand side and every diagnostic of a state.

    Parameters
    ----------
    plant : PointMass, OmniRobot, DiffDriveRobot, KinematicDiffDrive or Quadrotor
        Differential drives are controlled through their hand points (docs/diffdrive.md): the
        laws see the hand points, the state holds the axle centres, headings and speeds.
        Quadrotors carry their own attitude loop (docs/quadrotor.md).
    formation : FormationLaw
        The CbI law (static, or dynamic with zt as state).
    external : LeaderControl or PositionControl or None
        The signal nu (None: the formation law alone).
    orientation : OrientationControl, optional
        Required for an OmniRobot plant; its torques go through ``tau = G^-1 (u_r + u_phi + C qdot)``.
        A Quadrotor carries its own attitude loop and takes none.
    stopped : tuple of int
        Agents that failed and stand still (a topology change): their state does not move.
    """

    plant: PointMass | OmniRobot | DiffDrive | Quadrotor
    formation: FormationLaw
    external: LeaderControl | PositionControl | None = None
    orientation: OrientationControl | None = None
    stopped: tuple = ()

    def __post_init__(self):
        if not isinstance(self.plant, (PointMass, OmniRobot, DiffDrive, Quadrotor)):
            raise FormatrixTypeError("`plant` must be a PointMass, an OmniRobot, a differential drive or a Quadrotor, "
                                     f"got {type(self.plant).__name__}")
        if not isinstance(self.formation, FormationLaw):
            raise FormatrixTypeError(f"`formation` must be a FormationLaw, got {type(self.formation).__name__}")
        g = self.formation.graph
        check_plant(self.plant, g.n, self.plant.d)
        if self.external is not None and not isinstance(self.external, (LeaderControl, PositionControl)):
            raise FormatrixTypeError(f"`external` must be LeaderControl, PositionControl or None, got {type(self.external).__name__}")
        if self.external is not None:
            d_ext = self.external.dimension if isinstance(self.external, LeaderControl) else self.external.d
            if d_ext != self.plant.d:
                kind = "leader" if isinstance(self.external, LeaderControl) else "position"
                raise FormatrixValueError(f"the {kind} control is set up for d = {d_ext}, the plant moves in d = {self.plant.d}"
                                          + ("; leader control in space needs a `third` agent" if self.plant.d == 3 and d_ext == 2 else ""))
        if isinstance(self.external, PositionControl) and self.external.n != g.n:
            raise FormatrixValueError(f"the VRS has {self.external.n} points, the graph has {g.n} agents")
        if isinstance(self.external, LeaderControl) and self.external.graph.n != g.n:
            raise FormatrixValueError("the leader control and the formation law use different graphs")
        if not self.plant.holonomic and self.orientation is not None:
            raise FormatrixValueError("a differential drive takes no `orientation` control: under hand-point control "
                                      "its heading is internal dynamics (docs/diffdrive.md)")
        quadrotor = bool(getattr(self.plant, "attitude_shape", ()))     # carries its own attitude loop
        if self.plant.rigid_body and self.plant.holonomic and not quadrotor and self.orientation is None:
            raise FormatrixValueError("an OmniRobot plant needs an `orientation` controller (OrientationControl)")
        if self.orientation is not None and (not self.plant.rigid_body or quadrotor):
            raise FormatrixValueError("`orientation` control needs rigid-body robots with a heading (OmniRobot); point "
                                      "masses have no angle and quadrotors carry their own attitude loop")
        if self.orientation is not None and self.orientation.inertia.shape[0] != g.n:
            raise FormatrixValueError(f"the orientation controller is set for {self.orientation.inertia.shape[0]} robots, the graph has {g.n}")

    @property
    def graph(self):
        """The formation law's graph."""
        return self.formation.graph

    def with_topology(self, graph, keep, z_star_new, *, stopped=(), require_rigidity=True) -> "ClosedLoop":
        """The closed loop after a topology change: the formation law on ``graph`` (new edge k is
        old edge ``keep[k]``, or an added one, -1, with rest length ``z_star_new[k]`` [m]), leader
        control on the new graph (its rigidity hypotheses checked unless ``require_rigidity`` is
        False: the checks raise :class:`~formatrix.RigidityError` / GraphError), ``stopped`` the
        agents that failed so far.

        Parameters
        ----------
        graph : Graph
            The new graph (same agents).
        keep : (m_new,) int array
            For each new edge, the index of the old edge it was, or -1 for an added edge.
        z_star_new : (m_new,) array [m]
            Rest lengths of the new edges (those of added edges are used).
        stopped : sequence of int
            The agents that failed so far.
        require_rigidity : bool
            Check leader control's rigidity hypotheses on the new graph (default True).
        """
        import dataclasses

        formation = self.formation.on_graph(graph, keep, z_star_new)
        external = self.external
        if isinstance(external, LeaderControl):
            external = dataclasses.replace(external, graph=graph, require_rigidity=require_rigidity)
        return dataclasses.replace(self, formation=formation, external=external,
                                   stopped=tuple(sorted(set(self.stopped) | {int(i) for i in stopped})))

    @cached_property
    def layout(self) -> StateLayout:
        return StateLayout(n=self.graph.n, d=self.plant.d, rigid=self.plant.rigid_body,
                           m_dynamic=self.graph.m if self.formation.dynamic else 0,
                           nonholonomic=not self.plant.holonomic,
                           # plants with a scalar heading need not name their block shapes
                           attitude=tuple(getattr(self.plant, "attitude_shape", ())),
                           rate=tuple(getattr(self.plant, "rate_shape", ())))

    @property
    def masses(self) -> np.ndarray:
        """The plant's translational masses (n,) [kg]."""
        return self.plant.translational_mass

    @property
    def kind(self) -> str:
        """``"leader"``, ``"position"`` or ``"formation"``."""
        if isinstance(self.external, LeaderControl):
            return "leader"
        if isinstance(self.external, PositionControl):
            return "position"
        return "formation"

    # ------------------------------------------------------------------ hot path
    def _step(self, t, y, external_forces=None, *, commands_only=False, rhs_only=False):
        """Everything the right-hand side computes, at time t and state y (external forces on
        the agents (..., n, d) [N] optional: disturbances, the inputs of a linearisation);
        ``commands_only`` stops once the actuator commands are known (the controller alone);
        ``rhs_only``: only ``ydot`` is wanted (the formation law may then return its forces alone,
        from the fused kernel of large graphs).

        Vectorised over edges and agents; y may also carry leading batch axes (B, size) with
        t of shape (B,) (the time series of a run, or many runs), for which every output gains
        the leading axis. Array API: numpy or JAX arrays alike.
        """
        lay = self.layout
        r, v, phi, w, zt = lay.unpack(y)
        p, pdot = self.plant.controlled_points(r, v, phi, w)    # r, v themselves but for differential drives
        fo = self.formation.evaluate(p, pdot, zt, forces_only=rhs_only)
        ext = self.external.evaluate(t, p, pdot) if self.external is not None else None
        u_r = fo["u"] if ext is None else fo["u"] + ext["nu"]
        out = {"formation": fo, "external": ext, "u_r": u_r, "points": p, "point_velocities": pdot}
        ori = self.orientation.evaluate(t, phi, w) if self.orientation is not None else None
        commands = self.plant.inverse_dynamics(phi, v, w, u_r, None if ori is None else ori["u_phi"], positions=r)
        if commands_only:
            return {"commands": commands, "formation": fo}
        acc, alpha = self.plant.dynamics(phi, v, w, commands, external_forces, positions=r)
        if ori is not None:
            out.update(orientation=ori, torques=commands)
        out["commands"] = commands
        rdot = self.plant.position_rates(phi, v)
        dphi = None if w is None else (self.plant.attitude_rate(phi, w) if lay.attitude else w)
        if self.stopped:
            # failed agents stand still: no motion of their positions or headings
            still = np.ones(lay.n)
            still[list(self.stopped)] = 0.0
            rdot, acc = rdot * still[:, None], acc * (still if lay.nonholonomic else still[:, None])
            if w is not None:
                sa, sr = (np.reshape(still, (lay.n,) + (1,) * len(k)) for k in (lay.attitude, lay.rate))
                dphi, alpha = dphi * sa, alpha * sr
        out["alpha"] = alpha
        out["ydot"] = lay.pack(rdot, acc, dphi, alpha, fo["zdot"] if self.formation.dynamic else None)
        out["acc"] = acc
        return out

    def commands(self, t, y):
        """The controller alone: the actuator commands at time t and state y (forces (..., n, d)
        [N] for point masses, wheel torques (..., n, 3) [N m] for omni bases), the very ones
        :meth:`rhs` feeds the plant.

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        y : (size,) or (B, size) array
            The flat state (:class:`StateLayout`), or a batch of them.
        """
        return self._step(t, y, commands_only=True)["commands"]

    def plant_rhs(self, t, y, commands) -> np.ndarray:
        """``dy/dt`` of the plant alone under given actuator ``commands`` (held between the samples
        of a sampled-data controller): forces (n, d) [N] or wheel torques (n, 3) [N m], through the
        plants' ``dynamics``, the one definition :meth:`rhs` uses too. Under the dynamic formation
        law the zt block is the sampled controller's state, held between its samples: its rate is 0.

        Parameters
        ----------
        t : float [s]
            Time (the plant is time-invariant; kept for the solver's signature).
        y : (size,) array
            The flat state.
        commands : (n, d) or (n, 3) array [N] or [N m]
            The held commands: forces (point masses) or wheel torques (omni bases).
        """
        lay = self.layout
        r, v, phi, w, zt = lay.unpack(y)
        acc, alpha = self.plant.dynamics(phi, v, w, commands, positions=r)
        dphi = None if w is None else (self.plant.attitude_rate(phi, w) if lay.attitude else w)
        return lay.pack(self.plant.position_rates(phi, v), acc, dphi, alpha, None if zt is None else np.zeros_like(zt))

    def rhs(self, t, y, external_forces=None) -> np.ndarray:
        """``dy/dt`` at time t [s] and flat state y (or a batch: t (B,), y (B, size)); optional
        external forces on the agents (..., n, d) [N].

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        y : (size,) or (B, size) array
            The flat state (:class:`StateLayout`), or a batch of them.
        external_forces : (..., n, d) array [N], optional
            Forces on the agents besides the commands (disturbances, linearisation inputs).
        """
        # numpy first: under a JAX trace the loop's own arrays are tracers, and _fused_rhs reads them
        if type(y) is np.ndarray and external_forces is None and y.ndim == 1 and self._fused_call is not None \
                and (type(t) is float or is_numpy(t) and np.ndim(t) == 0):
            call, frame = self._fused_call
            out = call(y, None if frame is None else frame(float(t)))
            if out is not None:
                return out
        return self._step(t, y, external_forces, rhs_only=True)["ydot"]

    @cached_property
    def _fused_call(self):
        """``(FusedRhs, frame_values or None)`` of :attr:`_fused_rhs` (None where that is None):
        the fused right-hand side bound to its arguments once (``formatrix._backend.FusedRhs``;
        the Python around the kernels is a tenth of their time at n = 60,000)."""
        spec = self._fused_rhs
        if spec is None:
            return None
        from ._backend import FusedRhs

        laws, edges, masses, position = spec
        return FusedRhs(self.graph.n, self.plant.d, laws, edges, masses, position), \
            None if position is None else self.external.frame_values

    @cached_property
    def _fused_rhs(self):
        """For a large team of point masses (no ground, nobody stopped) under the static formation
        law on the fused kernel's terms (``FormationLaw._fused``) and no external law or position
        control with diagonal gains: ``(laws, edges, masses, position)``, the arguments of
        ``formatrix._backend.fused_rhs`` (the whole right-hand side in two fused numba regions,
        compiled from the model's plain-value laws: the coupling's ``force_law``,
        ``FormationLaw.effort``, ``PositionControl.target_law``, ``.sliding_variable``, ``.command``,
        ``PointMass.acceleration_law``); None otherwise (the laws on arrays serve). The numbers
        are the unfused model's to rounding."""
        from ._backend import uniform_or_array

        fo, ext = self.formation, self.external
        accel = getattr(self.plant, "fused_acceleration", None)
        if self.stopped or fo.dynamic or accel is None or not fo._fused:
            return None
        position = None if ext is None else getattr(ext, "fused_terms", None)
        if ext is not None and position is None:
            return None
        P = type(ext) if ext is not None else None
        laws = (type(fo.coupling).force_law, FormationLaw.effort) + \
            ((None,) * 4 if P is None else (P.target_law, P.sliding_variable, P.command, P.sliding_gain_law)) + (accel,)
        # plain data (no closure): a closed loop stays picklable after its first rhs
        return laws, fo.fused_edges, uniform_or_array(self.plant.translational_mass, self.graph.n), position

    # ------------------------------------------------------------------ diagnostics
    def initial_state(self, positions, velocities, angles=None, angular_velocities=None, zt=None) -> np.ndarray:
        """Flat initial state; for the dynamic law the default ``zt(0)`` is on Omega_c.

        Parameters
        ----------
        positions : (n, d) array [m]
            Initial positions.
        velocities : (n, d) array [m/s]
            Initial velocities.
        angles, angular_velocities : (n,) arrays [rad], [rad/s], optional
            Headings and turn rates (rigid bodies).
        zt : (m,) array [m], optional
            The dynamic law's controller state (default: on the Casimir leaf).
        """
        lay = self.layout
        velocities, angular_velocities = self.plant.state_velocities(angles, velocities, angular_velocities)
        if lay.m_dynamic and zt is None:
            e = self.graph.edges
            p = self.plant.controlled_points(positions, velocities, angles, angular_velocities)[0]
            zt = np.linalg.norm(p[e[:, 1]] - p[e[:, 0]], axis=1) - self.formation.z_star
        return lay.pack(positions, velocities, angles, angular_velocities, zt)

    def diagnostics(self, t, y) -> dict:
        """Every named quantity at one state (energies [J], powers [W], errors, torques).

        Parameters
        ----------
        t : float [s]
            Time.
        y : (size,) array
            The flat state.
        """
        d = self.diagnostics_batch(np.asarray([t], dtype=float), np.asarray(y, dtype=float)[None, :])
        return {k: (float(v[0]) if np.ndim(v) == 1 else v[0]) for k, v in d.items()}

    def diagnostics_batch(self, t, Y) -> dict:
        """:meth:`diagnostics` for many states at once: t (B,), Y (B, size); every value gains a leading B.

        Parameters
        ----------
        t : (B,) array [s]
            Times.
        Y : (B, size) array
            Flat states, one per time.
        """
        s = self._step(t, Y)
        r, v, phi, w, _ = self.layout.unpack(Y)
        if not self.plant.holonomic:    # the energies and powers of the hand points' point-mass dynamics
            v = s["point_velocities"]
            s["acc"] = self.plant.point_accelerations(phi, self.layout.unpack(Y)[1], w, s["acc"], s["alpha"])
        fo, ext = s["formation"], s["external"]
        m = self.masses
        kinetic = 0.5 * np.sum(m[:, None] * v**2, axis=(-2, -1))
        spring = np.sum(self.formation.coupling.energy(fo["zt"]), axis=-1)
        W = kinetic + spring
        nu = ext["nu"] if ext is not None else np.zeros_like(v)
        b = self.formation.damping
        zdot = fo["zdot"]
        # dW/dt from the actual plant motion, and from the pH power balance
        ztdot = zdot  # static and dynamic law alike: zt' = F rdot
        dissipated = np.sum(zdot * (b * zdot), axis=-1)
        supplied = np.sum(v * nu, axis=(-2, -1))
        dW = np.sum(m[:, None] * v * s["acc"], axis=(-2, -1)) + np.sum(fo["f_r"] * ztdot, axis=-1)
        balance = -dissipated + supplied
        d = {
            "kinetic_energy": kinetic, "spring_energy": spring, "total_energy": W,
            "power_dissipated": dissipated, "power_supplied": supplied,
            "power_balance_residual": dW - balance, "distances": fo["z"], "distance_errors": fo["zt"],
            "spring_forces": fo["f_r"], "ecb_forces": fo["f"], "nu": nu,
        }
        if not self.plant.holonomic:
            d["hand_positions"] = s["points"]
            d["hand_velocities"] = v
            d["wheel_speeds"] = self.plant.wheel_speeds(self.layout.unpack(Y)[1], w)
            d["wheel_commands"] = s["commands"]
        elif self.layout.attitude:
            # the quadrotor's own quantities: thrusts and moments, rotor thrusts, attitude error
            d.update(self.plant.diagnostics(phi, v, w, s["commands"], s["u_r"]))
        elif self.plant.rigid_body:
            d["rotational_energy"] = 0.5 * np.sum(self.plant.rotational_inertia * w**2, axis=-1)
            d["wheel_torques"] = s["torques"]
            d["angle_error"] = s["orientation"]["angle_error"]
        if self.kind == "leader":
            at = ext["leader_error"]
            d["leader_error"] = at
            d["lyapunov"] = W + self.external.lyapunov_extra(at)
        elif self.kind == "position":
            d["position_error"] = ext["position_error"]
            d["omega"] = ext["omega"]
            d["lyapunov"] = self.external.lyapunov(ext["position_error"], ext["position_error_rate"], spring)
            # the sliding term's stability condition rho > |F^T f| (Proposition 6)
            FTf = np.sqrt(np.sum(fo["u"] ** 2, axis=(-2, -1)))
            d["rho_margin"] = self.external.rho - FTf
            d["target_positions"] = ext["target"]
        else:
            d["lyapunov"] = W
        return d
