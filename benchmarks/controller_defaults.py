"""Controllers' defaults on robots nobody tuned them for: each controller at its defaults against its best gain setting.

Three serial arms written for this benchmark (``arm_urdf``: primitive cylinders, explicit solid-cylinder inertials,
the URDF's effort limits and joint damping), none of them the project's planar3, arm7 or tests/data/arm7_custom:

- ``ur6``: a UR5-like 6-DoF arm (yaw, three pitches, yaw, pitch), links 0.09-0.43 m, 1-4 kg, effort 150 / 28 N m;
- ``light4``: a light 4-DoF arm (yaw, three pitches), 0.15 m links of 0.1-0.2 kg, effort 2 N m (gravity alone
  takes 0.6 N m of it at the home posture);
- ``heavy7``: a heavy 7-DoF arm (alternating yaw / pitch), 5-15 kg links, 1 m reach, effort 60-400 N m.

References (a fixed set, sized to the robot's reach ``r`` so that the task is the same on every arm), in MuJoCo
through ``make_env`` (10 ms control period, torques held over it, clipped to the effort limits):

- joint space (``PDGravityController``, ``ComputedTorqueController``): ``minimum_jerk`` 0.5 rad on every joint
  in 1 s from the home posture, then 0.5 s held; ``dmp``: a ``DMP`` (10 basis functions per joint) imitated from
  the minimum-jerk move of half that amplitude (1.5 s recorded) and rolled out to the goal home + 0.5 rad (the
  primitive's generalisation to a new goal), its rollout's position, velocity and acceleration;
- task space (``OperationalSpaceController``, position task): ``figure8`` of amplitude ``0.15 r`` and period 2 s
  in the x-z plane through the home position, 1.5 s (errors after the first 0.5 s, as train/osc.py);
  ``point_to_point``: a minimum-jerk move of the end effector by ``0.15 r`` along (1, 0, -1) / sqrt(2) in 1 s,
  then 0.5 s held.

Figures per controller, robot and reference: ``rms`` and ``max`` of the tracking error relative to the motion's
amplitude (joint: per-joint error over 0.5 rad; task: the end-effector distance over ``0.15 r``), ``saturation``
(fraction of (step, joint) commands at or beyond the URDF's effort limit), ``chatter`` (fraction of (step, joint) at
which the command reverses by more than 5 % of the effort limit twice in a row) and ``unstable`` (the env's flag or a
non-finite command). "Default" is the controller with only the robot given (``PDGravityController`` has no
default gains, so its default is ``PDGravityController.from_bandwidth(robot, q_home)``, omega = 10); "tuned" is the
best ``rms`` of a natural-frequency grid ``OMEGAS`` (``K_p = omega^2``, ``K_d = 2 omega``, scaled by each joint's
inertia with the others free for PD (``from_bandwidth(omega)``), task-space ``kp = omega^2`` for the OSC), among the
settings that stay stable and do not chatter.
``default_over_tuned`` is ``rms_default / rms_tuned`` (1: the default is the grid's best). ``pd_fixed_gains`` is PD
plus gravity with the computed-torque defaults' numbers used as torques per radian (``kp = 100, kd = 20``
N m / rad): what a robot-free constant default of PD would do. ``pd_velocity_loop_rate`` per robot is
``velocity_loop_rate`` of the default PD: ``dt`` times the largest rate of ``M^-1 K_d``, above 2 the derivative loop
is unstable in discrete time at the 10 ms control period and the command chatters (bounded by the effort limits, so
never ``unstable``); ``from_bandwidth``'s rule keeps it at most ``2 zeta omega n dt``.

``learned_osc`` per robot: ``LearnedOSC`` at its defaults learning the figure 8 by train/osc.py's protocol
(``learned_osc``; ``--learned-iterations``, default 12, of 2048 states x 8 commands), against the analytical law of
the same task.

``python benchmarks/controller_defaults.py --json`` writes ``benchmarks/results/controller_defaults.json``
(``write_result``) and ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import torch
from torchrl.envs.utils import step_mdp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.results import machine_info, write_result  # noqa: E402
from mpskills.control import (ComputedTorqueController, LearnedOSC, MujocoForwardDynamics,  # noqa: E402
                             OperationalSpaceController, PDGravityController)
from mpskills.primitives import DMP  # noqa: E402
from mpskills.robots import Robot  # noqa: E402
from mpskills.sim import make_env  # noqa: E402

DTYPE = torch.float64
JOINT_AMPLITUDE = 0.5  # rad, every joint
TASK_FRACTION = 0.15  # of the reach
MOVE_S, HOLD_S, SETTLE_S = 1.0, 0.5, 0.5
CHATTER_FRACTION = 0.05
CONTROL_DT = 0.01  # s, make_env's control period on these URDFs (MuJoCo's 2 ms step, frame_skip 5)
LEARNED_ITERATIONS = 12
OMEGAS = (5.0, 10.0, 20.0, 40.0)  # rad/s, natural frequencies of the tuned grid
DEFAULT_OMEGA = {"pd_gravity": 10.0, "computed_torque": 10.0, "osc": 20.0}

# per joint: (axis, length of the link it moves in m, mass kg, effort N m, damping N m s / rad); links along z
ARMS = {
    "ur6": (
        ("z", 0.09, 4.0, 150.0, 0.5), ("y", 0.425, 3.5, 150.0, 0.5), ("y", 0.39, 2.5, 150.0, 0.3),
        ("y", 0.1, 1.2, 28.0, 0.1), ("z", 0.1, 1.2, 28.0, 0.1), ("y", 0.08, 1.0, 28.0, 0.05),
    ),
    "light4": (
        ("z", 0.05, 0.2, 2.0, 0.01), ("y", 0.15, 0.2, 2.0, 0.01), ("y", 0.15, 0.15, 2.0, 0.005),
        ("y", 0.15, 0.1, 2.0, 0.005),
    ),
    "heavy7": (
        ("z", 0.1, 15.0, 400.0, 2.0), ("y", 0.4, 12.0, 400.0, 2.0), ("z", 0.05, 10.0, 200.0, 1.0),
        ("y", 0.35, 8.0, 200.0, 1.0), ("z", 0.05, 6.0, 100.0, 0.5), ("y", 0.1, 5.0, 60.0, 0.5),
        ("z", 0.05, 5.0, 60.0, 0.2),
    ),
}
HOME = {
    "ur6": (0.0, 0.6, 1.2, 0.5, 0.0, 0.6),
    "light4": (0.0, 0.5, 1.0, 0.6),
    "heavy7": (0.0, 0.5, 0.0, 1.2, 0.0, 0.6, 0.0),
}


def arm_urdf(name: str, joints) -> str:
    """URDF of a serial arm on a fixed base: joint ``i`` at the tip of link ``i - 1`` moves link ``i``, a solid cylinder
    (radius ``0.1 * length + 0.02``) along z with its inertia ``m (3 r^2 + L^2) / 12``, ``m r^2 / 2`` about its centre;
    the end-effector link ``tool`` at the last link's tip; joint limits +-3 rad (+-2 rad on pitch joints)."""
    parts = [f'<robot name="{name}">',
             '<mujoco><compiler angle="radian" fusestatic="false" inertiafromgeom="false" discardvisual="true" '
             'autolimits="true"/></mujoco>',
             '<link name="base"><inertial><mass value="5"/><inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" '
             'izz="0.05"/></inertial></link>']
    parent, offset = "base", 0.0
    for i, (axis, length, mass, effort, damping) in enumerate(joints, start=1):
        radius = 0.1 * length + 0.02
        ixx, izz = mass * (3 * radius**2 + length**2) / 12, mass * radius**2 / 2
        limit = 2.0 if axis == "y" else 3.0
        vector = {"y": "0 1 0", "z": "0 0 1"}[axis]
        parts += [
            f'<joint name="j{i}" type="revolute"><parent link="{parent}"/><child link="link{i}"/>'
            f'<origin xyz="0 0 {offset}"/><axis xyz="{vector}"/>'
            f'<limit lower="-{limit}" upper="{limit}" effort="{effort}" velocity="5"/>'
            f'<dynamics damping="{damping}"/></joint>',
            f'<link name="link{i}"><inertial><origin xyz="0 0 {length / 2}"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{ixx:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>'
            f'<collision><origin xyz="0 0 {length / 2}"/><geometry><cylinder radius="{radius:.4g}" '
            f'length="{length}"/></geometry></collision></link>',
        ]
        parent, offset = f"link{i}", length
    parts += [f'<joint name="tool_joint" type="fixed"><parent link="{parent}"/><child link="tool"/>'
              f'<origin xyz="0 0 {offset}"/></joint>',
              '<link name="tool"><inertial><mass value="0.01"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" '
              'iyz="0" izz="1e-6"/></inertial></link>', "</robot>"]
    return "\n".join(parts)


