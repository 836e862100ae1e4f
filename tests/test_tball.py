"""The T-ball task: scene assembly, contacts, ballistic landing point against MuJoCo, reset distribution, reward."""

import copy
import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mpskills.sim import TBallTask, build_tball_model, landing_point, load_swing_demo, make_env
from train.common import torch_threads


@pytest.fixture(scope="module")
def model(arm7):
    return build_tball_model(arm7)


def test_scene_has_the_arm_the_bat_on_the_flange_and_only_ball_contacts(arm7, model):
    for name in arm7.joint_names:
        assert model.joint(name).qposadr[0] >= 0
    bat = model.geom("tool/bat")
    assert model.body(int(bat.bodyid[0])).parentid[0] == model.body("ee_link").id
    names = [model.geom(i).name for i in range(model.ngeom)]
    can_touch = {
        frozenset((names[a], names[b]))
        for a in range(model.ngeom) for b in range(a + 1, model.ngeom)
        if (model.geom_contype[a] & model.geom_conaffinity[b]) or (model.geom_contype[b] & model.geom_conaffinity[a])
    }
    assert can_touch == {frozenset(("ball", "tool/bat")), frozenset(("ball", "tee"))}
    assert model.body("tee").mocapid[0] == 0


def test_landing_point_matches_mujoco_free_flight(model):
    """Launch the ball far from bat and tee; MuJoCo's ground crossing is the closed-form landing point."""
    model = copy.copy(model)
    model.opt.timestep = 1e-4
    data = mujoco.MjData(model)
    ball = model.joint("ball")
    q, v = int(ball.qposadr[0]), int(ball.dofadr[0])
    radius = float(model.geom_size[model.geom("ball").id, 0])
    start, velocity = np.array([-2.0, 1.0, 1.5]), np.array([1.5, -0.5, 3.0])
    data.qpos[q:q + 3], data.qvel[v:v + 3] = start, velocity
    predicted = landing_point(torch.tensor(start), torch.tensor(velocity), 9.81, radius).numpy()
    previous = data.qpos[q:q + 3].copy()
    while data.qpos[q + 2] > radius:
        previous = data.qpos[q:q + 3].copy()
        mujoco.mj_step(model, data)
    now = data.qpos[q:q + 3]
    crossing = previous + (now - previous) * (previous[2] - radius) / (previous[2] - now[2])
    np.testing.assert_allclose(predicted, crossing[:2], atol=2e-3)
    # the same point predicted from any later free-flight state, also after the crossing (below ground)
    later = landing_point(torch.tensor(data.qpos[q:q + 3].copy()), torch.tensor(data.qvel[v:v + 3].copy()), 9.81, radius)
    np.testing.assert_allclose(later.numpy(), predicted, atol=2e-3)


def test_reset_puts_the_ball_on_the_moved_tee_reproducibly(arm7):
    env = TBallTask(arm7, num_envs=64, seed=3, tee_noise=0.01)
    first = env.reset()
    offset = first["ball_pos"] - torch.tensor(env._ball_home)
    assert offset.abs().max() <= 0.01 + 1e-12 and offset.abs().max() > 0.005  # uniform in the 1 cm box
    tee = torch.from_numpy(env._mocap_pos[:, env._tee_mocap].copy())
    torch.testing.assert_close(first["ball_pos"][:, :2], tee[:, :2])
    assert not first["success"].any() and first["distance"].abs().max() < 1e-9
    env.set_seed(3)
    torch.testing.assert_close(env.reset()["ball_pos"], first["ball_pos"])
    check_env_specs(TBallTask(arm7, num_envs=2, seed=0, horizon=5))
    qpos = env.scene_qpos(first["q"], first["ball_pos"])
    torch.testing.assert_close(qpos, torch.from_numpy(env._qpos.copy()))  # the reset state, ball at rest


def test_missed_swing_earns_no_distance_and_pays_effort_and_clearance(arm7):
    """Holding the start pose (gravity compensation) leaves the ball on the tee: zero distance, no success."""
    env = make_env("tball", robot=arm7, num_envs=2, seed=0, horizon=20)
    td = env.reset()
    rewards = []
    for _ in range(env.horizon):
        td["action"] = arm7.bias_forces(td["q"], td["qd"])
        td = env.step(td)["next"]
        rewards.append(td["reward"])
    assert not td["success"].any()
    assert td["distance"].abs().max() < 1e-3
    effort = env.c_u * ((arm7.bias_forces(td["q"], td["qd"]) / arm7.effort_limits.to(td["q"])) ** 2).sum(-1) * env.dt
    torch.testing.assert_close(-rewards[0][:, 0], effort, rtol=0.05, atol=0)  # step 1: effort only
    gap = torch.from_numpy(env._closest_gap)
    assert (gap > 0.3).all()  # the bat starts behind the robot, far from the ball
    torch.testing.assert_close(rewards[-1][:, 0], -env.c_miss * gap + rewards[-2][:, 0], rtol=0.05, atol=1e-6)


