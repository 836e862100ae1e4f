"""Robot models: torch kinematics/dynamics against MuJoCo's C functions, yourdfpy, finite differences, gradcheck."""

import copy
import functools
import importlib.metadata
import pickle
import sys

import mujoco
import numpy as np
import pytest
import torch

from mpskills.robots import ROBOT_NAMES, URDF_DIR, Robot, robot as robot_module, urdf_dir

DT = torch.float64
N_STATES = 16


@functools.lru_cache
def _robot(name):
    return Robot.load(name)


def _states(robot, n=N_STATES, seed=0):
    """Configurations uniformly inside the joint limits (+-4 rad where unlimited) and velocities up to the velocity
    limits (4 rad/s where unlimited), float64."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits.clamp(-4, 4).unbind(-1)
    q = lo + (hi - lo) * torch.rand(n, robot.n_dofs, generator=g, dtype=DT)
    qd = robot.velocity_limits.clamp(max=4) * (2 * torch.rand(n, robot.n_dofs, generator=g, dtype=DT) - 1)
    return q, qd


def _mujoco_reference(robot, q, qd):
    """Per state, from one MjData: J (mj_jacBody), J' (mj_jacDot), M (mj_fullM), qfrc_bias, ee pose; contacts off."""
    model = robot.mj_model
    data = mujoco.MjData(model)
    saved = model.opt.disableflags
    model.opt.disableflags = saved | mujoco.mjtDisableBit.mjDSBL_CONTACT
    body = model.body(robot.ee_link).id
    out = {key: [] for key in ("J", "Jdot", "M", "bias", "pos", "rot")}
    try:
        for qi, qdi in zip(q.numpy(), qd.numpy()):
            data.qpos[:], data.qvel[:] = qi, qdi
            mujoco.mj_forward(model, data)
            jac, jac_dot, mass = np.zeros((6, model.nv)), np.zeros((6, model.nv)), np.zeros((model.nv, model.nv))
            mujoco.mj_jacBody(model, data, jac[:3], jac[3:], body)
            mujoco.mj_jacDot(model, data, jac_dot[:3], jac_dot[3:], data.xpos[body], body)
            mujoco.mj_fullM(model, data, mass)
            for key, value in zip(out, (jac, jac_dot, mass, data.qfrc_bias.copy(), data.xpos[body].copy(),
                                        data.xmat[body].reshape(3, 3).copy())):
                out[key].append(value)
    finally:
        model.opt.disableflags = saved
    return {key: torch.as_tensor(np.stack(value)) for key, value in out.items()}


@pytest.fixture(scope="module", params=ROBOT_NAMES)
def case(request):
    robot = _robot(request.param)
    q, qd = _states(robot)
    return robot, q, qd, _mujoco_reference(robot, q, qd)


def _relative(a, b):
    return ((a - b).norm(dim=-1) / b.norm(dim=-1).clamp_min(1e-12)).max().item()


# ------------------------------------------------------------------------- against MuJoCo
def test_jacobian_matches_mj_jacBody(case):
    robot, q, _, ref = case
    assert (robot.jacobian(q) - ref["J"]).abs().max() <= 1e-9


def test_jacobian_dot_qdot_matches_mj_jacDot_and_central_difference(case):
    robot, q, qd, ref = case
    jac, jdqd = robot.jacobian_and_dot_qdot(q, qd)
    assert _relative(jdqd, (ref["Jdot"] @ qd.unsqueeze(-1)).squeeze(-1)) <= 1e-9
    eps = 1e-5  # central difference of J along q', error O(eps^2)
    jac_dot_fd = (robot.jacobian(q + eps * qd) - robot.jacobian(q - eps * qd)) / (2 * eps)
    assert _relative(jdqd, (jac_dot_fd @ qd.unsqueeze(-1)).squeeze(-1)) <= 1e-6
    assert torch.equal(robot.jacobian_dot_qdot(q, qd), jdqd)
    assert torch.allclose(jac, robot.jacobian(q), atol=1e-14, rtol=0)


