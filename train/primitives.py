"""Method comparison on motor primitives (Peters & Schaal, Neural Networks 2008, Sec. 4): the "via_point" task.

A planar 3-DOF arm (`planar3`) runs a joint-space DMP (zero forcing weights at the start: a straight
joint-space movement from the home configuration to the goal configuration) through a computed-torque
controller; the task rewards passing a task-space via point at half time and reaching the goal at rest
with little torque. Every method improves the DMP weights from the same initial policy with the same
episodic Gaussian exploration (`GaussianSearch`, fixed diagonal scale of about `--sigma-q` radians of joint
displacement per weight), the same episode budget and
the same seed, `--batch` episodes per iteration collected by `make_collector` (one batched environment, or
`--backend multiprocess|ray` over `--workers`: the same episodes on every backend):
finite differences (FD), REINFORCE, GPOMDP, the natural policy gradient (autograd Fisher-vector products),
eNAC, reward-weighted regression (RWR) and PoWER.

Each method gets its own TensorBoard run (`<logdir>/<method>`: return of the exploring episodes, return
and via-point/goal errors of the deterministic policy against learning episodes, from the initial policy at
step 0, learner statistics, the configuration in the Text and HParams tabs), checkpoints and learned skill
(`<logdir>/<method>/skill.pt`, which `train/evaluate.py <logdir>` replays); the
combined learning curves (deterministic return against episodes) are written to
`<logdir>/learning_curves.png`. `--resume <logdir>` resumes every method where its checkpoint left it,
and runs those an interrupted run had not reached.
Success of a method = its final deterministic policy passes the via point and stops at the goal
within `--tolerance` metres; `success_rate` is the fraction of methods that succeed.
"""

from __future__ import annotations

