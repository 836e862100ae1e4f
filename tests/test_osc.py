"""OperationalSpaceController against MuJoCo's forward dynamics, Khatib's form and the metric optimality."""

import copy
import functools
import pickle

import mujoco
import numpy as np
import pytest
import torch
from mujoco.batch import Batch

from mpskills.control import (ComputedTorqueController, LearnedOSC, OperationalSpaceController, PDGravityController,
                              rotation_error)
from mpskills.robots import Robot

DT = torch.float64
N_STATES = 32
# (robot, task, axes): planar3 moves in x-z, so its y row is identically zero and is left out
CASES = [("planar3", "position", (0, 2)), ("arm7", "position", None), ("arm7", "pose", None)]


@functools.lru_cache
def _robot(name):
    return Robot.load(name)


def _random_states(robot, n, seed):
    """Joint states well inside the limits (and, for planar3, away from the stretched-elbow singularity)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.as_tensor(robot.joint_limits, dtype=DT).unbind(-1)
    q = lo + (hi - lo) * (0.15 + 0.7 * torch.rand(n, robot.n_dofs, generator=g, dtype=DT))
    if robot.n_dofs == 3:
        q[:, 1:] = q[:, 1:].sign() * q[:, 1:].abs().clamp_min(0.4)
    return q, torch.randn(n, robot.n_dofs, generator=g, dtype=DT), g


def _mujoco(robot, q, qd, u=None):
    """MuJoCo's dense M, h = qfrc_bias and (with torques u) qacc of the states, batched.

    Constraints (contacts between links at random states, joint limits) are switched off: the law is
    checked against the unconstrained rigid-body dynamics it is derived for.
    """
    model = copy.copy(robot.mj_model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    batch = Batch(model, q.shape[0], persistent=True)
    batch.bind("qpos")[:] = q.numpy()
    batch.bind("qvel")[:] = qd.numpy()
    if u is not None:
        batch.bind("qfrc_applied")[:] = u.detach().numpy()
    batch.forward()
    sparse = batch.bind("M")
    rows = np.repeat(np.arange(model.nv), model.M_rownnz)
    M = np.zeros((q.shape[0], model.nv, model.nv))
    M[:, rows, model.M_colind] = sparse
    M[:, model.M_colind, rows] = sparse
    h = batch.bind("qfrc_bias")
    return torch.from_numpy(M), torch.from_numpy(h.copy()), torch.from_numpy(batch.bind("qacc").copy())


def _references(osc, q, g):
    n, width = q.shape[0], (3 if osc.task == "position" else 6)
    pos, rot = osc.robot.forward_kinematics(q)
    x_ref = pos + 0.05 * torch.randn(n, 3, generator=g, dtype=DT)
    rot_ref = rot @ torch.linalg.matrix_exp(_skew(0.3 * torch.randn(n, 3, generator=g, dtype=DT)))
    return x_ref, torch.randn(n, width, generator=g, dtype=DT), torch.randn(n, width, generator=g, dtype=DT), rot_ref


def _skew(w):
    zero = torch.zeros_like(w[..., 0])
    x, y, z = w.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))


def _null_basis(A, k):
    """Orthonormal basis ``[*, n, n-k]`` of the null space of full-row-rank ``A [*, k, n]``."""
    return torch.linalg.svd(A, full_matrices=True).Vh.mT[..., k:]


@pytest.mark.parametrize("null_space", [None, "posture"])
@pytest.mark.parametrize("name,task,axes", CASES)
def test_commanded_task_acceleration_matches_mujoco(name, task, axes, null_space):
    """J qacc + J' qd from MuJoCo's forward dynamics of the command equals b = x''_cmd - J' qd to 1e-8."""
    robot = _robot(name)
    q, qd, g = _random_states(robot, N_STATES, seed=1)
    M, h, _ = _mujoco(robot, q, qd)
    for metric in ("inertia", "inertia_sq", "identity"):
        osc = OperationalSpaceController(robot, metric, task, axes=axes, null_space=null_space, clip_torques=False,
                                         singular_threshold=0.0)
        x_ref, xd_ref, xdd_ref, rot_ref = _references(osc, q, g)
        u = osc(q, qd, x_ref, xd_ref, xdd_ref, rot_ref=rot_ref, mass_matrix=M, bias_forces=h)
        _, _, qacc = _mujoco(robot, q, qd, u)
        kin = osc.kinematics(q, qd)
        b = osc.desired_acceleration(kin, x_ref, xd_ref, xdd_ref, rot_ref) - kin.dJqd
        achieved = (kin.J @ qacc.unsqueeze(-1)).squeeze(-1)
        # random arm7 poses come near wrist singularities: check the kinematically regular ones
        s = torch.linalg.svdvals(kin.J)
        regular = s[:, -1] > 0.02 * s[:, 0]
        assert regular.sum() >= N_STATES // 2
        torch.testing.assert_close(achieved[regular], b[regular], atol=1e-8, rtol=1e-8, msg=metric)


