r"""Reading a TensorDict of episodes into what the learners consume: inputs, returns ``R_i`` and rewards ``r_{i,t}``.

Keys are configurable in the TorchRL style: ``theta_key`` (episodic parameter vectors), ``return_key``
(episode returns) and ``reward_key`` (per-step rewards, summed into the returns when ``return_key`` is absent).
A collector batch, ``theta_key`` ``[B, T, P]`` (constant within an episode) with ``reward_key`` ``[B, T, 1]``,
is read as it is.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDictBase


class EpisodeBatch(NamedTuple):
    """One batch of ``B`` episodes as the learners read it.

    ``inputs``: ``theta`` ``[B, P]`` (episodic) or the step TensorDict ``[B, T]`` without ``"next"``;
    ``returns``: ``R_i`` ``[B]``; ``rewards``: ``r_{i,t}`` ``[B, T]`` or None (episode-level returns only).
    """

    inputs: torch.Tensor | TensorDictBase
    returns: torch.Tensor
    rewards: torch.Tensor | None


def read_episodes(
    episodes: TensorDictBase,
    *,
    episodic: bool,
    n_params: int,
    dtype: torch.dtype,
    theta_key="theta",
    return_key="return",
    reward_key=("next", "reward"),
) -> EpisodeBatch:
    r"""Validate ``episodes`` and return an ``EpisodeBatch`` with returns and rewards cast to ``dtype``.

    Episodic: ``theta_key`` ``[B, P]`` (or ``[B, T, P]``, constant over ``T``) and ``return_key`` ``[B]`` or
    ``reward_key`` ``[B, T, 1]`` (``R_i = sum_t r_{i,t}``). Step-based: a ``[B, T]`` TensorDict with
    ``reward_key``; the inputs are the TensorDict without ``"next"``. Raises ValueError naming the key.
    """
    if not isinstance(episodes, TensorDictBase):
        raise ValueError(f"episodes must be a TensorDict, got {type(episodes).__name__}")
    if episodes.batch_dims == 0 or episodes.batch_size[0] == 0:
        raise ValueError(f"episodes must hold at least one episode, got batch_size {tuple(episodes.batch_size)}")
    rewards = episodes.get(reward_key, None)
    if rewards is not None:
        if rewards.ndim == 3 and rewards.shape[-1] == 1:
            rewards = rewards[..., 0]
        if rewards.ndim != 2:
            raise ValueError(f"episodes[{reward_key!r}] must be [B, T, 1], got {tuple(rewards.shape)}")
        rewards = rewards.to(dtype)
    if not episodic:
        if episodes.batch_dims != 2 or rewards is None:
            raise ValueError(
                f"step-based episodes must be a [B, T] TensorDict with {reward_key!r}, got batch_size "
                f"{tuple(episodes.batch_size)}"
            )
        return EpisodeBatch(episodes.exclude("next"), rewards.sum(-1), rewards)
    theta = episodes.get(theta_key, None)
    if theta is not None and theta.ndim == 3:  # a collector batch: one parameter vector per episode, repeated
        if not torch.equal(theta, theta[:, :1].expand_as(theta)):
            raise ValueError(f"episodes[{theta_key!r}] [B, T, P] must be constant within each episode")
        theta = theta[:, 0]
    if theta is None or theta.ndim != 2 or theta.shape[-1] != n_params:
        shape = None if theta is None else tuple(theta.shape)
        raise ValueError(f"episodes[{theta_key!r}] must be [B, P={n_params}] or [B, T, P], got {shape}")
    returns = episodes.get(return_key, None)
    if returns is None:
        if rewards is None:
            raise ValueError(f"episodic episodes need {return_key!r} [B] or {reward_key!r} [B, T, 1]")
        returns = rewards.sum(-1)
    returns = returns.to(dtype).reshape(theta.shape[0], -1)
    if returns.shape[1] != 1:
        raise ValueError(f"episodes[{return_key!r}] must be [B={theta.shape[0]}], got {tuple(returns.shape)}")
    return EpisodeBatch(theta.to(dtype), returns[:, 0], rewards)
