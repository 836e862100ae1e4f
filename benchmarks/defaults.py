"""Learners' defaults on problems nobody tuned them for: each learner at its defaults against its best grid setting.

Issue 12's measurement. Six episodic problems written for this benchmark (not the project's test tasks), each a
vectorised return ``R(theta [N, P]) -> [N]`` with an initial search ``GaussianSearch(mean, std)`` at the scale a
user would pick, ``B`` episodes per update and a budget of updates:

- ``small_params_large_returns``: ``P = 5``, ``theta* ~ 3e-2``, std ``1e-2``; quadratic, returns ~ ``1e3`` that
  cross zero while learning.
- ``large_params_small_returns``: ``P = 8``, ``theta* ~ 1e3``, std ``300``; ``R = 1e-3 exp(-|d|^2 / 2 s^2)``
  (saturating, returns ~ ``1e-3``), additive return noise of std ``1e-5``.
- ``negative_offset``: ``P = 10``, ``R = -1000 - 10 |theta - theta*|^2``: every return negative, the signal a
  few percent of the offset.
- ``rotated_ill_conditioned``: ``P = 10``, ``R = -1/2 d^T Q diag(lambda) Q^T d``, ``lambda`` log-spaced from
  1 to ``10^-3.5`` (condition number 3.2e3) in a random rotation ``Q``, ``theta*`` with an equal share of the
  initial cost in every eigen-direction, additive noise of std 0.5.
- ``dmp_via_point``: a 2-D ``mpskills.primitives.DMP`` (8 basis functions per DoF, ``P = 16``, weights from 0,
  std 100) from (0, 0) to (1, 1) in 1 s that should pass (0.5, 0.8) at 0.5 s; ``R = exp(-|y(0.5) - v|^2 /
  (2 0.1^2) - mean(acc^2) / 1e4)`` (non-quadratic, in (0, 1]); the batch rolled out with one call.
- ``power_one_episode``: a 1-D DMP (10 basis functions, std 100) through 0.3 at 0.3 s,
  ``R = exp(-(y(0.3) - 0.3)^2 / (2 0.2^2) - mean(acc^2) / 1e4)``, **one episode per update** (Kober & Peters'
  protocol; PoWER only, the other learners need a batch).

``B = max(2P, 10)`` except the last problem (``B = 1``). Each learner (FD, REINFORCE, GPOMDP, NaturalPG, ENAC,
RWR, PoWER, REPS, CMA-ES) runs through ``ask``/``tell`` on ``GaussianSearch(mean, std)`` (the search's other
arguments at their defaults): (a) at its own defaults; (b) at the setting of ``GRIDS`` (the one or two arguments
that set its step; the default value is always one of the grid's points) with the best mean final return on
the grid seeds 100-101. Both then run on seeds 0-4 (a seed sets the one ``torch.Generator`` of the run: samples
and return noise; CMA-ES, which draws from pycma's generator, gets ``seed + 1`` as its ``seed``). The score of
a run is the noise-free return of the search's mean after the last update.

``defaults_over_tuned[problem][learner] = (J_default - J_0) / (J_tuned - J_0)`` with ``J`` the seed-mean final
score and ``J_0`` the initial mean's return: the defaults' improvement as a fraction of the tuned setting's
(1: as good as tuned; above 1 when the default beats the grid's pick on the reported seeds). When the tuned
improvement is below ``NO_PROGRESS`` (1 %) of the best improvement any learner reached on that problem, the
ratio is undefined (null, listed in ``undefined``): the learner fails there whatever its setting, which is not
a question of its defaults. Ratios are clipped below at -1 (worse than the start by the tuned improvement or
more; the raw values are in ``defaults_over_tuned_raw``). Where the optimum ``J*`` is known,
``remaining_gap_default_over_tuned = (J* - J_default) / (J* - J_tuned)`` says how much farther from it the
defaults end (the ratio above forgives a default that stalls at 90 % of the way with a 10x larger gap). ``defaults_over_tuned_median`` (target >= 0.95) and
``defaults_over_tuned_min`` (target >= 0.8) are over the defined ratios. A run that raises stops there (its
score is the return reached so far); ``default_errors`` lists the learners whose defaults raised.

Exploration check: per run, ``std_fraction_min`` = the smallest geometric mean of ``std / std_0`` over the
updates (the search's marginal standard deviations; ``std_coordinate_min`` the smallest single coordinate);
``collapsed`` lists the default runs whose ``std_fraction_min < 1e-3`` while their final return is below
95 % of the tuned improvement (the issue: no learner may shrink its exploration below 1e-3 of its start
without having reached the tuned optimum).

``python benchmarks/defaults.py --json`` writes ``benchmarks/results/defaults.json`` (``write_result``), logs the
seed-mean curves to TensorBoard (``--logdir``) and ends with one JSON line; ``--quick`` is a seconds-long smoke
run (1 seed, 3 updates, two grid points) for the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import itertools
import json
import math
import statistics
import sys
import time
import warnings
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import mpskills.learning as learning  # noqa: E402
from benchmarks.results import machine_info, write_result  # noqa: E402
from mpskills.policies import GaussianSearch  # noqa: E402
from mpskills.primitives import DMP  # noqa: E402

DTYPE = torch.float64
EVAL_SEEDS = range(5)
GRID_SEEDS = (100, 101)
NO_PROGRESS = 0.01  # a tuned improvement below 1 % of the problem's best improvement leaves the ratio undefined
REACHED = 0.95  # "reached the tuned optimum": at least 95 % of the tuned improvement
COLLAPSE = 1e-3  # exploration below 1e-3 of its start

KL_GRID = [10.0 ** (k / 2) for k in range(-6, 4)]  # 1e-3 ... 31.6, half decades: KL bound per update
GRIDS = {  # learner -> {argument: values}; the grid is their product, plus the default
    "FD": {"kl_bound": KL_GRID},
    "REINFORCE": {"kl_bound": KL_GRID},
    "GPOMDP": {"kl_bound": KL_GRID},
    "NaturalPG": {"kl_bound": KL_GRID},
    "ENAC": {"kl_bound": KL_GRID},
    "RWR": {"ess_fraction": [0.05, 0.1, 0.2, 0.3, 0.5, 0.7]},
    "PoWER": {"n_best": ["B/2", "B", "2B", "4B", "10B"], "ess_fraction": [0.1, 0.25, 0.5, 0.75]},
    "REPS": {"epsilon": [0.1, 0.2, 0.5, 1.0, 2.0]},
    "CMAES": {"std_scale": [0.1, 0.3, 1.0, 3.0]},  # sigma0 = std_scale * the problem's std (pycma's own step rule)
}
OWN_SEED = {"CMAES": "seed"}  # learners with their own random generator get the run's seed (+ 1) through this argument
CLASSES = {"FD": "FiniteDifference", "REINFORCE": "Reinforce", "GPOMDP": "GPOMDP", "NaturalPG": "NaturalPG",
           "ENAC": "ENAC", "RWR": "RWR", "PoWER": "PoWER", "REPS": "REPS", "CMAES": "CMAES"}


@dataclass
class Problem:
    """An episodic problem: ``value(theta [N, P]) -> [N]`` noise-free, plus additive noise of std ``noise``."""

    name: str
    mean: torch.Tensor
    std: float
    batch: int
    updates: int
    value: Callable[[torch.Tensor], torch.Tensor]
    noise: float = 0.0
    learners: tuple[str, ...] | None = None  # None: every learner
    optimum: float | None = None

    @property
    def n_params(self) -> int:
        return self.mean.shape[0]

    def returns(self, theta: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Noisy returns ``[N]`` of ``theta`` ``[N, P]`` (noise drawn from ``generator``)."""
        r = self.value(theta)
        if self.noise:
            r = r + self.noise * torch.randn(r.shape, generator=generator, dtype=r.dtype)
        return r


