r"""Analytic and kinematic test problems for the learners: closed-form references and the DMP benchmark tasks.

Public so that the tests, ``benchmarks/learning.py`` and the notebook use the same problems:

- ``QuadraticSearch``: episodic search ``theta ~ N(mu, Sigma)`` with a quadratic (or exponentiated
  quadratic, for PoWER) reward; expected return, gradient and Fisher in closed form.
- ``LinearGaussianQuadratic``: step-based linear-Gaussian policy ``a_t ~ N(K s_t, sigma^2)`` with the
  reward ``r_t = -||a_t - K* s_t||^2``; expected return, gradient and Fisher in closed form.
- ``EpisodicProblem`` / ``default_problems()``: black-box episodic problems with parameter scales 1e-2 to 1e3,
  return scales 1e-3 to 1e3, negative and positive returns, ill-conditioning, a Rosenbrock valley and the DMP
  tasks, on which the learners' defaults were chosen (``run_search``).
- ``DMPTask``: the motor-primitive tasks of Peters & Schaal (Neural Networks 2008, sec. 4.3): a DMP's
  kinematic rollout is the outcome (no physics); reach a goal with minimal squared acceleration, or
  pass a via point. Episodic (``returns(theta)``) and step-based (``episodes(policy, n)``) forms.

These live in ``learning`` (not ``sim``) because they are pure torch and only use ``primitives`` and
``policies``, the layers below ``learning``; nothing here touches MuJoCo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDict
from torch import nn

from ..policies.gaussian import GaussianPolicy
from ..policies.search import GaussianSearch
from ..primitives import DMP


class QuadraticSearch:
    r"""``R(theta) = -(theta - theta*)^T Q (theta - theta*)``, or ``exp(-(...))`` with ``positive=True``.

    For ``theta ~ N(mu, Sigma)``, ``d = mu - theta*``:
    ``J = -d^T Q d - tr(Q Sigma)``, ``grad_mu J = -2 Q d``, ``dJ / d log sigma_h = -2 Q_hh sigma_h^2`` (diag);
    positive form: ``J = det(I + 2 Q Sigma)^-1/2 exp(-d^T (Q^-1 + 2 Sigma)^-1 d)``.
    Fisher of a diagonal search in ``(mu, log sigma)``: ``blockdiag(Sigma^-1, 2 I)``.

    Shapes: ``theta_star`` ``[P]``, ``hessian`` ``[P, P]`` (symmetric positive definite).
    """

    def __init__(self, theta_star: torch.Tensor, hessian: torch.Tensor, positive: bool = False):
        if hessian.shape != (theta_star.shape[0],) * 2:
            raise ValueError(f"hessian must be [P, P] with P={theta_star.shape[0]}, got {tuple(hessian.shape)}")
        self.theta_star, self.hessian, self.positive = theta_star, hessian, positive

    def returns(self, theta: torch.Tensor) -> torch.Tensor:
        """``R(theta)``, ``[*batch, P] -> [*batch]``."""
        d = theta - self.theta_star
        cost = ((d @ self.hessian) * d).sum(-1)
        return (-cost).exp() if self.positive else -cost

    def expected_return(self, search: GaussianSearch) -> torch.Tensor:
        """``J(mu, Sigma) = E[R(theta)]`` in closed form, a scalar."""
        d = search.mean.detach() - self.theta_star
        sigma = search.covariance_matrix.detach()
        if not self.positive:
            return -(d @ self.hessian @ d) - (self.hessian * sigma).sum()
        eye = torch.eye(d.shape[0], dtype=d.dtype, device=d.device)
        precision = torch.linalg.inv(torch.linalg.inv(self.hessian) + 2 * sigma)
        return torch.linalg.det(eye + 2 * self.hessian @ sigma).rsqrt() * (-(d @ precision @ d)).exp()

    def gradient(self, search: GaussianSearch) -> torch.Tensor:
        """``grad J`` in the learner's flat order (``mean``, then ``log_std`` if learnt); quadratic, diag only."""
        if self.positive or search.covariance != "diag":
            raise ValueError("the closed-form gradient is for the quadratic reward and a diagonal search")
        parts = [-2 * self.hessian @ (search.mean.detach() - self.theta_star)]
        if search.log_std.requires_grad:
            parts.append(-2 * self.hessian.diagonal() * search.stddev.detach().square())
        return torch.cat(parts)

    @staticmethod
    def fisher(search: GaussianSearch) -> torch.Tensor:
        """The explicit Fisher matrix of a diagonal search in its flat parameters, ``[P', P']``."""
        if search.covariance != "diag":
            raise ValueError("the closed-form Fisher here is for a diagonal search")
        blocks = [torch.diag(search.stddev.detach().square().reciprocal())]
        if search.log_std.requires_grad:
            blocks.append(2 * torch.eye(search.n_params, dtype=search.mean.dtype, device=search.mean.device))
        return torch.block_diag(*blocks)


