"""PoWER (Kober & Peters) against a hand-computed two-batch example, REPS's dual against the Gaussian closed form."""

import math
import warnings

import pytest
import torch
from tensordict import TensorDict

from mpskills.learning import RWR, PoWER, REPS, reps_temperature
from mpskills.policies import GaussianSearch

D64 = torch.float64


def test_power_two_batches_by_hand():
    """Mean pool n_best = 2, variance pool 3, returns as weights (transform=None), per-sample W = 1/sigma^2."""
    search = GaussianSearch(torch.zeros(2, dtype=D64), torch.tensor([1.0, 2.0], dtype=D64))
    learner = PoWER(search, n_best=2, n_best_variance=3, transform=None)
    first = learner.ask(2, torch.Generator().manual_seed(0))
    assert torch.equal(first[0], torch.zeros(2, dtype=D64))  # the unperturbed mean is evaluated first
    # batch 1: the mean (R = 1) and theta = (1, 2) (R = 3), both drawn with std (1, 2)
    learner.tell(torch.tensor([[0.0, 0.0], [1.0, 2.0]], dtype=D64), torch.tensor([1.0, 3.0], dtype=D64))
    # mu' = (3 (1, 2) + 1 (0, 0)) / 4; sigma'^2 = (3 (1, 4) + 0) / 4 about the old mean 0
    torch.testing.assert_close(search.mean.detach(), torch.tensor([0.75, 1.5], dtype=D64), rtol=0, atol=1e-14)
    torch.testing.assert_close(search.stddev.square(), torch.tensor([0.75, 3.0], dtype=D64), rtol=0, atol=1e-14)
    assert learner.ask(1)[0].ne(search.mean.detach()).all()  # from now on only samples
    # batch 2, drawn with std (sqrt .75, sqrt 3): (2, 0) with R = 2 and (0.75, 4) with R = 0.5 (falls out of the pool)
    stats = learner.tell(torch.tensor([[2.0, 0.0], [0.75, 4.0]], dtype=D64), torch.tensor([2.0, 0.5], dtype=D64))
    torch.testing.assert_close(learner.kept_return, torch.tensor([3.0, 2.0, 1.0], dtype=D64))
    # mean pool: (1, 2) with u W = 3 (1, 1/4), d = (.25, .5); (2, 0) with u W = 2 (4/3, 1/3), d = (1.25, -1.5)
    mean = torch.tensor([0.75 + (0.75 + 2 * 4 / 3 * 1.25) / (3 + 2 * 4 / 3),
                         1.5 + (3 * 0.25 * 0.5 - 2 / 3 * 1.5) / (0.75 + 2 / 3)], dtype=D64)
    torch.testing.assert_close(search.mean.detach(), mean, rtol=0, atol=1e-14)
    torch.testing.assert_close(mean, torch.tensor([1.4705882352941178, 1.0588235294117647], dtype=D64))
    # variance pool (3 best, R = 3, 2, 1) about the old mean (.75, 1.5)
    variance = torch.tensor([(3 * 0.0625 + 2 * 1.5625 + 0.5625) / 6, (3 * 0.25 + 2 * 2.25 + 2.25) / 6], dtype=D64)
    torch.testing.assert_close(search.stddev.square(), variance, rtol=0, atol=1e-14)
    assert stats["refused"] == 0.0 and stats["pool_size"] == 3.0


def test_power_variance_stays_within_its_bounds_of_the_initial_variance():
    search = GaussianSearch(torch.zeros(2, dtype=D64), torch.tensor([1.0, 2.0], dtype=D64))
    learner = PoWER(search, transform=None)
    # all mass at two nearly equal points: the fitted variance would be ~1e-8, the bound keeps 0.1 sigma_0^2
    learner.tell(torch.tensor([[1e-4, 0.0], [0.0, 1e-4]], dtype=D64), torch.tensor([1.0, 1.0 + 1e-3], dtype=D64))
    torch.testing.assert_close(search.stddev.square(), torch.tensor([0.1, 0.4], dtype=D64), rtol=1e-12, atol=0)
    far = PoWER(GaussianSearch(torch.zeros(2, dtype=D64), 1.0), transform=None)
    far.tell(torch.tensor([[0.0, 0.0], [100.0, -100.0]], dtype=D64), torch.tensor([1.0, 2.0], dtype=D64))
    torch.testing.assert_close(far.policy.stddev.square(), torch.full((2,), 10.0, dtype=D64), rtol=1e-12, atol=0)


