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

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "mpskills" / "sim" / "data"
sys.path[:0] = [str(ROOT), str(DATA)]
import make_ball_in_cup_demo as demo  # noqa: E402  (the generator of the shipped demonstration)
from benchmarks.results import machine_info, write_result  # noqa: E402
from mpskills.control import ComputedTorqueController  # noqa: E402
from mpskills.policies import rollout_sensitivity_std  # noqa: E402
from mpskills.primitives import DMP  # noqa: E402
from mpskills.robots import Robot  # noqa: E402
from mpskills.sim import load_ball_in_cup_demo, make_env  # noqa: E402

SHIPPED_DRIFT = 0.14  # m: the generator's result for the shipped file (its printout; checked against the file)


def _weights(q: torch.Tensor) -> torch.Tensor:
    """The flat weights ``[P]`` of the DMP that imitates ``q`` ``[T, 7]`` as the generator and the script do."""
    return DMP.from_demonstration(q, demo.DT, n_basis=demo.N_BASIS, amplitude_scaling=False).get_parameters()


def distances(drifts, starts: int, sigma_q: float, shipped: torch.Tensor) -> list[dict]:
    """One row per drift (m) of ``drifts``: its imitation success over ``starts`` check starts and both distances
    (see the module docstring); ``shipped`` ``[T, 7]`` is the shipped demonstration, equal to the last drift's swing."""
    robot = Robot.load("arm7")
    controller = ComputedTorqueController(robot, kp=400.0, kd=40.0)  # the generator's and the script's gains
    check = make_env("ball_in_cup", robot=robot, num_envs=starts, q0=torch.from_numpy(demo.Q0), seed=0,
                     dynamics_observations=True)
    free = torch.tensor(demo.FREE, dtype=torch.float64)[None]
    found = demo.track(check, controller, free.expand(starts, -1, -1), seed=7)
    window = (found["slack"].nanmedian().item(), found["crossing"].nanmedian().item())
    caught = demo.swing(free)[0][0]
    forward = demo.forward_direction(check, caught[round(window[1] / demo.DT)])
    rebuilt = demo.drift(caught, drifts[-1] * forward, window)
    if not torch.equal(rebuilt, shipped):
        raise ValueError(f"the catching swing drifted by {drifts[-1]} m differs from the shipped demonstration by "
                         f"{(rebuilt - shipped).abs().max().item():.3g} rad: the generator and the file disagree")
    shipped_dmp = DMP.from_demonstration(shipped, demo.DT, n_basis=demo.N_BASIS, amplitude_scaling=False)
    std = rollout_sensitivity_std(shipped_dmp, check.horizon, check.dt, sigma_q)
    w_catch, w_shipped = _weights(caught), shipped_dmp.get_parameters()
    rows = []
    for delta in drifts:
        q = demo.drift(caught, delta * forward, window)
        w = _weights(q)
        success = round(demo.imitation_success(check, controller, q), 6)  # a float32 mean of starts / 100
        rows.append({"drift_m": float(delta), "imitation_success": success,
                     "distance_std": ((w - w_catch) / std).norm().item(),
                     "distance_to_shipped_std": ((w - w_shipped) / std).norm().item()})
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--step", type=float, default=0.01, help="drift step (m; default 0.01)")
    parser.add_argument("--starts", type=int, default=100, help="check starts (default 100, the generator's)")
    parser.add_argument("--sigma-q", type=float, default=0.04, help="exploration scale (rad; default 0.04, the "
                        "script's)")
    parser.add_argument("--results-dir", type=Path, default=None,
                        help="where ball_in_cup_demo_distance.json goes (default: benchmarks/results)")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    if not 0 < args.step <= SHIPPED_DRIFT or args.starts < 1 or not args.sigma_q > 0:
        parser.error(f"--step must lie in (0, {SHIPPED_DRIFT}], --starts be >= 1 and --sigma-q > 0")
    torch.set_num_threads(1)
    start = machine_info()
    drifts = [*np.arange(0.0, SHIPPED_DRIFT - 1e-9, args.step).round(6).tolist(), SHIPPED_DRIFT]
    rows = distances(drifts, args.starts, args.sigma_q, load_ball_in_cup_demo()["q"])
    reaching = [row for row in rows if row["imitation_success"] >= 0.9]
    figures = {"rows": rows, "sigma_q": args.sigma_q, "starts": args.starts, "n_basis": demo.N_BASIS,
               "n_parameters": 7 * demo.N_BASIS, "shipped_drift_m": SHIPPED_DRIFT,
               "nearest_90_drift_m": reaching[-1]["drift_m"] if reaching else None,
               "nearest_90_distance_std": reaching[-1]["distance_to_shipped_std"] if reaching else None}
    write_result("ball_in_cup_demo_distance", figures, start=start, directory=args.results_dir)
    if not args.json:
        for row in rows:
            print(f"drift {100 * row['drift_m']:4.1f} cm: imitation catches on {row['imitation_success']:.0%}, "
                  f"{row['distance_std']:.1f} std from the catching swing, {row['distance_to_shipped_std']:.1f} from "
                  f"the shipped demonstration")
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
