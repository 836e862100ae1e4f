"""mpskills.robots: robot models from urdf/ (MuJoCo model, pytorch-kinematics kinematics, torch CRBA/RNEA dynamics)."""

from mpskills.robots.dynamics import LinkInertials
from mpskills.robots.robot import ROBOT_NAMES, URDF_DIR, Robot

__all__ = ["Robot", "LinkInertials", "ROBOT_NAMES", "URDF_DIR"]