class LinearGaussianQuadratic:
    r"""Step-based linear-Gaussian problem: ``s_t ~ N(0, diag(s^2))`` i.i.d., ``a_t ~ N(K s_t, diag(sigma^2))``.

    Reward ``r_t = -||a_t - K* s_t||^2`` over ``T`` steps, ``S = diag(state_std^2)``:
    ``J = -T (tr((K - K*) S (K - K*)^T) + sum_d sigma_d^2)``, ``grad_K J = -2 T (K - K*) S``,
    ``dJ / d log sigma_d = -2 T sigma_d^2``; Fisher of the trajectory distribution in
    ``(vec K, log sigma)``: ``T blockdiag(2 I, diag(sigma^-2) kron S)`` (``log sigma`` first, as in ``named_parameters``).

    The policy is ``GaussianPolicy(nn.Linear(n_obs, n_act, bias=False), std)`` reading ``"observation"``.

    Shapes: ``k_star`` ``[A, O]``, ``state_std`` ``[O]``; episodes ``[B, T]``.
    """

    def __init__(self, k_star: torch.Tensor, state_std: torch.Tensor, horizon: int):
        if k_star.ndim != 2 or state_std.shape != k_star.shape[1:]:
            raise ValueError(f"k_star must be [A, O] and state_std [O], got {tuple(k_star.shape)}, {tuple(state_std.shape)}")
        self.k_star, self.state_std, self.horizon = k_star, state_std, horizon

    def policy(self, std, learn_std: bool = True) -> GaussianPolicy:
        """A ``GaussianPolicy`` with a zero linear mean ``K = 0``, in ``k_star``'s dtype/device."""
        n_act, n_obs = self.k_star.shape
        linear = nn.Linear(n_obs, n_act, bias=False, dtype=self.k_star.dtype, device=self.k_star.device)
        nn.init.zeros_(linear.weight)
        return GaussianPolicy(linear, std, learn_std=learn_std)

    def episodes(self, policy: GaussianPolicy, n: int, generator: torch.Generator | None = None) -> TensorDict:
        """Sample ``n`` episodes ``[n, T]``: ``"observation"``, ``"action"``, ``("next", "reward")`` ``[n, T, 1]``."""
        shape = (n, self.horizon, self.state_std.shape[0])
        states = self.state_std * torch.randn(shape, generator=generator, dtype=self.k_star.dtype, device=self.k_star.device)
        td = policy(TensorDict({"observation": states}, batch_size=[n, self.horizon]), generator=generator)
        reward = -(td["action"] - states @ self.k_star.mT).square().sum(-1, keepdim=True)
        td.set(("next", "reward"), reward)
        return td

    def _k(self, policy: GaussianPolicy) -> torch.Tensor:
        return policy.mean_module.weight.detach()

    def _sigma2(self, policy: GaussianPolicy) -> torch.Tensor:
        return policy.std.detach().square().expand(self.k_star.shape[0])

    def expected_return(self, policy: GaussianPolicy) -> torch.Tensor:
        """``J(K, sigma)`` in closed form, a scalar."""
        diff = self._k(policy) - self.k_star
        return -self.horizon * (((diff * self.state_std.square()) * diff).sum() + self._sigma2(policy).sum())

    def gradient(self, policy: GaussianPolicy) -> torch.Tensor:
        """``grad J`` in the learner's flat order (``log_std`` if learnt, then ``vec K``: ``named_parameters``)."""
        parts = [(-2 * self.horizon * (self._k(policy) - self.k_star) * self.state_std.square()).reshape(-1)]
        if policy.log_std.requires_grad:
            d_log_std = -2 * self.horizon * self._sigma2(policy)
            parts.insert(0, d_log_std.sum(-1, keepdim=True) if policy.log_std.ndim == 0 else d_log_std)
        return torch.cat(parts)

    def fisher(self, policy: GaussianPolicy) -> torch.Tensor:
        """The explicit trajectory Fisher matrix in the learner's flat parameters (order of ``gradient``), ``[P, P]``."""
        n_act = self.k_star.shape[0]
        blocks = [self.horizon * torch.kron(torch.diag(self._sigma2(policy).reciprocal()), torch.diag(self.state_std.square()))]
        if policy.log_std.requires_grad:
            n = policy.log_std.numel()
            scale = 2 * self.horizon * (n_act if policy.log_std.ndim == 0 else 1)
            blocks.insert(0, scale * torch.eye(n, dtype=self.k_star.dtype, device=self.k_star.device))
        return torch.block_diag(*blocks)


