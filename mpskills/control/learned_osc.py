"""Operational-space control learned by immediate-reward reward-weighted regression (Peters & Schaal 2007/2008)."""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch
from torch import Tensor, nn

from mpskills.control.osc import OperationalSpaceController
from mpskills.learning import effective_sample_size, reward_weights, temperature_for_ess, weighted_least_squares

# numerical ridge of the global fit (weights sum to one): it only keeps the normal equations solvable
_GLOBAL_RIDGE = 1e-9


class MujocoForwardDynamics:
    """One-step forward dynamics ``q'' = M^-1 (u + qfrc_passive - qfrc_bias + qfrc_constraint)`` of many states.

    All states go through one ``mujoco.batch`` forward pass (``qpos, qvel, qfrc_applied`` written, ``qacc`` read);
    the robot's DoFs are addressed by joint name, so the scene may hold more. Shapes: ``q, qd, u`` ``[S, n_dofs]``
    -> ``qacc`` ``[S, n_dofs]`` in ``q``'s dtype and device.
    """

    def __init__(self, robot, model: mujoco.MjModel | None = None, nthread: int = 0):
        self.model = robot.mj_model if model is None else model
        joints = [self.model.joint(name) for name in robot.joint_names]
        self._qadr = np.array([int(j.qposadr[0]) for j in joints])
        self._dof = np.array([int(j.dofadr[0]) for j in joints])
        self.nthread = nthread
        self._batches: dict[int, Batch] = {}

    def _forward(self, q: Tensor, qd: Tensor, u: Tensor) -> Batch:
        if q.ndim != 2 or q.shape != qd.shape or q.shape != u.shape or q.shape[-1] != len(self._dof):
            raise ValueError(f"q, qd, u: expected matching [S, {len(self._dof)}], got "
                             f"{tuple(q.shape)}, {tuple(qd.shape)}, {tuple(u.shape)}")
        n = q.shape[0]
        if n not in self._batches:
            self._batches[n] = Batch(self.model, n, nthread=self.nthread)
            for name in ("qacc", "M", "qfrc_bias"):  # an output is copied out only after calls made once it is bound
                self._batches[n].bind(name)
        batch = self._batches[n]
        qpos, qvel, qfrc = batch.bind("qpos"), batch.bind("qvel"), batch.bind("qfrc_applied")
        qpos[:, self._qadr] = q.detach().cpu().double().numpy()
        qvel[:, self._dof] = qd.detach().cpu().double().numpy()
        qfrc[:, self._dof] = u.detach().cpu().double().numpy()
        batch.forward()
        return batch

    def __call__(self, q: Tensor, qd: Tensor, u: Tensor) -> Tensor:
        return torch.from_numpy(self._forward(q, qd, u).bind("qacc")[:, self._dof].copy()).to(q)

    def mass_matrix_and_bias_forces(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor]:
        """The scene's ``M(q)`` ``[S, n, n]`` and ``h(q, q') = qfrc_bias`` ``[S, n]`` (the robot's block), as ``Robot``'s."""
        batch = self._forward(q, qd, torch.zeros_like(q))
        nv = self.model.nv
        rows = np.repeat(np.arange(nv), self.model.M_rownnz)  # M: lower triangle in CSR order
        full = np.zeros((q.shape[0], nv, nv))
        sparse = batch.bind("M")
        full[:, rows, self.model.M_colind] = sparse
        full[:, self.model.M_colind, rows] = sparse
        M = full[:, self._dof[:, None], self._dof]
        return torch.from_numpy(M).to(q), torch.from_numpy(batch.bind("qfrc_bias")[:, self._dof].copy()).to(q)


class Samples(NamedTuple):
    """One RWR batch: ``S`` states, ``A`` sampled commands each, relabelled with the task accelerations they achieved.

    Shapes: ``q, qd`` ``[S, n]``; ``u`` ``[S, A, n]``; ``xdd`` ``[S, A, k]`` (achieved ``J q'' + J' q'``); ``cost``
    ``[S, A]``; ``qdd0`` ``[S, n]`` or None.
    """

    q: Tensor
    qd: Tensor
    u: Tensor
    xdd: Tensor
    cost: Tensor
    qdd0: Tensor | None = None  # [S, n] null-space accelerations of the states (LearnedOSC(posture_input=True))

    @classmethod
    def concatenate(cls, batches) -> "Samples":
        """The states of several batches in one (a fit on the union of their samples). All batches must carry
        ``qdd0`` or none; ``A`` must agree."""
        batches = list(batches)
        if not batches or len({b.qdd0 is None for b in batches}) != 1 or len({b.u.shape[1:] for b in batches}) != 1:
            raise ValueError("batches: expected one or more Samples with the same number of commands per state, "
                             "all with qdd0 or all without")
        return cls(*(None if field[0] is None else torch.cat(field) for field in zip(*batches)))


