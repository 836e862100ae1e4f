"""The README's quick start runs as written, end to end (imitation, eNAC through a collector, save and replay)."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _quick_start() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the quick start holds one python block"
    return blocks[0]


def test_readme_starts_with_the_two_commands():
    head = (ROOT / "README.md").read_text().splitlines()[:6]
    assert any(line.startswith("make train") for line in head) and any(line.startswith("make test") for line in head)


def test_quick_start_runs_and_reaches_its_asserted_numbers(tmp_path):
    script = tmp_path / "quick_start.py"
    script.write_text(_quick_start())
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert re.search(r"success rate: imitation \d+%, after 500 episodes of eNAC \d+%", done.stdout), done.stdout
    assert (tmp_path / "swing.pt").is_file() and any((tmp_path / "runs" / "quickstart").iterdir())
