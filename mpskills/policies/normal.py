"""Diagonal-normal helpers shared by the search distribution, the step-based Gaussian policy and the DMP policy.

``N(x; mean, diag(std^2))``: log-density, KL divergence, Fisher metric in ``(mean, std)``, the check of a
standard deviation argument, and whether TorchRL's exploration type asks for the mean instead of a sample. All
reduce over the last dimension and broadcast over the leading ones.
"""

from __future__ import annotations

import math

import torch
from torchrl.envs.utils import ExplorationType, exploration_type

LOG_2PI = math.log(2.0 * math.pi)
_MEAN_TYPES = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)


def deterministic() -> bool:
    """Whether the current TorchRL exploration type (``set_exploration_type``) is DETERMINISTIC, MODE or MEAN, which
    a Gaussian policy answers with its mean; RANDOM and unset (None) sample."""
    return exploration_type() in _MEAN_TYPES


def diag_normal_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``log N(x; mean, diag(std^2))`` summed over the last dimension; all inputs broadcast, ``[*, D] -> [*]``."""
    z = (x - mean) / std
    return (-0.5 * z.square() - std.log() - 0.5 * LOG_2PI).sum(-1)


def diag_normal_kl(mean0: torch.Tensor, std0: torch.Tensor, mean1: torch.Tensor, std1: torch.Tensor) -> torch.Tensor:
    """``KL(N(mean0, diag std0^2) || N(mean1, diag std1^2))`` summed over the last dimension, ``[*, D] -> [*]``.

    ``KL = sum_d log(s1/s0) + (s0^2 + (m0 - m1)^2) / (2 s1^2) - 1/2``.
    """
    var_ratio = (std0 / std1).square()
    mahalanobis = ((mean0 - mean1) / std1).square()
    return 0.5 * (var_ratio + mahalanobis - 1.0 - var_ratio.log()).sum(-1)


def diag_normal_metric(std: torch.Tensor, tangent: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Fisher metric of ``N(mean, diag std^2)`` in ``(mean, std)`` applied to a tangent: ``(dm / s^2, 2 ds / s^2)``.

    The Hessian of ``KL(N(m, s) || N(m + dm, s + ds))`` at zero (Gauss-Newton factor of the policy's Fisher).
    """
    d_mean, d_std = tangent
    precision = std.square().reciprocal()
    return d_mean * precision, 2.0 * d_std * precision


def positive_std(std, name: str = "std") -> torch.Tensor:
    """``std`` as a floating tensor, checked finite and > 0 (raises ValueError naming ``name``)."""
    std = torch.as_tensor(std)
    if not std.is_floating_point():
        std = std.to(torch.get_default_dtype())
    if not bool(torch.isfinite(std).all()) or not bool((std > 0).all()):
        raise ValueError(f"{name} must be finite and > 0, got {std}")
    return std
