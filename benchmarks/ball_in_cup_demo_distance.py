"""How far the ball-in-a-cup demonstration lies from a catch, in units of the learners' exploration.

The shipped demonstration (``mpskills/sim/data/make_ball_in_cup_demo.py``) is a catching swing whose cup drifts
forward by ``delta`` during the ball's flight (14 cm: the smallest drift, in 5 mm steps, at which its imitation
catches on fewer than 20 % of the generator's 100 check starts). For the drifts ``delta = 0, step, ..``, up to and
including the shipped one, this script rebuilds the drifted swing with the generator's own functions and records:

- ``imitation_success``: the success of the imitating DMP (``N_BASIS`` basis functions per joint, computed torque)
  over the generator's check starts (``--starts``, seed 7), the generator's ``imitation_success``;
- ``distance_std``: ``|| (w(delta) - w(0)) / sigma ||_2``, the distance of the imitating DMP's weights from the
  catching swing's (``delta = 0``), each weight in units of its exploration std ``sigma`` in ``train/ball_in_cup.py``
  (``rollout_sensitivity_std`` of the shipped demonstration's DMP at ``--sigma-q``, 0.04 there);
- ``distance_to_shipped_std``: the same distance from the shipped demonstration's weights.

The imitation is a linear map of the demonstration and the drift is linear in ``delta``, so both distances are
linear in ``delta`` (``tests/test_ball_in_cup_demo_distance.py`` checks this). A whitened exploration draw has
unit std along any direction in weight space, so ``distance_to_shipped_std`` of the largest drift whose imitation
catches on at least 90 % (the nearest such swing to the shipped one, ``nearest_90_*``) is what a learner's mean has
to travel, along one direction of the 105, from the imitation.
The script stops with an error unless the rebuilt drifted swing at the shipped drift equals the shipped file.

The drift is one direction of the 105, and not the one the outcome is most sensitive to. ``sensitivity`` measures
what the learners' exploration does to the point where the ball's lowest point first comes down through the rim
plane (``crossing``, rim frame, the plane's two axes, interpolated between control steps as the task's reward is):

- at the catching swing (whose ball drops in without touching the rim, so the crossing is a smooth function of the
  weights there): ``jacobian_singular_values_cm``, the singular values of ``d crossing / d (w / sigma)`` ``[2, P]``
  in cm per exploration std (central differences of half a std per weight, from the ball hanging still, so they
  hold no start luck), the largest being how far one std along the most sensitive direction moves the crossing;
  ``drift_direction_cm``, the shift per std along the drift's direction; ``crossing_cm``, the crossing's distance
  from the cup's axis (the rim's clearance is 2 cm). At the shipped demonstration the ball meets the rim, where the
  crossing jumps with the weights, so no derivative is taken there;
- ``draws``, around the catching swing and the shipped demonstration: ``--draws`` exploration draws
  ``w + sigma eps`` (``eps ~ N(0, I)``, one perturbed start each, a fixed generator seed) at each ``sigma_q`` of
  ``DRAW_SIGMA_Q``: the fraction that catches, and the median distance (cm) of their crossings from the DMP's own
  crossing with the ball still (``crossing_cm``, its distance from the axis).

The last line printed is the JSON written to ``benchmarks/results/ball_in_cup_demo_distance.json``
(``--results-dir`` for another directory; ``--json``: that line only).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "mpskills" / "sim" / "data"
sys.path[:0] = [str(ROOT), str(DATA)]
import make_ball_in_cup_demo as demo  # noqa: E402  (the generator of the shipped demonstration)
from benchmarks.results import machine_info, write_result  # noqa: E402
from mpskills.control import ComputedTorqueController  # noqa: E402
from mpskills.policies import CandidateSearch, DMPPolicy, GaussianSearch, rollout_sensitivity_std  # noqa: E402
from mpskills.primitives import DMP  # noqa: E402
from mpskills.robots import Robot  # noqa: E402
from mpskills.sim import load_ball_in_cup_demo, make_env, rim_crossing_point  # noqa: E402

SHIPPED_DRIFT = 0.14  # m: the generator's result for the shipped file (its printout; checked against the file)
DRAW_SIGMA_Q = (0.01, 0.02, 0.04)  # the exploration scales the experiment's selection searched (rad)


def _weights(q: torch.Tensor) -> torch.Tensor:
    """The flat weights ``[P]`` of the DMP that imitates ``q`` ``[T, 7]`` as the generator and the script do."""
    return DMP.from_demonstration(q, demo.DT, n_basis=demo.N_BASIS, amplitude_scaling=False).get_parameters()


def _controller(robot) -> ComputedTorqueController:
    return ComputedTorqueController(robot, kp=400.0, kd=40.0)  # the generator's and the script's gains


def _check_env(robot, starts: int, **task):
    return make_env("ball_in_cup", robot=robot, num_envs=starts, q0=torch.from_numpy(demo.Q0), seed=0,
                    dynamics_observations=True, **task)


def drift_family(check, controller, starts: int, shipped: torch.Tensor, shipped_drift: float):
    """The generator's catching swing ``[T, 7]`` and its drift ``delta -> [T, 7]``, checked: the drift by
    ``shipped_drift`` must rebuild ``shipped`` ``[T, 7]`` exactly (a ``ValueError`` otherwise)."""
    free = torch.tensor(demo.FREE, dtype=torch.float64)[None]
    found = demo.track(check, controller, free.expand(starts, -1, -1), seed=7)
    window = (found["slack"].nanmedian().item(), found["crossing"].nanmedian().item())
    caught = demo.swing(free)[0][0]
    forward = demo.forward_direction(check, caught[round(window[1] / demo.DT)])
    rebuilt = demo.drift(caught, shipped_drift * forward, window)
    if not torch.equal(rebuilt, shipped):
        raise ValueError(f"the catching swing drifted by {shipped_drift} m differs from the shipped demonstration by "
                         f"{(rebuilt - shipped).abs().max().item():.3g} rad: the generator and the file disagree")
    return caught, lambda delta: demo.drift(caught, delta * forward, window)


def _exploration_std(shipped: torch.Tensor, check, sigma_q: float) -> torch.Tensor:
    """Each weight's exploration std ``[P]`` as ``train/ball_in_cup.py`` sets it (the shipped demonstration's DMP)."""
    shipped_dmp = DMP.from_demonstration(shipped, demo.DT, n_basis=demo.N_BASIS, amplitude_scaling=False)
    return rollout_sensitivity_std(shipped_dmp, check.horizon, check.dt, sigma_q)


def measure(drifts, starts: int, sigma_q: float, shipped: torch.Tensor, draws: int = 0) -> dict:
    """``"rows"``: one per drift (m) of ``drifts``, its imitation success over ``starts`` check starts and both
    distances; with ``draws`` > 0, ``"sensitivity"``: ``sensitivity`` of the catching swing's and the shipped
    demonstration's DMPs (see the module docstring). ``shipped`` ``[T, 7]`` is the shipped demonstration, equal to
    the last drift's swing."""
    robot = Robot.load("arm7")
    controller = _controller(robot)
    check = _check_env(robot, starts)
    caught, drifted = drift_family(check, controller, starts, shipped, drifts[-1])
    std = _exploration_std(shipped, check, sigma_q)
    w_catch, w_shipped = _weights(caught), _weights(shipped)
    rows = []
    for delta in drifts:
        q = drifted(delta)
        w = _weights(q)
        success = round(demo.imitation_success(check, controller, q), 6)  # a float32 mean of starts / 100
        rows.append({"drift_m": float(delta), "imitation_success": success,
                     "distance_std": ((w - w_catch) / std).norm().item(),
                     "distance_to_shipped_std": ((w - w_shipped) / std).norm().item()})
    if draws < 1:
        return {"rows": rows}
    dmps = {name: DMP.from_demonstration(q, demo.DT, n_basis=demo.N_BASIS, amplitude_scaling=False)
            for name, q in (("catching swing", caught), ("shipped demonstration", shipped))}
    jacobian, point = crossing_jacobian(robot, controller, dmps["catching swing"], std)
    direction = (w_shipped - w_catch) / std
    return {"rows": rows, "sensitivity": {
        "crossing_cm": 100 * point.norm().item(),
        "jacobian_singular_values_cm": (100 * torch.linalg.svdvals(jacobian)).tolist(),
        "drift_direction_cm": 100 * (jacobian @ (direction / direction.norm())).norm().item(),
        "draws": {name: exploration_draws(robot, controller, dmp, std, sigma_q, draws) for name, dmp in dmps.items()}}}