def test_power_lower_variance_floor_keeps_a_fitted_variance_the_default_floor_clips():
    """variance_bounds = (0.01, 10) (train/ball_in_cup.py --variance-floor 0.01): the mean (R = 1) and (0.5, 0.25)
    (R = 3), sigma_0 = 1, returns as weights: sigma'^2 = 3 (0.25, 0.0625) / 4 = (0.1875, 0.046875) about the old
    mean 0; the default floor 0.1 lifts the second to 0.1, the floor 0.01 keeps it, and stops (1e-4, 0)-close
    points at 0.01 sigma_0^2."""
    theta, returns = torch.tensor([[0.0, 0.0], [0.5, 0.25]], dtype=D64), torch.tensor([1.0, 3.0], dtype=D64)
    for bounds, variance in (((0.1, 10.0), [0.1875, 0.1]), ((0.01, 10.0), [0.1875, 0.046875])):
        search = GaussianSearch(torch.zeros(2, dtype=D64), 1.0)
        PoWER(search, transform=None, variance_bounds=bounds).tell(theta, returns)
        torch.testing.assert_close(search.stddev.square(), torch.tensor(variance, dtype=D64), rtol=1e-12, atol=0)
    search = GaussianSearch(torch.zeros(2, dtype=D64), torch.tensor([1.0, 2.0], dtype=D64))
    PoWER(search, transform=None, variance_bounds=(0.01, 10.0)).tell(
        torch.tensor([[1e-4, 0.0], [0.0, 1e-4]], dtype=D64), torch.tensor([1.0, 1.0 + 1e-3], dtype=D64))
    torch.testing.assert_close(search.stddev.square(), torch.tensor([0.01, 0.04], dtype=D64), rtol=1e-12, atol=0)


def test_power_one_episode_per_update_is_clean_and_learns():
    target = torch.tensor([1.0, -2.0, 0.5], dtype=D64)
    search = GaussianSearch(torch.zeros(3, dtype=D64), 1.0)
    learner = PoWER(search)
    gen = torch.Generator().manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no dof warning, no refusal
        for _ in range(300):
            theta = learner.ask(1, gen)
            stats = learner.tell(theta, -1e3 * (theta - target).square().sum(-1) - 50.0)  # negative, large scale
            assert stats["return_std"] == 0.0 and stats["refused"] == 0.0
    assert float((search.mean.detach() - target).norm()) < 0.3  # from 2.3 (std 1); measured 0.08
    assert float(search.stddev.min()) >= math.sqrt(0.1) - 1e-12


def test_power_variance_pool_of_the_mean_pool_shrinks_the_exploration_to_its_floor():
    """n_best_variance = n_best (train/ball_in_cup.py --variance-pool 10): the variance is refitted to the spread
    of the 10 best episodes about the mean, which clusters as they improve, so the std falls to its floor
    sqrt(0.1) sigma_0 (variance_bounds); Kober & Peters' pool of 100 keeps it near its start. One episode per
    update on exp(-|theta - 0.5|^2) from 0, sigma_0 = 0.3: after 60 updates the pool of 10 is at the floor in
    every parameter, the pool of 100 above 0.6 sigma_0 on average (measured 0.82 at 50 updates)."""
    scales = {}
    for pool in (10, 100):
        search = GaussianSearch(torch.zeros(5, dtype=D64), 0.3)
        learner, gen = PoWER(search, n_best_variance=pool), torch.Generator().manual_seed(0)
        for _ in range(60):
            theta = learner.ask(1, generator=gen)
            learner.tell(theta, torch.exp(-(theta - 0.5).square().sum(-1)))
        scales[pool] = search.stddev.detach() / 0.3
    torch.testing.assert_close(scales[10], torch.full((5,), math.sqrt(0.1), dtype=D64), rtol=1e-6, atol=0)
    assert scales[100].mean() > 0.6


