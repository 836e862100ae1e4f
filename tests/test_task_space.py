"""TaskSpaceDMPPolicy: task-space primitives executed by operational-space control through the shared skill path."""

import math

import pytest
import torch
from pytorch_kinematics.transforms import matrix_to_quaternion
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.control import LearnedOSC, OperationalSpaceController
from mpskills.learning import ENAC
from mpskills.policies import DMPPolicy, GaussianSearch, TaskSpaceDMPPolicy
from mpskills.policies.dmp_policy import _SkillExecution
from mpskills.primitives import DMP, PoseDMP
from mpskills.sim import ViaPointTask
from train.common import torch_threads

DT = torch.float64


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def _joint_path(env, amplitude, T):
    """A smooth joint path from ``env.q0`` (minimum jerk to ``q0 + amplitude``), ``[T, n_dofs]``."""
    s = torch.linspace(0, 1, T, dtype=DT)[:, None]
    return env.q0 + torch.as_tensor(amplitude, dtype=DT) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def _pose_dmp(robot, q, dt, n_basis=20):
    pos, rot = robot.forward_kinematics(q)
    return PoseDMP.from_demonstration(pos, matrix_to_quaternion(rot), dt, n_basis)


def _rotation_angle(quat, quat_ref):
    return 2 * (quat * quat_ref).sum(-1).abs().clamp(max=1.0).acos()


def test_pose_reference_is_tracked_on_arm7_and_starts_at_the_measured_pose(arm7):
    """Zero exploration: the executed flange pose follows the PoseDMP's reference (< 2 mm, < 0.015 rad; at the
    10 ms control period the errors scale as 1 / kp: 3.6 mm, 0.029 rad with kp = 400)."""
    env = ViaPointTask(arm7, num_envs=3, horizon=80, init_noise=0.02, seed=0, dynamics_observations=True)
    q = _joint_path(env, [0.4, -0.3, 0.3, 0.5, -0.4, 0.3, 0.5], 81)
    primitive = _pose_dmp(arm7, q, env.dt)
    osc = OperationalSpaceController(arm7, "inertia", "pose", kp=1600.0, null_space="posture", q_rest=env.q0)
    policy = TaskSpaceDMPPolicy(primitive, osc, env.dt, env.horizon, dynamics="sim")
    assert policy.out_keys == ["action", "theta", "x_ref", "quat_ref"]
    assert policy.in_keys == ["q", "qd", "time", "episode", "episode_key", "mass_matrix", "bias_forces"]
    out = env.rollout(env.horizon, policy, break_when_any_done=False)
    pos, rot = arm7.forward_kinematics(out["q"])
    torch.testing.assert_close(out["x_ref"][:, 0], pos[:, 0])  # the reference starts at each episode's start
    assert (out["ee_pos"] - out["x_ref"]).norm(dim=-1).max() < 2e-3
    assert _rotation_angle(matrix_to_quaternion(rot), out["quat_ref"]).max() < 1.5e-2
    start = -matrix_to_quaternion(rot[:, 0])  # either sign: the primitive takes its own y0's
    rest = torch.zeros_like(pos[:, 0])  # the episodes start at rest: the measured velocities are zero
    expected = primitive.rollout(env.horizon, env.dt, y0_pos=pos[:, 0], y0_quat=start, yd0_pos=rest, omega0=rest)
    torch.testing.assert_close(out["quat_ref"], expected.quat.detach(), atol=1e-9, rtol=0)
    torch.testing.assert_close(out["theta"][:, 0], primitive.get_parameters().expand(3, -1))


