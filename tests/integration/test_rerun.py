"""The rerun recording of a short run, read back with rerun's own reader (rerun.chunk.RrdReader).

One 4 s reference run (SAAR + CBF, paper scene) is recorded twice: as it is (no bodies) and with
synthetic body data derived from it (offset positions, a rocking attitude, a contact burst), so
that every documented entity is exercised.  The checks compare what the file holds with what the
trajectory arrays say.
"""

from __future__ import annotations

import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from saar_mj.design import design
from saar_mj.record import rerun_rec
from saar_mj.record.rerun_rec import TIMELINE, frame_indices, record_rerun
from saar_mj.saar.reference import ControllerOptions, ReferenceSystem, integrate
from saar_mj.scenario import PAPER_SCENE, load_scene

DURATION = 4.0
BODY_ONLY = {"world/followers/body", "world/contacts/pairs", "world/contacts/floor", "series/distance/body",
             "series/contacts/pairs", "series/contacts/floor", "series/tracking/error", "world/body_filter",
             "series/body_filter/override"}
CONTACT_BURST = slice(1500, 1550)  # samples with one synthetic follower-pair contact
FILTER_BURST = slice(1480, 1560)  # samples in which the (synthetic) body certificate acts on follower 2


# ---------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def run():
    """A 4 s run as the plain mapping of trajectory.npz, without and with (synthetic) bodies."""
    sc = load_scene(PAPER_SCENE)
    dz = design(sc)
    ref = integrate(ReferenceSystem(sc, dz, ControllerOptions()), DURATION, 1e-3)
    assert ref.status == "completed"
    traj = {k: getattr(ref, k) for k in ("t", "x", "leaders", "zeta", "theta", "rhohat", "u", "ubar", "gammahat",
                                         "gamma_a", "gamma_ol", "cbf_active")}
    traj["e_c"] = ref.x - np.einsum("im,tmn->tin", dz.W, ref.leaders)
    traj.update(origin=sc.origin, d_s=np.float64(sc.d_s), d_s_reference=np.float64(sc.d_s + 0.05),
                adjacency=sc.adjacency, pinning=sc.pinning, attack_start=np.float64(sc.attacks.start))
    summary = {"scene": "paper", "controller": "saar", "body": "none", "d_s": sc.d_s}

    t, T, N = ref.t, len(ref.t), sc.N
    bodies = dict(traj)
    lag = 0.03 * np.stack([np.sin(3 * t), np.cos(2 * t), np.sin(t)], axis=-1)[:, None, :]
    bodies["body_pos"] = sc.origin + ref.x + lag * np.arange(1, N + 1)[None, :, None]
    angle = 0.4 * np.sin(2 * t)[:, None] * np.ones((1, N))  # roll about x
    bodies["body_quat"] = np.stack([np.cos(angle / 2), np.sin(angle / 2), 0 * angle, 0 * angle], axis=-1)
    bodies["tracking_error"] = np.linalg.norm(bodies["body_pos"] - sc.origin - ref.x, axis=-1)
    pair_contacts = np.zeros(T, int)
    pair_contacts[CONTACT_BURST] = 1
    bodies["contacts_pair_steps"] = pair_contacts
    bodies["contacts_floor_steps"] = np.zeros(T, int)
    override = np.zeros((T, N))
    override[FILTER_BURST, 1] = 3.0
    bodies["body_filter_override"] = override
    return traj, summary, bodies, {**summary, "body": "quadrotor"}


@pytest.fixture(scope="module")
def recorded(run, tmp_path_factory):
    """Both recordings, written and read back: {"plain"|"bodies": (stats, contents)}."""
    traj, summary, bodies, body_summary = run
    out = {}
    for name, (tr, su) in {"plain": (traj, summary), "bodies": (bodies, body_summary)}.items():
        path = tmp_path_factory.mktemp("rrd") / f"{name}.rrd"
        stats = record_rerun(tr, su, rrd_path=path)
        out[name] = (stats, read_rrd(path), path)
    return out


