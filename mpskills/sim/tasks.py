"""The motor-skill tasks on the batched MuJoCo environment: via point and figure-8 tracking."""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded

from mpskills.sim.env import BatchedMujocoEnv, _check_count, _check_number, _robot_name

# a comfortable, non-singular start configuration per robot (joint order of the URDF)
HOME_CONFIGURATIONS = {
    "planar3": (-0.6, 1.2, 0.6),
    "arm7": (0.0, 0.5, 0.0, 1.2, 0.0, 0.6, 0.0),
}
_AXES = {"x": 0, "y": 1, "z": 2}


def home_configuration(robot) -> torch.Tensor | None:
    """The robot's start configuration from ``HOME_CONFIGURATIONS`` (by the URDF's robot name), or None."""
    home = HOME_CONFIGURATIONS.get(_robot_name(robot))
    return None if home is None else torch.tensor(home, dtype=torch.float64)


def _start_configuration(robot, q0):
    """A task-space task's ``q0``: the one given, else the robot's home configuration, else None (the env's default,
    ``q = 0`` within the joint limits), with a warning where that default is a singular configuration of the end
    effector: the rank of the position Jacobian ``J_x`` ``[3, n_dofs]`` there (singular values above 1e-6 of the
    largest) below its rank at two generic configurations, as for a planar arm stretched out, whose references
    ask for motion along the arm that no joint velocity gives."""
    if q0 is not None:
        return q0
    home = home_configuration(robot)
    if home is None:
        limits = torch.as_tensor(robot.joint_limits, dtype=torch.float64).cpu()
        n = limits.shape[0]
        generic = torch.tensor([[0.37, -0.61], [-0.61, 0.37]], dtype=torch.float64).repeat(1, n)[:, :n]
        q = torch.cat([torch.zeros(1, n, dtype=torch.float64), generic]).clamp(limits[:, 0], limits[:, 1])
        values = torch.linalg.svdvals(robot.jacobian(q)[:, :3])
        rank = (values > 1e-6 * values[:, :1]).sum(-1)
        if rank[0] < rank[1:].max():
            warnings.warn(f"q0: robot {_robot_name(robot)!r} has no home configuration (mpskills.sim."
                          f"HOME_CONFIGURATIONS), and the default start q = 0 (within the joint limits) is a singular "
                          f"configuration of its end effector (position Jacobian of rank {int(rank[0])} there, "
                          f"{int(rank[1:].max())} elsewhere), from which the task's reference is poorly tracked: "
                          f"pass q0", RuntimeWarning, stacklevel=5)  # the caller of make_env
    return home


def _task_point(env: BatchedMujocoEnv, point, q_offset, name: str) -> torch.Tensor:
    """A task-space point ``[3]``: ``point`` if given, else the end effector at ``q0 + q_offset``."""
    if point is None:
        offsets = torch.tensor(q_offset, dtype=torch.float64).repeat(env.n_dofs)[: env.n_dofs]
        return env._ee_position_at(env.q0 + offsets)
    point = torch.as_tensor(point, dtype=torch.float64).cpu()
    if point.shape != (3,) or not torch.isfinite(point).all():
        raise ValueError(f"{name} must be a finite task-space point of shape [3], got {tuple(point.shape)}")
    return point


