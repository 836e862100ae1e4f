"""Generate `ball_in_cup_demo.npz`, the ball-in-a-cup demonstration of arm7 (run: python mpskills/sim/data/make_ball_in_cup_demo.py).

A swing-up-and-catch that comes close but fails, as a teacher's first guided try would: the ball flies over
the rim and lands next to the cup, not in it. It is made in two steps:

1. A catching swing. Three joints move the cup in the arm's sagittal plane (shoulder pitch, elbow, wrist
   pitch); each follows `q_j(t) = q0_j + sum_i c_ji B_i(t)`, a clamped cubic B-spline over the first
   `DURATION` = 1.3 s (then held) whose first three control points are 0 (the arm starts at rest in `Q0`,
   the cup upright in front of the robot, the ball hanging below it) and whose last one is repeated (it
   ends at rest), with the wrist's last point set so the cup ends upright (the three pitch offsets sum to 0).
   The 18 free control points `FREE` were found offline by `search()` (`--search` re-runs it, about 2 min
   unloaded): CMA-ES (pycma, seed 1, population 16, 150 generations) maximising, over 4 perturbed starts,
   the catch reward + 2 x the fraction of the last 0.3 s the ball spends in the cup + a shaping term
   `0.5 tanh(5 min(h, 0))` of the ball's highest point `h` above the rim plane before its crossing. `FREE`
   comes from a run of it on this scene at a 2 ms step with the torch rigid-body model in the controller;
   on today's scene (1 ms, MuJoCo's model) the same search finds a less robust swing, so the shipped
   points are kept. A computed-torque controller (kp 400, kd 40, on MuJoCo's mass matrix and bias forces of
   the scene, the cup included) tracks the spline, as it tracks the DMP in train/ball_in_cup.py.
2. Degraded: while the ball is in flight the cup drifts forward by `delta` (world x; its height and tilt
   kept to first order: the pitch-joint offset from the rim's Jacobian at the catch, `forward_direction`)
   along a minimum-jerk ramp from the moment the string goes slack to the moment the ball crosses the rim
   plane (medians over the check starts), `delta` growing from 0 in steps of 5 mm until a DMP with
   `N_BASIS` = 15 basis functions per joint imitating the swing catches on fewer than 20 % of 100
   perturbed starts (seed 7).
   The ball's flight is the one of the catching swing; it comes down a few centimetres off the cup's centre.
"""

import sys
from pathlib import Path

import mujoco
import numpy as np
import torch
from scipy.interpolate import BSpline
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.control import ComputedTorqueController
from mpskills.policies import DMPPolicy
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import make_env

DT, DURATION, N_SAMPLES = 0.01, 1.3, 161
#             yaw pitch roll elbow roll wrist roll: the cup upright 0.62 m in front of the shoulder axis
Q0 = np.array([0.0, 0.6, 0.0, 1.0, 0.0, -1.6, 0.0])
JOINTS = [1, 3, 5]
N_FREE, N_BASIS, POPULATION, GENERATIONS, STARTS = 6, 15, 16, 150, 4
FREE = [[0.2755601584335783, -0.3480018012427526, 0.7192698645171901, -0.19570765327324796, 0.9688077569886961,
         0.6201181066633811],
        [0.49369200537354047, -1.454882732601805, -0.3885318931638201, 1.231089186265784, -0.8806727012057451,
         0.11037126411135549],
        [-0.5741717007025443, -2.3689434025760927, -2.3851594851865165, 0.2250779838712612, 0.007830869976100618,
         -0.8003205416206022]]
N_COEF = 3 + N_FREE + 1


def _spline_basis() -> list[torch.Tensor]:
    """`B_i^(n)(t_k)` `[N_SAMPLES, N_COEF]` for n = 0, 1, 2 (held after `DURATION`)."""
    t = np.arange(N_SAMPLES) * DT
    knots = np.concatenate([[0.0] * 4, np.linspace(0.0, DURATION, N_COEF - 2)[1:-1], [DURATION] * 4])
    moving = t <= DURATION
    return [torch.from_numpy(np.stack([BSpline(knots, np.eye(N_COEF)[i], 3)(np.minimum(t, DURATION), nu=n)
                                       * (1.0 if n == 0 else moving) for i in range(N_COEF)], -1))
            for n in range(3)]


BASIS = _spline_basis()


def swing(free: torch.Tensor) -> list[torch.Tensor]:
    """`(q, qd, qdd)` `[N, N_SAMPLES, 7]` of the splines with free control points `free` `[N, 3, N_FREE]`."""
    coef = torch.zeros(free.shape[0], 7, N_COEF, dtype=torch.float64)
    coef[:, JOINTS, 3:3 + N_FREE] = free
    coef[:, 5, 2 + N_FREE] = -(free[:, 0, -1] + free[:, 1, -1])  # the cup ends upright
    coef[:, :, -1] = coef[:, :, -2]
    q, qd, qdd = (torch.einsum("tk,njk->ntj", b, coef) for b in BASIS)
    return [q + torch.from_numpy(Q0), qd, qdd]


def forward_direction(env, q: torch.Tensor) -> torch.Tensor:
    """Pitch-joint offset `[7]` that moves the rim 1 m along world x at `q` `[7]`, height and tilt unchanged.

    Solves `[J_x; J_z; J_wy] dq = (1, 0, 0)` over the three pitch joints, `J` the rim site's MuJoCo Jacobian
    (to first order: scaled by a few centimetres it is a small, pure forward drift of the cup).
    """
    model, data = env.model, mujoco.MjData(env.model)
    data.qpos[env._qadr] = q.numpy()
    mujoco.mj_forward(model, data)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, model.site("cup/rim").id)
    columns = env._dof[JOINTS]
    offset = torch.zeros(7, dtype=torch.float64)
    offset[JOINTS] = torch.from_numpy(np.linalg.solve(np.stack([jacp[0], jacp[2], jacr[1]])[:, columns], [1.0, 0, 0]))
    return offset


