"""Training-script machinery (train/common.py) and the training scripts end to end on tiny budgets."""

import json
import random
import sys

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from train.common import (Run, RunError, capture_rng, load_checkpoint, make_parser, restore_rng,
                          save_checkpoint, seed_everything, usage_errors)


def _scalars(logdir, tag):
    accumulator = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {event.step: event.value for event in accumulator.Scalars(tag)}


def _noisy_regression(argv, stop_after=None):
    """A seeded SGD fit of y = 2x with minibatches drawn from a generator and the global RNGs."""
    args = make_parser("toy", None, iterations=8).parse_args(argv + ["--no-progress", "--checkpoint-every", "2"])
    seed_everything(args.seed)
    model = torch.nn.Linear(1, 1, dtype=torch.float64)
    optim = torch.optim.Adam(model.parameters(), lr=0.05)
    generator = torch.Generator().manual_seed(args.seed)
    run = Run(args, "toy", stateful={"model": model, "optim": optim}, generators={"data": generator},
              config={"lr": 0.05})
    for iteration in run.iterations(args.iterations, postfix="loss"):
        x = torch.randn(16, 1, generator=generator, dtype=torch.float64)
        noise = 0.1 * torch.randn(16, 1, dtype=torch.float64) + float(np.random.randn()) * 1e-3 + random.random() * 1e-3
        loss = ((model(x) - 2 * x - noise) ** 2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
        run.record(iteration, {"loss": loss.item()})
        if stop_after is not None and iteration + 1 == stop_after:
            return run  # "killed": no finish, whatever was logged after the last checkpoint is lost
    run.finish({"loss": loss.item()})
    return run


def test_resume_continues_the_uninterrupted_curve(tmp_path):
    full = _noisy_regression(["--logdir", str(tmp_path / "full")])
    _noisy_regression(["--logdir", str(tmp_path / "cut")], stop_after=5)  # last checkpoint after 4
    assert load_checkpoint(tmp_path / "cut")["iteration"] == 4
    resumed = _noisy_regression(["--resume", str(tmp_path / "cut" / "checkpoint.pt")])
    assert resumed.logdir == tmp_path / "cut"
    assert resumed.history["loss"] == full.history["loss"]  # bitwise: same floats
    assert _scalars(tmp_path / "cut", "loss") == _scalars(tmp_path / "full", "loss")
    assert sorted(_scalars(tmp_path / "cut", "loss")) == list(range(1, 9))  # step: iterations done (one "episode" each)


def test_checkpoint_loads_with_weights_only_and_is_written_before_the_first_iteration(tmp_path):
    run = _noisy_regression(["--logdir", str(tmp_path)], stop_after=1)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 0 and state["config"] == {"experiment": "toy", "seed": 0, "lr": 0.05}
    assert set(state["state"]) == {"model", "optim"}
    assert run.checkpoint_path == tmp_path / "checkpoint.pt"
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write leaves no temporary behind


def test_missing_and_corrupted_checkpoints_give_clear_errors(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "nothing.pt")
    with pytest.raises(SystemExit):
        _noisy_regression(["--resume", str(tmp_path)])
    assert "argument --resume: no checkpoint file" in capsys.readouterr().err
    save_checkpoint(tmp_path / "checkpoint.pt", {"iteration": 3})
    data = (tmp_path / "checkpoint.pt").read_bytes()
    (tmp_path / "checkpoint.pt").write_bytes(data[: len(data) // 2])  # truncated, as by a crash mid-write
    with pytest.raises(ValueError, match="corrupted"):
        load_checkpoint(tmp_path / "checkpoint.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not an mpskills training checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_resume_refuses_other_settings(tmp_path):
    _noisy_regression(["--logdir", str(tmp_path), "--seed", "1"], stop_after=2)
    with pytest.raises(RunError, match="argument --resume: the checkpoint was made with other settings.*seed"):
        _noisy_regression(["--resume", str(tmp_path), "--seed", "2"])


def test_a_script_reports_a_refused_resume_as_an_argparse_error(tmp_path, capsys):
    """train/primitives.py resumed with another --batch: exit status 2 and '<prog>: error: argument --resume: ...'
    (h-C's audit: a ValueError traceback)."""
    from train import primitives

    base = ["--methods", "rwr", "--horizon", "10", "--no-progress", "--json"]
    primitives.main([*base, "--batch", "2", "--episodes", "2", "--logdir", str(tmp_path)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        primitives.main([*base, "--batch", "4", "--episodes", "8", "--resume", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "train/primitives.py: error: argument --resume: the checkpoint was made with other settings (batch" \
        in capsys.readouterr().err
    with pytest.raises(ValueError, match="not a RunError"), usage_errors(make_parser("toy", None)):
        raise ValueError("not a RunError")  # other errors pass through


def test_seed_and_device_are_checked_by_the_parser():
    """--seed: numpy's legacy range [0, 2**32) (h-C: 2**32 passed, then np.random.seed raised); --device: one that
    cannot hold a tensor here (meta; mps where there is none) is refused before a logdir is claimed."""
    parser = make_parser("toy", None)
    assert parser.parse_args(["--seed", str(2**32 - 1)]).seed == 2**32 - 1
    for argv in (["--seed", str(2**32)], ["--seed", "-1"], ["--device", "meta"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
    if not torch.backends.mps.is_available():
        with pytest.raises(SystemExit):
            parser.parse_args(["--device", "mps"])
    assert parser.parse_args(["--device", "cpu"]).device == torch.device("cpu")


def test_rng_capture_round_trip():
    generator = torch.Generator().manual_seed(3)
    state = capture_rng({"g": generator})
    first = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=generator))
    restore_rng(state, {"g": generator})
    second = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=generator))
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert first[2] == second[2] and torch.equal(first[3], second[3])
    with pytest.raises(ValueError, match="no state for generator 'h'"):
        restore_rng(state, {"h": generator})


def test_cli_validation_and_json_line(tmp_path, capsys):
    parser = make_parser("toy", None, iterations=3)
    with pytest.raises(SystemExit):
        parser.parse_args(["--iterations", "0"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--device", "nonsense"])
    _noisy_regression(["--logdir", str(tmp_path), "--json", "--iterations", "3"])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last) == {"loss", "wall_s", "logdir"} and last["logdir"] == str(tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text())["loss"] == last["loss"]


def test_tball_script_end_to_end_and_resume(tmp_path):
    """train/tball.py on a tiny budget; a run cut after one iteration and resumed equals the uninterrupted one."""
    from train import tball

    tiny = ["--batch", "3", "--eval-episodes", "2", "--eval-every", "1", "--n-basis", "4", "--no-progress",
            "--checkpoint-every", "1", "--horizon", "8"]
    full = tball.main(tiny + ["--episodes", "6", "--logdir", str(tmp_path / "full"), "--json"])
    assert set(full) >= {"success_rate", "imitation_success_rate", "episodes", "wall_s", "distance"}
    assert full["episodes"] == 6 and 0 <= full["success_rate"] <= 1
    tball.main(tiny + ["--episodes", "3", "--logdir", str(tmp_path / "cut")])
    resumed = tball.main(tiny + ["--episodes", "6", "--resume", str(tmp_path / "cut")])
    assert resumed["success_rate"] == full["success_rate"] and resumed["distance"] == full["distance"]
    gains = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)["state"]["controller"]
    assert gains["kp"].unique().item() == 400.0 and gains["kd"].unique().item() == 40.0  # the controller's gains
    for tag in ("return/mean", "eval/success_rate", "eval/distance"):
        assert _scalars(tmp_path / "cut", tag) == _scalars(tmp_path / "full", tag)
    assert sorted(_scalars(tmp_path / "full", "return/mean")) == [3, 6]  # x-axis: learning episodes
    assert sorted(_scalars(tmp_path / "full", "eval/success_rate")) == [0, 3, 6]  # step 0: the imitation
    assert _scalars(tmp_path / "full", "eval/success_rate")[0] == full["imitation_success_rate"]
    events = EventAccumulator(str(tmp_path / "full"), size_guidance={"images": 0})
    events.Reload()
    assert "swing/joints" in events.Tags()["images"]  # the trajectory figure; the video needs offscreen GL
    if "swing/video" in events.Tags()["images"]:
        assert events.Images("swing/video")[-1].encoded_image_string[:6] == b"GIF89a"


@pytest.mark.parametrize("method", ["enac", "natural_pg", "reinforce", "fd", "rwr", "power"])
def test_tball_every_method_runs_logs_checkpoints_and_resumes(tmp_path, method):
    """`train/tball.py --method M` on a tiny budget: TensorBoard labels the method, the checkpoint holds its
    state, and a run cut after one iteration and resumed gives the uninterrupted curve."""
    from train import tball

    assert method in tball.METHODS
    tiny = ["--method", method, "--batch", "3", "--eval-episodes", "2", "--n-basis", "4", "--no-progress",
            "--checkpoint-every", "1", "--horizon", "8", "--video-every", "-1"]
    full = tball.main(tiny + ["--episodes", "6", "--logdir", str(tmp_path / "full")])
    assert full["algo"] == method and full["episodes"] == 6 and 0 <= full["success_rate"] <= 1
    checkpoint = load_checkpoint(tmp_path / "full")
    assert checkpoint["iteration"] == 2 and checkpoint["config"]["algo"] == method
    tball.main(tiny + ["--episodes", "3", "--logdir", str(tmp_path / "cut")])
    tball.main(tiny + ["--episodes", "6", "--resume", str(tmp_path / "cut")])
    assert _scalars(tmp_path / "cut", "return/mean") == _scalars(tmp_path / "full", "return/mean")
    assert sorted(_scalars(tmp_path / "full", "return/mean")) == [3, 6]
    events = EventAccumulator(str(tmp_path / "cut"))
    events.Reload()
    labels = [event.tensor_proto.string_val[0].decode() for event in events.Tensors("method/text_summary")]
    assert len(labels) == 1 and f"{method} (" in labels[0]


def test_tball_refuses_a_setting_of_another_method():
    from train import tball

    with pytest.raises(SystemExit):
        tball.main(["--method", "rwr", "--kl-bound", "1.0"])
    with pytest.raises(SystemExit):
        tball.main(["--ess-fraction", "0.5"])


def test_tball_kl_bound_takes_a_number_or_adaptive(capsys):
    from train import tball

    parse = tball.build_parser().parse_args
    assert tball._kl_bound(parse(["--kl-bound", "2.5"])) == 2.5
    assert tball._kl_bound(parse(["--kl-bound", "adaptive"])) is None  # the learner adapts its own bound
    assert tball._kl_bound(parse([])) == 4.0
    for bad in ("0", "-1", "nan", "auto"):
        with pytest.raises(SystemExit):
            parse(["--kl-bound", bad])
        assert "argument --kl-bound: expected a finite number > 0 or adaptive" in capsys.readouterr().err


def test_primitives_script_compares_every_method(tmp_path):
    """train/primitives.py on a tiny budget: one TensorBoard run per method, the combined PNG, the JSON line."""
    from train import primitives

    result = primitives.main(["--episodes", "4", "--batch", "4", "--horizon", "10", "--no-progress",
                              "--logdir", str(tmp_path), "--json"])
    methods = sorted(primitives.METHODS)
    assert sorted(result["returns"]) == methods and result["episodes"] == 4
    assert 0 <= result["success_rate"] <= 1 and (tmp_path / "learning_curves.png").stat().st_size > 1000
    for method in methods:
        assert sorted(_scalars(tmp_path / method, "eval/return")) == [0, 4]  # the initial policy, one iteration
        assert load_checkpoint(tmp_path / method)["iteration"] == 1
        assert (tmp_path / method / "skill.pt").is_file()


def test_primitives_refuses_a_horizon_without_a_via_step(capsys):
    """`--horizon 1` raised a traceback from the task's constructor, naming via_time (a setting the CLI does not
    offer): half of one 10 ms step rounds to control step 0. Reference: the task itself, which builds from 2 steps."""
    from mpskills.sim import make_env
    from train import primitives

    with pytest.raises(ValueError, match="via_time"):
        make_env("via_point", robot="planar3", num_envs=1, horizon=1)
    assert make_env("via_point", robot="planar3", num_envs=1, horizon=2).via_step == 1
    with pytest.raises(SystemExit) as exit_:
        primitives.build_parser().parse_args(["--horizon", "1"])
    assert exit_.value.code == 2
    assert "argument --horizon: the via point at half time needs at least 2 control steps, got 1" in capsys.readouterr().err
    assert primitives.build_parser().parse_args(["--horizon", "2"]).horizon == 2


def test_primitives_refuses_a_method_named_twice(tmp_path, capsys):
    """`--methods enac enac` ran enac, then raised a traceback on its second run ('--logdir: <logdir>/enac is not
    empty; continue its run with --resume <logdir>/enac', a resume the script refuses): now an argparse error before
    anything runs."""
    from train import primitives

    with pytest.raises(SystemExit) as exit_:
        primitives.main(["--methods", "enac", "rwr", "enac", "--logdir", str(tmp_path / "run")])
    assert exit_.value.code == 2 and not (tmp_path / "run").exists()
    assert "argument --methods: enac named more than once" in capsys.readouterr().err
    assert primitives.build_parser().parse_args(["--methods", "rwr", "enac"]).methods == ["rwr", "enac"]


def test_osc_resumed_after_it_finished_logs_no_second_figures(tmp_path):
    """A finished osc run resumed (it reports its saved summary, nothing re-run) logged its two figures again at
    `--iterations`' last step: with --iterations 1 after 2, at step 16 beside those of step 32, the figures of the
    2-iteration controller labelled as the 1-iteration one's. Reference: the finished run's own figures."""
    from train import osc

    tiny = ["--states", "8", "--actions", "2", "--models", "2", "--video-every", "-1", "--no-progress"]
    done = osc.main(tiny + ["--iterations", "2", "--logdir", str(tmp_path)])
    tags = ("figures/fig2b_figure8", "figures/fig2d_torques")

    def figures():
        events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
        events.Reload()
        return {tag: [event.step for event in events.Images(tag)] for tag in tags}

    assert figures() == {tag: [32] for tag in tags}  # 8 states x 2 actions per iteration
    assert osc.main(tiny + ["--iterations", "1", "--resume", str(tmp_path)]) == done
    assert figures() == {tag: [32] for tag in tags}


def test_osc_refuses_more_local_models_than_path_states(capsys):
    """`train/osc.py --models 500` ended in a traceback from k-means ('points, k: expected [N, d] points and 1 <= k <= N,
    got (200, 3) and 500'): the centres are drawn from the analytical cycle's 200 states (the figure-8 task's horizon,
    the reference here)."""
    from mpskills.sim import make_env
    from train import osc

    steps = make_env("figure8", robot="arm7", num_envs=1).horizon
    assert osc.parse_args(["--robot", "arm7", "--models", str(steps)]).models == steps
    with pytest.raises(SystemExit) as exit_:
        osc.parse_args(["--robot", "arm7", "--models", str(steps + 1)])
    assert exit_.value.code == 2
    assert (f"argument --models: the local models are centred on the {steps} states of the analytical figure-8 "
            f"cycle, so at most {steps}; got {steps + 1}") in capsys.readouterr().err


def test_power_resume_restores_its_kept_episodes(tmp_path):
    """PoWER keeps its best episodes between updates; a resumed run must get them back (AttributeState)."""
    from train import tball

    tiny = ["--algo", "power", "--batch", "3", "--eval-episodes", "2", "--n-basis", "4", "--no-progress",
            "--checkpoint-every", "1", "--horizon", "8", "--video-every", "-1"]
    full = tball.main(tiny + ["--episodes", "9", "--logdir", str(tmp_path / "full")])
    tball.main(tiny + ["--episodes", "3", "--logdir", str(tmp_path / "cut")])
    assert load_checkpoint(tmp_path / "cut")["state"]["learner"]["kept_theta"].shape == (3, 28)
    tball.main(tiny + ["--episodes", "9", "--resume", str(tmp_path / "cut")])
    assert _scalars(tmp_path / "cut", "return/mean") == _scalars(tmp_path / "full", "return/mean")
    assert full["episodes"] == 9


# ------------------------------------------------------------------ configuration, backends, flags, packaging

def test_run_logs_its_configuration_and_final_figures_to_text_and_hparams(tmp_path):
    """The Text tab holds the configuration table at step 0; the HParams tab the parsed flags and the final figures."""
    from tensorboard.plugins.hparams import plugin_data_pb2

    run = _noisy_regression(["--logdir", str(tmp_path), "--iterations", "2"])
    events = EventAccumulator(str(tmp_path), size_guidance={"tensors": 0, "scalars": 0})
    events.Reload()
    (config,) = events.Tensors("config/text_summary")
    table = config.tensor_proto.string_val[0].decode()
    assert config.step == 0 and "| lr | `0.05` |" in table and "| iterations | `2` |" in table
    assert _scalars(tmp_path, "hparams/loss") == {2: pytest.approx(run.history["loss"][-1], rel=1e-6)}  # float32
    content = events.SummaryMetadata("_hparams_/session_start_info").plugin_data.content
    start = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info
    assert start.hparams["lr"].number_value == 0.05 and start.hparams["seed"].number_value == 0
    assert start.hparams["logdir"].string_value == str(tmp_path)


def _primitives(tmp_path, name, episodes, *argv):
    from train import primitives

    return primitives.main(["--methods", "enac", "--batch", "4", "--episodes", str(episodes), "--horizon", "10",
                            "--no-progress", "--checkpoint-every", "1", *argv])


def test_primitives_gives_the_same_run_on_the_local_and_the_multiprocess_backend(tmp_path):
    """Two spawned workers with 2 episodes each collect the episodes one local env of 4 does (each drawn from its
    global number's key), here against a local run cut after one batch and resumed (its collector then numbers from
    batch 1): the same summary (4 decimals) and the same history to rtol 1e-7. Not bitwise: the policy computes a
    worker's episodes together (the DMP rollout is one matrix product over them, the controller a batched solve),
    and BLAS rounds a product over 2 rows differently from one over 4 (1e-16 relative per operation; after two
    learner updates through 10 simulated steps 1e-11 to 2e-10, measured). A wrong episode numbering on resume
    would repeat batch 0's episodes: differences of order 1."""
    workers = _primitives(tmp_path, "multiprocess", 8, "--logdir", str(tmp_path / "multiprocess"), "--backend",
                          "multiprocess", "--workers", "2")
    _primitives(tmp_path, "local", 4, "--logdir", str(tmp_path / "local"))
    local = _primitives(tmp_path, "local", 8, "--resume", str(tmp_path / "local"))
    for key in ("returns", "via_errors", "goal_errors", "success_rate", "episodes"):
        assert workers[key] == local[key], key
    histories = [load_checkpoint(tmp_path / name / "enac")["history"] for name in ("local", "multiprocess")]
    assert sorted(histories[0]) == sorted(histories[1]) and len(histories[0]["return/mean"]) == 2
    for tag, curve in histories[0].items():
        assert histories[1][tag] == pytest.approx(curve, rel=1e-7, abs=1e-12), tag


@pytest.mark.parametrize("argv, flag", [
    (["--workers", "2"], "--workers"),  # local collects in this process
    (["--backend", "multiprocess", "--ray-address", "auto"], "--ray-address"),
    (["--backend", "ray", "--workers", "3", "--batch", "50"], "--workers"),  # 50 episodes do not split over 3
    (["--sigma-x", "0.02"], "--sigma-x"),  # task-space exploration in joint space
    (["--space", "task", "--sigma-q", "0.1"], "--sigma-q"),
    (["--space", "task", "--osc-states", "64"], "--osc-states"),  # a learned-controller flag, analytic controller
    (["--space", "task", "--controller", "learned", "--backend", "multiprocess"], "--backend"),
    (["--method", "rwr", "--kl-bound", "1.0"], "--kl-bound"),
])
def test_tball_refuses_flags_its_setting_does_not_use(argv, flag, capsys):
    from train import tball

    with pytest.raises(SystemExit) as exit_:
        tball.build_parser().parse_args(argv)
    assert exit_.value.code == 2 and f"argument {flag}:" in capsys.readouterr().err


def test_scripts_offer_only_the_flags_they_honour(capsys):
    """osc.py runs no episodes and keeps MuJoCo's models on CPU; primitives.py renders no video."""
    from train import osc, primitives, tball

    for parse, argv in ((osc.parse_args, ["--episodes", "10"]), (osc.parse_args, ["--device", "cpu"]),
                        (primitives.build_parser().parse_args, ["--video-every", "1"])):
        with pytest.raises(SystemExit):
            parse(argv)
        assert f"unrecognized arguments: {' '.join(argv)}" in capsys.readouterr().err
    args = tball.build_parser().parse_args(["--backend", "ray"])
    assert args.workers == 2 and args.ray_address is None and args.sigma_q == 0.08 and args.sigma_x is None


def test_packaging_lists_every_package_and_an_entry_point_per_script():
    """pyproject.toml names its packages (train/ installs as mpskills_train): none may be missing, and every
    console script resolves to a function of mpskills_train's namesake `train`."""
    import tomllib
    from pathlib import Path

    import setuptools

    import train

    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())
    packages = project["tool"]["setuptools"]["packages"]
    assert sorted(packages) == sorted(setuptools.find_packages(str(root), include=["mpskills*"]) + ["mpskills_train"])
    assert project["tool"]["setuptools"]["package-dir"] == {"mpskills_train": "train"}
    scripts = project["project"]["scripts"]
    assert set(scripts) == {"mpskills-train-tball", "mpskills-train-primitives", "mpskills-train-osc",
                            "mpskills-train-ball-in-cup", "mpskills-evaluate"}
    for name, target in scripts.items():
        module, function = target.split(":")
        assert module == "mpskills_train" and callable(getattr(train, function)), name
        assert (root / "train" / f"{function.removesuffix('_cli')}.py").is_file(), name



def test_installed_scripts_name_themselves_by_their_console_script():
    """Imported as the installed package `mpskills_train`, every script's usage line and errors name the console
    script that pyproject.toml installs for it (`mpskills-train-tball`, ...), not a `train/*.py` path the user does
    not have; from the checkout they name the file."""
    import importlib
    import importlib.util
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    scripts = tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"]
    spec = importlib.util.spec_from_file_location("mpskills_train", root / "train" / "__init__.py",
                                                  submodule_search_locations=[str(root / "train")])
    sys.modules["mpskills_train"] = package = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(package)
        for console, target in scripts.items():
            script = target.split(":")[1].removesuffix("_cli")
            assert importlib.import_module(f"mpskills_train.{script}").build_parser().prog == console, script
            assert importlib.import_module(f"train.{script}").build_parser().prog == f"train/{script}.py", script
    finally:  # this test's copy of the scripts leaves with it
        for name in [name for name in sys.modules if name.partition(".")[0] == "mpskills_train"]:
            del sys.modules[name]

def test_evaluate_counts_the_success_rate_exactly():
    """45 successes of 50 are a rate of exactly 0.9 (float64 k / N), which a `>= 0.9` target counts as reached; the
    float32 mean was 0.89999998 and counted as a miss (ball-in-a-cup's `episodes_to_90`)."""
    from tensordict import TensorDict

    from train.ball_in_cup import _episodes_to
    from train.common import evaluate

    class Episodes:  # the env's rollout as evaluate reads it: final-step "success" and the metric [N, T, 1]
        horizon = 2

        def rollout(self, steps, policy, break_when_any_done):
            success = (torch.arange(50) < 45).reshape(50, 1, 1).expand(50, steps, 1)
            return TensorDict({"next": {"success": success, "catch": success.float()}}, batch_size=[50, steps])

    result = evaluate(Episodes(), None, "catch")
    assert result["success_rate"] == 0.9 and torch.tensor(45 / 50, dtype=torch.float32).item() < 0.9
    assert _episodes_to({"eval/episodes": [20, 40], "eval/success_rate": [0.88, result["success_rate"]]}, 0.9) == 40
