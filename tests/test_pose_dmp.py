"""Pose DMP: one canonical phase for position and orientation (tau overrides and temporal scaling included),
reproduction of a pose demonstration side by side with movement_primitives' CartesianDMP, the flat parameters,
batching and error paths."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mpskills.primitives import DMP, PoseDMP, PoseTrajectory, QuaternionDMP

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_quaternion_dmp import _angle, _demo  # noqa: E402

F64 = torch.float64


def _pose_demo(n_steps=101, batch=(), seed=None):
    quat, dt = _demo(n_steps, batch=batch, seed=seed)
    t = torch.arange(n_steps, dtype=F64) * dt
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    pos = torch.stack([0.4 * s, 0.1 * torch.sin(torch.pi * t), 0.3 - 0.2 * s], -1) + torch.zeros(*batch, 1, 1, dtype=F64)
    return pos, quat, dt


def test_one_phase_drives_both_parts():
    pos, quat, dt = _pose_demo()
    pose = PoseDMP.from_demonstration(pos, quat, dt, 20)
    t = torch.linspace(0, 2, 50, dtype=F64)
    for tau in (None, 0.7):
        torch.testing.assert_close(pose.phase(t, tau), pose.orientation.phase(t, tau), rtol=0, atol=0)
        torch.testing.assert_close(pose.position.phase(t, tau), pose.orientation.phase(t, tau), rtol=0, atol=0)
        # each part of a pose rollout is that part rolled out alone with the same tau
        traj = pose.rollout(150, dt, tau=tau)
        alone_pos = pose.position.rollout(150, dt, tau=tau)
        alone_rot = pose.orientation.rollout(150, dt, tau=tau)
        for a, b in zip(traj, (*alone_pos, *alone_rot)):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    pose.tau = 2.0
    assert float(pose.position.tau) == float(pose.orientation.tau) == 2.0


def test_temporal_scaling_moves_both_parts_at_half_speed():
    pos, quat, dt = _pose_demo(n_steps=501)
    pose = PoseDMP.from_demonstration(pos, quat, dt, 30)
    normal = pose.rollout(501, dt)
    tau = 2 * float(pose.tau)
    slow = pose.rollout(1001, dt, tau=tau, yd0_pos=pose.position.yd0 / 2, omega0=pose.orientation.omega0 / 2)
    assert float((slow.pos[::2] - normal.pos).abs().max()) <= 1e-3
    assert float(_angle(slow.quat[::2], normal.quat).max()) <= 1e-3


def test_reproduction_no_worse_than_movement_primitives():
    pos, quat, dt = _pose_demo()
    pose = PoseDMP.from_demonstration(pos, quat, dt, 30)
    traj = pose.rollout(pos.shape[0], dt)
    assert isinstance(traj, PoseTrajectory) and traj.quat.shape == (101, 4) and traj.omega_dot.shape == (101, 3)
    ours = float((traj.pos - pos).norm(dim=-1).max()), float(_angle(traj.quat, quat).max())
    assert ours[0] <= 1e-3 and ours[1] <= 1e-2
    mp = pytest.importorskip("movement_primitives.dmp")
    t = np.arange(pos.shape[0]) * dt
    peer = mp.CartesianDMP(execution_time=float(t[-1]), dt=dt, n_weights_per_dim=30)
    peer.imitate(t, torch.cat([pos, quat], -1).numpy())
    _, y = peer.open_loop()
    y = torch.as_tensor(y)
    theirs = float((y[:, :3] - pos).norm(dim=-1).max()), float(_angle(y[:, 3:], quat).max())
    assert ours[0] <= theirs[0] and ours[1] <= theirs[1], (ours, theirs)


def test_flat_parameters_cover_both_parts():
    pos, quat, dt = _pose_demo(batch=(2,), seed=5)
    pose = PoseDMP.from_demonstration(pos[0], quat[0], dt, 6)
    assert pose.parameter_names == ("weights",) and pose.n_parameters == 36
    pose.parameter_names = ("weights", "goal")
    theta = pose.get_parameters()
    assert theta.shape == (42,)
    torch.testing.assert_close(theta[:36], torch.cat([pose.position.weights, pose.orientation.weights], 0).detach().reshape(-1))
    torch.testing.assert_close(theta[36:39], pose.position.goal.detach())
    overrides = pose.unflatten(theta.expand(3, -1))
    assert set(overrides) == {"weights", "goal_pos", "goal_quat"} and overrides["goal_quat"].shape == (3, 4)
    batched = pose.rollout(60, dt, **overrides)
    for a, b in zip(batched, pose.rollout(60, dt)):
        torch.testing.assert_close(a, b.expand_as(a), rtol=0, atol=1e-12)
    new = theta + 0.1 * torch.randn(42, generator=torch.Generator().manual_seed(6), dtype=F64)
    pose.set_parameters(new)
    torch.testing.assert_close(pose.get_parameters(), new, rtol=0, atol=1e-12)


def test_batch_of_poses_equals_one_at_a_time():
    pos, quat, dt = _pose_demo(batch=(3,), seed=7)
    pose = PoseDMP.from_demonstration(pos, quat, dt, 10)
    assert pose.batch_shape == (3,) and pose.weights.shape == (3, 6, 10)
    traj = pose.rollout(80, dt)
    for i in range(3):
        for a, b in zip(traj, PoseDMP.from_demonstration(pos[i], quat[i], dt, 10).rollout(80, dt)):
            torch.testing.assert_close(a[i], b, rtol=0, atol=1e-9)


def test_parts_are_the_primitives_and_bad_arguments_raise():
    pose = PoseDMP(5, dtype=F64)
    assert isinstance(pose.position, DMP) and isinstance(pose.orientation, QuaternionDMP)
    with pytest.raises(ValueError, match=r"weights: expected shape \[\*batch, 6, 5\]"):
        pose.rollout(10, 0.01, weights=torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r"coupling: expected shape \[\*batch, 10, 6\]"):
        pose.rollout(10, 0.01, coupling=torch.zeros(10, 3))
    with pytest.raises(ValueError, match="goal_quat: expected finite unit quaternions"):
        pose.rollout(10, 0.01, goal_quat=torch.zeros(4))
    with pytest.raises(ValueError, match="goal_pos: expected finite"):
        pose.rollout(10, 0.01, goal_pos=torch.tensor([float("nan"), 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"y0_pos: expected shape \[\*batch, 3\]"):
        pose.rollout(10, 0.01, y0_pos=torch.zeros(4))
    with pytest.raises(ValueError, match="quat: expected the positions' 20 samples"):
        PoseDMP.from_demonstration(torch.zeros(20, 3), torch.ones(19, 4) / 2, 0.01, 5)
    with pytest.raises(ValueError, match="n_basis"):
        PoseDMP(2.5)
