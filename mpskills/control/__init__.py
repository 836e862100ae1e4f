"""mpskills.control: execution of a kinematic reference in actuator space (Peters & Schaal, ICONIP 2007, Sect. 2.2).

Joint space: ``PDGravityController``, ``ComputedTorqueController`` (``(q, q', q_d, q'_d, q''_d) -> u``). Task space:
the analytical point-wise optimal ``OperationalSpaceController`` (any metric ``N``, position or pose task, null-space
posture) and its learned counterpart ``LearnedOSC`` (``(q, q', x_d, x'_d, x''_d[, R_d]) -> u``).

Model inputs, one name per quantity (those of ``BatchedMujocoEnv(dynamics_observations=True)``'s observations):

- ``mass_matrix`` ``M(q)`` ``[*batch, n, n]``, the joint-space inertia;
- ``bias_forces`` ``h(q, q') = C(q, q') q' + g(q)`` ``[*batch, n]`` (MuJoCo's ``qfrc_bias``), without the joints'
  viscous damping ``D q'``, which every controller takes from ``robot.joint_damping``.

A controller lists the inputs it accepts in ``model_inputs``; passed as keyword arguments they replace the
``Robot``'s torch rigid-body model (``Robot.mass_matrix_and_bias_forces``), e.g. with the simulator's model of the
arm *with* its tool, at no cost per step. ``ComputedTorqueController`` and ``OperationalSpaceController`` take both
(all or none), ``PDGravityController`` ``bias_forces``; ``LearnedOSC`` takes none (its actor is learned from
MuJoCo's forward dynamics of the scene it is given; its critic uses its task's torch model).
"""
from mpskills.control.osc import OperationalSpaceController, TaskKinematics, rotation_error
from mpskills.control.learned_osc import LearnedOSC, MujocoForwardDynamics, Samples, kmeans
from mpskills.control.joint import ComputedTorqueController, PDGravityController
