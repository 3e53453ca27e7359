"""Agent (robot) models: the point mass and the three-omni-wheel rigid body of Section II-C.

Models never integrate themselves: they give accelerations from inputs, and the
simulator integrates. All parameters are per robot, shape (n,), SI units.

A robot model provides two pure functions (array API, batch-first), the only places the
closed loop, every engine and the controller alone take them from:

* ``inverse_dynamics(angles, velocities, angular_velocities, u_r, u_phi, positions=None) -> commands``: the
  actuator commands that realise the translational efforts ``u_r`` (..., n, d) [N] and the
  rotational ones ``u_phi`` (..., n) [N m] (point masses: the forces themselves; omni bases:
  wheel torques ``tau = G(q)^-1 (u_r + u_phi + C qdot)``);
* ``dynamics(angles, velocities, angular_velocities, commands, external_forces=None, positions=None) -> (acc, alpha)``:
  the accelerations the plant answers with (``alpha`` None without an angle), external forces on
  the bodies (..., n, d) [N] added to the commands' effect.

Both take the ``positions`` (..., n, d) [m] too: robots in space with a :class:`Ground` need them
(the contact, and the quadrotor's attitude loop holds a robot level near the ground); the others
ignore them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _validate
from ._backend import as_float, clip, cos_sin, matrix, matvec, namespace, pytree, stack
from .exceptions import FormatrixValueError
from .graph import _count

__all__ = ["PointMass", "OmniRobot", "Ground", "omni_input_matrix", "omni_input_matrix_inverse"]


@pytree(data=("height", "rate", "clearance"))
@dataclass(frozen=True, eq=False, kw_only=True)
class Ground:
    """The ground under robots in space (d = 3, z up): a unilateral contact at ``z = height``
    (``docs/quadrotor.md``, "The ground").

    A robot is on the ground where ``z <= height`` (``height``: where its centre is when it stands on
    its landing gear). There, with the penetration ``delta = height - z`` and ``omega`` = ``rate``,

    * vertically ``zddot = max(a, omega^2 delta - 2 omega zdot)``, with ``a`` the acceleration without
      the ground: a robot standing at ``delta = 0`` and at rest stays there exactly while ``a <= 0``,
      the ground then pushing with ``m (zddot - a) = m g - T_z`` (weight less the thrust), and lifts off
      as soon as ``a > 0``; an impact is caught by the critically damped penalty (a robot landing at
      ``v0`` sinks at most ``v0 / (e omega)``, then rises back to the surface without bouncing);
    * horizontally ``rddot_xy = -2 omega rdot_xy``: friction large enough that no applied horizontal
      force makes a robot slide; a sliding one stops at the rate ``2 omega``.

    The ground does no positive work: under a constant vertical force ``m a <= 0`` besides it (a free
    fall: ``a = -g``), ``1/2 m |v|^2 - m a z + m (1/2 omega^2 delta^2 - a delta)`` does not grow
    (tested). Rigid bodies (quadrotors) add the legs' hold on the attitude (:meth:`rotational`).

    Parameters
    ----------
    height : float [m]
        Height of a standing robot's centre (the ground plane plus the landing gear; default 0).
    rate : float [1/s], > 0
        omega, the contact's rate (default 100: a 1 m/s impact sinks at most 3.7 mm).
    clearance : float [m], > 0
        Below ``height + clearance`` a quadrotor's attitude loop asks for no tilt (default 0.02):
        robots take off straight up and land level (:meth:`near`).
    """

    height: float = 0.0
    rate: float = 100.0
    clearance: float = 0.02

    def __post_init__(self):
        object.__setattr__(self, "height", _validate.scalar(self.height, "height", unit="m"))
        object.__setattr__(self, "rate", _validate.scalar(self.rate, "rate", positive=True, unit="1/s"))
        object.__setattr__(self, "clearance", _validate.scalar(self.clearance, "clearance", positive=True, unit="m"))

    def near(self, positions):
        """Whether each robot is on or just above the ground, ``z <= height + clearance`` (..., n)
        (booleans): where a quadrotor's attitude loop holds it level (take-off and landing).

        Parameters
        ----------
        positions : (..., n, 3) array [m]
            Positions (z up).
        """
        return positions[..., 2] <= self.height + self.clearance

    def on_ground(self, positions):
        """Whether each robot touches the ground, ``z <= height`` (..., n) (booleans).

        Parameters
        ----------
        positions : (..., n, 3) array [m]
            Positions (z up).
        """
        return positions[..., 2] <= self.height

    def translational(self, positions, velocities, acc):
        """The accelerations (..., n, 3) [m/s^2] with the ground, from those without it ``acc``.

        Parameters
        ----------
        positions, velocities : (..., n, 3) arrays [m], [m/s]
            The robots' state.
        acc : (..., n, 3) array [m/s^2]
            Their accelerations without the ground (commands, gravity, external forces).
        """
        xp = namespace(positions, velocities, acc)
        w = self.rate
        vertical = xp.maximum(acc[..., 2], (w * w) * (self.height - positions[..., 2]) - (2.0 * w) * velocities[..., 2])
        held = xp.where(_VERTICAL, vertical[..., None], (-2.0 * w) * velocities)
        return xp.where(self.on_ground(positions)[..., None], held, acc)

    def rotational(self, positions, angular_velocities, alpha):
        """The angular accelerations (..., n, 3) [rad/s^2] of rigid bodies with the ground: on it, the
        legs take every moment of the rotors and damp the body rates, ``Omegadot = -2 omega Omega``
        (the attitude is held; a robot standing level stays level, exactly; the rotational energy
        ``1/2 Omega^T J Omega`` only falls).

        Parameters
        ----------
        positions : (..., n, 3) array [m]
            Positions (z up).
        angular_velocities : (..., n, 3) array [rad/s]
            Body rates Omega.
        alpha : (..., n, 3) array [rad/s^2]
            The angular accelerations without the ground.
        """
        xp = namespace(positions, angular_velocities, alpha)
        return xp.where(self.on_ground(positions)[..., None], (-2.0 * self.rate) * angular_velocities, alpha)

    def normal_force(self, positions, velocities, acc, masses):
        """The ground's push ``m (zddot - a)`` (..., n) [N] (0 off the ground) for the accelerations
        ``acc`` (..., n, 3) [m/s^2] without it (numpy; for diagnostics).

        Parameters
        ----------
        positions, velocities : (..., n, 3) arrays [m], [m/s]
            The robots' state.
        acc : (..., n, 3) array [m/s^2]
            Their accelerations without the ground.
        masses : (n,) array [kg]
            Their masses.
        """
        with_ground = np.asarray(self.translational(positions, velocities, acc))
        return masses * (with_ground[..., 2] - np.asarray(acc)[..., 2])

    def params(self) -> dict:
        """The parameters as plain data."""
        return {"height": self.height, "rate": self.rate, "clearance": self.clearance}


#: The vertical axis among (x, y, z): the ground's normal.
_VERTICAL = np.array([False, False, True])


def _check_ground(ground, d: int):
    """``ground`` (None or a Ground) for robots in d dimensions."""
    if ground is None:
        return None
    if not isinstance(ground, Ground):
        from .exceptions import FormatrixTypeError
        raise FormatrixTypeError(f"`ground` must be a Ground or None, got {type(ground).__name__}")
    if d != 3:
        raise FormatrixValueError(f"a `ground` needs robots in space (d = 3, z up), these move in d = {d}")
    return ground


class _Holonomic:
    """What holonomic plants (point masses, omni bases) answer where a differential drive maps
    its state to the controlled points: the positions and velocities are those points."""

    holonomic = True

    def controlled_points(self, positions, velocities, angles, angular_velocities):
        """The controlled points and their velocities: the positions and velocities themselves.

        Parameters
        ----------
        positions, velocities : (..., n, d) arrays [m], [m/s]
            Agent positions and velocities.
        angles, angular_velocities : (..., n) arrays [rad], [rad/s] or None
            Headings and turn rates (unused).
        """
        return positions, velocities

    def position_rates(self, angles, velocities):
        """``rdot``: the velocities themselves.

        Parameters
        ----------
        angles : (..., n) array [rad] or None
            Headings (unused).
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        """
        return velocities

    def point_accelerations(self, angles, velocities, angular_velocities, acc, alpha):
        """The controlled points' accelerations: ``acc`` itself.

        Parameters
        ----------
        angles, velocities, angular_velocities : arrays
            The state (unused).
        acc : (..., n, d) array [m/s^2]
            Translational accelerations.
        alpha : (..., n) array [rad/s^2] or None
            Angular accelerations (unused).
        """
        return acc

    def state_velocities(self, angles, velocities, angular_velocities=None):
        """The state's velocity blocks for initial velocities: ``(velocities, angular_velocities)``.

        Parameters
        ----------
        angles : (n,) array [rad] or None
            Headings (unused).
        velocities : (n, d) array [m/s]
            Agent velocities.
        angular_velocities : (n,) array [rad/s] or None
            Turn rates.
        """
        return velocities, angular_velocities


@pytree(data=("masses", "ground"), static=("n", "d"))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class PointMass(_Holonomic):
    """n point masses in d dimensions (paper eq. pto_mat_din): ``rdot = M^-1 p``, ``pdot = u``.

    Parameters
    ----------
    masses : float or (n,) array [kg], > 0
    n : int
        Number of agents.
    d : int
        Dimension (2 in the paper; any d >= 1).
    ground : Ground or None
        A ground under masses in space (d = 3, z up; default None: none). The point mass stays the
        gravity-compensated abstraction of an aerial robot (its own loop carries its weight): on the
        ground it stays while the commanded force points down or is zero, and lifts off when it
        points up.

    >>> PointMass(masses=1.5, n=2).acceleration(np.ones((2, 2)))
    array([[0.66666667, 0.66666667],
           [0.66666667, 0.66666667]])
    """

    masses: np.ndarray
    n: int
    d: int
    ground: Ground | None = None
    rigid_body = False
    commands_kind = "forces"

    def __init__(self, *, masses, n: int, d: int = 2, ground: Ground | None = None):
        object.__setattr__(self, "n", _count(n, "n", 1))
        object.__setattr__(self, "d", _count(d, "d", 1))
        object.__setattr__(self, "masses", _validate.per_item(masses, "masses", int(n), positive=True, unit="kg"))
        object.__setattr__(self, "ground", _check_ground(ground, self.d))

    @property
    def translational_mass(self) -> np.ndarray:
        """Mass m_i that multiplies the translational acceleration, (n,) [kg]."""
        return self.masses

    @property
    def body_radius(self) -> np.ndarray:
        """The default body radius, (n,) [m]: 0, a point (a scenario's ``[agents].radius`` gives a size)."""
        return np.zeros(self.n)

    def acceleration(self, forces) -> np.ndarray:
        """``rddot = M^-1 u`` for forces (..., n, d) [N] -> (..., n, d) [m/s^2].

        Parameters
        ----------
        forces : (..., n, d) array [N]
            Forces on the agents.
        """
        return self.acceleration_law(forces, self.masses[:, None])

    @staticmethod
    def acceleration_law(force, mass):
        """``rddot = u / m`` [m/s^2] from plain values (arrays, or floats in the fused kernel of
        large teams): the one definition of the point mass's dynamics (paper eq. pto_mat_din).

        Parameters
        ----------
        force : array or float [N]
            The force on the mass.
        mass : array or float [kg]
            Its mass.
        """
        return force / mass

    @property
    def fused_acceleration(self):
        """The plain-value dynamics the fused right-hand side of large teams compiles
        (:meth:`acceleration_law`), or None with a ground (its contact law stays unfused)."""
        return PointMass.acceleration_law if self.ground is None else None

    def inverse_dynamics(self, angles, velocities, angular_velocities, u_r, u_phi=None, positions=None):
        """The commands are the forces ``u_r`` (..., n, d) [N] themselves.

        Parameters
        ----------
        angles : (..., n) array [rad] or None
            Headings (rigid bodies; None for point masses).
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        angular_velocities : (..., n) array [rad/s] or None
            Turn rates (rigid bodies; None for point masses).
        u_r : (..., n, d) array [N]
            Translational efforts (formation law plus leader or position control).
        u_phi : (..., n) array [N m] or None
            Rotational efforts (orientation control; None for point masses).
        positions : (..., n, d) array [m], optional
            Positions (unused: the forces are the commands, on the ground too).
        """
        return u_r

    def dynamics(self, angles, velocities, angular_velocities, commands, external_forces=None, positions=None):
        """``(M^-1 (u + f_ext), None)``; ``external_forces`` (..., n, d) [N] act on the masses
        besides the commands (disturbances, the inputs of :func:`formatrix.linearize`); with a
        :class:`Ground` the contact (:meth:`Ground.translational`) at the ``positions``.

        Parameters
        ----------
        angles : (..., n) array [rad] or None
            Headings (rigid bodies; None for point masses).
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        angular_velocities : (..., n) array [rad/s] or None
            Turn rates (rigid bodies; None for point masses).
        commands : array
            What :meth:`inverse_dynamics` returned (forces [N] or wheel torques [N m]).
        external_forces : (..., n, d) array [N], optional
            Forces on the agents besides the commands (disturbances, linearisation inputs).
        positions : (..., n, d) array [m], optional
            Positions (needed with a ground).
        """
        acc = self.acceleration(commands if external_forces is None else commands + external_forces)
        if self.ground is None:
            return acc, None
        if positions is None:
            raise FormatrixValueError("point masses with a ground need the `positions` for their dynamics")
        return self.ground.translational(positions, velocities, acc), None

    def params(self) -> dict:
        """The parameters as plain data (for saving a configuration)."""
        return {"model": "point_mass", "masses": self.masses.tolist(), "d": self.d,
                **({} if self.ground is None else {"ground": self.ground.params()})}


def _floats(*xs):
    return tuple(as_float(x) for x in xs)


def _input_rows(phi, R, L):
    """The entries of ``G(q)`` (each (..., n)), row i, column j, as the paper writes them."""
    # each entry over R (numpy: one division for all four offsets); (-c) / R is -(c / R) bit for bit
    (c1, s1), (c, s), (c3, _), (c6, _) = cos_sin(phi, (np.pi / 3, 0.0, -np.pi / 3, np.pi / 6), divisor=R)
    LR = L / R          # (n,): matvec and matrix broadcast the entries to phi's shape
    return [[c1, -c, c3], [s1, -s, -c6], [LR, LR, LR]]


def _inverse_rows(phi, R, L):
    """The entries of ``G(q)^-1`` in closed form (each (..., n)): row w is
    ``R (2/3 cos(a_w), 2/3 sin(a_w), 1 / (3 L))`` with the wheel directions
    ``a = (phi + pi/3, phi + pi, phi - pi/3)``."""
    third = (1.0 / (3.0 * L)) * R      # (n,): broadcast by matvec and matrix
    # ((2/3) c) R: the products of every wheel at once (numpy)
    return [[c, s, third] for c, s in cos_sin(phi, (np.pi / 3, np.pi, -np.pi / 3), scale=(2.0 / 3.0, R))]


def omni_input_matrix(phi, wheel_radius, arm) -> np.ndarray:
    """``G_i(q_i)`` of the paper, stacked, shape (..., n, 3, 3): wheel torques -> base wrench.

    ``G = (1/R) [[c(phi+pi/3), -c(phi), c(phi-pi/3)], [s(phi+pi/3), -s(phi), -c(phi+pi/6)], [L, L, L]]``.
    (``-c(phi + pi/6) = s(phi - pi/3)``: the wheels push along unit vectors 120 deg apart.)

    >>> G = omni_input_matrix(np.array([0.0]), np.array([0.5]), np.array([1.0]))
    >>> np.round(G[0], 6)
    array([[ 1.      , -2.      ,  1.      ],
           [ 1.732051, -0.      , -1.732051],
           [ 2.      ,  2.      ,  2.      ]])
    """
    return matrix(_input_rows(*_floats(phi, wheel_radius, arm)))


def omni_input_matrix_inverse(phi, wheel_radius, arm) -> np.ndarray:
    """``G_i(q_i)^-1`` in closed form, shape (..., n, 3, 3).

    The columns of G are ``(e_w / R, L / R)`` with unit vectors e_w 120 deg apart, for which
    ``sum_w e_w = 0`` and ``sum_w e_w e_w^T = (3/2) I``. Hence row w of the inverse is
    ``R (2/3 e_w^T, 1 / (3 L))``: exact, no linear solve.

    >>> phi, R, L = np.array([0.3]), np.array([0.024]), np.array([0.2])
    >>> np.allclose(omni_input_matrix(phi, R, L) @ omni_input_matrix_inverse(phi, R, L), np.eye(3))
    True
    """
    return matrix(_inverse_rows(*_floats(phi, wheel_radius, arm)))


@pytree(data=("base_mass", "arm", "wheel_radius", "base_inertia", "wheel_inertia", "coriolis_coefficient",
              "translational_mass", "rotational_inertia"), static=("n", "max_wheel_torque"))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class OmniRobot(_Holonomic):
    """Omnidirectional bases with three omni-wheels at 120 deg (paper eq. MB_dynamic_equation).

    ``M_b qddot + C(q, qdot) qdot = G(q) tau`` per robot, ``q = (x, y, phi)``, with
    ``M_b = diag(m, m, I)``, ``m = m_b + 3 J_r / (2 R^2)``, ``I = I_b + 3 J_r L^2 / (2 R^2)`` and
    ``C = [[0, a phidot, 0], [-a phidot, 0, 0], [0, 0, 0]]``, ``a = 3 J_r / (2 R^2)``.

    Parameters (each a float or an (n,) array)
    ------------------------------------------
    base_mass : m_b [kg], > 0
    arm : L [m], > 0, centre of mass to wheel axis
    wheel_radius : R [m], > 0
    base_inertia : I_b [kg m^2], > 0
    wheel_inertia : J_r [kg m^2], >= 0
    max_wheel_torque : [N m], > 0, or None
        The motors' torque limit (None, the default: none). The plant's wheels deliver at most
        this torque, and a sampled controller (``[deployment]``) clips its commands to it unless
        its ``saturation`` says otherwise.
    n : int

    >>> robot = OmniRobot(base_mass=1.5, arm=0.2, wheel_radius=0.024, base_inertia=0.0216,
    ...                   wheel_inertia=12.24e-6, n=1)
    >>> float(robot.translational_mass[0])
    1.531875
    """

    base_mass: np.ndarray
    arm: np.ndarray
    wheel_radius: np.ndarray
    base_inertia: np.ndarray
    wheel_inertia: np.ndarray
    max_wheel_torque: np.ndarray | None
    n: int
    d = 2
    rigid_body = True
    commands_kind = "wheel_torques"

    def __init__(self, *, base_mass, arm, wheel_radius, base_inertia, wheel_inertia, max_wheel_torque=None, n: int):
        n = _count(n, "n", 1)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "max_wheel_torque", None if max_wheel_torque is None else _validate.per_item(
            max_wheel_torque, "max_wheel_torque", n, positive=True, unit="N m"))
        for name, value, unit, pos in (
            ("base_mass", base_mass, "kg", True),
            ("arm", arm, "m", True),
            ("wheel_radius", wheel_radius, "m", True),
            ("base_inertia", base_inertia, "kg m^2", True),
            ("wheel_inertia", wheel_inertia, "kg m^2", False),
        ):
            arr = _validate.per_item(value, name, n, positive=pos, nonnegative=not pos, unit=unit)
            object.__setattr__(self, name, arr)
        # the lumped constants of the model, computed once (every evaluation uses them)
        with np.errstate(over="ignore", divide="ignore", under="ignore", invalid="ignore"):
            a = 1.5 * self.wheel_inertia / self.wheel_radius**2
            m = self.base_mass + a
            inertia = self.base_inertia + a * self.arm**2
        check_lumped(self, ((a, "the wheels' reflected mass 3 J_r / (2 R^2)", ("wheel_inertia", "wheel_radius"), False),
                            (m, "the translational mass m_b + 3 J_r / (2 R^2)", ("base_mass", "wheel_inertia", "wheel_radius"),
                             True),
                            (inertia, "the rotational inertia I_b + 3 J_r L^2 / (2 R^2)",
                             ("base_inertia", "wheel_inertia", "arm", "wheel_radius"), True)))
        object.__setattr__(self, "coriolis_coefficient", a)
        object.__setattr__(self, "translational_mass", m)
        object.__setattr__(self, "rotational_inertia", inertia)

    #: ``a = 3 J_r / (2 R^2)`` [kg], (n,).
    coriolis_coefficient: np.ndarray
    #: ``m = m_b + 3 J_r / (2 R^2)`` [kg], (n,).
    translational_mass: np.ndarray
    #: ``I = I_b + 3 J_r L^2 / (2 R^2)`` [kg m^2], (n,).
    rotational_inertia: np.ndarray

    @property
    def body_radius(self) -> np.ndarray:
        """The default body radius ``L + R``, (n,) [m]: the centre to the wheels' outer edge."""
        return self.arm + self.wheel_radius

    def mass_matrix(self) -> np.ndarray:
        """``M_b`` per robot, (n, 3, 3) [kg, kg m^2]."""
        M = np.zeros((self.n, 3, 3))
        M[:, 0, 0] = M[:, 1, 1] = self.translational_mass
        M[:, 2, 2] = self.rotational_inertia
        return M

    def coriolis_matrix(self, qdot) -> np.ndarray:
        """``C_i(q_i, qdot_i)`` per robot, (n, 3, 3).

        Parameters
        ----------
        qdot : (n, 3) array [m/s, m/s, rad/s]
            Pose rates per robot.
        """
        qdot = np.asarray(qdot, dtype=float)
        C = np.zeros((self.n, 3, 3))
        w = self.coriolis_coefficient * qdot[:, 2]
        C[:, 0, 1] = w
        C[:, 1, 0] = -w
        return C

    def coriolis_force(self, qdot) -> np.ndarray:
        """``C(q, qdot) qdot`` per robot, (..., n, 3) [N, N m], without forming C.

        Parameters
        ----------
        qdot : (..., n, 3) array [m/s, m/s, rad/s]
            Pose rates per robot.
        """
        (qdot,) = _floats(qdot)
        w = self.coriolis_coefficient * qdot[..., 2]
        return stack([w * qdot[..., 1], -w * qdot[..., 0], 0.0 * w])

    def input_matrix(self, q) -> np.ndarray:
        """``G_i(q_i)`` per robot, (..., n, 3, 3) [1/m].

        Parameters
        ----------
        q : (..., n, 3) array [m, m, rad]
            Poses ``(x, y, phi)`` per robot.
        """
        (q,) = _floats(q)
        return omni_input_matrix(q[..., 2], self.wheel_radius, self.arm)

    def input_matrix_inverse(self, q) -> np.ndarray:
        """``G_i(q_i)^-1`` per robot, (..., n, 3, 3) [m], in closed form.

        Parameters
        ----------
        q : (..., n, 3) array [m, m, rad]
            Poses ``(x, y, phi)`` per robot.
        """
        (q,) = _floats(q)
        return omni_input_matrix_inverse(q[..., 2], self.wheel_radius, self.arm)

    def torques(self, q, wrench) -> np.ndarray:
        """Wheel torques ``tau = G^-1 w`` for base wrenches w (..., n, 3) [N, N, N m] -> (..., n, 3) [N m].

        Parameters
        ----------
        q : (..., n, 3) array [m, m, rad]
            Poses ``(x, y, phi)`` per robot.
        wrench : (..., n, 3) array [N, N, N m]
            Base wrenches.
        """
        (wrench,) = _floats(wrench)
        return matvec(self.input_matrix_inverse(q), wrench)

    def acceleration(self, q, qdot, tau) -> np.ndarray:
        """``qddot = M_b^-1 (G(q) tau - C(q, qdot) qdot)``, (..., n, 3).

        Parameters
        ----------
        q : (..., n, 3) array [m, m, rad]
            Poses ``(x, y, phi)`` per robot.
        qdot : (..., n, 3) array [m/s, m/s, rad/s]
            Pose rates per robot.
        tau : (..., n, 3) array [N m]
            Wheel torques.
        """
        (tau,) = _floats(tau)
        w = matvec(self.input_matrix(q), tau) - self.coriolis_force(qdot)
        xp = namespace(w)
        return xp.concat([w[..., :2] / self.translational_mass[:, None],
                          w[..., 2:] / self.rotational_inertia[:, None]], axis=-1)

    def inverse_dynamics(self, angles, velocities, angular_velocities, u_r, u_phi, positions=None):
        """The paper's inverse-dynamics law ``tau = G(q)^-1 (u_r + u_phi + C(q, qdot) qdot)``,
        (..., n, 3) [N m], for efforts u_r (..., n, 2) [N] and u_phi (..., n) [N m].

        Parameters
        ----------
        angles : (..., n) array [rad]
            Headings.
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        angular_velocities : (..., n) array [rad/s]
            Turn rates.
        u_r : (..., n, d) array [N]
            Translational efforts (formation law plus leader or position control).
        u_phi : (..., n) array [N m]
            Rotational efforts (orientation control).
        positions : (..., n, 2) array [m], optional
            Positions (unused).
        """
        cw = self.coriolis_coefficient * angular_velocities        # C(q, qdot) qdot = (cw vy, -cw vx, 0)
        wrench = [u_r[..., 0] + cw * velocities[..., 1], u_r[..., 1] - cw * velocities[..., 0], u_phi]
        return matvec(_inverse_rows(angles, self.wheel_radius, self.arm), wrench)

    def dynamics(self, angles, velocities, angular_velocities, commands, external_forces=None, positions=None):
        """The plant ``M_b qddot = G(q) tau - C(q, qdot) qdot + (f_ext, 0)``: ``(acc (..., n, 2),
        alpha (..., n))``; ``external_forces`` (..., n, 2) [N] act on the bases' centres of mass.

        Parameters
        ----------
        angles : (..., n) array [rad]
            Headings.
        velocities : (..., n, d) array [m/s]
            Agent velocities.
        angular_velocities : (..., n) array [rad/s]
            Turn rates.
        commands : (..., n, 3) array [N m]
            Wheel torques.
        external_forces : (..., n, d) array [N], optional
            Forces on the agents besides the commands (disturbances, linearisation inputs).
        positions : (..., n, 2) array [m], optional
            Positions (unused: omni bases drive on their floor).
        """
        if self.max_wheel_torque is not None:        # the motors deliver at most their limit
            lim = self.max_wheel_torque[:, None]
            commands = clip(commands, -lim, lim)
        cw = self.coriolis_coefficient * angular_velocities
        w = matvec(_input_rows(angles, self.wheel_radius, self.arm), commands)
        acc = stack([w[..., 0] - cw * velocities[..., 1], w[..., 1] + cw * velocities[..., 0]])
        if external_forces is not None:
            acc = acc + external_forces
        return acc / self.translational_mass[:, None], w[..., 2] / self.rotational_inertia

    def params(self) -> dict:
        """The parameters as plain data (for saving a configuration)."""
        return {"model": "omni", "base_mass": self.base_mass.tolist(), "arm": self.arm.tolist(),
                "wheel_radius": self.wheel_radius.tolist(), "base_inertia": self.base_inertia.tolist(),
                "wheel_inertia": self.wheel_inertia.tolist(),
                **({} if self.max_wheel_torque is None else {"max_wheel_torque": self.max_wheel_torque.tolist()})}


def check_lumped(plant, checks) -> None:
    """Raise FormatrixValueError naming the parameters when a lumped constant of a robot model is
    not finite (or not positive): extreme but finite parameters (R = 1e-320 m, L = 1e300 m) can
    overflow them, and the user gets the keys they wrote instead of a numpy warning.

    ``checks``: ``(value (n,), what, parameter names, positive)`` for each constant (computed by
    the caller under ``np.errstate(all="ignore")``).
    """
    for value, what, names, positive in checks:
        bad = ~np.isfinite(value) | ((value <= 0) if positive else False)
        if np.any(bad):
            k = int(np.argmax(bad))
            given = ", ".join(f"`{p}` = {getattr(plant, p)[k]:g}" for p in names)
            raise FormatrixValueError(f"{given} give {what} = {value[k]:g} at index {k}, not a finite positive "
                                      "number: the values are out of range")


def check_plant(plant, n: int, d: int) -> None:
    """Raise if a plant does not match the team size / dimension."""
    if plant.n != n:
        raise FormatrixValueError(f"the robot model describes {plant.n} agents, the graph has {n}")
    if plant.d != d:
        raise FormatrixValueError(f"the robot model works in d = {plant.d}, the positions have d = {d}")
