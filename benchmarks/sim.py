"""Simulation throughput: env-steps/s of the batched MuJoCo stack, from the bare physics to the collectors.

At ``num_envs`` simulations and ``horizon`` control steps (frame_skip MuJoCo substeps each) of the
``via_point`` task, for planar3 and arm7:

(a) raw: a bare ``mujoco.batch`` step loop with zero torque (the floor: physics only);
(b) rollout: ``env.rollout`` with the DMP + PD-plus-gravity policy;
(c) collector: ``make_collector(..., backend="local")`` with that policy, one batch of ``num_envs`` episodes;
(d) multiprocess: ``make_collector(..., backend="multiprocess")`` with 2 workers of ``num_envs / 2`` envs.

Env-steps = simulations x control steps. Each figure is the median of ``--repeats`` timed runs after one
warm-up. The last line printed is one JSON object; ``collector_over_raw_arm7`` = (c) / (a) on arm7.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch

from mpskills.collect import make_collector
from mpskills.control import PDGravityController
from mpskills.policies import DMPPolicy
from mpskills.primitives import DMP
from mpskills.sim import make_env


def _median_rate(run, n_steps: int, repeats: int) -> float:
    run()  # warm-up: thread pools, caches, trajectory basis
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return n_steps / statistics.median(times)


def _policy(env) -> DMPPolicy:
    """A DMP from the home configuration to 0.3 rad away in every joint, executed by PD plus gravity."""
    robot, q0 = env.robot, env.q0
    dmp = DMP(robot.n_dofs, 10, goal=q0 + 0.3, y0=q0, tau=env.horizon * env.dt, dtype=torch.float64)
    controller = PDGravityController.from_bandwidth(robot, q0)
    return DMPPolicy(dmp, controller, env.dt, env.horizon)


def raw_loop(env) -> None:
    """The floor: ``horizon`` zero-torque steps of a bare persistent ``mujoco.batch`` of the env's model."""
    batch = Batch(env.model, env.num_envs, persistent=True)
    batch.bind("qpos")[:, env._qadr] = env.q0.numpy()
    batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
    qfrc = batch.bind("qfrc_applied")
    for _ in range(env.horizon):
        qfrc[:] = 0.0
        batch.step(nstep=env.frame_skip, stage=mujoco.mjtStage.mjSTAGE_VEL)


def bench_robot(robot: str, num_envs: int, horizon: int, repeats: int, workers: int) -> dict:
    env_fn = functools.partial(make_env, "via_point", robot=robot, num_envs=num_envs, horizon=horizon)
    env = env_fn()
    policy = _policy(env)
    steps = num_envs * horizon
    out = {"raw": _median_rate(lambda: raw_loop(env), steps, repeats)}
    out["rollout"] = _median_rate(lambda: env.rollout(horizon, policy, break_when_any_done=False), steps, repeats)
    local = make_collector(env_fn, policy, num_envs, backend="local")
    batches = iter(local)
    out["collector"] = _median_rate(lambda: next(batches), steps, repeats)
    local.shutdown()
    if workers:
        worker_fn = functools.partial(env_fn, num_envs=num_envs // workers)
        multi = make_collector(worker_fn, policy, num_envs, backend="multiprocess", num_workers=workers)
        batches = iter(multi)
        out["multiprocess"] = _median_rate(lambda: next(batches), steps, repeats)
        multi.shutdown()
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="multiprocess workers (0 skips (d))")
    parser.add_argument("--robots", nargs="+", default=["planar3", "arm7"])
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    results = {}
    for robot in args.robots:
        rates = bench_robot(robot, args.num_envs, args.horizon, args.repeats, args.workers)
        for name, rate in rates.items():
            results[f"{name}_{robot}"] = rate
        if not args.json:
            print(f"{robot}: " + ", ".join(f"{k} {v:,.0f} env-steps/s" for k, v in rates.items()), flush=True)
    summary = {f"{k}_steps_per_s": round(v) for k, v in results.items()}
    for robot in args.robots:
        summary[f"collector_over_raw_{robot}"] = round(results[f"collector_{robot}"] / results[f"raw_{robot}"], 3)
    summary.update(num_envs=args.num_envs, horizon=args.horizon, repeats=args.repeats,
                   torch_threads=torch.get_num_threads())
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
