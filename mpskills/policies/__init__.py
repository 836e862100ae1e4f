"""mpskills.policies."""

from .gaussian import GaussianPolicy
from .search import GaussianSearch
from .dmp_policy import DMPPolicy
