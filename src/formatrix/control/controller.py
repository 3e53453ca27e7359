"""The team's controller alone, as a robot's control loop runs it: ``step(t, measurement)``.

:func:`controller` gives a :class:`Controller` for any scenario, Problem or ClosedLoop: each
:meth:`Controller.step` takes the measured state and returns the actuator commands the simulator's
law applies at that state (:meth:`ClosedLoop.commands`, the one definition), in the units robot
drivers take: forces [N] (n, d) for point masses, wheel torques [N m] (n, 3) for omni-wheel bases,
wheel torques [N m] (n, 2) (left, right) for dynamic differential drives and wheel speeds [rad/s]
(n, 2) for kinematic ones, collective thrust [N] and body moments [N m] (n, 4) for quadrotors (the
output of their geometric attitude loop, before the rotor limits; a flight controller's "thrust and
torques" setpoint). It keeps the controller's own state between calls: the dynamic formation
law's ``zt``, started on the Casimir leaf at the first step and integrated as ``zt' = F(r) rdot``
(trapezoid rule) from one measurement to the next, and a kinematic differential drive's commanded
forward speeds and yaw rates (the dynamic extension of docs/diffdrive.md, integrated from the held
wheel accelerations); :meth:`Controller.reset` forgets it.
"""

from __future__ import annotations

import math

import numpy as np

from ..closedloop import ClosedLoop
from ..exceptions import FormatrixTypeError, FormatrixValueError

__all__ = ["Controller", "controller"]


def closed_loop_of(obj, caller: str = "controller") -> ClosedLoop:
    """The ClosedLoop of a scenario, a Problem or a ClosedLoop (an error naming ``caller`` otherwise)."""
    cl = obj
    if hasattr(cl, "to_problem"):
        cl = cl.to_problem()
    if hasattr(cl, "closed_loop"):
        cl = cl.closed_loop
    if not isinstance(cl, ClosedLoop):
        raise FormatrixTypeError(f"{caller}() needs a scenario, Problem or ClosedLoop, got {type(obj).__name__}")
    return cl