def test_imitation_hits_weakly_and_a_lowered_swing_succeeds(arm7):
    """The shipped demonstration passes a little high: lowering the shoulder pitch by 0.04 rad hits far (0.92 of 64 starts)."""
    from mpskills.control import ComputedTorqueController
    from mpskills.policies import DMPPolicy
    from mpskills.primitives import DMP

    demo = load_swing_demo()
    env = make_env("tball", robot=arm7, num_envs=64, seed=0, horizon=70)  # 0.7 s: through the contact
    controller = ComputedTorqueController(arm7, kp=400.0, kd=40.0)
    outcome = {}
    for name, pitch_offset in (("demo", 0.0), ("lowered", -0.04)):
        q = demo["q"].clone()
        q[:, 1] += pitch_offset
        dmp = DMP.from_demonstration(q, demo["dt"], n_basis=8)
        with torch.no_grad(), torch_threads(1):
            episodes = env.rollout(env.horizon, DMPPolicy(dmp, controller, env.dt, env.horizon),
                                   break_when_any_done=False)
        outcome[name] = episodes["next"][:, -1]
    assert outcome["demo"]["success"].float().mean() < 0.5
    assert outcome["lowered"]["success"].float().mean() >= 0.75
    landing_angle = torch.atan2(outcome["lowered"]["landing"][:, 1], outcome["lowered"]["landing"][:, 0] - 1.25)
    assert (landing_angle - math.pi / 2).abs().median() < math.radians(env.sector_deg)


def test_bad_arguments_are_rejected(arm7, tmp_path):
    with pytest.raises(ValueError, match="sector_deg"):
        TBallTask(arm7, sector_deg=0.0)
    with pytest.raises(ValueError, match="success_distance"):
        TBallTask(arm7, success_distance=-1.0)
    # NaN passed the old `x <= 0` / `x < 0` checks (a NaN tee_noise put every ball at NaN), weights were not checked
    for name, value in (("success_distance", math.nan), ("tee_noise", math.nan), ("tee_noise", math.inf),
                        ("c_u", -1.0), ("c_miss", math.nan), ("target_angle_deg", math.nan), ("sector_deg", math.nan)):
        with pytest.raises(ValueError, match=name):
            TBallTask(arm7, **{name: value})
    with pytest.raises(FileNotFoundError, match="scene"):
        build_tball_model(arm7, tmp_path / "missing.xml")
    with pytest.raises(FileNotFoundError, match="swing demonstration"):
        load_swing_demo(tmp_path / "missing.npz")
    demo = load_swing_demo()
    assert demo["q"].shape == (121, 7) and demo["dt"] == 0.01


def _scalars(logdir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    accumulator.Reload()
    return accumulator, {event.step: event.value for event in accumulator.Scalars(tag)}


@pytest.mark.parametrize("controller", ["analytic", "learned"])
def test_task_space_script_logs_checkpoints_and_resumes(tmp_path, controller):
    """`train/tball.py --space task` on a tiny budget: summary keys, the flange-path figure, the learned controller
    in the checkpoint, and a run cut after one iteration and resumed gives the uninterrupted curve."""
    from train import tball
    from train.common import load_checkpoint

    tiny = ["--space", "task", "--controller", controller, "--batch", "3", "--eval-episodes", "2", "--eval-every",
            "1", "--n-basis", "4", "--no-progress", "--checkpoint-every", "1", "--horizon", "8"]
    if controller == "learned":  # the analytic controller refuses the learned one's flags
        tiny += ["--osc-states", "512", "--osc-models", "1", "--osc-actions", "4", "--osc-pretrain", "2",
                 "--osc-memory", "2"]
    with torch_threads(1):
        full = tball.main(tiny + ["--episodes", "6", "--logdir", str(tmp_path / "full"), "--json"])
        tball.main(tiny + ["--episodes", "3", "--logdir", str(tmp_path / "cut"), "--video-every", "-1"])
        resumed = tball.main(tiny + ["--episodes", "6", "--resume", str(tmp_path / "cut"), "--video-every", "-1"])
    assert full["space"] == "task" and full["controller"] == controller and full["episodes"] == 6
    assert set(full["imitation_tracking"]) == {"position_error_m_before_contact", "rotation_error_rad_before_contact",
                                               "position_error_m", "rotation_error_rad"}
    assert resumed["success_rate"] == full["success_rate"] and resumed["tracking"] == full["tracking"]
    events, full_curve = _scalars(tmp_path / "full", "return/mean")
    assert _scalars(tmp_path / "cut", "return/mean")[1] == full_curve and sorted(full_curve) == [3, 6]  # x-axis: learning episodes
    assert "swing/flange_path" in events.Tags()["images"]
    checkpoint = load_checkpoint(tmp_path / "full")
    assert checkpoint["config"]["space"] == "task" and ("learned_osc" in checkpoint["state"]) == (controller == "learned")
    if controller == "learned":  # the resumed run refits on the same sample memory: the last 2 fits' states
        sizes = [len(batch["q"]) for batch in checkpoint["state"]["osc_memory"]["batches"]]
        assert len(sizes) == 2 and all(0 < size <= 512 for size in sizes)


def test_joint_space_run_uses_the_simulators_model_and_rejects_a_learned_controller(arm7):
    """The joint-space skill feeds computed torque MuJoCo's M, h of the arm with the bat (the bare arm's model
    misses the wrist reference by ~0.4 rad: see docs/experiments/tball.md)."""
    from train import tball

    args = tball.build_parser().parse_args([])
    args.n_basis = 8
    env = make_env("tball", robot=arm7, num_envs=2, horizon=5, dynamics_observations=True)
    skill = tball.Skill(args, arm7, env, load_swing_demo(), torch.Generator())
    assert skill.policy().in_keys == ["q", "qd", "time", "episode", "episode_key", "mass_matrix", "bias_forces"]
    with pytest.raises(SystemExit):
        tball.main(["--controller", "learned"])
