"""Training scripts of mpskills: one CLI per experiment, sharing `common`, and `evaluate` for their results.

From a checkout the scripts run as files (`python train/tball.py`) and import as the package `train`; an install
ships them as the package `mpskills_train` with console scripts (`pyproject.toml`, `[project.scripts]`):
`mpskills-train-tball`, `mpskills-train-primitives`, `mpskills-train-osc`, `mpskills-train-ball-in-cup` and
`mpskills-evaluate` call the `*_cli` functions below. The modules import each other relatively, so they work under
either name.
"""

from importlib import import_module

__all__ = ["ball_in_cup_cli", "evaluate_cli", "osc_cli", "primitives_cli", "tball_cli"]


def _entry_point(script: str):
    """The console script of `<this package>.<script>`: its `main()` on `sys.argv`, exit status 0 (main returns
    its printed summary, which `sys.exit` would turn into status 1)."""

    def entry_point() -> None:
        import_module(f"{__name__}.{script}").main()

    entry_point.__name__ = entry_point.__qualname__ = f"{script}_cli"
    entry_point.__doc__ = f"The console script of train/{script}.py."
    return entry_point


tball_cli, primitives_cli, osc_cli, ball_in_cup_cli, evaluate_cli = map(
    _entry_point, ("tball", "primitives", "osc", "ball_in_cup", "evaluate"))