def _uniform(n: int, seed: int) -> torch.Tensor:
    return 2 * torch.rand(n, generator=torch.Generator().manual_seed(seed), dtype=DTYPE) - 1


def _quadratic(theta_star: torch.Tensor, hessian: torch.Tensor, offset: float, scale: float,
               exponential: bool = False) -> Callable:
    """``R = offset - scale d^T H d`` or, with ``exponential``, ``R = scale exp(-d^T H d)``; ``d = theta - theta*``."""
    def value(theta):
        d = theta - theta_star
        cost = ((d @ hessian) * d).sum(-1)
        return scale * (-cost).exp() if exponential else offset - scale * cost
    return value


def _dmp_via_point(n_dofs: int, n_basis: int, t_via: float, via: list[float], width: float) -> Callable:
    r"""``R = exp(-|y(t_via) - via|^2 / (2 width^2) - mean_{t,d}(acc^2) / 1e4)`` of a DMP from 0 to 1 in 1 s."""
    dmp = DMP(n_dofs, n_basis, goal=torch.ones(n_dofs, dtype=DTYPE), y0=torch.zeros(n_dofs, dtype=DTYPE), tau=1.0)
    dmp.requires_grad_(False)
    n_steps, dt = 100, 0.01
    k, target = round(t_via / dt), torch.tensor(via, dtype=DTYPE)

    def value(theta):
        trajectory = dmp.rollout(n_steps, dt, weights=theta.reshape(-1, n_dofs, n_basis))
        miss = (trajectory.pos[:, k] - target).square().sum(-1) / (2 * width**2)
        return (-miss - trajectory.acc.square().mean((-2, -1)) / 1e4).exp()
    return value


