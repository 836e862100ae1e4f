"""The gradient learners' defaults on step-based policies: each at its defaults against its best fixed KL bound.

``benchmarks/defaults.py`` measures the defaults on episodic search distributions (``GaussianSearch``); this is its
step-based counterpart (a ``GaussianPolicy`` drawing one action per step, the learners reading ``[B, T]`` step
TensorDicts). Four problems written for this benchmark, none of them a project test task:

- ``lgq_T20``, ``lgq_T100``: ``mpskills.learning.testing.LinearGaussianQuadratic`` with ``A = 2`` actions,
  ``O = 3`` states of std (0.5, 1, 2), ``K*`` standard normal (generator seed 5), the policy linear from
  ``K = 0`` (``P = 6``), action std 0.3, horizon 20 or 100 steps, ``B = 10`` episodes per update; the score is the
  closed-form ``J(K)`` of the mean policy (the exploration's own cost left out).
- ``mlp_sin_T20``, ``mlp_sin_T5``: states ``s ~ U[-1, 1]`` i.i.d., ``r_t = -(a_t - sin 3 s_t)^2``; the mean is an
  MLP ``1 -> 16 tanh -> 1`` (``P = 49``, PyTorch's default initialisation from ``torch.manual_seed(1000 + seed)``),
  action std 0.3, horizon 20 or 5, ``B = 20`` (fewer episodes than parameters, as a user with a network has); the
  score is ``-T`` times the mean's squared error on 201 states spread over ``[-1, 1]``.

Learners: REINFORCE, GPOMDP, NaturalPG, ENAC (the step-based ones; finite differences and the EM learners need an
episodic search), the policy's std fixed (``learn_std=False``), ``U`` updates (60). (a) at their defaults
(``kl_bound=None``: the adapted bound of ``mpskills.learning.Learner``); (b) at the fixed ``kl_bound`` of
``GRID`` with the best mean final score on the grid seeds 100-101. Both then run on seeds 0-2. A seed sets the
one ``torch.Generator`` of the run (states and actions) and the MLP's initialisation.

``defaults_over_tuned[problem][learner] = (J_default - J_0) / (J_tuned - J_0)`` with ``J`` the seed-mean final
score and ``J_0`` the initial one (1: as good as the best fixed bound; negative: worse than the start; clipped
below at -1, the raw values in ``defaults_over_tuned_raw``), as in ``benchmarks/defaults.py``; undefined (null)
where the tuned improvement is below 1 % of the best any learner reached on the problem. A run that raises stops
there (its score is the one reached so far; ``errors`` lists it).

``python benchmarks/step_defaults.py --json`` writes ``benchmarks/results/step_defaults.json`` and ends with one
JSON line; ``--quick`` is a seconds-long smoke run (1 seed, 3 updates, two grid points).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.results import machine_info, write_result  # noqa: E402
from mpskills.learning import ENAC, GPOMDP, NaturalPG, Reinforce  # noqa: E402
from mpskills.learning.testing import LinearGaussianQuadratic  # noqa: E402
from mpskills.policies import GaussianPolicy  # noqa: E402

D = torch.float64
LEARNERS = {"Reinforce": Reinforce, "GPOMDP": GPOMDP, "NaturalPG": NaturalPG, "ENAC": ENAC}
GRID = [0.01, 0.1, 1.0, 10.0, 100.0]
GRID_SEEDS, REPORT_SEEDS, UPDATES, NO_PROGRESS = [100, 101], [0, 1, 2], 60, 0.01
ACTION_STD = 0.3


class LinearQuadratic:
    """``LinearGaussianQuadratic`` as a problem of this benchmark (see the module docstring)."""

    def __init__(self, horizon: int):
        k_star = torch.randn(2, 3, generator=torch.Generator().manual_seed(5), dtype=D)
        self.problem, self.batch = LinearGaussianQuadratic(k_star, torch.tensor([0.5, 1.0, 2.0], dtype=D), horizon), 10

    def policy(self, seed: int) -> GaussianPolicy:
        return self.problem.policy(ACTION_STD, learn_std=False)

    def episodes(self, policy: GaussianPolicy, generator: torch.Generator) -> TensorDict:
        return self.problem.episodes(policy, self.batch, generator)

    def score(self, policy: GaussianPolicy) -> float:
        """``J(K)`` of the mean policy: ``-T tr((K - K*) S (K - K*)^T)``."""
        diff = policy.mean_module.weight.detach() - self.problem.k_star
        return -self.problem.horizon * ((diff * self.problem.state_std.square()) * diff).sum().item()


class NetworkRegression:
    """An MLP mean learning ``sin 3 s`` from per-step rewards (see the module docstring)."""

    def __init__(self, horizon: int, hidden: int = 16):
        self.horizon, self.hidden, self.batch = horizon, hidden, 20
        self.grid = torch.linspace(-1.0, 1.0, 201, dtype=D)[:, None]

    def policy(self, seed: int) -> GaussianPolicy:
        with torch.random.fork_rng():
            torch.manual_seed(1000 + seed)
            mean = nn.Sequential(nn.Linear(1, self.hidden), nn.Tanh(), nn.Linear(self.hidden, 1)).to(D)
        return GaussianPolicy(mean, ACTION_STD, learn_std=False)

    def episodes(self, policy: GaussianPolicy, generator: torch.Generator) -> TensorDict:
        states = 2 * torch.rand(self.batch, self.horizon, 1, generator=generator, dtype=D) - 1
        td = policy(TensorDict({"observation": states}, batch_size=[self.batch, self.horizon]), generator=generator)
        td.set(("next", "reward"), -(td["action"] - torch.sin(3 * states)).square().sum(-1, keepdim=True))
        return td

    def score(self, policy: GaussianPolicy) -> float:
        with torch.no_grad():
            return -self.horizon * (policy.mean_module(self.grid) - torch.sin(3 * self.grid)).square().mean().item()


PROBLEMS = {"lgq_T20": lambda: LinearQuadratic(20), "lgq_T100": lambda: LinearQuadratic(100),
            "mlp_sin_T20": lambda: NetworkRegression(20), "mlp_sin_T5": lambda: NetworkRegression(5)}


def run(problem, learner_cls, kl_bound, seed: int, updates: int) -> dict:
    """One run: initial and final score of the mean policy, and the error that stopped it (if any)."""
    policy = problem.policy(seed)
    learner, generator = learner_cls(policy, kl_bound=kl_bound), torch.Generator().manual_seed(seed)
    start, error = problem.score(policy), None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # refused updates are counted by the score
        try:
            for _ in range(updates):
                learner.update(problem.episodes(policy, generator))
        except Exception as exc:  # noqa: BLE001  (the benchmark reports it)
            error = f"{type(exc).__name__}: {exc}"
    return {"start": start, "final": problem.score(policy), "error": error}


def mean_final(runs: list[dict]) -> float:
    return sum(r["final"] for r in runs) / len(runs)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1 seed, 3 updates, two grid points (a smoke run)")
    parser.add_argument("--results-dir", type=Path, default=None, help="default: benchmarks/results")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    grid, grid_seeds, seeds, updates = (GRID[1:3], GRID_SEEDS[:1], REPORT_SEEDS[:1], 3) if args.quick else (
        GRID, GRID_SEEDS, REPORT_SEEDS, UPDATES)
    start = machine_info()
    tuned, ratios, raw, errors, scores = {}, {}, {}, [], {}
    for name, make_problem in PROBLEMS.items():
        problem = make_problem()
        j0 = sum(problem.score(problem.policy(s)) for s in seeds) / len(seeds)
        finals = {}
        for learner, cls in LEARNERS.items():
            picks = {kl: mean_final([run(problem, cls, kl, s, updates) for s in grid_seeds]) for kl in grid}
            tuned.setdefault(name, {})[learner] = best = max(picks, key=picks.get)
            for label, kl in (("default", None), ("tuned", best)):
                runs = [run(problem, cls, kl, s, updates) for s in seeds]
                errors += [f"{name}/{learner}/{label}/seed {s}: {r['error']}" for s, r in zip(seeds, runs) if r["error"]]
                finals[learner, label] = mean_final(runs)
        best_gain = max(f - j0 for f in finals.values())
        for learner in LEARNERS:
            default, tuned_final = finals[learner, "default"], finals[learner, "tuned"]
            scores.setdefault(name, {})[learner] = {"default": default, "tuned": tuned_final, "start": j0}
            gain = tuned_final - j0
            ratio = None if gain < NO_PROGRESS * max(best_gain, 0.0) or gain <= 0 else (default - j0) / gain
            raw.setdefault(name, {})[learner] = ratio
            ratios.setdefault(name, {})[learner] = None if ratio is None else max(ratio, -1.0)
        print(json.dumps({name: ratios[name]}), file=sys.stderr, flush=True)
    defined = sorted(r for problem in ratios.values() for r in problem.values() if r is not None)
    figures = {
        "problems": list(PROBLEMS), "learners": list(LEARNERS), "grid": grid, "grid_seeds": grid_seeds,
        "seeds": seeds, "updates": updates, "tuned_kl_bound": tuned, "scores": scores,
        "defaults_over_tuned": ratios, "defaults_over_tuned_raw": raw,
        "defaults_over_tuned_median": defined[len(defined) // 2] if defined else None,
        "defaults_over_tuned_min": defined[0] if defined else None, "errors": errors,
    }
    if not args.quick or args.results_dir is not None:
        write_result("step_defaults", figures, start=start, directory=args.results_dir)
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
