"""LearnedOSC: RWR reduces the cost, approaches the analytical law on figure-8 states, local models agree."""

import json

import mujoco
import pytest
import torch

from mpskills.control import LearnedOSC, MujocoForwardDynamics, OperationalSpaceController, Samples, kmeans
from mpskills.robots import Robot
from mpskills.sim import make_env
from train.osc import main, perturbed_states, track

DT = torch.float64


@pytest.fixture(scope="module")
def setup():
    """planar3 on the figure 8: the analytical controller's closed-loop states over one cycle, and a trained learner."""
    robot = Robot.load("planar3")
    robot.mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    env = make_env("figure8", robot=robot, num_envs=1)
    osc = OperationalSpaceController(robot, axes=(0, 2), null_space="posture", q_rest=env.q0)
    record = track(env, osc, osc)
    path = {"q": record["q"], "qd": record["qd"], "xdd": record["xdd_cmd"]}
    g = torch.Generator().manual_seed(0)
    learner = LearnedOSC.from_states(osc, path["q"], 10, generator=g)
    dynamics = MujocoForwardDynamics(robot)

    def states(n):
        return perturbed_states(record, n, g)

    held_out = states(256)
    initial_error = learner.task_error(*held_out, dynamics).mean()
    history = [learner.fit(learner.collect(*states(384), dynamics, 8, generator=g)) for _ in range(8)]
    return dict(robot=robot, osc=osc, learner=learner, dynamics=dynamics, path=path, held_out=held_out,
                initial_error=initial_error, history=history)


def _analytic(osc, q, qd, xdd):
    M, F = osc.dynamics(q, qd)
    kin = osc.kinematics(q, qd)
    return osc.optimal_command(q, kin.J, xdd - kin.dJqd, M, F, osc.null_space_torque(q, qd, M, F))


def test_rwr_reduces_task_error_and_effort_cost(setup):
    learner, dynamics = setup["learner"], setup["dynamics"]
    final_error = learner.task_error(*setup["held_out"], dynamics).mean()
    assert final_error < 0.05 * setup["initial_error"]
    costs = [h["cost"] for h in setup["history"]]
    assert max(costs[-3:]) < 0.1 * costs[0]
    assert all(0.2 < h["ess_fraction"] < 0.4 for h in setup["history"])  # the temperature keeps ESS = 0.3 A


def test_commands_approach_the_analytical_law_on_figure8_states(setup):
    osc, learner, path = setup["osc"], setup["learner"], setup["path"]
    analytic = _analytic(osc, path["q"], path["qd"], path["xdd"])
    learned = learner.mean(path["q"], path["qd"], path["xdd"])
    assert (learned - analytic).norm() / analytic.norm() < 0.1