def test_kinematics_match_pytorch_kinematics(case):
    """Same chain through pytorch-kinematics: its FK, its Jacobian, and J' q' by forward-mode autodiff of it."""
    robot, q, qd, _ = case
    chain = robot.pk_chain(DT)
    pose = chain.forward_kinematics(q).get_matrix()
    pos, rot = robot.forward_kinematics(q)
    assert (pos - pose[:, :3, 3]).abs().max() <= 1e-12 and (rot - pose[:, :3, :3]).abs().max() <= 1e-12
    jac, jac_dot = torch.func.jvp(chain.jacobian, (q,), (qd,))
    ours, ours_dot = robot.jacobian_and_dot_qdot(q, qd)
    assert (ours - jac).abs().max() <= 1e-12
    assert _relative(ours_dot, (jac_dot @ qd.unsqueeze(-1)).squeeze(-1)) <= 1e-10


def test_mass_matrix_and_bias_forces_match_mujoco(case):
    robot, q, qd, ref = case
    mass, bias = robot.mass_matrix_and_bias_forces(q, qd)
    assert (mass - ref["M"]).abs().max() <= 1e-9
    assert (bias - ref["bias"]).abs().max() <= 1e-9
    assert torch.equal(robot.mass_matrix(q), mass)
    assert torch.allclose(robot.bias_forces(q, qd), bias, atol=1e-12, rtol=0)


def test_mass_matrix_is_symmetric_positive_definite(case):
    robot, q, _, _ = case
    mass = robot.mass_matrix(q)
    assert torch.equal(mass, mass.transpose(-1, -2))
    assert torch.linalg.eigvalsh(mass).min() > 1e-6


def test_forward_kinematics_matches_mujoco_and_yourdfpy(case):
    robot, q, _, ref = case
    pos, rot = robot.forward_kinematics(q)
    assert (pos - ref["pos"]).abs().max() <= 1e-12 and (rot - ref["rot"]).abs().max() <= 1e-12
    urdf = robot.urdf
    for qi, pi, ri in zip(q.numpy(), pos.numpy(), rot.numpy()):
        urdf.update_cfg(qi)
        pose = urdf.get_transform(robot.ee_link, urdf.base_link)
        np.testing.assert_allclose(pose[:3, 3], pi, atol=1e-12)
        np.testing.assert_allclose(pose[:3, :3], ri, atol=1e-12)


def test_forward_and_inverse_dynamics_match_mujoco_qacc(case):
    """M qacc = u + qfrc_passive - qfrc_bias in MuJoCo (contacts and joint limits off) vs forward_dynamics."""
    robot, q, qd, _ = case
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    u = torch.randn(q.shape, generator=torch.Generator().manual_seed(1), dtype=DT) * robot.effort_limits.to(DT) / 4
    saved = model.opt.disableflags
    model.opt.disableflags = saved | mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_LIMIT
    qacc, passive = [], []
    try:
        for qi, qdi, ui in zip(q.numpy(), qd.numpy(), u.numpy()):
            data.qpos[:], data.qvel[:], data.qfrc_applied[:] = qi, qdi, ui
            mujoco.mj_forward(model, data)
            qacc.append(data.qacc.copy())
            passive.append(data.qfrc_passive.copy())
    finally:
        model.opt.disableflags = saved
    qacc, passive = torch.as_tensor(np.stack(qacc)), torch.as_tensor(np.stack(passive))
    torch.testing.assert_close(passive, -robot.joint_damping.to(DT) * qd, atol=1e-12, rtol=0)
    torch.testing.assert_close(robot.forward_dynamics(q, qd, u + passive), qacc, atol=1e-8, rtol=1e-9)
    torch.testing.assert_close(robot.inverse_dynamics(q, qd, qacc), u + passive, atol=1e-8, rtol=1e-9)


