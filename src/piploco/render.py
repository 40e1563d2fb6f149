"""Render rollouts to MP4 or GIF with MuJoCo's offscreen renderer, headless.

Rendering opens its own offscreen OpenGL context, with the backend ``MUJOCO_GL`` names (``egl``:
Mesa's EGL, Debian packages ``libegl1`` and ``libegl-mesa0``, software rendering on a CPU machine, the
GPU's driver on a GPU machine; ``osmesa``: ``libosmesa6``; ``glfw``: a display). Unset, it is ``egl``
where no display is present and libEGL exists, else ``glfw``. Nothing is chosen at import, and the
environment is left as it is (PyOpenGL's ``PYOPENGL_PLATFORM`` aside, which EGL needs). MP4 is
encoded by the ffmpeg binary that the ``imageio-ffmpeg`` wheel ships (through mediapy); GIF by Pillow.

A rollout is a stack of ``qpos`` arrays: ``[T, nq]`` for one robot or ``[T, R, nq]`` for a few,
which are drawn side by side, each with a camera tracking its trunk.
"""

from __future__ import annotations

import ctypes.util
import os
from pathlib import Path

import mujoco
import numpy as np

FORMATS = (".mp4", ".gif")


class RenderError(RuntimeError):
    """Rendering is impossible here (no GL backend, bad path, bad shapes); the message is one line."""


def _check_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise RenderError(f"video path must end in {' or '.join(FORMATS)}, got {path.name!r}")
    if not path.parent.exists():
        raise RenderError(f"folder {path.parent} does not exist")
    return path


def _gl_context(mj_model: mujoco.MjModel, width: int, height: int):
    """(a current offscreen OpenGL context, its MuJoCo render context drawing offscreen): MUJOCO_GL's
    backend, else EGL without a display where libEGL exists, else GLFW. Each is imported only here
    (PyOpenGL fixes its platform on import)."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        headless = not os.environ.get("DISPLAY") and ctypes.util.find_library("EGL")
        backend = "egl" if headless else "glfw"
    if backend not in ("egl", "osmesa", "glfw"):
        raise RenderError(f"MUJOCO_GL must be egl, osmesa or glfw to render, got {backend!r}")
    gl = None
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        gl = GLContext(width, height)
        gl.make_current()
        con = mujoco.MjrContext(mj_model, mujoco.mjtFontScale.mjFONTSCALE_150)
    except Exception as e:  # the GL backend's own errors are long and varied
        if gl is not None:
            gl.free()
        raise RenderError(f"no OpenGL context (MUJOCO_GL={backend}): {str(e).splitlines()[0]}") from None
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
    return gl, con


def render_frames(
    mj_model: mujoco.MjModel,
    qpos: np.ndarray,
    width: int = 320,
    height: int = 240,
    distance: float = 1.6,
    elevation: float = -20.0,
    azimuth: float = 120.0,
) -> np.ndarray:
    """Frames [T, height, R * width, 3] uint8 of ``qpos`` [T, nq] or [T, R, nq]."""
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim == 2:
        qpos = qpos[:, None]
    if qpos.ndim != 3 or qpos.shape[-1] != mj_model.nq:
        raise RenderError(f"qpos must be [T, nq] or [T, R, nq] with nq = {mj_model.nq}, got {qpos.shape}")
    mj_model.vis.global_.offwidth = max(mj_model.vis.global_.offwidth, width)
    mj_model.vis.global_.offheight = max(mj_model.vis.global_.offheight, height)
    gl, con = _gl_context(mj_model, width, height)
    data, scene = mujoco.MjData(mj_model), mujoco.MjvScene(mj_model, maxgeom=10_000)
    opt, pert, rect = mujoco.MjvOption(), mujoco.MjvPerturb(), mujoco.MjrRect(0, 0, width, height)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "trunk")
    cam.distance, cam.elevation, cam.azimuth = distance, elevation, azimuth
    T, R, _ = qpos.shape
    frames = np.zeros((T, height, R * width, 3), np.uint8)
    rgb = np.zeros((height, width, 3), np.uint8)
    try:
        for t in range(T):
            for r in range(R):
                data.qpos[:] = qpos[t, r]
                mujoco.mj_forward(mj_model, data)
                mujoco.mjv_updateScene(mj_model, data, opt, pert, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
                mujoco.mjr_render(rect, scene, con)
                mujoco.mjr_readPixels(rgb, None, rect, con)
                frames[t, :, r * width : (r + 1) * width] = rgb[::-1]  # OpenGL's rows run bottom-up
    finally:
        con.free()
        gl.free()
    return frames


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write frames [T, H, W, 3] uint8 as MP4 (H.264 via imageio-ffmpeg) or GIF (Pillow)."""
    path = _check_path(path)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
        return path
    import imageio_ffmpeg
    import mediapy

    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    mediapy.write_video(str(path), frames, fps=fps)
    return path


def render_rollout(
    mj_model: mujoco.MjModel,
    qpos: np.ndarray,
    path: str | Path,
    dt: float,
    every: int = 1,
    width: int = 320,
    height: int = 240,
) -> Path:
    """Render ``qpos`` [T, nq] or [T, R, nq], taken every ``dt`` s, keeping every ``every``-th frame."""
    _check_path(path)
    if every < 1:
        raise RenderError(f"every must be >= 1, got {every}")
    frames = render_frames(mj_model, np.asarray(qpos)[::every], width, height)
    return write_video(path, frames, fps=1.0 / (dt * every))
