"""MP4 video and PNG snapshots of a recorded run, rendered offscreen with MuJoCo.

Rendering works from the recorded states only (``body_pos``/``body_quat`` of trajectory.npz, or
the reference states ``origin + x`` for body "none"), so it never slows the simulation loop.
The stage (model, colours, decorations) is :mod:`saar_mj.record.stage`, the cameras
:mod:`saar_mj.record.camera`, the GL back end :mod:`saar_mj.record.offscreen`.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

from .offscreen import open_renderer, set_flags
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import InputError  # noqa: E402
from .camera import CameraSpec, CameraView, frame_points, tracking_cameras  # noqa: E402
from .stage import Stage, build_stage, decorate, Decor, scene_option, world_states  # noqa: E402

ProgressFn = Callable[[float], None]


def frame_indices(t: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """(frame times, nearest sample index per frame) for frames every 1/fps from t[0] to t[-1]."""
    t = np.asarray(t, float)
    n = int(math.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
    tf = t[0] + np.arange(n) / fps
    idx = np.clip(np.searchsorted(t, tf), 0, len(t) - 1)
    prev = np.clip(idx - 1, 0, len(t) - 1)
    idx = np.where(np.abs(t[prev] - tf) <= np.abs(t[idx] - tf), prev, idx)
    return tf, idx


def _trail(followers: np.ndarray, t: np.ndarray, k: int, trail_s: float, stride: int | None) -> np.ndarray | None:
    """The followers' positions over the ``trail_s`` seconds up to sample ``k``, every ``stride``
    samples (None: about 40 points) and always ending at ``k``; None without a trail."""
    if trail_s <= 0:
        return None
    k0 = max(0, int(np.searchsorted(t, t[k] - trail_s)))
    sel = list(range(k0, k + 1, stride or max(1, (k - k0) // 40)))
    if sel and sel[-1] != k:
        sel.append(k)
    return followers[sel] if len(sel) > 1 else None


def _check_size(width: int, height: int, even: bool) -> tuple[int, int]:
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise InputError(f"video: width and height must be positive, got {width}x{height}")
    if even and (width % 2 or height % 2):
        raise InputError(f"video: H.264 (yuv420p) needs an even width and height, got {width}x{height}")
    return width, height


def _camera_for(camera: Any, stage: Stage, points: np.ndarray, pad: float, width: int, height: int,
                ) -> CameraSpec | mujoco.MjvCamera | str:
    if camera is None:
        return frame_points(points, pad, float(stage.model.vis.global_.fovy), width, height)
    if isinstance(camera, str):
        if mujoco.mj_name2id(stage.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            names = [stage.model.camera(k).name for k in range(stage.model.ncam)]
            raise InputError(f"video: the {stage.source} model has no camera {camera!r}; "
                             f"its cameras: {', '.join(names) or 'none'} (or leave camera unset to track the swarm)")
        return camera
    if isinstance(camera, (CameraSpec, mujoco.MjvCamera)):
        return camera
    raise InputError(f"video: camera must be None, a CameraSpec or a model camera name, got {type(camera).__name__}")


def _update(renderer: mujoco.Renderer, stage: Stage, cam: Any, opt: mujoco.MjvOption) -> None:
    renderer.update_scene(stage.data, camera=cam.mjv() if isinstance(cam, CameraSpec) else cam, scene_option=opt)


def check_video_options(path: str | Path, width: int, height: int, fps: float) -> tuple[Path, int, int]:
    """Validate video options before a run (InputError naming the problem); returns
    ``(path, width, height)``.  H.264 in yuv420p needs even sizes; the file must be ``.mp4``."""
    width, height = _check_size(width, height, even=True)
    try:
        fps_ok = float(fps) > 0 and math.isfinite(float(fps))
    except (TypeError, ValueError):
        fps_ok = False
    if not fps_ok:
        raise InputError(f"video: fps must be a positive number, got {fps!r}")
    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise InputError(f"video: {path}: the file name must end in .mp4")
    if path.is_dir():
        raise InputError(f"video: {path} is a folder")
    probe = path.parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"video: {path}: folder {probe} is not writable")
    return path, width, height


def render_video(sc: Any, traj: Mapping[str, Any], path: str | Path, *, body: str, fps: float = 30,
                 width: int = 640, height: int = 480, shadows: bool = False, reflections: bool = False,
                 camera: CameraSpec | mujoco.MjvCamera | str | None = None, progress: ProgressFn | None = None,
                 show_shells: bool = True, trail_s: float = 1.5, orbit_deg_per_s: float = 0.0,
                 crf: int = 20, model: str = "auto") -> dict[str, Any]:
    """Write an H.264 MP4 of the recorded run ``traj`` (trajectory.npz's keys) to ``path``.

    One frame every 1/fps s from t[0] to t[-1], each showing the nearest recorded sample.
    ``camera`` None tracks the swarm (centroid, spread; smoothed), a CameraSpec fixes it, a
    string names a camera of the model.  ``progress(t)`` is called with each frame's time.
    The file is written beside ``path`` under a temporary name and renamed when complete.
    Returns ``frames``, ``seconds`` (wall), ``render_s`` and ``encode_s`` (their split),
    ``per_frame_s``, ``path``, ``model`` ("sim.scene" or "visual").
    """
    import imageio.v2 as imageio

    wall0 = time.perf_counter()
    path, width, height = check_video_options(path, width, height, fps)
    path.parent.mkdir(parents=True, exist_ok=True)

    t = np.asarray(traj["t"], float)
    followers, quats, leaders = world_states(sc, traj, body)
    tf, idx = frame_indices(t, fps)
    stage = build_stage(sc, traj, body, width, height, model=model)
    d_s = float(np.asarray(traj.get("d_s", sc.d_s)))
    decor = Decor(d_s=d_s, show_shells=show_shells)
    opt = scene_option(show_shells)
    cams = _frame_cameras(camera, stage, followers, leaders, idx, fps, d_s, width, height, orbit_deg_per_s)
    trail_stride = max(1, int(round(0.05 / max(np.median(np.diff(t)) if len(t) > 1 else 1.0, 1e-9))))

    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".mp4", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=float(fps), codec="libx264",
                                    pixelformat="yuv420p", macro_block_size=2, quality=None,
                                    output_params=["-crf", str(int(crf)), "-preset", "veryfast"])
        try:
            with open_renderer(stage.model, width, height) as renderer:
                set_flags(renderer, shadows, reflections)
                frames, render_s, encode_s = _write_frames(writer, renderer, stage, cams, opt, decor, t, tf, idx,
                                                           followers, quats, leaders, trail_s, trail_stride,
                                                           progress)
        finally:
            writer.close()
        publish(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    seconds = time.perf_counter() - wall0
    return {"path": path, "frames": frames, "seconds": seconds, "render_s": render_s, "encode_s": encode_s,
            "per_frame_s": render_s / frames if frames else float("nan"), "fps": float(fps),
            "width": width, "height": height, "shadows": bool(shadows), "reflections": bool(reflections),
            "model": stage.source}


def _frame_cameras(camera, stage, followers, leaders, idx, fps, d_s, width, height, orbit_deg_per_s) -> list[Any]:
    """One camera per frame: the smoothed swarm-tracking camera when ``camera`` is None, else the
    fixed or named one."""
    if camera is None:
        fovy = float(stage.model.vis.global_.fovy)
        pts = np.concatenate([followers[idx], leaders[idx]], axis=1)
        return tracking_cameras(pts, 1.0 / fps, 0.5 * d_s, fovy, width, height, orbit_deg_per_s=orbit_deg_per_s)
    return [_camera_for(camera, stage, np.zeros((1, 3)), 0.0, width, height)] * len(idx)


def _write_frames(writer, renderer, stage, cams, opt, decor, t, tf, idx, followers, quats, leaders, trail_s,
                  trail_stride, progress) -> tuple[int, float, float]:
    """Pose, decorate, render and encode each frame; returns the frames written and the seconds spent
    rendering and encoding."""
    render_s = encode_s = 0.0
    frames = 0
    for f, k in enumerate(idx):
        r0 = time.perf_counter()
        stage.pose(followers[k], None if quats is None else quats[k], leaders[k])
        _update(renderer, stage, cams[f], opt)
        n_model = renderer.scene.ngeom
        trails = _trail(followers, t, k, trail_s, trail_stride)
        decorate(renderer.scene, stage, decor, followers[k], leaders[k], trails, n_model)
        img = renderer.render()
        r1 = time.perf_counter()
        writer.append_data(img)
        r2 = time.perf_counter()
        render_s += r1 - r0
        encode_s += r2 - r1
        frames += 1
        if progress is not None:
            progress(float(tf[f]))
    return frames, render_s, encode_s


class Snapshot(NamedTuple):
    """A rendered still: ``image`` [H, W, 3] uint8, the ``camera`` aimed with, the GL ``view``
    (for :func:`project_to_pixels`), the sample ``t`` shown and its ``index`` in the trajectory,
    and per-pixel ``segmentation`` [H, W, 2] (objid, objtype) when asked for."""

    image: np.ndarray
    camera: Any
    view: CameraView
    t: float
    index: int
    segmentation: np.ndarray | None = None
    stage: Any = None


def render_snapshot(sc: Any, traj: Mapping[str, Any], t: float, path_png: str | Path | None = None, *,
                    body: str, width: int = 640, height: int = 480, camera: CameraSpec | str | None = None,
                    shadows: bool = False, reflections: bool = False, show_shells: bool = True,
                    trail_s: float = 1.5, labels: bool = True, show_hull: bool = True, segmentation: bool = False,
                    model: str = "auto") -> Snapshot:
    """Render the recorded state nearest to time ``t`` (s) and optionally write it as PNG.

    ``camera`` None frames the agents at that instant (no smoothing).  Returns a
    :class:`Snapshot` with the image and the camera actually used.
    """
    width, height = _check_size(width, height, even=False)
    tt = np.asarray(traj["t"], float)
    if not (tt[0] - 1e-9 <= t <= tt[-1] + 1e-9):
        raise InputError(f"snapshot: t = {t} s is outside the run [{tt[0]:g}, {tt[-1]:g}] s")
    k = int(np.argmin(np.abs(tt - t)))
    followers, quats, leaders = world_states(sc, traj, body)
    stage = build_stage(sc, traj, body, width, height, model=model)
    d_s = float(np.asarray(traj.get("d_s", sc.d_s)))
    decor = Decor(d_s=d_s, show_shells=show_shells, show_hull=show_hull, labels=labels)
    opt = scene_option(show_shells)
    pts = np.concatenate([followers[k], leaders[k]], axis=0)
    cam = _camera_for(camera, stage, pts, 0.5 * d_s, width, height)
    trails = _trail(followers, tt, k, trail_s, None)
    seg = None
    with open_renderer(stage.model, width, height) as renderer:
        set_flags(renderer, shadows, reflections)
        stage.pose(followers[k], None if quats is None else quats[k], leaders[k])
        _update(renderer, stage, cam, opt)
        n_model = renderer.scene.ngeom
        decorate(renderer.scene, stage, decor, followers[k], leaders[k], trails, n_model)
        view = CameraView.from_scene(renderer.scene, width, height)
        img = renderer.render()
        if segmentation:
            renderer.enable_segmentation_rendering()
            seg = renderer.render()
            renderer.disable_segmentation_rendering()
    if path_png is not None:
        write_png(path_png, img)
    return Snapshot(img, cam, view, float(tt[k]), k, seg, stage)


def publish(tmp: str | Path, path: str | Path) -> None:
    """Move a finished temporary file onto ``path`` with ordinary permissions (mkstemp makes 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG atomically (temporary name, then rename)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        imageio.imwrite(tmp_name, image, format="PNG")
        publish(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path