def problems() -> list[Problem]:
    """The six problems of the module docstring (fixed construction seeds, independent of the run seeds)."""
    zeros, eye = (lambda n: torch.zeros(n, dtype=DTYPE)), (lambda n: torch.eye(n, dtype=DTYPE))
    rotation = torch.linalg.qr(torch.randn(10, 10, generator=torch.Generator().manual_seed(4), dtype=DTYPE))[0]
    eigenvalues = torch.logspace(0, -3.5, 10, dtype=DTYPE)
    theta_star = rotation @ (3 * torch.sign(_uniform(10, 5)) / eigenvalues.sqrt())  # 4.5 of J_0 per eigen-direction
    return [
        Problem("small_params_large_returns", zeros(5), 1e-2, 10, 40,
                _quadratic(0.03 * _uniform(5, 1), eye(5) / (5 * 1e-4), 2e3, 1e3), optimum=2e3),
        Problem("large_params_small_returns", zeros(8), 300.0, 16, 40,
                _quadratic(1e3 * _uniform(8, 2), eye(8) / (2 * 8 * 500.0**2), 0.0, 1e-3, exponential=True),
                noise=1e-5, optimum=1e-3),
        Problem("negative_offset", zeros(10), 1.0, 20, 40, _quadratic(3 * _uniform(10, 3), eye(10), -1e3, 10.0),
                optimum=-1e3),
        Problem("rotated_ill_conditioned", zeros(10), 3.0, 20, 60,
                _quadratic(theta_star, rotation @ torch.diag(eigenvalues) @ rotation.mT, 0.0, 0.5), noise=0.5,
                optimum=0.0),
        Problem("dmp_via_point", zeros(16), 100.0, 32, 40, _dmp_via_point(2, 8, 0.5, [0.5, 0.8], 0.1)),
        Problem("power_one_episode", zeros(10), 100.0, 1, 300, _dmp_via_point(1, 10, 0.3, [0.3], 0.2),
                learners=("PoWER",)),
    ]


# -- learners ----------------------------------------------------------------------------------------

def _learner_class(name: str):
    """The mpskills.learning class of ``name``, or None when it is not (yet) there."""
    return getattr(learning, CLASSES[name], None)


def _resolve(value, batch: int):
    """Grid values written relative to ``B`` (``"B/2"``, ``"2B"``) as integers for a problem with batch ``B``."""
    if isinstance(value, str):
        factor = value.replace("B", "") or "1"
        number = 1 / float(factor[1:]) if factor.startswith("/") else float(factor)
        return max(1, round(number * batch))
    return value


