r"""Finite-difference policy gradient: regression of returns on random parameter perturbations."""

from __future__ import annotations

import torch

from ..policies.search import GaussianSearch
from ._base import Learner, _Batch, _regression_with_offset


class FiniteDifference(Learner):
    r"""Finite-difference gradient of ``J(theta)`` by regression (Peters & Schaal, Neural Networks 2008, sec. 2.1).

    The derivative-free reference beside the bound: perturb the deterministic policy's parameters,
    ``theta_i = theta + Delta_i`` (``Delta_i`` drawn from the search distribution's scale via ``ask``), and
    solve ``R_i = J_ref + Delta_i^T g`` by least squares *with* the constant ``J_ref``
    (``[g; J_ref] = (Delta^T Delta)^-1 Delta^T R`` with ``Delta`` augmented by a column of ones).
    Only the mean ``theta = mu`` moves: ``mu += alpha g``, ``alpha = lr`` or the KL-bounded step on the
    search distribution (``alpha = sqrt(2 eps / g^T Sigma^-1 g)``).

    Args:
        search: the ``GaussianSearch`` whose mean is ``theta`` and whose scale sets the perturbations.
        lr, kl_bound: the step (see ``Learner``).
        ridge: ridge penalty on ``g`` (needed when ``B < P + 1``).
    """

    def __init__(self, search, *, lr: float | None = None, kl_bound: float | None = 0.01, ridge: float = 0.0):
        if not isinstance(search, GaussianSearch):
            raise ValueError(f"search must be a GaussianSearch, got {type(search).__name__}")
        super().__init__(search, lr=lr, kl_bound=kl_bound)
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        self.ridge = ridge

    def gradient(self, episodes) -> torch.Tensor:
        """The regression's gradient estimate ``g`` ``[P]`` (w.r.t. ``mu``), without a step."""
        return self._gradient(self._read(episodes))

    def _gradient(self, batch: _Batch) -> torch.Tensor:
        perturbations = batch.inputs - self.policy.mean.detach()
        return _regression_with_offset(perturbations, batch.returns, self.ridge, "FiniteDifference")[0]

    def _update(self, batch: _Batch) -> dict[str, float]:
        g = self._gradient(batch)
        direction = self._flatten(
            {name: g if name == "policy.mean" else torch.zeros_like(p) for name, p in self._params().items()}
        )
        return {"grad_norm": g.norm().item(), **self._step(batch, direction)}