def test_position_reference_is_tracked_on_planar3_with_posture_path(planar3):
    """A 3-DoF position DMP on the planar arm (its y row is structurally zero: the damped inverse leaves it out),
    the null space tracking a joint path: ee within 1 mm of the reference (kp = 1600); the posture path enters the
    command."""
    env = ViaPointTask(planar3, num_envs=2, horizon=60, seed=0, dynamics_observations=True)
    q = _joint_path(env, [0.5, -0.6, 0.4], 61)
    pos = planar3.forward_kinematics(q)[0]
    dmp = DMP.from_demonstration(pos, env.dt, n_basis=20)
    osc = OperationalSpaceController(planar3, "inertia", "position", kp=1600.0, null_space="posture", q_rest=env.q0)
    posture = (q, torch.zeros_like(q), torch.zeros_like(q))
    policy = TaskSpaceDMPPolicy(dmp, osc, env.dt, env.horizon, dynamics="sim", posture=posture)
    out = env.rollout(env.horizon, policy, break_when_any_done=False)
    assert (out["ee_pos"] - out["x_ref"]).norm(dim=-1).max() < 1e-3
    fixed = TaskSpaceDMPPolicy(dmp, osc, env.dt, env.horizon, dynamics="sim")
    step = out[:, 30].exclude("action", "x_ref", "theta")
    with torch.no_grad():
        fixed(out[:, 0].exclude("action", "x_ref", "theta"))  # start its episodes
        u_fixed = fixed(step.clone())["action"]
    assert (u_fixed - out[:, 30]["action"]).abs().max() > 1e-3


def test_episodic_and_per_step_exploration_share_the_joint_policys_code_path(planar3):
    env = ViaPointTask(planar3, num_envs=32, horizon=10, seed=1, dynamics_observations=True)
    q = _joint_path(env, [0.3, -0.3, 0.3], 11)
    dmp = DMP.from_demonstration(planar3.forward_kinematics(q)[0], env.dt, n_basis=5)
    osc = OperationalSpaceController(planar3, "inertia", "position")
    search = GaussianSearch(dmp.get_parameters(), 0.5)
    policy = TaskSpaceDMPPolicy(dmp, osc, env.dt, env.horizon, search=search, dynamics="sim",
                                generator=torch.Generator().manual_seed(3))
    joint = DMPPolicy(DMP(3, 5, goal=env.q0), osc, env.dt, env.horizon)
    assert type(policy.module) is type(joint.module) is _SkillExecution
    out = env.rollout(env.horizon, policy, break_when_any_done=False)
    theta = out["theta"]
    assert theta.shape == (32, 10, 15) and (theta == theta[:, :1]).all()
    assert (theta[:, 0] - search.mean).std().item() == pytest.approx(0.5, rel=0.15)
    start = planar3.forward_kinematics(out["q"][:, 0])[0]
    expected = dmp.rollout(env.horizon, env.dt, **dmp.unflatten(theta[:, 0]), y0=start, yd0=torch.zeros_like(start))
    torch.testing.assert_close(out["x_ref"], expected.pos.detach())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = env.rollout(env.horizon, policy, break_when_any_done=False)["theta"]
    torch.testing.assert_close(det, search.mean.detach().expand_as(det))
    # per-step: noise on the primitive's coupling term, [N, 3]
    noisy = TaskSpaceDMPPolicy(dmp, osc, env.dt, env.horizon, coupling_std=2.0, dynamics="sim",
                               generator=torch.Generator().manual_seed(4))
    out = env.rollout(env.horizon, noisy, break_when_any_done=False)
    assert out["coupling"].shape == (32, 10, 3)
    torch.testing.assert_close(out["coupling_log_prob"], torch.distributions.Normal(0.0, 2.0).log_prob(
        out["coupling"]).sum(-1))
    start = planar3.forward_kinematics(out["q"][:, 0])[0]
    expected = dmp.rollout(env.horizon, env.dt, y0=start, yd0=torch.zeros_like(start), coupling=out["coupling"])
    torch.testing.assert_close(out["x_ref"], expected.pos.detach())


def test_a_batch_runs_as_its_episodes_alone(arm7):
    """Three deterministic episodes from three starts in one batch equal each started alone (to 1e-9)."""
    env = ViaPointTask(arm7, num_envs=3, horizon=25, init_noise=0.05, seed=2, dynamics_observations=True)
    q = _joint_path(env, [0.3, 0.2, -0.2, 0.3, 0.2, -0.3, 0.2], 26)
    primitive = _pose_dmp(arm7, q, env.dt, n_basis=10)
    osc = OperationalSpaceController(arm7, "inertia", "pose", null_space="posture", q_rest=env.q0)
    batch = env.rollout(env.horizon, TaskSpaceDMPPolicy(primitive, osc, env.dt, env.horizon, dynamics="sim"),
                        break_when_any_done=False)
    for i in range(3):
        alone_env = ViaPointTask(arm7, num_envs=1, horizon=25, q0=batch["q"][i, 0], dynamics_observations=True)
        alone = alone_env.rollout(env.horizon, TaskSpaceDMPPolicy(primitive, osc, env.dt, env.horizon, dynamics="sim"),
                                  break_when_any_done=False)
        torch.testing.assert_close(alone["next", "q"][0], batch["next", "q"][i], atol=1e-9, rtol=0)


