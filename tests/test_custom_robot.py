"""A robot nobody tuned the library for (tests/data/arm7_custom.urdf): its model against MuJoCo's own quantities, and
the controllers with their default gains on it, in the figure-8 and via-point environments."""

import copy
import math
import pickle
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from mpskills.control import ComputedTorqueController, LearnedOSC, MujocoForwardDynamics, OperationalSpaceController
from mpskills.robots import Robot
from mpskills.sim import make_env

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_robots import _mujoco_reference  # noqa: E402

DT = torch.float64
URDF = Path(__file__).parent / "data" / "arm7_custom.urdf"
Q0 = torch.tensor([-0.74, 0.68, 0.04, -0.08, -0.14, 0.79, 0.65], dtype=DT)  # well away from singularities and limits


@pytest.fixture(scope="module")
def robot():
    return Robot.load(URDF, ee_link="tcp")


def _states(robot, shape, seed=0):
    """Configurations inside the joint limits (+-3 rad where unlimited) and velocities up to 3 per second."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits.clamp(-3, 3).unbind(-1)
    q = lo + (hi - lo) * torch.rand(*shape, robot.n_dofs, generator=g, dtype=DT)
    return q, 3 * (2 * torch.rand(*shape, robot.n_dofs, generator=g, dtype=DT) - 1)


def assert_model_matches_mujoco(robot):
    """FK, J, J' q', M and h of a [2, 8] batch agree with MuJoCo to 1e-10 in float64 and to 1e-5 (relative to each
    quantity's largest entry) in float32; the pytorch-kinematics chain gives the same J (1e-12)."""
    q, qd = _states(robot, (2, 8))
    ref = _mujoco_reference(robot, q.reshape(16, -1), qd.reshape(16, -1))
    ref["Jdqd"] = (ref["Jdot"] @ qd.reshape(16, -1, 1)).squeeze(-1)
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        qq, qqd = q.to(dtype), qd.to(dtype)
        pos, rot = robot.forward_kinematics(qq)
        jac, jdqd = robot.jacobian_and_dot_qdot(qq, qqd)
        mass, bias = robot.mass_matrix_and_bias_forces(qq, qqd)
        for key, value in dict(pos=pos, rot=rot, J=jac, Jdqd=jdqd, M=mass, bias=bias).items():
            assert value.dtype == dtype and value.shape[:2] == (2, 8)
            error = (value.reshape(ref[key].shape).double() - ref[key]).abs().max()
            assert error <= tol * ref[key].abs().max(), (key, dtype, float(error))
    pk_jac = robot.pk_chain().jacobian(q.reshape(16, -1))
    assert (pk_jac - ref["J"]).abs().max() <= 1e-12


def test_kinematics_and_dynamics_match_mujoco_batched_in_float64_and_float32(robot):
    """Out-of-order links, a prismatic and a continuous joint, an <inertial> without <origin>, a massive mid-chain fixed
    link and an off-chain camera: the model agrees with MuJoCo (assert_model_matches_mujoco)."""
    assert robot.joint_names == ["yaw", "pitch", "slide", "elbow", "roll1", "wpitch", "roll2"]
    assert_model_matches_mujoco(robot)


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
def test_an_inertial_without_mass_or_inertia_is_refused(tmp_path, missing):
    text = URDF.read_text()
    inertial = ('<inertial><mass value="0.3"/>\n    <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" '
                'izz="0.0005"/></inertial>')  # fore_cover's
    assert text.count(inertial) == 1
    element = {"mass": '<mass value="0.3"/>', "inertia": '<inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0004" iyz="0" '
                                                     'izz="0.0005"/>'}[missing]
    path = tmp_path / "broken.urdf"
    path.write_text(text.replace(inertial, inertial.replace(element, "")))
    with pytest.raises(ValueError, match=f"MuJoCo cannot compile .*missing element: '{missing}'"):
        Robot.load(path, ee_link="tcp")


W3_INERTIA = '<inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/>'


@pytest.mark.parametrize("compiler", ['boundmass="0.6" boundinertia="0.001"', 'balanceinertia="true"'])
def test_compiler_options_that_change_the_inertias_reach_the_torch_model(tmp_path, robot, compiler):
    """The <mujoco> block's boundmass/boundinertia, and balanceinertia (which MuJoCo's error for an inertia violating
    the triangle inequality recommends), change the inertias MuJoCo simulates: M and h follow them (to 1e-10), where
    the URDF's own inertials were off by up to 1.3 / 5e-4 in M and 20 / 0.017 N m in h."""
    text = URDF.read_text().replace('<robot name="arm7_custom">',
                                    f'<robot name="arm7_custom"><mujoco><compiler {compiler}/></mujoco>')
    if "balanceinertia" in compiler:  # w3: ixx > iyy + izz
        assert text.count(W3_INERTIA) == 1
        text = text.replace(W3_INERTIA, W3_INERTIA.replace('ixx="0.0001"', 'ixx="0.001"'))
        unbalanced = tmp_path / "unbalanced.urdf"
        unbalanced.write_text(text.replace(f"<mujoco><compiler {compiler}/></mujoco>", ""))
        with pytest.raises(ValueError, match="use 'balanceinertia' to fix"):
            Robot.load(unbalanced, ee_link="tcp")
    path = tmp_path / "compiled.urdf"
    path.write_text(text)
    changed = Robot.load(path, ee_link="tcp")
    q, qd = _states(changed, (8,), seed=7)
    ref = _mujoco_reference(changed, q, qd)
    mass, bias = changed.mass_matrix_and_bias_forces(q, qd)
    assert (mass - ref["M"]).abs().max() <= 1e-10 * ref["M"].abs().max()
    assert (bias - ref["bias"]).abs().max() <= 1e-10 * ref["bias"].abs().max()
    assert (mass - robot.mass_matrix(q)).abs().max() > 1e-4  # the option acted


def test_pickle_and_deepcopy_rebuild_the_custom_robot_from_its_path(robot):
    q, qd = _states(robot, (4,), seed=1)
    expected = (*robot.forward_kinematics(q), *robot.jacobian_and_dot_qdot(q, qd), *robot.mass_matrix_and_bias_forces(q, qd))
    for copied in (pickle.loads(pickle.dumps(robot)), copy.deepcopy(robot)):
        assert copied.description() == {"urdf": str(URDF.resolve()), "ee_link": "tcp", "kinematics": "native"}
        assert copied.mj_model is not robot.mj_model
        outputs = (*copied.forward_kinematics(q), *copied.jacobian_and_dot_qdot(q, qd),
                   *copied.mass_matrix_and_bias_forces(q, qd))
        assert all(torch.equal(a, b) for a, b in zip(outputs, expected))


def test_a_urdf_named_other_than_dot_urdf_loads_and_copies(tmp_path, robot):
    """Robot(path) took a URDF saved as .xml, but Robot.load, and so its own pickle and deepcopy, refused it."""
    path = tmp_path / "arm7_custom.xml"
    path.write_text(URDF.read_text())
    loaded = Robot.load(path, ee_link="tcp")
    copied = copy.deepcopy(Robot(path, ee_link="tcp"))
    assert copied.description()["urdf"] == str(path.resolve())
    q = _states(robot, (4,), seed=8)[0]
    assert torch.equal(copied.mass_matrix(q), robot.mass_matrix(q)) and torch.equal(loaded.jacobian(q), robot.jacobian(q))
    with pytest.raises(FileNotFoundError, match="missing.xml"):
        Robot.load(tmp_path / "missing.xml")
    with pytest.raises(ValueError, match="expected one of .* or a path to a URDF file"):
        Robot.load("arm6")
    mjcf = tmp_path / "scene.xml"
    mjcf.write_text("<mujoco/>")
    with pytest.raises(ValueError, match="has root element <mujoco>; expected <robot>"):
        Robot.load(mjcf)


def test_default_rest_posture_is_finite_and_the_command_meets_the_task_in_mujoco(robot):
    """Default q_rest: mid-range, 0 for the unlimited joints (was NaN: the mean of -inf and inf); with it the posture
    controller's command realises the commanded task acceleration in MuJoCo's forward dynamics (constraints off)."""
    osc = OperationalSpaceController(robot, null_space="posture", clip_torques=False)
    lo, hi = robot.joint_limits.unbind(-1)
    expected = torch.where(torch.isfinite(lo) & torch.isfinite(hi), (lo + hi) / 2, torch.zeros_like(lo))
    torch.testing.assert_close(osc.q_rest, expected, atol=0, rtol=0)
    q, qd = Q0 + 0.1 * _states(robot, (8,), seed=2)[1], _states(robot, (8,), seed=3)[1]
    x_ref = robot.forward_kinematics(q)[0] + 0.02
    zero = torch.zeros(8, 3, dtype=DT)
    u = osc(q, qd, x_ref, zero, zero)
    model = copy.copy(robot.mj_model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    qdd = MujocoForwardDynamics(robot, model)(q, qd, u)
    kin = osc.kinematics(q, qd)
    achieved = (kin.J @ qdd.unsqueeze(-1)).squeeze(-1) + kin.dJqd
    commanded = osc.desired_acceleration(kin, x_ref, zero, zero)
    assert (achieved - commanded).abs().max() <= 1e-8 * commanded.abs().max()
    with pytest.raises(ValueError, match="q_rest: expected a finite configuration"):
        OperationalSpaceController(robot, null_space="posture", q_rest=torch.full((7,), float("nan")))


def _figure8_rms(env, controller, task):
    """RMS tracking error (m) after the first half second of one closed-loop run, and whether any simulation diverged."""
    td, errors, unstable = env.reset(), [], False
    rot_ref = env.robot.forward_kinematics(env.q0)[1].expand(env.num_envs, 3, 3)
    for _ in range(env.horizon):
        x, xd, xdd = td["x_ref"], td["xd_ref"], td["xdd_ref"]
        if task == "pose":  # a fixed orientation while the position traces the figure 8
            xd, xdd = (torch.cat([v, torch.zeros_like(v)], -1) for v in (xd, xdd))
            td["action"] = controller(td["q"], td["qd"], x, xd, xdd, rot_ref)
        else:
            td["action"] = controller(td["q"], td["qd"], x, xd, xdd)
        td = env.step(td)
        errors.append((td["next", "ee_pos"] - td["next", "x_ref"]).norm(dim=-1))
        unstable |= bool(td["next", "unstable"].any())
        td = step_mdp(td)
    time = torch.arange(1, env.horizon + 1) * env.dt
    return float(torch.stack(errors, 1)[:, time > 0.5].square().mean().sqrt()), unstable


@pytest.mark.parametrize("task", ["position", "pose"])
def test_operational_space_defaults_track_the_figure8(robot, task):
    """Default gains and null space (the posture term toward the mid-range rest posture) on the custom arm: 1 s of the
    figure 8 (x-z plane, 0.1 m) tracked to < 4 mm RMS after 0.5 s without divergence (measured 1.2 / 1.8 mm, while the
    null space swings the arm from Q0 toward the rest posture; with the NaN rest posture the first step diverged,
    750 mm)."""
    env = make_env("figure8", robot=robot, num_envs=1, q0=Q0, horizon=100)
    rms, unstable = _figure8_rms(env, OperationalSpaceController(robot, task=task), task)
    assert not unstable and rms < 4e-3


@pytest.mark.parametrize("task", ["position", "pose"])
@pytest.mark.parametrize("which", ["arm7", "custom"])
def test_operational_space_default_null_space_holds_a_redundant_arm(robot, arm7, which, task):
    """A redundant arm under the default OperationalSpaceController (null_space="posture") tracks 3 s of the figure 8
    from the task's start to < 1 mm RMS after 0.5 s (measured 0.18-0.32 mm); the paper's law (null_space=None, the
    default before) lets the self-motion drift until the task suffers: > 5 mm on every case (measured 5.4-39 mm)."""
    arm = arm7 if which == "arm7" else robot
    env = make_env("figure8", robot=arm, num_envs=1, horizon=300)
    rms, unstable = _figure8_rms(env, OperationalSpaceController(arm, task=task), task)
    assert not unstable and rms < 1e-3
    drift, _ = _figure8_rms(env, OperationalSpaceController(arm, task=task, null_space=None), task)
    assert drift > 5e-3


def test_computed_torque_defaults_track_a_joint_sine(robot):
    """ComputedTorqueController(kp=100, kd=20) on the via-point env: a 0.5 Hz sine (0.3 rad, 0.03 m on the slide)
    around Q0 is tracked to < 0.06 rad / m on every joint after 0.5 s (measured 0.03, on the light last link)."""
    env = make_env("via_point", robot=robot, num_envs=1, q0=Q0, horizon=100)
    controller, amplitude, w = ComputedTorqueController(robot), torch.full((7,), 0.3, dtype=DT), math.pi
    amplitude[2] = 0.03
    td, errors = env.reset(), []
    for _ in range(env.horizon):
        t = td["time"]
        td["action"] = controller(td["q"], td["qd"], Q0 + amplitude * (w * t).sin(), amplitude * w * (w * t).cos(),
                                  -amplitude * w**2 * (w * t).sin())
        td = env.step(td)
        errors.append((td["next", "q"] - Q0 - amplitude * (w * td["next", "time"]).sin()).abs())
        td = step_mdp(td)
    assert torch.stack(errors, 1)[:, 50:].max() < 0.06


def test_learned_osc_without_effort_limits_asks_for_init_std(robot):
    """The default initial exploration 0.25 * effort_limits is infinite for roll2 (no effort limit): sampling says so
    and names the joint (it used to drop every state and refuse every fit in silence); with init_std it samples."""
    osc = OperationalSpaceController(robot, null_space="posture")
    q, qd = Q0 + 0.01 * _states(robot, (16,), seed=4)[1], _states(robot, (16,), seed=5)[1]  # inside the limits
    xdd = torch.randn(16, 3, generator=torch.Generator().manual_seed(6), dtype=DT)
    dynamics = MujocoForwardDynamics(robot)
    with pytest.raises(ValueError, match=r"init_std: .*without effort limit \['roll2'\]"):
        LearnedOSC(osc, q[:4]).collect(q, qd, xdd, dynamics, 4)
    samples = LearnedOSC(osc, q[:4], init_std=2.0).collect(q, qd, xdd, dynamics, 4)
    assert samples.u.shape == (16, 4, 7)
    for bad in (0.0, float("inf"), torch.ones(3)):
        with pytest.raises(ValueError, match="init_std: expected finite values > 0"):
            LearnedOSC(osc, q[:4], init_std=bad)


def test_learned_osc_leaves_out_states_beyond_the_joint_limits(robot):
    """Beyond the slide's 0.1 m limit MuJoCo's q'' holds the limit's constraint force, which the command does not
    explain (up to 780 m/s^2 here): collect leaves those states out (relabelled, they kept LearnedOSC on this arm from ever tracking the
    figure 8 with train/osc.py's perturbed states: 673 mm after 16 iterations of 2048 states; 0.74 mm without)."""
    g = torch.Generator().manual_seed(9)
    q, qd = Q0 + 0.02 * torch.randn(16, 7, generator=g, dtype=DT), torch.randn(16, 7, generator=g, dtype=DT)
    q[8:, 2] = 0.12
    u = 5.0 * torch.randn(16, 7, generator=g, dtype=DT)
    dynamics = MujocoForwardDynamics(robot)
    free = robot.forward_dynamics(q, qd, u - robot.joint_damping * qd)  # rigid body and MuJoCo's joint damping
    error = (dynamics(q, qd, u) - free).abs().amax(-1)
    # beyond it the one-sided limit force acts unless the free motion already leaves the limit (here 7 of 8 states)
    assert error[:8].max() < 1e-8 * free.abs().max() and (error[8:] > 10.0).sum() == 7
    learner = LearnedOSC(OperationalSpaceController(robot, null_space="posture"), q[:4], init_std=2.0)
    xdd = torch.randn(16, 3, generator=g, dtype=DT)
    assert torch.equal(learner.collect(q, qd, xdd, dynamics, 4, generator=g).q, q[:8])