def test_neighbouring_local_models_agree(setup):
    """At the midpoint of two neighbouring centres both local models give nearly the same command."""
    learner, path = setup["learner"], setup["path"]
    centres = learner.centres
    distance = torch.cdist(centres, centres).fill_diagonal_(float("inf"))
    k = torch.arange(len(centres))
    neighbour = distance.argmin(-1)
    midpoint = 0.5 * (centres[k] + centres[neighbour])  # [K, n]
    qd, xdd = path["qd"][:: len(path["qd"]) // 8], path["xdd"][:: len(path["xdd"]) // 8]  # a few velocities/commands
    q = midpoint.unsqueeze(1).expand(-1, qd.shape[0], -1)
    local = learner.local_means(q, qd.expand_as(q), xdd.expand(q.shape[0], -1, -1))  # [K, V, K, n]
    own, other = local[k, :, k], local[k, :, neighbour]
    blended = learner.mean(q, qd.expand_as(q), xdd.expand(q.shape[0], -1, -1))
    assert ((own - other).norm(dim=-1) / blended.norm(dim=-1)).median() < 0.05


def test_exploration_concentrates_in_the_null_space(setup):
    """Residual covariance: the task directions J M^-1 u are explained by x'', so little variance is left there."""
    osc, learner, path = setup["osc"], setup["learner"], setup["path"]
    q = path["q"][::20]
    Sigma = learner.exploration(q)
    D = osc.kinematics(q, torch.zeros_like(q)).J @ torch.linalg.inv(osc.dynamics(q, torch.zeros_like(q))[0])
    task_variance = (D @ Sigma @ D.mT).diagonal(dim1=-2, dim2=-1).sum(-1)
    isotropic = (D @ D.mT).diagonal(dim1=-2, dim2=-1).sum(-1) * Sigma.diagonal(dim1=-2, dim2=-1).mean(-1)
    assert (task_variance < 0.2 * isotropic).all()


def test_forward_tracks_and_clips(setup):
    osc, learner, path = setup["osc"], setup["learner"], setup["path"]
    q, qd = path["q"][:5], path["qd"][:5]
    x = osc.kinematics(q, qd).pos
    u = learner(q, qd, x + 5.0, torch.zeros_like(x), torch.zeros_like(x))
    limit = torch.as_tensor(setup["robot"].effort_limits, dtype=DT)
    assert u.shape == q.shape and (u.abs() <= limit).all()


def test_forward_dynamics_matches_robot_model(setup):
    robot, dynamics = setup["robot"], setup["dynamics"]
    g = torch.Generator().manual_seed(1)
    q = 4.0 * torch.rand(16, 3, generator=g, dtype=DT) - 2.0  # inside the joint limits (+-2.6)
    qd, u = torch.randn(16, 3, generator=g, dtype=DT), torch.randn(16, 3, generator=g, dtype=DT)
    M, h = robot.mass_matrix_and_bias_forces(q, qd)
    expected = torch.linalg.solve(M, u - h - robot.joint_damping * qd)
    torch.testing.assert_close(dynamics(q, qd, u), expected, atol=1e-8, rtol=1e-8)


def test_a_fit_on_concatenated_batches_is_the_fit_on_one_batch_of_their_states(setup):
    """``Samples.concatenate`` (a fit on the samples of several fits' states): splitting one batch of states in two and
    concatenating the halves gives the same fit as the whole batch (to round-off); mismatched batches are refused."""
    learner, dynamics = setup["learner"], setup["dynamics"]
    g = torch.Generator().manual_seed(3)
    whole = learner.collect(*(x[:64] for x in setup["held_out"]), dynamics, 4, generator=g)
    halves = [Samples(*(field[part] for field in whole[:5])) for part in (slice(0, 40), slice(40, None))]
    joined = Samples.concatenate(halves)
    assert all(torch.equal(a, b) for a, b in zip(joined[:5], whole[:5])) and joined.qdd0 is None
    fits = []
    for samples in (whole, joined):
        copy = LearnedOSC(setup["osc"], learner.centres)
        copy.load_state_dict(learner.state_dict())
        copy.fit(samples)
        fits.append(copy.theta)
    torch.testing.assert_close(fits[1], fits[0], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="batches"):
        Samples.concatenate([])
    with pytest.raises(ValueError, match="batches"):  # commands per state differ
        fewer = halves[1]._replace(u=halves[1].u[:, :2], xdd=halves[1].xdd[:, :2], cost=halves[1].cost[:, :2])
        Samples.concatenate([halves[0], fewer])
    with pytest.raises(ValueError, match="batches"):  # one with null-space accelerations, one without
        Samples.concatenate([halves[0], halves[1]._replace(qdd0=torch.zeros_like(halves[1].q))])


def test_default_exploration_is_isotropic_in_the_metric_and_bounded_by_the_effort_limits(setup):
    """Default init_std: ``Sigma_k = s_k^2 N(c_k)^-1`` (Khatib's ``N^-1 = M``, here MuJoCo's own M at the centres), so
    ``M^-1/2 Sigma_k M^-T/2 = s_k^2 I`` (1e-9 relative), with ``s_k`` the largest scale at which no joint's std exceeds a
    quarter of its effort limit (the largest ratio is 1, to 1e-12). arm7: the wrist's std is then far below a quarter
    of its effort limit (the earlier default's diagonal 0.25 * effort). An explicit init_std is the diagonal."""
    for robot, osc in ((setup["robot"], setup["osc"]), (Robot.load("arm7"), None)):
        osc = osc or OperationalSpaceController(robot, null_space="posture")
        centres = robot.joint_limits.to(DT).mean(-1) + 0.3 * torch.randn(
            5, robot.n_dofs, generator=torch.Generator().manual_seed(4), dtype=DT)
        learner = LearnedOSC(osc, centres)
        M, _ = MujocoForwardDynamics(robot).mass_matrix_and_bias_forces(centres, torch.zeros_like(centres))
        L = torch.linalg.cholesky(M)
        whitened = torch.linalg.solve_triangular(L, torch.linalg.solve_triangular(L, learner.covariance, upper=False).mT,
                                                 upper=False)
        scale = whitened.diagonal(dim1=-2, dim2=-1).mean(-1)
        torch.testing.assert_close(whitened, scale[:, None, None] * torch.eye(robot.n_dofs, dtype=DT), rtol=0,
                                   atol=1e-9 * float(scale.max()))
        ratio = learner.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / (0.25 * robot.effort_limits.to(DT))
        torch.testing.assert_close(ratio.amax(-1), torch.ones(5, dtype=DT), rtol=1e-12, atol=0)
    assert (ratio[:, -1] < 0.1).all()  # arm7's last joint: the light wrist
    explicit = LearnedOSC(osc, centres, init_std=2.0).covariance
    torch.testing.assert_close(explicit, torch.diag_embed(torch.full((5, robot.n_dofs), 4.0, dtype=DT)))


def test_kmeans_recovers_separated_clusters():
    g = torch.Generator().manual_seed(2)
    true = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]], dtype=DT)
    points = (true.unsqueeze(1) + 0.1 * torch.randn(3, 50, 2, generator=g, dtype=DT)).reshape(-1, 2)
    centres = kmeans(points, 3, generator=g)
    assert torch.cdist(true, centres).amin(-1).max() < 0.1


