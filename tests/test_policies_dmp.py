"""Joint-space controllers against MuJoCo, and DMPPolicy's reference, exploration modes and determinism."""

import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.control import ComputedTorqueController, PDGravityController
from mpskills.policies import DMPPolicy, GaussianSearch
from mpskills.primitives import DMP
from mpskills.sim import ViaPointTask


def _mujoco_state(robot, q, qd, qacc=None):
    model = robot.mj_model
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = q.numpy(), qd.numpy()
    if qacc is None:
        mujoco.mj_forward(model, data)
    else:
        data.qacc[:] = qacc.numpy()
        mujoco.mj_inverse(model, data)
    return data


def test_computed_torque_is_mujoco_inverse_dynamics(arm7):
    """On the reference (zero error), u = M q''_d + h + D q' = MuJoCo's qfrc_inverse (which includes damping)."""
    gen = torch.Generator().manual_seed(0)
    q, qd, qdd = (torch.randn(7, generator=gen, dtype=torch.float64) for _ in range(3))
    controller = ComputedTorqueController(arm7, kp=50.0, kd=10.0)
    u = controller(q, qd, q, qd, qdd)
    data = _mujoco_state(arm7, q, qd, qdd)
    np.testing.assert_allclose(u.numpy(), data.qfrc_inverse, atol=1e-8, rtol=0)
    # with errors: the commanded acceleration is q''_d + Kp e + Kd e'
    u_err = controller(q, qd, q + 0.1, qd - 0.2, qdd)
    data = _mujoco_state(arm7, q, qd, qdd + 50.0 * 0.1 + 10.0 * -0.2)
    np.testing.assert_allclose(u_err.numpy(), data.qfrc_inverse, atol=1e-8, rtol=0)
    # the simulator's model passed in gives the same command
    full = np.zeros((7, 7))
    mujoco.mj_fullM(arm7.mj_model, data, full)
    u_sim = controller(q, qd, q + 0.1, qd - 0.2, qdd, mass_matrix=torch.from_numpy(full),
                     bias_forces=torch.from_numpy(data.qfrc_bias))
    torch.testing.assert_close(u_sim, u_err, atol=1e-8, rtol=0)


def test_pd_gravity_compensates_gravity(planar3):
    """At rest on the reference, u = g(q) = MuJoCo's qfrc_bias at zero velocity; batched over configurations."""
    q = torch.tensor([[0.3, -0.5, 1.0], [-1.0, 0.2, 0.4]], dtype=torch.float64)
    zero = torch.zeros_like(q)
    controller = PDGravityController.from_bandwidth(planar3, q[0], omega=12.0)
    u = controller(q, zero, q, zero)
    for i in range(2):
        np.testing.assert_allclose(u[i].numpy(), _mujoco_state(planar3, q[i], zero[i]).qfrc_bias, atol=1e-9)
    inertia = 1.0 / torch.linalg.inv(planar3.mass_matrix(q[0])).diagonal()  # each joint's, the others free
    torch.testing.assert_close(controller.kp, 144.0 * inertia)
    torch.testing.assert_close(controller.kd, 24.0 * inertia)
    with pytest.raises(ValueError, match="kp must be a scalar or"):
        PDGravityController(planar3, torch.ones(2), 1.0)
    with pytest.raises(ValueError, match="kd must be finite and >= 0"):
        PDGravityController(planar3, 1.0, -1.0)


def _dmp(env, n_basis=6, seed=0, scale=20.0, step=0.3):
    gen = torch.Generator().manual_seed(seed)
    weights = scale * torch.randn(env.n_dofs, n_basis, generator=gen, dtype=torch.float64)
    return DMP(env.n_dofs, n_basis, weights=weights, goal=env.q0 + step, y0=env.q0, tau=env.horizon * env.dt)


def test_deterministic_policy_tracks_its_dmp_reference(arm7):
    """The reference is the DMP's rollout from the measured start; computed torque tracks it closely."""
    env = ViaPointTask(arm7, num_envs=3, horizon=60, init_noise=0.05, seed=0, dynamics_observations=True)
    dmp = _dmp(env, scale=1.0, step=0.05)
    policy = DMPPolicy(dmp, ComputedTorqueController(arm7, kp=400.0, kd=40.0), env.dt, env.horizon, dynamics="sim")
    out = env.rollout(env.horizon, policy, break_when_any_done=False)
    assert (out["action"].abs() < arm7.effort_limits).all()  # no saturation: the linear error dynamics hold
    start = out["q"][:, 0]
    expected = dmp.rollout(env.horizon, env.dt, y0=start, yd0=torch.zeros_like(start)).pos
    torch.testing.assert_close(out["q_ref"], expected.detach())
    assert (out["q"] - out["q_ref"]).abs().max() < 0.02
    torch.testing.assert_close(out["theta"][:, 0], policy.mean_theta().expand(3, -1))


