"""TensorBoard logging for training runs: scalars, parameter histograms, figures and offscreen videos.

`TensorBoardLogger` wraps `torch.utils.tensorboard.SummaryWriter`; videos are encoded as animated GIF
image summaries with Pillow (TensorBoard's own `add_video` needs moviepy, which this stack does not
require), and `save_gif` writes the same frames to a file. A run's configuration goes to the Text tab (a
markdown table) and, with its final figures, to the HParams tab. `render_frames` renders a joint trajectory
of a MuJoCo model offscreen with `mujoco.Renderer` (`MUJOCO_GL=osmesa` on machines without a display or
GPU, which `import mpskills` selects by itself when OSMesa is installed); when no OpenGL context can be made
it warns and returns None, so a run without a renderer still trains and logs everything else.
"""

from __future__ import annotations

import glob
import io
import math
import os
import time
import warnings
from collections.abc import Iterable, Mapping

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import Summary, hparams

__all__ = ["TensorBoardLogger", "gif_bytes", "render_frames", "save_gif"]

_GIF_MAX_FPS = 50  # a 2-centisecond frame delay: browsers play shorter ones at 10 cs


def _check_frames(frames) -> np.ndarray:
    """`frames` `[T, H, W, 3]` as uint8 RGB: integers in 0..255 as they are, floats in [0, 1] times 255 (truncated, as
    `SummaryWriter.add_image` converts them); other values or dtypes are a ValueError."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"frames: expected a non-empty [T, H, W, 3] RGB array, got shape {frames.shape}")
    integer, floating = np.issubdtype(frames.dtype, np.integer), np.issubdtype(frames.dtype, np.floating)
    if integer and frames.min() >= 0 and frames.max() <= 255:
        return frames.astype(np.uint8)
    if floating and frames.min() >= 0.0 and frames.max() <= 1.0:  # False on NaN
        return (frames.astype(np.float32) * 255).astype(np.uint8)
    found = f"{frames.dtype} values in [{frames.min()}, {frames.max()}]" if integer or floating else f"dtype {frames.dtype}"
    raise ValueError(f"frames: expected uint8 RGB (integers in 0..255, or floats in [0, 1]), got {found}")


def gif_bytes(frames, *, fps: float = 25.0) -> bytes:
    """`frames` `[T, H, W, 3]` (uint8 RGB; or floats in [0, 1], as SummaryWriter's images) encoded as an animated,
    looping GIF playing `fps` frames per second.

    A GIF's frame delays are whole centiseconds, and browsers (TensorBoard's page too) play a delay under 2 cs as
    10 cs; so above 50 fps every k-th frame is kept, `k = ceil(fps / 50)`, each shown for `k / fps` seconds (rounded
    to centiseconds): the clip keeps its real speed.
    """
    from PIL import Image

    if not 0 < fps < math.inf:
        raise ValueError(f"fps: expected a finite number > 0, got {fps}")
    every = math.ceil(fps / _GIF_MAX_FPS - 1e-9)  # 1 up to 50 fps (1e-9: a computed 50.000000001 is 50)
    images = [Image.fromarray(frame) for frame in _check_frames(frames)[::every]]
    delay_cs = max(100 // _GIF_MAX_FPS, round(100 * every / fps))
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=10 * delay_cs, loop=0)
    return buffer.getvalue()


def save_gif(path: str | os.PathLike, frames, *, fps: float = 25.0) -> None:
    """Write `frames` `[T, H, W, 3]` (uint8 RGB; or floats in [0, 1]) to `path` as an animated GIF."""
    data = gif_bytes(frames, fps=fps)
    with open(path, "wb") as file:
        file.write(data)


def _plain(value):
    """An hparam value TensorBoard takes (bool, int, float, str): numpy scalars and one-element tensors as the Python
    number they hold; paths, devices, lists, None as text."""
    if isinstance(value, np.generic) or isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    return value if isinstance(value, (bool, int, float, str)) else str(value)



def _wait_past(event_files: list[str]) -> None:
    """Return once the clock's second is past the newest of `event_files` (at most about a second from now).

    TensorBoard reads a directory's event files in the order of their names, `events.out.tfevents.<second>.<host>.
    <pid>.<counter>`, and drops the events of a file that go back in step from the ones read before it. A run
    resumed within the second its previous writer opened (in one process, a counter past 9 sorts before 9) could
    be read before that writer's file, and the resumed events dropped; a new file of a later second sorts after.
    A newest file more than a second ahead of the clock (a clock set back) is not waited for."""
    seconds = [int(part) for part in (os.path.basename(f).split(".")[3] for f in event_files) if part.isdigit()]
    if not seconds:
        return
    newest = max(seconds)
    while newest + 1 - time.time() > 0 and newest - time.time() < 1:
        time.sleep(newest + 1 - time.time())

class TensorBoardLogger:
    """One TensorBoard event directory for one run.

    `purge_step` (used when a run resumes from a checkpoint taken at that step) discards every event
    the interrupted run wrote at or after it, so the resumed curve continues the checkpointed one
    without duplicates. TensorBoard purges at a writer's session start (`SessionLog.START`, which
    `purge_step` writes); its Python loader (`tensorboard --load_fast=false`, and wherever its Rust
    data server is missing) takes a directory's first START for the run's beginning and purges only
    at later ones, so the logger of a directory without event files marks that beginning (a START at
    step 0, which discards nothing).
    """

    def __init__(self, logdir: str | os.PathLike, *, purge_step: int | None = None):
        self.logdir = os.fspath(logdir)
        existing = glob.glob(os.path.join(glob.escape(self.logdir), "events.out.tfevents.*"))
        if purge_step is None and not existing:
            purge_step = 0
        _wait_past(existing)
        self.writer = SummaryWriter(self.logdir, purge_step=purge_step)

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        """Write each `tag -> value` of `scalars` at `step` (tags with `/` group in TensorBoard)."""
        for tag, value in scalars.items():
            self.writer.add_scalar(tag, float(value), step)

    def log_histograms(self, tensors: Mapping[str, torch.Tensor] | Iterable[tuple[str, torch.Tensor]],
                       step: int, *, prefix: str = "params") -> None:
        """Histogram of each named tensor (e.g. `module.named_parameters()`) under `prefix/name`; an empty one is left
        out, and so is one holding NaN or inf (TensorBoard cannot bin it), with a RuntimeWarning naming it."""
        items = tensors.items() if isinstance(tensors, Mapping) else tensors
        for name, tensor in items:
            values = tensor.detach().to("cpu", torch.float64).reshape(-1)
            if values.numel() == 0:
                continue
            if not bool(torch.isfinite(values).all()):
                warnings.warn(f"log_histograms: {prefix}/{name} at step {step} holds "
                              f"{int((~torch.isfinite(values)).sum())} of {values.numel()} values that are NaN or inf; "
                              f"no histogram logged", RuntimeWarning, stacklevel=2)
                continue
            self.writer.add_histogram(f"{prefix}/{name}", values.numpy(), step)

    def log_figure(self, tag: str, figure, step: int) -> None:
        """Render a matplotlib figure into an image summary and close the figure."""
        self.writer.add_figure(tag, figure, step, close=True)

    def log_video(self, tag: str, frames: np.ndarray, step: int, *, fps: float = 25.0) -> None:
        """Write `frames` `[T, H, W, 3]` (uint8 RGB; or floats in [0, 1], as `SummaryWriter.add_image` takes them) as
        an animated GIF image summary."""
        frames = _check_frames(frames)
        height, width = frames.shape[1:3]
        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif_bytes(frames, fps=fps))
        self.writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def log_text(self, tag: str, text: str, step: int) -> None:
        """Markdown `text` in the Text tab."""
        self.writer.add_text(tag, text, step)

    def log_config(self, config: Mapping[str, object], step: int = 0, *, tag: str = "config") -> None:
        """A run's configuration as a markdown table `| setting | value |` in the Text tab."""
        rows = "\n".join(f"| {name} | `{value}` |" for name, value in config.items())
        self.log_text(tag, f"| setting | value |\n|---|---|\n{rows}", step)

    def log_hparams(self, config: Mapping[str, object], metrics: Mapping[str, float], step: int) -> None:
        """The run's `config` and final `metrics` in the HParams tab (one session: this run's directory).

        What `SummaryWriter.add_hparams` writes, but into this run's own event file (add_hparams opens a
        sub-directory per call); the metrics are also scalars `hparams/<name>` at `step`, where the tab reads them.
        """
        values = {name: _plain(value) for name, value in config.items()}
        tags = {f"hparams/{name}": float(value) for name, value in metrics.items()}
        writer = self.writer._get_file_writer()
        for summary in hparams(values, tags):
            writer.add_summary(summary, step)
        self.log_scalars(tags, step)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> "TensorBoardLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def render_frames(model, qpos, *, width: int = 320, height: int = 240, camera: str | int | None = None,
                  every: int = 1) -> np.ndarray | None:
    """Render the generalised positions `qpos` `[T, nq]` of MuJoCo `model` offscreen.

    Each frame sets `qpos`, runs the kinematics (`mj_forward`) and renders from `camera` (a named or
    indexed camera of the model; None is the free default camera). `every` keeps every n-th frame.
    A `width` or `height` beyond the model's offscreen framebuffer (`model.vis.global_.offwidth`,
    `offheight`; 640 x 480 unless its XML says otherwise) enlarges the framebuffer of this renderer
    (the model's settings are restored).
    Returns `[T', height, width, 3]` uint8, or None (with a warning) when no offscreen OpenGL context
    is available, including the case of MuJoCo's GLFW backend without a display (which would abort the
    process; MuJoCo picks GLFW when `MUJOCO_GL` was unset at its import and `import mpskills` found no
    OSMesa to select). The renderer is always closed.
    """
    import mujoco

    qpos = torch.as_tensor(qpos).detach().to("cpu", torch.float64).numpy()
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos: expected [T, nq={model.nq}], got shape {qpos.shape}")
    if every < 1:
        raise ValueError(f"every: expected a positive integer, got {every}")
    backend = getattr(getattr(mujoco, "GLContext", None), "__module__", None)  # what MuJoCo chose on import
    if backend == "mujoco.glfw" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # MuJoCo's GLFW context crashes the process (not an exception) without a display
        warnings.warn("offscreen rendering unavailable: MuJoCo chose GLFW when it was imported (MUJOCO_GL unset or "
                      "glfw) and there is no display; set MUJOCO_GL=osmesa (or egl) before importing mujoco, or install "
                      "libosmesa6, to log videos", RuntimeWarning)
        return None
    framebuffer = model.vis.global_
    offscreen = framebuffer.offwidth, framebuffer.offheight
    framebuffer.offwidth, framebuffer.offheight = max(offscreen[0], width), max(offscreen[1], height)
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as error:  # no display, no OSMesa/EGL: degrade to a warning
        warnings.warn(f"offscreen rendering unavailable ({type(error).__name__}: {error}); "
                      f"set MUJOCO_GL=osmesa and install libosmesa6 to log videos", RuntimeWarning)
        return None
    finally:
        framebuffer.offwidth, framebuffer.offheight = offscreen
    try:
        data = mujoco.MjData(model)
        frames = []
        for q in qpos[::every]:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            if camera is None:
                renderer.update_scene(data)
            else:
                renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)
