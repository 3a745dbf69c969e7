"""Risk-constrained NMPC in CasADi with exact verification of every plan (never the simulator).

- :mod:`testbed.control.nmpc`: :class:`NMPCConfig`, :class:`RiskNMPC`, :class:`ControlResult`.
- :mod:`testbed.control.ocp`: the optimal control problem (fast solver and the Opti baseline).
- :mod:`testbed.control.fields`: map crop -> smooth lambda / H / blocked fields.
- :mod:`testbed.control.reference`: reference states from the reference path.
- :mod:`testbed.control.verify`: the exact check with :func:`testbed.risk.path_risk`.
"""

from testbed.control.nmpc import ControlResult, NMPCConfig, RiskNMPC, simulate

__all__ = ["ControlResult", "NMPCConfig", "RiskNMPC", "simulate"]
