"""Rhythmic DMP: imitation of one period, periodicity, the limit cycle attracting perturbed starts, frequency
scaling, the two rollout paths, gradients and error paths."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mpskills.primitives import RhythmicDMP, normalised_von_mises, periodic_finite_difference, von_mises_centres

F64 = torch.float64


def _periodic_demo(n_steps: int, period: float) -> tuple[torch.Tensor, float]:
    """One period (first sample not repeated) of a two-DoF, three-harmonic signal: `([T, 2], dt)`."""
    dt = period / n_steps
    phi = 2 * math.pi * torch.arange(n_steps, dtype=F64) / n_steps
    demo = torch.stack([
        0.5 + torch.sin(phi) + 0.3 * torch.cos(2 * phi),
        -0.2 + 0.4 * torch.cos(phi) - 0.2 * torch.sin(3 * phi),
    ], dim=-1)
    return demo, dt


def _rms_over_range(pos, demo):
    return (((pos - demo) ** 2).mean(-2).sqrt() / (demo.amax(-2) - demo.amin(-2))).max()


@pytest.mark.parametrize("n_basis", [30, 50])
def test_imitates_one_period_and_repeats_it(n_basis):
    demo, dt = _periodic_demo(400, period=0.8)
    dmp = RhythmicDMP.from_demonstration(demo, dt=dt, n_basis=n_basis)
    assert float(dmp.period) == pytest.approx(0.8)
    assert torch.allclose(dmp.goal, demo.mean(0))
    traj = dmp.rollout(3 * 400, dt)
    periods = traj.pos.detach().reshape(3, 400, 2)
    assert _rms_over_range(periods, demo.expand(3, 400, 2)) <= 0.01


def test_limit_cycle_attracts_a_perturbed_start():
    demo, dt = _periodic_demo(400, period=0.8)
    dmp = RhythmicDMP.from_demonstration(demo, dt=dt, n_basis=40)
    traj = dmp.rollout(3 * 400, dt, y0=demo[0] + torch.tensor([0.5, -0.4], dtype=F64), yd0=torch.zeros(2, dtype=F64))
    error = (traj.pos.detach().reshape(3, 400, 2) - demo).abs().amax(dim=(-2, -1))  # per period
    assert error[0] >= 0.5 - 1e-9 and error[1:].max() <= 1e-3


def test_canonical_amplitude_converges_to_r0_and_scales_the_oscillation():
    demo, dt = _periodic_demo(400, period=0.8)
    fitted = RhythmicDMP.from_demonstration(demo, dt=dt, n_basis=40)
    doubled = RhythmicDMP(2, 40, weights=fitted.weights, goal=fitted.goal, y0=fitted.y0, yd0=fitted.yd0,
                          tau=fitted.tau, r0=2.0, r_start=1.0)
    t = torch.arange(5 * 400, dtype=F64) * dt
    r = doubled.canonical_amplitude(t)
    assert float(r[0]) == 1.0 and abs(float(r[-1]) - 2.0) <= 1e-6
    late = doubled.rollout(5 * 400, dt).pos.detach()[-400:]
    # the transformation system is linear: doubling the forcing doubles the oscillation around the anchor
    goal = fitted.goal.detach()
    expected = goal + 2 * (demo - goal)
    assert (late - expected).abs().max() <= 2e-3 * float(expected.abs().max())


def test_frequency_scaling_halves_the_period():
    demo, dt = _periodic_demo(400, period=0.8)
    dmp = RhythmicDMP.from_demonstration(demo, dt=dt, n_basis=40)
    fast = dmp.rollout(3 * 200, dt, tau=dmp.tau / 2, yd0=2 * dmp.yd0)
    assert (fast.pos.detach()[-200:] - demo[::2]).abs().max() <= 1e-3


def test_rollout_matches_solve_ivp():
    demo, dt = _periodic_demo(400, period=0.8)
    dmp = RhythmicDMP.from_demonstration(demo, dt=dt, n_basis=30)
    w, g, y0, yd0 = (v.detach().numpy() for v in (dmp.weights, dmp.goal, dmp.y0, dmp.yd0))
    tau, c, h = float(dmp.tau), dmp.centres.numpy(), dmp.widths.numpy()

    def rhs(t, state):
        y, z = state[:2], state[2:]
        psi = np.exp(h * (np.cos(t / tau - c) - 1))
        return np.concatenate([z / tau, (dmp.alpha_z * (dmp.beta_z * (g - y) - z) + w @ (psi / psi.sum())) / tau])

    t_eval = np.arange(800) * dt
    sol = solve_ivp(rhs, (0, t_eval[-1]), np.concatenate([y0, tau * yd0]), t_eval=t_eval, method="DOP853",
                    rtol=1e-11, atol=1e-12)
    assert np.abs(dmp.rollout(800, dt).pos.detach().numpy() - sol.y[:2].T).max() <= 1e-4


def test_two_paths_agree_and_gradcheck():
    demo, dt = _periodic_demo(40, period=1.0)
    dmp = RhythmicDMP.from_demonstration(torch.stack([demo, 0.5 * demo]), dt=dt, n_basis=6)
    basis = dmp.rollout(80, dt)
    stepped = dmp.rollout(80, dt, coupling=torch.zeros(80, 2, dtype=F64))
    for a, b in zip(basis, stepped):
        assert (a - b).abs().max() <= 1e-6 * float(b.detach().abs().max())
    tau = dmp.tau.clone().requires_grad_()
    w = dmp.weights.detach()[0].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda w, tau: dmp.rollout(10, dt, weights=w, tau=tau).pos, (w, tau), fast_mode=True)


def test_von_mises_kernels_are_periodic_and_normalised():
    centres, concentrations = von_mises_centres(12, dtype=F64)
    phi = torch.linspace(0, 2 * math.pi, 50, dtype=F64)
    kernels = normalised_von_mises(phi, centres, concentrations)
    assert torch.allclose(kernels.sum(-1), torch.ones(50, dtype=F64))
    assert torch.allclose(kernels[0], kernels[-1], atol=1e-12)
    assert int(kernels[0].argmax()) == 0 and int(normalised_von_mises(centres[5], centres, concentrations).argmax()) == 5


def test_periodic_finite_difference_is_second_order():
    n = 200
    t = torch.arange(n, dtype=F64) / n
    y = torch.sin(2 * math.pi * t)[:, None]
    error = (periodic_finite_difference(y, 1 / n) - 2 * math.pi * torch.cos(2 * math.pi * t)[:, None]).abs().max()
    assert error <= (2 * math.pi) ** 3 / n**2 / 6 * 1.01


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="r0"):
        RhythmicDMP(2, 5, r0=0.0)
    with pytest.raises(ValueError, match="at least 3 samples"):
        RhythmicDMP.from_demonstration(torch.zeros(2, 2), dt=0.01, n_basis=5)
    bad = torch.zeros(3, 50, 2)
    bad[1, 7, 0] = float("inf")
    with pytest.raises(ValueError, match=r"batch index \(1,\)"):
        RhythmicDMP.from_demonstration(bad, dt=0.01, n_basis=5)
