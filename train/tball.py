"""T-ball on arm7 (Peters & Schaal, ICONIP 2007, Figs. 1 and 3): imitate the shipped swing, then improve it with eNAC.

1. Imitation of the swing demonstration (`mpskills/sim/data/tball_swing.npz`), in one of two spaces:
   - `--space joint` (default): one discrete DMP per joint, executed by a computed-torque controller;
   - `--space task`: a `PoseDMP` of the flange (the bat's mount) along the demonstration, its poses from the
     robot's forward kinematics, executed by operational-space control (pose task, Khatib metric `N = M^-1`,
     null-space posture tracking the joint demonstration): `--controller analytic` (the point-wise optimal law)
     or `--controller learned` (a `LearnedOSC`, trained by immediate-reward RWR on states around the imitated
     swing before learning starts and refitted on the states every batch visits, each fit on the samples of the
     last `--osc-memory` fits).
   Both executors use the simulator's model of the arm WITH the bat (`M`, `h` of the scene as the env's
   observations `mass_matrix`, `bias_forces`; the learned controller samples the scene's own dynamics);
   `--dynamics robot` gives the analytical ones the `Robot`'s torch model of the bare arm instead (for comparison).
2. Evaluation of the deterministic policy: the success rate is the fraction of hits that land in the
   target sector over `--eval-episodes` start perturbations (the tee and the ball on it moved uniformly
   by up to `tee_noise` = 1 cm per axis), so one deterministic swing has a rate, not a 0/1 outcome. The
   tracking error of the imitation (executed vs reference, up to the ball contact) is reported too.
3. Episodic exploration over the primitive's weights (its flat parameters): `theta ~ N(mu, Sigma)`
   (`GaussianSearch`, diagonal, fixed scale). Joint space: the per-joint std `sigma_q alpha_z beta_z / |g - y0|`,
   about `sigma_q` radians of joint displacement per basis function; task space: each weight's std gives a peak
   displacement of the rolled-out reference of `sigma_x` metres and `sigma_r` radians (`rollout_sensitivity_std`).
   Each iteration collects `--batch` episodes (`make_collector`: one batched environment in this process, or
   `--backend multiprocess|ray` over `--workers`; the episodes, and so the run, are the same on every backend)
   and hands them to the learner (`update`). `--method` (alias `--algo`) picks eNAC (default) or another learner of the episodic
   interface: `natural_pg`, `reinforce`, `fd` (KL-bounded steps, `--kl-bound`) or the EM learners `rwr`,
   `power` (ESS-matched temperature, `--ess-fraction`; they also refit the exploration variance). Each
   method's default setting was chosen on seeds 100-101 (README, "T-ball"). GPOMDP is left out: with one
   parameter draw per episode and episode returns it is REINFORCE.

The episode budget `--episodes` counts learning episodes (TensorBoard's x-axis; step 0 is the imitation);
evaluation rollouts are reported apart. The learned skill is saved as `<logdir>/skill.pt`; `train/evaluate.py
<logdir>` replays it and reproduces the summary's `success_rate` and `distance`.
"""

from __future__ import annotations

