r"""The reward-weighted log-likelihood bound from which every learner in ``mpskills.learning`` is derived.

Peters & Schaal (ICONIP 2007, sec. 2, eqs. 3-14). For episodes ``tau_i ~ p_theta`` with returns ``R_i``,
Jensen's inequality on ``log J(theta') = log int p_theta'(tau) R(tau) dtau`` gives the lower bound

    log J(theta') >= sum_i w_i log p_theta'(tau_i) + const =: L(theta'),    w_i ∝ R_i / J(theta)

(the "reward-weighted log-likelihood"). Three facts about ``L`` give the families of methods:

1. its gradient at ``theta' = theta`` is the likelihood-ratio policy gradient
   ``grad J = E[grad log p_theta(tau) (R - b)]`` (any baseline ``b`` keeps it unbiased), i.e.
   ``w_i = R_i - b``: REINFORCE, GPOMDP (``w_{i,t}`` = reward to go minus a per-step baseline);
2. its second-order expansion has the Fisher information ``F = E[grad log p grad log p^T]`` as curvature,
   so the step that maximises it within a KL ball is the natural gradient ``F^-1 grad J`` (NaturalPG, eNAC);
3. for non-negative weights ``w_i = u(R_i)`` and policies linear in their log-derivative (Gaussians),
   its maximiser is closed form: weighted maximum likelihood / weighted least squares (RWR, PoWER).

Shapes: episode-level ``[B]``; step-level ``[B, T]``.
"""

from __future__ import annotations

import math

import torch


def _check_finite(name: str, value: torch.Tensor) -> None:
    """Raise ValueError naming ``name`` when ``value`` holds NaN or inf."""
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} must be finite, got NaN or inf")


