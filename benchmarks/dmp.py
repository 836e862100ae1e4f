"""DMP rollout and imitation speed: mpskills side by side with mp_pytorch, movement_primitives, pydmps and the
memory-bandwidth floor, in one process.

Workload: 7-DoF, 50-basis, 1000-step DMPs (dt = 1 ms) at batch 1, 64, 1024 and 4096, float32 on CPU.
- mpskills rollout: `DMP.rollout` without coupling (the product with the cached trajectory basis, chunk by chunk in
  time from 128 columns (batch x DoFs): per 100-step chunk one small GEMM over the forcing weights active in it
  (14 of 50 here), the goal and the chunk's start state, written into its time slice (`DMP._rollout_basis`); one
  GEMM at batch 1; the basis is built once per (n_steps, dt, tau), its build time is reported separately, the
  chunks' bases are built from it in the warm-up), returning pos, vel and acc.
  The ZOH stepping path (rollout with a coupling term) is timed as well.
- mp_pytorch: its batched torch DMP (`MPFactory.init_mp("dmp")`, Euler loop over time) and, up to batch
  `PRODMP_MAX_BATCH`, its ProDMP (`"prodmp"`, the DMP's closed-form solution: faster at small batches), pos and vel
  (means only); the speedup is over the faster of the two.
- movement_primitives (`DMP.open_loop`) and pydmps (`DMPs_discrete.rollout`, Python loop) roll out one trajectory
  at a time: a few trajectories are timed (in turn with the batch's slow contestants) and the time per trajectory
  is multiplied by the batch. movement_primitives is timed with its default integrator (Cython RK4) and with its
  Cython Euler step (`step_function="euler-cython"`, about 2x faster, reproducing the demonstrations about as
  well); the speedups are over the faster of the two (`fastest`), both times are in `per_trajectory_s`.
- floor: the bytes of pos/vel/acc the rollout writes divided by this machine's copy bandwidth, i.e. the time
  of a tensor copy of that many bytes into a preallocated buffer, timed in the same process and interleaved
  with the rollouts. A copy reads as many bytes as it writes, the rollout only writes them (its inputs, the
  basis and the coefficients, are small), so `write_floor_s`, the time of filling that buffer (`fill_`, a write
  of the output's bytes and nothing else), is the stricter floor: `rollout_time_over_write_floor` (measured here
  at batch 1024, the fill took 0.5-0.8 of the copy).
- imitation: `DMP.from_demonstration` on the whole batch (one ridge solve) vs movement_primitives `imitate`
  and pydmps `imitate_path` per demonstration (scaled per demonstration); mp_pytorch's DMP has no imitation.
  Its floor, timed in the same process: the shared-basis least-squares projection `X^T Y` as one GEMM
  (`[n_basis + 1, T] @ [T, batch * n_dofs]`, ~0.7 GFLOP at batch 1024) plus one copy of the demonstrations
  (a memory pass over them); `imitation_time_over_floor` is mpskills' time over that sum. mpskills caches its
  imitation operators (the features and the forcing target's adjoint) per (T, dt, tau): they are built in the
  warm-up call (about 10 ms here), so the times are those of imitating again at one length, as a training loop or
  a data set of equal-length demonstrations does; the peers fit from scratch every call.
- pose: `PoseDMP.rollout` (position DMP + unit-quaternion DMP on one phase, 6 x 50 weights) at batch 1024 vs
  movement_primitives' `CartesianDMP.open_loop` (Cython quaternion step, one trajectory at a time, time x batch),
  the faster of its position integrators as above.
Same task on every side: before any timing, each contestant's imitation + rollout of the peer trajectories'
demonstrations is compared with them (`reproduction_error`: the largest error over samples, DoFs and
demonstrations as a fraction of that DoF's range; the pose DMPs on their positions); the run stops if one exceeds
`REPRODUCTION_TOLERANCE` = 0.25 (measured: mpskills 2e-4, movement_primitives 5e-3 with RK4 and 7e-3 with Euler,
pydmps 0.11, whose phase decays with its default alpha_x = 1; a DMP that did not imitate, zero weights, misses
these demonstrations by 0.7-0.9).
mp_pytorch's DMP has no imitation and is not checked (its Euler loop does the same work whatever its weights).
All torch contestants run under `torch.no_grad()`. Every repetition times each contestant once, in turn, so
load from other processes hits all of them alike; the tables report medians. glibc is asked to keep freed
large blocks (mallopt) so that no contestant pays page faults for fresh output buffers, as with a caching
allocator on GPU. Run as a script, numpy's OpenBLAS gets one thread (`OPENBLAS_NUM_THREADS=1` unless set): the
numpy peers solve small per-trajectory problems (a [1000, 50] basis), on which OpenBLAS's threads only wait for
cores that torch's threads hold; measured here, movement_primitives' imitation took 7.4 ms per trajectory on one
BLAS thread and 74-105 ms on its default two (torch at 1 or 2 threads), 8.4 against 24 ms without torch.
`--threads` sets torch's threads; `numpy_blas_threads` in the result records OpenBLAS's.

`python benchmarks/dmp.py --json` writes `benchmarks/results/dmp.json` (`write_result`, the figures at batch 1024
on top) and ends with one JSON line of them.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # before numpy loads OpenBLAS (see the docstring)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import ctypes  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.results import machine_info, write_result  # noqa: E402
from mpskills.primitives import DMP, PoseDMP, quat_exp  # noqa: E402

N_DOFS, N_BASIS, N_STEPS, DT = 7, 50, 1000, 0.001
REPRODUCTION_TOLERANCE = 0.25  # largest reproduction error of a contestant, as a fraction of a DoF's range
PRODMP_MAX_BATCH = 1024  # mp_pytorch's ProDMP is timed up to this batch (its time grows faster than its DMP's)


def _keep_freed_memory() -> None:
    """Ask glibc to serve large blocks from the heap and keep them when freed (no mmap/munmap per tensor)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 1 << 30)
    libc.mallopt(m_trim_threshold, 1 << 30)


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _interleaved_medians(contestants: dict, repeats: int) -> dict:
    """Median wall time of each callable, timing each once per repetition in turn (after one warm-up call)."""
    for fn in contestants.values():
        fn()
    times = {name: [] for name in contestants}
    for _ in range(repeats):
        for name, fn in contestants.items():
            times[name].append(_timed(fn))
    return {name: statistics.median(ts) for name, ts in times.items()}


