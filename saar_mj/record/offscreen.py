"""The offscreen OpenGL context the video and snapshots render in.

``MUJOCO_GL`` selects MuJoCo's GL back end when mujoco is *imported*.  Importing this module
sets it to ``osmesa`` (and ``PYOPENGL_PLATFORM`` to match) when it is unset and mujoco has not
been imported yet; a program that imports mujoco earlier must choose it itself first.  OSMesa
needs the system library (Debian ``libosmesa6``) and PyOpenGL.
"""

from __future__ import annotations

import os
import sys

if "mujoco" not in sys.modules and not os.environ.get("MUJOCO_GL"):
    os.environ["MUJOCO_GL"] = "osmesa"
if os.environ.get("MUJOCO_GL", "").lower() == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import mujoco  # noqa: E402

from ..errors import InputError  # noqa: E402


def open_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except ValueError:
        raise
    except Exception as err:  # ImportError, RuntimeError, mujoco.FatalError: no usable GL context
        backend = os.environ.get("MUJOCO_GL", "") or "<unset>"
        raise InputError(
            f"video: cannot open an offscreen OpenGL context (MUJOCO_GL={backend}): {err}. "
            "Set MUJOCO_GL=osmesa (and PYOPENGL_PLATFORM=osmesa) before Python imports mujoco, and install "
            "the system OSMesa library (Debian: apt-get install libosmesa6) and PyOpenGL; "
            "or MUJOCO_GL=egl on a machine with a GPU.") from err


def set_flags(renderer: mujoco.Renderer, shadows: bool, reflections: bool) -> None:
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(reflections)
