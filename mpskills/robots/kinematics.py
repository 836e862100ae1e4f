"""Batched serial-chain kinematics: link frames, joint motion subspaces, the geometric Jacobian and J'(q, q') q'.

Everything is expressed in the base (root link) frame, spatial vectors in Plücker coordinates, angular
part first (Featherstone, "Rigid Body Dynamics Algorithms" (RBDA), 2008, ch. 2), kept as a pair of
3-vectors (:class:`SpatialVector`).

Internal layout, chosen for speed on batched CPU queries: the link dimension first and the batch LAST,
vectors ``[n, 3, B]`` and matrices ``[n, 3, 3, B]``. Every small-matrix operation is then a few
elementwise operations over contiguous slabs of the whole batch (:func:`cross`, :func:`matvec`,
:func:`matmul`), accumulated in place into one fresh result where possible (:func:`sum_of_products`,
:func:`add_cross`: at large batches the cost is memory traffic, not arithmetic), and a recursion over the
links a product with a triangular matrix (:func:`prefix_sum`).

The same chain is also available as a pytorch-kinematics ``SerialChain`` (:func:`build_pk_chain`), assembled
from the same yourdfpy parse in float64 (pytorch-kinematics' own URDF builder rounds every joint origin
through float32, ~1e-7, and its MJCF parser does not handle MuJoCo 4). It is the reference the tests check
this module against; :class:`~mpskills.robots.Robot` uses this module because it is several times faster
(see ``benchmarks/robots.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytorch_kinematics as pk
import torch
import yourdfpy

_PK_JOINT_TYPE = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic", "fixed": "fixed"}


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]x`` with ``[v]x w = v x w``, batch-first. Shapes: ``v [*, 3]`` -> ``[*, 3, 3]``."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` of batch-last vectors. Shapes broadcast: ``[*, 3, B]``."""
    a0, a1, a2 = a.unbind(-2)
    b0, b1, b2 = b.unbind(-2)
    return torch.stack([(a1 * b2).addcmul_(a2, b1, value=-1), (a2 * b0).addcmul_(a0, b2, value=-1),
                        (a0 * b1).addcmul_(a1, b0, value=-1)], -2)


