"""MP4 video and PNG snapshots of a recorded run, rendered offscreen with MuJoCo.

Rendering works from the recorded states only (``body_pos``/``body_quat`` of trajectory.npz, or
the reference states ``origin + x`` for body "none"), so it never slows the simulation loop.
Per frame the follower free joints (or mocap markers) and the leader mocap bodies are set,
``mj_kinematics`` + ``mj_camlight`` place everything, ``Renderer.update_scene`` fills the
mjvScene, and extra geoms are appended to ``renderer.scene``:

* the edges of the leaders' convex hull (capsules, ``mjv_connector``),
* for body "none": the followers' reference states as opaque spheres and translucent shells,
* short trails of the followers.

Colours: follower i is ``FOLLOWER_COLORS[i]`` (opaque body, the same hue translucent for its
safety shell of radius d_s/2), leaders are dark grey, hull edges mid grey.

Offscreen OpenGL: ``MUJOCO_GL`` selects the backend when mujoco is *imported*.  This module
defaults it to ``osmesa`` (and ``PYOPENGL_PLATFORM`` to match) when it is unset and mujoco has
not been imported yet; a program that imports mujoco earlier must set it itself first.  OSMesa
needs the system library (Debian ``libosmesa6``) and PyOpenGL.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

if "mujoco" not in sys.modules and not os.environ.get("MUJOCO_GL"):
    os.environ["MUJOCO_GL"] = "osmesa"
if os.environ.get("MUJOCO_GL", "").lower() == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import InputError  # noqa: E402

# --------------------------------------------------------------------------------------------
# Look

FOLLOWER_COLORS = np.array([  # tab10, opaque; follower i uses row i % len
    [0.122, 0.467, 0.706], [1.000, 0.498, 0.055], [0.173, 0.627, 0.173], [0.839, 0.153, 0.157],
    [0.580, 0.404, 0.741], [0.549, 0.337, 0.294], [0.890, 0.467, 0.761], [0.737, 0.741, 0.133],
    [0.090, 0.745, 0.812], [0.498, 0.498, 0.498],
])
LEADER_COLOR = np.array([0.15, 0.15, 0.15])
HULL_COLOR = np.array([0.35, 0.35, 0.40, 0.9])
SHELL_ALPHA = 0.22
SHELL_GROUP = 4  # geom group of the shells in the rendered models (as in saar_mj.sim.scene)
FLOOR_GRID = 1.0  # m, coarsest render grid of plane geoms
FLOOR_FADE_BELOW = -0.5  # m, world z under which an agent makes the floor translucent
MARKER_RADIUS = 0.06  # m, follower sphere for body "none" and the fallback visual model
LEADER_RADIUS = 0.07  # m
HULL_EDGE_RADIUS = 0.012  # m
TRAIL_WIDTH_PX = 2.0

DEFAULT_AZIMUTH = 45.0  # deg
DEFAULT_ELEVATION = -25.0  # deg
MIN_DISTANCE = 2.5  # m, the tracking camera never comes closer
FRAME_MARGIN = 1.15  # framing radius over the swarm's radius
CAMERA_SMOOTH_S = 0.5  # s, time constant of the tracking camera's zero-lag smoothing

ProgressFn = Callable[[float], None]


def follower_color(i: int) -> np.ndarray:
    """RGB (0..1) of follower i (0-based)."""
    return FOLLOWER_COLORS[i % len(FOLLOWER_COLORS)]


# --------------------------------------------------------------------------------------------
# Cameras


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


# --------------------------------------------------------------------------------------------
# Hull


def hull_edges(points: np.ndarray) -> list[tuple[int, int]]:
    """Edges (a, b), a < b, of the convex hull of points [M, 3].

    Edges between two coplanar facets (the diagonals of a triangulated face) are left out.  A
    degenerate set (M <= 3, or all leaders in a plane or on a line) gives the edges of its 2D hull
    in its principal plane, or all pairs for M <= 2.
    """
    from scipy.spatial import ConvexHull, QhullError

    P = np.asarray(points, float)
    M = len(P)
    if M < 2 or not np.all(np.isfinite(P)):
        return []
    if M == 2:
        return [(0, 1)]
    if M >= 4:
        try:
            hull = ConvexHull(P)
        except QhullError:
            hull = None
        if hull is not None:
            facets: dict[tuple[int, int], list[int]] = {}
            for f, simplex in enumerate(hull.simplices):
                for a, b in ((0, 1), (1, 2), (0, 2)):
                    e = tuple(sorted((int(simplex[a]), int(simplex[b]))))
                    facets.setdefault(e, []).append(f)
            edges = []
            for e, fs in facets.items():
                if len(fs) == 2 and np.dot(hull.equations[fs[0], :3], hull.equations[fs[1], :3]) > 1 - 1e-9:
                    continue  # interior diagonal of a flat face
                edges.append(e)
            return sorted(edges)
    # planar (or collinear) leaders: 2D hull in the principal plane
    c = P - P.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    if s[1] <= 1e-9 * max(1.0, s[0]):  # collinear: the two extreme points
        proj = c @ vt[0]
        a, b = int(np.argmin(proj)), int(np.argmax(proj))
        return [tuple(sorted((a, b)))]
    q = c @ vt[:2].T
    try:
        h2 = ConvexHull(q)
    except QhullError:
        return []
    v = list(h2.vertices)
    return sorted(tuple(sorted((int(v[k]), int(v[(k + 1) % len(v)])))) for k in range(len(v)))


# --------------------------------------------------------------------------------------------
# The stage: a MuJoCo model that shows recorded states


def _visual_mjcf(sc: Any, n_followers: int, width: int, height: int, follower_bodies: bool) -> str:
    """A render-only scene: floor, lights, leader mocap markers, optionally follower mocap markers."""
    r_shell = 0.5 * float(sc.d_s)
    leaders = "\n".join(
        f'    <body name="leader{r + 1}" mocap="true" pos="0 0 1">'
        f'<geom name="leader{r + 1}" type="sphere" size="{LEADER_RADIUS}" rgba="{LEADER_COLOR[0]} {LEADER_COLOR[1]} '
        f'{LEADER_COLOR[2]} 1" contype="0" conaffinity="0"/></body>'
        for r in range(sc.M))
    followers = ""
    if follower_bodies:
        rows = []
        for i in range(n_followers):
            c = follower_color(i)
            rows.append(
                f'    <body name="follower{i + 1}" mocap="true" pos="0 0 1">'
                f'<geom name="follower{i + 1}" type="sphere" size="{MARKER_RADIUS}" rgba="{c[0]} {c[1]} {c[2]} 1" '
                f'contype="0" conaffinity="0"/>'
                f'<geom name="shell{i + 1}" type="sphere" size="{r_shell}" rgba="{c[0]} {c[1]} {c[2]} {SHELL_ALPHA}" '
                f'contype="0" conaffinity="0" group="{SHELL_GROUP}"/></body>')
        followers = "\n".join(rows)
    return f"""<mujoco model="saar-visual">
  <visual>
    <global offwidth="{max(640, width)}" offheight="{max(480, height)}"/>
    <quality shadowsize="4096"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
    <map znear="0.01" zfar="200"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.75 0.83 0.92" rgb2="0.98 0.98 1.0" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.86 0.86 0.84" rgb2="0.78 0.78 0.76" width="512"
             height="512" mark="edge" markrgb="0.7 0.7 0.7"/>
    <material name="floor" texture="grid" texrepeat="40 40" reflectance="0.15"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 30" dir="-0.3 -0.2 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <geom name="floor" type="plane" size="40 40 {FLOOR_GRID}" material="floor" contype="0" conaffinity="0"/>
{leaders}
{followers}
  </worldbody>
