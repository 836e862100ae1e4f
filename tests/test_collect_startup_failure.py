"""A multiprocess collector whose workers fail to start raises their error in the calling script, which then exits."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# a task registered only under the main guard: spawned workers import the script as __mp_main__, skip the guard and
# cannot make the env (the case a user meets first)
SCRIPT = textwrap.dedent("""
    import functools
    import torch
    from tensordict.nn import TensorDictModule
    from mpskills.collect import make_collector
    from mpskills.sim import make_env, register_task
    from mpskills.sim.tasks import ViaPointTask

    if __name__ == "__main__":
        class Mine(ViaPointTask):
            pass
        register_task("mine_only_in_main", Mine)
        policy = TensorDictModule(lambda q: torch.zeros_like(q), in_keys=["q"], out_keys=["action"])
        make_collector(functools.partial(make_env, "mine_only_in_main", robot="planar3", num_envs=2, horizon=3),
                       policy, 4, backend="multiprocess", num_workers=2, total_batches=1, seed=0)
""")


def test_a_collector_whose_workers_fail_to_start_lets_the_script_exit(tmp_path):
    """The worker's ValueError reaches the script, which exits with status 1. Before, TorchRL's half-built collector
    was freed only at interpreter exit, where its weight-sync queue's put waited forever for a feeder thread: the
    script printed the error and hung (killed here after 120 s)."""
    script = tmp_path / "mine.py"
    script.write_text(SCRIPT)
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    assert done.returncode == 1, done.stderr[-2000:]
    assert "task must be one of" in done.stderr and "'mine_only_in_main'" in done.stderr
