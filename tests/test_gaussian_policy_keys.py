"""GaussianPolicy draws its per-step noise from the episode keys: deterministic, split-invariant, standard normal.

References: an independent splitmix64 on Python ints with scipy's inverse normal CDF for the keyed noise; the old
formula ``mean + std * torch.randn(shape, generator=...)`` for an explicit generator and for key-less TensorDicts;
``env.rollout`` of one env with ``num_envs = B`` for the collectors. Tolerances: bitwise (``rtol = atol = 0``)
wherever both sides run the same arithmetic (the same rows in another split, another backend, the same
``(key, time)``); 1e-14 against the scipy reference (two implementations of ``Phi^-1``); the statistics to 4
standard errors and a Kolmogorov-Smirnov p > 1e-3 (false alarms at most about once in a thousand key sets; the key
sets here are fixed, so the test is deterministic).
"""

import functools
import multiprocessing
import struct

import numpy as np
import pytest
import scipy.special
import scipy.stats
import torch
from tensordict import TensorDict

from mpskills.collect import make_collector
from mpskills.policies import GaussianPolicy
from mpskills.random import (STREAM_ACTION, STREAM_COUPLING, STREAM_EXPLORATION, STREAM_SCENE, STREAM_START,
                             episode_keys, keyed_normal, step_keys)
from mpskills.sim import make_env

D64 = torch.float64
MASK, GAMMA = (1 << 64) - 1, 0x9E3779B97F4A7C15
DT = 0.01  # a control period, as the envs' clock advances


def _mix(z: int) -> int:
    """splitmix64's finaliser on Python's unbounded ints."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def _reference_noise(key: int, time: float, dims: int) -> list[float]:
    """The documented formula, independently: ``k_t = mix(k + mix(bits(t) + g))``, then stream ``STREAM_ACTION``'s
    ``b_j = mix(mix(k_t + mix(s)) + (j + 1) g)``, ``u_j = (floor(b_j / 2^11) + 1/2) 2^-53``, ``Phi^-1(u_j)``."""
    bits = struct.unpack("<Q", struct.pack("<d", time + 0.0))[0]
    k_t = _mix((key + _mix((bits + GAMMA) & MASK)) & MASK)
    base = _mix((k_t + _mix(STREAM_ACTION)) & MASK)
    words = [_mix((base + (j + 1) * GAMMA) & MASK) for j in range(dims)]
    return [float(scipy.special.ndtri(((w >> 11) + 0.5) * 2.0**-53)) for w in words]


def _policy(dims=3, std=1.0, dtype=D64, bias=None):
    """A GaussianPolicy on ``"q"`` whose mean is a zero-initialised linear map (plus ``bias``)."""
    linear = torch.nn.Linear(dims, dims, dtype=dtype)
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.zero_() if bias is None else linear.bias.copy_(torch.as_tensor(bias, dtype=dtype))
    return GaussianPolicy(linear, std, in_keys=("q",), learn_std=False)


def _steps(keys: torch.Tensor, times: torch.Tensor, dims=3, dtype=D64) -> TensorDict:
    """A TensorDict of ``[n]`` steps with the env's keys ``[n, 1]`` int64 and times ``[n, 1]``."""
    n = keys.shape[0]
    return TensorDict({"q": torch.randn(n, dims, dtype=dtype, generator=torch.Generator().manual_seed(1)),
                       "episode_key": keys.reshape(n, 1), "time": times.reshape(n, 1).to(dtype)}, batch_size=[n])


def _noise(policy, td) -> torch.Tensor:
    """``(a - mu) / sigma`` of one forward pass (``mu`` = the bias: the linear map is zero)."""
    out = policy(td.clone())
    return (out["action"] - policy.mean_module.bias.detach()) / policy.std