# ------------------------------------------------------------------------- the compiled MuJoCo model
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_mujoco_model_keeps_the_urdf_frames_and_inertials(name):
    robot = _robot(name)
    model, urdf = robot.mj_model, robot.urdf
    assert model.nu == 0 and np.all(model.dof_armature == 0) and np.all(model.dof_frictionloss == 0)
    np.testing.assert_allclose(model.dof_damping, robot.joint_damping.numpy(), rtol=1e-6)
    np.testing.assert_allclose(model.jnt_range, robot.joint_limits.numpy(), rtol=1e-6)
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -9.81])
    for joint in urdf.robot.joints:
        body = model.body(joint.child)
        assert model.body(body.parentid[0]).name == joint.parent
        np.testing.assert_allclose(body.pos, joint.origin[:3, 3], atol=1e-12)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, body.quat)
        np.testing.assert_allclose(rot.reshape(3, 3), joint.origin[:3, :3], atol=1e-12)
        inertial = urdf.link_map[joint.child].inertial
        if inertial is None:
            assert body.mass[0] == 0
            continue
        # no "inertia from geometry": the URDF's mass, COM and principal inertias are what MuJoCo uses
        assert body.mass[0] == pytest.approx(inertial.mass, rel=1e-12)
        np.testing.assert_allclose(body.ipos, inertial.origin[:3, 3], atol=1e-12)
        np.testing.assert_allclose(np.sort(body.inertia), np.linalg.eigvalsh(inertial.inertia), rtol=1e-9)


def test_shipped_robot_properties():
    planar, arm = _robot("planar3"), _robot("arm7")
    assert (planar.n_dofs, arm.n_dofs) == (3, 7) and planar.ee_link == arm.ee_link == "ee_link"
    assert 15 <= float(arm.constants()[1].mass.sum()) <= 25
    # planar3 moves in the x-z plane: y of the end effector stays 0, and q = 0 stretches it along +x
    q = torch.randn(32, 3, dtype=DT)
    assert planar.forward_kinematics(q)[0][:, 1].abs().max() < 1e-12
    torch.testing.assert_close(planar.forward_kinematics(torch.zeros(3, dtype=DT))[0],
                               torch.tensor([1.05, 0.0, 0.0], dtype=DT))
    lifted = planar.forward_kinematics(torch.tensor([0.3, 0.0, 0.0], dtype=DT))[0]
    torch.testing.assert_close(lifted, 1.05 * torch.tensor([np.cos(0.3), 0.0, np.sin(0.3)], dtype=DT))
    # arm7 stands on its pedestal: at q = 0 the flange is straight above the shoulder (z = 1.0 m)
    torch.testing.assert_close(arm.forward_kinematics(torch.zeros(7, dtype=DT))[0],
                               torch.tensor([0.0, 0.0, 1.0 + 0.4 + 0.39 + 0.078 + 0.05], dtype=DT))
    for robot in (planar, arm):
        assert robot.joint_limits.shape == (robot.n_dofs, 2) and (robot.joint_limits[:, 0] < robot.joint_limits[:, 1]).all()
        assert (robot.effort_limits > 0).all() and (robot.velocity_limits > 0).all() and (robot.joint_damping > 0).all()
        assert robot.urdf_path.is_file() and Robot.load(robot.urdf_path).joint_names == robot.joint_names


# ------------------------------------------------------------------------- a general URDF
_GENERAL_URDF = """<robot name="general">
  <mujoco><compiler fusestatic="false" inertiafromgeom="false" discardvisual="true"/></mujoco>
  <link name="base"/>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="carriage"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 0.5"/><axis xyz="1 1 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <link name="carriage"><inertial><origin xyz="0.02 0.01 -0.03" rpy="0.1 0.2 0.3"/><mass value="2"/>
    <inertia ixx="0.03" ixy="0.002" ixz="-0.001" iyy="0.04" iyz="0.003" izz="0.05"/></inertial></link>
  <joint name="hinge" type="continuous"><parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0.1 0.05" rpy="-0.4 0.7 0.1"/><axis xyz="0.2 0.3 0.9"/></joint>
  <link name="arm"><inertial><origin xyz="0.15 0 0.02" rpy="0 0 0"/><mass value="1"/>
    <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.011"/></inertial></link>
  <joint name="weld" type="fixed"><parent link="arm"/><child link="weight"/>
    <origin xyz="0.3 0 0" rpy="0 0.5 0"/></joint>
  <link name="weight"><inertial><origin xyz="0 0.02 0" rpy="0.3 0 0"/><mass value="0.5"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.0025"/></inertial></link>
  <joint name="wrist" type="revolute"><parent link="weight"/><child link="hand"/>
    <origin xyz="0.05 0 0" rpy="0 0 0.6"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="5" velocity="3"/></joint>
  <link name="hand"><inertial><origin xyz="0.03 0 0"/><mass value="0.3"/>
    <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0004"/></inertial></link>
  <joint name="tip_joint" type="fixed"><parent link="hand"/><child link="tip"/>
    <origin xyz="0.08 0.01 0" rpy="0.2 0 0"/></joint>
  <link name="tip"/>
</robot>"""


