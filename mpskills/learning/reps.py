r"""Episodic relative entropy policy search: the KL-bounded member of the EM family of the bound."""

from __future__ import annotations

import math

import torch

from ._base import _RefusedUpdate, _SearchEM
from .bound import reps_temperature, reward_weights
from .episodes import EpisodeBatch
from .rwr import _weighted_fit


class REPS(_SearchEM):
    r"""Episodic REPS (Peters, Muelling & Altun, AAAI 2010; Deisenroth, Neumann & Peters 2013, sec. 2.4.2).

    Maximise the expected return of the new search distribution ``q`` subject to ``KL(q || p) <= epsilon``
    over the sampled episodes: the solution weights them by ``u_i = exp(R_i / eta)``, the temperature
    minimising the convex dual

        ``g(eta) = eta epsilon + eta log(1/N sum_i exp(R_i / eta))``

    (``bound.reps_temperature``: ``g'(eta) = epsilon - KL(u~ || uniform)``, so the weights' KL from uniform
    equals ``epsilon``; found by bisection in float64, deterministically). The new distribution is then the
    weighted maximum-likelihood fit shared with RWR (``bound.weighted_gaussian_fit``, same ``unbiased``
    covariance and ``variance_bounds``). Invariant to the returns' scale and offset.

    Default ``epsilon = 0.5``: for Gaussian-distributed returns the weights then keep an effective sample size
    of ``exp(-2 epsilon) = 37 %`` of the batch (``eta = std(R) / sqrt(2 epsilon)``), the setting of
    Deisenroth et al. (2013) for episodic REPS; a batch of ``N <= exp(epsilon)`` episodes puts all weight on
    the best.

    Args:
        search: the ``GaussianSearch`` to improve.
        epsilon: the KL bound.
        update_covariance, unbiased, variance_bounds, min_std, max_std: as ``RWR``.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    """

    def __init__(
        self,
        search,
        *,
        epsilon: float = 0.5,
        update_covariance: bool = True,
        unbiased: bool = True,
        variance_bounds: tuple[float, float] = (1e-4, 1.0),
        min_std: float = 0.0,
        max_std: float = math.inf,
        **keys,
    ):
        super().__init__(search, variance_bounds=variance_bounds, min_std=min_std, max_std=max_std, **keys)
        if not epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {epsilon}")
        self.epsilon, self.update_covariance, self.unbiased = epsilon, update_covariance, unbiased

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        eta, dual = reps_temperature(batch.returns, self.epsilon)
        weights = reward_weights(batch.returns, eta)
        if not bool(torch.isfinite(weights).all()):
            raise _RefusedUpdate("the weights are not finite")
        mean, covariance = _weighted_fit(batch.inputs, weights, self.unbiased)
        stats = self._set(mean, covariance if self.update_covariance else None, weights)
        return {"temperature": eta.item(), "dual": dual.item(), **stats}