def test_power_state_dict_round_trip():
    search = GaussianSearch(torch.zeros(2, dtype=D64), 1.0)
    learner = PoWER(search)
    learner.tell(learner.ask(3, torch.Generator().manual_seed(0)), torch.tensor([1.0, 2.0, 0.5], dtype=D64))
    state = learner.state_dict()
    other = PoWER(GaussianSearch(torch.zeros(2, dtype=D64), 1.0))
    other.load_state_dict(state)
    assert torch.equal(other.kept_theta, learner.kept_theta) and torch.equal(other.kept_std, learner.kept_std)
    assert other.mean_pending is False


def _gaussian_returns(n, scale, offset):
    """Returns at the n quantiles of N(offset, scale^2): a deterministic sample of Gaussian returns."""
    quantiles = (torch.arange(n, dtype=D64) + 0.5) / n
    return offset + scale * math.sqrt(2.0) * torch.erfinv(2 * quantiles - 1)


@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0])
def test_reps_dual_matches_the_gaussian_closed_form(epsilon):
    r"""For R ~ N(m, s^2), exp(R / eta) tilts the returns' law to N(m + s^2 / eta, s^2): KL = s^2 / (2 eta^2) = eps."""
    scale = 3.0
    returns = _gaussian_returns(20_000, scale, -7.0)
    eta, dual = reps_temperature(returns, epsilon)
    assert float(eta) == pytest.approx(scale / math.sqrt(2 * epsilon), rel=2e-2)
    weights = torch.softmax(returns / eta, 0)
    kl = float((weights * (weights * returns.shape[0]).log()).sum())
    assert kl == pytest.approx(epsilon, rel=1e-8)  # g'(eta) = eps - KL(w || uniform) = 0 at the minimiser

    def g(e):
        return e * epsilon + e * (torch.logsumexp(returns / e, 0) - math.log(returns.shape[0]))

    assert float(dual) == pytest.approx(float(g(eta)), rel=1e-12)
    assert float(g(eta)) < min(float(g(eta * 1.01)), float(g(eta / 1.01)))
    # closed form of the dual itself: g(eta) = eta eps + m + s^2 / (2 eta), minimal at eta* with g = m + s sqrt(2 eps)
    assert float(dual) == pytest.approx(-7.0 + scale * math.sqrt(2 * epsilon), rel=1e-2)


def test_reps_is_scale_and_offset_free_and_deterministic():
    search = GaussianSearch(torch.zeros(3, dtype=D64), 1.0)
    thetas = search.sample(30, torch.Generator().manual_seed(0))
    returns = -(thetas - 1).square().sum(-1)
    means = []
    for scale, offset in ((1.0, 0.0), (1e-3, 5.0), (1e3, -1e4)):
        copy = GaussianSearch(torch.zeros(3, dtype=D64), 1.0)
        stats = REPS(copy).tell(thetas, scale * returns + offset)
        means.append(copy.mean.detach())
        assert stats["refused"] == 0.0
    torch.testing.assert_close(means[1], means[0], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(means[2], means[0], rtol=1e-9, atol=1e-12)
    assert torch.equal(reps_temperature(returns, 0.5)[0], reps_temperature(returns.clone(), 0.5)[0])
    with pytest.raises(ValueError, match="epsilon"):
        REPS(search, epsilon=0.0)
    episodes = TensorDict({"theta": thetas, "return": returns}, batch_size=[30])
    assert REPS(GaussianSearch(torch.zeros(3, dtype=D64), 1.0), epsilon=10.0).update(episodes)["ess"] == pytest.approx(1.0)


def test_power_with_a_pool_of_one_updates_onto_its_best_episode():
    search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 1.0)
    learner = PoWER(search, n_best=1, evaluate_mean=False)
    thetas = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    stats = learner.tell(thetas, torch.tensor([0.5, 0.1], dtype=torch.float64))
    assert stats["refused"] == 0.0
    torch.testing.assert_close(search.mean.detach(), thetas[0])  # the pool's only episode has all the weight


