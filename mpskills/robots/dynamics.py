"""Batched, differentiable rigid-body dynamics of a serial chain: CRBA for M(q), RNEA for h(q, q').

All spatial quantities are expressed in ONE frame, the (fixed) base frame, in Plücker coordinates with the
angular part first (Featherstone, "Rigid Body Dynamics Algorithms", 2008, ch. 2). In a common frame the
recursions of the composite-rigid-body algorithm (RBDA Table 6.2) and of recursive Newton-Euler (RBDA
Table 5.1) become prefix/suffix sums over the links of the chain, so neither loops over links nor over the
batch: every function here is a handful of batched tensor operations over `[*batch, n_dofs, ...]`.

Link ``i`` is the child link of movable joint ``i``; its inertia includes every link rigidly attached to it
through fixed joints (merged once, at load time, by :func:`link_inertials`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class LinkInertials(NamedTuple):
    """Constant inertial parameters of the moving links, each in its own link (joint) frame.

    Shapes: ``mass [n_dofs]``, ``com [n_dofs, 3]`` (centre of mass), ``inertia [n_dofs, 3, 3]`` (rotational
    inertia about the COM), ``axis [n_dofs, 3]`` (unit joint axis), ``revolute [n_dofs]`` (bool; False:
    prismatic).
    """

    mass: torch.Tensor
    com: torch.Tensor
    inertia: torch.Tensor
    axis: torch.Tensor
    revolute: torch.Tensor

    def to(self, dtype: torch.dtype, device: torch.device) -> "LinkInertials":
        """Copy of the floating-point constants in `dtype` on `device` (the flags only move)."""
        return LinkInertials(*(t.to(device=device) if t.dtype == torch.bool else t.to(dtype=dtype, device=device)
                               for t in self))


def combine_inertials(mass: np.ndarray, com: np.ndarray, inertia: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, COM and inertia about the COM of several rigidly joined bodies (parallel-axis theorem).

    ``I = sum_k I_k + m_k (|d_k|^2 1 - d_k d_k^T)``, ``d_k = c_k - c``, ``c = sum_k m_k c_k / sum_k m_k``.
    Shapes: ``mass [K]``, ``com [K, 3]``, ``inertia [K, 3, 3]``, all in one frame; returns ``(m, c [3], I [3, 3])``.
    """
    total = float(mass.sum())
    c = (mass[:, None] * com).sum(0) / total
    d = com - c
    shift = mass[:, None, None] * ((d * d).sum(-1)[:, None, None] * np.eye(3) - d[:, :, None] * d[:, None, :])
    return total, c, (inertia + shift).sum(0)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]x`` with ``[v]x w = v x w``. Shapes: ``v [*, 3]`` -> ``[*, 3, 3]``."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))