@pytest.mark.parametrize("name,task,axes", CASES)
def test_inertia_metric_is_khatibs_controller(name, task, axes):
    """metric="inertia" with the paper's null space (u0 = 0) equals u = J^T Lambda (b - J M^-1 F),
    Lambda = (J M^-1 J^T)^-1."""
    robot = _robot(name)
    osc = OperationalSpaceController(robot, "inertia", task, axes=axes, null_space=None, clip_torques=False)
    q, qd, g = _random_states(robot, N_STATES, seed=2)
    M, h, _ = _mujoco(robot, q, qd)
    x_ref, xd_ref, xdd_ref, rot_ref = _references(osc, q, g)
    u = osc(q, qd, x_ref, xd_ref, xdd_ref, rot_ref=rot_ref, mass_matrix=M, bias_forces=h)
    kin = osc.kinematics(q, qd)
    b = osc.desired_acceleration(kin, x_ref, xd_ref, xdd_ref, rot_ref) - kin.dJqd
    J, Minv, F = kin.J, torch.linalg.inv(M), -h - robot.joint_damping * qd  # F = qfrc_passive - qfrc_bias
    Lambda = torch.linalg.inv(J @ Minv @ J.mT)
    khatib = (J.mT @ Lambda @ (b - (J @ Minv @ F.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(u, khatib, atol=1e-9, rtol=1e-9)


def _spd_metric(q):
    """A state-dependent SPD metric N(q) for the callable path."""
    n = q.shape[-1]
    c = torch.cos(q)
    return torch.eye(n, dtype=q.dtype) * (1.5 + c.unsqueeze(-1)) + 0.3 * c.unsqueeze(-1) * c.unsqueeze(-2)


@pytest.mark.parametrize("metric", ["inertia", "inertia_sq", "identity", _spd_metric])
@pytest.mark.parametrize("null_space", [None, "posture"])
@pytest.mark.parametrize("name,task,axes", CASES[:2])
def test_command_minimises_metric_among_task_solutions(name, task, axes, metric, null_space):
    """Every u + Z z with J M^-1 Z = 0 meets the task too, and (u - u0)^T N (u - u0) only grows."""
    robot = _robot(name)
    osc = OperationalSpaceController(robot, metric, task, axes=axes, null_space=null_space, clip_torques=False)
    q, qd, g = _random_states(robot, N_STATES, seed=3)
    M, h, _ = _mujoco(robot, q, qd)
    x_ref, xd_ref, xdd_ref, rot_ref = _references(osc, q, g)
    u = osc(q, qd, x_ref, xd_ref, xdd_ref, mass_matrix=M, bias_forces=h)
    u0 = osc.null_space_torque(q, qd, *osc.dynamics(q, qd, M, h))
    u0 = torch.zeros_like(u) if u0 is None else u0
    kin = osc.kinematics(q, qd)
    D = kin.J @ torch.linalg.inv(M)
    Z = _null_basis(D, osc.n_task)
    z = torch.randn(N_STATES, 16, Z.shape[-1], generator=g, dtype=DT)
    perturbed = u.unsqueeze(1) + (Z.unsqueeze(1) @ z.unsqueeze(-1)).squeeze(-1)  # [S, 16, n]
    torch.testing.assert_close(D.unsqueeze(1) @ perturbed.unsqueeze(-1), (D @ u.unsqueeze(-1)).unsqueeze(1).expand(
        -1, 16, -1, -1), atol=1e-9, rtol=1e-9)
    qb, Mb = q.unsqueeze(1).expand(-1, 16, -1), M.unsqueeze(1).expand(-1, 16, -1, -1)
    cost_opt = osc.metric_norm(q, M, u - u0)
    cost_perturbed = osc.metric_norm(qb, Mb, perturbed - u0.unsqueeze(1))
    assert (cost_perturbed >= cost_opt.unsqueeze(1) * (1 - 1e-12)).all()
    # optimality condition: u - u0 = N^-1 D^T y for some y, i.e. N (u - u0) is orthogonal to the null space
    N = torch.linalg.inv(osc.inverse_metric_root(q, M) @ osc.inverse_metric_root(q, M).mT)
    residual = Z.mT @ N @ (u - u0).unsqueeze(-1)
    assert residual.abs().max() <= 1e-8 * (N @ (u - u0).unsqueeze(-1)).abs().max()


@pytest.mark.parametrize("name", ["planar3", "arm7"])
def test_posture_torque_compensates_bias_forces_and_keeps_joint_damping(name):
    """``u0 = M q''_0 + h`` with MuJoCo's ``h = qfrc_bias``: the passive damping ``D q'`` is not cancelled."""
    robot = _robot(name)
    osc = OperationalSpaceController(robot, null_space="posture", clip_torques=False)
    q, qd, _ = _random_states(robot, 8, seed=5)
    M, h, _ = _mujoco(robot, q, qd)
    model = copy.copy(robot.mj_model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    batch = Batch(model, q.shape[0], persistent=True)
    batch.bind("qpos")[:], batch.bind("qvel")[:] = q.numpy(), qd.numpy()
    batch.forward()
    h = torch.from_numpy(batch.bind("qfrc_bias").copy())
    qdd0 = osc.kp_null * (osc.q_rest - q) - osc.kd_null * qd
    expected = (M @ qdd0.unsqueeze(-1)).squeeze(-1) + h
    torch.testing.assert_close(osc.null_space_torque(q, qd, *osc.dynamics(q, qd, M, h)), expected, atol=1e-9, rtol=1e-9)
    # a per-call posture reference (q_p, q'_p, q''_p) replaces (q_rest, 0, 0)
    posture = (q + 0.1, qd - 0.2, torch.ones_like(q))
    qdd0 = 1.0 + osc.kp_null * 0.1 + osc.kd_null * -0.2
    expected = (M @ torch.full_like(q, qdd0).unsqueeze(-1)).squeeze(-1) + h
    torch.testing.assert_close(osc.null_space_torque(q, qd, *osc.dynamics(q, qd, M, h), posture), expected,
                               atol=1e-9, rtol=1e-9)


def test_torch_dynamics_path_matches_mujoco_and_is_differentiable():
    """Without mass_matrix, bias_forces the robot's torch dynamics (with joint damping) give MuJoCo's command; gradients flow."""
    robot = _robot("planar3")
    osc = OperationalSpaceController(robot, "inertia", axes=(0, 2), null_space="posture", clip_torques=False)
    q, qd, g = _random_states(robot, 8, seed=4)
    M, h, _ = _mujoco(robot, q, qd)
    x_ref, xd_ref, xdd_ref, _ = _references(osc, q, g)
    torch.testing.assert_close(osc(q, qd, x_ref, xd_ref, xdd_ref),
                               osc(q, qd, x_ref, xd_ref, xdd_ref, mass_matrix=M, bias_forces=h), atol=1e-6, rtol=1e-6)
    # du/dx_ref = N^-1/2 (J M^-1 N^-1/2)^+ Kp S (S the row selection) on the task rows
    jac = torch.autograd.functional.jacobian(lambda x: osc(q, qd, x, xd_ref, xdd_ref), x_ref)  # [B, n, B, 3]
    jac = torch.einsum("bibj->bij", jac)
    kin = osc.kinematics(q, qd)
    L = osc.inverse_metric_root(q, M)
    expected = L @ torch.linalg.pinv(kin.J @ torch.linalg.inv(M) @ L) * osc.kp
    torch.testing.assert_close(jac[..., [0, 2]], expected, atol=1e-8, rtol=1e-8)
    assert jac[..., 1].abs().max() == 0
    q_grad = q.clone().requires_grad_(True)
    torch.autograd.gradcheck(lambda q_: osc(q_, qd[:2], x_ref[:2], xd_ref[:2], xdd_ref[:2]),
                             (q_grad[:2],), eps=1e-6, atol=1e-5)


def test_torques_clipped_to_effort_limits():
    robot = _robot("arm7")
    osc = OperationalSpaceController(robot, kp=1e4)
    q, qd, g = _random_states(robot, N_STATES, seed=5)
    x_ref = osc.robot.forward_kinematics(q)[0] + 1.0
    u = osc(q, qd, x_ref, torch.zeros(N_STATES, 3, dtype=DT), torch.zeros(N_STATES, 3, dtype=DT))
    limit = torch.as_tensor(robot.effort_limits, dtype=DT)
    assert (u.abs() <= limit + 1e-12).all() and (u.abs() >= limit - 1e-12).any()


def test_float32_follows_inputs():
    robot = _robot("planar3")
    osc = OperationalSpaceController(robot, axes=(0, 2))
    q, qd, _ = _random_states(robot, 4, seed=6)
    q, qd = q.float(), qd.float()
    x = osc.robot.forward_kinematics(q)[0]
    u = osc(q, qd, x, torch.zeros_like(x), torch.zeros_like(x))
    assert u.dtype == torch.float32 and torch.isfinite(u).all()
    # float64 references (e.g. of a float64 trajectory) with a float32 state: cast, the same command (was a
    # RuntimeError 'expected scalar type Float but found Double' from the solve); pose task with rot_ref too
    x64, v64 = (x + 0.01).double(), torch.full((4, 3), 0.1, dtype=DT)
    torch.testing.assert_close(osc(q, qd, x64, v64, v64), osc(q, qd, x64.float(), v64.float(), v64.float()), rtol=0, atol=0)
    arm = _robot("arm7")
    pose = OperationalSpaceController(arm, task="pose", null_space="posture")
    q7, qd7 = (x.float() for x in _random_states(arm, 4, seed=7)[:2])
    pos, rot = arm.forward_kinematics(q7.double())
    w64 = torch.full((4, 6), 0.1, dtype=DT)
    u64 = pose(q7, qd7, pos, w64, w64, rot)
    assert u64.dtype == torch.float32
    torch.testing.assert_close(u64, pose(q7, qd7, pos.float(), w64.float(), w64.float(), rot.float()), rtol=0, atol=0)
    # the joint controllers the same, model inputs included (they returned float64 for float64 references)
    mass, bias = arm.mass_matrix_and_bias_forces(q7.double(), qd7.double())
    for controller in (PDGravityController(arm, 50.0, 5.0), ComputedTorqueController(arm)):
        model = {"bias_forces": bias} if isinstance(controller, PDGravityController) else {"mass_matrix": mass,
                                                                                            "bias_forces": bias}
        q_ref, v_ref = q7.double() + 0.1, w64[:, :1].expand(4, 7)
        u64 = controller(q7, qd7, q_ref, v_ref, v_ref, **model)
        u32 = controller(q7, qd7, q_ref.float(), v_ref.float(), v_ref.float(),
                         **{key: value.float() for key, value in model.items()})
        assert u64.dtype == torch.float32
        torch.testing.assert_close(u64, u32, rtol=0, atol=0)


def test_rotation_error_is_rotation_vector():
    g = torch.Generator().manual_seed(7)
    w = torch.randn(16, 3, generator=g, dtype=DT)
    w = w / w.norm(dim=-1, keepdim=True) * torch.rand(16, 1, generator=g, dtype=DT) * 3.0
    R = torch.linalg.matrix_exp(_skew(torch.randn(16, 3, generator=g, dtype=DT)))
    torch.testing.assert_close(rotation_error(torch.linalg.matrix_exp(_skew(w)) @ R, R), w, atol=1e-9, rtol=1e-9)


def test_singular_configuration_stays_bounded():
    """Stretched planar3 (rank-deficient J): damped inverse, finite command of bounded size."""
    robot = _robot("planar3")
    osc = OperationalSpaceController(robot, axes=(0, 2), clip_torques=False)
    q = torch.zeros(1, 3, dtype=DT)
    x = osc.robot.forward_kinematics(q)[0]
    u = osc(q, torch.zeros_like(q), x + torch.tensor([0.1, 0.0, 0.0], dtype=DT), torch.zeros_like(x), torch.zeros_like(x))
    assert torch.isfinite(u).all() and u.abs().max() < 1e4


@pytest.mark.parametrize("kwargs,match", [
    (dict(metric="euclid"), "metric"), (dict(task="orientation"), "task"), (dict(axes=(0, 3)), "axes"),
    (dict(kp=-1.0), "kp"), (dict(kd=[1.0, 2.0]), "kd"), (dict(null_space="joint"), "null_space"),
    (dict(q_rest=torch.zeros(2)), "q_rest"), (dict(singular_threshold=1.5), "singular_threshold"),
])
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OperationalSpaceController(_robot("planar3"), **kwargs)


def test_bad_call_arguments_raise():
    robot = _robot("arm7")
    q = torch.zeros(2, 7, dtype=DT)
    x = torch.zeros(2, 3, dtype=DT)
    with pytest.raises(ValueError, match="q, qd"):
        OperationalSpaceController(robot)(q[:, :3], q[:, :3], x, x, x)
    with pytest.raises(ValueError, match="x_ref"):
        OperationalSpaceController(robot)(q, q, x[:, :2], x, x)
    with pytest.raises(ValueError, match="xd_ref"):
        OperationalSpaceController(robot, task="pose")(q, q, x, x, x)
    with pytest.raises(ValueError, match="rot_ref"):
        v = torch.zeros(2, 6, dtype=DT)
        OperationalSpaceController(robot, task="pose")(q, q, x, v, v)
    with pytest.raises(ValueError, match="mass_matrix, bias_forces: pass both"):
        OperationalSpaceController(robot)(q, q, x, x, x, mass_matrix=torch.eye(7, dtype=DT).expand(2, 7, 7))
    with pytest.raises(ValueError, match="mass_matrix, bias_forces: expected shapes"):
        OperationalSpaceController(robot)(q, q, x, x, x, mass_matrix=torch.eye(3, dtype=DT).expand(2, 3, 3),
                                          bias_forces=q)
    with pytest.raises(ValueError, match="posture: a posture reference needs"):
        OperationalSpaceController(robot, null_space=None)(q, q, x, x, x, posture=(q, q, q))


# ------------------------------------------------------------------------- pickling and gains as state
def _controllers(robot):
    """Every controller of mpskills.control with gains away from their defaults, and a command call of each."""
    q, qd, g = _random_states(robot, 6, seed=9)
    x, rot = robot.forward_kinematics(q + 0.05)
    v6 = torch.randn(2, 6, 6, generator=g, dtype=DT).unbind(0)
    osc = OperationalSpaceController(robot, "inertia", "pose", kp=[400.0, 300, 200, 100, 90, 80], kd=30.0,
                                     null_space="posture", q_rest=q[0], kp_null=20.0, kd_null=7.0,
                                     singular_threshold=0.05)
    learned = LearnedOSC.from_states(osc, q, 3, generator=g)
    learned.theta.normal_(0.0, 0.1, generator=g)
    joint = (q, qd, q + 0.1, qd - 0.2, torch.ones_like(q))
    return [(PDGravityController(robot, torch.linspace(50.0, 20.0, robot.n_dofs), 4.0), joint),
            (ComputedTorqueController(robot, kp=250.0, kd=torch.linspace(20.0, 30.0, robot.n_dofs)), joint),
            (osc, dict(q=q, qd=qd, x_ref=x, xd_ref=v6[0], xdd_ref=v6[1], rot_ref=rot)),
            (learned, dict(q=q, qd=qd, x_ref=x, xd_ref=v6[0], xdd_ref=v6[1], rot_ref=rot))]


def _command(controller, args):
    return controller(**args) if isinstance(args, dict) else controller(*args)


def _analytical(controller):
    return controller.task if isinstance(controller, LearnedOSC) else controller


def test_controllers_pickle_deep_copy_and_carry_their_gains_in_the_state_dict():
    """Round trips give the command bitwise and an independent copy; ``state_dict`` holds every gain (buffers, and the
    OSC's scalar gains as extra state), and ``load_state_dict`` restores them into a controller built with defaults."""
    robot = _robot("arm7")
    for controller, args in _controllers(robot):
        expected = _command(controller, args)
        for copied in (pickle.loads(pickle.dumps(controller)), copy.deepcopy(controller)):
            assert torch.equal(_command(copied, args), expected)
            (copied.theta if isinstance(copied, LearnedOSC) else copied.kp).mul_(2.0)
            if isinstance(_analytical(copied), OperationalSpaceController):
                _analytical(copied).kd_null = 1.0
                assert _analytical(controller).kd_null == 7.0
            assert not torch.equal(_command(copied, args), expected)
            assert torch.equal(_command(controller, args), expected)
        state = controller.state_dict()
        if isinstance(controller, (PDGravityController, ComputedTorqueController)):
            fresh = type(controller)(robot, 1.0, 1.0)
            assert {"kp", "kd"} <= set(state)
        else:
            task = OperationalSpaceController(robot, "inertia", "pose", null_space="posture")
            fresh = task if controller is _analytical(controller) else LearnedOSC(task, torch.zeros(3, 7, dtype=DT))
            prefix = "" if fresh is task else "task."
            assert state[f"{prefix}_extra_state"] == {"kp_null": 20.0, "kd_null": 7.0, "singular_threshold": 0.05}
            assert {f"{prefix}{k}" for k in ("kp", "kd", "q_rest")} <= set(state)
        assert not torch.equal(_command(fresh, args), expected)
        fresh.load_state_dict(state)
        assert torch.equal(_command(fresh, args), expected)


def test_scalar_gains_are_checked_when_set_from_a_state():
    osc = OperationalSpaceController(_robot("planar3"), axes=(0, 2))
    for state, match in (({"kp_null": 1.0}, "expected the scalar gains"),
                         ({"kp_null": -1.0, "kd_null": 1.0, "singular_threshold": 0.1}, "kp_null: expected a finite"),
                         ({"kp_null": 1.0, "kd_null": 1.0, "singular_threshold": 1.0}, "singular_threshold")):
        with pytest.raises(ValueError, match=match):
            osc.set_extra_state(state)
    assert osc.get_extra_state() == {"kp_null": 25.0, "kd_null": 10.0, "singular_threshold": 1e-6}
