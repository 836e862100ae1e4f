"""The ball-in-a-cup task: scene, string limit, rim-crossing reward against a hand computation, success, batching, training."""

import json
import math
import re

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mpskills.control import ComputedTorqueController
from mpskills.policies import DMPPolicy
from mpskills.primitives import DMP
from mpskills.sim import BallInCupTask, build_ball_in_cup_model, load_ball_in_cup_demo, make_env, rim_crossing
from train.common import torch_threads


@pytest.fixture(scope="module")
def controller(arm7):
    return ComputedTorqueController(arm7, kp=400.0, kd=40.0)


def _imitation(env, controller, q=None):
    demo = load_ball_in_cup_demo()
    dmp = DMP.from_demonstration(demo["q"] if q is None else q, demo["dt"], n_basis=15, amplitude_scaling=False)
    return DMPPolicy(dmp, controller, env.dt, env.horizon, dynamics="sim")


def test_scene_sizes_and_only_ball_cup_contacts(arm7):
    model = build_ball_in_cup_model(arm7)
    assert model.body(int(model.body("cup/cup").parentid[0])).name == arm7.ee_link
    assert model.geom_size[model.geom("ball").id, 0] == pytest.approx(0.02)
    assert model.tendon_range[model.tendon("string").id].tolist() == [0.0, 0.4]
    assert model.site_size[model.site("cup/rim").id, 0] == pytest.approx(0.04)
    names = [model.geom(i).name for i in range(model.ngeom)]
    pairs = {frozenset((names[a], names[b])) for a in range(model.ngeom) for b in range(a + 1, model.ngeom)
             if (model.geom_contype[a] & model.geom_conaffinity[b]) or (model.geom_contype[b] & model.geom_conaffinity[a])}
    cup = {n for n in names if n.startswith("cup/")}
    assert len(cup) == 17 and pairs == {frozenset(("ball", n)) for n in cup}


def test_string_is_slack_or_taut_never_stretched_under_wild_swings(arm7, controller):
    """The imitated swing under large exploration (0.1 rad per basis function) from wide starts: no instability,
    the ball never farther than 40 cm + 2.5 mm from the anchor, and closer at times (slack)."""
    from mpskills.policies import GaussianSearch
    from mpskills.policies import steady_state_std

    env = make_env("ball_in_cup", robot=arm7, num_envs=12, seed=0, angle_noise=0.3, rate_noise=3.0,
                   dynamics_observations=True)
    imitation = _imitation(env, controller)
    dmp = imitation.dmp
    search = GaussianSearch(imitation.mean_theta(), steady_state_std(dmp, 0.1))
    policy = DMPPolicy(dmp, controller, env.dt, env.horizon, search=search, dynamics="sim",
                       generator=torch.Generator().manual_seed(0))
    anchor, ball = env.model.site("cup/anchor").id, env.model.site("ball").id
    site_xpos = env.batch.bind("site_xpos")
    td = env.reset()
    distances, speeds = [], []
    with torch.no_grad(), torch_threads(1):
        for _ in range(env.horizon):
            td = env.step(policy(td))["next"]
            distances.append(np.linalg.norm(site_xpos[:, ball] - site_xpos[:, anchor], axis=-1))
            speeds.append(td["ball_vel"].norm(dim=-1).max().item())
    distances = np.stack(distances)
    assert not td["unstable"].any() and torch.isfinite(td["ball_pos"]).all()
    assert max(speeds) > 5.0  # the swings are wild: the ball flies at several m/s
    assert distances.max() <= env.string_length + 2.5e-3
    assert distances.min() < env.string_length - 0.05  # slack at times: it is a string, not a rod


def test_rim_crossing_by_hand():
    before = np.array([[0.1, 0.0, 0.02], [0.0, 0.0, -0.01], [0.03, 0.04, 0.01]])
    after = np.array([[0.1, 0.04, -0.02], [0.0, 0.0, 0.02], [0.03, 0.04, 0.0]])
    crossed, d = rim_crossing(before, after)
    assert crossed.tolist() == [True, False, True]  # upward crossings do not count; reaching the plane does
    np.testing.assert_allclose(d, [math.hypot(0.1, 0.02), 0.0, 0.05], rtol=1e-12)