def test_power_evaluations_reruns_the_pool_and_keeps_the_mean_of_its_returns():
    """PoWER(evaluations=2), the option train/ball_in_cup.py's noisy returns need: each vector of the mean's pool
    is asked for again until it has 2 runs, its kept return is the mean of the two, and the mean update is
    Kober & Peters' on those returns (transform None: u = R; W = sigma^-2, one std for all)."""
    search = GaussianSearch(torch.zeros(3, dtype=D64), 0.5)
    learner = PoWER(search, transform=None, evaluations=2, adapt_variance=False)
    generator = torch.Generator().manual_seed(0)
    mu0 = search.mean.detach().clone()
    first = learner.ask(1, generator=generator)  # the unperturbed mean
    learner.tell(first, torch.tensor([1.0], dtype=D64))
    again = learner.ask(1, generator=generator)
    torch.testing.assert_close(again, first, rtol=0, atol=0)  # run again from a fresh start
    learner.tell(again, torch.tensor([3.0], dtype=D64))
    assert learner.kept_return.tolist() == [2.0] and learner.kept_runs.tolist() == [2.0]
    sample = learner.ask(1, generator=generator)  # the mean has its 2 runs: a new sample
    assert not torch.equal(sample, first)
    learner.tell(sample, torch.tensor([5.0], dtype=D64))  # now best, 1 run
    torch.testing.assert_close(learner.ask(1, generator=generator), sample, rtol=0, atol=0)
    learner.tell(sample, torch.tensor([1.0], dtype=D64))  # mean of 5 and 1: 3
    assert learner.kept_return.tolist() == [3.0, 2.0] and learner.kept_runs.tolist() == [2.0, 2.0]
    # Kober & Peters' mean update, mu' = mu + sum u (theta - mu) / sum u: after the sample's first run on the pool
    # {(sample, 5), (first, 2)}, after its second on {(sample, 3), (first, 2)}
    mu = mu0 + (5.0 * (sample[0] - mu0) + 2.0 * (first[0] - mu0)) / 7.0
    expected = mu + (3.0 * (sample[0] - mu) + 2.0 * (first[0] - mu)) / 5.0
    torch.testing.assert_close(search.mean.detach(), expected, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="evaluations"):
        PoWER(search, evaluations=0)


def test_power_with_one_evaluation_is_the_published_power():
    """evaluations=1 (the default) never re-runs: the asked vectors and the mean equal those of PoWER's default."""
    means = []
    for kwargs in ({}, {"evaluations": 1}):
        search = GaussianSearch(torch.zeros(4, dtype=D64), 0.3)
        learner, generator = PoWER(search, **kwargs), torch.Generator().manual_seed(1)
        thetas = []
        for _ in range(30):
            theta = learner.ask(1, generator=generator)
            thetas.append(theta)
            learner.tell(theta, -(theta - 0.4).square().sum(-1))
        assert len({tuple(t[0].tolist()) for t in thetas}) == 30  # no vector asked twice
        means.append(search.mean.detach().clone())
    torch.testing.assert_close(means[0], means[1], rtol=0, atol=0)


def test_power_window_forgets_a_lucky_return_after_window_episodes():
    """PoWER(window=W): the pools hold the best of the last W episodes told. One episode far better than all
    later ones (a start's luck) holds the mean's pool of one for good in the published PoWER; with W = 3 it
    leaves after 3 more episodes and the mean moves onto the best of the last 3 (n_best 1: the mean is that
    episode's vector)."""
    thetas = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 2.0], [3.0, 1.0], [1.0, 3.0]], dtype=D64)
    returns = torch.tensor([0.5, 9.0, 0.1, 0.4, 0.3, 0.2], dtype=D64)  # episode 2 (index 1) is the lucky one
    means = {}
    for window in (None, 3):
        search = GaussianSearch(torch.zeros(2, dtype=D64), 1.0)
        learner = PoWER(search, n_best=1, n_best_variance=3, window=window, evaluate_mean=False,
                        adapt_variance=False)
        for theta, ret in zip(thetas, returns):
            learner.tell(theta[None], ret[None])
        means[window] = search.mean.detach().clone()
        if window == 3:  # episodes 4, 5, 6 remain (born 4..6), best first
            assert learner.kept_born.tolist() == [4.0, 5.0, 6.0] and learner.told == 6
            torch.testing.assert_close(learner.kept_return, returns[3:], rtol=0, atol=0)
    torch.testing.assert_close(means[None], thetas[1], rtol=0, atol=0)  # the lucky episode, kept for good
    torch.testing.assert_close(means[3], thetas[3], rtol=0, atol=0)  # the best of the last 3
    with pytest.raises(ValueError, match="window"):
        PoWER(GaussianSearch(torch.zeros(2, dtype=D64), 1.0), window=5)  # fewer than the mean's pool of 10


