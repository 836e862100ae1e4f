"""Scale-free defaults: every learner's default run is the same run on a problem rescaled in parameters and returns,
and the defaults close most of the gap on a quadratic nobody tuned them for."""

import warnings

import pytest
import torch

from mpskills.learning import CMAES, ENAC, GPOMDP, REPS, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce

D64 = torch.float64
P = 4
LEARNERS = {
    "FiniteDifference": FiniteDifference, "Reinforce": Reinforce, "GPOMDP": GPOMDP, "NaturalPG": NaturalPG,
    "ENAC": ENAC, "RWR": RWR, "PoWER": PoWER, "REPS": REPS, "CMAES": lambda s: CMAES(s, seed=5),
}
HESSIAN = torch.tensor([[4.0, 1.0, 0.0, 0.0], [1.0, 2.0, 0.3, 0.0], [0.0, 0.3, 1.0, 0.1], [0.0, 0.0, 0.1, 0.25]], dtype=D64)
TARGET = torch.tensor([3.0, -2.0, 4.0, -6.0], dtype=D64)


def _run(name, parameter_scale, return_scale, offset, updates):
    """Default learner on ``R = offset - return_scale * d^T H d``, ``d = theta / s - target``; the mean in units of s."""
    from mpskills.policies import GaussianSearch

    search = GaussianSearch(torch.zeros(P, dtype=D64), parameter_scale)
    learner = LEARNERS[name](search)
    batch = learner.popsize if name == "CMAES" else (1 if name == "PoWER" else 2 * P)
    generator = torch.Generator().manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(updates if name != "PoWER" else 2 * P * updates):
            thetas = learner.ask(batch, generator)
            d = thetas / parameter_scale - TARGET
            assert learner.tell(thetas, offset - return_scale * ((d @ HESSIAN) * d).sum(-1))["refused"] == 0.0
    return search.mean.detach() / parameter_scale


@pytest.mark.parametrize("name", list(LEARNERS))
def test_default_run_is_invariant_to_parameter_and_return_scale(name):
    reference = _run(name, 1.0, 1.0, 0.0, 6)
    for parameter_scale, return_scale, offset in ((1e-2, 1e3, 0.0), (1e3, 1e-3, -5.0)):
        scaled = _run(name, parameter_scale, return_scale, offset, 6)
        # the same run up to round-off (pycma's sampling is not exactly scale-covariant in floating point)
        torch.testing.assert_close(scaled, reference, rtol=1e-6, atol=1e-6 * float(reference.abs().max()))


@pytest.mark.parametrize("name", list(LEARNERS))
def test_defaults_close_most_of_the_gap_on_an_untuned_quadratic(name):
    """Start 7.8 std from the optimum (cost 45); 40 updates of 2P episodes (PoWER: one episode per update)."""
    final = _run(name, 1.0, 1.0, 0.0, 40)
    d = final - TARGET
    cost, start = float(d @ HESSIAN @ d), float(TARGET @ HESSIAN @ TARGET)
    # RWR and REPS refit the exploration from ~3 effective episodes of 8 and travel slowly (measured costs 17 and 20;
    # PoWER 1.8, CMA-ES 0.01, the gradient learners 0.2-2): they must still halve the cost
    assert cost < (0.5 if name in ("RWR", "REPS") else 0.1) * start, f"{name}: cost {cost:.3g} of {start:.3g}"


def test_adapted_kl_bound_grows_on_a_slope_shrinks_at_an_optimum_and_resumes():
    from mpskills.policies import GaussianSearch

    slope = torch.tensor([1.0, -2.0, 0.5, 3.0, 1.0], dtype=D64)
    learner = ENAC(GaussianSearch(torch.zeros(5, dtype=D64), 1.0))
    generator = torch.Generator().manual_seed(0)
    kls = [learner.tell(t, t @ slope)["kl"] for t in (learner.ask(12, generator) for _ in range(12))]
    assert kls[0] < 5 and kls[-1] == pytest.approx(2 * 5, rel=1e-9)  # from P up to the cap 2P
    at_optimum = ENAC(GaussianSearch(torch.zeros(5, dtype=D64), 1.0))
    kls = [at_optimum.tell(t, -t.square().sum(-1))["kl"] for t in (at_optimum.ask(12, generator) for _ in range(30))]
    assert max(kls[-5:]) < 0.1 * 5, kls  # the step falls well below its start: the mean stays at the optimum
    # the state (evolution path, bound) is in state_dict: a copy continues bitwise the same
    copy = ENAC(GaussianSearch(at_optimum.policy.mean.detach().clone(), 1.0))
    copy.load_state_dict({k: v.clone() if torch.is_tensor(v) else v for k, v in at_optimum.state_dict().items()})
    thetas = at_optimum.ask(12, generator)
    assert at_optimum.tell(thetas, -thetas.square().sum(-1)) == copy.tell(thetas, -thetas.square().sum(-1))
    assert torch.equal(at_optimum.policy.mean, copy.policy.mean)
