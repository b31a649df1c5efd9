"""cst_ros_dcmotor: an out-of-tree task for cst_ros (a DC-motor-driven pendulum)."""

from .pendulum import DCMotorPendulum

__all__ = ["DCMotorPendulum"]
