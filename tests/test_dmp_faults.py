"""DMP faults (issue 14 items 5-7 and 12, issue 11 sec. 4): amplitude scaling of demonstrations whose goal is close
to their start, the basis cache and the kernels, NaN overrides, bad counts and time steps, the rollout method."""

import math
import warnings

import pytest
import torch

from mpskills.primitives import DMP, PoseDMP, QuaternionDMP, RhythmicDMP

F64 = torch.float64


def _returning_stroke(span: float, n_steps=501) -> tuple[torch.Tensor, float]:
    """A loop of range ~1 that ends `span` from its start: `([T, 1], dt)` over 1 s."""
    dt = 1.0 / (n_steps - 1)
    t = torch.arange(n_steps, dtype=F64) * dt
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    return (0.2 + torch.sin(math.pi * s) + span * s)[:, None], dt


@pytest.mark.parametrize("span", [1e-7, 1e-5, 1e-3, 1e-2])
def test_small_span_demo_generalises_to_a_new_goal(span):
    demo, dt = _returning_stroke(span)
    with pytest.warns(UserWarning, match="not amplitude-scaled"):
        dmp = DMP.from_demonstration(demo, dt, 30)
    assert not bool(dmp.amplitude_scaled.any())
    assert float(dmp.weights.abs().max()) <= 1e5  # independent of the span (was up to 2e12)
    traj = dmp.rollout(1501, dt)
    assert float((traj.pos[:501] - demo).abs().max()) <= 1e-3  # still imitates
    moved = dmp.rollout(1501, dt, goal=demo[0] + 0.1).pos
    # bounded and sensible: the demonstrated loop (range 1) plus the attractor's 0.1 shift, ending at the new goal
    assert float((moved - demo[0]).abs().max()) <= 1.2 + 0.1
    assert float((moved[-1] - (demo[0] + 0.1)).abs()) <= 1e-3
    assert float((moved[:501] - traj.pos[:501]).abs().max()) <= 0.1 + 1e-3