def _demonstrations(batch: int, generator: torch.Generator) -> torch.Tensor:
    """Minimum-jerk reaches between random start and goal plus a smooth random wiggle: `[batch, T, n_dofs]`."""
    s = torch.linspace(0, 1, N_STEPS)[:, None]
    start, goal = torch.randn(2, batch, 1, N_DOFS, generator=generator)
    wiggle = 0.2 * torch.randn(batch, 1, N_DOFS, generator=generator) * torch.sin(2 * torch.pi * s) ** 2
    return start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5) + wiggle


def _mp_pytorch_rollout(batch: int, generator: torch.Generator, mp_type: str = "dmp"):
    """mp_pytorch's rollout of `batch` random DMPs (pos and vel) as a callable: its `"dmp"` (Euler loop over time) or
    its `"prodmp"` (the same DMP's closed-form solution, Li et al. 2023), with the same basis and gains."""
    from mp_pytorch.mp import MPFactory

    extra = {"auto_scale_basis": False} if mp_type == "prodmp" else {}
    mp = MPFactory.init_mp(
        mp_type=mp_type, num_dof=N_DOFS, tau=(N_STEPS - 1) * DT, learn_tau=False, learn_delay=False,
        mp_args=dict(num_basis=N_BASIS, basis_bandwidth_factor=2, num_basis_outside=0, alpha=25.0,
                     alpha_phase=25.0 / 3, dt=DT, weights_scale=torch.ones(N_BASIS), goal_scale=1.0,
                     relative_goal=False, **extra),
    )
    times = (torch.arange(N_STEPS) * DT).expand(batch, N_STEPS)
    params = 100 * torch.randn(batch, N_DOFS * (N_BASIS + 1), generator=generator)
    zeros = torch.zeros(batch, N_DOFS)

    # a ProDMP can also give the trajectories' covariances (on by default); a rollout is the mean only
    mean_only = dict(get_pos_cov=False, get_pos_std=False, get_vel_cov=False, get_vel_std=False) if mp_type == "prodmp" \
        else {}

    def run():
        mp.update_inputs(times=times, params=params, init_time=times[:, 0], init_pos=zeros, init_vel=zeros)
        return mp.get_trajs(get_pos=True, get_vel=True, **mean_only)

    return run


