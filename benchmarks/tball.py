"""T-ball over seeds: `train/tball.py` run once per seed, the summaries in one result file.

    python benchmarks/tball.py --seeds 0 1 2 -- --space task --controller analytic

Everything after `--` goes to `train/tball.py` unchanged (its defaults otherwise). Each seed logs to
`<logdir>/seed<k>` (default `runs/tball/seeds-<space>-<controller>-<timestamp>`); the result is
`benchmarks/results/tball_<space>_<controller>[_robot].json` (`benchmarks.results.write_result`: command, machine and
load, versions, date) with every seed's summary (success rates, flight distances, tracking errors, wall time).
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import machine_info, write_result
from train import tball


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(prog="benchmarks/tball.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds to run (default 0 1 2)")
    parser.add_argument("--logdir", type=Path, default=None, help="root of the seeds' run directories")
    args = parser.parse_args(argv[:split])
    passed = argv[split + 1:]
    settings = tball.build_parser().parse_args(passed)
    if settings.seed != 0 or settings.logdir is not None or settings.resume is not None:
        parser.error("--seed, --logdir and --resume of train/tball.py are set per seed here")
    name = f"tball_{settings.space}_{settings.controller}" + ("" if settings.dynamics == "sim" else f"_{settings.dynamics}")
    root = args.logdir or Path("runs") / "tball" / f"seeds-{settings.space}-{settings.controller}-" \
        f"{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    start = machine_info()
    runs = [tball.main([*passed, "--seed", str(seed), "--json", "--no-progress", "--video-every", "-1",
                        "--logdir", str(root / f"seed{seed}")]) for seed in args.seeds]
    figures = {"space": settings.space, "controller": settings.controller, "dynamics": settings.dynamics,
               "method": settings.algo,
               "seeds": args.seeds, "train_args": passed,
               "success_rate": [run["success_rate"] for run in runs],
               "imitation_success_rate": [run["imitation_success_rate"] for run in runs],
               "episodes": runs[0]["episodes"], "wall_s": [run["wall_s"] for run in runs], "runs": runs}
    write_result(name, figures, start=start)
    print(f"{name}: success {figures['success_rate']} after {figures['episodes']} episodes "
          f"(imitation {figures['imitation_success_rate']}), wall {figures['wall_s']} s")
    return figures


if __name__ == "__main__":
    main()
