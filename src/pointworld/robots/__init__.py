"""pointworld.robots: robot descriptions, forward kinematics, gripper surface points, robot flows, masks."""

from pointworld.robots.embodiments import EMBODIMENTS, Embodiment, compute_robot_flows, get_embodiment
from pointworld.robots.flows import finite_differences

__all__ = ["EMBODIMENTS", "Embodiment", "compute_robot_flows", "finite_differences", "get_embodiment"]
