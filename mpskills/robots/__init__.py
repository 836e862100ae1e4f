"""mpskills.robots: robot models from urdf/ (MuJoCo model, batched torch kinematics and CRBA/RNEA dynamics)."""

from mpskills.robots.dynamics import LinkInertials, SpatialInertia
from mpskills.robots.kinematics import ChainConstants
from mpskills.robots.robot import ROBOT_NAMES, URDF_DIR, Robot, urdf_dir

__all__ = ["Robot", "ROBOT_NAMES", "URDF_DIR", "urdf_dir", "ChainConstants", "LinkInertials", "SpatialInertia"]
