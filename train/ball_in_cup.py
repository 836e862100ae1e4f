"""Ball-in-a-cup on arm7 (Kober & Peters, NIPS 2008; MLJ 2011): imitate the shipped swing, then improve it with PoWER.

1. Imitation: `DMP.from_demonstration` fits one discrete DMP per joint (`--n-basis` basis functions, no
   amplitude scaling: the swing starts and ends near the same pose) to the demonstration
   `mpskills/sim/data/ball_in_cup_demo.npz`, a swing that throws the ball over the rim but onto the rim's far
   side; a computed-torque controller on MuJoCo's mass matrix and bias forces (`dynamics="sim"`: the scene's,
   cup and ball included) executes the DMP's reference.
2. Evaluation of the deterministic policy (the search's mean): the success rate is the fraction of
   catches (ball in the cup at the horizon) over `--eval-episodes` start perturbations of the ball's
   swing (episodes 0 .. N-1 of the seed + 1: the same ones at every evaluation, none of them a learning
   start), every `--eval-every` learning episodes and at the end.
3. Episodic exploration over the DMP weights of all seven joints: `theta ~ N(mu, Sigma)` (`GaussianSearch`,
   diagonal), each weight's std moving the rolled-out joint reference by at most `--sigma-q` radians
   (`rollout_sensitivity_std`: a late basis function needs a far larger weight than an early one, since the
   forcing term fades with the phase). Each update, the learner asks for `--batch` parameter vectors
   (`learner.ask`: PoWER's unperturbed mean first, pycma's population for CMA-ES); each runs from `--starts`
   start perturbations (default 1) and its return is the mean over them (`learner.tell`);
   `--learning-starts still` starts every learning rollout with the ball hanging still (Kober & Peters' protocol;
   the evaluation keeps the perturbed starts). The episodes come
   from `make_collector` (`CandidateSearch` holds the batch's vectors; `--backend multiprocess|ray` over
   `--workers` gives the same episodes as the default local collection).
   `--method` picks the learner: `power` (default; Kober & Peters' protocol: one rollout per update,
   importance sampling over the 10 best rollouts so far; `--evaluations m` re-runs each vector of that pool from
   fresh starts until it has m runs, its return their mean; `--variance-pool` the best rollouts its exploration
   variance is refitted to, default 100 as published; `--pool-window W` keeps in both pools only the best of the
   last W rollouts, so that a return high by its start's luck is forgotten; default: all, as published;
   `--variance-floor F` the exploration variance's floor as a fraction of its start, default 0.1 as in Kober's
   code), `enac`, `reps`, `cmaes`, `rwr` (10 rollouts per
   update by default); `--step` sets the method's step setting (docs/experiments/ball_in_cup.md: the
   defaults were chosen on seeds 100-101).

The episode budget `--episodes` counts learning rollouts (every start of every candidate; default 200);
evaluation rollouts are reported apart. Reported: the final success rate, `first_catch_episode` (the learning
rollouts done when an exploring rollout first caught the ball: that rollout's number for one rollout per
update, else the end of its batch) and `episodes_to_90` (the learning rollouts done at the first evaluation
where the deterministic policy caught on at least 90 % of the starts). The learned skill is saved as
`<logdir>/skill.pt` (`train/evaluate.py <logdir>` replays it).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/ball_in_cup.py` from a checkout: import as the package `train` (PEP 366)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "train"

import mpskills  # noqa: F401  (first: on a headless machine it selects MuJoCo's offscreen GL before mujoco loads)
import torch

from mpskills.control import ComputedTorqueController
from mpskills.learning import CMAES, ENAC, REPS, RWR, PoWER
from mpskills.policies import CandidateSearch, DMPPolicy, GaussianSearch, rollout_sensitivity_std
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import load_ball_in_cup_demo, make_env
from .common import (Run, add_collector_arguments, episode_frames, evaluate_protocol, learner_state, make_parser,
                     positive_float, positive_int, seed_everything, torch_threads, usage_errors)

# method -> (learner class, its fixed arguments, default batch, the keyword --step sets, the default --step (None:
# the learner's own), chosen on seeds 100-101 (docs/experiments/ball_in_cup.md)); cmaes: --step scales the
# initial exploration
METHODS = {
    "power": (PoWER, {}, 1, "ess_fraction", None),
    "enac": (ENAC, {"ridge": 1e-6}, 10, "kl_bound", 1.0),  # ridge: fewer episodes per update than parameters
    "reps": (REPS, {}, 10, "epsilon", None),
    "cmaes": (CMAES, {}, 10, None, 0.5),
    "rwr": (RWR, {}, 10, "ess_fraction", 0.2),
}
SIGMA_Q = 0.04  # rad per basis function, chosen on seeds 100-101
# --learning-starts -> the learning env's start perturbation (BallInCupTask's half-widths; none given: the task's own)
LEARNING_STARTS = {"perturbed": {}, "still": {"angle_noise": 0.0, "rate_noise": 0.0}}


def make_learner(method: str, search: GaussianSearch, args):
    """The learner of `method` on `search`, with `--step` (if any) as its step setting."""
    cls, fixed, _, keyword, _ = METHODS[method]
    kwargs = dict(fixed)
    if keyword is not None and args.step is not None:
        kwargs[keyword] = args.step
    if method == "cmaes":
        kwargs.update(popsize=args.batch, seed=args.seed + 1)
    if method == "power":
        kwargs.update(evaluations=args.evaluations, n_best_variance=args.variance_pool, window=args.pool_window,
                      variance_bounds=(args.variance_floor, 10.0))
    return cls(search, **kwargs)


def learning_env_fn(args, robot, env_kwargs: dict):
    """One collector worker's learning env (a picklable partial: the robot pickles as its description; the collector
    seeds it), of `--batch x --starts / --workers` simulations, its starts as `--learning-starts` says."""
    num_envs = args.batch * args.starts // (args.workers or 1)
    return functools.partial(make_env, "ball_in_cup", robot=robot, num_envs=num_envs, device=args.device, **env_kwargs,
                             **LEARNING_STARTS[args.learning_starts])


def build_parser():
    parser = make_parser("ball_in_cup", __doc__, episodes=200)
    parser.add_argument("--method", choices=sorted(METHODS), default="power", metavar="METHOD",
                        help=f"learner: {', '.join(METHODS)} (default power)")
    parser.add_argument("--batch", type=positive_int, default=None,
                        help="parameter vectors per update (default per method: "
                             + ", ".join(f"{m} {v[2]}" for m, v in METHODS.items()) + ")")
    parser.add_argument("--starts", type=positive_int, default=1,
                        help="start perturbations each parameter vector runs from, its return their mean (default 1)")
    parser.add_argument("--learning-starts", choices=LEARNING_STARTS, default="perturbed",
                        help="where the learning rollouts start: 'perturbed' (default: the task's start perturbations, "
                             "as the evaluation) or 'still' (the ball hanging still below the cup, as in Kober & "
                             "Peters' experiment, so a rollout's return depends on its parameters only); the "
                             "evaluation always runs the perturbed starts")
    parser.add_argument("--step", type=positive_float, default=None,
                        help="the method's step setting: " + ", ".join(f"{m} {v[3]}" for m, v in METHODS.items()
                                                                       if v[3] is not None)
                             + ", cmaes a factor on the initial exploration (default per method: "
                             + ", ".join(f"{m} {v[4] or 'its own'}" for m, v in METHODS.items()) + ")")
    parser.add_argument("--eval-episodes", type=positive_int, default=50,
                        help="perturbed starts the deterministic policy is evaluated on (default 50)")
    parser.add_argument("--eval-every", type=positive_int, default=20,
                        help="evaluate every N learning rollouts (rounded up to whole updates) and at the end (default 20)")
    parser.add_argument("--n-basis", type=positive_int, default=15, help="basis functions per joint (default 15)")
    parser.add_argument("--sigma-q", type=positive_float, default=SIGMA_Q,
                        help=f"exploration: each weight's std moves the joint reference by at most this many radians "
                             f"(default {SIGMA_Q}, chosen on seeds 100-101: docs/experiments/ball_in_cup.md)")
    parser.add_argument("--evaluations", type=positive_int, default=1,
                        help="power: runs (each from a fresh start) of every vector of the mean's pool before its "
                             "return, their mean, is final (PoWER's evaluations; default 1, the published PoWER)")
    parser.add_argument("--variance-pool", type=positive_int, default=100,
                        help="power: the best rollouts the exploration variance is refitted to (PoWER's n_best_variance; "
                             "default 100, Kober & Peters' choice 'to avoid rapid convergence to 0'; 10, the mean's "
                             "pool, lets the exploration shrink as the best rollouts cluster, floored at 0.32 of its "
                             "initial std)")
    parser.add_argument("--pool-window", type=positive_int, default=None, metavar="W",
                        help="power: the pools hold the best of the last W rollouts only (PoWER's window; default: of "
                             "all rollouts, the published PoWER), so a return high by the luck of its start is forgotten")
    parser.add_argument("--variance-floor", type=positive_float, default=0.1, metavar="F",
                        help="power: the exploration variance's floor, a fraction of its initial value (PoWER's lower "
                             "variance bound; default 0.1, Kober's code: the std stays at 0.32 of its start or more); "
                             "with --variance-pool 10 a lower floor lets the exploration shrink on as the best "
                             "rollouts cluster")
    add_collector_arguments(parser)
    # an update runs every start of every vector: the budget and the workers split --batch x --starts rollouts
    parser.per_iteration = ("--batch x --starts =", lambda args: _batch(args) * args.starts)
    parser.add_check(_check_args)
    return parser


def _batch(args) -> int:
    """`--batch`, or the method's default."""
    return METHODS[args.method][2] if args.batch is None else args.batch