# ---------------------------------------------------------------------------------------------
# reading a recording back


def read_rrd(path: Path) -> dict:
    """{entity path (no leading /): {"static": {component: value}, "temporal": {component: (t_s, rows)}}}.

    Temporal rows of one component are concatenated over chunks and sorted by ``sim_time``.
    """
    raw: dict = {}
    for chunk in RrdReader(path).stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        slot = raw.setdefault(entity, {"static": {}, "temporal": {}})
        times = None
        if chunk.is_static:
            for name in names:
                if not name.startswith("rerun."):
                    slot["static"][name] = rb.column(name).to_pylist()[-1]
            continue
        assert chunk.timeline_names == [TIMELINE], (entity, chunk.timeline_names)
        times = rb.column(TIMELINE).cast(pa.int64()).to_numpy() * 1e-9
        for name in names:
            if name.startswith("rerun.") or name == TIMELINE:
                continue
            slot["temporal"].setdefault(name, []).append((times, rb.column(name).to_pylist()))
    for slot in raw.values():
        for name, parts in slot["temporal"].items():
            t = np.concatenate([p[0] for p in parts])
            rows = [r for p in parts for r in p[1]]
            order = np.argsort(t, kind="stable")
            slot["temporal"][name] = (t[order], [rows[k] for k in order])
    return raw


def documented_paths(n_followers: int = 4) -> set[str]:
    """The entity paths in the table of saar_mj.record.rerun_rec's docstring, with ``<i>``
    (follower number) and ``<panel>`` expanded."""
    paths = set()
    for p in re.findall(r"^``([\w/<>]+)``\s{2,}", rerun_rec.__doc__, flags=re.M):
        expanded = [p.replace("<i>", str(i + 1)) for i in range(n_followers)] if "<i>" in p else [p]
        for q in expanded:
            paths |= {q.replace("<panel>", panel) for panel in rerun_rec.PANELS} if "<panel>" in q else {q}
    return paths


def series(contents: dict, path: str) -> tuple[np.ndarray, np.ndarray]:
    t, rows = contents[path]["temporal"]["Scalars:scalars"]
    return t, np.array(rows, dtype=float)


# ---------------------------------------------------------------------------------------------
# tests


def test_documented_entities_exist(recorded):
    documented = documented_paths()
    assert {"world/followers", "series/ec_components/f4", "series/gains/attack_onset"} <= documented  # parsed
    _, bodies, _ = recorded["bodies"]
    missing = documented - set(bodies)
    assert not missing, f"documented but not recorded: {sorted(missing)}"
    _, plain, _ = recorded["plain"]
    assert not BODY_ONLY & set(plain), "body entities must be skipped when the run has no bodies"
    assert documented - BODY_ONLY <= set(plain)
    undocumented = set(bodies) - documented
    assert not undocumented, f"recorded but not documented: {sorted(undocumented)}"


def test_stats_and_blueprint(recorded, run):
    traj = run[0]
    stats, contents, path = recorded["bodies"]
    assert stats["entities"] == len(contents)
    assert stats["samples"] == len(traj["t"])
    assert stats["frames_3d"] == len(frame_indices(traj["t"], 30.0))
    assert stats["rrd_path"] == str(path) and stats["seconds"] > 0
    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["saar_mj"]
    assert len(reader.blueprints()) == 1
    assert "TextDocument:text" in contents["summary"]["static"]
    assert "| body | quadrotor |" in contents["summary"]["static"]["TextDocument:text"][0]


def test_time_range_matches_trajectory(recorded, run):
    t = run[0]["t"]
    _, contents, _ = recorded["bodies"]
    starts, ends = [], []
    for entity, slot in contents.items():
        for name, (times, _) in slot["temporal"].items():
            starts.append(times.min())
            ends.append(times.max())
            assert times.min() >= t[0] - 1e-9 and times.max() <= t[-1] + 1e-9, (entity, name)
    assert min(starts) == pytest.approx(t[0], abs=1e-9)
    assert max(ends) == pytest.approx(t[-1], abs=1e-9)
    ts, _ = series(contents, "series/containment/norm")
    np.testing.assert_allclose(ts, t, atol=1e-9)  # series keep every sample


