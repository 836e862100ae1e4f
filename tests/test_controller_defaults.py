"""The controllers at their default arguments on three arms nobody tuned them for (benchmarks/controller_defaults.py's
ur6: UR5-like, 1-4 kg, 28-150 N m; light4: 0.1-0.2 kg links, 2 N m; heavy7: 5-15 kg links, 1 m reach, 60-400 N m),
closed loop in MuJoCo at the 10 ms control period, errors relative to the reference's amplitude (0.5 rad per joint,
0.15 of the reach in task space)."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchmarks import controller_defaults as cd  # noqa: E402
from mpskills.control import ComputedTorqueController, OperationalSpaceController, PDGravityController  # noqa: E402
from mpskills.sim import make_env  # noqa: E402
from test_robots import _mujoco_reference  # noqa: E402

DT = torch.float64


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    """``{name: (robot, q_home)}`` of the benchmark's three arms, written to a temporary directory."""
    torch.set_num_threads(1)
    directory = tmp_path_factory.mktemp("arms")
    return {name: (cd.load_arm(name, directory), torch.tensor(cd.HOME[name], dtype=DT)) for name in cd.ARMS}


def test_the_arms_load_with_the_urdf_limits_and_their_model_is_mujocos(arms):
    """Each arm's effort limits and damping are the table's; M and h of 8 random states agree with MuJoCo's own
    (mj_fullM, qfrc_bias) to 1e-10 relative; held by gravity compensation at home for 0.5 s it stays put (1e-6 rad)."""
    g = torch.Generator().manual_seed(0)
    for name, (robot, q_home) in arms.items():
        table = torch.tensor([joint[3:] for joint in cd.ARMS[name]], dtype=DT)
        torch.testing.assert_close(robot.effort_limits.to(DT), table[:, 0], rtol=0, atol=0)
        torch.testing.assert_close(robot.joint_damping.to(DT), table[:, 1], rtol=0, atol=0)
        q = q_home + 0.5 * torch.randn(8, robot.n_dofs, generator=g, dtype=DT)
        qd = torch.randn(8, robot.n_dofs, generator=g, dtype=DT)
        ref = _mujoco_reference(robot, q, qd)
        mass, bias = robot.mass_matrix_and_bias_forces(q, qd)
        assert (mass - ref["M"]).abs().max() <= 1e-10 * ref["M"].abs().max(), name
        assert (bias - ref["bias"]).abs().max() <= 1e-10 * ref["bias"].abs().max(), name
        env = make_env("via_point", robot=robot, num_envs=1, q0=q_home, horizon=50)
        td = env.reset()
        for _ in range(env.horizon):
            td["action"] = robot.bias_forces(td["q"], torch.zeros_like(td["q"]))
            td = env.step(td)["next"]
        assert (td["q"][0] - q_home).abs().max() < 1e-6, name


def test_computed_torque_defaults_track_on_every_arm_alike(arms):
    """ComputedTorqueController(robot) (kp = 100, kd = 20: omega = 10 rad/s, critically damped, in units of M): the
    minimum-jerk move and the DMP rollout to a new goal are tracked to < 2 % RMS and < 6 % max of the amplitude with
    no command at the effort limits (measured 0.35-0.86 % RMS, 1.1-3.8 % max); being scale-free, the relative errors
    of the 2 N m and the 400 N m arm are within 3x of each other (measured 2.5x)."""
    rms = []
    for name, (robot, q_home) in arms.items():
        for kind in ("minimum_jerk", "dmp"):
            result = cd.track_joint(robot, ComputedTorqueController(robot), kind, q_home)
            assert not result["unstable"] and result["saturation"] == 0 and result["chatter"] == 0, (name, kind)
            assert result["rms"] < 0.02 and result["max"] < 0.06, (name, kind, result)
            rms.append(result["rms"])
    assert max(rms) < 3 * min(rms)


@pytest.mark.parametrize("kind", ["figure8", "point_to_point"])
def test_operational_space_defaults_track_on_every_arm(arms, kind):
    """OperationalSpaceController(robot) (kp = 400, kd = 40 in task space, the posture null space toward mid-range):
    the figure 8 and the point-to-point move of 0.15 of the reach are tracked to < 0.5 % RMS and < 1.5 % max of the
    amplitude, unclipped (measured 0.06-0.24 % RMS, up to 0.96 % max on ur6's point-to-point)."""
    for name, (robot, q_home) in arms.items():
        amplitude = cd.TASK_FRACTION * cd.reach(name)
        result = cd.track_task(robot, OperationalSpaceController(robot), kind, q_home, amplitude)
        assert not result["unstable"] and result["saturation"] == 0 and result["chatter"] == 0, (name, result)
        assert result["rms"] < 5e-3 and result["max"] < 1.5e-2, (name, result)