def test_episodic_exploration(planar3):
    env = ViaPointTask(planar3, num_envs=64, horizon=5, seed=0, dynamics_observations=True)
    dmp = _dmp(env, n_basis=4)
    mean = DMPPolicy(dmp, PDGravityController(planar3, 50.0, 5.0), env.dt, env.horizon).mean_theta()
    search = GaussianSearch(mean, 2.0)
    policy = DMPPolicy(dmp, PDGravityController(planar3, 50.0, 5.0), env.dt, env.horizon, search=search,
                       generator=torch.Generator().manual_seed(1), dynamics="sim")
    out = env.rollout(5, policy, break_when_any_done=False)
    theta = out["theta"]
    assert theta.shape == (64, 5, 12)
    assert (theta == theta[:, :1]).all()  # one draw per episode
    assert (theta[:, 0] - mean).std().item() == pytest.approx(2.0, rel=0.1)
    overrides = policy.unflatten(theta[:, 0])
    expected = dmp.rollout(5, env.dt, weights=overrides["weights"], y0=out["q"][:, 0], yd0=out["qd"][:, 0]).pos
    torch.testing.assert_close(out["q_ref"], expected.detach())
    second = env.rollout(5, policy, break_when_any_done=False)["theta"][:, 0]
    assert not torch.allclose(second, theta[:, 0])  # a new draw for the next episodes
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = env.rollout(5, policy, break_when_any_done=False)["theta"]
    torch.testing.assert_close(det, search.mean.detach().expand_as(det))


def test_per_step_coupling_exploration(planar3):
    env = ViaPointTask(planar3, num_envs=8, horizon=30, seed=0, dynamics_observations=True)
    dmp = _dmp(env)
    std = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    policy = DMPPolicy(dmp, PDGravityController(planar3, 50.0, 5.0), env.dt, env.horizon, coupling_std=std,
                       generator=torch.Generator().manual_seed(2), dynamics="sim")
    out = env.rollout(30, policy, break_when_any_done=False)
    coupling = out["coupling"]
    assert coupling.shape == (8, 30, 3)
    expected_lp = torch.distributions.Normal(0.0, std).log_prob(coupling).sum(-1)
    torch.testing.assert_close(out["coupling_log_prob"], expected_lp)
    torch.testing.assert_close(coupling.std(dim=(0, 1)), std, rtol=0.15, atol=0)
    expected = dmp.rollout(30, env.dt, y0=out["q"][:, 0], yd0=out["qd"][:, 0], coupling=coupling).pos
    torch.testing.assert_close(out["q_ref"], expected.detach())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = env.rollout(30, policy, break_when_any_done=False)
    assert (det["coupling"] == 0).all()
    torch.testing.assert_close(det["coupling_log_prob"], -(std.log() + 0.5 * math.log(2 * math.pi)).sum().expand(8, 30))


def test_sim_dynamics_gives_the_same_torques(planar3):
    """dynamics="sim" (MuJoCo's M, h from the env) and "robot" (torch model) command the same torques."""
    env = ViaPointTask(planar3, num_envs=4, horizon=8, init_noise=0.1, seed=3, dynamics_observations=True)
    dmp = _dmp(env)
    controller = ComputedTorqueController(planar3)
    robot_policy = DMPPolicy(dmp, controller, env.dt, env.horizon)
    sim_policy = DMPPolicy(dmp, controller, env.dt, env.horizon, dynamics="sim")
    assert sim_policy.in_keys == ["q", "qd", "time", "episode", "episode_key", "mass_matrix", "bias_forces"]
    out = env.rollout(8, sim_policy, break_when_any_done=False)
    for k in range(8):  # the policy runs one step of the N episodes at a time
        again = robot_policy(out[:, k].exclude("action", "q_ref", "theta"))
        torch.testing.assert_close(again["action"], out[:, k]["action"], atol=1e-8, rtol=0)
    with pytest.raises(ValueError, match="one step of N episodes"):
        robot_policy(out)


