"""GaussianSearch and GaussianPolicy against torch.distributions and closed forms."""

import pytest
import torch
from tensordict import TensorDict
from torch.func import functional_call, grad

from mpskills.policies import GaussianPolicy, GaussianSearch

D64 = torch.float64


def _full_search(p=4, seed=0):
    search = GaussianSearch(torch.linspace(-1, 1, p, dtype=D64), 0.5, covariance="full")
    with torch.no_grad():
        search.scale_offdiag.copy_(0.3 * torch.randn(p, p, generator=torch.Generator().manual_seed(seed), dtype=D64))
    return search


def _reference(search):
    return torch.distributions.MultivariateNormal(search.mean, scale_tril=search.scale_tril)


@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_log_prob_entropy_kl_match_torch_distributions(covariance):
    search = _full_search() if covariance == "full" else GaussianSearch(torch.zeros(4, dtype=D64), torch.rand(4, dtype=D64) + 0.1)
    other = GaussianSearch(torch.ones(4, dtype=D64), 0.7, covariance=covariance)
    theta = torch.randn(3, 5, 4, dtype=D64)
    ref, ref_other = _reference(search), _reference(other)
    torch.testing.assert_close(search.log_prob(theta), ref.log_prob(theta), rtol=0, atol=1e-12)
    torch.testing.assert_close(search.entropy(), ref.entropy(), rtol=0, atol=1e-12)
    torch.testing.assert_close(search.kl(other), torch.distributions.kl_divergence(ref, ref_other), rtol=0, atol=1e-12)
    mixed = GaussianSearch(torch.ones(4, dtype=D64), 0.7, covariance="full" if covariance == "diag" else "diag")
    torch.testing.assert_close(search.kl(mixed), torch.distributions.kl_divergence(ref, _reference(mixed)), rtol=0, atol=1e-12)


def test_sample_moments_and_reproducibility():
    search = _full_search()
    draws = search.sample(200_000, generator=torch.Generator().manual_seed(1))
    assert draws.shape == (200_000, 4) and draws.dtype == D64 and not draws.requires_grad
    # standard error of a mean is sigma / sqrt(n) ~ 1e-3: allow 5 of them; covariance entries likewise
    torch.testing.assert_close(draws.mean(0), search.mean.detach(), rtol=0, atol=5e-3)
    torch.testing.assert_close(torch.cov(draws.T), search.covariance_matrix.detach(), rtol=0, atol=1e-2)
    again = search.sample(200_000, generator=torch.Generator().manual_seed(1))
    assert torch.equal(draws, again)


def test_set_parameters_round_trip_and_learn_std_buffers():
    search = _full_search()
    covariance = torch.tensor([[2.0, 0.3, 0, 0], [0.3, 1.0, 0.1, 0], [0, 0.1, 0.5, 0], [0, 0, 0, 0.2]], dtype=D64)
    search.set_parameters(mean=torch.ones(4, dtype=D64), covariance=covariance)
    torch.testing.assert_close(search.covariance_matrix.detach(), covariance, rtol=0, atol=1e-12)
    fixed = GaussianSearch(torch.zeros(3), 1.0, learn_std=False)
    assert [name for name, _ in fixed.named_parameters()] == ["mean"]
    fixed.set_parameters(covariance=torch.full((3,), 4.0))
    torch.testing.assert_close(fixed.stddev, torch.full((3,), 2.0))


def test_search_errors_name_the_argument():
    with pytest.raises(ValueError, match="mean"):
        GaussianSearch(torch.zeros(2, 2), 1.0)
    with pytest.raises(ValueError, match="std"):
        GaussianSearch(torch.zeros(2), -1.0)
    with pytest.raises(ValueError, match="covariance"):
        GaussianSearch(torch.zeros(2), 1.0, covariance="banded")
    search = GaussianSearch(torch.zeros(2), 1.0)
    with pytest.raises(ValueError, match="theta"):
        search.log_prob(torch.zeros(3))
    with pytest.raises(ValueError, match="n must"):
        search.sample(0)
    with pytest.raises(ValueError, match="covariance"):
        search.set_parameters(covariance=torch.zeros(3))
    # an inf variance was taken (log_std = inf: every draw inf or NaN); a singular full one raised torch's LinAlgError
    with pytest.raises(ValueError, match="covariance must have positive finite variances"):
        search.set_parameters(covariance=torch.tensor([1.0, float("inf")]))
    full = GaussianSearch(torch.zeros(2), 1.0, covariance="full")
    for bad in (torch.ones(2, 2), torch.full((2, 2), float("nan")), torch.tensor([[1.0, 0.0], [0.0, float("inf")]])):
        with pytest.raises(ValueError, match="covariance must be a finite symmetric positive-definite"):
            full.set_parameters(covariance=bad)
    assert torch.equal(full.covariance_matrix, torch.eye(2))  # untouched by the refused updates


def test_gaussian_policy_matches_normal_and_supports_functional_call():
    torch.manual_seed(0)
    linear = torch.nn.Linear(3, 2, dtype=D64)
    policy = GaussianPolicy(linear, torch.tensor([0.5, 2.0], dtype=D64))
    td = TensorDict({"observation": torch.randn(4, 6, 3, dtype=D64)}, batch_size=[4, 6])
    policy(td, generator=torch.Generator().manual_seed(0))
    assert td["action"].shape == (4, 6, 2) and td["action_log_prob"].shape == (4, 6)
    reference = torch.distributions.Normal(linear(td["observation"]), torch.tensor([0.5, 2.0], dtype=D64))
    torch.testing.assert_close(policy.log_prob(td), reference.log_prob(td["action"]).sum(-1), rtol=0, atol=1e-12)
    torch.testing.assert_close(td["action_log_prob"], policy.log_prob(td).detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(policy.entropy(), reference.entropy()[0, 0].sum(), rtol=0, atol=1e-12)
    # the log-likelihood is a function of the parameters: functional_call + grad agree with autograd
    params = {k: v.detach() for k, v in policy.named_parameters()}
    by_func = grad(lambda p: functional_call(policy.mean_module, {"weight": p["mean_module.weight"],
                                                                  "bias": p["mean_module.bias"]},
                                             (td["observation"],)).sum())(params)
    linear.zero_grad()
    linear(td["observation"]).sum().backward()
    torch.testing.assert_close(by_func["mean_module.weight"], linear.weight.grad)


def test_gaussian_policy_errors_and_dtype():
    with pytest.raises(ValueError, match="mean_module"):
        GaussianPolicy(lambda x: x, 1.0)
    with pytest.raises(ValueError, match="std"):
        GaussianPolicy(torch.nn.Linear(2, 2), 0.0)
    policy = GaussianPolicy(torch.nn.Linear(2, 2, dtype=D64), 1.0)
    assert policy.log_std.dtype == D64
    with pytest.raises(ValueError, match="action_dim"):
        policy.entropy()
