"""Figure-8 tracking with the analytical and the learned operational-space controller (Fig. 2 of the paper).

Peters & Schaal, "Policy Learning for Motor Skills" (ICONIP 2007), Fig. 2: the end effector of a redundant arm
traces a figure 8 (D's "figure8" task), once with the analytical point-wise optimal controller
``u = u0 + N^-1/2 (J M^-1 N^-1/2)^+ (b - J M^-1 (u0 + F))`` and once with the controller learned by
immediate-reward reward-weighted regression (``mpskills.control.LearnedOSC``). The learner's states are drawn
around the joint-space path of the analytical run (Gaussian perturbations of q, q' and the commanded task
acceleration); each iteration samples ``--actions`` commands at ``--states`` states, simulates one step with
MuJoCo, and refits the local models. Every iteration the current learned controller tracks the figure 8 in
closed loop.

Contacts are switched off in the arm's MuJoCo model: figure-8 tracking touches nothing, and neither law models
contact forces.

Outputs (in --logdir): TensorBoard scalars against the one-step samples drawn so far (``--states`` x
``--actions`` per iteration; step 0: the controller before its first fit) -- reward, temperature, effective
sample size, exploration, task acceleration error, command error against the analytical law, tracking RMS --,
a video of the learned controller tracking the figure 8 (``--video-every``; it needs offscreen OpenGL), the figures
``fig2b_figure8.png`` (traces over the reference) and ``fig2d_torques.png`` (learned vs analytical torques over
one cycle), also copied to --figures, and with --json a last line holding analytic_rms_m, learned_rms_m,
command_rel_err and wall_s.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/osc.py` from a checkout: import as the package `train` (PEP 366)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "train"

import mpskills  # noqa: F401  (first: on a headless machine it selects MuJoCo's offscreen GL before mujoco loads)
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mujoco
import torch
from torchrl.envs.utils import step_mdp

from mpskills.control import LearnedOSC, MujocoForwardDynamics, OperationalSpaceController
from mpskills.logging import render_frames
from mpskills.robots import Robot
from mpskills.sim import make_env

from .common import Run, make_parser, positive_int, seed_everything, torch_threads, usage_errors

SETTLE_S = 0.5  # the tracking RMS is taken after the first half second (the reference starts moving at t = 0)


def build_parser():
    parser = make_parser("osc", __doc__, iterations=20, device=False)  # MuJoCo's models on CPU throughout
    parser.add_argument("--robot", choices=["planar3", "arm7"], default="planar3")
    parser.add_argument("--metric", choices=["inertia", "inertia_sq", "identity"], default="inertia",
                        help="N = M^-1 (Khatib), M^-2 or I (default inertia)")
    parser.add_argument("--states", type=positive_int, default=2048, help="states per RWR iteration (default 2048)")
    parser.add_argument("--actions", type=positive_int, default=8, help="sampled commands per state (default 8)")
    parser.add_argument("--models", type=positive_int, default=20, help="local linear models (k-means centres, default 20)")
    parser.add_argument("--figures", type=Path, default=None, help="also copy the two PNGs into this directory")
    parser.add_check(_check_models)
    return parser


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def _check_models(parser, args) -> None:
    """The local models are centred at k-means centres of the analytical run's states: at most one per control step."""
    steps = make_env("figure8", robot=args.robot, num_envs=1).horizon
    if args.models > steps:
        parser.error(f"argument --models: the local models are centred on the {steps} states of the analytical "
                     f"figure-8 cycle, so at most {steps}; got {args.models}")


def active_axes(robot: Robot, q: torch.Tensor) -> tuple[int, ...]:
    """Position rows of the Jacobian that are not identically zero along the states ``q`` (planar3: x and z)."""
    J = robot.jacobian(q)[..., :3, :]
    return tuple(i for i in range(3) if J[:, i].abs().max() > 1e-9)