class Controller:
    """The controller of a team, stateful (see :func:`controller`).

    Parameters
    ----------
    closed_loop : ClosedLoop
        The team whose law the controller evaluates.
    engine : "jax", "numpy", "c" or None
        As in :func:`controller`.

    Attributes
    ----------
    commands_kind : str
        ``"forces"`` [N], ``"wheel_torques"`` [N m], ``"wheel_speeds"`` [rad/s] or ``"thrust_torques"``
        [N, N m, N m, N m] (the plant's).
    commands_shape : tuple
        ``(n, d)``, ``(n, 3)`` (omni bases), ``(n, 2)`` (differential drives) or ``(n, 4)`` (quadrotors).
    engine : str
        ``"numpy"``, ``"jax"`` (the law compiled ahead of time by XLA for one state) or ``"c"``
        (the law as generated C99, compiled by the system compiler: :func:`~formatrix.export_c`).
    """

    def __init__(self, closed_loop: ClosedLoop, *, engine: str | None = None):
        self.closed_loop = cl = closed_loop
        lay = cl.layout
        self._n, self._d = lay.n, lay.d
        self.commands_kind = cl.plant.commands_kind
        self.commands_shape = ((lay.n, 2) if lay.nonholonomic else (lay.n, 4) if lay.attitude else
                               (lay.n, 3) if cl.plant.rigid_body else (lay.n, lay.d))
        if engine is None:
            from ..engines import available

            engine = "jax" if "jax" in available() else "numpy"
        if engine not in ("numpy", "jax", "c"):
            raise FormatrixValueError(f"`engine` must be 'jax', 'numpy' or 'c', got {engine!r}")
        self.engine = engine
        if engine == "c":
            from .export_c import c_law

            self._law = c_law(cl)
        else:
            self._law = self._compiled() if engine == "jax" else (lambda t, y: np.asarray(cl.commands(t, y)))
        self.reset()

    def _compiled(self):
        from ..engines import jax_engine  # noqa: F401 - float64, pytrees
        import jax
        import jax.numpy as jnp

        cl = self.closed_loop
        jax.config.update("jax_cpu_enable_async_dispatch", False)
        spec = jax.ShapeDtypeStruct((cl.layout.size,), jnp.float64)
        exe = jax.jit(lambda t, y: cl.commands(t, y)).lower(jax.ShapeDtypeStruct((), jnp.float64), spec).compile(
            {"xla_cpu_multi_thread_eigen": False})
        return lambda t, y: np.asarray(exe(np.float64(t), y))

    def reset(self) -> None:
        """Forget the controller's state (the next step starts it afresh)."""
        self._t = None
        self._zt = None
        self._zdot = None
        self._speeds = None     # a kinematic differential drive's commanded (v, omega) and their rates
        self._rates = None

    @property
    def state(self) -> dict:
        """The controller's own state: ``t`` [s] of the last step and ``zt`` [m] (dynamic law)."""
        out = {"t": self._t, "zt": None if self._zt is None else self._zt.copy()}
        if self._speeds is not None:
            out["commanded_speeds"] = tuple(np.copy(x) for x in self._speeds)
        return out

    def _array(self, value, name, shape, unit):
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise FormatrixValueError(f"measurement `{name}` must be numbers [{unit}], got {type(value).__name__}") from None
        if a.shape != shape:
            raise FormatrixValueError(f"measurement `{name}` must have shape {shape} [{unit}], got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise FormatrixValueError(f"measurement `{name}` has non-finite entries")
        return a

    def step(self, t, measurement=None, *, positions=None, velocities=None, angles=None, angular_velocities=None,
             speeds=None):
        """The commands at time ``t`` [s] for a measured state.

        Parameters
        ----------
        t : float [s]
            Time of the measurement (non-decreasing from step to step).
        measurement : dict, optional
            ``positions`` (n, d) [m], ``velocities`` (n, d) [m/s] and, for omni bases, ``angles``
            (n,) [rad] and ``angular_velocities`` (n,) [rad/s]; for differential drives the axle
            centres ``positions`` (n, 2) [m], ``angles`` (n,) [rad] and, for dynamic ones, the forward
            ``speeds`` (n,) [m/s] and yaw rates ``angular_velocities`` (n,) [rad/s] (a kinematic
            one's are the controller's own; measured ones, if given, start them at the first step);
            for quadrotors unit quaternions ``angles`` (n, 4) (w, x, y, z) and body rates
            ``angular_velocities`` (n, 3) [rad/s]. Or give them as keywords.
        positions, velocities, angles, angular_velocities, speeds : arrays
            The same, as keywords.

        Returns
        -------
        (n, d) forces [N] (point masses), (n, 3) wheel torques [N m] (omni bases), (n, 2) wheel
        torques [N m] or wheel speeds [rad/s] (dynamic or kinematic differential drives), (n, 4)
        collective thrusts [N] and body moments [N m] (quadrotors).
        """
        keys = ("positions", "velocities", "angles", "angular_velocities", "speeds")
        if measurement is not None:
            if not isinstance(measurement, dict):
                raise FormatrixTypeError(f"`measurement` must be a dict of arrays, got {type(measurement).__name__}")
            unknown = set(measurement) - set(keys)
            if unknown:
                raise FormatrixValueError(f"unknown measurement {sorted(unknown)[0]!r}; expected {', '.join(keys)}")
            positions = measurement.get("positions", positions)
            velocities = measurement.get("velocities", velocities)
            angles = measurement.get("angles", angles)
            angular_velocities = measurement.get("angular_velocities", angular_velocities)
            speeds = measurement.get("speeds", speeds)
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
            raise FormatrixValueError(f"`t` must be a finite time [s], got {t!r}")
        t = float(t)
        if self._t is not None and t < self._t:
            raise FormatrixValueError(f"`t` = {t:g} s is before the last step's {self._t:g} s (reset() to start over)")
        n, d = self._n, self._d
        cl = self.closed_loop
        if cl.layout.nonholonomic:
            if velocities is not None:
                raise FormatrixValueError("a differential drive's measurement takes forward `speeds` (n,) [m/s], "
                                          "not `velocities`")
            r, v, phi, w = self._diffdrive_state(t, positions, angles, speeds, angular_velocities)
        else:
            if speeds is not None:
                raise FormatrixValueError("`speeds` are measured for differential drives only; give `velocities`")
            r, v, phi, w = self._holonomic_state(positions, velocities, angles, angular_velocities)
        zt = None
        if cl.formation.dynamic:
            form = cl.formation
            p, pdot = (np.asarray(x) for x in cl.plant.controlled_points(r, v, phi, w))
            if self._zt is None:
                e = cl.graph.edges
                self._zt = np.linalg.norm(p[e[:, 1]] - p[e[:, 0]], axis=1) - form.z_star   # on Omega_c
                zdot = np.asarray(form.evaluate(p, pdot, self._zt)["zdot"])
            else:
                zdot = np.asarray(form.evaluate(p, pdot, self._zt)["zdot"])
                self._zt = self._zt + 0.5 * (t - self._t) * (self._zdot + zdot)              # trapezoid
            self._zdot = zdot
            zt = self._zt
        self._t = t
        commands = self._law(t, cl.layout.pack(r, v, phi, w, zt))
        if self.commands_kind != "wheel_speeds":
            return commands
        self._rates = tuple(np.asarray(x) for x in cl.plant.dynamics(phi, v, w, commands))
        return np.asarray(cl.plant.wheel_speeds(v, w))

    def _diffdrive_state(self, t, positions, angles, speeds, angular_velocities):
        """The state blocks of differential drives: measured, or (kinematic) the controller's own speeds
        advanced from the last step with the wheel accelerations held since."""
        n = self._n
        if positions is None or angles is None:
            raise FormatrixValueError("a differential drive's measurement needs `positions` (axle centres) and `angles`")
        r = self._array(positions, "positions", (n, 2), "m")
        phi = self._array(angles, "angles", (n,), "rad")
        kinematic = self.commands_kind == "wheel_speeds"
        if not kinematic and (speeds is None or angular_velocities is None):
            raise FormatrixValueError("a dynamic differential drive's measurement needs `speeds` (forward, n) "
                                      "and `angular_velocities` (n)")
        if kinematic and self._speeds is not None:
            dt = t - self._t
            self._speeds = tuple(x + dt * a for x, a in zip(self._speeds, self._rates))
        elif kinematic:
            self._speeds = (np.zeros(n) if speeds is None else self._array(speeds, "speeds", (n,), "m/s"),
                            np.zeros(n) if angular_velocities is None else
                            self._array(angular_velocities, "angular_velocities", (n,), "rad/s"))
        if kinematic:
            return r, self._speeds[0], phi, self._speeds[1]
        return (r, self._array(speeds, "speeds", (n,), "m/s"), phi,
                self._array(angular_velocities, "angular_velocities", (n,), "rad/s"))

    def _holonomic_state(self, positions, velocities, angles, angular_velocities):
        """The state blocks of point masses and omni bases, measured."""
        n, d = self._n, self._d
        if positions is None or velocities is None:
            raise FormatrixValueError("a measurement needs `positions` and `velocities`")
        r = self._array(positions, "positions", (n, d), "m")
        v = self._array(velocities, "velocities", (n, d), "m/s")
        cl = self.closed_loop
        phi = w = None
        lay = cl.layout
        if lay.attitude:
            if angles is None or angular_velocities is None:
                raise FormatrixValueError("quadrotors need `angles` (unit quaternions) and `angular_velocities` "
                                          "(body rates) in the measurement")
            phi = self._array(angles, "angles", (n,) + lay.attitude, "unit quaternion w, x, y, z")
            w = self._array(angular_velocities, "angular_velocities", (n,) + lay.rate, "rad/s")
        elif cl.plant.rigid_body:
            if angles is None or angular_velocities is None:
                raise FormatrixValueError("omni-wheel bases need `angles` and `angular_velocities` in the measurement")
            phi = self._array(angles, "angles", (n,), "rad")
            w = self._array(angular_velocities, "angular_velocities", (n,), "rad/s")
        return r, v, phi, w


def controller(scenario_or_loop, *, engine: str | None = None) -> Controller:
    """The team's controller alone: an object with ``step(t, measurement) -> commands`` and ``reset()``.

    Parameters
    ----------
    scenario_or_loop : Scenario, Problem or ClosedLoop
        Any team: point masses (commands: forces [N], (n, d)), omni-wheel bases (wheel torques
        [N m], (n, 3)), differential drives (wheel torques [N m] or wheel speeds [rad/s], (n, 2)) or
        quadrotors (collective thrust [N] and body moments [N m], (n, 4)); static or dynamic
        formation law, leader, position or no external control.
    engine : "jax", "numpy", "c" or None
        None: "jax" (compiled ahead of time) when the JAX extra is installed, else "numpy"; "c":
        the law as generated C99 compiled by the system C compiler (needs JAX and ``cc``).

    >>> import formatrix as fx
    >>> sc = fx.load_scenario("paper-leader")
    >>> ctl = fx.controller(sc, engine="numpy")
    >>> ini = sc.problem.initial
    >>> ctl.step(0.0, {"positions": ini.positions, "velocities": ini.velocities, "angles": ini.angles,
    ...                "angular_velocities": np.zeros(6)}).shape
    (6, 3)
    """
    return Controller(closed_loop_of(scenario_or_loop), engine=engine)
