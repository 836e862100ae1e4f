"""Policy learning on motor primitives: the method comparison of Peters & Schaal (Neural Networks 2008, sec. 4.3).

Two pure-torch tasks (`mpskills.learning.testing`; the DMP's kinematic rollout is the outcome, no physics),
10 basis functions per DoF, the DMP's weights learned from zero:
  (1) reach: 1 DoF from 0 to 1 in 0.5 s with minimal squared acceleration (P = 10);
  (2) via point: 2 DoF from (0, 0) to (1, 1) through (0.2, 0.8) at 0.25 s, smoothly (P = 20).
Every method sees B = 2P episodes per update and the same initial DMP:
- step-based exploration of the forcing term, `a_t ~ N(f_t, 1)` (the setting of the paper's policy
  gradients): REINFORCE and GPOMDP (optimal baselines), eNAC (ridge 1e-4), NaturalPG (CG, 10 iterations);
- parameter perturbations / search distributions `N(w, 20^2 I)`: finite differences (regression with
  the constant), RWR and PoWER (episodic EM, exponential transform, std kept >= 0.5), and CMA-ES (`cma` package,
  sigma0 = 20, popsize = B) as an outside reference.
The gradient methods take their step from one grid of KL bounds per update (`STEP_GRID`, the same for all);
RWR and PoWER have no step size and take their temperature (target effective sample size) from `ESS_GRID`.
The grid value is chosen by the mean return over the learning curve on the first `--grid-seeds` seeds; the
chosen value then runs on all `--seeds` seeds (the grid seeds included). A curve is the return of the
noise-free policy (the mean) after each update, against episodes used.

`episodes_to_95pct[task][method]`: episodes until the seed-mean curve first reaches 95% of the way from the
initial return to the best seed-mean return of any method (null if never within the budget).
Also timed: one `NaturalPG` update for a 2,084-parameter MLP Gaussian policy on 256 episodes x 50 steps.

`python benchmarks/learning.py --json` saves the figure (PNG), logs the curves to TensorBoard and ends with
one JSON line. Seeds, grids and budgets are flags; the default run takes a few minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from datetime import datetime
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mpskills.learning import ENAC, GPOMDP, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce  # noqa: E402
from mpskills.learning.testing import reach_task, via_point_task  # noqa: E402
from mpskills.policies import GaussianPolicy  # noqa: E402

TASKS = {"reach": reach_task, "via_point": via_point_task}
STEP_STD, SEARCH_STD, MIN_STD = 1.0, 20.0, 0.5
STEP_GRID = [1.0, 3.0, 10.0, 30.0, 100.0]
ESS_GRID = [0.1, 0.2, 0.3, 0.5]
STEP_BASED = {
    "Reinforce": lambda policy, step: Reinforce(policy, kl_bound=step),
    "GPOMDP": lambda policy, step: GPOMDP(policy, kl_bound=step),
    "eNAC": lambda policy, step: ENAC(policy, kl_bound=step, ridge=1e-4),
    "NaturalPG": lambda policy, step: NaturalPG(policy, kl_bound=step),
}
EPISODIC = {
    "FD": lambda search, step, batch: FiniteDifference(search, kl_bound=step),
    "RWR": lambda search, ess, batch: RWR(search, ess_fraction=ess, min_std=MIN_STD),
    "PoWER": lambda search, ess, batch: PoWER(search, transform="exponential", ess_fraction=ess, n_best=batch,
                                              min_std=MIN_STD),
}
METHODS = ["FD", "Reinforce", "GPOMDP", "eNAC", "NaturalPG", "RWR", "PoWER", "CMA-ES"]
FRACTIONS = (0.5, 0.8, 0.95)


def _grid(method: str) -> list[float | None]:
    if method == "CMA-ES":
        return [None]
    return ESS_GRID if method in ("RWR", "PoWER") else STEP_GRID


def learning_curve(task_name: str, method: str, step: float | None, seed: int, iterations: int) -> torch.Tensor:
    """Returns of the noise-free policy after each of ``iterations`` updates, ``[iterations]``."""
    task = TASKS[task_name]()
    batch = 2 * task.n_params
    generator = torch.Generator().manual_seed(seed)
    curve = torch.empty(iterations, dtype=torch.float64)
    if method in STEP_BASED:
        policy = task.policy(STEP_STD)
        learner = STEP_BASED[method](policy, step)
        for i in range(iterations):
            learner.update(task.episodes(policy, batch, generator))
            curve[i] = task.expected_return_of_mean()
    elif method in EPISODIC:
        search = task.search(SEARCH_STD)
        learner = EPISODIC[method](search, step, batch)
        for i in range(iterations):
            thetas = learner.ask(batch, generator)
            learner.tell(thetas, task.returns(thetas))
            curve[i] = task.returns(search.mean.detach()[None])[0]
    else:
        import cma

        es = cma.CMAEvolutionStrategy(
            task.dmp.weights.detach().reshape(-1).tolist(), SEARCH_STD,
            {"popsize": batch, "seed": seed + 1, "verbose": -9},
        )
        for i in range(iterations):
            thetas = es.ask()
            returns = task.returns(torch.as_tensor(np.asarray(thetas), dtype=torch.float64))
            es.tell(thetas, (-returns).tolist())  # cma minimises
            curve[i] = task.returns(torch.tensor(es.mean, dtype=torch.float64)[None])[0]
    return curve


def compare(task_name: str, seeds: int, grid_seeds: int, iterations: int) -> dict:
    """Grid-select each method's step on ``grid_seeds`` seeds, then run all ``seeds``; curves ``[seeds, iterations]``."""
    results = {}
    for method in METHODS:
        scores = {}
        runs = {}
        for step in _grid(method):
            runs[step] = [learning_curve(task_name, method, step, seed, iterations) for seed in range(grid_seeds)]
            scores[step] = torch.stack(runs[step]).mean().item()
        best = max(scores, key=scores.get)
        curves = runs[best] + [learning_curve(task_name, method, best, s, iterations) for s in range(grid_seeds, seeds)]
        results[method] = {"step": best, "grid_scores": scores, "curves": torch.stack(curves)}
        print(f"  {task_name:9s} {method:9s} step {best}: final {results[method]['curves'][:, -1].mean():.4f}", flush=True)
    return results