def cross_motion(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Spatial cross product of motion vectors, ``v x m`` (RBDA eq. 2.31).

    ``v = [w; u]``: ``v x m = [w x m_w;  w x m_u + u x m_w]``. Shapes: ``[*, 6]`` and ``[*, 6]`` -> ``[*, 6]``.
    """
    w, u = v[..., :3], v[..., 3:]
    mw, mu = m[..., :3], m[..., 3:]
    return torch.cat([torch.linalg.cross(w, mw), torch.linalg.cross(w, mu) + torch.linalg.cross(u, mw)], -1)


def cross_force(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Spatial cross product of a motion and a force vector, ``v x* f`` (RBDA eq. 2.32).

    ``v = [w; u]``, ``f = [n; f_u]``: ``v x* f = [w x n + u x f_u;  w x f_u]``. Shapes: ``[*, 6]`` -> ``[*, 6]``.
    """
    w, u = v[..., :3], v[..., 3:]
    n, fu = f[..., :3], f[..., 3:]
    return torch.cat([torch.linalg.cross(w, n) + torch.linalg.cross(u, fu), torch.linalg.cross(w, fu)], -1)


def motion_subspace(rot: torch.Tensor, pos: torch.Tensor, links: LinkInertials) -> torch.Tensor:
    """Joint motion subspaces ``S_i`` in base coordinates.

    Revolute joint with world axis ``z_i = R_i a_i`` through ``p_i``: ``S_i = [z_i; p_i x z_i]``;
    prismatic: ``S_i = [0; z_i]``. Shapes: ``rot [*b, n, 3, 3]``, ``pos [*b, n, 3]`` (joint frames in the base
    frame) -> ``[*b, n, 6]``.
    """
    z = (rot @ links.axis.unsqueeze(-1)).squeeze(-1)
    revolute = links.revolute.unsqueeze(-1)
    angular = torch.where(revolute, z, torch.zeros_like(z))
    linear = torch.where(revolute, torch.linalg.cross(pos, z), z)
    return torch.cat([angular, linear], -1)


def spatial_inertia(rot: torch.Tensor, pos: torch.Tensor, links: LinkInertials) -> torch.Tensor:
    """Spatial inertias of the links about the base origin, in base coordinates (RBDA eq. 2.63).

    With COM ``c = p + R c_local``, rotational inertia ``I_c = R I_local R^T`` and ``C = [c]x``:
    ``I = [[I_c + m C C^T, m C], [m C^T, m 1]]``.
    Shapes: ``rot [*b, n, 3, 3]``, ``pos [*b, n, 3]`` -> ``[*b, n, 6, 6]``.
    """
    c = pos + (rot @ links.com.unsqueeze(-1)).squeeze(-1)
    inertia_c = rot @ links.inertia @ rot.transpose(-1, -2)
    m = links.mass[:, None, None]
    cx = skew(c)
    top = torch.cat([inertia_c + m * cx @ cx.transpose(-1, -2), m * cx], -1)
    bottom = torch.cat([m * cx.transpose(-1, -2), m * torch.eye(3, dtype=c.dtype, device=c.device).expand_as(cx)], -1)
    return torch.cat([top, bottom], -2)


def _suffix_sum(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``y_i = sum_{j >= i} x_j`` along `dim` (the links of the chain, base to tip)."""
    return x.flip(dim).cumsum(dim).flip(dim)


def composite_rigid_body(motion: torch.Tensor, inertia: torch.Tensor) -> torch.Tensor:
    """Joint-space inertia matrix ``M(q)`` by the composite-rigid-body algorithm (RBDA Table 6.2).

    Composite inertias ``I^c_j = sum_{k >= j} I_k``; ``M_ij = S_i^T I^c_j S_j`` for ``i <= j``, ``M_ji = M_ij``.
    Shapes: ``motion [*b, n, 6]`` (S), ``inertia [*b, n, 6, 6]`` (base-frame spatial inertias) -> ``[*b, n, n]``.
    """
    force = (_suffix_sum(inertia, -3) @ motion.unsqueeze(-1)).squeeze(-1)  # F_j = I^c_j S_j
    upper = torch.triu(motion @ force.transpose(-1, -2))  # (i, j) = S_i . F_j, kept for j >= i
    return upper + torch.triu(upper, 1).transpose(-1, -2)


def recursive_newton_euler(motion: torch.Tensor, inertia: torch.Tensor, qd: torch.Tensor,
                           qdd: torch.Tensor | None, base_acc: torch.Tensor) -> torch.Tensor:
    """Joint forces ``tau = M(q) q'' + C(q, q') q' + g(q)`` by recursive Newton-Euler (RBDA Table 5.1).

    Forward pass (prefix sums): ``v_i = sum_{k<=i} S_k q'_k``,
    ``a_i = a_0 + sum_{k<=i} (S_k q''_k + v_k x S_k q'_k)`` with ``a_0 = [0; -g]`` (gravity as a fictitious
    base acceleration); body forces ``f_i = I_i a_i + v_i x* I_i v_i``; backward pass (suffix sums):
    ``tau_i = S_i^T sum_{j>=i} f_j``. ``qdd=None`` gives the bias forces ``h(q, q')`` (MuJoCo's qfrc_bias).
    Shapes: ``motion [*b, n, 6]``, ``inertia [*b, n, 6, 6]``, ``qd``/``qdd [*b, n]``, ``base_acc [6]`` -> ``[*b, n]``.
    """
    joint_vel = motion * qd.unsqueeze(-1)
    vel = joint_vel.cumsum(-2)
    acc_terms = cross_motion(vel, joint_vel)
    if qdd is not None:
        acc_terms = acc_terms + motion * qdd.unsqueeze(-1)
    acc = base_acc + acc_terms.cumsum(-2)
    momentum = (inertia @ vel.unsqueeze(-1)).squeeze(-1)
    force = (inertia @ acc.unsqueeze(-1)).squeeze(-1) + cross_force(vel, momentum)
    return (motion * _suffix_sum(force, -2)).sum(-1)
