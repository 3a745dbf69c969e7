"""What controllers are built on, and the paper's NMPC (nothing here touches the simulator).

- :mod:`testbed.control.api`: the controller API (Observation, Command, Plan, RunContext, the
  Controller protocol).
- :mod:`testbed.control.shield`: the exact-risk shield every command passes.
- :mod:`testbed.control.corridor`: :class:`~testbed.control.corridor.CorridorNMPC`, the
  controller (the map enters the solver as 1-D corridor profiles).
- :mod:`testbed.control.nmpc`: :class:`NMPCConfig`, :class:`ControlResult`.
- :mod:`testbed.control.kinematics`: the discrete Ackermann model, written once.
- :mod:`testbed.control.reference`: reference states from the reference path.
- :mod:`testbed.control.verify`: the exact check with :func:`testbed.risk.path_risk`.
"""

from testbed.control.nmpc import ControlResult, NMPCConfig

__all__ = ["ControlResult", "NMPCConfig"]