def load_arm(name: str, directory: Path) -> Robot:
    """``ARMS[name]`` written as ``<directory>/<name>.urdf`` and loaded with ``ee_link="tool"``, contacts off in its
    MuJoCo model (as train/osc.py: the references touch nothing and no law models contact; heavy7's links 3 and 5
    touch at its home posture)."""
    path = Path(directory) / f"{name}.urdf"
    path.write_text(arm_urdf(name, ARMS[name]))
    robot = Robot.load(path, ee_link="tool")
    robot.mj_model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return robot


def reach(name: str) -> float:
    """Distance from the first pitch joint to the tool along the links (m)."""
    lengths = [length for _, length, *_ in ARMS[name]]
    return sum(lengths[1:])


def minimum_jerk(t: torch.Tensor, duration: float):
    """``s(t) = 10 u^3 - 15 u^4 + 6 u^5`` (``u = t / duration`` clamped to [0, 1]) and its first two derivatives."""
    u = (t / duration).clamp(0.0, 1.0)
    moving = (t < duration).to(t)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    sd = (30 * u**2 - 60 * u**3 + 30 * u**4) / duration * moving
    sdd = (60 * u - 180 * u**2 + 120 * u**3) / duration**2 * moving
    return s, sd, sdd


def joint_reference(kind: str, q_home: torch.Tensor, n_steps: int, dt: float):
    """``(q, q', q'')`` ``[n_steps + 1, n_dofs]`` at ``t_k = k dt``: the minimum-jerk move or the DMP rollout."""
    t = torch.arange(n_steps + 1, dtype=DTYPE) * dt
    delta = torch.full_like(q_home, JOINT_AMPLITUDE)
    if kind == "minimum_jerk":
        s, sd, sdd = (v.unsqueeze(-1) for v in minimum_jerk(t, MOVE_S))
        return q_home + s * delta, sd * delta, sdd * delta
    if kind == "dmp":
        demo = q_home + minimum_jerk(t, MOVE_S)[0].unsqueeze(-1) * 0.5 * delta
        dmp = DMP.from_demonstration(demo, dt, n_basis=10)
        rollout = dmp.rollout(n_steps + 1, dt, goal=q_home + delta)
        return rollout.pos.detach(), rollout.vel.detach(), rollout.acc.detach()
    raise ValueError(f"kind: expected 'minimum_jerk' or 'dmp', got {kind!r}")