def test_enac_improves_a_task_space_reach(planar3):
    """ask/tell: eNAC on the goal of a position DMP 6 cm off the task's goal cuts the reach cost five-fold."""
    env = ViaPointTask(planar3, num_envs=40, horizon=50, seed=0, c_u=0.0, c_p=0.0, dynamics_observations=True)
    start = planar3.forward_kinematics(env.q0)[0]
    dmp = DMP(3, 4, goal=env.goal.to(DT) + torch.tensor([0.06, 0.0, -0.06], dtype=DT), y0=start,
              tau=0.5 * env.horizon * env.dt, dtype=DT)
    dmp.parameter_names = ("goal",)
    osc = OperationalSpaceController(planar3, "inertia", "position", null_space="posture", q_rest=env.q0)
    search = GaussianSearch(dmp.get_parameters(), torch.full((3,), 0.02, dtype=DT))
    policy = TaskSpaceDMPPolicy(dmp, osc, env.dt, env.horizon, search=search, dynamics="sim",
                                generator=torch.Generator().manual_seed(0))
    learner = ENAC(search, kl_bound=0.5)

    def cost():
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            return -env.rollout(env.horizon, policy, break_when_any_done=False)["next", "reward"].sum((1, 2)).mean()

    before = cost()
    for _ in range(6):
        with torch.no_grad():
            episodes = env.rollout(env.horizon, policy, break_when_any_done=False)
        learner.tell(episodes["theta"][:, 0], episodes["next", "reward"].sum((1, 2)))
    assert cost() < 0.2 * before


def test_learned_controller_runs_the_skill_and_errors_are_named(planar3, arm7):
    env = ViaPointTask(planar3, num_envs=2, horizon=5, seed=0)
    dmp = DMP(3, 4, goal=planar3.forward_kinematics(env.q0)[0], y0=planar3.forward_kinematics(env.q0)[0], dtype=DT)
    osc = OperationalSpaceController(planar3, "inertia", "position", null_space="posture", q_rest=env.q0)
    learned = LearnedOSC(osc, env.q0[None], posture_input=True)
    posture = (env.q0.expand(5, 3),) * 3
    out = env.rollout(5, TaskSpaceDMPPolicy(dmp, learned, env.dt, 5, posture=posture), break_when_any_done=False)
    assert torch.isfinite(out["action"]).all()  # an untrained LearnedOSC commands its mean (zero) torques
    assert out["action"].abs().max() == 0
    with pytest.raises(ValueError, match="dynamics='sim'"):
        TaskSpaceDMPPolicy(dmp, learned, env.dt, 5, dynamics="sim")
    with pytest.raises(ValueError, match="posture: needs"):
        TaskSpaceDMPPolicy(dmp, LearnedOSC(osc, env.q0[None]), env.dt, 5, posture=posture)
    with pytest.raises(ValueError, match="posture: expected a joint path"):
        TaskSpaceDMPPolicy(dmp, osc, env.dt, 5, posture=(env.q0,) * 3)
    with pytest.raises(ValueError, match="needs a PoseDMP"):
        TaskSpaceDMPPolicy(dmp, OperationalSpaceController(arm7, task="pose"), env.dt, 5)
    with pytest.raises(ValueError, match="3-DoF position DMP"):
        TaskSpaceDMPPolicy(DMP(2, 4), osc, env.dt, 5)
    with pytest.raises(ValueError, match="selects"):
        TaskSpaceDMPPolicy(dmp, OperationalSpaceController(planar3, axes=(0, 2)), env.dt, 5)
    with pytest.raises(ValueError, match="controller: expected an OperationalSpaceController"):
        TaskSpaceDMPPolicy(dmp, torch.nn.Linear(3, 3), env.dt, 5)
    assert math.isfinite(float(out["x_ref"].sum()))