class ForcingMean(nn.Module):
    r"""The mean forcing term of a DMP as a function of its features: ``f_t = phi_t^T w * (g - y0)``.

    With it, a step-based ``GaussianPolicy`` explores in the forcing term: ``a_t ~ N(f_t, sigma^2)`` and the
    rollout adds ``C_t = a_t - f_t`` as the coupling term (Peters & Schaal, Neural Networks 2008, sec. 4.3).
    Goal and start are read detached: only the weights are the policy's parameters.

    Shapes: ``features`` ``[*batch, n_basis]`` -> ``[*batch, n_dofs]``.
    """

    def __init__(self, dmp: DMP):
        super().__init__()
        self.dmp = dmp

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        dmp = self.dmp
        effective = dmp.weights * dmp.amplitude(dmp.goal.detach() - dmp.y0.detach())[..., None]
        return features @ effective.mT


class DMPTask:
    r"""A DMP motor-primitive task with per-step rewards; the kinematic rollout is the outcome (no physics).

    ``r_t = -c_acc ||y''_t||^2 dt - c_via ||y_{t_v} - v||^2 [t = t_v] - c_goal (||y_T - g||^2 + ||y'_T||^2) [t = T]``
    (Peters & Schaal, Neural Networks 2008, sec. 4.3: reaching with minimal squared acceleration, and
    passing a via point). The DMP's goal and start are fixed; only its weights are learned:
    episodic ``theta = vec(w)`` ``[B, n_dofs * n_basis]``, or step-based exploration of the forcing term
    with ``policy(std)`` (``GaussianPolicy(ForcingMean(dmp))`` reading ``"features"``).

    Args:
        dmp: the primitive (its ``goal`` and ``y0`` are frozen here; its forcing features ``[T, n_basis]``
            are computed once, as ``features``).
        n_steps, dt: the rollout's sampling.
        acc_weight, goal_weight: ``c_acc``, ``c_goal``.
        via_point: ``v`` ``[n_dofs]`` or None; via_time: ``t_v`` in seconds; via_weight: ``c_via``.
    """

    def __init__(
        self,
        dmp: DMP,
        n_steps: int,
        dt: float,
        *,
        acc_weight: float,
        goal_weight: float,
        via_point: torch.Tensor | None = None,
        via_time: float | None = None,
        via_weight: float = 0.0,
    ):
        if (via_point is None) != (via_time is None):
            raise ValueError("via_point and via_time must be given together")
        if via_time is not None and not 0 <= via_time < n_steps * dt:
            raise ValueError(f"via_time must lie in [0, {n_steps * dt}), got {via_time}")
        self.dmp, self.n_steps, self.dt = dmp, n_steps, dt
        dmp.goal.requires_grad_(False)
        dmp.y0.requires_grad_(False)
        self.acc_weight, self.goal_weight, self.via_weight = acc_weight, goal_weight, via_weight
        self.via_point = via_point
        self.via_index = None if via_time is None else round(via_time / dt)
        self.features = dmp.forcing_features(n_steps, dt)

    @property
    def n_params(self) -> int:
        """Size of the episodic parameter vector ``vec(w)``."""
        return self.dmp.weights.numel()

    def rewards(self, pos: torch.Tensor, vel: torch.Tensor, acc: torch.Tensor) -> torch.Tensor:
        """Per-step rewards ``r_t`` ``[*batch, T]`` of a rollout ``[*batch, T, n_dofs]``."""
        reward = -self.acc_weight * acc.square().sum(-1) * self.dt
        terminal = (pos[..., -1, :] - self.dmp.goal.detach()).square().sum(-1) + vel[..., -1, :].square().sum(-1)
        reward[..., -1] -= self.goal_weight * terminal
        if self.via_point is not None:
            reward[..., self.via_index] -= self.via_weight * (pos[..., self.via_index, :] - self.via_point).square().sum(-1)
        return reward

    def returns(self, theta: torch.Tensor) -> torch.Tensor:
        """Episodic returns ``R(theta) = sum_t r_t`` for weight vectors ``theta`` ``[B, n_dofs * n_basis]`` -> ``[B]``."""
        weights = theta.reshape(*theta.shape[:-1], *self.dmp.weights.shape[-2:])
        with torch.no_grad():
            return self.rewards(*self.dmp.rollout(self.n_steps, self.dt, weights=weights)).sum(-1)

    def search(self, std: float, covariance: str = "diag", learn_std: bool = False) -> GaussianSearch:
        """A ``GaussianSearch`` around the DMP's current weights."""
        return GaussianSearch(self.dmp.weights.detach().reshape(-1), std, covariance=covariance, learn_std=learn_std)

    def policy(self, std: float, learn_std: bool = False) -> GaussianPolicy:
        """A step-based ``GaussianPolicy`` exploring in the forcing term around the DMP (shares its weights)."""
        return GaussianPolicy(ForcingMean(self.dmp), std, in_keys=("features",), learn_std=learn_std)

    def episodes(self, policy: GaussianPolicy, n: int, generator: torch.Generator | None = None) -> TensorDict:
        r"""Run ``n`` step-based episodes ``[n, T]``: one decision per rollout step.

        The policy draws the forcing ``a_t ~ N(f_t, sigma^2)`` from the step's features; the rollout applies
        it exactly (``C_t = a_t - f_t`` as coupling), so the trajectory depends on ``theta`` only through the
        actions, as the likelihood-ratio estimators assume. Keys: ``"features"`` ``[n, T, n_basis]``,
        ``"action"`` ``[n, T, n_dofs]``, ``("next", "reward")`` ``[n, T, 1]``.
        """
        features = self.features
        td = TensorDict({"features": features.expand(n, *features.shape).contiguous()}, batch_size=[n, self.n_steps])
        td = policy(td, generator=generator)
        with torch.no_grad():
            coupling = td["action"] - policy.mean_module(td["features"])
            trajectory = self.dmp.rollout(self.n_steps, self.dt, coupling=coupling)
        td.set(("next", "reward"), self.rewards(*trajectory)[..., None])
        return td

    def expected_return_of_mean(self) -> torch.Tensor:
        """Return of the DMP's current (noise-free) weights, a scalar."""
        with torch.no_grad():
            return self.returns(self.dmp.weights.detach().reshape(1, -1))[0]


