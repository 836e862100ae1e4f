"""A robot nobody tuned the library for (tests/data/arm7_custom.urdf): its model against MuJoCo's own quantities."""

import copy
import pickle
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from mpskills.robots import Robot
from mpskills.sim import make_env

DT = torch.float64
URDF = Path(__file__).parent / "data" / "arm7_custom.urdf"


@pytest.fixture(scope="module")
def robot():
    return Robot.load(URDF, ee_link="tcp")


def _states(robot, shape, seed=0):
    """Configurations inside the joint limits (+-3 rad where unlimited) and velocities up to 3 per second."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits.clamp(-3, 3).unbind(-1)
    q = lo + (hi - lo) * torch.rand(*shape, robot.n_dofs, generator=g, dtype=DT)
    return q, 3 * (2 * torch.rand(*shape, robot.n_dofs, generator=g, dtype=DT) - 1)


def _mujoco(robot, q, qd):
    """Per state (rows of [S, n]): ee position and rotation, J (mj_jacBody), J' q' (mj_jacDot), M (mj_fullM), qfrc_bias."""
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    body = model.body(robot.ee_link).id
    out = {key: [] for key in ("pos", "rot", "J", "Jdqd", "M", "h")}
    for qi, qdi in zip(q.numpy(), qd.numpy()):
        data.qpos[:], data.qvel[:] = qi, qdi
        mujoco.mj_forward(model, data)
        jac, jac_dot, mass = np.zeros((6, model.nv)), np.zeros((6, model.nv)), np.zeros((model.nv, model.nv))
        mujoco.mj_jacBody(model, data, jac[:3], jac[3:], body)
        mujoco.mj_jacDot(model, data, jac_dot[:3], jac_dot[3:], data.xpos[body], body)
        mujoco.mj_fullM(model, data, mass)
        for key, value in zip(out, (data.xpos[body], data.xmat[body].reshape(3, 3), jac, jac_dot @ qdi, mass,
                                    data.qfrc_bias)):
            out[key].append(value.copy())
    return {key: torch.as_tensor(np.stack(value)) for key, value in out.items()}


def test_kinematics_and_dynamics_match_mujoco_batched_in_float64_and_float32(robot):
    """Out-of-order links, a prismatic and a continuous joint, an <inertial> without <origin>, a massive mid-chain fixed
    link and an off-chain camera: FK, J, J' q', M and h of a [2, 8] batch agree with MuJoCo to 1e-10 in float64 and
    to 1e-5 (relative to each quantity's largest entry) in float32; the pytorch-kinematics chain gives the same J."""
    assert robot.joint_names == ["yaw", "pitch", "slide", "elbow", "roll1", "wpitch", "roll2"]
    q, qd = _states(robot, (2, 8))
    ref = _mujoco(robot, q.reshape(16, -1), qd.reshape(16, -1))
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        qq, qqd = q.to(dtype), qd.to(dtype)
        pos, rot = robot.forward_kinematics(qq)
        jac, jdqd = robot.jacobian_and_dot_qdot(qq, qqd)
        mass, bias = robot.mass_matrix_and_bias_forces(qq, qqd)
        for key, value in dict(pos=pos, rot=rot, J=jac, Jdqd=jdqd, M=mass, h=bias).items():
            assert value.dtype == dtype and value.shape[:2] == (2, 8)
            error = (value.reshape(ref[key].shape).double() - ref[key]).abs().max()
            assert error <= tol * ref[key].abs().max(), (key, dtype, float(error))
    pk_jac = robot.pk_chain().jacobian(q.reshape(16, -1))
    assert (pk_jac - ref["J"]).abs().max() <= 1e-12


def test_joint_limits_are_the_range_mujoco_enforces(robot):
    """A <limit> without lower/upper (roll1) leaves the joint unlimited in MuJoCo, as a continuous joint (roll2): both are
    +-inf, not NaN; the others are MuJoCo's range; the via-point env's default start is then finite."""
    model = robot.mj_model
    assert not model.jnt_limited[[4, 6]].any() and model.jnt_limited[[0, 1, 2, 3, 5]].all()
    expected = np.where(model.jnt_limited[:, None].astype(bool), model.jnt_range, [-np.inf, np.inf])
    np.testing.assert_array_equal(robot.joint_limits.numpy(), expected)
    assert robot.joint_limits[2].tolist() == [-0.05, 0.1]  # the prismatic joint's, in metres
    assert robot.effort_limits[6] == float("inf") and robot.effort_limits[:6].isfinite().all()
    assert torch.isfinite(make_env("via_point", robot=robot).q0).all()


@pytest.mark.parametrize("missing", ["mass", "inertia"])
def test_an_inertial_without_mass_or_inertia_is_refused_naming_the_link(tmp_path, missing):
    text = URDF.read_text()
    inertial = ('<inertial><mass value="0.3"/>\n    <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" '
                'izz="0.0005"/></inertial>')  # fore_cover's
    assert text.count(inertial) == 1
    element = {"mass": '<mass value="0.3"/>', "inertia": '<inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" '
                                                     'izz="0.0005"/>'}[missing]
    path = tmp_path / "broken.urdf"
    path.write_text(text.replace(inertial, inertial.replace(element, "")))
    with pytest.raises(ValueError, match=f"link 'fore_cover' has an <inertial> without <{missing}>"):
        Robot.load(path, ee_link="tcp")


def test_pickle_and_deepcopy_rebuild_the_custom_robot_from_its_path(robot):
    q, qd = _states(robot, (4,), seed=1)
    expected = (*robot.forward_kinematics(q), *robot.jacobian_and_dot_qdot(q, qd), *robot.mass_matrix_and_bias_forces(q, qd))
    for copied in (pickle.loads(pickle.dumps(robot)), copy.deepcopy(robot)):
        assert copied.description() == {"urdf": str(URDF.resolve()), "ee_link": "tcp", "kinematics": "native"}
        assert copied.mj_model is not robot.mj_model
        outputs = (*copied.forward_kinematics(q), *copied.jacobian_and_dot_qdot(q, qd),
                   *copied.mass_matrix_and_bias_forces(q, qd))
        assert all(torch.equal(a, b) for a, b in zip(outputs, expected))
