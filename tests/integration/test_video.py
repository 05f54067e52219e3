"""Offscreen video and snapshots (OSMesa): frames written, bodies drawn where the data say."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import imageio.v2 as imageio  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from saar_mj.design import design  # noqa: E402
from saar_mj.errors import InputError  # noqa: E402
from saar_mj.record import camera as C, stage as S, video as V  # noqa: E402
from saar_mj.record.hull import hull_edges  # noqa: E402
from saar_mj.saar.reference import LeaderGenerator  # noqa: E402
from saar_mj.scenario import PAPER_SCENE, load_scene  # noqa: E402

SNAP_T = 15.08  # the paper's snapshot time (Fig. 2)


@pytest.fixture(scope="module")
def sc():
    return load_scene(PAPER_SCENE)


def synthetic_run(sc, t_end=15.2, dt=0.02, yaw_rate=0.6):
    """Leaders from the paper's S exactly; followers on their containment targets (inside the
    hull, about 0.8 m apart) with a small circle each; bodies spinning in yaw."""
    t = np.arange(0.0, t_end + dt / 2, dt)
    gen = LeaderGenerator(sc.S, sc.leaders_x0)
    leaders = np.stack([gen(tt) for tt in t])
    W = design(sc).W
    x = np.einsum("im,tmn->tin", W, leaders)
    phase = np.arange(sc.N)[None, :] + 1.3 * t[:, None]
    x = x + 0.05 * np.stack([np.cos(phase), np.sin(phase), 0 * phase], axis=-1)
    yaw = yaw_rate * t[:, None] + 0.7 * np.arange(sc.N)[None, :]
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
    e_c = x - np.einsum("im,tmn->tin", W, leaders)
    return {"t": t, "x": x, "leaders": leaders, "e_c": e_c, "origin": sc.origin, "d_s": sc.d_s,
            "adjacency": sc.adjacency, "pinning": sc.pinning, "body_pos": sc.origin + x, "body_quat": quat}


def cut(traj, t_end):
    T = len(traj["t"])
    k = int(np.searchsorted(traj["t"], t_end + 1e-9))
    return {key: (v[:k] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == T else v) for key, v in traj.items()}


def read_frames(path):
    with imageio.get_reader(path, format="FFMPEG") as r:
        meta = r.get_meta_data()
        frames = [f for f in r]
    return meta, np.array(frames)


# --------------------------------------------------------------------------------------------
# geometry helpers


def test_hull_edges_tetrahedron_cube_and_degenerate_sets():
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    assert hull_edges(tet) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    edges = hull_edges(cube)
    assert len(edges) == 12  # the face diagonals of the triangulation are dropped
    assert all(np.isclose(np.linalg.norm(cube[a] - cube[b]), 1.0) for a, b in edges)
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    assert hull_edges(square) == [(0, 1), (0, 3), (1, 2), (2, 3)]
    assert hull_edges(square[:3]) == [(0, 1), (0, 2), (1, 2)]
    assert hull_edges(np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0.0]])) == [(0, 2)]
    assert hull_edges(square[:2]) == [(0, 1)]


def test_frame_indices_cover_the_run_at_the_frame_rate():
    t = np.arange(0, 2.0005, 0.001)
    tf, idx = V.frame_indices(t, 30)
    assert len(tf) == 61 and tf[-1] == pytest.approx(2.0)
    assert np.all(np.abs(t[idx] - tf) <= 0.0005 + 1e-12)


def test_tracking_camera_keeps_every_agent_in_view(sc):
    traj = synthetic_run(sc, t_end=6.0)
    # spread the swarm out and back, as the SAAR transient after the attack onset does
    grow = 1.0 + 3.0 * np.exp(-((traj["t"] - 3.5) / 0.6) ** 2)
    traj["x"] = traj["x"] * grow[:, None, None]
    f, _, lead = S.world_states(sc, traj, "none")
    tf, idx = V.frame_indices(traj["t"], 10)
    pts = np.concatenate([f[idx], lead[idx]], axis=1)
    model = S.build_stage(sc, traj, "none", 320, 240).model
    cams = C.tracking_cameras(pts, 0.1, 0.5 * sc.d_s, float(model.vis.global_.fovy), 320, 240)
    dists = [c.distance for c in cams]
    assert max(dists) > 1.5 * min(dists)  # it zooms out for the spread ...
    for cam, p in zip(cams, pts):
        uv = C.camera_view(model, cam, 320, 240).project(p)
        assert np.all((uv >= 0) & (uv <= (320, 240))), (cam, uv)  # ... and keeps everyone in frame


# --------------------------------------------------------------------------------------------
# video


@pytest.mark.parametrize("body", ["none", "pointmass", "quadrotor"])
def test_short_clip_has_the_expected_frames(tmp_path, sc, body):
    traj = cut(synthetic_run(sc, t_end=2.0), 1.0)
    path = tmp_path / f"clip_{body}.mp4"
    seen = []
    info = V.render_video(sc, traj, path, body=body, fps=20, width=320, height=240, progress=seen.append)
    assert info["frames"] == 21 and len(seen) == 21 and seen[-1] == pytest.approx(1.0)
    assert info["model"] == ("visual" if body == "none" else "sim.scene")
    assert info["seconds"] > 0 and path.stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
    meta, frames = read_frames(path)
    assert meta["codec"] == "h264" and meta["fps"] == pytest.approx(20)
    assert frames.shape == (21, 240, 320, 3)
    assert all(f.std() > 10 for f in frames)  # not blank
    diffs = [np.abs(frames[k + 1].astype(int) - frames[k]).mean() for k in range(len(frames) - 1)]
    assert min(diffs) > 0.01  # every frame differs from the previous one: the agents move


def test_video_is_written_atomically(tmp_path, sc):
    traj = cut(synthetic_run(sc, t_end=2.0), 1.0)
    path = tmp_path / "clip.mp4"
    path.write_bytes(b"old")

    def interrupt(t):
        if t > 0.2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        V.render_video(sc, traj, path, body="none", fps=20, width=160, height=120, progress=interrupt)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]
    with pytest.raises(InputError, match="even"):
        V.render_video(sc, traj, path, body="none", width=161, height=120)
    with pytest.raises(InputError, match="mp4"):
        V.render_video(sc, traj, tmp_path / "clip.avi", body="none")


# --------------------------------------------------------------------------------------------
# snapshots: bodies are drawn where the trajectory says


def _nearest_color(pixel):
    """Index of the follower colour closest in chromaticity, or None for a grey pixel."""
    px = np.asarray(pixel, float)
    if px.max() - px.min() < 40:
        return None
    pal = S.FOLLOWER_COLORS[:4] * 255
    chroma = lambda c: c / c.sum(axis=-1, keepdims=True)  # noqa: E731
    return int(np.argmin(np.linalg.norm(chroma(pal) - chroma(px), axis=1)))


@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_snapshot_shows_bodies_at_their_recorded_positions(sc, body):
    traj = synthetic_run(sc)
    snap = V.render_snapshot(sc, traj, SNAP_T, body=body, show_shells=False, trail_s=0, labels=False,
                             show_hull=False, segmentation=True)
    assert snap.t == pytest.approx(SNAP_T) and snap.stage.source == "sim.scene"
    assert isinstance(snap.camera, C.CameraSpec)
    pos = traj["body_pos"][snap.index]
    uv = C.project_to_pixels(snap.view, pos)
    for i in range(sc.N):
        u, v = int(uv[i, 0]), int(uv[i, 1])
        assert 0 <= u < 640 and 0 <= v < 480
        objid, objtype = snap.segmentation[v, u]
        assert objtype == mujoco.mjtObj.mjOBJ_GEOM and objid in snap.stage.follower_geoms[i], (i, u, v)
        assert _nearest_color(snap.image[v, u]) == i, (i, snap.image[v, u])
    # the segmentation's centroid of each follower sits on the projected centre (sub-pixel camera model)
    if body == "pointmass":
        for i in range(sc.N):
            vv, uu = np.nonzero(np.isin(snap.segmentation[..., 0], snap.stage.follower_geoms[i])
                                & (snap.segmentation[..., 1] == mujoco.mjtObj.mjOBJ_GEOM))
            assert np.hypot(uu.mean() + 0.5 - uv[i, 0], vv.mean() + 0.5 - uv[i, 1]) < 0.5


def test_snapshot_applies_the_recorded_orientation(sc):
    """Close up on quadrotor 1: its rotors (body frame (+-0.0325, +-0.0325, 0)) are where the
    recorded quaternion puts them, and the gaps between the arms are empty."""
    traj = synthetic_run(sc)
    k = int(np.argmin(np.abs(traj["t"] - SNAP_T)))
    cam = C.CameraSpec(tuple(traj["body_pos"][k, 0]), 0.45, 30.0, -60.0)
    snap = V.render_snapshot(sc, traj, SNAP_T, body="quadrotor", camera=cam, show_shells=False, trail_s=0,
                             labels=False, show_hull=False, segmentation=True)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, traj["body_quat"][k, 0])
    R = R.reshape(3, 3)
    geoms = snap.stage.follower_geoms[0]

    def hit(p_body):
        u, v = C.project_to_pixels(snap.view, traj["body_pos"][k, 0] + R @ np.asarray(p_body)).astype(int)
        objid, objtype = snap.segmentation[v, u]
        return objtype == mujoco.mjtObj.mjOBJ_GEOM and objid in geoms

    a = 0.0325
    assert all(hit((sx * a, sy * a, 0.0)) for sx in (1, -1) for sy in (1, -1))
    assert not any(hit(p) for p in ((a, 0, 0), (-a, 0, 0), (0, a, 0), (0, -a, 0)))


def test_snapshot_of_the_paper_run_without_bodies(tmp_path, sc, paper_runs):
    """The SAAR reference run at 15.08 s: reference states drawn as spheres, PNG written."""
    traj = paper_runs["saar"].trajectory
    snap = V.render_snapshot(sc, traj, SNAP_T, tmp_path / "snap.png", body="none", show_shells=False, trail_s=0,
                             labels=False, show_hull=False)
    assert snap.t == pytest.approx(SNAP_T, abs=1e-9)
    png = imageio.imread(tmp_path / "snap.png")
    assert np.array_equal(png[..., :3], snap.image)
    world = traj["origin"] + traj["x"][snap.index]
    uv = C.project_to_pixels(snap.view, world)
    order = np.argsort(-np.linalg.norm(world - snap.view.pos, axis=1))  # far to near
    for i in order[-2:]:  # the two nearest followers cannot be hidden behind another one
        u, v = uv[i].astype(int)
        assert _nearest_color(snap.image[v, u]) == i
    # with the default look the hull, shells and labels are drawn on top, and the image changes
    full = V.render_snapshot(sc, traj, SNAP_T, body="none", camera=snap.camera)
    assert np.abs(full.image.astype(int) - snap.image).mean() > 1.0


def test_snapshot_rejects_a_time_outside_the_run(sc):
    traj = cut(synthetic_run(sc, t_end=2.0), 1.0)
    with pytest.raises(InputError, match="outside the run"):
        V.render_snapshot(sc, traj, SNAP_T, body="none")