@torch.no_grad()
def track(env, controller, osc: OperationalSpaceController) -> dict[str, torch.Tensor]:
    """One closed-loop figure-8 cycle of ``controller``; records q, q', commanded x'', torques, ee and reference."""
    td = env.reset()
    keys = ("q", "qd", "xdd_cmd", "u", "ee", "x_ref")
    record = {key: [] for key in keys}
    for _ in range(env.horizon):
        kin = osc.kinematics(td["q"], td["qd"])
        xdd_cmd = osc.desired_acceleration(kin, td["x_ref"], td["xd_ref"], td["xdd_ref"])
        td["action"] = controller(td["q"], td["qd"], td["x_ref"], td["xd_ref"], td["xdd_ref"])
        for key, value in (("q", td["q"]), ("qd", td["qd"]), ("xdd_cmd", xdd_cmd), ("u", td["action"])):
            record[key].append(value[0])
        td = env.step(td)
        record["ee"].append(td["next", "ee_pos"][0])
        record["x_ref"].append(td["next", "x_ref"][0])
        td = step_mdp(td)
    record = {key: torch.stack(values) for key, values in record.items()}
    time = torch.arange(1, env.horizon + 1, dtype=torch.float64) * env.dt
    error = (record["ee"] - record["x_ref"]).norm(dim=-1)
    record["time"] = time
    record["rms"] = error[time > SETTLE_S].square().mean().sqrt()
    return record


def perturbed_states(path: dict, n: int, generator: torch.Generator, q_std=0.05, qd_std=0.2, xdd_std=1.0):
    """``n`` states around the recorded path: random rows of (q, q', x''_cmd) plus Gaussian noise."""
    rows = torch.randint(0, path["q"].shape[0], (n,), generator=generator)

    def noisy(key, std):
        value = path[key][rows]
        return value + std * torch.randn(value.shape, generator=generator, dtype=value.dtype)

    return noisy("q", q_std), noisy("qd", qd_std), noisy("xdd_cmd", xdd_std)


def analytic_commands(osc: OperationalSpaceController, q, qd, xdd_cmd) -> torch.Tensor:
    """The point-wise optimal (unclipped) command for commanded task accelerations ``xdd_cmd`` at states ``(q, q')``."""
    M, F = osc.dynamics(q, qd)
    kin = osc.kinematics(q, qd)
    return osc.optimal_command(q, kin.J, xdd_cmd - kin.dJqd, M, F, osc.null_space_torque(q, qd, M, F))


def figure_traces(analytic: dict, learned: dict, axes: tuple[int, ...]):
    """Fig. 2(b): the figure 8 traced by both controllers over the reference, in the task plane."""
    names = "xyz"
    i, j = (axes + (2,))[:2] if len(axes) >= 2 else (0, 2)
    figure, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot(analytic["x_ref"][:, i], analytic["x_ref"][:, j], "k--", lw=2.5, label="reference")
    ax.plot(analytic["ee"][:, i], analytic["ee"][:, j], "C0", lw=1.5, label="analytical OSC")
    ax.plot(learned["ee"][:, i], learned["ee"][:, j], "C3", lw=1.0, label="learned OSC (RWR)")
    ax.set(xlabel=f"{names[i]} [m]", ylabel=f"{names[j]} [m]", title="Figure-8 tracking", aspect="equal")
    ax.legend(loc="best", fontsize=8)
    figure.tight_layout()
    return figure


def figure_torques(analytic: dict, learned: dict):
    """Fig. 2(d): learned vs analytical joint torques over one cycle."""
    n = analytic["u"].shape[-1]
    figure, axs = plt.subplots(n, 1, figsize=(6, 1.6 * n + 0.6), sharex=True)
    for k, ax in enumerate(axs):
        ax.plot(analytic["time"], analytic["u"][:, k], "C0", lw=2, label="analytical")
        ax.plot(learned["time"], learned["u"][:, k], "C3--", lw=1.2, label="learned")
        ax.set_ylabel(f"u{k + 1} [Nm]")
    axs[0].legend(loc="best", fontsize=8)
    axs[-1].set_xlabel("time [s]")
    figure.tight_layout()
    return figure


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    with torch_threads(args.threads), usage_errors(parser):
        return _experiment(args)


