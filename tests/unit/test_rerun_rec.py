"""Helpers of the rerun recorder, and its behaviour on small or degenerate inputs."""

from __future__ import annotations

import numpy as np
import pytest
from rerun.chunk import RrdReader

from saar_mj.record import rerun_rec
from saar_mj.record.rerun_rec import (frame_indices, grpc_url, hull_triangles, palette, quadrotor_mesh,
                                      record_rerun, viewer_reachable)


def test_frame_indices_decimate_and_keep_both_ends():
    t = np.arange(20001) * 1e-3
    k = frame_indices(t, 30.0)
    assert k[0] == 0 and k[-1] == 20000
    steps = np.diff(k)
    assert set(steps[:-1]) == {33} and steps[-1] <= 33  # 1 kHz / 30 Hz, rounded
    np.testing.assert_array_equal(frame_indices(t[:5], 0.0), np.arange(5))
    np.testing.assert_array_equal(frame_indices(t[:1], 30.0), [0])
    np.testing.assert_array_equal(frame_indices(t[:10], 5000.0), np.arange(10))  # faster than the samples


def test_hull_of_a_tetrahedron_is_outward():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tri = hull_triangles(p)
    assert tri.shape == (4, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ki,ki->k", normal, tri.mean(1) - p.mean(0)) > 0)


def test_hull_of_a_cube_with_an_inner_point():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    tri = hull_triangles(np.vstack([cube, [[0.5, 0.5, 0.5]]]))
    assert tri.shape == (12, 3, 3)  # two per face; the inner point is no vertex
    assert not np.any(np.all(np.isclose(tri.reshape(-1, 3), 0.5), axis=1))


@pytest.mark.parametrize("points, n", [
    (np.zeros((2, 3)), 0),
    (np.eye(3), 1),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float), 0),  # flat
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]), 0),
])
def test_hull_degenerate_inputs(points, n):
    assert len(hull_triangles(points)) == n


def test_grpc_url_and_reachability():
    assert grpc_url("127.0.0.1:9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert grpc_url("rerun+http://host:1234/proxy") == "rerun+http://host:1234/proxy"
    assert not viewer_reachable("127.0.0.1:1", timeout_s=0.2)


def test_palette():
    c = palette(12, alpha=50)
    assert c.shape == (12, 4) and c.dtype == np.uint8 and len({tuple(r) for r in c}) == 12


@pytest.mark.parametrize("from_asset", [True, False])
def test_quadrotor_mesh(from_asset, monkeypatch, tmp_path):
    if not from_asset:
        monkeypatch.setattr(rerun_rec, "_QUADROTOR_OBJ", tmp_path / "missing.obj")
    elif not rerun_rec._QUADROTOR_OBJ.is_file():
        pytest.skip("no assets/quadrotor.obj in this checkout")
    v, f, n = quadrotor_mesh()
    assert v.shape[1] == 3 and f.max() < len(v) and n.shape == v.shape
    assert 0.08 < np.ptp(v[:, 0]) < 0.2 and np.ptp(v[:, 2]) < 0.03  # Crazyflie scale, flat


def test_one_follower_one_sample_no_optional_keys(tmp_path):
    """A run stopped at its first sample, one follower, three leaders: records without error."""
    traj = {"t": np.zeros(1), "x": np.zeros((1, 1, 3)), "leaders": np.eye(3)[None]}
    stats = record_rerun(traj, None, rrd_path=tmp_path / "a.rrd")
    entities = {c.entity_path for c in RrdReader(tmp_path / "a.rrd").stream().to_chunks()}
    assert {"/world/followers", "/world/hull", "/summary"} <= entities
    assert "/series/distance/reference" not in entities  # no pairs
    assert stats["samples"] == 1 and stats["frames_3d"] == 1
