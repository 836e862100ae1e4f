"""mpskills.random: keyed draws are deterministic, split-invariant, well distributed and independent."""

import numpy as np
import pytest
import scipy.stats
import torch

from mpskills.random import (STREAM_COUPLING, STREAM_EXPLORATION, STREAM_START, episode_keys, keyed_normal,
                             keyed_uniform)

N = 4000  # episodes in the statistical checks


def _reference_mix(z: int) -> int:
    """splitmix64's finaliser on Python's unbounded ints (the reference for the int64 arithmetic)."""
    mask = (1 << 64) - 1
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return z ^ (z >> 31)


def test_keys_match_unsigned_reference():
    """int64 wrapping products and masked shifts give splitmix64 bit for bit (incl. negative words and seeds)."""
    seeds, episodes = [0, 1, 2**40 + 3, -5], [0, 1, 7, 2**33]
    gamma, mask = 0x9E3779B97F4A7C15, (1 << 64) - 1
    for seed in seeds:
        keys = episode_keys(seed, torch.tensor(episodes))
        expected = [_reference_mix((_reference_mix(seed & mask) + (e + 1) * gamma) & mask) for e in episodes]
        assert [k & mask for k in keys.tolist()] == expected
    # a known splitmix64 output: the first word of the generator seeded with 0 is mix(g)
    assert _reference_mix(gamma) == 0xE220A8397B1DCDAF


