r"""Episodic Natural Actor-Critic: the natural gradient by regression on the compatible features."""

from __future__ import annotations

from ._base import Learner, _regression_with_offset
from .episodes import EpisodeBatch


class ENAC(Learner):
    r"""Episodic Natural Actor-Critic (Peters & Schaal, ICONIP 2007, sec. 3.2; Neural Networks 2008, Table 4).

    Term 2 of the reward-weighted bound estimated without ``F``: regress the returns on the summed
    compatible features plus a constant,
    ``R_i = (sum_t grad log pi(a_t|s_t))^T w + J``, solved by least squares;
    ``w`` is the natural gradient ``F^-1 g`` and ``J`` the value of the start state (the baseline).
    The step is ``theta += alpha w``, ``alpha = lr`` or ``sqrt(2 eps / w^T F w)`` (one Fisher-vector product;
    default: adaptive, see ``Learner``). The returns are standardised before the regression (``w`` is
    then in units of the returns' std; the KL-bounded step does not depend on it).

    The regression solves its normal equations by Cholesky (bitwise reproducible). The ridge is relative to
    ``tr(Psi^T Psi) / P`` (the constant is not shrunk): the default 1e-6 changes a well-determined regression
    (``B >= P + 1``) only in its sixth digit and makes one with fewer episodes than unknowns (the paper's
    T-ball: 50 episodes, 57 unknowns) solvable; ``ridge = 0`` is the plain least squares, which raises a
    ValueError naming the minimum below ``B = P + 1``.

    Args:
        policy: a ``GaussianSearch`` or a step-based policy (see ``Learner``).
        lr, kl_bound: the step (see ``Learner``).
        ridge: relative ridge penalty on ``w`` (default 1e-6).
        theta_key, return_key, reward_key: episode keys (see ``Learner``).
    Example (ask/tell on a quadratic return, at the defaults)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.1)
        >>> learner = ENAC(search)
        >>> g = torch.Generator().manual_seed(0)
        >>> for _ in range(20):
        ...     thetas = learner.ask(8, generator=g)
        ...     stats = learner.tell(thetas, -(thetas - 1.0).square().sum(-1))
        >>> bool((search.mean - 1.0).abs().max() < 0.2)
        True
    """

    def __init__(self, policy, *, lr: float | None = None, kl_bound: float | None = None, ridge: float = 1e-6, **keys):
        super().__init__(policy, lr=lr, kl_bound=kl_bound, **keys)
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        self.ridge = ridge

    def natural_gradient(self, episodes):
        """The regression's ``(w [P], J [])`` for a batch of episodes (raw returns), without a step."""
        return self._regress(self._read(episodes))

    def _regress(self, batch: EpisodeBatch):
        psi = self.function.compatible_features(batch.inputs)
        return _regression_with_offset(psi, batch.returns, self.ridge, "ENAC")

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        batch = self._standardised(batch)
        w, value = self._regress(batch)
        return {"natural_grad_norm": w.norm().item(), "baseline": value.item(), **self._step(batch, w)}
