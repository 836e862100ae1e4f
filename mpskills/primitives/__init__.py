"""mpskills.primitives: movement primitives (discrete and rhythmic DMPs), their basis functions and imitation."""

from .basis import gaussian_centres, normalised_gaussians, normalised_von_mises, von_mises_centres
from .dmp import DMP, Trajectory, transformation_matrix, zero_order_hold
from .imitation import check_demonstration, finite_difference, periodic_finite_difference, ridge_regression
from .parameters import FlatParameters
from .rhythmic import RhythmicDMP

__all__ = [
    "DMP",
    "FlatParameters",
    "RhythmicDMP",
    "Trajectory",
    "check_demonstration",
    "finite_difference",
    "gaussian_centres",
    "normalised_gaussians",
    "normalised_von_mises",
    "periodic_finite_difference",
    "ridge_regression",
    "transformation_matrix",
    "von_mises_centres",
    "zero_order_hold",
]
