r"""Finite-difference policy gradient: regression of returns on random parameter perturbations."""

from __future__ import annotations

import torch

from ._base import Learner, _regression_with_offset
from .episodes import EpisodeBatch


class FiniteDifference(Learner):
    r"""Finite-difference gradient of ``J(theta)`` by regression (Peters & Schaal, Neural Networks 2008, sec. 2.1).

    The derivative-free reference beside the bound: perturb the deterministic policy's parameters,
    ``theta_i = theta + Delta_i`` (``Delta_i`` drawn from the search distribution's scale via ``ask``), and
    solve ``R_i = J_ref + Delta_i^T g`` by least squares *with* the constant ``J_ref``
    (``[g; J_ref] = (Delta^T Delta)^-1 Delta^T R`` with ``Delta`` augmented by a column of ones).
    Only the mean ``theta = mu`` moves: ``mu += alpha g``, ``alpha = lr`` or the KL-bounded step on the
    search distribution (``alpha = sqrt(2 eps / g^T Sigma^-1 g)``, default: adaptive, see ``Learner``).
    The returns are standardised before the regression, which solves its normal equations by Cholesky
    (bitwise reproducible; see ``ENAC`` for ``ridge``).

    Args:
        search: the ``GaussianSearch`` whose mean is ``theta`` and whose scale sets the perturbations.
        lr, kl_bound: the step (see ``Learner``).
        ridge: relative ridge penalty on ``g`` (default 1e-6, as ``ENAC``: solvable at any ``B``; 0 needs ``B >= P + 1``).
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    Example (ask/tell on a quadratic return, at the defaults)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.1)
        >>> learner, g = FiniteDifference(search), torch.Generator().manual_seed(0)
        >>> for _ in range(30):
        ...     thetas = learner.ask(10, generator=g)
        ...     stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
        >>> bool((search.mean - 1.0).abs().max() < 0.2)
        True
    """

    def __init__(self, search, *, lr: float | None = None, kl_bound: float | None = None, ridge: float = 1e-6, **keys):
        if not getattr(search, "episodic", False):
            raise ValueError(f"search must be an episodic search distribution (GaussianSearch), got {type(search).__name__}")
        super().__init__(search, lr=lr, kl_bound=kl_bound, **keys)
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        self.ridge = ridge

    def gradient(self, episodes) -> torch.Tensor:
        """The regression's gradient estimate ``g`` ``[P]`` (w.r.t. ``mu``, raw returns), without a step."""
        return self._gradient(self._read(episodes))

    def _gradient(self, batch: EpisodeBatch) -> torch.Tensor:
        perturbations = batch.inputs - self.policy.mean.detach()
        return _regression_with_offset(perturbations, batch.returns, self.ridge, "FiniteDifference")[0]

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        g = self._gradient(self._standardised(batch))
        params = self.function.params()
        direction = self.function.flatten(
            {name: g if name == "policy.mean" else torch.zeros_like(p) for name, p in params.items()}
        )
        return {"grad_norm": g.norm().item(), **self._step(batch, direction)}
