"""The quadrotor: a rigid body with four rotors and an inner geometric attitude loop on SO(3).

The formation law sees each quadrotor as a point mass in 3D (its translational dynamics); the
inner loop of :class:`AttitudeControl` (Lee, Leok and McClamroch, "Geometric tracking control of
a quadrotor UAV on SE(3)", CDC 2010) realises the force the formation law commands plus the
gravity compensation ``m g e3``. Both are written once, against the array API and batch-first,
like every plant of :mod:`formatrix.agents` (``docs/quadrotor.md`` derives and cites them).

The state of one robot: position r and velocity v (world frame, z up) [m], [m/s]; the attitude as
a unit quaternion ``q = (w, x, y, z)`` (scalar first, body -> world) and the body rates Omega
[rad/s] (body frame). With ``R = R(q)``, ``J = diag(J1, J2, J3)`` and the collective thrust f [N]
and body moments M [N m] that the four clipped rotor thrusts give (the mixer),

* ``m rddot = f R e3 - m g e3 + f_ext``,
* ``J Omegadot = M - Omega x J Omega``,
* ``qdot = 1/2 q (x) (0, Omega) + lambda (1 - |q|^2) q``.

The last term keeps ``|q| = 1`` attracting (``d|q|^2/dt = 2 lambda (1 - |q|^2) |q|^2``): it is zero
on the unit sphere, so it changes no trajectory of the exact flow, and it pulls back the drift of a
numerical solver (gain ``lambda`` = ``norm_gain`` [1/s]). ``R(q)`` divides by ``|q|^2`` and is
therefore a rotation for every q != 0.

Rotors (X configuration, arm L from the centre to each rotor axis, ``a = L / sqrt(2)``; body x
forward, y left): rotor 1 at (a, -a), 2 at (-a, -a), 3 at (-a, a), 4 at (a, a); rotors 1 and 3
give the reaction torque ``-kappa f_i`` about b3, rotors 2 and 4 ``+kappa f_i``, with
``kappa = k_M / k_F`` [m] (drag-torque over thrust coefficient, thrust ``f_i = k_F w_i^2``). The
mixer ``(f, M1, M2, M3) = B (f_1..f_4)``,

    B = [[1, 1, 1, 1], [-a, -a, a, a], [-a, a, a, -a], [-kappa, kappa, -kappa, kappa]],

has orthogonal rows, so ``B^-1 = B^T diag(1, 1/a^2, 1/a^2, 1/kappa^2) / 4`` exactly. Each rotor
thrust is clipped to ``[min_thrust, max_thrust]`` inside the plant; the rotors are taken as
instantaneous (no motor lag).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _validate
from ._backend import as_float, matrix, namespace, pytree, stack
from .agents import Ground, _check_ground, _Holonomic
from .exceptions import FormatrixValueError
from .graph import _count

__all__ = ["Quadrotor", "AttitudeControl", "CRAZYFLIE2", "rotation_matrix", "quaternion_from_euler", "mixer_matrix",
           "GRAVITY"]

#: Standard gravity [m/s^2].
GRAVITY = 9.80665
#: Radius of a rotor disc [m] (45 mm propellers): what a quadrotor's body radius adds to its arm.
ROTOR_RADIUS = 0.0225

#: Crazyflie 2.x defaults (SI). Mass, arm and inertia: Förster 2015 (ETH Zurich, "System identification of
#: the Crazyflie 2.0 nano quadrocopter"), Table 2.1 and the inertia of Sec. 2.3; the thrust coefficient
#: k_F = 3.16e-10 N/rpm^2 (Förster's static thrust-stand fit, as used by gym-pybullet-drones' cf2x model),
#: the torque-to-thrust ratio kappa = 0.005964552 m (Förster's fit M = 0.005964552 T + 1.56e-5 N m), so
#: k_M = kappa k_F; the largest thrust per rotor 0.15 N (k_F at the top speed of about 21 700 rpm gives
#: 0.149 N; thrust-to-weight ratio 2.27). See ``docs/quadrotor.md``.
CRAZYFLIE2 = {
    "mass": 0.027,                                      # [kg]
    "arm": 0.046,                                       # [m], centre to rotor axis
    "inertia": (1.6571710e-5, 1.6655602e-5, 2.9261652e-5),   # [kg m^2], body principal axes
    "thrust_coefficient": 3.16e-10 * (60.0 / (2.0 * np.pi)) ** 2,            # k_F [N s^2/rad^2]
    "torque_coefficient": 0.005964552 * 3.16e-10 * (60.0 / (2.0 * np.pi)) ** 2,  # k_M [N m s^2/rad^2]
    "max_thrust": 0.15,                                 # [N] per rotor
    "min_thrust": 0.0,                                  # [N] per rotor
    # attitude loop (per unit inertia): k_R = J KP, k_Omega = J KD; roll and pitch at 20 rad/s,
    # critically damped, yaw slower (its authority is kappa / a = 0.18 of roll's)
    "KP": (400.0, 400.0, 100.0),                        # [1/s^2]
    "KD": (40.0, 40.0, 20.0),                           # [1/s]
}


#: sqrt(2) (the mixer's arm factor; a constant rather than numpy's sqrt on every call: the same value)
_SQRT2 = math.sqrt(2.0)


def _rotation_rows(q):
    """The entries ``R[i][j]`` (each (...)) of the rotation of a quaternion q (..., 4) (any q != 0)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # each product once (numpy repeats what it is asked; the values are the same)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    s = 2.0 / (w * w + xx + yy + zz)
    return [[1.0 - s * (yy + zz), s * (xy - wz), s * (xz + wy)],
            [s * (xy + wz), 1.0 - s * (xx + zz), s * (yz - wx)],
            [s * (xz - wy), s * (yz + wx), 1.0 - s * (xx + yy)]]


