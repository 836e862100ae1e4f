"""benchmarks/ball_in_cup_demo_distance.py: the demonstration's distance from a catch, against its linearity."""

import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import ball_in_cup_demo_distance as distance  # noqa: E402
from mpskills.sim import load_ball_in_cup_demo  # noqa: E402


def test_distances_are_linear_in_the_drift_and_meet_at_the_shipped_demonstration(tmp_path):
    shipped = load_ball_in_cup_demo()["q"]
    rows = distance.measure([0.0, 0.035, 0.07, distance.SHIPPED_DRIFT], starts=4, sigma_q=0.04, shipped=shipped)["rows"]
    assert [row["drift_m"] for row in rows] == [0.0, 0.035, 0.07, 0.14]
    total = rows[-1]["distance_std"]
    assert rows[0]["distance_std"] == 0.0 and rows[-1]["distance_to_shipped_std"] == 0.0
    assert 1.0 < total < 1e3
    for row in rows[1:]:
        # the imitation is linear in the demonstration and the drift linear in delta: the weights move on a line
        assert row["distance_std"] / row["drift_m"] == pytest.approx(total / 0.14, rel=1e-9)
        assert row["distance_std"] + row["distance_to_shipped_std"] == pytest.approx(total, rel=1e-9)
    # the catching swing catches on all the generator's check starts, its drifted copy (the shipped one) on few
    assert rows[0]["imitation_success"] == 1.0 and 0.0 <= rows[-1]["imitation_success"] < 1.0


def test_a_demonstration_the_generator_does_not_rebuild_is_refused():
    shipped = load_ball_in_cup_demo()["q"]
    with pytest.raises(ValueError, match="differs from the shipped demonstration"):
        distance.measure([0.0, 0.14], starts=2, sigma_q=0.04, shipped=shipped + 1e-3)
    with pytest.raises(ValueError, match="differs from the shipped demonstration"):
        distance.measure([0.0, 0.13], starts=2, sigma_q=0.04, shipped=shipped)


def test_crossing_jacobian_predicts_steps_along_its_most_sensitive_direction_and_the_reward_agrees():
    """The finite-difference Jacobian at the catching swing against direct rollouts of steps of +-0.2 and 0.4 std
    along its most sensitive direction (measured: within 3 %); the interpolated crossing against the task's own
    crossing reward `exp(-alpha d^2)`; the draws' catch rate falls as the exploration widens."""
    from mpskills.primitives import DMP
    from mpskills.robots import Robot

    robot = Robot.load("arm7")
    controller = distance._controller(robot)
    shipped = load_ball_in_cup_demo()["q"]
    check = distance._check_env(robot, 4)
    caught, _ = distance.drift_family(check, controller, 4, shipped, distance.SHIPPED_DRIFT)
    std = distance._exploration_std(shipped, check, 0.04)
    dmp = DMP.from_demonstration(caught, distance.demo.DT, n_basis=distance.demo.N_BASIS, amplitude_scaling=False)
    jacobian, point = distance.crossing_jacobian(robot, controller, dmp, std)
    direction = torch.linalg.svd(jacobian, full_matrices=False).Vh[0]
    ks = torch.tensor([-0.4, -0.2, 0.2, 0.4], dtype=torch.float64)
    env = distance._check_env(robot, len(ks), angle_noise=0.0, rate_noise=0.0)
    w = dmp.get_parameters()
    moved, catches = distance.crossings(env, controller, dmp, w + ks[:, None] * direction * std, seed=0)
    shift, predicted = moved - point, ks[:, None] * (jacobian @ direction)
    assert (shift.norm(dim=-1) > 0.005).all() and catches.all()  # 0.2 std moves the crossing by more than 5 mm
    assert ((shift - predicted).norm(dim=-1) < 0.1 * shift.norm(dim=-1)).all()
    # the task's reward is exp(-alpha d^2) of the same interpolated crossing
    episodes_env = distance._check_env(robot, 1, angle_noise=0.0, rate_noise=0.0)
    search = distance.CandidateSearch(distance.GaussianSearch(w, 1.0), batch_size=1)
    policy = distance.DMPPolicy(dmp, controller, episodes_env.dt, episodes_env.horizon, search=search, dynamics="sim")
    episodes_env.set_seed(0)
    with torch.no_grad():
        episode = episodes_env.rollout(episodes_env.horizon, policy, break_when_any_done=False)
    reward = episode["next", "catch"][0, -1, 0].item()
    assert reward == pytest.approx(math.exp(-episodes_env.alpha * point.norm().item() ** 2), rel=1e-6)
    draws = distance.exploration_draws(robot, controller, dmp, std, 0.04, draws=40)
    assert draws["crossing_cm"] == pytest.approx(100 * point.norm().item(), rel=1e-9)  # the same still start
    rates = [row["catch_rate"] for row in draws["rows"]]  # sigma_q 0.01, 0.02, 0.04
    assert rates[0] >= 0.9 and rates[2] < rates[0]


def test_cli_refuses_bad_arguments():
    for argv in (["--step", "0"], ["--starts", "0"], ["--sigma-q", "-1"], ["--step", "0.5"], ["--draws", "-1"]):
        with pytest.raises(SystemExit):
            distance.main(argv)