def test_large_span_demo_is_amplitude_scaled_exactly():
    """A scaled DoF generalises by `y0 + (g' - y0) / (g - y0) (y - y0)`, the DMP's invariance (yd0 = 0)."""
    demo, dt = _returning_stroke(0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dmp = DMP.from_demonstration(demo, dt, 30)
    assert bool(dmp.amplitude_scaled.all())
    y0, g = demo[0], demo[-1]
    new = y0 + 2 * (g - y0)
    rest = torch.zeros(1, dtype=F64)
    expected = y0 + 2 * (dmp.rollout(501, dt, yd0=rest).pos - y0)
    torch.testing.assert_close(dmp.rollout(501, dt, goal=new, yd0=rest).pos, expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("shift", [1e-3, 1e-6, 1e-9, 0.0])
def test_a_goal_at_the_start_stops_the_forcing_continuously(shift):
    """A scaled DoF generalises by `y0 + (g' - y0) / (g - y0) (y - y0)` (yd0 = 0) for a goal `g'` as close to the
    start as you like: a goal at the start holds still (was: the unscaled forcing below |g' - y0| = 1e-8, a
    0.6 excursion of this 0.5-span demonstration)."""
    demo, dt = _returning_stroke(0.5)
    dmp = DMP.from_demonstration(demo, dt, 30)
    y0, g, rest = demo[0], demo[-1], torch.zeros(1, dtype=F64)
    expected = y0 + shift / (g - y0) * (dmp.rollout(501, dt, yd0=rest).pos - y0)
    torch.testing.assert_close(dmp.rollout(501, dt, goal=y0 + shift, yd0=rest).pos, expected, rtol=0, atol=1e-10)
    quaternion = QuaternionDMP.from_demonstration(_rotation_demo(), 0.005, 20)
    start = quaternion.y0.detach()
    held = quaternion.rollout(201, 0.005, goal=start, omega0=torch.zeros(3, dtype=F64)).quat
    torch.testing.assert_close(held, start.expand_as(held), rtol=0, atol=1e-12)


def test_a_primitive_made_with_its_goal_at_its_start_is_unscaled_there():
    dmp = DMP(2, 6, weights=torch.ones(2, 6, dtype=F64), goal=torch.tensor([0.5, 0.0], dtype=F64))
    assert dmp.amplitude_scaled.tolist() == [True, False]
    assert not bool(DMP(2, 6).amplitude_scaled.any()) and not bool(QuaternionDMP(4).amplitude_scaled.any())
    unscaled = DMP(2, 6, weights=torch.ones(2, 6, dtype=F64), goal=torch.tensor([0.5, 0.0], dtype=F64),
                   amplitude_scaling=False)
    start = torch.tensor([0.1, -0.2], dtype=F64)  # a measured start, as a policy's start_from_state gives
    torch.testing.assert_close(dmp.rollout(50, 0.01, y0=start).pos[:, 1], unscaled.rollout(50, 0.01, y0=start).pos[:, 1])


def _rotation_demo() -> torch.Tensor:
    """A 0.8 rad turn about a tilted axis, minimum jerk over 1 s: `[201, 4]`."""
    s = torch.linspace(0, 1, 201, dtype=F64)[:, None]
    axis = torch.tensor([1.0, 2.0, -0.5], dtype=F64) / math.sqrt(5.25)
    half = 0.4 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return torch.cat([torch.cos(half), torch.sin(half) * axis], -1)


def test_quaternion_axes_with_a_small_span_are_unscaled():
    t = torch.linspace(0, 1, 201, dtype=F64)[:, None]
    half_angle = torch.cat([0.4 * torch.sin(math.pi * t), 0.3 * t, 0 * t], -1) / 2  # axis 0 returns, 1 moves
    norm = half_angle.norm(dim=-1, keepdim=True)
    demo = torch.cat([torch.cos(norm), torch.sinc(norm / math.pi) * half_angle], -1)
    with pytest.warns(UserWarning, match="not amplitude-scaled"):
        dmp = QuaternionDMP.from_demonstration(demo, 0.005, 20)
    assert dmp.amplitude_scaled.tolist() == [False, True, False]


def test_changing_the_kernels_after_a_rollout_takes_effect():
    dmp = DMP(2, 10, weights=100 * torch.randn(2, 10, generator=torch.Generator().manual_seed(0), dtype=F64),
              goal=torch.tensor([1.0, -1.0], dtype=F64))
    before = dmp.rollout(300, 0.005).pos
    dmp.widths = dmp.widths * 0.5
    basis = dmp.rollout(300, 0.005, method="basis")
    stepped = dmp.rollout(300, 0.005, method="zoh")
    assert float((basis.pos - before).abs().max()) > 1e-3
    for a, b in zip(basis, stepped):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-9 * float(b.abs().max()))
    dmp.centres.mul_(0.9)  # in place too
    torch.testing.assert_close(dmp.rollout(300, 0.005).pos, dmp.rollout(300, 0.005, method="zoh").pos, rtol=0, atol=1e-9)


def test_rollout_method_is_explicit():
    dmp = DMP(2, 6, weights=torch.ones(2, 6, dtype=F64), goal=torch.tensor([1.0, 2.0], dtype=F64))
    coupling = torch.zeros(40, 2, dtype=F64)
    for a, b in zip(dmp.rollout(40, 0.01, method="zoh"), dmp.rollout(40, 0.01)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="method: 'basis' rolls out without coupling"):
        dmp.rollout(40, 0.01, coupling=coupling, method="basis")
    with pytest.raises(ValueError, match="method: expected 'basis', 'zoh'"):
        dmp.rollout(40, 0.01, method="euler")
    rhythmic = RhythmicDMP(2, 6, weights=torch.ones(2, 6, dtype=F64))
    for a, b in zip(rhythmic.rollout(40, 0.01, method="zoh"), rhythmic.rollout(40, 0.01, method="basis")):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["goal", "y0", "yd0", "weights", "coupling"])
def test_nan_overrides_raise_naming_the_argument(name):
    dmp = DMP(2, 4, dtype=F64)
    shapes = {"goal": (2,), "y0": (2,), "yd0": (2,), "weights": (2, 4), "coupling": (10, 2)}
    bad = torch.zeros(shapes[name], dtype=F64)
    bad.view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match=f"{name}: expected finite"):
        dmp.rollout(10, 0.01, **{name: bad})
    quaternion = QuaternionDMP(4, dtype=F64)
    with pytest.raises(ValueError, match="coupling: expected finite"):
        quaternion.rollout(10, 0.01, coupling=torch.full((10, 3), float("inf"), dtype=F64))


@pytest.mark.parametrize("make", [lambda n: DMP(2, n), lambda n: RhythmicDMP(2, n), lambda n: QuaternionDMP(n),
                                  lambda n: PoseDMP(n), lambda n: DMP(n, 5)])
def test_fractional_counts_raise(make):
    with pytest.raises(ValueError, match="n_basis|n_dofs"):
        make(2.5)
    with pytest.raises(ValueError, match="n_basis|n_dofs"):
        make(True)
    make(3.0)  # an integral float is fine


def test_non_finite_time_steps_raise_naming_dt():
    dmp = DMP(1, 4)
    for dt in (float("inf"), float("nan"), 0.0):
        with pytest.raises(ValueError, match="dt: expected a positive finite time step"):
            dmp.rollout(10, dt)
        with pytest.raises(ValueError, match="dt: expected a positive finite"):
            DMP.from_demonstration(torch.rand(10, 1), dt, 4)
    with pytest.raises(ValueError, match="n_steps"):
        dmp.rollout(2.5, 0.01)
