"""Learners against analytic references: linear-Gaussian policies with quadratic rewards (closed-form J, grad, F)."""

import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mpskills.learning import (
    ENAC,
    GPOMDP,
    RWR,
    FiniteDifference,
    NaturalPG,
    PoWER,
    Reinforce,
    conjugate_gradient,
    effective_sample_size,
    fisher_vector_product,
    reward_to_go,
    reward_weighted_log_likelihood,
    reward_weights,
    temperature_for_ess,
    weighted_gaussian_fit,
    weighted_least_squares,
)
from mpskills.learning.testing import LinearGaussianQuadratic, QuadraticSearch
from mpskills.policies import GaussianSearch

D64 = torch.float64


def _problem(horizon=4):
    k_star = torch.tensor([[1.0, -0.5, 0.25], [0.5, 1.0, -1.0]], dtype=D64)
    return LinearGaussianQuadratic(k_star, torch.tensor([0.5, 1.0, 2.0], dtype=D64), horizon)


def _quadratic(positive=False):
    hessian = torch.tensor([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 0.5]], dtype=D64)
    return QuadraticSearch(torch.tensor([1.0, -1.0, 0.5], dtype=D64), hessian, positive=positive)


def _cosine(a, b):
    return float(a @ b / (a.norm() * b.norm()))


# -- the bound and its building blocks --------------------------------------------------------------------
def test_bound_shapes_and_reward_to_go():
    log_prob = torch.randn(4, 3, requires_grad=True)
    weights = torch.rand(4, 3)
    bound = reward_weighted_log_likelihood(log_prob, weights)
    torch.testing.assert_close(bound, (weights * log_prob).sum() / 4)
    with pytest.raises(ValueError, match="log_prob and weights"):
        reward_weighted_log_likelihood(log_prob, weights[:, 0])
    rewards = torch.tensor([[1.0, 2.0, 3.0]])
    torch.testing.assert_close(reward_to_go(rewards), torch.tensor([[6.0, 5.0, 3.0]]))


def test_weighted_least_squares_equals_numpy_and_temperature_hits_ess():
    gen = torch.Generator().manual_seed(0)
    features, targets = torch.randn(5, 40, 4, generator=gen, dtype=D64), torch.randn(5, 40, 2, generator=gen, dtype=D64)
    weights = torch.rand(5, 40, generator=gen, dtype=D64)
    beta = weighted_least_squares(features, targets, weights)
    root = weights.sqrt()[..., None].numpy()
    for b in range(5):  # independent reference: numpy lstsq on sqrt(W)-scaled rows
        expected = np.linalg.lstsq(root[b] * features[b].numpy(), root[b] * targets[b].numpy(), rcond=None)[0]
        np.testing.assert_allclose(beta[b].numpy(), expected, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="weights"):
        weighted_least_squares(features, targets, weights[:, :3])
    rewards = torch.randn(3, 50, generator=gen, dtype=D64)
    temperature = temperature_for_ess(rewards, 0.3)
    torch.testing.assert_close(effective_sample_size(reward_weights(rewards, temperature)), torch.full((3,), 15.0, dtype=D64))
    with pytest.raises(ValueError, match="temperature"):
        reward_weights(rewards, 0.0)


# -- Fisher-vector products and conjugate gradient -------------------------------------------------------------
def _explicit_fisher(learner, inputs):
    """Independent reference: Hessian of the mean KL (torch.distributions) in the flat parameters at theta."""
    policy, function = learner.policy, learner.function
    flat0 = function.flatten(function.detached_params())

    def dists(flat):
        params = function.unflatten(flat)
        eta = function.distribution_parameters(params, inputs)
        if isinstance(policy, GaussianSearch) and policy.covariance == "full":
            return torch.distributions.MultivariateNormal(eta[0], scale_tril=eta[1])
        return torch.distributions.Independent(torch.distributions.Normal(*eta), 1)


    def mean_kl(flat):
        return torch.distributions.kl_divergence(dists(flat0), dists(flat)).sum() / function.n_trajectories(inputs)

    return torch.autograd.functional.hessian(mean_kl, flat0)


