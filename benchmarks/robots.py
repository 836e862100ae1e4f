"""Robot models benchmark: batched torch kinematics/dynamics of arm7 vs MuJoCo's C functions on the same batch.

Kinematics = end-effector Jacobian J(q) and J'(q, q') q'; dynamics = M(q) and h(q, q') = qfrc_bias.
torch: ``Robot.jacobian_and_dot_qdot`` (the link-first spatial chain) and ``Robot.mass_matrix_and_bias_forces``
(CRBA + RNEA), one call for the whole batch; for reference also the same J and J' q' through pytorch-kinematics
(``SerialChain.jacobian`` with ``torch.func.jvp`` for J' = dJ/dq [q']), one call for the whole batch.
torch and MuJoCo get the same number of threads (``--threads``, default 1: the MuJoCo loop is single-threaded).
MuJoCo, the fastest ways found for a batch of states:
  - kinematics: a loop over one MjData of mj_kinematics, mj_comPos, mj_comVel, mj_jacBody, mj_jacDot
    (``mujoco.batch`` has no J');
  - dynamics: ``mujoco.batch.Batch.forward(stage=mjSTAGE_VEL)`` on ``--threads`` threads with contacts disabled,
    reading the bound sparse ``M`` (scattered to dense with numpy) and ``qfrc_bias``; and a loop over one MjData
    of mj_kinematics, mj_comPos, mj_crb, mj_fullM, mj_comVel, mj_rne (for reference).
Every MuJoCo timing includes writing the states in and reading dense outputs out, as torch's does.
Medians over ``--repeats`` calls after a warm-up, of wall-clock time and of this process's CPU time (the
robust figure on a shared machine, where wall time also counts the time other processes hold the cores);
speedup = MuJoCo time / torch time (> 1: torch faster), wall-clock in the headline keys, CPU time in the
``*_cpu`` keys. The last line printed is JSON.
"""

from __future__ import annotations

import argparse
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

from mpskills.robots import Robot


def _median_seconds(fn, repeats: int, sync=lambda: None) -> tuple[float, float]:
    """Median wall-clock and median process CPU seconds of ``fn()`` over `repeats` calls after one warm-up."""
    fn()
    sync()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


