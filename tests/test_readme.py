"""The README's quick start runs as written, end to end (imitation, eNAC through a collector, save and replay), and
reaches the numbers of the committed T-ball run it reproduces; every class its package map names exists there."""

import importlib
import inspect
import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _quick_start() -> str:
    section = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the quick start holds one python block"
    return blocks[0]


def test_readme_starts_with_the_two_commands():
    head = README.splitlines()[:6]
    assert any(line.startswith("make train") for line in head) and any(line.startswith("make test") for line in head)


def test_quick_start_runs_and_reaches_its_asserted_numbers(tmp_path):
    """The quick start is train/tball.py's default run at seed 0 (the same swing, controller, exploration, eNAC with
    KL bound 4, 10 batches of 50 episodes of seed 0, evaluation on episodes 0-49 of seed 1), so it prints that run's
    committed figures: benchmarks/results/tball_joint_analytic.json, seed 0, to one tee in 50."""
    script = tmp_path / "quick_start.py"
    script.write_text(_quick_start())
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    printed = re.search(r"success rate: imitation (\d+)%, after 500 episodes of eNAC (\d+)%", done.stdout)
    assert printed, done.stdout
    imitated, learned = (int(value) / 100 for value in printed.groups())
    run = next(run for run in json.loads((ROOT / "benchmarks/results/tball_joint_analytic.json").read_text())
               ["results"]["runs"] if run["seed"] == 0)
    assert run["episodes"] == 500 and run["eval_episodes"] == 50 and run["algo"] == "enac" and run["space"] == "joint"
    assert abs(imitated - run["imitation_success_rate"]) <= 0.02 and abs(learned - run["success_rate"]) <= 0.02, \
        (imitated, learned, run["imitation_success_rate"], run["success_rate"])
    assert learned >= 0.9  # the Fig. 3 target the README's results table reports
    assert (tmp_path / "swing.pt").is_file() and any((tmp_path / "runs" / "quickstart").iterdir())


def _package_map() -> list[tuple[str, list[str]]]:
    """(module path, the capitalised names of two or more characters in backticks, TorchRL's left out) of each
    `mpskills/` row of the package map."""
    table = README.split("## Package map", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `(mpskills/[^`]*)`(.*?) \| (.*) \|$", table, re.MULTILINE)
    assert len(rows) >= 7, rows
    return [(path, re.findall(r"(?<!TorchRL's )(?<!TorchRL )`([A-Z]\w+)", text)) for path, _, text in rows]


def test_every_class_the_package_map_names_is_exported_where_it_says():
    """Each `Name` in a row of `mpskills/<package>/` is importable from `mpskills.<package>` (the collect row: from
    mpskills.collect), and `make_collector` takes the arguments the map and the quick start give it."""
    checked = 0
    for path, names in _package_map():
        module = importlib.import_module(path.rstrip("/").removesuffix(".py").replace("/", "."))
        missing = [name for name in names if not hasattr(module, name)]
        assert not missing, f"{path}: {missing}"
        checked += len(names)
    assert checked >= 20
    from mpskills.collect import make_collector
    parameters = inspect.signature(make_collector).parameters
    assert list(parameters)[:4] == ["env_fn", "policy", "episodes_per_batch", "backend"]
    assert parameters["backend"].default == "local" and {"num_workers", "total_batches", "seed"} <= set(parameters)
