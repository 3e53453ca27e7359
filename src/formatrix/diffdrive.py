"""Differential-drive robots: nonholonomic bases driven through a hand point (docs/diffdrive.md).

Per robot the state is the axle centre ``r = (x, y)`` [m], the heading ``theta`` [rad], the
forward speed ``v`` [m/s] and the yaw rate ``omega`` [rad/s]; the axle centre moves as
``rdot = v (cos theta, sin theta)``, so the no-side-slip constraint
``xdot sin theta - ydot cos theta = 0`` holds by construction (there is no side velocity state).

The formation laws act on the **hand point** ``p = r + l (cos theta, sin theta)`` at a distance
``l`` (``hand_offset``) ahead of the axle. With ``e = (cos theta, sin theta)`` and
``e_perp = (-sin theta, cos theta)``::

    pdot  = v e + l omega e_perp
    pddot = vdot e + l omegadot e_perp + v omega e_perp - l omega^2 e

The matrix ``[e, l e_perp]`` is invertible for ``l != 0``: the standard feedback linearisation
asks for the hand acceleration ``a = u / m`` of a point mass ``m`` under the formation force
``u`` [N] with::

    vdot = e . a + l omega^2,        omegadot = (e_perp . a - v omega) / l

and the hand point then obeys ``m pddot = u`` exactly; the heading is the internal dynamics.

Two plants share that geometry and that law (:meth:`DiffDrive.inverse_dynamics`):

* :class:`DiffDriveRobot` (dynamic): wheel torques in,
  ``M_v vdot = (tau_l + tau_r) / R``, ``I_w omegadot = b (tau_r - tau_l) / (2 R)`` with
  ``M_v = m + 2 J_w / R^2``, ``I_w = I + J_w b^2 / (2 R^2)`` (centre of mass on the axle);
* :class:`KinematicDiffDrive`: wheel speeds in, as robot drivers take them; the controller
  integrates the commanded wheel speeds (a dynamic extension: ``v``, ``omega`` of the state are
  the commanded speeds, followed exactly by the robot) and its command is their rate.

Wheel limits: ``max_wheel_speed`` [rad/s] (both plants) bounds each commanded wheel
acceleration by ``SPEED_RATE`` times the wheel's headroom to its limit (a Lipschitz governor:
wheel speeds that start within the limit stay within it);
``max_wheel_torque`` [N m] (dynamic plant) clips the torques.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _validate
from ._backend import clip, namespace, pytree, stack
from .agents import check_lumped
from .exceptions import FormatrixValueError
from .graph import _count

__all__ = ["DiffDriveRobot", "KinematicDiffDrive", "ROBOT_PRESETS", "SPEED_RATE"]

#: Rate [1/s] of the wheel-speed governor: a wheel's acceleration towards its limit is at most
#: ``SPEED_RATE`` times its headroom, ``|alpha| <= SPEED_RATE (w_max -+ w)``: a wheel approaches its
#: limit with the time constant ``1 / SPEED_RATE`` and never passes it (past it by a solver's error,
#: the bound turns negative and pulls it back); the bound is Lipschitz, so adaptive solvers keep
#: their step (a bound that falls to zero within a narrow band instead is stiff).
SPEED_RATE = 50.0

#: Published specifications (docs/diffdrive.md cites each value; "estimate" marks the values
#: no specification gives). Keys are the constructor's parameters.
ROBOT_PRESETS = {
    # ROBOTIS TurtleBot3 Burger e-manual (specifications): wheel radius 33 mm, wheel separation
    # 160 mm, mass ~1 kg, maximum translational velocity 0.22 m/s (-> 0.22 / 0.033 rad/s per wheel);
    # XL430-W250 actuator e-manual: stall torque 1.4 N m at 11.1 V. Yaw inertia: estimate, a uniform
    # 138 mm x 178 mm box of 1 kg; wheel inertia: estimate, a 28.5 g disc of radius 33 mm.
    "turtlebot3-burger": {"mass": 1.0, "yaw_inertia": 4.2e-3, "wheel_radius": 0.033, "track_width": 0.160,
                          "wheel_inertia": 1.55e-5, "max_wheel_speed": 0.22 / 0.033, "max_wheel_torque": 1.4},
    # GRITSBot X of the Robotarium (Pickem et al., ICRA 2017; Wilson et al., IEEE CSM 2020; the
    # Robotarium simulator's constants): wheel radius 16 mm, base length (track) 105 mm, maximum
    # linear velocity 0.2 m/s (-> 12.5 rad/s per wheel). Mass, inertias and torque: estimates.
    "gritsbot": {"mass": 0.25, "yaw_inertia": 3.0e-4, "wheel_radius": 0.016, "track_width": 0.105,
                 "wheel_inertia": 2.0e-6, "max_wheel_speed": 0.2 / 0.016, "max_wheel_torque": 0.05},
}


def _limit(value, name, n, unit):
    """None (no limit) or a per-robot positive limit (n,)."""
    return None if value is None else _validate.per_item(value, name, n, positive=True, unit=unit)


class DiffDrive:
    """What the two differential-drive plants share: the hand-point geometry, the wheel
    kinematics and the feedback-linearising law. A subclass provides ``translational_mass``
    (n,) [kg] (the hand point's mass m), ``_commands(vdot, omegadot, alpha)`` (the actuator
    commands for the wanted rates) and ``_rates(commands)`` (the rates they give)."""

    d = 2
    rigid_body = True
    holonomic = False

    def _common(self, *, wheel_radius, track_width, hand_offset, max_wheel_speed, n):
        n = _count(n, "n", 1)
        object.__setattr__(self, "n", n)
        for name, value in (("wheel_radius", wheel_radius), ("track_width", track_width), ("hand_offset", hand_offset)):
            object.__setattr__(self, name, _validate.per_item(value, name, n, positive=True, unit="m"))
        object.__setattr__(self, "max_wheel_speed", _limit(max_wheel_speed, "max_wheel_speed", n, "rad/s"))
        return n

    @property
    def body_radius(self) -> np.ndarray:
        """The robot's size in the figures: half the track width (n,) [m]."""
        return 0.5 * self.track_width

    # ---------------------------------------------------------------- geometry
    def controlled_points(self, positions, velocities, angles, angular_velocities):
        """The hand points ``p = r + l e`` (..., n, 2) [m] and their velocities
        ``pdot = v e + l omega e_perp`` (..., n, 2) [m/s].

        Parameters
        ----------
        positions : (..., n, 2) array [m]
            Axle centres.
        velocities : (..., n) array [m/s]
            Forward speeds.
        angles : (..., n) array [rad]
            Headings.
        angular_velocities : (..., n) array [rad/s]
            Yaw rates.
        """
        xp = namespace(angles)
        c, s = xp.cos(angles), xp.sin(angles)
        lw = self.hand_offset * angular_velocities
        p = positions + stack([self.hand_offset * c, self.hand_offset * s])
        return p, stack([velocities * c - lw * s, velocities * s + lw * c])

    def position_rates(self, angles, velocities):
        """``rdot = v (cos theta, sin theta)`` (..., n, 2) [m/s]: no side slip by construction.

        Parameters
        ----------
        angles : (..., n) array [rad]
            Headings.
        velocities : (..., n) array [m/s]
            Forward speeds.
        """
        xp = namespace(angles)
        return stack([velocities * xp.cos(angles), velocities * xp.sin(angles)])

    def point_accelerations(self, angles, velocities, angular_velocities, acc, alpha):
        """The hand points' accelerations ``pddot`` (..., n, 2) [m/s^2] for the rates ``acc = vdot``
        and ``alpha = omegadot`` (..., n).

        Parameters
        ----------
        angles, velocities, angular_velocities : (..., n) arrays [rad], [m/s], [rad/s]
            Headings, forward speeds, yaw rates.
        acc, alpha : (..., n) arrays [m/s^2], [rad/s^2]
            Forward and yaw accelerations.
        """
        xp = namespace(angles)
        c, s = xp.cos(angles), xp.sin(angles)
        l = self.hand_offset
        along = acc - l * angular_velocities**2
        across = l * alpha + velocities * angular_velocities
        return stack([along * c - across * s, along * s + across * c])

    def state_velocities(self, angles, velocities, angular_velocities=None):
        """The state's forward speeds and yaw rates (n,) for hand-point velocities (n, 2) [m/s]:
        ``v = e . pdot``, ``omega = e_perp . pdot / l`` (any hand velocity is reachable).

        Parameters
        ----------
        angles : (n,) array [rad]
            Headings.
        velocities : (n, 2) array [m/s]
            Hand-point velocities.
        angular_velocities : None
            Not accepted: the yaw rate follows from the hand velocity.
        """
        if angular_velocities is not None and np.any(np.asarray(angular_velocities) != 0.0):
            raise FormatrixValueError("a differential drive's initial yaw rate follows from its hand-point velocity "
                                      "(omega = e_perp . pdot / l); give `velocities` of the hand points only")
        c, s = np.cos(angles), np.sin(angles)
        v = np.asarray(velocities, dtype=float)
        with np.errstate(over="ignore", divide="ignore", invalid="ignore", under="ignore"):
            omega = (c * v[:, 1] - s * v[:, 0]) / self.hand_offset
        if not np.all(np.isfinite(omega)):
            k = int(np.argmax(~np.isfinite(omega)))
            raise FormatrixValueError(f"the initial yaw rate e_perp . pdot / l of robot {k} is not finite: `velocities` "
                                      f"{v[k].tolist()} m/s and `hand_offset` = {self.hand_offset[k]:g} m are out of range")
        return c * v[:, 0] + s * v[:, 1], omega

    def wheel_speeds(self, velocities, angular_velocities):
        """``(omega_left, omega_right) = (v -+ omega b / 2) / R`` (..., n, 2) [rad/s].

        Parameters
        ----------
        velocities : (..., n) array [m/s]
            Forward speeds.
        angular_velocities : (..., n) array [rad/s]
            Yaw rates.
        """
        half = 0.5 * self.track_width * angular_velocities
        return stack([(velocities - half) / self.wheel_radius, (velocities + half) / self.wheel_radius])

    # ---------------------------------------------------------------- the law
    def inverse_dynamics(self, angles, velocities, angular_velocities, u_r, u_phi=None, positions=None):
        """The feedback-linearising law: the commands under which the hand points obey
        ``m pddot = u_r`` (exactly while no wheel limit acts).

        Parameters
        ----------
        angles : (..., n) array [rad]
            Headings.
        velocities : (..., n) array [m/s]
            Forward speeds.
        angular_velocities : (..., n) array [rad/s]
            Yaw rates.
        u_r : (..., n, 2) array [N]
            The point-mass force on each hand point (formation law plus leader or position control).
        u_phi : None
            A differential drive takes no orientation effort (the heading is internal dynamics).
        positions : (..., n, 2) array [m], optional
            Axle centres (unused).
        """
        xp = namespace(angles)
        c, s = xp.cos(angles), xp.sin(angles)
        m, l = self.translational_mass, self.hand_offset
        ax, ay = u_r[..., 0] / m, u_r[..., 1] / m
        w = angular_velocities
        vdot = c * ax + s * ay + l * w * w
        wdot = (c * ay - s * ax - velocities * w) / l
        if self.max_wheel_speed is not None:
            vdot, wdot = self._govern(xp, velocities, w, vdot, wdot)
        return self._commands(vdot, wdot)

    def _govern(self, xp, v, w, vdot, wdot):
        """Bound each wheel's acceleration by SPEED_RATE times its headroom to the speed limit."""
        R, half = self.wheel_radius, 0.5 * self.track_width
        speeds = ((v - half * w) / R, (v + half * w) / R)
        accels = ((vdot - half * wdot) / R, (vdot + half * wdot) / R)
        lim = self.max_wheel_speed
        left, right = (clip(a, -SPEED_RATE * (lim + om), SPEED_RATE * (lim - om)) for om, a in zip(speeds, accels))
        return 0.5 * R * (left + right), R * (right - left) / self.track_width

    def dynamics(self, angles, velocities, angular_velocities, commands, external_forces=None, positions=None):
        """``(vdot, omegadot)``, each (..., n), under the commands; ``external_forces`` (..., n, 2) [N]
        act on the hand points (their generalised forces ``(e . f, l e_perp . f)``).

        Parameters
        ----------
        angles : (..., n) array [rad]
            Headings.
        velocities : (..., n) array [m/s]
            Forward speeds.
        angular_velocities : (..., n) array [rad/s]
            Yaw rates.
        commands : (..., n, 2) array
            What :meth:`inverse_dynamics` returned.
        external_forces : (..., n, 2) array [N], optional
            Forces on the hand points besides the commands.
        positions : (..., n, 2) array [m], optional
            Axle centres (unused: differential drives drive on their floor).
        """
        vdot, wdot = self._rates(commands)
        if external_forces is not None:
            xp = namespace(angles)
            c, s = xp.cos(angles), xp.sin(angles)
            fx, fy = external_forces[..., 0], external_forces[..., 1]
            vdot = vdot + (c * fx + s * fy) / self.translational_mass
            wdot = wdot + self.hand_offset * (c * fy - s * fx) / self.rotational_inertia
        return vdot, wdot


