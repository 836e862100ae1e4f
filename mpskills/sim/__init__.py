"""mpskills.sim: TorchRL environments stepping a batch of MuJoCo simulations; the motor-skill tasks."""

from mpskills.sim.env import BatchedMujocoEnv
from mpskills.sim.registry import available_tasks, make_env, register_task
from mpskills.sim.tasks import HOME_CONFIGURATIONS, Figure8Task, ViaPointTask, home_configuration

register_task("via_point", ViaPointTask)
register_task("figure8", Figure8Task)

__all__ = [
    "BatchedMujocoEnv",
    "Figure8Task",
    "HOME_CONFIGURATIONS",
    "ViaPointTask",
    "available_tasks",
    "home_configuration",
    "make_env",
    "register_task",
]
