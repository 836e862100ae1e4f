"""Ball-in-a-cup on arm7 (Kober & Peters, NIPS 2008; MLJ 2011): imitate the shipped swing, then improve it with PoWER.

1. Imitation: `DMP.from_demonstration` fits one discrete DMP per joint (`--n-basis` basis functions, no
   amplitude scaling: the swing starts and ends near the same pose) to the demonstration
   `mpskills/sim/data/ball_in_cup_demo.npz`, a swing that throws the ball over the rim but beside the cup;
   a computed-torque controller on MuJoCo's mass matrix and bias forces (`dynamics="sim"`: the scene's,
   cup and ball included) executes the DMP's reference.
2. Evaluation of the deterministic policy (the search's mean): the success rate is the fraction of
   catches (ball in the cup at the horizon) over `--eval-episodes` start perturbations of the ball's
   swing (the same ones at every evaluation), every `--eval-every` learning episodes and at the end.
3. Episodic exploration over the DMP weights of all seven joints: `theta ~ N(mu, Sigma)` (`GaussianSearch`,
   diagonal) with the std `sigma_q alpha_z beta_z` per weight (about `sigma_q` radians of joint
   displacement per basis function). Each iteration runs `--batch` episodes in one batched environment
   with the parameter vectors the learner itself asks for (`learner.ask`: PoWER's unperturbed mean first,
   pycma's candidates for CMA-ES) and hands `(theta_i, R_i)` back (`learner.tell`).
   `--method` picks the learner: `power` (default; Kober & Peters' protocol: one rollout per update,
   importance sampling over the 10 best rollouts so far, exponential return transform), `enac`,
   `reps`, `cmaes`, `rwr` (10 episodes per update by default, each learner's own default step;
   docs/experiments/ball_in_cup.md).

The episode budget `--episodes` counts learning rollouts (default 200); evaluation rollouts are reported
apart. Reported: the final success rate, `first_catch_episode` (the learning episodes done when an exploring
rollout first caught the ball: that rollout's number for one rollout per update, else the end of its batch)
and `episodes_to_90` (the learning episodes done at the first evaluation where the deterministic policy
caught on at least 90 % of the starts). There is no
`--backend` (collection runs in this process's batched environment; train/common.py offers none).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from mpskills.control import ComputedTorqueController
from mpskills.learning import CMAES, ENAC, REPS, RWR, PoWER
from mpskills.logging import render_frames
from mpskills.policies import DMPPolicy, GaussianSearch, steady_state_std
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import load_ball_in_cup_demo, make_env
from train.common import (Run, evaluate, learner_state, make_parser, positive_float, positive_int,
                          seed_everything, torch_threads)

# method -> (learner class, its fixed arguments, default batch, the keyword --step sets); without --step the
# learner's own default step is used (cmaes: --step scales the initial exploration)
METHODS = {
    "power": (PoWER, {}, 1, "ess_fraction"),
    "enac": (ENAC, {"ridge": 1e-6}, 10, "kl_bound"),  # ridge: fewer episodes per update than parameters
    "reps": (REPS, {}, 10, "epsilon"),
    "cmaes": (CMAES, {}, 10, None),
    "rwr": (RWR, {}, 10, "ess_fraction"),
}


def make_learner(method: str, search: GaussianSearch, args):
    """The learner of `method` on `search`, with `--step` (if given) as its step setting."""
    cls, fixed, _, keyword = METHODS[method]
    kwargs = dict(fixed)
    if keyword is not None and args.step is not None:
        kwargs[keyword] = args.step
    if method == "cmaes":
        kwargs.update(popsize=args.batch, seed=args.seed + 1)
    return cls(search, **kwargs)


class _Asked:
    """The exploring policy's search: its samples are the parameter vectors the learner asks for (`learner.ask`)."""

    def __init__(self, learner, search: GaussianSearch):
        self.learner, self.search = learner, search

    @property
    def mean(self) -> torch.Tensor:
        return self.search.mean

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.learner.ask(n, generator=generator)


def build_parser():
    parser = make_parser("ball_in_cup", __doc__, episodes=200)
    parser.add_argument("--method", choices=sorted(METHODS), default="power", metavar="METHOD",
                        help=f"learner: {', '.join(METHODS)} (default power)")
    parser.add_argument("--batch", type=positive_int, default=None,
                        help="episodes per update (default per method: "
                             + ", ".join(f"{m} {b}" for m, (_, _, b, _) in METHODS.items()) + ")")
    parser.add_argument("--step", type=positive_float, default=None,
                        help="the method's step setting: " + ", ".join(f"{m} {k}" for m, (_, _, _, k) in METHODS.items()
                                                                       if k is not None)
                             + ", cmaes a factor on the initial exploration (default: the learner's own)")
    parser.add_argument("--eval-episodes", type=positive_int, default=50,
                        help="perturbed starts the deterministic policy is evaluated on (default 50)")
    parser.add_argument("--eval-every", type=positive_int, default=20,
                        help="evaluate every N learning episodes (rounded up to whole updates) and at the end (default 20)")
    parser.add_argument("--n-basis", type=positive_int, default=15, help="basis functions per joint (default 15)")
    parser.add_argument("--sigma-q", type=positive_float, default=0.2,
                        help="exploration scale in joint radians per basis function (default 0.2, chosen on seeds "
                             "100-101: docs/experiments/ball_in_cup.md)")
    return parser


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.batch = METHODS[args.method][2] if args.batch is None else args.batch
    if args.method == "cmaes" and args.batch < 2:
        parser.error("argument --batch: cmaes needs a population of at least 2")
    if args.iterations is None and args.episodes % args.batch:
        parser.error(f"argument --episodes: {args.episodes} is not a multiple of --batch {args.batch}")
    with torch_threads(args.threads):
        return _main(args)


