"""Unit-quaternion DMP (Ude et al., ICRA 2014): quaternion algebra against pytransform3d, the rollout against
solve_ivp and against the previous implementation of its integration (kept here), demonstration reproduction (and
against movement_primitives' CartesianDMP), goal convergence, new goals, temporal scaling, unit norm, batching,
gradients, sign continuity and error paths."""

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mpskills.primitives import (
    OrientationTrajectory,
    QuaternionDMP,
    quat_conjugate,
    quat_continuous,
    quat_exp,
    quat_left_matrix,
    quat_log,
    quat_multiply,
)

F64 = torch.float64


def _angle(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Rotation angle between orientations, `2 |log(p^-1 q)|` (sign-invariant): `[*] `."""
    d = quat_multiply(quat_conjugate(p), q)
    d = torch.where(d[..., :1] < 0, -d, d)
    return 2 * quat_log(d).norm(dim=-1)


def _demo(n_steps=101, duration=1.0, batch=(), seed=None) -> tuple[torch.Tensor, float]:
    """A smooth orientation demonstration over `duration`: a minimum-jerk rotation about a turning axis,
    plus a wiggle, from a tilted start: `([*batch, T, 4], dt)`."""
    dt = duration / (n_steps - 1)
    t = torch.arange(n_steps, dtype=F64) * dt / duration
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    gain = torch.tensor([1.2, -0.8, 0.5], dtype=F64)
    if seed is not None:
        gain = gain + 0.5 * torch.randn(*batch, 3, generator=torch.Generator().manual_seed(seed), dtype=F64)
    r = gain[..., None, :] * s[:, None] + torch.stack(
        [0.0 * t, 0.3 * torch.sin(math.pi * t), 0.5 * torch.sin(2 * math.pi * t) * s], -1)
    q0 = quat_exp(torch.tensor([0.1, 0.2, -0.3], dtype=F64))
    return quat_multiply(quat_exp(r / 2), q0), dt


def test_quaternion_algebra_matches_pytransform3d():
    pr = pytest.importorskip("pytransform3d.rotations")
    gen = torch.Generator().manual_seed(0)
    p, q = torch.randn(2, 20, 4, generator=gen, dtype=F64)
    p, q = p / p.norm(dim=-1, keepdim=True), q / q.norm(dim=-1, keepdim=True)
    r = torch.randn(20, 3, generator=gen, dtype=F64).clamp(-1.5, 1.5)  # |r| < pi
    for i in range(20):
        np.testing.assert_allclose(quat_multiply(p[i], q[i]).numpy(), pr.concatenate_quaternions(p[i].numpy(), q[i].numpy()), atol=1e-14)
        np.testing.assert_allclose(quat_conjugate(p[i]).numpy(), pr.q_conj(p[i].numpy()), atol=0)
        # exp(r / 2) is the rotation by |r| about r / |r|: pytransform3d's compact axis-angle r
        np.testing.assert_allclose(quat_exp(r[i] / 2).numpy(), pr.quaternion_from_compact_axis_angle(r[i].numpy()), atol=1e-14)
        axis_angle = pr.compact_axis_angle_from_quaternion(p[i].numpy())  # angle in [0, pi], for either sign
        np.testing.assert_allclose(_angle(torch.tensor([1.0, 0, 0, 0], dtype=F64), p[i]).numpy(), np.linalg.norm(axis_angle), atol=1e-12)
    torch.testing.assert_close(quat_log(quat_exp(r / 2)), r / 2, rtol=0, atol=1e-13)
    torch.testing.assert_close((quat_left_matrix(p) @ q[..., None])[..., 0], quat_multiply(p, q), rtol=0, atol=1e-15)
    # exactly at the identity: values and finite gradients
    zero = torch.zeros(3, dtype=F64, requires_grad=True)
    quat_exp(zero).sum().backward()
    assert torch.equal(zero.grad, torch.ones(3, dtype=F64))
    one = torch.tensor([1.0, 0, 0, 0], dtype=F64, requires_grad=True)
    quat_log(one).sum().backward()
    assert torch.isfinite(one.grad).all() and torch.equal(quat_log(one.detach()), torch.zeros(3, dtype=F64))


def test_sign_continuity_of_demonstrations():
    demo, dt = _demo()
    flips = torch.where(torch.rand(demo.shape[0], generator=torch.Generator().manual_seed(1)) < 0.4, -1.0, 1.0).to(F64)
    flipped = demo * flips[:, None]
    continuous = quat_continuous(flipped)
    assert ((continuous[1:] * continuous[:-1]).sum(-1) > 0).all()
    torch.testing.assert_close(continuous, demo * flips[0], rtol=0, atol=0)
    a, b = QuaternionDMP.from_demonstration(demo, dt, 20), QuaternionDMP.from_demonstration(flipped, dt, 20)
    torch.testing.assert_close(_angle(a.rollout(101, dt).quat, b.rollout(101, dt).quat), torch.zeros(101, dtype=F64), rtol=0, atol=1e-7)


def _reference(dmp: QuaternionDMP, t_eval: np.ndarray) -> np.ndarray:
    """The continuous-time system integrated by scipy in (q, eta), q renormalised: quaternions `[T, 4]`."""
    w = dmp.weights.detach().numpy()
    g = dmp.goal.detach()
    c, h, tau = dmp.centres.numpy(), dmp.widths.numpy(), float(dmp.tau)
    scale = dmp.amplitude(2 * quat_log(quat_multiply(g, quat_conjugate(dmp.y0.detach())))).numpy()

    def rhs(t, state):
        q = torch.as_tensor(state[:4] / np.linalg.norm(state[:4]))
        eta = state[4:]
        x = math.exp(-dmp.alpha_x * t / tau)
        psi = np.exp(-h * (x - c) ** 2)
        f = scale * (w @ (psi / psi.sum())) * x
        e = (2 * quat_log(quat_multiply(g, quat_conjugate(q)))).numpy()
        deta = (dmp.alpha_z * (dmp.beta_z * e - eta) + f) / tau
        dq = 0.5 * quat_multiply(torch.cat([torch.zeros(1, dtype=F64), torch.as_tensor(eta / tau)]), q).numpy()
        return np.concatenate([dq, deta])

    start = np.concatenate([dmp.y0.detach().numpy(), tau * dmp.omega0.numpy()])
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), start, t_eval=t_eval, method="DOP853", rtol=1e-10, atol=1e-12)
    return sol.y[:4].T / np.linalg.norm(sol.y[:4].T, axis=-1, keepdims=True)


def test_rollout_matches_solve_ivp():
    demo, dt = _demo()
    dmp = QuaternionDMP.from_demonstration(demo, dt, 15)
    dmp.omega0 = torch.tensor([0.5, -0.3, 0.2], dtype=F64)  # a nonzero start velocity too
    fine = 0.002
    t = np.arange(750) * fine
    reference = torch.as_tensor(_reference(dmp, t))
    assert float(_angle(dmp.rollout(750, fine).quat, reference).max()) <= 1e-4


def _previous_integrate(dmp, n_steps, dt, tau, w, g, q0, omega0, coupling) -> OrientationTrajectory:
    """`QuaternionDMP._integrate` as it was before its step was written out on the error's parts (30 torch calls a
    step on packed quaternions: quat_log, quat_exp and a quat_left_matrix product), on the module's own phase: the
    reference the rollout must equal to round-off."""
    dtype = w.dtype
    tau = tau.to(dtype)
    span = 2 * quat_log(quat_multiply(g, quat_conjugate(q0)))
    effective = w * dmp.amplitude(span)[..., None]
    batch = torch.broadcast_shapes(effective.shape[:-2], g.shape[:-1], q0.shape[:-1], omega0.shape[:-1],
                                   () if coupling is None else coupling.shape[:-2])
    shape = (*batch, 3)
    times = dmp._sample_times(n_steps, dt, tau.dtype)
    features = torch.cat([dmp.forcing_features(n_steps, dt, tau), dmp._features_at(times, tau).to(dtype)])
    forcing = features @ effective.expand(*shape, dmp.n_basis).reshape(-1, dmp.n_basis).T
    inputs, at_samples = forcing.view(2, n_steps, *shape).unbind(0)
    if coupling is not None:
        coupling = coupling.expand(*batch, n_steps, 3).movedim(-2, 0)
        inputs, at_samples = inputs + coupling, at_samples + coupling
    decay = torch.exp(-dmp.alpha_z * dt / tau)
    mean = (1 - decay) * tau / (dmp.alpha_z * dt)
    held = inputs / dmp.alpha_z
    half_step = -dt / (2 * tau)
    error = quat_multiply(g, quat_conjugate(q0)).expand(*batch, 4)
    eta = (tau * omega0).expand(shape)
    errors, etas, logs = [], [], []
    for k in range(n_steps):
        errors.append(error)
        etas.append(eta)
        logs.append(quat_log(error))
        attractor = torch.lerp(logs[-2], logs[-1], 1.5) if k else logs[-1]
        fixed = torch.add(held[k], attractor, alpha=2 * dmp.beta_z)
        gap = eta - fixed
        rotation = torch.addcmul(fixed, gap, mean)
        eta = torch.addcmul(fixed, gap, decay)
        step = quat_exp(half_step * rotation)[..., None]
        error = (quat_left_matrix(error) @ step)[..., 0]
    errors, etas, logs = torch.stack(errors), torch.stack(etas), 2 * torch.stack(logs)
    quat = quat_multiply(quat_conjugate(errors), g)
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    omega_dot = (dmp.alpha_z * (dmp.beta_z * logs - etas) + at_samples) / tau**2
    return OrientationTrajectory(quat.movedim(0, -2), (etas / tau).movedim(0, -2), omega_dot.movedim(0, -2))


def _previous_rollout(dmp, n_steps, dt, *, goal=None, y0=None, tau=None, weights=None, coupling=None, omega0=None):
    return _previous_integrate(dmp, n_steps, dt, dmp._resolve_tau(tau), *dmp._resolve(goal, y0, weights, omega0),
                               coupling)


def _random_dmp(batch, goal_kind, dtype, seed):
    """A quaternion DMP with random weights, start and start velocity, and a random goal, one a rotation of
    pi - 1e-3 from the start, or the identity (start and goal the identity, no forcing, no velocity)."""
    gen = torch.Generator().manual_seed(seed)
    weights = 50 * torch.randn(*batch, 3, 12, generator=gen, dtype=F64)
    y0 = quat_exp(torch.randn(*batch, 3, generator=gen, dtype=F64) / 2)
    omega0 = torch.randn(*batch, 3, generator=gen, dtype=F64)
    goal = quat_exp(torch.randn(*batch, 3, generator=gen, dtype=F64) / 2)
    if goal_kind == "near pi":
        axis = torch.randn(*batch, 3, generator=gen, dtype=F64)
        goal = quat_multiply(quat_exp((math.pi - 1e-3) / 2 * axis / axis.norm(dim=-1, keepdim=True)), y0)
    elif goal_kind == "identity":
        goal = y0 = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64).expand(*batch, 4)
        weights, omega0 = 0 * weights, 0 * omega0
    return QuaternionDMP(12, weights=weights, goal=goal, y0=y0, omega0=omega0, tau=0.8, dtype=dtype)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("goal_kind", ["random", "near pi", "identity"])
def test_rollout_equals_the_previous_integration(batch, goal_kind):
    """The written-out step equals the previous one (quat_log, quat_exp, quat_left_matrix on packed quaternions) to
    round-off: measured over 500 steps <= 2.2e-15 rad in float64 and <= 1.1e-6 rad in float32, omega and omega_dot
    to <= 9e-16 (float64) and 4.5e-7 (float32) of their largest value. With and without coupling; under no_grad (the
    loop's inference mode, whose outputs are ordinary tensors) and recording gradients."""
    coupling = torch.randn(*batch, 500, 3, generator=torch.Generator().manual_seed(5), dtype=F64)
    for dtype, angle_tol, rel_tol in ((F64, 1e-13, 1e-13), (torch.float32, 1e-5, 1e-5)):
        dmp = _random_dmp(batch, goal_kind, dtype, seed=len(batch))
        for kwargs in ({}, {"coupling": coupling.to(dtype)}):
            with torch.no_grad():
                expected = _previous_rollout(dmp, 500, 0.002, **kwargs)
                rollouts = [dmp.rollout(500, 0.002, **kwargs)]
            assert not any(torch.is_inference(t) for t in rollouts[0])
            if dtype == F64 and kwargs:
                tracked = dmp.rollout(500, 0.002, **kwargs)
                assert tracked.quat.requires_grad
                rollouts.append(OrientationTrajectory(*(t.detach() for t in tracked)))
            for traj in rollouts:
                assert all(a.shape == b.shape and a.dtype == dtype for a, b in zip(traj, expected))
                assert float(_angle(traj.quat, expected.quat).max()) <= angle_tol
                for a, b in ((traj.omega, expected.omega), (traj.omega_dot, expected.omega_dot)):
                    assert float((a - b).abs().max()) <= rel_tol * max(1.0, float(b.abs().max()))
    if goal_kind == "identity":  # no rotation at all: the exact identity, finite (zero-norm guards)
        traj = _random_dmp(batch, goal_kind, F64, seed=0).rollout(50, 0.002)
        assert torch.equal(traj.quat, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64).expand_as(traj.quat))