def test_general_chain_with_prismatic_joint_rotated_frames_and_merged_fixed_link(tmp_path):
    path = tmp_path / "general.urdf"
    path.write_text(_GENERAL_URDF)
    robot = Robot.load(path)
    assert robot.joint_names == ["slide", "hinge", "wrist"] and robot.ee_link == "tip"
    assert robot.joint_limits[1].isinf().all()
    q, qd = _states(robot, n=8, seed=3)
    ref = _mujoco_reference(robot, q, qd)
    mass, bias = robot.mass_matrix_and_bias_forces(q, qd)
    jac, jdqd = robot.jacobian_and_dot_qdot(q, qd)
    assert (mass - ref["M"]).abs().max() <= 1e-9 and (bias - ref["bias"]).abs().max() <= 1e-9
    assert (jac - ref["J"]).abs().max() <= 1e-9
    assert _relative(jdqd, (ref["Jdot"] @ qd.unsqueeze(-1)).squeeze(-1)) <= 1e-9
    assert (robot.forward_kinematics(q)[0] - ref["pos"]).abs().max() <= 1e-12


# ------------------------------------------------------------------------- autograd, shapes, dtypes
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_gradcheck_mass_matrix_and_bias_forces(name):
    robot = _robot(name)
    q, qd = _states(robot, n=1, seed=2)
    q.requires_grad_(True)
    qd.requires_grad_(True)
    assert torch.autograd.gradcheck(robot.mass_matrix, (q,), eps=1e-6, atol=1e-7, fast_mode=True)
    assert torch.autograd.gradcheck(robot.bias_forces, (q, qd), eps=1e-6, atol=1e-7, fast_mode=True)


def test_jacobian_is_the_derivative_of_forward_kinematics_and_functorch_composes():
    robot = _robot("arm7")
    q, qd = _states(robot, n=4, seed=4)
    jac = robot.jacobian(q)
    dpos = torch.func.vmap(torch.func.jacfwd(lambda x: robot.forward_kinematics(x)[0]))(q)
    assert (dpos - jac[:, :3]).abs().max() <= 1e-12
    # angular rows: R' = [w]x R, so w = vee(dR/dq_k R^T) per column k
    drot = torch.func.vmap(torch.func.jacfwd(lambda x: robot.forward_kinematics(x)[1]))(q)  # [B, 3, 3, n]
    omega = torch.einsum("bijk,blj->bilk", drot, robot.forward_kinematics(q)[1])
    torch.testing.assert_close(torch.stack([omega[:, 2, 1], omega[:, 0, 2], omega[:, 1, 0]], 1), jac[:, 3:],
                               atol=1e-12, rtol=0)
    hessian = torch.func.hessian(lambda x: robot.bias_forces(x, qd[0]).sum())(q[0])
    torch.testing.assert_close(hessian, hessian.T, atol=1e-10, rtol=0)


