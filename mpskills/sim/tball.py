"""The T-ball task (Peters & Schaal 2007, Fig. 3): swing a bat mounted on the arm's flange to hit a ball off a tee.

Scene: `urdf/tball.xml` (ground, tee, ball, bat, light, camera; found next to the robots' URDFs, in
`mpskills.robots.URDF_DIR`) assembled with the robot's URDF by `build_tball_model` through `mujoco.MjSpec`
(an MJCF `<include>` cannot take a URDF). Contacts exist only between ball and bat and between ball and tee.

Landing point. Once the ball has left bat and tee it is in free flight (nothing else collides with it,
and it falls through the ground), so its landing point on the ground plane is a closed-form function of
its state `(p, v)`: with `g` the gravity and `r` the ball radius, the descending root of
`p_z + v_z t - g t^2 / 2 = r` is `t* = (v_z + sqrt(v_z^2 + 2 g (p_z - r))) / g` (negative once the ball
is below the ground: the crossing already happened), and the landing point is `p_xy + v_xy t*`. The
task evaluates it at the horizon, so the flight need not be simulated to the ground: the horizon only
has to cover the swing. A ball still on the tee "lands" where it sits.

Reward of control step `k` (period `dt`, horizon `K`, torque limits `u_max`):
`r_k = -c_u sum_j (u_kj / u_max_j)^2 dt + [k = K] (d^T (l - s) - c_miss max(0, min_t gap_t))`,
the ball's flight distance toward the target direction `d` (landing point `l` minus the ball's start
`s` on the ground plane) minus effort; `gap_t` is the clearance between bat surface and ball surface,
a small shaping term that only acts while the swing misses the ball. A hit is a success when the ball
left the tee and the landing point lies inside the target sector: within `sector_deg` degrees of `d`
and at least `success_distance` from the tee.

Start perturbations: at every reset the tee (and the ball on it) is moved by a uniform offset in
`[-tee_noise, tee_noise]^3` (the tee is a mocap body, so each simulation of the batch has its own), so
the success rate of one deterministic swing is a rate over ball positions.
"""

from __future__ import annotations

import math
import warnings
from contextlib import contextmanager
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Unbounded

from mpskills.robots.robot import URDF_DIR
from mpskills.sim.env import BatchedMujocoEnv, _check_number

__all__ = ["TBALL_SCENE", "TBallTask", "build_tball_model", "landing_point", "load_swing_demo"]

TBALL_SCENE = URDF_DIR / "tball.xml"
_SWING = Path(__file__).resolve().parent / "data" / "tball_swing.npz"


def build_tball_model(robot, scene: str | Path = TBALL_SCENE) -> mujoco.MjModel:
    """Compile the T-ball scene: `scene` as root, the robot (`robot.mj_spec()`) at the world origin, the bat on
    `robot.ee_link`.

    The robot's own geoms get `contype = conaffinity = 0` (only bat, ball and tee collide). The bat body
    of `scene` is re-attached under the flange as `"tool/bat"`.
    """
    scene = Path(scene)
    if not scene.is_file():
        raise FileNotFoundError(f"scene: T-ball scene file {str(scene)!r} does not exist")
    root = mujoco.MjSpec.from_file(str(scene))
    arm = robot.mj_spec()  # its meshes found (package://), as the robot compiles it
    for geom in arm.geoms:
        geom.contype = geom.conaffinity = 0
    flange = arm.body(robot.ee_link)
    if flange is None:
        raise ValueError(f"robot.ee_link: {robot.ee_link!r} is not a body of {robot.urdf_path}")
    tool = mujoco.MjSpec.from_file(str(scene))
    if tool.body("bat") is None:
        raise ValueError(f"scene: {scene} has no body named 'bat'")
    flange.add_frame().attach_body(tool.body("bat"), "tool/", "")
    root.delete(root.body("bat"))
    with _quiet_empty_prefix_warning():  # the robot keeps its joint/body names: an empty prefix is intended
        root.attach(arm, frame=root.worldbody.add_frame(), prefix="")
        return root.compile()


