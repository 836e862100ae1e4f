"""rollout_sensitivity_std: one std of each flat parameter moves the primitive's rollout by the requested scale."""

import pytest
import torch

from mpskills.policies import rollout_sensitivity_std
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


@pytest.mark.parametrize("kwargs, name", [({"scale": 0.0}, "scale"), ({"scale": float("nan")}, "scale"),
                                          ({"n_steps": 2.5}, "n_steps"), ({"dt": -1.0}, "dt"),
                                          ({"rotation_scale": 0.0}, "rotation_scale")])
def test_bad_arguments_name_themselves(kwargs, name):
    dmp = DMP(1, 4, goal=[1.0], y0=[0.0])
    args = {"n_steps": 10, "dt": 0.01, "scale": 0.1, **kwargs}
    with pytest.raises(ValueError, match=name):
        rollout_sensitivity_std(dmp, **args)