def test_dropped_ball_earns_the_crossing_reward_once_the_catch_term_at_the_horizon_and_success_inside_only(arm7, controller):
    """Drop the ball onto the held cup from 5 cm above the rim, 1.5 cm and 12 cm off its axis: the step in which
    the ball's lowest point reaches the rim plane pays exp(-alpha d^2), once; the last step pays c_in to the ball
    in the cup; only the ball that lands in the cup succeeds."""
    env = BallInCupTask(arm7, num_envs=2, seed=0, c_u=0.0, horizon=60, dynamics_observations=True)
    td = env.reset()
    assert not td["success"].any() and not td["crossed"].any()
    offsets = np.array([[0.015, 0.0, 0.05], [0.0, -0.12, 0.05]])
    rim = env.model.site("cup/rim").id
    start = env._site_xpos[:, rim] + np.einsum("nij,nj->ni", env._site_xmat[:, rim].reshape(-1, 3, 3), offsets)
    env._qpos[:, env._ball_q:env._ball_q + 3] = start
    env._qvel[:, env._ball_v:env._ball_v + 6] = 0.0
    env.batch.forward()
    env._ball_rim[:] = env._rim_frame(start)
    q0 = env.q0.expand(2, 7)
    rewards, heights = [], [torch.from_numpy(env._rim_frame(start)[:, 2])]
    for _ in range(env.horizon):
        td["action"] = controller(td["q"], td["qd"], q0, 0 * q0, 0 * q0, td["mass_matrix"], td["bias_forces"])
        td = env.step(td)["next"]
        rewards.append(td["reward"][:, 0])
        heights.append(td["ball_rim"][:, 2])
    rewards, heights = torch.stack(rewards), torch.stack(heights)
    assert td["success"][:, 0].tolist() == [True, False]
    d = np.linalg.norm(offsets[:, :2], axis=-1)
    crossing = torch.tensor(np.exp(-env.alpha * d**2))
    torch.testing.assert_close(rewards[:-1].sum(0), crossing, atol=2e-3, rtol=0)  # the cup stays put within 0.1 mm
    torch.testing.assert_close(rewards[-1], torch.tensor([env.c_in, 0.0], dtype=rewards.dtype))
    paid = rewards[:-1] > 0
    assert (paid.sum(0) == 1).all()
    lowest = heights - env.ball_radius  # the crossing step: the ball's lowest point goes through the rim plane
    step = paid.double().argmax(0)
    for i in range(2):
        assert lowest[step[i], i] > 0 >= lowest[step[i] + 1, i] and heights[step[i] + 1, i] > 0
    torch.testing.assert_close(td["catch"][:, 0], rewards[:-1].sum(0))


def test_reset_is_a_swing_perturbation_on_the_taut_string_and_batch_equals_alone(arm7, controller):
    env = make_env("ball_in_cup", robot=arm7, num_envs=3, seed=5, horizon=40, dynamics_observations=True)
    td = env.reset()
    anchor = env._site_xpos[:, env._anchor]
    offset = td["ball_pos"].numpy() - anchor
    np.testing.assert_allclose(np.linalg.norm(offset, axis=-1), env.string_length, atol=1e-12)
    assert (np.abs(np.arcsin(offset[:, :2] / env.string_length)) <= env.angle_noise + 1e-12).all()
    np.testing.assert_allclose((offset * td["ball_vel"].numpy()).sum(-1), 0.0, atol=1e-12)  # tangential
    check_env_specs(BallInCupTask(arm7, num_envs=2, seed=0, horizon=3))
    # each simulation of the batch, run alone from the same start state, steps to the same trajectory
    qpos, qvel = env._qpos.copy(), env._qvel.copy()
    policy = _imitation(env, controller)
    batch = _run(env, policy, qpos, qvel)
    alone_env = make_env("ball_in_cup", robot=arm7, num_envs=1, seed=0, horizon=40, dynamics_observations=True)
    for i in range(3):
        alone = _run(alone_env, policy, qpos[i:i + 1], qvel[i:i + 1])
        for key in ("q", "ball_pos", "ball_rim", "reward"):
            torch.testing.assert_close(batch[key][:, i], alone[key][:, 0], atol=1e-12, rtol=0)


