"""mpskills.primitives: movement primitives (discrete and rhythmic DMPs, unit-quaternion and pose DMPs), their
basis functions, imitation, quaternion algebra and the flat-parameter interface."""

from .basis import gaussian_centres, normalised_gaussians, normalised_von_mises, von_mises_centres
from .dmp import DMP, Trajectory, transformation_matrix, zero_order_hold
from .imitation import check_demonstration, finite_difference, periodic_finite_difference, ridge_regression, ridge_solve
from .orientation import OrientationTrajectory, QuaternionDMP
from .parameters import FlatParameters
from .pose import PoseDMP, PoseTrajectory
from .quaternion import (
    quat_conjugate,
    quat_continuous,
    quat_exp,
    quat_left_matrix,
    quat_log,
    quat_multiply,
    quat_normalise,
)
from .rhythmic import RhythmicDMP

__all__ = [
    "DMP",
    "FlatParameters",
    "OrientationTrajectory",
    "PoseDMP",
    "PoseTrajectory",
    "QuaternionDMP",
    "RhythmicDMP",
    "Trajectory",
    "check_demonstration",
    "finite_difference",
    "gaussian_centres",
    "normalised_gaussians",
    "normalised_von_mises",
    "periodic_finite_difference",
    "quat_conjugate",
    "quat_continuous",
    "quat_exp",
    "quat_left_matrix",
    "quat_log",
    "quat_multiply",
    "quat_normalise",
    "ridge_regression",
    "ridge_solve",
    "transformation_matrix",
    "von_mises_centres",
    "zero_order_hold",
]
