"""Analytical point-wise optimal operational-space control (Peters & Schaal 2007/2008)."""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor, nn
from pytorch_kinematics.transforms import matrix_to_quaternion, quaternion_to_axis_angle

_METRICS = ("inertia", "inertia_sq", "identity")
_TASKS = {"position": 3, "pose": 6}
_SCALAR_GAINS = ("kp_null", "kd_null", "singular_threshold")


class TaskKinematics(NamedTuple):
    """End-effector quantities of the selected task rows at one state.

    Shapes: ``pos`` ``[*batch, 3]``, ``rot`` ``[*batch, 3, 3]``, ``xd`` ``[*batch, k]`` (= J q'),
    ``J`` ``[*batch, k, n_dofs]``, ``dJqd`` ``[*batch, k]`` (= J' q'), k the number of task rows.
    """

    pos: Tensor
    rot: Tensor
    xd: Tensor
    J: Tensor
    dJqd: Tensor


def _gain(value, k: int, name: str) -> Tensor:
    """A task-space gain as a ``[k]`` vector from a scalar or a length-k sequence."""
    gain = torch.as_tensor(value, dtype=torch.float64)
    if gain.ndim == 0:
        gain = gain.expand(k).clone()
    if gain.shape != (k,) or not torch.isfinite(gain).all() or (gain < 0).any():
        raise ValueError(f"{name}: expected a non-negative scalar or {k} values, got {value!r}")
    return gain


