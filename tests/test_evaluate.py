"""train/evaluate.py: a run's saved skill, replayed in a new process, gives the figures of its summary.json exactly."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _evaluate(*argv) -> subprocess.CompletedProcess:
    """train/evaluate.py in a new interpreter (one thread), as a user runs it from a checkout."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "train" / "evaluate.py"), *map(str, argv)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def test_tball_run_replays_to_its_summary_in_a_new_process(tmp_path):
    """A tiny T-ball run (the whole 1.2 s swing, so the ball flies) and its skill replayed elsewhere: the success
    rate and flight distance equal the summary's bitwise; the video of the first evaluation episode is a GIF."""
    from PIL import Image

    from train import tball

    summary = tball.main(["--batch", "3", "--episodes", "3", "--eval-episodes", "2", "--no-progress", "--video-every",
                          "-1", "--logdir", str(tmp_path / "run")])
    assert summary["imitation_distance"] > 1.0  # a real swing: the evaluation has something to reproduce
    out = _evaluate(tmp_path / "run", "--json", "--video", tmp_path / "swing.gif")
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["figures"] == {"success_rate": summary["success_rate"], "distance": summary["distance"]}
    assert report["matches_summary"] is True and (report["episodes"], report["seed"]) == (2, 1)
    if "offscreen rendering unavailable" in out.stderr:
        assert not (tmp_path / "swing.gif").exists()
    else:
        assert Image.open(tmp_path / "swing.gif").n_frames == 60  # 120 steps, every second one
    from train import evaluate

    other = evaluate.main([str(tmp_path / "run" / "skill.pt"), "--seed", "7", "--episodes", "1"])
    assert (other["seed"], other["episodes"]) == (7, 1) and "matches_summary" not in other


def test_ball_in_cup_run_replays_to_its_summary(tmp_path):
    """The ball-in-a-cup protocol names its figures as the summary does (the metric "catch" is "catch_reward"
    there), so a run's replay is compared figure by figure and matches."""
    from train import ball_in_cup, evaluate

    summary = ball_in_cup.main(["--episodes", "2", "--eval-episodes", "4", "--eval-every", "1", "--no-progress",
                                "--video-every", "-1", "--logdir", str(tmp_path / "run")])
    report = evaluate.main([str(tmp_path / "run"), "--json"])
    assert report["figures"] == {key: summary[key] for key in ("success_rate", "catch_reward")}
    assert report["matches_summary"] is True and (report["episodes"], report["seed"]) == (4, 1)


def test_primitives_comparison_replays_each_method(tmp_path, capsys):
    """train/primitives.py's directory holds one run per method: each replays to its summary; --video needs one."""
    from train import evaluate, primitives

    primitives.main(["--methods", "enac", "rwr", "--episodes", "8", "--batch", "4", "--horizon", "10", "--no-progress",
                     "--logdir", str(tmp_path)])
    out = _evaluate(tmp_path, "--json")
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert sorted(report["runs"]) == ["enac", "rwr"] and report["matches_summary"] is True
    for method, result in report["runs"].items():
        saved = json.loads((tmp_path / method / "summary.json").read_text())
        assert result["figures"] == {key: saved[key] for key in ("return", "via_error", "goal_error")}, method
    for argv, flag in (([str(tmp_path), "--video", str(tmp_path / "x.gif")], "--video"),
                       ([str(tmp_path / "nothing")], "RUN_OR_SKILL")):
        with pytest.raises(SystemExit):
            evaluate.main(argv)
        assert f"argument {flag}:" in capsys.readouterr().err