class ViaPointTask(BatchedMujocoEnv):
    """Reach a goal through a via point at a given time while using little motor command.

    The motor-primitive benchmark reward of Peters & Schaal (Neural Networks 2008, Sec. 4), in task
    space: at control step ``k`` (period ``dt``, horizon ``K``),
    ``r_k = -c_u ||u_k||^2 dt - c_p ||x(t_p) - p||^2 [k = k_p] - c_g (||x(T) - g||^2 + c_v ||x'(T)||^2) [k = K]``
    with ``x`` the end-effector position, ``p`` the via point passed at ``t_p = k_p dt``, ``g`` the goal;
    ``effort="acceleration"`` uses the squared joint accelerations ``||q''_k||^2`` instead of the torques.

    Args (beyond ``BatchedMujocoEnv``'s): ``via_point``/``goal`` ``[3]`` (default: the end effector at
    ``q0`` plus 0.3 / 0.6 rad on alternate joints), ``via_time`` seconds (default half the episode),
    ``effort`` ("torque" | "acceleration"), the weights ``c_u, c_p, c_g, c_v``. ``q0`` defaults to the
    robot's home configuration.

    Extra observations: ``"via_point"``, ``"goal"`` ``[N, 3]``.
    """

    def __init__(
        self,
        robot,
        num_envs: int = 1,
        *,
        via_point=None,
        goal=None,
        via_time: float | None = None,
        effort: str = "torque",
        c_u: float = 1e-3,
        c_p: float = 100.0,
        c_g: float = 100.0,
        c_v: float = 0.1,
        horizon: int = 100,
        q0=None,
        **kwargs,
    ):
        if effort not in ("torque", "acceleration"):
            raise ValueError(f"effort must be 'torque' or 'acceleration', got {effort!r}")
        self.effort = effort
        self.c_u, self.c_p, self.c_g, self.c_v = (_check_number(name, value, low=0.0) for name, value in
                                                  (("c_u", c_u), ("c_p", c_p), ("c_g", c_g), ("c_v", c_v)))
        self._via_point, self._goal = via_point, goal
        q0 = _start_configuration(robot, q0)
        super().__init__(robot, num_envs, horizon=horizon, q0=q0, **kwargs)
        self.via_time = 0.5 * horizon * self.dt if via_time is None else _check_number("via_time", via_time)
        self.via_step = round(self.via_time / self.dt)
        if not 1 <= self.via_step <= horizon:  # the via point is checked at the control step nearest to via_time
            raise ValueError(f"via_time must round to a control step 1 .. {horizon} of dt = {self.dt:g} s, i.e. lie in "
                             f"about [{0.5 * self.dt:g}, {(horizon + 0.5) * self.dt:g}) s, got {self.via_time}")
        if effort == "acceleration":
            self._qacc = self.batch.bind("qacc")

    def _setup_task(self) -> None:
        self.via_point = _task_point(self, self._via_point, (0.3, -0.3), "via_point")
        self.goal = _task_point(self, self._goal, (0.6, -0.6), "goal")

    def _task_observation_spec(self) -> dict:
        shape = dict(shape=(self.num_envs, 3), dtype=self.dtype, device=self.device)
        return {"via_point": Unbounded(**shape), "goal": Unbounded(**shape)}

    def _task_observations(self) -> dict:
        n = self.num_envs  # fresh tensors (repeat, not expand): a collector zeroes its copy of them in place
        return {
            "via_point": self.via_point.to(self.device, self.dtype).repeat(n, 1),
            "goal": self.goal.to(self.device, self.dtype).repeat(n, 1),
        }

    def _reward(self, obs: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        if self.effort == "torque":
            command = action
        else:
            command = self._tensor(self._qacc[:, self._dof])
        reward = -self.c_u * command.square().sum(-1) * self.dt
        k = self.step_count
        x, xd = obs["ee_pos"], obs["ee_vel"]
        via_error = (x - obs["via_point"]).square().sum(-1)
        goal_error = (x - obs["goal"]).square().sum(-1) + self.c_v * xd.square().sum(-1)
        reward = reward - self.c_p * via_error * (k == self.via_step) - self.c_g * goal_error * (k == self.horizon)
        return reward


class Figure8Task(BatchedMujocoEnv):
    """Track a figure 8 (lemniscate of Gerono) with the end effector, with little effort.

    Reference in the plane spanned by the world axes ``e1, e2`` (``plane``) through the start position
    ``c`` of the end effector, ``w = 2 pi / period``:
    ``x_ref(t) = c + a (sin(w t) e1 + sin(w t) cos(w t) e2)``, with its analytic derivatives
    ``xd_ref, xdd_ref`` (see ``reference``). Reward per control step:
    ``r_k = -(c_x ||x(t_k) - x_ref(t_k)||^2 + c_u ||u_k||^2) dt``.

    Args (beyond ``BatchedMujocoEnv``'s): ``amplitude`` ``a`` (m), ``period`` (s), ``plane`` (two of
    "x", "y", "z"), ``c_x``, ``c_u``. ``horizon`` defaults to one period. ``q0`` defaults to the robot's
    home configuration.

    Extra observations: ``"x_ref"``, ``"xd_ref"``, ``"xdd_ref"`` ``[N, 3]`` at the observation's time.
    """

    def __init__(
        self,
        robot,
        num_envs: int = 1,
        *,
        amplitude: float = 0.1,
        period: float = 2.0,
        plane: tuple = ("x", "z"),
        c_x: float = 1e3,
        c_u: float = 1e-3,
        horizon: int | None = None,
        frame_skip: int = 5,
        q0=None,
        **kwargs,
    ):
        self.amplitude = _check_number("amplitude", amplitude, low=0.0, strict=True)
        self.period = _check_number("period", period, low=0.0, strict=True)
        self.c_x, self.c_u = _check_number("c_x", c_x, low=0.0), _check_number("c_u", c_u, low=0.0)
        if len(plane) != 2 or set(plane) - set(_AXES) or plane[0] == plane[1]:
            raise ValueError(f"plane must be two different axes of 'x', 'y', 'z', got {plane!r}")
        self._plane = [_AXES[a] for a in plane]
        q0 = _start_configuration(robot, q0)
        if horizon is None:
            timestep = kwargs.get("timestep")
            timestep = robot.mj_model.opt.timestep if timestep is None else _check_number(
                "timestep", timestep, low=0.0, strict=True)
            horizon = max(1, round(self.period / (_check_count("frame_skip", frame_skip) * timestep)))
        super().__init__(robot, num_envs, horizon=horizon, frame_skip=frame_skip, q0=q0, **kwargs)

    def reference(self, t: torch.Tensor):
        """The figure-8 reference at times ``t`` ``[*batch]`` -> ``(x_ref, xd_ref, xdd_ref)`` each ``[*batch, 3]``.

        ``x_ref = c + a (s e1 + s co e2)``, ``s = sin(w t)``, ``co = cos(w t)``; so along ``e2`` it is
        ``a/2 sin(2 w t)`` with derivatives ``a w cos(2 w t)`` and ``-2 a w^2 sin(2 w t)``. Follows
        ``t``'s dtype and device (a float64 ``t`` for integer input).
        """
        t = torch.as_tensor(t)
        if not t.is_floating_point():
            t = t.to(torch.float64)
        a, w = self.amplitude, 2 * math.pi / self.period
        e1, e2 = torch.eye(3, dtype=t.dtype, device=t.device)[self._plane]
        wt = (w * t)[..., None]
        x = self.center.to(t.device, t.dtype) + a * (wt.sin() * e1 + 0.5 * (2 * wt).sin() * e2)
        xd = a * w * (wt.cos() * e1 + (2 * wt).cos() * e2)
        xdd = -a * w**2 * (wt.sin() * e1 + 2 * (2 * wt).sin() * e2)
        return x, xd, xdd

    def _setup_task(self) -> None:
        self.center = self._ee_position_at(self.q0)

    def _task_observation_spec(self) -> dict:
        shape = dict(shape=(self.num_envs, 3), dtype=self.dtype, device=self.device)
        return {"x_ref": Unbounded(**shape), "xd_ref": Unbounded(**shape), "xdd_ref": Unbounded(**shape)}

    def _task_observations(self) -> dict:
        x, xd, xdd = self.reference(self._tensor(self._time.copy()))
        return {"x_ref": x, "xd_ref": xd, "xdd_ref": xdd}

    def _reward(self, obs: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        tracking = (obs["ee_pos"] - obs["x_ref"]).square().sum(-1)
        return -(self.c_x * tracking + self.c_u * action.square().sum(-1)) * self.dt