def rotation_matrix(q) -> np.ndarray:
    """``R(q)`` (..., 3, 3) of quaternions ``q = (w, x, y, z)`` (..., 4), body -> world; q need not
    be normalised (``R(c q) = R(q)``).

    Parameters
    ----------
    q : (..., 4) array
        Quaternions, scalar first.

    >>> np.round(rotation_matrix(np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])), 12)
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    return matrix(_rotation_rows(as_float(q)))


def quaternion_from_euler(roll, pitch, yaw) -> np.ndarray:
    """Unit quaternions (..., 4) (w, x, y, z) of Z-Y-X Euler angles [rad]: ``R = Rz(yaw) Ry(pitch) Rx(roll)``
    (scipy's ``Rotation.from_euler("ZYX", ...)``).

    Parameters
    ----------
    roll, pitch, yaw : float or arrays [rad]
        The angles (broadcast together).

    >>> np.round(quaternion_from_euler(0.0, 0.0, np.pi), 12)
    array([0., 0., 0., 1.])
    """
    from scipy.spatial.transform import Rotation

    r, p, y = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    rot = Rotation.from_euler("ZYX", np.stack([y.ravel(), p.ravel(), r.ravel()], axis=-1))
    q = rot.as_quat(scalar_first=True)
    q = q * np.where(q[:, :1] < 0, -1.0, 1.0)          # the hemisphere w >= 0
    return q.reshape(r.shape + (4,))


def mixer_matrix(arm, drag_ratio) -> np.ndarray:
    """The mixer ``B`` (..., 4, 4): rotor thrusts [N] -> (collective thrust [N], body moments [N m]).

    Parameters
    ----------
    arm : float or (n,) array [m]
        Centre to rotor axis, L (X configuration: ``a = L / sqrt(2)`` along each body axis).
    drag_ratio : float or (n,) array [m]
        ``kappa = k_M / k_F``.

    >>> B = mixer_matrix(0.046, 0.006)
    >>> np.allclose(B @ np.linalg.inv(B), np.eye(4)), np.round(B[1] / B[1, 2], 12).tolist()
    (True, [-1.0, -1.0, 1.0, 1.0])
    """
    a, k = np.asarray(arm, dtype=float) / np.sqrt(2.0), np.asarray(drag_ratio, dtype=float)
    one = np.ones_like(a * k)
    return matrix([[one, one, one, one], [-a * one, -a * one, a * one, a * one],
                   [-a * one, a * one, a * one, -a * one], [-k * one, k * one, -k * one, k * one]])


def _cross(a, b):
    """``a x b`` of two 3-vectors given as component lists (each (...))."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


@pytree(data=("kR", "kOmega", "yaw"), static=("n",))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class AttitudeControl:
    """The geometric attitude loop on SO(3) of Lee, Leok and McClamroch (2010), per robot.

    For a desired force ``f_des`` [N] (world): ``b3d = f_des / |f_des|``, ``b1c = (cos psi_d,
    sin psi_d, 0)``, ``b2d = b3d x b1c / |b3d x b1c|``, ``b1d = b2d x b3d``, ``R_d = [b1d b2d b3d]``;
    ``e_R = 1/2 vee(R_d^T R - R^T R_d)``, ``e_Omega = Omega`` and

        f = f_des . R e3,    M = -k_R e_R - k_Omega e_Omega + Omega x J Omega.

    The desired rates and angular accelerations of the paper's full law (``Omega_d``,
    ``Omegadot_d``, from derivatives of ``f_des``) are dropped: the formation law's force changes
    slowly beside the inner loop's time constants (``docs/quadrotor.md``), so ``Omega_d = 0``.
    At ``|f_des| = 0`` (a commanded free fall) ``b3d`` is undefined: the loop then only damps the
    rates (``R_d = 0``, ``e_R = 0``) and the thrust is 0.

    Parameters
    ----------
    kR : (3,) or (n, 3) array [N m/rad], > 0
        Attitude gains about b1, b2, b3.
    kOmega : (3,) or (n, 3) array [N m s/rad], > 0
        Rate gains.
    yaw : float or (n,) array [rad]
        Desired heading psi_d of b1 (constant).
    n : int
        Number of robots.
    """

    kR: np.ndarray
    kOmega: np.ndarray
    yaw: np.ndarray
    n: int

    def __init__(self, *, kR, kOmega, yaw=0.0, n: int):
        n = _count(n, "n", 1)
        object.__setattr__(self, "n", n)
        for name, value, unit in (("kR", kR, "N m/rad"), ("kOmega", kOmega, "N m s/rad")):
            object.__setattr__(self, name, _per_axis(value, name, n, unit))
        object.__setattr__(self, "yaw", _validate.per_item(yaw, "yaw", n, unit="rad"))

    def desired_frame(self, force):
        """``(b1d, b2d, b3d)``, each a component list of (..., n) arrays, for desired forces (..., n, 3) [N].

        Parameters
        ----------
        force : (..., n, 3) array [N]
            The desired forces ``f_des`` (world frame).
        """
        xp = namespace(force, self.yaw)
        fx, fy, fz = force[..., 0], force[..., 1], force[..., 2]
        inv = 1.0 / xp.maximum(xp.sqrt(fx * fx + fy * fy + fz * fz), _TINY_FORCE)
        b3 = [fx * inv, fy * inv, fz * inv]
        c, s = xp.cos(self.yaw), xp.sin(self.yaw)
        b2 = [-b3[2] * s, b3[2] * c, b3[0] * s - b3[1] * c]        # b3d x b1c
        inv2 = 1.0 / xp.maximum(xp.sqrt(b2[0] * b2[0] + b2[1] * b2[1] + b2[2] * b2[2]), _TINY_DIRECTION)
        b2 = [b * inv2 for b in b2]
        return _cross(b2, b3), b2, b3

    def evaluate(self, angles, angular_velocities, force, inertia, level=None, *, diagonal=True) -> dict:
        """Thrust f (..., n) [N], moments M (..., n, 3) [N m], ``e_R`` (..., n, 3) [rad] and
        ``E = R_d^T R`` (nested lists of (..., n)); where ``level`` holds (a robot on or just above
        the ground) the moments only damp the rates (``e_R`` taken as 0: no tilt demand, and
        nothing that builds up while the ground holds the body). ``diagonal=False`` leaves E's
        diagonal out (None; the loop needs only the rest: the inverse dynamics on every rhs).

        Parameters
        ----------
        angles : (..., n, 4) array
            Attitude quaternions (w, x, y, z).
        angular_velocities : (..., n, 3) array [rad/s]
            Body rates Omega.
        force : (..., n, 3) array [N]
            Desired forces ``f_des`` (world frame).
        inertia : (n, 3) array [kg m^2]
            Principal inertias J.
        level : (..., n) booleans, optional
            Robots to hold level (default None: none).
        diagonal : bool
            Compute E's diagonal too (default True).
        """
        R = _rotation_rows(angles)
        b = self.desired_frame(force)
        E = [[b[i][0] * R[0][j] + b[i][1] * R[1][j] + b[i][2] * R[2][j] if diagonal or i != j else None
              for j in range(3)] for i in range(3)]
        eR = [0.5 * (E[2][1] - E[1][2]), 0.5 * (E[0][2] - E[2][0]), 0.5 * (E[1][0] - E[0][1])]
        w = [angular_velocities[..., k] for k in range(3)]
        gyro = _cross(w, [inertia[:, k] * w[k] for k in range(3)])
        tilt = eR if level is None else [namespace(angles).where(level, 0.0, e) for e in eR]
        M = [-self.kR[:, k] * tilt[k] - self.kOmega[:, k] * w[k] + gyro[k] for k in range(3)]
        f = force[..., 0] * R[0][2] + force[..., 1] * R[1][2] + force[..., 2] * R[2][2]
        return {"thrust": f, "moments": stack(M), "rotation_error": stack(eR), "E": E}


#: Below these the desired force / the b3d x b1c direction count as zero (degenerate, see AttitudeControl).
_TINY_FORCE = 1e-12          # [N]
_TINY_DIRECTION = 1e-12


def _per_axis(value, name, n, unit):
    """A number (every axis, every robot), three numbers (b1, b2, b3; every robot) or (n, 3), all > 0."""
    arr = _validate.float_array(value, name)
    if arr.ndim == 0 or arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3)).copy()
    elif arr.shape != (n, 3):
        raise FormatrixValueError(f"`{name}` must be a number, 3 numbers (about b1, b2, b3) or shape ({n}, 3), "
                                  f"got shape {arr.shape}")
    if np.any(arr <= 0):
        k = tuple(int(i) for i in np.argwhere(arr <= 0)[0])
        raise FormatrixValueError(f"`{name}` must be > 0 {unit}, got {arr[k]} at index {k}")
    return arr


