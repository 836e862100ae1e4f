"""mpskills: policy learning for motor skills (Peters & Schaal, ICONIP 2007) in PyTorch.

Importing the package selects MuJoCo's offscreen OpenGL backend on a headless machine: when ``MUJOCO_GL`` is
unset, there is no display (``DISPLAY``, ``WAYLAND_DISPLAY``) and ``libOSMesa`` is installed (found by
``ctypes.util.find_library``, as PyOpenGL finds it), it sets
``MUJOCO_GL=osmesa``, so videos render without setting it by hand. MuJoCo reads ``MUJOCO_GL`` once, when
``mujoco`` is first imported (``torchrl.envs`` imports it too); if that happened before ``import mpskills``,
nothing is changed (and ``mpskills.logging.render_frames`` declines with a warning where GLFW has no display).
"""

import ctypes.util
import os
import sys

__version__ = "0.1.0"


def _select_offscreen_gl() -> None:
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    if "mujoco" in sys.modules:  # too late: it has chosen its backend
        return
    if ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"


_select_offscreen_gl()
