"""T-ball on arm7 (Peters & Schaal, ICONIP 2007, Fig. 3): imitate the shipped swing, then improve it with eNAC.

1. Imitation: `DMP.from_demonstration` fits one discrete DMP per joint to the swing demonstration
   (`mpskills/sim/data/tball_swing.npz`); a computed-torque controller executes its reference.
2. Evaluation of the deterministic policy: the success rate is the fraction of hits that land in the
   target sector over `--eval-episodes` start perturbations (the tee and the ball on it moved uniformly
   by up to `tee_noise` = 1 cm per axis), so one deterministic swing has a rate, not a 0/1 outcome.
3. Episodic exploration over the DMP weights: `theta ~ N(mu, Sigma)` (`GaussianSearch`, diagonal,
   fixed scale) with the per-joint standard deviation `sigma_q alpha_z beta_z / |g - y0|`, i.e. about
   `sigma_q` radians of joint displacement per basis function whatever the joint's amplitude; each
   iteration runs `--batch` episodes in ONE batched environment and hands `(theta_i, R_i)` to the
   learner (`tell`). `--method` (alias `--algo`) picks eNAC (default) or another learner of the episodic
   interface: `natural_pg`, `reinforce`, `fd` (KL-bounded steps, `--kl-bound`) or the EM learners `rwr`,
   `power` (ESS-matched temperature, `--ess-fraction`; they also refit the exploration variance). Each
   method's default setting was chosen on seeds 100-101 (README, "T-ball"). GPOMDP is left out: with one
   parameter draw per episode and episode returns it is REINFORCE.

The episode budget `--episodes` counts learning episodes; evaluation rollouts are reported apart.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mpskills.control import ComputedTorqueController
from mpskills.learning import ENAC, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce
from mpskills.logging import render_frames
from mpskills.policies import DMPPolicy, GaussianSearch
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import load_swing_demo, make_env
from train.common import (Run, dmp_exploration_std, learner_state, make_parser, positive_float, positive_int,
                          seed_everything, torch_threads)

# method -> (learner built from the search distribution and args, its step setting, that setting's default)
METHODS = {
    "enac": (lambda search, args: ENAC(search, kl_bound=args.kl_bound, ridge=1e-6), "kl_bound", 4.0),
    "natural_pg": (lambda search, args: NaturalPG(search, kl_bound=args.kl_bound), "kl_bound", 4.0),
    "reinforce": (lambda search, args: Reinforce(search, kl_bound=args.kl_bound), "kl_bound", 2.0),
    "fd": (lambda search, args: FiniteDifference(search, kl_bound=args.kl_bound, ridge=1e-6), "kl_bound", 16.0),
    "rwr": (lambda search, args: RWR(search, ess_fraction=args.ess_fraction), "ess_fraction", 0.5),
    "power": (lambda search, args: PoWER(search, transform="exponential", ess_fraction=args.ess_fraction),
              "ess_fraction", 0.5),
}


def build_parser():
    parser = make_parser("tball", __doc__, episodes=500)
    parser.add_argument("--method", "--algo", dest="algo", choices=sorted(METHODS), default="enac",
                        metavar="METHOD", help=f"learner: {', '.join(METHODS)} (default enac)")
    parser.add_argument("--batch", type=positive_int, default=50, help="episodes per iteration, one batched env (default 50)")
    parser.add_argument("--eval-episodes", type=positive_int, default=50,
                        help="start perturbations the deterministic policy is evaluated on (default 50)")
    parser.add_argument("--eval-every", type=positive_int, default=2, help="evaluate every N iterations and at the end")
    parser.add_argument("--n-basis", type=positive_int, default=8, help="basis functions per joint (default 8)")
    parser.add_argument("--sigma-q", type=positive_float, default=0.05,
                        help="exploration scale in joint radians per basis function (default 0.05)")
    parser.add_argument("--horizon", type=positive_int, default=120,
                        help="control steps of 10 ms per episode (default 120: the swing and the hit)")
    for setting, text in (("kl_bound", "KL bound of the gradient steps"),
                          ("ess_fraction", "effective sample size over --batch that sets the EM temperature")):
        defaults = ", ".join(f"{method} {value}" for method, (_, name, value) in METHODS.items() if name == setting)
        parser.add_argument(f"--{setting.replace('_', '-')}", type=positive_float, default=None,
                            help=f"{text} (default per method: {defaults})")
    return parser


def evaluate(env, policy) -> dict:
    """Success rate and mean flight distance of the deterministic policy over `env.num_envs` perturbed starts."""
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        episodes = env.rollout(env.horizon, policy, break_when_any_done=False)
    last = episodes["next"][:, -1]
    return {"success_rate": last["success"].float().mean().item(), "distance": last["distance"].mean().item(),
            "episodes": episodes}


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    setting, default = METHODS[args.algo][1:]
    for name in ("kl_bound", "ess_fraction"):
        if name != setting and getattr(args, name) is not None:
            parser.error(f"--{name.replace('_', '-')} does not apply to --method {args.algo}")
    if getattr(args, setting) is None:
        setattr(args, setting, default)
    with torch_threads(args.threads):
        return _main(args)


def _main(args) -> dict:
    seed_everything(args.seed)
    device = args.device
    demo = load_swing_demo()
    robot = Robot.load("arm7")
    env = make_env("tball", robot=robot, num_envs=args.batch, device=device, seed=args.seed, horizon=args.horizon)
    eval_env = make_env("tball", robot=robot, num_envs=args.eval_episodes, device=device, seed=args.seed + 1,
                        horizon=args.horizon)
    dmp = DMP.from_demonstration(demo["q"].to(device), demo["dt"], n_basis=args.n_basis)
    controller = ComputedTorqueController(env.robot, kp=400.0, kd=40.0).to(device)
    generator = torch.Generator(device=device).manual_seed(args.seed)
    imitation = DMPPolicy(dmp, controller, env.dt, env.horizon)
    search = GaussianSearch(imitation.mean_theta(), dmp_exploration_std(dmp, args.sigma_q), learn_std=False)
    policy = DMPPolicy(dmp, controller, env.dt, env.horizon, search=search, generator=generator)
    make_learner, setting, _ = METHODS[args.algo]
    learner = make_learner(search, args)
    iterations = args.iterations if args.iterations is not None else max(1, args.episodes // args.batch)
    stateful = {"search": search, **learner_state(learner)}
    run = Run(args, "tball", stateful=stateful, generators={"exploration": generator, "starts": env._generator},
              config={"algo": args.algo, "batch": args.batch, "n_basis": args.n_basis, "sigma_q": args.sigma_q,
                      setting: getattr(args, setting), "eval_episodes": args.eval_episodes,
                      "horizon": args.horizon})
    if run.start == 0:  # label the run in TensorBoard (Text tab) with its method and step setting
        run.logger.writer.add_text("method", f"{args.algo} ({setting} {getattr(args, setting)})", 0)

    before = evaluate(eval_env, imitation)
    eval_env.set_seed(args.seed + 1)  # every evaluation sees the same start perturbations
    latest = before
    for iteration in run.iterations(iterations):
        with torch.no_grad():
            episodes = env.rollout(env.horizon, policy, break_when_any_done=False)
        returns = episodes["next", "reward"].sum((1, 2))
        stats = learner.tell(episodes["theta"][:, 0], returns)
        scalars = {"return/mean": returns.mean(), "return/std": returns.std(),
                   "exploration/success_rate": episodes["next", "success"][:, -1].float().mean(),
                   "exploration/distance": episodes["next", "distance"][:, -1].mean(),
                   "exploration/scale": search.stddev.mean(), "episodes": (iteration + 1) * args.batch,
                   **{f"learner/{k}": v for k, v in stats.items() if k not in ("return_mean", "return_std")}}
        if (iteration + 1) % args.eval_every == 0 or iteration + 1 == iterations:
            latest = evaluate(eval_env, policy)
            eval_env.set_seed(args.seed + 1)
            scalars.update({"eval/success_rate": latest["success_rate"], "eval/distance": latest["distance"]})
        run.record(iteration, scalars)
        if run.wants_video(iteration, iterations):
            _log_swing(run, eval_env, latest["episodes"], iteration)
        run.logger.log_histograms({"mean": search.mean}, iteration, prefix="search")
    result = run.finish({"success_rate": latest["success_rate"], "imitation_success_rate": before["success_rate"],
                         "distance": latest["distance"], "imitation_distance": before["distance"],
                         "episodes": iterations * args.batch, "eval_episodes": args.eval_episodes,
                         "algo": args.algo})
    if not args.json:
        print(f"T-ball success rate of the deterministic policy over {args.eval_episodes} tee positions: "
              f"imitation {result['imitation_success_rate']:.0%} -> after {result['episodes']} {args.algo} episodes "
              f"{result['success_rate']:.0%} (mean flight {result['imitation_distance']:.2f} m -> "
              f"{result['distance']:.2f} m)")
    return result


def _log_swing(run: Run, env, episodes, iteration: int) -> None:
    """Joint-trajectory figure and a video of the first evaluation episode of the deterministic policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q, q_ref = episodes["q"][0].cpu(), episodes["q_ref"][0].cpu()
    t = torch.arange(q.shape[0]) * env.dt
    figure, axes = plt.subplots(figsize=(6, 3.5))
    for j in range(q.shape[1]):
        axes.plot(t, q[:, j], color=f"C{j}", label=env.robot.joint_names[j])
        axes.plot(t, q_ref[:, j], color=f"C{j}", linestyle=":")
    axes.set(xlabel="t [s]", ylabel="q [rad]", title=f"swing after iteration {iteration} (dotted: DMP reference)")
    axes.legend(fontsize=6, ncol=2)
    run.logger.log_figure("swing/joints", figure, iteration)
    qpos = env.scene_qpos(episodes["q"][0], episodes["ball_pos"][0])
    frames = render_frames(env.model, qpos, width=320, height=240, camera="side", every=2)
    if frames is not None:
        run.logger.log_video("swing/video", frames, iteration, fps=50)


if __name__ == "__main__":
    main()