def test_gradients_equal_the_previous_integration_and_are_finite_at_the_identity():
    """Autograd through the written-out step gives the previous step's gradients (w.r.t. weights, goal, y0 and tau)
    to 1e-9 relative, also where the rollout stays exactly at the identity (zero rotation: the norms'
    guards keep the gradients finite there)."""
    for goal_kind in ("random", "near pi", "identity"):
        dmp = _random_dmp((2,), goal_kind, F64, seed=7)
        tau = torch.tensor(0.8, dtype=F64, requires_grad=True)
        probe = torch.randn(3, 2, 60, 4, generator=torch.Generator().manual_seed(8), dtype=F64)

        def objective(traj):
            return (probe[0] * traj.quat).sum() + (probe[1, ..., :3] * traj.omega).sum() \
                + 1e-3 * (probe[2, ..., :3] * traj.omega_dot).sum()

        inputs = (dmp.weights, dmp.goal, dmp.y0, tau)
        ours = torch.autograd.grad(objective(dmp.rollout(60, 0.01, tau=tau)), inputs)
        previous = torch.autograd.grad(objective(_previous_rollout(dmp, 60, 0.01, tau=tau)), inputs)
        for a, b in zip(ours, previous):
            assert torch.isfinite(a).all()
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()))


def test_reproduces_demo_converges_and_generalises():
    demo, dt = _demo()  # smooth 1 s demonstration, 101 samples
    dmp = QuaternionDMP.from_demonstration(demo, dt, 30)
    traj = dmp.rollout(301, dt)  # 3 tau
    assert float(_angle(traj.quat[:101], demo).max()) <= 1e-2
    assert float(_angle(traj.quat[-1], demo[-1])) <= 1e-3
    assert float((traj.quat.norm(dim=-1) - 1).abs().max()) <= 1e-9
    new_goal = quat_multiply(quat_exp(torch.tensor([0.3, -0.2, 0.4], dtype=F64)), demo[-1])
    moved = dmp.rollout(301, dt, goal=new_goal)
    assert float(_angle(moved.quat[-1], new_goal)) <= 1e-3
    assert float(_angle(moved.quat[0], demo[0])) <= 1e-12
    # q and -q are one orientation: overrides of either sign give the same rollout
    flipped = dmp.rollout(301, dt, goal=-new_goal, y0=-demo[0])
    torch.testing.assert_close(flipped.quat, moved.quat, rtol=0, atol=1e-12)


