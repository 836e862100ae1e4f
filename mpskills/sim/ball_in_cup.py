"""Ball-in-a-cup (Kober & Peters, NIPS 2008; MLJ 2011): swing a ball on a string up and catch it in a cup on the flange.

Scene: `urdf/ball_in_cup.xml` (ground, ball, string, cup, light, camera) assembled with the robot's URDF by
`build_ball_in_cup_model` through `mujoco.MjSpec`, the cup moved onto the flange (`robot.ee_link`, the
opening along the flange's z axis). Sizes of the toy in Kober's experiments: ball radius 2 cm, string 40 cm,
cup inner radius 4 cm (inner depth 8 cm, the scene's choice). The string is a spatial tendon from the site
`cup/anchor` under the cup to the ball's centre with the length limit `0 <= l <= 0.4 m`: a unilateral
constraint, slack while the ball is closer, taut when it pulls, stretching by at most about 2.5 mm (0.6 %) with
the ball at 9 m/s (the softness of the constraint, time constant 2 ms at the scene's 1 ms step). A chain of
capsules would add a dozen free bodies of stiff, small-mass links for a string whose mass (grams) is negligible
against the ball's; the tendon gives the same slack/taut behaviour with one constraint row. Contacts exist only between the ball and the cup.

Reward (of the form of Kober & Peters 2008, with a catch term and a small effort term). In the rim frame (origin
the centre of the rim, z the cup's axis) let `b_k` be the ball's centre after control step `k` and `r_b` its
radius. The ball reaches the rim plane downward in step `k` when its lowest point crosses it,
`b_{k-1,z} - r_b > 0 >= b_{k,z} - r_b`: measured there, before the ball can touch the rim, the crossing point
depends smoothly on the swing and the start (at the ball's centre, after a rim contact, it scatters by
centimetres between neighbouring starts). The crossing is interpolated linearly, `c = b_{k-1} + s (b_k - b_{k-1})`,
`s = (b_{k-1,z} - r_b) / (b_{k-1,z} - b_{k,z})`, and `d = ||(c_x, c_y)||` is its distance to the cup's axis.
With the effort of the step (period `dt`, torque limits `u_max`) and `T` the horizon:
`r_k = exp(-alpha d^2) [first downward crossing in step k] + c_in [ball in the cup, k = T]
- c_u sum_j (u_kj / u_max_j)^2 dt`. `alpha = 1000 m^-2` puts `exp(-1)` at `d = 3.2 cm`, between the radius
within which the ball drops in cleanly (cup radius minus ball radius, 2 cm) and the rim (4 cm); the catch
term `c_in = 1` pays for keeping the ball (a ball thrown fast at the centre bounces out).
Success: the ball's centre is inside the cup (below the rim plane, above the bottom, within the inner
radius of the axis); the episode's success is its value at the horizon.

Start perturbations: at every reset the ball hangs below the anchor on the taut string, displaced by the swing
angles `a ~ U[-angle_noise, angle_noise]^2` about the world x and y axes and moving with the angular rates
`a' ~ U[-rate_noise, rate_noise]^2` (defaults 0.02 rad and 0.1 rad/s: from 0.05 rad and 0.2 rad/s on, the
undegraded catching swing of the demonstration generator misses on 7-9 % of the starts, its ball's flight
bifurcating): with `e = (sin a_1, sin a_2, -sqrt(1 - sin^2 a_1 - sin^2 a_2))` the ball starts at
`anchor + L e` with velocity `L e'`, so one deterministic swing has a success rate over starts.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Unbounded

from mpskills.robots.robot import URDF_DIR
from mpskills.sim.env import BatchedMujocoEnv, _check_number
from mpskills.sim.tball import _quiet_empty_prefix_warning

__all__ = ["BALL_IN_CUP_SCENE", "BallInCupTask", "build_ball_in_cup_model", "load_ball_in_cup_demo", "rim_crossing",
           "rim_crossing_point"]

BALL_IN_CUP_SCENE = URDF_DIR / "ball_in_cup.xml"
_DEMO = Path(__file__).resolve().parent / "data" / "ball_in_cup_demo.npz"
_POS = mujoco.mjtStage.mjSTAGE_POS


def build_ball_in_cup_model(robot, scene: str | Path = BALL_IN_CUP_SCENE) -> mujoco.MjModel:
    """Compile the ball-in-a-cup scene: `scene` as root, the robot (`robot.mj_spec()`) at the origin, the cup on
    `robot.ee_link`.

    The robot's own geoms get `contype = conaffinity = 0` (only ball and cup collide). The body `"cup"` of
    `scene` is re-attached under the flange with the prefix `"cup/"` (its sites become `"cup/rim"`,
    `"cup/anchor"`, which the scene's tendon `"string"` names).
    """
    scene = Path(scene)
    if not scene.is_file():
        raise FileNotFoundError(f"scene: ball-in-a-cup scene file {str(scene)!r} does not exist")
    root = mujoco.MjSpec.from_file(str(scene))
    tool = mujoco.MjSpec.from_file(str(scene))
    if root.body("cup") is None:
        raise ValueError(f"scene: {scene} has no body named 'cup'")
    arm = robot.mj_spec()  # its meshes found (package://), as the robot compiles it
    arm.option.timestep = root.option.timestep  # the scene's integration step (no attach conflict to report)
    for geom in arm.geoms:
        geom.contype = geom.conaffinity = 0
    flange = arm.body(robot.ee_link)
    if flange is None:
        raise ValueError(f"robot.ee_link: {robot.ee_link!r} is not a body of {robot.urdf_path}")
    flange.add_frame().attach_body(tool.body("cup"), "cup/", "")
    root.delete(root.body("cup"))
    with _quiet_empty_prefix_warning():  # the robot keeps its joint/body names: an empty prefix is intended
        root.attach(arm, frame=root.worldbody.add_frame(), prefix="")
        return root.compile()


def rim_crossing_point(before: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Downward crossings of the plane `z = 0` between two points in the rim frame -> `(crossed, c_xy)`.

    `crossed = b_z > 0 >= a_z`; `c = b + s (a - b)` with `s = b_z / (b_z - a_z)`, the segment's point in the plane
    (`c_xy` is 0 where nothing crossed). Shapes: `before, after [*batch, 3]` (numpy) -> `[*batch]`, `[*batch, 2]`.
    """
    b_z, a_z = before[..., 2], after[..., 2]
    crossed = (b_z > 0) & (a_z <= 0)
    s = np.where(crossed, b_z / np.where(crossed, b_z - a_z, 1.0), 0.0)
    point = before[..., :2] + s[..., None] * (after[..., :2] - before[..., :2])
    return crossed, np.where(crossed[..., None], point, 0.0)


def rim_crossing(before: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Downward crossings of the plane `z = 0` between two points in the rim frame -> `(crossed, d)`, `d = ||c_xy||`
    of `rim_crossing_point` (the task passes the ball's lowest points, see the module docstring; `d` is 0 where
    nothing crossed). Shapes: `before, after [*batch, 3]` (numpy) -> `[*batch]` each.
    """
    crossed, point = rim_crossing_point(before, after)
    return crossed, np.linalg.norm(point, axis=-1)


def load_ball_in_cup_demo(path: str | Path = _DEMO) -> dict[str, torch.Tensor]:
    """The shipped swing-and-catch demonstration: `"q"` `[T, 7]` joint positions (float64) and `"dt"` (s) of arm7."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: ball-in-a-cup demonstration {str(path)!r} does not exist")
    with np.load(path) as data:
        return {"q": torch.from_numpy(data["q"]), "dt": float(data["dt"])}


class BallInCupTask(BatchedMujocoEnv):
    """Swing the ball on its string up and catch it in the cup on the flange (see the module docstring).

    Args (beyond `BatchedMujocoEnv`'s): `alpha` (m^-2, the width of the crossing reward: a crossing 3.2 cm from
    the axis earns `exp(-1)` at the default 1000), `c_in` (the reward of the ball in the cup at the horizon),
    `c_u` (effort weight), `angle_noise` (rad, below pi/4) and
    `rate_noise` (rad/s), the half-widths of the uniform start perturbation of the ball's swing, `scene`
    (MJCF path). `q0` defaults to the first sample of the shipped demonstration; `horizon` 160 control
    steps of 10 ms (10 substeps of the scene's 1 ms: the string's limit constraint, with a 2 ms time
    constant, stretches by at most about 2 mm with the ball at 9 m/s).

    Extra observations: `"ball_pos"`, `"ball_vel"` `[N, 3]` (world frame), `"ball_rim"` `[N, 3]` (the ball's
    centre in the rim frame), `"catch"` `[N, 1]` (`exp(-alpha d^2)` of the first downward crossing so far,
    0 before it), `"crossed"`, `"success"` `[N, 1]` (bool).
    """

    def __init__(self, robot, num_envs: int = 1, *, alpha: float = 1000.0, c_in: float = 1.0, c_u: float = 0.01,
                 angle_noise: float = 0.02, rate_noise: float = 0.1, scene: str | Path = BALL_IN_CUP_SCENE,
                 horizon: int = 160, frame_skip: int = 10, q0=None, **kwargs):
        self.scene, self.alpha = Path(scene), _check_number("alpha", alpha, low=0.0, strict=True)
        self.c_in, self.c_u = _check_number("c_in", c_in, low=0.0), _check_number("c_u", c_u, low=0.0)
        # the start direction e needs sin^2 a_1 + sin^2 a_2 < 1 at every swing angle: |a_i| < pi / 4
        self.angle_noise = _check_number("angle_noise", angle_noise, low=0.0)
        if self.angle_noise >= math.pi / 4:
            raise ValueError(f"angle_noise must be < pi / 4 rad (the ball hangs below the anchor), got {angle_noise!r}")
        self.rate_noise = _check_number("rate_noise", rate_noise, low=0.0)
        if q0 is None:
            q0 = load_ball_in_cup_demo()["q"][0]
        super().__init__(robot, num_envs, horizon=horizon, frame_skip=frame_skip, q0=q0, **kwargs)

    def _build_model(self) -> mujoco.MjModel:
        return build_ball_in_cup_model(self.robot, self.scene)

    def _setup_task(self) -> None:
        model = self.model
        ball = model.joint("ball")
        self._ball_q, self._ball_v = int(ball.qposadr[0]), int(ball.dofadr[0])
        self.ball_radius = float(model.geom_size[model.geom("ball").id, 0])
        self.string_length = float(model.tendon_range[model.tendon("string").id, 1])
        self._rim, self._anchor = model.site("cup/rim").id, model.site("cup/anchor").id
        self.cup_radius = float(model.site_size[self._rim, 0])
        self.cup_depth = float(model.site_pos[self._rim, 2] - model.site_pos[self._anchor, 2])
        self._site_xpos, self._site_xmat = self.batch.bind("site_xpos"), self.batch.bind("site_xmat")
        self._ball_rim = np.zeros((self.num_envs, 3))  # at the previous control step (updated in place)
        self._rim_now = np.zeros((self.num_envs, 3))
        self._crossed = np.zeros(self.num_envs, dtype=bool)
        self._catch = np.zeros(self.num_envs)

    # ---------------------------------------------------------------- reset distribution
    def _reset_scene(self, ids: np.ndarray) -> None:
        self.batch.forward(ids, stage=_POS)  # the anchor where the arm's start configuration puts it
        n = len(ids)
        uniform = 2 * self._start_uniform(ids, 4).numpy() - 1
        angle, rate = uniform[:, :2] * self.angle_noise, uniform[:, 2:] * self.rate_noise
        e_xy, e_xy_dot = np.sin(angle), np.cos(angle) * rate
        e_z = -np.sqrt(1.0 - (e_xy**2).sum(-1, keepdims=True))
        e_z_dot = -(e_xy * e_xy_dot).sum(-1, keepdims=True) / e_z
        anchor = self._site_xpos[ids, self._anchor]
        self._qpos[ids, self._ball_q:self._ball_q + 7] = np.concatenate(
            [anchor + self.string_length * np.concatenate([e_xy, e_z], -1), np.tile([1.0, 0, 0, 0], (n, 1))], -1)
        self._qvel[ids, self._ball_v:self._ball_v + 6] = np.concatenate(
            [self.string_length * np.concatenate([e_xy_dot, e_z_dot], -1), np.zeros((n, 3))], -1)
        self._crossed[ids] = False
        self._catch[ids] = 0.0
        self._ball_rim[ids] = -1.0  # below the rim plane: no crossing can be counted at the first step

    def scene_qpos(self, q: torch.Tensor, ball_pos: torch.Tensor) -> torch.Tensor:
        """The scene's full MuJoCo `qpos` `[*batch, nq]` (float64, CPU) from joints `q` `[*batch, n_dofs]` and
        ball positions `[*batch, 3]` (ball orientation: identity), e.g. to render an episode."""
        qpos = torch.zeros(*q.shape[:-1], self.model.nq, dtype=torch.float64)
        qpos[..., torch.from_numpy(self._qadr)] = q.detach().cpu().to(torch.float64)
        qpos[..., self._ball_q:self._ball_q + 4] = torch.cat(
            [ball_pos.detach().cpu().to(torch.float64), torch.ones_like(ball_pos[..., :1]).cpu().double()], -1)
        return qpos

    # ---------------------------------------------------------------- observations and reward
    def _rim_frame(self, pos: np.ndarray) -> np.ndarray:
        """Ball centres `[N, 3]` (world) in the rim frame: `R_rim^T (p - c_rim)`."""
        rotation = self._site_xmat[:, self._rim].reshape(-1, 3, 3)
        return np.einsum("nij,ni->nj", rotation, pos - self._site_xpos[:, self._rim])

    def _task_observation_spec(self) -> dict:
        n, f = self.num_envs, dict(dtype=self.dtype, device=self.device)
        flag = dict(n=1, shape=(n, 1), dtype=torch.bool, device=self.device)
        return {"ball_pos": Unbounded((n, 3), **f), "ball_vel": Unbounded((n, 3), **f),
                "ball_rim": Unbounded((n, 3), **f), "catch": Unbounded((n, 1), **f),
                "crossed": Binary(**flag), "success": Binary(**flag)}

    def _task_observations(self) -> dict:
        pos = self._qpos[:, self._ball_q:self._ball_q + 3].copy()
        rim = self._rim_now[:] = self._rim_frame(pos)
        radial = np.linalg.norm(rim[:, :2], axis=-1)
        inside = (rim[:, 2] < 0) & (rim[:, 2] > -self.cup_depth) & (radial < self.cup_radius)
        velocity = self._qvel[:, self._ball_v:self._ball_v + 3].copy()
        return {"ball_pos": self._tensor(pos), "ball_vel": self._tensor(velocity),
                "ball_rim": self._tensor(rim), "catch": self._tensor(self._catch[:, None].copy()),
                "crossed": self._as_mask(self._crossed[:, None].copy()),
                "success": self._as_mask((inside & ~self._unstable)[:, None])}

    def _reward(self, obs: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        lift = np.array([0.0, 0.0, self.ball_radius])  # the ball's lowest point reaches the rim plane
        crossed, d = rim_crossing(self._ball_rim - lift, self._rim_now - lift)
        first = crossed & ~self._crossed
        catch = np.where(first, np.exp(-self.alpha * d**2), 0.0)
        np.add(self._catch, catch, out=self._catch)  # in place (an attribute assignment costs EnvBase.__setattr__)
        np.logical_or(self._crossed, first, out=self._crossed)
        self._ball_rim[:] = self._rim_now
        obs["catch"] = self._tensor(self._catch[:, None].copy())
        obs["crossed"] = self._as_mask(self._crossed[:, None].copy())
        effort = (action / self._tensor(self._effort)).square().sum(-1) * self.dt
        held = obs["success"][:, 0].to(self.dtype) * (self.step_count == self.horizon).to(self.dtype)
        return self._tensor(catch) + self.c_in * held - self.c_u * effort