def test_a_skill_saved_outside_a_training_script_replays_its_return(tmp_path, arm7, capsys):
    """A user's own skill file (a task, no evaluation protocol) crashed with KeyError 'evaluation'; it replays its mean
    return (and the task's success rate) on --episodes starts of --seed. Reference: env.rollout of the policy, summed."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from mpskills.control import ComputedTorqueController
    from mpskills.policies import DMPPolicy
    from mpskills.primitives import DMP
    from mpskills.sim import load_swing_demo, make_env
    from train import evaluate

    env = make_env("tball", robot=arm7, num_envs=2, seed=3, horizon=30, dynamics_observations=True)
    demo = load_swing_demo()
    dmp = DMP.from_demonstration(demo["q"], demo["dt"], n_basis=8)
    policy = DMPPolicy(dmp, ComputedTorqueController(arm7, kp=400.0, kd=40.0), env.dt, env.horizon, dynamics="sim")
    policy.save(tmp_path / "mine.pt", task="tball", env_kwargs={"horizon": 30, "dynamics_observations": True})
    policy.save(tmp_path / "no_task.pt")
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        episodes = env.rollout(env.horizon, policy, break_when_any_done=False)
    report = evaluate.main([str(tmp_path / "mine.pt"), "--episodes", "2", "--seed", "3"])
    assert report["figures"] == {"return": episodes["next", "reward"].sum((1, 2)).mean().item(),
                                 "success_rate": episodes["next", "success"][:, -1].double().mean().item()}
    default = evaluate.main([str(tmp_path / "mine.pt")])
    assert (default["episodes"], default["seed"]) == (1, 0) and "matches_summary" not in default
    with pytest.raises(SystemExit):
        evaluate.main([str(tmp_path / "no_task.pt")])
    err = capsys.readouterr().err
    assert "argument RUN_OR_SKILL:" in err and "saved without a task" in err


def test_video_into_a_new_directory_and_a_directory_refused(tmp_path, capsys):
    """`--video out/swing.gif` with no out/ yet raised FileNotFoundError after the whole evaluation, and `--video out/`
    IsADirectoryError; the file's directory is now created (as osc.py's --figures is) and a directory is an argparse
    error before anything runs."""
    from PIL import Image

    from train import evaluate, primitives

    primitives.main(["--methods", "rwr", "--episodes", "2", "--batch", "2", "--horizon", "10", "--no-progress",
                     "--logdir", str(tmp_path / "run")])
    gif = tmp_path / "new" / "dir" / "rwr.gif"
    report = evaluate.main([str(tmp_path / "run" / "rwr"), "--video", str(gif)])
    assert report["matches_summary"] is True
    if "offscreen rendering unavailable" not in capsys.readouterr().err:
        assert Image.open(gif).n_frames == 5  # 10 steps, every second one
    with pytest.raises(SystemExit):
        evaluate.main([str(tmp_path / "run" / "rwr"), "--video", str(tmp_path)])
    assert f"argument --video: {tmp_path} is a directory" in capsys.readouterr().err


USER_TASK = '''
from mpskills.sim import register_task
from mpskills.sim.tasks import ViaPointTask


class MineTask(ViaPointTask):
    """A user's task: the via-point task under a name of its own, registered when this module is imported."""


register_task("mine_eval_task", MineTask)
'''


def test_a_skill_of_a_users_task_replays_after_import_of_its_module(tmp_path):
    """`--import MODULE` (from the directory the user runs in) registers the task before the skill loads; without it
    the error names the option. The figures equal an in-process evaluation of the same skill."""
    import torch

    from mpskills.control import PDGravityController
    from mpskills.policies import DMPPolicy
    from mpskills.primitives import DMP
    from mpskills.sim import make_env, registry
    from train import evaluate

    (tmp_path / "mine_task.py").write_text(USER_TASK)
    env = make_env("via_point", robot="planar3", num_envs=1, horizon=10)
    dmp = DMP(3, 5, goal=env.q0 + 0.2, y0=env.q0, tau=env.horizon * env.dt, dtype=torch.float64)
    policy = DMPPolicy(dmp, PDGravityController.from_bandwidth(env.robot, env.q0), env.dt, env.horizon)
    script = [sys.executable, str(ROOT / "train" / "evaluate.py")]
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1"}
    sys.path.insert(0, str(tmp_path))
    try:
        import mine_task  # noqa: F401  (registers mine_eval_task here too, for the save and the reference)

        path = policy.save(tmp_path / "mine.pt", task="mine_eval_task", env_kwargs={"horizon": 10})
        expected = evaluate.evaluate_skill(path)["figures"]
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("mine_task", None)
        registry._TASKS.pop("mine_eval_task", None)
    done = subprocess.run([*script, str(path), "--import", "mine_task", "--json"], cwd=tmp_path, env=env_vars,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1])["figures"] == expected
    refused = subprocess.run([*script, str(path)], cwd=tmp_path, env=env_vars, capture_output=True, text=True,
                             timeout=300)
    assert refused.returncode == 2 and "--import MODULE" in refused.stderr and "'mine_eval_task'" in refused.stderr
    missing = subprocess.run([*script, str(path), "--import", "no_such_module"], cwd=tmp_path, env=env_vars,
                             capture_output=True, text=True, timeout=300)
    assert missing.returncode == 2 and "argument --import: No module named 'no_such_module'" in missing.stderr


def test_ctrl_c_during_a_replay_is_one_line_and_exit_status_130(tmp_path, monkeypatch, capsys):
    """As the training scripts (tests/test_interrupt.py): a KeyboardInterrupt while a skill replays is reported as
    `<prog>: interrupted`, exit status 130, no traceback (before: the KeyboardInterrupt's traceback)."""
    from train import evaluate

    skill = tmp_path / "skill.pt"
    skill.write_bytes(b"")  # never read: the replay is interrupted first

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate_skill", interrupted)
    with pytest.raises(SystemExit) as exit_:
        evaluate.main([str(skill)])
    assert exit_.value.code == 130
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith("interrupted")
