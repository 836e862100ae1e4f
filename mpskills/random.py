"""Counter-based random numbers keyed per episode: the same draws on every device, batch split and worker.

An episode's randomness (its start perturbation, its exploration) is a pure function of the run's seed, the
episode's global number and a stream number, so a batch of episodes draws the same numbers whether it is
collected in one process or spread over many, in any order and any grouping. Each number is a hash of
``(key, stream, element counter)`` by the splitmix64 finaliser (Steele, Lea & Flood, "Fast splittable
pseudorandom number generators", OOPSLA 2014):

``mix(z) = z3``, ``z1 = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9``, ``z2 = (z1 ^ (z1 >> 27)) * 0x94d049bb133111eb``,
``z3 = z2 ^ (z2 >> 31)`` (mod 2^64, logical shifts), and with the Weyl increment ``g = 0x9e3779b97f4a7c15``:

- episode key ``k = mix(mix(seed) + (episode + 1) g)`` (``episode_keys``);
- element ``j`` of stream ``s``: ``b_j = mix(mix(k + mix(s)) + (j + 1) g)``, 64 random bits;
- the key of an episode's step at time ``t`` (seconds since its start): ``k_t = mix(k + mix(bits(t) + g))`` with
  ``bits(t)`` the 64 bits of ``t`` as a float64 (``step_keys``; ``-0.0`` counts as ``0.0``): for one episode,
  distinct times give distinct keys (``mix`` is a bijection), and the step's draws are stream ``s`` of ``k_t``;
- uniform ``u_j = (floor(b_j / 2^11) + 1/2) 2^-53`` in ``(0, 1)`` (53 bits, never 0 or 1), standard normal
  ``Phi^-1(u_j)`` (inverse CDF: one uniform per element, so element ``j`` is the same for any ``shape``
  with the same row-major position).

All integer arithmetic is on torch int64 (wrapping multiplication; shifts masked to be logical), on the keys'
device; the floats are computed in float64 and cast at the end. Example::

    >>> import torch
    >>> keys = episode_keys(0, torch.arange(4))
    >>> u = keyed_uniform(keys, (2,), STREAM_START)
    >>> bool(torch.equal(u[2:], keyed_uniform(keys[2:], (2,), STREAM_START)))  # any split of the batch
    True
    >>> keyed_normal(keys, (3, 2), STREAM_EXPLORATION, dtype=torch.float32).shape
    torch.Size([4, 3, 2])
    >>> time = torch.tensor([0.0, 0.01, 0.01, 0.02], dtype=torch.float64)  # one step of four episodes
    >>> keyed_normal(step_keys(keys, time), (2,), STREAM_ACTION).shape
    torch.Size([4, 2])
"""

from __future__ import annotations

import math

import torch

STREAM_START = 1
"""The robot's start perturbation (``BatchedMujocoEnv._initial_state``)."""
STREAM_EXPLORATION = 2
"""Episodic exploration: the parameter vector ``theta_i`` of a search distribution."""
STREAM_COUPLING = 3
"""Per-step exploration: the DMP coupling noise ``C_k``."""
STREAM_SCENE = 4
"""The task's scene outside the robot at reset (tee position, the ball's swing start, ...)."""
STREAM_ACTION = 5
"""Step-based exploration: the action noise of ``GaussianPolicy`` at each step, drawn from ``step_keys``' keys."""
STREAM_USER = 1 << 16
"""The first stream of a user's own draws (a task's targets, ...): the library's streams stay below it, so
``STREAM_USER + i`` never collides with one of today's or a later version's."""


def _signed(value: int) -> int:
    """A 64-bit unsigned constant as the int64 with the same bits."""
    return value - (1 << 64) if value >= 1 << 63 else value


_M1, _M2 = _signed(0xBF58476D1CE4E5B9), _signed(0x94D049BB133111EB)
_GAMMA = _signed(0x9E3779B97F4A7C15)
_MANTISSA = 53