def _pose_demo(demo: np.ndarray) -> np.ndarray:
    """A pose demonstration `[T, 7]` (position, quaternion w, x, y, z) from a 7-DoF one: its first three DoFs
    as the position, the next three as a rotation vector."""
    quat = quat_exp(torch.as_tensor(demo[:, 3:6]) / 2).numpy()
    return np.concatenate([demo[:, :3], quat], axis=1)


def _pose_dmp(batch: int, generator: torch.Generator) -> PoseDMP:
    return PoseDMP(N_BASIS, weights=100 * torch.randn(batch, 6, N_BASIS, generator=generator),
                   goal_pos=torch.randn(batch, 3, generator=generator), y0_pos=torch.randn(batch, 3, generator=generator),
                   goal_quat=quat_exp(torch.randn(batch, 3, generator=generator) / 2),
                   y0_quat=quat_exp(torch.randn(batch, 3, generator=generator) / 2), tau=(N_STEPS - 1) * DT)


def _imitation_floor(demos: torch.Tensor) -> dict:
    """The floor's two parts as callables: the projection GEMM `[n_basis + 1, T] @ [T, batch * n_dofs]` and one
    copy of the demonstrations into a preallocated buffer."""
    projection = torch.rand(N_BASIS + 1, N_STEPS)
    matrix = demos.movedim(-2, 0).reshape(N_STEPS, -1).contiguous()  # the GEMM's operand, laid out for it
    target = torch.empty_like(demos)
    return {"floor: projection GEMM": lambda: projection @ matrix, "floor: copy of the demos": lambda: target.copy_(demos)}


def fastest(per_trajectory: dict, peer: str) -> float:
    """A peer's seconds per trajectory with the fastest of its integrators that were timed: the smallest of
    `per_trajectory[peer]` (its default step function) and of its variants `per_trajectory[f"{peer} (<step>)"]`."""
    return min(s for name, s in per_trajectory.items() if name == peer or name.startswith(f"{peer} ("))


def _movement_primitives_peers(n_traj: int, demos: np.ndarray) -> dict:
    """movement_primitives' rollout (default RK4 and, where built, the Cython Euler step), pose rollout and imitation
    as callables over `n_traj` trajectories one by one; `demos [n_traj, T, n_dofs]` float64."""
    from movement_primitives.dmp import DMP as MPDMP
    from movement_primitives.dmp import CartesianDMP
    from movement_primitives.dmp._dmp import DMP_STEP_FUNCTIONS

    t = np.arange(N_STEPS) * DT
    mp_dmps, cartesian = [], []
    for demo in demos[:n_traj]:
        dmp = MPDMP(n_dims=N_DOFS, execution_time=t[-1], dt=DT, n_weights_per_dim=N_BASIS, int_dt=DT)
        dmp.imitate(t, demo)
        mp_dmps.append(dmp)
        pose = CartesianDMP(execution_time=t[-1], dt=DT, n_weights_per_dim=N_BASIS, int_dt=DT)
        pose.imitate(t, _pose_demo(demo))
        cartesian.append(pose)
    contestants = {
        "movement_primitives pose rollout": lambda: [dmp.open_loop() for dmp in cartesian],
        "movement_primitives rollout": lambda: [dmp.open_loop() for dmp in mp_dmps],
        "movement_primitives imitation": lambda: [dmp.imitate(t, demo) for dmp, demo in zip(mp_dmps, demos)],
    }
    if "euler-cython" in DMP_STEP_FUNCTIONS:
        contestants["movement_primitives pose rollout (euler-cython)"] = \
            lambda: [dmp.open_loop(step_function="euler-cython") for dmp in cartesian]
        contestants["movement_primitives rollout (euler-cython)"] = \
            lambda: [dmp.open_loop(step_function="euler-cython") for dmp in mp_dmps]
    return contestants


