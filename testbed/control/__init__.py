"""Risk-constrained NMPC in CasADi with exact verification of every plan (never the simulator).

- :mod:`testbed.control.corridor`: :class:`~testbed.control.corridor.CorridorNMPC`, the
  controller (the map enters the solver as 1-D corridor profiles).
- :mod:`testbed.control.nmpc`: :class:`NMPCConfig`, :class:`ControlResult`.
- :mod:`testbed.control.kinematics`: the discrete Ackermann model, written once.
- :mod:`testbed.control.reference`: reference states from the reference path.
- :mod:`testbed.control.verify`: the exact check with :func:`testbed.risk.path_risk`.
"""

from testbed.control.nmpc import ControlResult, NMPCConfig

__all__ = ["ControlResult", "NMPCConfig"]
