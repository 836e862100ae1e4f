"""Batched serial-chain kinematics from pytorch-kinematics: link poses, the geometric Jacobian and J'(q, q') q'.

The pytorch-kinematics chain is assembled from the yourdfpy parse of the URDF (its own URDF builder
rounds every joint origin through float32, which costs ~1e-7 in float64, and its MJCF parser does not
handle MuJoCo 4). It is built once in float64 and one copy is kept per (dtype, device).
"""

from __future__ import annotations

import copy

import numpy as np
import pytorch_kinematics as pk
import torch
import yourdfpy

_PK_JOINT_TYPE = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic", "fixed": "fixed"}


def _frame(link: str, joint: yourdfpy.Joint | None) -> pk.Frame:
    """pytorch-kinematics frame of `link`, attached by `joint` (None: the root), constants in float64."""
    frame = pk.Frame(link, link=pk.Link(link))
    if joint is not None:
        origin = np.eye(4) if joint.origin is None else joint.origin
        axis = (1.0, 0.0, 0.0) if joint.axis is None else joint.axis
        frame.joint = pk.Joint(joint.name, offset=pk.Transform3d(matrix=torch.as_tensor(origin, dtype=torch.float64),
                                                                  dtype=torch.float64),
                               joint_type=_PK_JOINT_TYPE[joint.type], axis=np.asarray(axis, dtype=np.float64),
                               dtype=torch.float64)
    return frame


class SerialKinematics:
    """Kinematics of the serial chain `joints` (base to tip, fixed ones included) from `base_link`, batched.

    The end effector is the child link of the last joint. Jacobians are geometric, in the base (root link) frame, linear rows first:
    ``[x'; w] = J(q) q'`` for the origin of the end-effector frame.
    """

    def __init__(self, base_link: str, joints: list[yourdfpy.Joint]):
        frames = [_frame(base_link, None)] + [_frame(joint.child, joint) for joint in joints]
        for parent, child in zip(frames, frames[1:]):
            parent.children = [child]
        self._chain = pk.SerialChain(pk.Chain(frames[0], dtype=torch.float64), frames[-1].name, dtype=torch.float64)
        self._frame_index = {name: int(self._chain.get_frame_indices(name)[0])
                             for name in self._chain.get_frame_names(exclude_fixed=False)}
        self._chains: dict[tuple[torch.dtype, torch.device], pk.SerialChain] = {}
        self.joint_names: list[str] = self._chain.get_joint_parameter_names()

    @property
    def link_names(self) -> list[str]:
        """Names of the links on the chain, base to tip."""
        return list(self._frame_index)

    def chain(self, dtype: torch.dtype, device: torch.device) -> pk.SerialChain:
        """The pytorch-kinematics chain with its constants in `dtype` on `device` (cached)."""
        key = (dtype, torch.device(device))
        if key not in self._chains:
            self._chains[key] = copy.deepcopy(self._chain).to(dtype=dtype, device=device)
        return self._chains[key]

    def link_poses(self, q: torch.Tensor, links: list[str]) -> torch.Tensor:
        """Homogeneous poses ``T_base_link`` of `links`. Shapes: ``q [B, n_dofs]`` -> ``[B, len(links), 4, 4]``."""
        chain = self.chain(q.dtype, q.device)
        # analytical_grad=False: plain autograd, so double backward and torch.func transforms compose.
        poses = chain.forward_kinematics_tensor(q, analytical_grad=False)
        index = torch.tensor([self._frame_index[name] for name in links], device=q.device)
        return poses[index].transpose(0, 1)

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of the end-effector frame origin. Shapes: ``q [B, n_dofs]`` -> ``[B, 6, n_dofs]``."""
        chain = self.chain(q.dtype, q.device)
        return chain.jacobian_tensor(q, all_transforms=chain.forward_kinematics_tensor(q, analytical_grad=False))

    def jacobian_and_dot_qdot(self, q: torch.Tensor, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``J(q)`` and ``J'(q, q') q'`` with ``J' = dJ/dq [q']`` from one forward-mode pass (``torch.func.jvp``).

        Shapes: ``q``, ``qd [B, n_dofs]`` -> ``([B, 6, n_dofs], [B, 6])``.
        """
        jac, jac_dot = torch.func.jvp(self.jacobian, (q,), (qd,))
        return jac, (jac_dot @ qd.unsqueeze(-1)).squeeze(-1)
