"""Policy learning on motor primitives: the method comparison of Peters & Schaal (Neural Networks 2008, sec. 4).

Two pure-torch tasks (`mpskills.learning.testing`; the DMP's kinematic rollout is the outcome, no physics),
10 basis functions per DoF, the DMP's weights learned from zero; movement time tau = 0.5 s, rolled out for
2 tau = 1 s (50 steps of 20 ms) so that the attractor reaches the goal:
  (1) reach: 1 DoF from 0 to 1 with minimal squared acceleration (P = 10);
  (2) via point: 2 DoF from (0, 0) to (1, 1) through (0.2, 0.8) at 0.25 s, smoothly (P = 20).
Every method sees B = 4P episodes per update (eNAC's regression has P + 1 unknowns; every estimator gets the
same data) and the same initial DMP:
- step-based exploration of the forcing term, `a_t ~ N(f_t, sigma^2)` (the setting of the paper's policy
  gradients): REINFORCE and GPOMDP (optimal baselines), eNAC (plain least squares with the constant),
  NaturalPG (CG, 10 iterations); `sigma` is chosen per method from `STD_GRID`, jointly with the step;
- parameter perturbations / search distributions `N(w, 20^2 I)`: finite differences (regression with
  the constant), RWR, PoWER and REPS (episodic EM: exponential transform, std kept >= 0.5 and within each
  learner's default `variance_bounds`, for PoWER [0.32, 3.2] x 20), and CMA-ES (`cma` package, sigma0 = 20,
  popsize = B) as an outside reference.
Step rules, as in the paper: FD, REINFORCE, GPOMDP and eNAC follow their own gradient estimate with a fixed
learning rate, `theta += alpha g` (`g` from standardised returns, `mpskills.learning.Learner`), `alpha` from one
common log grid (`LR_GRID`); NaturalPG keeps the issue's
KL-bounded step `alpha = sqrt(2 eps / g^T F^-1 g)` with `eps` from `KL_GRID`, and so does the row `eNAC-KL`
(eNAC with that step and ridge 1e-4, for contrast); RWR and PoWER have no step size and take their
temperature (target effective sample size) from `ESS_GRID`, REPS its KL bound `epsilon` from `EPS_GRID`. A setting is chosen by the mean return over the
learning curve on `--grid-seeds` held-out seeds (`GRID_SEED0 + k`, never among the reported ones); for each
exploration std the step grid is walked upwards and left once a value diverges on every held-out seed (larger
steps only diverge sooner) or scores below the best so far twice in a row (past the peak). The chosen setting
then runs on seeds `0 .. --seeds - 1`. A curve is the return of the noise-free policy (the mean) after each
update, against episodes used.

`episodes_to_95pct[task][method]`: episodes until the seed-mean curve first reaches 95% of the way from the
initial return to the best seed-mean return of any method, CMA-ES included (the issue's definition; null if
never within the budget); `episodes_to_95pct_excluding_cmaes` uses the best of the issue's learners instead.
Also timed: one `NaturalPG` update for a 2,084-parameter MLP Gaussian policy on 256 episodes x 50 steps.

`python benchmarks/learning.py --json` saves the figure (PNG), logs the curves to TensorBoard, writes
`benchmarks/results/learning.json` (`write_result`) and ends with one JSON line. Seeds, grids and budgets are
flags; with REPS and the LR grid from 1e-2, one task at `--seeds 5 --grid-seeds 2` took 14 (reach) and 24
(via point) minutes on one thread of the shared 2-core machine at load 7-13. To keep each command short,
`--tasks reach` and `--tasks via_point` run one task each (`learning_<task>.json`, `.png`, `.curves.pt`) and
`--combine` then draws `learning.png` from their curves and merges their results into `learning.json` (with
each part's command, date and load under `parts`). `--results-dir` puts every file elsewhere (small trial runs).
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
from benchmarks.results import RESULTS_DIR, machine_info, read_result, write_result  # noqa: E402
from mpskills.learning import ENAC, GPOMDP, REPS, RWR, FiniteDifference, NaturalPG, PoWER, Reinforce  # noqa: E402
from mpskills.learning.testing import reach_task, via_point_task  # noqa: E402
from mpskills.policies import GaussianPolicy  # noqa: E402

TASKS = {"reach": reach_task, "via_point": via_point_task}
BATCH_PER_PARAM = 4  # B = 4P episodes per update, for every method
STD_GRID = [0.01, 0.03, 0.1, 0.3, 1.0]  # per-step exploration std of the forcing term (step-based methods)
SEARCH_STD, MIN_STD = 20.0, 0.5
LR_GRID = [10.0 ** (k / 2) for k in range(-4, 21)]  # 1e-2 ... 1e10, half decades: fixed learning rates
KL_GRID = [10.0 ** (k / 2) for k in range(0, 15)]  # 1 ... 1e7: KL bounds per update (KL scales as 1 / sigma^2)
ESS_GRID = [0.1, 0.2, 0.3, 0.5]  # target effective sample size fractions (RWR, PoWER)
EPS_GRID = [0.1, 0.2, 0.5, 1.0, 2.0]  # KL bounds per update (REPS)
GRID_SEED0 = 1000  # held-out seeds for the grid search
DIVERGED = 10.0  # a grid run below 10x the initial return has diverged
STEP_BASED = {
    "Reinforce": lambda policy, step: Reinforce(policy, lr=step),
    "GPOMDP": lambda policy, step: GPOMDP(policy, lr=step),
    "eNAC": lambda policy, step: ENAC(policy, lr=step),  # plain least squares: B = 4P >= P + 1 episodes
    "eNAC-KL": lambda policy, step: ENAC(policy, kl_bound=step, ridge=1e-4),  # the previous protocol, for contrast
    "NaturalPG": lambda policy, step: NaturalPG(policy, kl_bound=step),
}
EPISODIC = {
    "FD": lambda search, step, batch: FiniteDifference(search, lr=step),
    "RWR": lambda search, ess, batch: RWR(search, ess_fraction=ess, min_std=MIN_STD),
    "PoWER": lambda search, ess, batch: PoWER(search, transform="exponential", ess_fraction=ess, n_best=batch,
                                              min_std=MIN_STD),
    "REPS": lambda search, epsilon, batch: REPS(search, epsilon=epsilon, min_std=MIN_STD),
}
METHODS = ["FD", "Reinforce", "GPOMDP", "eNAC", "eNAC-KL", "NaturalPG", "RWR", "PoWER", "REPS", "CMA-ES"]
STEP_RULE = {"FD": "lr", "Reinforce": "lr", "GPOMDP": "lr", "eNAC": "lr", "eNAC-KL": "kl", "NaturalPG": "kl", "RWR": "ess",
             "PoWER": "ess", "REPS": "epsilon", "CMA-ES": "own"}
GRIDS = {"lr": LR_GRID, "kl": KL_GRID, "ess": ESS_GRID, "epsilon": EPS_GRID, "own": [None]}
FRACTIONS = (0.5, 0.8, 0.95)


def learning_curve(task_name: str, method: str, std: float | None, step: float | None, seed: int, iterations: int,
                   stop_below: float = -float("inf")) -> torch.Tensor:
    """Returns of the noise-free policy after each of ``iterations`` updates, ``[iterations]``.

    ``std`` is the per-step exploration std of a step-based method (None for the episodic ones, which
    search with ``SEARCH_STD``); ``step`` its learning rate, KL bound or ESS fraction (None for CMA-ES).

    A run whose return is not finite or falls below ``stop_below`` has diverged: it stops there and the rest
    of its curve is ``-inf`` (used by the grid search; the reported runs keep the default and run in full).
    """
    task = TASKS[task_name]()
    batch = BATCH_PER_PARAM * task.n_params
    generator = torch.Generator().manual_seed(seed)
    curve = torch.full((iterations,), -float("inf"), dtype=torch.float64)
    if method in STEP_BASED:
        policy = task.policy(std)
        learner = STEP_BASED[method](policy, step)

        def iterate():
            learner.update(task.episodes(policy, batch, generator))
            return task.expected_return_of_mean()
    elif method in EPISODIC:
        search = task.search(SEARCH_STD)
        learner = EPISODIC[method](search, step, batch)

        def iterate():
            thetas = learner.ask(batch, generator)
            learner.tell(thetas, task.returns(thetas))
            return task.returns(search.mean.detach()[None])[0]
    else:
        import cma

        es = cma.CMAEvolutionStrategy(
            task.dmp.weights.detach().reshape(-1).tolist(), SEARCH_STD,
            {"popsize": batch, "seed": seed + 1, "verbose": -9},
        )

        def iterate():
            thetas = es.ask()
            returns = task.returns(torch.as_tensor(np.asarray(thetas), dtype=torch.float64))
            es.tell(thetas, (-returns).tolist())  # cma minimises
            return task.returns(torch.tensor(es.mean, dtype=torch.float64)[None])[0]
    for i in range(iterations):
        value = iterate()
        if not bool(torch.isfinite(value)) or value < stop_below:
            break
        curve[i] = value
    return curve


def compare(task_name: str, methods: list[str], seeds: int, grid_seeds: int, iterations: int, initial: float) -> dict:
    """Grid-select each method's (exploration std, step) on held-out seeds, then run ``seeds`` seeds.

    Grid runs stop once they fall below ``DIVERGED x initial`` (far worse than the start); for each std the step
    grid is walked upwards and left after the first value that diverges on every held-out seed, or after two
    values in a row that score below the best so far. Curves ``[seeds, iterations]``.
    """
    results = {}
    for method in methods:
        scores = {}
        for std in STD_GRID if method in STEP_BASED else [None]:
            best_here, worse = -float("inf"), 0
            for step in GRIDS[STEP_RULE[method]]:
                runs = [learning_curve(task_name, method, std, step, GRID_SEED0 + k, iterations, DIVERGED * initial)
                        for k in range(grid_seeds)]
                score = scores[std, step] = torch.stack(runs).mean().item()
                worse = worse + 1 if score < best_here else 0
                best_here = max(best_here, score)
                if all(bool(torch.isinf(run[-1])) for run in runs) or worse == 2:
                    break
        std, step = max(scores, key=scores.get)
        curves = torch.stack([learning_curve(task_name, method, std, step, seed, iterations) for seed in range(seeds)])
        results[method] = {"std": std, "step": step, "rule": STEP_RULE[method], "curves": curves,
                           "grid_scores": {f"{k[0]}/{k[1]}": v for k, v in scores.items()}}
        print(f"  {task_name:9s} {method:9s} std {std} {STEP_RULE[method]} {step}: final {curves[:, -1].mean():.4f} "
              f"(grid std/step: {', '.join(f'{k}: {v:.3g}' for k, v in results[method]['grid_scores'].items())})",
              flush=True)
    return results


def best_return(results: dict, reference: list[str] | None = None) -> float:
    """The best seed-mean return reached by any of the ``reference`` methods (default: all)."""
    return max(results[m]["curves"].mean(0).max().item() for m in (results if reference is None else reference))


def episodes_to_fraction(results: dict, initial: float, batch: int, fraction: float = 0.95,
                         reference: list[str] | None = None) -> dict:
    """Episodes until each method's seed-mean curve reaches ``fraction`` of the way from ``initial`` to the best
    seed-mean return of the ``reference`` methods (default: all)."""
    best = best_return(results, reference)
    threshold = initial + fraction * (best - initial)
    counts = {}
    for method, r in results.items():
        reached = (r["curves"].mean(0) >= threshold).nonzero()
        counts[method] = int((reached[0, 0] + 1) * batch) if reached.numel() else None
    return counts


def enac_ratios(counts: dict, budgets: dict) -> tuple[dict, dict]:
    """Episodes of REINFORCE, GPOMDP and FD over eNAC's, per task, and whether the issue's target is met.

    A method that never reached the threshold counts as the budget (its ratio is then a lower bound); the target
    is a ratio >= 3 for REINFORCE and GPOMDP and > 1 for FD. Missing methods count as not reached.
    """
    ratios, targets = {}, {}
    for t, count in counts.items():
        enac = count.get("eNAC")
        ratios[t] = {m: (None if enac is None else (count.get(m) or budgets[t]) / enac) for m in ("Reinforce", "GPOMDP", "FD")}
        targets[t] = enac is not None and min(ratios[t]["Reinforce"], ratios[t]["GPOMDP"]) >= 3 and ratios[t]["FD"] > 1
    return ratios, targets


def exact_gradient_updates(task, fraction: float = 0.95, max_updates: int = 20000) -> dict:
    r"""Updates that noise-free gradient ascent needs to reach ``fraction`` of the way to the optimum, per metric.

    The return of the mean policy is quadratic in the weights (the rollout is linear in them):
    ``J(w) = J0 + g0^T w - 1/2 w^T H w``, ``w* = H^-1 g0``. Ascent ``w += alpha M^-1 grad J(w)`` with the exact
    gradient and each ``alpha`` of ``LR_GRID``: ``M = I`` (the vanilla direction of FD, REINFORCE, GPOMDP) or
    ``M = F``, the Fisher of the step-based exploration ``a_t ~ N(f_t, sigma^2)``,
    ``F = sum_d (g_d - y0_d)^2 Phi^T Phi / sigma^2`` per DoF (eNAC's direction; ``sigma = 1``: its value only
    rescales the best ``alpha``). The fewest updates over the grid say what each direction can do on the task
    itself, without estimation noise.
    """
    dmp, shape = task.dmp, task.dmp.weights.shape

    def value(w):
        return task.rewards(*dmp.rollout(task.n_steps, task.dt, weights=w.reshape(shape))).sum()

    w0 = torch.zeros(task.n_params, dtype=task.features.dtype)
    hessian = -torch.autograd.functional.hessian(value, w0)
    g0 = torch.autograd.functional.jacobian(value, w0)
    j0, optimum = value(w0).item(), value(torch.linalg.solve(hessian, g0)).item()
    threshold = j0 + fraction * (optimum - j0)
    amplitude = (dmp.goal - dmp.y0).detach()
    fisher = torch.block_diag(*[a.square() * task.features.mT @ task.features for a in amplitude])
    alphas = torch.tensor(LR_GRID, dtype=w0.dtype)[:, None]
    result = {"optimum": optimum, "threshold": threshold}
    for name, metric in (("vanilla", torch.eye(task.n_params, dtype=w0.dtype)), ("natural", fisher)):
        preconditioner = torch.linalg.inv(metric)
        w, reached = w0.expand(len(LR_GRID), -1).clone(), torch.full((len(LR_GRID),), max_updates + 1)
        with torch.no_grad():
            for i in range(max_updates):
                w = w + alphas * ((g0 - w @ hessian) @ preconditioner)
                returns = j0 + w @ g0 - 0.5 * ((w @ hessian) * w).sum(-1)
                reached = torch.where((returns >= threshold) & (reached > max_updates), i + 1, reached)
        best = int(reached.argmin())
        result[name] = {"lr": LR_GRID[best], "updates": None if reached[best] > max_updates else int(reached[best])}
    return result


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


def plot(all_results: dict, batches: dict, initial: dict, path: Path):
    """Learning curves per task: top, the return of the mean policy (seed mean and std band); bottom, the same as
    the remaining gap ``(J_best - J) / (J_best - J_0)`` on log axes (seed mean and 25-75% band; 0.05 = the 95% line),
    ``J_best`` the best seed-mean return of any method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, len(all_results), figsize=(6 * len(all_results), 8.4), squeeze=False)
    for (top, bottom), (task_name, results) in zip(axes.T, all_results.items()):
        best = best_return(results)
        for method, r in results.items():
            curves = r["curves"]
            episodes = batches[task_name] * torch.arange(1, curves.shape[1] + 1)
            setting = ("" if r["std"] is None else f"std {r['std']:g}, ") + (f"{r['rule']} {r['step']:.3g}" if r["step"] else "")
            mean, spread = curves.mean(0), curves.std(0)
            line, = top.plot(episodes, mean, label=f"{method} ({setting})" if setting else method)
            top.fill_between(episodes, mean - spread, mean + spread, alpha=0.15, color=line.get_color())
            gap = ((best - curves) / (best - initial[task_name])).clamp(min=1e-4)
            bottom.plot(episodes, gap.mean(0).clamp(min=1e-4), color=line.get_color())
            bottom.fill_between(episodes, gap.quantile(0.25, 0), gap.quantile(0.75, 0), alpha=0.15, color=line.get_color())
        top.set_ylim(1.1 * initial[task_name], 0.0)
        top.set_ylabel("return of the mean policy")
        top.set_title(f"{task_name} (mean and std over {curves.shape[0]} seeds)")
        top.legend(fontsize=7)
        bottom.axhline(0.05, color="k", linestyle="--", linewidth=0.8)
        bottom.set_yscale("log")
        bottom.set_ylim(1e-3, 2.0)
        bottom.set_ylabel("remaining gap to the best return (fraction)")
        bottom.set_title(f"{task_name}: remaining gap (seed mean, 25-75% band; dashed: 95%)", fontsize=10)
        for ax in (top, bottom):
            ax.set_xscale("log")
            ax.set_xlabel("episodes")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    return figure


