"""The step-based default KL bound (success rule of ``mpskills.learning.Learner``): verdicts against a hand-computed
test, the factors and the range, invariance, checkpoints, and runs on problems where a fixed bound is known to work."""

import math
import sys
import warnings
from pathlib import Path

import pytest
import torch

from mpskills.learning import ENAC, GPOMDP, NaturalPG, Reinforce
from mpskills.learning.testing import LinearGaussianQuadratic

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import step_defaults  # noqa: E402

D64 = torch.float64
LEARNERS = (Reinforce, GPOMDP, NaturalPG, ENAC)


def _problem(horizon=5):
    k_star = torch.tensor([[1.0, -0.5, 2.0]], dtype=D64)
    return LinearGaussianQuadratic(k_star, torch.tensor([0.5, 1.0, 2.0], dtype=D64), horizon)


def _params(policy):
    return torch.cat([p.detach().reshape(-1).clone() for p in policy.parameters() if p.requires_grad])


def _shifted(episodes, delta):
    """The same episodes with every return moved by ``delta`` (each of the ``T`` rewards by ``delta / T``)."""
    shifted = episodes.clone()
    rewards = shifted["next", "reward"]
    shifted["next", "reward"] = rewards + delta / rewards.shape[1]
    return shifted


def _mean_and_error(episodes):
    returns = episodes["next", "reward"].sum((1, 2))
    return returns.mean().item(), returns.std().item() / math.sqrt(returns.shape[0])


def _first_step(learner_cls=NaturalPG, seed=0):
    problem = _problem()
    policy = problem.policy(0.3, learn_std=False)
    learner, generator = learner_cls(policy), torch.Generator().manual_seed(seed)
    start, first = _params(policy), problem.episodes(policy, 16, generator)
    stats = learner.update(first)
    return problem, policy, learner, generator, start, first, stats


@pytest.mark.parametrize("learner_cls", LEARNERS)
def test_first_step_takes_the_initial_bound_and_waits_for_the_next_batch(learner_cls):
    problem, policy, learner, _, start, _, stats = _first_step(learner_cls)
    p = learner.n_params
    # the mean is linear in K and the std fixed: the step's KL is exactly quadratic, so it equals the bound P
    assert stats["kl_bound"] == pytest.approx(p, rel=1e-12) and stats["kl"] == pytest.approx(p, rel=1e-9)
    assert stats["rejected"] == 0.0 and not torch.equal(_params(policy), start)
    assert learner.state_dict()["before_step"].shape == (p,)
    assert torch.equal(learner.state_dict()["before_step"], start)


def test_a_batch_worse_by_more_than_one_standard_error_rejects_the_step():
    """Reference: the verdict computed by hand, m' - m < -1 * sqrt(s^2 + s'^2), at 0.99 and 1.01 of the threshold."""
    for factor, rejected in ((0.99, False), (1.01, True)):
        problem, policy, learner, generator, start, first, _ = _first_step()  # the same run each time
        stepped, p = _params(policy), learner.n_params
        second = problem.episodes(policy, 16, generator)
        (m, s), (m2, s2) = _mean_and_error(first), _mean_and_error(second)
        noise = math.sqrt(s * s + s2 * s2)
        batch = _shifted(second, (m - factor * noise) - m2)
        assert _mean_and_error(batch)[0] - m == pytest.approx(-factor * noise, rel=1e-9)
        stats = learner.update(batch)
        assert stats["rejected"] == float(rejected) and stats["refused"] == 0.0
        if rejected:  # the parameters are those before the step, bitwise; eps = P / 4; no step from this batch
            assert torch.equal(_params(policy), start) and stats["kl_bound"] == pytest.approx(p / 4, rel=1e-12)
            assert "kl" not in stats and learner.state_dict()["before_step"].numel() == 0
        else:  # accepted: eps doubles and this batch gives the next step, of KL 2P
            assert stats["kl_bound"] == pytest.approx(2 * p, rel=1e-12) and stats["kl"] == pytest.approx(2 * p, rel=1e-9)
            assert not torch.equal(_params(policy), stepped)


def test_after_a_rejection_the_next_batch_steps_with_the_smaller_bound_and_is_judged_again():
    problem, policy, learner, generator, start, first, _ = _first_step()
    p = learner.n_params
    assert learner.update(_shifted(problem.episodes(policy, 16, generator), -1e6))["rejected"] == 1.0
    stats = learner.update(problem.episodes(policy, 16, generator))  # drawn at the restored parameters: not judged
    assert stats["rejected"] == 0.0 and stats["kl"] == pytest.approx(p / 4, rel=1e-9)
    stats = learner.update(_shifted(problem.episodes(policy, 16, generator), 1e6))  # clearly better: doubles
    assert stats["rejected"] == 0.0 and stats["kl"] == pytest.approx(p / 2, rel=1e-9)


@pytest.mark.parametrize("end", ["high", "low"])
def test_the_bound_stays_within_its_range(end):
    problem, policy, learner, generator, *_ = _first_step()
    p = learner.n_params
    low, high = 1e-6 * p, 1e3 * p
    learner._log_kl = math.log(0.9 * high if end == "high" else 1.1 * low)
    stats = learner.update(_shifted(problem.episodes(policy, 16, generator), 1e6 if end == "high" else -1e6))
    assert math.exp(learner._log_kl) == pytest.approx(high if end == "high" else low, rel=1e-12)
    assert stats["kl_bound"] == pytest.approx(high if end == "high" else low, rel=1e-12)


