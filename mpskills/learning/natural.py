r"""Natural policy gradient ``F^-1 g`` by autograd Fisher-vector products and conjugate gradient."""

from __future__ import annotations

import torch

from ._base import Learner
from .episodes import EpisodeBatch
from .bound import advantage_weights, reward_to_go
from .fisher import conjugate_gradient, fisher_operator


class NaturalPG(Learner):
    r"""Natural policy gradient: ``theta += alpha F^-1 g`` with ``alpha = sqrt(2 eps / g^T F^-1 g)``.

    Terms 1 and 2 of the reward-weighted bound (Peters & Schaal, ICONIP 2007, sec. 3.1; Kakade 2002;
    Peters & Schaal, Neural Networks 2008, sec. 3): ``g = grad L`` at ``theta' = theta`` with weights
    ``w_i = R_i - mean R`` (episodic) or ``w_{i,t} = Q_{i,t} - mean_i Q_{i,t}`` (step-based, ``Q`` the reward
    to go), in one backward pass; ``F v`` by ``torch.func`` in Gauss-Newton form
    (``mpskills.learning.fisher``), ``(F + lambda I) x = g`` by conjugate gradient; the step size
    makes the second-order KL of the step equal ``kl_bound`` (default: adaptive, see ``Learner``). Works for
    any policy module with thousands of parameters: memory and time are a few forward/backward passes per CG
    iteration. ``update`` uses standardised returns.

    The damping is relative, so that it means the same at any parameter scale: ``lambda = damping *
    g^T F g / g^T g`` (the Fisher's curvature along the gradient, one extra Fisher-vector product).

    Args:
        policy: a ``GaussianSearch`` or a step-based policy (see ``Learner``).
        kl_bound: ``eps``; or ``lr`` for a fixed step ``theta += lr F^-1 g``.
        damping: Tikhonov damping relative to the curvature along ``g``.
        cg_iterations: conjugate-gradient iterations.
        fisher_fraction: fraction of the (step-based) episodes, every ``1/fraction``-th one, on which the
            Fisher-vector products are evaluated (Schulman et al. 2015 use 0.1); the gradient uses all.
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    Example (ask/tell on a quadratic return, at the defaults)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.1)
        >>> learner, g = NaturalPG(search), torch.Generator().manual_seed(0)
        >>> for _ in range(30):
        ...     thetas = learner.ask(10, generator=g)
        ...     stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
        >>> bool((search.mean - 1.0).abs().max() < 0.2)
        True
    """

    def __init__(
        self,
        policy,
        *,
        lr: float | None = None,
        kl_bound: float | None = None,
        damping: float = 1e-4,
        cg_iterations: int = 10,
        fisher_fraction: float = 1.0,
        **keys,
    ):
        super().__init__(policy, lr=lr, kl_bound=kl_bound, **keys)
        if damping < 0 or cg_iterations < 1:
            raise ValueError(f"damping must be >= 0 and cg_iterations >= 1, got {damping} and {cg_iterations}")
        if not 0.0 < fisher_fraction <= 1.0:
            raise ValueError(f"fisher_fraction must be in (0, 1], got {fisher_fraction}")
        self.damping, self.cg_iterations, self.fisher_fraction = damping, cg_iterations, fisher_fraction

    def _weights(self, batch: EpisodeBatch) -> torch.Tensor:
        if self.episodic or batch.rewards is None:
            return advantage_weights(batch.returns, batch.returns.mean())
        to_go = reward_to_go(batch.rewards)
        return advantage_weights(to_go, to_go.mean(0))

    def natural_gradient(self, episodes) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x ~= (F + lambda I)^-1 g, g)``, both ``[P]``, for a batch of episodes (raw returns), without a step."""
        x, g = self._solve(self._read(episodes))[:2]
        return x, g

    def _solve(self, batch: EpisodeBatch):
        g = self.function.bound_gradient(batch.inputs, self._weights(batch))
        fisher_inputs = batch.inputs
        if not self.episodic and self.fisher_fraction < 1.0:
            fisher_inputs = batch.inputs[:: max(1, round(1.0 / self.fisher_fraction))]
        fisher = fisher_operator(self.function, fisher_inputs)
        damping = self.damping * (g @ fisher(g)) / (g @ g).clamp_min(torch.finfo(g.dtype).tiny)

        def operator(v):
            return fisher(v) + damping * v

        natural, cg_stats = conjugate_gradient(operator, g, iterations=self.cg_iterations)
        return natural, g, {**cg_stats, "damping": float(damping)}, fisher, damping

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        natural, g, cg_stats, fisher, damping = self._solve(self._standardised(batch))
        # (F + lambda I) x = g by CG, so F x ~= g - lambda x: no further product for d^T F d
        step = self._step(batch, natural, fisher=fisher, f_direction=g - damping * natural)
        return {"grad_norm": g.norm().item(), "natural_grad_norm": natural.norm().item(), **cg_stats, **step}
