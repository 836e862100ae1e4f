"""Execute every notebook in notebooks/ top to bottom with nbclient, one test per notebook.

Each notebook runs in a fresh kernel of the interpreter running the tests, with the notebooks folder as its
working directory, `MUJOCO_GL=osmesa` (offscreen rendering without a display) and `MPLBACKEND=Agg`. A
notebook's time budget is `metadata["mpskills"]["timeout"]` in seconds (default 120): every cell gets that
limit, and the whole notebook must finish within it too.
"""

import os
import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
DEFAULT_TIMEOUT_S = 120


def _budget(notebook) -> float:
    return float(notebook.metadata.get("mpskills", {}).get("timeout", DEFAULT_TIMEOUT_S))


def _execute(notebook, monkeypatch) -> float:
    """Run a notebook in place (outputs are written into it); returns the wall time in seconds."""
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(NOTEBOOKS.parent), os.environ.get("PYTHONPATH", "")]))
    client = nbclient.NotebookClient(notebook, timeout=_budget(notebook), kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    start = time.perf_counter()
    client.execute()
    return time.perf_counter() - start


@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_runs(path, monkeypatch):
    notebook = nbformat.read(path, as_version=4)
    elapsed = _execute(notebook, monkeypatch)
    assert elapsed <= _budget(notebook), f"{path.name}: ran {elapsed:.1f} s, budget {_budget(notebook):.0f} s"


def test_harness_kernel_uses_this_interpreter_and_offscreen_gl(monkeypatch):
    notebook = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "import os, sys; print(sys.executable); print(os.environ['MUJOCO_GL']); print(os.getcwd())")])
    notebook.metadata["mpskills"] = {"timeout": 60}
    _execute(notebook, monkeypatch)
    executable, gl, cwd = notebook.cells[0].outputs[0]["text"].split()
    assert Path(executable).resolve() == Path(sys.executable).resolve()
    assert gl == "osmesa" and Path(cwd) == NOTEBOOKS
    failing = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("raise ValueError('boom')")])
    with pytest.raises(nbclient.exceptions.CellExecutionError, match="boom"):
        _execute(failing, monkeypatch)