def test_verdicts_and_steps_do_not_depend_on_the_scale_and_offset_of_the_returns():
    runs = []
    for scale, offset in ((1.0, 0.0), (1e3, -1e4), (1e-3, 5.0)):
        problem = _problem()
        policy = problem.policy(0.3, learn_std=False)
        learner, generator, verdicts = NaturalPG(policy), torch.Generator().manual_seed(3), []
        for _ in range(25):
            episodes = problem.episodes(policy, 12, generator)
            episodes["next", "reward"] = scale * episodes["next", "reward"] + offset / episodes.shape[1]
            verdicts.append(learner.update(episodes)["rejected"])
        runs.append((verdicts, _params(policy)))
    assert 0 < sum(runs[0][0]) < 25  # some steps were rejected, some accepted
    for verdicts, params in runs[1:]:
        assert verdicts == runs[0][0]
        torch.testing.assert_close(params, runs[0][1], rtol=1e-7, atol=1e-9)


def test_a_checkpoint_with_a_pending_step_resumes_the_same_curve(tmp_path):
    def run(cut):
        problem = _problem()
        policy = problem.policy(0.3, learn_std=False)
        learner, generator = ENAC(policy), torch.Generator().manual_seed(4)
        for i in range(20):
            if i == cut:
                assert learner.state_dict()["before_step"].numel() == learner.n_params  # a step awaits its verdict
                torch.save({"policy": policy.state_dict(), "learner": learner.state_dict(),
                            "generator": generator.get_state()}, tmp_path / "cut.pt")
                saved = torch.load(tmp_path / "cut.pt")
                policy = problem.policy(0.3, learn_std=False)
                policy.load_state_dict(saved["policy"])
                learner = ENAC(policy)
                learner.load_state_dict(saved["learner"])
                generator.set_state(saved["generator"])
            learner.update(problem.episodes(policy, 12, generator))
        return _params(policy)

    assert torch.equal(run(cut=None), run(cut=7))


def test_a_fixed_bound_or_learning_rate_never_rejects():
    for kwargs in ({"kl_bound": 0.5}, {"lr": 0.01}):
        problem = _problem()
        policy = problem.policy(0.3, learn_std=False)
        learner, generator = NaturalPG(policy, **kwargs), torch.Generator().manual_seed(0)
        learner.update(problem.episodes(policy, 16, generator))
        stepped = _params(policy)
        stats = learner.update(_shifted(problem.episodes(policy, 16, generator), -1e6))
        assert "rejected" not in stats and not torch.equal(_params(policy), stepped)
        assert learner.state_dict()["before_step"].numel() == 0


def test_a_refused_batch_leaves_the_pending_step_to_the_next_one():
    problem, policy, learner, generator, start, *_ = _first_step()
    stepped = _params(policy)
    bad = problem.episodes(policy, 16, generator)
    bad["next", "reward"][0, 0] = float("nan")
    with pytest.warns(RuntimeWarning, match="refused"):
        assert learner.update(bad)["refused"] == 1.0
    assert torch.equal(_params(policy), stepped) and torch.equal(learner.state_dict()["before_step"], start)
    assert learner.update(_shifted(problem.episodes(policy, 16, generator), -1e6))["rejected"] == 1.0
    assert torch.equal(_params(policy), start)


def test_load_state_dict_checks_the_pending_step():
    _, _, learner, *_ = _first_step()
    state = learner.state_dict()
    with pytest.raises(ValueError, match="before_step"):
        learner.load_state_dict({**state, "before_step": torch.zeros(learner.n_params + 1, dtype=D64)})
    with pytest.raises(ValueError, match="step_reference"):
        learner.load_state_dict({**state, "step_reference": torch.zeros(3, dtype=D64)})
    # a checkpoint written before the step-based rule existed has no pending step
    learner.load_state_dict({"kl_path": state["kl_path"], "log_kl_bound": state["log_kl_bound"]})
    assert learner.state_dict()["before_step"].numel() == 0


@pytest.mark.parametrize("name, learner_cls, limit", [("mlp_sin_T5", NaturalPG, 0.05), ("lgq_T20", NaturalPG, 0.05),
                                                      ("lgq_T20", ENAC, 0.2)])
def test_default_bound_solves_problems_where_a_fixed_bound_works(name, learner_cls, limit):
    """benchmarks/step_defaults.py's problems, seeds 300-301 (neither reported nor diagnostic), 60 updates: the
    default must leave at most ``limit`` of the initial cost. Fixed bounds leave: NaturalPG 0.01 on the MLP
    0.5-0.7 %, 10 on the linear problem 0.7-16 %; eNAC 100 on it 52 % and 191 %. With the evolution-path default
    NaturalPG ended at 142x and 10x the initial cost on the MLP (T = 5), 49 % and 0.04 % on the linear problem,
    eNAC at 66 % and 78 % there. Now measured: 1.2 %, 1.2 %; 0.3 %, 0.4 %; 8.8 %, 14.9 %."""
    problem = step_defaults.PROBLEMS[name]()
    for seed in (300, 301):
        policy = problem.policy(seed)
        start = problem.score(policy)
        learner, generator = learner_cls(policy), torch.Generator().manual_seed(seed)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no update is refused
            for _ in range(60):
                learner.update(problem.episodes(policy, generator))
        final = problem.score(policy)
        assert final >= limit * start, f"{name} seed {seed}: {start:.3f} -> {final:.3f}"