@pytest.mark.parametrize("kind", ["step", "diag", "full"])
def test_fisher_vector_product_equals_explicit_fisher(kind):
    gen = torch.Generator().manual_seed(0)
    if kind == "step":
        problem = _problem()
        policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))
        episodes = problem.episodes(policy, 16, gen)
    else:
        policy = GaussianSearch(torch.zeros(3, dtype=D64), torch.tensor([0.5, 1.0, 2.0], dtype=D64), covariance=kind,
                                learn_std=True)
        if kind == "full":
            with torch.no_grad():
                policy.scale_offdiag.copy_(0.3 * torch.randn(3, 3, generator=gen, dtype=D64))
        episodes = TensorDict({"theta": policy.sample(8, gen), "return": torch.zeros(8, dtype=D64)}, batch_size=[8])
    learner = Reinforce(policy)
    inputs = learner._read(episodes).inputs
    fisher = _explicit_fisher(learner, inputs)
    for trial in range(3):
        v = torch.randn(fisher.shape[0], generator=gen, dtype=D64)
        torch.testing.assert_close(fisher_vector_product(policy, episodes, v), fisher @ v, rtol=1e-6, atol=1e-6)
    if kind == "step":  # and the sample Fisher is the closed form's estimate: exact for the log-std block
        closed = problem.fisher(policy)
        torch.testing.assert_close(fisher[:2, :2], closed[:2, :2], rtol=1e-12, atol=1e-12)
    if kind == "diag":
        torch.testing.assert_close(fisher, QuadraticSearch.fisher(policy), rtol=1e-10, atol=1e-10)


def test_conjugate_gradient_equals_direct_solve():
    gen = torch.Generator().manual_seed(0)
    basis = torch.linalg.qr(torch.randn(30, 30, generator=gen, dtype=D64))[0]
    matrix = basis @ torch.diag(torch.logspace(0, 2, 30, dtype=D64)) @ basis.T
    b = torch.randn(30, generator=gen, dtype=D64)
    x, stats = conjugate_gradient(lambda v: matrix @ v, b, iterations=60, tolerance=1e-12)
    torch.testing.assert_close(x, torch.linalg.solve(matrix, b), rtol=1e-8, atol=1e-8)
    assert stats["cg_residual"] <= 1e-10
    # through the autograd Fisher operator with damping, against a dense solve of the explicit Fisher
    problem = _problem()
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))
    learner = NaturalPG(policy, damping=1e-3, cg_iterations=20)
    episodes = problem.episodes(policy, 32, gen)
    natural, g = learner.natural_gradient(episodes)
    fisher = _explicit_fisher(learner, learner._read(episodes).inputs)
    damping = 1e-3 * (g @ fisher @ g) / (g @ g)  # the damping is relative to the curvature along g
    direct = torch.linalg.solve(fisher + damping * torch.eye(fisher.shape[0], dtype=D64), g)
    torch.testing.assert_close(natural, direct, rtol=1e-6, atol=1e-6)


# -- unbiased estimators, baselines -----------------------------------------------------------------------------
def _repeated_gradients(estimate, sample, repeats):
    return torch.stack([estimate(sample(r)) for r in range(repeats)])


@pytest.mark.parametrize("learner_cls", [Reinforce, GPOMDP])
def test_likelihood_ratio_gradients_are_unbiased_and_baselines_reduce_variance(learner_cls):
    problem = _problem()
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))
    truth = problem.gradient(policy)

    def sample(r):
        return problem.episodes(policy, 200, torch.Generator().manual_seed(r))

    variances = {}
    for baseline in ("optimal", "none"):
        learner = learner_cls(policy, baseline=baseline)
        grads = _repeated_gradients(learner.gradient, sample, 40)
        standard_error = grads.std(0) / 40**0.5
        z = (grads.mean(0) - truth) / standard_error
        assert z.abs().max() < 4.0, f"{baseline}: z-scores {z}"
        variances[baseline] = grads.var(0).sum()
    ratio = float(variances["optimal"] / variances["none"])
    assert ratio < 0.4, f"optimal / no-baseline variance ratio {ratio:.3f}"  # measured 0.28