def test_angular_velocity_and_acceleration_are_the_derivatives():
    """omega = 2 q' conj(q) and omega_dot = omega' by finite differences of a fine rollout."""
    demo, dt = _demo(n_steps=1001)
    traj = QuaternionDMP.from_demonstration(demo, dt, 30).rollout(1001, dt)
    dq = torch.gradient(traj.quat, spacing=dt, dim=-2, edge_order=2)[0]
    omega = 2 * quat_multiply(dq, quat_conjugate(traj.quat))[..., 1:]
    assert float((omega - traj.omega).abs().max()) <= 1e-3 * float(traj.omega.abs().max())
    domega = torch.gradient(traj.omega, spacing=dt, dim=-2, edge_order=2)[0]
    assert float((domega - traj.omega_dot).abs().max()) <= 1e-2 * float(traj.omega_dot.abs().max())


def test_temporal_scaling_is_the_same_path_at_half_speed():
    demo, dt = _demo()
    dmp = QuaternionDMP.from_demonstration(demo, dt, 30)
    fine = 0.001
    normal = dmp.rollout(1001, fine)
    slow = dmp.rollout(2001, fine, tau=2 * float(dmp.tau), omega0=dmp.omega0 / 2)  # the same eta(0) = tau omega0
    assert float(_angle(slow.quat[::2], normal.quat).max()) <= 1e-3
    torch.testing.assert_close(slow.omega[::2], normal.omega / 2, rtol=0, atol=1e-3 * float(normal.omega.abs().max()))