import copy
import functools
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/primitives.py` from a checkout: import as the package `train` (PEP 366)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "train"

import mpskills  # noqa: F401  (first: on a headless machine it selects MuJoCo's offscreen GL before mujoco loads)
import torch

from mpskills.control import ComputedTorqueController
from mpskills.learning import ENAC, GPOMDP, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce
from mpskills.logging import TensorBoardLogger
from mpskills.policies import DMPPolicy, GaussianSearch, steady_state_std
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import make_env
from .common import (CHECKPOINT_NAME, Run, add_collector_arguments, claim_logdir, envs_per_worker, evaluate_protocol,
                     learner_state, make_parser, positive_float, positive_int, print_summary, seed_everything,
                     torch_threads, usage_errors)

METHODS = {
    "fd": lambda search, kl: FiniteDifference(search, kl_bound=kl, ridge=1e-6),
    "reinforce": lambda search, kl: Reinforce(search, kl_bound=kl),
    "gpomdp": lambda search, kl: GPOMDP(search, kl_bound=kl),
    "natural_pg": lambda search, kl: NaturalPG(search, kl_bound=kl),
    "enac": lambda search, kl: ENAC(search, kl_bound=kl, ridge=1e-6),
    "rwr": lambda search, kl: RWR(search),
    "power": lambda search, kl: PoWER(search, transform="exponential"),
}


def build_parser():
    parser = make_parser("primitives", __doc__, episodes=600, video=False)
    parser.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=list(METHODS),
                        help="methods to compare (default all)")
    parser.add_argument("--batch", type=positive_int, default=20, help="episodes per iteration (default 20)")
    parser.add_argument("--n-basis", type=positive_int, default=5, help="basis functions per joint (default 5)")
    parser.add_argument("--sigma-q", type=positive_float, default=0.05,
                        help="exploration scale in joint radians per basis function (default 0.05)")
    parser.add_argument("--kl-bound", type=positive_float, default=1.0,
                        help="KL bound of the gradient methods (default 1.0)")
    parser.add_argument("--horizon", type=positive_int, default=100, help="control steps per episode (default 100)")
    parser.add_argument("--tolerance", type=positive_float, default=0.05,
                        help="via-point/goal tolerance in m (default 0.05)")
    add_collector_arguments(parser)
    parser.nested_runs = True  # <logdir>/<method> holds each method's run
    parser.add_check(_check_resume)
    parser.add_check(_check_horizon)
    parser.add_check(_check_methods)
    return parser


def _check_methods(parser, args) -> None:
    """Each method has one run directory, `<logdir>/<method>`: a method named twice would be run into its own run."""
    repeated = sorted({method for method in args.methods if args.methods.count(method) > 1})
    if repeated:
        parser.error(f"argument --methods: {', '.join(repeated)} named more than once (each method runs once, into "
                     f"<logdir>/<method>)")


def _check_horizon(parser, args) -> None:
    """The via point is passed at half the episode, at a control step >= 1: `--horizon` 2 or more."""
    if args.horizon < 2:
        parser.error(f"argument --horizon: the via point at half time needs at least 2 control steps, got {args.horizon}")


def _check_resume(parser, args) -> None:
    """`--resume` names a comparison's directory: one holding `<method>/checkpoint.pt` of some method and no run of its
    own (a method's directory, or another script's run, would get a whole new comparison written into it)."""
    if args.resume is None:
        return
    if not args.resume.is_dir() or (args.resume / CHECKPOINT_NAME).is_file() or not any(
            (args.resume / method / CHECKPOINT_NAME).is_file() for method in METHODS):
        parser.error(f"argument --resume: {args.resume} is not a directory of train/primitives.py (one holding "
                     f"<method>/{CHECKPOINT_NAME} for methods of {sorted(METHODS)}); a method's run resumes with its "
                     f"comparison's directory")


FIGURES = ("return", "via_error", "goal_error")


def initial_dmp(env, n_basis: int, device) -> DMP:
    """Zero-weight DMP from the home configuration to the joint configuration the task's goal was made from."""
    start = env.q0
    goal = start + torch.tensor([0.6, -0.6, 0.6], dtype=start.dtype)[: env.n_dofs]
    return DMP(env.n_dofs, n_basis, y0=start, goal=goal, tau=env.horizon * env.dt, dtype=torch.float64).to(device)


def train_method(method: str, args, robot) -> dict:
    """One method's learning run in its own log directory; returns its history and final evaluation."""
    method_args = copy.copy(args)
    method_args.logdir = args.logdir / method
    started = args.resume is not None and (args.resume / method / CHECKPOINT_NAME).is_file()
    method_args.resume = args.resume / method if started else None  # a method a killed run never reached starts
    method_args.overwrite = False  # _main has claimed (and with --overwrite emptied) the top directory
    seed_everything(args.seed)
    device, env_kwargs = args.device, {"horizon": args.horizon}
    # one collector worker's env (a picklable partial: the robot pickles as its description); the collector seeds it
    env_fn = functools.partial(make_env, "via_point", robot=robot, num_envs=envs_per_worker(args), device=device,
                               **env_kwargs)
    protocol = {"protocol": "via_point", "figures": list(FIGURES), "seed": args.seed, "episodes": 1}
    eval_env = make_env("via_point", robot=robot, num_envs=1, device=device, **env_kwargs)
    controller = ComputedTorqueController(robot, kp=400.0, kd=40.0).to(device)
    dmp = initial_dmp(eval_env, args.n_basis, device)
    mean = DMPPolicy(dmp, controller, eval_env.dt, eval_env.horizon).mean_theta()
    search = GaussianSearch(mean, steady_state_std(dmp, args.sigma_q), learn_std=False)
    policy = DMPPolicy(dmp, controller, eval_env.dt, eval_env.horizon, search=search)
    learner = METHODS[method](search, args.kl_bound)
    stateful = {"search": search, "controller": controller, **learner_state(learner)}  # the gains travel too
    run = Run(method_args, f"primitives/{method}", stateful=stateful, episodes_per_iteration=args.batch,
              config={"method": method, "batch": args.batch, "n_basis": args.n_basis, "sigma_q": args.sigma_q,
                      "kl_bound": args.kl_bound, "horizon": args.horizon})
    iterations = args.iterations if args.iterations is not None else max(1, args.episodes // args.batch)
    final = evaluate_protocol(protocol, eval_env, policy)
    run.log_baseline({f"eval/{name}": final[name] for name in FIGURES})
    with run.collector(env_fn, policy, iterations) as batches:
        for iteration, episodes in zip(run.iterations(iterations), batches):
            stats = learner.update(episodes)
            final = evaluate_protocol(protocol, eval_env, policy)
            run.record(iteration, {"return/mean": stats["return_mean"], "return/std": stats["return_std"],
                                   **{f"eval/{name}": final[name] for name in FIGURES},
                                   "episodes": (iteration + 1) * args.batch, "exploration/scale": search.stddev.mean(),
                                   **{f"learner/{k}": v for k, v in stats.items()
                                      if k not in ("return_mean", "return_std")}})
            run.logger.log_histograms({"mean": search.mean, "std": search.stddev}, run.step(iteration), prefix="search")
    final = {name: final[name] for name in FIGURES}
    run.save_skill(policy, task="via_point", env_kwargs=env_kwargs, evaluation=protocol)
    success = final["via_error"] <= args.tolerance and final["goal_error"] <= args.tolerance
    summary = run.finish({**final, "success": success, "episodes": iterations * args.batch}, echo=False)
    return {"history": run.history, "final": {key: summary[key] for key in final}, "success": summary["success"],
            "wall_s": summary["wall_s"], "episodes": summary["episodes"]}


def plot_curves(results: dict, batch: int, path: Path):
    """Deterministic return against learning episodes, one line per method; saved to `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6, 4))
    for method, result in results.items():
        curve = result["history"]["eval/return"]
        axes.plot([batch * (i + 1) for i in range(len(curve))], curve, label=method)
    axes.set(xlabel="episodes", ylabel="return of the deterministic policy", yscale="symlog",
             title="via_point on planar3: same budget, same seed")
    axes.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    return figure


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    with torch_threads(args.threads), usage_errors(parser):
        return _main(args)


def _main(args) -> dict:
    if args.resume is not None:
        args.logdir = args.resume
    else:
        args.logdir = claim_logdir(args.logdir, "primitives", overwrite=args.overwrite, nested=True)
    robot = Robot.load("planar3")
    results = {method: train_method(method, args, robot) for method in args.methods}
    png = args.logdir / "learning_curves.png"
    with TensorBoardLogger(args.logdir, purge_step=0) as logger:  # a resumed run's figure replaces the last one
        logger.log_figure("learning_curves", plot_curves(results, args.batch, png), 0)
    result = {
        "success_rate": sum(r["success"] for r in results.values()) / len(results),
        "episodes": max(r["episodes"] for r in results.values()),
        "returns": {m: round(r["final"]["return"], 4) for m, r in results.items()},
        "via_errors": {m: round(r["final"]["via_error"], 4) for m, r in results.items()},
        "goal_errors": {m: round(r["final"]["goal_error"], 4) for m, r in results.items()},
        "learning_curves": str(png),
        "wall_s": round(sum(r["wall_s"] for r in results.values()), 3),
        "logdir": str(args.logdir),
    }
    print_summary(result, args.json)
    return result


if __name__ == "__main__":
    main()