def reach_task(n_basis: int = 10, dtype: torch.dtype = torch.float64, device=None) -> DMPTask:
    """Task 1: 1 DoF from 0 to 1 with minimal squared acceleration (terminal goal and rest cost).

    Movement time ``tau = 0.5 s``, rolled out for ``2 tau = 1 s`` (50 steps of 20 ms) so that the attractor
    brings the DMP to its goal (Peters & Schaal, Neural Networks 2008, sec. 4.3: the goal is guaranteed by the
    primitive, the reward is the squared acceleration).
    """
    dmp = DMP(1, n_basis, goal=torch.ones(1, dtype=dtype, device=device), y0=torch.zeros(1, dtype=dtype, device=device),
              tau=0.5)
    return DMPTask(dmp, n_steps=50, dt=0.02, acc_weight=1e-4, goal_weight=10.0)


def via_point_task(n_basis: int = 10, dtype: torch.dtype = torch.float64, device=None) -> DMPTask:
    """Task 2: 2 DoF from (0, 0) to (1, 1) through the via point (0.2, 0.8) at 0.25 s, smoothly.

    ``tau = 0.5 s``, rolled out for ``2 tau = 1 s`` (50 steps of 20 ms), as ``reach_task``.
    """
    factory = dict(dtype=dtype, device=device)
    dmp = DMP(2, n_basis, goal=torch.ones(2, **factory), y0=torch.zeros(2, **factory), tau=0.5)
    return DMPTask(
        dmp, n_steps=50, dt=0.02, acc_weight=1e-5, goal_weight=10.0,
        via_point=torch.tensor([0.2, 0.8], **factory), via_time=0.25, via_weight=10.0,
    )


@dataclass
class EpisodicProblem:
    r"""A black-box episodic problem: ``R = returns(theta)`` for ``theta`` ``[B, P]`` -> ``[B]``, started at
    ``N(mean, diag(std^2))``; ``best`` is the optimum's return (None when unknown)."""

    returns: Callable[[torch.Tensor], torch.Tensor]
    mean: torch.Tensor
    std: torch.Tensor
    best: float | None = None

    @property
    def n_params(self) -> int:
        return self.mean.shape[0]


def _rotation(p: int, generator: torch.Generator, dtype) -> torch.Tensor:
    return torch.linalg.qr(torch.randn(p, p, generator=generator, dtype=dtype))[0]


