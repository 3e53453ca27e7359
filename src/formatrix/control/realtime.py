"""The controller alone, for a control loop: wheel torques from a measured state.

:func:`make_torque_law` turns a scenario (or a :class:`~formatrix.closedloop.ClosedLoop` of
omni-wheel robots) into a function ``law(t, q, qdot) -> tau`` with ``q = (x, y, phi)`` and
``qdot`` per robot, (n, 3) each, and ``tau`` the (n, 3) wheel torques [N m] of the simulator's
law ``tau = G(q)^-1 (u_r + u_phi + C(q, qdot) qdot)``, with ``u_r`` the CbI formation law plus the
leader or position control and ``u_phi`` the orientation PD.

Nothing here restates a law: the torques are :meth:`ClosedLoop.commands`, the very function
the simulator feeds its plant with. Two ways to evaluate it:

* ``engine="jax"`` (the default when the JAX extra is installed): the closed loop's commands
  compiled ahead of time by XLA for one state, with the parameters as constants; a call costs
  the executable's dispatch and two small array transfers. Building one turns off JAX's
  asynchronous CPU dispatch for the process (``jax_cpu_enable_async_dispatch``): a control
  loop wants its answer on the calling thread;
* ``engine="numpy"``: the numpy laws at one state.
"""

from __future__ import annotations

import numpy as np

from ..closedloop import ClosedLoop
from ..exceptions import FormatrixValueError
from .controller import closed_loop_of

__all__ = ["make_torque_law"]


def _closed_loop(scenario_or_loop) -> ClosedLoop:
    cl = closed_loop_of(scenario_or_loop, "make_torque_law")
    if not cl.plant.rigid_body or cl.layout.attitude:
        raise FormatrixValueError("wheel torques exist for omni-wheel robots only; this team is "
                                  + ("quadrotors (use fx.controller: thrust and torques)" if cl.plant.rigid_body
                                     else "point masses"))
    if not cl.plant.holonomic:
        raise FormatrixValueError("make_torque_law takes omni-wheel teams (q = (x, y, phi)); for differential drives "
                                  "use fx.controller, which measures axle centres, headings and forward speeds")
    if cl.formation.dynamic:
        raise FormatrixValueError("the real-time law implements the static formation law (zt = F(r) r - z*); "
                                  "the dynamic law's controller state zt needs a stateful controller")
    return cl


def _state(cl: ClosedLoop, q, qdot):
    """The closed loop's flat state from q, qdot (n, 3) [m, m, rad], [m/s, m/s, rad/s]."""
    return cl.layout.pack(q[..., :2], qdot[..., :2], q[..., 2], qdot[..., 2])


def make_torque_law(scenario_or_loop, *, engine: str | None = None):
    """A function ``law(t, q, qdot) -> tau``, (n, 3) each, of an omni-wheel team's controller.

    Parameters
    ----------
    scenario_or_loop : Scenario, Problem or ClosedLoop
        Omni-wheel robots with the static formation law and leader, position or no external
        control (the orientation PD always).
    engine : "jax", "numpy" or None
        None: "jax" when JAX is installed, else "numpy".

    Returns
    -------
    callable ``law(t, q, qdot)``: ``t`` [s], ``q`` (n, 3) [m, m, rad], ``qdot`` (n, 3)
    [m/s, m/s, rad/s] -> ``tau`` (n, 3) [N m], the torques ``ClosedLoop`` applies at that state.

    >>> import formatrix as fx
    >>> sc = fx.load_scenario("paper-leader")
    >>> law = fx.make_torque_law(sc, engine="numpy")
    >>> q = np.column_stack([sc.problem.initial.positions, sc.problem.initial.angles])
    >>> law(0.0, q, np.zeros((6, 3))).shape
    (6, 3)
    """
    cl = _closed_loop(scenario_or_loop)
    if engine is None:
        from ..engines import available

        engine = "jax" if "jax" in available() else "numpy"
    if engine == "numpy":
        def law(t, q, qdot):
            q = np.asarray(q, dtype=float)
            qdot = np.asarray(qdot, dtype=float)
            return cl.commands(float(t), _state(cl, q, qdot))
        return law
    if engine != "jax":
        raise FormatrixValueError(f"`engine` must be 'jax' or 'numpy', got {engine!r}")
    return _jax_law(cl)


def _jax_law(cl: ClosedLoop):
    from ..engines import jax_engine  # noqa: F401 - enables float64, sets the CPU devices, registers the pytrees
    import jax
    import jax.numpy as jnp

    n = cl.graph.n
    # a law of a few hundred flops: run it on the calling thread (asynchronous dispatch hands it
    # to a worker thread whose wake-up costs 3-5x the computation) and single-threaded
    jax.config.update("jax_cpu_enable_async_dispatch", False)

    def commands(t, q, qdot):
        return cl.commands(t, _state(cl, q, qdot))

    spec = jax.ShapeDtypeStruct((n, 3), jnp.float64)
    exe = jax.jit(commands).lower(jax.ShapeDtypeStruct((), jnp.float64), spec, spec).compile(
        {"xla_cpu_multi_thread_eigen": False})

    def law(t, q, qdot):
        # numpy arguments straight to the executable: an explicit device_put costs more than the law
        return np.asarray(exe(np.float64(t), np.asarray(q, dtype=np.float64), np.asarray(qdot, dtype=np.float64)))

    return law
