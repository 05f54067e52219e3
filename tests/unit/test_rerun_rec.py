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


# ---------------------------------------------------------------------------------------------
# size at scale


def test_series_windows_fit_the_budget():
    from saar_mj.record.rerun_rec import SERIES_SCALARS_PER_S, series_windows

    np.testing.assert_array_equal(series_windows(2001, 1e-3, 60), np.arange(2001))  # fits: every sample
    starts = series_windows(20001, 1e-3, 1300)  # N = 100: about 1300 columns at 1 kHz
    step = starts[1]
    assert 1300 * 1e3 / step <= SERIES_SCALARS_PER_S < 1300 * 1e3 / (step - 1)
    np.testing.assert_array_equal(series_windows(1001, 1e-3, 5, hz=100.0), np.arange(0, 1001, 10))
    np.testing.assert_array_equal(series_windows(11, 1e-3, 10**9, hz=0.0), np.arange(11))


def test_window_reductions_keep_extremes():
    from saar_mj.record.rerun_rec import reduce_windows

    v = np.array([3.0, 1.0, np.nan, 5.0, 2.0, 4.0, 0.5])[:, None]
    starts = np.array([0, 3, 6])
    np.testing.assert_array_equal(reduce_windows(v, starts, "min")[:, 0], [1.0, 2.0, 0.5])
    np.testing.assert_array_equal(reduce_windows(v, starts, "max")[:, 0], [3.0, 5.0, 0.5])
    np.testing.assert_array_equal(reduce_windows(v, starts, "first")[:, 0], [3.0, 5.0, 0.5])


def test_nearest_neighbour_distance():
    from saar_mj.record.rerun_rec import nearest_neighbour

    rng = np.random.default_rng(0)
    p = rng.normal(size=(150, 9, 3))
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + np.where(np.eye(9, dtype=bool), np.inf, 0.0)
    np.testing.assert_allclose(nearest_neighbour(p), d.min(axis=2), rtol=1e-14)
    assert np.all(np.isinf(nearest_neighbour(p[:, :1])))


def _swarm(N: int, seconds: float, rate: float = 1000.0) -> dict:
    """A synthetic run of N followers with bodies: slow circles, one contact in a single sample."""
    rng = np.random.default_rng(N)
    t = np.arange(round(seconds * rate) + 1) / rate
    T = len(t)
    base = rng.uniform(-3, 3, (N, 3))
    x = base[None] + 0.2 * np.stack([np.sin(t), np.cos(t), 0 * t], axis=-1)[:, None, :] * rng.uniform(0.5, 1, (N, 1))
    contacts = np.zeros(T, int)
    contacts[T // 2 + 3] = 2
    active = np.zeros((T, N, N), bool)
    active[T // 3, 0, 1:4] = True
    return {"t": t, "x": x, "leaders": rng.normal(size=(T, 4, 3)), "e_c": 0.01 * rng.normal(size=(T, N, 3)),
            "theta": np.tile(np.linspace(0, 1, T)[:, None], (1, N)), "rhohat": np.zeros((T, N)),
            "gamma_a": rng.normal(size=(T, N, 3)), "cbf_active": active, "origin": np.array([0.0, 0.0, 5.0]),
            "body_pos": x + [0.0, 0.0, 5.0], "tracking_error": np.abs(rng.normal(size=(T, N))) * 1e-3,
            "contacts_pair_steps": contacts, "contacts_floor_steps": np.zeros(T, int), "d_s": np.float64(0.3)}


def test_a_large_swarm_records_reduced_series_within_the_budget(tmp_path):
    """N = 30, 2 s at 1 kHz: the series are reduced to windows that fit the budget, the pair
    panels show each follower's nearest neighbour (30 lines, not 435), the window minimum of
    the distances and the maximum of the contacts are kept, and a contact in a single sample
    survives."""
    from saar_mj.record.rerun_rec import SERIES_SCALARS_PER_S, nearest_neighbour

    N, traj = 30, _swarm(30, 2.0)
    stats = record_rerun(traj, {"body": "pointmass"}, rrd_path=tmp_path / "big.rrd", blueprint=False)
    assert stats["series_points"] < len(traj["t"])
    assert stats["series_columns"] * stats["series_points"] <= SERIES_SCALARS_PER_S * 2.0 + stats["series_columns"]
    chunks = list(RrdReader(tmp_path / "big.rrd").stream().to_chunks())
    rows = {}
    for c in chunks:
        if not c.is_static and c.entity_path.startswith("/series/"):
            rb = c.to_record_batch()
            if "Scalars:scalars" in rb.schema.names:
                rows.setdefault(c.entity_path, []).extend(rb.column("Scalars:scalars").to_pylist())
    dist = np.array(rows["/series/distance/reference"])
    assert dist.shape == (stats["series_points"], N)
    step = -(-len(traj["t"]) // stats["series_points"])
    nn = nearest_neighbour(traj["x"])
    np.testing.assert_allclose(dist[0], nn[:step].min(axis=0), rtol=1e-12)
    np.testing.assert_allclose(np.array(rows["/series/distance/min"])[:, 0].min(), nn.min(), rtol=1e-12)
    assert np.array(rows["/series/contacts/pairs"])[:, 0].max() == 2  # one sample of 2001
    assert np.array(rows["/series/cbf/active"]).max() == 3  # follower 1: three active pair constraints
    # the same run recorded at every sample is several times larger
    full = record_rerun(traj, {"body": "pointmass"}, rrd_path=tmp_path / "full.rrd", blueprint=False, series_hz=0)
    assert full["series_points"] == len(traj["t"])
    assert (tmp_path / "full.rrd").stat().st_size > 2 * (tmp_path / "big.rrd").stat().st_size