def test_any_batch_shape_and_dtype():
    robot = _robot("arm7")
    q, qd = _states(robot, n=6)
    q, qd = q.reshape(2, 3, 7), qd.reshape(2, 3, 7)
    mass, bias = robot.mass_matrix_and_bias_forces(q, qd)
    jac, jdqd = robot.jacobian_and_dot_qdot(q, qd)
    pos, rot = robot.forward_kinematics(q)
    assert mass.shape == (2, 3, 7, 7) and bias.shape == (2, 3, 7) and jac.shape == (2, 3, 6, 7)
    assert jdqd.shape == (2, 3, 6) and pos.shape == (2, 3, 3) and rot.shape == (2, 3, 3, 3)
    torch.testing.assert_close(robot.mass_matrix(q[1, 2]), mass[1, 2], atol=1e-14, rtol=0)
    assert robot.forward_kinematics(q[0, 0], link="link4")[0].shape == (3,)
    single = robot.mass_matrix_and_bias_forces(q.float(), qd.float())
    assert all(x.dtype == torch.float32 for x in (*single, robot.jacobian(q.float()), robot.jacobian_dot_qdot(q.float(), qd.float())))
    torch.testing.assert_close(single[0].double(), mass, atol=1e-4, rtol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    robot = _robot("arm7")
    q, qd = _states(robot)
    mass, bias = robot.mass_matrix_and_bias_forces(q.cuda(), qd.cuda())
    jac, jdqd = robot.jacobian_and_dot_qdot(q.cuda(), qd.cuda())
    assert mass.is_cuda and jac.is_cuda
    for cuda, cpu in zip((mass, bias, jac, jdqd), (*robot.mass_matrix_and_bias_forces(q, qd), *robot.jacobian_and_dot_qdot(q, qd))):
        torch.testing.assert_close(cuda.cpu(), cpu, atol=1e-10, rtol=1e-10)


# ------------------------------------------------------------------------- pickling
def _outputs(robot, q, qd):
    return (*robot.forward_kinematics(q), robot.jacobian(q), *robot.jacobian_and_dot_qdot(q, qd),
            *robot.mass_matrix_and_bias_forces(q, qd))


def test_pickle_and_deepcopy_rebuild_the_robot_from_its_description(tmp_path):
    """A shipped robot pickles as its name, any other URDF as its path, with ee_link and kinematics backend; the copy's
    models are its own and give the original's outputs bitwise."""
    path = tmp_path / "general.urdf"
    path.write_text(_GENERAL_URDF)
    robots = [_robot("arm7"), Robot.load("planar3", kinematics="pytorch_kinematics"), Robot.load(path, ee_link="hand")]
    assert [r.description() for r in robots] == [
        {"urdf": "arm7", "ee_link": "ee_link", "kinematics": "native"},
        {"urdf": "planar3", "ee_link": "ee_link", "kinematics": "pytorch_kinematics"},
        {"urdf": str(path.resolve()), "ee_link": "hand", "kinematics": "native"}]
    for robot in robots:
        q, qd = _states(robot, n=4, seed=1)
        expected = _outputs(robot, q, qd)
        for copied in (pickle.loads(pickle.dumps(robot)), copy.deepcopy(robot)):
            assert copied.description() == robot.description() and copied.joint_names == robot.joint_names
            assert copied.mj_model is not robot.mj_model and copied.urdf is not robot.urdf
            assert all(torch.equal(a, b) for a, b in zip(_outputs(copied, q, qd), expected))
            copied.gravity.zero_()  # the copy's tensors are its own
            assert robot.gravity[2] == -9.81
    with pytest.raises(ValueError, match="description: expected a dict with 'urdf'"):
        Robot.from_description({"urdf": "arm7", "dtype": "float64"})



def test_a_pickled_robot_keeps_the_edits_of_its_mujoco_model():
    """A user's edit of ``robot.mj_model`` (joint damping here) travels with the robot to a worker process: an env
    built on the copy steps bitwise as one built on the original (the copy was rebuilt from the URDF, without the
    edit, so that a multiprocess collector simulated another model than the local one)."""
    from mpskills.sim import make_env

    robot = Robot.load("planar3")
    robot.mj_model.dof_damping[:] = 0.7
    torques = torch.tensor([[4.0, -2.0, 1.0], [-3.0, 1.5, 0.5]], dtype=torch.float64)
    rollouts = []
    for copied in (robot, pickle.loads(pickle.dumps(robot)), copy.deepcopy(robot)):
        assert (copied.mj_model.dof_damping == 0.7).all()
        env = make_env("via_point", robot=copied, num_envs=2, horizon=8, seed=0)
        rollouts.append(env.rollout(8, lambda td: td.set("action", torques), break_when_any_done=False))
    for other in rollouts[1:]:
        assert torch.equal(other["next", "q"], rollouts[0]["next", "q"])
    assert pickle.loads(pickle.dumps(robot)).mj_model is not robot.mj_model

# ------------------------------------------------------------------------- errors
def test_bad_names_paths_and_shapes_raise(tmp_path):
    with pytest.raises(ValueError, match="planar3"):
        Robot.load("planar4")
    with pytest.raises(FileNotFoundError, match="missing.urdf"):
        Robot.load(tmp_path / "missing.urdf")
    no_inertial = tmp_path / "no_inertial.urdf"
    no_inertial.write_text(_GENERAL_URDF.replace('<inertial><origin xyz="0.03 0 0"/><mass value="0.3"/>\n    '
                                                 '<inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0004" iyz="0" '
                                                 'izz="0.0004"/></inertial>', ''))
    with pytest.raises(ValueError, match="MuJoCo cannot compile .*mass and inertia of moving bodies must be larger "
                                         "than mjMINVAL\nElement name 'hand'"):
        Robot.load(no_inertial)
    branched = tmp_path / "branched.urdf"
    branched.write_text(_GENERAL_URDF.replace("</robot>", '<joint name="extra" type="fixed"><parent link="arm"/>'
                                              '<child link="tool2"/></joint><link name="tool2"/></robot>'))
    with pytest.raises(ValueError, match="ee_link"):
        Robot.load(branched)
    assert Robot.load(branched, ee_link="tip").n_dofs == 3
    with pytest.raises(ValueError, match="ee_link"):
        Robot.load(branched, ee_link="nowhere")
    robot = _robot("arm7")
    q = torch.zeros(4, 7, dtype=DT)
    with pytest.raises(ValueError, match=r"q: expected shape \[\*batch, 7\]"):
        robot.mass_matrix(torch.zeros(4, 6, dtype=DT))
    with pytest.raises(ValueError, match="q: expected a floating-point torch.Tensor"):
        robot.jacobian(np.zeros(7))
    with pytest.raises(ValueError, match="qd: expected the shape"):
        robot.bias_forces(q, torch.zeros(3, 7, dtype=DT))
    with pytest.raises(ValueError, match="qd: expected shape"):
        robot.jacobian_dot_qdot(q, torch.zeros(4, 3, dtype=DT))
    with pytest.raises(ValueError, match="link: expected a link on the chain"):
        robot.forward_kinematics(q, link="base")


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_links_of_a_joint_never_collide(name):
    """MuJoCo's parent filter skips a parent welded to the world; the exclusions cover every joint's two links."""
    robot = Robot.load(name)
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    neighbours = {frozenset((j.parent, j.child)) for j in robot.urdf.robot.joints}
    lo, hi = robot.joint_limits.numpy().T
    rng = np.random.default_rng(0)
    for q in [np.zeros(robot.n_dofs), *rng.uniform(lo, hi, size=(100, robot.n_dofs))]:
        data.qpos[:] = np.clip(q, lo, hi)
        mujoco.mj_forward(model, data)
        touching = {frozenset((model.body(model.geom_bodyid[c.geom1]).name, model.body(model.geom_bodyid[c.geom2]).name))
                    for c in data.contact[:data.ncon]}
        assert not touching & neighbours, f"{name}: contact between joint neighbours {touching & neighbours} at q={q}"
    data.qpos[:] = 0.0
    mujoco.mj_forward(model, data)
    assert data.ncon == 0, f"{name}: {data.ncon} contacts at the zero configuration"


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_pytorch_kinematics_backend_matches_mujoco(name):
    """``kinematics="pytorch_kinematics"``: J from its chain, J'q' by jvp; checked against MuJoCo's mj_jacBody/mj_jacDot."""
    robot = Robot.load(name, kinematics="pytorch_kinematics")
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    generator = torch.Generator().manual_seed(1)
    lo, hi = robot.joint_limits.T
    q = lo + (hi - lo) * torch.rand(4, robot.n_dofs, generator=generator, dtype=torch.float64)
    qd = torch.randn(4, robot.n_dofs, generator=generator, dtype=torch.float64)
    jac, jac_dot_qd = robot.jacobian_and_dot_qdot(q, qd)
    assert torch.equal(robot.jacobian(q), jac)
    body = model.body(robot.ee_link).id
    for i in range(len(q)):
        data.qpos[:], data.qvel[:] = q[i].numpy(), qd[i].numpy()
        mujoco.mj_forward(model, data)
        jacp, jacr, dp, dr = (np.zeros((3, model.nv)) for _ in range(4))
        mujoco.mj_jacBody(model, data, jacp, jacr, body)
        mujoco.mj_jacDot(model, data, dp, dr, data.xpos[body], body)
        np.testing.assert_allclose(jac[i].numpy(), np.vstack([jacp, jacr]), atol=1e-9)
        np.testing.assert_allclose(jac_dot_qd[i].numpy(), np.vstack([dp, dr]) @ qd[i].numpy(), atol=1e-9)
    with pytest.raises(ValueError, match="kinematics"):
        Robot.load(name, kinematics="kdl")


# ------------------------------------------------------------------------- where the shipped URDFs are found
def _ship(directory, names=ROBOT_NAMES):
    directory.mkdir(parents=True, exist_ok=True)
    for name in names:
        (directory / f"{name}.urdf").write_text("<robot/>")
    return directory


def test_urdf_dir_searches_checkout_then_prefix_then_target_layout_then_record(tmp_path, monkeypatch):
    source, prefix, recorded = tmp_path / "site" / "urdf", tmp_path / "prefix", tmp_path / "recorded" / "urdf"
    monkeypatch.setattr(robot_module, "_SOURCE_URDF_DIR", source)
    monkeypatch.setattr(sys, "prefix", str(prefix))
    monkeypatch.setattr(robot_module, "_recorded_urdf_dir", lambda: recorded)
    installed = prefix / "share" / "mpskills" / "urdf"
    target = tmp_path / "site" / "share" / "mpskills" / "urdf"
    assert list(robot_module._urdf_dir_candidates()) == [source, installed, target, recorded]

    with pytest.raises(FileNotFoundError, match="robot descriptions") as error:
        urdf_dir()
    for path in (source, installed, target, recorded):
        assert str(path) in str(error.value)
    _ship(recorded, names=ROBOT_NAMES[:1])  # a directory missing one of the robots does not count
    with pytest.raises(FileNotFoundError):
        urdf_dir()
    for candidate in (recorded, target, installed, source):  # filled from the last: each earlier one wins
        assert _ship(candidate) == urdf_dir()

    monkeypatch.setattr(robot_module, "_recorded_urdf_dir", lambda: None)  # no installed distribution
    assert list(robot_module._urdf_dir_candidates()) == [source, installed, target]


def test_recorded_urdf_dir_follows_the_distributions_record(tmp_path, monkeypatch):
    dist_info = tmp_path / "lib" / "site-packages" / "mpskills-0.1.0.dist-info"
    dist_info.mkdir(parents=True)
    (dist_info / "RECORD").write_text("mpskills/__init__.py,,\n" + "".join(
        f"../../share/mpskills/urdf/{name},,\n" for name in ("arm7.urdf", "planar3.urdf", "tball.xml")))
    distribution = importlib.metadata.PathDistribution(dist_info)
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: distribution)
    assert robot_module._recorded_urdf_dir() == (tmp_path / "share" / "mpskills" / "urdf").resolve()

    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    assert robot_module._recorded_urdf_dir() is None


def test_checkout_uses_the_top_level_urdf_dir_for_robots_and_the_tball_scene():
    from mpskills.sim.tball import TBALL_SCENE

    assert URDF_DIR == urdf_dir() == robot_module._SOURCE_URDF_DIR
    assert TBALL_SCENE == URDF_DIR / "tball.xml" and TBALL_SCENE.is_file()
    assert all(_robot(name).urdf_path == URDF_DIR / f"{name}.urdf" for name in ROBOT_NAMES)