def test_deterministic_and_split_invariant():
    keys = episode_keys(3, torch.arange(10, 20))
    draws = keyed_normal(keys, (5, 2), STREAM_EXPLORATION)
    torch.testing.assert_close(keyed_normal(keys, (5, 2), STREAM_EXPLORATION), draws, rtol=0, atol=0)
    order = torch.randperm(10, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(keyed_normal(keys[order], (5, 2), STREAM_EXPLORATION), draws[order], rtol=0, atol=0)
    halves = torch.cat([keyed_normal(keys[:3], (5, 2), STREAM_EXPLORATION),
                        keyed_normal(keys[3:], (5, 2), STREAM_EXPLORATION)])
    torch.testing.assert_close(halves, draws, rtol=0, atol=0)
    # element j is the same for any shape holding it at the same row-major position
    torch.testing.assert_close(keyed_normal(keys, (10,), STREAM_EXPLORATION), draws.reshape(10, 10), rtol=0, atol=0)
    assert not torch.equal(episode_keys(4, torch.arange(10, 20)), keys)  # the seed matters


def test_distributions_against_scipy():
    """Mean/std within 4 standard errors; Kolmogorov-Smirnov p > 1e-3 (a false alarm once in a thousand seeds)."""
    keys = episode_keys(0, torch.arange(N))
    u = keyed_uniform(keys, (3,), STREAM_START)
    z = keyed_normal(keys, (3,), STREAM_EXPLORATION)
    assert u.dtype == z.dtype == torch.float64 and bool(((u > 0) & (u < 1)).all())
    n = u.numel()
    assert abs(u.mean().item() - 0.5) < 4 * (1 / 12) ** 0.5 / n**0.5
    assert abs(z.mean().item()) < 4 / n**0.5 and abs(z.std().item() - 1) < 4 / (2 * n) ** 0.5
    assert scipy.stats.kstest(u.flatten().numpy(), "uniform").pvalue > 1e-3
    assert scipy.stats.kstest(z.flatten().numpy(), "norm").pvalue > 1e-3


def test_streams_and_neighbouring_keys_are_uncorrelated():
    """|corr| < 4 / sqrt(n) (4 standard errors of a correlation between independent samples)."""
    keys = episode_keys(0, torch.arange(N))
    streams = [keyed_normal(keys, (2,), s).flatten().numpy() for s in (STREAM_START, STREAM_EXPLORATION, STREAM_COUPLING)]
    neighbours = keyed_normal(keys + 1, (2,), STREAM_START).flatten().numpy()  # keys one apart
    next_episode = keyed_normal(keys, (2,), STREAM_START)[1:].flatten().numpy()  # episodes one apart
    pairs = [(streams[0], streams[1]), (streams[1], streams[2]), (streams[0], streams[2]),
             (streams[0], neighbours), (streams[0][:-2], next_episode)]
    columns = keyed_normal(keys, (2,), STREAM_START)  # elements one apart within a row
    pairs.append((columns[:, 0].numpy(), columns[:, 1].numpy()))
    for a, b in pairs:
        assert abs(np.corrcoef(a, b)[0, 1]) < 4 / len(a) ** 0.5


def test_dtype_and_device_follow_the_arguments():
    keys = episode_keys(1, torch.arange(3))
    assert keyed_normal(keys, (2,), STREAM_START, dtype=torch.float32).dtype == torch.float32
    torch.testing.assert_close(keyed_normal(keys, (2,), STREAM_START, dtype=torch.float32),
                               keyed_normal(keys, (2,), STREAM_START).float(), rtol=0, atol=0)
    assert keyed_uniform(keys, (), STREAM_START).shape == (3,)
    if torch.cuda.is_available():
        on_gpu = keyed_normal(keys.cuda(), (4,), STREAM_START)
        assert on_gpu.device.type == "cuda"
        torch.testing.assert_close(on_gpu.cpu(), keyed_normal(keys, (4,), STREAM_START), rtol=0, atol=1e-15)


def test_errors():
    with pytest.raises(ValueError, match="keys must be an int64 tensor"):
        keyed_uniform(torch.zeros(3), (2,), STREAM_START)
    with pytest.raises(ValueError, match="stream must be an int >= 0"):
        keyed_uniform(episode_keys(0, torch.arange(2)), (2,), -1)
    with pytest.raises(ValueError, match="episodes must be >= 0"):
        episode_keys(0, torch.tensor([-1]))
    with pytest.raises(ValueError, match="seed must be an int"):
        episode_keys(0.5, torch.arange(2))


def test_search_draws_from_the_keys():
    """GaussianSearch.sample_keyed = mu + L eps with eps = keyed_normal(keys, STREAM_EXPLORATION); CandidateSearch
    hands out row e mod B of its candidates."""
    from mpskills.policies import CandidateSearch, GaussianSearch

    keys = episode_keys(5, torch.arange(6))
    eps = keyed_normal(keys, (3,), STREAM_EXPLORATION)
    diag = GaussianSearch(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), torch.tensor([0.1, 0.2, 0.3]))
    torch.testing.assert_close(diag.sample_keyed(keys), diag.mean.detach() + eps * torch.tensor([0.1, 0.2, 0.3]).double())
    full = GaussianSearch(torch.zeros(3, dtype=torch.float64), 1.0, covariance="full")
    covariance = torch.tensor([[1.0, 0.5, 0.0], [0.5, 2.0, 0.3], [0.0, 0.3, 1.5]], dtype=torch.float64)
    full.set_parameters(covariance=covariance)
    torch.testing.assert_close(full.sample_keyed(keys), eps @ torch.linalg.cholesky(covariance).mT)
    assert diag.sample_keyed(keys, torch.arange(6)).dtype == torch.float64
    candidates = CandidateSearch(diag, batch_size=3)
    torch.testing.assert_close(candidates.candidates, diag.mean.detach().expand(3, 3))  # the mean until set
    theta = torch.arange(9, dtype=torch.float64).reshape(3, 3)
    candidates.set(theta)
    torch.testing.assert_close(candidates.sample_keyed(keys, torch.arange(6, 12)), theta[[0, 1, 2, 0, 1, 2]], rtol=0, atol=0)
    torch.testing.assert_close(candidates.sample(2), theta[:2], rtol=0, atol=0)
    assert "candidates" in candidates.state_dict() and candidates.mean is diag.mean
    with pytest.raises(ValueError, match=r"theta must be finite with shape \[B, P\] = \[3, 3\]"):
        candidates.set(theta[:2])
    with pytest.raises(ValueError, match="by episode number"):
        candidates.sample_keyed(keys)
    with pytest.raises(ValueError, match="batch_size must be a positive int"):
        CandidateSearch(diag, batch_size=0)


def test_user_streams_lie_above_every_library_stream():
    """``STREAM_USER + i`` never names one of the library's streams, and its draws are not theirs."""
    import mpskills.random as random_module
    from mpskills.random import STREAM_USER, episode_keys, keyed_uniform

    library = {name: value for name, value in vars(random_module).items()
               if name.startswith("STREAM_") and name != "STREAM_USER"}
    assert library and max(library.values()) < STREAM_USER
    keys = episode_keys(3, torch.arange(64))
    mine = keyed_uniform(keys, (4,), STREAM_USER)
    for value in library.values():
        assert not torch.isclose(mine, keyed_uniform(keys, (4,), value)).any()