def grid(name: str, batch: int, limit: int | None = None) -> tuple[list[dict], str | None]:
    """The settings to search for learner ``name``: ``{}`` (its defaults) first, then the grid's other points
    (at most ``limit`` values per argument), and a note on grid arguments the learner does not have."""
    parameters = inspect.signature(_learner_class(name)).parameters
    axes, default, note = {}, {}, None
    for argument, values in GRIDS[name].items():
        if argument == "std_scale":
            axes[argument], default[argument] = values[:limit], 1.0
        elif argument in parameters:
            axes[argument] = sorted({_resolve(v, batch) for v in values})[:limit]
            default[argument] = parameters[argument].default
        else:
            note = f"{CLASSES[name]} has no argument {argument!r}: not searched"
    settings = [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]
    return [{}] + [s for s in settings if s != default], note


def run(problem: Problem, name: str, setting: dict, seed: int) -> dict:
    """One learning run through ask/tell: the noise-free return of the mean after each update, the smallest
    exploration reached, and each update's KL (the learner's ``kl`` statistic)."""
    setting = dict(setting)
    std = problem.std * setting.pop("std_scale", 1.0)
    search = GaussianSearch(problem.mean.clone(), torch.tensor(std, dtype=DTYPE))
    generator = torch.Generator().manual_seed(seed)
    start_std = search.stddev.detach().clone()
    curve = [problem.value(search.mean.detach()[None])[0].item()]
    fraction, coordinate, refused, error, kls = 1.0, 1.0, 0, None, []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            if name in OWN_SEED:
                setting[OWN_SEED[name]] = seed + 1
            learner = _learner_class(name)(search, **setting)
            for _ in range(problem.updates):
                thetas = learner.ask(problem.batch, generator)
                stats = learner.tell(thetas, problem.returns(thetas, generator))
                refused += int(stats.get("refused", 0.0) > 0)
                kls.append(stats.get("kl", math.nan))
                value = problem.value(search.mean.detach()[None])[0].item()
                if not math.isfinite(value):
                    raise FloatingPointError(f"the mean's return is {value}")
                curve.append(value)
                ratio = search.stddev.detach() / start_std
                fraction = min(fraction, ratio.log().mean().exp().item())
                coordinate = min(coordinate, ratio.min().item())
        except Exception as exc:  # a default that raises is a failing default: recorded, the curve stops there
            error = f"{type(exc).__name__}: {exc}"[:300]
    curve += [curve[-1]] * (problem.updates + 1 - len(curve))
    messages = sorted({str(w.message)[:160] for w in caught})
    return {"curve": curve, "final": curve[-1], "kl": kls + [math.nan] * (problem.updates - len(kls)), "std_fraction_min": fraction, "std_coordinate_min": coordinate,
            "refused": refused, "warnings": len(caught), "warning_messages": messages[:3], "error": error}


def evaluate(problem: Problem, name: str, setting: dict, seeds) -> dict:
    """Runs on ``seeds``: per-seed finals, their mean, and the seed-mean curve."""
    runs = [run(problem, name, setting, s) for s in seeds]
    return {
        "setting": setting,
        "final_mean": statistics.fmean(r["final"] for r in runs),
        "final_per_seed": [r["final"] for r in runs],
        "std_fraction_min": [r["std_fraction_min"] for r in runs],
        "std_coordinate_min": [r["std_coordinate_min"] for r in runs],
        "refused_updates": [r["refused"] for r in runs],
        "warnings": [r["warnings"] for r in runs],
        "warning_messages": sorted({m for r in runs for m in r["warning_messages"]})[:3],
        "error_runs": sum(r["error"] is not None for r in runs),
        "first_error": next((r["error"] for r in runs if r["error"]), None),
        "curve_mean": [statistics.fmean(c) for c in zip(*(r["curve"] for r in runs))],
        "kl_per_update_mean": [statistics.fmean(k) for k in zip(*(r["kl"] for r in runs))],
    }


def defaults_over_tuned(start: float, final_default: float, final_tuned: float, best_improvement: float) -> float | None:
    """``(J_default - J_0) / (J_tuned - J_0)``, clipped below at -1; None when the tuned improvement is below
    ``NO_PROGRESS`` of ``best_improvement`` (the best improvement of any learner on the problem)."""
    tuned = final_tuned - start
    if not best_improvement > 0 or tuned < NO_PROGRESS * best_improvement:
        return None
    return max(-1.0, (final_default - start) / tuned)