def test_series_values_equal_the_arrays(recorded, run):
    traj = run[0]
    _, contents, _ = recorded["plain"]
    T, N = traj["x"].shape[:2]
    _, ec = series(contents, "series/containment/norm")
    np.testing.assert_allclose(ec[:, 0], np.linalg.norm(traj["e_c"].reshape(T, -1), axis=1), rtol=1e-12)
    _, ec_i = series(contents, "series/containment/followers")
    np.testing.assert_allclose(ec_i, np.linalg.norm(traj["e_c"], axis=-1), rtol=1e-12)
    _, comp = series(contents, "series/ec_components/f3")
    np.testing.assert_allclose(comp, traj["e_c"][:, 2], rtol=1e-12)

    names = contents["series/distance/reference"]["static"]["SeriesLines:names"]
    k = names.index("f1-f3")
    _, d = series(contents, "series/distance/reference")
    np.testing.assert_allclose(d[:, k], np.linalg.norm(traj["x"][:, 0] - traj["x"][:, 2], axis=-1), rtol=1e-12)
    assert d.shape[1] == N * (N - 1) // 2
    _, ds = series(contents, "series/distance/d_s")
    np.testing.assert_allclose(ds[:, 0], [traj["d_s"]] * 2)
    _, dsr = series(contents, "series/distance/d_s_reference")
    np.testing.assert_allclose(dsr[:, 0], [traj["d_s_reference"]] * 2)

    for key in ("theta", "rhohat"):
        _, v = series(contents, f"series/gains/{key}")
        np.testing.assert_array_equal(v, traj[key])
    for key in ("gamma_a", "gamma_ol", "gammahat"):
        _, v = series(contents, f"series/attack/{key}")
        np.testing.assert_allclose(v, np.linalg.norm(traj[key], axis=-1), rtol=1e-12)

    _, act = series(contents, "series/cbf/active")
    i, j = [int(s[1:]) - 1 for s in names[k].split("-")]
    np.testing.assert_array_equal(act[:, k], traj["cbf_active"][:, i, j] | traj["cbf_active"][:, j, i])
    assert set(np.unique(act)) <= {0.0, 1.0}


def test_attack_onset_marker(recorded, run):
    traj = run[0]
    _, contents, _ = recorded["plain"]
    for panel in ("containment", "distance", "gains", "attack"):
        t, v = series(contents, f"series/{panel}/attack_onset")
        np.testing.assert_allclose(t, [traj["attack_start"]] * 2, atol=1e-9)
        assert v[0, 0] < v[1, 0]  # a vertical segment spanning the panel
    t_ev, text = contents["events"]["temporal"]["TextLog:text"]
    assert t_ev[0] == pytest.approx(float(traj["attack_start"])) and "attack onset" in text[0][0]


