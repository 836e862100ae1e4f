"""Batched, differentiable rigid-body dynamics of a serial chain: CRBA for M(q), RNEA for h(q, q').

All spatial quantities are in the base frame (Plücker coordinates, angular part first; Featherstone,
"Rigid Body Dynamics Algorithms" (RBDA), 2008). In one common frame the recursions of the
composite-rigid-body algorithm (RBDA Table 6.2) and of recursive Newton-Euler (RBDA Table 5.1) are
prefix/suffix sums over the links, so nothing loops over the batch and only forward kinematics loops
over the links. Layout as in :mod:`mpskills.robots.kinematics`: links first, batch last (``[n, 3, B]``).

A spatial inertia about the base origin is kept in its three parameters ``(m, h, I_o)`` with ``h = m c``
the first mass moment and ``I_o = I_c + m (|c|^2 1 - c c^T)`` the rotational inertia about the origin:
``I = [[I_o, [h]x], [[h]x^T, m 1]]`` (RBDA eq. 2.63). The map is linear, so composite inertias are plain
sums of the parameters.

Link ``i`` is the child link of movable joint ``i``; its inertia includes every link rigidly attached to it
through fixed joints (merged once, at load time, by :func:`combine_inertials`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from mpskills.robots.kinematics import (
    SpatialVector,
    add_cross,
    matvec,
    prefix_sum,
    suffix_sum,
    sum_of_products,
    times_constant,
    velocity_product_acceleration,
)


class LinkInertials(NamedTuple):
    """Constant inertial parameters of the moving links, each in its own link (joint) frame.

    Shapes: ``mass [n]``, ``com [n, 3]`` (centre of mass), ``inertia [n, 3, 3]`` (rotational inertia about
    the COM).
    """

    mass: torch.Tensor
    com: torch.Tensor
    inertia: torch.Tensor

    def to(self, dtype: torch.dtype, device: torch.device) -> "LinkInertials":
        """Copy in `dtype` on `device`."""
        return LinkInertials(*(t.to(dtype=dtype, device=device) for t in self))


class SpatialInertia(NamedTuple):
    """Spatial inertias about the base origin as ``(m [n, 1, 1], h [n, 3, B], I_o [n, 3, 3, B])`` (see module doc)."""

    mass: torch.Tensor
    moment: torch.Tensor
    rotational: torch.Tensor

    def apply(self, v: SpatialVector) -> SpatialVector:
        """Momentum ``I v = [I_o w + h x u;  m u - h x w]`` of motion vectors ``v = [w; u]`` ``[n, 3, B]``."""
        w, u = v  # accumulated in place into fresh results (-h x w = w x h)
        return SpatialVector(add_cross(matvec(self.rotational, w), self.moment, u),
                             add_cross(self.mass * u, w, self.moment))

    def composite(self) -> "SpatialInertia":
        """Composite inertias ``I^c_i = sum_{j >= i} I_j`` of the subtrees of a chain."""
        return SpatialInertia(*(suffix_sum(x) for x in self))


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


def spatial_inertia(links: LinkInertials, rot: torch.Tensor, pos: torch.Tensor) -> SpatialInertia:
    """Spatial inertias of the links about the base origin, from their poses.

    ``c = p + R c_local``, ``h = m c``, ``I_o = R I_local R^T + m (|c|^2 1 - c c^T)`` (parallel axes).
    Shapes: ``rot [n, 3, 3, B]``, ``pos [n, 3, B]`` -> ``m [n, 1, 1]``, ``h [n, 3, B]``, ``I_o [n, 3, 3, B]``.
    """
    c = pos + times_constant(rot, links.com.unsqueeze(-1)).squeeze(-2)
    m = links.mass[:, None, None]
    h = m * c
    # R I R^T - m c c^T (sums of column outer products) accumulated in one tensor, then + m |c|^2 on the diagonal
    rotated = times_constant(rot, links.inertia)
    outer = zip(rotated.unsqueeze(-3).unbind(-2), rot.unsqueeze(-4).unbind(-2))
    rotational = sum_of_products(outer).addcmul_(h.unsqueeze(-2), c.unsqueeze(-3), value=-1)
    rotational.diagonal(dim1=1, dim2=2).add_((h * c).sum(-2).unsqueeze(-1))
    return SpatialInertia(m, h, rotational)


def composite_rigid_body(motion: SpatialVector, inertia: SpatialInertia) -> torch.Tensor:
    """Joint-space inertia matrix ``M(q)`` by the composite-rigid-body algorithm (RBDA Table 6.2).

    ``F_j = I^c_j S_j``; ``M_ij = S_i^T F_j`` for ``i <= j``, ``M_ji = M_ij``.
    Shapes: ``motion [n, 3, B]`` each (S) -> ``[B, n, n]`` (batch-first).
    """
    force = inertia.composite().apply(motion)
    products = sum_of_products(pair for s, f in zip(motion, force) for pair in zip(s.unsqueeze(1).unbind(2),
                                                                                   f.unsqueeze(0).unbind(2)))
    n = products.shape[0]  # products (i, j, b) = S_i . F_j
    upper = torch.ones(n, n, dtype=torch.bool, device=products.device).triu().unsqueeze(-1)
    return torch.where(upper, products, products.transpose(0, 1)).permute(2, 0, 1).contiguous()  # batch-first in memory


def recursive_newton_euler(motion: SpatialVector, inertia: SpatialInertia, qd: torch.Tensor,
                           qdd: torch.Tensor | None, gravity: torch.Tensor) -> torch.Tensor:
    """Joint forces ``tau = M(q) q'' + C(q, q') q' + g(q)`` by recursive Newton-Euler (RBDA Table 5.1).

    Forward pass (prefix sums): ``v_i = sum_{k<=i} S_k q'_k``,
    ``a_i = a_0 + sum_{k<=i} (S_k q''_k + v_k x S_k q'_k)`` with ``a_0 = [0; -g]`` (gravity as a fictitious
    base acceleration); body forces ``f_i = I_i a_i + v_i x* I_i v_i``; backward pass (suffix sums):
    ``tau_i = S_i^T sum_{j>=i} f_j``. ``qdd=None`` gives the bias forces ``h(q, q')`` (MuJoCo's qfrc_bias).
    Shapes: ``motion [n, 3, B]`` each, ``qd``/``qdd [B, n]``, ``gravity`` ``g [3, 1]`` -> ``[B, n]``.
    """
    vel, acc = velocity_product_acceleration(motion, qd)
    acc.linear.sub_(gravity)  # in place: acc is a fresh prefix sum
    if qdd is not None:
        qdd = qdd.T.unsqueeze(1)
        acc = acc.plus(motion.map(lambda x: prefix_sum(x * qdd)))
    (w, u), (n, p) = vel, inertia.apply(vel)
    # f = I a + v x* (I v) with v x* (I v) = [w x n + u x p;  w x p] (RBDA eq. 2.32), added in place
    force = inertia.apply(acc)
    add_cross(add_cross(force.angular, w, n), u, p)
    add_cross(force.linear, w, p)
    return motion.dot(force.map(suffix_sum)).T
