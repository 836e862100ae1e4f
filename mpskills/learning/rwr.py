r"""Reward-weighted regression: the closed-form maximiser of the bound with exponentially transformed rewards."""

from __future__ import annotations

import math

from ._base import _Batch, _SearchEM
from .bound import weighted_gaussian_fit


class RWR(_SearchEM):
    r"""Episodic reward-weighted regression (Peters & Schaal, ICML 2007; ICONIP 2007, sec. 3.2, eq. 14).

    Term 3 of the bound: with ``u_i = exp((R_i - max R) / T)`` the maximiser of
    ``sum_i u_i log N(theta_i; mu', Sigma')`` is the weighted maximum-likelihood fit
    ``mu' = sum u_i theta_i / sum u_i``, ``Sigma' = sum u_i (theta_i - mu')(theta_i - mu')^T / sum u_i``
    (``bound.weighted_gaussian_fit``; for a mean linear in features it is ``bound.weighted_least_squares``,
    the immediate-reward form used by the learned OSC). No step size: the temperature ``T`` (fixed, or
    set each update so the weights' effective sample size is ``ess_fraction * B``) plays its role.

    Args:
        search: the ``GaussianSearch`` to improve.
        temperature: fixed ``T``; None adapts it from ``ess_fraction``.
        ess_fraction: target effective sample size as a fraction of the batch.
        update_covariance: also refit ``Sigma`` (else only ``mu`` moves).
        min_std, max_std: bounds on the standard deviations after the update.
    """

    def __init__(
        self,
        search,
        *,
        temperature: float | None = None,
        ess_fraction: float = 0.25,
        update_covariance: bool = True,
        min_std: float = 0.0,
        max_std: float = math.inf,
    ):
        super().__init__(search, temperature=temperature, ess_fraction=ess_fraction, min_std=min_std, max_std=max_std)
        self.update_covariance = update_covariance

    def _update(self, batch: _Batch) -> dict[str, float]:
        weights, temperature = self._exponential_weights(batch.returns)
        mean, covariance = weighted_gaussian_fit(batch.inputs, weights)
        stats = self._set(mean, covariance if self.update_covariance else None, weights)
        return {"temperature": temperature.item(), **stats}