def episodes_to_fraction(results: dict, initial: float, batch: int, fraction: float = 0.95) -> dict:
    """Episodes until each method's seed-mean curve reaches ``fraction`` of the way from ``initial`` to the best."""
    best = max(r["curves"].mean(0).max().item() for r in results.values())
    threshold = initial + fraction * (best - initial)
    counts = {}
    for method, r in results.items():
        reached = (r["curves"].mean(0) >= threshold).nonzero()
        counts[method] = int((reached[0, 0] + 1) * batch) if reached.numel() else None
    return counts


def time_natural_pg(n_episodes: int = 256, horizon: int = 50, repeats: int = 15) -> dict:
    """Median wall time of one ``NaturalPG.update`` (10 CG iterations) for an MLP Gaussian policy (float32).

    Timed with the Fisher-vector products on all episodes and on every 5th one (``fisher_fraction=0.2``,
    the subsampling of TRPO); the gradient always uses all ``n_episodes x horizon`` steps.
    """
    generator = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(8, 40), torch.nn.Tanh(), torch.nn.Linear(40, 40), torch.nn.Tanh(),
                              torch.nn.Linear(40, 2))
    policy = GaussianPolicy(mlp, torch.ones(2))
    observations = torch.randn(n_episodes, horizon, 8, generator=generator)
    episodes = policy(TensorDict({"observation": observations}, batch_size=[n_episodes, horizon]), generator=generator)
    episodes.set(("next", "reward"), torch.randn(n_episodes, horizon, 1, generator=generator))
    result = {"n_params": sum(p.numel() for p in policy.parameters()), "n_episodes": n_episodes, "horizon": horizon}
    for label, fraction in (("full", 1.0), ("fisher_fraction_0.2", 0.2)):
        learner = NaturalPG(policy, kl_bound=1e-3, fisher_fraction=fraction)
        learner.update(episodes)  # warm-up
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            learner.update(episodes)
            times.append(time.perf_counter() - start)
        result[f"update_ms_median_{label}"] = 1e3 * statistics.median(times)
        result[f"update_ms_min_{label}"] = 1e3 * min(times)
    return result