@pytree(data=("mass", "arm", "inertia", "thrust_coefficient", "torque_coefficient", "max_thrust", "min_thrust",
              "gravity", "norm_gain", "attitude", "ground"), static=("n",))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class Quadrotor(_Holonomic):
    """n quadrotors (rigid bodies with four rotors in X configuration) and their attitude loop.

    Plant interface (see :mod:`formatrix.agents`): ``inverse_dynamics`` is the geometric attitude
    loop (commands: collective thrust and body moments, (..., n, 4) [N, N m, N m, N m]), ``dynamics``
    the rigid body with the mixer and the clipped rotor thrusts, ``attitude_rate`` the quaternion
    kinematics. The attitude block of the state is a quaternion (n, 4), the rate block the body
    rates (n, 3).

    Parameters (per robot: a float or an (n,) array; inertia (3,) or (n, 3))
    -----------------------------------------------------------------------
    mass : m [kg], > 0
    arm : L [m], > 0, centre to rotor axis
    inertia : J1, J2, J3 [kg m^2], > 0, principal inertias about b1, b2, b3
    thrust_coefficient : k_F [N s^2/rad^2], > 0 (rotor thrust ``k_F w^2``)
    torque_coefficient : k_M [N m s^2/rad^2], > 0 (rotor drag torque ``k_M w^2``)
    max_thrust : [N] per rotor, > min_thrust
    min_thrust : [N] per rotor, >= 0 (default 0)
    attitude : AttitudeControl
        The inner loop (gains, desired yaw).
    gravity : float [m/s^2]
        g (default 9.80665).
    norm_gain : float [1/s]
        lambda of the quaternion norm stabilisation (default 1).
    ground : Ground or None
        The ground the robots stand on, take off from and land on (default None: none);
        ``docs/quadrotor.md``, "The ground".
    n : int

    >>> quad = Quadrotor.crazyflie2(n=2)
    >>> q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 1))
    >>> cmd = quad.inverse_dynamics(q, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    >>> np.round(cmd[:, 0] / (quad.mass * GRAVITY), 12).tolist()        # hover: f = m g
    [1.0, 1.0]
    """

    mass: np.ndarray
    arm: np.ndarray
    inertia: np.ndarray
    thrust_coefficient: np.ndarray
    torque_coefficient: np.ndarray
    max_thrust: np.ndarray
    min_thrust: np.ndarray
    gravity: float
    norm_gain: float
    attitude: AttitudeControl
    n: int
    ground: Ground | None = None
    d = 3
    rigid_body = True
    #: Per-robot shapes of the attitude (a quaternion) and rate (body rates) blocks of the state.
    attitude_shape = (4,)
    rate_shape = (3,)
    commands_kind = "thrust_torques"

    def __init__(self, *, mass, arm, inertia, thrust_coefficient, torque_coefficient, max_thrust, attitude,
                 min_thrust=0.0, gravity: float = GRAVITY, norm_gain: float = 1.0, ground: Ground | None = None, n: int):
        n = _count(n, "n", 1)
        object.__setattr__(self, "n", n)
        for name, value, unit in (("mass", mass, "kg"), ("arm", arm, "m"),
                                  ("thrust_coefficient", thrust_coefficient, "N s^2/rad^2"),
                                  ("torque_coefficient", torque_coefficient, "N m s^2/rad^2"),
                                  ("max_thrust", max_thrust, "N")):
            object.__setattr__(self, name, _validate.per_item(value, name, n, positive=True, unit=unit))
        object.__setattr__(self, "min_thrust", _validate.per_item(min_thrust, "min_thrust", n, nonnegative=True, unit="N"))
        if np.any(self.min_thrust >= self.max_thrust):
            k = int(np.argmax(self.min_thrust >= self.max_thrust))
            raise FormatrixValueError(f"`min_thrust` must be below `max_thrust`, got {self.min_thrust[k]} N >= "
                                      f"{self.max_thrust[k]} N at index {k}")
        object.__setattr__(self, "inertia", _per_axis(inertia, "inertia", n, "kg m^2"))
        object.__setattr__(self, "gravity", _validate.scalar(gravity, "gravity", positive=True, unit="m/s^2"))
        object.__setattr__(self, "norm_gain", _validate.scalar(norm_gain, "norm_gain", nonnegative=True, unit="1/s"))
        if not isinstance(attitude, AttitudeControl):
            from .exceptions import FormatrixTypeError
            raise FormatrixTypeError(f"`attitude` must be an AttitudeControl, got {type(attitude).__name__}")
        if attitude.n != n:
            raise FormatrixValueError(f"the attitude loop is set for {attitude.n} robots, the model has {n}")
        object.__setattr__(self, "attitude", attitude)
        object.__setattr__(self, "ground", _check_ground(ground, 3))
        hover = self.mass * self.gravity / 4.0
        if np.any(hover >= self.max_thrust):
            k = int(np.argmax(hover >= self.max_thrust))
            raise FormatrixValueError(f"robot {k} cannot hover: m g / 4 = {hover[k]:.4g} N per rotor is not below "
                                      f"`max_thrust` = {self.max_thrust[k]:.4g} N")

    @classmethod
    def crazyflie2(cls, *, n: int, KP=None, KD=None, yaw=0.0, **overrides) -> "Quadrotor":
        """n Crazyflie 2.x (:data:`CRAZYFLIE2`), any parameter overridden by keyword.

        Parameters
        ----------
        n : int
            Number of robots.
        KP, KD : float, 3 numbers or (n, 3) [1/s^2], [1/s], optional
            The attitude gains per unit inertia (``k_R = J KP``, ``k_Omega = J KD``; default the preset's).
        yaw : float or (n,) [rad]
            Desired heading.
        **overrides
            mass, arm, inertia, thrust_coefficient, torque_coefficient, max_thrust, min_thrust, gravity, norm_gain,
            ground.
        """
        allowed = set(CRAZYFLIE2) - {"KP", "KD"} | {"gravity", "norm_gain", "ground"}
        unknown = set(overrides) - allowed
        if unknown:
            from .exceptions import suggest
            k = sorted(unknown)[0]
            raise FormatrixValueError(f"unknown quadrotor parameter {k!r}{suggest(k, allowed)}; expected one of "
                                      f"{', '.join(sorted(allowed))}")
        p = {k: v for k, v in CRAZYFLIE2.items() if k not in ("KP", "KD")}
        p.update(overrides)
        J = _per_axis(p["inertia"], "inertia", _count(n, "n", 1), "kg m^2")
        KP = _per_axis(CRAZYFLIE2["KP"] if KP is None else KP, "KP", n, "1/s^2")
        KD = _per_axis(CRAZYFLIE2["KD"] if KD is None else KD, "KD", n, "1/s")
        gains = {}
        for name, per_inertia, unit in (("KP", KP, "N m/rad"), ("KD", KD, "N m s/rad")):
            k = J * per_inertia
            bad = ~(np.isfinite(k) & (k > 0))
            if np.any(bad):
                i = tuple(int(v) for v in np.argwhere(bad)[0])
                raise FormatrixValueError(f"`{name}` = {per_inertia[i]:g} at index {i} times the inertia J = {J[i]:g} kg m^2 "
                                          f"is no positive finite gain ({k[i]:g} {unit})")
            gains[name] = k
        return cls(**p, attitude=AttitudeControl(kR=gains["KP"], kOmega=gains["KD"], yaw=yaw, n=n), n=n)

    @property
    def translational_mass(self) -> np.ndarray:
        """m (n,) [kg]."""
        return self.mass

    @property
    def rotational_inertia(self) -> np.ndarray:
        """J (n, 3) [kg m^2] (principal axes)."""
        return self.inertia

    @property
    def body_radius(self) -> np.ndarray:
        """The robots' size for contacts and figures, (n,) [m]: the arm plus a rotor's radius
        (:data:`ROTOR_RADIUS`, the Crazyflie's 45 mm propellers)."""
        return self.arm + ROTOR_RADIUS

    @property
    def drag_ratio(self) -> np.ndarray:
        """``kappa = k_M / k_F`` (n,) [m]."""
        return self.torque_coefficient / self.thrust_coefficient

    # ------------------------------------------------------------------ rotors
    def mixer(self, thrusts):
        """``(f, M1, M2, M3) = B (f_1..f_4)``: rotor thrusts (..., n, 4) [N] -> (..., n, 4) [N, N m].

        Parameters
        ----------
        thrusts : (..., n, 4) array [N]
            Rotor thrusts.
        """
        thrusts = as_float(thrusts)
        f1, f2, f3, f4 = (thrusts[..., i] for i in range(4))
        a, k = self.arm / _SQRT2, self.drag_ratio
        return stack([f1 + f2 + f3 + f4, a * (-f1 - f2 + f3 + f4), a * (-f1 + f2 + f3 - f4), k * (-f1 + f2 - f3 + f4)])

    def rotor_thrusts(self, commands, *, clip: bool = True):
        """``B^-1 (f, M)``: the rotor thrusts (..., n, 4) [N] of commands (..., n, 4) [N, N m],
        clipped to ``[min_thrust, max_thrust]`` (what the plant applies) unless ``clip`` is False.

        Parameters
        ----------
        commands : (..., n, 4) array [N, N m, N m, N m]
            Collective thrust and body moments.
        clip : bool
            Clip to the rotor limits (default True).
        """
        commands = as_float(commands)
        f = commands[..., 0]
        mx, my = commands[..., 1] * (_SQRT2 / self.arm), commands[..., 2] * (_SQRT2 / self.arm)
        mz = commands[..., 3] / self.drag_ratio
        out = [0.25 * (f - mx - my - mz), 0.25 * (f - mx + my + mz), 0.25 * (f + mx + my - mz), 0.25 * (f + mx - my + mz)]
        if clip:
            xp = namespace(commands)
            lo, hi = self.min_thrust, self.max_thrust
            out = [xp.minimum(xp.maximum(x, lo), hi) for x in out]
        return stack(out)

    def rotor_speeds(self, thrusts):
        """``w_i = sqrt(f_i / k_F)`` (..., n, 4) [rad/s] of rotor thrusts (..., n, 4) [N].

        Parameters
        ----------
        thrusts : (..., n, 4) array [N], >= 0
            Rotor thrusts.
        """
        thrusts = as_float(thrusts)
        return namespace(thrusts).sqrt(thrusts / self.thrust_coefficient[:, None])

    # ------------------------------------------------------------------ the plant interface
    def desired_force(self, u_r):
        """``f_des = u_r + m g e3`` (..., n, 3) [N]: the point-mass command plus gravity compensation.

        Parameters
        ----------
        u_r : (..., n, 3) array [N]
            The formation law's force (plus leader or position control).
        """
        u_r = as_float(u_r)
        return stack([u_r[..., 0], u_r[..., 1], u_r[..., 2] + self.mass * self.gravity])

    def inverse_dynamics(self, angles, velocities, angular_velocities, u_r, u_phi=None, positions=None):
        """The geometric attitude loop: commands (..., n, 4) ``(f [N], M [N m])`` that realise the
        force ``u_r + m g e3``; with a ground, robots on it or within its ``clearance`` are held
        level (no tilt demand: they take off straight up and land level).

        Parameters
        ----------
        angles : (..., n, 4) array
            Attitude quaternions (w, x, y, z).
        velocities : (..., n, 3) array [m/s]
            Velocities (unused: the loop is on the attitude).
        angular_velocities : (..., n, 3) array [rad/s]
            Body rates.
        u_r : (..., n, 3) array [N]
            The formation law's force (plus leader or position control).
        u_phi : None
            Quadrotors take no separate orientation effort (the yaw is the attitude loop's).
        positions : (..., n, 3) array [m], optional
            Positions (needed with a ground).
        """
        level = None
        if self.ground is not None:
            if positions is None:
                raise FormatrixValueError("quadrotors with a ground need the `positions` for their attitude loop")
            level = self.ground.near(as_float(positions))
        out = self.attitude.evaluate(as_float(angles), as_float(angular_velocities), self.desired_force(u_r), self.inertia,
                                     level, diagonal=False)
        M = out["moments"]
        return stack([out["thrust"], M[..., 0], M[..., 1], M[..., 2]])

    def dynamics(self, angles, velocities, angular_velocities, commands, external_forces=None, positions=None):
        """``(rddot (..., n, 3) [m/s^2], Omegadot (..., n, 3) [rad/s^2])`` under commands (..., n, 4)
        (through the mixer with the rotor thrusts clipped) and external forces (..., n, 3) [N]; with
        a :class:`~formatrix.agents.Ground` the contact at the ``positions`` (its translational and
        rotational parts).

        Parameters
        ----------
        angles : (..., n, 4) array
            Attitude quaternions (w, x, y, z).
        velocities : (..., n, 3) array [m/s]
            Velocities.
        angular_velocities : (..., n, 3) array [rad/s]
            Body rates.
        commands : (..., n, 4) array [N, N m, N m, N m]
            Collective thrust and body moments (before the rotor limits).
        external_forces : (..., n, 3) array [N], optional
            Forces on the bodies besides the rotors and gravity.
        positions : (..., n, 3) array [m], optional
            Positions (needed with a ground).
        """
        wrench = self.mixer(self.rotor_thrusts(commands))
        R = _rotation_rows(as_float(angles))
        f = wrench[..., 0]
        m = self.mass
        acc = [f * R[0][2] / m, f * R[1][2] / m, f * R[2][2] / m - self.gravity]
        if external_forces is not None:
            acc = [acc[k] + external_forces[..., k] / m for k in range(3)]
        w = [angular_velocities[..., k] for k in range(3)]
        J = self.inertia
        gyro = _cross(w, [J[:, k] * w[k] for k in range(3)])
        alpha = [(wrench[..., k + 1] - gyro[k]) / J[:, k] for k in range(3)]
        if self.ground is None:
            return stack(acc), stack(alpha)
        if positions is None:
            raise FormatrixValueError("quadrotors with a ground need the `positions` for their dynamics")
        return (self.ground.translational(positions, velocities, stack(acc)),
                self.ground.rotational(positions, angular_velocities, stack(alpha)))

    def attitude_rate(self, angles, angular_velocities):
        """``qdot = 1/2 q (x) (0, Omega) + lambda (1 - |q|^2) q`` (..., n, 4).

        Parameters
        ----------
        angles : (..., n, 4) array
            Attitude quaternions (w, x, y, z).
        angular_velocities : (..., n, 3) array [rad/s]
            Body rates.
        """
        q = as_float(angles)
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        p, r, s = angular_velocities[..., 0], angular_velocities[..., 1], angular_velocities[..., 2]
        c = self.norm_gain * (1.0 - (w * w + x * x + y * y + z * z))
        return stack([0.5 * (-x * p - y * r - z * s) + c * w, 0.5 * (w * p + y * s - z * r) + c * x,
                      0.5 * (w * r + z * p - x * s) + c * y, 0.5 * (w * s + x * r - y * p) + c * z])

    # ------------------------------------------------------------------ diagnostics
    def attitude_error(self, angles, u_r):
        """The angle [rad] (..., n) of the rotation ``R_d^T R`` from the attitude the loop asks for to
        the attitude the robot has: ``atan2(|e_R|, (tr(R_d^T R) - 1) / 2)`` (``|e_R|`` is its sine;
        arccos alone loses half the digits near 0).

        Parameters
        ----------
        angles : (..., n, 4) array
            Attitude quaternions.
        u_r : (..., n, 3) array [N]
            The formation law's force.
        """
        out = self.attitude.evaluate(np.asarray(angles, float), np.zeros(np.shape(angles)[:-1] + (3,)),
                                     self.desired_force(np.asarray(u_r, float)), self.inertia)
        E = out["E"]
        return np.arctan2(np.linalg.norm(out["rotation_error"], axis=-1), 0.5 * (E[0][0] + E[1][1] + E[2][2] - 1.0))

    def diagnostics(self, angles, velocities, angular_velocities, commands, u_r) -> dict:
        """The quadrotor's own quantities at a batch of states (numpy): the commands
        ``thrust_torques`` (..., n, 4), the applied rotor thrusts ``rotor_thrusts`` (..., n, 4) [N], the
        collective thrust ``thrust`` (..., n) [N], ``attitude_error`` (..., n) [rad], the rotational
        energy [J] and the potential energy ``m g z`` [J] (each (...)).

        Parameters
        ----------
        angles, velocities, angular_velocities : arrays
            The state blocks (see :meth:`dynamics`).
        commands : (..., n, 4) array
            What :meth:`inverse_dynamics` returned.
        u_r : (..., n, 3) array [N]
            The formation law's force.
        """
        thrusts = np.asarray(self.rotor_thrusts(commands))
        w = np.asarray(angular_velocities, float)
        return {"thrust_torques": np.asarray(commands), "rotor_thrusts": thrusts, "thrust": thrusts.sum(axis=-1),
                "attitude_error": self.attitude_error(angles, u_r),
                "rotational_energy": 0.5 * np.sum(self.inertia * w ** 2, axis=(-2, -1))}

    def potential_energy(self, positions):
        """``sum_i m_i g z_i`` (...) [J].

        Parameters
        ----------
        positions : (..., n, 3) array [m]
            Positions (z up).
        """
        return np.sum(self.mass * self.gravity * np.asarray(positions, float)[..., 2], axis=-1)

    def hover_attitude(self):
        """``(q, Omega)`` (n, 4), (n, 3) of hovering at the desired yaw (level, no rates)."""
        return quaternion_from_euler(0.0, 0.0, self.attitude.yaw), np.zeros((self.n, 3))

    def params(self) -> dict:
        """The parameters as plain data (for saving a configuration)."""
        return {"model": "quadrotor", **{k: np.asarray(getattr(self, k)).tolist() for k in
                ("mass", "arm", "inertia", "thrust_coefficient", "torque_coefficient", "max_thrust", "min_thrust")},
                "gravity": self.gravity, "norm_gain": self.norm_gain, "kR": self.attitude.kR.tolist(),
                "kOmega": self.attitude.kOmega.tolist(), "yaw": self.attitude.yaw.tolist(),
                **({} if self.ground is None else {"ground": self.ground.params()})}