import argparse
import copy
import functools
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/tball.py` from a checkout: import as the package `train` (PEP 366)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "train"

import mpskills  # noqa: F401  (first: on a headless machine it selects MuJoCo's offscreen GL before mujoco loads)
import mujoco
import torch
from pytorch_kinematics.transforms import matrix_to_quaternion, quaternion_to_matrix

from mpskills.control import (ComputedTorqueController, LearnedOSC, MujocoForwardDynamics, OperationalSpaceController,
                              Samples)
from mpskills.learning import ENAC, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce
from mpskills.policies import DMPPolicy, GaussianSearch, TaskSpaceDMPPolicy, rollout_sensitivity_std, steady_state_std
from mpskills.primitives import DMP, PoseDMP, finite_difference
from mpskills.robots import Robot
from mpskills.sim import load_swing_demo, make_env
from .common import (Run, add_collector_arguments, conditional_flags, envs_per_worker, episode_frames, evaluate,
                     evaluate_protocol, learner_state, make_parser, positive_float, positive_int, seed_everything,
                     torch_threads, usage_errors)

# method -> (learner built from the search distribution and args, its step setting, that setting's default)
METHODS = {
    "enac": (lambda search, args: ENAC(search, kl_bound=_kl_bound(args), ridge=1e-6), "kl_bound", 4.0),
    "natural_pg": (lambda search, args: NaturalPG(search, kl_bound=_kl_bound(args)), "kl_bound", 4.0),
    "reinforce": (lambda search, args: Reinforce(search, kl_bound=_kl_bound(args)), "kl_bound", 2.0),
    "fd": (lambda search, args: FiniteDifference(search, kl_bound=_kl_bound(args), ridge=1e-6), "kl_bound", 16.0),
    "rwr": (lambda search, args: RWR(search, ess_fraction=args.ess_fraction), "ess_fraction", 0.5),
    "power": (lambda search, args: PoWER(search, transform="exponential", ess_fraction=args.ess_fraction),
              "ess_fraction", 0.5),
}
N_BASIS = {"joint": 8, "task": 15}  # pose imitation error of the swing: 83 mm with 8 basis functions, 3 mm with 15
# the defaults of the flags of one setting (parsed as None, so that a flag its setting does not use is refused)
JOINT_DEFAULTS = {"sigma_q": 0.08}
# task-space exploration: chosen on seeds 100-103 from {KL bound 4, adaptive, 1; sigma halved; batch 100}, the highest
# worst-seed success (docs/experiments/tball.md, "the selection on seeds 100-103")
TASK_DEFAULTS = {"sigma_x": 0.005, "sigma_r": 0.01, "singular_threshold": 0.1}
LEARNED_DEFAULTS = {"osc_states": 2048, "osc_actions": 8, "osc_models": 20, "osc_pretrain": 10, "osc_overlap": 3.0,
                    "osc_tolerance": 0.05, "osc_memory": 3}


def _kl_bound(args) -> float | None:
    """The learner's ``kl_bound``: ``--kl-bound adaptive`` is the learner's adapted bound (``None``)."""
    return None if args.kl_bound == "adaptive" else args.kl_bound


def _kl_bound_type(text: str) -> float | str:
    """argparse type of ``--kl-bound``: a finite number > 0 or ``adaptive``."""
    if text == "adaptive":
        return text
    try:
        return positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0 or adaptive, got {text!r}") from None


def build_parser():
    parser = make_parser("tball", __doc__, episodes=500)
    parser.add_argument("--space", choices=("joint", "task"), default="joint",
                        help="primitive space: joint DMP + computed torque, or flange PoseDMP + OSC (default joint)")
    parser.add_argument("--controller", choices=("analytic", "learned"), default="analytic",
                        help="task space: the analytical OSC or the RWR-learned LearnedOSC (default analytic)")
    parser.add_argument("--dynamics", choices=("sim", "robot"), default="sim",
                        help="model of the analytical executors: the simulator's arm with the bat (the env's mass_matrix,"
                             " bias_forces), or the Robot's torch model of the bare arm (default sim)")
    parser.add_argument("--method", "--algo", dest="algo", choices=sorted(METHODS), default="enac",
                        metavar="METHOD", help=f"learner: {', '.join(METHODS)} (default enac)")
    parser.add_argument("--batch", type=positive_int, default=50, help="episodes per iteration (default 50)")
    parser.add_argument("--eval-episodes", type=positive_int, default=50,
                        help="start perturbations the deterministic policy is evaluated on (default 50)")
    parser.add_argument("--eval-every", type=positive_int, default=2, help="evaluate every N iterations and at the end")
    parser.add_argument("--n-basis", type=positive_int, default=None,
                        help=f"basis functions per DoF (default {N_BASIS['joint']} joint, {N_BASIS['task']} task space)")
    parser.add_argument("--sigma-q", type=positive_float, default=None,
                        help="joint space: exploration in joint radians per basis function (default 0.08)")
    parser.add_argument("--sigma-x", type=positive_float, default=None,
                        help="task space: peak flange displacement per weight in metres (default 0.005: chosen on "
                             "seeds 100-103 over 0.01, docs/experiments/tball.md)")
    parser.add_argument("--sigma-r", type=positive_float, default=None,
                        help="task space: peak flange rotation per weight in radians (default 0.01: chosen with "
                             "--sigma-x)")
    parser.add_argument("--horizon", type=positive_int, default=120,
                        help="control steps of 10 ms per episode (default 120: the swing and the hit)")
    parser.add_argument("--singular-threshold", type=positive_float, default=None,
                        help="task space: the OSC damps task directions weaker than this fraction of sigma_max (default "
                             "0.1: the swing passes within sigma_min / sigma_max = 0.004 of arm7's wrist and elbow "
                             "singularities, q4, q6 ~ 0, where the joint-demonstration posture takes over)")
    parser.add_argument("--osc-states", type=positive_int, default=None,
                        help="learned OSC: states per RWR fit (default 2048)")
    parser.add_argument("--osc-actions", type=positive_int, default=None,
                        help="learned OSC: sampled commands per state (default 8)")
    parser.add_argument("--osc-models", type=positive_int, default=None,
                        help="learned OSC: local linear models (k-means centres of the swing, default 20)")
    parser.add_argument("--osc-pretrain", type=positive_int, default=None,
                        help="learned OSC: RWR fits around the imitated swing before learning (default 10)")
    parser.add_argument("--osc-overlap", type=positive_float, default=None,
                        help="learned OSC: receptive-field width over the spacing of their centres (default 3: the "
                             "executed swing's joints leave the demonstration's by up to 0.25 rad)")
    parser.add_argument("--osc-tolerance", type=positive_float, default=None,
                        help="learned OSC: fits take the states of a swing up to where its flange first leaves the "
                             "reference by more than this, in metres (default 0.05)")
    parser.add_argument("--osc-memory", type=positive_int, default=None,
                        help="learned OSC: each RWR fit regresses on the samples of the last N fits' states, its own "
                             "included (default 3: chosen on seeds 100-103 over 1 and 2, docs/experiments/tball.md)")
    for setting, text, kind in (("kl_bound", "KL bound of the gradient steps, or adaptive (the learner's adapted "
                                              "bound)", _kl_bound_type),
                                ("ess_fraction", "effective sample size over --batch that sets the EM temperature",
                                 positive_float)):
        defaults = ", ".join(f"{method} {value}" for method, (_, name, value) in METHODS.items() if name == setting)
        parser.add_argument(f"--{setting.replace('_', '-')}", type=kind, default=None,
                            help=f"{text} (default per method: {defaults})")
    add_collector_arguments(parser)
    parser.add_check(_check_args)
    return parser


def _check_args(parser, args) -> None:
    """Settings that exclude each other, flags their setting does not use (argparse errors), the per-setting defaults."""
    setting, default = METHODS[args.algo][1:]
    for name in ("kl_bound", "ess_fraction"):
        if name != setting and getattr(args, name) is not None:
            parser.error(f"argument --{name.replace('_', '-')}: does not apply to --method {args.algo}")
    if getattr(args, setting) is None:
        setattr(args, setting, default)
    if args.space == "joint" and args.controller != "analytic":
        parser.error("argument --controller: learned needs --space task (the joint space runs computed torque)")
    if args.controller == "learned" and args.dynamics != "sim":
        parser.error("argument --dynamics: applies to the analytical executors (the learned controller learns the "
                     "scene's own)")
    if args.controller == "learned" and args.backend != "local":
        parser.error("argument --backend: --controller learned refits on the states of the batch's swings, which it "
                     "reads from the exploring policy in this process: use --backend local")
    conditional_flags(parser, args, JOINT_DEFAULTS, args.space == "joint", "applies to --space joint (task space: "
                      "--sigma-x, --sigma-r)")
    conditional_flags(parser, args, TASK_DEFAULTS, args.space == "task", "applies to --space task")
    conditional_flags(parser, args, LEARNED_DEFAULTS, args.controller == "learned", "applies to --controller learned")
    args.n_basis = args.n_basis or N_BASIS[args.space]


def _flange_pose(robot, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Flange position ``[*, T, 3]`` and unit quaternion ``[*, T, 4]`` (w, x, y, z) along joint paths ``q``."""
    pos, rot = robot.forward_kinematics(q)
    return pos, matrix_to_quaternion(rot)


class Skill:
    """The T-ball skill of one space: primitive, controller, exploration std, the policy and its learned-OSC updates.

    ``env`` is a T-ball env of the run (its ``dt``, ``horizon`` and scene); ``generator`` draws the learned
    controller's fit states and commands."""

    def __init__(self, args, robot, env, demo, generator):
        self.args, self.robot, self.env = args, robot, env
        self.space, self.learned = args.space, None
        q, dt, n_basis = demo["q"].to(args.device), demo["dt"], args.n_basis
        if args.space == "joint":
            self.primitive = DMP.from_demonstration(q, dt, n_basis=n_basis)
            self.controller = ComputedTorqueController(robot, kp=400.0, kd=40.0).to(args.device)
            self.std = steady_state_std(self.primitive, args.sigma_q)
            self.posture = None
        else:
            self.primitive = PoseDMP.from_demonstration(*_flange_pose(robot, q), dt, n_basis=n_basis)
            qd = finite_difference(q, dt)
            self.posture = (q, qd, finite_difference(qd, dt))  # the joint demonstration the null space tracks
            self.osc = OperationalSpaceController(robot, "inertia", "pose", null_space="posture", q_rest=q[0],
                                                  singular_threshold=args.singular_threshold).to(args.device)
            self.std = rollout_sensitivity_std(self.primitive, env.horizon, env.dt, args.sigma_x, args.sigma_r)
            self.controller = self.osc
            if args.controller == "learned":
                self.learned = LearnedOSC.from_states(self.osc, q, args.osc_models, generator=generator,
                                                      posture_input=True, overlap=args.osc_overlap)
                self.dynamics = MujocoForwardDynamics(robot, _contact_free(env.model))
                self.memory = SampleMemory(args.osc_memory)
                self.controller = self.learned
        self.generator = generator

    def policy(self, search=None) -> DMPPolicy | TaskSpaceDMPPolicy:
        """The deterministic imitation (``search=None``) or the exploring policy (drawing each episode's parameters
        from its key); models from ``--dynamics``."""
        common = dict(search=search)
        if self.space == "joint":
            return DMPPolicy(self.primitive, self.controller, self.env.dt, self.env.horizon, dynamics=self.args.dynamics,
                             **common)
        dynamics = "robot" if self.learned is not None else self.args.dynamics  # a learned one takes no model inputs
        return TaskSpaceDMPPolicy(self.primitive, self.controller, self.env.dt, self.env.horizon, dynamics=dynamics,
                                  posture=self.posture, **common)

    # ------------------------------------------------------------------ learned operational-space control
    def _osc_state(self, q, qd, k, reference):
        """Commanded task accelerations ``x''_cmd`` ``[S, 6]`` and null-space accelerations ``q''_0`` ``[S, n]`` of
        states ``q, qd`` ``[S, n]`` at steps ``k`` ``[S]`` of pose references ``[S, ...]`` (one row per state)."""
        pos, vel, acc, quat, omega, omega_dot = reference
        kin = self.osc.kinematics(q, qd)
        xdd_cmd = self.osc.desired_acceleration(kin, pos, torch.cat([vel, omega], -1), torch.cat([acc, omega_dot], -1),
                                                quaternion_to_matrix(quat))
        posture = tuple(p[k.clamp_max(p.shape[0] - 1)] for p in self.posture)
        return xdd_cmd, self.osc.null_space_acceleration(q, qd, posture)

    def _fit(self, q, qd, k, reference) -> dict:
        xdd_cmd, qdd0 = self._osc_state(q, qd, k, reference)
        samples = self.learned.collect(q, qd, xdd_cmd, self.dynamics, self.args.osc_actions, generator=self.generator,
                                       qdd0=qdd0)
        return self.learned.fit(self.memory.add(samples))

    def _fit_around_swing(self, executed=None) -> dict:
        """One RWR fit on ``--osc-states`` states around the imitated swing, perturbed by 0.05 rad and 30 % of the joint
        velocities' RMS (at least 30 % of their overall RMS, so that joints at rest move too: the ball's contact kicks
        the wrist by ~3 rad/s; 10 % and 60 % gave 0 / 96 % and 100 / 0 % on seeds 100 / 101, 30 % 56 / 74 %), with the
        imitation's reference at their step (its feedback included): states of the joint demonstration, half of them
        replaced by ``executed`` states ``(q, q', k, reference)`` of swings the controller executed where given
        (:meth:`_on_swing`), so that every fit covers both the demonstration and the states the controller visits."""
        q, qd, _ = self.posture
        T, n = min(self.env.horizon, q.shape[0]), self.args.osc_states
        k = torch.randint(0, T, (n if executed is None else n - executed[0].shape[0],), generator=self.generator,
                          device=q.device)
        states = q[k], qd[k], k, tuple(r[k] for r in self.primitive.rollout(self.env.horizon, self.env.dt))
        if executed is not None:
            states = _cat(states, executed)
        qd_scale = 0.3 * qd.square().mean(0).sqrt().clamp_min(qd.square().mean().sqrt())
        noise = torch.randn(2, *states[0].shape, generator=self.generator, dtype=q.dtype, device=q.device)
        return self._fit(states[0] + 0.05 * noise[0], states[1] + qd_scale * noise[1], *states[2:])

    def pretrain(self, env) -> dict:
        """``--osc-pretrain`` fits around the imitated swing (:meth:`_fit_around_swing`), the second half of them on
        the swing the current controller executes too (one deterministic batch of ``env``'s starts)."""
        stats = {}
        for fit in range(self.args.osc_pretrain):
            executed = None
            if fit >= self.args.osc_pretrain // 2:
                policy = self.policy()
                episodes = evaluate(env, policy, "distance")["episodes"]
                executed = self._on_swing(episodes, policy, self.args.osc_states // 2)
            stats = self._fit_around_swing(executed)
        return stats

    def diagnose(self) -> dict:
        """The learned controller on the imitated swing (joint demonstration states, the imitation's reference):
        task-acceleration error ``|J q''(mu) + J' q' - x''_cmd|`` relative to ``|x''_cmd|`` (MuJoCo's dynamics of the
        scene), and the relative distance of its commands to the analytical law's, damped (``--singular-threshold``)
        and undamped (1e-6, the law the relabelled regression converges to)."""
        q, qd, _ = self.posture
        T = min(self.env.horizon, q.shape[0])
        q, qd, k = q[:T], qd[:T], torch.arange(T, device=q.device)
        reference = tuple(r[:T] for r in self.primitive.rollout(self.env.horizon, self.env.dt))
        xdd_cmd, qdd0 = self._osc_state(q, qd, k, reference)
        error = self.learned.task_error(q, qd, xdd_cmd, self.dynamics, qdd0).mean() / xdd_cmd.norm(dim=-1).mean()
        u = self.learned.mean(q, qd, xdd_cmd, qdd0)
        M, h = self.dynamics.mass_matrix_and_bias_forces(q, qd)
        out = {"path_task_error_rel": round(float(error), 4)}
        for name, threshold in (("damped", self.osc.singular_threshold), ("undamped", 1e-6)):
            osc = copy.copy(self.osc)
            osc.singular_threshold = threshold
            kin, (M_, F) = osc.kinematics(q, qd), osc.dynamics(q, qd, M, h)
            posture = tuple(p[:T] for p in self.posture)
            analytic = osc.optimal_command(q, kin.J, xdd_cmd - kin.dJqd, M_, F, osc.null_space_torque(q, qd, M_, F, posture))
            out[f"command_rel_error_{name}"] = round(float((u - analytic).norm() / analytic.norm()), 4)
        return out

    def improve(self, episodes, policy) -> dict:
        """One RWR fit of the learned controller around the swing, half of its states from the batch's episodes while
        on the swing (the paper's improvement during execution, :meth:`_fit_around_swing`, :meth:`_on_swing`); {} for
        an analytical controller or a lost batch."""
        if self.learned is None:
            return {}
        executed = self._on_swing(episodes, policy, self.args.osc_states // 2)
        return {} if executed is None else self._fit_around_swing(executed)

    def _on_swing(self, episodes, policy, n: int):
        """``n`` states ``(q, q', k, reference)`` drawn from the steps of ``episodes`` before the flange first leaves its
        reference by more than ``--osc-tolerance``, a joint first moves faster than twice the demonstration's top
        speed, or the simulation turns unstable (a lost swing's states lie outside the receptive fields, where a fit
        only extrapolates); None if there is none."""
        q, qd = episodes["q"], episodes["qd"]  # [B, T, n]
        T = q.shape[1]
        on_track = ((episodes["ee_pos"] - episodes["x_ref"]).norm(dim=-1) <= self.args.osc_tolerance) & (
            qd.abs().amax(-1) <= 2 * self.posture[1].abs().max())  # a swing's joint speeds, not a lost one's
        on_swing = (on_track & ~episodes["next", "unstable"].squeeze(-1)).long().cumprod(1).bool().reshape(-1)
        if not on_swing.any():
            return None
        rows = on_swing.nonzero().squeeze(-1)
        pick = rows[torch.randint(0, len(rows), (n,), generator=self.generator, device=q.device)]
        b, k = pick // T, pick % T
        return q[b, k], qd[b, k], k, tuple(r[b, k] for r in policy.episode_reference)


class SampleMemory:
    """The learned controller's last ``size`` RWR sample batches: a fit regresses on their union, so that one draw of
    states and commands does not decide the controller alone (a checkpoint holds them: ``state_dict``)."""

    def __init__(self, size: int):
        self.size, self.batches = size, []

    def add(self, samples: Samples) -> Samples:
        """Keep ``samples`` (dropping the oldest beyond ``size``) and return the union of the kept batches."""
        self.batches = [*self.batches, samples][-self.size:]
        return Samples.concatenate(self.batches)

    def state_dict(self) -> dict:
        return {"batches": [batch._asdict() for batch in self.batches]}

    def load_state_dict(self, state) -> None:
        self.batches = [Samples(**batch) for batch in state["batches"]]


def _cat(a, b):
    """Rows of ``a`` then ``b``: tensors, or tuples of tensors element by element."""
    return tuple(map(_cat, a, b)) if isinstance(a, tuple) else torch.cat([a, b])


def _contact_free(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of the scene without contacts: the learned controller models the arm and its bat, not the ball."""
    model = copy.copy(model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return model


def tracking_error(skill: Skill, episodes) -> dict:
    """Max tracking error of the deterministic episodes up to the ball contact (the ball moved by 1 mm) and overall.

    Joint space: ``|q - q_ref|`` per joint (rad); task space: ``|x - x_ref|`` (m) and the rotation angle
    ``2 acos |<quat, quat_ref>|`` (rad) of the flange.
    """
    ball = episodes["next", "ball_pos"]
    before = ((ball - episodes["ball_pos"][:, :1]).norm(dim=-1) > 1e-3).cumsum(1) == 0  # [N, T]
    if skill.space == "joint":
        error = (episodes["q"] - episodes["q_ref"]).abs()
        return {"joint_error_rad_before_contact": [round(float(e), 4) for e in error[before].amax(0)],
                "joint_error_rad": [round(float(e), 4) for e in error.amax((0, 1))]}
    pos_error = (episodes["ee_pos"] - episodes["x_ref"]).norm(dim=-1)
    quat = _flange_pose(skill.robot, episodes["q"])[1]
    rot_error = 2 * (quat * episodes["quat_ref"]).sum(-1).abs().clamp(max=1.0).acos()
    return {"position_error_m_before_contact": round(float(pos_error[before].max()), 5),
            "rotation_error_rad_before_contact": round(float(rot_error[before].max()), 5),
            "position_error_m": round(float(pos_error.max()), 5), "rotation_error_rad": round(float(rot_error.max()), 5)}


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    with torch_threads(args.threads), usage_errors(parser):
        return _main(args)


def _main(args) -> dict:
    seed_everything(args.seed)
    device = args.device
    demo = load_swing_demo()
    robot = Robot.load("arm7")
    env_kwargs = {"horizon": args.horizon, "dynamics_observations": True}
    # one collector worker's env (a picklable partial: the robot pickles as its description); the collector seeds it
    env_fn = functools.partial(make_env, "tball", robot=robot, num_envs=envs_per_worker(args), device=device,
                               **env_kwargs)
    # every evaluation sees the same start perturbations: episodes 0 .. N-1 of the seed + 1
    protocol = {"protocol": "final_step", "metric": "distance", "figures": ["success_rate", "distance"],
                "seed": args.seed + 1, "episodes": args.eval_episodes}
    eval_env = make_env("tball", robot=robot, num_envs=args.eval_episodes, device=device, **env_kwargs)
    evaluate_policy = functools.partial(evaluate_protocol, protocol, eval_env)

    osc_generator = torch.Generator(device=device).manual_seed(args.seed + 10_000)
    skill = Skill(args, robot, eval_env, demo, osc_generator)
    search = GaussianSearch(skill.primitive.get_parameters(), skill.std, learn_std=False)
    imitation, policy = skill.policy(), skill.policy(search)
    make_learner, setting, _ = METHODS[args.algo]
    learner = make_learner(search, args)
    iterations = args.iterations if args.iterations is not None else max(1, args.episodes // args.batch)
    stateful = {"search": search, **learner_state(learner)}  # and the controller, gains included:
    stateful["learned_osc" if skill.learned is not None else "controller"] = skill.controller
    if skill.learned is not None:
        stateful["osc_memory"] = skill.memory
    config = {"algo": args.algo, "batch": args.batch, "n_basis": args.n_basis, setting: getattr(args, setting),
              "eval_episodes": args.eval_episodes, "horizon": args.horizon, "space": args.space,
              "controller": args.controller, "dynamics": args.dynamics,
              **{name: getattr(args, name) for name in (*JOINT_DEFAULTS, *TASK_DEFAULTS, *LEARNED_DEFAULTS)
                 if getattr(args, name) is not None}}
    run = Run(args, "tball", stateful=stateful, config=config, generators={"osc": osc_generator},
              episodes_per_iteration=args.batch)
    pretrained = None  # the learned controller's diagnosis after its pre-training (a resumed run skips it)
    if run.start == 0:  # label the run in TensorBoard (Text tab) with its method and step setting
        run.logger.log_text("method", f"{args.space} space, {args.controller} controller, {args.algo} "
                                      f"({setting} {getattr(args, setting)})", 0)
        if skill.learned is not None:  # on starts of their own (seed + 2), neither the learning nor the evaluation's
            swing_env = make_env("tball", robot=robot, num_envs=args.batch, device=device, seed=args.seed + 2,
                                 **env_kwargs)
            stats, pretrained = skill.pretrain(swing_env), skill.diagnose()
            run.logger.log_text("learned_osc", f"pre-trained: {stats}, on the swing: {pretrained}", 0)

    before = evaluate_policy(imitation)
    imitation_tracking = tracking_error(skill, before["episodes"])
    run.log_baseline({"eval/success_rate": before["success_rate"], "eval/distance": before["distance"]})
    latest = before
    with run.collector(env_fn, policy, iterations) as batches:
        for iteration, episodes in zip(run.iterations(iterations), batches):
            returns = episodes["next", "reward"].sum((1, 2))
            stats = learner.update(episodes)
            osc_stats = skill.improve(episodes, policy)
            scalars = {"return/mean": returns.mean(), "return/std": returns.std(),
                       "exploration/success_rate": episodes["next", "success"][:, -1].float().mean(),
                       "exploration/distance": episodes["next", "distance"][:, -1].mean(),
                       "exploration/scale": search.stddev.mean(), "episodes": (iteration + 1) * args.batch,
                       **{f"learner/{k}": v for k, v in stats.items() if k not in ("return_mean", "return_std")},
                       **{f"learned_osc/{k}": v for k, v in osc_stats.items()}}
            evaluated = (iteration + 1) % args.eval_every == 0 or iteration + 1 == iterations
            if evaluated:
                latest = evaluate_policy(policy)
                scalars.update({"eval/success_rate": latest["success_rate"], "eval/distance": latest["distance"]})
            run.record(iteration, scalars)
            if run.wants_video(iteration, iterations):  # this iteration's policy, evaluated for the video if off schedule
                shown = latest if evaluated else evaluate_policy(policy)
                _log_swing(run, eval_env, skill, demo, shown["episodes"], iteration)
            run.logger.log_histograms({"mean": search.mean}, run.step(iteration), prefix="search")
    run.save_skill(policy, task="tball", env_kwargs=env_kwargs, evaluation=protocol)
    result = run.finish({"success_rate": latest["success_rate"], "imitation_success_rate": before["success_rate"],
                         "distance": latest["distance"], "imitation_distance": before["distance"],
                         "episodes": iterations * args.batch, "eval_episodes": args.eval_episodes,
                         "algo": args.algo, "space": args.space, "controller": args.controller, "dynamics": args.dynamics,
                         "imitation_tracking": imitation_tracking, "tracking": tracking_error(skill, latest["episodes"]),
                         **({"learned_osc": skill.diagnose(), "learned_osc_pretrained": pretrained}
                            if skill.learned is not None else {})})
    if not args.json:
        print(f"T-ball ({args.space} space, {args.controller} controller) success rate of the deterministic policy "
              f"over {args.eval_episodes} tee positions: imitation {result['imitation_success_rate']:.0%} -> after "
              f"{result['episodes']} {args.algo} episodes {result['success_rate']:.0%} (mean flight "
              f"{result['imitation_distance']:.2f} m -> {result['distance']:.2f} m)")
    return result


def _log_swing(run: Run, env, skill: Skill, demo, episodes, iteration: int) -> None:
    """Figures (flange path in 3-D beside the demonstration's; joint space: the joints over their reference) and a
    video of the first evaluation episode of the deterministic policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    demo_path = skill.robot.forward_kinematics(demo["q"])[0]
    path = episodes["ee_pos"][0].cpu()
    figure = plt.figure(figsize=(5, 4.5))
    axes = figure.add_subplot(projection="3d")
    axes.plot(*demo_path.T, "k--", label="demonstration")
    if skill.space == "task":
        axes.plot(*episodes["x_ref"][0].cpu().T, "C1:", label="PoseDMP reference")
    axes.plot(*path.T, "C0", label="executed")
    axes.scatter(*episodes["ball_pos"][0, 0].cpu(), color="C3", label="ball")
    axes.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", title=f"flange path, iteration {iteration}")
    axes.legend(fontsize=7)
    step = run.step(iteration)
    run.logger.log_figure("swing/flange_path", figure, step)
    if skill.space == "joint":
        q, q_ref = episodes["q"][0].cpu(), episodes["q_ref"][0].cpu()
        t = torch.arange(q.shape[0]) * env.dt
        figure, axes = plt.subplots(figsize=(6, 3.5))
        for j in range(q.shape[1]):
            axes.plot(t, q[:, j], color=f"C{j}", label=env.robot.joint_names[j])
            axes.plot(t, q_ref[:, j], color=f"C{j}", linestyle=":")
        axes.set(xlabel="t [s]", ylabel="q [rad]", title=f"swing after iteration {iteration} (dotted: DMP reference)")
        axes.legend(fontsize=6, ncol=2)
        run.logger.log_figure("swing/joints", figure, step)
    frames = episode_frames(env, episodes[0])
    if frames is not None:
        run.logger.log_video("swing/video", frames, step, fps=50)


if __name__ == "__main__":
    main()
