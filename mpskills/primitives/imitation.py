"""Imitation learning of movement primitives: demonstration checks, derivative estimates and the batched
ridge least-squares fit of the forcing-term weights."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def check_demonstration(demo, name: str = "demo", *, n_dofs: int | None = None, finite: bool = True) -> torch.Tensor:
    """Validate one or many demonstrations and return them as one floating tensor `[*batch, T, n_dofs]`.

    A sequence of equally shaped `[T, n_dofs]` tensors is stacked along a new leading batch dimension.
    Raises `ValueError` naming `name` (and the offending batch index) for a wrong number of dimensions,
    fewer than 3 samples, a DoF count other than `n_dofs`, or NaN/inf values (unless `finite=False`, for a
    caller that checks finiteness on a reduction it computes anyway and calls this again to name the index).
    """
    if isinstance(demo, Sequence) and not isinstance(demo, torch.Tensor):
        demo = [torch.as_tensor(d) for d in demo]
        if not demo:
            raise ValueError(f"{name}: expected at least one demonstration, got an empty sequence")
        for i, d in enumerate(demo):
            if d.shape != demo[0].shape:
                raise ValueError(
                    f"{name}[{i}]: expected shape {tuple(demo[0].shape)} like {name}[0], got {tuple(d.shape)}"
                )
        demo = torch.stack(demo)
    demo = torch.as_tensor(demo)
    if not demo.is_floating_point():
        demo = demo.to(torch.get_default_dtype())
    if demo.dim() < 2:
        raise ValueError(f"{name}: expected shape [*batch, T, n_dofs], got {tuple(demo.shape)}")
    if demo.shape[-2] < 3:
        raise ValueError(f"{name}: expected at least 3 samples along T (dim -2), got {demo.shape[-2]}")
    if n_dofs is not None and demo.shape[-1] != n_dofs:
        raise ValueError(f"{name}: expected {n_dofs} DoFs in the last dimension, got shape {tuple(demo.shape)}")
    if not finite:
        return demo
    finite = torch.isfinite(demo).flatten(-2).all(-1)
    if not bool(finite.all()):
        index = tuple(int(i) for i in torch.nonzero(~finite)[0])
        raise ValueError(f"{name}: NaN or inf values in the demonstration at batch index {index}")
    return demo


def check_derivative(value, demo: torch.Tensor, name: str) -> torch.Tensor:
    """Validate a given velocity or acceleration against its demonstration (same shape, finite values)."""
    value = torch.as_tensor(value, dtype=demo.dtype, device=demo.device)
    if value.shape != demo.shape:
        raise ValueError(f"{name}: expected the demonstration's shape {tuple(demo.shape)}, got {tuple(value.shape)}")
    return check_demonstration(value, name)


def finite_difference(y: torch.Tensor, dt: float) -> torch.Tensor:
    """Time derivative of a sampled signal by second-order finite differences (central inside, one-sided at
    both ends).

    Shapes: `y [*batch, T, n]` -> `[*batch, T, n]`.
    """
    return torch.gradient(y, spacing=dt, dim=-2, edge_order=2)[0]


def ridge_regression(features: torch.Tensor, targets: torch.Tensor, ridge: float) -> torch.Tensor:
    """Weights minimising `||X w - f||^2 + lambda ||w||^2` for a design matrix shared by all demonstrations
    and DoFs, in one solve: `w = (X^T X + lambda I)^-1 X^T f` (`X^T f` as one matrix product over all
    demonstrations and DoFs in the targets' precision, then `ridge_solve`).

    Shapes: `features X [T, n_basis]`, `targets f [*batch, T, n_dofs]` -> weights `[*batch, n_dofs, n_basis]`,
    in the targets' dtype.
    """
    return ridge_solve(features, features.T.to(targets.dtype) @ targets, ridge).transpose(-1, -2)


def ridge_solve(features: torch.Tensor, projected: torch.Tensor, ridge: float) -> torch.Tensor:
    """`(X^T X + lambda I)^-1 b` for projected targets `b = X^T f`, one Cholesky factorisation of the Gram
    matrix (in the precision of `features`) shared by all right-hand sides.

    Shapes: `features X [T, n_basis]`, `projected b [*batch, n_basis, n]` -> `[*batch, n_basis, n]` in the dtype
    of `projected`.
    """
    if not ridge >= 0:
        raise ValueError(f"ridge: expected a non-negative number, got {ridge!r}")
    gram = features.T @ features
    gram = gram + ridge * torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
    factor, info = torch.linalg.cholesky_ex(gram)
    if int(info) != 0:
        raise ValueError(f"ridge: the normal equations X^T X + ridge I are singular for ridge={ridge!r}; use ridge > 0")
    batch, (n_basis, n) = projected.shape[:-2], projected.shape[-2:]
    rhs = projected.movedim(-2, 0).reshape(n_basis, -1)  # [n_basis, batch * n]
    solution = torch.cholesky_solve(rhs.to(gram.dtype), factor).to(projected.dtype)
    return solution.view(n_basis, *batch, n).movedim(0, -2)


def periodic_finite_difference(y: torch.Tensor, dt: float) -> torch.Tensor:
    """Time derivative of one period of a periodic signal by second-order central differences that wrap around,
    `y'_k = (y_{k+1} - y_{k-1}) / (2 dt)` with indices modulo T.

    Shapes: `y [*batch, T, n]` -> `[*batch, T, n]`.
    """
    return (torch.roll(y, -1, dims=-2) - torch.roll(y, 1, dims=-2)) / (2 * dt)