def test_gpomdp_has_lower_variance_than_reinforce_on_per_step_rewards():
    problem = _problem(horizon=8)
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))

    def sample(r):
        return problem.episodes(policy, 200, torch.Generator().manual_seed(100 + r))

    reinforce = _repeated_gradients(Reinforce(policy).gradient, sample, 30).var(0).sum()
    gpomdp = _repeated_gradients(GPOMDP(policy).gradient, sample, 30).var(0).sum()
    assert gpomdp / reinforce < 0.8


def test_finite_difference_gradient_is_unbiased():
    quadratic = _quadratic()
    search = GaussianSearch(torch.zeros(3, dtype=D64), 0.3)
    learner = FiniteDifference(search)
    truth = -2 * quadratic.hessian @ (search.mean.detach() - quadratic.theta_star)

    def estimate(r):
        thetas = search.sample(50, torch.Generator().manual_seed(r))
        return learner.gradient(TensorDict({"theta": thetas, "return": quadratic.returns(thetas)}, batch_size=[50]))

    grads = torch.stack([estimate(r) for r in range(30)])
    z = (grads.mean(0) - truth) / (grads.std(0) / 30**0.5)
    assert z.abs().max() < 4.0


def test_natural_gradients_align_with_analytic_inverse_fisher_gradient():
    problem = _problem()
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))
    target = torch.linalg.solve(problem.fisher(policy), problem.gradient(policy))
    episodes = problem.episodes(policy, 8000, torch.Generator().manual_seed(0))
    w, _ = ENAC(policy).natural_gradient(episodes)
    assert _cosine(w, target) >= 0.99
    natural, _ = NaturalPG(policy, cg_iterations=20, damping=0.0).natural_gradient(episodes)
    assert _cosine(natural, target) >= 0.99


def test_kl_bounded_step_moves_the_policy_by_the_bound():
    problem = _problem()
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64), learn_std=False)
    stats = NaturalPG(policy, kl_bound=0.05).update(problem.episodes(policy, 64, torch.Generator().manual_seed(0)))
    # with a fixed std the KL is exactly quadratic in the mean, so the second-order bound is met (up to damping)
    assert abs(stats["kl"] - 0.05) < 1e-3 and stats["refused"] == 0.0


@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_kl_bounded_step_keeps_the_exact_kl_within_the_bound_when_the_std_is_learnt(covariance):
    """NaturalPG on a learnt-std search, R = -||theta - 1||^2, 10 episodes, defaults: alpha = sqrt(2 eps / d^T F d)
    bounds the KL only to second order, and the KL is far from quadratic in log std and L. The first update of seed 0
    moved the search by KL 12.9 for eps = 3.13 (diag) and 67.6 for 6.26 (full); over 40 updates the full search of
    seed 6 went from ||mu - 1||^2 = 2 to 9.3, one std 180 times its start. The step is halved until its exact KL
    (torch.distributions) is within 1.5 eps; a step of the mean alone (KL exactly quadratic) is not touched."""
    def distribution(search):
        mean, scale_tril = search.mean.detach().clone(), search.scale_tril.detach().clone()
        return torch.distributions.MultivariateNormal(mean, scale_tril=scale_tril)

    for learn_std in (True, False):
        for seed in range(4):
            search = GaussianSearch(torch.zeros(2, dtype=D64), 0.1, covariance=covariance, learn_std=learn_std)
            learner, before = NaturalPG(search), distribution(search)
            thetas = search.sample(10, torch.Generator().manual_seed(seed))
            stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
            exact, bound = torch.distributions.kl_divergence(before, distribution(search)), math.exp(learner._log_kl)
            assert stats["refused"] == 0.0 and stats["kl"] == pytest.approx(float(exact), rel=1e-9)
            if learn_std:
                assert float(exact) <= 1.5 * bound
            else:
                assert float(exact) == pytest.approx(bound, rel=1e-9)
    search = GaussianSearch(torch.zeros(2, dtype=D64), 0.1, covariance=covariance, learn_std=True)
    learner, generator = NaturalPG(search), torch.Generator().manual_seed(6)
    for _ in range(40):
        thetas = learner.ask(10, generator)
        learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
    assert (search.mean.detach() - 1.0).square().sum() < 0.1 and search.stddev.max() < 0.3


