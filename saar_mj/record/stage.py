"""The stage a recorded run is rendered on: a MuJoCo model posed from the recorded states, its
colours, and what is drawn on top of it each frame (hull edges, trails, shells, labels).

Per frame the follower free joints (or mocap markers) and the leader mocap bodies are set,
``mj_kinematics`` + ``mj_camlight`` place everything, ``Renderer.update_scene`` fills the
mjvScene, and extra geoms are appended to ``renderer.scene``:

* the edges of the leaders' convex hull (capsules, ``mjv_connector``),
* for body "none": the followers' reference states as opaque spheres and translucent shells,
* short trails of the followers.

Colours: follower i is ``FOLLOWER_COLORS[i]`` (opaque body, the same hue translucent for its
safety shell of radius d_s/2), leaders are dark grey, hull edges mid grey.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from . import offscreen  # noqa: F401  (chooses the GL back end before mujoco is imported)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import InputError  # noqa: E402
from .hull import hull_edges  # noqa: E402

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


def follower_color(i: int) -> np.ndarray:
    """RGB (0..1) of follower i (0-based)."""
    return FOLLOWER_COLORS[i % len(FOLLOWER_COLORS)]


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
class Stage:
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


def _stage_from_sim(sc: Any, body: str, width: int, height: int) -> Stage | None:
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
    stage = Stage(model=model, data=mujoco.MjData(model), source="sim.scene",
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


def _visual_stage(sc: Any, n_followers: int, width: int, height: int, follower_bodies: bool) -> Stage:
    model = mujoco.MjModel.from_xml_string(_visual_mjcf(sc, n_followers, width, height, follower_bodies))
    stage = Stage(model=model, data=mujoco.MjData(model), source="visual")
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
                model: str = "auto") -> Stage:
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


def world_states(sc: Any, traj: Mapping[str, Any], body: str):
    """(followers [T,N,3], quats [T,N,4] or None, leaders [T,M,3]) in world coordinates."""
    origin = np.asarray(traj.get("origin", getattr(sc, "origin", np.zeros(3))), float).reshape(3)
    leaders = origin + np.asarray(traj["leaders"], float)[..., :3]
    if _has_bodies(traj, body):
        return (np.asarray(traj["body_pos"], float), np.asarray(traj["body_quat"], float)
                if "body_quat" in traj else None, leaders)
    return origin + np.asarray(traj["x"], float)[..., :3], None, leaders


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
class Decor:
    """What to draw on top of the model each frame."""

    d_s: float
    show_shells: bool = True
    show_hull: bool = True
    labels: bool = True
    fade_floor: bool = True


def decorate(scene: mujoco.MjvScene, stage: Stage, decor: Decor, followers: np.ndarray,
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


def scene_option(show_shells: bool) -> mujoco.MjvOption:
    """Geom groups 0-2 (visual geoms) and, with ``show_shells``, the shells' group."""
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[:3] = 1
    opt.geomgroup[SHELL_GROUP] = int(bool(show_shells))
    return opt
