"""The robot: parameters (one TOML), URDF generation and Ackermann geometry. No simulator here."""

from testbed.robot.config import DEFAULT_ROBOT_PATH, GRAVITY_MPS2, RobotConfig, load_robot

__all__ = ["DEFAULT_ROBOT_PATH", "GRAVITY_MPS2", "RobotConfig", "load_robot"]