@contextmanager
def _quiet_empty_prefix_warning():
    """Drop MuJoCo's "Attaching a spec with an empty prefix" warning (C handler and Python warning) only."""
    previous = mujoco.get_mju_user_warning()

    def forward(message: str) -> None:
        if "empty prefix" not in message:
            previous(message) if previous is not None else warnings.warn(message, RuntimeWarning)

    mujoco.set_mju_user_warning(forward)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def landing_point(pos, vel, gravity: float, radius: float):
    """Where a ball in free flight at `pos`, `vel` `[*batch, 3]` meets the ground plane -> `[*batch, 2]`.

    `t* = (v_z + sqrt(v_z^2 + 2 g (p_z - r))) / g`, landing `p_xy + v_xy t*` (see the module docstring). Tensors give
    a tensor, NumPy arrays (the env's per-step path) an array with the same bits: the square root is torch's for both
    (its vectorised float64 kernel rounds differently from NumPy's in the last bit).
    """
    vz = vel[..., 2]
    discriminant = vz * vz + 2 * gravity * (pos[..., 2] - radius)
    if isinstance(discriminant, torch.Tensor):
        root = discriminant.clip(min=0).sqrt()
    else:
        root = torch.from_numpy(np.maximum(discriminant, 0.0)).sqrt().numpy()
    return pos[..., :2] + vel[..., :2] * ((vz + root) / gravity)[..., None]


