"""Simulation throughput: env-steps/s of the batched MuJoCo stack, from the bare physics to the collectors.

At ``num_envs`` simulations and ``horizon`` control steps (frame_skip MuJoCo substeps each) of the
``via_point`` task, for planar3 and arm7:

(a) raw: a bare ``mujoco.batch`` step loop with zero torque (the floor: physics only);
(b) rollout: ``env.rollout`` with the DMP + PD-plus-gravity policy;
(c) collector: ``make_collector(..., backend="local")`` with that policy, one batch of ``num_envs`` episodes;
(d) multiprocess: ``make_collector(..., backend="multiprocess")`` with 2 workers of ``num_envs / 2`` envs.

The controller compensates the simulator's own ``h(q, q')`` (``dynamics="sim"``, read from the env's
``"bias_forces"``); with ``--torch-dynamics``, ``*_torchdyn`` repeats (b) and (c) with the gravity torques
of the ``Robot``'s torch rigid-body model (``dynamics="robot"``), which adds its cost per step.

Env-steps = simulations x control steps. Each figure is the median of ``--repeats`` timed runs after one
warm-up, (a)-(c) interleaved round by round so that they share the machine's load. The last line printed is one JSON object; ``collector_over_raw_arm7`` = (c) / (a) on arm7.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.results import machine_info, write_result  # noqa: E402
from mujoco.batch import Batch

from mpskills.collect import make_collector
from mpskills.control import PDGravityController
from mpskills.policies import DMPPolicy
from mpskills.primitives import DMP
from mpskills.sim import make_env


def _median_rates(runs: dict, n_steps: int, repeats: int) -> dict:
    """Env-steps/s of each callable in ``runs``, median over ``repeats`` rounds that run them in turn.

    Interleaving exposes every variant to the same machine load, so their ratios stay meaningful on a
    shared machine. One untimed warm-up round first (thread pools, caches, trajectory bases).
    """
    times = {name: [] for name in runs}
    for round_ in range(repeats + 1):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            if round_:
                times[name].append(time.perf_counter() - start)
    return {name: n_steps / statistics.median(t) for name, t in times.items()}


def _policy(env, dynamics: str) -> DMPPolicy:
    """A DMP from the home configuration to 0.3 rad away in every joint, executed by PD plus gravity."""
    robot, q0 = env.robot, env.q0
    dmp = DMP(robot.n_dofs, 10, goal=q0 + 0.3, y0=q0, tau=env.horizon * env.dt, dtype=torch.float64)
    controller = PDGravityController.from_bandwidth(robot, q0)
    return DMPPolicy(dmp, controller, env.dt, env.horizon, dynamics=dynamics)


def raw_loop(env) -> None:
    """The floor: ``horizon`` zero-torque steps of a bare persistent ``mujoco.batch`` of the env's model."""
    batch = Batch(env.model, env.num_envs, persistent=True)
    batch.bind("qpos")[:, env._qadr] = env.q0.numpy()
    batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
    qfrc = batch.bind("qfrc_applied")
    for _ in range(env.horizon):
        qfrc[:] = 0.0
        batch.step(nstep=env.frame_skip, stage=mujoco.mjtStage.mjSTAGE_VEL)


def bench_robot(robot: str, num_envs: int, horizon: int, repeats: int, workers: int, torch_dynamics: bool) -> dict:
    """Rates (a)-(d) with the simulator's h in the controller; (b), (c) again with the Robot's torch model."""
    runs, collectors = {}, []
    for dynamics in ("sim", "robot") if torch_dynamics else ("sim",):
        suffix = "" if dynamics == "sim" else "_torchdyn"
        env_fn = functools.partial(make_env, "via_point", robot=robot, num_envs=num_envs, horizon=horizon,
                                   dynamics_observations=dynamics == "sim")
        env = env_fn()
        policy = _policy(env, dynamics)
        if dynamics == "sim":
            runs["raw"] = functools.partial(raw_loop, env)
            sim_fn, sim_policy = env_fn, policy
        runs["rollout" + suffix] = functools.partial(env.rollout, horizon, policy, break_when_any_done=False)
        collectors.append(make_collector(env_fn, policy, num_envs, backend="local"))
        runs["collector" + suffix] = functools.partial(next, iter(collectors[-1]))
    out = _median_rates(runs, num_envs * horizon, repeats)
    for collector in collectors:
        collector.shutdown()
    if workers:
        worker_fn = functools.partial(sim_fn, num_envs=num_envs // workers)
        multi = make_collector(worker_fn, sim_policy, num_envs, backend="multiprocess", num_workers=workers)
        out.update(_median_rates({"multiprocess": functools.partial(next, iter(multi))}, num_envs * horizon, repeats))
        multi.shutdown()
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="multiprocess workers (0 skips (d))")
    parser.add_argument("--robots", nargs="+", default=["planar3", "arm7"])
    parser.add_argument("--torch-dynamics", action="store_true",
                        help="also time (b), (c) with the Robot's torch dynamics in the controller (slow)")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    start = machine_info()
    results = {}
    for robot in args.robots:
        rates = bench_robot(robot, args.num_envs, args.horizon, args.repeats, args.workers, args.torch_dynamics)
        for name, rate in rates.items():
            results[f"{name}_{robot}"] = rate
        if not args.json:
            print(f"{robot}: " + ", ".join(f"{k} {v:,.0f} env-steps/s" for k, v in rates.items()), flush=True)
    summary = {f"{k}_steps_per_s": round(v) for k, v in results.items()}
    for robot in args.robots:
        for variant in ("", "_torchdyn"):
            if f"collector{variant}_{robot}" in results:
                ratio = results[f"collector{variant}_{robot}"] / results[f"raw_{robot}"]
                summary[f"collector_over_raw{variant}_{robot}"] = round(ratio, 3)
    summary.update(num_envs=args.num_envs, horizon=args.horizon, repeats=args.repeats,
                   torch_threads=torch.get_num_threads())
    write_result("sim", summary, start=start)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
