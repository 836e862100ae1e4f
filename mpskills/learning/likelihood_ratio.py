r"""Likelihood-ratio policy gradients with optimal baselines: REINFORCE and GPOMDP.

Term 1 of the reward-weighted bound (``mpskills.learning.bound``): ``grad L`` at ``theta' = theta`` with
``w = R - b`` is the policy gradient (Williams 1992; Peters & Schaal, ICONIP 2007, sec. 3 and
Neural Networks 2008, eqs. 7-10). Baselines are the variance-minimising ones, per parameter component.
"""

from __future__ import annotations

import torch

from ._base import Learner
from .episodes import EpisodeBatch

_BASELINES = ("optimal", "mean", "none")


def optimal_baseline(features: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    r"""Variance-minimising baseline per component: ``b_h = sum_i psi_ih^2 R_i / sum_i psi_ih^2``.

    Peters & Schaal (Neural Networks 2008, eq. 9); batched over a time dimension for GPOMDP (eq. 11,
    with ``psi`` the cumulative features up to ``t`` and ``R`` the reward at ``t``).

    Shapes: ``features`` ``[B, *, P]``, ``returns`` ``[B, *]`` -> ``[*, P]``.
    """
    squared = features.square()
    denominator = squared.sum(0)
    return (squared * returns[..., None]).sum(0) / denominator.clamp_min(torch.finfo(features.dtype).tiny)


def _baseline(kind: str, features: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """The baseline named ``kind`` for ``features [B, *, P]`` and ``returns [B, *]``, shaped ``[*, P]`` or ``[*, 1]``."""
    if kind == "optimal":
        return optimal_baseline(features, returns)
    if kind == "mean":
        return returns.mean(0)[..., None]
    return returns.new_zeros(returns.shape[1:] + (1,))


class _LikelihoodRatio(Learner):
    """Shared constructor and step of REINFORCE and GPOMDP; subclasses define ``gradient``."""

    def __init__(self, policy, *, lr: float | None = None, kl_bound: float | None = None, baseline: str = "optimal",
                 **keys):
        super().__init__(policy, lr=lr, kl_bound=kl_bound, **keys)
        if baseline not in _BASELINES:
            raise ValueError(f"baseline must be one of {_BASELINES}, got {baseline!r}")
        self.baseline = baseline

    def gradient(self, episodes) -> torch.Tensor:
        """The gradient estimate ``g`` ``[P]`` for a batch of episodes (raw returns), without a step."""
        return self._gradient(self._read(episodes))

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        g = self._gradient(self._standardised(batch))
        return {"grad_norm": g.norm().item(), **self._step(batch, g)}


class Reinforce(_LikelihoodRatio):
    r"""REINFORCE (episodic likelihood ratio) with the optimal baseline per parameter component.

    ``g_h = 1/B sum_i psi_ih (R_i - b_h)``, ``psi_i = grad log p_theta(tau_i) = sum_t grad log pi(a_t|s_t)``,
    ``b_h = E[psi_h^2 R] / E[psi_h^2]`` (Peters & Schaal, Neural Networks 2008, eqs. 7-9): the gradient
    of the reward-weighted bound at ``theta' = theta`` with weights ``w_i = R_i - b``. ``update`` uses
    standardised returns and the KL-bounded step (default: adaptive, see ``Learner``).

    Args:
        policy: a ``GaussianSearch`` or a step-based policy (see ``Learner``).
        lr, kl_bound: the step (see ``Learner``).
        baseline: ``"optimal"`` (per component), ``"mean"`` (``b = mean R``) or ``"none"``.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    Example (ask/tell on a quadratic return, at the defaults)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.1)
        >>> learner, g = Reinforce(search), torch.Generator().manual_seed(0)
        >>> for _ in range(30):
        ...     thetas = learner.ask(10, generator=g)
        ...     stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
        >>> bool((search.mean - 1.0).abs().max() < 0.2)
        True
    """

    def _gradient(self, batch: EpisodeBatch) -> torch.Tensor:
        psi = self.function.compatible_features(batch.inputs)
        b = _baseline(self.baseline, psi, batch.returns)
        return (psi * (batch.returns[:, None] - b)).mean(0)


class GPOMDP(_LikelihoodRatio):
    r"""GPOMDP / policy gradient theorem: rewards weighted only by the log-derivatives that precede them.

    ``g_h = 1/B sum_i sum_t (sum_{k<=t} psi_{i,k,h}) (r_{i,t} - b_{t,h})`` with the optimal baseline per
    time step and component ``b_{t,h} = E[(sum_{k<=t} psi_kh)^2 r_t] / E[(sum_{k<=t} psi_kh)^2]``
    (Peters & Schaal, Neural Networks 2008, eqs. 10-11); term 1 of the bound in its per-step form.
    For a ``GaussianSearch`` (one decision per episode) every ``sum_{k<=t} psi_k`` is ``psi`` and it
    reduces to REINFORCE with per-step baselines.

    Args: as ``Reinforce``.
    """

    def _gradient(self, batch: EpisodeBatch) -> torch.Tensor:
        rewards = batch.returns[:, None] if batch.rewards is None else batch.rewards
        if self.episodic:
            cumulative = self.function.compatible_features(batch.inputs)[:, None, :].expand(-1, rewards.shape[1], -1)
        else:
            cumulative = self.function.compatible_features(batch.inputs, per_step=True).cumsum(1)
        b = _baseline(self.baseline, cumulative, rewards)
        return (cumulative * (rewards[..., None] - b)).sum(1).mean(0)
