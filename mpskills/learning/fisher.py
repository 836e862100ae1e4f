r"""Fisher-vector products by autograd (Gauss-Newton form) and conjugate gradient: ``F^-1 g`` without forming ``F``.

The Fisher information of the trajectory distribution (Peters & Schaal, ICONIP 2007, sec. 3.1) is the
curvature of the reward-weighted bound, ``F = E[sum_t grad log pi grad log pi^T]``. Through the policy's
distribution parameters ``eta(theta)`` (e.g. the Gaussian's mean and scale at every visited state) it
factorises exactly as ``F = 1/B sum_{i,t} J_eta^T G(eta) J_eta`` with ``G`` the Fisher of the
distribution in its own parameters, i.e. the Hessian of ``KL(p_eta0 || p_eta)`` at ``eta = eta0``.
So ``F v`` is a Jacobian-vector product (``J_eta v``), ``G`` applied in the small ``eta`` space (the
policy's closed-form ``fisher_metric``, or else a Hessian-vector product of its KL), and a vjp
(``J_eta^T .``), all by ``torch.func``; ``F`` is never formed. The vjp is linearised once per operator and
``J_eta v`` is the vjp of that (linear) vjp, so a product re-runs no forward pass of the policy.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch.func import grad, jvp, vjp

from .episodes import read_episodes
from .functional import PolicyFunction


def fisher_operator(function: PolicyFunction, inputs, damping: float = 0.0) -> Callable[[torch.Tensor], torch.Tensor]:
    r"""``v -> (F + damping I) v`` at the policy's current parameters for the episodes' ``inputs``.

    ``function`` is the ``PolicyFunction`` of the policy (a learner's ``.function``; a learner is accepted too).
    The vjp is linearised once; each product costs two backward passes and one application of ``G``.

    Shapes: ``v`` ``[P]`` -> ``[P]``.
    """
    function = getattr(function, "function", function)
    params = function.detached_params()

    def distribution(p):
        return function.distribution_parameters(p, inputs)

    eta0, pullback = vjp(distribution, params)  # u -> J^T u
    eta0 = tuple(e.detach().clone() for e in eta0)
    # J v as the vjp of the (linear) pullback: one trace of the backward pass, reused by every product
    _, push_forward = vjp(pullback, tuple(torch.zeros_like(e) for e in eta0))
    metric = _metric(function.policy, eta0)
    normaliser = function.n_trajectories(inputs)

    def product(v: torch.Tensor) -> torch.Tensor:
        (tangent,) = push_forward((function.unflatten(v),))
        (pulled,) = pullback(metric(tangent))
        return function.flatten(pulled) / normaliser + damping * v

    return product


def _metric(policy, eta0: tuple) -> Callable[[tuple], tuple]:
    r"""``u -> G(eta0) u``: the policy's closed-form ``fisher_metric`` if it has one, else the Hessian-vector
    product of ``KL(p_eta0 || p_eta)`` at ``eta0`` (forward-over-reverse autograd)."""
    closed_form = getattr(policy, "fisher_metric", None)
    if closed_form is not None:
        return lambda tangent: closed_form(eta0, tangent)
    kl_gradient = grad(lambda eta: policy.kl_from_parameters(eta0, eta).sum())
    return lambda tangent: jvp(kl_gradient, (eta0,), (tangent,))[1]


def fisher_vector_product(policy, episodes, vector: torch.Tensor, damping: float = 0.0) -> torch.Tensor:
    r"""``(F + damping I) v`` for ``policy`` on a batch of ``episodes`` (see ``fisher_operator``), ``[P] -> [P]``.

    ``vector`` is flat in the order of the policy's trainable ``named_parameters``.
    """
    function = PolicyFunction(policy)
    if vector.shape != (function.n_params,):
        raise ValueError(f"vector must be [P={function.n_params}], got {tuple(vector.shape)}")
    dtype = next(iter(function.params().values())).dtype
    n_theta = policy.n_params if function.episodic else function.n_params
    inputs = read_episodes(episodes, episodic=function.episodic, n_params=n_theta, dtype=dtype).inputs
    return fisher_operator(function, inputs, damping)(vector)


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iterations: int = 10, tolerance: float = 1e-10
) -> tuple[torch.Tensor, dict[str, float]]:
    r"""Solve ``A x = b`` for symmetric positive-definite ``A`` given only ``v -> A v`` (Hestenes-Stiefel CG).

    Stops after ``iterations`` or when ``||b - A x|| <= tolerance ||b||``; returns ``x`` and
    ``{"cg_iterations", "cg_residual"}`` (relative residual).

    Shapes: ``b`` ``[P]`` -> ``x`` ``[P]``.
    """
    x = torch.zeros_like(b)
    residual, direction = b.clone(), b.clone()
    rr, b_norm = residual @ residual, b.norm()
    done = 0
    for done in range(1, iterations + 1):
        product = matvec(direction)
        curvature = direction @ product
        if not bool(curvature > 0):
            break
        step = rr / curvature
        x = x + step * direction
        residual = residual - step * product
        rr_next = residual @ residual
        if bool(rr_next.sqrt() <= tolerance * b_norm):
            rr = rr_next
            break
        direction = residual + (rr_next / rr) * direction
        rr = rr_next
    return x, {"cg_iterations": float(done), "cg_residual": (rr.sqrt() / b_norm).item()}
