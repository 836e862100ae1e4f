"""Discrete DMP: rollout against solve_ivp, goal convergence, imitation accuracy, temporal scaling, the two
rollout paths (the basis one chunked against the one product), gradients and error paths."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mpskills.primitives import DMP, PoseDMP, QuaternionDMP, RhythmicDMP, Trajectory, finite_difference
from mpskills.primitives import dmp as dmp_module

F64 = torch.float64


def _min_jerk(t: torch.Tensor, start, goal) -> torch.Tensor:
    """Minimum-jerk profile from start to goal over t in [0, 1]: `[T, n]`."""
    s = t[:, None]
    return torch.as_tensor(start, dtype=t.dtype) + (torch.as_tensor(goal, dtype=t.dtype) - torch.as_tensor(start, dtype=t.dtype)) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def _random_dmp(n_dofs=3, n_basis=20, batch=(), seed=0, scale=200.0, **kwargs) -> DMP:
    gen = torch.Generator().manual_seed(seed)
    return DMP(
        n_dofs,
        n_basis,
        weights=scale * torch.randn(*batch, n_dofs, n_basis, generator=gen, dtype=F64),
        goal=torch.randn(*batch, n_dofs, generator=gen, dtype=F64),
        y0=torch.randn(*batch, n_dofs, generator=gen, dtype=F64),
        yd0=torch.randn(*batch, n_dofs, generator=gen, dtype=F64),
        **kwargs,
    )


def _solve_ivp_reference(dmp: DMP, t_eval: np.ndarray, tau: float) -> np.ndarray:
    """Positions of the continuous-time DMP ODE integrated by scipy (float64, tight tolerances): `[T, n_dofs]`."""
    w = dmp.weights.detach().numpy()
    g, y0, yd0 = (v.detach().numpy() for v in (dmp.goal, dmp.y0, dmp.yd0))
    scale = g - y0
    c, h = dmp.centres.numpy(), dmp.widths.numpy()
    az, bz, ax = dmp.alpha_z, dmp.beta_z, dmp.alpha_x

    def rhs(t, state):
        y, z = state[: dmp.n_dofs], state[dmp.n_dofs :]
        x = math.exp(-ax * t / tau)
        psi = np.exp(-h * (x - c) ** 2)
        f = w @ (psi / psi.sum()) * x * scale
        return np.concatenate([z / tau, (az * (bz * (g - y) - z) + f) / tau])

    sol = solve_ivp(rhs, (0.0, t_eval[-1]), np.concatenate([y0, tau * yd0]), t_eval=t_eval, method="DOP853",
                    rtol=1e-11, atol=1e-12)
    return sol.y[: dmp.n_dofs].T


@pytest.mark.parametrize("tau", [1.0, 0.7])
def test_rollout_matches_solve_ivp(tau):
    dmp = _random_dmp()
    n_steps, dt = 1500, 0.001
    traj = dmp.rollout(n_steps, dt, tau=tau)
    reference = _solve_ivp_reference(dmp, np.arange(n_steps) * dt, tau)
    assert np.abs(traj.pos.detach().numpy() - reference).max() <= 1e-4


def test_rollout_returns_trajectory_with_consistent_derivatives():
    dmp = _random_dmp(batch=(2,))
    traj = dmp.rollout(800, 0.001)
    assert isinstance(traj, Trajectory)
    assert traj.pos.shape == traj.vel.shape == traj.acc.shape == (2, 800, 3)
    assert torch.allclose(traj.pos[:, 0], dmp.y0) and torch.allclose(traj.vel[:, 0], dmp.yd0)
    # velocities and accelerations are the derivatives of the positions (central differences, O(dt^2))
    assert torch.allclose(finite_difference(traj.pos, 0.001)[:, 1:-1], traj.vel[:, 1:-1], atol=2e-3 * float(traj.vel.detach().abs().max()))
    assert torch.allclose(finite_difference(traj.vel, 0.001)[:, 1:-1], traj.acc[:, 1:-1], atol=2e-2 * float(traj.acc.detach().abs().max()))


def test_converges_to_goal_and_to_a_new_goal():
    dmp = _random_dmp(batch=(4,))
    n_steps, dt = 2500, 0.001  # 1.5 tau after the forcing has faded
    traj = dmp.rollout(n_steps, dt)
    assert (traj.pos[:, -1] - dmp.goal).abs().max() <= 1e-4
    assert traj.vel[:, -1].abs().max() <= 1e-3
    new_goal = dmp.goal.detach() + torch.tensor([0.5, -1.0, 2.0], dtype=F64)
    traj = dmp.rollout(n_steps, dt, goal=new_goal)
    assert (traj.pos[:, -1] - new_goal).abs().max() <= 1e-4


def _rms_over_range(traj_pos, demo):
    return (((traj_pos - demo) ** 2).mean(-2).sqrt() / (demo.amax(-2) - demo.amin(-2))).max()


@pytest.mark.parametrize("n_basis", [30, 50])
def test_imitation_of_min_jerk_and_sine(n_basis):
    t = torch.linspace(0, 1, 501, dtype=F64)
    demos = torch.stack([
        _min_jerk(t, [0.0, 1.0, -0.3], [1.0, -0.5, 0.8]),
        torch.stack([torch.sin(2 * math.pi * t), 0.3 * torch.sin(math.pi * t) + t, torch.cos(3 * t)], dim=-1),
    ])  # [2, T, 3]; the first sine DoF starts and ends at 0 (unscaled fallback) and starts moving
    dmp = DMP.from_demonstration(demos, dt=0.002, n_basis=n_basis)
    traj = dmp.rollout(501, 0.002)
    assert _rms_over_range(traj.pos.detach(), demos) <= 0.01
    assert torch.allclose(dmp.goal, demos[:, -1]) and torch.allclose(dmp.y0, demos[:, 0])
    assert float(dmp.tau) == pytest.approx(1.0)


def test_imitation_float32_follows_the_demo_dtype():
    t = torch.linspace(0, 1, 501)
    demo = _min_jerk(t, [0.0, 0.2], [1.0, -0.4])
    dmp = DMP.from_demonstration(demo, dt=0.002, n_basis=40)
    traj = dmp.rollout(501, 0.002)
    assert dmp.weights.dtype == traj.pos.dtype == torch.float32
    assert _rms_over_range(traj.pos.detach(), demo) <= 0.01


def test_imitation_with_given_derivatives_matches_the_analytic_ones():
    t = torch.linspace(0, 1, 401, dtype=F64)
    pos = torch.sin(2 * t)[:, None] + 0.1 * t[:, None]
    vel = 2 * torch.cos(2 * t)[:, None] + 0.1
    acc = -4 * torch.sin(2 * t)[:, None]
    exact = DMP.from_demonstration(pos, dt=0.0025, n_basis=30, vel=vel, acc=acc)
    estimated = DMP.from_demonstration(pos, dt=0.0025, n_basis=30)
    assert torch.allclose(exact.yd0, vel[0]) and torch.allclose(estimated.yd0, vel[0], atol=1e-4)
    assert torch.allclose(exact.rollout(401, 0.0025).pos, estimated.rollout(401, 0.0025).pos, atol=1e-4)


@pytest.mark.parametrize("cls", [DMP, RhythmicDMP])
def test_one_gemm_imitation_equals_the_explicit_forcing_target(cls):
    """The default path projects the demos once through the target's adjoint; passing the same finite-difference
    derivatives explicitly takes the textbook path (target f_target, then X^T f): the same fit."""
    gen = torch.Generator().manual_seed(4)
    t = torch.arange(300, dtype=F64) / 300
    demos = torch.sin(2 * math.pi * t[:, None] + torch.randn(3, 1, 2, generator=gen, dtype=F64)) + 0.3 * torch.cos(4 * math.pi * t)[:, None]
    adjoint = cls.from_demonstration(demos, 1 / 300, 20)
    vel = cls._derivative(demos, 1 / 300)
    explicit = cls.from_demonstration(demos, 1 / 300, 20, vel=vel, acc=cls._derivative(vel, 1 / 300))
    torch.testing.assert_close(adjoint.weights, explicit.weights, rtol=1e-9, atol=1e-9 * float(explicit.weights.abs().max()))
    torch.testing.assert_close(adjoint.yd0, explicit.yd0, rtol=0, atol=1e-10)


def test_batch_fit_equals_individual_fits():
    gen = torch.Generator().manual_seed(3)
    t = torch.linspace(0, 1, 301, dtype=F64)
    demos = torch.stack([_min_jerk(t, torch.randn(2, generator=gen, dtype=F64), torch.randn(2, generator=gen, dtype=F64)) for _ in range(6)])
    demos = demos + 0.05 * torch.sin(7 * t)[:, None]
    demos = demos.reshape(2, 3, 301, 2)
    batched = DMP.from_demonstration(demos, dt=1 / 300, n_basis=25)
    assert batched.weights.shape == (2, 3, 2, 25)
    for i in range(2):
        for j in range(3):
            single = DMP.from_demonstration(demos[i, j], dt=1 / 300, n_basis=25)
            assert torch.allclose(batched.weights[i, j], single.weights, rtol=1e-9, atol=1e-9)
    listed = DMP.from_demonstration(list(demos[0]), dt=1 / 300, n_basis=25)
    assert torch.allclose(listed.weights, batched.weights[0])


def test_temporal_scaling_equals_stretched_rollout():
    dmp = _random_dmp()
    dmp.yd0.zero_()  # yd0 is a physical velocity: only a movement starting at rest stretches exactly
    dt = 0.001
    slow = dmp.rollout(3000, dt, tau=2.0)
    fast = dmp.rollout(1500, dt, tau=1.0)
    assert (slow.pos[::2] - fast.pos).abs().max() <= 1e-3
    assert (2 * slow.vel[::2] - fast.vel).abs().max() <= 1e-3 * fast.vel.abs().max()


def test_two_rollout_paths_agree_in_float64():
    dmp = _random_dmp(batch=(3,))
    basis = dmp.rollout(700, 0.002)
    stepped = dmp.rollout(700, 0.002, coupling=torch.zeros(700, 3, dtype=F64))
    for a, b in zip(basis, stepped):
        assert (a - b).abs().max() <= 1e-6 * max(1.0, float(b.detach().abs().max()))


def test_coupling_equals_a_weight_perturbation_through_forcing_features():
    dmp = _random_dmp(batch=(2,))
    n_steps, dt = 600, 0.002
    delta = torch.randn(2, 3, dmp.n_basis, generator=torch.Generator().manual_seed(1), dtype=F64)
    features = dmp.forcing_features(n_steps, dt)
    assert features.shape == (n_steps, dmp.n_basis)
    coupling = (features @ delta.transpose(-1, -2)) * (dmp.goal - dmp.y0)[:, None, :]
    perturbed = dmp.rollout(n_steps, dt, weights=dmp.weights + delta)
    coupled = dmp.rollout(n_steps, dt, coupling=coupling)
    assert (perturbed.pos - coupled.pos).abs().max() <= 1e-9
    assert (perturbed.acc - coupled.acc).abs().max() <= 1e-7


def test_overrides_broadcast_over_the_batch():
    dmp = _random_dmp(batch=(4,))
    goals = torch.randn(5, 1, 3, dtype=F64)
    traj = dmp.rollout(50, 0.01, goal=goals)
    assert traj.pos.shape == (5, 4, 50, 3)
    one = dmp.rollout(50, 0.01, goal=goals[2, 0])
    assert torch.allclose(traj.pos[2], one.pos)
    coupled = dmp.rollout(50, 0.01, coupling=torch.zeros(5, 1, 50, 3, dtype=F64))
    assert coupled.pos.shape == (5, 4, 50, 3)


def test_amplitude_scaling_fallback_never_gives_nan():
    dmp = DMP(2, 10, weights=torch.ones(2, 10), goal=torch.tensor([1.0, 0.0]), y0=torch.tensor([0.0, 0.0]))
    traj = dmp.rollout(300, 0.005)
    assert torch.isfinite(torch.stack(traj)).all()
    unscaled = DMP(2, 10, weights=torch.ones(2, 10), goal=torch.tensor([1.0, 0.0]), amplitude_scaling=False)
    assert torch.allclose(traj.pos[:, 1], unscaled.rollout(300, 0.005).pos[:, 1])
    assert torch.allclose(dmp.amplitude(dmp.goal - dmp.y0), torch.tensor([1.0, 1.0]))


def test_dtype_and_parameters_follow_the_module():
    dmp = DMP(2, 8, dtype=torch.float32)
    assert dmp.rollout(20, 0.01).pos.dtype == torch.float32
    dmp64 = dmp.to(F64)
    traj = dmp64.rollout(20, 0.01, coupling=torch.zeros(20, 2, dtype=F64))
    assert traj.pos.dtype == F64
    names = {n for n, _ in dmp.named_parameters()}
    assert names == {"weights", "goal", "y0"}
    dmp.tau = 2.0
    assert float(dmp.tau) == 2.0 and "_tau" in dmp.state_dict()


def test_repr_and_tau_override_of_imitation():
    t = torch.linspace(0, 1, 201, dtype=F64)
    dmp = DMP.from_demonstration(_min_jerk(t, [0.0], [1.0]), dt=0.005, n_basis=10, tau=1.5)
    assert float(dmp.tau) == 1.5
    assert repr(dmp).startswith("DMP(n_dofs=1, n_basis=10, batch_shape=(), tau=1.5")


def test_basis_is_cached_and_rebuilt_for_new_settings():
    dmp = _random_dmp()
    with torch.inference_mode():
        first = dmp.trajectory_basis(100, 0.01)
    dmp.rollout(100, 0.01).pos.sum().backward()  # a basis cached under inference mode still serves autograd
    assert dmp.weights.grad is not None
    assert dmp.trajectory_basis(100, 0.01) is first
    assert dmp.trajectory_basis(100, 0.01, tau=2.0) is not first
    assert first.shape == (3, 100, dmp.n_basis + 3)


@pytest.mark.parametrize("coupled", [False, True])
def test_gradcheck_both_paths(coupled):
    dmp = _random_dmp(n_dofs=2, n_basis=4, scale=5.0)
    n_steps, dt = 12, 0.05
    coupling = torch.zeros(n_steps, 2, dtype=F64) if coupled else None

    def rollout(w, g, y0, tau):
        traj = dmp.rollout(n_steps, dt, goal=g, y0=y0, tau=tau, weights=w, coupling=coupling)
        return traj.pos, traj.vel, traj.acc

    inputs = tuple(v.detach().clone().requires_grad_() for v in (dmp.weights, dmp.goal, dmp.y0))
    tau = torch.tensor(0.8, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(rollout, (*inputs, tau), fast_mode=True)


@pytest.mark.parametrize(
    "demo, match",
    [
        (torch.zeros(2, dtype=F64), "demo: expected shape"),
        (torch.zeros(2, 3, dtype=F64), "at least 3 samples"),
        (torch.zeros(2, 2, 10, 3, dtype=F64).index_put_((torch.tensor(1), torch.tensor(0), torch.tensor(4), torch.tensor(2)), torch.tensor(float("nan"), dtype=F64)), r"batch index \(1, 0\)"),
        (torch.full((10, 2), float("inf"), dtype=F64), r"batch index \(\)"),
    ],
)
def test_bad_demonstrations_raise(demo, match):
    with pytest.raises(ValueError, match=match):
        DMP.from_demonstration(demo, dt=0.01, n_basis=5)


def test_bad_derivatives_and_sequences_raise():
    demo = torch.zeros(3, 20, 2, dtype=F64)
    with pytest.raises(ValueError, match="vel: expected the demonstration's shape"):
        DMP.from_demonstration(demo, 0.01, 5, vel=torch.zeros(3, 19, 2, dtype=F64))
    bad_acc = torch.zeros(3, 20, 2, dtype=F64)
    bad_acc[2, 3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"acc: NaN or inf .* batch index \(2,\)"):
        DMP.from_demonstration(demo, 0.01, 5, acc=bad_acc)
    with pytest.raises(ValueError, match=r"demo\[1\]: expected shape"):
        DMP.from_demonstration([torch.zeros(20, 2), torch.zeros(21, 2)], 0.01, 5)
    with pytest.raises(ValueError, match="ridge"):
        DMP.from_demonstration(demo, 0.01, 5, ridge=-1.0)


def test_bad_rollout_arguments_raise():
    dmp = DMP(3, 6)
    with pytest.raises(ValueError, match="n_steps"):
        dmp.rollout(0, 0.01)
    with pytest.raises(ValueError, match="dt"):
        dmp.rollout(10, -0.01)
    times = torch.linspace(0, 1, 10)  # sample times instead of one step: was "only one element tensors can be ..."
    with pytest.raises(ValueError, match=r"dt: expected one positive finite time step .* a Tensor of shape \(10,\)"):
        dmp.rollout(10, times)
    with pytest.raises(ValueError, match="dt: expected one positive finite time step"):
        DMP.from_demonstration(torch.rand(10, 3), times, 4)
    with pytest.raises(ValueError, match="dt: expected one positive finite time step"):
        QuaternionDMP.from_demonstration(torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(10, 4), None, 4)
    with pytest.raises(ValueError, match="tau"):
        dmp.rollout(10, 0.01, tau=0.0)
    with pytest.raises(ValueError, match="tau"):
        dmp.rollout(10, 0.01, tau=torch.ones(2))
    with pytest.raises(ValueError, match=r"goal: expected shape \[\*batch, 3\]"):
        dmp.rollout(10, 0.01, goal=torch.zeros(2))
    with pytest.raises(ValueError, match=r"weights: expected shape \[\*batch, 3, 6\]"):
        dmp.rollout(10, 0.01, weights=torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r"coupling: expected shape \[\*batch, 10, 3\]"):
        dmp.rollout(10, 0.01, coupling=torch.zeros(9, 3))
    with pytest.raises(ValueError, match="n_basis"):
        DMP(3, 0)
    with pytest.raises(ValueError, match="n_dofs"):
        DMP(0, 3)
    with pytest.raises(ValueError, match="y0: expected finite"):
        DMP(1, 3, y0=torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="tau"):
        DMP(1, 3).tau = -1.0


def _flat_parameter_primitives():
    """(primitive, parameter_names) pairs exercising every block of the flat-parameter interface."""
    rhythmic = RhythmicDMP(2, 8, weights=torch.randn(2, 8, generator=torch.Generator().manual_seed(1), dtype=F64),
                           goal=torch.tensor([0.3, -0.2], dtype=F64))
    gen = torch.Generator().manual_seed(3)
    quaternion = QuaternionDMP(6, weights=torch.randn(3, 6, generator=gen, dtype=F64),
                               goal=torch.tensor([0.8, 0.0, 0.6, 0.0], dtype=F64))
    pose = PoseDMP(6, weights=torch.randn(6, 6, generator=gen, dtype=F64), goal_pos=torch.ones(3, dtype=F64),
                   goal_quat=torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=F64))
    return [(_random_dmp(), ("weights",)), (_random_dmp(), ("goal", "weights")), (rhythmic, ("weights", "goal")),
            (quaternion, ("weights", "goal")), (pose, ("goal", "weights"))]


@pytest.mark.parametrize("index", range(5))
def test_flat_parameters_round_trip_and_drive_rollout(index):
    """theta = get_parameters() reproduces the rollout through unflatten; set_parameters(theta) = rollout(**unflatten(theta))."""
    primitive, names = _flat_parameter_primitives()[index]
    primitive.parameter_names = names
    assert primitive.parameter_names == names
    theta = primitive.get_parameters()
    assert theta.shape == (primitive.n_parameters,) and not theta.requires_grad
    reference = primitive.rollout(50, 0.01)
    for a, b in zip(primitive.rollout(50, 0.01, **primitive.unflatten(theta)), reference):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    new = theta + 0.1 * torch.randn(theta.shape, generator=torch.Generator().manual_seed(2), dtype=F64)
    batch = torch.stack([theta, new])  # [2, P] -> overrides with batch [2]
    overridden = primitive.rollout(50, 0.01, **primitive.unflatten(batch))
    primitive.set_parameters(new)
    torch.testing.assert_close(primitive.get_parameters(), new, rtol=0, atol=1e-12)
    for a, b, c in zip(overridden, reference, primitive.rollout(50, 0.01)):
        torch.testing.assert_close(a[0], b, rtol=0, atol=1e-10)
        torch.testing.assert_close(a[1], c, rtol=0, atol=1e-10)


def test_flat_parameters_layout_and_errors():
    dmp = _random_dmp(n_dofs=3, n_basis=4)
    assert dmp.parameter_names == ("weights",) and dmp.n_parameters == 12
    dmp.parameter_names = ("weights", "goal")
    theta = dmp.get_parameters()
    torch.testing.assert_close(theta, torch.cat([dmp.weights.detach().reshape(-1), dmp.goal.detach()]))
    overrides = dmp.unflatten(torch.zeros(5, 7, 15, dtype=F64))
    assert overrides["weights"].shape == (5, 7, 3, 4) and overrides["goal"].shape == (5, 7, 3)
    with pytest.raises(ValueError, match=r"theta: expected shape \[\*batch, 15\]"):
        dmp.unflatten(torch.zeros(14, dtype=F64))
    with pytest.raises(ValueError, match="theta"):
        dmp.set_parameters(torch.zeros(2, 15, dtype=F64))  # a batch the unbatched DMP cannot hold
    for bad in [("y0",), (), ("weights", "weights")]:
        with pytest.raises(ValueError, match="parameter_names"):
            dmp.parameter_names = bad


# ---------------------------------------------------------------- the chunked basis rollout (DMP._rollout_basis)
def _chunked_dmp(cls, batch, dtype, amplitude_scaling=True, scale=1e3, n_basis=50, seed=3, tau=0.35):
    """7 DoFs and 50 kernels (local enough to be chunked over a movement of duration tau), random goal/start/yd0,
    large weights."""
    gen = torch.Generator().manual_seed(seed)
    kwargs = dict(r0=1.5) if cls is RhythmicDMP else dict(amplitude_scaling=amplitude_scaling)
    goal, y0, yd0 = torch.randn(3, *batch, 7, generator=gen, dtype=F64)
    return cls(7, n_basis, weights=scale * torch.randn(*batch, 7, n_basis, generator=gen, dtype=F64), goal=goal, y0=y0,
               yd0=yd0, tau=tau if cls is DMP else 0.05, **kwargs).to(dtype)


def _one_product_reference(dmp, n_steps, dt) -> torch.Tensor:
    """The rollout as the one product `trajectory_basis @ (w s, g, y0, yd0)`, in float64: `[3, *batch, T, n_dofs]`."""
    twin = dmp.to(F64) if dmp.weights.dtype != F64 else dmp
    w, g, y0, yd0 = (v.detach().to(F64) for v in (dmp.weights, dmp.goal, dmp.y0, dmp.yd0))
    effective = w * twin.amplitude(g - y0)[..., None]
    shape = torch.broadcast_shapes(effective.shape[:-1], g.shape, y0.shape, yd0.shape)
    coefficients = torch.cat([effective.expand(*shape, dmp.n_basis), g.expand(shape)[..., None],
                              y0.expand(shape)[..., None], yd0.expand(shape)[..., None]], dim=-1)
    with torch.no_grad():
        return torch.einsum("ktp,...dp->k...td", twin.trajectory_basis(n_steps, dt), coefficients)


def _scale(reference: torch.Tensor) -> torch.Tensor:
    """The trajectory's scale: per quantity (pos, vel, acc) and episode, its largest magnitude over time and DoFs."""
    return reference.abs().amax(dim=(-2, -1), keepdim=True)