# -- EM learners -------------------------------------------------------------------------------------------------
def test_rwr_update_is_weighted_least_squares():
    quadratic = _quadratic()
    search = GaussianSearch(torch.zeros(3, dtype=D64), 1.0, covariance="full")
    thetas = search.sample(64, torch.Generator().manual_seed(0))
    returns = quadratic.returns(thetas)
    RWR(search, temperature=2.0, unbiased=False).tell(thetas, returns)  # the plain weighted fit
    u = torch.exp((returns - returns.max()) / 2.0).numpy()
    mean = weighted_least_squares(torch.ones(64, 1, dtype=D64), thetas, torch.as_tensor(u))[0]
    torch.testing.assert_close(search.mean.detach(), mean, rtol=0, atol=1e-10)
    deviation = thetas.numpy() - mean.numpy()
    covariance = (u[:, None] * deviation).T @ deviation / u.sum()
    np.testing.assert_allclose(search.covariance_matrix.detach().numpy(), covariance, rtol=0, atol=1e-10)
    fit_mean, fit_cov = weighted_gaussian_fit(thetas, torch.as_tensor(u))
    torch.testing.assert_close(fit_cov, torch.as_tensor(covariance))
    # the default divides the scatter by 1 - sum(u~^2) = 1 - 1/ESS (reliability weights)
    unbiased = GaussianSearch(torch.zeros(3, dtype=D64), 1.0, covariance="full")
    RWR(unbiased, temperature=2.0).tell(thetas, returns)
    normalised = u / u.sum()
    np.testing.assert_allclose(unbiased.covariance_matrix.detach().numpy(), covariance / (1 - (normalised**2).sum()),
                               rtol=0, atol=1e-10)


@pytest.mark.parametrize("method", ["rwr", "power"])
def test_em_learners_improve_expected_return_monotonically(method):
    quadratic = _quadratic(positive=method == "power")
    search = GaussianSearch(torch.tensor([-1.0, 1.0, -1.0], dtype=D64), 0.6)
    learner = RWR(search, ess_fraction=0.3) if method == "rwr" else PoWER(search, n_best=20, transform=None)
    gen = torch.Generator().manual_seed(0)
    values = [quadratic.expected_return(search).item()]
    for _ in range(12):
        thetas = learner.ask(100, gen)
        stats = learner.tell(thetas, quadratic.returns(thetas))
        values.append(quadratic.expected_return(search).item())
        assert stats["refused"] == 0.0 and stats["kl"] >= 0.0
    steps = np.diff(values)
    # PoWER reaches its exploration floor (std >= sqrt(0.1) x 0.6) after ~8 updates; from there its mean jitters
    # with the sampling noise (measured 4e-4 of J): monotone up to 1e-3 of J
    tolerance = 0.0 if method == "rwr" else 1e-3 * values[-1]
    assert (steps > -tolerance).all(), f"expected return not monotone: {values}"
    assert values[-1] >= max(values) - 0.01 * (max(values) - values[0])


