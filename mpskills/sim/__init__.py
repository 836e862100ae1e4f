"""mpskills.sim: TorchRL environments stepping a batch of MuJoCo simulations; the motor-skill tasks."""

from mpskills.sim.ball_in_cup import (BallInCupTask, build_ball_in_cup_model, load_ball_in_cup_demo, rim_crossing,
                                      rim_crossing_point)
from mpskills.sim.env import BatchedMujocoEnv
from mpskills.sim.registry import available_tasks, make_env, register_task
from mpskills.sim.tasks import HOME_CONFIGURATIONS, Figure8Task, ViaPointTask, home_configuration
from mpskills.sim.tball import TBallTask, build_tball_model, landing_point, load_swing_demo

register_task("via_point", ViaPointTask)
register_task("figure8", Figure8Task)
register_task("tball", TBallTask, robots=("arm7",))  # the swing demonstration is arm7's
register_task("ball_in_cup", BallInCupTask, robots=("arm7",))  # the demonstration is arm7's

__all__ = [
    "BallInCupTask",
    "BatchedMujocoEnv",
    "Figure8Task",
    "HOME_CONFIGURATIONS",
    "TBallTask",
    "ViaPointTask",
    "available_tasks",
    "build_ball_in_cup_model",
    "build_tball_model",
    "landing_point",
    "load_ball_in_cup_demo",
    "load_swing_demo",
    "home_configuration",
    "make_env",
    "register_task",
    "rim_crossing",
    "rim_crossing_point",
]
