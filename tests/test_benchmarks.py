"""Smoke tests of the benchmarks' harnesses: defaults.py (the JSON it writes and its ratio), sim.py (its figures
at a tiny size; the Ray path (e) is left to tests/test_collect.py, the multiprocess ones start workers for tens of
seconds), dmp.py (the peers it times and checks), and where robots.py, learning.py and experiments.py write."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import defaults, experiments, learning, robots, sim  # noqa: E402
from benchmarks import dmp as dmp_bench  # noqa: E402
from mpskills.control import ComputedTorqueController  # noqa: E402
from mpskills.policies import steady_state_std  # noqa: E402
from mpskills.primitives import DMP  # noqa: E402
from mpskills.sim import load_swing_demo  # noqa: E402


def test_defaults_over_tuned_hand_example():
    # start -10, tuned reaches -2 (improvement 8), defaults reach -4 (improvement 6): 6 / 8
    assert defaults.defaults_over_tuned(-10.0, -4.0, -2.0, best_improvement=8.0) == pytest.approx(0.75, abs=1e-15)
    # defaults better than the grid's pick on the reported seeds: above 1
    assert defaults.defaults_over_tuned(1.0, 4.0, 3.0, best_improvement=5.0) == pytest.approx(1.5, abs=1e-15)
    # far worse than the start: clipped at -1
    assert defaults.defaults_over_tuned(0.0, -100.0, 1.0, best_improvement=1.0) == -1.0
    # tuned improvement below 1 % of the best learner's on the problem: undefined
    assert defaults.defaults_over_tuned(0.0, 0.001, 0.009, best_improvement=1.0) is None
    assert defaults.defaults_over_tuned(0.0, 0.0, 0.0, best_improvement=0.0) is None


def test_problems_are_vectorised_and_start_below_their_optimum():
    for problem in defaults.problems():
        theta = problem.mean + problem.std * torch.randn(7, problem.n_params, generator=torch.Generator().manual_seed(0),
                                                         dtype=problem.mean.dtype)
        batch = problem.value(theta)
        one_by_one = torch.stack([problem.value(t[None])[0] for t in theta])
        assert batch.shape == (7,) and torch.allclose(batch, one_by_one, rtol=1e-12, atol=0)
        if problem.optimum is not None:
            assert problem.value(problem.mean[None])[0] < problem.optimum


def test_quick_run_writes_the_summary(tmp_path):
    figures = defaults.main(["--quick", "--results-dir", str(tmp_path), "--learners", "FD,RWR,PoWER"])
    record = json.loads((tmp_path / "defaults.json").read_text())
    results = record["results"]
    assert record["name"] == "defaults" and results["quick"] and results == json.loads(json.dumps(figures))
    assert set(results["defaults_over_tuned"]) == {p.name for p in defaults.problems()}
    assert set(results["defaults_over_tuned"]["power_one_episode"]) == {"PoWER"}
    assert set(results["defaults_over_tuned"]["negative_offset"]) == {"FD", "RWR", "PoWER"}
    defined = [v for row in results["defaults_over_tuned"].values() for v in row.values() if v is not None]
    assert results["n_defined"] == len(defined) and results["defaults_over_tuned_min"] == min(defined)
    for problem, row in results["details"].items():
        start = results["problems"][problem]["initial_return"]
        for name, detail in row.items():
            default, tuned = detail["default"], detail["tuned"]
            assert len(default["curve_mean"]) == results["problems"][problem]["updates"] + 1
            assert default["curve_mean"][0] == pytest.approx(start, rel=1e-12)
            assert all(0 < f <= 1 or math.isnan(f) for f in default["std_fraction_min"])
            ratio = results["defaults_over_tuned_raw"][problem][name]
            if ratio is not None:  # the ratio of the recorded seed-mean finals
                expected = (default["final_mean"] - start) / (tuned["final_mean"] - start)
                assert ratio == pytest.approx(expected, rel=1e-12)


def test_sim_tiny_run_writes_its_figures(tmp_path):
    figures = sim.main(["--robots", "arm7", "--num-envs", "4", "--horizon", "5", "--repeats", "1", "--workers", "0",
                        "--ray-workers", "0", "--tball-iterations", "0", "--results-dir", str(tmp_path), "--json"])
    record = json.loads((tmp_path / "sim.json").read_text())
    assert record["name"] == "sim" and record["results"] == figures and figures["torch_threads"] == 1
    rates = {k: figures[f"{k}_arm7_steps_per_s"] for k in ("raw", "rollout", "collector")}
    assert all(rate > 0 for rate in rates.values())
    # the ratio of the unrounded rates; the rates are rounded to whole env-steps/s (about 500 here)
    assert figures["collector_over_raw_arm7"] == pytest.approx(rates["collector"] / rates["raw"], rel=0.01, abs=1e-3)
    assert 0 < figures["construct_s_local"] <= figures["startup_s_local"]
    assert not any(k.startswith(("multiprocess_", "ray_arm7", "tball_iteration_s_", "startup_s_ray")) for k in figures)


def test_sim_tball_times_the_training_scripts_skill():
    env_fn, policy, learner = sim.tball_skill(horizon=5)
    demo = load_swing_demo()
    dmp = DMP.from_demonstration(demo["q"], demo["dt"], n_basis=8)  # train/tball.py: 8 basis functions per joint
    torch.testing.assert_close(policy.search.mean, dmp.get_parameters(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(policy.search.stddev, steady_state_std(dmp, 0.08), rtol=1e-12, atol=0)
    controller = policy.module.executor.controller
    assert isinstance(controller, ComputedTorqueController)
    assert (controller.kp == 400.0).all() and (controller.kd == 40.0).all()  # train/tball.py's gains
    assert learner.policy is policy.search and (learner.kl_bound, learner.ridge) == (4.0, 1e-6)  # eNAC at its default
    assert env_fn(num_envs=3).batch_size == (3,)
    seconds = sim.bench_tball(episodes=2, horizon=5, iterations=2, variants={"local": ("local", 1, None)})
    assert set(seconds) == {"tball_startup_s_local", "tball_iteration_s_local"}
    assert all(0 < s < 60 for s in seconds.values())
    assert all(nthread == 1 for backend, _, nthread in sim.TBALL_VARIANTS.values() if backend == "multiprocess")
    with pytest.raises(ValueError, match="2 workers, which must divide episodes = 3"):
        sim.bench_tball(episodes=3, horizon=5, iterations=1, variants={"two": ("multiprocess", 2, 1)})
    with pytest.raises(SystemExit):
        sim.main(["--only-tball", "--tball-iterations", "0"])
    physics = sim.tball_physics(episodes=2, horizon=5, repeats=1)
    assert set(physics) == {"tball_physics_s", "tball_physics_s_half"} and all(0 < s < 60 for s in physics.values())



def test_sim_tball_runs_report_the_median_run_figures(monkeypatch):
    """(f)'s figures are the medians over its runs of each run's figures and ratios, every run kept."""
    times = iter([(1.0, 0.5), (1.2, 1.0), (0.9, 0.6)])  # (1 worker, 2 workers): speedups 2, 1.2, 1.5

    def bench(episodes, horizon, iterations):
        one, two = next(times)
        return {"tball_iteration_s_local": 0.5, "tball_iteration_s_multiprocess_1": one,
                "tball_iteration_s_multiprocess_2": two}

    monkeypatch.setattr(sim, "bench_tball", bench)
    figures = sim.tball_runs(3, episodes=2, horizon=5, iterations=1)
    assert figures["tball_iteration_speedup_2_workers"] == 1.5  # the median run's, not 1.0 / 0.6 of the medians
    assert figures["tball_iteration_s_multiprocess_1"] == 1.0 and figures["tball_iteration_s_multiprocess_2"] == 0.6
    assert figures["tball_iteration_2_workers_over_local"] == pytest.approx(0.5 / 0.6, rel=1e-12)
    assert [run["tball_iteration_speedup_2_workers"] for run in figures["tball_run_figures"]] == [2.0, 1.2, 1.5]
    with pytest.raises(SystemExit):
        sim.main(["--only-tball", "--tball-runs", "0"])

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def _committed(*names: str) -> dict:
    return {name: (RESULTS / name).read_bytes() if (RESULTS / name).is_file() else None for name in names}


def test_results_dir_keeps_the_committed_results(tmp_path):
    # a small trial run of each script goes to --results-dir; benchmarks/results stays as committed
    written = ("robots_float64.json", "probe.json", "learning.json", "learning.png")
    committed = _committed(*written)
    figures = robots.main(["--batch-sizes", "2", "--repeats", "1", "--results-dir", str(tmp_path), "--json"])
    record = json.loads((tmp_path / "robots_float64.json").read_text())
    assert record["name"] == "robots_float64" and record["results"]["rows_ms"] == figures["rows_ms"]
    assert [row["batch"] for row in figures["rows_ms"]] == [2]

    script = tmp_path / "script.py"  # a training script's protocol: --json --seed S --logdir D, a JSON line last
    script.write_text("import json, sys\nargs = sys.argv[1:]\n"
                      "print(json.dumps({'seed_seen': int(args[args.index('--seed') + 1]), 'extra': args[5:]}))\n")
    experiments.main(["probe", "--script", str(script), "--seeds", "3", "4", "--results-dir", str(tmp_path), "--", "--x"])
    runs = json.loads((tmp_path / "probe.json").read_text())["results"]["runs"]
    assert runs == [{"seed": s, "seed_seen": s, "extra": ["--x"]} for s in (3, 4)]

    parts = tmp_path / "parts"  # learning.py's one-task runs and --combine read and write in --results-dir
    for task in ("reach", "via_point"):  # (the committed runs' curves are not in the repository: *.curves.pt)
        learning.main(["--tasks", task, "--seeds", "2", "--grid-seeds", "1", "--iterations", "1", "--methods", "RWR",
                       "--results-dir", str(parts)])
    merged = learning.main(["--combine", "--results-dir", str(parts)])
    record = json.loads((parts / "learning.json").read_text())
    assert (parts / "learning.png").is_file() and record["results"] == json.loads(json.dumps(merged))
    assert set(merged["episodes_to_95pct"]) == {"reach", "via_point"}
    assert _committed(*written) == committed


def test_dmp_speedups_are_over_movement_primitives_fastest_integrator():
    pytest.importorskip("movement_primitives.dmp")
    demos = dmp_bench._demonstrations(1, torch.Generator().manual_seed(0)).double().numpy()
    span = demos[0].max(0) - demos[0].min(0)
    peers = dmp_bench._movement_primitives_peers(1, demos)
    for peer in ("movement_primitives rollout", "movement_primitives pose rollout"):
        # the default RK4 and the Cython Euler step integrate the same imitated DMP: 1000 samples each, positions
        # within 1 % of the demonstration's range of each other (measured 0.3 %), the same quaternions to 1e-9
        [(_, default)], [(_, euler)] = peers[peer](), peers[f"{peer} (euler-cython)"]()
        assert default.shape == euler.shape == (dmp_bench.N_STEPS, dmp_bench.N_DOFS)
        assert (abs(default[:, :3] - euler[:, :3]).max(0) / span[:3]).max() < 0.01
        if peer.endswith("pose rollout"):
            assert abs(default[:, 3:] - euler[:, 3:]).max() < 1e-9
    times = {"movement_primitives rollout": 3.0, "movement_primitives rollout (euler-cython)": 1.0,
             "movement_primitives pose rollout": 0.5, "movement_primitives pose rollout (euler-cython)": 2.0}
    assert dmp_bench.fastest(times, "movement_primitives rollout") == 1.0
    assert dmp_bench.fastest(times, "movement_primitives pose rollout") == 0.5


def test_dmp_tiny_run_headline_uses_the_fastest_integrator():
    pytest.importorskip("mp_pytorch")  # the bench extras
    pytest.importorskip("pydmps")
    figures = dmp_bench.run([2], repeats=1, peer_trajectories=1, seed=0)["batches"][2]
    per_trajectory, ours = figures["per_trajectory_s"], figures["mpskills rollout_s"]
    assert figures["rollout_speedup_vs_movement_primitives"] == pytest.approx(
        min(per_trajectory["movement_primitives rollout"], per_trajectory["movement_primitives rollout (euler-cython)"])
        * 2 / ours, rel=1e-12)
    assert figures["pose_rollout_speedup_vs_movement_primitives"] == pytest.approx(
        dmp_bench.fastest(per_trajectory, "movement_primitives pose rollout") * 2 / figures["mpskills pose rollout_s"],
        rel=1e-12)
    # mp_pytorch: the faster of its DMP and its ProDMP
    assert figures["rollout_speedup_vs_mp_pytorch"] == pytest.approx(
        min(figures["mp_pytorch rollout_s"], figures["mp_pytorch rollout (prodmp)_s"]) / ours, rel=1e-12)
    # the rollout against the copy of its output's bytes and against a write of them only (a fill)
    assert figures["rollout_time_over_floor"] == pytest.approx(ours / figures["floor_s"], rel=1e-12)
    assert figures["rollout_time_over_write_floor"] == pytest.approx(ours / figures["write_floor_s"], rel=1e-12)


def test_mp_pytorch_dmp_and_prodmp_roll_out_the_same_primitive():
    """Both mp_pytorch contestants do the same work: for the same parameters, its Euler DMP and its closed-form
    ProDMP give the same trajectories to 1 % of their range (measured 0.4 %: the Euler loop's discretisation)."""
    pytest.importorskip("mp_pytorch")
    euler = dmp_bench._mp_pytorch_rollout(2, torch.Generator().manual_seed(3))()
    closed = dmp_bench._mp_pytorch_rollout(2, torch.Generator().manual_seed(3), "prodmp")()
    for key in ("pos", "vel"):
        assert euler[key].shape == closed[key].shape == (2, dmp_bench.N_STEPS, dmp_bench.N_DOFS)
        assert (euler[key] - closed[key]).abs().max() < 0.01 * euler[key].abs().max()


def test_dmp_contestants_reproduce_the_demonstrations_they_imitated():
    pytest.importorskip("movement_primitives.dmp")
    demos = dmp_bench._demonstrations(1, torch.Generator().manual_seed(1))
    peers = dmp_bench._movement_primitives_peers(1, demos.double().numpy())
    errors = dmp_bench.reproduction_errors(peers, demos)
    assert set(errors) == {"mpskills rollout", "mpskills pose rollout", "movement_primitives rollout",
                           "movement_primitives rollout (euler-cython)", "movement_primitives pose rollout",
                           "movement_primitives pose rollout (euler-cython)"}
    assert errors["mpskills rollout"] < 1e-3 and errors["mpskills pose rollout"] < 1e-3  # exact rollout, float32 fit
    assert max(errors.values()) < 0.02  # movement_primitives: 0.5-0.7 % of the range here
    # a peer that rolls out a DMP that did not imitate (zero weights, the demonstrations' start and goal) is caught
    zero = DMP(dmp_bench.N_DOFS, dmp_bench.N_BASIS, goal=demos[:, -1], y0=demos[:, 0], tau=(dmp_bench.N_STEPS - 1) * dmp_bench.DT)
    pos = zero.rollout(dmp_bench.N_STEPS, dmp_bench.DT).pos.detach().numpy()
    wrong = dmp_bench.reproduction_errors({"movement_primitives rollout": lambda: [(None, y) for y in pos]}, demos)
    assert wrong["movement_primitives rollout"] > 2 * dmp_bench.REPRODUCTION_TOLERANCE


def test_dmp_script_runs_numpy_blas_on_one_thread():
    # numpy's OpenBLAS threads wait for the cores torch's threads hold: movement_primitives' imitation took 74-105 ms
    # per trajectory on OpenBLAS's default two threads and 7.4 ms on one here, so the script runs it on one
    if (os.cpu_count() or 1) < 2:
        pytest.skip("OpenBLAS's default is one thread on one core")
    code = ("import ctypes, glob, os, runpy, sys\n"
            "sys.argv = ['dmp.py', '--help']\n"
            "try:\n    runpy.run_path('benchmarks/dmp.py', run_name='__main__')\nexcept SystemExit:\n    pass\n"
            "import numpy\n"
            "libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__) + '.libs', 'libscipy_openblas64_*.so'))\n"
            "print('threads', ctypes.CDLL(libs[0]).scipy_openblas_get_num_threads64_() if libs else 'unknown')\n")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")}
    done = subprocess.run([sys.executable, "-c", code], cwd=RESULTS.parents[1], env=env, capture_output=True, text=True)
    threads = done.stdout.split("threads ")[-1].strip()
    assert done.returncode == 0, done.stderr[-2000:]
    if threads == "unknown":
        pytest.skip("numpy is not built with scipy-openblas: its BLAS threads cannot be read here")
    assert threads == "1"