@pytree(data=("mass", "yaw_inertia", "wheel_radius", "track_width", "wheel_inertia", "hand_offset",
              "max_wheel_speed", "max_wheel_torque", "translational_mass", "rotational_inertia"), static=("n",))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class DiffDriveRobot(DiffDrive):
    """Dynamic differential-drive robots: wheel torques ``(tau_left, tau_right)`` [N m] in.

    ``M_v vdot = (tau_l + tau_r) / R`` and ``I_w omegadot = b (tau_r - tau_l) / (2 R)`` with
    ``M_v = m + 2 J_w / R^2`` and ``I_w = I + J_w b^2 / (2 R^2)`` (Lagrange's equations of the
    body and both wheels, centre of mass on the axle, rolling without slip).

    Parameters
    ----------
    mass : float or (n,) array [kg], > 0
        Body mass m (wheels included).
    yaw_inertia : float or (n,) array [kg m^2], > 0
        Body inertia I about the vertical axis through the axle centre.
    wheel_radius : float or (n,) array [m], > 0
        R.
    track_width : float or (n,) array [m], > 0
        b, the distance between the wheels.
    wheel_inertia : float or (n,) array [kg m^2], >= 0
        J_w, each wheel about its axle.
    hand_offset : float or (n,) array [m], > 0
        l, the distance of the controlled point ahead of the axle.
    max_wheel_speed : float, (n,) array [rad/s] or None
        Wheel-speed limit (None: none).
    max_wheel_torque : float, (n,) array [N m] or None
        Wheel-torque limit (None: none).
    n : int
        Number of robots.

    >>> robot = DiffDriveRobot(mass=1.0, yaw_inertia=4e-3, wheel_radius=0.033, track_width=0.16,
    ...                        wheel_inertia=0.0, hand_offset=0.1, n=1)
    >>> [float(x[0]) for x in robot.dynamics(np.zeros(1), np.zeros(1), np.zeros(1), np.array([[0.033, 0.033]]))]
    [2.0, 0.0]
    """

    mass: np.ndarray
    yaw_inertia: np.ndarray
    wheel_radius: np.ndarray
    track_width: np.ndarray
    wheel_inertia: np.ndarray
    hand_offset: np.ndarray
    max_wheel_speed: np.ndarray | None
    max_wheel_torque: np.ndarray | None
    n: int
    #: ``M_v = m + 2 J_w / R^2`` [kg], (n,): the hand point's mass too.
    translational_mass: np.ndarray
    #: ``I_w = I + J_w b^2 / (2 R^2)`` [kg m^2], (n,).
    rotational_inertia: np.ndarray
    commands_kind = "wheel_torques"

    def __init__(self, *, mass, yaw_inertia, wheel_radius, track_width, wheel_inertia, hand_offset,
                 max_wheel_speed=None, max_wheel_torque=None, n: int):
        n = self._common(wheel_radius=wheel_radius, track_width=track_width, hand_offset=hand_offset,
                         max_wheel_speed=max_wheel_speed, n=n)
        object.__setattr__(self, "mass", _validate.per_item(mass, "mass", n, positive=True, unit="kg"))
        object.__setattr__(self, "yaw_inertia", _validate.per_item(yaw_inertia, "yaw_inertia", n, positive=True,
                                                                   unit="kg m^2"))
        object.__setattr__(self, "wheel_inertia", _validate.per_item(wheel_inertia, "wheel_inertia", n,
                                                                     nonnegative=True, unit="kg m^2"))
        object.__setattr__(self, "max_wheel_torque", _limit(max_wheel_torque, "max_wheel_torque", n, "N m"))
        with np.errstate(over="ignore", divide="ignore", under="ignore", invalid="ignore"):
            jr = self.wheel_inertia / self.wheel_radius**2
            mass_v = self.mass + 2.0 * jr
            inertia_w = self.yaw_inertia + 0.5 * jr * self.track_width**2
        check_lumped(self, ((mass_v, "the hand point's mass m + 2 J_w / R^2", ("mass", "wheel_inertia", "wheel_radius"),
                             True),
                            (inertia_w, "the yaw inertia I + J_w b^2 / (2 R^2)",
                             ("yaw_inertia", "wheel_inertia", "track_width", "wheel_radius"), True)))
        object.__setattr__(self, "translational_mass", mass_v)
        object.__setattr__(self, "rotational_inertia", inertia_w)

    def _commands(self, vdot, wdot):
        force = self.translational_mass * vdot
        moment = 2.0 * self.rotational_inertia * wdot / self.track_width
        tau = stack([0.5 * self.wheel_radius * (force - moment), 0.5 * self.wheel_radius * (force + moment)])
        if self.max_wheel_torque is not None:
            lim = self.max_wheel_torque[:, None]
            tau = clip(tau, -lim, lim)
        return tau

    def _rates(self, commands):
        tl, tr = commands[..., 0], commands[..., 1]
        return ((tl + tr) / (self.wheel_radius * self.translational_mass),
                self.track_width * (tr - tl) / (2.0 * self.wheel_radius * self.rotational_inertia))

    def params(self) -> dict:
        """The parameters as plain data (for saving a configuration)."""
        return {"model": "diffdrive", **{k: (None if getattr(self, k) is None else getattr(self, k).tolist())
                                         for k in ("mass", "yaw_inertia", "wheel_radius", "track_width",
                                                   "wheel_inertia", "hand_offset", "max_wheel_speed",
                                                   "max_wheel_torque")}}


