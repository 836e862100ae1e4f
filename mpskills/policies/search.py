"""Episodic search distribution ``N(theta; mu, Sigma)`` over a policy's parameter vector."""

from __future__ import annotations

import torch
from torch import nn

from mpskills.random import STREAM_EXPLORATION, keyed_normal

from .normal import LOG_2PI, diag_normal_kl, diag_normal_log_prob, diag_normal_metric, positive_std

_COVARIANCES = ("diag", "full")


def _full_normal_kl(mean0, tril0, mean1, tril1) -> torch.Tensor:
    r"""``KL(N(m0, L0 L0^T) || N(m1, L1 L1^T))``, a scalar.

    ``KL = 1/2 (tr(S1^-1 S0) + (m1 - m0)^T S1^-1 (m1 - m0) - P + log det S1 - log det S0)``, evaluated with
    one triangular solve ``L1^-1 [L0, m1 - m0]``.
    """
    whitened = torch.linalg.solve_triangular(tril1, torch.cat([tril0, (mean1 - mean0)[:, None]], 1), upper=False)
    log_det_ratio = 2.0 * (tril1.diagonal().log().sum() - tril0.diagonal().log().sum())
    return 0.5 * (whitened.square().sum() - mean0.shape[0] + log_det_ratio)


class GaussianSearch(nn.Module):
    r"""Gaussian search distribution ``p_theta'(theta) = N(theta; mu, Sigma)`` for episodic (parameter) exploration.

    Each episode draws one parameter vector ``theta_i ~ N(mu, Sigma)`` and runs the deterministic policy
    it defines; the episode's log-likelihood in the reward-weighted bound of Peters & Schaal (ICONIP 2007,
    eqs. 3-5) is then ``log p(tau_i) = log N(theta_i; mu, Sigma) + const`` with
    ``log N = -1/2 (theta - mu)^T Sigma^-1 (theta - mu) - 1/2 log det(2 pi Sigma)``.

    Parameterisation: ``mean`` (``mu``, ``[P]``) and ``log_std`` (``[P]``); with ``covariance="full"``
    ``Sigma = L L^T`` with the Cholesky factor ``L = diag(exp(log_std)) + tril(scale_offdiag, -1)``
    (``scale_offdiag`` ``[P, P]``, only its strictly lower part is used). With ``learn_std=False`` the
    scale is a buffer (the default): the gradient learners then move only ``mu``, spending their whole step on
    it, and the EM learners and CMA-ES still set the scale via ``set_parameters``. ``learn_std=True`` makes the
    scale trainable too (the gradient learners then estimate ``2P`` unknowns: the eNAC regression needs
    ``B >= 2P + 1`` episodes instead of ``P + 1``). ``episodic = True`` tells the learners that ``theta`` is
    drawn once per episode.

    Args:
        mean: initial ``mu``, ``[P]`` (its dtype/device are the module's).
        std: initial standard deviation, a positive scalar or ``[P]``.
        covariance: ``"diag"`` or ``"full"``.
        learn_std: whether the scale is an ``nn.Parameter`` (default False: a buffer).

    Shapes: ``sample(n) -> [n, P]``, ``sample_keyed(keys [n]) -> [n, P]``, ``log_prob([*batch, P]) -> [*batch]``.
    Example::

        >>> import torch
        >>> search = GaussianSearch(torch.zeros(3), 0.5)
        >>> thetas = search.sample(10, generator=torch.Generator().manual_seed(0))
        >>> thetas.shape, search.log_prob(thetas).shape
        (torch.Size([10, 3]), torch.Size([10]))
    """

    episodic = True

    def __init__(self, mean, std, covariance: str = "diag", learn_std: bool = False):
        super().__init__()
        mean = torch.as_tensor(mean)
        if not mean.is_floating_point():
            mean = mean.to(torch.get_default_dtype())
        if mean.ndim != 1 or mean.numel() == 0:
            raise ValueError(f"mean must be a non-empty vector [P], got shape {tuple(mean.shape)}")
        if not bool(torch.isfinite(mean).all()):
            raise ValueError("mean must be finite")
        if covariance not in _COVARIANCES:
            raise ValueError(f"covariance must be one of {_COVARIANCES}, got {covariance!r}")
        std = positive_std(std).to(dtype=mean.dtype, device=mean.device)
        if std.ndim > 1 or (std.ndim == 1 and std.shape[0] != mean.shape[0]):
            raise ValueError(f"std must be a scalar or [P={mean.shape[0]}], got shape {tuple(std.shape)}")
        self.covariance = covariance
        self.mean = nn.Parameter(mean.clone())
        scale = [("log_std", std.log().expand(mean.shape).clone())]
        if covariance == "full":
            scale.append(("scale_offdiag", mean.new_zeros(mean.shape[0], mean.shape[0])))
        for name, value in scale:
            if learn_std:
                self.register_parameter(name, nn.Parameter(value))
            else:
                self.register_buffer(name, value)

    @property
    def n_params(self) -> int:
        """Dimension ``P`` of the searched parameter vector."""
        return self.mean.shape[0]

    @property
    def stddev(self) -> torch.Tensor:
        """Marginal standard deviations ``sqrt(diag Sigma)``, ``[P]``."""
        if self.covariance == "diag":
            return self.log_std.exp()
        return self.scale_tril.square().sum(-1).sqrt()

    @property
    def scale_tril(self) -> torch.Tensor:
        """Cholesky factor ``L`` of ``Sigma = L L^T``, ``[P, P]``."""
        diagonal = torch.diag_embed(self.log_std.exp())
        if self.covariance == "diag":
            return diagonal
        return diagonal + torch.tril(self.scale_offdiag, -1)

    @property
    def covariance_matrix(self) -> torch.Tensor:
        """``Sigma``, ``[P, P]``."""
        scale_tril = self.scale_tril
        return scale_tril @ scale_tril.mT

    def distribution_parameters(self, inputs=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu [P], sigma [P])`` (diag) or ``(mu [P], L [P, P])`` (full); ``inputs`` is ignored (no state)."""
        if self.covariance == "diag":
            return self.mean, self.log_std.exp()
        return self.mean, self.scale_tril

    def kl_from_parameters(self, old: tuple, new: tuple) -> torch.Tensor:
        """``KL(N_old || N_new)`` from two ``distribution_parameters`` tuples, a scalar."""
        if self.covariance == "diag":
            return diag_normal_kl(*old, *new)
        return _full_normal_kl(*old, *new)

    def fisher_metric(self, parameters: tuple, tangent: tuple) -> tuple[torch.Tensor, torch.Tensor]:
        r"""The Fisher metric in ``distribution_parameters`` coordinates applied to ``tangent``.

        Diag: ``(dm / s^2, 2 ds / s^2)``. Full: ``(Sigma^-1 dm, Sigma^-1 dSigma Sigma^-1 L)`` with
        ``dSigma = dL L^T + L dL^T``, the gradient of the KL's second-order term ``1/4 tr((Sigma^-1 dSigma)^2)``.
        """
        if self.covariance == "diag":
            return diag_normal_metric(parameters[1], tangent)
        tril, (d_mean, d_tril) = parameters[1], tangent
        d_sigma = d_tril @ tril.mT + tril @ d_tril.mT
        inverse_transpose = torch.linalg.solve_triangular(tril.mT, torch.eye(tril.shape[0], dtype=tril.dtype, device=tril.device), upper=True)
        precision = inverse_transpose @ inverse_transpose.mT
        return precision @ d_mean, precision @ d_sigma @ inverse_transpose

    def kl(self, other: "GaussianSearch") -> torch.Tensor:
        """``KL(self || other)``, a scalar (both must have the same ``n_params``)."""
        if not isinstance(other, GaussianSearch) or other.n_params != self.n_params:
            raise ValueError(f"other must be a GaussianSearch with n_params={self.n_params}")
        if self.covariance == other.covariance:
            return self.kl_from_parameters(self.distribution_parameters(), other.distribution_parameters())
        return _full_normal_kl(self.mean, self.scale_tril, other.mean, other.scale_tril)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``theta_i = mu + L eps_i``, ``eps_i ~ N(0, I)``; returns detached ``[n, P]``."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        eps = torch.randn(n, self.n_params, generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        return self._shift(eps)

    def sample_keyed(self, keys: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """``theta_i = mu + L eps_i`` with ``eps_i`` drawn from episode ``i``'s key (``mpskills.random``, stream
        ``STREAM_EXPLORATION``), the same in any process and batch; ``keys`` ``[n]`` int64 -> detached ``[n, P]``.
        ``episodes`` (the episode numbers) is not needed: the key alone fixes the draw."""
        return self._shift(keyed_normal(keys.to(self.mean.device), (self.n_params,), STREAM_EXPLORATION,
                                        dtype=self.mean.dtype))

    @torch.no_grad()
    def _shift(self, eps: torch.Tensor) -> torch.Tensor:
        """Standard normal ``eps`` ``[n, P]`` -> ``mu + L eps``."""
        if self.covariance == "diag":
            return self.mean + eps * self.log_std.exp()
        return self.mean + eps @ self.scale_tril.mT

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        """``log N(theta; mu, Sigma)``, ``[*batch, P] -> [*batch]``."""
        if theta.ndim < 1 or theta.shape[-1] != self.n_params:
            raise ValueError(f"theta must have shape [*batch, P={self.n_params}], got {tuple(theta.shape)}")
        if self.covariance == "diag":
            return diag_normal_log_prob(theta, self.mean, self.log_std.exp())
        diff = (theta - self.mean).reshape(-1, self.n_params).mT
        z = torch.linalg.solve_triangular(self.scale_tril, diff, upper=False)
        log_det = self.log_std.sum()
        return (-0.5 * z.square().sum(0) - log_det - 0.5 * self.n_params * LOG_2PI).reshape(theta.shape[:-1])

    def entropy(self) -> torch.Tensor:
        """``1/2 log det(2 pi e Sigma) = P/2 (1 + log 2 pi) + sum log L_jj``, a scalar."""
        return 0.5 * self.n_params * (1.0 + LOG_2PI) + self.log_std.sum()

    @torch.no_grad()
    def set_parameters(self, mean: torch.Tensor | None = None, covariance: torch.Tensor | None = None) -> None:
        """Overwrite ``mu`` and/or ``Sigma`` in place (the EM learners' closed-form maximiser).

        ``covariance`` is ``[P]`` (variances) or ``[P, P]``; a diagonal search keeps only its diagonal.
        """
        if mean is not None:
            if mean.shape != self.mean.shape or not bool(torch.isfinite(mean).all()):
                raise ValueError(f"mean must be finite with shape {tuple(self.mean.shape)}, got {tuple(mean.shape)}")
            self.mean.copy_(mean)
        if covariance is None:
            return
        if covariance.shape not in (self.mean.shape, (self.n_params, self.n_params)):
            raise ValueError(f"covariance must be [P] or [P, P] with P={self.n_params}, got {tuple(covariance.shape)}")
        if covariance.ndim == 1 or self.covariance == "diag":
            variances = covariance if covariance.ndim == 1 else covariance.diagonal()
            if not bool((variances > 0).all()) or not bool(torch.isfinite(variances).all()):
                raise ValueError("covariance must have positive finite variances")
            self.log_std.copy_(0.5 * variances.log())
            if self.covariance == "full":
                self.scale_offdiag.zero_()
            return
        scale_tril, info = torch.linalg.cholesky_ex(covariance)
        if int(info) != 0 or not bool(torch.isfinite(scale_tril).all()):
            where = f" at order {int(info)}" if int(info) else ""
            raise ValueError(f"covariance must be a finite symmetric positive-definite [P, P] matrix (its Cholesky "
                             f"factorisation fails{where})")
        self.log_std.copy_(scale_tril.diagonal().log())
        self.scale_offdiag.copy_(torch.tril(scale_tril, -1))


class CandidateSearch(nn.Module):
    r"""The parameter vectors of a batch set by the main process: an ask/tell learner's candidates, by episode number.

    Ask/tell learners choose each batch's ``theta_1 .. theta_B`` themselves (CMA-ES samples its own
    population, PoWER's first ask is the mean). ``set(theta)`` stores them in the buffer ``candidates``
    ``[B, P]`` before the batch is collected; episode ``e`` then runs ``candidates[e mod B]``
    (``sample_keyed(keys, episodes)``). Since a collector's batch ``t`` holds exactly the episodes
    ``t B .. t B + B - 1`` (``mpskills.sim.BatchedMujocoEnv``'s numbering) sorted by number, row ``i`` of
    the batch ran ``theta_i`` on every backend: the buffer reaches worker processes and Ray actors with
    the policy's weights (TorchRL sends parameters and buffers), before every batch.

    ``mean`` is ``search``'s mean (the deterministic policy's parameters, ``ExplorationType.DETERMINISTIC``);
    ``search`` is the learner's distribution (e.g. the ``GaussianSearch`` that PoWER or CMA-ES updates) and
    travels with it.

    Typical loop (``learner.ask``/``tell`` of ``mpskills.learning``)::

        search = CandidateSearch(gaussian, batch_size=B)
        policy = DMPPolicy(dmp, controller, env.dt, env.horizon, search=search)
        collector = make_collector(env_fn, policy, B, backend=...)
        search.set(learner.ask(B, generator=g))
        for episodes in collector:            # the collector syncs the new candidates before each batch
            learner.tell(episodes["theta"][:, 0], episodes["next", "reward"].sum((1, 2)))
            search.set(learner.ask(B, generator=g))

    Example::

        >>> import torch
        >>> search = CandidateSearch(GaussianSearch(torch.zeros(2), 1.0), batch_size=3)
        >>> search.set(torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))
        >>> search.sample_keyed(torch.zeros(4, dtype=torch.long), torch.tensor([3, 4, 5, 6]))
        tensor([[1., 1.],
                [2., 2.],
                [3., 3.],
                [1., 1.]])

    Args:
        search: the learner's search distribution (anything with ``mean`` ``[P]``, e.g. ``GaussianSearch``).
        batch_size: ``B``, the candidates per batch (the collector's ``episodes_per_batch``).
    """

    episodic = True

    def __init__(self, search: nn.Module, batch_size: int):
        super().__init__()
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        self.search = search
        mean = search.mean.detach()
        self.register_buffer("candidates", mean.expand(batch_size, -1).clone())

    @property
    def mean(self) -> torch.Tensor:
        return self.search.mean

    @property
    def n_params(self) -> int:
        return self.candidates.shape[1]

    @torch.no_grad()
    def set(self, theta: torch.Tensor) -> None:
        """Store the next batch's candidates ``theta`` ``[B, P]`` (copied into the buffer, its dtype and device)."""
        if tuple(theta.shape) != tuple(self.candidates.shape) or not bool(torch.isfinite(theta).all()):
            raise ValueError(f"theta must be finite with shape [B, P] = {list(self.candidates.shape)}, "
                             f"got {list(theta.shape)}")
        self.candidates.copy_(theta)

    def sample_keyed(self, keys: torch.Tensor, episodes: torch.Tensor | None = None) -> torch.Tensor:
        """The candidates of episodes ``episodes`` ``[n]`` (global numbers): ``candidates[episodes mod B]``, ``[n, P]``."""
        if episodes is None:
            raise ValueError("episodes: CandidateSearch hands out its candidates by episode number (the env's "
                             "'episode' observation), got None")
        return self.candidates[episodes.to(self.candidates.device) % self.candidates.shape[0]]

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """The first ``n`` candidates (for episodes without numbers, e.g. ``n = B`` envs reset together)."""
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self.candidates.shape[0]:
            raise ValueError(f"n must be an int in [1, B={self.candidates.shape[0]}], got {n!r}")
        return self.candidates[:n].clone()
