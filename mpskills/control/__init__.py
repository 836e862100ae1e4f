"""mpskills.control."""
from mpskills.control.osc import OperationalSpaceController, TaskKinematics, rotation_error
