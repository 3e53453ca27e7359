"""The controller alone: the closed loop's control law evaluated for a control loop, not a simulation.

* :func:`make_torque_law` (:mod:`formatrix.control.realtime`): ``law(t, q, qdot) -> tau``, the
  wheel torques of an omni-wheel team at a measured state, from :meth:`ClosedLoop.commands`
  (the very function the simulator feeds its plant with), with numpy or compiled ahead of
  time by XLA.

Like the engines, this package restates no law: it only evaluates the one model of
:mod:`formatrix.closedloop`.
"""

from .realtime import make_torque_law

__all__ = ["make_torque_law"]