def _per_trajectory_peers(n_traj: int, demos: np.ndarray) -> dict:
    """movement_primitives and pydmps, rollout and imitation, as callables over `n_traj` trajectories one by one."""
    import pydmps

    py_dmps = [pydmps.DMPs_discrete(n_dmps=N_DOFS, n_bfs=N_BASIS, dt=DT) for _ in range(n_traj)]
    for dmp, demo in zip(py_dmps, demos):
        dmp.imitate_path(demo.T)
    return {
        **_movement_primitives_peers(n_traj, demos),
        "pydmps rollout": lambda: [dmp.rollout() for dmp in py_dmps],
        "pydmps imitation": lambda: [dmp.imitate_path(demo.T) for dmp, demo in zip(py_dmps, demos)],
    }


def reproduction_errors(peers: dict, demos: torch.Tensor) -> dict:
    """Each contestant's imitation + rollout of `demos [n, T, n_dofs]` (the peers' own callables, which imitated
    them) against them: the largest error over samples, DoFs and demonstrations as a fraction of the DoF's range
    (pose DMPs: positions, the demonstrations' first three DoFs). mpskills: `DMP.from_demonstration` and
    `PoseDMP.from_demonstration` on the demonstrations' dtype, rolled out for T steps."""
    reference = demos.double().numpy()
    span = reference.max(1) - reference.min(1)  # [n, n_dofs]

    def error(trajectories, dofs=N_DOFS) -> float:
        return float(max((abs(np.asarray(y)[:, :dofs] - demo[:, :dofs]).max(0) / s[:dofs]).max()
                         for y, demo, s in zip(trajectories, reference, span)))

    with torch.no_grad():
        ours = DMP.from_demonstration(demos, DT, N_BASIS).rollout(N_STEPS, DT).pos
        poses = torch.as_tensor(np.stack([_pose_demo(demo) for demo in reference]), dtype=demos.dtype)
        pose = PoseDMP.from_demonstration(poses[..., :3], poses[..., 3:], DT, N_BASIS).rollout(N_STEPS, DT).pos
    errors = {"mpskills rollout": error(ours.double().numpy()), "mpskills pose rollout": error(pose.double().numpy(), 3)}
    for name, outputs in ((name, peers[name]()) for name in peers if "rollout" in name):
        if name.startswith("pydmps"):
            errors[name] = error([y for y, _, _ in outputs])  # (y, dy, ddy)
        else:
            errors[name] = error([y for _, y in outputs], 3 if "pose" in name else N_DOFS)  # (T, Y)
    return errors


