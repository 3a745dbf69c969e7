"""The PyBullet simulation: the only package (with the lidar's pybullet backend) using pybullet."""

from testbed.sim.car import Car, ObjectContact, VehicleState, WheelContact, WheelContacts
from testbed.sim.physics import PhysicsConfig
from testbed.sim.simulation import Simulation

__all__ = [
    "Car",
    "ObjectContact",
    "PhysicsConfig",
    "Simulation",
    "VehicleState",
    "WheelContact",
    "WheelContacts",
]