# ------------------------------------------------------------------------------------------------ (a) statistics
def test_keyed_noise_is_standard_normal_and_independent():
    """2000 episodes x 10 steps x 3 dims: mean/std within 4 standard errors, KS p > 1e-3; |corr| < 4 / sqrt(n)
    between consecutive steps, between dimensions, between neighbouring episodes at the same step, and against
    the episode-level streams of the same keys (the DMP's coupling noise, the search's theta)."""
    E, T, A = 2000, 10, 3
    keys = episode_keys(11, torch.arange(E))
    times = torch.arange(T, dtype=D64) * DT
    policy = _policy(A)
    steps = [_noise(policy, _steps(keys, times[t].expand(E))) for t in range(T)]
    z = torch.stack(steps, 1)  # [E, T, A]
    n = z.numel()
    assert abs(z.mean().item()) < 4 / n**0.5
    assert abs(z.std().item() - 1) < 4 / (2 * n) ** 0.5
    assert scipy.stats.kstest(z.flatten().numpy(), "norm").pvalue > 1e-3
    for d in range(A):  # each dimension on its own too
        assert scipy.stats.kstest(z[..., d].flatten().numpy(), "norm").pvalue > 1e-3
    coupling = keyed_normal(keys, (A,), STREAM_COUPLING)
    theta = keyed_normal(keys, (A,), STREAM_EXPLORATION)
    pairs = [(z[:, :-1], z[:, 1:]),  # consecutive steps
             (z[:, :, 0], z[:, :, 1]), (z[:, :, 1], z[:, :, 2]),  # dimensions
             (z[:-1], z[1:]),  # neighbouring episodes, same step
             (z[:, 0], coupling), (z[:, 0], theta)]  # other streams of the same key
    for a, b in pairs:
        a, b = a.flatten().numpy(), b.flatten().numpy()
        assert abs(np.corrcoef(a, b)[0, 1]) < 4 / len(a) ** 0.5
    # no two steps of an episode repeat their noise (distinct times give distinct step keys)
    assert z[:, :, 0].unique().numel() == E * T
    # the step keys themselves: distinct over all E * T steps
    flat_keys = step_keys(keys.repeat_interleave(T), times.repeat(E))
    assert flat_keys.unique().numel() == E * T


def test_keyed_noise_matches_independent_reference_and_dtype():
    """The formula of mpskills.random's docstring on Python ints + scipy's ndtri (1e-14), float32 = float64 cast."""
    keys = episode_keys(3, torch.tensor([0, 1, 5, 2**33]))
    times = torch.tensor([0.0, DT, 17 * DT, 1.2345], dtype=D64)
    z = _noise(_policy(4), _steps(keys, times, dims=4))
    expected = torch.tensor([_reference_noise(k & MASK, t, 4) for k, t in zip(keys.tolist(), times.tolist())],
                            dtype=D64)
    torch.testing.assert_close(z, expected, rtol=0, atol=1e-14)
    policy32 = _policy(4, dtype=torch.float32)
    out = policy32(_steps(keys, times, dims=4, dtype=torch.float32))
    assert out["action"].dtype == torch.float32
    # float32 times are taken exactly to float64: the float32 clock's draws, cast
    times32 = times.float().double()
    expected32 = keyed_normal(step_keys(keys, times32), (4,), STREAM_ACTION).float()
    torch.testing.assert_close(out["action"], expected32, rtol=0, atol=0)
    if torch.cuda.is_available():
        policy_gpu = _policy(4).cuda()
        on_gpu = policy_gpu(_steps(keys, times, dims=4).cuda())["action"]
        assert on_gpu.device.type == "cuda"
        torch.testing.assert_close(on_gpu.cpu(), expected, rtol=0, atol=1e-14)


