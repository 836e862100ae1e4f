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

#: Default KL bound per trainable parameter at the start (the KL of moving a Gaussian's mean by sqrt(2) std
#: along every parameter), and its range while it adapts: ``[1e-6, 2] P``.
KL_PER_PARAMETER = 1.0
_KL_RANGE = (1e-6, 2.0)
#: Evolution path of the adapted KL bound: memory ``1 / c`` updates, gain of ``log eps`` per unit of ``|p|^2 - 1``.
_PATH_RATE, _PATH_GAIN = 0.3, 0.5
#: Step-based policies (success rule, ``_judge_last_step``): a step is rejected (undone) when the next batch's mean
#: return is below its own batch's by more than ``_SUCCESS_Z`` standard errors of the difference; ``eps`` is then
#: multiplied by ``_SHRINK``, and by ``_GROWTH`` after an accepted step, within ``_STEP_KL_RANGE`` P.
_SUCCESS_Z, _GROWTH, _SHRINK = 1.0, 2.0, 0.25
_STEP_KL_RANGE = (1e-6, 1e3)
#: The KL-bounded step is halved (at most ``_BACKTRACKS`` times) while its exact KL exceeds ``_KL_SLACK`` eps.
_KL_SLACK, _BACKTRACKS = 1.5, 20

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
    (invariant to the return scale and, through ``F``, to the parameter scale), halved while the step's exact KL
    exceeds ``1.5 eps`` (the KL is quadratic in a Gaussian's mean, not in its log std or in a non-linear mean: with
    ``learn_std`` the second-order step overshot ``eps`` 4- to 10-fold on a quadratic), as TRPO's line search does.

    Default ``kl_bound = None`` (an episodic search distribution; step-based policies below): the bound adapts, as
    CMA-ES adapts its step size (cumulative step-size adaptation, Hansen & Ostermeier 2001), on the Fisher-whitened
    step directions ``u_t = d_t / sqrt(d_t^T F d_t)``:
    the evolution path ``p <- (1 - c) p + sqrt(c (2 - c)) u_t`` has ``E|p|_F^2 = 1`` when successive directions
    are unrelated; ``log eps <- log eps + k (|p|_F^2 - 1)`` grows the step while the directions agree (far from an
    optimum), shrinks it when they alternate (a step across the optimum or along a narrow valley) and leaves it
    where it is on noise. It starts at ``eps = P`` (``KL_PER_PARAMETER``: the mean moves ``sqrt(2)`` std along each
    of the ``P`` parameters) and stays in ``[1e-6, 2] P``; ``c = 0.3``, ``k = 0.5``. Everything in it is invariant
    to the scale and offset of the returns and to the parameter scale (the Fisher whitens it). The state
    (``p``, ``eps``) is in ``state_dict()``. Chosen on ``testing.default_problems`` (parameter scales 1e-2..1e3,
    return scales 1e-3..1e3, ill-conditioning, Rosenbrock, DMP tasks) against the best fixed bound of a grid
    searched on other seeds: eNAC reached 0.86-1.0 of that improvement (FD, REINFORCE, NaturalPG 0.86-1.1). With
    ``k = 0.25`` those problems gave 0.91-1.0, but on the T-ball of ``train/tball.py`` (``P = 56``, 50 episodes per
    update, an arm task none of them resembles) the bound then stayed at 25-50 for ten updates and the swing hit
    on 4 % of the starts where a fixed bound of 4 gives 98 %; ``k = 0.5`` shrinks it within a few updates (98 %).
    Starting at ``P / 8`` instead gave 0.63-1.0 on the problems; a stateless rule scaling ``eps`` with the
    regression's adjusted ``R^2`` failed where ``B = 2P`` is small, its ``R^2`` too noisy.

    A step-based policy (``GaussianPolicy``, not ``episodic``) at ``kl_bound = lr = None`` adapts ``eps`` by the
    returns instead, with the success rule of the (1+1) evolution strategy (Rechenberg 1973, the 1/5th rule; the
    (1+1)-ES keeps the parent when the offspring is worse): each step waits for the verdict of the next batch,
    drawn at the new parameters. With ``m, s`` the mean return and standard error ``std R / sqrt(B)`` of the batch
    the step was computed from and ``m', s'`` those of the next one, the step is *rejected* when
    ``m' - m < -z sqrt(s^2 + s'^2)`` (``z = 1``): the parameters are set back to where the step started, ``eps``
    is multiplied by 1/4 and the batch (drawn at the rejected parameters) is used for nothing else. Otherwise the
    step is accepted, ``eps`` doubles and the batch gives the next step. ``eps`` starts at ``P`` as above and stays
    in ``[1e-6, 1e3] P``; it is stationary when a third of the steps are rejected (``2^(1 - q) 4^-q = 1`` at
    ``q = 1/3``) and moves by a factor 2 or 4 per update, so that 60 updates cross its range. The test is invariant
    to the scale and offset of the returns, the KL to the parameter scale. Why not the path above: on step-based
    problems the bound that works spans four orders of magnitude (``benchmarks/step_defaults.py``: 10-100 on
    linear-Gaussian problems with ``P = 6``, 0.01-0.1 on an MLP mean with ``P = 49``, whose step, bounded on the
    batch's 100 states, moves the mean far more on new ones) and the path moved it neither far nor fast enough:
    at the path's default NaturalPG ended at 197 times its initial cost on the MLP with ``T = 5`` and eNAC at 47
    times with ``T = 20`` (seeds 0-2). Chosen on that benchmark's problems with diagnostic seeds 200-203, as the
    worst ratio of the four gradient learners' improvement to that of their best fixed bound: 0.88 (the path:
    -1105); without the rollback (``eps`` shrunk but the worse step kept) -200; with the path's range
    ``[1e-6, 2] P`` 0.29; ``z = 0.5`` or 2 (with 2, 1/4): 0.48, -1.39; factors (2, 1/2), (1.5, 1/2), (1.5, 1/4),
    (3, 1/3): 0.86, 0.85, 0.44, 0.77; a three-way rule (doubling only when ``m' > m``, else unchanged) 0.74. The
    statistics of such an update carry ``kl_bound`` and ``rejected`` (1 for a rejected step); ``state_dict()``
    holds ``(m, s)`` and the parameters before the pending step. Between updates the learner owns the policy's
    trainable parameters: a rejection restores them.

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
        self._path, self._log_kl = torch.zeros(0), math.nan  # the adapted KL bound's state (see _adapted_kl)
        # the step-based bound's state (see _success_kl): the last step's batch (mean return, its standard error)
        # and the parameters before it, while that step waits for the next batch's verdict
        self._reference, self._before_step = torch.zeros(0), torch.zeros(0)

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
        judged = self._judges_steps
        if judged:
            if self._judge_last_step(returns, spread):
                self.last_refusal = None
                return {**stats, "refused": 0.0, "rejected": 1.0, "kl_bound": math.exp(self._log_kl)}
            before = self.function.flatten(self.function.detached_params()).clone()
        snapshot = {name: t.clone() for name, t in self.policy.state_dict().items()}
        try:
            stats.update(self._update(batch))
            if not all(bool(torch.isfinite(t).all()) for t in self.policy.state_dict().values()):
                raise _RefusedUpdate("the updated parameters are not finite")
        except _RefusedUpdate as reason:
            self.policy.load_state_dict(snapshot)
            return self._refuse(stats, str(reason))
        self.last_refusal = None
        if judged:  # the step waits for the next batch's verdict
            standard_error = spread / math.sqrt(returns.shape[0])
            self._reference, self._before_step = torch.stack([returns.mean(), standard_error]), before
            stats.update(rejected=0.0, kl_bound=math.exp(self._log_kl))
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
    def _step(self, batch: EpisodeBatch, direction: torch.Tensor, fisher=None, f_direction=None) -> dict:
        r"""Apply ``theta += alpha d`` with ``alpha = lr`` or ``alpha = sqrt(2 eps / d^T F d)``; returns statistics.

        ``d^T F d`` comes from one Fisher-vector product (one more for the adapted bound's path); a learner that
        already has ``F`` as an operator (``fisher``) or ``F d`` (``f_direction``: NaturalPG's CG solution
        satisfies ``F d ~= g``) passes them and saves those products.
        """
        function = self.function
        if not bool(torch.isfinite(direction).all()):
            raise _RefusedUpdate("the update direction is not finite")
        if self.lr is not None:
            alpha = torch.as_tensor(self.lr, dtype=direction.dtype)
        else:
            if fisher is None:
                fisher = fisher_operator(function, batch.inputs)
            if f_direction is None:
                f_direction = fisher(direction)
            natural_norm = direction @ f_direction
            if not bool(natural_norm > 0) or not bool(torch.isfinite(natural_norm)):
                raise _RefusedUpdate(f"d^T F d = {float(natural_norm):.3g} is not positive and finite")
            kl_bound = self.kl_bound
            if kl_bound is None and self._judges_steps:
                kl_bound = self._success_kl()
            elif kl_bound is None:
                kl_bound = self._adapted_kl(direction / natural_norm.sqrt(), f_direction / natural_norm.sqrt(), fisher)
            alpha = (2.0 * kl_bound / natural_norm).sqrt()
        old = [t.detach().clone() for t in function.distribution_parameters(function.detached_params(), batch.inputs)]
        delta = alpha * direction
        if not bool(torch.isfinite(delta).all()):
            raise _RefusedUpdate("the parameter step is not finite")

        def step_kl():
            new = function.distribution_parameters(function.detached_params(), batch.inputs)
            return function.mean_kl(tuple(old), new, batch.inputs)

        function.add_(delta)
        kl = step_kl()
        if self.lr is None:
            # alpha bounds the KL to second order; where the KL is not quadratic in theta (a learnt std, a mean
            # non-linear in theta) the exact KL can be orders larger: halve the step until it is within 1.5 eps
            halvings = 0
            while not bool(kl <= _KL_SLACK * kl_bound):
                if halvings == _BACKTRACKS:
                    raise _RefusedUpdate(f"the step's KL {float(kl):.3g} exceeds {_KL_SLACK} x the bound "
                                         f"{kl_bound:.3g} after {_BACKTRACKS} halvings")
                halvings += 1
                alpha, delta = alpha / 2, delta / 2
                function.add_(-delta)
                kl = step_kl()
        return {"step_size": float(alpha), "direction_norm": direction.norm().item(), "kl": kl.item()}

    def _adapted_kl(self, unit: torch.Tensor, f_unit: torch.Tensor, fisher) -> float:
        r"""Update the evolution path with the whitened direction ``u`` (and ``F u``); return the new ``eps``."""
        low, high = (math.log(bound * self.n_params) for bound in _KL_RANGE)
        if self._path.numel() == 0:
            self._path, self._log_kl = torch.zeros_like(unit), math.log(KL_PER_PARAMETER * self.n_params)
        c = _PATH_RATE
        f_path = (1.0 - c) * fisher(self._path) + math.sqrt(c * (2.0 - c)) * f_unit
        self._path = (1.0 - c) * self._path + math.sqrt(c * (2.0 - c)) * unit
        self._log_kl = min(max(self._log_kl + _PATH_GAIN * (float(self._path @ f_path) - 1.0), low), high)
        return math.exp(self._log_kl)

    @property
    def _judges_steps(self) -> bool:
        """Whether the bound adapts by the success rule (a step-based policy at ``kl_bound = lr = None``)."""
        return not self.episodic and self.lr is None and self.kl_bound is None

    def _success_kl(self) -> float:
        """The step-based adapted bound ``eps`` (initialised at ``KL_PER_PARAMETER P``)."""
        if math.isnan(self._log_kl):
            self._log_kl = math.log(KL_PER_PARAMETER * self.n_params)
        return math.exp(self._log_kl)

    def _judge_last_step(self, returns: torch.Tensor, spread: torch.Tensor) -> bool:
        r"""The success rule: judge the pending step by this batch (``returns`` ``[B]``, their std ``spread``),
        update ``log eps``; True when the step is rejected (the parameters are then restored). No pending step: False.

        Rejected when ``m' - m < -z sqrt(s^2 + s'^2)``; ``eps`` is multiplied by ``_SHRINK`` then, else by ``_GROWTH``.
        """
        if self._before_step.numel() == 0:
            return False
        reference_mean, reference_error = self._reference
        standard_error = spread / math.sqrt(returns.shape[0])
        noise = (standard_error.square() + reference_error.square()).sqrt()
        rejected = bool(returns.mean() - reference_mean < -_SUCCESS_Z * noise)
        if rejected:
            with torch.no_grad():
                restored = self.function.unflatten(self._before_step).values()
                for p, value in zip(self.function.params().values(), restored):
                    p.copy_(value)
        low, high = (math.log(bound * self.n_params) for bound in _STEP_KL_RANGE)
        factor = _SHRINK if rejected else _GROWTH
        self._log_kl = min(max(self._log_kl + math.log(factor), low), high)
        self._reference, self._before_step = torch.zeros(0), torch.zeros(0)
        return rejected

    def state_dict(self) -> dict:
        """The adapted KL bound's state: evolution path ``[P]`` (empty before the first step) and ``log eps``; for a
        step-based policy the pending step's batch (mean return, standard error) and parameters before it (or empty)."""
        return {"kl_path": self._path, "log_kl_bound": self._log_kl, "step_reference": self._reference,
                "before_step": self._before_step}

    def load_state_dict(self, state) -> None:
        """Restore ``state_dict()``; one without the step-based keys (an older checkpoint) has no pending step."""
        reference = state.get("step_reference", torch.zeros(0))
        before_step = state.get("before_step", torch.zeros(0))
        if reference.numel() not in (0, 2):
            raise ValueError("step_reference must be empty or [2] (mean return, standard error), got "
                             f"{tuple(reference.shape)}")
        if before_step.numel() not in (0, self.n_params) or (before_step.numel() == 0) != (reference.numel() == 0):
            raise ValueError(f"before_step must be [P={self.n_params}] with a step_reference, or both empty; got "
                             f"{tuple(before_step.shape)} and {tuple(reference.shape)}")
        self._path, self._log_kl = state["kl_path"], float(state["log_kl_bound"])
        self._reference, self._before_step = reference, before_step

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
        returns = torch.as_tensor(returns, dtype=self.dtype)  # a list straight to the policy's dtype, not via float32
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
    needs ``N >= F + 1`` samples (ValueError naming ``learner`` otherwise); a singular system is refused. The system
    is formed and solved in float64 (except on MPS, which has none) and the result cast back: the ridge's
    ``lambda`` is ``1e-6`` of the features' scale, below float32's resolution of a rank-deficient Gram matrix.

    Shapes: ``features`` ``[N, F]``, ``targets`` ``[N]``.
    """
    n, f = features.shape
    if ridge == 0 and n < f + 1:
        raise ValueError(
            f"{learner} needs at least P + 1 = {f + 1} episodes per update for its regression, got {n}; "
            "collect more episodes or pass ridge > 0 for the ridge-regularised estimate"
        )
    dtype = features.dtype
    work = dtype if features.device.type == "mps" else torch.promote_types(dtype, torch.float64)
    features, targets = features.to(work), targets.to(work)
    design = torch.cat([features, features.new_ones(n, 1)], -1)
    gram = design.mT @ design
    penalty = torch.ones(f + 1, dtype=design.dtype, device=design.device)
    penalty[-1] = 0.0
    gram = gram + ridge * gram.diagonal()[:-1].mean() * torch.diag(penalty)
    factor, info = torch.linalg.cholesky_ex(gram)
    if int(info) != 0:
        advice = "pass ridge > 0" if ridge == 0 else f"pass a larger ridge than {ridge:g}"
        raise _RefusedUpdate(f"{learner}'s regression is singular (rank-deficient features); {advice}")
    solution = torch.cholesky_solve((design.mT @ targets)[:, None], factor)[:, 0].to(dtype)
    return solution[:-1], solution[-1]


class _SearchEM(Learner):
    r"""Shared parts of the EM learners (RWR, PoWER, REPS): set the search distribution to a weighted fit.

    Term 3 of the reward-weighted bound: the new search distribution is set in closed form, each standard
    deviation kept within ``[sqrt(lo), sqrt(hi)]`` times its *initial* value for ``variance_bounds = (lo, hi)``
    (relative to the exploration the user chose, so the rule holds at any parameter scale) and within the
    absolute ``[min_std, max_std]``. A full covariance keeps the relative bounds in every direction, not only
    along the axes (``lo Sigma_0 <= Sigma <= hi Sigma_0``, ``Sigma_0 = diag(sigma_0^2)``: the eigenvalues of
    ``Sigma_0^-1/2 Sigma Sigma_0^-1/2`` clipped to ``[lo, hi]``), then its marginals are bounded as a diagonal one's.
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
            lower, upper = self._std_bounds()
            if search.covariance == "full":
                # the bounds in every direction, not only along the axes: the eigenvalues of
                # diag(sigma_0)^-1 Sigma diag(sigma_0)^-1 clipped to [lo, hi] (a fit on few effective samples is
                # near-singular: with the marginals alone bounded, it explores along a line and stalls)
                frame = self.initial_std[:, None] * self.initial_std[None, :]
                eigenvalues, vectors = torch.linalg.eigh(covariance / frame)
                covariance = (vectors * eigenvalues.clamp(*self.variance_bounds)) @ vectors.mT * frame
            std = covariance.diagonal().clamp_min(0.0).sqrt()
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