def test_batch_equals_one_at_a_time():
    demo, dt = _demo(batch=(3,), seed=2)
    batched = QuaternionDMP.from_demonstration(demo, dt, 12)
    traj = batched.rollout(120, dt)
    assert traj.quat.shape == (3, 120, 4) and traj.omega.shape == traj.omega_dot.shape == (3, 120, 3)
    for i in range(3):
        alone = QuaternionDMP.from_demonstration(demo[i], dt, 12)
        torch.testing.assert_close(batched.weights[i], alone.weights, rtol=1e-10, atol=1e-8)
        for a, b in zip(traj, alone.rollout(120, dt)):
            torch.testing.assert_close(a[i], b, rtol=0, atol=1e-10)


def test_coupling_equals_a_weight_perturbation():
    demo, dt = _demo()
    dmp = QuaternionDMP.from_demonstration(demo, dt, 10)
    dw = torch.randn(3, 10, generator=torch.Generator().manual_seed(3), dtype=F64)
    scale = dmp.amplitude(2 * quat_log(quat_multiply(dmp.goal, quat_conjugate(dmp.y0)))).detach()
    coupling = dmp.forcing_features(80, dt) @ (dw * scale[:, None]).T  # C_k = phi_k^T dw D
    a = dmp.rollout(80, dt, weights=dmp.weights + dw)
    b = dmp.rollout(80, dt, coupling=coupling)  # the same steps (omega_dot differs: it has f at the samples)
    torch.testing.assert_close(a.quat, b.quat, rtol=0, atol=1e-10)
    torch.testing.assert_close(a.omega, b.omega, rtol=0, atol=1e-10)


