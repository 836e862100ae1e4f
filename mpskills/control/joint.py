"""Joint-space tracking controllers: PD plus gravity compensation and computed torque, on a ``Robot``'s torch dynamics."""

from __future__ import annotations

import torch
from torch import nn


def _gain(value, n_dofs: int, name: str) -> torch.Tensor:
    gain = torch.as_tensor(value, dtype=torch.float64)
    if gain.ndim > 1 or (gain.ndim == 1 and gain.shape[0] != n_dofs):
        raise ValueError(f"{name} must be a scalar or [{n_dofs}], got shape {tuple(gain.shape)}")
    if not torch.isfinite(gain).all() or (gain < 0).any():
        raise ValueError(f"{name} must be finite and >= 0, got {gain}")
    return gain.expand(n_dofs).clone()


class _JointController(nn.Module):
    """Shared gains ``K_p, K_d`` ``[n_dofs]`` (buffers: they follow ``.to(dtype/device)``) and the robot.

    ``model_inputs`` names the model quantities a caller may pass instead of the robot's torch model (see
    :mod:`mpskills.control`).
    """

    model_inputs: tuple = ()

    def __init__(self, robot, kp, kd):
        super().__init__()
        self.robot = robot
        self.register_buffer("kp", _gain(kp, robot.n_dofs, "kp"))
        self.register_buffer("kd", _gain(kd, robot.n_dofs, "kd"))

    def _errors(self, q, qd, q_ref, qd_ref):
        for name, x in (("qd", qd), ("q_ref", q_ref), ("qd_ref", qd_ref)):
            if x.shape[-1] != self.robot.n_dofs:
                raise ValueError(f"{name} must have shape [*batch, {self.robot.n_dofs}], got {tuple(x.shape)}")
        # the gains and the references in q's dtype and device (each .to() returns its tensor itself when they match)
        return self.kp.to(q) * (q_ref.to(q) - q) + self.kd.to(q) * (qd_ref.to(q) - qd)


class PDGravityController(_JointController):
    """PD control plus gravity compensation around a joint-space reference.

    ``u = K_p (q_d - q) + K_d (q'_d - q') + g(q)``, ``g(q) = h(q, 0)`` the gravity torques of the robot's
    rigid-body model (``Robot.bias_forces`` at zero velocity); asymptotically stable for a constant
    ``q_d`` with any positive gains (Takegaki & Arimoto 1981). Given ``bias_forces`` (a model's ``h(q, q')``,
    e.g. MuJoCo's ``qfrc_bias``), it compensates that instead: gravity plus the velocity terms.

    Shapes: ``q, qd, q_ref, qd_ref [*batch, n_dofs]`` -> ``u [*batch, n_dofs]`` in q's dtype and on its device
    (references and model inputs are cast to them).
    """

    model_inputs = ("bias_forces",)

    @classmethod
    def from_bandwidth(cls, robot, q, omega: float = 10.0, zeta: float = 1.0) -> "PDGravityController":
        """Gains giving each joint, the others free, natural frequency ``omega`` and the damping ratio ``zeta``.

        ``K_p = omega^2 m``, ``K_d = 2 zeta omega m`` with ``m_i = 1 / (M(q)^-1)_ii``, the inertia joint ``i`` meets
        when the other joints move freely (the diagonal of ``M^-1 K_d`` is ``2 zeta omega``), at the configuration
        ``q`` ``[n_dofs]``. The coupled rates, the eigenvalues of ``M^-1 K_d``, are then at most ``2 zeta omega n``
        (those of the unit-diagonal ``m^1/2 M^-1 m^1/2`` are at most its trace ``n``), so the derivative feedback
        held over a control period ``dt`` stays stable for ``dt 2 zeta omega lambda_max < 2``: at arm7's home
        configuration, ``omega = 10`` and ``dt = 10`` ms, ``0.38``. The inertia with the other joints still,
        ``M_ii``, is up to 8 times larger on arm7; gains from it put that rate at 2.96 there, and the command
        chattered at the effort limits (``tests/test_controller_defaults.py``). The joint's own viscous damping ``D``
        (``robot.joint_damping``, which MuJoCo applies) adds ``D_i / (2 omega m_i)`` to the ratio: at arm7's home
        configuration and ``omega = 10`` it is 0.03-0.4 on the first four joints, 0.7 on joints 5-6 and ~10 on the
        light last joint.
        """
        if omega <= 0 or zeta < 0:
            raise ValueError(f"omega must be > 0 and zeta >= 0, got {omega} and {zeta}")
        inertia = torch.linalg.inv(robot.mass_matrix(torch.as_tensor(q, dtype=torch.float64))).diagonal(
            dim1=-2, dim2=-1).reciprocal()
        return cls(robot, omega**2 * inertia, 2 * zeta * omega * inertia)

    def forward(self, q, qd, q_ref, qd_ref, qdd_ref=None, bias_forces=None):
        if bias_forces is None:
            bias_forces = self.robot.bias_forces(q, torch.zeros_like(q))
        return self._errors(q, qd, q_ref, qd_ref) + bias_forces.to(q)


class ComputedTorqueController(_JointController):
    """Computed-torque (inverse-dynamics) control around a joint-space reference.

    ``u = M(q) (q''_d + K_p (q_d - q) + K_d (q'_d - q')) + h(q, q') + D q'`` with ``M, h`` of the robot's
    rigid-body model and ``D`` its joint damping, so the tracking error obeys
    ``e'' + K_d e' + K_p e = 0`` on the model (critically damped for ``K_d = 2 sqrt(K_p)``). Given
    ``mass_matrix`` and ``bias_forces`` (e.g. MuJoCo's ``M`` and ``qfrc_bias``) it uses them instead of the torch
    model: a tool on the flange (the T-ball bat) is then part of the model.

    Shapes: ``q, qd, q_ref, qd_ref, qdd_ref [*batch, n_dofs]`` -> ``u [*batch, n_dofs]`` in q's dtype and on its
    device (references and model inputs are cast to them).
    Example (the command realises the desired joint acceleration on the robot's own model)::

        >>> import torch
        >>> from mpskills.robots import Robot
        >>> robot = Robot.load("planar3")
        >>> controller = ComputedTorqueController(robot, kp=400.0, kd=40.0)
        >>> q, qd = torch.full((2, 3), 0.2, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64)
        >>> qdd_ref = torch.ones(2, 3, dtype=torch.float64)
        >>> u = controller(q, qd, q, qd, qdd_ref)
        >>> torch.allclose(robot.forward_dynamics(q, qd, u), qdd_ref)
        True
    """

    model_inputs = ("mass_matrix", "bias_forces")

    def __init__(self, robot, kp=100.0, kd=20.0):
        super().__init__(robot, kp, kd)
        # D [n_dofs], a copy of the robot's that follows .to(dtype/device) with the gains (not saved: the robot's)
        self.register_buffer("damping", robot.joint_damping.clone(), persistent=False)

    def forward(self, q, qd, q_ref, qd_ref, qdd_ref, mass_matrix=None, bias_forces=None):
        if (mass_matrix is None) != (bias_forces is None):
            raise ValueError("mass_matrix, bias_forces: pass both model inputs or neither")
        if mass_matrix is None:
            mass_matrix, bias_forces = self.robot.mass_matrix_and_bias_forces(q, qd)
        qdd = qdd_ref.to(q) + self._errors(q, qd, q_ref, qd_ref)
        return (mass_matrix.to(q) @ qdd.unsqueeze(-1)).squeeze(-1) + bias_forces.to(q) + self.damping.to(q) * qd
