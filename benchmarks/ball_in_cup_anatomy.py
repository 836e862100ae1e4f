"""Where a ball-in-a-cup policy's catches are lost: the anatomy of a committed run's final evaluation.

``python benchmarks/ball_in_cup_anatomy.py ball_in_cup_power ball_in_cup_reps`` re-runs each named result file's
script with its arguments on its seeds (``benchmarks/experiments.py``'s ``run_seed``, into a temporary logdir),
checks that every rerun reproduces the committed figures (all of them but ``wall_s`` and ``logdir``; a mismatch is an
error: the result file no longer describes the code), and then replays each run's saved skill under its evaluation
protocol (``train/evaluate.py``'s: the same 50 perturbed starts as the run's final evaluation) and records, per seed:

- ``success_rate``: the run's final success (ball in the cup at the horizon), recomputed from the replay;
- ``entered``: the fraction of starts whose ball goes into the cup (its centre inside it at some control step);
- ``kept``: the fraction of those whose ball is still in the cup at the horizon (``success_rate / entered``);
- ``clean``: the fraction of starts whose first downward crossing of the rim plane (the task's crossing point,
  where the ball's lowest point reaches it) lies within the clearance ``r_cup - r_ball`` of the cup's axis, so that
  the ball drops in without touching the rim, and ``clean_kept`` the fraction of those that stay in the cup;
- ``entry_speed``: the median, over the starts that enter, of the ball's speed relative to the cup at the crossing
  (the rim-frame finite difference of its centre over the crossing's control step, m/s);
- ``steps_in_lost``: the median number of control steps the ball spends in the cup on the starts that enter and are
  lost again.

The last line printed is the JSON written to ``benchmarks/results/ball_in_cup_anatomy.json`` (``--results-dir``
for another directory; ``--json``: that line only) (``{"sources": {name: {"script", "args", "seeds": [per-seed
figures]}}}``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "train")]
from benchmarks.experiments import run_seed  # noqa: E402
from benchmarks.results import RESULTS_DIR, machine_info, write_result  # noqa: E402
from common import evaluate_protocol  # noqa: E402  (train/common.py)
from mpskills.policies import load_skill  # noqa: E402

# figures of a run that a rerun cannot reproduce
_UNREPRODUCIBLE = ("wall_s", "logdir")


def anatomy(episodes, env) -> dict:
    """The figures of the module docstring from an evaluation's ``episodes`` (``[N, T]`` TensorDict of ``env``)."""
    nxt = episodes["next"]
    rim = nxt["ball_rim"].double().cpu().numpy()  # [N, T, 3]
    inside = nxt["success"][..., 0].cpu().numpy()  # [N, T]
    crossed = nxt["crossed"][..., 0].cpu().numpy()
    catch = nxt["catch"][:, -1, 0].double().cpu().numpy()
    # the crossing's distance from the axis, from its reward exp(-alpha d^2) (no crossing: d = inf)
    d = np.where(crossed[:, -1], np.sqrt(-np.log(np.clip(catch, 1e-300, 1.0)) / env.alpha), np.inf)
    first = crossed.argmax(1)  # the step of the first crossing (never 0: the first step cannot count one)
    rows = np.arange(len(first))
    speed = np.linalg.norm(rim[rows, first] - rim[rows, np.maximum(first - 1, 0)], axis=-1) / env.dt
    entered, kept = inside.any(1), inside[:, -1]
    clean = d < env.cup_radius - env.ball_radius
    lost = entered & ~kept

    def share(part, whole):
        return float(part.sum() / whole.sum()) if whole.any() else None

    def median(values):
        return float(np.median(values)) if len(values) else None

    return {"success_rate": float(kept.mean()), "entered": float(entered.mean()), "kept": share(kept, entered),
            "clean": float(clean.mean()), "clean_kept": share(kept & clean, clean),
            "entry_speed": median(speed[entered & crossed[:, -1]]),
            "steps_in_lost": median(inside[lost].sum(1))}


def replay(skill_path: Path) -> dict:
    """The anatomy of the skill at ``skill_path`` under its run's evaluation protocol."""
    skill = load_skill(skill_path)
    protocol = dict(skill.metadata["evaluation"])
    env = skill.make_env(num_envs=protocol["episodes"])
    return anatomy(evaluate_protocol(protocol, env, skill.policy)["episodes"], env)


def source(name: str, tmp: Path, quiet: bool = False) -> dict:
    """Rerun the result file ``name`` seed by seed; its script, arguments and per-seed anatomy."""
    committed = json.loads((RESULTS_DIR / f"{name}.json").read_text())["results"]
    seeds = []
    for run in committed["runs"]:
        logdir = tmp / f"{name}_{run['seed']}"
        summary = run_seed(ROOT / committed["script"], run["seed"], committed["args"], logdir)
        differ = {key: (value, summary.get(key)) for key, value in run.items()
                  if key not in (*_UNREPRODUCIBLE, "seed") and not _same(value, summary.get(key))}
        if differ:
            raise RuntimeError(f"{name} seed {run['seed']}: the rerun differs from the committed figures "
                               f"(committed, rerun): {differ}")
        figures = replay(logdir / "skill.pt")
        if figures["success_rate"] != summary["success_rate"]:
            raise RuntimeError(f"{name} seed {run['seed']}: the replay's success {figures['success_rate']} is not the "
                               f"run's {summary['success_rate']}")
        seeds.append({"seed": run["seed"], "catch_reward": summary["catch_reward"], **figures})
        if not quiet:
            print(json.dumps({"source": name, **seeds[-1]}), flush=True)
    return {"script": committed["script"], "args": committed["args"], "seeds": seeds}


def _same(a, b) -> bool:
    """Equal figures; floats to float32's resolution (older result files hold float32 success rates)."""
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)
    return a == b


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="+", help="result files (stems in benchmarks/results) of train/ball_in_cup.py")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the replay (default 1)")
    parser.add_argument("--results-dir", type=Path, default=None, help="where the result file goes (default: "
                        "benchmarks/results; the replayed result files are always read from there)")
    parser.add_argument("--json", action="store_true", help="print only the JSON line")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = machine_info()
    with tempfile.TemporaryDirectory() as tmp:
        figures = {"sources": {name: source(name, Path(tmp), quiet=args.json) for name in args.names}}
    path = write_result("ball_in_cup_anatomy", figures, start=start, directory=args.results_dir)
    if not args.json:
        print(f"wrote {path}")
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
