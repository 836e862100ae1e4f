"""What every learner shares: reading episodes, refusing updates without a finite signal, standardised returns,
the KL-bounded step, the regression with a constant, and the closed-form step of the EM learners."""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from .bound import effective_sample_size
from .episodes import EpisodeBatch, read_episodes
from .fisher import fisher_operator
from .functional import PolicyFunction

#: Largest default KL bound per trainable parameter: the KL of moving a Gaussian's mean by sqrt(2) std along
#: every parameter (``|d|^2 / 2`` with ``d = sqrt(2)`` per dimension), reached when the returns are all signal.
KL_PER_PARAMETER = 1.0

#: Signal fraction assumed when the batch is too small (``B < P + 2``) to estimate it.
_DEFAULT_SIGNAL = 0.25

#: Returns whose spread is below this many machine epsilons of their magnitude carry no signal (round-off).
_ROUND_OFF = 64


class _RefusedUpdate(RuntimeError):
    """Raised inside an update that must not change the policy; ``Learner.update`` restores the parameters."""


def _returns_without_signal(returns: torch.Tensor) -> bool:
    """All returns equal to round-off relative to their magnitude (or only one of them)."""
    spread = returns.amax() - returns.amin()
    scale = returns.abs().amax()
    return returns.numel() < 2 or bool(spread <= _ROUND_OFF * torch.finfo(returns.dtype).eps * scale)