# ------------------------------------------------------------------------------------------------ (b) any split
def test_any_split_of_the_batch_gives_the_same_rows():
    """Halves, a permutation, single rows and a [B, T] block of steps: each row bitwise the same."""
    B, T, A = 12, 5, 3
    keys = episode_keys(4, torch.arange(100, 100 + B))
    times = (torch.arange(B) % 4).to(D64) * DT  # rows at different steps, as after staggered resets
    policy = _policy(A, std=0.7, bias=[0.1, -0.2, 0.3])
    td = _steps(keys, times)
    full = policy(td.clone())["action"]
    halves = torch.cat([policy(td[:5].clone())["action"], policy(td[5:].clone())["action"]])
    torch.testing.assert_close(halves, full, rtol=0, atol=0)
    order = torch.randperm(B, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(policy(td[order].clone())["action"], full[order], rtol=0, atol=0)
    singles = torch.cat([policy(td[i:i + 1].clone())["action"] for i in range(B)])
    torch.testing.assert_close(singles, full, rtol=0, atol=0)
    # a [B, T] TensorDict of whole episodes equals T calls on [B] steps
    grid = (torch.arange(T, dtype=D64) * DT).expand(B, T)
    block = TensorDict({"q": torch.zeros(B, T, A, dtype=D64), "episode_key": keys[:, None, None].expand(B, T, 1),
                        "time": grid[..., None]}, batch_size=[B, T])
    by_step = torch.stack([policy(_steps(keys, grid[:, t].contiguous()))["action"] for t in range(T)], 1)
    out = policy(block)
    torch.testing.assert_close(out["action"], by_step, rtol=0, atol=0)
    torch.testing.assert_close(out["action_log_prob"], policy.log_prob(out), rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------ (c) keys and times
def test_same_key_and_time_same_noise_other_key_or_time_other_noise():
    keys = episode_keys(9, torch.arange(6))
    times = torch.full((6,), 3 * DT, dtype=D64)
    policy = _policy()
    first = _noise(policy, _steps(keys, times))
    torch.testing.assert_close(_noise(policy, _steps(keys, times)), first, rtol=0, atol=0)
    # the same (key, time) in two rows of one batch: the same noise
    twice = _noise(policy, _steps(keys[[2, 2]], times[[2, 2]]))
    torch.testing.assert_close(twice, first[[2, 2]], rtol=0, atol=0)
    # -0.0 is the step at 0.0
    zeros = _noise(policy, _steps(keys, torch.zeros(6, dtype=D64)))
    torch.testing.assert_close(_noise(policy, _steps(keys, torch.full((6,), -0.0, dtype=D64))), zeros, rtol=0, atol=0)
    # another time (the next step, or one ulp later), another key, another seed: other noise in every element
    one_ulp = torch.nextafter(times, torch.full_like(times, 1.0))
    other_seed = episode_keys(10, torch.arange(6))
    for other in (_noise(policy, _steps(keys, times + DT)), _noise(policy, _steps(keys, one_ulp)),
                  _noise(policy, _steps(keys.roll(1), times)), _noise(policy, _steps(other_seed, times)), zeros):
        assert bool((other != first).all())
    # not the episode-level streams of the same keys either
    for stream in (STREAM_START, STREAM_EXPLORATION, STREAM_COUPLING, STREAM_SCENE):
        assert bool((keyed_normal(keys, (3,), stream) != first).all())


# ------------------------------------------------------------------------------------------------ (d) unchanged paths
def test_explicit_generator_and_keyless_tensordicts_keep_the_old_formula():
    """``mean + std * torch.randn(mean.shape, generator=g)`` bitwise: with a generator (keys or not), and from torch's
    global generator for a TensorDict without ``"episode_key"``."""
    std = torch.tensor([0.5, 2.0, 1.5], dtype=D64)
    linear = torch.nn.Linear(3, 3, dtype=D64)
    policy = GaussianPolicy(linear, std, in_keys=("q",))
    keys = episode_keys(0, torch.arange(4))
    keyed = _steps(keys, torch.zeros(4, dtype=D64))
    with torch.no_grad():
        mean = linear(keyed["q"])
    for td in (keyed, keyed.exclude("episode_key", "time")):
        out = policy(td.clone(), generator=torch.Generator().manual_seed(5))
        expected = mean + std * torch.randn(mean.shape, generator=torch.Generator().manual_seed(5), dtype=D64)
        torch.testing.assert_close(out["action"], expected, rtol=0, atol=0)
    keyless = TensorDict({"q": keyed["q"]}, batch_size=[4])
    torch.manual_seed(123)
    out = policy(keyless.clone())
    torch.manual_seed(123)
    expected = mean + std * torch.randn(mean.shape, dtype=D64)
    torch.testing.assert_close(out["action"], expected, rtol=0, atol=0)
    reference = torch.distributions.Normal(mean, std).log_prob(expected).sum(-1)
    torch.testing.assert_close(out["action_log_prob"], reference, rtol=0, atol=1e-12)
    # the keyed path leaves torch's global generator alone
    torch.manual_seed(7)
    policy(keyed.clone())
    after = torch.rand(1)
    torch.manual_seed(7)
    torch.testing.assert_close(after, torch.rand(1), rtol=0, atol=0)


# ------------------------------------------------------------------------------------------------ (e) end to end
HORIZON, B, SEED, STD = 6, 4, 7, 2.0


def _env_fn(num_envs, **kwargs):
    return functools.partial(make_env, "via_point", robot="planar3", num_envs=num_envs, horizon=HORIZON,
                             init_noise=0.05, **kwargs)


def _prepare(policy, t):
    """The policy of batch ``t`` (a learner's update between batches: the mean's bias moves)."""
    with torch.no_grad():
        policy.mean_module.bias.fill_(0.5 * t)


@functools.cache
def _reference():
    """Batches t = 0, 1: one env.rollout of B envs, the same seed (episodes t B .. t B + B - 1)."""
    env, policy = _env_fn(B, seed=SEED)(), _policy(std=STD)
    batches = []
    for t in range(2):
        _prepare(policy, t)
        with torch.no_grad():
            batches.append(env.rollout(HORIZON, policy, break_when_any_done=False))
    env.close()
    return batches


def _collect(backend, num_envs, **kwargs):
    policy = _policy(std=STD)
    _prepare(policy, 0)
    collector = make_collector(_env_fn(num_envs), policy, B, backend=backend, total_batches=2, seed=SEED, **kwargs)
    out = []
    try:
        for t, batch in enumerate(collector):
            out.append(batch.clone())
            _prepare(policy, t + 1)
    finally:
        collector.shutdown()
    assert len(out) == 2
    return out


def _assert_same(batches, reference):
    keys = ["action", "action_log_prob", "q", "qd", "ee_pos", "time", "episode", "episode_key",
            ("next", "q"), ("next", "qd"), ("next", "reward"), ("next", "time"), ("next", "done")]
    for batch, rollout in zip(batches, reference, strict=True):
        assert batch.shape == rollout.shape == (B, HORIZON)
        for key in keys:
            torch.testing.assert_close(batch[key], rollout[key], rtol=0, atol=0, msg=lambda m, key=key: f"{key}: {m}")
    for t, batch in enumerate(batches):
        assert batch["episode"][:, :, 0].tolist() == [[t * B + i] * HORIZON for i in range(B)]


def test_reference_rollout_draws_from_the_keys():
    """The reference itself: each action is bias + std * keyed_normal(step_keys(key, time)), different per step."""
    std = _policy(std=STD).std  # exp(log 2) in float64 (the log taken in float32): within 1e-8 of 2, not 2
    for t, rollout in enumerate(_reference()):
        keys, times = rollout["episode_key"].reshape(-1), rollout["time"].reshape(-1)
        noise = keyed_normal(step_keys(keys, times), (3,), STREAM_ACTION).reshape(B, HORIZON, 3)
        torch.testing.assert_close(rollout["action"], 0.5 * t + std * noise, rtol=0, atol=0)
        assert rollout["action"].reshape(-1, 3).unique(dim=0).shape[0] == B * HORIZON
        assert rollout["time"][:, 0].eq(0).all() and (rollout["time"][:, 1:] > rollout["time"][:, :-1]).all()


def test_local_collector_matches_rollout():
    """One process, two envs: the B episodes as two rounds of two."""
    _assert_same(_collect("local", 2), _reference())


@pytest.fixture(scope="module")
def forkserver():
    """Workers forked from a server that imported mpskills once (as tests/test_collect.py's backend tests)."""
    previous = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method("forkserver", force=True)
    multiprocessing.set_forkserver_preload(["mpskills.collect", "mpskills.sim", "mpskills.policies"])
    yield
    multiprocessing.set_start_method(previous, force=True)


def test_multiprocess_collector_matches_local_and_rollout(forkserver):
    """Two worker processes with two envs each: bitwise the local collector's and the rollout's episodes."""
    batches = _collect("multiprocess", 2, num_workers=2)
    _assert_same(batches, _reference())
    _assert_same(batches, _collect("local", 2))



def test_a_deterministic_exploration_type_runs_the_mean():
    """Under DETERMINISTIC, MODE or MEAN (an evaluation, ``make_collector(exploration_type=...)``) the action is the mean
    itself and nothing is drawn, as ``DMPPolicy`` runs its search's mean; it sampled before."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    policy = _policy(std=STD, bias=[0.1, -0.2, 0.3])
    td = TensorDict({"q": torch.randn(5, 3, dtype=D64), "episode_key": torch.arange(5)[:, None],
                     "time": torch.full((5, 1), 0.02, dtype=D64)}, batch_size=[5])
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        torch.manual_seed(3)
        with set_exploration_type(kind):
            out = policy(td.clone())
        after = torch.rand(1)
        torch.manual_seed(3)
        torch.testing.assert_close(after, torch.rand(1), rtol=0, atol=0)  # the global generator untouched
        mean = policy.mean_module(td["q"]).detach()
        torch.testing.assert_close(out["action"], mean, rtol=0, atol=0)
        expected = torch.distributions.Normal(mean, policy.std.detach()).log_prob(mean).sum(-1)
        torch.testing.assert_close(out["action_log_prob"], expected, rtol=1e-12, atol=1e-12)
    with set_exploration_type(ExplorationType.RANDOM):
        assert not torch.equal(policy(td.clone())["action"], mean)
    policy = _policy(std=STD)  # end to end: the collector's deterministic batches are the mean's (zero) torques
    collector = make_collector(_env_fn(2), policy, B, total_batches=1, seed=SEED,
                               exploration_type=ExplorationType.DETERMINISTIC)
    try:
        (batch,) = list(collector)
    finally:
        collector.shutdown()
    assert batch["action"].abs().max().item() == 0.0

# ------------------------------------------------------------------------------------------------ (f) errors
def test_malformed_keys_and_times_are_refused():
    policy = _policy()
    keys = episode_keys(0, torch.arange(4))
    good = _steps(keys, torch.zeros(4, dtype=D64))
    with pytest.raises(ValueError, match=r"episode_key: expected an int64 tensor of shape \[4, 1\]"):
        policy(good.clone().set("episode_key", keys.reshape(4, 1).double()))
    with pytest.raises(ValueError, match=r"episode_key: expected an int64 tensor of shape \[4, 1\]"):
        policy(good.clone().set("episode_key", torch.stack([keys, keys], 1)))
    with pytest.raises(ValueError, match=r"episode_key: expected an int64 tensor of shape \[4, 1\]"):
        policy(good.clone().set("episode_key", keys.reshape(4, 1).int()))
    with pytest.raises(ValueError, match="time: the keyed noise"):
        policy(good.clone().exclude("time"))
    with pytest.raises(ValueError, match="time: the keyed noise"):
        policy(good.clone().set("time", torch.zeros(4, 1, dtype=torch.int64)))
    with pytest.raises(ValueError, match="time must be finite"):
        policy(good.clone().set("time", torch.full((4, 1), float("nan"), dtype=D64)))
    with pytest.raises(ValueError, match="time must be a floating tensor of the keys' shape"):
        step_keys(keys, torch.zeros(3, dtype=D64))
    with pytest.raises(ValueError, match="keys must be an int64 tensor"):
        step_keys(keys.double(), torch.zeros(4, dtype=D64))