def test_power_rejects_non_positive_returns_unless_transformed():
    search = GaussianSearch(torch.zeros(2, dtype=D64), 1.0)
    thetas = search.sample(10, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="returns > 0"):
        PoWER(search, transform=None).tell(thetas, -thetas.square().sum(-1))
    stats = PoWER(search).tell(thetas, -thetas.square().sum(-1))  # default: the exponential transform
    assert stats["refused"] == 0.0 and 1.0 <= stats["ess"] <= 10.0


def test_power_variance_bounds_hold():
    search = GaussianSearch(torch.zeros(2, dtype=D64), 1.0)
    learner = PoWER(search, min_std=0.5, max_std=0.8)
    thetas = search.sample(20, torch.Generator().manual_seed(0))
    learner.tell(thetas, torch.exp(-thetas.square().sum(-1)))
    assert bool((search.stddev >= 0.5 - 1e-12).all() and (search.stddev <= 0.8 + 1e-12).all())


# -- robustness and errors -----------------------------------------------------------------------------------------
def _learners(policy):
    return [Reinforce(policy), GPOMDP(policy), NaturalPG(policy), ENAC(policy, ridge=1e-6)]


def test_non_finite_returns_and_gradients_are_refused_with_parameters_unchanged():
    problem = _problem()
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))
    episodes = problem.episodes(policy, 16, torch.Generator().manual_seed(0))
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    bad_reward = episodes.clone()
    bad_reward["next", "reward"][0, 0] = float("nan")
    bad_gradient = episodes.clone()
    bad_gradient["observation"][1, 2, 0] = float("inf")
    for learner in _learners(policy):
        for bad in (bad_reward, bad_gradient):
            with pytest.warns(RuntimeWarning, match="refused"):
                stats = learner.update(bad)
            assert stats["refused"] == 1.0
            for k, v in policy.state_dict().items():
                assert torch.equal(v, before[k]), f"{type(learner).__name__} changed {k}"
    search = GaussianSearch(torch.zeros(3, dtype=D64), 1.0)
    thetas = search.sample(8)
    for learner in (FiniteDifference(search, ridge=1e-6), RWR(search), PoWER(search)):
        with pytest.warns(RuntimeWarning, match="refused"):
            assert learner.tell(thetas, torch.full((8,), float("inf"), dtype=D64))["refused"] == 1.0
        assert torch.equal(search.mean.detach(), torch.zeros(3, dtype=D64))


def test_regression_learners_need_enough_episodes_or_ridge():
    search = GaussianSearch(torch.zeros(5, dtype=D64), 1.0, learn_std=False)
    thetas = search.sample(4, torch.Generator().manual_seed(0))
    returns = -thetas.square().sum(-1)
    for learner_cls in (ENAC, FiniteDifference):
        with pytest.raises(ValueError, match="P \\+ 1 = 6"):
            learner_cls(search, ridge=0.0).tell(thetas, returns)
        for ridge in ({}, {"ridge": 1e-3}):  # the default relative ridge 1e-6 solves an underdetermined batch
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                assert learner_cls(search, **ridge).tell(thetas, returns)["refused"] == 0.0


@pytest.mark.parametrize("learner_cls", [ENAC, FiniteDifference])
def test_float32_regression_with_fewer_episodes_than_unknowns_is_solved(learner_cls):
    """A float32 search, P = 200, 20 episodes per update, default ridge 1e-6: the update was refused as 'singular
    (rank-deficient features); pass ridge > 0' (4 of 10 ENAC updates, 6 of 10 FD ones; every one at P = 500 with 50
    episodes), the relative ridge being below float32's resolution of the rank-20 Gram matrix. The system is now solved
    in float64; reference: numpy's least squares on the ridge-augmented rows in float64."""
    search = GaussianSearch(torch.zeros(200, dtype=torch.float32), 0.1)
    learner, generator = learner_cls(search), torch.Generator().manual_seed(0)
    for _ in range(5):
        thetas = learner.ask(20, generator)
        returns = -(thetas - 1.0).square().sum(-1)
        features = (thetas - search.mean.detach() if learner_cls is FiniteDifference
                    else learner.function.compatible_features(thetas)).double().numpy()
        solve = learner.natural_gradient if learner_cls is ENAC else lambda td: (learner.gradient(td),)
        estimate = solve(TensorDict({"theta": thetas, "return": returns}, batch_size=[20]))[0]
        ridge = 1e-6 * np.square(features).sum(0).mean()
        design = np.block([[features, np.ones((20, 1))], [np.sqrt(ridge) * np.eye(200), np.zeros((200, 1))]])
        expected = np.linalg.lstsq(design, np.concatenate([returns.double().numpy(), np.zeros(200)]), rcond=None)[0][:-1]
        assert estimate.dtype == torch.float32
        np.testing.assert_allclose(estimate.double().numpy(), expected, rtol=0, atol=1e-5 * np.abs(expected).max())
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert learner.tell(thetas, returns)["refused"] == 0.0