# PoWER's options (their defaults: the published PoWER) -> why another method refuses them
_POWER_ONLY = {"evaluations": " re-runs its pool", "variance_pool": " keeps a pool", "pool_window": " keeps a pool",
               "variance_floor": "'s exploration has this floor"}


def _check_args(parser, args) -> None:
    """Per-method defaults (batch, step); CMA-ES's population (the parser checks the budget and the workers against
    `per_iteration`)."""
    args.batch = _batch(args)
    if args.step is None:
        args.step = METHODS[args.method][4]
    for dest, why in _POWER_ONLY.items():
        if args.method != "power" and getattr(args, dest) != parser.get_default(dest):
            parser.error(f"argument --{dest.replace('_', '-')}: only power{why}, not {args.method}")
    if args.variance_floor > 10.0:
        parser.error(f"argument --variance-floor: {args.variance_floor} is above PoWER's ceiling of 10")
    if args.pool_window is not None and args.pool_window < 10:
        parser.error(f"argument --pool-window: {args.pool_window} is smaller than PoWER's pool of 10")
    if args.learning_starts == "still" and args.starts > 1:
        parser.error("argument --starts: with --learning-starts still every start is the same")
    if args.method == "cmaes" and args.batch < 2:
        parser.error("argument --batch: cmaes needs a population of at least 2")


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    with torch_threads(args.threads), usage_errors(parser):
        return _main(args)


