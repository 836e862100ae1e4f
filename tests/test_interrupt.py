"""Ctrl-C stops a training run cleanly: one line, exit status 130, no worker left, the last checkpoint resumable.

Each test runs train/primitives.py (one method, 4 episodes of 20 steps per iteration, a checkpoint every iteration) in
a process group of its own and sends SIGINT to the whole group, as a terminal's Ctrl-C does.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from train.common import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
EXIT_S = 20  # from the SIGINT to the script's exit; measured 1-3 s on a loaded 2-core machine
ARGS = ["train/primitives.py", "--methods", "enac", "--batch", "4", "--horizon", "20", "--checkpoint-every", "1",
        "--no-progress"]


def _start(logdir: Path, backend: str) -> tuple[subprocess.Popen, Path]:
    workers = ["--workers", "2"] if backend != "local" else []
    log = logdir.with_suffix(".stderr")
    with log.open("w") as stderr:
        script = subprocess.Popen([sys.executable, *ARGS, "--iterations", "1000", "--logdir", str(logdir),
                                   "--backend", backend, *workers], cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=stderr, start_new_session=True,
                                  env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)})
    return script, log


def _interrupt(script: subprocess.Popen, until, what: str, limit_s: float = 120) -> tuple[int, float, dict]:
    """Wait (polling every 0.1 s) until `until()`, recording the script's descendants; SIGINT its process group; wait
    for it to exit. Returns `(exit status, seconds from the SIGINT to the exit, {descendant: its command line})`; the
    group is killed if it outlives `EXIT_S`."""
    parent, children = psutil.Process(script.pid), {}

    def record():
        for child in parent.children(recursive=True):
            try:
                children.setdefault(child, " ".join(child.cmdline()))
            except psutil.NoSuchProcess:
                pass

    try:
        deadline = time.monotonic() + limit_s
        while not until():
            assert script.poll() is None, f"the script exited ({script.returncode}) before {what}"
            assert time.monotonic() < deadline, f"no {what} within {limit_s} s"
            record()
            time.sleep(0.1)
        record()
        sent = time.monotonic()
        os.killpg(script.pid, signal.SIGINT)
        status = script.wait(timeout=EXIT_S)
        return status, time.monotonic() - sent, children
    finally:
        if script.poll() is None:
            os.killpg(script.pid, signal.SIGKILL)
            script.wait()


def _iteration(logdir: Path) -> int:
    """Iterations in the run's checkpoint (-1 before its first)."""
    try:
        return load_checkpoint(logdir / "enac")["iteration"]
    except (FileNotFoundError, ValueError):
        return -1


def _alive(process: psutil.Process) -> bool:
    try:
        return process.is_running() and process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _check_clean_stop(status: int, seconds: float, children: dict, log: Path, logdir: Path) -> int:
    """Exit 130 within EXIT_S, one line (no worker's traceback), no descendant left; returns the checkpoint's
    iteration, after a local --resume to one more iteration completed from it."""
    text = log.read_text()
    assert status == 130, text[-3000:]
    assert seconds < EXIT_S
    assert "Traceback" not in text, text[-3000:]
    assert text.splitlines()[-1] == (f"train/primitives.py: interrupted; the last checkpoint is "
                                     f"{logdir / 'enac' / 'checkpoint.pt'}, which --resume continues")
    time.sleep(0.5)  # the kernel reaps a terminated worker's zombie once its parent is gone
    assert not [command for child, command in children.items() if _alive(child)]
    done = _iteration(logdir)
    assert done >= 0 and not list((logdir / "enac").glob(".checkpoint.pt.*.tmp"))
    resumed = subprocess.run([sys.executable, *ARGS, "--iterations", str(done + 1), "--resume", str(logdir)],
                             cwd=ROOT, capture_output=True, text=True, timeout=120,
                             env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)})
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert load_checkpoint(logdir / "enac")["iteration"] == done + 1
    return done


@pytest.mark.parametrize("backend", ["local", "multiprocess"])
def test_ctrl_c_between_batches_stops_the_run_and_its_checkpoint_resumes(tmp_path, backend):
    """SIGINT once the first iteration's checkpoint is written. Before: status 1 and the main process's traceback
    (multiprocess: 3.9 s to exit; the workers, which TorchRL lets die of the interrupt, said nothing)."""
    logdir = tmp_path / "run"
    script, log = _start(logdir, backend)
    status, seconds, children = _interrupt(script, lambda: _iteration(logdir) >= 1, "first iteration")
    assert _check_clean_stop(status, seconds, children, log, logdir) >= 1


def _workers_started(script: subprocess.Popen) -> bool:
    commands = []
    for child in psutil.Process(script.pid).children():
        try:
            commands.append(" ".join(child.cmdline()))
        except psutil.NoSuchProcess:
            pass
    return sum("multiprocessing.spawn" in command for command in commands) == 2


def test_ctrl_c_while_the_workers_start_stops_the_run(tmp_path):
    """SIGINT while the two spawned workers import torch, TorchRL and MuJoCo (before any batch). Before: each
    worker died with a KeyboardInterrupt traceback of its own and the script hung at exit (killed here after 20 s:
    its half-built TorchRL collector's weight-sync queue waited forever for a feeder thread)."""
    logdir = tmp_path / "run"
    script, log = _start(logdir, "multiprocess")
    status, seconds, children = _interrupt(script, lambda: _workers_started(script), "worker processes")
    assert sum("multiprocessing.spawn" in command for command in children.values()) == 2
    assert _check_clean_stop(status, seconds, children, log, logdir) == 0
