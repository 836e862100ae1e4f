"""Shared machinery of the training scripts: CLI, run directory, TensorBoard, atomic checkpoints, resume.

A script builds its parser with `make_parser`, creates its modules and `torch.Generator`s from
`args.seed`, and hands everything with state to a `Run`:

    # at the top of train/<experiment>.py, so that `python train/<experiment>.py` imports it as `train` (PEP 366);
    # installed, the scripts are the package `mpskills_train`, hence the relative imports
    if __package__ in (None, ""):
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        __package__ = "train"
    from .common import Run, add_collector_arguments, make_parser, seed_everything

    parser = make_parser("exp", __doc__, episodes=500)
    add_collector_arguments(parser)                   # --backend --workers --ray-address
    args = parser.parse_args(argv)
    seed_everything(args.seed)                        # before building any module
    run = Run(args, "exp", stateful={"search": search, "learner": learner}, config={"algo": args.algo},
              episodes_per_iteration=args.batch)      # TensorBoard's x-axis: learning episodes
    run.log_baseline({"eval/return": ...})            # the imitation, at step 0
    with run.collector(env_fn, policy, iterations) as batches:   # [B, T] episodes, any backend
        for iteration, episodes in zip(run.iterations(iterations), batches):
            stats = learner.update(episodes)          # one learning update
            run.record(iteration, {"return/mean": ..., ...})   # TensorBoard + history + checkpoint
            run.logger.log_histograms(policy.named_parameters(), run.step(iteration))
    run.finish({"success_rate": ..., "episodes": ...})   # JSON line with --json; config + figures to HParams

Checkpoints (`<logdir>/checkpoint.pt`) hold plain tensors, dicts, lists and numbers only, so they load
with `torch.load(weights_only=True)`: the `state_dict()` of every stateful object, the global torch /
numpy / python RNG states and each named `torch.Generator`'s state, the number of completed iterations
and the logged history. They are written to a temporary file in the same directory, fsynced and
`os.replace`d over the previous one, so a run killed at any moment leaves the last complete checkpoint.
The first one is written before the first iteration, one every `--checkpoint-every` iterations, and the
final one by `Run.finish`, after the last evaluation, holding the run's summary too: a run killed at
any point (during a checkpoint write, the last evaluation, the final video) loses at most one
checkpoint interval. `--resume PATH` (a checkpoint file or a run directory) restores all of it and
logs into the same directory; TensorBoard events the interrupted run wrote after its last checkpoint
are purged, so the resumed curve is the uninterrupted one. A collector continues the episode numbering
of the interrupted run (batch `start` of the run), so a resumed run draws the episodes it would have.

TensorBoard: the step of every event is the number of learning episodes (`episodes_per_iteration`
per iteration; `osc.py`'s one-step samples), step 0 the policy before learning (`Run.log_baseline`);
the full configuration (the parsed flags and the run's settings) is a markdown table in the Text tab
at step 0 and, with the final figures, in the HParams tab (`Run.finish`). Resuming a finished run reports its saved
summary unchanged (nothing is re-run); a larger `--iterations`/`--episodes` extends it.

Run directories: by default a new `runs/<experiment>/<timestamp>` (`-2`, `-3`, ... when that exists,
claimed by an exclusive `mkdir`, so two runs started in the same second never share one). An existing,
non-empty `--logdir` is refused (an argparse error) unless `--resume` continues it or `--overwrite`
replaces it; the first checkpoint is created exclusively, so two runs racing for one directory cannot
both write it. CLI values are checked by the parser (`positive_int`, `positive_float`, `--episodes` a
multiple of a script's `--batch`), so a bad flag is an argparse error naming it; a flag that a setting
does not use is refused too (`make_parser` offers `--episodes`, `--video-every`, `--device` only to the
scripts that use them, `conditional_flags` for flags of one setting).

Collection (`add_collector_arguments`, `Run.collector`): `--backend local|multiprocess|ray` (default
local: one batched env in this process), `--workers N` (processes or Ray actors, default 2; refused with
local) and `--ray-address ADDR` (an existing Ray cluster; only with ray; default a new local one). Every
learning batch comes from `mpskills.collect.make_collector`, whose episodes depend only on the seed and
their global number, so the backend and the number of workers do not change a run.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import random
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

import mpskills  # noqa: F401  (first: selects MuJoCo's offscreen GL on a headless machine; torchrl.envs imports mujoco)
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from mpskills.collect import BACKENDS, make_collector
from mpskills.logging import TensorBoardLogger, render_frames

__all__ = [
    "AttributeState", "CHECKPOINT_NAME", "Run", "RunParser", "SKILL_NAME", "SUMMARY_NAME", "add_collector_arguments",
    "capture_rng", "claim_logdir", "conditional_flags", "envs_per_worker", "evaluate", "evaluate_protocol",
    "evaluate_return",
    "episode_frames", "evaluate_via_point", "learner_state",
    "load_checkpoint", "make_parser", "new_run_directory", "positive_float", "positive_int", "print_summary",
    "restore_rng", "RunError", "save_checkpoint", "seed_everything", "torch_threads", "usage_errors",
]

CHECKPOINT_NAME = "checkpoint.pt"
SUMMARY_NAME = "summary.json"
SKILL_NAME = "skill.pt"
_FORMAT = "mpskills-checkpoint-v1"
# the collector's shutdown after a Ctrl-C: its workers' batch is dropped, and their interpreters' exit (torch,
# MuJoCo: 3 s each on a loaded 2-core machine) is not waited for past this (TorchRL terminates them after 80 % of it)
_INTERRUPTED_SHUTDOWN_S = 1.0


class RunParser(argparse.ArgumentParser):
    """The parser of a training script: after parsing, checks what no single flag's type can.

    - `--resume` must name a checkpoint, not be combined with `--overwrite`, and `--logdir` (if given)
      must be the resumed run's directory;
    - a new run's `--logdir` must not hold files unless `--overwrite` (which only replaces a directory
      that holds a run: a checkpoint, a summary or TensorBoard events; in its folders too where `nested_runs`,
      a comparison's one run per method, so that `--logdir runs/tball --overwrite` cannot delete every run there);
    - a script with `--batch` episodes per iteration: `--episodes` (when it sets the number of
      iterations) must be a positive multiple of `--batch`, so the run does exactly that budget;
    - collection (`add_collector_arguments`): `--workers` only with a multiprocess or ray backend (default
      2 there) and dividing `--batch`, `--ray-address` only with ray;
    - then the script's own checks (`add_check`), e.g. `conditional_flags`.

    A script whose iteration is not `--batch` episodes sets `per_iteration = (label, episodes(args))`, e.g.
    `("--batch x --starts =", lambda args: args.batch * args.starts)`: the budget and the workers are checked
    against it.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._checks: list[Callable[[RunParser, argparse.Namespace], None]] = []
        self.per_iteration: tuple[str, Callable[[argparse.Namespace], int | None]] = (
            "--batch", lambda args: getattr(args, "batch", None))
        self.nested_runs = False  # True: a run directory holds one run per method in its folders (a comparison)

    def _episodes_per_iteration(self, args: argparse.Namespace) -> tuple[str, int | None]:
        label, episodes = self.per_iteration
        return label, episodes(args)

    def add_check(self, check: Callable[["RunParser", argparse.Namespace], None]) -> None:
        """Run `check(parser, args)` after parsing (it calls `parser.error` or completes `args`)."""
        self._checks.append(check)

    def parse_args(self, args=None, namespace=None):
        namespace = super().parse_args(args, namespace)
        self._check_run_directory(namespace)
        self._check_budget(namespace)
        self._check_collector(namespace)
        for check in self._checks:
            check(self, namespace)
        return namespace

    def _check_collector(self, args: argparse.Namespace) -> None:
        if not hasattr(args, "backend"):
            return
        if args.backend == "local":
            if args.workers is not None:
                self.error("argument --workers: --backend local collects in this process; workers need "
                           "--backend multiprocess or ray")
        elif args.workers is None:
            args.workers = 2
        if args.ray_address is not None and args.backend != "ray":
            self.error(f"argument --ray-address: a Ray cluster's address needs --backend ray (got {args.backend})")
        label, batch = self._episodes_per_iteration(args)
        if args.workers is not None and isinstance(batch, int) and batch % args.workers:
            self.error(f"argument --workers: {label} {batch} episodes do not split evenly over {args.workers} workers")

    def _check_run_directory(self, args: argparse.Namespace) -> None:
        if args.resume is not None:
            if args.overwrite:
                self.error("argument --overwrite: not allowed with --resume (which continues the run)")
            run_directory = _run_directory(args.resume)
            if not (args.resume.is_file() or _holds_run(args.resume, CHECKPOINT_NAME, nested=self.nested_runs)):
                self.error(f"argument --resume: no checkpoint file at {args.resume}")
            if args.logdir is not None and args.logdir.resolve() != run_directory.resolve():
                self.error(f"argument --logdir: a resumed run logs into its own directory {run_directory}; "
                           f"got {args.logdir} (omit --logdir)")
        elif args.logdir is not None:
            problem = _logdir_problem(args.logdir, args.overwrite, self.nested_runs)
            if problem is not None:
                self.error(f"argument {problem}")

    def _check_budget(self, args: argparse.Namespace) -> None:
        (label, batch), episodes = self._episodes_per_iteration(args), getattr(args, "episodes", None)
        if args.iterations is not None or episodes is None or not isinstance(batch, int) or batch < 1:
            return
        if args.episodes % batch:
            below, above = batch * (args.episodes // batch), batch * (args.episodes // batch + 1)
            self.error(f"argument --episodes: {args.episodes} is not a multiple of {label} {batch} (episodes per "
                       f"iteration); use e.g. --episodes {f'{below} or {above}' if below else above}")


# the console script of each training script in an install (pyproject.toml's [project.scripts])
CONSOLE_SCRIPTS = {"tball": "mpskills-train-tball", "primitives": "mpskills-train-primitives",
                   "osc": "mpskills-train-osc", "ball_in_cup": "mpskills-train-ball-in-cup",
                   "evaluate": "mpskills-evaluate"}


def script_name(script: str) -> str:
    """The name a user runs `script` by, for its usage line and errors: `train/<script>.py` from a checkout, its
    console script (`CONSOLE_SCRIPTS`) where the scripts are the installed package `mpskills_train`."""
    if (__package__ or "").partition(".")[0] == "mpskills_train" and script in CONSOLE_SCRIPTS:
        return CONSOLE_SCRIPTS[script]
    return f"train/{script}.py"


def make_parser(experiment: str, description: str | None, *, iterations: int | None = None,
                episodes: int | None = None, video: bool = True, device: bool = True) -> RunParser:
    """The common CLI: `--seed --device --logdir --iterations --episodes --resume --overwrite --json` and friends.

    Only what the script uses is offered: `--episodes` with an episode budget (`episodes`, the default
    budget), `--video-every` if it renders videos (`video`), `--device` if it honours one (`device`).
    """
    parser = RunParser(prog=script_name(experiment), description=description,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=_seed, default=0,
                        help="seed of every random number generator, in [0, 2**32) (default 0)")
    if device:
        parser.add_argument("--device", type=_device, default=torch.device("cpu"),
                            help="torch device of the policy, the learner and the episodes' TensorDicts, e.g. cpu "
                                 "or cuda:0 (default cpu; the physics runs on CPU)")
    parser.add_argument("--logdir", type=Path, default=None,
                        help=f"TensorBoard/checkpoint directory of a new run, refused if it holds files "
                             f"(default: a new runs/{experiment}/<timestamp>; with --resume, the checkpoint's)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the run in an existing --logdir (its files are deleted)")
    parser.add_argument("--iterations", type=positive_int, default=iterations,
                        help=f"number of learning iterations (default {iterations})")
    if episodes is not None:
        parser.add_argument("--episodes", type=positive_int, default=episodes,
                            help=f"total budget of learning episodes (default {episodes}; --iterations overrides it)")
    parser.add_argument("--resume", type=Path, default=None, metavar="PATH",
                        help="continue the run saved in PATH (a checkpoint file or a run directory); a finished "
                             "run reports its saved summary")
    parser.add_argument("--checkpoint-every", type=positive_int, default=5, metavar="N",
                        help="save a checkpoint every N iterations and at the end (default 5)")
    if video:
        parser.add_argument("--video-every", type=_video_every, default=0, metavar="N",
                            help="render a video of the deterministic policy every N iterations (0: at the end "
                                 "only, -1: never; default 0)")
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch intra-op threads (default 1: per-step tensors are small, and extra threads "
                             "cost more than they give, badly so on a shared machine)")
    parser.add_argument("--json", action="store_true", help="end with one JSON line of the final figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def add_collector_arguments(parser: argparse.ArgumentParser) -> None:
    """`--backend`, `--workers`, `--ray-address`: where the learning episodes are collected (`Run.collector`).

    Checked by `RunParser`: `--workers` (default 2) needs a multiprocess or ray backend and must divide
    `--batch`; `--ray-address` needs ray.
    """
    group = parser.add_argument_group("collection (mpskills.collect.make_collector; the result does not depend on it)")
    group.add_argument("--backend", choices=BACKENDS, default="local",
                       help="local: one batched env in this process; multiprocess: --workers processes; ray: "
                            "--workers Ray actors (default local)")
    group.add_argument("--workers", type=positive_int, default=None, metavar="N",
                       help="processes or Ray actors, each simulating --batch / N episodes (default 2; not with "
                            "--backend local)")
    group.add_argument("--ray-address", default=None, metavar="ADDR",
                       help="address of an existing Ray cluster, e.g. 10.0.0.1:6379 or auto (default: start a "
                            "local one; only with --backend ray)")


def envs_per_worker(args: argparse.Namespace) -> int:
    """Simulations in the env of each collector worker: `--batch / --workers` (all of `--batch` with local)."""
    return args.batch // (args.workers or 1)


def conditional_flags(parser: argparse.ArgumentParser, args: argparse.Namespace, defaults: Mapping[str, object],
                      applies: bool, reason: str) -> None:
    """Flags (parsed with default None) that only one setting uses: if not `applies`, an argparse error naming
    the first one given (`reason` says which setting uses them); else their `defaults` where not given."""
    for name, default in defaults.items():
        if not applies and getattr(args, name) is not None:
            parser.error(f"argument --{name.replace('_', '-')}: {reason}")
        if applies and getattr(args, name) is None:
            setattr(args, name, default)


def _device(text: str) -> torch.device:
    try:
        device = torch.device(text)
    except RuntimeError as error:
        raise argparse.ArgumentTypeError(f"not a torch device: {text!r} ({error})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"{text!r}: CUDA is not available on this machine")
    if device.type == "meta":
        raise argparse.ArgumentTypeError(f"{text!r}: meta tensors hold no values to train with")
    try:
        torch.empty(1, device=device)
    except (RuntimeError, AssertionError) as error:  # e.g. mps or xpu on a machine without one, cuda:7 of 1 GPU
        reason = (str(error).strip() or type(error).__name__).splitlines()[0].split(". ")[0]  # torch's first sentence
        raise argparse.ArgumentTypeError(f"{text!r}: not usable on this machine ({reason})") from None
    return device


def _integer(text: str, low: int, expected: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (else an argparse error naming the flag)."""
    return _integer(text, 1, "a positive integer")


def _seed(text: str) -> int:
    """argparse type: a seed of every generator `seed_everything` seeds, numpy's legacy one included: [0, 2**32)."""
    value = _integer(text, 0, "an integer in [0, 2**32)")
    if value >= 2**32:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2**32) (numpy's seed range), got {text}")
    return value


def _video_every(text: str) -> int:
    return _integer(text, -1, "an integer >= -1 (-1: never, 0: at the end only)")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (else an argparse error naming the flag)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}") from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


# ------------------------------------------------------------------------------------------ evaluation

def _deterministic_episodes(env, policy):
    """The deterministic policy (the search mean, no exploration) on one batch of the env's episodes `[N, T]`."""
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return env.rollout(env.horizon, policy, break_when_any_done=False)


def evaluate(env, policy, metric: str) -> dict:
    """The deterministic policy on the env's `num_envs` starts: `success_rate`, the mean final `metric`, `episodes`.

    The task's `"success"` and `metric` observations `[N, 1]` are read at the last step of the episodes. The success
    rate is the count of successes over `N` in float64, so that e.g. 45 of 50 is 0.9 and passes a `>= 0.9` test (in
    float32 it is 0.89999998).
    """
    episodes = _deterministic_episodes(env, policy)
    last = episodes["next"][:, -1]
    return {"success_rate": last["success"].double().mean().item(), metric: last[metric].mean().item(),
            "episodes": episodes}


def evaluate_via_point(env, policy) -> dict:
    """Return and via-point / goal errors (m) of the deterministic policy's first episode (the via-point task has
    no start noise), and the `episodes`."""
    episodes = _deterministic_episodes(env, policy)
    ee = episodes["next", "ee_pos"][0]
    return {"return": episodes["next", "reward"][0].sum().item(),
            "via_error": (ee[env.via_step - 1] - env.via_point.to(ee)).norm().item(),
            "goal_error": (ee[-1] - env.goal.to(ee)).norm().item(), "episodes": episodes}


def evaluate_return(env, policy) -> dict:
    """The deterministic policy on the env's `num_envs` starts: the mean `return` (summed reward), the `success_rate`
    where the task observes `"success"` (at the last step, as `evaluate`), and the `episodes`."""
    episodes = _deterministic_episodes(env, policy)
    result = {"return": episodes["next", "reward"].sum((-2, -1)).mean().item(), "episodes": episodes}
    if "success" in episodes["next"].keys():
        result["success_rate"] = episodes["next", "success"][:, -1].double().mean().item()
    return result


def episode_frames(env, episode):
    """Offscreen frames of one episode `[T]` (`render_frames`: None without OpenGL), 320 x 240, every 2nd step: the
    whole scene (the task's `scene_qpos(q, ball_pos)` where it has one, robot and ball; else the robot's joints)
    from its camera "side" where the scene has one."""
    if hasattr(env, "scene_qpos"):
        qpos = env.scene_qpos(episode["q"], episode["ball_pos"])
    elif env.model.nq == env.n_dofs:
        qpos = episode["q"]
    else:
        raise ValueError(f"env: a scene with {env.model.nq} generalised positions besides the robot's {env.n_dofs} "
                         f"needs a scene_qpos(q, ...) to be rendered")
    camera = "side" if "side" in [env.model.camera(i).name for i in range(env.model.ncam)] else None
    return render_frames(env.model, qpos, width=320, height=240, camera=camera, every=2)


def evaluate_protocol(protocol: Mapping, env, policy) -> dict:
    """The figures of an evaluation protocol (what `Run.save_skill` stores as the skill's `metadata["evaluation"]`):
    `{"protocol": "final_step" (evaluate, with "metric") | "via_point" (evaluate_via_point) | "return"
    (evaluate_return), "figures": names}`;
    returns those figures and the `episodes`. `names` lists the evaluation's own keys, or maps each figure's name in
    the run's summary to the key it is (`{"catch_reward": "catch"}`: the summary's name for the metric `"catch"`),
    so that the figures come back under the summary's names. `env` is the protocol's task env with `"episodes"`
    simulations; it is seeded with the protocol's `"seed"` first, so every evaluation runs the same episodes."""
    env.set_seed(protocol["seed"])
    if protocol["protocol"] == "final_step":
        result = evaluate(env, policy, protocol["metric"])
    elif protocol["protocol"] == "via_point":
        result = evaluate_via_point(env, policy)
    elif protocol["protocol"] == "return":
        result = evaluate_return(env, policy)
    else:
        raise ValueError(f"protocol: expected 'final_step', 'via_point' or 'return', got {protocol['protocol']!r}")
    names = protocol["figures"]
    names = names if isinstance(names, Mapping) else {name: name for name in names}
    return {**{figure: result[key] for figure, key in names.items()}, "episodes": result["episodes"]}


# ----------------------------------------------------------------------------------------------- RNG

@contextmanager
def torch_threads(n: int):
    """Run the block with `n` torch intra-op threads, then restore the previous number."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def seed_everything(seed: int) -> None:
    """Seed the torch, numpy and python global RNGs; call it before building any module."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def capture_rng(generators: Mapping[str, torch.Generator] | None = None) -> dict:
    """The states of the torch, numpy and python global RNGs and of each named `torch.Generator`."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": version, "internal": list(internal), "gauss_next": gauss_next},
        "generators": {name: g.get_state() for name, g in (generators or {}).items()},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: Mapping, generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Inverse of `capture_rng`; every generator named now must have been captured."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32), numpy_state["pos"],
                         numpy_state["has_gauss"], numpy_state["cached_gaussian"]))
    python_state = state["python"]
    random.setstate((python_state["version"], tuple(python_state["internal"]), python_state["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    for name, generator in (generators or {}).items():
        if name not in state["generators"]:
            raise ValueError(f"generators: the checkpoint has no state for generator {name!r} "
                             f"(it has {sorted(state['generators'])})")
        generator.set_state(state["generators"][name])


# ----------------------------------------------------------------------------------------- checkpoints

def _write_atomic(path: Path, write: Callable, *, exclusive: bool = False) -> None:
    """`write(file)` into a temporary file beside `path`, fsync, then rename it to `path` (and fsync the directory).

    `exclusive`: `path` must not exist yet (FileExistsError otherwise; linked, not replaced).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        if exclusive:
            os.link(tmp, path)
            os.unlink(tmp)
        else:
            os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def save_checkpoint(path: str | os.PathLike, state: Mapping, *, exclusive: bool = False) -> None:
    """Write `state` to `path` atomically: a temporary file in the same directory, fsync, `os.replace`.

    `exclusive`: create `path`, raising FileExistsError if it exists (a new run claiming its directory).
    """
    _write_atomic(Path(path), lambda file: torch.save({"format": _FORMAT, **state}, file), exclusive=exclusive)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict:
    """Load a checkpoint written by `save_checkpoint` with `torch.load(weights_only=True)`.

    `path` may be the file or the run directory holding `checkpoint.pt`. A missing file raises
    FileNotFoundError; a truncated, corrupted or foreign file raises ValueError naming the path.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no checkpoint file at {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        raise ValueError(f"checkpoint: {path} is corrupted or not a torch checkpoint "
                         f"({type(error).__name__}: {error})") from None
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise ValueError(f"checkpoint: {path} is not an mpskills training checkpoint (format {_FORMAT} expected)")
    return state


# ------------------------------------------------------------------------------------- run directories

def new_run_directory(experiment: str, root: str | os.PathLike = "runs") -> Path:
    """Create and return a new, empty `root/<experiment>/<timestamp>` (`-2`, `-3`, ... appended while taken).

    The directory is claimed with an exclusive `mkdir`, so concurrent runs always get different ones.
    """
    base = Path(root) / experiment / datetime.now().strftime("%Y%m%d-%H%M%S")
    base.parent.mkdir(parents=True, exist_ok=True)
    candidate, suffix = base, 1
    while True:
        try:
            candidate.mkdir()
            return candidate
        except FileExistsError:
            suffix += 1
            candidate = base.with_name(f"{base.name}-{suffix}")


def _holds_run(directory: Path, *names: str, nested: bool = False) -> bool:
    """Whether `directory` (or, if `nested`, a directory right below it: a comparison's one run per method) holds a
    run's file: one of `names` (default: checkpoint, summary, TensorBoard events)."""
    if not directory.is_dir():
        return False
    patterns = names or (CHECKPOINT_NAME, SUMMARY_NAME, "events.out.tfevents.*")
    folders = [directory, *(child for child in directory.iterdir() if child.is_dir() and nested)]
    return any(any(folder.glob(pattern)) for folder in folders for pattern in patterns)


def _logdir_problem(logdir: Path, overwrite: bool, nested: bool = False) -> str | None:
    """Why `logdir` cannot take a new run (`"--flag: reason"`), or None."""
    if logdir.exists() and not logdir.is_dir():
        return f"--logdir: {logdir} is a file, not a directory"
    if not logdir.exists() or not any(logdir.iterdir()):
        return None
    if not overwrite:
        return (f"--logdir: {logdir} is not empty; continue its run with --resume {logdir}, replace it with "
                f"--overwrite, or choose another directory")
    if not _holds_run(logdir, nested=nested):  # e.g. runs/<experiment>, whose runs lie in folders below it
        return (f"--overwrite: {logdir} holds no run of its own ({CHECKPOINT_NAME}, {SUMMARY_NAME} or TensorBoard "
                f"events); refusing to delete its files")
    return None


def claim_logdir(logdir: str | os.PathLike | None, experiment: str, *, overwrite: bool = False,
                 nested: bool = False) -> Path:
    """The directory of a new run: `logdir`, created if missing, or `new_run_directory(experiment)` if None.

    A `logdir` that holds files raises ValueError (naming --logdir) unless `overwrite`, which deletes
    them first, and only if it holds a run (`nested`: or its folders do, a comparison's; see `RunParser`).
    """
    if logdir is None:
        return new_run_directory(experiment)
    logdir = Path(logdir)
    problem = _logdir_problem(logdir, overwrite, nested)
    if problem is not None:
        raise ValueError(problem)
    if overwrite and logdir.is_dir():
        shutil.rmtree(logdir)
    logdir.mkdir(parents=True, exist_ok=True)
    return logdir


# ------------------------------------------------------------------------------------------------ run

class AttributeState:
    """`state_dict()`/`load_state_dict()` over named tensor attributes of an object without them.

    For learners that keep tensors between updates (e.g. PoWER's `kept_theta`, `kept_return`), so a
    `Run` checkpoints them too.
    """

    def __init__(self, obj: object, names: tuple[str, ...]):
        self.obj, self.names = obj, tuple(names)

    def state_dict(self) -> dict:
        return {name: getattr(self.obj, name) for name in self.names}

    def load_state_dict(self, state: Mapping) -> None:
        for name in self.names:
            setattr(self.obj, name, state[name])


def learner_state(learner: object) -> dict:
    """What of `learner` a checkpoint must hold: `{"learner": ...}` if it has state, else `{}`."""
    if hasattr(learner, "state_dict"):
        return {"learner": learner}
    kept = tuple(name for name in ("kept_theta", "kept_return") if isinstance(getattr(learner, name, None), torch.Tensor))
    return {"learner": AttributeState(learner, kept)} if kept else {}


class RunError(ValueError):
    """A run cannot start as asked: a `--resume` of another script's run, of other settings, of a checkpoint without
    the state this script needs, or of an unfinished run to no more iterations; a `--logdir` another run claimed
    meanwhile. The scripts report it as an argparse error (`usage_errors`)."""


@contextmanager
def usage_errors(parser: argparse.ArgumentParser) -> Iterator[None]:
    """Report a `RunError` raised in the block as `parser`'s error: the usage, the message, exit status 2; and a
    KeyboardInterrupt (Ctrl-C) as one line on stderr, `<prog>: interrupted` and what the interrupt says
    (`Run.collector`'s: where the last checkpoint is), exit status 130, the shell's for an interrupted command."""
    try:
        yield
    except RunError as error:
        parser.error(str(error))
    except KeyboardInterrupt as interrupt:
        print(f"{parser.prog}: interrupted" + (f"; {interrupt}" if str(interrupt) else ""), file=sys.stderr)
        raise SystemExit(130) from None


class Run:
    """One training run: log directory, TensorBoard logger, history, checkpoints, progress bar, resume.

    `stateful` maps names to objects with `state_dict()`/`load_state_dict()` (policies, search
    distributions, learners, optimisers); `generators` maps names to the `torch.Generator`s the script
    samples from; `config` (plain values) must match on resume, so a run is never continued with other
    settings. After construction, `run.start` is the first iteration still to do and `run.history`
    the logged curves (`tag -> list of floats`, one entry per completed iteration). `run.finished` is
    the saved summary of a resumed run that had already finished (None otherwise): unless more
    iterations are asked for, `finish` reports it unchanged. TensorBoard's step after iteration `i` is
    `run.step(i) = (i + 1) * episodes_per_iteration` (learning episodes so far).
    """

    def __init__(self, args: argparse.Namespace, experiment: str, *, stateful: Mapping[str, object],
                 generators: Mapping[str, torch.Generator] | None = None, config: Mapping | None = None,
                 episodes_per_iteration: int = 1):
        self.args = args
        self.experiment = experiment
        self.episodes_per_iteration = int(episodes_per_iteration)
        self.stateful = dict(stateful)
        self.generators = dict(generators or {})
        self.config = {"experiment": experiment, "seed": args.seed, **(config or {})}
        self.history: dict[str, list[float]] = {}
        self.start = 0
        self.completed = 0
        self.wall_s = 0.0
        self.finished: dict | None = None
        self._final_state = None
        self._progress = None
        self._postfix = None
        self._total = None
        for name, obj in self.stateful.items():
            if not (hasattr(obj, "state_dict") and hasattr(obj, "load_state_dict")):
                raise ValueError(f"stateful[{name!r}]: expected an object with state_dict()/load_state_dict(), "
                                 f"got {type(obj).__name__}")
        self._clock = time.perf_counter()
        if args.resume is not None:
            checkpoint = load_checkpoint(args.resume)
            self.logdir = _run_directory(args.resume)
            self._restore(checkpoint)
            for stale in self.logdir.glob(f".{CHECKPOINT_NAME}.*.tmp"):  # left by a kill during a checkpoint write
                stale.unlink()
        else:
            self.logdir = claim_logdir(args.logdir, experiment, overwrite=args.overwrite)
        self.checkpoint_path = self.logdir / CHECKPOINT_NAME
        if args.resume is None:
            try:
                save_checkpoint(self.checkpoint_path, self.state(0), exclusive=True)
            except FileExistsError:
                raise RunError(f"argument --logdir: {self.logdir} was just claimed by another run") from None
        # a resumed run drops what the interrupted one logged after its checkpoint (all of it from step 0 on, if
        # that checkpoint is the first: then the configuration and the baseline are logged again)
        purge = (self.start * self.episodes_per_iteration + 1 if self.start else 0) if args.resume is not None else None
        self.logger = TensorBoardLogger(self.logdir, purge_step=purge)
        self.hparams = {**self.config, **{name: value for name, value in vars(args).items() if name not in self.config}}
        if self.start == 0:
            self.logger.log_config(self.hparams)

    def _restore(self, checkpoint: Mapping) -> None:
        saved = checkpoint["config"]
        if saved.get("experiment") != self.experiment:  # another script's run: its settings are not older, but others
            raise RunError(f"argument --resume: the checkpoint is a run of {saved.get('experiment')!r}, not of "
                           f"{self.experiment!r}")
        if saved != self.config:
            changed = sorted(k for k in set(saved) | set(self.config) if saved.get(k) != self.config.get(k))
            predates = sorted(set(self.config) - set(saved))
            older = f"; it predates the settings {predates} (an older mpskills wrote it)" if predates else ""
            raise RunError(f"argument --resume: the checkpoint was made with other settings ({', '.join(changed)}: "
                           f"{ {k: saved.get(k) for k in changed} } vs now { {k: self.config.get(k) for k in changed} })"
                           + older)
        missing = sorted(set(self.stateful) - set(checkpoint["state"]))
        if missing:
            raise RunError(f"argument --resume: the checkpoint has no state for {missing}")
        for name, obj in self.stateful.items():
            try:
                obj.load_state_dict(checkpoint["state"][name])
            except KeyError as error:
                raise RunError(f"argument --resume: the checkpoint's state of {name!r} lacks the entry {error} "
                               f"(an older mpskills wrote it, or another {name})") from None
        restore_rng(checkpoint["rng"], self.generators)
        self.start = self.completed = int(checkpoint["iteration"])
        self.history = {tag: list(values) for tag, values in checkpoint["history"].items()}
        self.wall_s = float(checkpoint["wall_s"])
        self.finished = checkpoint.get("summary")

    def state(self, iteration: int) -> dict:
        """Everything a checkpoint holds after `iteration` completed iterations."""
        return {
            "config": self.config,
            "iteration": iteration,
            "state": {name: obj.state_dict() for name, obj in self.stateful.items()},
            "rng": capture_rng(self.generators),
            "history": self.history,
            "wall_s": self.elapsed(),
        }

    def step(self, iteration: int) -> int:
        """TensorBoard's step after `iteration`: the learning episodes done by then."""
        return (iteration + 1) * self.episodes_per_iteration

    def log_baseline(self, scalars: Mapping[str, float]) -> None:
        """Log the figures of the policy before learning (the imitation) at step 0, once per run (not on a resume
        past the first checkpoint: those events are kept)."""
        if self.start == 0:
            self.logger.log_scalars({tag: float(value) for tag, value in scalars.items()}, 0)

    @contextmanager
    def collector(self, env_fn: Callable, policy, total: int) -> Iterator[Iterator]:
        """The learning batches of iterations `start .. total-1`, episodes `[B, T]` from `make_collector` on
        `--backend`/`--workers`/`--ray-address` (`add_collector_arguments`), `B = episodes_per_iteration`.

        `env_fn()` builds one worker's env (`envs_per_worker(args)` simulations; picklable for the process and
        Ray backends, e.g. a `functools.partial` of `make_env`); `policy` explores (its updates reach the workers
        before every batch). The start-up time goes to stderr and the Text tab (`collector`). The collector is
        shut down when the block ends, also on an error; none is started if no iteration is left. A Ctrl-C, while the
        workers start or later, shuts it down within `_INTERRUPTED_SHUTDOWN_S` and leaves the block as a
        KeyboardInterrupt that names the last checkpoint (`usage_errors` prints it).
        """
        self._check_total(total)
        remaining = total - self.start
        if remaining <= 0:
            yield iter(())
            return
        args, started = self.args, time.perf_counter()
        workers = {} if args.workers is None else {"num_workers": args.workers}
        try:
            collector = make_collector(env_fn, policy, self.episodes_per_iteration, args.backend, **workers,
                                       seed=args.seed, ray_address=args.ray_address, total_batches=remaining,
                                       first_batch=self.start)
            timeout = None  # the collector's own: its workers end their batch and close
            try:
                text = (f"{args.backend} collector ({args.workers or 1} worker{'s' * bool(args.workers)}, "
                        f"{self.episodes_per_iteration} episodes per batch) started in "
                        f"{time.perf_counter() - started:.2f} s")
                print(text, file=sys.stderr)
                self.logger.log_text("collector", text, self.start * self.episodes_per_iteration)
                yield iter(collector)
            except KeyboardInterrupt:
                timeout = _INTERRUPTED_SHUTDOWN_S
                raise
            finally:
                collector.shutdown(timeout=timeout)
        except KeyboardInterrupt as interrupt:  # the collector is shut down: say where the run continues from
            raise KeyboardInterrupt(f"the last checkpoint is {self.checkpoint_path}, which --resume continues") \
                from interrupt

    def _check_total(self, total: int) -> None:
        """A resumed run that had not finished continues to more than the iterations it has done: with no iteration
        left its script would report the figures of the policy before learning as the final ones (a finished run
        reports its saved summary instead)."""
        if self.finished is None and 0 < total <= self.start:
            raise RunError(f"argument --resume: the run in {self.logdir} has done {self.start} iterations "
                           f"({self.start * self.episodes_per_iteration} episodes) but did not finish; it continues "
                           f"only to more (asked: {total} iterations, {total * self.episodes_per_iteration} episodes)")

    def save_skill(self, policy, *, task: str, env_kwargs: Mapping, evaluation: Mapping) -> Path:
        """Save the learned skill as `<logdir>/skill.pt` (`policy.save`, a skill file that runs no code on load) with
        the task, its env keyword arguments and, in the metadata, the experiment, the run's settings and the
        evaluation protocol (`evaluate_protocol`: with `"seed"` and `"episodes"` of its env), from which
        `train/evaluate.py` reproduces the summary's figures."""
        metadata = {"experiment": self.experiment, "config": self.config, "evaluation": dict(evaluation)}
        return policy.save(self.logdir / SKILL_NAME, task=task, env_kwargs=dict(env_kwargs), metadata=metadata)

    def save(self) -> None:
        """Checkpoint the state after the `self.completed` iterations recorded so far."""
        save_checkpoint(self.checkpoint_path, self.state(self.completed))

    def elapsed(self) -> float:
        """Wall-clock seconds of this run, summed over its resumed parts."""
        return self.wall_s + time.perf_counter() - self._clock

    def iterations(self, total: int, *, postfix: str | None = "return/mean") -> Iterator[int]:
        """Iteration indices `start..total-1` with a progress bar showing the latest `postfix` scalar."""
        self._check_total(total)
        self._postfix = postfix
        self._total = total
        with tqdm(range(self.start, total), initial=self.start, total=total, desc=self.experiment,
                  disable=self.args.no_progress, dynamic_ncols=True, file=sys.stderr) as progress:
            self._progress = progress
            yield from progress
        self._progress = None

    def record(self, iteration: int, scalars: Mapping[str, float]) -> None:
        """Log `scalars` for `iteration` to TensorBoard and the history; checkpoint on schedule."""
        if iteration != self.completed:
            raise ValueError(f"iteration: expected {self.completed} (the next one to record), got {iteration}")
        values = {tag: float(value.detach() if isinstance(value, torch.Tensor) else value)
                  for tag, value in scalars.items()}
        for tag, value in values.items():
            self.history.setdefault(tag, []).append(value)
        self.logger.log_scalars(values, self.step(iteration))
        if self._progress is not None and self._postfix in values:
            self._progress.set_postfix({self._postfix.replace("/", "_"): f"{values[self._postfix]:.4g}"})
        self.completed += 1
        if self.completed == self._total:  # the final checkpoint is written by finish(), with the summary
            self._final_state = copy.deepcopy(self.state(self.completed))
        elif self.completed % self.args.checkpoint_every == 0:
            self.logger.flush()
            self.save()

    def wants_video(self, iteration: int, total: int) -> bool:
        """Whether `--video-every` asks for a video after `iteration` (always at the last, unless -1)."""
        every = self.args.video_every
        if every < 0:
            return False
        return iteration == total - 1 or (every > 0 and (iteration + 1) % every == 0)

    def finish(self, summary: Mapping[str, object], *, echo: bool = True) -> dict:
        """Write the final checkpoint (the state after the last iteration, with the summary), log the
        configuration with the summary's numbers to the HParams tab, close the logger, write `summary.json` in
        the log directory and, if `echo`, print it (one JSON line with --json, else one `key: value` line
        each); returns the summary.

        A resumed run that had finished and did no iteration now reports its saved summary, not `summary`.
        """
        if self.finished is not None and self.completed == self.start:
            result = {**self.finished, "logdir": str(self.logdir)}
        else:
            result = {**summary, "wall_s": round(self.elapsed(), 3), "logdir": str(self.logdir)}
            metrics = {key: value for key, value in summary.items()
                       if isinstance(value, (int, float)) and not isinstance(value, bool)}
            self.logger.log_hparams(self.hparams, metrics, self.completed * self.episodes_per_iteration)
            self.logger.flush()  # on disk before the checkpoint that says the run is finished
            state = self._final_state if self._final_state is not None else self.state(self.completed)
            save_checkpoint(self.checkpoint_path, {**state, "summary": result})
        self.logger.close()
        text = (json.dumps(result, indent=2) + "\n").encode()
        _write_atomic(self.logdir / SUMMARY_NAME, lambda file: file.write(text))
        if echo:
            print_summary(result, self.args.json)
        return result


def print_summary(result: Mapping[str, object], as_json: bool) -> None:
    """One JSON line (`--json`), else one `key: value` line per entry."""
    if as_json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")


def _run_directory(resume: Path) -> Path:
    resume = Path(resume)
    return resume if resume.is_dir() else resume.parent