def test_power_window_keeps_a_rerun_vector_by_the_age_of_its_first_run():
    """With evaluations=2 and window=3, a re-run does not renew a vector's age: the mean's first run (episode 1)
    and its re-run (episode 2) keep it born at 1, so after episodes 3 and 4 it is forgotten."""
    search = GaussianSearch(torch.zeros(2, dtype=D64), 0.5)
    learner = PoWER(search, n_best=2, window=3, evaluations=2, transform=None, adapt_variance=False)
    generator = torch.Generator().manual_seed(0)
    for ret in (5.0, 5.0, 1.0, 1.5, 2.0, 2.5):
        theta = learner.ask(1, generator=generator)
        learner.tell(theta, torch.tensor([ret], dtype=D64))
        assert learner.kept_born.min() > learner.told - 3 and learner.kept_runs.max() <= 2
    assert learner.told == 6 and 5.0 not in learner.kept_return.tolist()


def test_power_window_state_dict_round_trip_resumes_the_same_pools():
    """A learner restored from state_dict() mid-run asks and updates as the uninterrupted one (window's clock)."""
    def run(resume_at):
        search = GaussianSearch(torch.zeros(3, dtype=D64), 0.4)
        learner, generator = PoWER(search, window=12), torch.Generator().manual_seed(2)
        for step in range(30):
            if step == resume_at:
                state, search_state = learner.state_dict(), search.state_dict()
                search = GaussianSearch(torch.zeros(3, dtype=D64), 0.4)
                search.load_state_dict(search_state)
                learner = PoWER(search, window=12)
                learner.load_state_dict(state)
            theta = learner.ask(1, generator=generator)
            learner.tell(theta, torch.exp(-(theta - 0.3).square().sum(-1)))
        return search.mean.detach(), learner.kept_born
    (mean_a, born_a), (mean_b, born_b) = run(None), run(17)
    torch.testing.assert_close(mean_a, mean_b, rtol=0, atol=0)
    assert torch.equal(born_a, born_b) and born_a.min() > 30 - 12


@pytest.mark.parametrize("learner_class", [RWR, REPS, PoWER])
def test_full_covariance_keeps_its_floor_in_every_direction_and_reaches_the_optimum(learner_class):
    """Full search on R = -||theta - 1||^2 (P = 2, std 0.1, 10 episodes per update, defaults). A fit on ~2 effective
    samples is near-singular: with only its marginals bounded, RWR's and REPS's searches explored along a line and
    stalled (||mu - 1||^2 = 1.1-1.4 of 2 after 40 updates, seeds 0-1) and RWR's seed 2 crashed in the Cholesky factor.
    The floor holds in every direction (Sigma - diag(0.1 sigma_0^2) is positive semi-definite) and the mean reaches
    the optimum, as the diagonal search's does."""
    floor = 0.1 * 0.1**2  # variance_bounds[0] * sigma_0^2
    for seed in range(3):
        search = GaussianSearch(torch.zeros(2, dtype=D64), 0.1, covariance="full")
        learner, generator = learner_class(search), torch.Generator().manual_seed(seed)
        for _ in range(40):
            thetas = learner.ask(10, generator)
            assert learner.tell(thetas, -(thetas - 1.0).square().sum(-1))["refused"] == 0.0
            assert torch.linalg.eigvalsh(search.covariance_matrix.detach()).min() >= floor * (1 - 1e-9)
        assert (search.mean.detach() - 1.0).square().sum() < 1e-2
