"""Pose dynamic movement primitives: a position DMP and a unit-quaternion DMP driven by one canonical phase."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .dmp import DMP, _check_count, _check_shape
from .imitation import check_demonstration
from .orientation import QuaternionDMP
from .parameters import FlatParameters


class PoseTrajectory(NamedTuple):
    """A pose rollout: positions, velocities, accelerations `[*batch, T, 3]`, unit quaternions
    `quat [*batch, T, 4]` `(w, x, y, z)`, world-frame angular velocities and accelerations `[*batch, T, 3]`."""

    pos: torch.Tensor
    vel: torch.Tensor
    acc: torch.Tensor
    quat: torch.Tensor
    omega: torch.Tensor
    omega_dot: torch.Tensor


class PoseDMP(FlatParameters, nn.Module):
    """Pose primitive: a 3-DoF position `DMP` and a `QuaternionDMP` on **one** canonical phase (Ude et al.,
    ICRA 2014, Sect. IV: the two systems share `tau x' = -alpha_x x`), for any leading batch shape.

    The canonical system -- `tau`, `alpha_x`, the kernels -- is the position DMP's: a rollout computes the
    forcing features from `position` and drives the orientation part with the same ones, so the two
    parts can never drift apart in time (`tau` overrides and temporal scaling included). Assigning `pose.tau`
    sets both parts' `tau`, so that each part rolled out on its own agrees with the pose.

    API: `PoseDMP.from_demonstration(pos [*batch, T, 3], quat [*batch, T, 4], dt, n_basis)`;
    `.rollout(n_steps, dt, *, goal_pos=, goal_quat=, y0_pos=, y0_quat=, tau=, weights=, coupling=)` ->
    `PoseTrajectory(pos, vel, acc, quat, omega, omega_dot)`, with `weights [*batch, 6, n_basis]` (position rows,
    then orientation rows) and `coupling [*batch, T, 6]` (linear, then angular). Initial velocities:
    `yd0_pos=`, `omega0=`.

    Flat parameters: `parameter_names` from `("weights", "goal")` (default `("weights",)`):
    `weights [6 * n_basis]` (row-major, position rows first) and `goal [6]` = (goal position, the goal
    orientation's rotation vector at `orientation.goal_origin`, see `QuaternionDMP`); `unflatten` gives
    `{"weights": [*batch, 6, n_basis], "goal_pos": [*batch, 3], "goal_quat": [*batch, 4]}`.

    Submodules: `position` (`DMP`, 3 DoFs) and `orientation` (`QuaternionDMP`); extra keyword arguments
    (`alpha_z`, `beta_z`, `alpha_x`, `amplitude_scaling`, `dtype`, `device`) go to both.
    Example (position and orientation imitated together, rolled out on one phase)::

        >>> import math, torch
        >>> s = torch.linspace(0, 1, 101, dtype=torch.float64)[:, None]
        >>> pos = torch.cat([0.3 * s, 0.1 * s, 0.2 + 0 * s], -1)                 # [T, 3]
        >>> half = math.pi / 4 * s[:, 0]
        >>> quat = torch.stack([torch.cos(half), 0 * half, torch.sin(half), 0 * half], -1)  # [T, 4]
        >>> pose = PoseDMP.from_demonstration(pos, quat, dt=0.01, n_basis=20)
        >>> out = pose.rollout(101, 0.01)
        >>> out.pos.shape, out.quat.shape
        (torch.Size([101, 3]), torch.Size([101, 4]))
        >>> bool((out.pos - pos).abs().max() < 1e-2)
        True
    """

    _parameter_choices = ("weights", "goal")

    def __init__(self, n_basis: int, *, weights=None, goal_pos=None, goal_quat=None, y0_pos=None, y0_quat=None,
                 yd0_pos=None, omega0=None, tau=1.0, **kwargs):
        super().__init__()
        if weights is not None:
            weights = _check_shape(torch.as_tensor(weights), "weights", (6, _check_count(n_basis, "n_basis")))
        parts = (None, None) if weights is None else (weights[..., :3, :], weights[..., 3:, :])
        self.position = DMP(3, n_basis, weights=parts[0], goal=goal_pos, y0=y0_pos, yd0=yd0_pos, tau=tau, **kwargs)
        kwargs.setdefault("dtype", self.position.weights.dtype)
        kwargs.setdefault("device", self.position.weights.device)
        self.orientation = QuaternionDMP(n_basis, weights=parts[1], goal=goal_quat, y0=y0_quat, omega0=omega0,
                                         tau=tau, **kwargs)

    @property
    def n_basis(self) -> int:
        return self.position.n_basis

    @property
    def tau(self) -> torch.Tensor:
        """Temporal scale `tau` of both parts (a 0-dim tensor); assigning it sets both."""
        return self.position.tau

    @tau.setter
    def tau(self, value) -> None:
        self.position.tau = value
        self.orientation.tau = self.position.tau

    @property
    def weights(self) -> torch.Tensor:
        """Position then orientation weights, `[*batch, 6, n_basis]` (a new tensor; the parameters are the parts')."""
        w_pos, w_rot = self.position.weights, self.orientation.weights
        batch = torch.broadcast_shapes(w_pos.shape[:-2], w_rot.shape[:-2])
        return torch.cat([w_pos.expand(*batch, 3, self.n_basis), w_rot.expand(*batch, 3, self.n_basis)], -2)

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.position.batch_shape, self.orientation.batch_shape)

    def phase(self, t: torch.Tensor, tau=None) -> torch.Tensor:
        """The one canonical phase `x(t) = exp(-alpha_x t / tau)` of both parts."""
        return self.position.phase(t, tau)

    # flat parameters: blocks of both parts side by side
    def _block_shape(self, name: str) -> tuple:
        return (6, self.n_basis) if name == "weights" else (6,)

    def _read_block(self, name: str) -> torch.Tensor:
        if name == "weights":
            return self.weights
        pos, rot = torch.broadcast_tensors(self.position.goal, self.orientation._read_block("goal"))
        return torch.cat([pos, rot], -1)

    def _write_block(self, name: str, value: torch.Tensor) -> None:
        self.position._write_block(name, value[..., :3, :] if name == "weights" else value[..., :3])
        self.orientation._write_block(name, value[..., 3:, :] if name == "weights" else value[..., 3:])

    def _block_overrides(self, name: str, value: torch.Tensor) -> dict:
        if name == "weights":
            return {"weights": value}
        return {"goal_pos": value[..., :3], "goal_quat": self.orientation._block_overrides("goal", value[..., 3:])["goal"]}

    # ------------------------------------------------------------------ rollout
    def rollout(self, n_steps: int, dt: float, *, goal_pos=None, goal_quat=None, y0_pos=None, y0_quat=None,
                tau=None, weights=None, coupling=None, yd0_pos=None, omega0=None) -> PoseTrajectory:
        """Roll the pose out for `n_steps` samples `t_k = k dt` on one phase; overrides broadcast against the batch.

        The position part is `DMP.rollout` (one matrix product without coupling), the orientation part
        `QuaternionDMP`'s integration on the position's phase and kernels.

        Shapes: `goal_pos, y0_pos, yd0_pos, omega0 [*batch, 3]`, `goal_quat, y0_quat [*batch, 4]`,
        `weights [*batch, 6, n_basis]`, `coupling [*batch, T, 6]`, `tau []` -> `PoseTrajectory`.
        """
        n_steps, dt = self.position._check_steps(n_steps, dt)
        w_pos = w_rot = c_pos = c_rot = None
        if weights is not None:
            weights = self.position._check_override(weights, "weights", (6, self.n_basis))
            w_pos, w_rot = weights[..., :3, :], weights[..., 3:, :]
        if coupling is not None:
            coupling = self.position._check_override(coupling, "coupling", (n_steps, 6))
            c_pos, c_rot = coupling[..., :3], coupling[..., 3:]
        goal_pos, y0_pos, yd0_pos = (None if v is None else self.position._check_override(v, name, (3,))
                                     for v, name in ((goal_pos, "goal_pos"), (y0_pos, "y0_pos"), (yd0_pos, "yd0_pos")))
        tau = self.position._resolve_tau(tau)
        pos = self.position.rollout(n_steps, dt, goal=goal_pos, y0=y0_pos, tau=tau, weights=w_pos, coupling=c_pos,
                                    yd0=yd0_pos)
        orientation = self.orientation._resolve(goal_quat, y0_quat, w_rot, omega0, names=("goal_quat", "y0_quat"))
        rot = self.orientation._integrate(self.position, n_steps, dt, tau, *orientation, c_rot)  # the one phase
        return PoseTrajectory(*pos, *rot)

    # ------------------------------------------------------------------ imitation
    @classmethod
    def from_demonstration(cls, pos, quat, dt: float, n_basis: int, ridge: float = 1e-8, *, tau=None,
                           **kwargs) -> "PoseDMP":
        """Fit both parts to pose demonstrations: `DMP.from_demonstration` for the positions and
        `QuaternionDMP.from_demonstration` for the orientations, with the same `tau` (so the same phase).

        Shapes: `pos [*batch, T, 3]`, `quat [*batch, T, 4]` (the same `T`) -> weights `[*batch, 6, n_basis]`.
        """
        pos = check_demonstration(pos, "pos", n_dofs=3, finite=False)
        quat = check_demonstration(quat, "quat", n_dofs=4, finite=False)
        if quat.shape[-2] != pos.shape[-2]:
            raise ValueError(f"quat: expected the positions' {pos.shape[-2]} samples along T (dim -2), "
                             f"got shape {tuple(quat.shape)}")
        position = DMP.from_demonstration(pos, dt, n_basis, ridge=ridge, tau=tau, **kwargs)
        factory = dict(dtype=position.weights.dtype, device=position.weights.device)
        pose = cls(n_basis, tau=position.tau, **factory, **kwargs)
        pose.position = position
        pose.orientation = QuaternionDMP.from_demonstration(quat.to(**factory), dt, n_basis, ridge=ridge,
                                                            tau=position.tau, **kwargs)
        return pose
