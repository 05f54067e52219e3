"""Cameras of the rendered frames: a free camera aimed at the swarm, smoothed over the video, and
the projection of world points to the pixels of a rendered image."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import offscreen  # noqa: F401  (chooses the GL back end before mujoco is imported)
import mujoco  # noqa: E402

DEFAULT_AZIMUTH = 45.0  # deg
DEFAULT_ELEVATION = -25.0  # deg
MIN_DISTANCE = 2.5  # m, the tracking camera never comes closer
FRAME_MARGIN = 1.15  # framing radius over the swarm's radius
CAMERA_SMOOTH_S = 0.5  # s, time constant of the tracking camera's zero-lag smoothing


@dataclass(frozen=True)
class CameraSpec:
    """A free MuJoCo camera: look at ``lookat`` (world, m) from ``distance`` m.

    ``azimuth`` and ``elevation`` in degrees, MuJoCo's convention (elevation < 0 looks down).
    """

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float = DEFAULT_AZIMUTH
    elevation: float = DEFAULT_ELEVATION

    def mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance = float(self.distance)
        cam.azimuth = float(self.azimuth)
        cam.elevation = float(self.elevation)
        return cam


@dataclass(frozen=True)
class CameraView:
    """The OpenGL camera MuJoCo rendered a frame with (the average of the scene's two eye
    cameras, as mjr_render uses for a mono image) and the image size.

    ``project`` maps world points to pixel coordinates (column u to the right, row v down, pixel
    centres at integer + 0.5), the same mapping ``mjr_render`` uses for a perspective camera.
    """

    pos: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    frustum_center: float
    frustum_width: float
    frustum_bottom: float
    frustum_top: float
    frustum_near: float
    orthographic: bool
    width: int
    height: int

    @classmethod
    def from_scene(cls, scene: mujoco.MjvScene, width: int, height: int) -> "CameraView":
        # scene.camera holds the two stereo eyes (+-ipd/2 apart); a mono image uses their average
        c = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])
        return cls(np.array(c.pos, float), np.array(c.forward, float), np.array(c.up, float),
                   float(c.frustum_center), float(c.frustum_width), float(c.frustum_bottom), float(c.frustum_top),
                   float(c.frustum_near), bool(c.orthographic), int(width), int(height))

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> pixel coordinates [..., 2] (u, v); NaN behind the camera."""
        p = np.asarray(points, float)
        fwd, up = self.forward, self.up
        right = np.cross(fwd, up)
        r = p - self.pos
        z = r @ fwd
        xr, yr = r @ right, r @ up
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.orthographic:
                xs, ys = xr, yr
            else:
                xs = np.where(z > 1e-9, self.frustum_near * xr / z, np.nan)
                ys = np.where(z > 1e-9, self.frustum_near * yr / z, np.nan)
        # mjr_render: half-width from the viewport's aspect ratio unless the camera fixes it
        half_h = 0.5 * (self.frustum_top - self.frustum_bottom)
        half_w = self.frustum_width if self.frustum_width > 0 else half_h * self.width / self.height
        u = (xs - (self.frustum_center - half_w)) / (2 * half_w) * self.width
        v = (self.frustum_top - ys) / (self.frustum_top - self.frustum_bottom) * self.height
        return np.stack([u, v], axis=-1)


def project_to_pixels(view: CameraView, points: np.ndarray) -> np.ndarray:
    """World points [..., 3] to pixel coordinates [..., 2] (u column, v row) through ``view``."""
    return view.project(points)


def camera_view(model: mujoco.MjModel, camera: "CameraSpec", width: int, height: int) -> CameraView:
    """The GL camera a free ``camera`` gives in ``model`` at ``width`` x ``height``, without rendering
    (``mjv_updateCamera`` on a small CPU-side scene): for checking framing cheaply."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    scn = mujoco.MjvScene(model, maxgeom=1)
    mujoco.mjv_updateCamera(model, data, camera.mjv(), scn)
    return CameraView.from_scene(scn, width, height)


def _vertical_half_fov(fovy_deg: float, width: int, height: int) -> float:
    """The limiting half field of view (rad): vertical, or horizontal for portrait images."""
    half_v = math.radians(fovy_deg) / 2
    half_h = math.atan(math.tan(half_v) * width / height)
    return min(half_v, half_h)


def frame_points(points: np.ndarray, radius_pad: float, fovy_deg: float, width: int, height: int,
                 azimuth: float = DEFAULT_AZIMUTH, elevation: float = DEFAULT_ELEVATION) -> CameraSpec:
    """A camera that frames the world points [K, 3] (one instant, no smoothing)."""
    pts = np.asarray(points, float)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    c = pts.mean(axis=0)
    r = float(np.linalg.norm(pts - c, axis=1).max()) + radius_pad
    half = _vertical_half_fov(fovy_deg, width, height)
    dist = max(MIN_DISTANCE, FRAME_MARGIN * r / math.sin(half))
    return CameraSpec(tuple(float(v) for v in c), dist, azimuth, elevation)


def _zero_lag_smooth(y: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """First-order low-pass run forwards then backwards (no lag), along axis 0."""
    if tau <= 0 or len(y) < 2:
        return y.copy()
    a = 1.0 - math.exp(-dt / tau)
    out = np.array(y, float)
    for k in range(1, len(out)):
        out[k] = out[k - 1] + a * (out[k] - out[k - 1])
    for k in range(len(out) - 2, -1, -1):
        out[k] = out[k + 1] + a * (out[k] - out[k + 1])
    return out


def tracking_cameras(points: np.ndarray, frame_dt: float, radius_pad: float, fovy_deg: float, width: int,
                     height: int, azimuth: float = DEFAULT_AZIMUTH, elevation: float = DEFAULT_ELEVATION,
                     orbit_deg_per_s: float = 0.0, smooth_s: float = CAMERA_SMOOTH_S) -> list[CameraSpec]:
    """One free camera per frame, aimed at the swarm's centroid, distance covering its spread.

    ``points`` [F, K, 3] are the world positions of every agent per frame.  Centroid and radius
    are smoothed without lag (the video is rendered after the run, so the camera may look ahead);
    the radius is first widened by a running maximum over 4 time constants, so the camera zooms
    out before the swarm spreads instead of cropping it.
    """
    from scipy.ndimage import maximum_filter1d

    P = np.asarray(points, float)
    finite = np.all(np.isfinite(P), axis=2)
    cen = np.array([P[k][finite[k]].mean(axis=0) if finite[k].any() else np.zeros(3) for k in range(len(P))])
    rad = np.array([np.linalg.norm(P[k][finite[k]] - cen[k], axis=1).max() if finite[k].any() else 1.0
                    for k in range(len(P))]) + radius_pad
    window = max(1, int(round(4 * smooth_s / frame_dt)) | 1)
    rad_env = maximum_filter1d(rad, size=window, mode="nearest")
    cen_s = _zero_lag_smooth(cen, frame_dt, smooth_s)
    rad_s = np.maximum(_zero_lag_smooth(rad_env, frame_dt, smooth_s), rad)
    half = _vertical_half_fov(fovy_deg, width, height)
    dist = np.maximum(MIN_DISTANCE, FRAME_MARGIN * rad_s / math.sin(half))
    return [CameraSpec(tuple(float(v) for v in cen_s[k]), float(dist[k]), azimuth + orbit_deg_per_s * k * frame_dt,
                       elevation) for k in range(len(P))]
