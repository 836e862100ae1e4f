r"""PoWER: policy learning by weighting exploration with the returns (Kober & Peters, NIPS 2008; MLJ 2011)."""

from __future__ import annotations

import math

import torch

from ._base import _RefusedUpdate, _returns_without_signal, _SearchEM
from .episodes import EpisodeBatch
from .rwr import _ess_weights

_TRANSFORMS = (None, "exponential")


class PoWER(_SearchEM):
    r"""PoWER, the EM update of Kober & Peters (NIPS 2008; MLJ 2011, episodic form, and their reference code).

    Importance sampling over the best episodes seen so far: every evaluated episode ``(theta_j, R_j)`` is
    kept with the exploration ``sigma_j`` it was drawn with (the search's std at the time). With the current
    mean ``mu``, the ``n_best`` best kept episodes ``B_mu`` and the ``n_best_variance`` best ``B_sigma``:

        ``mu'_h = mu_h + sum_{j in B_mu} W_jh u_j (theta_jh - mu_h) / sum_{j in B_mu} W_jh u_j``,
        ``W_jh = sigma_jh^-2`` (per-sample weighting by the exploration of each sample),

        ``sigma'_h^2 = sum_{j in B_sigma} u_j (theta_jh - mu_h)^2 / sum_{j in B_sigma} u_j``,
        bounded to ``[lo, hi] sigma_{0h}^2`` with ``variance_bounds = (lo, hi)`` (default ``(0.1, 10)``,
        Kober's code: the std stays within ``[0.32, 3.2]`` of its initial value); a full covariance is refitted
        as ``sum u d d^T / sum u`` with the variance along every direction bounded the same way.

    Kober & Peters evaluate the *initial mean* first (the unperturbed policy); it enters the pool like any
    episode, so the mean only moves to a sample that did better. Here ``ask(n)`` returns the mean as row 0
    until the first update (``evaluate_mean=False`` turns this off); users of ``update`` include it themselves.
    One episode per update (how PoWER is normally run) is the plain path: the pool carries the signal. The
    variance is first updated once the pool holds 2 episodes.

    Noisy returns (``evaluations = m > 1``, not in the published PoWER): a return that depends on a random start
    as well as on ``theta`` ranks the luckiest draws best, and the pool, never re-evaluated, keeps them. With ``m``
    the kept vectors among the ``n_best`` best that have been run fewer than ``m`` times are asked for again (best
    first, before any new sample), and each kept return is the mean of its vector's runs ``R_j = (1 / m_j) sum R_jk``.
    Default ``1``: the published PoWER.

    Forgetting (``window = W``, not in the published PoWER): the pools hold the best episodes among the last ``W``
    told (re-runs count as episodes; a kept vector's age is that of its first run), so a return that was high by the
    luck of its start leaves the pools after ``W`` episodes instead of holding the mean for good: the all-time pool
    is elitist, and an elitist search on noisy returns stalls on its luckiest draws (the (mu + lambda) against
    (mu, lambda) selection of evolution strategies under noise). Default ``None``: every episode so far, as published.

    Weights ``u_j``: ``transform=None`` uses the returns themselves, an improper probability (``R > 0``
    required), as published; the default ``"exponential"`` uses ``u_j = exp((R_j - max R) / T)`` over each
    pool with ``T`` fixed or giving an effective sample size ``1 + ess_fraction (n - 1)`` of the pool's ``n``
    episodes: invariant to the returns' scale, offset and sign, and equal to PoWER on ``exp(R / T)``.

    Args:
        search: the ``GaussianSearch`` to improve.
        n_best: size of the mean's pool (Kober & Peters: 10).
        n_best_variance: size of the variance's pool (Kober & Peters: 100, "to avoid rapid convergence to 0").
        transform: None (``u = R``) or ``"exponential"``.
        temperature, ess_fraction: of the exponential transform.
        adapt_variance: update the exploration variance.
        variance_bounds: ``(lo, hi)`` relative to the initial variances.
        min_std, max_std: absolute bounds on the standard deviations.
        evaluate_mean: ``ask`` returns the mean as its first row until the first update.
        evaluations: runs of each vector of the mean's pool before its return is final (default 1: no re-runs).
        window: the pools hold the best of the last ``window`` episodes told (default None: of all, as published).
        theta_key, return_key, reward_key: episode keys (see ``Learner``).

    State (``state_dict``): ``kept_theta`` ``[K, P]``, ``kept_return`` ``[K]`` (best first), ``kept_std`` ``[K, P]``,
    ``kept_runs`` ``[K]`` (runs of each kept vector), ``kept_born`` ``[K]`` (the episode count at each kept vector's
    first run, from 1), ``told`` (episodes told so far).
    Example (one rollout per update, Kober & Peters' protocol: the first ask is the mean itself)::

        >>> import torch
        >>> from mpskills.policies import GaussianSearch
        >>> search = GaussianSearch(torch.zeros(2, dtype=torch.float64), 0.3)
        >>> learner, g = PoWER(search), torch.Generator().manual_seed(0)
        >>> for _ in range(200):
        ...     theta = learner.ask(1, generator=g)
        ...     stats = learner.tell(theta, torch.exp(-(theta - 0.5).square().sum(-1)))
        >>> bool((search.mean - 0.5).abs().max() < 0.15)
        True
    """

    _needs_two_samples = False

    def __init__(
        self,
        search,
        *,
        n_best: int = 10,
        n_best_variance: int = 100,
        transform: str | None = "exponential",
        temperature: float | None = None,
        ess_fraction: float = 0.5,
        adapt_variance: bool = True,
        variance_bounds: tuple[float, float] = (0.1, 10.0),
        min_std: float = 0.0,
        max_std: float = math.inf,
        evaluate_mean: bool = True,
        evaluations: int = 1,
        window: int | None = None,
        **keys,
    ):
        super().__init__(search, variance_bounds=variance_bounds, min_std=min_std, max_std=max_std, **keys)
        for name, value in (("n_best", n_best), ("n_best_variance", n_best_variance), ("evaluations", evaluations)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if window is not None and (not isinstance(window, int) or window < max(n_best, 2)):
            raise ValueError(f"window must be None or an int >= max(n_best, 2) = {max(n_best, 2)}, got {window!r}")
        if transform not in _TRANSFORMS:
            raise ValueError(f"transform must be one of {_TRANSFORMS}, got {transform!r}")
        if temperature is not None and not temperature > 0:
            raise ValueError(f"temperature must be > 0 or None, got {temperature}")
        if not 0.0 < ess_fraction < 1.0:
            raise ValueError(f"ess_fraction must be in (0, 1), got {ess_fraction}")
        self.n_best, self.n_best_variance, self.transform = n_best, n_best_variance, transform
        self.temperature, self.ess_fraction, self.adapt_variance = temperature, ess_fraction, adapt_variance
        self.mean_pending, self.evaluations, self.window = evaluate_mean, evaluations, window
        self.kept_theta = search.mean.new_zeros(0, search.n_params)
        self.kept_return = search.mean.new_zeros(0)
        self.kept_std = search.mean.new_zeros(0, search.n_params)
        self.kept_runs = search.mean.new_zeros(0)
        self.kept_born = search.mean.new_zeros(0)
        self.told = 0

    def ask(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[n, P]`` parameter vectors: the unperturbed mean first until the first update, else the kept vectors
        to run again (``evaluations``), then samples."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        if self.mean_pending:
            first = self.policy.mean.detach()[None].clone()
        else:
            first = self.kept_theta[: self.n_best][self.kept_runs[: self.n_best] < self.evaluations][:n].clone()
        if first.shape[0] == n:
            return first
        return torch.cat([first, super().ask(n - first.shape[0], generator)])

    def _no_signal(self, batch: EpisodeBatch) -> str | None:
        return None  # the pool, not the batch, carries PoWER's signal (checked in _update)

    def _weights(self, returns: torch.Tensor) -> torch.Tensor:
        if self.transform is None:
            return returns
        return _ess_weights(returns, self.temperature, self.ess_fraction)[0]

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        if self.transform is None and not bool((batch.returns > 0).all()):
            raise ValueError(
                f"PoWER needs returns > 0 (they weight the episodes), got min {batch.returns.min().item():.4g}; "
                'pass transform="exponential" for returns of any sign'
            )
        self.mean_pending = False
        search, mean = self.policy, self.policy.mean.detach()
        inputs, batch_returns = batch.inputs.detach(), batch.returns.detach()
        rerun = (inputs[:, None] == self.kept_theta[None]).all(-1)  # [B, K]: a run of a kept vector
        # a re-run kept vector's return becomes the mean of all its runs, R_j = (m_j R_j + sum of new runs) / m'_j
        counts = rerun.sum(0).to(self.kept_runs)
        kept_runs = self.kept_runs + counts
        rerun_mean = (self.kept_runs * self.kept_return + rerun.T.to(batch_returns) @ batch_returns) / kept_runs
        kept_return = torch.where(counts > 0, rerun_mean, self.kept_return)
        new = ~rerun.any(1)
        std = search.stddev.detach().expand_as(inputs[new])
        theta = torch.cat([self.kept_theta, inputs[new]])
        returns = torch.cat([kept_return, batch_returns[new]])
        stds = torch.cat([self.kept_std, std])
        runs = torch.cat([kept_runs, torch.ones_like(batch_returns[new])])
        born = torch.cat([self.kept_born, (self.told + 1 + new.nonzero()[:, 0]).to(self.kept_born)])  # episode numbers
        self.told += inputs.shape[0]
        order = returns.argsort(descending=True, stable=True)
        if self.window is not None:  # forget the episodes older than the last `window`
            order = order[born[order] > self.told - self.window]
        order = order[: max(self.n_best, self.n_best_variance)]
        self.kept_theta, self.kept_return, self.kept_std = theta[order], returns[order], stds[order]
        self.kept_runs, self.kept_born = runs[order], born[order]
        stats = {"pool_size": float(order.shape[0]), "best_return": self.kept_return[0].item()}
        if order.shape[0] < 2:
            return {**stats, "kl": 0.0}  # only one episode so far (the mean's rollout): nothing to weight
        if _returns_without_signal(self.kept_return):
            raise _RefusedUpdate("all kept returns are equal to round-off (no signal)")
        deviation = self.kept_theta - mean
        u = self._weights(self.kept_return[: self.n_best])
        weight = u[:, None] * self.kept_std[: self.n_best].square().reciprocal()  # u_j W_j
        new_mean = mean + (weight * deviation[: self.n_best]).sum(0) / weight.sum(0)
        covariance = None
        if self.adapt_variance:
            v = self._weights(self.kept_return[: self.n_best_variance])
            d = deviation[: self.n_best_variance]
            covariance = (d * (v / v.sum())[:, None]).mT @ d
        return {**stats, **self._set(new_mean, covariance, u)}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "kept_theta": self.kept_theta, "kept_return": self.kept_return,
                "kept_std": self.kept_std, "kept_runs": self.kept_runs, "kept_born": self.kept_born, "told": self.told,
                "mean_pending": self.mean_pending}

    def load_state_dict(self, state) -> None:
        super().load_state_dict(state)
        self.kept_theta, self.kept_return, self.kept_std = state["kept_theta"], state["kept_return"], state["kept_std"]
        self.kept_runs, self.kept_born, self.told = state["kept_runs"], state["kept_born"], int(state["told"])
        self.mean_pending = bool(state["mean_pending"])
