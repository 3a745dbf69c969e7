"""Joule risk of wheel impacts over a Lambda-Field (numpy, and one optional numba kernel for the
exact path model's cells; never imports pybullet).

- :mod:`testbed.risk.energy`: ``r(v, H)``, its inverse in ``v``, tyre compression.
- :mod:`testbed.risk.field`: ``P(coll)``, ``K_i``, ``E[r]``, CVaR over ordered cells.
- :mod:`testbed.risk.path`: the footprint-aware discrete path model used by the NMPC verifier.
"""

from testbed.risk.energy import (
    WheelModel,
    compression_for_energy_m,
    max_speed_for_energy_mps,
    wheel_compression_m,
    wheel_energy_j,
)
from testbed.risk.field import (
    collision_probability,
    cvar_j,
    cvar_of_atoms,
    expected_risk_j,
    k_weights,
)
from testbed.risk.path import Footprint, PathRisk, path_risk

__all__ = [
    "Footprint",
    "PathRisk",
    "WheelModel",
    "collision_probability",
    "compression_for_energy_m",
    "cvar_j",
    "cvar_of_atoms",
    "expected_risk_j",
    "k_weights",
    "max_speed_for_energy_mps",
    "path_risk",
    "wheel_compression_m",
    "wheel_energy_j",
]