def _experiment(args) -> dict:
    """Track with the analytical law, learn the controller by RWR, track with it; figures and figures of merit."""
    seed_everything(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    robot = Robot.load(args.robot)
    robot.mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    env = make_env("figure8", robot=robot, num_envs=1)
    axes = active_axes(robot, env.q0 + 0.3 * torch.randn(64, robot.n_dofs, generator=generator, dtype=torch.float64))
    osc = OperationalSpaceController(robot, args.metric, axes=axes, null_space="posture", q_rest=env.q0)
    analytic = track(env, osc, osc)
    learned_osc = LearnedOSC.from_states(osc, analytic["q"], args.models, generator=generator)
    dynamics = MujocoForwardDynamics(robot)
    reference_u = analytic_commands(osc, analytic["q"], analytic["qd"], analytic["xdd_cmd"])
    run = Run(args, "osc", stateful={"learned_osc": learned_osc}, generators={"sample": generator},
              config={"robot": args.robot, "metric": args.metric, "states": args.states, "actions": args.actions,
                      "models": args.models}, episodes_per_iteration=args.states * args.actions)

    def figures_of_merit(learned: dict) -> dict:
        """The learned controller's command and task-acceleration errors on the analytical path, tracking RMS."""
        path_u = learned_osc.mean(analytic["q"], analytic["qd"], analytic["xdd_cmd"])
        return {"command/rel_err_on_path": float((path_u - reference_u).norm() / reference_u.norm()),
                "command/task_acc_err": float(learned_osc.task_error(analytic["q"], analytic["qd"],
                                                                     analytic["xdd_cmd"], dynamics).mean()),
                "tracking/learned_rms_mm": 1e3 * float(learned["rms"]),
                "tracking/analytic_rms_mm": 1e3 * float(analytic["rms"])}

    if run.start == 0:
        run.log_baseline(figures_of_merit(track(env, learned_osc, osc)))
    for iteration in run.iterations(args.iterations, postfix="tracking/learned_rms_mm"):
        samples = learned_osc.collect(*perturbed_states(analytic, args.states, generator), dynamics, args.actions,
                                      generator=generator)
        stats = learned_osc.fit(samples)
        learned = track(env, learned_osc, osc)
        run.record(iteration, {
            "reward/mean": -stats["cost"],
            "rwr/temperature": stats["temperature"], "rwr/ess_fraction": stats["ess_fraction"],
            "rwr/exploration_std": stats["std"], "rwr/cost": stats["cost"], **figures_of_merit(learned)})
        if run.wants_video(iteration, args.iterations):
            frames = render_frames(env.model, learned["q"], every=2)
            if frames is not None:
                run.logger.log_video("tracking/learned_video", frames, run.step(iteration), fps=1 / (2 * env.dt))
    learned = track(env, learned_osc, osc)
    figures = {"fig2b_figure8.png": figure_traces(analytic, learned, axes),
               "fig2d_torques.png": figure_torques(analytic, learned)}
    for name, figure in figures.items():
        figure.savefig(run.logdir / name, dpi=120)
        if run.completed > run.start:  # else a finished run, resumed without more iterations, which logged them
            run.logger.log_figure(f"figures/{name[:-4]}", figure, run.step(args.iterations - 1))
        else:
            plt.close(figure)
        if args.figures is not None:
            args.figures.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(run.logdir / name, args.figures / name)
    command_rel_err = (learned["u"] - analytic["u"]).norm() / analytic["u"].norm()
    return run.finish({"robot": args.robot, "metric": args.metric, "iterations": args.iterations,
                       "analytic_rms_m": float(analytic["rms"]), "learned_rms_m": float(learned["rms"]),
                       "command_rel_err": float(command_rel_err)})


if __name__ == "__main__":
    main()