def _summary(errors: torch.Tensor, u: torch.Tensor, limits: torch.Tensor, unstable: bool) -> dict:
    """Figures of one run: ``errors`` ``[T, ...]`` already relative to the amplitude, commands ``u`` ``[T, n_dofs]``.

    ``chatter``: the fraction of (step, joint) at which the command reverses with both its increments above
    ``CHATTER_FRACTION`` of the effort limit (a loop oscillating at the control period, bounded by the clipping).
    """
    finite = bool(torch.isfinite(u).all() and torch.isfinite(errors).all())
    step = u.diff(dim=0)
    large = step.abs() > CHATTER_FRACTION * limits
    reversing = (step[1:] * step[:-1] < 0) & large[1:] & large[:-1]
    return {"rms": float(errors.square().mean().sqrt()) if finite else math.inf,
            "max": float(errors.abs().max()) if finite else math.inf,
            "saturation": float((u.abs() >= limits * (1 - 1e-9)).to(DTYPE).mean()),
            "chatter": float(reversing.to(DTYPE).sum() / u.numel()),
            "unstable": bool(unstable or not finite)}


@torch.no_grad()
def track_joint(robot: Robot, controller, kind: str, q_home: torch.Tensor) -> dict:
    """Closed-loop run of a joint-space controller on the via-point env from ``q_home`` along ``joint_reference``."""
    env = make_env("via_point", robot=robot, num_envs=1, q0=q_home, horizon=round((MOVE_S + HOLD_S) / CONTROL_DT))
    q_ref, qd_ref, qdd_ref = joint_reference(kind, q_home, env.horizon, env.dt)
    td, errors, commands, unstable = env.reset(), [], [], False
    for k in range(env.horizon):
        u = controller(td["q"], td["qd"], q_ref[k:k + 1], qd_ref[k:k + 1], qdd_ref[k:k + 1])
        td["action"] = torch.nan_to_num(u, nan=0.0)  # a NaN command is recorded, the simulation flagged below
        td = env.step(td)
        commands.append(u[0])
        errors.append((td["next", "q"][0] - q_ref[k + 1]) / JOINT_AMPLITUDE)
        unstable |= bool(td["next", "unstable"].any())
        td = step_mdp(td)
    return _summary(torch.stack(errors), torch.stack(commands), robot.effort_limits.to(DTYPE), unstable)


