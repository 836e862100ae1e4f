r"""A functional view of a policy (or search distribution) module: its trainable parameters as one flat vector
``theta`` and its methods as plain functions of them, the form ``torch.func`` differentiates.

Everything the learners and ``fisher`` need from a policy goes through ``PolicyFunction``: parameters,
flatten/unflatten, ``functional_call`` of any method, the distribution parameters, the per-sample compatible
features ``psi_i = grad_theta log p_theta(tau_i)`` and the gradient of the reward-weighted bound. The policy
answers whether it explores episodically (``policy.episodic``: one parameter vector per episode, as
``GaussianSearch``) or per step (``GaussianPolicy``); nothing here branches on its type.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from .bound import reward_weighted_log_likelihood


class _Call(nn.Module):
    """Wraps a policy so that ``torch.func.functional_call`` can call any of its methods by name."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, method: str, *args):
        return getattr(self.policy, method)(*args)


class PolicyFunction:
    r"""A policy module seen as a function of its flat trainable parameters ``theta`` ``[P]``.

    The policy provides ``log_prob(inputs)``, ``distribution_parameters(inputs)`` and
    ``kl_from_parameters(old, new)`` (optionally ``fisher_metric(parameters, tangent)``), all plain functions
    of its parameters, and an ``episodic`` attribute (True: ``inputs`` are parameter vectors ``[B, P]``, one
    per episode; False or absent: ``inputs`` are step TensorDicts ``[B, T]``). Its trainable parameters
    (``requires_grad``) are flattened in ``named_parameters`` order; parameter dicts are keyed
    ``"policy.<name>"`` (the ``functional_call`` names).
    """

    def __init__(self, policy: nn.Module):
        if not isinstance(policy, nn.Module):
            raise ValueError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
        self.policy = policy
        self.episodic = bool(getattr(policy, "episodic", False))
        self._call = _Call(policy)
        self.names = [name for name, p in policy.named_parameters() if p.requires_grad]
        if not self.names:
            raise ValueError("policy has no trainable parameters (requires_grad)")

    # -- parameters as one vector ------------------------------------------------------------------
    def params(self) -> dict[str, torch.Tensor]:
        """The trainable parameters by ``functional_call`` name (``policy.<name>``)."""
        named = dict(self.policy.named_parameters())
        return {f"policy.{name}": named[name] for name in self.names}

    def detached_params(self) -> dict[str, torch.Tensor]:
        """``params()`` detached (the point at which derivatives are taken)."""
        return {name: p.detach() for name, p in self.params().items()}

    @property
    def n_params(self) -> int:
        """Number ``P`` of trainable parameters."""
        return sum(p.numel() for p in self.params().values())

    def flatten(self, tensors: dict[str, torch.Tensor], batch_dims: int = 0) -> torch.Tensor:
        """Concatenate per-parameter tensors ``[*b, *shape]`` (``b`` of length ``batch_dims``) into ``[*b, P]``."""
        return torch.cat([t.reshape(*t.shape[:batch_dims], -1) for t in tensors.values()], -1)

    def unflatten(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Split ``[P]`` back into tensors shaped like the parameters."""
        params = self.params()
        chunks = flat.split([p.numel() for p in params.values()])
        return {name: chunk.view_as(p) for (name, p), chunk in zip(params.items(), chunks)}

    @torch.no_grad()
    def add_(self, delta: torch.Tensor) -> None:
        """``theta <- theta + delta`` in place (flat ``[P]``)."""
        for p, d in zip(self.params().values(), self.unflatten(delta).values()):
            p.add_(d)

    # -- the policy as a function of its parameters --------------------------------------------------
    def call(self, params: dict, method: str, *args):
        """``policy.<method>(*args)`` evaluated at ``params`` (``torch.func.functional_call``)."""
        return functional_call(self._call, params, (method, *args), strict=False)

    def log_prob(self, params: dict, inputs) -> torch.Tensor:
        """``log p_theta(tau_i)`` ``[B]`` (episodic) or ``log pi_theta(a_t | s_t)`` ``[B, T]`` at ``params``."""
        return self.call(params, "log_prob", inputs)

    def distribution_parameters(self, params: dict, inputs) -> tuple:
        """The policy's distribution parameters (e.g. ``(mean, std)`` per step) at ``params``."""
        return self.call(params, "distribution_parameters", inputs)

    def n_trajectories(self, inputs) -> int:
        """Normaliser of sums over samples: 1 for a search distribution (no state), ``B`` for step-based episodes."""
        return 1 if self.episodic else inputs.batch_size[0]

    def mean_kl(self, old: tuple, new: tuple, inputs) -> torch.Tensor:
        r"""KL between trajectory distributions: ``1/B sum_{i,t} KL(pi_old(.|s_it) || pi_new(.|s_it))``."""
        return self.policy.kl_from_parameters(old, new).sum() / self.n_trajectories(inputs)

    def compatible_features(self, inputs, per_step: bool = False) -> torch.Tensor:
        r"""Per-sample ``psi = grad_theta log p`` (the compatible features), one ``torch.func`` vmap of ``grad``.

        Episodic: ``psi_i = grad log N(theta_i; mu, Sigma)`` ``[B, P]``. Step-based: per episode
        ``psi_i = sum_t grad log pi(a_t | s_t)`` ``[B, P]``, or with ``per_step`` ``psi_{i,t}`` ``[B, T, P]``.
        """
        def log_likelihood(p, x):
            return self.log_prob(p, x).sum()

        per_sample = vmap(grad(log_likelihood), in_dims=(None, 0))
        nested = per_step and not self.episodic
        if nested:
            per_sample = vmap(per_sample, in_dims=(None, 0))
        return self.flatten(per_sample(self.detached_params(), inputs), batch_dims=2 if nested else 1)

    def bound_gradient(self, inputs, weights: torch.Tensor) -> torch.Tensor:
        r"""``grad L(theta')`` at ``theta' = theta`` for the given weights (one backward pass), flat ``[P]``."""
        params = self.params()
        bound = reward_weighted_log_likelihood(self.log_prob(params, inputs), weights)
        return self.flatten(dict(zip(params, torch.autograd.grad(bound, list(params.values())))))