def add_cross(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``out += a x b`` in place, component by component (no temporary); returns `out`. Shapes: ``[*, 3, B]``.

    `out` must be a fresh result that autograd has not saved (the in-place updates are differentiable).
    """
    a0, a1, a2 = a.unbind(-2)
    b0, b1, b2 = b.unbind(-2)
    out.select(-2, 0).addcmul_(a1, b2).addcmul_(a2, b1, value=-1)
    out.select(-2, 1).addcmul_(a2, b0).addcmul_(a0, b2, value=-1)
    out.select(-2, 2).addcmul_(a0, b1).addcmul_(a1, b0, value=-1)
    return out


def sum_of_products(pairs) -> torch.Tensor:
    """``sum_k x_k * y_k`` over ``(x_k, y_k)`` pairs (broadcasting), accumulated in place in one new tensor.

    The batched small products below are sums of a few elementwise products; accumulating them with
    ``addcmul_`` writes one output and no ``[..., k, ..., B]`` temporary (autograd-safe: ``addcmul_`` saves
    only its factors).
    """
    (x, y), *rest = pairs
    out = x * y
    for x, y in rest:
        out.addcmul_(x, y)
    return out


def matvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``M v`` of batch-last matrices and vectors. Shapes broadcast: ``[*, r, c, B]``, ``[*, c, B]`` -> ``[*, r, B]``."""
    return sum_of_products(zip(m.unbind(-2), v.unsqueeze(-2).unbind(-3)))


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A B`` of batch-last matrices. Shapes broadcast: ``[*, r, k, B]``, ``[*, k, c, B]`` -> ``[*, r, c, B]``."""
    return sum_of_products(zip(a.unsqueeze(-2).unbind(-3), b.unsqueeze(-4).unbind(-3)))


def times_constant(m: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``M_i C_i`` of batch-last matrices and per-link constants, as one small GEMM per link and row.

    Shapes: ``m [n, r, k, B]``, ``c [n, k, j]`` -> ``[n, r, j, B]``.
    """
    return c.transpose(-1, -2).unsqueeze(1) @ m


class SpatialVector(NamedTuple):
    """A spatial (motion or force) vector ``[angular; linear]`` as two batch-last tensors ``[*, 3, B]``."""

    angular: torch.Tensor
    linear: torch.Tensor

    def map(self, fn) -> "SpatialVector":
        """``fn`` applied to both parts."""
        return SpatialVector(fn(self.angular), fn(self.linear))

    def plus(self, other: "SpatialVector") -> "SpatialVector":
        return SpatialVector(self.angular + other.angular, self.linear + other.linear)

    def dot(self, other: "SpatialVector") -> torch.Tensor:
        """Scalar product ``[*, B]`` (motion . force = power)."""
        return sum_of_products(zip((*self.angular.unbind(-2), *self.linear.unbind(-2)),
                                   (*other.angular.unbind(-2), *other.linear.unbind(-2))))

    def cat(self) -> torch.Tensor:
        """The 6-vectors ``[*, 6, B]``."""
        return torch.cat([self.angular, self.linear], -2)


def cross_motion(v: SpatialVector, m: SpatialVector) -> SpatialVector:
    """Spatial cross product of motion vectors, ``v x m = [w x m_w;  w x m_u + u x m_w]`` for ``v = [w; u]`` (RBDA eq. 2.31)."""
    w, u = v
    return SpatialVector(cross(w, m.angular), add_cross(cross(w, m.linear), u, m.angular))


def prefix_sum(x: torch.Tensor) -> torch.Tensor:
    """``y_i = sum_{k <= i} x_k`` over the leading (link) dimension: one product with a triangular matrix."""
    n = x.shape[0]
    lower = torch.ones(n, n, dtype=x.dtype, device=x.device).tril()
    return (lower @ x.reshape(n, -1)).reshape(x.shape)


def suffix_sum(x: torch.Tensor) -> torch.Tensor:
    """``y_i = sum_{k >= i} x_k`` over the leading (link) dimension: one product with a triangular matrix."""
    n = x.shape[0]
    upper = torch.ones(n, n, dtype=x.dtype, device=x.device).triu()
    return (upper @ x.reshape(n, -1)).reshape(x.shape)


class ChainConstants(NamedTuple):
    """Constant geometry of a serial chain of ``n`` movable joints (batch-first ``[n, ...]`` constants).

    ``rot0 [n, 3, 3]``, ``trans0 [n, 3]``: pose of joint frame i at ``q_i = 0`` in the frame of moving link
    i-1 (the base for i = 0), fixed joints in between folded in; ``axis [n, 3]``: unit joint axis in joint
    frame i; ``revolute [n]`` (bool; False: prismatic); ``k1 = rot0 [a]x``, ``k2 = rot0 [a]x^2 [n, 3, 3]``
    (Rodrigues: ``rot0 R(a, q) = rot0 + sin q k1 + (1 - cos q) k2``).
    """

    rot0: torch.Tensor
    trans0: torch.Tensor
    axis: torch.Tensor
    revolute: torch.Tensor
    k1: torch.Tensor
    k2: torch.Tensor

    @classmethod
    def from_joints(cls, joints: list[yourdfpy.Joint]) -> "ChainConstants":
        """From the URDF joints base to tip (fixed ones included; those after the last movable one ignored)."""
        rot0, trans0, axis, revolute = [], [], [], []
        pending = np.eye(4)  # fixed transforms since the last movable joint
        for joint in joints:
            pending = pending @ (np.eye(4) if joint.origin is None else joint.origin)
            if joint.type == "fixed":
                continue
            rot0.append(pending[:3, :3])
            trans0.append(pending[:3, 3])
            a = np.asarray((1.0, 0.0, 0.0) if joint.axis is None else joint.axis, dtype=np.float64)
            axis.append(a / np.linalg.norm(a))
            revolute.append(joint.type != "prismatic")
            pending = np.eye(4)
        rot0, axis = torch.as_tensor(np.stack(rot0)), torch.as_tensor(np.stack(axis))
        cross_axis = skew(axis)
        return cls(rot0, torch.as_tensor(np.stack(trans0)), axis, torch.tensor(revolute),
                   rot0 @ cross_axis, rot0 @ cross_axis @ cross_axis)

    def to(self, dtype: torch.dtype, device: torch.device) -> "ChainConstants":
        """Copy with the floating-point constants in `dtype` on `device` (the flags only move)."""
        return type(self)(*(t.to(device=device) if t.dtype == torch.bool else t.to(dtype=dtype, device=device)
                            for t in self))


def link_frames(chain: ChainConstants, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of the moving links (joint frames) in the base frame by forward recursion over the links.

    ``R_i = R_{i-1} rot0_i R(a_i, q_i)``, ``p_i = p_{i-1} + R_{i-1} (trans0_i + d_i rot0_i a_i)`` (revolute:
    angle ``q_i``; prismatic: displacement ``d_i = q_i``). Shapes: ``q [B, n]`` -> ``rot [n, 3, 3, B]``,
    ``pos [n, 3, B]``.
    """
    qt = q.T.unsqueeze(1)  # [n, 1, B]
    if bool(chain.revolute.all()):
        angle, local_pos = qt, chain.trans0.unsqueeze(-1).expand(-1, -1, q.shape[0])
    else:
        revolute = chain.revolute[:, None, None]
        angle = torch.where(revolute, qt, torch.zeros_like(qt))
        slide = torch.where(revolute, torch.zeros_like(qt), qt)
        local_pos = chain.trans0.unsqueeze(-1) + slide * (chain.rot0 @ chain.axis.unsqueeze(-1))
    angle = angle.unsqueeze(1)  # [n, 1, 1, B]
    local_rot = torch.addcmul(chain.rot0.unsqueeze(-1), angle.sin(), chain.k1.unsqueeze(-1))
    local_rot.addcmul_(1 - angle.cos(), chain.k2.unsqueeze(-1))
    rot = [local_rot[0]]
    for i in range(1, len(chain.axis)):
        rot.append(matmul(rot[-1], local_rot[i]))
    rot = torch.stack(rot)
    pos = prefix_sum(torch.cat([local_pos[:1], matvec(rot[:-1], local_pos[1:])]))
    return rot, pos


def motion_subspace(chain: ChainConstants, rot: torch.Tensor, pos: torch.Tensor) -> SpatialVector:
    """Joint motion subspaces ``S_i`` in base coordinates.

    Revolute joint with base-frame axis ``z_i = R_i a_i`` through ``p_i``: ``S_i = [z_i; p_i x z_i]``;
    prismatic: ``S_i = [0; z_i]``. Shapes: ``rot [n, 3, 3, B]``, ``pos [n, 3, B]`` -> ``[n, 3, B]`` each.
    """
    z = times_constant(rot, chain.axis.unsqueeze(-1)).squeeze(-2)
    if bool(chain.revolute.all()):
        return SpatialVector(z, cross(pos, z))
    revolute = chain.revolute[:, None, None]
    return SpatialVector(torch.where(revolute, z, torch.zeros_like(z)), torch.where(revolute, cross(pos, z), z))


def velocity_product_acceleration(motion: SpatialVector, qd: torch.Tensor) -> tuple[SpatialVector, SpatialVector]:
    """Link spatial velocities and the accelerations they cause at ``q'' = 0`` (RBDA Table 5.1, forward pass).

    ``v_i = sum_{k<=i} S_k q'_k``, ``c_i = sum_{k<=i} v_k x S_k q'_k`` (``S_k' = v_k x S_k``).
    Shapes: ``motion [n, 3, B]`` each, ``qd [B, n]`` -> ``(v, c)``, ``[n, 3, B]`` each.
    """
    qd = qd.T.unsqueeze(1)
    joint_vel = motion.map(lambda x: x * qd)
    vel = joint_vel.map(prefix_sum)
    return vel, cross_motion(vel, joint_vel).map(prefix_sum)


def point_jacobian(motion: SpatialVector, point: torch.Tensor) -> torch.Tensor:
    """Geometric Jacobian ``[x'; w] = J q'`` of a point fixed to the last link, linear rows first.

    Column i: ``[u_i + w_i x p; w_i]`` for ``S_i = [w_i; u_i]`` (revolute: ``z_i x (p - p_i)``).
    Shapes: ``motion [n, 3, B]`` each, ``point [3, B]`` -> ``[B, 6, n]`` (batch-first).
    """
    w, u = motion
    return torch.cat([u + cross(w, point), w], -2).permute(2, 1, 0)


def point_acceleration(vel: SpatialVector, acc: SpatialVector, point: torch.Tensor) -> torch.Tensor:
    """Classical acceleration ``[x''; w']`` of a point fixed to a body with spatial velocity/acceleration.

    ``v = [w; u]``, ``a = [w'; u']``: ``x' = u + w x p``, ``x'' = u' + w' x p + w x x'`` (RBDA sec. 2.11).
    With ``a`` the velocity-product acceleration this is ``J'(q, q') q'``. Shapes: ``[3, B]`` each -> ``[B, 6]``.
    """
    (w, u), (dw, du) = vel, acc
    return torch.cat([du + cross(dw, point) + cross(w, u + cross(w, point)), dw], -2).T


def build_pk_chain(base_link: str, joints: list[yourdfpy.Joint]) -> pk.SerialChain:
    """pytorch-kinematics chain of `joints` (base to tip, fixed ones included) from `base_link`, in float64."""
    frames = [pk.Frame(base_link, link=pk.Link(base_link))]
    for joint in joints:
        frame = pk.Frame(joint.child, link=pk.Link(joint.child))
        origin = np.eye(4) if joint.origin is None else joint.origin
        frame.joint = pk.Joint(joint.name, offset=pk.Transform3d(matrix=torch.as_tensor(origin), dtype=torch.float64),
                               joint_type=_PK_JOINT_TYPE[joint.type], dtype=torch.float64,
                               axis=np.asarray((1.0, 0.0, 0.0) if joint.axis is None else joint.axis, dtype=np.float64))
        frames[-1].children = [frame]
        frames.append(frame)
    return pk.SerialChain(pk.Chain(frames[0], dtype=torch.float64), frames[-1].name, dtype=torch.float64)