def _shift_right(z: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 ``z`` (torch's ``>>`` is arithmetic: mask the sign's copies off)."""
    return (z >> bits) & ((1 << (64 - bits)) - 1)


def _mix(z: torch.Tensor) -> torch.Tensor:
    """The splitmix64 finaliser, elementwise on int64 (a bijection of the 64-bit words)."""
    z = (z ^ _shift_right(z, 30)) * _M1
    z = (z ^ _shift_right(z, 27)) * _M2
    return z ^ _shift_right(z, 31)


def _check_keys(keys: torch.Tensor) -> torch.Tensor:
    if not isinstance(keys, torch.Tensor) or keys.dtype != torch.int64 or keys.ndim != 1:
        raise ValueError(f"keys must be an int64 tensor [n] (from episode_keys), got "
                         f"{getattr(keys, 'dtype', type(keys).__name__)} of shape {tuple(getattr(keys, 'shape', ()))}")
    return keys


def episode_keys(seed: int, episodes: torch.Tensor) -> torch.Tensor:
    """The 64-bit key ``mix(mix(seed) + (episode + 1) g)`` of each episode, ``[n] -> [n]`` int64 (``episodes``' device).

    ``seed`` is any int (taken mod 2^64); ``episodes`` are global episode numbers (int64, ``>= 0``).
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if not isinstance(episodes, torch.Tensor) or episodes.dtype != torch.int64 or episodes.ndim != 1:
        raise ValueError(f"episodes must be an int64 tensor [n], got {getattr(episodes, 'dtype', type(episodes).__name__)}")
    if bool((episodes < 0).any()):
        raise ValueError("episodes must be >= 0")
    base = _mix(torch.tensor(_signed(seed % (1 << 64)), dtype=torch.int64, device=episodes.device))
    return _mix(base + (episodes + 1) * _GAMMA)


def step_keys(keys: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
    """The key ``k_t = mix(k + mix(bits(t) + g))`` of each episode's step at ``time``, ``[n], [n] -> [n]`` int64.

    ``keys`` are episode keys (``episode_keys``), ``time`` the steps' times (any floating dtype, finite; taken
    exactly to float64, ``-0.0`` as ``0.0``) on any device (moved to ``keys``'). Row ``i`` depends only on
    ``(keys[i], time[i])``; within one episode distinct times give distinct keys.
    """
    keys = _check_keys(keys)
    if not isinstance(time, torch.Tensor) or not time.is_floating_point() or time.shape != keys.shape:
        raise ValueError(f"time must be a floating tensor of the keys' shape {tuple(keys.shape)}, got "
                         f"{getattr(time, 'dtype', type(time).__name__)} of shape {tuple(getattr(time, 'shape', ()))}")
    time = time.to(device=keys.device, dtype=torch.float64)
    if not bool(torch.isfinite(time).all()):
        raise ValueError("time must be finite")
    time = torch.where(time == 0, torch.zeros_like(time), time)  # -0.0 and 0.0: the same step
    return _mix(keys + _mix(time.view(torch.int64) + _GAMMA))


def _bits(keys: torch.Tensor, count: int, stream: int) -> torch.Tensor:
    """``[n, count]`` int64 random words ``b_j = mix(mix(k + mix(s)) + (j + 1) g)``."""
    if isinstance(stream, bool) or not isinstance(stream, int) or stream < 0:
        raise ValueError(f"stream must be an int >= 0, got {stream!r}")
    stream_key = _mix(torch.tensor(stream, dtype=torch.int64, device=keys.device))
    counter = torch.arange(1, count + 1, dtype=torch.int64, device=keys.device)
    return _mix(_mix(keys + stream_key)[:, None] + counter * _GAMMA)


def keyed_uniform(keys: torch.Tensor, shape: tuple, stream: int) -> torch.Tensor:
    """Uniform draws in ``(0, 1)`` with 53 random bits, ``[n, *shape]`` float64 on ``keys``' device.

    Row ``i`` depends only on ``(keys[i], stream)``: the same for any batch it is drawn in.
    """
    keys, shape = _check_keys(keys), tuple(shape)
    words = _bits(keys, math.prod(shape), stream)
    uniform = (_shift_right(words, 64 - _MANTISSA).to(torch.float64) + 0.5) * 2.0**-_MANTISSA
    return uniform.reshape(keys.shape[0], *shape)


def keyed_normal(keys: torch.Tensor, shape: tuple, stream: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Standard normal draws ``Phi^-1(u)`` of ``keyed_uniform``'s ``u``, ``[n, *shape]`` in ``dtype`` (default float64)."""
    normal = torch.special.ndtri(keyed_uniform(keys, shape, stream))
    return normal if dtype is None else normal.to(dtype)