def test_3d_content_matches_the_arrays(recorded, run):
    traj, _, bodies, _ = run
    _, contents, _ = recorded["bodies"]
    k3 = frame_indices(traj["t"], 30.0)
    origin = traj["origin"]
    t3, pos = contents["world/followers"]["temporal"]["Points3D:positions"]
    np.testing.assert_allclose(t3, traj["t"][k3], atol=1e-9)
    np.testing.assert_allclose(np.array(pos), bodies["body_pos"][k3], rtol=1e-6, atol=1e-6)  # float32
    _, ref = contents["world/reference"]["temporal"]["Points3D:positions"]
    np.testing.assert_allclose(np.array(ref), origin + traj["x"][k3], rtol=1e-6, atol=1e-6)
    _, obs = contents["world/observer"]["temporal"]["Points3D:positions"]
    np.testing.assert_allclose(np.array(obs), origin + traj["zeta"][k3], rtol=1e-6, atol=1e-6)
    _, lead = contents["world/leaders"]["temporal"]["Points3D:positions"]
    np.testing.assert_allclose(np.array(lead), origin + traj["leaders"][k3], rtol=1e-6, atol=1e-6)

    # hull: the leaders' tetrahedron, four outward faces made of leader positions
    _, verts = contents["world/hull"]["temporal"]["Mesh3D:vertex_positions"]
    f = len(k3) // 2
    tri = np.array(verts[f]).reshape(-1, 3, 3)
    L = origin + traj["leaders"][k3[f]]
    assert len(tri) == 4
    assert np.allclose(np.abs(tri.reshape(-1, 1, 3) - L[None]).sum(-1).min(1), 0, atol=1e-5)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ki,ki->k", normal, tri.mean(1) - L.mean(0)) > 0)

    # shells: radius d_s/2 around the displayed followers
    shells = contents["world/followers/shells"]
    np.testing.assert_allclose(np.array(shells["static"]["Ellipsoids3D:half_sizes"]), traj["d_s"] / 2, rtol=1e-6)
    np.testing.assert_allclose(np.array(shells["temporal"]["Ellipsoids3D:centers"][1]), bodies["body_pos"][k3],
                               atol=1e-6)

    # quadrotor poses: rerun stores (x, y, z, w)
    _, q = contents["world/followers/body"]["temporal"]["InstancePoses3D:quaternions"]
    np.testing.assert_allclose(np.array(q), bodies["body_quat"][k3][..., [1, 2, 3, 0]], atol=1e-6)

    # digraph: one arrow per a_ij > 0 (j -> i) and per g_ir > 0 (leader r -> i)
    _, o = contents["world/graph/followers"]["temporal"]["Arrows3D:origins"]
    assert len(o[0]) == int((traj["adjacency"] > 0).sum())
    _, o = contents["world/graph/pinning"]["temporal"]["Arrows3D:origins"]
    assert len(o[0]) == int((traj["pinning"] > 0).sum())
    np.testing.assert_allclose(np.array(o[f]), origin + traj["leaders"][k3[f]][np.nonzero(traj["pinning"])[1]],
                               atol=1e-5)

    # trails end at the current position and cover at most the trail length
    t_tr, strips = contents["world/followers/trails"]["temporal"]["LineStrips3D:strips"]
    assert len(strips[f]) == traj["x"].shape[1]
    np.testing.assert_allclose(np.array(strips[f][0][-1]), bodies["body_pos"][k3[f], 0], atol=1e-6)
    assert len(strips[-1][0]) <= rerun_rec.TRAIL_S * 30.5 + 2


def test_contact_markers(recorded, run):
    bodies = run[2]
    _, contents, _ = recorded["bodies"]
    t, rows = contents["world/contacts/pairs"]["temporal"]["Points3D:positions"]
    k = np.arange(CONTACT_BURST.start, CONTACT_BURST.stop)
    np.testing.assert_allclose(t, bodies["t"][np.r_[k, k[-1] + 1]], atol=1e-9)  # the burst and one clear row
    assert all(len(r) == 1 for r in rows[:-1]) and rows[-1] == []
    p = bodies["body_pos"][k[0]]
    d = {(i, j): np.linalg.norm(p[i] - p[j]) for i in range(len(p)) for j in range(i + 1, len(p))}
    i, j = min(d, key=d.get)
    np.testing.assert_allclose(rows[0][0], 0.5 * (p[i] + p[j]), atol=1e-6)
    assert contents["world/contacts/floor"]["temporal"] == {}  # no floor contacts: style only
    _, c = series(contents, "series/contacts/pairs")
    np.testing.assert_array_equal(c[:, 0], bodies["contacts_pair_steps"])


def test_needs_a_sink(run):
    with pytest.raises(ValueError, match="sink"):
        record_rerun(run[0], run[1])