def test_bad_arguments_raise(setup):
    osc = setup["osc"]
    with pytest.raises(ValueError, match="centres"):
        LearnedOSC(osc, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="ess_fraction"):
        LearnedOSC(osc, torch.zeros(4, 3), ess_fraction=1.5)
    with pytest.raises(ValueError, match="points, k"):
        kmeans(torch.zeros(3, 2), 5)
    with pytest.raises(ValueError, match="q, qd, u"):
        setup["dynamics"](torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 2))


def test_train_script_writes_figures_and_json(tmp_path, capsys):
    summary = main(["--iterations", "1", "--states", "64", "--models", "3", "--logdir", str(tmp_path), "--json",
                    "--no-progress", "--figures", str(tmp_path / "docs")])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert set(json.loads(line)) >= {"analytic_rms_m", "learned_rms_m", "command_rel_err", "wall_s"}
    assert summary["analytic_rms_m"] < 1e-3
    for name in ("fig2b_figure8.png", "fig2d_torques.png"):
        assert (tmp_path / name).stat().st_size > 0 and (tmp_path / "docs" / name).exists()


def test_posture_input_puts_the_null_space_acceleration_in_the_state(setup):
    """posture_input: q''_0 joins the features, the cost's u0 = M q''_0 + h is the one of that q''_0 (zero cost at
    u = u0), and forward takes the posture reference the analytical controller takes."""
    osc, path, robot = setup["osc"], setup["path"], setup["robot"]
    plain = LearnedOSC(osc, path["q"][:3])
    learner = LearnedOSC(osc, path["q"][:3], posture_input=True)
    assert learner.n_features == plain.n_features + robot.n_dofs
    q, qd, xdd = path["q"][:4], path["qd"][:4], path["xdd"][:4]
    qdd0 = torch.randn(4, robot.n_dofs, generator=torch.Generator().manual_seed(1), dtype=DT)
    torch.testing.assert_close(learner.features(q, qd, xdd, qdd0)[..., -robot.n_dofs:], qdd0)
    M, h = MujocoForwardDynamics(robot).mass_matrix_and_bias_forces(q, qd)
    torch.testing.assert_close(M, robot.mass_matrix(q), atol=1e-9, rtol=0)  # the scene's model: the bare arm here
    u0 = (M @ qdd0.unsqueeze(-1)).squeeze(-1) + h
    assert learner.cost(q, qd, u0.unsqueeze(1), qdd0, (M, h)).abs().max() < 1e-9
    assert learner.cost(q, qd, u0.unsqueeze(1) + 1.0, qdd0, (M, h)).min() > 0
    posture = (q + 0.1, torch.zeros_like(q), torch.zeros_like(q))
    x, v = osc.kinematics(q, qd).pos, torch.zeros(4, 3, dtype=DT)
    assert learner(q, qd, x, v, v, posture=posture).shape == q.shape
    with pytest.raises(ValueError, match="qdd0"):
        learner.features(q, qd, xdd)
    with pytest.raises(ValueError, match="posture: a posture reference needs"):
        plain(q, qd, x, v, v, posture=posture)
    with pytest.raises(ValueError, match="posture_input: the task has no null-space term"):
        LearnedOSC(OperationalSpaceController(robot, axes=(0, 2), null_space=None), path["q"][:3], posture_input=True)


def test_damped_labels_make_damped_commands_solve_their_labels():
    """arm7 near its wrist singularity: for the selectively damped command ``u_d`` of a task ``b``, relabelling the task
    acceleration ``u_d`` achieves (robot model) gives a label for which the damped law commands ``u_d`` again (to
    1e-6 relative); with the damping threshold far below the singular values the label is the achieved acceleration."""
    robot = Robot.load("arm7")
    g = torch.Generator().manual_seed(0)
    q = 0.3 * torch.randn(16, 7, generator=g, dtype=DT)
    q[:, 5] = 1e-3  # q6 ~ 0: the wrist singularity
    qd = 0.5 * torch.randn(16, 7, generator=g, dtype=DT)
    for threshold, damped in ((0.1, True), (1e-9, False)):
        osc = OperationalSpaceController(robot, "inertia", "pose", null_space="posture", q_rest=q[0],
                                         singular_threshold=threshold)
        learner = LearnedOSC(osc, q[:2])
        kin, (M, F) = osc.kinematics(q, qd), osc.dynamics(q, qd)
        b = 5.0 * torch.randn(16, 6, generator=g, dtype=DT)
        u0 = osc.null_space_torque(q, qd, M, F)
        u = osc.optimal_command(q, kin.J, b, M, F, u0)
        qdd = torch.linalg.solve(M, u + F)
        xdd = ((kin.J @ qdd.unsqueeze(-1)).squeeze(-1) + kin.dJqd).unsqueeze(1)  # [S, 1, 6]
        label = learner.damped_labels(q, qd, xdd)[:, 0]
        again = osc.optimal_command(q, kin.J, label - kin.dJqd, M, F, u0)
        assert (again - u).norm() <= 1e-6 * u.norm()  # round-off amplified by up to (eps / s)^2
        relabelled = (label - xdd[:, 0]).norm() / xdd.norm()
        assert relabelled > 1e-2 if damped else relabelled < 1e-9