def drift(q: torch.Tensor, offset: torch.Tensor, window: tuple[float, float]) -> torch.Tensor:
    """`q` `[T, 7]` plus `offset` `[7]` along a minimum-jerk ramp over `window` (s)."""
    u = ((torch.arange(q.shape[0], dtype=q.dtype) * DT - window[0]) / (window[1] - window[0])).clamp(0, 1)
    ramp = 10 * u**3 - 15 * u**4 + 6 * u**5
    return q + ramp[:, None] * offset


def track(env, controller, free: torch.Tensor, seed: int) -> dict:
    """Run the splines on `env` (one per simulation) from the starts of `seed`: catch reward, success, fraction
    of the last 0.3 s in the cup, peak height before the crossing, time (s) the string went slack and of the crossing."""
    q, qd, qdd = swing(free)
    env.set_seed(seed)
    td = env.reset()
    length = env.batch.bind("ten_length")
    peak = torch.full((env.num_envs,), -1.0, dtype=torch.float64)
    late = torch.zeros(env.num_envs, dtype=torch.float64)
    slack = torch.full((env.num_envs,), float("nan"), dtype=torch.float64)
    crossing = slack.clone()
    for k in range(env.horizon):
        td["action"] = controller(td["q"], td["qd"], q[:, k], qd[:, k], qdd[:, k], td["mass_matrix"], td["bias_forces"])
        td = env.step(td)["next"]
        t = (k + 1) * env.dt
        slack = torch.where(slack.isnan() & torch.from_numpy(length[:, 0] < env.string_length - 0.01), t, slack)
        crossing = torch.where(crossing.isnan() & td["crossed"][:, 0], t, crossing)
        peak = torch.where(td["crossed"][:, 0], peak, torch.maximum(peak, td["ball_rim"][:, 2]))
        if k >= env.horizon - 30:
            late += td["success"][:, 0].double() / 30
    return {"catch": td["catch"][:, 0], "late": late, "peak": peak, "success": td["success"][:, 0],
            "slack": slack, "crossing": crossing}


def search(robot, controller) -> torch.Tensor:
    """CMA-ES over the free control points; returns the final mean `[1, 3, N_FREE]`."""
    import cma  # the bench extra (pycma), needed only to re-run the search

    env = make_env("ball_in_cup", robot=robot, num_envs=POPULATION * STARTS, q0=torch.from_numpy(Q0), seed=0,
                   dynamics_observations=True)
    strategy = cma.CMAEvolutionStrategy(np.zeros(3 * N_FREE), 0.5, {"popsize": POPULATION, "seed": 1, "verbose": -9})
    for _ in range(GENERATIONS):
        candidates = strategy.ask()
        free = torch.tensor(np.array(candidates)).reshape(POPULATION, 3, N_FREE).repeat_interleave(STARTS, 0)
        out = track(env, controller, free, seed=123)
        score = out["catch"] + 2 * out["late"] + 0.5 * torch.tanh(5 * out["peak"].clamp(max=0))
        strategy.tell(candidates, (-score.reshape(POPULATION, STARTS).mean(1)).tolist())
    return torch.tensor(strategy.result.xfavorite).reshape(1, 3, N_FREE)


def imitation_success(env, controller, q: torch.Tensor) -> float:
    """Success rate over `env.num_envs` starts (seed 7) of a DMP (`N_BASIS`) imitating `q` `[T, 7]`."""
    dmp = DMP.from_demonstration(q, DT, n_basis=N_BASIS, amplitude_scaling=False)
    env.set_seed(7)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        episodes = env.rollout(env.horizon, DMPPolicy(dmp, controller, env.dt, env.horizon, dynamics="sim"),
                               break_when_any_done=False)
    return episodes["next", "success"][:, -1].float().mean().item()


def main() -> None:
    torch.set_num_threads(1)
    robot = Robot.load("arm7")
    controller = ComputedTorqueController(robot, kp=400.0, kd=40.0)
    free = search(robot, controller) if "--search" in sys.argv[1:] else torch.tensor(FREE, dtype=torch.float64)[None]
    check = make_env("ball_in_cup", robot=robot, num_envs=100, q0=torch.from_numpy(Q0), seed=0, dynamics_observations=True)
    found = track(check, controller, free.expand(100, -1, -1), seed=7)
    catches = found["success"].float().mean().item()
    window = (found["slack"].nanmedian().item(), found["crossing"].nanmedian().item())
    caught = swing(free)[0][0]
    forward = forward_direction(check, caught[round(window[1] / DT)])
    for delta in np.arange(0.0, 0.3, 0.005):
        q = drift(caught, delta * forward, window)
        success = imitation_success(check, controller, q)
        if success < 0.2:
            break
    out = Path(__file__).with_name("ball_in_cup_demo.npz")
    np.savez(out, q=q.numpy(), dt=np.float64(DT))
    print(f"catching swing: catches on {catches:.0%} of 100 starts; the cup drifting {100 * delta:.1f} cm forward over "
          f"{window[0]:.2f}-{window[1]:.2f} s: the imitation catches on {success:.0%}; wrote {out}")


if __name__ == "__main__":
    main()
