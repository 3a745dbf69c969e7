"""The PyBullet simulation: the only package (with the lidar's pybullet backend) using pybullet."""

from testbed.sim.car import Car, ObjectContact, VehicleState, WheelContact, WheelContacts
from testbed.sim.impacts import Impact, ImpactDetector
from testbed.sim.physics import PhysicsConfig
from testbed.sim.simulation import Simulation

__all__ = [
    "Car",
    "Impact",
    "ImpactDetector",
    "ObjectContact",
    "PhysicsConfig",
    "Simulation",
    "VehicleState",
    "WheelContact",
    "WheelContacts",
]
