"""Unit-quaternion algebra, scalar first `(w, x, y, z)` as MuJoCo: product, conjugate, the exponential and
logarithmic maps between rotation vectors and unit quaternions, and sign continuity of sampled orientations.

All functions are batched over leading dimensions and differentiable, including at the identity.
"""

from __future__ import annotations

import functools

import torch


def quat_multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product `p * q = (p_w q_w - p_v . q_v, p_w q_v + q_w p_v + p_v x q_v)`.

    Shapes: `p, q [*, 4]` (broadcast) -> `[*, 4]`.
    """
    p, q = torch.broadcast_tensors(p, q)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - (pv * qv).sum(-1, keepdim=True)
    v = pw * qv + qw * pv + torch.linalg.cross(pv, qv, dim=-1)
    return torch.cat([w, v], dim=-1)


# L(p) = w I + x A_x + y A_y + z A_z: the left-multiplication matrices' coefficients, row j = A_j flattened
_LEFT = (
    (1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1),
    (0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 0, -1, 0, 0, 1, 0),
    (0, 0, -1, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, -1, 0, 0),
    (0, 0, 0, -1, 0, 0, -1, 0, 0, 1, 0, 0, 1, 0, 0, 0),
)


@functools.lru_cache(maxsize=None)
def _left_coefficients(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """`_LEFT` as a `[4, 16]` tensor, made once per dtype and device (no host-to-device copy per call), outside
    inference mode so that autograd may save it later."""
    with torch.inference_mode(False):
        return torch.tensor(_LEFT, dtype=dtype, device=device)


def quat_left_matrix(p: torch.Tensor) -> torch.Tensor:
    """The matrix `L(p)` of left multiplication, `p * q = L(p) q`:
    `L(p) = [[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]` (one matrix product with constant
    coefficients).

    Shapes: `p [*, 4]` -> `[*, 4, 4]`.
    """
    return (p @ _left_coefficients(p.dtype, p.device)).view(*p.shape[:-1], 4, 4)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """Conjugate `conj(q) = (w, -x, -y, -z)`, the inverse of a unit quaternion. Shapes: `[*, 4] -> [*, 4]`."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def _safe_norm(squared: torch.Tensor) -> torch.Tensor:
    """`sqrt(max(|v|^2, tiny))`: the norm, kept off zero so that `sin(n) / n`, `atan2(n, w) / n` and their
    gradients stay finite at the identity (where the clamp's zero gradient is also the true one)."""
    return torch.sqrt(squared.clamp_min(torch.finfo(squared.dtype).tiny))


def quat_exp(r: torch.Tensor) -> torch.Tensor:
    """Exponential map of a 3-vector to a unit quaternion, `exp(r) = (cos |r|, sin |r| r / |r|)`.

    `exp(theta / 2 * u)` is the rotation by the angle `theta` about the unit axis `u` (Ude et al., ICRA 2014, eq. 7).

    Shapes: `r [*, 3]` -> `[*, 4]`.
    """
    n = _safe_norm((r * r).sum(-1, keepdim=True))
    return torch.cat([torch.cos(n), torch.sin(n) / n * r], dim=-1)


def quat_log(q: torch.Tensor) -> torch.Tensor:
    """Logarithmic map of a unit quaternion, `log(q) = arccos(w) v / |v|` (`0` at the identity).

    The inverse of `quat_exp` for `|r| < pi`; `2 log(q)` is the rotation vector (angle times axis) of `q`
    (Ude et al., ICRA 2014, eq. 8). Computed as `atan2(|v|, w) v / |v|`, accurate near the identity.

    Shapes: `q [*, 4]` -> `[*, 3]`.
    """
    w, v = q[..., :1], q[..., 1:]
    n = _safe_norm((v * v).sum(-1, keepdim=True))
    return torch.atan2(n, w) / n * v


def quat_continuous(q: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Sign-continuous samples: `q_k` flipped to `-q_k` (the same orientation) wherever it points away from the
    previous sample, so that `q_k . q_{k-1} >= 0` along `dim` (the first sample is kept).

    Shapes: `q [*, T, 4]` -> `[*, T, 4]`.
    """
    q = q.movedim(dim, -2)
    dots = (q[..., 1:, :] * q[..., :-1, :]).sum(-1)
    flips = torch.cumprod(torch.where(dots < 0, -1.0, 1.0).to(q.dtype), dim=-1)
    signs = torch.cat([torch.ones_like(flips[..., :1]), flips], dim=-1)
    return (q * signs[..., None]).movedim(-2, dim)


def quat_normalise(q: torch.Tensor, name: str = "quat") -> torch.Tensor:
    """`q / |q|`, ValueError naming `name` unless every `q` is finite with a norm within 1e-3 of 1 (a unit
    quaternion up to the round-off of a stored or single-precision value). Shapes: `[*, 4] -> [*, 4]`."""
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected unit quaternions [*batch, 4] (w, x, y, z), got shape {tuple(q.shape)}")
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if not bool(torch.isfinite(q).all()) or not bool(((norm - 1).abs() <= 1e-3).all()):
        raise ValueError(f"{name}: expected finite unit quaternions (w, x, y, z), norms within 1e-3 of 1")
    return q / norm