def _run(env, policy, qpos, qvel) -> dict:
    """Step `policy` on `env` from the full MuJoCo state `qpos`, `qvel` `[N, nq/nv]` for the horizon; `[T, N, ...]` each."""
    env.reset()
    env._qpos[:], env._qvel[:] = qpos, qvel
    env.batch.forward()
    env._ball_rim[:] = -1.0
    td = env._observe()
    out = {key: [] for key in ("q", "ball_pos", "ball_rim", "reward")}
    with torch.no_grad(), torch_threads(1):
        for _ in range(env.horizon):
            td = env.step(policy(td))["next"]
            for key in out:
                out[key].append(td[key].clone())
    return {key: torch.stack(values) for key, values in out.items()}


def test_demonstration_comes_close_but_fails(arm7, controller):
    """Imitated, the shipped swing throws the ball across the rim plane but catches on < 20 % of 50 starts."""
    env = make_env("ball_in_cup", robot=arm7, num_envs=50, seed=1, dynamics_observations=True)
    with torch.no_grad(), torch_threads(1):
        episodes = env.rollout(env.horizon, _imitation(env, controller), break_when_any_done=False)
    last = episodes["next"][:, -1]
    assert last["success"].float().mean() < 0.2
    assert last["crossed"].float().mean() > 0.9 and last["catch"].mean() > 0.1  # close: over the rim, near the cup


def test_bad_arguments_are_rejected(arm7, tmp_path):
    with pytest.raises(ValueError, match="alpha"):
        BallInCupTask(arm7, alpha=0.0)
    with pytest.raises(ValueError, match="angle_noise"):
        BallInCupTask(arm7, angle_noise=-0.1)
    # NaN passed the old `x < 0` checks, and so did an angle_noise from pi/4 on, where sin^2 a_1 + sin^2 a_2 > 1
    # makes the start a NaN that MuJoCo silently replaced by the scene's defaults (arm at zero, ball elsewhere)
    for name, value in (("alpha", math.nan), ("c_in", math.inf), ("c_u", math.nan), ("angle_noise", math.nan),
                        ("angle_noise", math.pi / 4), ("rate_noise", math.nan)):
        with pytest.raises(ValueError, match=name):
            BallInCupTask(arm7, **{name: value})
    # just below pi/4 every corner of the perturbation is a start on the taut string (|ball - anchor| = L)
    env = BallInCupTask(arm7, num_envs=8, seed=0, angle_noise=0.78)
    offset = env.reset()["ball_pos"].numpy() - env._site_xpos[:, env._anchor]
    np.testing.assert_allclose(np.linalg.norm(offset, axis=-1), env.string_length, atol=1e-12)
    with pytest.raises(FileNotFoundError, match="scene"):
        build_ball_in_cup_model(arm7, tmp_path / "missing.xml")
    with pytest.raises(FileNotFoundError, match="demonstration"):
        load_ball_in_cup_demo(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="robot"):
        make_env("ball_in_cup", robot="planar3")


@pytest.mark.parametrize("method, extra", [("power", ["--starts", "2"]), ("cmaes", ["--batch", "2"])])
def test_train_tiny_budget(tmp_path, capsys, method, extra):
    from train.ball_in_cup import main

    result = main(["--method", method, *extra, "--episodes", "4", "--eval-episodes", "2", "--eval-every", "1",
                   "--logdir", str(tmp_path / method), "--video-every", "-1", "--no-progress", "--json"])
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["episodes"] == 4 and printed["method"] == method and printed["eval_episodes"] == 2
    assert 0.0 <= result["success_rate"] <= 1.0 and (tmp_path / method / "checkpoint.pt").is_file()
    assert (tmp_path / method / "skill.pt").is_file()