def _main(args) -> dict:
    seed_everything(args.seed)
    device = args.device
    demo = load_ball_in_cup_demo()
    robot = Robot.load("arm7")
    per_update = args.batch * args.starts
    env_kwargs = {"dynamics_observations": True}  # the controller runs on MuJoCo's M and h (cup included)
    env_fn = learning_env_fn(args, robot, env_kwargs)
    protocol = {"protocol": "final_step", "metric": "catch",  # the figures under the summary's names
                "figures": {"success_rate": "success_rate", "catch_reward": "catch"},
                "seed": args.seed + 1, "episodes": args.eval_episodes}
    eval_env = make_env("ball_in_cup", robot=robot, num_envs=args.eval_episodes, device=device, **env_kwargs)
    evaluate_policy = functools.partial(evaluate_protocol, protocol, eval_env)
    dmp = DMP.from_demonstration(demo["q"].to(device), demo["dt"], n_basis=args.n_basis, amplitude_scaling=False)
    controller = ComputedTorqueController(robot, kp=400.0, kd=40.0).to(device)
    generator = torch.Generator(device=device).manual_seed(args.seed)
    imitation = DMPPolicy(dmp, controller, eval_env.dt, eval_env.horizon, dynamics="sim")
    scale = args.step if args.method == "cmaes" and args.step is not None else 1.0
    std = rollout_sensitivity_std(dmp, eval_env.horizon, eval_env.dt, args.sigma_q)
    search = GaussianSearch(imitation.mean_theta(), scale * std)
    learner = make_learner(args.method, search, args)
    candidates = CandidateSearch(search, batch_size=per_update)
    policy = DMPPolicy(dmp, controller, eval_env.dt, eval_env.horizon, search=candidates, dynamics="sim")
    iterations = args.iterations if args.iterations is not None else args.episodes // per_update
    eval_every = -(-args.eval_every // per_update)
    config = {"method": args.method, "batch": args.batch, "starts": args.starts,
              "learning_starts": args.learning_starts, "step": args.step,
              "n_basis": args.n_basis, "sigma_q": args.sigma_q, "evaluations": args.evaluations,
              "variance_pool": args.variance_pool, "pool_window": args.pool_window,
              "variance_floor": args.variance_floor, "eval_episodes": args.eval_episodes,
              "eval_every": eval_every}
    run = Run(args, "ball_in_cup", stateful={"search": search, "controller": controller, **learner_state(learner)},
              generators={"exploration": generator}, config=config, episodes_per_iteration=per_update)
    if run.start == 0:  # label the run in TensorBoard (Text tab) with its method and step setting
        run.logger.log_text("method", f"{args.method} ({args.batch} per update x {args.starts} starts, step "
                                      f"{args.step})", 0)

    before = evaluate_policy(imitation)
    run.log_baseline({"eval/success_rate": before["success_rate"], "eval/catch_reward": before["catch_reward"]})
    latest = before
    candidates.set(learner.ask(args.batch, generator=generator).repeat_interleave(args.starts, 0))
    with run.collector(env_fn, policy, iterations) as batches:
        for iteration, episodes in zip(run.iterations(iterations), batches):
            rollout_returns = episodes["next", "reward"].sum((1, 2))
            returns = rollout_returns.reshape(args.batch, args.starts).mean(1)
            stats = learner.tell(episodes["theta"][::args.starts, 0], returns)
            catches = episodes["next", "success"][:, -1, 0]
            scalars = {"return/mean": rollout_returns.mean(), "return/max": rollout_returns.max(),
                       "exploration/catches": catches.sum(),
                       "exploration/catch_reward": episodes["next", "catch"][:, -1].mean(),
                       "exploration/scale": (search.stddev / std).mean(), "episodes": (iteration + 1) * per_update,
                       **{f"learner/{k}": v for k, v in stats.items() if k not in ("return_mean", "return_std")}}
            evaluated = (iteration + 1) % eval_every == 0 or iteration + 1 == iterations
            if evaluated:
                latest = evaluate_policy(policy)
                scalars.update({"eval/success_rate": latest["success_rate"],
                                "eval/catch_reward": latest["catch_reward"],
                                "eval/episodes": (iteration + 1) * per_update})
            run.record(iteration, scalars)
            video = run.wants_video(iteration, iterations)
            # a video shows this update's policy: off the evaluation schedule it is evaluated for the video only
            shown = evaluate_policy(policy) if video and not evaluated else latest
            if iteration + 1 < iterations:  # the next batch's vectors (after the checkpoint: a resume asks again)
                candidates.set(learner.ask(args.batch, generator=generator).repeat_interleave(args.starts, 0))
            if video:
                _log_catch(run, eval_env, shown["episodes"], run.step(iteration))
            run.logger.log_histograms({"mean": search.mean}, run.step(iteration), prefix="search")
    first_catch = next((int(e) for e, n in zip(run.history.get("episodes", []), run.history.get("exploration/catches", []))
                        if n > 0), None)
    run.save_skill(policy, task="ball_in_cup", env_kwargs=env_kwargs, evaluation=protocol)
    result = run.finish({
        "success_rate": latest["success_rate"], "imitation_success_rate": before["success_rate"],
        "catch_reward": latest["catch_reward"], "imitation_catch_reward": before["catch_reward"],
        "first_catch_episode": first_catch, "episodes_to_90": _episodes_to(run.history, 0.9),
        "episodes": iterations * per_update, "eval_episodes": args.eval_episodes, "method": args.method,
        "batch": args.batch, "starts": args.starts, "learning_starts": args.learning_starts, "step": args.step,
        "sigma_q": args.sigma_q,
        "evaluations": args.evaluations, "variance_pool": args.variance_pool, "pool_window": args.pool_window,
        "variance_floor": args.variance_floor, "n_basis": args.n_basis})
    if not args.json:
        print(f"ball-in-a-cup success rate of the deterministic policy over {args.eval_episodes} starts: imitation "
              f"{before['success_rate']:.0%} -> after {result['episodes']} {args.method} rollouts "
              f"{latest['success_rate']:.0%} (first catch at rollout {first_catch})")
    return result


def _episodes_to(history: dict, level: float) -> int | None:
    """Learning episodes after which the deterministic policy's evaluated success rate first reached `level`."""
    evaluated = zip(history.get("eval/episodes", []), history.get("eval/success_rate", []))
    return next((int(e) for e, r in evaluated if r >= level), None)


def _log_catch(run: Run, env, episodes, step: int) -> None:
    """Ball height over the rim plane and a video of the first evaluation episode of the deterministic policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rim = episodes["next", "ball_rim"][0].cpu()
    t = torch.arange(1, rim.shape[0] + 1) * env.dt
    figure, axes = plt.subplots(figsize=(6, 3.5))
    axes.plot(t, rim[:, 2], label="height over the rim plane")
    axes.plot(t, rim[:, :2].norm(dim=-1), label="distance from the cup's axis")
    axes.axhline(0.0, color="k", linewidth=0.5)
    axes.set(xlabel="t [s]", ylabel="[m]", title=f"ball in the rim frame after {step} rollouts")
    axes.legend(fontsize=7)
    run.logger.log_figure("catch/ball", figure, step)
    frames = episode_frames(env, episodes[0])
    if frames is not None:
        run.logger.log_video("catch/video", frames, step, fps=50)


if __name__ == "__main__":
    main()