</mujoco>
"""


@dataclass
class _Stage:
    """A MuJoCo model plus how to pose the recorded agents in it."""

    model: mujoco.MjModel
    data: mujoco.MjData
    source: str  # "sim.scene" or "visual"
    follower_qpos: list[int] | None = None  # free-joint qpos addresses (7 each: pos, quat)
    follower_mocap: list[int] | None = None  # mocap ids of follower markers
    leader_mocap: list[int] = field(default_factory=list)
    follower_geoms: list[list[int]] = field(default_factory=list)  # opaque geoms per follower
    shell_geoms: list[int] = field(default_factory=list)
    draw_followers: bool = False  # body "none": followers are extra scene geoms
    draw_leaders: bool = False  # the model has no leader markers

    def pose(self, followers: np.ndarray, quats: np.ndarray | None, leaders: np.ndarray) -> None:
        d = self.data
        if self.follower_qpos is not None:
            for i, a in enumerate(self.follower_qpos):
                d.qpos[a:a + 3] = followers[i]
                d.qpos[a + 3:a + 7] = quats[i] if quats is not None else (1.0, 0.0, 0.0, 0.0)
        elif self.follower_mocap is not None:
            for i, k in enumerate(self.follower_mocap):
                d.mocap_pos[k] = followers[i]
                d.mocap_quat[k] = quats[i] if quats is not None else (1.0, 0.0, 0.0, 0.0)
        for r, k in enumerate(self.leader_mocap):
            d.mocap_pos[k] = leaders[r]
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)

    def ensure_framebuffer(self, width: int, height: int) -> None:
        g = self.model.vis.global_
        g.offwidth = max(int(g.offwidth), int(width))
        g.offheight = max(int(g.offheight), int(height))


def _subtree_geoms(model: mujoco.MjModel, root_body: int) -> list[int]:
    bodies = {b for b in range(model.nbody) if _is_descendant(model, b, root_body)}
    return [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies]


def _is_descendant(model: mujoco.MjModel, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = int(model.body_parentid[b])
    return b == root


def _paint(model: mujoco.MjModel, geoms: Sequence[int], rgba) -> None:
    """Give ``geoms`` the colour ``rgba``; a material they alone use is recoloured, others dropped."""
    geoms = list(geoms)
    gset = set(geoms)
    for g in geoms:
        mat = int(model.geom_matid[g])
        if mat >= 0:
            users = set(np.flatnonzero(model.geom_matid == mat).tolist())
            if users <= gset:
                model.mat_rgba[mat] = rgba
            else:
                model.geom_matid[g] = -1
        model.geom_rgba[g] = rgba


def _stage_from_sim(sc: Any, body: str, width: int, height: int) -> _Stage | None:
    """The simulation's own model (saar_mj.sim.scene.build_model), recoloured for the video.

    Followers' visible geoms (groups 0-2) take the follower colours, their shells the same hue
    translucent (geom group ``SHELL_GROUP``), the leaders dark grey.  Collision geoms (group 3)
    stay hidden.  The model is a private copy: nothing here touches the simulation's.
    """
    try:
        from ..sim.scene import build_model
    except ImportError:
        return None
    sm = build_model(sc, body)
    model = sm.model
    stage = _Stage(model=model, data=mujoco.MjData(model), source="sim.scene",
                   follower_qpos=[int(a) for a in sm.qpos_adr], leader_mocap=[int(k) for k in sm.leader_mocap])
    r_shell = 0.5 * float(sc.d_s)
    for i, b in enumerate(sm.follower_body):
        geoms = _subtree_geoms(model, int(b))
        shells = [g for g in geoms if model.geom(g).name.endswith("shell")] or [
            g for g in geoms if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
            and abs(model.geom_size[g, 0] - r_shell) < 1e-9]
        visible = [g for g in geoms if g not in shells and model.geom_group[g] <= 2 and model.geom_rgba[g, 3] > 0]
        c = follower_color(i)
        _paint(model, visible, (*c, 1.0))
        _paint(model, shells, (*c, SHELL_ALPHA))
        model.geom_group[shells] = SHELL_GROUP
        stage.follower_geoms.append(visible)
        stage.shell_geoms.extend(shells)
    leader_bodies = [int(np.flatnonzero(model.body_mocapid == k)[0]) for k in stage.leader_mocap]
    _paint(model, [g for b in leader_bodies for g in _subtree_geoms(model, b)], (*LEADER_COLOR, 1.0))
    for g in range(model.ngeom):  # fine render grids on big planes cost ~15 ms a frame under OSMesa
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            model.geom_size[g, 2] = max(float(model.geom_size[g, 2]), FLOOR_GRID)
    stage.ensure_framebuffer(width, height)
    return stage


def _visual_stage(sc: Any, n_followers: int, width: int, height: int, follower_bodies: bool) -> _Stage:
    model = mujoco.MjModel.from_xml_string(_visual_mjcf(sc, n_followers, width, height, follower_bodies))
    stage = _Stage(model=model, data=mujoco.MjData(model), source="visual")
    stage.leader_mocap = [int(model.body_mocapid[model.body(f"leader{r + 1}").id]) for r in range(sc.M)]
    if follower_bodies:
        stage.follower_mocap = [int(model.body_mocapid[model.body(f"follower{i + 1}").id])
                                for i in range(n_followers)]
        stage.follower_geoms = [[model.geom(f"follower{i + 1}").id] for i in range(n_followers)]
        stage.shell_geoms = [model.geom(f"shell{i + 1}").id for i in range(n_followers)]
    else:
        stage.draw_followers = True
    return stage


def _has_bodies(traj: Mapping[str, Any], body: str) -> bool:
    return body != "none" and "body_pos" in traj


def build_stage(sc: Any, traj: Mapping[str, Any], body: str, width: int, height: int,
                model: str = "auto") -> _Stage:
    """The model to render: the simulation's own scene for bodies, a visual scene otherwise.

    ``model``: "auto" (saar_mj.sim.scene when it exists and the run has bodies), "sim" (require
    it) or "visual" (a render-only scene with mocap markers, for tests and quick looks).
    """
    n = int(np.asarray(traj["x"]).shape[1])
    bodies = _has_bodies(traj, body)
    if bodies and model in ("auto", "sim"):
        stage = _stage_from_sim(sc, body, width, height)
        if stage is not None:
            return stage
        if model == "sim":
            raise InputError("video: saar_mj.sim.scene is not available")
    return _visual_stage(sc, n, width, height, follower_bodies=bodies)


# --------------------------------------------------------------------------------------------
# Frames


def _world_states(sc: Any, traj: Mapping[str, Any], body: str):
    """(followers [T,N,3], quats [T,N,4] or None, leaders [T,M,3]) in world coordinates."""
    origin = np.asarray(traj.get("origin", getattr(sc, "origin", np.zeros(3))), float).reshape(3)
    leaders = origin + np.asarray(traj["leaders"], float)[..., :3]
    if _has_bodies(traj, body):
        return (np.asarray(traj["body_pos"], float), np.asarray(traj["body_quat"], float)
                if "body_quat" in traj else None, leaders)
    return origin + np.asarray(traj["x"], float)[..., :3], None, leaders


def frame_indices(t: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """(frame times, nearest sample index per frame) for frames every 1/fps from t[0] to t[-1]."""
    t = np.asarray(t, float)
    n = int(math.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
    tf = t[0] + np.arange(n) / fps
    idx = np.clip(np.searchsorted(t, tf), 0, len(t) - 1)
    prev = np.clip(idx - 1, 0, len(t) - 1)
    idx = np.where(np.abs(t[prev] - tf) <= np.abs(t[idx] - tf), prev, idx)
    return tf, idx


def _add_geom(scene: mujoco.MjvScene, gtype: int, size, pos, rgba, mat=None, label: str = "") -> Any:
    if scene.ngeom >= scene.maxgeom:
        return None
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, gtype, np.asarray(size, float), np.asarray(pos, float),
                        np.eye(3).ravel() if mat is None else np.asarray(mat, float).ravel(),
                        np.asarray(rgba, np.float32))
    g.category = mujoco.mjtCatBit.mjCAT_DECOR
    if label:
        g.label = label
    scene.ngeom += 1
    return g


def _add_connector(scene: mujoco.MjvScene, gtype: int, width: float, a, b, rgba) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, gtype, np.zeros(3), np.zeros(3), np.eye(3).ravel(), np.asarray(rgba, np.float32))
    mujoco.mjv_connector(g, gtype, float(width), np.asarray(a, float), np.asarray(b, float))
    g.category = mujoco.mjtCatBit.mjCAT_DECOR
    scene.ngeom += 1


@dataclass
class _Decor:
    """What to draw on top of the model each frame."""

    d_s: float
    show_shells: bool = True
    show_hull: bool = True
    labels: bool = True
    fade_floor: bool = True


def _decorate(scene: mujoco.MjvScene, stage: _Stage, decor: _Decor, followers: np.ndarray,
              leaders: np.ndarray, trails: np.ndarray | None, n_model_geoms: int) -> None:
    N = len(followers)
    # the floor becomes see-through while an agent is clearly below it (diverging reference states of
    # a standard run; a transparent floor costs ~40 ms a frame under OSMesa, so not for mere contact)
    low = min(float(np.nanmin(followers[:, 2])), float(np.nanmin(leaders[:, 2])))
    if decor.fade_floor and low < FLOOR_FADE_BELOW:
        for k in range(n_model_geoms):
            g = scene.geoms[k]
            if g.type == mujoco.mjtGeom.mjGEOM_PLANE:
                g.rgba[3] = 0.3
    if decor.show_hull:
        for a, b in hull_edges(leaders):
            _add_connector(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, HULL_EDGE_RADIUS, leaders[a], leaders[b], HULL_COLOR)
    if stage.draw_leaders:
        for r, p in enumerate(leaders):
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (LEADER_RADIUS, 0, 0), p, (*LEADER_COLOR, 1.0))
    if trails is not None:
        for i in range(N):
            c = (*follower_color(i), 0.8)
            pts = trails[:, i]
            for k in range(len(pts) - 1):
                if np.all(np.isfinite(pts[k:k + 2])):
                    _add_connector(scene, mujoco.mjtGeom.mjGEOM_LINE, TRAIL_WIDTH_PX, pts[k], pts[k + 1], c)
    if stage.draw_followers:
        for i, p in enumerate(followers):
            c = follower_color(i)
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (MARKER_RADIUS, 0, 0), p, (*c, 1.0))
        if decor.show_shells:
            for i, p in enumerate(followers):
                c = follower_color(i)
                _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (0.5 * decor.d_s, 0, 0), p, (*c, SHELL_ALPHA))
    if decor.labels:  # paper numbering: followers 1..N, leaders N+1..N+M
        for i, p in enumerate(followers):
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_LABEL, (0.05, 0.05, 0.05), p + (0, 0, 0.5 * decor.d_s + 0.08),
                      (0, 0, 0, 1), label=str(i + 1))
        for r, p in enumerate(leaders):
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_LABEL, (0.05, 0.05, 0.05), p + (0, 0, LEADER_RADIUS + 0.08),
                      (0, 0, 0, 1), label=str(N + r + 1))


def _open_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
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


def _set_flags(renderer: mujoco.Renderer, shadows: bool, reflections: bool) -> None:
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(reflections)


def _check_size(width: int, height: int, even: bool) -> tuple[int, int]:
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise InputError(f"video: width and height must be positive, got {width}x{height}")
    if even and (width % 2 or height % 2):
        raise InputError(f"video: H.264 (yuv420p) needs an even width and height, got {width}x{height}")
    return width, height


def _scene_option(show_shells: bool) -> mujoco.MjvOption:
    """Geom groups 0-2 (visual geoms) and, with ``show_shells``, the shells' group."""
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[:3] = 1
    opt.geomgroup[SHELL_GROUP] = int(bool(show_shells))
    return opt


