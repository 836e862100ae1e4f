"""Run a training script over seeds and commit its figures as one result file.

``python benchmarks/experiments.py NAME --script train/osc.py --seeds 0 1 2 -- --robot arm7 --threads 1``
runs ``train/osc.py --json --seed S --logdir <tmp>/S <args>`` once per seed, one process at a time, reads the
JSON line each run prints last (its ``summary.json``), and writes ``benchmarks/results/NAME.json`` through
``benchmarks/results.write_result``: ``{"script", "args", "seeds", "runs": [summary per seed], "wall_s"}``.
The docs' experiment tables (``benchmarks/report.py``) are built from these files.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.results import machine_info, write_result  # noqa: E402


def run_seed(script: Path, seed: int, args: list[str], logdir: Path) -> dict:
    """One run of ``script`` with ``--json --seed seed --logdir logdir``; its last JSON line as a dict."""
    command = [sys.executable, str(script), "--json", "--seed", str(seed), "--logdir", str(logdir), *args]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"{' '.join(command)} printed no JSON line:\n{done.stdout[-2000:]}")
    return json.loads(lines[-1])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="arguments after -- go to every run")
    parser.add_argument("name", help="result file stem: benchmarks/results/NAME.json")
    parser.add_argument("--script", type=Path, required=True, help="the training script, e.g. train/osc.py")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--results-dir", type=Path, default=None, help="where NAME.json goes (default: benchmarks/results)")
    argv = list(sys.argv[1:] if argv is None else argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = parser.parse_args(argv[:split]), argv[split + 1:]
    if not (ROOT / args.script).is_file():
        parser.error(f"--script: no file {args.script}")
    start, began = machine_info(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        runs = []
        for seed in args.seeds:
            summary = run_seed(ROOT / args.script, seed, extra, Path(tmp) / f"seed{seed}")
            print(json.dumps(summary), flush=True)
            runs.append({"seed": seed, **summary})
    figures = {"script": str(args.script), "args": extra, "seeds": args.seeds, "runs": runs,
               "wall_s": round(time.perf_counter() - began, 1)}
    path = write_result(args.name, figures, start=start, directory=args.results_dir)
    print(f"wrote {path}")
    return figures


if __name__ == "__main__":
    main()