def _main(args) -> dict:
    seed_everything(args.seed)
    device = args.device
    demo = load_ball_in_cup_demo()
    robot = Robot.load("arm7")
    sim = dict(device=device, dynamics_observations=True)  # the controller runs on MuJoCo's M and h (cup included)
    env = make_env("ball_in_cup", robot=robot, num_envs=args.batch, seed=args.seed, **sim)
    eval_env = make_env("ball_in_cup", robot=robot, num_envs=args.eval_episodes, seed=args.seed + 1, **sim)
    dmp = DMP.from_demonstration(demo["q"].to(device), demo["dt"], n_basis=args.n_basis, amplitude_scaling=False)
    controller = ComputedTorqueController(env.robot, kp=400.0, kd=40.0).to(device)
    generator = torch.Generator(device=device).manual_seed(args.seed)
    imitation = DMPPolicy(dmp, controller, env.dt, env.horizon, dynamics="sim")
    scale = args.step if args.method == "cmaes" and args.step is not None else 1.0
    search = GaussianSearch(imitation.mean_theta(), scale * steady_state_std(dmp, args.sigma_q))
    learner = make_learner(args.method, search, args)
    policy = DMPPolicy(dmp, controller, env.dt, env.horizon, search=_Asked(learner, search), generator=generator,
                       dynamics="sim")
    deterministic = DMPPolicy(dmp, controller, env.dt, env.horizon, search=search, dynamics="sim")
    iterations = args.iterations if args.iterations is not None else args.episodes // args.batch
    eval_every = -(-args.eval_every // args.batch)
    run = Run(args, "ball_in_cup", stateful={"search": search, **learner_state(learner)},
              generators={"exploration": generator, "starts": env._generator},
              config={"method": args.method, "batch": args.batch, "step": args.step, "n_basis": args.n_basis,
                      "sigma_q": args.sigma_q, "eval_episodes": args.eval_episodes, "eval_every": eval_every})
    if run.start == 0:  # label the run in TensorBoard (Text tab) with its method and step setting
        run.logger.writer.add_text("method", f"{args.method} (batch {args.batch}, step {args.step})", 0)

    eval_env.set_seed(args.seed + 1)
    before = evaluate(eval_env, imitation, "catch")
    latest = before
    for iteration in run.iterations(iterations):
        with torch.no_grad():
            episodes = env.rollout(env.horizon, policy, break_when_any_done=False)
        returns = episodes["next", "reward"].sum((1, 2))
        stats = learner.tell(episodes["theta"][:, 0], returns)
        catches = episodes["next", "success"][:, -1, 0]
        scalars = {"return/mean": returns.mean(), "return/max": returns.max(),
                   "exploration/catches": catches.sum(), "exploration/catch_reward": episodes["next", "catch"][:, -1].mean(),
                   "exploration/scale": search.stddev.mean(), "episodes": (iteration + 1) * args.batch,
                   **{f"learner/{k}": v for k, v in stats.items() if k not in ("return_mean", "return_std")}}
        if (iteration + 1) % eval_every == 0 or iteration + 1 == iterations:
            eval_env.set_seed(args.seed + 1)
            latest = evaluate(eval_env, deterministic, "catch")
            scalars.update({"eval/success_rate": latest["success_rate"], "eval/catch_reward": latest["catch"],
                            "eval/episodes": (iteration + 1) * args.batch})
        run.record(iteration, scalars)
        if run.wants_video(iteration, iterations):
            _log_catch(run, eval_env, latest["episodes"], iteration)
        run.logger.log_histograms({"mean": search.mean}, iteration, prefix="search")
    first_catch = next((int(e) for e, n in zip(run.history.get("episodes", []), run.history.get("exploration/catches", []))
                        if n > 0), None)
    result = run.finish({
        "success_rate": latest["success_rate"], "imitation_success_rate": before["success_rate"],
        "catch_reward": latest["catch"], "imitation_catch_reward": before["catch"],
        "first_catch_episode": first_catch, "episodes_to_90": _episodes_to(run.history, 0.9),
        "episodes": iterations * args.batch, "eval_episodes": args.eval_episodes, "method": args.method,
        "batch": args.batch, "step": args.step, "sigma_q": args.sigma_q, "n_basis": args.n_basis})
    if not args.json:
        print(f"ball-in-a-cup success rate of the deterministic policy over {args.eval_episodes} starts: imitation "
              f"{before['success_rate']:.0%} -> after {result['episodes']} {args.method} rollouts "
              f"{latest['success_rate']:.0%} (first catch at rollout {first_catch})")
    return result


def _episodes_to(history: dict, level: float) -> int | None:
    """Learning episodes after which the deterministic policy's evaluated success rate first reached `level`."""
    evaluated = zip(history.get("eval/episodes", []), history.get("eval/success_rate", []))
    return next((int(e) for e, r in evaluated if r >= level), None)


def _log_catch(run: Run, env, episodes, iteration: int) -> None:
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
    axes.set(xlabel="t [s]", ylabel="[m]", title=f"ball in the rim frame after iteration {iteration}")
    axes.legend(fontsize=7)
    run.logger.log_figure("catch/ball", figure, iteration)
    qpos = env.scene_qpos(episodes["q"][0], episodes["ball_pos"][0])
    frames = render_frames(env.model, qpos, width=320, height=240, camera="side", every=2)
    if frames is not None:
        run.logger.log_video("catch/video", frames, iteration, fps=50)


if __name__ == "__main__":
    main()