def test_gradients_match_finite_differences():
    demo, dt = _demo(n_steps=21, duration=0.4)
    dmp = QuaternionDMP.from_demonstration(demo, dt, 5)
    dmp.parameter_names = ("weights", "goal")
    theta = dmp.get_parameters() + 0.05 * torch.randn(dmp.n_parameters, generator=torch.Generator().manual_seed(4), dtype=F64)
    tau = torch.tensor(0.45, dtype=F64)

    y0 = quat_multiply(quat_exp(torch.tensor([0.05, -0.1, 0.02], dtype=F64)), dmp.y0.detach())
    omega0 = torch.tensor([0.3, -0.2, 0.1], dtype=F64)

    def rollout(theta, tau, y0, omega0):
        traj = dmp.rollout(15, dt, tau=tau, y0=y0, omega0=omega0, **dmp.unflatten(theta))
        return traj.quat, traj.omega, traj.omega_dot

    inputs = (theta.requires_grad_(), tau.requires_grad_(), y0.requires_grad_(), omega0.requires_grad_())
    assert torch.autograd.gradcheck(rollout, inputs, fast_mode=True)


def test_flat_goal_is_a_rotation_vector_at_the_goal_origin():
    demo, dt = _demo()
    dmp = QuaternionDMP.from_demonstration(demo, dt, 8)
    dmp.parameter_names = ("goal",)
    assert dmp.n_parameters == 3
    torch.testing.assert_close(dmp.get_parameters(), torch.zeros(3, dtype=F64), rtol=0, atol=1e-15)
    r = torch.tensor([0.4, -0.1, 0.2], dtype=F64)
    goal = dmp.unflatten(torch.stack([r, -r]))["goal"]
    assert goal.shape == (2, 4) and float((goal.norm(dim=-1) - 1).abs().max()) <= 1e-15
    torch.testing.assert_close(_angle(goal[0], demo[-1]), r.norm(), rtol=0, atol=1e-12)
    dmp.set_parameters(r)
    torch.testing.assert_close(dmp.get_parameters(), r, rtol=0, atol=1e-12)  # round trip: the origin stays
    torch.testing.assert_close(dmp.goal.detach(), goal[0], rtol=0, atol=1e-15)


