"""mpskills.control."""
from mpskills.control.osc import OperationalSpaceController, TaskKinematics, rotation_error
from mpskills.control.learned_osc import LearnedOSC, MujocoForwardDynamics, Samples, kmeans
from mpskills.control.joint import ComputedTorqueController, PDGravityController
