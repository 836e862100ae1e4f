"""benchmarks/step_defaults.py: its scores against the problems' closed forms, its ratios as defined, a smoke run."""

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import step_defaults  # noqa: E402


def test_linear_quadratic_score_is_the_closed_form_return_without_the_exploration_cost():
    problem = step_defaults.LinearQuadratic(20)
    policy = problem.policy(0)
    with torch.no_grad():
        policy.mean_module.weight.copy_(problem.problem.k_star + 0.1)
    exploration = problem.problem.horizon * policy.std.square().expand(2).sum().item()  # T sum_d sigma_d^2
    expected = problem.problem.expected_return(policy).item() + exploration
    assert abs(problem.score(policy) - expected) <= 1e-12 * abs(expected)
    # a Monte-Carlo estimate of the mean policy's return (std -> 0) agrees to 1 %
    policy.log_std.fill_(-30.0)
    episodes = problem.problem.episodes(policy, 4000, torch.Generator().manual_seed(0))
    estimate = episodes["next", "reward"].sum(1).mean().item()
    assert abs(estimate - problem.score(policy)) <= 0.01 * abs(problem.score(policy))


def test_network_score_is_the_mean_policys_expected_return():
    problem = step_defaults.NetworkRegression(5)
    policy = problem.policy(0)
    policy.log_std.fill_(-30.0)  # the deterministic mean: an episode's return is -sum_t (mu(s_t) - sin 3 s_t)^2
    problem.batch = 20000
    estimate = problem.episodes(policy, torch.Generator().manual_seed(0))["next", "reward"].sum(1).mean().item()
    assert abs(estimate - problem.score(policy)) <= 0.02 * abs(problem.score(policy))


def test_quick_run_writes_ratios_as_defined(tmp_path):
    figures = step_defaults.main(["--quick", "--results-dir", str(tmp_path), "--json"])
    saved = json.loads((tmp_path / "step_defaults.json").read_text())
    assert saved["results"]["defaults_over_tuned"] == figures["defaults_over_tuned"]
    assert set(figures["defaults_over_tuned"]) == set(step_defaults.PROBLEMS)
    for name, learners in figures["scores"].items():
        for learner, s in learners.items():
            assert figures["tuned_kl_bound"][name][learner] in figures["grid"]
            raw = figures["defaults_over_tuned_raw"][name][learner]
            if raw is not None:
                assert abs(raw - (s["default"] - s["start"]) / (s["tuned"] - s["start"])) <= 1e-12 * max(1.0, abs(raw))
                assert figures["defaults_over_tuned"][name][learner] == max(raw, -1.0)