@torch.no_grad()
def track_task(robot: Robot, controller, kind: str, q_home: torch.Tensor, amplitude: float) -> dict:
    """Closed-loop run of an operational-space controller from ``q_home``: the figure 8 or the point-to-point move."""
    horizon = round((MOVE_S + HOLD_S) / CONTROL_DT)
    env = make_env("figure8", robot=robot, num_envs=1, q0=q_home, horizon=horizon, amplitude=amplitude)
    direction = torch.tensor([1.0, 0.0, -1.0], dtype=DTYPE) / math.sqrt(2.0)

    def reference(t):
        if kind == "figure8":
            return env.reference(t)
        s, sd, sdd = (v.unsqueeze(-1) for v in minimum_jerk(t, MOVE_S))
        return env.center + amplitude * s * direction, amplitude * sd * direction, amplitude * sdd * direction

    if kind not in ("figure8", "point_to_point"):
        raise ValueError(f"kind: expected 'figure8' or 'point_to_point', got {kind!r}")
    td, errors, commands, unstable = env.reset(), [], [], False
    for _ in range(env.horizon):
        x, xd, xdd = reference(td["time"][:, 0])
        u = controller(td["q"], td["qd"], x, xd, xdd)
        td["action"] = torch.nan_to_num(u, nan=0.0)
        td = env.step(td)
        commands.append(u[0])
        x_next = reference(td["next", "time"][:, 0])[0]
        errors.append((td["next", "ee_pos"][0] - x_next[0]).norm() / amplitude)
        unstable |= bool(td["next", "unstable"].any())
        td = step_mdp(td)
    errors = torch.stack(errors)
    if kind == "figure8":
        errors = errors[(torch.arange(1, horizon + 1) * env.dt) > SETTLE_S]
    return _summary(errors, torch.stack(commands), robot.effort_limits.to(DTYPE), unstable)


def controllers(robot: Robot, q_home: torch.Tensor):
    """``{name: (default controller, omega -> controller at that natural frequency, "joint" | "task")}``."""
    return {
        "pd_gravity": (PDGravityController.from_bandwidth(robot, q_home),
                       lambda w: PDGravityController.from_bandwidth(robot, q_home, omega=w), "joint"),
        "computed_torque": (ComputedTorqueController(robot),
                            lambda w: ComputedTorqueController(robot, kp=w**2, kd=2 * w), "joint"),
        "osc": (OperationalSpaceController(robot), lambda w: OperationalSpaceController(robot, kp=w**2), "task"),
        "pd_fixed_gains": (PDGravityController(robot, kp=100.0, kd=20.0), None, "joint"),
    }


def velocity_loop_rate(robot: Robot, q: torch.Tensor, kd: torch.Tensor, dt: float) -> float:
    """``dt`` times the largest rate of ``M(q)^-1 K_d`` (``kd`` ``[n_dofs]``, a PD controller's derivative gains): the
    derivative feedback, held over the control period ``dt``, is unstable in discrete time above 2."""
    M = robot.mass_matrix(q)
    return float(dt * torch.linalg.eigvals(torch.linalg.solve(M, torch.diag(kd.to(M)))).real.max())


def learned_osc(robot: Robot, q_home: torch.Tensor, amplitude: float, iterations: int, states: int = 2048,
                actions: int = 8, models: int = 20, seed: int = 0) -> dict:
    """``LearnedOSC`` at its defaults learning the figure 8 by train/osc.py's protocol (its ``track`` and
    ``perturbed_states``; task ``OperationalSpaceController(robot, q_rest=q_home)``): tracking RMS (m, after 0.5 s of
    one 2 s period) of the analytical law and of the learned one after each of ``iterations`` RWR fits of ``states``
    x ``actions`` one-step samples, and the learned command's error on the analytical path relative to the
    analytical command (over the joints whose analytical torque is not identically zero)."""
    from train.osc import analytic_commands, perturbed_states, track

    env = make_env("figure8", robot=robot, num_envs=1, q0=q_home, amplitude=amplitude)
    osc = OperationalSpaceController(robot, q_rest=q_home)
    analytic = track(env, osc, osc)
    reference = analytic_commands(osc, analytic["q"], analytic["qd"], analytic["xdd_cmd"])
    active = reference.abs().amax(0) > 1e-9
    generator = torch.Generator().manual_seed(seed)
    learner = LearnedOSC.from_states(osc, analytic["q"], models, generator=generator)
    dynamics = MujocoForwardDynamics(robot)
    curve = []
    for _ in range(iterations):
        learner.fit(learner.collect(*perturbed_states(analytic, states, generator), dynamics, actions,
                                    generator=generator))
        u = learner.mean(analytic["q"], analytic["qd"], analytic["xdd_cmd"])
        error = float((u - reference)[:, active].norm() / reference[:, active].norm())
        curve.append({"rms_m": float(track(env, learner, osc)["rms"]), "command_rel_err": error})
    return {"analytic_rms_m": float(analytic["rms"]), "learned": curve, "states": states, "actions": actions,
            "models": models, "seed": seed}