def test_seeded_policy_rollouts_are_reproducible(planar3):
    def run():
        env = ViaPointTask(planar3, num_envs=4, horizon=10, init_noise=0.1, seed=5, dynamics_observations=True)
        dmp = _dmp(env, n_basis=4)
        search = GaussianSearch(torch.zeros(12, dtype=torch.float64), 1.0)
        policy = DMPPolicy(dmp, PDGravityController(planar3, 50.0, 5.0), env.dt, env.horizon, search=search,
                           generator=torch.Generator().manual_seed(9), dynamics="sim")
        return env.rollout(10, policy, break_when_any_done=False)

    a, b = run(), run()
    for key in ("theta", "action", ("next", "q"), ("next", "reward")):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_policy_errors(planar3):
    env = ViaPointTask(planar3, num_envs=1, horizon=5)
    dmp = _dmp(env)
    controller = PDGravityController(planar3, 10.0, 1.0)
    with pytest.raises(ValueError, match="either search"):
        DMPPolicy(dmp, controller, env.dt, 5, search=GaussianSearch(torch.zeros(18), 1.0), coupling_std=1.0)
    with pytest.raises(ValueError, match="search must be over P = 18"):
        DMPPolicy(dmp, controller, env.dt, 5, search=GaussianSearch(torch.zeros(5), 1.0))
    with pytest.raises(ValueError, match="parameter_names"):
        DMPPolicy(dmp, controller, env.dt, 5, parameters=("tau",))
    with pytest.raises(ValueError, match="dynamics must be"):
        DMPPolicy(dmp, controller, env.dt, 5, dynamics="oracle")
    with pytest.raises(ValueError, match="theta: expected shape"):
        DMPPolicy(dmp, controller, env.dt, 5).unflatten(torch.zeros(3, 7))
    # refused when made, naming the argument (were errors at the first step about y0, q_ref or the coupling term)
    with pytest.raises(ValueError, match="dmp: expected n_dofs = the robot's 3, got a DMP of 2"):
        DMPPolicy(DMP(2, 4, goal=torch.ones(2)), controller, env.dt, 5)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="dt must be finite and > 0"):
            DMPPolicy(dmp, controller, bad, 5)
        with pytest.raises(ValueError, match="coupling_std must be finite and > 0"):
            DMPPolicy(dmp, controller, env.dt, 5, coupling_std=bad)
    with pytest.raises(ValueError, match=r"coupling_std: expected a scalar or \[3\]"):
        DMPPolicy(dmp, controller, env.dt, 5, coupling_std=[0.1, 0.2])
    both = DMPPolicy(dmp, controller, env.dt, 5, parameters=("weights", "goal"))
    parts = both.unflatten(both.mean_theta())
    torch.testing.assert_close(parts["weights"], dmp.weights.detach())
    torch.testing.assert_close(parts["goal"], dmp.goal.detach())


def test_direct_step_matches_tensordict_modules_path(planar3):
    """The policy's direct read/write of its keys gives what TensorDictModule's generic forward gives, step for step;
    its packed episode reference is the DMP's rollout of each episode."""
    import copy

    from tensordict.nn import TensorDictModule

    env = ViaPointTask(planar3, num_envs=4, horizon=6, init_noise=0.05, seed=0, dynamics_observations=True)
    dmp = _dmp(env, n_basis=4)
    policy = DMPPolicy(dmp, PDGravityController(planar3, 50.0, 5.0), env.dt, env.horizon, dynamics="sim",
                       search=GaussianSearch(torch.zeros(12), 0.5))
    twin = copy.deepcopy(policy)
    td = env.reset()
    for _ in range(env.horizon):
        ours, theirs = policy(td.clone()), TensorDictModule.forward(twin, td.clone())
        assert set(ours.keys()) == set(theirs.keys())
        for key in policy.out_keys:
            assert torch.equal(ours[key], theirs[key]), key
        td = env.step_and_maybe_reset(ours)[1]
    pos, vel, acc = policy.episode_reference
    theta = ours["theta"]
    expected = dmp.rollout(env.horizon, env.dt, weights=policy.unflatten(theta)["weights"], y0=pos[:, 0],
                           yd0=vel[:, 0])
    for got, want in zip((pos, vel, acc), expected):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)  # y0 read back from the rollout itself


def test_step_outputs_keep_their_episodes_theta(planar3):
    """Every step outputs the running episodes' theta tensor itself (no per-step copy): new episodes replace it, so
    a step kept from an earlier episode still holds that episode's draw (env.rollout keeps each step until it stacks)."""
    env = ViaPointTask(planar3, num_envs=3, horizon=2, seed=0, dynamics_observations=True)
    policy = DMPPolicy(_dmp(env, n_basis=4), PDGravityController(planar3, 50.0, 5.0), env.dt, env.horizon,
                       search=GaussianSearch(torch.zeros(12), 0.5))
    first = policy(env.reset())
    kept = first["theta"].clone()
    second = policy(env.step(first.clone())["next"])  # step 1 of the same episodes: the same tensor
    assert second["theta"] is first["theta"]
    restart = env.reset()
    restart["time"][1] = env.dt  # episodes 0 and 2 start anew, 1 runs on
    third = policy(restart)
    assert torch.equal(first["theta"], kept)  # untouched by the new draws
    assert torch.equal(third["theta"][1], kept[1]) and not torch.equal(third["theta"][[0, 2]], kept[[0, 2]])