def test_episode_validation_and_ask_on_step_policies():
    search = GaussianSearch(torch.zeros(3, dtype=D64), 1.0)
    with pytest.raises(ValueError, match="theta"):
        Reinforce(search).update(TensorDict({"return": torch.zeros(4)}, batch_size=[4]))
    with pytest.raises(ValueError, match="return"):
        Reinforce(search).update(TensorDict({"theta": torch.zeros(4, 3, dtype=D64)}, batch_size=[4]))
    with pytest.raises(ValueError, match="TensorDict"):
        Reinforce(search).update({"theta": torch.zeros(4, 3)})
    problem = _problem()
    policy = problem.policy(1.0)
    with pytest.raises(TypeError, match="GaussianSearch"):
        Reinforce(policy).ask(4)
    with pytest.raises(ValueError, match="step-based"):
        Reinforce(policy).update(TensorDict({"observation": torch.zeros(4, 3)}, batch_size=[4]))
    with pytest.raises(ValueError, match="search"):
        RWR(policy)
    with pytest.raises(ValueError, match="kl_bound"):
        Reinforce(search, kl_bound=-1.0)


def test_collapsed_weighted_fit_keeps_a_proper_distribution():
    search = GaussianSearch(torch.zeros(3, dtype=D64), 1.0, covariance="full")
    thetas = search.sample(32, torch.Generator().manual_seed(0))
    returns = _quadratic().returns(thetas)
    stats = RWR(search, temperature=1e-12).tell(thetas, returns)  # all weight on the best episode
    assert stats["refused"] == 0.0 and stats["ess"] == pytest.approx(1.0)
    torch.testing.assert_close(search.mean.detach(), thetas[returns.argmax()])
    assert bool((search.stddev > 0).all()) and bool(torch.isfinite(search.log_prob(thetas)).all())


def test_natural_pg_fisher_subsampling():
    problem = _problem()
    policy = problem.policy(torch.tensor([0.7, 1.3], dtype=D64))
    episodes = problem.episodes(policy, 4000, torch.Generator().manual_seed(0))
    target = torch.linalg.solve(problem.fisher(policy), problem.gradient(policy))
    natural, _ = NaturalPG(policy, cg_iterations=20, fisher_fraction=0.25).natural_gradient(episodes)
    assert _cosine(natural, target) >= 0.99
    with pytest.raises(ValueError, match="fisher_fraction"):
        NaturalPG(policy, fisher_fraction=0.0)


def test_gpomdp_on_a_search_distribution_reduces_to_reinforce_without_baseline():
    search = GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
    thetas = search.sample(16, torch.Generator().manual_seed(0))
    rewards = torch.randn(16, 5, 1, generator=torch.Generator().manual_seed(1), dtype=D64)
    per_step = TensorDict({"theta": thetas, ("next", "reward"): rewards}, batch_size=[16])
    episodic = TensorDict({"theta": thetas, "return": rewards.sum((1, 2))}, batch_size=[16])
    torch.testing.assert_close(GPOMDP(search, baseline="none").gradient(per_step),
                               Reinforce(search, baseline="none").gradient(episodic))
