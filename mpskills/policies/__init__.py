"""mpskills.policies."""

from .gaussian import GaussianPolicy
from .search import GaussianSearch
