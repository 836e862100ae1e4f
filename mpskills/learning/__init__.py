"""mpskills.learning: policy learning from one reward-weighted bound (Peters & Schaal, ICONIP 2007).

Every learner is built from the policy (``GaussianPolicy``) or search distribution (``GaussianSearch``)
it improves and offers ``update(episodes: TensorDict) -> dict``; the parameter-exploring ones also
``ask(n)`` / ``tell(thetas, returns)``. ``functional.PolicyFunction`` is the view of a policy as a function of
its flat parameters that they all share. Importing this package loads neither MuJoCo nor ``torchrl.envs``;
``CMAES`` imports the optional ``cma`` package when it is built.
"""

from ._base import KL_PER_PARAMETER, Learner
from .bound import (
    advantage_weights,
    effective_sample_size,
    reps_temperature,
    reward_to_go,
    reward_weighted_log_likelihood,
    reward_weights,
    temperature_for_ess,
    weighted_gaussian_fit,
    weighted_least_squares,
)
from .cmaes import CMAES
from .enac import ENAC
from .episodes import EpisodeBatch, read_episodes
from .finite_difference import FiniteDifference
from .fisher import conjugate_gradient, fisher_operator, fisher_vector_product
from .likelihood_ratio import GPOMDP, Reinforce, optimal_baseline
from .natural import NaturalPG
from .functional import PolicyFunction
from .power import PoWER
from .reps import REPS
from .rwr import RWR

__all__ = [
    "CMAES",
    "ENAC",
    "EpisodeBatch",
    "GPOMDP",
    "FiniteDifference",
    "KL_PER_PARAMETER",
    "Learner",
    "NaturalPG",
    "PoWER",
    "PolicyFunction",
    "REPS",
    "RWR",
    "Reinforce",
    "advantage_weights",
    "conjugate_gradient",
    "effective_sample_size",
    "fisher_operator",
    "fisher_vector_product",
    "optimal_baseline",
    "read_episodes",
    "reps_temperature",
    "reward_to_go",
    "reward_weighted_log_likelihood",
    "reward_weights",
    "temperature_for_ess",
    "weighted_gaussian_fit",
    "weighted_least_squares",
]