def run(batches: list[int], repeats: int, peer_trajectories: int, seed: int) -> dict:
    _keep_freed_memory()
    generator = torch.Generator().manual_seed(seed)
    demos = _demonstrations(max(batches), generator)
    peers = _per_trajectory_peers(peer_trajectories, demos[:peer_trajectories].double().numpy())
    errors = reproduction_errors(peers, demos[:peer_trajectories])
    if max(errors.values()) > REPRODUCTION_TOLERANCE:
        raise RuntimeError(f"a contestant does not reproduce the demonstrations it imitated (error / range, tolerance "
                           f"{REPRODUCTION_TOLERANCE}): {errors}")
    results = {"numpy_blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "reproduction_error": errors, "batches": {}}
    for batch in batches:
        dmp = DMP(N_DOFS, N_BASIS, weights=100 * torch.randn(batch, N_DOFS, N_BASIS, generator=generator),
                  goal=torch.randn(batch, N_DOFS, generator=generator), y0=torch.randn(batch, N_DOFS, generator=generator),
                  tau=(N_STEPS - 1) * DT)
        coupling = torch.zeros(batch, N_STEPS, N_DOFS)
        source = torch.rand(3 * batch * N_STEPS * N_DOFS)  # as many bytes as pos, vel and acc
        target = torch.empty_like(source)
        build_s = _timed(lambda: dmp.trajectory_basis(N_STEPS, DT))
        mp_pytorch = {"mp_pytorch rollout": _mp_pytorch_rollout(batch, generator)}
        if batch <= PRODMP_MAX_BATCH:
            mp_pytorch["mp_pytorch rollout (prodmp)"] = _mp_pytorch_rollout(batch, generator, "prodmp")
        pose = _pose_dmp(batch, generator)
        contestants = {
            "mpskills rollout": lambda: dmp.rollout(N_STEPS, DT),
            "copy (bandwidth)": lambda: target.copy_(source),
            "write (fill)": lambda: target.fill_(1.0),
            "mpskills imitation": lambda: DMP.from_demonstration(demos[:batch], DT, N_BASIS),
            **_imitation_floor(demos[:batch]),
        }
        slow = {**mp_pytorch, "mpskills coupled rollout (ZOH stepping)":
                lambda: dmp.rollout(N_STEPS, DT, coupling=coupling),
                "mpskills pose rollout": lambda: pose.rollout(N_STEPS, DT), **peers}  # peers timed in turn with ours
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the few random demos whose goal lies close to their start
            medians = _interleaved_medians(contestants, repeats)
            medians.update(_interleaved_medians(slow, max(3, repeats // 3)))
        per_traj = {name: medians.pop(name) / peer_trajectories for name in peers}
        floor_s = medians.pop("copy (bandwidth)")  # bytes written / copy bandwidth for that many bytes
        write_floor_s = medians.pop("write (fill)")  # the output's bytes written, nothing read
        imitation_floor_s = medians.pop("floor: projection GEMM") + medians.pop("floor: copy of the demos")
        bandwidth = source.numel() * source.element_size() / floor_s
        ours = medians["mpskills rollout"]
        results["batches"][batch] = {
            **{f"{name}_s": s for name, s in medians.items()},
            "per_trajectory_s": per_traj,
            "basis_build_s": build_s,
            "copy_bandwidth_GBps": bandwidth / 1e9,
            "floor_s": floor_s,
            "rollout_time_over_floor": ours / floor_s,
            "write_floor_s": write_floor_s,
            "rollout_time_over_write_floor": ours / write_floor_s,
            "rollout_speedup_vs_mp_pytorch": fastest(medians, "mp_pytorch rollout") / ours,
            "rollout_speedup_vs_movement_primitives": fastest(per_traj, "movement_primitives rollout") * batch / ours,
            "rollout_speedup_vs_pydmps": per_traj["pydmps rollout"] * batch / ours,
            "imitation_speedup_vs_movement_primitives":
                per_traj["movement_primitives imitation"] * batch / medians["mpskills imitation"],
            "imitation_speedup_vs_pydmps": per_traj["pydmps imitation"] * batch / medians["mpskills imitation"],
            "imitation_floor_s": imitation_floor_s,
            "imitation_time_over_floor": medians["mpskills imitation"] / imitation_floor_s,
            "pose_rollout_speedup_vs_movement_primitives":
                fastest(per_traj, "movement_primitives pose rollout") * batch / medians["mpskills pose rollout"],
        }
    per_batch = [r["per_trajectory_s"] for r in results["batches"].values()]
    results["per_trajectory_s"] = {name: statistics.median(p[name] for p in per_batch) for name in peers}  # all batches
    return results


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3g}"


def print_tables(results: dict, peer_trajectories: int) -> None:
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"7 DoF, 50 basis, 1000 steps, float32, torch threads = {torch.get_num_threads()}, "
          f"{os.cpu_count()} CPUs, load average {load}; times in ms (medians).")
    print(f"movement_primitives and pydmps: {peer_trajectories} trajectories timed one by one, "
          "time per trajectory x batch.\n")
    print("| batch | mpskills | coupled (ZOH) | mp_pytorch | movement_primitives* | pydmps* | floor | mpskills / floor "
          "| mpskills / write floor |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for batch, r in results["batches"].items():
        ours, per_traj = r["mpskills rollout_s"], r["per_trajectory_s"]
        print(f"| {batch} | {_ms(ours)} | {_ms(r['mpskills coupled rollout (ZOH stepping)_s'])} | "
              f"{_ms(r['mp_pytorch rollout_s'])} ({r['rollout_speedup_vs_mp_pytorch']:.3g}x) | "
              f"{_ms(fastest(per_traj, 'movement_primitives rollout') * batch)} ({r['rollout_speedup_vs_movement_primitives']:.3g}x) | "
              f"{_ms(per_traj['pydmps rollout'] * batch)} ({r['rollout_speedup_vs_pydmps']:.3g}x) | "
              f"{_ms(r['floor_s'])} | {r['rollout_time_over_floor']:.2f} | {r['rollout_time_over_write_floor']:.2f} |")
    print("\nImitation (fit weights, goal, start from demonstrations; mp_pytorch's DMP has none):\n")
    print("| batch | mpskills | floor | mpskills / floor | movement_primitives* | pydmps* |")
    print("|---:|---:|---:|---:|---:|---:|")
    for batch, r in results["batches"].items():
        per_traj = r["per_trajectory_s"]
        print(f"| {batch} | {_ms(r['mpskills imitation_s'])} | {_ms(r['imitation_floor_s'])} | "
              f"{r['imitation_time_over_floor']:.2f} | "
              f"{_ms(per_traj['movement_primitives imitation'] * batch)} ({r['imitation_speedup_vs_movement_primitives']:.3g}x) | "
              f"{_ms(per_traj['pydmps imitation'] * batch)} ({r['imitation_speedup_vs_pydmps']:.3g}x) |")
    print("\nPose rollout (PoseDMP: position + quaternion DMP on one phase; CartesianDMP one at a time):\n")
    print("| batch | mpskills | movement_primitives CartesianDMP* |")
    print("|---:|---:|---:|")
    for batch, r in results["batches"].items():
        per_traj = r["per_trajectory_s"]
        print(f"| {batch} | {_ms(r['mpskills pose rollout_s'])} | "
              f"{_ms(fastest(per_traj, 'movement_primitives pose rollout') * batch)} "
              f"({r['pose_rollout_speedup_vs_movement_primitives']:.3g}x) |")
    bw = [r["copy_bandwidth_GBps"] for r in results["batches"].values()]
    first = next(iter(results["batches"].values()))
    print(f"\ncopy bandwidth {min(bw):.1f}-{max(bw):.1f} GB/s; trajectory basis built once in {_ms(first['basis_build_s'])} ms.")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--repeats", type=int, default=15, help="repetitions of the fast contestants")
    parser.add_argument("--peer-trajectories", type=int, default=3,
                        help="trajectories timed one by one for movement_primitives and pydmps")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the figures at batch 1024")
    parser.add_argument("--results-dir", type=Path, default=None,
                        help="where --json writes dmp.json (default: benchmarks/results)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    start = machine_info()
    results = run(args.batches, args.repeats, args.peer_trajectories, args.seed)
    print_tables(results, args.peer_trajectories)
    if args.json:
        key = 1024 if 1024 in results["batches"] else max(results["batches"])
        headline = {k: v for k, v in results["batches"][key].items() if "speedup" in k or "floor" in k}
        figures = {"batch": key, **headline, **results}
        write_result("dmp", figures, start=start, directory=args.results_dir)
        print(json.dumps({"benchmark": "dmp", **figures}))
    return results


if __name__ == "__main__":
    main()