def test_pd_from_bandwidth_keeps_its_derivative_loop_stable_in_discrete_time(arms, arm7):
    """PDGravityController has no default gains (kp, kd required); its default rule from_bandwidth (omega = 10) sets
    each joint's gains from its inertia with the other joints free, 1 / (M^-1)_ii, so that the coupled rates of
    M^-1 K_d stay below 2 zeta omega n, and held over the 10 ms control period the derivative loop is stable
    (cd.velocity_loop_rate < 2): no chatter on the three arms or arm7 at omega = 5 and 10. The reference that fails:
    the same gains from M_ii (the others still; from_bandwidth's rule before), whose rates reach
    2 omega lambda_max(M^-1 diag M): chatter exactly where dt times that exceeds 2 (measured: rates 1.27-5.17 on the
    three arms, arm7 2.96 at omega = 10; chatter 7-32 % of the commands, bounded by the effort limits, so the env never
    flags it)."""
    robot0 = arms["ur6"][0]
    with pytest.raises(TypeError, match="kp"):
        PDGravityController(robot0)
    robots = {**arms, "arm7": (arm7, torch.tensor([0.0, 0.6, 0.0, 1.0, 0.0, -1.6, 0.0], dtype=torch.float64))}
    chattered = 0
    for name, (robot, q_home) in robots.items():
        for omega in (5.0, 10.0):
            controller = PDGravityController.from_bandwidth(robot, q_home, omega=omega)
            rate = cd.velocity_loop_rate(robot, q_home, controller.kd, cd.CONTROL_DT)
            assert rate <= 2 * omega * robot.n_dofs * cd.CONTROL_DT < 2, (name, omega, rate)
            result = cd.track_joint(robot, controller, "minimum_jerk", q_home)
            assert not result["unstable"] and result["chatter"] == 0 and result["saturation"] == 0, (name, omega)
            inertia = robot.mass_matrix(q_home).diagonal()  # the others still
            still = PDGravityController(robot, omega**2 * inertia, 2 * omega * inertia)
            rate = cd.velocity_loop_rate(robot, q_home, still.kd, cd.CONTROL_DT)
            result = cd.track_joint(robot, still, "minimum_jerk", q_home)
            assert not result["unstable"] and np.isfinite(result["rms"]), (name, omega)
            assert (result["chatter"] > 0) == (rate > 2), (name, omega, rate, result)
            chattered += result["chatter"] > 0
    assert chattered >= 4  # the reference does fail where the rule's rate says


def test_constant_pd_gains_do_not_transfer_between_arms(arms):
    """Why PD has no default gains: kp = 100, kd = 20 N m / rad (the computed-torque defaults' numbers as torques)
    saturate > 30 % of the commands on every arm and miss the move by more than its amplitude (measured 41-97 %,
    max 3.5-4.4x the amplitude)."""
    for name, (robot, q_home) in arms.items():
        result = cd.track_joint(robot, PDGravityController(robot, kp=100.0, kd=20.0), "minimum_jerk", q_home)
        assert result["saturation"] > 0.3 and result["max"] > 1.0, (name, result)


def test_learned_osc_defaults_learn_the_light_arm(arms):
    """LearnedOSC at its defaults, train/osc.py's protocol on light4's figure 8 (8 fits of 1024 states x 8 commands):
    its tracking comes within 2x of the analytical law's and its command within 5 % of it on the path (measured: the
    arm falls after the first four fits, 220-400 mm; from the fifth 0.13-0.14 mm against the analytical 0.14 mm, and
    0.9 % after the eighth)."""
    robot, q_home = arms["light4"]
    result = cd.learned_osc(robot, q_home, cd.TASK_FRACTION * cd.reach("light4"), iterations=8, states=1024)
    last = result["learned"][-1]
    assert last["rms_m"] < 2 * result["analytic_rms_m"] and last["command_rel_err"] < 0.05, result


def test_learned_osc_defaults_learn_the_heavy_arm_command(arms):
    """LearnedOSC at its defaults on heavy7's figure 8 (3 fits of 1024 states x 8 commands, seed 0): its command is
    within 15 % of the analytical law's on the path. Its default exploration is isotropic in the reward's metric;
    the earlier diagonal 0.25 * effort limits explored the light wrist (60 N m on 5 kg) hundreds of times more, in the
    metric, than the shoulder that holds 180 N m of gravity, and left 36-41 % after 3 fits (measured on seeds 0-2:
    7.4-9.4 % now)."""
    robot, q_home = arms["heavy7"]
    result = cd.learned_osc(robot, q_home, cd.TASK_FRACTION * cd.reach("heavy7"), iterations=3, states=1024)
    assert result["learned"][-1]["command_rel_err"] < 0.15, result