class _MujocoLoop:
    """MuJoCo's C functions called per state on one MjData."""

    def __init__(self, robot: Robot):
        self.model = robot.mj_model
        self.data = mujoco.MjData(self.model)
        self.body = self.model.body(robot.ee_link).id

    def kinematics(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m, d, nv = self.model, self.data, self.model.nv
        jac, jac_dot = np.zeros((len(q), 6, nv)), np.zeros((len(q), 6, nv))
        for i in range(len(q)):
            d.qpos[:], d.qvel[:] = q[i], qd[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_comVel(m, d)
            mujoco.mj_jacBody(m, d, jac[i, :3], jac[i, 3:], self.body)
            mujoco.mj_jacDot(m, d, jac_dot[i, :3], jac_dot[i, 3:], d.xpos[self.body], self.body)
        return jac, np.einsum("bij,bj->bi", jac_dot, qd)

    def dynamics(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m, d, nv = self.model, self.data, self.model.nv
        mass, bias = np.zeros((len(q), nv, nv)), np.zeros((len(q), nv))
        for i in range(len(q)):
            d.qpos[:], d.qvel[:] = q[i], qd[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_crb(m, d)
            mujoco.mj_fullM(m, d, mass[i])
            mujoco.mj_comVel(m, d)
            mujoco.mj_rne(m, d, 0, bias[i])
        return mass, bias


class _MujocoBatch:
    """``mujoco.batch`` over the whole batch of states, all CPU threads, contacts off."""

    def __init__(self, robot: Robot, n: int, threads: int):
        model = mujoco.MjModel.from_xml_path(str(robot.urdf_path))
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        self.batch = Batch(model, n, nthread=threads, persistent=True)
        self.qpos, self.qvel = self.batch.bind("qpos"), self.batch.bind("qvel")
        self.sparse_mass, self.bias = self.batch.bind("M"), self.batch.bind("qfrc_bias")
        # sparse M: row i holds columns M_colind[M_rowadr[i] : M_rowadr[i] + M_rownnz[i]] (lower triangle)
        self.rows = np.repeat(np.arange(model.nv), model.M_rownnz)
        self.cols = model.M_colind.copy()
        self.nv = model.nv

    def dynamics(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.qpos[:], self.qvel[:] = q, qd
        self.batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        mass = np.zeros((len(q), self.nv, self.nv))
        mass[:, self.rows, self.cols] = self.sparse_mass
        mass[:, self.cols, self.rows] = self.sparse_mass
        return mass, self.bias.copy()


def _pk_jacobian_and_dot_qdot(robot: Robot, q: torch.Tensor, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """J and J' q' through pytorch-kinematics: one jacobian call for the batch, J' by forward-mode autodiff."""
    jac, jac_dot = torch.func.jvp(robot.pk_chain(q.dtype, q.device).jacobian, (q,), (qd,))
    return jac, (jac_dot @ qd.unsqueeze(-1)).squeeze(-1)


def _states(robot: Robot, n: int, dtype: torch.dtype, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits.unbind(-1)
    q = lo + (hi - lo) * torch.rand(n, robot.n_dofs, generator=g, dtype=torch.float64)
    qd = robot.velocity_limits * (2 * torch.rand(n, robot.n_dofs, generator=g, dtype=torch.float64) - 1)
    return q.to(dtype=dtype, device=device), qd.to(dtype=dtype, device=device)


def run(batch_sizes: list[int], repeats: int, dtype: torch.dtype, device: str, threads: int) -> dict:
    torch.set_num_threads(threads)
    robot = Robot.load("arm7")
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    loop = _MujocoLoop(robot)
    rows = []
    for n in batch_sizes:
        q, qd = _states(robot, n, dtype, device)
        qn, qdn = q.double().cpu().numpy(), qd.double().cpu().numpy()
        batch = _MujocoBatch(robot, n, threads)
        # the baselines compute the same quantities as torch (checked once, loosely for float32)
        tol = 1e-8 if dtype == torch.float64 else 1e-2
        for ours, theirs in ((robot.jacobian_and_dot_qdot(q, qd), loop.kinematics(qn, qdn)),
                             (_pk_jacobian_and_dot_qdot(robot, q, qd), loop.kinematics(qn, qdn)),
                             (robot.mass_matrix_and_bias_forces(q, qd), loop.dynamics(qn, qdn)),
                             (robot.mass_matrix_and_bias_forces(q, qd), batch.dynamics(qn, qdn))):
            for a, b in zip(ours, theirs):
                assert np.abs(a.double().cpu().numpy() - b).max() <= tol * max(1.0, np.abs(b).max())
        times = {
            "torch_kinematics": _median_seconds(lambda: robot.jacobian_and_dot_qdot(q, qd), repeats, sync),
            "pk_kinematics": _median_seconds(lambda: _pk_jacobian_and_dot_qdot(robot, q, qd), repeats, sync),
            "torch_dynamics": _median_seconds(lambda: robot.mass_matrix_and_bias_forces(q, qd), repeats, sync),
            "mujoco_loop_kinematics": _median_seconds(lambda: loop.kinematics(qn, qdn), repeats),
            "mujoco_loop_dynamics": _median_seconds(lambda: loop.dynamics(qn, qdn), repeats),
            "mujoco_batch_dynamics": _median_seconds(lambda: batch.dynamics(qn, qdn), repeats),
        }
        row = {"batch": n}
        for clock, index in (("", 0), ("_cpu", 1)):
            t = {key: value[index] for key, value in times.items()}
            row.update({f"{key}{clock}": value * 1e3 for key, value in t.items()})
            mujoco_dynamics = min(t["mujoco_loop_dynamics"], t["mujoco_batch_dynamics"])
            row[f"kinematics_speedup{clock}"] = t["mujoco_loop_kinematics"] / t["torch_kinematics"]
            row[f"pk_kinematics_speedup{clock}"] = t["mujoco_loop_kinematics"] / t["pk_kinematics"]
            row[f"dynamics_speedup{clock}"] = mujoco_dynamics / t["torch_dynamics"]
        rows.append(row)
    return {"robot": "arm7", "dtype": str(dtype).removeprefix("torch."), "device": device,
            "threads": threads, "repeats": repeats, "rows_ms": rows}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 1024, 4096])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads = mujoco.batch threads")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    parser.add_argument("--results-dir", type=Path, default=None,
                        help="where robots_<dtype>.json goes (default: benchmarks/results)")
    args = parser.parse_args(argv)
    start = machine_info()
    result = run(args.batch_sizes, args.repeats, getattr(torch, args.dtype), args.device, args.threads)
    last = result["rows_ms"][-1]
    result["dynamics_speedup_vs_mujoco"] = last["dynamics_speedup"]
    result["kinematics_speedup_vs_mujoco"] = last["kinematics_speedup"]
    result["pk_kinematics_speedup_vs_mujoco"] = last["pk_kinematics_speedup"]
    for key in ("dynamics", "kinematics", "pk_kinematics"):
        result[f"{key}_speedup_vs_mujoco_cpu"] = last[f"{key}_speedup_cpu"]
    result["at_batch"] = last["batch"]
    if not args.json:
        for clock, name in (("", "wall-clock"), ("_cpu", "process CPU")):
            print(f"arm7, {result['dtype']} on {args.device}, {args.threads} thread(s); median {name} ms")
            print("| batch | torch J+J'qd | pytorch-kinematics J+J'qd | MuJoCo loop J+J'qd | speedup (pk) "
                  "| torch M+h | MuJoCo loop M+h | mujoco.batch M+h | speedup |")
            print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
            for r in result["rows_ms"]:
                print(f"| {r['batch']} | {r['torch_kinematics' + clock]:.3f} | {r['pk_kinematics' + clock]:.3f} "
                      f"| {r['mujoco_loop_kinematics' + clock]:.3f} | {r['kinematics_speedup' + clock]:.2f} "
                      f"({r['pk_kinematics_speedup' + clock]:.2f}) | {r['torch_dynamics' + clock]:.3f} "
                      f"| {r['mujoco_loop_dynamics' + clock]:.3f} | {r['mujoco_batch_dynamics' + clock]:.3f} "
                      f"| {r['dynamics_speedup' + clock]:.2f} |")
    write_result(f"robots_{result['dtype']}", result, start=start, directory=args.results_dir)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
