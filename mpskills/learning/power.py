r"""PoWER: policy learning by weighting exploration with the returns (Kober & Peters, NIPS 2008)."""

from __future__ import annotations

import math

import torch

from ._base import _Batch, _SearchEM


class PoWER(_SearchEM):
    r"""PoWER, the EM update of Kober & Peters (NIPS 2008) on a Gaussian search distribution.

    Term 3 of the bound (Peters & Schaal, ICONIP 2007, sec. 3.2) with the returns themselves as weights
    (an improper probability, so ``R_i > 0`` is required): over the ``n_best`` best episodes seen so far
    (this batch and the kept ones of earlier batches: Kober & Peters' importance sampling),

    ``mu' = mu + sum_i u_i (theta_i - mu) / sum_i u_i``,
    ``sigma_h'^2 = sum_i u_i (theta_ih - mu_h)^2 / sum_i u_i`` (variance adaptation, clipped to
    ``[min_std, max_std]``; a full covariance is refitted as ``sum u d d^T / sum u``).

    Non-positive returns raise a ValueError unless ``transform="exponential"``, which uses
    ``u_i = exp((R_i - max R) / T)`` over the selected episodes (``T`` fixed or from ``ess_fraction``).

    Args:
        search: the ``GaussianSearch`` to improve.
        n_best: how many of the best episodes (past and present) enter the update.
        transform: None (``u = R``) or ``"exponential"``.
        temperature, ess_fraction: of the exponential transform.
        adapt_variance: update the exploration variance.
        min_std, max_std: bounds on the standard deviations.
    """

    def __init__(
        self,
        search,
        *,
        n_best: int = 10,
        transform: str | None = None,
        temperature: float | None = None,
        ess_fraction: float = 0.5,
        adapt_variance: bool = True,
        min_std: float = 0.0,
        max_std: float = math.inf,
    ):
        super().__init__(search, temperature=temperature, ess_fraction=ess_fraction, min_std=min_std, max_std=max_std)
        if not isinstance(n_best, int) or n_best < 1:
            raise ValueError(f"n_best must be a positive int, got {n_best!r}")
        if transform not in (None, "exponential"):
            raise ValueError(f'transform must be None or "exponential", got {transform!r}')
        self.n_best, self.transform, self.adapt_variance = n_best, transform, adapt_variance
        self.kept_theta = search.mean.new_zeros(0, search.n_params)
        self.kept_return = search.mean.new_zeros(0)

    def _update(self, batch: _Batch) -> dict[str, float]:
        if self.transform is None and not bool((batch.returns > 0).all()):
            raise ValueError(
                f"PoWER needs returns > 0 (they weight the episodes), got min {batch.returns.min().item():.4g}; "
                'pass transform="exponential" for returns of any sign'
            )
        theta = torch.cat([self.kept_theta, batch.inputs.detach()])
        returns = torch.cat([self.kept_return, batch.returns.detach()])
        best = returns.topk(min(self.n_best, returns.shape[0])).indices
        self.kept_theta, self.kept_return = theta[best], returns[best]
        if self.transform is None:
            weights, stats = self.kept_return, {}
        else:
            weights, temperature = self._exponential_weights(self.kept_return)
            stats = {"temperature": temperature.item()}
        normalised = weights / weights.sum()
        deviation = self.kept_theta - self.policy.mean.detach()
        mean = self.policy.mean.detach() + normalised @ deviation
        covariance = (deviation * normalised[:, None]).mT @ deviation if self.adapt_variance else None
        return {**stats, **self._set(mean, covariance, weights), "best_return": self.kept_return[0].item()}