def _selectively_damped_pinv_apply(A: Tensor, c: Tensor, threshold: float) -> Tensor:
    """``A^+ c`` through the SVD of ``A``, damped only in directions whose singular value is small.

    With ``A = U diag(s) V^T`` the inverse singular values are ``s / (s^2 + lambda(s)^2)`` where
    ``lambda(s)^2 = eps^2 (1 - (s / eps)^2)`` for ``s < eps`` and 0 otherwise, ``eps = threshold * s_max``
    (selective damped least squares, Chiaverini 1997): exact away from singularities, bounded gain
    ``<= 1 / (2 eps)`` near them, and exactly zero for a structurally zero row.

    Shapes: ``A`` ``[*batch, k, n]``, ``c`` ``[*batch, k]`` -> ``[*batch, n]``.
    """
    U, s, Vh = torch.linalg.svd(A, full_matrices=False)
    eps = threshold * s.amax(dim=-1, keepdim=True)
    damping_sq = (eps.square() - s.square()).clamp_min(0.0)
    s_inv = s / (s.square() + damping_sq).clamp_min(torch.finfo(s.dtype).tiny)
    return (Vh.mT @ (s_inv * (U.mT @ c.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)


def rotation_error(rot_ref: Tensor, rot: Tensor) -> Tensor:
    """Orientation error as the rotation vector of ``R_ref R^T`` (world frame, radians).

    ``e_o = log(R_ref R^T)^vee``: the axis times the angle (in [0, pi]) of the rotation taking the current
    end-effector frame onto the reference one, expressed in the world frame, so that ``e_o' = w_ref - w``
    to first order. Shapes: ``[*batch, 3, 3]`` each -> ``[*batch, 3]``.
    """
    quaternion = matrix_to_quaternion(rot_ref @ rot.mT)  # (w, x, y, z)
    quaternion = torch.where(quaternion[..., :1] < 0, -quaternion, quaternion)  # w >= 0: angle in [0, pi]
    return quaternion_to_axis_angle(quaternion)


class OperationalSpaceController(nn.Module):
    """Point-wise optimal operational-space controller of Peters & Schaal (ICONIP 2007, Auton. Robots 2008).

    For the rigid-body system ``M(q) q'' = u + F(q, q')`` (``F = -h - D q'``; MuJoCo's ``qfrc_passive - qfrc_bias``)
    and the task constraint ``J q'' = b`` with the commanded task acceleration
    ``b = x''_ref + Kd (x'_ref - x') + Kp (x_ref - x) - J' q'``, the command minimising ``(u - u0)^T N (u - u0)``
    among all commands that meet the task is

        ``u = u0 + N^-1/2 (J M^-1 N^-1/2)^+ (b - J M^-1 (u0 + F))``

    which for ``u0 = 0`` is the paper's law ``u = N^-1/2 (J M^-1 N^-1/2)^+ (b - J M^-1 F)``. ``N = M^-1``
    (``metric="inertia"``) gives Khatib's controller ``u = J^T Lambda (b - J M^-1 F)``, ``Lambda = (J M^-1 J^T)^-1``;
    ``N = M^-2`` (``"inertia_sq"``) and ``N = I`` (``"identity"``) are the paper's other examples; a callable
    ``N(q) -> [*batch, n, n]`` (symmetric positive definite) gives any other metric. The task rows are met in every
    metric, but only ``N = M^-1`` leaves the self-motion dynamically decoupled: with ``N = I`` the null-space torque
    (posture term included) is the smallest, not the one that realises ``q''_0``, and on light distal links the
    self-motion can diverge (figure 8 with the posture term: arm7 6.2 mm RMS against 0.27 mm with ``N = M^-1``;
    tests/data/arm7_custom.urdf diverges within 0.35 s, at a 10 or a 2 ms control period). ``N^-1/2`` is taken as the
    Cholesky factor ``L`` of ``N^-1`` (``L L^T = N^-1``): the law is invariant to the choice of square root.

    Null space: ``"posture"`` (the default) sets ``u0 = M q''_0 - F - D q' = M q''_0 + h`` with the joint-space
    posture PD acceleration ``q''_0 = kp_null (q_rest - q) - kd_null q'`` (``q_rest`` by default the middle of each
    joint's limits, 0 for an unlimited one; or toward a moving posture reference passed per call: see
    :meth:`null_space_acceleration`), projected into the null space of the task in the metric N; a callable
    ``(q, q') -> q''_0`` gives any other null-space acceleration; ``None`` is the paper's law (``u0 = 0``: the
    self-motion of a redundant arm is then uncontrolled and gravity acts in it, so the arm drifts until the task
    suffers: the figure 8 on arm7 is tracked to 14-39 mm RMS over 1-6 s, against 0.2-0.3 mm with the posture term).
    ``u0`` compensates the bias forces ``h`` but leaves the joints' viscous damping ``D q'`` (``robot.joint_damping``)
    acting in the null space: cancelling it would be a positive velocity feedback of gain ``D``, and on a light link
    (arm7's last joint: ``D / M_77`` ~ 200/s) that loop, held over a 10 ms command, is stable only when ``D`` is
    cancelled exactly, which a learned controller cannot do (it drifted off the figure 8 within 0.2 s). The task rows
    are met exactly either way.

    Task: ``"position"`` (rows ``x, y, z`` of the end-effector origin) or ``"pose"`` (position and orientation,
    ``x'`` = (v, w), orientation error the rotation vector of ``R_ref R^T``, see :func:`rotation_error`);
    ``axes`` selects task rows (e.g. ``(0, 2)`` for a planar arm moving in x-z, whose y row is identically zero).

    Pseudo-inverse: through the SVD of ``J M^-1 N^-1/2`` itself (never of a squared product), selectively damped
    below ``singular_threshold * sigma_max`` (see :func:`_selectively_damped_pinv_apply`); exact elsewhere. The
    inertias of all links enter ``J M^-1 N^-1/2``, so its condition number is large even at regular states
    (arm7, pose task: ~1e3 typical with ``N = M^-1``, ~1e5 with ``N = I``, from the light wrist); the default
    threshold 1e-6 damps only close to a kinematic singularity, where the command stays finite and is clipped.
    Torques are clipped to ``robot.effort_limits`` when ``clip_torques`` (the clipped command no longer meets the
    task exactly). The model ``M``, ``h`` is either passed in (``mass_matrix``, ``bias_forces``: e.g. the simulator's, see
    :mod:`mpskills.control`) or computed by the robot's torch dynamics, and then the command is differentiable in
    ``q, q'`` and the references.

    State: the gains ``kp, kd`` ``[k]``, ``q_rest`` and ``effort_limits`` ``[n_dofs]`` are buffers, the scalars
    ``kp_null, kd_null, singular_threshold`` plain attributes kept as the module's extra state, so ``state_dict()``
    holds every gain and ``load_state_dict`` restores them.

    Shapes: ``q, qd`` ``[*batch, n_dofs]``; position task ``x_ref, xd_ref, xdd_ref`` ``[*batch, 3]``; pose task
    ``x_ref`` ``[*batch, 3]``, ``rot_ref`` ``[*batch, 3, 3]``, ``xd_ref, xdd_ref`` ``[*batch, 6]``; ``mass_matrix``
    ``[*batch, n, n]``, ``bias_forces`` ``[*batch, n]``; output ``[*batch, n_dofs]`` torques in the dtype and on the
    device of ``q`` (references and model inputs are cast to them).
    Example (the commanded task acceleration is met: check through the robot's forward dynamics)::

        >>> import torch
        >>> from mpskills.robots import Robot
        >>> robot = Robot.load("arm7")
        >>> osc = OperationalSpaceController(robot, "inertia", "position", clip_torques=False)
        >>> q = torch.full((2, 7), 0.3, dtype=torch.float64); qd = torch.zeros(2, 7, dtype=torch.float64)
        >>> x_ref = robot.forward_kinematics(q)[0] + 0.01
        >>> u = osc(q, qd, x_ref, torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64))
        >>> u.shape
        torch.Size([2, 7])
    """

    model_inputs = ("mass_matrix", "bias_forces")

    def __init__(
        self,
        robot,
        metric: str | Callable[[Tensor], Tensor] = "inertia",
        task: str = "position",
        kp=400.0,
        kd=None,
        *,
        axes: Sequence[int] | None = None,
        null_space: str | Callable[[Tensor, Tensor], Tensor] | None = "posture",
        q_rest: Tensor | None = None,
        kp_null: float = 25.0,
        kd_null: float = 10.0,
        clip_torques: bool = True,
        singular_threshold: float = 1e-6,
    ):
        super().__init__()
        if not (callable(metric) or metric in _METRICS):
            raise ValueError(f"metric: expected one of {_METRICS} or a callable N(q), got {metric!r}")
        if task not in _TASKS:
            raise ValueError(f"task: expected one of {tuple(_TASKS)}, got {task!r}")
        if not (null_space is None or callable(null_space) or null_space == "posture"):
            raise ValueError(f"null_space: expected None, 'posture' or a callable (q, qd) -> qdd0, got {null_space!r}")
        rows = tuple(range(_TASKS[task])) if axes is None else tuple(int(a) for a in axes)
        if not rows or len(set(rows)) != len(rows) or not all(0 <= a < _TASKS[task] for a in rows):
            raise ValueError(f"axes: expected distinct task rows in [0, {_TASKS[task]}), got {axes!r}")
        self.robot = robot
        self.metric = metric
        self.task = task
        self.null_space = null_space
        self.clip_torques = clip_torques
        self.set_extra_state(dict(kp_null=kp_null, kd_null=kd_null, singular_threshold=singular_threshold))
        self.axes = rows
        k = len(rows)
        kp = _gain(kp, k, "kp")
        self.register_buffer("kp", kp)
        self.register_buffer("kd", 2.0 * kp.sqrt() if kd is None else _gain(kd, k, "kd"))
        limits = torch.as_tensor(robot.joint_limits, dtype=torch.float64)
        if q_rest is None:  # mid-range; 0 for an unlimited (continuous) joint, whose mean of -inf and inf is NaN
            q_rest = torch.where(limits.isfinite().all(dim=-1), limits.mean(dim=-1), 0.0)
        q_rest = torch.as_tensor(q_rest, dtype=torch.float64)
        if q_rest.shape != (robot.n_dofs,) or not torch.isfinite(q_rest).all():
            raise ValueError(f"q_rest: expected a finite configuration of shape ({robot.n_dofs},), got {q_rest!r}")
        self.register_buffer("q_rest", q_rest)
        self.register_buffer("effort_limits", torch.as_tensor(robot.effort_limits, dtype=torch.float64))

    def get_extra_state(self) -> dict:
        """The scalar gains, which ``state_dict()`` carries beside the buffers ``kp, kd, q_rest, effort_limits``:
        ``{"kp_null": float, "kd_null": float, "singular_threshold": float}`` (plain attributes of the module)."""
        return {name: getattr(self, name) for name in _SCALAR_GAINS}

    def set_extra_state(self, state: dict) -> None:
        """Set the scalar gains of :meth:`get_extra_state` (``load_state_dict``); ValueError naming a bad one."""
        if not isinstance(state, dict) or set(state) != set(_SCALAR_GAINS):
            raise ValueError(f"state: expected the scalar gains {_SCALAR_GAINS}, got {state!r}")
        values = {name: float(value) for name, value in state.items()}
        for name in ("kp_null", "kd_null"):
            if not 0.0 <= values[name] < float("inf"):
                raise ValueError(f"{name}: expected a finite value >= 0, got {state[name]!r}")
        if not 0.0 <= values["singular_threshold"] < 1.0:
            raise ValueError(f"singular_threshold: expected a value in [0, 1), got {state['singular_threshold']!r}")
        for name, value in values.items():
            setattr(self, name, value)

    @property
    def n_task(self) -> int:
        """Number of task rows k."""
        return len(self.axes)

    def _check_state(self, q: Tensor, qd: Tensor) -> None:
        n = self.robot.n_dofs
        if q.shape[-1:] != (n,) or qd.shape != q.shape:
            raise ValueError(f"q, qd: expected matching shapes [*batch, {n}], got {tuple(q.shape)}, {tuple(qd.shape)}")

    def kinematics(self, q: Tensor, qd: Tensor) -> TaskKinematics:
        """End-effector pose, task velocity ``x' = J q'``, task Jacobian ``J`` and ``J' q'`` of the selected rows.

        Shapes: ``q, qd`` ``[*batch, n_dofs]`` -> :class:`TaskKinematics`.
        """
        self._check_state(q, qd)
        pos, rot = self.robot.forward_kinematics(q)
        rows = list(self.axes)  # rows of the 6-vector (v, w): position rows 0-2 come first in both tasks
        J, dJqd = self.robot.jacobian_and_dot_qdot(q, qd)
        J, dJqd = J[..., rows, :], dJqd[..., rows]
        return TaskKinematics(pos, rot, (J @ qd.unsqueeze(-1)).squeeze(-1), J, dJqd)

    def _task_error(self, kin: TaskKinematics, x_ref: Tensor, rot_ref: Tensor | None) -> Tensor:
        """``x_ref - x`` of the selected rows (rotation-vector orientation error for a pose task)."""
        if x_ref.shape != kin.pos.shape:
            raise ValueError(f"x_ref: expected shape {tuple(kin.pos.shape)}, got {tuple(x_ref.shape)}")
        error = x_ref.to(kin.pos) - kin.pos  # references in the state's dtype and device, as the command
        if self.task == "pose":
            if rot_ref is None or rot_ref.shape != kin.rot.shape:
                raise ValueError(f"rot_ref: a pose task needs a reference rotation of shape {tuple(kin.rot.shape)}")
            error = torch.cat([error, rotation_error(rot_ref.to(kin.rot), kin.rot)], dim=-1)
        return error[..., list(self.axes)]

    def desired_acceleration(
        self, kin: TaskKinematics, x_ref: Tensor, xd_ref: Tensor, xdd_ref: Tensor, rot_ref: Tensor | None = None
    ) -> Tensor:
        """Commanded task acceleration ``x''_cmd = x''_ref + Kd (x'_ref - x') + Kp (x_ref - x)``.

        The constraint of the point-wise optimal law is then ``J q'' = b`` with ``b = x''_cmd - J' q'``.
        Shapes: references as in the class docstring -> ``[*batch, k]``.
        """
        width = _TASKS[self.task]
        if xd_ref.shape[-1:] != (width,) or xdd_ref.shape != xd_ref.shape:
            raise ValueError(f"xd_ref, xdd_ref: expected matching shapes [*batch, {width}] for a {self.task} task, "
                             f"got {tuple(xd_ref.shape)}, {tuple(xdd_ref.shape)}")
        rows = list(self.axes)
        kp, kd = self.kp.to(kin.xd), self.kd.to(kin.xd)
        xd_ref, xdd_ref = xd_ref.to(kin.xd), xdd_ref.to(kin.xd)
        return xdd_ref[..., rows] + kd * (xd_ref[..., rows] - kin.xd) + kp * self._task_error(kin, x_ref, rot_ref)

    def inverse_metric_root(self, q: Tensor, M: Tensor) -> Tensor:
        """Lower-triangular ``L`` with ``L L^T = N^-1``, the ``N^-1/2`` of the law. Shapes: ``[*batch, n, n]``."""
        if self.metric == "inertia":
            return torch.linalg.cholesky(M)
        if self.metric == "inertia_sq":
            return torch.linalg.cholesky(M @ M)
        if self.metric == "identity":
            return torch.eye(M.shape[-1], dtype=M.dtype, device=M.device).expand_as(M)
        N = self.metric(q)
        if N.shape != M.shape:
            raise ValueError(f"metric: the callable must return N(q) of shape {tuple(M.shape)}, got {tuple(N.shape)}")
        return torch.linalg.cholesky(torch.cholesky_inverse(torch.linalg.cholesky(N)))

    def metric_norm(self, q: Tensor, M: Tensor, u: Tensor) -> Tensor:
        """``u^T N(q) u`` of torques ``u``. Shapes: ``q, u`` ``[*batch, n]``, ``M`` ``[*batch, n, n]`` -> ``[*batch]``."""
        L = self.inverse_metric_root(q, M)
        return torch.linalg.solve_triangular(L, u.unsqueeze(-1), upper=False).squeeze(-1).square().sum(-1)

    def dynamics(self, q: Tensor, qd: Tensor, mass_matrix: Tensor | None = None,
                 bias_forces: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``M(q)`` and ``F(q, q') = -h(q, q') - D q'`` from the model inputs where given, else the robot's torch dynamics.

        ``mass_matrix`` ``M`` and ``bias_forces`` ``h`` (MuJoCo's ``qfrc_bias``, e.g. the observations of an env made
        with ``dynamics_observations=True``) are taken together; ``D = diag(robot.joint_damping)`` is the URDF's viscous
        joint damping, which MuJoCo applies as ``qfrc_passive``, so ``F`` equals MuJoCo's ``qfrc_passive - qfrc_bias``.
        """
        n = self.robot.n_dofs
        if (mass_matrix is None) != (bias_forces is None):
            raise ValueError("mass_matrix, bias_forces: pass both model inputs or neither")
        if mass_matrix is None:
            mass_matrix, bias_forces = self.robot.mass_matrix_and_bias_forces(q, qd)
        if mass_matrix.shape != q.shape + (n,) or bias_forces.shape != q.shape:
            raise ValueError(f"mass_matrix, bias_forces: expected shapes {tuple(q.shape) + (n,)} and {tuple(q.shape)}, "
                             f"got {tuple(mass_matrix.shape)}, {tuple(bias_forces.shape)}")
        F = -bias_forces.to(q) - self.robot.joint_damping.to(qd) * qd
        return mass_matrix.to(q), F

    def null_space_acceleration(self, q: Tensor, qd: Tensor, posture=None) -> Tensor | None:
        """The null-space acceleration ``q''_0`` ``[*batch, n]``, None without a null-space term.

        ``null_space="posture"``: ``q''_0 = q''_p + kp_null (q_p - q) + kd_null (q'_p - q')`` toward the posture
        reference ``posture = (q_p, q'_p, q''_p)`` ``[*batch, n]`` each (a joint path sampled at the current step,
        e.g. a joint-space demonstration), by default the fixed ``(q_rest, 0, 0)``; a callable: ``null_space(q, q')``.
        """
        if self.null_space is None:
            return None
        if self.null_space != "posture":
            return self.null_space(q, qd)
        if posture is None:
            return self.kp_null * (self.q_rest.to(q) - q) - self.kd_null * qd
        q_p, qd_p, qdd_p = (x.to(q) for x in posture)
        return qdd_p + self.kp_null * (q_p - q) + self.kd_null * (qd_p - qd)

    def null_space_torque(self, q: Tensor, qd: Tensor, M: Tensor, F: Tensor, posture=None) -> Tensor | None:
        """``u0 = M q''_0 - F - D q'`` of the null-space acceleration ``q''_0``, the joint damping ``D q'`` left acting.

        ``posture``: see :meth:`null_space_acceleration`. None without a null-space term.
        Shapes: ``q, qd, F`` ``[*batch, n]``, ``M`` ``[*batch, n, n]`` -> ``[*batch, n]``.
        """
        qdd0 = self.null_space_acceleration(q, qd, posture)
        if qdd0 is None:
            return None
        return (M @ qdd0.unsqueeze(-1)).squeeze(-1) - F - self.robot.joint_damping.to(qd) * qd

    def optimal_command(self, q: Tensor, J: Tensor, b: Tensor, M: Tensor, F: Tensor, u0: Tensor | None = None) -> Tensor:
        """The point-wise optimal law ``u = u0 + N^-1/2 (J M^-1 N^-1/2)^+ (b - J M^-1 (u0 + F))``, unclipped.

        Shapes: ``q`` ``[*batch, n]``, ``J`` ``[*batch, k, n]``, ``b`` ``[*batch, k]``, ``M`` ``[*batch, n, n]``,
        ``F, u0`` ``[*batch, n]`` -> ``[*batch, n]``.
        """
        Minv_JT = torch.cholesky_solve(J.mT, torch.linalg.cholesky(M))  # M^-1 J^T
        L = self.inverse_metric_root(q, M)
        A = Minv_JT.mT @ L  # J M^-1 N^-1/2
        drive = F if u0 is None else u0 + F
        c = b - (Minv_JT.mT @ drive.unsqueeze(-1)).squeeze(-1)
        u = (L @ _selectively_damped_pinv_apply(A, c, self.singular_threshold).unsqueeze(-1)).squeeze(-1)
        return u if u0 is None else u0 + u

    def forward(
        self,
        q: Tensor,
        qd: Tensor,
        x_ref: Tensor,
        xd_ref: Tensor,
        xdd_ref: Tensor,
        rot_ref: Tensor | None = None,
        mass_matrix: Tensor | None = None,
        bias_forces: Tensor | None = None,
        posture: tuple[Tensor, Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Joint torques ``u`` tracking the reference (clipped to the effort limits if ``clip_torques``).

        ``mass_matrix``, ``bias_forces``: the model inputs (see :meth:`dynamics`); ``posture``: the null-space posture
        reference ``(q_p, q'_p, q''_p)`` of this call (see :meth:`null_space_acceleration`). Shapes: see the class
        docstring; output ``[*batch, n_dofs]``.
        """
        if posture is not None and self.null_space != "posture":
            raise ValueError(f"posture: a posture reference needs null_space='posture', got {self.null_space!r}")
        kin = self.kinematics(q, qd)
        b = self.desired_acceleration(kin, x_ref, xd_ref, xdd_ref, rot_ref) - kin.dJqd
        M, F = self.dynamics(q, qd, mass_matrix, bias_forces)
        u = self.optimal_command(q, kin.J, b, M, F, self.null_space_torque(q, qd, M, F, posture))
        return self.clip(u)

    def clip(self, u: Tensor) -> Tensor:
        """Torques clipped to ``[-effort_limits, effort_limits]`` when ``clip_torques``, else unchanged."""
        if not self.clip_torques:
            return u
        limit = self.effort_limits.to(u)
        return torch.maximum(torch.minimum(u, limit), -limit)