def test_train_rejects_a_budget_of_partial_updates(capsys):
    from train.ball_in_cup import main

    with pytest.raises(SystemExit):
        main(["--starts", "3", "--episodes", "4"])
    assert "--batch x --starts = 3" in capsys.readouterr().err


def test_train_workers_split_the_rollouts_of_an_update(arm7, capsys):
    """An update runs --batch x --starts rollouts, which --workers must divide (not --batch alone: --batch 1 --starts 2
    --workers 2 was refused with '--batch 1 episodes do not split evenly over 2 workers')."""
    from train.ball_in_cup import build_parser, learning_env_fn

    for argv, per_worker in ((["--starts", "2"], 1), (["--method", "enac", "--batch", "5", "--starts", "2"], 5)):
        args = build_parser().parse_args([*argv, "--episodes", "10", "--backend", "multiprocess", "--workers", "2"])
        assert learning_env_fn(args, arm7, {}).keywords["num_envs"] == per_worker
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--starts", "3", "--episodes", "6", "--backend", "multiprocess", "--workers", "2"])
    assert "argument --workers: --batch x --starts = 3 episodes do not split evenly over 2" in capsys.readouterr().err


def test_train_video_shows_the_policy_of_its_iteration(tmp_path, monkeypatch):
    """--video-every 1 with evaluations every 2 updates: the video after update 1 showed the last evaluation's episodes
    (the imitation's), labelled with update 1's step. Reference: the run evaluating after every update, whose video
    there is its evaluation's."""
    from train import ball_in_cup

    shown, evaluations, evaluate = {}, [], ball_in_cup.evaluate_protocol

    def log_catch(run, env, episodes, step):
        shown.setdefault(run.logdir.name, {})[step] = episodes["next", "ball_rim"].clone()

    def evaluate_protocol(*args):
        evaluations.append(evaluate(*args))
        return evaluations[-1]

    monkeypatch.setattr(ball_in_cup, "_log_catch", log_catch)
    monkeypatch.setattr(ball_in_cup, "evaluate_protocol", evaluate_protocol)
    tiny = ["--method", "enac", "--batch", "2", "--episodes", "4", "--eval-episodes", "2", "--video-every", "1",
            "--no-progress"]
    ball_in_cup.main(tiny + ["--eval-every", "4", "--logdir", str(tmp_path / "sparse")])
    imitation = evaluations[0]["episodes"]["next", "ball_rim"]
    ball_in_cup.main(tiny + ["--eval-every", "2", "--logdir", str(tmp_path / "every")])
    assert sorted(shown["sparse"]) == sorted(shown["every"]) == [2, 4]
    for step in (2, 4):
        assert torch.equal(shown["sparse"][step], shown["every"][step]), step
    assert not torch.allclose(shown["sparse"][2], imitation)  # update 1 moved the policy


def test_train_resumed_power_run_equals_the_uninterrupted_one(tmp_path):
    """One rollout per update: a run cut after 2 rollouts and resumed to 4 ends where the 4-rollout run ends."""
    from train.ball_in_cup import main

    tiny = ["--eval-episodes", "2", "--eval-every", "2", "--video-every", "-1", "--no-progress", "--checkpoint-every", "1"]
    full = main(tiny + ["--episodes", "4", "--logdir", str(tmp_path / "full")])
    main(tiny + ["--episodes", "2", "--logdir", str(tmp_path / "cut")])
    resumed = main(tiny + ["--episodes", "4", "--resume", str(tmp_path / "cut")])
    for key in ("success_rate", "catch_reward", "first_catch_episode", "episodes"):
        assert resumed[key] == full[key]