def compare(problem: Problem, name: str, grid_seeds, eval_seeds, limit: int | None = None) -> dict:
    """Grid search on ``grid_seeds``, then the defaults and the chosen setting on ``eval_seeds``."""
    settings, note = grid(name, problem.batch, limit)
    scores = []
    for setting in settings:
        scores.append(statistics.fmean(run(problem, name, setting, s)["final"] for s in grid_seeds))
    best = max(range(len(settings)), key=lambda i: (scores[i], i == 0))  # ties go to the defaults
    default = evaluate(problem, name, {}, eval_seeds)
    tuned = default if best == 0 else evaluate(problem, name, settings[best], eval_seeds)
    print(f"  {problem.name:27s} {name:9s} default {default['final_mean']:.5g}  tuned {tuned['final_mean']:.5g} "
        f"{settings[best] or '(= default)'}")
    return {"default": default, "tuned": tuned, "grid": {json.dumps(s): v for s, v in zip(settings, scores)},
            "grid_note": note}


def summarise(all_results: dict, starts: dict, optima: dict) -> dict:
    """Ratios, their median/min, the undefined ones, the collapsed default runs, and where the optimum is known
    the remaining gaps ``(J* - J_default) / (J* - J_tuned)``."""
    ratios, undefined, collapsed, raw, errors, gaps = {}, [], [], {}, [], {}
    for problem, results in all_results.items():
        start, optimum = starts[problem], optima[problem]
        if optimum is not None:
            gaps[problem] = {name: (optimum - r["default"]["final_mean"]) / max(optimum - r["tuned"]["final_mean"], 1e-300)
                             for name, r in results.items()}
        best_improvement = max(max(r["default"]["final_mean"], r["tuned"]["final_mean"]) for r in results.values()) - start
        ratios[problem], raw[problem] = {}, {}
        for name, r in results.items():
            d, t = r["default"]["final_mean"], r["tuned"]["final_mean"]
            ratio = defaults_over_tuned(start, d, t, best_improvement)
            ratios[problem][name] = ratio
            raw[problem][name] = None if ratio is None else (d - start) / (t - start)
            if ratio is None:
                undefined.append(f"{problem}/{name}: tuned improvement {t - start:.3g} < {NO_PROGRESS:.0%} of the best "
                                 f"{best_improvement:.3g}")
            if r["default"]["error_runs"]:
                errors.append(f"{problem}/{name}: {r['default']['error_runs']} of {len(r['default']['final_per_seed'])} "
                              f"runs raised: {r['default']['first_error']}")
            reached_level = start + REACHED * (t - start)
            for seed, (fraction, final) in enumerate(zip(r["default"]["std_fraction_min"], r["default"]["final_per_seed"])):
                if fraction < COLLAPSE and final < reached_level:
                    collapsed.append({"problem": problem, "learner": name, "seed": seed, "std_fraction_min": fraction,
                                      "final": final, "tuned_final_mean": t})
    defined = [v for p in ratios.values() for v in p.values() if v is not None]
    return {
        "defaults_over_tuned": ratios,
        "defaults_over_tuned_median": statistics.median(defined) if defined else None,
        "defaults_over_tuned_min": min(defined) if defined else None,
        "defaults_over_tuned_median_capped_at_1": statistics.median(min(v, 1.0) for v in defined) if defined else None,
        "defaults_over_tuned_raw": raw,
        "n_defined": len(defined),
        "undefined": undefined,
        "collapsed": collapsed,
        "default_errors": errors,
        "remaining_gap_default_over_tuned": gaps,
    }