def test_reproduction_no_worse_than_movement_primitives():
    mp = pytest.importorskip("movement_primitives.dmp")
    demo, dt = _demo()
    t = np.arange(demo.shape[0]) * dt
    peer = mp.CartesianDMP(execution_time=float(t[-1]), dt=dt, n_weights_per_dim=30)
    peer.imitate(t, np.concatenate([np.zeros((len(t), 3)), demo.numpy()], axis=1))
    _, peer_y = peer.open_loop()
    peer_error = float(_angle(torch.as_tensor(peer_y[:, 3:]), demo).max())
    ours = QuaternionDMP.from_demonstration(demo, dt, 30).rollout(demo.shape[0], dt)
    our_error = float(_angle(ours.quat, demo).max())
    assert our_error <= peer_error, (our_error, peer_error)


def test_bad_arguments_raise():
    dmp = QuaternionDMP(5, dtype=F64)
    with pytest.raises(ValueError, match=r"demo: expected 4 DoFs"):
        QuaternionDMP.from_demonstration(torch.zeros(10, 3), 0.01, 5)
    with pytest.raises(ValueError, match="demo: expected finite unit quaternions"):
        QuaternionDMP.from_demonstration(torch.ones(10, 4), 0.01, 5)
    with pytest.raises(ValueError, match="goal: expected finite unit quaternions"):
        dmp.rollout(10, 0.01, goal=torch.tensor([float("nan"), 0, 0, 1.0]))
    with pytest.raises(ValueError, match="y0: expected unit quaternions"):
        QuaternionDMP(5, y0=torch.zeros(3))
    with pytest.raises(ValueError, match=r"coupling: expected shape \[\*batch, 10, 3\]"):
        dmp.rollout(10, 0.01, coupling=torch.zeros(10, 6))
    with pytest.raises(ValueError, match="coupling: expected finite"):
        dmp.rollout(10, 0.01, coupling=torch.full((10, 3), float("nan")))
    with pytest.raises(ValueError, match=r"weights: expected shape \[\*batch, 3, 5\]"):
        dmp.rollout(10, 0.01, weights=torch.zeros(4, 5))
    with pytest.raises(ValueError, match="n_basis"):
        QuaternionDMP(2.5)
    with pytest.raises(ValueError, match="dt"):
        dmp.rollout(10, float("inf"))
    with pytest.raises(ValueError, match="theta"):
        dmp.unflatten(torch.zeros(14))


def test_a_rollout_beyond_the_stability_limit_of_its_integration_warns():
    """The attractor is explicit in the scheme: at dt / tau = 0.2 a 0.05 rad step converges to the goal, at 0.3 it
    diverges (was silent), and the linearised scheme's spectral radius crosses 1 in between."""
    goal = quat_exp(torch.tensor([0.0, 0.0, 0.05], dtype=F64))
    dmp = QuaternionDMP(5, goal=goal, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert float(_angle(dmp.rollout(200, 0.2).quat[-1], goal)) < 1e-9
    with pytest.warns(UserWarning, match=r"dt / tau = 0.3 is beyond the stability limit"):
        assert float(_angle(dmp.rollout(134, 0.3).quat[-1], goal)) > 0.1
    assert dmp._step_growth(0.23) < 1 < dmp._step_growth(0.25)