def reward_weighted_log_likelihood(log_prob: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    r"""The bound ``L(theta') = 1/B sum_i w_i log p_theta'(tau_i)``, or its per-step form ``1/B sum_{i,t} w_{i,t} log pi``.

    Peters & Schaal (ICONIP 2007, eq. 5); averaged over the ``B`` episodes so that it estimates an
    expectation. ``weights`` are data (detached): only ``log_prob`` carries the gradient in ``theta'``.

    Shapes: ``log_prob`` and ``weights`` both ``[B]`` or both ``[B, T]`` -> scalar.
    """
    if log_prob.shape != weights.shape or log_prob.ndim not in (1, 2):
        raise ValueError(
            f"log_prob and weights must both be [B] or [B, T], got {tuple(log_prob.shape)} and {tuple(weights.shape)}"
        )
    return (weights.detach() * log_prob).sum() / log_prob.shape[0]


def reward_to_go(rewards: torch.Tensor) -> torch.Tensor:
    r"""``Q_{i,t} = sum_{k >= t} r_{i,k}``: the weight of step ``t`` in the per-step (GPOMDP) form of the bound.

    Shapes: ``[B, T] -> [B, T]``.
    """
    return rewards.flip(-1).cumsum(-1).flip(-1)


def advantage_weights(returns: torch.Tensor, baseline: torch.Tensor | float) -> torch.Tensor:
    r"""``w_i = R_i - b``: the policy-gradient weights (term 1 of the bound), any baseline ``b`` broadcast to ``returns``."""
    return returns - baseline


def reward_weights(rewards: torch.Tensor, temperature: torch.Tensor | float) -> torch.Tensor:
    r"""The exponential reward transform ``u(r) = exp((r - max r) / T)`` (weights of the EM bound, term 3).

    Peters & Schaal (ICONIP 2007, sec. 3.2; Peters & Schaal, ICML 2007): with ``u(r) = exp(beta r)`` the
    weights are an improper probability of "success"; subtracting the maximum over the last dimension
    changes only their scale, which the weighted maximiser ignores, and keeps ``exp`` from overflowing.
    ``temperature`` ``T = 1/beta`` > 0 is a scalar or broadcasts against ``rewards[..., :1]``.

    Shapes: ``rewards`` ``[*, N]`` -> weights ``[*, N]`` in ``(0, 1]``.
    """
    _check_finite("rewards", rewards)
    temperature = torch.as_tensor(temperature, dtype=rewards.dtype, device=rewards.device)
    if not bool((temperature > 0).all()):
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return ((rewards - rewards.amax(-1, keepdim=True)) / temperature).exp()


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    r"""Kish's effective sample size ``(sum_i w_i)^2 / sum_i w_i^2`` of non-negative weights, ``[*, N] -> [*]``."""
    return weights.sum(-1).square() / weights.square().sum(-1)


def temperature_for_ess(rewards: torch.Tensor, ess_fraction: float, rounds: int = 6, points: int = 32) -> torch.Tensor:
    r"""The temperature ``T`` at which ``reward_weights(rewards, T)`` has ``ESS = ess_fraction * N``.

    The ESS grows monotonically from 1 (``T -> 0``, all weight on the best episode) to ``N``
    (``T -> inf``). Each of ``rounds`` evaluates it at ``points`` log-spaced temperatures at once and keeps
    the bracket around the target (from ``[1e-6, 1e6]`` times the rewards' spread; after 6 rounds of 32
    points ``log T`` is known to ``3e-8``); batched over leading dimensions, no host synchronisation.

    Shapes: ``rewards`` ``[*, N]`` -> ``[*, 1]`` (ready to broadcast back into ``reward_weights``).
    """
    if not 0.0 < ess_fraction < 1.0:
        raise ValueError(f"ess_fraction must be in (0, 1), got {ess_fraction}")
    _check_finite("rewards", rewards)
    shifted = rewards - rewards.amax(-1, keepdim=True)
    spread = (-shifted.amin(-1, keepdim=True)).clamp_min(torch.finfo(rewards.dtype).tiny)
    low, high = (spread * 1e-6).log(), (spread * 1e6).log()
    target = ess_fraction * rewards.shape[-1]
    steps = torch.linspace(0.0, 1.0, points, dtype=rewards.dtype, device=rewards.device)
    for _ in range(rounds):
        grid = low + (high - low) * steps  # [*, points] log-temperatures
        ess = effective_sample_size((shifted[..., None, :] / grid.exp()[..., None]).exp())
        below = (ess < target).sum(-1, keepdim=True)  # grid points whose ESS is still under the target
        low = grid.gather(-1, (below - 1).clamp(0, points - 1))
        high = grid.gather(-1, below.clamp(0, points - 1))
    return (0.5 * (low + high)).exp()


def weighted_least_squares(
    features: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor, ridge: float = 0.0
) -> torch.Tensor:
    r"""``beta = argmin sum_n w_n ||y_n - beta^T phi_n||^2 + ridge ||beta||^2 = (Phi^T W Phi + ridge I)^-1 Phi^T W Y``.

    The closed-form maximiser of the reward-weighted bound for a Gaussian whose mean is linear in
    ``phi`` (Peters & Schaal, ICONIP 2007, eq. 14; RWR, immediate reward: used by the learned OSC).
    Batched over leading dimensions; one Cholesky solve per batch element.

    Shapes: ``features`` ``[*, N, F]``, ``targets`` ``[*, N, A]``, ``weights`` ``[*, N]`` -> ``[*, F, A]``.
    """
    if features.ndim < 2 or targets.ndim < 2 or features.shape[:-1] != targets.shape[:-1]:
        raise ValueError(
            f"features [*, N, F] and targets [*, N, A] must agree on [*, N], got {tuple(features.shape)} "
            f"and {tuple(targets.shape)}"
        )
    if weights.shape != features.shape[:-1]:
        raise ValueError(f"weights must have shape {tuple(features.shape[:-1])}, got {tuple(weights.shape)}")
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    weighted = features * weights[..., None]
    gram = weighted.mT @ features
    gram = gram + ridge * torch.eye(features.shape[-1], dtype=gram.dtype, device=gram.device)
    return torch.linalg.solve(gram, weighted.mT @ targets)


def weighted_gaussian_fit(theta: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Weighted maximum likelihood of a Gaussian: ``mu = sum w_i theta_i / sum w_i``, ``Sigma = sum w_i d_i d_i^T / sum w_i``.

    ``d_i = theta_i - mu``. The maximiser of the episodic bound over ``N(mu, Sigma)`` (Peters & Schaal,
    ICONIP 2007, eq. 14 with constant features): episodic RWR.

    Shapes: ``theta`` ``[*, N, P]``, ``weights`` ``[*, N]`` -> ``(mu [*, P], Sigma [*, P, P])``.
    """
    if theta.ndim < 2 or weights.shape != theta.shape[:-1]:
        raise ValueError(f"theta must be [*, N, P] and weights [*, N], got {tuple(theta.shape)} and {tuple(weights.shape)}")
    normalised = weights / weights.sum(-1, keepdim=True)
    mean = (normalised[..., None] * theta).sum(-2)
    deviation = theta - mean[..., None, :]
    return mean, (deviation * normalised[..., None]).mT @ deviation


def reps_temperature(returns: torch.Tensor, epsilon: float, iterations: int = 100) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The temperature ``eta`` of episodic REPS and the dual's value: ``argmin_eta g(eta)``, ``g(eta*)``.

    Peters, Muelling & Altun (AAAI 2010), episodic form: ``g(eta) = eta epsilon + eta log(1/N sum_i exp(R_i / eta))``,
    convex in ``eta > 0``, evaluated with log-sum-exp. Its derivative is ``g'(eta) = epsilon - KL(u~ || uniform)``
    with ``u~_i = softmax(R / eta)_i``; the KL falls monotonically from ``log N`` (``eta -> 0``) to 0, so the
    minimiser is where it equals ``epsilon``, found by bisection on ``log eta`` in float64 (deterministic). When
    ``epsilon >= log N`` the infimum is at ``eta -> 0`` (all weight on the best): the smallest bracket end,
    ``1e-8 (max R - min R)``, is returned.

    Shapes: ``returns`` ``[N]`` (finite, not all equal) -> two scalars in ``returns``' dtype.
    """
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    _check_finite("returns", returns)
    r = returns.to(torch.float64).reshape(-1)
    r = r - r.amax()
    spread = -r.amin()
    if not bool(spread > 0):
        raise ValueError("returns must not all be equal (the dual has no minimiser)")
    log_n = math.log(r.shape[0])

    def kl_from_uniform(log_eta):
        log_w = torch.log_softmax(r / log_eta.exp(), 0)
        return (log_w.exp() * (log_w + log_n)).sum()

    low, high = (spread * 1e-8).log(), (spread * 1e8).log()
    for _ in range(iterations):
        middle = 0.5 * (low + high)
        too_peaked = bool(kl_from_uniform(middle) > epsilon)
        low, high = (middle, high) if too_peaked else (low, middle)
    eta = high.exp()
    dual = eta * epsilon + eta * (torch.logsumexp(r / eta, 0) - log_n) + returns.to(torch.float64).amax()
    return eta.to(returns.dtype), dual.to(returns.dtype)
