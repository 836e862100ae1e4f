"""What every learner shares: reading episodes, the policy's log-likelihood as a function of its parameters,
per-sample compatible features, the KL-bounded step, and refusing non-finite updates."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.func import functional_call, grad, vmap

from ..policies.search import GaussianSearch
from .bound import effective_sample_size, reward_weighted_log_likelihood, reward_weights, temperature_for_ess
from .fisher import fisher_operator


class _RefusedUpdate(RuntimeError):
    """Raised inside an update whose result is not finite; ``Learner.update`` restores the parameters."""


class _Batch(NamedTuple):
    """One batch of episodes as the learners read it.

    ``inputs``: ``theta`` ``[B, P]`` (episodic) or the step TensorDict ``[B, T]`` without ``"next"``;
    ``returns``: ``R_i`` ``[B]``; ``rewards``: ``r_{i,t}`` ``[B, T]`` or None (episode-level returns only).
    """

    inputs: torch.Tensor | TensorDictBase
    returns: torch.Tensor
    rewards: torch.Tensor | None


class _Call(nn.Module):
    """Wraps a policy so that ``torch.func.functional_call`` can call any of its methods by name."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, method: str, *args):
        return getattr(self.policy, method)(*args)


class Learner:
    r"""Base of the learners: built from a policy module, ``update(episodes) -> dict`` of float statistics.

    The policy is either a ``GaussianSearch`` (episodic exploration: episodes carry ``"theta"`` ``[B, P]``
    and ``"return"`` ``[B]`` or ``("next", "reward")`` ``[B, T, 1]``), or a step-based policy such as
    ``GaussianPolicy`` (episodes ``[B, T]`` with the policy's observation keys, ``"action"`` and
    ``("next", "reward")``). A policy provides ``log_prob(inputs)``, ``distribution_parameters(inputs)``
    and ``kl_from_parameters(old, new)`` (optionally ``fisher_metric(parameters, tangent)``, the closed-form
    Fisher in its distribution parameters), all plain functions of its parameters; its trainable
    parameters (``requires_grad``) are the ``theta`` of Peters & Schaal (ICONIP 2007), flattened in
    ``named_parameters`` order into a vector ``[P]``.

    Step size (gradient learners): with ``lr`` the fixed step ``theta += lr * d``; otherwise the step
    that moves the trajectory distribution by ``KL ~= kl_bound``: ``alpha = sqrt(2 eps / d^T F d)``.

    An update whose returns or result are not finite is refused with a ``RuntimeWarning``: the
    parameters stay as they were and the statistics carry ``refused = 1``.
    """

    def __init__(self, policy: nn.Module, *, lr: float | None = None, kl_bound: float | None = 0.01):
        if not isinstance(policy, nn.Module):
            raise ValueError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
        for name, value in (("lr", lr), ("kl_bound", kl_bound)):
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or None, got {value}")
        self.policy = policy
        self.lr, self.kl_bound = lr, kl_bound
        self.episodic = isinstance(policy, GaussianSearch)
        self._call = _Call(policy)
        self._names = [name for name, p in policy.named_parameters() if p.requires_grad]
        if not self._names:
            raise ValueError("policy has no trainable parameters (requires_grad)")

    # -- parameters as one vector ------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        """Number ``P`` of trainable parameters the learner moves."""
        return sum(p.numel() for p in self._params().values())

    def _params(self) -> dict[str, torch.Tensor]:
        """The trainable parameters by name (prefixed ``policy.`` for ``functional_call`` on ``_Call``)."""
        named = dict(self.policy.named_parameters())
        return {f"policy.{name}": named[name] for name in self._names}

    def _flatten(self, tensors: dict[str, torch.Tensor], batch_dims: int = 0) -> torch.Tensor:
        """Concatenate per-parameter tensors ``[*b, *shape]`` into ``[*b, P]``."""
        return torch.cat([t.reshape(*t.shape[:batch_dims], -1) for t in tensors.values()], -1)

    def _unflatten(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Split ``[P]`` back into tensors shaped like the parameters."""
        params = self._params()
        chunks = flat.split([p.numel() for p in params.values()])
        return {name: chunk.view_as(p) for (name, p), chunk in zip(params.items(), chunks)}

    def _detached_params(self) -> dict[str, torch.Tensor]:
        return {name: p.detach() for name, p in self._params().items()}

    @torch.no_grad()
    def _apply(self, delta: torch.Tensor) -> None:
        """``theta <- theta + delta`` (flat ``[P]``); refused when ``delta`` is not finite."""
        if not bool(torch.isfinite(delta).all()):
            raise _RefusedUpdate("the parameter step is not finite")
        for p, d in zip(self._params().values(), self._unflatten(delta).values()):
            p.add_(d)

    # -- the policy as a function of its parameters --------------------------------------------------
    def _fcall(self, params: dict, method: str, *args):
        return functional_call(self._call, params, (method, *args), strict=False)

    def log_prob(self, params: dict, inputs) -> torch.Tensor:
        """``log p_theta'(tau_i)`` ``[B]`` (episodic) or ``log pi_theta'(a_t | s_t)`` ``[B, T]`` at ``params``."""
        return self._fcall(params, "log_prob", inputs)

    def compatible_features(self, inputs, per_step: bool = False) -> torch.Tensor:
        r"""Per-sample ``psi = grad_theta log p`` (the compatible features), one ``torch.func`` vmap of ``grad``.

        Episodic: ``psi_i = grad log N(theta_i; mu, Sigma)`` ``[B, P]``. Step-based: per episode
        ``psi_i = sum_t grad log pi(a_t | s_t)`` ``[B, P]``, or with ``per_step`` ``psi_{i,t}`` ``[B, T, P]``.
        """
        params = self._detached_params()

        def log_likelihood(p, x):
            return self.log_prob(p, x).sum()

        per_sample = vmap(grad(log_likelihood), in_dims=(None, 0))
        if per_step and not self.episodic:
            per_sample = vmap(per_sample, in_dims=(None, 0))
        return self._flatten(per_sample(params, inputs), batch_dims=2 if per_step and not self.episodic else 1)

    def bound_gradient(self, inputs, weights: torch.Tensor) -> torch.Tensor:
        r"""``grad L(theta')`` at ``theta' = theta`` for the given weights (one backward pass), flat ``[P]``."""
        params = self._params()
        bound = reward_weighted_log_likelihood(self.log_prob(params, inputs), weights)
        return self._flatten(dict(zip(params, torch.autograd.grad(bound, list(params.values())))))

    def distribution_parameters(self, params: dict, inputs) -> tuple:
        return self._fcall(params, "distribution_parameters", inputs)

    def _n_trajectories(self, inputs) -> int:
        """Normaliser of sums over samples: 1 for a search distribution (no state), ``B`` for step-based episodes."""
        return 1 if self.episodic else inputs.batch_size[0]

    def mean_kl(self, old: tuple, new: tuple, inputs) -> torch.Tensor:
        r"""KL between trajectory distributions: ``1/B sum_{i,t} KL(pi_old(.|s_it) || pi_new(.|s_it))``."""
        return self.policy.kl_from_parameters(old, new).sum() / self._n_trajectories(inputs)

    # -- episodes ------------------------------------------------------------------------------------
    def _read(self, episodes: TensorDictBase) -> _Batch:
        """Validate ``episodes`` and return ``(inputs, returns [B], rewards [B, T] or None)``."""
        if not isinstance(episodes, TensorDictBase):
            raise ValueError(f"episodes must be a TensorDict, got {type(episodes).__name__}")
        rewards = episodes.get(("next", "reward"), None)
        if rewards is not None:
            if rewards.ndim == 3 and rewards.shape[-1] == 1:
                rewards = rewards[..., 0]
            if rewards.ndim != 2:
                raise ValueError(f'episodes["next", "reward"] must be [B, T, 1], got {tuple(rewards.shape)}')
        if self.episodic:
            theta = episodes.get("theta", None)
            if theta is None or theta.ndim != 2 or theta.shape[-1] != self.policy.n_params:
                shape = None if theta is None else tuple(theta.shape)
                raise ValueError(f'episodes["theta"] must be [B, P={self.policy.n_params}], got {shape}')
            returns = episodes.get("return", None)
            if returns is None:
                if rewards is None:
                    raise ValueError('episodic episodes need "return" [B] or ("next", "reward") [B, T, 1]')
                returns = rewards.sum(-1)
            returns = returns.reshape(-1)
            if returns.shape[0] != theta.shape[0]:
                raise ValueError(f'episodes["return"] must be [B={theta.shape[0]}], got {tuple(returns.shape)}')
            return _Batch(theta, returns, rewards)
        if episodes.batch_dims != 2 or rewards is None:
            raise ValueError(
                f'step-based episodes must be a [B, T] TensorDict with ("next", "reward"), got batch_size '
                f"{tuple(episodes.batch_size)}"
            )
        return _Batch(episodes.exclude("next"), rewards.sum(-1), rewards)

    def update(self, episodes: TensorDictBase) -> dict[str, float]:
        """One learning step from a batch of episodes; returns statistics (``refused`` = 1 if refused)."""
        batch = self._read(episodes)
        stats = {"return_mean": batch.returns.mean().item(), "return_std": batch.returns.std().item()}
        values = [batch.returns] if batch.rewards is None else [batch.returns, batch.rewards]
        if not all(bool(torch.isfinite(v).all()) for v in values):
            warnings.warn("update refused: non-finite returns or rewards; parameters unchanged", RuntimeWarning)
            return {**stats, "refused": 1.0}
        snapshot = {name: t.clone() for name, t in self.policy.state_dict().items()}
        try:
            stats.update(self._update(batch))
            if not all(bool(torch.isfinite(t).all()) for t in self.policy.state_dict().values()):
                raise _RefusedUpdate("the updated parameters are not finite")
        except _RefusedUpdate as reason:
            self.policy.load_state_dict(snapshot)
            warnings.warn(f"update refused: {reason}; parameters unchanged", RuntimeWarning)
            return {**stats, "refused": 1.0}
        return {**stats, "refused": 0.0}

    def _update(self, batch: _Batch) -> dict[str, float]:
        raise NotImplementedError

    # -- the step ------------------------------------------------------------------------------------
    def _step(self, batch: _Batch, direction: torch.Tensor, natural_norm: torch.Tensor | None = None) -> dict:
        r"""Apply ``theta += alpha d`` with ``alpha = lr`` or ``alpha = sqrt(2 eps / d^T F d)``; returns statistics.

        ``natural_norm`` is ``g^T F^-1 g`` when ``d`` is a natural gradient already solved for (NaturalPG);
        otherwise ``d^T F d`` comes from one Fisher-vector product.
        """
        if self.lr is not None:
            alpha = torch.as_tensor(self.lr, dtype=direction.dtype)
        elif self.kl_bound is None:
            raise ValueError(f"{type(self).__name__} needs lr or kl_bound for its step")
        else:
            if natural_norm is None:
                natural_norm = direction @ fisher_operator(self, batch.inputs)(direction)
            if not bool(natural_norm > 0):
                raise _RefusedUpdate(f"d^T F d = {float(natural_norm):.3g} is not positive")
            alpha = (2.0 * self.kl_bound / natural_norm).sqrt()
        old = [t.detach().clone() for t in self.distribution_parameters(self._detached_params(), batch.inputs)]
        self._apply(alpha * direction)
        new = self.distribution_parameters(self._detached_params(), batch.inputs)
        kl = self.mean_kl(tuple(old), new, batch.inputs)
        return {"step_size": float(alpha), "direction_norm": direction.norm().item(), "kl": kl.item()}

    # -- black-box interface --------------------------------------------------------------------------
    def ask(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Parameter vectors ``theta_i ~ p(theta)`` to evaluate, ``[n, P]`` (episodic learners only)."""
        if not self.episodic:
            raise TypeError(f"{type(self).__name__}.ask needs a GaussianSearch policy (parameter exploration)")
        return self.policy.sample(n, generator=generator)

    def tell(self, thetas: torch.Tensor, returns: torch.Tensor) -> dict[str, float]:
        """``update`` from evaluated parameters ``thetas`` ``[n, P]`` and their returns ``[n]``."""
        if thetas.ndim != 2 or returns.shape != thetas.shape[:1]:
            raise ValueError(f"thetas must be [n, P] and returns [n], got {tuple(thetas.shape)} and {tuple(returns.shape)}")
        return self.update(TensorDict({"theta": thetas, "return": returns}, batch_size=[thetas.shape[0]]))


def _regression_with_offset(
    features: torch.Tensor, targets: torch.Tensor, ridge: float, learner: str
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Least squares ``R_i = phi_i^T beta + c`` with the constant term: returns ``(beta [F], c [])``.

    With ``ridge = 0`` it needs ``N >= F + 1`` samples (ValueError naming ``learner`` otherwise) and uses
    ``torch.linalg.lstsq``; with ``ridge > 0`` it solves ``(X^T X + ridge diag(1, .., 1, 0)) [beta; c] = X^T R``
    (the constant is not shrunk), defined for any ``N``.

    Shapes: ``features`` ``[N, F]``, ``targets`` ``[N]``.
    """
    n, f = features.shape
    design = torch.cat([features, features.new_ones(n, 1)], -1)
    if ridge == 0:
        if n < f + 1:
            raise ValueError(
                f"{learner} needs at least P + 1 = {f + 1} episodes per update for its regression, got {n}; "
                "collect more episodes or pass ridge > 0 for the ridge-regularised estimate"
            )
        solution = torch.linalg.lstsq(design, targets[:, None]).solution[:, 0]
    else:
        penalty = torch.ones(f + 1, dtype=design.dtype, device=design.device)
        penalty[-1] = 0.0
        solution = torch.linalg.solve(design.mT @ design + ridge * torch.diag(penalty), design.mT @ targets)
    return solution[:-1], solution[-1]



class _SearchEM(Learner):
    r"""Shared parts of the EM learners (RWR, PoWER): the maximiser of the bound with weights ``u(R) >= 0``.

    Term 3 of the reward-weighted bound: ``u_i = exp((R_i - max R) / T)`` with a fixed temperature ``T``
    or the one giving an effective sample size ``ess_fraction * N``; the new search distribution is set
    in closed form, its standard deviations kept within ``[min_std, max_std]`` (and above the dtype's
    machine epsilon, so that a collapsed weighted fit never yields a singular distribution).
    """

    def __init__(self, search, *, temperature, ess_fraction, min_std, max_std):
        if not isinstance(search, GaussianSearch):
            raise ValueError(f"search must be a GaussianSearch, got {type(search).__name__}")
        super().__init__(search, kl_bound=None)
        if temperature is not None and not temperature > 0:
            raise ValueError(f"temperature must be > 0 or None, got {temperature}")
        if not 0.0 < ess_fraction < 1.0:
            raise ValueError(f"ess_fraction must be in (0, 1), got {ess_fraction}")
        if not 0.0 <= min_std < max_std:
            raise ValueError(f"need 0 <= min_std < max_std, got {min_std} and {max_std}")
        self.temperature, self.ess_fraction = temperature, ess_fraction
        self.min_std, self.max_std = min_std, max_std

    def _exponential_weights(self, returns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(u [N], T)``: the exponential transform at the fixed or ESS-matched temperature."""
        if self.temperature is None:
            temperature = temperature_for_ess(returns, self.ess_fraction)[0]
        else:
            temperature = torch.as_tensor(self.temperature, dtype=returns.dtype, device=returns.device)
        return reward_weights(returns, temperature), temperature

    def _set(self, mean: torch.Tensor, covariance: torch.Tensor | None, weights: torch.Tensor) -> dict[str, float]:
        """Set ``N(mean, covariance)`` (std clipped to the bounds; None keeps the scale); returns KL/ESS stats."""
        search = self.policy
        old = [t.detach().clone() for t in search.distribution_parameters()]
        for name, value in (("mean", mean), ("covariance", covariance)):
            if value is not None and not bool(torch.isfinite(value).all()):
                raise _RefusedUpdate(f"the new {name} is not finite")
        if covariance is not None:
            std = covariance.diagonal().clamp_min(0.0).sqrt()
            bounded = std.clamp(max(self.min_std, torch.finfo(std.dtype).eps), self.max_std)
            rescale = torch.where(std > 0, bounded / std, torch.zeros_like(std))
            # D Sigma D rescales the marginals; a collapsed (zero-variance) direction restarts at the bound
            covariance = covariance * rescale[:, None] * rescale[None, :] + torch.diag(torch.where(std > 0, 0.0, bounded.square()))
            if search.covariance == "diag":
                covariance = covariance.diagonal()
        search.set_parameters(mean=mean, covariance=covariance)
        kl = search.kl_from_parameters(tuple(old), search.distribution_parameters())
        return {
            "kl": kl.item(),
            "ess": effective_sample_size(weights).item(),
            "std_mean": search.stddev.mean().item(),
        }