def plot(all_results: dict, batches: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(all_results), figsize=(6 * len(all_results), 4.2))
    for ax, (task_name, results) in zip(axes, all_results.items()):
        for method, r in results.items():
            curves = r["curves"]
            episodes = batches[task_name] * torch.arange(1, curves.shape[1] + 1)
            mean, spread = curves.mean(0), curves.std(0)
            ax.plot(episodes, mean, label=f"{method} ({r['step']})")
            ax.fill_between(episodes, mean - spread, mean + spread, alpha=0.15)
        ax.set_xscale("log")
        ax.set_xlabel("episodes")
        ax.set_ylabel("return of the mean policy")
        ax.set_title(f"{task_name} (mean and std over {curves.shape[0]} seeds)")
        ax.legend(fontsize=7)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return figure


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--grid-seeds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=100, help="updates per run (episodes = 2P per update)")
    parser.add_argument("--figure", type=Path, default=Path(__file__).resolve().parent / "results" / "learning.png")
    parser.add_argument("--logdir", type=Path, default=Path("runs") / "learning_benchmark")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (1: these tensors are tiny and a shared machine's thread "
                             "pool wake-ups cost more than the work)")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the results")
    args = parser.parse_args(argv)
    if not 1 <= args.grid_seeds <= args.seeds:
        parser.error("need 1 <= --grid-seeds <= --seeds")
    warnings.simplefilter("ignore", RuntimeWarning)  # refused updates are counted in the curves, not printed
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    all_results, batches, fractions, initial = {}, {}, {}, {}
    for task_name, make in TASKS.items():
        task = make()
        batches[task_name] = 2 * task.n_params
        initial[task_name] = task.expected_return_of_mean().item()
        all_results[task_name] = compare(task_name, args.seeds, args.grid_seeds, args.iterations)
        fractions[task_name] = {f: episodes_to_fraction(all_results[task_name], initial[task_name], batches[task_name], f)
                                for f in FRACTIONS}
    counts = {t: fractions[t][0.95] for t in TASKS}
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    torch.save({t: {m: r["curves"] for m, r in res.items()} for t, res in all_results.items()},
               args.figure.with_suffix(".curves.pt"))
    timing = time_natural_pg()
    figure = plot(all_results, batches, args.figure)

    from mpskills.logging import TensorBoardLogger

    with TensorBoardLogger(args.logdir / datetime.now().strftime("%Y%m%d-%H%M%S")) as logger:
        for task_name, results in all_results.items():
            for i in range(args.iterations):
                episodes = batches[task_name] * (i + 1)
                logger.log_scalars({f"{task_name}/{m}": r["curves"][:, i].mean() for m, r in results.items()}, episodes)
        logger.log_figure("learning_curves", figure, 0)

    print(f"\nepisodes until the seed-mean return is X of the way from the initial to the best return "
          f"(budget {args.iterations} updates = {', '.join(f'{t} {args.iterations * batches[t]}' for t in TASKS)})")
    print(f"{'method':10s}" + "".join(f"{t + ' ' + format(f, '.0%'):>16s}" for t in TASKS for f in FRACTIONS)
          + "".join(f"{'final ' + t:>18s}" for t in TASKS))
    for method in METHODS:
        print(f"{method:10s}" + "".join(f"{str(fractions[t][f][method]):>16s}" for t in TASKS for f in FRACTIONS)
              + "".join(f"{all_results[t][method]['curves'][:, -1].mean().item():>18.4f}" for t in TASKS))
    print(f"NaturalPG update, {timing['n_params']} parameters, {timing['n_episodes']} episodes x {timing['horizon']} "
          f"steps, {args.threads} thread(s): {timing['update_ms_median_full']:.1f} ms median with the Fisher on all "
          f"episodes, {timing['update_ms_median_fisher_fraction_0.2']:.1f} ms on every 5th (target < 50 ms)")
    ratios, targets = {}, {}
    for t in TASKS:
        enac, budget = counts[t]["eNAC"], args.iterations * batches[t]
        # a method that never reached the threshold counts as the budget: its ratio is then a lower bound
        ratios[t] = {m: (None if enac is None else (counts[t][m] or budget) / enac) for m in ("Reinforce", "GPOMDP", "FD")}
        targets[t] = enac is not None and min(ratios[t]["Reinforce"], ratios[t]["GPOMDP"]) >= 3 and ratios[t]["FD"] > 1
    print(f"eNAC target (>= 3x fewer episodes than REINFORCE and GPOMDP, fewer than FD): {targets}")
    summary = {
        "benchmark": "learning",
        "episodes_to_95pct": counts,
        "episodes_to_fraction": {t: {str(f): c for f, c in fr.items()} for t, fr in fractions.items()},
        "ratio_to_enac": ratios,
        "enac_target_met": targets,
        "initial_return": initial,
        "best_step": {t: {m: r["step"] for m, r in res.items()} for t, res in all_results.items()},
        "final_return_mean": {t: {m: r["curves"][:, -1].mean().item() for m, r in res.items()} for t, res in all_results.items()},
        "natural_pg_timing": timing,
        "threads": args.threads,
        "seeds": args.seeds,
        "iterations": args.iterations,
        "wall_s": time.perf_counter() - start,
    }
    if args.json:
        print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