def test_train_resume_of_an_older_checkpoint_is_a_clear_error(tmp_path, capsys):
    """A checkpoint an older mpskills wrote -- without a setting added since (here `learning_starts`) or without a
    state entry PoWER keeps since (here `kept_born`) -- is refused with a message naming what it lacks, as an argparse
    error of --resume (exit status 2)."""
    from train.ball_in_cup import main
    from train.common import load_checkpoint, save_checkpoint

    tiny = ["--eval-episodes", "2", "--eval-every", "2", "--video-every", "-1", "--no-progress", "--checkpoint-every", "1"]
    main(tiny + ["--episodes", "2", "--logdir", str(tmp_path / "cut")])
    checkpoint = load_checkpoint(tmp_path / "cut")
    config, learner = checkpoint["config"], checkpoint["state"]["learner"]
    without_setting = {**checkpoint, "config": {k: v for k, v in config.items() if k != "learning_starts"}}
    without_state = {**checkpoint, "state": {**checkpoint["state"],
                                             "learner": {k: v for k, v in learner.items() if k != "kept_born"}}}
    for older, message in ((without_setting, r"predates the settings \['learning_starts'\]"),
                           (without_state, "state of 'learner' lacks the entry 'kept_born'")):
        save_checkpoint(tmp_path / "cut" / "checkpoint.pt", older)
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_info:
            main(tiny + ["--episodes", "4", "--resume", str(tmp_path / "cut")])
        assert exit_info.value.code == 2
        assert re.search("train/ball_in_cup.py: error: argument --resume: .*" + message, capsys.readouterr().err)


# PoWER's script options: flag -> (the learner attribute it sets, (argv, value) pairs from the default on, refused
# argv and the error's text)
_POWER_OPTIONS = {
    "--variance-pool": ("n_best_variance", [([], 100), (["--variance-pool", "10"], 10)],
     [(["--method", "reps", "--variance-pool", "10"], "only power keeps a pool")]),
    "--pool-window": ("window", [([], None), (["--pool-window", "40"], 40)],
     [(["--method", "rwr", "--pool-window", "40"], "only power keeps a pool"),
      (["--pool-window", "9"], "smaller than PoWER's pool of 10")]),
    "--variance-floor": ("variance_bounds", [([], (0.1, 10.0)), (["--variance-floor", "0.01"], (0.01, 10.0))],
     [(["--method", "cmaes", "--variance-floor", "0.01"], "only power's exploration"),
      (["--variance-floor", "20"], "above PoWER's ceiling of 10")]),
}


@pytest.mark.parametrize("attribute, values, refused", _POWER_OPTIONS.values(), ids=_POWER_OPTIONS)
def test_train_power_option_reaches_power_and_only_power(capsys, attribute, values, refused):
    from train.ball_in_cup import build_parser, make_learner
    from mpskills.policies import GaussianSearch

    search = GaussianSearch(torch.zeros(3), 0.1)
    for argv, value in values:
        assert getattr(make_learner("power", search, build_parser().parse_args(argv)), attribute) == value
    for argv, message in refused:
        with pytest.raises(SystemExit):
            build_parser().parse_args(argv)
        assert message in capsys.readouterr().err


def test_train_still_learning_starts_hang_the_ball_still_and_leave_the_evaluation_perturbed(arm7, capsys):
    """`--learning-starts still`: every learning episode starts with the ball at rest straight below the cup's anchor
    (Kober & Peters' protocol); the default keeps the task's perturbed starts; several starts per vector are refused."""
    from train.ball_in_cup import build_parser, learning_env_fn

    for argv, still in (([], False), (["--learning-starts", "still"], True)):
        args = build_parser().parse_args(argv + ["--batch", "4"])
        env = learning_env_fn(args, arm7, {"dynamics_observations": True})()
        env.set_seed(4)
        td = env.reset()
        offset = td["ball_pos"].numpy() - env._site_xpos[:, env._anchor]
        assert env.num_envs == 4
        hanging = np.abs(offset[:, :2]).max() == 0.0 and np.abs(td["ball_vel"].numpy()).max() == 0.0
        assert hanging == still
        np.testing.assert_allclose(offset[:, 2], -env.string_length, atol=1e-12 if still else 1e-3)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--learning-starts", "still", "--starts", "2"])
    assert "with --learning-starts still every start is the same" in capsys.readouterr().err