def crossings(env, controller, dmp: DMP, theta: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Run the DMP ``dmp`` with the weights ``theta`` ``[N, P]`` (one per simulation of ``env``, ``N`` of them) from
    the starts of ``seed`` -> the first downward rim-plane crossing of the ball ``[N, 2]`` (m, rim frame; NaN where
    the ball never came down through the plane; interpolated between the control steps around it, as the task's
    reward is) and the catches ``[N]`` (bool)."""
    search = CandidateSearch(GaussianSearch(dmp.get_parameters(), 1.0), batch_size=env.num_envs)
    search.set(theta)
    policy = DMPPolicy(dmp, controller, env.dt, env.horizon, search=search, dynamics="sim")
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # episode e runs theta[e]
        episodes = env.rollout(env.horizon, policy, break_when_any_done=False)
    crossed = episodes["next", "crossed"][..., 0]  # [N, T], True from the crossing on
    first = crossed.double().argmax(1).clamp(min=1)  # the first control step after the crossing
    rows = torch.arange(env.num_envs)
    ball = episodes["next", "ball_rim"].double() - torch.tensor([0.0, 0.0, env.ball_radius], dtype=torch.float64)
    before, after = ball[rows, first - 1], ball[rows, first]  # the ball's lowest point, rim frame, around it
    point = torch.from_numpy(rim_crossing_point(before.numpy(), after.numpy())[1])  # as the task's reward takes it
    point[~crossed.any(1)] = float("nan")
    return point, episodes["next", "success"][:, -1, 0]


def crossing_jacobian(robot, controller, dmp: DMP, std: torch.Tensor, half_step: float = 0.5) -> tuple:
    """``d crossing / d (w / std)`` ``[2, P]`` (m per std) of ``dmp``'s weights ``w`` ``[P]`` by central differences
    of ``half_step`` std per weight, from the ball hanging still, and the crossing ``[2]`` (m) of ``w`` itself."""
    w = dmp.get_parameters()
    n = w.numel()
    eye = torch.eye(n, dtype=w.dtype)
    steps = half_step * torch.cat([eye, -eye, torch.zeros(1, n, dtype=w.dtype)])
    point, _ = crossings(_check_env(robot, 2 * n + 1, angle_noise=0.0, rate_noise=0.0), controller, dmp,
                         w + steps * std, seed=0)
    if point.isnan().any():
        raise ValueError("a weight moved by half a std made the ball miss the rim plane: the crossing has no derivative")
    return ((point[:n] - point[n:2 * n]) / (2 * half_step)).T, point[-1]


def exploration_draws(robot, controller, dmp: DMP, std: torch.Tensor, sigma_q: float, draws: int) -> dict:
    """``draws`` exploration draws ``w + (s / sigma_q) std eps`` around ``dmp``'s weights at each ``s`` of
    ``DRAW_SIGMA_Q`` (``std`` ``[P]`` the exploration std at ``sigma_q``; one perturbed start each) -> ``"rows"``: the
    fraction that catches and the median distance (cm) of their crossings from that of ``w`` from the ball hanging
    still, ``"crossing_cm"``: that crossing's distance from the cup's axis."""
    w = dmp.get_parameters()
    still, _ = crossings(_check_env(robot, 1, angle_noise=0.0, rate_noise=0.0), controller, dmp, w[None], seed=0)
    env, generator, rows = _check_env(robot, draws), torch.Generator().manual_seed(0), []
    for scale in DRAW_SIGMA_Q:
        eps = torch.randn(draws, w.numel(), generator=generator, dtype=w.dtype)
        point, catches = crossings(env, controller, dmp, w + eps * std * (scale / sigma_q), seed=1)
        rows.append({"sigma_q": scale, "catch_rate": catches.double().mean().item(),
                     "median_shift_cm": 100 * (point - still).norm(dim=-1).nanmedian().item()})
    return {"crossing_cm": 100 * still.norm().item(), "rows": rows}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--step", type=float, default=0.01, help="drift step (m; default 0.01)")
    parser.add_argument("--starts", type=int, default=100, help="check starts (default 100, the generator's)")
    parser.add_argument("--sigma-q", type=float, default=0.04, help="exploration scale (rad; default 0.04, the "
                        "script's)")
    parser.add_argument("--draws", type=int, default=200, help="exploration draws per sigma_q around each DMP "
                        "(default 200; 0: no sensitivity section)")
    parser.add_argument("--results-dir", type=Path, default=None,
                        help="where ball_in_cup_demo_distance.json goes (default: benchmarks/results)")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    if not 0 < args.step <= SHIPPED_DRIFT or args.starts < 1 or not args.sigma_q > 0 or args.draws < 0:
        parser.error(f"--step must lie in (0, {SHIPPED_DRIFT}], --starts be >= 1, --sigma-q > 0 and --draws >= 0")
    torch.set_num_threads(1)
    start = machine_info()
    drifts = [*np.arange(0.0, SHIPPED_DRIFT - 1e-9, args.step).round(6).tolist(), SHIPPED_DRIFT]
    measured = measure(drifts, args.starts, args.sigma_q, load_ball_in_cup_demo()["q"], args.draws)
    rows = measured["rows"]
    reaching = [row for row in rows if row["imitation_success"] >= 0.9]
    figures = {"rows": rows, "sigma_q": args.sigma_q, "starts": args.starts, "n_basis": demo.N_BASIS,
               "n_parameters": 7 * demo.N_BASIS, "shipped_drift_m": SHIPPED_DRIFT,
               "nearest_90_drift_m": reaching[-1]["drift_m"] if reaching else None,
               "nearest_90_distance_std": reaching[-1]["distance_to_shipped_std"] if reaching else None,
               "draws": args.draws, "sensitivity": measured.get("sensitivity")}
    write_result("ball_in_cup_demo_distance", figures, start=start, directory=args.results_dir)
    if not args.json:
        for row in rows:
            print(f"drift {100 * row['drift_m']:4.1f} cm: imitation catches on {row['imitation_success']:.0%}, "
                  f"{row['distance_std']:.1f} std from the catching swing, {row['distance_to_shipped_std']:.1f} from "
                  f"the shipped demonstration")
        found = figures["sensitivity"]
        if found is not None:
            print(f"catching swing: one std moves its crossing by up to {found['jacobian_singular_values_cm'][0]:.2f} "
                  f"cm, by {found['drift_direction_cm']:.2f} cm along the drift")
            for name, drawn in found["draws"].items():
                print(f"{name} (crossing {drawn['crossing_cm']:.2f} cm from the axis): its draws catch on " + ", ".join(
                    f"{r['catch_rate']:.0%} at sigma_q {r['sigma_q']}" for r in drawn["rows"]))
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