def _log_curves(logdir: Path, all_results: dict, batches: dict) -> None:
    from mpskills.logging import TensorBoardLogger

    with TensorBoardLogger(logdir / datetime.now().strftime("%Y%m%d-%H%M%S")) as logger:
        for problem, results in all_results.items():
            for name, r in results.items():
                for kind in ("default", "tuned"):
                    for i, value in enumerate(r[kind]["curve_mean"]):
                        logger.log_scalars({f"{problem}/{name}/{kind}": value}, i * batches[problem])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: 1 seed, 3 updates, two grid points")
    parser.add_argument("--learners", default=",".join(GRIDS), help="comma-separated subset of " + ",".join(GRIDS))
    parser.add_argument("--problems", default=None, help="comma-separated subset of the problems (default: all)")
    parser.add_argument("--results-dir", type=Path, default=None, help="where defaults.json goes (default: benchmarks/results)")
    parser.add_argument("--logdir", default=str(Path("runs") / "defaults_benchmark"),
                        help="TensorBoard directory ('' for none)")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the summary")
    args = parser.parse_args(argv)
    names = args.learners.split(",")
    if not set(names) <= set(GRIDS):
        parser.error(f"--learners must be a subset of {','.join(GRIDS)}, got {args.learners}")
    suite = problems()
    if args.problems:
        wanted = args.problems.split(",")
        if not set(wanted) <= {p.name for p in suite}:
            parser.error(f"--problems must be a subset of {','.join(p.name for p in suite)}, got {args.problems}")
        suite = [p for p in suite if p.name in wanted]
    grid_seeds, eval_seeds, limit = (GRID_SEEDS[:1], [0], 1) if args.quick else (GRID_SEEDS, EVAL_SEEDS, None)
    if args.quick:
        suite = [dataclasses.replace(p, updates=3) for p in suite]
    torch.set_num_threads(1)
    machine, start = machine_info(), time.perf_counter()
    skipped = {n: f"mpskills.learning has no {CLASSES[n]}" for n in names if _learner_class(n) is None}
    all_results, starts, problem_info = {}, {}, {}
    for problem in suite:
        starts[problem.name] = problem.value(problem.mean[None])[0].item()
        problem_info[problem.name] = {
            "n_params": problem.n_params, "batch": problem.batch, "updates": problem.updates,
            "episodes": problem.batch * problem.updates, "initial_std": problem.std,
            "initial_return": starts[problem.name], "optimum": problem.optimum, "return_noise_std": problem.noise,
            "learners": list(problem.learners) if problem.learners else "all"}
        all_results[problem.name] = {
            n: compare(problem, n, grid_seeds, eval_seeds, limit)
            for n in names if n not in skipped and (problem.learners is None or n in problem.learners)}
    summary = summarise(all_results, starts, {p.name: p.optimum for p in suite})
    figures = {
        "benchmark": "defaults",
        **summary,
        "targets": {"median_ge_0.95": (summary["defaults_over_tuned_median"] or 0) >= 0.95,
                    "min_ge_0.8": (summary["defaults_over_tuned_min"] or 0) >= 0.8,
                    "no_collapse": not summary["collapsed"]},
        "skipped_learners": skipped,
        "problems": problem_info,
        "grids": {n: {a: v for a, v in GRIDS[n].items()} for n in names},
        "grid_seeds": list(grid_seeds),
        "eval_seeds": list(eval_seeds),
        "quick": args.quick,
        "details": all_results,
        "wall_s": time.perf_counter() - start,
    }
    write_result("defaults", figures, start=machine, directory=args.results_dir)
    if args.logdir and not args.quick:
        _log_curves(Path(args.logdir), all_results, {p.name: p.batch for p in suite})
    print("\ndefaults_over_tuned (rows: problems; columns: learners)")
    print(f"{'':28s}" + "".join(f"{n:>10s}" for n in names))
    for problem, row in summary["defaults_over_tuned"].items():
        print(f"{problem:28s}" + "".join(f"{'-' if n not in row else 'undef' if row[n] is None else format(row[n], '.3f'):>10s}"
                                         for n in names))
    print(f"median {summary['defaults_over_tuned_median']}, min {summary['defaults_over_tuned_min']}, "
          f"{len(summary['collapsed'])} collapsed default runs, skipped: {skipped}")
    if args.json:
        print(json.dumps({k: figures[k] for k in ("defaults_over_tuned", "defaults_over_tuned_median",
                                                  "defaults_over_tuned_min", "targets", "skipped_learners", "wall_s")}))
    return figures


if __name__ == "__main__":
    main()