_CHUNKED_PRODUCT = dmp_module._chunked_product
CHUNKED_TOL = {F64: 1e-12, torch.float32: 1e-5}  # measured: up to 1.4e-13 (float64) and 5e-7 (float32)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("cls, amplitude_scaling", [(DMP, True), (DMP, False), (RhythmicDMP, False)])
@pytest.mark.parametrize("n_steps, length", [(1, 100), (2, 100), (2, 1), (99, 10), (100, 100), (101, 100), (1000, 100),
                                             (1234, 100)])
def test_chunked_product_equals_the_one_product(dtype, cls, amplitude_scaling, n_steps, length, monkeypatch):
    """`_chunked_product` against `trajectory_basis @ coefficients` in float64, for chunk lengths that divide
    `n_steps` and that leave a short last chunk, one chunk, and chunks of one step."""
    monkeypatch.setattr(dmp_module, "_CHUNK", length)
    dt = 0.001
    dmp = _chunked_dmp(cls, (3,), dtype, amplitude_scaling)
    w, g, y0, yd0 = (v.detach() for v in (dmp.weights, dmp.goal, dmp.y0, dmp.yd0))
    coefficients = torch.cat([w * dmp.amplitude(g - y0)[..., None], g[..., None], y0[..., None], yd0[..., None]],
                             dim=-1).view(-1, dmp.n_basis + 3)
    chunks = dmp._chunked_basis(n_steps, dt, dmp._resolve_tau(None))
    assert chunks.blocks.shape[:3] == (-(-n_steps // length), 3, length) and chunks.blocks.dtype == dtype
    out = dmp_module._chunked_product(chunks, coefficients, n_steps).view(3, n_steps, 3, 7).movedim(1, -2)
    reference = _one_product_reference(dmp, n_steps, dt)
    assert ((out.to(F64) - reference).abs() / _scale(reference)).max() <= CHUNKED_TOL[dtype]


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
@pytest.mark.parametrize("cls", [DMP, RhythmicDMP])
def test_rollout_goes_chunked_for_large_batches_and_equals_the_one_product(dtype, batch, cls, monkeypatch):
    """`rollout` takes the chunked product where the dispatch rule says (here from 1 column, so that small batch
    shapes go too), keeps its shapes and time-major memory, and equals the one product (float64) and ZOH stepping."""
    calls = []
    monkeypatch.setattr(dmp_module, "_CHUNKED_MIN_COLUMNS", 1)
    monkeypatch.setattr(dmp_module, "_chunked_product", lambda *a: calls.append(1) or _CHUNKED_PRODUCT(*a))
    n_steps, dt = 1234, 0.001
    dmp = _chunked_dmp(cls, batch, dtype, scale=1e4, tau=(n_steps - 1) * dt)  # an imitated DMP's duration
    with torch.no_grad():
        traj = dmp.rollout(n_steps, dt)
    assert len(calls) == 1
    reference = _one_product_reference(dmp, n_steps, dt)
    out = torch.stack(traj)
    assert out.shape == (3, *batch, n_steps, 7) and out.dtype == dtype
    assert all(x.movedim(-2, 0).is_contiguous() for x in traj)  # [T, *batch, n_dofs] memory
    assert ((out.to(F64) - reference).abs() / _scale(reference)).max() <= CHUNKED_TOL[dtype]
    if dtype == F64:
        with torch.no_grad():
            stepped = torch.stack(dmp.rollout(n_steps, dt, coupling=torch.zeros(n_steps, 7, dtype=F64)))
        assert ((out - stepped).abs() / _scale(stepped)).max() <= 1e-9
    # overrides broadcast as before: 2 goals over the batch
    goals = torch.randn(2, *([1] * len(batch)), 7, dtype=dtype)
    with torch.no_grad():
        two = dmp.rollout(n_steps, dt, goal=goals)
        one = dmp.rollout(n_steps, dt, goal=goals[1])
    assert two.pos.shape == (2, *batch, n_steps, 7)
    assert ((two.pos[1] - one.pos).abs().max() <= CHUNKED_TOL[dtype] * one.pos.abs().max())


def test_rollout_dispatch_rule():
    """The chunked product runs without an autograd graph, from 128 columns and beyond one chunk, for kernels local
    enough (50 here; with 20 every kernel stays active to the end of the movement, and with 50 in float64 all are
    active again once the phase is far past the last centre, where the normalised kernels tend to a fixed mixture:
    the one product)."""
    calls = []
    original = dmp_module._chunked_product

    def spy(*args):
        calls.append(args[1].shape[0])
        return original(*args)

    dmp_module._chunked_product = spy
    try:
        with torch.no_grad():
            _chunked_dmp(DMP, (19,), F64, tau=1.0).rollout(1000, 0.001)  # 133 columns: chunked
            _chunked_dmp(DMP, (18,), F64, tau=1.0).rollout(1000, 0.001)  # 126 columns: one product
            _chunked_dmp(DMP, (19,), F64, tau=1.0).rollout(100, 0.001)  # one chunk: one product
            _chunked_dmp(DMP, (19,), F64, tau=1.0, n_basis=20).rollout(1000, 0.001)  # every kernel active
            _chunked_dmp(DMP, (19,), F64, tau=0.35).rollout(1000, 0.001)  # phase far past the last centre
        _chunked_dmp(DMP, (19,), F64, tau=1.0).rollout(1000, 0.001)  # weights that require grad: one product
    finally:
        dmp_module._chunked_product = original
    assert calls == [133]


@pytest.mark.parametrize("cls", [DMP, RhythmicDMP])
def test_gradients_of_a_large_rollout_match_finite_differences_of_the_chunked_one(cls):
    """With grad the rollout is the one product (its autograd graph, `tau` included); its directional derivatives
    w.r.t. weights, goal, y0 and tau equal central differences of the chunked rollout (no grad), in float64."""
    n_steps, dt = 600, 0.001
    dmp = _chunked_dmp(cls, (20,), F64, scale=100.0, tau=(n_steps - 1) * dt)  # 140 columns
    gen = torch.Generator().manual_seed(5)
    probe = torch.randn(3, 20, n_steps, 7, generator=gen, dtype=F64)  # a random linear read-out of the rollout
    inputs = dict(weights=dmp.weights.detach(), goal=dmp.goal.detach(), y0=dmp.y0.detach(), tau=dmp.tau.detach())
    directions = {name: torch.randn(value.shape, generator=gen, dtype=F64) for name, value in inputs.items()}

    def loss(**overrides):
        return (torch.stack(dmp.rollout(n_steps, dt, **overrides)) * probe).sum()

    leaves = {name: value.clone().requires_grad_() for name, value in inputs.items()}
    with torch.no_grad():
        chunked = torch.stack(dmp.rollout(n_steps, dt))
    graph = dmp.rollout(n_steps, dt, **leaves)
    assert ((torch.stack(graph).detach() - chunked).abs() / _scale(chunked)).max() <= 1e-12
    grads = torch.autograd.grad(loss(**leaves), list(leaves.values()))
    for (name, value), grad in zip(inputs.items(), grads):
        h = 1e-6 * max(1.0, float(value.abs().max()))
        with torch.no_grad():
            up = loss(**{**inputs, name: value + h * directions[name]})
            down = loss(**{**inputs, name: value - h * directions[name]})
        numeric = (up - down) / (2 * h)
        analytic = (grad * directions[name]).sum()
        assert abs(float(numeric - analytic)) <= 1e-6 * max(1.0, abs(float(analytic))), name
