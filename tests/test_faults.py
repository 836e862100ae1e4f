"""Faults and bad inputs (issue 14): no run lost, no silent wrong result, every bad input a clear error.

Each case asserts the exception type and that its message names the argument (or the file), or the
correct result against an independent reference. docs/failure-modes.md lists them by test name.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from mpskills.policies import steady_state_std
from mpskills.robots import URDF_DIR, Robot
from mpskills.sim import make_env, register_task
from mpskills.sim.tasks import ViaPointTask
from train.common import (Run, load_checkpoint, make_parser, new_run_directory,
                          save_checkpoint)

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64


# ------------------------------------------------------------------------------------------ robots

def _broken_urdfs() -> dict[str, tuple[str, str]]:
    """name -> (file text, what the message must say), each from the shipped planar3.urdf."""
    good = (URDF_DIR / "planar3.urdf").read_text()
    inertial = '<inertial><mass value="1"/><inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial>'
    return {
        "unclosed": (good.replace("</robot>", ""), "not well-formed XML"),
        "truncated": (good[: len(good) // 2], "not well-formed XML"),
        "empty": ("", "is empty"),
        "blank": ("  \n\n", "is empty"),
        "not_xml": ("this is not a robot description", "not well-formed XML"),
        "other_root": ('<?xml version="1.0"?><mujoco model="x"/>', "root element <mujoco>"),
        "no_joints": (f'<robot name="lonely"><link name="base">{inertial}</link></robot>', "no movable joint"),
        "fixed_only": (f'<robot name="rigid"><link name="a">{inertial}</link><link name="b">{inertial}</link>'
                       '<joint name="weld" type="fixed"><parent link="a"/><child link="b"/></joint></robot>',
                       "no movable joint"),
        "missing_link": (good.replace('<child link="link1"/>', '<child link="nolink"/>', 1), "'nolink'"),
        "no_limit": (re.sub(r"<limit [^>]*/>", "", good, count=1), "has no <limit>"),
        "bad_number": (good.replace('<mass value="1.5"/>', '<mass value="heavy"/>', 1), "not a valid URDF"),
    }


@pytest.mark.parametrize("case", sorted(_broken_urdfs()))
def test_broken_urdf_raises_valueerror_naming_the_file(tmp_path, case):
    text, what = _broken_urdfs()[case]
    path = tmp_path / f"{case}.urdf"
    path.write_text(text)
    with pytest.raises(ValueError) as error:
        Robot.load(path)
    assert str(path) in str(error.value) and what in str(error.value), str(error.value)


def test_missing_urdf_raises_filenotfounderror_naming_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="gone.urdf"):
        Robot.load(tmp_path / "gone.urdf")
    with pytest.raises(FileNotFoundError, match="gone.urdf"):
        Robot(tmp_path / "gone.urdf")


def test_forward_dynamics_nan_row_gives_nan_in_that_row_only():
    """NaN in, NaN out per row; the other rows equal the clean batch and MuJoCo's M^-1 (u - qfrc_bias)."""
    robot = Robot.load("arm7")
    g = torch.Generator().manual_seed(0)
    q, qd, u = (torch.randn(5, 7, generator=g, dtype=F64) for _ in range(3))
    bad_q, bad_qd, bad_u = q.clone(), qd.clone(), u.clone()
    bad_q[1, 2] = float("nan")
    bad_qd[3, 0] = float("inf")
    bad_u[4, 6] = float("nan")
    qdd = robot.forward_dynamics(bad_q, bad_qd, bad_u)
    assert torch.isnan(qdd[[1, 3, 4]]).all()
    clean = robot.forward_dynamics(q[[0, 2]], qd[[0, 2]], u[[0, 2]])
    torch.testing.assert_close(qdd[[0, 2]], clean, rtol=0, atol=0)
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    for row in (0, 2):  # MuJoCo: M qacc = u - qfrc_bias (no damping or contact in the torch model)
        data.qpos[:], data.qvel[:] = q[row].numpy(), qd[row].numpy()
        mujoco.mj_forward(model, data)
        mass = np.zeros((7, 7))
        mujoco.mj_fullM(model, data, mass)
        reference = np.linalg.solve(mass, u[row].numpy() - data.qfrc_bias)
        np.testing.assert_allclose(qdd[row].numpy(), reference, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------- sim

@pytest.mark.parametrize("kwargs, name", [
    ({"init_noise": float("nan")}, "init_noise"), ({"init_noise": float("inf")}, "init_noise"),
    ({"init_noise": -0.1}, "init_noise"), ({"timestep": float("nan")}, "timestep"),
    ({"timestep": float("inf")}, "timestep"), ({"timestep": 0.0}, "timestep"),
    ({"unstable_reward": float("nan")}, "unstable_reward"), ({"via_time": float("nan")}, "via_time"),
    ({"c_u": float("nan")}, "c_u"), ({"c_p": -1.0}, "c_p"), ({"horizon": 0}, "horizon"),
    # 0.004 s lies in (0, T] but rounds to step 0 of dt = 0.01 s: the message names the steps and their times
    ({"via_time": 0.004}, r"via_time must round to a control step 1 \.\. 100 of dt = 0\.01 s"),
])
def test_via_point_env_rejects_non_finite_and_out_of_range_numbers(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_env("via_point", robot="planar3", **kwargs)


@pytest.mark.parametrize("kwargs, name", [
    ({"timestep": float("nan")}, "timestep"), ({"amplitude": float("nan")}, "amplitude"),
    ({"period": float("nan")}, "period"), ({"period": 0.0}, "period"), ({"frame_skip": 0}, "frame_skip"),
    ({"c_x": float("nan")}, "c_x"),
])
def test_figure8_env_rejects_non_finite_and_out_of_range_numbers(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_env("figure8", robot="planar3", **kwargs)


def test_numpy_integer_counts_are_counts_and_a_non_floating_dtype_is_refused():
    """np.int64 (a sweep over np.arange) was refused as "horizon must be a positive int, got np.int64(50)"; an integer
    dtype was accepted and rounded every observation to whole radians and metres."""
    as_int = make_env("via_point", robot="planar3", num_envs=2, horizon=4, frame_skip=2, seed=0)
    as_numpy = make_env("via_point", robot="planar3", num_envs=np.int64(2), horizon=np.int64(4),
                        frame_skip=np.int32(2), seed=0)
    assert type(as_numpy.horizon) is int and as_numpy.batch_size == (2,) and as_numpy.dt == as_int.dt
    zeros = lambda td: td.set("action", torch.zeros(2, 3, dtype=F64))  # noqa: E731
    torch.testing.assert_close(as_numpy.rollout(4, zeros)["next", "q"], as_int.rollout(4, zeros)["next", "q"],
                               rtol=0, atol=0)
    for dtype in (torch.int64, torch.bool, "float32"):
        with pytest.raises(ValueError, match="dtype must be a floating torch.dtype"):
            make_env("via_point", robot="planar3", dtype=dtype)


def test_init_noise_zero_still_resets_to_home():
    """The reference of the NaN case: a finite init_noise resets to the home configuration, not to q = 0."""
    env = make_env("via_point", robot="planar3", init_noise=0.0)
    torch.testing.assert_close(env.reset()["q"][0], torch.tensor([-0.6, 1.2, 0.6], dtype=F64))


@pytest.mark.parametrize("shape", [(4, 2), (4, 7), (4,), (4, 3, 1)])
def test_action_of_the_wrong_shape_names_action_and_the_expected_shape(shape):
    env = make_env("via_point", robot="planar3", num_envs=4, horizon=3)
    td = env.reset().set("action", torch.zeros(shape, dtype=F64))
    with pytest.raises(ValueError, match=r"action: expected joint torques of shape \[num_envs, n_dofs\] = \[4, 3\]"):
        env.step(td)


def test_task_on_a_robot_it_does_not_support_names_robot_and_the_supported_ones():
    with pytest.raises(ValueError, match=r"robot: task 'tball' supports the robots \['arm7'\], got 'planar3'"):
        make_env("tball", robot="planar3")
    register_task("via_point_arm7_only", ViaPointTask, robots=("arm7",))
    with pytest.raises(ValueError, match="via_point_arm7_only.*got 'planar3'"):
        make_env("via_point_arm7_only", robot="planar3")
    assert make_env("via_point_arm7_only", robot="arm7").n_dofs == 7


# ------------------------------------------------------------------------------------ training CLI

@pytest.mark.parametrize("argv, flag", [
    (["--eval-every", "0"], "--eval-every"),
    (["--episodes", "10", "--batch", "50"], "--episodes"),
    (["--episodes", "120", "--batch", "50"], "--episodes"),
    (["--batch", "0"], "--batch"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--sigma-q", "0"], "--sigma-q"),
    (["--sigma-q", "nan"], "--sigma-q"),
    (["--n-basis", "0"], "--n-basis"),
    (["--horizon", "-3"], "--horizon"),
    (["--kl-bound", "inf"], "--kl-bound"),
    (["--episodes", "0"], "--episodes"),
    (["--seed", "-1"], "--seed"),
    (["--video-every", "-2"], "--video-every"),
    (["--checkpoint-every", "zero"], "--checkpoint-every"),
])
def test_tball_cli_errors_are_argparse_errors_naming_the_flag(argv, flag, capsys):
    from train import tball

    with pytest.raises(SystemExit) as exit_:
        tball.main(argv + ["--no-progress"])
    assert exit_.value.code == 2
    out = capsys.readouterr()
    assert f"argument {flag}:" in out.err and "tensor(" not in out.err + out.out, out.err


def test_primitives_cli_checks_the_budget_against_the_batch(capsys):
    from train import primitives

    with pytest.raises(SystemExit):
        primitives.main(["--episodes", "30", "--batch", "20"])
    assert "argument --episodes: 30 is not a multiple of --batch 20" in capsys.readouterr().err
    assert primitives.build_parser().parse_args(["--episodes", "40", "--batch", "20"]).episodes == 40


def test_steady_state_std_refuses_a_zero_scale():
    from mpskills.primitives import DMP

    dmp = DMP(2, 3, y0=torch.zeros(2, dtype=F64), goal=torch.ones(2, dtype=F64), tau=1.0, dtype=F64)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="scale"):
            steady_state_std(dmp, bad)


# --------------------------------------------------------------------------------- run directories

def _toy(argv, *, summary=None):
    """A two-parameter SGD run through `Run` (see tests/test_train.py); `summary` overrides what it reports."""
    args = make_parser("toy", None, iterations=4).parse_args(argv + ["--no-progress", "--checkpoint-every", "2"])
    torch.manual_seed(args.seed)
    model = torch.nn.Linear(1, 1, dtype=F64)
    optim = torch.optim.SGD(model.parameters(), lr=0.1)
    generator = torch.Generator().manual_seed(args.seed)
    run = Run(args, "toy", stateful={"model": model, "optim": optim}, generators={"data": generator})
    loss = torch.zeros(())
    for iteration in run.iterations(args.iterations, postfix="loss"):
        x = torch.randn(8, 1, generator=generator, dtype=F64)
        loss = ((model(x) - 3 * x) ** 2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
        run.record(iteration, {"loss": loss.item()})
    return run, run.finish(summary or {"loss": loss.item(), "weight": model.weight.item()}, echo=False)


def test_existing_logdir_is_an_argparse_error_unless_resume_or_overwrite(tmp_path, capsys):
    first = _toy(["--logdir", str(tmp_path / "run")])[1]
    with pytest.raises(SystemExit):
        _toy(["--logdir", str(tmp_path / "run")])
    assert "argument --logdir:" in capsys.readouterr().err
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == first  # untouched
    assert load_checkpoint(tmp_path / "run")["iteration"] == 4
    # --overwrite replaces the run: one TensorBoard event file, the new run's curve only
    again = _toy(["--logdir", str(tmp_path / "run"), "--overwrite", "--seed", "1"])[1]
    assert len(list((tmp_path / "run").glob("events.out.tfevents.*"))) == 1
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == again != first
    # --overwrite refuses a directory that holds no run, and does not combine with --resume
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("precious")
    for argv, flag in ((["--logdir", str(tmp_path / "notes"), "--overwrite"], "--overwrite"),
                       (["--logdir", str(tmp_path / "notes")], "--logdir"),
                       (["--resume", str(tmp_path / "run"), "--overwrite"], "--overwrite"),
                       (["--resume", str(tmp_path / "run"), "--logdir", str(tmp_path / "x")], "--logdir"),
                       (["--logdir", str(tmp_path / "notes" / "thesis.tex")], "--logdir")):
        with pytest.raises(SystemExit):
            _toy(argv)
        assert f"argument {flag}:" in capsys.readouterr().err
    assert (tmp_path / "notes" / "thesis.tex").read_text() == "precious"


def test_overwrite_replaces_a_run_not_a_directory_of_runs(tmp_path, capsys):
    """`--logdir runs/toy` (the default runs' parent, not empty: the error suggested --overwrite) with --overwrite
    deleted every run below it; only a comparison (train/primitives.py: one run per method below) is replaced whole."""
    from train import primitives

    for name in ("20261218-120000", "20261218-130000"):
        _toy(["--logdir", str(tmp_path / "runs" / "toy" / name)])
    with pytest.raises(SystemExit):
        _toy(["--logdir", str(tmp_path / "runs" / "toy"), "--overwrite"])
    err = capsys.readouterr().err
    assert "argument --overwrite: " in err and "holds no run of its own" in err
    assert all(load_checkpoint(tmp_path / "runs" / "toy" / name)["iteration"] == 4
               for name in ("20261218-120000", "20261218-130000"))
    _toy(["--logdir", str(tmp_path / "comparison" / "enac")])  # a comparison's method run
    args = primitives.build_parser().parse_args(["--logdir", str(tmp_path / "comparison"), "--overwrite"])
    assert args.overwrite and args.logdir == tmp_path / "comparison"


def test_default_run_directories_are_unique_within_one_second(tmp_path, monkeypatch):
    directories = [new_run_directory("toy", root=tmp_path) for _ in range(5)]
    assert len(set(directories)) == 5 and all(d.is_dir() and not any(d.iterdir()) for d in directories)
    monkeypatch.chdir(tmp_path)
    runs = [_toy([])[0] for _ in range(2)]
    assert runs[0].logdir != runs[1].logdir and runs[0].logdir.parent == Path("runs") / "toy"
    assert all(load_checkpoint(run.logdir)["iteration"] == 4 for run in runs)


def test_first_checkpoint_is_created_exclusively(tmp_path):
    save_checkpoint(tmp_path / "checkpoint.pt", {"iteration": 0}, exclusive=True)
    with pytest.raises(FileExistsError):
        save_checkpoint(tmp_path / "checkpoint.pt", {"iteration": 1}, exclusive=True)
    assert load_checkpoint(tmp_path)["iteration"] == 0 and not list(tmp_path.glob("*.tmp"))


def test_resuming_a_finished_run_reports_its_summary_unchanged(tmp_path):
    """What the script would compute again (here a wrong figure, as the imitation's in issue 14) is not reported."""
    run, summary = _toy(["--logdir", str(tmp_path)])
    assert load_checkpoint(tmp_path)["summary"] == summary and load_checkpoint(tmp_path)["iteration"] == 4
    resumed, again = _toy(["--resume", str(tmp_path)], summary={"loss": -1.0, "weight": 0.0})
    assert again == summary and resumed.start == 4
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    extended, longer = _toy(["--resume", str(tmp_path), "--iterations", "6"])  # a larger budget extends it
    assert extended.start == 4 and len(extended.history["loss"]) == 6 and longer != summary


def test_an_unfinished_run_resumes_only_to_more_iterations_and_only_in_its_own_script(tmp_path, monkeypatch, capsys):
    """A run of 6 iterations interrupted after its checkpoint at 4, resumed with --iterations 4 (or 3), had no iteration
    left, and its script reported the figures it held from before learning as the final ones (train/tball.py: the
    imitation's distance, with the learned skill saved beside them). Resumed to 6 it ends as the uninterrupted run.
    A checkpoint of another script was called one that 'predates the settings' of this one."""
    original = Run.record

    def record(self, iteration, scalars):
        if iteration == 4:
            raise KeyboardInterrupt
        original(self, iteration, scalars)

    monkeypatch.setattr(Run, "record", record)
    with pytest.raises(KeyboardInterrupt):
        _toy(["--logdir", str(tmp_path / "cut"), "--iterations", "6"])
    monkeypatch.undo()
    assert load_checkpoint(tmp_path / "cut")["iteration"] == 4 and "summary" not in load_checkpoint(tmp_path / "cut")
    for total in ("3", "4"):
        with pytest.raises(ValueError, match="has done 4 iterations .* did not finish; it continues only to more"):
            _toy(["--resume", str(tmp_path / "cut"), "--iterations", total])
    assert _toy(["--resume", str(tmp_path / "cut"), "--iterations", "6"])[1]["weight"] == \
        _toy(["--logdir", str(tmp_path / "full"), "--iterations", "6"])[1]["weight"]
    with pytest.raises(ValueError, match="resume: the checkpoint is a run of 'toy', not of 'other'"):
        Run(make_parser("other", None).parse_args(["--resume", str(tmp_path / "cut")]), "other", stateful={})
    from train import primitives  # a comparison's resume takes only a comparison's directory

    with pytest.raises(SystemExit):
        primitives.build_parser().parse_args(["--resume", str(tmp_path / "cut")])
    assert "argument --resume: " in capsys.readouterr().err and not (tmp_path / "cut" / "enac").exists()


# -------------------------------------------------------------------------------- kill -9 and resume

_DRIVER = r"""
import json, os, signal, sys, traceback
from pathlib import Path

import train.common as common
from train import tball

ARGS = ["--batch", "3", "--episodes", "9", "--eval-episodes", "2", "--eval-every", "1", "--n-basis", "4",
        "--horizon", "8", "--checkpoint-every", "2", "--no-progress", "--json"]
FULL, CUT = Path(sys.argv[1]) / "full", Path(sys.argv[1]) / "cut"


def die():
    os.kill(os.getpid(), signal.SIGKILL)


def kill_on_call(owner, name, count, *, before, when=lambda *a, **k: True):
    # make the count-th call of owner.name (among those `when` accepts) SIGKILL the process, before or after it runs
    original, calls = getattr(owner, name), [0]

    def wrapper(*args, **kwargs):
        hit = False
        if when(*args, **kwargs):
            calls[0] += 1
            hit = calls[0] == count
        if hit and before:
            die()
        result = original(*args, **kwargs)
        if hit:
            die()
        return result

    setattr(owner, name, wrapper)


FAULTS = {  # where each interrupted run is killed
    "checkpoint_write": lambda: kill_on_call(common.os, "replace", 1, before=True,
                                             when=lambda *args, **kwargs: Path(args[1]).name == "checkpoint.pt"),
    "after_iteration": lambda: kill_on_call(common.Run, "record", 1, before=False),
    "final_video": lambda: kill_on_call(common, "render_frames", 1, before=True),  # in episode_frames
    "before_summary": lambda: kill_on_call(common, "_write_atomic", 1, before=True,
                                           when=lambda *args, **kwargs: Path(args[0]).name == "summary.json"),
}


def child(argv, fault):
    pid = os.fork()
    if pid == 0:
        code = 0
        try:
            if fault:
                FAULTS[fault]()
            tball.main(ARGS + argv)
        except BaseException:
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    state = {"fault": fault, "killed": os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL,
             "exit": os.WEXITSTATUS(status) if os.WIFEXITED(status) else None}
    if (CUT / "checkpoint.pt").exists():
        state["checkpoint_iteration"] = common.load_checkpoint(CUT)["iteration"]
    state["temporaries"] = len(list(CUT.glob(".checkpoint.pt.*.tmp")))
    state["summary_json"] = (CUT / "summary.json").exists()
    return state


steps = [child(["--logdir", str(FULL)], None), child(["--logdir", str(CUT)], "checkpoint_write")]
steps += [child(["--resume", str(CUT)], fault) for fault in ("after_iteration", "final_video", "before_summary")]
steps += [child(["--resume", str(CUT)], None), child(["--resume", str(CUT)], None)]
print("STEPS " + json.dumps(steps))
"""


def _all_events(logdir):
    """Every scalar `(step, value)` and the steps of every image (figures, videos) in a run directory."""
    events = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    events.Reload()
    scalars = {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}
    images = {tag: [e.step for e in events.Images(tag)] for tag in events.Tags()["images"]}
    return scalars, images


def test_kill_9_at_any_point_then_resume_gives_the_uninterrupted_run(tmp_path):
    """A real train/tball.py run (3 iterations, checkpoint every 2) SIGKILLed during a checkpoint write, after an
    iteration, during the final video and between the final checkpoint and summary.json, resumed after each
    kill, then resumed twice more once finished: the curves, the summary and the final state equal an
    uninterrupted run's, and each kill lost at most one checkpoint interval."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", _DRIVER, str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    steps = json.loads(next(line for line in out.stdout.splitlines() if line.startswith("STEPS "))[6:])
    assert [s["killed"] for s in steps] == [False, True, True, True, True, False, False], (steps, out.stderr[-3000:])
    assert steps[0]["exit"] == steps[5]["exit"] == steps[6]["exit"] == 0
    # the checkpoint each kill left: [fault] -> (iteration, stale temporaries, summary.json)
    left = [(s["checkpoint_iteration"], s["temporaries"], s["summary_json"]) for s in steps[1:]]
    assert left == [(0, 1, False),  # killed writing the checkpoint after 2 iterations: the first one is intact
                    (0, 0, False),  # killed after iteration 0 (resumed from 0; its stale temporary removed)
                    (2, 0, False),  # killed rendering the final video: the final checkpoint is not written yet
                    (3, 0, False),  # killed after the final checkpoint, before summary.json
                    (3, 0, True), (3, 0, True)]
    full, cut = tmp_path / "full", tmp_path / "cut"
    summaries = [json.loads((d / "summary.json").read_text()) for d in (full, cut)]
    printed = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert len(printed) == 3 and printed[1] == printed[2] == summaries[1]  # both resumes of the finished run
    for summary in summaries:
        summary.pop("wall_s"), summary.pop("logdir")
    assert summaries[0] == summaries[1] and summaries[0]["episodes"] == 9
    (scalars, images), (cut_scalars, cut_images) = _all_events(full), _all_events(cut)
    assert cut_scalars == scalars and cut_images == images and images["swing/joints"] == [9]
    assert [step for step, _ in scalars["return/mean"]] == [3, 6, 9]  # learning episodes
    assert [step for step, _ in scalars["eval/success_rate"]] == [0, 3, 6, 9]  # the imitation at step 0
    final = [load_checkpoint(d) for d in (full, cut)]
    assert final[0]["history"] == final[1]["history"] and final[1]["iteration"] == 3
    for key, value in final[0]["state"]["search"].items():
        assert torch.equal(value, final[1]["state"]["search"][key]), key


def test_primitives_resume_runs_the_methods_an_interrupted_run_had_not_reached(tmp_path):
    """train/primitives.py stopped after its first method (as by a kill), resumed: the second method runs and the
    result equals an uninterrupted run's; the first method is not re-run."""
    from train import primitives

    tiny = ["--episodes", "4", "--batch", "4", "--horizon", "10", "--no-progress"]
    full = primitives.main(tiny + ["--methods", "fd", "rwr", "--logdir", str(tmp_path / "full")])
    primitives.main(tiny + ["--methods", "fd", "--logdir", str(tmp_path / "cut")])
    first = (tmp_path / "cut" / "fd" / "summary.json").read_text()
    resumed = primitives.main(tiny + ["--methods", "fd", "rwr", "--resume", str(tmp_path / "cut")])
    for key in ("returns", "via_errors", "goal_errors", "success_rate", "episodes"):
        assert resumed[key] == full[key], key
    assert (tmp_path / "cut" / "fd" / "summary.json").read_text() == first
    assert load_checkpoint(tmp_path / "cut" / "rwr")["iteration"] == 1
