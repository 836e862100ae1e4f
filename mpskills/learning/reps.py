r"""Episodic relative entropy policy search: the KL-bounded member of the EM family of the bound."""

from __future__ import annotations

import torch

from .bound import reps_temperature, reward_weights
from .rwr import _WeightedFit


class REPS(_WeightedFit):
    r"""Episodic REPS (Peters, Muelling & Altun, AAAI 2010; Deisenroth, Neumann & Peters 2013, sec. 2.4.2).

    Maximise the expected return of the new search distribution ``q`` subject to ``KL(q || p) <= epsilon``
    over the sampled episodes: the solution weights them by ``u_i = exp(R_i / eta)``, the temperature
    minimising the convex dual

        ``g(eta) = eta epsilon + eta log(1/N sum_i exp(R_i / eta))``

    (``bound.reps_temperature``: ``g'(eta) = epsilon - KL(u~ || uniform)``, so the weights' KL from uniform
    equals ``epsilon``; found by bisection in float64, deterministically). The new distribution is then the
    weighted maximum-likelihood fit shared with RWR (``bound.weighted_gaussian_fit``, same ``unbiased``
    covariance and ``variance_bounds``). Invariant to the returns' scale and offset.

    Default ``epsilon = 1``: for Gaussian-distributed returns the weights then keep an effective sample size of
    ``exp(-2 epsilon) = 14 %`` of the batch (``eta = std(R) / sqrt(2 epsilon)``), as RWR's default (10 %); on
    ``testing.default_problems``, searched on seeds the report did not use, ``epsilon`` = 1 or 2 was the best of
    0.1 / 0.25 / 0.5 / 1 / 2 on 6 of 7 problems. A batch of ``N <= exp(epsilon)`` episodes puts all weight on
    the best.

    Args:
        search: the ``GaussianSearch`` to improve.
        epsilon: the KL bound.
        update_covariance, unbiased, variance_bounds, min_std, max_std: as ``RWR``.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    Example (ask/tell on a quadratic return, at the defaults)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.3)
        >>> learner, g = REPS(search), torch.Generator().manual_seed(0)
        >>> for _ in range(30):
        ...     thetas = learner.ask(10, generator=g)
        ...     stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
        >>> bool((search.mean - 1.0).abs().max() < 0.2)
        True
    """

    def __init__(self, search, *, epsilon: float = 1.0, **fit):
        super().__init__(search, **fit)
        if not epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {epsilon}")
        self.epsilon = epsilon

    def _weights(self, returns: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        eta, dual = reps_temperature(returns, self.epsilon)
        return reward_weights(returns, eta), {"temperature": eta.item(), "dual": dual.item()}
