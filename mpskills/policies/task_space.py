"""A task-space primitive executed by operational-space control: Fig. 1 of Peters & Schaal (ICONIP 2007) assembled."""

from __future__ import annotations

import torch
from pytorch_kinematics.transforms import matrix_to_quaternion, quaternion_to_matrix
from torch import nn

from mpskills.primitives import DMP, PoseDMP

from .dmp_policy import _SkillPolicy


def _task_of(controller):
    """The analytical controller that defines ``controller``'s task: itself, or a ``LearnedOSC``'s ``task``.

    (By duck typing, so that the policies need not import `mpskills.control`.)
    """
    task = controller.task if isinstance(getattr(controller, "task", None), nn.Module) else controller
    if not (hasattr(task, "kinematics") and getattr(task, "task", None) in ("position", "pose")):
        raise ValueError(f"controller: expected an OperationalSpaceController or a LearnedOSC, got {type(controller).__name__}")
    return task


class _TaskExecutor(nn.Module):
    """End-effector reference -> ``u_k = controller(q, q', x_d, x'_d, x''_d[, R_d])``; writes ``"x_ref"`` (+ ``"quat_ref"``).

    Position task: the reference is a 3-DoF ``DMP``'s ``Trajectory(pos, vel, acc)``. Pose task: a ``PoseDMP``'s
    ``PoseTrajectory(pos, vel, acc, quat, omega, omega_dot)``, given to the controller as ``x_d = pos``,
    ``R_d = R(quat)``, ``x'_d = (vel, omega)``, ``x''_d = (acc, omega_dot)`` (world-frame angular quantities, as the
    controller's rotation-vector error). ``posture``: a joint path ``(q_p, q'_p, q''_p)`` ``[T, n_dofs]`` each
    whose sample ``k`` is the controller's null-space posture reference at step ``k``.
    """

    def __init__(self, controller, pose: bool, posture):
        super().__init__()
        self.controller, self.pose = controller, pose
        self.robot = _task_of(controller).robot
        self.reference_keys = ("x_ref", "quat_ref") if pose else ("x_ref",)
        self.register_buffer("posture", None if posture is None else torch.stack([p.detach() for p in posture]))

    def coupling_width(self, primitive) -> int:
        return 6 if self.pose else 3

    def start(self, q: torch.Tensor, qd: torch.Tensor, primitive) -> dict:
        """The primitive's start at the measured state: the end-effector pose and velocity ``(v, w) = J q'``
        (a start quaternion of either sign: the ``QuaternionDMP`` takes its own ``y0``'s)."""
        pos, rot = self.robot.forward_kinematics(q)
        twist = (self.robot.jacobian(q) @ qd.unsqueeze(-1)).squeeze(-1)
        if not self.pose:
            return {"y0": pos, "yd0": twist[..., :3]}
        return {"y0_pos": pos, "y0_quat": matrix_to_quaternion(rot), "yd0_pos": twist[..., :3], "omega0": twist[..., 3:]}

    def forward(self, q, qd, reference, k, model: dict):
        if self.posture is not None:
            k = k.to(self.posture.device).clamp_max(self.posture.shape[1] - 1)  # the buffer may live with the primitive
            model = {**model, "posture": self.posture[:, k].to(q).unbind(0)}
        if not self.pose:
            pos, vel, acc = reference
            return self.controller(q, qd, pos, vel, acc, **model), pos
        pos, vel, acc, quat, omega, omega_dot = reference
        u = self.controller(q, qd, pos, torch.cat([vel, omega], -1), torch.cat([acc, omega_dot], -1),
                            rot_ref=quaternion_to_matrix(quat), **model)
        return u, pos, quat


class TaskSpaceDMPPolicy(_SkillPolicy):
    """An end-effector primitive executed by (analytical or learned) operational-space control, as a TorchRL policy.

    The skill of Peters & Schaal (ICONIP 2007, Sect. 2, Fig. 1): the primitive yields the kinematic task-space
    reference of the constraint ``J q'' = x''_ref + Kd (x'_ref - x') + Kp (x_ref - x) - J' q'`` and the controller
    turns it into torques (:class:`~mpskills.control.OperationalSpaceController`'s point-wise optimal law, or a
    :class:`~mpskills.control.LearnedOSC`). The primitive is a position ``DMP`` (``n_dofs = 3``; the controller's
    task ``"position"``) or a ``PoseDMP`` (task ``"pose"``), rolled out once per episode from the measured
    end-effector pose when ``start_from_state``. Exploration, ``"theta"``, ``"coupling"`` (``[N, 3]`` position,
    ``[N, 6]`` pose: the primitive's coupling term), ``dynamics`` and the generator are exactly ``DMPPolicy``'s
    (the same code path); ``"x_ref"`` ``[N, 3]`` (and ``"quat_ref"`` ``[N, 4]``, pose) is the reference written at
    each step. ``posture``, a joint path ``(q_p, q'_p, q''_p)`` ``[T, n_dofs]`` each (e.g. a ``Trajectory`` of a
    joint-space demonstration), makes sample ``k`` (the last one after its end) the null-space posture reference of
    step ``k``: ``q''_0 = q''_p + kp_null (q_p - q) + kd_null (q'_p - q')``; it needs a controller whose task has
    ``null_space="posture"`` (a ``LearnedOSC`` made with ``posture_input=True``).

    Args:
        primitive: a 3-DoF ``mpskills.primitives.DMP`` or a ``PoseDMP``, no batch shape.
        controller: ``OperationalSpaceController`` or ``LearnedOSC`` on the task of the primitive.
        dt, horizon, search, coupling_std, parameters, start_from_state, generator, dynamics: as ``DMPPolicy``
            (``dynamics="sim"`` needs an analytical controller: the learned one takes no model inputs).
        posture: the joint path ``(q_p, q'_p, q''_p)`` of the null-space posture, or None (the controller's own
            ``q_rest``).
    """

    def __init__(self, primitive, controller, dt: float, horizon: int, *, search=None, coupling_std=None,
                 parameters=None, start_from_state: bool = True, generator: torch.Generator | None = None,
                 dynamics: str = "robot", posture=None):
        task = _task_of(controller)
        pose = task.task == "pose"
        if not (isinstance(primitive, PoseDMP) if pose else isinstance(primitive, DMP) and primitive.n_dofs == 3):
            raise ValueError(f"primitive: a {task.task} task needs a {'PoseDMP' if pose else '3-DoF position DMP'}, "
                             f"got {type(primitive).__name__}")
        if task.axes != tuple(range(6 if pose else 3)):
            raise ValueError(f"controller: the primitive gives every task row, the controller selects {task.axes}")
        if posture is not None:
            if task.null_space != "posture" or not (controller is task or controller.posture_input):
                raise ValueError("posture: needs a controller with null_space='posture' (a LearnedOSC: posture_input=True)")
            shapes = {tuple(torch.as_tensor(p).shape) for p in posture}
            if len(posture) != 3 or len(shapes) != 1 or len(shapes.pop()) != 2 or posture[0].shape[-1] != task.robot.n_dofs:
                raise ValueError(f"posture: expected a joint path (q, q', q'') of [T, {task.robot.n_dofs}] each")
        super().__init__(primitive, _TaskExecutor(controller, pose, posture), dt, horizon, search=search,
                         coupling_std=coupling_std, parameters=parameters, start_from_state=start_from_state,
                         generator=generator, dynamics=dynamics)