def load_swing_demo(path: str | Path = _SWING) -> dict[str, torch.Tensor]:
    """The shipped swing demonstration: `"q"` `[T, 7]` joint positions (float64) and `"dt"` (s) of arm7."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: swing demonstration {str(path)!r} does not exist")
    with np.load(path) as data:
        return {"q": torch.from_numpy(data["q"]), "dt": float(data["dt"])}


class TBallTask(BatchedMujocoEnv):
    """Hit a ball off a tee with a bat on the arm's flange, far toward a target direction (see module docstring).

    Args (beyond `BatchedMujocoEnv`'s): `target_angle_deg` (direction `d` in the ground plane, degrees
    from +x; default 90, i.e. +y, the direction the swing of the demonstration moves the bat through the
    ball), `sector_deg`, `success_distance` (m), `tee_noise` (m, half-width of the uniform start
    perturbation), `c_u`, `c_miss`, `scene` (MJCF path). `q0` defaults to the first sample of the
    shipped swing demonstration; `horizon` 120 control steps of 10 ms.

    Extra observations: `"ball_pos"`, `"ball_vel"` `[N, 3]`, `"landing"` `[N, 2]` (ballistic landing
    point of the current ball state), `"distance"` `[N, 1]` (`d^T (l - s)`), `"success"` `[N, 1]` (bool).
    """

    def __init__(self, robot, num_envs: int = 1, *, target_angle_deg: float = 90.0, sector_deg: float = 20.0,
                 success_distance: float = 3.0, tee_noise: float = 0.01, c_u: float = 0.01, c_miss: float = 1.0,
                 scene: str | Path = TBALL_SCENE, horizon: int = 120, frame_skip: int = 5, q0=None, **kwargs):
        sector_deg = _check_number("sector_deg", sector_deg, low=0.0, strict=True)
        if sector_deg > 180:
            raise ValueError(f"sector_deg must lie in (0, 180], got {sector_deg}")
        self.scene = Path(scene)
        self.sector_deg = sector_deg
        self.success_distance = _check_number("success_distance", success_distance, low=0.0, strict=True)
        self.tee_noise = _check_number("tee_noise", tee_noise, low=0.0)
        self.c_u, self.c_miss = _check_number("c_u", c_u, low=0.0), _check_number("c_miss", c_miss, low=0.0)
        angle = math.radians(_check_number("target_angle_deg", target_angle_deg))
        self.target_direction = torch.tensor([math.cos(angle), math.sin(angle)], dtype=torch.float64)
        if q0 is None:
            q0 = load_swing_demo()["q"][0]
        super().__init__(robot, num_envs, horizon=horizon, frame_skip=frame_skip, q0=q0, **kwargs)

    def _build_model(self) -> mujoco.MjModel:
        return build_tball_model(self.robot, self.scene)

    def _setup_task(self) -> None:
        model = self.model
        ball = model.joint("ball")
        self._ball_q, self._ball_v = int(ball.qposadr[0]), int(ball.dofadr[0])
        self._ball_geom, self._bat_geom = model.geom("ball").id, model.geom("tool/bat").id
        self.ball_radius = float(model.geom_size[self._ball_geom, 0])
        self._bat_radius, self._bat_half = (float(v) for v in model.geom_size[self._bat_geom, :2])
        self.gravity = float(-model.opt.gravity[2])
        self._tee_mocap = int(model.body("tee").mocapid[0])
        self._ball_home = model.qpos0[self._ball_q:self._ball_q + 3].copy()
        self._tee_home = model.body("tee").pos.copy()
        self._mocap_pos, self._geom_xpos, self._geom_xmat = (self.batch.bind(name) for name in
                                                            ("mocap_pos", "geom_xpos", "geom_xmat"))
        self._ball_start = np.repeat(self._ball_home[None], self.num_envs, axis=0)
        self._closest_gap = np.full(self.num_envs, np.inf)
        self._cos_sector = math.cos(math.radians(self.sector_deg))

    # ---------------------------------------------------------------- reset distribution
    def _reset_scene(self, ids: np.ndarray) -> None:
        offset = (2 * self._start_uniform(ids, 3) - 1) * self.tee_noise
        offset = offset.numpy()
        self._mocap_pos[ids, self._tee_mocap] = self._tee_home + offset
        start = self._ball_home + offset
        self._qpos[ids, self._ball_q:self._ball_q + 7] = np.concatenate(
            [start, np.tile([1.0, 0.0, 0.0, 0.0], (len(ids), 1))], axis=1)
        self._qvel[ids, self._ball_v:self._ball_v + 6] = 0.0
        self._ball_start[ids] = start
        self._closest_gap[ids] = np.inf

    def scene_qpos(self, q: torch.Tensor, ball_pos: torch.Tensor) -> torch.Tensor:
        """The scene's full MuJoCo `qpos` `[*batch, nq]` (float64, CPU) from joints `q` `[*batch, n_dofs]` and
        ball positions `[*batch, 3]` (ball orientation: identity), e.g. to render an episode."""
        qpos = torch.zeros(*q.shape[:-1], self.model.nq, dtype=torch.float64)
        qpos[..., torch.from_numpy(self._qadr)] = q.detach().cpu().to(torch.float64)
        qpos[..., self._ball_q:self._ball_q + 3] = ball_pos.detach().cpu().to(torch.float64)
        qpos[..., self._ball_q + 3] = 1.0
        return qpos

    # ---------------------------------------------------------------- observations and reward
    def _ball_state(self) -> tuple[np.ndarray, np.ndarray]:
        return (self._qpos[:, self._ball_q:self._ball_q + 3].copy(),
                self._qvel[:, self._ball_v:self._ball_v + 3].copy())

    def _bat_gap(self, ball_pos: np.ndarray) -> np.ndarray:
        """Clearance `[N]` between the bat's capsule surface and the ball's surface (negative: overlapping)."""
        centre = self._geom_xpos[:, self._bat_geom]
        axis = self._geom_xmat[:, self._bat_geom, 2::3]  # the capsule's axis: the third column of its rotation
        along = np.minimum(np.maximum(((ball_pos - centre) * axis).sum(-1), -self._bat_half), self._bat_half)
        offset = ball_pos - (centre + along[:, None] * axis)
        return np.sqrt((offset * offset).sum(-1)) - self._bat_radius - self.ball_radius

    def _task_observation_spec(self) -> dict:
        n, f = self.num_envs, dict(dtype=self.dtype, device=self.device)
        return {"ball_pos": Unbounded((n, 3), **f), "ball_vel": Unbounded((n, 3), **f),
                "landing": Unbounded((n, 2), **f), "distance": Unbounded((n, 1), **f),
                "success": Binary(n=1, shape=(n, 1), dtype=torch.bool, device=self.device)}

    def _task_observations(self) -> dict:
        pos, vel = self._ball_state()
        landing = landing_point(pos, vel, self.gravity, self.ball_radius)
        flight = torch.from_numpy(landing - self._ball_start[:, :2])  # d^T (l - s) and |l - s| by torch: the same bits
        distance, length = (flight @ self.target_direction).numpy(), torch.linalg.vector_norm(flight, dim=-1).numpy()
        offset = pos - self._ball_start
        left_tee = np.sqrt((offset * offset).sum(-1)) > self.ball_radius
        success = left_tee & (distance / np.maximum(length, 1e-12) >= self._cos_sector) & (length >= self.success_distance)
        return {"ball_pos": self._tensor(pos), "ball_vel": self._tensor(vel), "landing": self._tensor(landing),
                "distance": self._tensor(distance[:, None]), "success": self._as_mask(success[:, None])}

    def _reward(self, obs: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        np.minimum(self._closest_gap, self._bat_gap(self._qpos[:, self._ball_q:self._ball_q + 3]), out=self._closest_gap)
        effort = np.square(action.numpy(force=True) / self._effort)  # the sum by torch, as the whole term was before
        reward = self._tensor(-self.c_u * torch.from_numpy(effort).sum(-1).numpy() * self.dt)
        final = self._steps == self.horizon
        if not final.any():
            return reward
        miss = self._tensor(np.maximum(self._closest_gap, 0.0))
        return reward + self._as_mask(final) * (obs["distance"][:, 0] - self.c_miss * miss)