def test_npz_round_trip(run, tmp_path):
    """A trajectory.npz loaded with np.load (0-d arrays for the scalars) records the same way."""
    traj = run[0]
    np.savez(tmp_path / "trajectory.npz", **traj)
    stats = record_rerun(dict(np.load(tmp_path / "trajectory.npz")), None, rrd_path=tmp_path / "a.rrd",
                         blueprint=False, decimate_3d_hz=10.0)
    contents = read_rrd(tmp_path / "a.rrd")
    assert stats["frames_3d"] == len(frame_indices(traj["t"], 10.0))
    assert len(contents["world/followers"]["temporal"]["Points3D:positions"][1]) == stats["frames_3d"]
    assert RrdReader(tmp_path / "a.rrd").blueprints() == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# the rerun-sdk wheel installs the viewer next to the interpreter (CI calls .venv/bin/python directly)
RERUN_EXE = shutil.which("rerun") or shutil.which("rerun", path=str(Path(sys.executable).parent))


@pytest.mark.skipif(RERUN_EXE is None, reason="the rerun executable is not installed")
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server's stream file, stopped by SIGINT
def test_connect_streams_to_a_grpc_server(run, tmp_path):
    """``connect`` streams over gRPC: a headless ``rerun --save`` server receives the recording."""
    port, saved = _free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen([RERUN_EXE, "--port", str(port), "--save", str(saved)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        else:
            pytest.fail("the rerun gRPC server did not start")
        stats = record_rerun(run[0], run[1], connect=f"127.0.0.1:{port}", decimate_3d_hz=5.0)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (not saved.exists() or saved.stat().st_size < 1000):
            time.sleep(0.1)
        time.sleep(0.5)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    entities = {c.entity_path.lstrip("/") for c in RrdReader(saved).stream().to_chunks()}
    assert {"world/followers", "series/containment/norm"} <= entities
    assert stats["rrd_path"] is None


def test_records_a_runner_result(tmp_path):
    """The recorder takes ``run_scene(...).trajectory`` and ``.summary`` as they are (quadrotors)."""
    from saar_mj.runner import run_scene

    result = run_scene(None, body="quadrotor", duration=1.0, progress=False)
    traj = result.trajectory
    stats = record_rerun(traj, result.summary, rrd_path=tmp_path / "q.rrd")
    contents = read_rrd(tmp_path / "q.rrd")
    assert {"world/followers/body", "series/tracking/error", "series/distance/body"} <= set(contents)
    k3 = frame_indices(traj["t"], 30.0)
    _, pos = contents["world/followers"]["temporal"]["Points3D:positions"]
    np.testing.assert_allclose(np.array(pos), traj["body_pos"][k3], atol=1e-5)
    _, err = series(contents, "series/tracking/error")
    np.testing.assert_allclose(err, traj["tracking_error"], rtol=1e-12)
    assert stats["entities"] == len(contents)


def test_body_filter_rings_mark_the_acting_bodies(run, recorded):
    """Rings on follower 2 at the 3D frames whose window overlaps the burst, then one empty frame."""
    _, _, bodies, _ = run
    stats, contents, _ = recorded["bodies"]
    t, rows = contents["world/body_filter"]["temporal"]["Ellipsoids3D:centers"]
    tb = bodies["t"]
    lo, hi = tb[FILTER_BURST.start], tb[FILTER_BURST.stop - 1]
    assert len(t) >= 3 and t[0] >= lo and t[-2] <= hi + 1 / 30 + 1e-9 and t[-1] > hi
    assert all(len(r) == 1 for r in rows[:-1]) and len(rows[-1]) == 0
    k = np.searchsorted(tb, t[:-1] - 1e-9)
    np.testing.assert_allclose(np.array(rows[:-1])[:, 0], bodies["body_pos"][k, 1])
    _, values = series(contents, "series/body_filter/override")
    assert values.shape[1] == 4 and values[:, 1].max() == 3.0 and values[:, [0, 2, 3]].max() == 0.0
