"""mpskills.policies: exploration around a primitive and its execution on the robot (one skill code path)."""

from .gaussian import GaussianPolicy
from .search import CandidateSearch, GaussianSearch
from .dmp_policy import DMPPolicy
from .task_space import TaskSpaceDMPPolicy
from .exploration import rollout_sensitivity_std, steady_state_std
from .skill_file import Skill, load_skill, save_skill
