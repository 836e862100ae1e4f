"""mpskills.learning: policy learning from one reward-weighted bound (Peters & Schaal, ICONIP 2007).

Every learner is built from the policy (``GaussianPolicy``) or search distribution (``GaussianSearch``)
it improves and offers ``update(episodes: TensorDict) -> dict``; the parameter-exploring ones also
``ask(n)`` / ``tell(thetas, returns)``. None of them imports MuJoCo.
"""

from ._base import Learner
from .bound import (
    advantage_weights,
    effective_sample_size,
    reward_to_go,
    reward_weighted_log_likelihood,
    reward_weights,
    temperature_for_ess,
    weighted_gaussian_fit,
    weighted_least_squares,
)
from .enac import ENAC
from .finite_difference import FiniteDifference
from .fisher import conjugate_gradient, fisher_operator, fisher_vector_product
from .likelihood_ratio import GPOMDP, Reinforce, optimal_baseline
from .natural import NaturalPG
from .power import PoWER
from .rwr import RWR

__all__ = [
    "ENAC",
    "GPOMDP",
    "FiniteDifference",
    "Learner",
    "NaturalPG",
    "PoWER",
    "RWR",
    "Reinforce",
    "advantage_weights",
    "conjugate_gradient",
    "effective_sample_size",
    "fisher_operator",
    "fisher_vector_product",
    "optimal_baseline",
    "reward_to_go",
    "reward_weighted_log_likelihood",
    "reward_weights",
    "temperature_for_ess",
    "weighted_gaussian_fit",
    "weighted_least_squares",
]
