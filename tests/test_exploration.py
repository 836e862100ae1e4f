"""rollout_sensitivity_std: one std of each flat parameter moves the primitive's rollout by the requested scale."""

import pytest
import torch

from mpskills.policies import rollout_sensitivity_std, steady_state_std
from mpskills.primitives import DMP, PoseDMP


def _peak_change(primitive, theta, n_steps, dt, rotation_scale=None, scale=1.0):
    base = primitive.rollout(n_steps, dt, **primitive.unflatten(theta))
    changes = []
    for i, std in enumerate(rollout_sensitivity_std(primitive, n_steps, dt, scale, rotation_scale)):
        moved = theta.clone()
        moved[i] += std
        out = primitive.rollout(n_steps, dt, **primitive.unflatten(moved))
        squared = (out.pos - base.pos).square().sum(-1) / scale**2
        if hasattr(out, "quat"):
            squared = squared + (2 * (out.quat - base.quat)).square().sum(-1) / (rotation_scale or scale) ** 2
        changes.append(squared.sqrt().amax())
    return torch.stack(changes)


def test_dmp_each_std_moves_the_path_by_the_scale_exactly():
    g = torch.Generator().manual_seed(0)
    dmp = DMP(2, 6, weights=50 * torch.randn(2, 6, generator=g, dtype=torch.float64), goal=[0.3, -0.01],
              y0=[0.0, 0.0], tau=0.5, dtype=torch.float64)
    dmp.parameter_names = ("weights", "goal")
    with torch.no_grad():
        peak = _peak_change(dmp, dmp.get_parameters(), 60, 0.01, scale=0.02)
    # the rollout is affine in weights and goal: one std changes the path by exactly `scale` at its peak
    torch.testing.assert_close(peak, torch.full_like(peak, 1.0), rtol=1e-6, atol=0)


def test_pose_dmp_combines_position_and_rotation_scales():
    t = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None]
    pos = torch.cat([0.3 * t, 0.1 * t**2, 0.05 * torch.sin(3 * t)], -1)
    angle = 0.8 * t[:, 0]
    quat = torch.stack([torch.cos(angle / 2), torch.zeros_like(angle), torch.sin(angle / 2), torch.zeros_like(angle)], -1)
    pose = PoseDMP.from_demonstration(pos, quat, 0.02, 5)
    with torch.no_grad():
        peak = _peak_change(pose, pose.get_parameters(), 50, 0.02, rotation_scale=0.05, scale=0.01)
    # the orientation is not affine in its weights: the rule is first order, measured within 3.5 % at one std
    torch.testing.assert_close(peak, torch.full_like(peak, 1.0), rtol=5e-2, atol=0)


def test_a_goal_rotation_is_scaled_by_its_own_derivative():
    """With the goal explored, each std is `1 / max_t |d y_t / d theta_i|` (scaled), the derivative taken exactly by
    autograd: the goal rotation vector's too, though the weights are large (was: stepped by 1e-3 x the largest
    weight, here ~820 rad, its std came out up to ~500x too large)."""
    t = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None]
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    pos = torch.cat([0.3 * s, 0.1 * s**2, 0.05 * torch.sin(3 * t)], -1)
    half = torch.cat([1.2 * s, -0.4 * s, 0.3 * torch.sin(6 * t)], -1) / 2
    quat = torch.cat([torch.cos(half.norm(dim=-1, keepdim=True)), torch.sinc(half.norm(dim=-1, keepdim=True) / torch.pi) * half], -1)
    pose = PoseDMP.from_demonstration(pos, quat, 0.02, 5)
    pose.parameter_names = ("weights", "goal")

    def path(theta):  # pos / scale and 2 quat / rotation_scale, [T, 7]
        out = pose.rollout(50, 0.02, **pose.unflatten(theta))
        return torch.cat([out.pos / 0.01, 2 * out.quat / 0.05], -1)

    theta = pose.get_parameters()
    exact = []
    for i in range(theta.shape[0] - 6, theta.shape[0]):  # the goal: position, then rotation
        tangent = torch.zeros_like(theta)
        tangent[i] = 1.0
        derivative = torch.autograd.functional.jvp(path, theta, tangent)[1]  # d path / d theta_i: [T, 7]
        exact.append(1 / derivative.norm(dim=-1).amax())
    std = rollout_sensitivity_std(pose, 50, 0.02, 0.01, 0.05)
    torch.testing.assert_close(std[-6:], torch.stack(exact), rtol=1e-3, atol=0)


@pytest.mark.parametrize("kwargs, name", [({"scale": 0.0}, "scale"), ({"scale": float("nan")}, "scale"),
                                          ({"n_steps": 2.5}, "n_steps"), ({"dt": -1.0}, "dt"),
                                          ({"rotation_scale": 0.0}, "rotation_scale")])
def test_bad_arguments_name_themselves(kwargs, name):
    dmp = DMP(1, 4, goal=[1.0], y0=[0.0])
    args = {"n_steps": 10, "dt": 0.01, "scale": 0.1, **kwargs}
    with pytest.raises(ValueError, match=name):
        rollout_sensitivity_std(dmp, **args)


def test_steady_state_std_refuses_dofs_whose_weights_do_nothing():
    """A scaled DoF whose goal is set to its start has no forcing: refused, naming it (was an inf std)."""
    dmp = DMP(2, 4, goal=[0.5, -2.0], y0=[0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(steady_state_std(dmp, 0.1), (0.1 * 25 * 6.25 / torch.tensor([0.5, 2.0], dtype=torch.float64)
                                                            ).repeat_interleave(4))
    dmp.parameter_names = ("goal",)
    dmp.set_parameters(torch.tensor([0.5, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"dmp: DoFs \[1\] are amplitude-scaled and have goal == y0"):
        steady_state_std(dmp, 0.1)