def _camera_for(camera: Any, stage: _Stage, points: np.ndarray, pad: float, width: int, height: int,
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


def _update(renderer: mujoco.Renderer, stage: _Stage, cam: Any, opt: mujoco.MjvOption) -> None:
    renderer.update_scene(stage.data, camera=cam.mjv() if isinstance(cam, CameraSpec) else cam, scene_option=opt)


# --------------------------------------------------------------------------------------------
# Public API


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
    followers, quats, leaders = _world_states(sc, traj, body)
    tf, idx = frame_indices(t, fps)
    stage = build_stage(sc, traj, body, width, height, model=model)
    d_s = float(np.asarray(traj.get("d_s", sc.d_s)))
    decor = _Decor(d_s=d_s, show_shells=show_shells)
    opt = _scene_option(show_shells)
    fovy = float(stage.model.vis.global_.fovy)
    if camera is None:
        pts = np.concatenate([followers[idx], leaders[idx]], axis=1)
        cams: list[Any] = tracking_cameras(pts, 1.0 / fps, 0.5 * d_s, fovy, width, height,
                                           orbit_deg_per_s=orbit_deg_per_s)
    else:
        cams = [_camera_for(camera, stage, np.zeros((1, 3)), 0.0, width, height)] * len(idx)
    trail_stride = max(1, int(round(0.05 / max(np.median(np.diff(t)) if len(t) > 1 else 1.0, 1e-9))))

    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".mp4", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    render_s = encode_s = 0.0
    frames = 0
    try:
        writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=float(fps), codec="libx264",
                                    pixelformat="yuv420p", macro_block_size=2, quality=None,
                                    output_params=["-crf", str(int(crf)), "-preset", "veryfast"])
        try:
            with _open_renderer(stage.model, width, height) as renderer:
                _set_flags(renderer, shadows, reflections)
                for f, k in enumerate(idx):
                    r0 = time.perf_counter()
                    stage.pose(followers[k], None if quats is None else quats[k], leaders[k])
                    _update(renderer, stage, cams[f], opt)
                    n_model = renderer.scene.ngeom
                    trails = None
                    if trail_s > 0:
                        k0 = max(0, int(np.searchsorted(t, t[k] - trail_s)))
                        sel = list(range(k0, k + 1, trail_stride))
                        if sel and sel[-1] != k:
                            sel.append(k)
                        trails = followers[sel] if len(sel) > 1 else None
                    _decorate(renderer.scene, stage, decor, followers[k], leaders[k], trails, n_model)
                    img = renderer.render()
                    r1 = time.perf_counter()
                    writer.append_data(img)
                    r2 = time.perf_counter()
                    render_s += r1 - r0
                    encode_s += r2 - r1
                    frames += 1
                    if progress is not None:
                        progress(float(tf[f]))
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
    followers, quats, leaders = _world_states(sc, traj, body)
    stage = build_stage(sc, traj, body, width, height, model=model)
    d_s = float(np.asarray(traj.get("d_s", sc.d_s)))
    decor = _Decor(d_s=d_s, show_shells=show_shells, show_hull=show_hull, labels=labels)
    opt = _scene_option(show_shells)
    pts = np.concatenate([followers[k], leaders[k]], axis=0)
    cam = _camera_for(camera, stage, pts, 0.5 * d_s, width, height)
    trails = None
    if trail_s > 0:
        k0 = max(0, int(np.searchsorted(tt, tt[k] - trail_s)))
        stride = max(1, (k - k0) // 40)
        sel = list(range(k0, k + 1, stride))
        if sel and sel[-1] != k:
            sel.append(k)
        trails = followers[sel] if len(sel) > 1 else None
    seg = None
    with _open_renderer(stage.model, width, height) as renderer:
        _set_flags(renderer, shadows, reflections)
        stage.pose(followers[k], None if quats is None else quats[k], leaders[k])
        _update(renderer, stage, cam, opt)
        n_model = renderer.scene.ngeom
        _decorate(renderer.scene, stage, decor, followers[k], leaders[k], trails, n_model)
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