def default_problems(dtype: torch.dtype = torch.float64) -> dict[str, EpisodicProblem]:
    r"""The problems the learners' defaults were chosen on (not the defaults benchmark's, which nobody tuned on).

    ``R = offset - scale * (theta - theta*)^T Q (theta - theta*) / s^2`` with the parameter scale ``s``:

    - ``small_scale``: ``P = 8``, ``s = 1e-2``, return scale 1e3, ``Q = I``, start ``~6`` std from ``theta*``;
    - ``large_scale_negative``: ``P = 8``, ``s = 1e3``, return scale 1e-3, offset -5 (all returns negative);
    - ``ill_conditioned``: ``P = 10``, eigenvalues of ``Q`` from 1 to 1e3 in a random basis;
    - ``positive``: ``exp(-(theta - theta*)^T Q (theta - theta*) / 20)``, ``P = 6`` (PoWER's published setting, R > 0);
    - ``rosenbrock``: ``-sum_i 100 (x_{i+1} - x_i^2)^2 + (1 - x_i)^2``, ``P = 6``, started at 0 (a curved valley);
    - ``dmp_reach``, ``dmp_via_point``: the DMP tasks (non-quadratic returns), ``P = 10`` and ``20``.
    """
    gen = torch.Generator().manual_seed(1234)

    def quadratic(p, scale, return_scale, offset, hessian, distance):
        target = scale * distance * torch.randn(p, generator=gen, dtype=dtype) / math.sqrt(p)

        def returns(theta):
            d = (theta - target) / scale
            return offset - return_scale * ((d @ hessian) * d).sum(-1)

        return EpisodicProblem(returns, torch.zeros(p, dtype=dtype), torch.full((p,), scale, dtype=dtype), offset)

    eye8 = torch.eye(8, dtype=dtype)
    basis = _rotation(10, gen, dtype)
    ill = basis @ torch.diag(torch.logspace(0, 3, 10, dtype=dtype)) @ basis.T / 1e3
    problems = {
        "small_scale": quadratic(8, 1e-2, 1e3, 0.0, eye8, 6.0),
        "large_scale_negative": quadratic(8, 1e3, 1e-3, -5.0, eye8, 6.0),
        "ill_conditioned": quadratic(10, 1.0, 1.0, 0.0, ill, 30.0),
    }
    target = 3.0 * torch.randn(6, generator=gen, dtype=dtype) / math.sqrt(6)
    problems["positive"] = EpisodicProblem(lambda theta: (-(theta - target).square().sum(-1) / 20).exp(),
                                           torch.zeros(6, dtype=dtype), torch.full((6,), 0.5, dtype=dtype), 1.0)

    def rosenbrock(theta):
        x, y = theta[..., :-1], theta[..., 1:]
        return -(100 * (y - x.square()).square() + (1 - x).square()).sum(-1)

    problems["rosenbrock"] = EpisodicProblem(rosenbrock, torch.zeros(6, dtype=dtype), torch.full((6,), 0.02, dtype=dtype), 0.0)
    for name, task, std in (("dmp_reach", reach_task(dtype=dtype), 20.0), ("dmp_via_point", via_point_task(dtype=dtype), 20.0)):
        mean = task.dmp.weights.detach().reshape(-1).clone()
        problems[name] = EpisodicProblem(task.returns, mean, torch.full_like(mean, std))
    return problems


def run_search(problem: EpisodicProblem, make_learner, *, episodes: int, batch: int, seed: int) -> dict:
    r"""Run ``make_learner(search)`` on ``problem`` by ``ask(batch)``/``tell`` for ``episodes`` episodes.

    Returns ``{"start", "final"}`` (the return of the search mean before and after), ``"curve"`` (the mean's
    return after each update), ``"min_std_ratio"`` (smallest ``std / std_0`` reached) and ``"refused"``.
    """
    import warnings

    search = GaussianSearch(problem.mean.clone(), problem.std.clone())
    learner = make_learner(search)
    generator = torch.Generator().manual_seed(seed)
    start = float(problem.returns(search.mean.detach()[None])[0])
    curve, min_ratio, refused, used = [], 1.0, 0, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        while used < episodes:
            thetas = learner.ask(min(batch, episodes - used), generator)
            used += thetas.shape[0]
            refused += int(learner.tell(thetas, problem.returns(thetas))["refused"])
            curve.append(float(problem.returns(search.mean.detach()[None])[0]))
            min_ratio = min(min_ratio, float((search.stddev / problem.std).min()))
    return {"start": start, "final": curve[-1], "curve": curve, "min_std_ratio": min_ratio, "refused": refused}
