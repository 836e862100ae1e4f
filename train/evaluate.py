"""Replay a training run's learned skill (or any saved skill file) with its deterministic policy on its task.

`RUN_OR_SKILL` is a run directory of a training script (it holds `skill.pt` and `summary.json`; for
`train/primitives.py` the comparison's directory, whose methods' directories each hold one), or a skill file.
The skill file carries its task, the task's env settings and the run's evaluation protocol (the evaluation
env's seed and number of episodes, and which figures it computes: `train.common.evaluate_protocol`), so the
figures printed here are those of the run's `summary.json`, equal to the last bit on CPU (a skill saved with a task
but without a protocol, outside a training script, gets its mean return and, where the task has one, its success
rate, on `--episodes` starts, default 1, of `--seed`, default 0); for a run directory
each figure is compared with the summary's (`matches_summary`). `--episodes` and `--seed` evaluate on other
starts instead (then nothing is compared). `--video out.gif` renders the first evaluation episode offscreen into
that file, creating its directory (it needs OpenGL: `MUJOCO_GL=osmesa` on a headless machine, which
`import mpskills` selects when OSMesa is installed). A skill of a task of your own replays after `--import MODULE`
(the module that calls `register_task` when it is imported; the current directory is on the import path).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/evaluate.py` from a checkout: import as the package `train` (PEP 366)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    __package__ = "train"

import mpskills  # noqa: F401  (first: on a headless machine it selects MuJoCo's offscreen GL before mujoco loads)

from mpskills.logging import save_gif
from mpskills.policies import load_skill
from mpskills.sim import available_tasks

from .common import (SKILL_NAME, SUMMARY_NAME, episode_frames, evaluate_protocol, positive_int, script_name,
                     torch_threads, usage_errors)


# the protocol of a skill saved outside a training script (no metadata["evaluation"]): its mean return, and its success
# rate where the task has one, on the first start of seed 0
DEFAULT_PROTOCOL = {"protocol": "return", "figures": ["return"], "seed": 0, "episodes": 1}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=script_name("evaluate"), description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("target", type=Path, metavar="RUN_OR_SKILL",
                        help="a run directory (holding skill.pt and summary.json, or methods' directories that do) "
                             "or a skill file")
    parser.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                        help="import MODULE before loading the skill, e.g. the module that registers a task of your "
                             "own with register_task (repeatable)")
    parser.add_argument("--episodes", type=positive_int, default=None,
                        help="evaluation episodes (default: the run's; another number is not compared)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the evaluation starts (default: the run's; another seed is not compared)")
    parser.add_argument("--video", type=Path, default=None, metavar="OUT.gif",
                        help="render the first evaluation episode to this animated GIF (one skill only)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch intra-op threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    return parser


def _skills(parser: argparse.ArgumentParser, target: Path) -> dict[str, Path]:
    """`name -> skill file` of the target: the file itself, the run's, or each method's of a comparison."""
    if target.is_file():
        return {target.stem: target}
    if (target / SKILL_NAME).is_file():
        return {target.name: target / SKILL_NAME}
    found = {child.name: child / SKILL_NAME for child in sorted(target.iterdir()) if (child / SKILL_NAME).is_file()} \
        if target.is_dir() else {}
    if not found:
        parser.error(f"argument RUN_OR_SKILL: {target} is neither a skill file nor a run directory holding "
                     f"{SKILL_NAME} (or directories that do)")
    return found


def evaluate_skill(path: Path, *, episodes: int | None = None, seed: int | None = None,
                   video: Path | None = None) -> dict:
    """The figures of the skill file at `path` under its run's evaluation protocol (`episodes`, `seed` override it)
    and, with `video`, its first episode written there as a GIF (skipped with a warning without OpenGL)."""
    skill = load_skill(path)
    if skill.task is None:
        raise ValueError(f"{path}: the skill was saved without a task (save(..., task=...)), so there is no env to "
                         f"replay it on")
    if skill.task not in available_tasks():
        raise ValueError(f"{path}: the skill's task {skill.task!r} is not registered in this process (tasks: "
                         f"{available_tasks()}); a task of your own: --import MODULE, the module that registers it")
    protocol = dict(skill.metadata.get("evaluation", DEFAULT_PROTOCOL))
    protocol.update({key: value for key, value in (("episodes", episodes), ("seed", seed)) if value is not None})
    env = skill.make_env(num_envs=protocol["episodes"])
    if "evaluation" not in skill.metadata and "success" in env.observation_spec.keys():
        protocol["figures"] = [*protocol["figures"], "success_rate"]
    result = evaluate_protocol(protocol, env, skill.policy)
    rollout = result.pop("episodes")
    if video is not None:
        frames = episode_frames(env, rollout[0])
        if frames is not None:
            video.parent.mkdir(parents=True, exist_ok=True)
            save_gif(video, frames, fps=1 / (2 * env.dt))
    return {"skill": str(path), "task": skill.task, "episodes": protocol["episodes"], "seed": protocol["seed"],
            "figures": result}


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.imports and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())  # as `python -m` would: a module of the directory the user runs from
    for module in args.imports:
        try:
            importlib.import_module(module)
        except ImportError as error:
            parser.error(f"argument --import: {error}")
    skills = _skills(parser, args.target)
    if args.video is not None and args.video.is_dir():
        parser.error(f"argument --video: {args.video} is a directory; name the GIF file, e.g. {args.video / 'skill.gif'}")
    if args.video is not None and len(skills) > 1:
        parser.error(f"argument --video: {args.target} holds {len(skills)} skills ({', '.join(skills)}); "
                     f"name one of them")
    compare = args.target.is_dir() and args.episodes is None and args.seed is None
    results = {}
    with torch_threads(args.threads), usage_errors(parser):  # a Ctrl-C: one line, exit status 130
        for name, path in skills.items():
            try:
                result = evaluate_skill(path, episodes=args.episodes, seed=args.seed, video=args.video)
            except ValueError as error:
                parser.error(f"argument RUN_OR_SKILL: {error}")
            summary_path = path.parent / SUMMARY_NAME
            if compare and summary_path.is_file():
                summary = json.loads(summary_path.read_text())
                result["summary"] = {key: summary.get(key) for key in result["figures"]}
                result["matches_summary"] = result["summary"] == result["figures"]
            results[name] = result
    report = next(iter(results.values())) if len(results) == 1 else {
        "runs": results, **({"matches_summary": all(r.get("matches_summary") for r in results.values())}
                            if compare else {})}
    if args.json:
        print(json.dumps(report))
    else:
        for name, result in results.items():
            for figure, value in result["figures"].items():
                saved = result.get("summary", {}).get(figure)
                note = "" if "summary" not in result else f"  (summary {saved}: {'equal' if saved == value else 'DIFFERENT'})"
                print(f"{name} {figure}: {value}{note}")
    return report


if __name__ == "__main__":
    main()
