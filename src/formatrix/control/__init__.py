"""The controller alone: the closed loop's control law evaluated for a control loop, not a simulation.

* :func:`make_torque_law` (:mod:`formatrix.control.realtime`): ``law(t, q, qdot) -> tau``, the
  wheel torques of an omni-wheel team at a measured state, from :meth:`ClosedLoop.commands`
  (the very function the simulator feeds its plant with), with numpy or compiled ahead of
  time by XLA;
* :func:`controller` (:mod:`formatrix.control.controller`): a stateful :class:`Controller` for any
  team, ``step(t, measurement) -> commands`` (forces or wheel torques) and ``reset()``;
* :func:`export_c` / :func:`generate_c` (:mod:`formatrix.control.export_c`): the team's law as
  dependency-free C99 for firmware, generated from the traced :meth:`ClosedLoop.commands`.

Like the engines, this package restates no law: it only evaluates the one model of
:mod:`formatrix.closedloop`.
"""

from .controller import Controller, controller
from .export_c import CCode, export_c, generate_c
from .realtime import make_torque_law

__all__ = ["make_torque_law", "controller", "Controller", "export_c", "generate_c", "CCode"]