@pytree(data=("mass", "wheel_radius", "track_width", "hand_offset", "max_wheel_speed"), static=("n",))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class KinematicDiffDrive(DiffDrive):
    """Kinematic differential-drive robots: wheel speeds in (``v = R (w_l + w_r) / 2``,
    ``omega = R (w_r - w_l) / b``).

    The formation laws are force laws: the controller gives each hand point the virtual mass
    ``mass`` and integrates the wheel speeds it commands (a dynamic extension). The state's
    ``v``, ``omega`` are the commanded speeds (the robot follows them exactly), the command of
    :meth:`inverse_dynamics` is their rate, the wheel accelerations (..., n, 2) [rad/s^2], and the
    wheel speeds sent to the robot are :meth:`wheel_speeds` of the state.

    Parameters
    ----------
    mass : float or (n,) array [kg], > 0
        The virtual mass of each hand point (the formation laws' m).
    wheel_radius : float or (n,) array [m], > 0
        R.
    track_width : float or (n,) array [m], > 0
        b.
    hand_offset : float or (n,) array [m], > 0
        l.
    max_wheel_speed : float, (n,) array [rad/s] or None
        Wheel-speed limit (None: none).
    n : int
        Number of robots.

    >>> robot = KinematicDiffDrive(mass=1.0, wheel_radius=0.05, track_width=0.2, hand_offset=0.1, n=1)
    >>> robot.wheel_speeds(np.array([0.1]), np.array([1.0]))
    array([[1., 3.]])
    """

    mass: np.ndarray
    wheel_radius: np.ndarray
    track_width: np.ndarray
    hand_offset: np.ndarray
    max_wheel_speed: np.ndarray | None
    n: int
    commands_kind = "wheel_speeds"

    def __init__(self, *, mass, wheel_radius, track_width, hand_offset, max_wheel_speed=None, n: int):
        n = self._common(wheel_radius=wheel_radius, track_width=track_width, hand_offset=hand_offset,
                         max_wheel_speed=max_wheel_speed, n=n)
        object.__setattr__(self, "mass", _validate.per_item(mass, "mass", n, positive=True, unit="kg"))

    @property
    def translational_mass(self) -> np.ndarray:
        """The hand points' virtual mass (n,) [kg]."""
        return self.mass

    @property
    def rotational_inertia(self) -> np.ndarray:
        """``m l^2`` (n,) [kg m^2]: a force f on the hand point turns the robot as ``l e_perp . f / (m l^2)``."""
        return self.mass * self.hand_offset**2

    def _commands(self, vdot, wdot):
        half = 0.5 * self.track_width * wdot
        return stack([(vdot - half) / self.wheel_radius, (vdot + half) / self.wheel_radius])

    def _rates(self, commands):
        al, ar = commands[..., 0], commands[..., 1]
        return 0.5 * self.wheel_radius * (al + ar), self.wheel_radius * (ar - al) / self.track_width

    def params(self) -> dict:
        """The parameters as plain data (for saving a configuration)."""
        return {"model": "diffdrive_kinematic", **{k: (None if getattr(self, k) is None else getattr(self, k).tolist())
                                                   for k in ("mass", "wheel_radius", "track_width", "hand_offset",
                                                             "max_wheel_speed")}}
