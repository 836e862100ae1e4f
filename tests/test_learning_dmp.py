"""Each learner improves a DMP on the (pure-torch, kinematic) via-point task."""

import pytest
import torch

from mpskills.learning import CMAES, ENAC, GPOMDP, REPS, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce
from mpskills.learning.testing import via_point_task

STEP_STD, SEARCH_STD, ITERATIONS = 0.1, 20.0, 15

LEARNERS = {
    "FiniteDifference": (True, lambda s: FiniteDifference(s, kl_bound=1.0)),
    # lr multiplies the gradient of standardised returns (was 3e4 on the raw returns before standardisation)
    "Reinforce": (False, lambda p: Reinforce(p, lr=100.0)),
    "GPOMDP": (False, lambda p: GPOMDP(p, lr=100.0)),
    "NaturalPG": (False, lambda p: NaturalPG(p, kl_bound=3000.0)),
    "ENAC": (False, lambda p: ENAC(p, kl_bound=3000.0, ridge=1e-4)),
    "RWR": (True, lambda s: RWR(s, ess_fraction=0.3)),
    "PoWER": (True, lambda s: PoWER(s, transform="exponential", n_best=40, ess_fraction=0.3)),
    "REPS": (True, lambda s: REPS(s)),
    "CMAES": (True, lambda s: CMAES(s, popsize=40)),
}


@pytest.mark.parametrize("name", list(LEARNERS))
def test_learner_improves_dmp_on_via_point_task(name):
    episodic, make = LEARNERS[name]
    task = via_point_task()
    batch = 2 * task.n_params
    generator = torch.Generator().manual_seed(0)
    initial = task.expected_return_of_mean().item()
    if episodic:
        search = task.search(SEARCH_STD)
        learner = make(search)
        for _ in range(ITERATIONS):
            thetas = learner.ask(batch, generator)
            assert learner.tell(thetas, task.returns(thetas))["refused"] == 0.0
        final = task.returns(search.mean.detach()[None])[0].item()
    else:
        policy = task.policy(STEP_STD)
        learner = make(policy)
        for _ in range(ITERATIONS):
            assert learner.update(task.episodes(policy, batch, generator))["refused"] == 0.0
        final = task.expected_return_of_mean().item()
    # the via-point cost dominates the initial return (-6.6); every learner must remove a clear part of it in
    # 15 updates (measured gains: RWR 17%, FD 30%, the others 47% to 71% of |initial|)
    assert final > initial + 0.1 * abs(initial), f"{name}: {initial:.3f} -> {final:.3f}"
