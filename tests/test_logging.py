"""TensorBoard logger: scalars, histograms, figures and videos read back from the event files."""

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mujoco
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from mpskills.logging import TensorBoardLogger, render_frames

_SCENE = """
<mujoco>
  <worldbody>
    <light pos="0 0 3"/>
    <camera name="front" pos="0 -1.5 0.3" xyaxes="1 0 0 0 0 1"/>
    <body><joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.05" rgba="1 0 0 1"/></body>
  </worldbody>
</mujoco>
"""


def _events(logdir):
    accumulator = EventAccumulator(str(logdir), size_guidance={"images": 0, "histograms": 0, "scalars": 0})
    accumulator.Reload()
    return accumulator


def test_scalars_histograms_figures_and_video_round_trip(tmp_path):
    frames = np.zeros((4, 16, 24, 3), dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(4)[:, None, None] * 60
    with TensorBoardLogger(tmp_path) as logger:
        for step in range(3):
            logger.log_scalars({"return/mean": 0.5 * step, "return/std": 1.0}, step)
        logger.log_histograms({"weights": torch.arange(10.0, dtype=torch.float64)}, 2)
        figure, axes = plt.subplots()
        axes.plot([0, 1], [0, 1])
        logger.log_figure("trajectory", figure, 2)
        logger.log_video("video/policy", frames, 2, fps=10)
    events = _events(tmp_path)
    assert [e.value for e in events.Scalars("return/mean")] == pytest.approx([0.0, 0.5, 1.0])
    assert [e.step for e in events.Scalars("return/std")] == [0, 1, 2]
    histogram = events.Histograms("params/weights")[0].histogram_value
    assert (histogram.min, histogram.max, histogram.num, histogram.sum) == (0.0, 9.0, 10, 45.0)
    assert events.Images("trajectory")[0].encoded_image_string[:4] == b"\x89PNG"
    video = events.Images("video/policy")[0]
    assert (video.width, video.height) == (24, 16)
    assert video.encoded_image_string[:6] == b"GIF89a"
    from PIL import Image

    gif = Image.open(io.BytesIO(video.encoded_image_string))
    assert gif.n_frames == 4


def test_a_histogram_of_nan_is_left_out_with_a_warning(tmp_path):
    """Parameters that diverged to NaN had their histogram dropped without a word (TensorBoard cannot bin NaN: numpy
    raises 'autodetected range of [nan, nan] is not finite'); now a RuntimeWarning names the tensor, and the finite
    ones beside it are logged."""
    weights = torch.tensor([0.0, float("nan"), 1.0, float("inf")])
    with pytest.raises(ValueError, match="not finite"):
        np.histogram(weights.numpy())
    with TensorBoardLogger(tmp_path) as logger, pytest.warns(
            RuntimeWarning, match=r"params/w at step 3 holds 2 of 4 values that are NaN or inf"):
        logger.log_histograms({"w": weights, "b": torch.ones(2)}, 3)
    assert _events(tmp_path).Tags()["histograms"] == ["params/b"]


def test_video_rejects_wrong_shape(tmp_path):
    with TensorBoardLogger(tmp_path) as logger, pytest.raises(ValueError, match="frames"):
        logger.log_video("v", np.zeros((4, 16, 24)), 0)


def test_gif_plays_at_its_real_speed_above_50_fps():
    """fps=100 (a 10 ms control step shown in real time) gave 1-centisecond frame delays, which browsers play at 10 cs
    (a 10x slow-motion video in TensorBoard), and fps=500 none at all. Reference: the clip's real length, T / fps, and
    the browsers' shortest delay, 2 cs; up to 50 fps every frame is kept as before."""
    from PIL import Image

    from mpskills.logging import gif_bytes

    frames = np.zeros((60, 4, 4, 3), dtype=np.uint8)
    frames[:, 0, 0, 0] = np.arange(60) * 4  # every frame differs (a GIF merges equal neighbours)

    def delays(fps):
        gif = Image.open(io.BytesIO(gif_bytes(frames, fps=fps)))
        found = []
        for t in range(gif.n_frames):
            gif.seek(t)
            found.append(gif.info["duration"])
        return found

    for fps, expected in ((25, [40] * 60), (50, [20] * 60), (100, [20] * 30), (60, [30] * 30), (500, [20] * 6)):
        found = delays(fps)
        assert found == expected, fps
        assert sum(found) == pytest.approx(1000 * len(frames) / fps, rel=0.12)  # 60 fps: 30 ms for 33.3
    with pytest.raises(ValueError, match="fps: expected a finite number > 0, got 0"):
        gif_bytes(frames, fps=0)


def test_video_frames_follow_summarywriters_image_convention():
    """Float frames in [0, 1] (SummaryWriter.add_image's convention) were cast to uint8, all black; integers above 255
    wrapped (300 became 44). Reference: torch's own image summary of each float frame, decoded, pixel for pixel; the
    GIF of int64 frames equals that of the same frames in uint8; values outside the ranges are refused."""
    from PIL import Image
    from torch.utils.tensorboard.summary import image

    from mpskills.logging import gif_bytes

    levels = np.array([0.0, 0.3, 0.62, 1.0])  # four colours: the GIF's palette holds them exactly
    floats = levels[(np.arange(2 * 6 * 8 * 3).reshape(2, 6, 8, 3) + np.arange(2)[:, None, None, None]) % 4]
    gif = Image.open(io.BytesIO(gif_bytes(floats)))
    for t, frame in enumerate(floats):
        png = image("frame", frame, dataformats="HWC").value[0].image.encoded_image_string
        gif.seek(t)
        assert np.array_equal(np.asarray(gif.convert("RGB")), np.asarray(Image.open(io.BytesIO(png)).convert("RGB")))
    pixels = (floats * 255).astype(np.uint8)
    assert gif_bytes(pixels.astype(np.int64)) == gif_bytes(pixels)
    for bad, found in ((pixels.astype(np.int64) + 45, r"int64 values in \[45, 300\]"),
                       (2.0 * floats, r"float64 values in \[0.0, 2.0\]"), (np.full((1, 2, 2, 3), np.nan), "nan"),
                       (np.ones((1, 2, 2, 3), dtype=bool), "dtype bool")):
        with pytest.raises(ValueError, match=r"frames: expected uint8 RGB \(integers in 0..255, or floats in \[0, 1\]\)"
                                             rf", got .*{found}"):
            gif_bytes(bad)


def test_hparams_take_numpy_and_tensor_numbers_as_numbers(tmp_path):
    """A configuration from numpy or torch (np.int64(3), np.float32(0.5), np.bool_, a 0-d tensor) reached the HParams
    tab as text ("3", "0.5", "True", "tensor(0.2500)"), which it can neither sort nor plot. Reference: the session of the
    same values as Python numbers."""
    from pathlib import Path

    from tensorboard.plugins.hparams import plugin_data_pb2

    def session(config, logdir):
        with TensorBoardLogger(logdir) as logger:
            logger.log_hparams(config, {"return": np.float32(1.5)}, 3)
        content = _events(logdir).SummaryMetadata("_hparams_/session_start_info").plugin_data.content
        return dict(plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info.hparams)

    given = session({"n": np.int64(3), "lr": np.float32(0.5), "flag": np.bool_(True), "kl": torch.tensor(0.25),
                     "logdir": Path("runs/x"), "methods": ["enac", "rwr"]}, tmp_path / "given")
    plain = session({"n": 3, "lr": 0.5, "flag": True, "kl": 0.25, "logdir": "runs/x", "methods": "['enac', 'rwr']"},
                    tmp_path / "plain")
    assert given == plain and (given["n"].number_value, given["lr"].number_value) == (3, 0.5)


def test_purge_step_discards_events_after_resume_point(tmp_path):
    """Also in TensorBoard's Python loader (plugin_event_accumulator, `tensorboard --load_fast=false`), which purges
    only at a directory's second session start: it showed the interrupted run's steps 3 and 4 beside the resumed ones
    (0, 1, 2, 3, 4, 3, 4, 5) when the first writer had not marked its start."""
    from tensorboard.backend.event_processing import plugin_event_accumulator
    from tensorboard.util import tensor_util

    with TensorBoardLogger(tmp_path) as logger:
        for step in range(5):
            logger.log_scalars({"x": step}, step)
    with TensorBoardLogger(tmp_path, purge_step=3) as logger:
        for step in range(3, 6):
            logger.log_scalars({"x": 10 * step}, step)
    expected = [(0, 0), (1, 1), (2, 2), (3, 30), (4, 40), (5, 50)]
    assert [(e.step, e.value) for e in _events(tmp_path).Scalars("x")] == expected
    loader = plugin_event_accumulator.EventAccumulator(str(tmp_path), size_guidance={"tensors": 0})
    loader.Reload()
    assert [(e.step, tensor_util.make_ndarray(e.tensor_proto).item()) for e in loader.Tensors("x")] == expected



def test_a_resumed_logger_is_read_after_the_files_it_continues(tmp_path):
    """TensorBoard reads a directory's event files in name order and drops the events of a file that go back in step
    from those read before it. An interrupted run's file of the current second named after a resumed one's (here
    the pid part "zzzz" sorts after any pid) made the resumed steps vanish: the new file now begins with a later
    second, and both loaders read the resumed steps after the old ones."""
    import socket
    import time

    from tensorboard.backend.event_processing import plugin_event_accumulator

    while time.time() % 1 > 0.5:  # the whole test within one second of the clock, as a quick resume is
        time.sleep(0.05)
    with TensorBoardLogger(tmp_path) as logger:
        for step in range(3):
            logger.log_scalars({"x": step}, step)
    old = next(tmp_path.glob("events.out.tfevents.*"))
    second = old.name.split(".")[3]
    renamed = old.with_name(f"events.out.tfevents.{second}.{socket.gethostname()}.zzzz.0")
    old.rename(renamed)
    with TensorBoardLogger(tmp_path, purge_step=2) as logger:
        for step in range(2, 5):
            logger.log_scalars({"x": 10 * step}, step)
    (new,) = set(tmp_path.glob("events.out.tfevents.*")) - {renamed}
    assert new.name > renamed.name and int(new.name.split(".")[3]) > int(second)
    expected = [(0, 0), (1, 1), (2, 20), (3, 30), (4, 40)]
    assert [(e.step, e.value) for e in _events(tmp_path).Scalars("x")] == expected
    loader = plugin_event_accumulator.EventAccumulator(str(tmp_path), size_guidance={"tensors": 0})
    loader.Reload()
    assert [e.step for e in loader.Tensors("x")] == [0, 1, 2, 3, 4]

def test_a_second_logger_without_purge_step_appends(tmp_path):
    """Only a new directory's logger marks a session start: one opened later on the same directory without purge_step
    adds events and discards none (in either loader)."""
    from tensorboard.backend.event_processing import plugin_event_accumulator

    with TensorBoardLogger(tmp_path) as logger:
        logger.log_scalars({"x": 1.0}, 5)
    with TensorBoardLogger(tmp_path) as logger:
        logger.log_scalars({"y": 2.0}, 0)
    events = _events(tmp_path)
    assert [e.step for e in events.Scalars("x")] == [5] and [e.step for e in events.Scalars("y")] == [0]
    loader = plugin_event_accumulator.EventAccumulator(str(tmp_path), size_guidance={"tensors": 0})
    loader.Reload()
    assert [e.step for e in loader.Tensors("x")] == [5] and [e.step for e in loader.Tensors("y")] == [0]


def test_render_frames_match_the_model_pose():
    model = mujoco.MjModel.from_xml_string(_SCENE)
    qpos = torch.tensor([[0.0], [np.pi / 2]])
    frames = render_frames(model, qpos, width=64, height=48, camera="front")
    if frames is None:
        pytest.skip("no offscreen OpenGL on this machine")
    assert frames.shape == (2, 48, 64, 3) and frames.dtype == np.uint8
    # the red capsule points along +x at q=0 (right half of the image) and along -z at q=pi/2 (bottom half)
    red = (frames[..., 0].astype(int) - frames[..., 1]) > 60
    assert red[0][:, 36:].sum() > 5 * red[0][:, :28].sum()
    assert red[1][28:].sum() > 5 * red[1][:20].sum()
    with pytest.raises(ValueError, match="qpos"):
        render_frames(model, torch.zeros(3, 2))


def test_render_frames_larger_than_the_models_framebuffer():
    """1280 x 720 frames of a model with MuJoCo's default 640 x 480 offscreen framebuffer: render_frames returned None
    with 'offscreen rendering unavailable ... install libosmesa6' (mujoco.Renderer's ValueError about the framebuffer,
    taken for a missing OpenGL). Reference: the same scene whose XML declares a 1280 x 720 framebuffer, bitwise."""
    model = mujoco.MjModel.from_xml_string(_SCENE)
    if render_frames(model, [[0.0]], width=64, height=48) is None:
        pytest.skip("no offscreen OpenGL on this machine")
    declared = mujoco.MjModel.from_xml_string(_SCENE.replace(
        "<mujoco>", '<mujoco><visual><global offwidth="1280" offheight="720"/></visual>'))
    qpos = torch.tensor([[0.0], [np.pi / 2]])
    frames = render_frames(model, qpos, width=1280, height=720, camera="front")
    assert frames is not None and frames.shape == (2, 720, 1280, 3)
    assert np.array_equal(frames, render_frames(declared, qpos, width=1280, height=720, camera="front"))
    assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (640, 480)  # the model is left as it was


def test_render_without_opengl_warns_instead_of_crashing(monkeypatch):
    """No OpenGL context (what mujoco.Renderer raises without a display or OSMesa) gives a warning and None."""
    def no_context(*args, **kwargs):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", no_context)
    model = mujoco.MjModel.from_xml_string(_SCENE)
    with pytest.warns(RuntimeWarning, match="offscreen rendering unavailable"):
        assert render_frames(model, [[0.0]]) is None


def test_render_without_display_or_backend_warns_instead_of_aborting(monkeypatch):
    """MuJoCo on its GLFW backend (MUJOCO_GL unset or glfw when it was imported) and no display: GLFW would abort the
    process, so render_frames declines with a warning (which said "MUJOCO_GL was not set" also to whoever had set
    MUJOCO_GL=glfw)."""
    class GLFWContext:  # what mujoco.GLContext is when MuJoCo chose GLFW
        __module__ = "mujoco.glfw"

    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(mujoco, "GLContext", GLFWContext, raising=False)
    model = mujoco.MjModel.from_xml_string(_SCENE)
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    with pytest.warns(RuntimeWarning, match=r"MuJoCo chose GLFW when it was imported \(MUJOCO_GL unset or glfw\)"):
        assert render_frames(model, [[0.0]]) is None


def test_import_mpskills_selects_osmesa_on_a_headless_machine():
    """A new interpreter without MUJOCO_GL and display: `import mpskills` sets MUJOCO_GL=osmesa where libOSMesa is
    installed, before mujoco (imported after it) picks its backend; it leaves an explicit MUJOCO_GL alone."""
    import ctypes.util
    import os
    import subprocess
    import sys

    if ctypes.util.find_library("OSMesa") is None:
        pytest.skip("libOSMesa is not installed")
    code = "import os, mpskills, mujoco; print(os.environ.get('MUJOCO_GL'), mujoco.GLContext.__module__)"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["osmesa", "mujoco.osmesa"], out.stderr[-2000:]
    out = subprocess.run([sys.executable, "-c", code], env={**env, "MUJOCO_GL": "egl"}, capture_output=True,
                         text=True, timeout=120)
    assert out.stdout.split()[0] == "egl", out.stderr[-2000:]


def test_save_gif_writes_every_frame(tmp_path):
    from PIL import Image

    from mpskills.logging import save_gif

    frames = np.zeros((3, 8, 10, 3), dtype=np.uint8)
    frames[1, ..., 1] = 255
    save_gif(tmp_path / "clip.gif", frames, fps=10)
    gif = Image.open(tmp_path / "clip.gif")
    assert gif.n_frames == 3 and gif.size == (10, 8)
    gif.seek(1)
    assert np.asarray(gif.convert("RGB"))[0, 0].tolist() == [0, 255, 0]
    with pytest.raises(ValueError, match="frames"):
        save_gif(tmp_path / "bad.gif", np.zeros((2, 8, 10)))
