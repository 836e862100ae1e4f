"""Simulation throughput: env-steps/s of the batched MuJoCo stack, from the bare physics to the collectors, and
the T-ball training iteration on one and two workers.

At ``num_envs`` simulations and ``horizon`` control steps (frame_skip MuJoCo substeps each) of the
``via_point`` task, for planar3 and arm7:

(a) raw: a bare ``mujoco.batch`` step loop with zero torque (the floor: physics only);
(b) rollout: ``env.rollout`` with the DMP + PD-plus-gravity policy;
(c) collector: ``make_collector(..., backend="local")`` with that policy, one batch of ``num_envs`` episodes;
(d) multiprocess: ``make_collector(..., backend="multiprocess")`` with ``--workers`` workers of
    ``num_envs / workers`` envs;
(e) ray (arm7): ``make_collector(..., backend="ray")`` with ``--ray-workers`` remote collectors on a local
    ``ray.cluster_utils.Cluster`` of as many nodes of one CPU each (the scale-out path, on one machine);
(f) the T-ball training iteration: ``--tball-episodes`` episodes of ``make_env("tball")`` on arm7 with the
    joint-space skill of ``train/tball.py`` at its defaults (the imitated swing's DMP executed by computed torque,
    ``GaussianSearch`` exploration), collected through ``make_collector``, plus one ``ENAC`` update on the batch;
    seconds per iteration on the local backend (the env's MuJoCo threads at their default, all cores, and at
    one) and on the multiprocess backend with 1 and 2 workers of one core's worth each (one MuJoCo thread and one
    torch thread per worker: the strong scaling of the same batch from one core to two). ``--only-tball`` runs (f)
    alone.

In (d) and (e) every worker's env runs ``cores / workers`` MuJoCo threads and one torch thread (TorchRL's default
for its workers), so that the workers do not oversubscribe the cores. The controller compensates the simulator's own
``h(q, q')`` (``dynamics="sim"``, read from the env's ``"bias_forces"``); with ``--torch-dynamics``,
``*_torchdyn`` repeats (b) and (c) with the gravity torques of the ``Robot``'s torch rigid-body model
(``dynamics="robot"``), which adds its cost per step.

Env-steps = simulations x control steps. Each figure is the median of ``--repeats`` timed runs after one warm-up,
(a)-(c) interleaved round by round so that they share the machine's load, and likewise the variants of (f)
(``--tball-iterations`` rounds after each collector's first batch and one untimed round); (f) runs
``--tball-runs`` times with new worker processes, and its figures are the medians over those runs (each run's in
``tball_run_figures``): where the workers land on a shared machine's cores moves a run's 2-worker time by more than
its iterations vary. Start-up: seconds from
the ``make_collector`` call to the collector object (``construct_s_<backend>``) and to its first batch of arm7 episodes
(``startup_s_<backend>``, collecting that batch included); TorchRL starts worker processes with ``--start-method``
(default spawn: every worker imports torch, TorchRL and MuJoCo afresh; forkserver: they fork from a server that
imported mpskills once). The last line printed is one JSON object; ``collector_over_raw_arm7`` = (c) / (a),
``ray_over_local_arm7`` = (e) / (c) on arm7 (a local collector timed in the same rounds as (e));
``tball_iteration_speedup_2_workers`` = 1-worker / 2-worker time per T-ball iteration (each worker one core's worth,
as above: the issue's "T-ball training iteration at 1 and 2 workers"); ``tball_iteration_2_workers_over_local`` =
the in-process local backend at its default (MuJoCo threaded over all cores) / 2-worker time. Where (f)'s time goes:
the seconds inside MuJoCo's batch step (one thread) while its episodes run (``tball_physics_s``, and ``_half`` for
one of two workers) against the local 1-thread iteration; the rest (``tball_iteration_s_not_physics``) is paid per
control step, not per episode, so every worker pays it whole, and ``tball_speedup_bound_2_workers`` = local
1-thread time / (rest + half the physics) bounds what two workers can gain.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import mujoco
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.results import machine_info, write_result  # noqa: E402
from mujoco.batch import Batch

from mpskills.collect import make_collector
from mpskills.control import PDGravityController
from mpskills.policies import DMPPolicy, GaussianSearch
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import load_swing_demo, make_env
from train.tball import JOINT_DEFAULTS, METHODS, N_BASIS, Skill


def _median_rates(runs: dict, n_steps: int, repeats: int) -> dict:
    """Env-steps/s of each callable in ``runs``, median over ``repeats`` rounds that run them in turn.

    Interleaving exposes every variant to the same machine load, so their ratios stay meaningful on a
    shared machine. One untimed warm-up round first (thread pools, caches, trajectory bases).
    """
    return {name: n_steps / t for name, t in _median_times(runs, repeats, warm_up=True).items()}


def _median_times(runs: dict, repeats: int, warm_up: bool) -> dict:
    """Seconds of each callable in ``runs``, median over ``repeats`` rounds that run them in turn (after one
    untimed round if ``warm_up``)."""
    times = {name: [] for name in runs}
    for round_ in range(repeats + warm_up):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            if round_ or not warm_up:
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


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


def worker_env_fn(env_fn, workers: int):
    """``env_fn`` for one of ``workers`` workers: ``1 / workers`` of its simulations on ``cores / workers`` MuJoCo
    threads (at least one), so that the workers together use the machine's cores once."""
    num_envs = env_fn.keywords["num_envs"]
    if num_envs % workers:
        raise ValueError(f"workers must divide num_envs = {num_envs}, got {workers}")
    return functools.partial(env_fn, num_envs=num_envs // workers, nthread=max(1, (os.cpu_count() or 1) // workers))


def start(make) -> tuple:
    """Build a collector with ``make()`` and take its first batch.

    Returns ``(collector, next_batch, construct_s, startup_s)``: ``next_batch()`` yields the following batches;
    seconds from the call to the collector object and to its first batch.
    """
    begin = time.perf_counter()
    collector = make()
    built = time.perf_counter()
    batches = iter(collector)
    next(batches)
    return collector, functools.partial(next, batches), built - begin, time.perf_counter() - begin


def shutdown(collector) -> None:
    """``collector.shutdown()``, keeping this process's torch threads (TorchRL's multiprocess shutdown raises them)."""
    threads = torch.get_num_threads()
    collector.shutdown()
    torch.set_num_threads(threads)


def bench_robot(robot: str, num_envs: int, horizon: int, repeats: int, workers: int, torch_dynamics: bool) -> tuple:
    """Rates (a)-(d) with the simulator's h in the controller; (b), (c) again with the Robot's torch model.

    Returns ``(rates, startup)``: env-steps/s by variant, and ``{backend: (construct_s, startup_s)}`` of (c), (d).
    """
    runs, collectors, startup = {}, [], {}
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
        collector, runs["collector" + suffix], *seconds = start(lambda: make_collector(env_fn, policy, num_envs))
        collectors.append(collector)
        if dynamics == "sim":
            startup["local"] = seconds
    out = _median_rates(runs, num_envs * horizon, repeats)
    for collector in collectors:
        collector.shutdown()
    if workers:
        multi, run, *startup["multiprocess"] = start(lambda: make_collector(
            worker_env_fn(sim_fn, workers), sim_policy, num_envs, backend="multiprocess", num_workers=workers,
            num_threads=torch.get_num_threads()))
        out.update(_median_rates({"multiprocess": run}, num_envs * horizon, repeats))
        shutdown(multi)
    return out, startup


def bench_ray(robot: str, num_envs: int, horizon: int, repeats: int, nodes: int) -> tuple:
    """(e): env-steps/s of the Ray collector with one remote collector per node of a local ``nodes``-node cluster
    (one CPU each), interleaved round by round with the local collector (c) of the same episodes.

    Returns ``({"ray": rate, "local": rate}, start-up)``, start-up the seconds to start the cluster
    (``ray_cluster_start_s``) and from ``make_collector`` to the collector and its first batch; the cluster is
    shut down after.
    """
    import ray
    from ray.cluster_utils import Cluster

    begin = time.perf_counter()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        for _ in range(nodes - 1):
            cluster.add_node(num_cpus=1)
        ray.init(address=cluster.address, log_to_driver=False)
        startup = {"ray_cluster_start_s": time.perf_counter() - begin}
        env_fn = functools.partial(make_env, "via_point", robot=robot, num_envs=num_envs, horizon=horizon,
                                   dynamics_observations=True)
        policy = _policy(env_fn(), "sim")
        remote, runs = None, {}
        try:
            remote, runs["ray"], startup["construct_s_ray"], startup["startup_s_ray"] = start(
                lambda: make_collector(  # total_batches: RayCollector yields nothing when endless
                    worker_env_fn(env_fn, nodes), policy, num_envs, backend="ray", num_workers=nodes,
                    ray_address=cluster.address, total_batches=repeats + 2))
            local, runs["local"], *_ = start(lambda: make_collector(env_fn, policy, num_envs))
            rates = _median_rates(runs, num_envs * horizon, repeats)
            local.shutdown()
        finally:
            if remote is not None:
                remote.shutdown()
    finally:
        ray.shutdown()
        cluster.shutdown()
    return rates, startup


def tball_skill(horizon: int) -> tuple:
    """The joint-space T-ball skill at ``train/tball.py``'s defaults: ``(env_fn, policy, learner)``.

    ``env_fn`` builds the tee scene with arm7 and its bat (``num_envs`` to be set); the policy executes the imitated
    swing's DMP by computed torque with the simulator's model (the env's ``mass_matrix``, ``bias_forces``) and
    explores by ``GaussianSearch`` over its weights; the learner is eNAC at its T-ball setting.
    """
    robot = Robot.load("arm7")
    env_fn = functools.partial(make_env, "tball", robot=robot, horizon=horizon, dynamics_observations=True)
    args = SimpleNamespace(space="joint", controller="analytic", dynamics="sim", device=torch.device("cpu"),
                           n_basis=N_BASIS["joint"], **JOINT_DEFAULTS)
    skill = Skill(args, robot, env_fn(num_envs=1), load_swing_demo(), None)
    search = GaussianSearch(skill.primitive.get_parameters(), skill.std, learn_std=False)
    make_learner, setting, default = METHODS["enac"]
    return env_fn, skill.policy(search), make_learner(search, SimpleNamespace(**{setting: default}))


# name -> (backend, workers, each env's MuJoCo threads: None = the env's default, all cores)
TBALL_VARIANTS = {
    "local": ("local", 1, None),
    "local_1_thread": ("local", 1, 1),
    "multiprocess_1": ("multiprocess", 1, 1),
    "multiprocess_2": ("multiprocess", 2, 1),
}


def bench_tball(episodes: int, horizon: int, iterations: int, variants: dict = TBALL_VARIANTS, seed: int = 0) -> dict:
    """(f): seconds per T-ball training iteration (collect ``episodes`` episodes, one eNAC update) of each of
    ``variants`` (as ``TBALL_VARIANTS``), median over ``iterations`` rounds after each collector's first batch and one
    untimed round (a worker's first batches after its start run slower), the variants interleaved round by round; and
    each variant's start-up (to its first batch)."""
    runs, collectors, out = {}, [], {}
    for name, (backend, workers, nthread) in variants.items():
        env_fn, policy, learner = tball_skill(horizon)
        if episodes % workers:
            raise ValueError(f"variants: {name} has {workers} workers, which must divide episodes = {episodes}")
        env_fn = functools.partial(env_fn, num_envs=episodes // workers, **({} if nthread is None else {"nthread": nthread}))
        kwargs = {} if backend == "local" else {"num_threads": torch.get_num_threads()}
        collector, next_batch, _, out[f"tball_startup_s_{name}"] = start(lambda: make_collector(
            env_fn, policy, episodes, backend, num_workers=workers, seed=seed, **kwargs))
        collectors.append(collector)
        runs[name] = lambda next_batch=next_batch, learner=learner: learner.update(next_batch())
    for name, seconds in _median_times(runs, iterations, warm_up=True).items():
        out[f"tball_iteration_s_{name}"] = seconds
    for collector in collectors:
        shutdown(collector)
    return out


def tball_runs(runs: int, episodes: int, horizon: int, iterations: int) -> dict:
    """(f) ``runs`` times, each with new collectors (new worker processes, placed on the cores anew): every figure
    of ``bench_tball`` and the ratios ``tball_iteration_speedup_2_workers`` (1-worker / 2-worker time) and
    ``tball_iteration_2_workers_over_local`` (local default / 2-worker time) is the median over the runs of that
    run's figure; ``tball_run_figures`` lists each run's figures and ratios (a run's medians are over its
    iterations)."""
    each = []
    for _ in range(runs):
        run = bench_tball(episodes, horizon, iterations)
        run["tball_iteration_speedup_2_workers"] = (
            run["tball_iteration_s_multiprocess_1"] / run["tball_iteration_s_multiprocess_2"])
        run["tball_iteration_2_workers_over_local"] = (
            run["tball_iteration_s_local"] / run["tball_iteration_s_multiprocess_2"])
        each.append(run)
    out = {key: statistics.median(run[key] for run in each) for key in each[0]}
    out["tball_run_figures"] = [{key: round(value, 3) for key, value in run.items()} for run in each]
    return out


class _TimedSteps:
    """An env's ``mujoco.batch.Batch`` whose ``step`` calls add up their seconds in ``seconds``."""

    def __init__(self, batch):
        self.batch, self.seconds = batch, 0.0

    def step(self, *args, **kwargs):
        begin = time.perf_counter()
        try:
            return self.batch.step(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - begin

    def __getattr__(self, name):
        return getattr(self.batch, name)


def tball_physics(episodes: int, horizon: int, repeats: int) -> dict:
    """The physics of (f) alone: seconds inside MuJoCo's batch step (one thread) during ``env.rollout`` of (f)'s
    exploring policy, for all ``episodes`` simulations (``tball_physics_s``) and for one of two workers' halves
    (``tball_physics_s_half``); median of ``repeats`` rollouts after one warm-up."""
    env_fn, policy, _ = tball_skill(horizon)
    out = {}
    for suffix, n in (("", episodes), ("_half", episodes // 2)):
        env = env_fn(num_envs=n, nthread=1, seed=0)
        env.batch = timed = _TimedSteps(env.batch)
        seconds = []
        for _ in range(repeats + 1):
            timed.seconds = 0.0
            with torch.no_grad():
                env.rollout(horizon, policy, break_when_any_done=False)
            seconds.append(timed.seconds)
        out[f"tball_physics_s{suffix}"] = statistics.median(seconds[1:])
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="multiprocess workers (0 skips (d))")
    parser.add_argument("--ray-workers", type=int, default=2,
                        help="(e): nodes of one CPU in the local Ray cluster, one remote collector each (0 skips (e))")
    parser.add_argument("--robots", nargs="+", default=["planar3", "arm7"])
    parser.add_argument("--torch-dynamics", action="store_true",
                        help="also time (b), (c) with the Robot's torch dynamics in the controller (slow)")
    parser.add_argument("--tball-episodes", type=int, default=50, help="(f): episodes per T-ball iteration")
    parser.add_argument("--tball-horizon", type=int, default=120, help="(f): control steps per T-ball episode")
    parser.add_argument("--tball-iterations", type=int, default=10,
                        help="(f): timed iterations per variant, after the first batch and one untimed round (0 skips "
                             "(f))")
    parser.add_argument("--tball-runs", type=int, default=3,
                        help="(f): runs, each with new worker processes; its figures are the medians over the runs "
                             "(default 3)")
    parser.add_argument("--only-tball", action="store_true",
                        help="run (f) alone (no robots, workers or Ray), into sim_tball.json (sim.json keeps the full "
                             "run)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this process (default 1)")
    parser.add_argument("--start-method", choices=("spawn", "forkserver"), default="spawn",
                        help="how worker processes start (default spawn, TorchRL's; forkserver preloads mpskills; "
                             "make_collector refuses fork)")
    parser.add_argument("--results-dir", type=Path, default=None, help="where sim.json goes (default: benchmarks/results)")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    if args.only_tball:
        if not args.tball_iterations:
            parser.error("argument --only-tball: (f) needs --tball-iterations > 0")
        args.robots, args.workers, args.ray_workers = [], 0, 0
    if args.tball_runs < 1:
        parser.error(f"argument --tball-runs: must be >= 1, got {args.tball_runs}")
    if args.ray_workers and "arm7" not in args.robots:
        parser.error("argument --ray-workers: (e) runs on arm7 and is measured against its (c): add arm7 to --robots")
    if args.workers or args.tball_iterations:
        multiprocessing.set_start_method(args.start_method, force=True)
        if args.start_method == "forkserver":  # the server imports the library once; every worker forks from it
            multiprocessing.set_forkserver_preload(["mpskills.collect", "mpskills.sim", "mpskills.policies",
                                                    "mpskills.control"])
    torch.set_num_threads(args.threads)
    machine = machine_info()
    results, summary = {}, {}
    for robot in args.robots:
        rates, startup = bench_robot(robot, args.num_envs, args.horizon, args.repeats, args.workers,
                                     args.torch_dynamics)
        for name, rate in rates.items():
            results[f"{name}_{robot}"] = rate
        if robot == "arm7":
            for backend, (construct_s, startup_s) in startup.items():
                summary.update({f"construct_s_{backend}": construct_s, f"startup_s_{backend}": startup_s})
        if not args.json:
            print(f"{robot}: " + ", ".join(f"{k} {v:,.0f} env-steps/s" for k, v in rates.items()), flush=True)
    if args.ray_workers:
        ray_rates, ray_startup = bench_ray("arm7", args.num_envs, args.horizon, args.repeats, args.ray_workers)
        results["ray_arm7"] = ray_rates["ray"]
        summary.update(ray_startup, ray_over_local_arm7=round(ray_rates["ray"] / ray_rates["local"], 3))
    summary.update({f"{k}_steps_per_s": round(v) for k, v in results.items()})
    for robot in args.robots:
        for variant in ("", "_torchdyn"):
            if f"collector{variant}_{robot}" in results:
                ratio = results[f"collector{variant}_{robot}"] / results[f"raw_{robot}"]
                summary[f"collector_over_raw{variant}_{robot}"] = round(ratio, 3)
    if args.tball_iterations:
        tball = tball_runs(args.tball_runs, args.tball_episodes, args.tball_horizon, args.tball_iterations)
        summary.update(tball)
        physics = tball_physics(args.tball_episodes, args.tball_horizon, args.tball_iterations)
        summary.update(physics)
        # what is not physics (per-step Python: env, policy, TensorDicts, collector) runs whole in every worker
        rest = tball["tball_iteration_s_local_1_thread"] - physics["tball_physics_s"]
        summary["tball_iteration_s_not_physics"] = rest
        summary["tball_speedup_bound_2_workers"] = tball["tball_iteration_s_local_1_thread"] / (
            rest + physics["tball_physics_s_half"])
        if not args.json:
            print("T-ball iteration: " + ", ".join(f"{k.removeprefix('tball_iteration_s_')} {v:.3f} s"
                                                   for k, v in tball.items() if k.startswith("tball_iteration_s_")))
    summary = {k: round(v, 3) if isinstance(v, float) else v for k, v in summary.items()}
    summary.update(num_envs=args.num_envs, horizon=args.horizon, repeats=args.repeats, workers=args.workers,
                   ray_workers=args.ray_workers, tball_episodes=args.tball_episodes, tball_horizon=args.tball_horizon,
                   tball_iterations=args.tball_iterations, tball_runs=args.tball_runs,
                   torch_threads=torch.get_num_threads(), start_method=args.start_method)
    write_result("sim_tball" if args.only_tball else "sim", summary, start=machine, directory=args.results_dir)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