def run(name: str, robot: Robot, omegas=OMEGAS) -> dict:
    """Every controller's default and tuned figures on one robot: ``{controller: {reference: {...}}}``."""
    q_home = torch.tensor(HOME[name], dtype=DTYPE)
    amplitude = TASK_FRACTION * reach(name)
    results = {}
    for controller, (default, at_omega, space) in controllers(robot, q_home).items():
        references = ("minimum_jerk", "dmp") if space == "joint" else ("figure8", "point_to_point")

        def measure(c, kind):
            return track_joint(robot, c, kind, q_home) if space == "joint" else track_task(robot, c, kind, q_home,
                                                                                               amplitude)

        results[controller] = {}
        for kind in references:
            entry = {"default": measure(default, kind)}
            if at_omega is not None:
                grid = {w: measure(at_omega(w), kind) for w in omegas}
                stable = {w: r for w, r in grid.items() if not r["unstable"] and r["chatter"] == 0.0}
                best = min(stable, key=lambda w: stable[w]["rms"]) if stable else None
                entry["grid"] = {f"{w:g}": r for w, r in grid.items()}
                entry["tuned_omega"] = best
                entry["tuned"] = None if best is None else stable[best]
                entry["default_over_tuned"] = None if best is None else entry["default"]["rms"] / stable[best]["rms"]
            results[controller][kind] = entry
    return results


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="write benchmarks/results/controller_defaults.json")
    parser.add_argument("--learned-iterations", type=int, default=LEARNED_ITERATIONS,
                        help=f"RWR iterations of LearnedOSC per robot (default {LEARNED_ITERATIONS}; 0 skips it)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start, wall = machine_info(), time.perf_counter()
    figures = {"robots": {}, "omegas": list(OMEGAS), "default_omega": DEFAULT_OMEGA}
    with tempfile.TemporaryDirectory() as directory:
        for name in ARMS:
            robot = load_arm(name, Path(directory))
            q_home = torch.tensor(HOME[name], dtype=DTYPE)
            figures["robots"][name] = {
                "n_dofs": robot.n_dofs, "reach_m": reach(name), "mass_kg": sum(m for _, _, m, *_ in ARMS[name]),
                "effort_limits": robot.effort_limits.tolist(),
                "pd_velocity_loop_rate": velocity_loop_rate(
                    robot, q_home, PDGravityController.from_bandwidth(robot, q_home).kd, CONTROL_DT),
                "results": run(name, robot)}
            if args.learned_iterations:
                figures["robots"][name]["learned_osc"] = learned_osc(robot, q_home, TASK_FRACTION * reach(name),
                                                                     args.learned_iterations)
    ratios = [entry["default_over_tuned"] for robot in figures["robots"].values()
              for name, per_controller in robot["results"].items() for entry in per_controller.values()
              if entry.get("default_over_tuned") is not None]
    defaults = [entry["default"] for robot in figures["robots"].values()
                for name, per_controller in robot["results"].items() if name in DEFAULT_OMEGA
                for entry in per_controller.values()]
    figures["summary"] = {
        "default_over_tuned_max": max(ratios),
        "default_rms_max": max(d["rms"] for d in defaults),
        "default_saturation_max": max(d["saturation"] for d in defaults),
        "default_unstable": sum(d["unstable"] for d in defaults),
        "default_chatter_max": max(d["chatter"] for d in defaults),
        "pd_fixed_gains_saturation_min": min(e["default"]["saturation"] for robot in figures["robots"].values()
                                             for e in robot["results"]["pd_fixed_gains"].values()),
    }
    figures["wall_s"] = time.perf_counter() - wall
    if args.json:
        write_result("controller_defaults", figures, start=start)
    print(json.dumps({"benchmark": "controller_defaults", **figures["summary"], "wall_s": round(figures["wall_s"], 1)}))
    return figures


if __name__ == "__main__":
    main()