class Learner:
    r"""Base of the learners: built from a policy module, ``update(episodes) -> dict`` of float statistics.

    The policy is seen through ``mpskills.learning.functional.PolicyFunction`` (``self.function``): its
    trainable parameters (``requires_grad``) are the ``theta`` of Peters & Schaal (ICONIP 2007), flattened
    into ``[P]``, and its ``episodic`` attribute says how episodes are read (``mpskills.learning.episodes``):
    episodic (``GaussianSearch``: ``theta_key`` ``[B, P]`` or a collector's ``[B, T, P]``, and ``return_key``
    ``[B]`` or ``reward_key`` ``[B, T, 1]``) or step-based (``GaussianPolicy``: a ``[B, T]`` TensorDict of the
    policy's keys and ``reward_key``). Returns are cast to the policy's dtype.

    Step size (gradient learners): with ``lr`` the fixed step ``theta += lr * d`` where ``d`` is computed from
    *standardised* returns ``(R - mean R) / std R`` (so ``lr`` does not depend on the return scale); otherwise
    the step that moves the trajectory distribution by ``KL ~= kl_bound``, ``alpha = sqrt(2 eps / d^T F d)``
    (invariant to the return scale and, through ``F``, to the parameter scale).

    Default ``kl_bound = None``: ``eps = P rho^2`` with ``rho`` the batch's *signal fraction*, the adjusted
    ``R^2`` of the regression of the returns on the compatible features and a constant (ENAC's regression),
    ``rho = 1 - (1 - R^2)(B - 1)/(B - P - 1)`` clipped to ``[1e-3, 1]``. ``P`` (``KL_PER_PARAMETER = 1``) is the
    KL of moving a Gaussian's mean by ``sqrt(2)`` std along each of its ``P`` parameters: the step taken when
    the returns are linear in ``theta`` within the sampled cloud (far from an optimum). Near an optimum the
    linear part of the returns' variance falls (for ``R = -|x|^2`` at distance ``delta`` std,
    ``rho ~ 2 delta^2 / P``) and the step with it (to ``~2.8 delta^2 / sqrt(P)`` std), so the mean settles
    instead of jumping across the optimum; squaring ``rho`` keeps its sampling noise (about +-0.3 at
    ``B = 2P``) from driving large steps there. A gradient that explains no more than chance moves the mean by
    ``~1e-3`` std per parameter. With ``B < P + 2`` episodes ``rho`` cannot be estimated and ``0.25`` is used
    (``eps = P / 16``). Chosen on ``testing.default_problems`` (parameter scales 1e-2..1e3, return scales
    1e-3..1e3, ill-conditioning, Rosenbrock, DMP tasks): against the best fixed KL bound of a grid searched on
    other seeds, ``eps = P rho^2`` reached 0.87-1.0 of its improvement (``P rho``: 0.82-1.0; ``P / 2 rho``:
    0.70-1.0; fixed ``P / 8``: 0.5-1.0).

    Refusals: an update is refused (parameters unchanged, one ``RuntimeWarning``, ``refused = 1`` in the
    statistics and the reason in ``last_refusal``) when the returns or rewards are not finite, their
    statistics overflow, they carry no signal (all equal to round-off relative to their magnitude, or one
    episode / one distinct parameter vector for a gradient learner), or the result is not finite.

    Args:
        policy: the policy or search distribution module.
        lr, kl_bound: the step (gradient learners).
        theta_key, return_key, reward_key: TensorDict keys of the episodes (TorchRL style).
    """

    #: whether one distinct sample is enough for an update (False for gradient and EM learners alike)
    _needs_two_samples = True

    def __init__(self, policy: nn.Module, *, lr: float | None = None, kl_bound: float | None = None,
                 theta_key="theta", return_key="return", reward_key=("next", "reward")):
        self.function = PolicyFunction(policy)
        for name, value in (("lr", lr), ("kl_bound", kl_bound)):
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be > 0 or None, got {value}")
        self.policy = policy
        self.episodic = self.function.episodic
        self.lr, self.kl_bound = lr, kl_bound
        self.keys = {"theta_key": theta_key, "return_key": return_key, "reward_key": reward_key}
        self.last_refusal: str | None = None

    @property
    def n_params(self) -> int:
        """Number ``P`` of trainable parameters the learner moves."""
        return self.function.n_params

    @property
    def dtype(self) -> torch.dtype:
        return next(iter(self.function.params().values())).dtype

    # -- episodes ------------------------------------------------------------------------------------
    def _read(self, episodes: TensorDictBase) -> EpisodeBatch:
        n_theta = self.policy.n_params if self.episodic else self.n_params
        return read_episodes(episodes, episodic=self.episodic, n_params=n_theta, dtype=self.dtype, **self.keys)

    def _no_signal(self, batch: EpisodeBatch) -> str | None:
        """Why ``batch`` carries no information for this learner, or None."""
        if self._needs_two_samples and batch.returns.shape[0] < 2:
            return "one episode carries no signal (at least 2 are needed)"
        if self.episodic and bool((batch.inputs == batch.inputs[:1]).all()):
            return "all parameter vectors are equal"
        rewards_flat = batch.rewards is None or _returns_without_signal(batch.rewards.reshape(-1))
        if _returns_without_signal(batch.returns) and rewards_flat:
            return "all returns are equal to round-off (no signal)"
        return None

    def update(self, episodes: TensorDictBase) -> dict[str, float]:
        """One learning step from a batch of episodes; returns statistics (``refused`` = 1 if refused)."""
        batch = self._read(episodes)
        returns = batch.returns
        spread = returns.std() if returns.shape[0] > 1 else returns.new_zeros(())
        stats = {"return_mean": returns.mean().item(), "return_std": spread.item()}
        values = [returns, spread] if batch.rewards is None else [returns, spread, batch.rewards]
        if not all(bool(torch.isfinite(v).all()) for v in values):
            return self._refuse(stats, "non-finite returns or rewards, or their spread overflows")
        reason = self._no_signal(batch)
        if reason is not None:
            return self._refuse(stats, reason)
        snapshot = {name: t.clone() for name, t in self.policy.state_dict().items()}
        try:
            stats.update(self._update(batch))
            if not all(bool(torch.isfinite(t).all()) for t in self.policy.state_dict().values()):
                raise _RefusedUpdate("the updated parameters are not finite")
        except _RefusedUpdate as reason:
            self.policy.load_state_dict(snapshot)
            return self._refuse(stats, str(reason))
        self.last_refusal = None
        return {**stats, "refused": 0.0}

    def _refuse(self, stats: dict, reason: str) -> dict[str, float]:
        self.last_refusal = reason
        warnings.warn(f"{type(self).__name__} update refused: {reason}; parameters unchanged", RuntimeWarning)
        return {**stats, "refused": 1.0}

    def _update(self, batch: EpisodeBatch) -> dict[str, float]:
        raise NotImplementedError

    @staticmethod
    def _standardised(batch: EpisodeBatch) -> EpisodeBatch:
        r"""``R_i -> (R_i - mean R) / std R`` and ``r_{i,t} -> r_{i,t} / std R``: the gradient learners' scale-free input."""
        scale = batch.returns.std()
        rewards = None if batch.rewards is None else batch.rewards / scale
        return EpisodeBatch(batch.inputs, (batch.returns - batch.returns.mean()) / scale, rewards)

    # -- the step ------------------------------------------------------------------------------------
    def _step(self, batch: EpisodeBatch, direction: torch.Tensor, natural_norm: torch.Tensor | None = None) -> dict:
        r"""Apply ``theta += alpha d`` with ``alpha = lr`` or ``alpha = sqrt(2 eps / d^T F d)``; returns statistics.

        ``natural_norm`` is ``g^T F^-1 g`` when ``d`` is a natural gradient already solved for (NaturalPG);
        otherwise ``d^T F d`` comes from one Fisher-vector product.
        """
        function = self.function
        if not bool(torch.isfinite(direction).all()):
            raise _RefusedUpdate("the update direction is not finite")
        if self.lr is not None:
            alpha = torch.as_tensor(self.lr, dtype=direction.dtype)
        else:
            if natural_norm is None:
                natural_norm = direction @ fisher_operator(function, batch.inputs)(direction)
            if not bool(natural_norm > 0) or not bool(torch.isfinite(natural_norm)):
                raise _RefusedUpdate(f"d^T F d = {float(natural_norm):.3g} is not positive and finite")
            kl_bound = self.kl_bound
            if kl_bound is None:
                kl_bound = KL_PER_PARAMETER * self.n_params * self._signal_fraction(batch) ** 2
            alpha = (2.0 * kl_bound / natural_norm).sqrt()
        old = [t.detach().clone() for t in function.distribution_parameters(function.detached_params(), batch.inputs)]
        delta = alpha * direction
        if not bool(torch.isfinite(delta).all()):
            raise _RefusedUpdate("the parameter step is not finite")
        function.add_(delta)
        new = function.distribution_parameters(function.detached_params(), batch.inputs)
        kl = function.mean_kl(tuple(old), new, batch.inputs)
        return {"step_size": float(alpha), "direction_norm": direction.norm().item(), "kl": kl.item()}

    def _signal_fraction(self, batch: EpisodeBatch) -> float:
        r"""Adjusted ``R^2`` of ``R_i ~ psi_i^T w + J`` in ``[1e-3, 1]`` (``_DEFAULT_SIGNAL`` when ``B < P + 2``)."""
        psi = self.function.compatible_features(batch.inputs)
        n, p = psi.shape
        if n < p + 2:
            return _DEFAULT_SIGNAL
        try:
            w, offset = _regression_with_offset(psi, batch.returns, 1e-10, type(self).__name__)
        except _RefusedUpdate:
            return _DEFAULT_SIGNAL
        centred = batch.returns - batch.returns.mean()
        r2 = 1.0 - (batch.returns - psi @ w - offset).square().sum() / centred.square().sum()
        adjusted = 1.0 - (1.0 - r2) * (n - 1) / (n - p - 1)
        return float(adjusted.clamp(1e-3, 1.0))

    # -- black-box interface --------------------------------------------------------------------------
    def ask(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Parameter vectors ``theta_i ~ p(theta)`` to evaluate, ``[n, P]`` (episodic learners only)."""
        if not self.episodic:
            raise TypeError(f"{type(self).__name__}.ask needs an episodic search distribution (e.g. GaussianSearch)")
        return self.policy.sample(n, generator=generator)

    def tell(self, thetas, returns) -> dict[str, float]:
        """``update`` from evaluated parameters ``thetas`` ``[n, P]`` and their returns ``[n]`` (cast to the policy's dtype).

        Lists and arrays are converted; zero episodes or mismatched shapes raise a ValueError naming the argument.
        """
        thetas = torch.as_tensor(thetas, dtype=self.dtype)
        returns = torch.as_tensor(returns).to(self.dtype)
        if thetas.ndim != 2 or thetas.shape[0] == 0:
            raise ValueError(f"thetas must be [n >= 1, P], got shape {tuple(thetas.shape)}")
        if returns.shape != thetas.shape[:1]:
            raise ValueError(f"returns must be [n={thetas.shape[0]}] like thetas, got shape {tuple(returns.shape)}")
        keys = self.keys
        episodes = TensorDict({keys["theta_key"]: thetas, keys["return_key"]: returns}, batch_size=[thetas.shape[0]])
        return self.update(episodes)


def _regression_with_offset(features: torch.Tensor, targets: torch.Tensor, ridge: float, learner: str):
    r"""Least squares ``R_i = phi_i^T beta + c`` with the constant term: returns ``(beta [F], c [])``.

    Solves the normal equations ``(X^T X + lambda diag(1, .., 1, 0)) [beta; c] = X^T R`` (``X = [Phi, 1]``; the
    constant is not shrunk) by Cholesky: deterministic, so a seeded run is bitwise reproducible in any process.
    ``ridge`` is relative to the features' scale: ``lambda = ridge * tr(Phi^T Phi) / F``. With ``ridge = 0`` it
    needs ``N >= F + 1`` samples (ValueError naming ``learner`` otherwise); a singular system is refused.

    Shapes: ``features`` ``[N, F]``, ``targets`` ``[N]``.
    """
    n, f = features.shape
    if ridge == 0 and n < f + 1:
        raise ValueError(
            f"{learner} needs at least P + 1 = {f + 1} episodes per update for its regression, got {n}; "
            "collect more episodes or pass ridge > 0 for the ridge-regularised estimate"
        )
    design = torch.cat([features, features.new_ones(n, 1)], -1)
    gram = design.mT @ design
    penalty = torch.ones(f + 1, dtype=design.dtype, device=design.device)
    penalty[-1] = 0.0
    gram = gram + ridge * gram.diagonal()[:-1].mean() * torch.diag(penalty)
    factor, info = torch.linalg.cholesky_ex(gram)
    if int(info) != 0:
        raise _RefusedUpdate(f"{learner}'s regression is singular (rank-deficient features); pass ridge > 0")
    solution = torch.cholesky_solve((design.mT @ targets)[:, None], factor)[:, 0]
    return solution[:-1], solution[-1]


class _SearchEM(Learner):
    r"""Shared parts of the EM learners (RWR, PoWER, REPS): set the search distribution to a weighted fit.

    Term 3 of the reward-weighted bound: the new search distribution is set in closed form, each standard
    deviation kept within ``[sqrt(lo), sqrt(hi)]`` times its *initial* value for ``variance_bounds = (lo, hi)``
    (relative to the exploration the user chose, so the rule holds at any parameter scale) and within the
    absolute ``[min_std, max_std]``.
    """

    def __init__(self, search, *, variance_bounds, min_std, max_std, **keys):
        if not getattr(search, "episodic", False) or not hasattr(search, "set_parameters"):
            raise ValueError(f"search must be an episodic search distribution (GaussianSearch), got {type(search).__name__}")
        super().__init__(search, kl_bound=None, **keys)
        low, high = variance_bounds
        if not 0.0 < low <= high:
            raise ValueError(f"variance_bounds must be (lo, hi) with 0 < lo <= hi, got {variance_bounds}")
        if not 0.0 <= min_std < max_std:
            raise ValueError(f"need 0 <= min_std < max_std, got {min_std} and {max_std}")
        self.variance_bounds = (float(low), float(high))
        self.min_std, self.max_std = min_std, max_std
        self.initial_std = search.stddev.detach().clone()

    def _std_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-parameter ``(lower, upper)`` standard deviations ``[P]``."""
        low, high = self.variance_bounds
        tiny = torch.finfo(self.initial_std.dtype).eps
        lower = (self.initial_std * math.sqrt(low)).clamp_min(max(self.min_std, tiny))
        upper = (self.initial_std * math.sqrt(high)).clamp(max=self.max_std).maximum(lower)
        return lower, upper

    def _set(self, mean: torch.Tensor, covariance: torch.Tensor | None, weights: torch.Tensor) -> dict[str, float]:
        """Set ``N(mean, covariance)`` (std clipped to the bounds; None keeps the scale); returns KL/ESS stats."""
        search = self.policy
        old = [t.detach().clone() for t in search.distribution_parameters()]
        for name, value in (("mean", mean), ("covariance", covariance)):
            if value is not None and not bool(torch.isfinite(value).all()):
                raise _RefusedUpdate(f"the new {name} is not finite")
        if covariance is not None:
            std = covariance.diagonal().clamp_min(0.0).sqrt()
            lower, upper = self._std_bounds()
            bounded = std.clamp(lower, upper)
            rescale = torch.where(std > 0, bounded / std, torch.zeros_like(std))
            # D Sigma D rescales the marginals; a collapsed (zero-variance) direction restarts at the bound
            covariance = covariance * rescale[:, None] * rescale[None, :] + torch.diag(torch.where(std > 0, 0.0, bounded.square()))
            if search.covariance == "diag":
                covariance = covariance.diagonal()
        search.set_parameters(mean=mean, covariance=covariance)
        kl = search.kl_from_parameters(tuple(old), search.distribution_parameters())
        return {"kl": kl.item(), "ess": effective_sample_size(weights).item(), "std_mean": search.stddev.mean().item()}

    def state_dict(self) -> dict:
        """The learner's own tensors (for checkpoints; the search distribution is saved on its own)."""
        return {"initial_std": self.initial_std}

    def load_state_dict(self, state) -> None:
        self.initial_std = state["initial_std"]
