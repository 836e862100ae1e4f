"""Task registry: ``make_env(task, robot, num_envs)`` builds a registered ``BatchedMujocoEnv`` subclass."""

from __future__ import annotations

import os

from mpskills.sim.env import BatchedMujocoEnv, _robot_name

_TASKS: dict[str, type] = {}
_ROBOTS: dict[str, tuple[str, ...]] = {}


def register_task(name: str, cls: type, *, robots: tuple[str, ...] | None = None) -> type:
    """Make the ``BatchedMujocoEnv`` subclass ``cls`` available as ``make_env(name, ...)``; returns ``cls``.

    ``robots``: the names of the robots the task is defined for (its scene, start configuration or
    demonstration belong to them); ``None``: any robot.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty str, got {name!r}")
    if not (isinstance(cls, type) and issubclass(cls, BatchedMujocoEnv)):
        raise ValueError(f"cls must be a subclass of BatchedMujocoEnv, got {cls!r}")
    if _TASKS.get(name, cls) is not cls:
        raise ValueError(f"task {name!r} is already registered to {_TASKS[name].__name__}")
    _TASKS[name] = cls
    if robots is not None:
        _ROBOTS[name] = tuple(robots)
    return cls


def available_tasks() -> list[str]:
    """Names of the registered tasks."""
    return sorted(_TASKS)


def make_env(task: str, robot="planar3", num_envs: int = 1, device=None, **task_kwargs) -> BatchedMujocoEnv:
    """The registered task ``task`` on ``robot`` (a ``Robot``, a name for ``Robot.load`` or a URDF path).

    ``task_kwargs`` go to the task's constructor (``horizon``, ``frame_skip``, ``init_noise``, ``seed``,
    the task's own targets and reward weights, ...). The TensorDicts live on ``device``.
    Example (a batch of 8 via-point simulations of the planar arm, stepped with zero torque)::

        >>> import torch
        >>> env = make_env("via_point", robot="planar3", num_envs=8)
        >>> episodes = env.rollout(5, lambda td: td.set("action", torch.zeros(8, 3, dtype=env.dtype)))
        >>> episodes.batch_size
        torch.Size([8, 5])
    """
    if task not in _TASKS:
        raise ValueError(f"task must be one of {available_tasks()}, got {task!r} (a task of your own: call "
                         f"register_task where its module is imported, not under if __name__ == '__main__', and "
                         f"import that module in every process that makes the env)")
    if isinstance(robot, (str, os.PathLike)):
        from mpskills.robots import Robot

        robot = Robot.load(robot)
    supported = _ROBOTS.get(task)
    if supported is not None and _robot_name(robot) not in supported:
        raise ValueError(f"robot: task {task!r} supports the robots {list(supported)}, got {_robot_name(robot)!r}")
    return _TASKS[task](robot, num_envs=num_envs, device=device, **task_kwargs)