def combine(names: list[str], figure_path: Path, directory: Path = RESULTS_DIR) -> dict:
    """Merge the per-task results ``learning_<task>.json`` (and their saved curves) in ``directory`` into its
    ``learning.json`` and ``figure_path``: per-task entries side by side, the rest from the first part, each part's
    provenance kept."""
    records = [read_result(name, directory) for name in names]
    saved = [torch.load(directory / f"{name}.curves.pt") for name in names]
    merged = {}
    for key, value in records[0]["results"].items():
        if isinstance(value, dict) and set(value) <= set(TASKS):
            merged[key] = {t: v for r in records for t, v in r["results"][key].items()}
        else:
            merged[key] = value
    merged["wall_s"] = sum(r["results"]["wall_s"] for r in records)
    merged["parts"] = [{k: r[k] for k in ("name", "command", "date", "machine")} for r in records]
    results = {t: res for part in saved for t, res in part["results"].items()}
    batches = {t: b for part in saved for t, b in part["batches"].items()}
    initial = {t: v for part in saved for t, v in part["initial"].items()}
    plot(results, batches, initial, figure_path)
    write_result("learning", merged, directory=directory)
    return merged


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--grid-seeds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=100, help="updates per run (episodes = 4P per update)")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated subset of " + ",".join(TASKS))
    parser.add_argument("--combine", action="store_true",
                        help="merge the results of earlier one-task runs (learning_<task>.json) into learning.json/.png")
    parser.add_argument("--results-dir", type=Path, default=RESULTS_DIR,
                        help="where the result files (.json, .curves.pt, .png) go (default: benchmarks/results)")
    parser.add_argument("--figure", type=Path, default=None, help="PNG path (default: <results-dir>/<result name>.png)")
    parser.add_argument("--logdir", type=Path, default=Path("runs") / "learning_benchmark")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (1: these tensors are tiny and a shared machine's thread "
                             "pool wake-ups cost more than the work)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of the methods")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the results")
    args = parser.parse_args(argv)
    if args.grid_seeds < 1 or args.seeds < 1:
        parser.error("need --seeds >= 1 and --grid-seeds >= 1")
    methods, tasks = args.methods.split(","), args.tasks.split(",")
    if not set(methods) <= set(METHODS):
        parser.error(f"--methods must be a comma-separated subset of {','.join(METHODS)}, got {args.methods}")
    if not set(tasks) <= set(TASKS):
        parser.error(f"--tasks must be a comma-separated subset of {','.join(TASKS)}, got {args.tasks}")
    tasks = [t for t in TASKS if t in tasks]
    name = "learning" if tasks == list(TASKS) else "_".join(["learning", *tasks])
    figure_path = args.figure or args.results_dir / f"{name}.png"
    if args.combine:
        summary = combine([f"learning_{t}" for t in tasks], args.figure or args.results_dir / "learning.png",
                          args.results_dir)
        if args.json:
            print(json.dumps(summary))
        return summary
    warnings.simplefilter("ignore", RuntimeWarning)  # refused updates are counted in the curves, not printed
    torch.set_num_threads(args.threads)
    machine, start = machine_info(), time.perf_counter()
    all_results, batches, fractions, fractions_excl, initial = {}, {}, {}, {}, {}
    for task_name in tasks:
        task = TASKS[task_name]()
        batches[task_name] = BATCH_PER_PARAM * task.n_params
        initial[task_name] = task.expected_return_of_mean().item()
        results = all_results[task_name] = compare(task_name, methods, args.seeds, args.grid_seeds, args.iterations,
                                                   initial[task_name])
        learners = [m for m in results if m != "CMA-ES"]
        fractions[task_name] = {f: episodes_to_fraction(results, initial[task_name], batches[task_name], f)
                                for f in FRACTIONS}
        fractions_excl[task_name] = {f: episodes_to_fraction(results, initial[task_name], batches[task_name], f, learners)
                                     for f in FRACTIONS}
    counts = {t: fractions[t][0.95] for t in tasks}
    counts_excl = {t: fractions_excl[t][0.95] for t in tasks}
    figure_path.parent.mkdir(parents=True, exist_ok=True)
    args.results_dir.mkdir(parents=True, exist_ok=True)
    saved = {t: {m: {k: r[k] for k in ("curves", "std", "step", "rule")} for m, r in res.items()}
             for t, res in all_results.items()}
    torch.save({"results": saved, "batches": batches, "initial": initial}, args.results_dir / f"{name}.curves.pt")
    exact = {t: exact_gradient_updates(TASKS[t]()) for t in tasks}
    timing = time_natural_pg()
    figure = plot(all_results, batches, initial, figure_path)

    from mpskills.logging import TensorBoardLogger

    with TensorBoardLogger(args.logdir / datetime.now().strftime("%Y%m%d-%H%M%S")) as logger:
        for task_name, results in all_results.items():
            for i in range(args.iterations):
                episodes = batches[task_name] * (i + 1)
                logger.log_scalars({f"{task_name}/{m}": r["curves"][:, i].mean() for m, r in results.items()}, episodes)
                logger.log_scalars({f"{task_name}_std/{m}": r["curves"][:, i].std() for m, r in results.items()}, episodes)
        logger.log_figure("learning_curves", figure, 0)

    print(f"\nepisodes until the seed-mean return is X of the way from the initial to the best return "
          f"(budget {args.iterations} updates = {', '.join(f'{t} {args.iterations * batches[t]}' for t in tasks)})")
    print("(in brackets: 95% of the way to the best return excluding CMA-ES)")
    print(f"{'method':10s}{'std':>12s} {'step':>21s}" + "".join(f"{t + ' ' + format(f, '.0%'):>16s}" for t in tasks for f in FRACTIONS)
          + "".join(f"{'(' + t + ' 95%)':>18s}" for t in tasks) + "".join(f"{'final ' + t:>18s}" for t in tasks))
    for method in methods:
        steps = "/".join(f"{all_results[t][method]['step']:.3g}" if all_results[t][method]["step"] else "-" for t in tasks)
        stds = "/".join(f"{all_results[t][method]['std']:g}" if all_results[t][method]["std"] else "-" for t in tasks)
        print(f"{method:10s}{stds:>12s} {STEP_RULE[method] + ' ' + steps:>21s}"
              + "".join(f"{str(fractions[t][f][method]):>16s}" for t in tasks for f in FRACTIONS)
              + "".join(f"{'(' + str(counts_excl[t][method]) + ')':>18s}" for t in tasks)
              + "".join(f"{all_results[t][method]['curves'][:, -1].mean().item():>18.4f}" for t in tasks))
    for t, e in exact.items():
        print(f"{t}: noise-free gradient ascent to 95% of the optimum {e['optimum']:.4f}, best lr of the grid: vanilla "
              f"{e['vanilla']['updates']} updates (lr {e['vanilla']['lr']:.3g}), natural {e['natural']['updates']} "
              f"updates (lr {e['natural']['lr']:.3g})")
    print(f"NaturalPG update, {timing['n_params']} parameters, {timing['n_episodes']} episodes x {timing['horizon']} "
          f"steps, {args.threads} thread(s): {timing['update_ms_median_full']:.1f} ms median with the Fisher on all "
          f"episodes, {timing['update_ms_median_fisher_fraction_0.2']:.1f} ms on every 5th (target < 50 ms)")
    budgets = {t: args.iterations * batches[t] for t in tasks}
    ratios, targets = enac_ratios(counts, budgets)
    ratios_excl, targets_excl = enac_ratios(counts_excl, budgets)
    print(f"eNAC target (>= 3x fewer episodes than REINFORCE and GPOMDP, fewer than FD): {targets}; "
          f"with the reference excluding CMA-ES: {targets_excl}")
    summary = {
        "benchmark": "learning",
        "episodes_to_95pct": counts,
        "episodes_to_fraction": {t: {str(f): c for f, c in fr.items()} for t, fr in fractions.items()},
        "episodes_to_95pct_excluding_cmaes": counts_excl,
        "ratio_to_enac": ratios,
        "enac_target_met": targets,
        "ratio_to_enac_excluding_cmaes": ratios_excl,
        "enac_target_met_excluding_cmaes": targets_excl,
        "step_rule": {m: STEP_RULE[m] for m in methods},
        "initial_return": initial,
        "best_step": {t: {m: r["step"] for m, r in res.items()} for t, res in all_results.items()},
        "best_std": {t: {m: r["std"] for m, r in res.items()} for t, res in all_results.items()},
        "final_return_mean": {t: {m: r["curves"][:, -1].mean().item() for m, r in res.items()} for t, res in all_results.items()},
        "exact_gradient_updates_to_95pct_of_optimum": exact,
        "natural_pg_timing": timing,
        "threads": args.threads,
        "seeds": args.seeds,
        "grid_seeds": [GRID_SEED0 + k for k in range(args.grid_seeds)],
        "iterations": args.iterations,
        "wall_s": time.perf_counter() - start,
    }
    write_result(name, summary, start=machine, directory=args.results_dir)
    if args.json:
        print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
