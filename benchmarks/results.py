"""Result files of the benchmarks and experiments: one JSON per script in ``benchmarks/results/<name>.json``.

Every result carries its provenance so that a figure in the docs can be traced back and re-run:
``command`` (the argv that produced it), ``date`` (UTC, ISO 8601), ``machine`` (CPU model, cores, memory,
load average at start and end, torch threads, CUDA device if any), ``versions`` (Python, torch,
mujoco, torchrl, tensordict, numpy and the peers that are installed) and ``code`` (the mpskills commit at the
start of the measurement; ``code_end`` as well when the checkout changed before the file was written). The
file is written atomically (temporary file, then rename). ``benchmarks/report.py`` reads these files to build the docs' tables.

Use::

    from benchmarks.results import machine_info, write_result
    start = machine_info()              # before the timing: records the load at the start
    ...
    write_result("dmp", figures, start=start)
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"

_PACKAGES = (
    "torch", "mujoco", "torchrl", "tensordict", "numpy", "pytorch-kinematics",
    "movement-primitives", "mp-pytorch", "pydmps", "cma", "ray",
)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def versions() -> dict[str, str]:
    """Versions of Python and of the packages that are installed (peers included), by distribution name."""
    found = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return found


def machine_info() -> dict:
    """The machine as a benchmark sees it now: CPU, cores, memory, 1-minute load, torch threads, CUDA device, and
    the mpskills checkout (``code``, see ``code_version``)."""
    import torch

    info = {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "memory_gib": _memory_gib(),
        "load_1min": round(os.getloadavg()[0], 2),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
    }
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name()
    info["code"] = code_version()
    return info


def code_version() -> dict:
    """The mpskills checkout a result was measured with: ``{"commit": sha, "modified": bool}``; ``{}`` outside git.

    ``modified`` is true when tracked files differed from that commit (uncommitted changes were measured).
    """
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return {}
    return {"commit": commit.stdout.strip(), "modified": bool(status.stdout.strip())}


def write_result(name: str, figures: dict, *, start: dict | None = None, directory: Path | str | None = None) -> Path:
    """Write ``figures`` with its provenance to ``<directory>/<name>.json`` (atomically) and return the path.

    ``start`` is ``machine_info()`` taken before the measurement (its load is kept as ``load_1min_start``, its
    checkout as ``code``: the code that was measured); the machine is read again at the end, and its checkout is
    kept as ``code_end`` if it differs (a shared working tree committed to during a long run). Without ``start``,
    ``code`` is the checkout at the end. ``figures`` must be JSON-serialisable.
    """
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"name must be a plain file stem, got {name!r}")
    end = machine_info()
    code_end = end.pop("code")
    code = code_end if start is None or "code" not in start else start["code"]
    machine = dict(end, load_1min_end=end.pop("load_1min"))
    machine.pop("load_1min", None)
    if start is not None:
        machine["load_1min_start"] = start["load_1min"]
    record = {
        "name": name,
        "command": " ".join([Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python", *sys.argv[1:]]),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine,
        "versions": versions(),
        "code": code,
        **({"code_end": code_end} if code_end != code else {}),
        "results": figures,
    }
    directory = Path(directory) if directory is not None else RESULTS_DIR
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=False, default=float) + "\n")
    os.replace(tmp, path)
    return path


def read_result(name: str, directory: Path | str | None = None) -> dict:
    """The record written by ``write_result(name, ...)``; FileNotFoundError naming the file if there is none."""
    path = (Path(directory) if directory is not None else RESULTS_DIR) / f"{name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"no result file {path}: run the script that writes it (its --json option)")
    return json.loads(path.read_text())
