r"""Reward-weighted regression: the closed-form maximiser of the bound with exponentially transformed rewards."""

from __future__ import annotations

import math

import torch

from ._base import _RefusedUpdate, _SearchEM
from .bound import effective_sample_size, reward_weights, temperature_for_ess, weighted_gaussian_fit
from .episodes import EpisodeBatch


def _ess_weights(returns: torch.Tensor, temperature: float | None, ess_fraction: float):
    r"""``(u [N], T)``: ``u_i = exp((R_i - max R) / T)`` at a fixed ``T``, or at the ``T`` giving an effective sample
    size of ``1 + ess_fraction (N - 1)`` (from 1, all weight on the best, to ``N``, uniform; at least 1 + f so
    that the weighted covariance stays defined for any ``N >= 2``)."""
    if temperature is None:
        n = returns.shape[-1]
        if n == 1:  # a single sample carries all the weight at any temperature
            return torch.ones_like(returns), returns.new_tensor(float("inf"))
        temperature = temperature_for_ess(returns, (1.0 + ess_fraction * (n - 1)) / n)[..., 0]
    temperature = torch.as_tensor(temperature, dtype=returns.dtype, device=returns.device)
    return reward_weights(returns, temperature), temperature


def _weighted_fit(theta: torch.Tensor, weights: torch.Tensor, unbiased: bool):
    r"""Weighted ML ``(mu, Sigma)`` (``bound.weighted_gaussian_fit``); with ``unbiased`` ``Sigma`` is divided by
    ``1 - sum_i w~_i^2 = 1 - 1 / ESS`` (reliability weights; ``w~`` normalised), the factor by which the weighted
    scatter about the weighted mean underestimates the covariance. ``Sigma`` is None when ``ESS ~= 1``."""
    mean, covariance = weighted_gaussian_fit(theta, weights)
    shrink = 1.0 - 1.0 / effective_sample_size(weights)
    if not unbiased:
        return mean, covariance
    return mean, (covariance / shrink if bool(shrink > 1e-6) else None)


class _WeightedFit(_SearchEM):
    r"""An EM learner whose new search distribution is the weighted ML fit of the batch (RWR, REPS).

    Subclasses give the weights ``u_i >= 0`` (``_weights(returns) -> (u, statistics)``); the fit is
    ``_weighted_fit`` (optionally ``unbiased``), the scale kept within ``variance_bounds`` of its start.
    """

    def __init__(self, search, *, update_covariance: bool = True, unbiased: bool = True,
                 variance_bounds: tuple[float, float] = (0.1, 10.0), min_std: float = 0.0, max_std: float = math.inf,
                 **keys):
        super().__init__(search, variance_bounds=variance_bounds, min_std=min_std, max_std=max_std, **keys)
        self.update_covariance, self.unbiased = update_covariance, unbiased

    def _weights(self, returns: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        weights, stats = self._weights(batch.returns)
        if not bool(torch.isfinite(weights).all()) or not bool(weights.sum() > 0):
            raise _RefusedUpdate("the weights are not finite")
        mean, covariance = _weighted_fit(batch.inputs, weights, self.unbiased)
        return {**stats, **self._set(mean, covariance if self.update_covariance else None, weights)}


class RWR(_WeightedFit):
    r"""Episodic reward-weighted regression (Peters & Schaal, ICML 2007; ICONIP 2007, sec. 3.2, eq. 14).

    Term 3 of the bound: with ``u_i = exp((R_i - max R) / T)`` the maximiser of
    ``sum_i u_i log N(theta_i; mu', Sigma')`` is the weighted maximum-likelihood fit
    ``mu' = sum u_i theta_i / sum u_i``, ``Sigma' = sum u_i (theta_i - mu')(theta_i - mu')^T / sum u_i``
    (``bound.weighted_gaussian_fit``; for a mean linear in features it is ``bound.weighted_least_squares``,
    the immediate-reward form used by the learned OSC). No step size: the temperature ``T`` (fixed, or
    set each update so the weights' effective sample size is ``1 + ess_fraction (B - 1)``) plays its role,
    which makes the update invariant to the returns' scale and offset.

    Exploration: the weighted scatter about its own mean underestimates the covariance by ``1 - 1/ESS``
    (with ``ESS = 1`` it is zero: the collapse of the plain fit), so with ``unbiased`` (default) ``Sigma'`` is
    divided by it; and each variance stays within ``variance_bounds`` times its initial value, default
    ``[0.1, 10]``, the bounds of Kober & Peters' PoWER code, shared by all EM learners here: measured on
    ``testing.default_problems``, the floor of ``[1e-4, 1]`` (std down to 1 %) let RWR collapse onto
    ``-3481`` from ``-62000`` on the small-scale quadratic (``[0.1, 10]``: ``-149``) and to 0.82 on the positive
    one (0.997).

    Args:
        search: the ``GaussianSearch`` to improve.
        temperature: fixed ``T``; None adapts it from ``ess_fraction``.
        ess_fraction: target effective sample size, ``1 + ess_fraction (B - 1)``; default 0.1 (the best of
            0.1 / 0.25 / 0.5 / 0.75 on 6 of the 7 ``testing.default_problems``, searched on seeds the report did
            not use, once the variance floor keeps the exploration from collapsing).
        update_covariance: also refit ``Sigma`` (else only ``mu`` moves); default True.
        unbiased: divide the fitted covariance by ``1 - 1/ESS``; default True.
        variance_bounds: ``(lo, hi)``: each variance kept in ``[lo, hi]`` times its initial value; default (0.1, 10).
        min_std, max_std: absolute bounds on the standard deviations after the update; default 0 and inf.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    Example (ask/tell on a quadratic return, at the defaults)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.3)
        >>> learner, g = RWR(search), torch.Generator().manual_seed(0)
        >>> for _ in range(30):
        ...     thetas = learner.ask(10, generator=g)
        ...     stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
        >>> bool((search.mean - 1.0).abs().max() < 0.2)
        True
    """

    def __init__(self, search, *, temperature: float | None = None, ess_fraction: float = 0.1, **fit):
        super().__init__(search, **fit)
        if temperature is not None and not temperature > 0:
            raise ValueError(f"temperature must be > 0 or None, got {temperature}")
        if not 0.0 < ess_fraction < 1.0:
            raise ValueError(f"ess_fraction must be in (0, 1), got {ess_fraction}")
        self.temperature, self.ess_fraction = temperature, ess_fraction

    def _weights(self, returns: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        weights, temperature = _ess_weights(returns, self.temperature, self.ess_fraction)
        return weights, {"temperature": temperature.item()}