def kmeans(points: Tensor, k: int, iterations: int = 25, generator: torch.Generator | None = None) -> Tensor:
    """Lloyd's k-means, batched over points: ``k`` centres ``[k, d]`` of ``points`` ``[N, d]`` (random init)."""
    if points.ndim != 2 or not 1 <= k <= points.shape[0]:
        raise ValueError(f"points, k: expected [N, d] points and 1 <= k <= N, got {tuple(points.shape)} and {k}")
    centres = points[torch.randperm(points.shape[0], generator=generator)[:k].to(points.device)]
    for _ in range(iterations):
        assign = torch.cdist(points, centres).argmin(-1)
        one_hot = nn.functional.one_hot(assign, k).to(points)
        count = one_hot.sum(0)
        moved = one_hot.mT @ points / count.clamp_min(1).unsqueeze(-1)
        centres = torch.where(count.unsqueeze(-1) > 0, moved, centres)
    return centres


class LearnedOSC(nn.Module):
    """Operational-space controller learned by immediate-reward RWR (Peters & Schaal, ICML 2007; IJRR 2008).

    Policy: ``u ~ N(mu(s), Sigma(q))`` with ``s = (q, q', x''_cmd)``, a blend of local linear models
    ``mu(s) = sum_k a_k(q) theta_k^T phi(s) / sum_k a_k(q)`` over Gaussian receptive fields in joint space,
    ``a_k(q) = exp(-||q - c_k||^2 / (2 h^2))``. The features
    ``phi(s) = [1, dq, vech(dq dq^T), q', vech(q' q'^T), x'', x'' (x) dq]`` (``dq = q - q_c``, ``q_c`` the mean centre)
    make each local model linear in its parameters and able to hold the exact law
    ``u = K(q) (x'' - J' q') + k(q, q')`` to first order in ``dq`` for ``K`` and second order for the gravity part
    of ``k`` (``J' q'`` and the Coriolis forces are quadratic in ``q'``).

    Learning as immediate-reward RL: at ``S`` states, ``A`` commands are sampled from the policy around the desired
    ``x''_cmd``, and MuJoCo's one-step forward dynamics gives each one's ``q''``. Each sample is relabelled with the
    task acceleration it achieved, ``x'' = J q'' + J' q'`` (direct inverse modelling), so it solves its own task
    exactly and the immediate reward ``r = exp(-cost / T)`` ranks the commands by the cost
    ``(u - u0)^T N (u - u0)`` of the analytical controller's metric ``N`` and null-space torque ``u0`` (the task
    term of the cost vanishes on relabelled samples). With Gaussian exploration the reward-weighted fit of ``u`` on
    the achieved ``x''`` is ``argmin (u - mu)^T Sigma^-1 (u - mu) + (u - u0)^T N (u - u0) / T`` among the commands
    achieving ``x''``, whose fixed point ``mu = u*`` is the point-wise optimal law
    ``u* = u0 + N^-1/2 (J M^-1 N^-1/2)^+ (b - J M^-1 (u0 + F))`` (``N (u* - u0)`` is orthogonal to the null space of
    ``J M^-1``). Near a singularity the task's selective damping (``singular_threshold``) is learned too: the label
    is the task acceleration for which the damped law commands the sample's task part (:meth:`damped_labels`), so the
    fixed point is the damped law the analytical controller executes, not the exact inverse with its ``1 / s`` gains.
    The temperature ``T``
    adapts per state so that its ``A`` commands keep an effective sample size of ``ess_fraction * A``
    (``mpskills.learning.temperature_for_ess``). ``Sigma_k`` is the reward- and field-weighted covariance of the
    residuals (plus ``min_std^2 I``): the achieved task acceleration explains the task-space part of a command, so
    the residuals, and with them the exploration, concentrate in the task's null space, where the reward
    discriminates. Before the first fit ``Sigma_k = diag(init_std^2)``; by default the exploration is isotropic in the
    reward's metric, ``Sigma_k = s_k^2 N(c_k)^-1`` (``N^-1 = M`` for Khatib's), with ``s_k`` the largest scale at which no
    joint's std exceeds a quarter of its effort limit (a robot with a joint without effort limit needs ``init_std``).
    The reward moves the mean in a direction only as far as the exploration there is large against the temperature,
    which the most explored direction of the metric sets: a diagonal ``0.25 * robot.effort_limits`` explores a light
    wrist of large effort limit hundreds of times more, in the metric, than the heavy joints that hold the arm up
    (heavy7 of benchmarks/controller_defaults.py: a 400x spread of ``Sigma^1/2 N Sigma^1/2``, 61 % command error after
    the first fit and the arm still falling after 40; with this default 21 %, and the figure 8 tracked from the sixth
    fit on, but for one fall at the tenth).

    Consistency of the local models: the set of commands that achieve a task acceleration is affine (convex) at a
    state, but inverse solutions of different states do not average into a solution, so the global problem is not
    convex. Here the local problems are made unique and kept consistent by (1) the metric term of the reward, which
    selects one command per state, the same that neighbouring models see; (2) soft, overlapping receptive-field
    weights (``overlap`` sets ``h`` relative to the spacing of the centres), so neighbours fit largely the same
    samples; (3) one shared feature map and a ridge prior ``ridge ||theta_k - theta_g||^2`` toward the global
    reward-weighted fit ``theta_g`` of all samples, so a field with few samples falls back to the shared solution.

    Moving posture (``posture_input=True``): the null-space acceleration ``q''_0`` of a posture reference passed per
    call (``OperationalSpaceController.null_space_acceleration``) joins the state, ``s = (q, q', x''_cmd, q''_0)``, and
    the features (``phi(s) = [..., q''_0]``): the exact law is affine in ``u0 = M q''_0 + h``, so each local model
    holds its ``q''_0`` part to zeroth order in ``dq``.

    Only the inverse dynamics is learned: the task kinematics (``x``, ``x'``, and ``J``, ``J' q'`` to relabel
    samples) and the feedback ``x''_cmd = x''_ref + Kd (x'_ref - x') + Kp (x_ref - x)`` come from ``task``, and the
    reward uses the metric and null-space torque the analytical controller would use (computed from the model
    ``M``, ``h`` of the scene the samples are simulated in, ``MujocoForwardDynamics.mass_matrix_and_bias_forces``: the
    learner's critic, never its commands; the default initial exploration takes the same metric's shape, from the
    robot's torch model at the centres).

    Shapes: ``centres`` ``[K, n_dofs]``; ``theta`` ``[K, P, n_dofs]``; ``covariance`` ``[K, n_dofs, n_dofs]``; states
    ``[*batch, n_dofs]``, task accelerations ``[*batch, k]``.
    """

    def __init__(
        self,
        task: OperationalSpaceController,
        centres: Tensor,
        *,
        overlap: float = 1.0,
        init_std: Tensor | float | None = None,
        min_std: float = 1e-4,
        ridge: float = 1e-4,
        ess_fraction: float = 0.3,
        posture_input: bool = False,
    ):
        super().__init__()
        n = task.robot.n_dofs
        centres = torch.as_tensor(centres, dtype=torch.float64)
        if centres.ndim != 2 or centres.shape[-1] != n or not torch.isfinite(centres).all():
            raise ValueError(f"centres: expected finite [K, {n}] joint configurations, got {tuple(centres.shape)}")
        if overlap <= 0 or min_std <= 0 or ridge < 0 or not 0 < ess_fraction < 1:
            raise ValueError(f"overlap, min_std > 0, ridge >= 0, 0 < ess_fraction < 1 expected, got "
                             f"{overlap}, {min_std}, {ridge}, {ess_fraction}")
        if posture_input and task.null_space is None:
            raise ValueError("posture_input: the task has no null-space term (null_space=None)")
        self.task, self.posture_input = task, bool(posture_input)
        self.ridge, self.ess_fraction, self.min_std = ridge, ess_fraction, min_std
        self.register_buffer("centres", centres)
        self.register_buffer("q_centre", centres.mean(0))
        if centres.shape[0] > 1:
            spacing = torch.cdist(centres, centres).fill_diagonal_(float("inf")).amin(-1).median()
        else:
            spacing = torch.tensor(1.0, dtype=torch.float64)
        self.register_buffer("bandwidth", overlap * spacing)
        if init_std is None:
            covariance = self._metric_exploration(torch.as_tensor(task.robot.effort_limits, dtype=torch.float64))
        else:
            std = torch.as_tensor(init_std, dtype=torch.float64)
            if std.shape not in ((), (n,)) or not (torch.isfinite(std).all() and (std > 0).all()):
                raise ValueError(f"init_std: expected finite values > 0 (a scalar or [{n}]), got {init_std!r}")
            covariance = torch.diag_embed(std.expand(n).square()).expand(centres.shape[0], n, n).clone()
        self.register_buffer("theta", torch.zeros(centres.shape[0], self.n_features, n, dtype=torch.float64))
        self.register_buffer("covariance", covariance)

    def _metric_exploration(self, effort: Tensor) -> Tensor:
        """The default initial exploration ``Sigma_k = s_k^2 N(c_k)^-1``, ``s_k = min_i 0.25 e_i / sqrt(N(c_k)^-1_ii)``
        (``e`` the effort limits; the robot's torch model at the centres). Infinite where a joint has no effort limit
        (``collect`` then asks for ``init_std``). Shapes: ``effort`` ``[n]`` -> ``[K, n, n]``."""
        if not torch.isfinite(effort).all():
            return torch.full((self.centres.shape[0], effort.shape[0], effort.shape[0]), float("inf"), dtype=torch.float64)
        inverse_metric_root = self.task.inverse_metric_root(self.centres, self.task.robot.mass_matrix(self.centres))
        inverse_metric = inverse_metric_root @ inverse_metric_root.mT
        scale = (0.25 * effort / inverse_metric.diagonal(dim1=-2, dim2=-1).sqrt()).amin(-1)  # [K]
        return scale.square()[:, None, None] * inverse_metric

    @classmethod
    def from_states(cls, task: OperationalSpaceController, q: Tensor, n_models: int,
                    generator: torch.Generator | None = None, **kwargs) -> "LearnedOSC":
        """Receptive fields at the k-means centres of joint configurations ``q`` ``[N, n_dofs]`` (e.g. a task's path)."""
        return cls(task, kmeans(q.detach().to(torch.float64), n_models, generator=generator), **kwargs)

    @property
    def n_features(self) -> int:
        """``P = 1 + 2 n + n (n + 1) + k (1 + n)`` (``+ n`` with ``posture_input``)."""
        n, k = self.task.robot.n_dofs, self.task.n_task
        return 1 + 2 * n + n * (n + 1) + k * (1 + n) + n * self.posture_input

    def _check_qdd0(self, qdd0: Tensor | None) -> None:
        if (qdd0 is not None) != self.posture_input:
            raise ValueError(f"qdd0: expected the null-space acceleration {'' if self.posture_input else 'only '}"
                             f"with posture_input=True (posture_input={self.posture_input})")

    def features(self, q: Tensor, qd: Tensor, xdd: Tensor, qdd0: Tensor | None = None) -> Tensor:
        """``phi(s) = [1, dq, vech(dq dq^T), q', vech(q' q'^T), x'', vec(x'' dq^T)(, q''_0)]``. Shapes: -> ``[*batch, P]``."""
        self._check_qdd0(qdd0)
        n = q.shape[-1]
        rows, cols = torch.triu_indices(n, n, device=q.device)
        dq = q - self.q_centre.to(q)
        outer = (xdd.unsqueeze(-1) * dq.unsqueeze(-2)).flatten(-2)
        posture = [] if qdd0 is None else [qdd0]
        return torch.cat([torch.ones_like(q[..., :1]), dq, dq[..., rows] * dq[..., cols], qd, qd[..., rows] * qd[..., cols],
                          xdd, outer, *posture], dim=-1)

    def activations(self, q: Tensor) -> Tensor:
        """Receptive-field activations ``a_k(q) = exp(-||q - c_k||^2 / (2 h^2))``. Shapes: -> ``[*batch, K]``."""
        distance_sq = (q.unsqueeze(-2) - self.centres.to(q)).square().sum(-1)
        return (-0.5 * distance_sq / self.bandwidth.to(q).square()).exp()

    def _blend(self, q: Tensor) -> Tensor:
        """Normalised activations ``a_k / sum_j a_j`` ``[*batch, K]`` (log-sum-exp safe far from every centre)."""
        distance_sq = (q.unsqueeze(-2) - self.centres.to(q)).square().sum(-1)
        return torch.softmax(-0.5 * distance_sq / self.bandwidth.to(q).square(), dim=-1)

    def mean(self, q: Tensor, qd: Tensor, xdd: Tensor, qdd0: Tensor | None = None) -> Tensor:
        """Mean command ``mu(s) = sum_k a_k theta_k^T phi(s) / sum_k a_k``. Shapes: -> ``[*batch, n_dofs]``."""
        theta = torch.einsum("...k,kpn->...pn", self._blend(q), self.theta.to(q))
        return (self.features(q, qd, xdd, qdd0).unsqueeze(-2) @ theta).squeeze(-2)

    def local_means(self, q: Tensor, qd: Tensor, xdd: Tensor, qdd0: Tensor | None = None) -> Tensor:
        """Every local model's command ``theta_k^T phi(s)``. Shapes: -> ``[*batch, K, n_dofs]``."""
        return torch.einsum("...p,kpn->...kn", self.features(q, qd, xdd, qdd0), self.theta.to(q))

    def exploration(self, q: Tensor) -> Tensor:
        """Exploration covariance ``Sigma(q) = sum_k a_k Sigma_k / sum_k a_k``. Shapes: -> ``[*batch, n_dofs, n_dofs]``."""
        return torch.einsum("...k,kij->...ij", self._blend(q), self.covariance.to(q))

    def forward(self, q: Tensor, qd: Tensor, x_ref: Tensor, xd_ref: Tensor, xdd_ref: Tensor,
                rot_ref: Tensor | None = None, posture=None) -> Tensor:
        """Mean command tracking the reference, clipped as the analytical controller clips. -> ``[*batch, n_dofs]``.

        ``posture`` ``(q_p, q'_p, q''_p)``: the posture reference of the task's null space (``posture_input`` only).
        """
        if posture is not None and not self.posture_input:
            raise ValueError("posture: a posture reference needs a LearnedOSC made with posture_input=True")
        kin = self.task.kinematics(q, qd)
        xdd_cmd = self.task.desired_acceleration(kin, x_ref, xd_ref, xdd_ref, rot_ref)
        qdd0 = self.task.null_space_acceleration(q, qd, posture) if self.posture_input else None
        return self.task.clip(self.mean(q, qd, xdd_cmd, qdd0))

    def _null_space_torque(self, q: Tensor, qd: Tensor, M: Tensor, F: Tensor, qdd0: Tensor | None) -> Tensor | None:
        """``u0 = M q''_0 - F - D q'`` of the state's ``qdd0`` (``posture_input``) or the task's own null space."""
        if qdd0 is None:
            return self.task.null_space_torque(q, qd, M, F)
        return (M @ qdd0.unsqueeze(-1)).squeeze(-1) - F - self.task.robot.joint_damping.to(qd) * qd

    def damped_labels(self, q: Tensor, qd: Tensor, xdd: Tensor, qdd0: Tensor | None = None,
                      model=None) -> Tensor:
        """The task accelerations for which the task's damped law would command ``u``'s task part (relabelling).

        With ``A = J M^-1 N^-1/2 = U diag(s) V^T`` and ``c = x'' - J' q' - J M^-1 (u0 + F)`` of an achieved ``x''``,
        the selectively damped law (``OperationalSpaceController``, ``singular_threshold``, ``lambda(s)``) maps a
        commanded ``c'`` to ``N^-1/2 V diag(s / (s^2 + lambda^2)) U^T c'``; it commands the sample's task part for
        ``c' = c + U diag(lambda^2 / s^2) U^T c``. Regressing ``u`` on ``x'' + (c' - c)`` makes the fixed point of the
        reward-weighted fit the damped law instead of the exact inverse, whose gains near a singularity grow as
        ``1 / s``. Unchanged (``lambda = 0``) away from singularities.
        Shapes: ``q, qd`` ``[S, n]``, ``xdd`` ``[S, A, k]`` -> ``[S, A, k]``.
        """
        M, F = self.task.dynamics(q, qd, *(model or ()))
        u0 = self._null_space_torque(q, qd, M, F, qdd0)
        kin = self.task.kinematics(q, qd)
        Minv_JT = torch.cholesky_solve(kin.J.mT, torch.linalg.cholesky(M))  # M^-1 J^T [S, n, k]
        A = Minv_JT.mT @ self.task.inverse_metric_root(q, M)
        U, s, _ = torch.linalg.svd(A, full_matrices=False)
        eps = self.task.singular_threshold * s.amax(-1, keepdim=True)
        # lambda^2 / s^2 (s = 0: no task part to relabel, the bound only keeps it finite)
        ratio = (eps.square() - s.square()).clamp_min(0.0) / s.square().clamp_min(1e-6 * eps.square())
        drive = F if u0 is None else u0 + F
        c = xdd - (kin.dJqd + (Minv_JT.mT @ drive.unsqueeze(-1)).squeeze(-1)).unsqueeze(1)  # [S, A, k]
        return xdd + ((ratio.unsqueeze(1) * (c @ U)) @ U.mT)

    def cost(self, q: Tensor, qd: Tensor, u: Tensor, qdd0: Tensor | None = None, model=None) -> Tensor:
        """Effort cost ``(u - u0)^T N (u - u0)`` of the analytical controller's metric and null-space torque.

        ``u0 = M q''_0 + h`` of the state's null-space acceleration ``qdd0`` (``posture_input``) or the task's own;
        ``model = (mass_matrix, bias_forces)`` of the scene, else the robot's torch dynamics.
        Shapes: ``q, qd`` ``[*batch, n]``, ``u`` ``[*batch, A, n]`` -> ``[*batch, A]``.
        """
        self._check_qdd0(qdd0)
        M, F = self.task.dynamics(q, qd, *(model or ()))
        u0 = self._null_space_torque(q, qd, M, F, qdd0)
        deviation = u if u0 is None else u - u0.unsqueeze(-2)
        expand = (*u.shape[:-1], q.shape[-1])
        return self.task.metric_norm(q.unsqueeze(-2).expand(expand), M.unsqueeze(-3).expand(*expand, q.shape[-1]),
                                     deviation)

    @torch.no_grad()
    def collect(self, q: Tensor, qd: Tensor, xdd_cmd: Tensor, dynamics: MujocoForwardDynamics, n_actions: int,
                generator: torch.Generator | None = None, qdd0: Tensor | None = None) -> Samples:
        """Sample ``A`` commands per state around ``mu(q, q', x''_cmd[, q''_0])``, simulate one step, relabel
        (:meth:`damped_labels`) and cost them (both with the scene's model, ``dynamics.mass_matrix_and_bias_forces``);
        states with a non-finite command, acceleration or cost, or an exploration covariance that is not numerically
        positive definite, are left out, and so are states outside the robot's joint limits, where MuJoCo's limit
        constraint force is part of ``q''`` and the command no longer explains it (a perturbed path near a short
        prismatic range). The samples are data: no autograd graph.

        Shapes: ``q, qd`` ``[S, n]``, ``xdd_cmd`` ``[S, k]``, ``qdd0`` ``[S, n]`` -> :class:`Samples`.
        """
        if not torch.isfinite(self.covariance).all():  # checked here, not at construction: a skill file sets it later
            unlimited = [name for name, e in zip(self.task.robot.joint_names, self.task.robot.effort_limits.tolist())
                         if e == float("inf")]
            raise ValueError(f"init_std: the exploration covariance is not finite (the default is scaled by the effort "
                             f"limits, and there are joints without effort limit {unlimited}); "
                             f"pass init_std, the initial exploration std of the torques")
        S, n = q.shape
        noise = torch.randn(S, n_actions, n, generator=generator, dtype=q.dtype, device=q.device)
        root, failed = torch.linalg.cholesky_ex(self.exploration(q))  # an overflowing covariance fails: dropped below
        noise = (root.unsqueeze(1) @ noise.unsqueeze(-1)).squeeze(-1)
        u = self.mean(q, qd, xdd_cmd, qdd0).unsqueeze(1) + noise
        q_all, qd_all = q.repeat_interleave(n_actions, 0), qd.repeat_interleave(n_actions, 0)
        qdd = dynamics(q_all, qd_all, u.reshape(-1, n)).reshape(S, n_actions, n)
        kin = self.task.kinematics(q, qd)
        xdd = (kin.J.unsqueeze(1) @ qdd.unsqueeze(-1)).squeeze(-1) + kin.dJqd.unsqueeze(1)
        model = dynamics.mass_matrix_and_bias_forces(q, qd)
        cost = self.cost(q, qd, u, qdd0, model)
        xdd = self.damped_labels(q, qd, xdd, qdd0, model)
        # a state whose commands overflow (a model extrapolated far from its data) teaches nothing: dropped
        lower, upper = self.task.robot.joint_limits.to(q).unbind(-1)
        keep = (torch.isfinite(cost).all(-1) & torch.isfinite(xdd).flatten(1).all(-1) & torch.isfinite(u).flatten(1).all(-1)
                & (failed == 0) & ((q >= lower) & (q <= upper)).all(-1))
        return Samples(q[keep], qd[keep], u[keep], xdd[keep], cost[keep], None if qdd0 is None else qdd0[keep])

    @torch.no_grad()
    def fit(self, samples: Samples) -> dict[str, float]:
        """One reward-weighted regression of every local model on relabelled samples (the M-step of RWR).

        ``w_i = exp(-(c_i - min_A c) / T)`` per state; global fit ``theta_g = argmin sum_i w_i ||u_i - theta^T phi_i||^2``;
        local fits ``theta_k = theta_g + argmin_D sum_i w_i a_k(q_i) ||u_i - (theta_g + D)^T phi_i||^2 / Z_k
        + ridge ||D||^2`` (``Z_k`` the field's total weight); ``Sigma_k`` the field-weighted residual covariance.
        Without samples (``S = 0``) the models are kept and ``{"refused": 1.0}`` is returned.
        """
        q, qd, u, xdd, cost, qdd0 = samples
        S, A, n = u.shape
        if S == 0:  # every state was left out by collect: no update
            return {"refused": 1.0}
        temperature = temperature_for_ess(-cost, self.ess_fraction)  # [S, 1]
        weights = (reward_weights(-cost, temperature) / A).reshape(-1)  # [S A]
        phi = self.features(q.repeat_interleave(A, 0), qd.repeat_interleave(A, 0), xdd.reshape(S * A, -1),
                            None if qdd0 is None else qdd0.repeat_interleave(A, 0))
        u = u.reshape(S * A, n)
        theta_g = weighted_least_squares(phi, u, weights / weights.sum(), _GLOBAL_RIDGE)
        field = self.activations(q).repeat_interleave(A, 0).mT * weights  # [K, S A]
        field = field / field.sum(-1, keepdim=True).clamp_min(torch.finfo(field.dtype).tiny)
        residual = u - phi @ theta_g
        delta = weighted_least_squares(phi.expand(field.shape[0], -1, -1), residual.expand(field.shape[0], -1, -1),
                                       field, self.ridge)
        self.theta.copy_(theta_g + delta)
        local_residual = residual - phi @ delta  # [K, S A, n]
        covariance = (local_residual * field.unsqueeze(-1)).mT @ local_residual
        self.covariance.copy_(covariance + self.min_std**2 * torch.eye(n, dtype=u.dtype, device=u.device))
        return {"temperature": float(temperature.mean()), "cost": float(cost.mean()),
                "std": float(self.covariance.diagonal(dim1=-2, dim2=-1).mean().sqrt()),
                "ess_fraction": float(effective_sample_size(weights.reshape(S, A)).mean() / A)}

    def task_error(self, q: Tensor, qd: Tensor, xdd_cmd: Tensor, dynamics: MujocoForwardDynamics,
                   qdd0: Tensor | None = None) -> Tensor:
        """``||J q''(mu) + J' q' - x''_cmd||`` of the mean command at each state, from MuJoCo. Shapes: -> ``[S]``."""
        qdd = dynamics(q, qd, self.mean(q, qd, xdd_cmd, qdd0))
        kin = self.task.kinematics(q, qd)
        return ((kin.J @ qdd.unsqueeze(-1)).squeeze(-1) + kin.dJqd - xdd_cmd).norm(dim=-1)

