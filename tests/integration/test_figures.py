"""The paper's figures: written, non-empty, and drawn from the runs' data."""

import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from saar_mj.errors import InputError  # noqa: E402
from saar_mj.metrics import pair_distances  # noqa: E402
from saar_mj.record import figures as F  # noqa: E402


def _runs(paper_runs):
    return {"standard": paper_runs["standard"].trajectory, "saar": paper_runs["saar"].trajectory}


def _check_files(paths):
    for p in paths:
        assert p.is_file() and p.stat().st_size > 1000, p
        if p.suffix == ".png":
            img = imageio.imread(p)
            assert img.ndim == 3 and img.shape[0] > 100 and img[..., :3].std() > 5, p
        elif p.suffix == ".pdf":
            assert p.read_bytes()[:5] == b"%PDF-", p


def test_containment_error_curves_are_the_runs_data(tmp_path, paper_runs):
    runs = _runs(paper_runs)
    plot = F.plot_containment_errors({"standard": runs["standard"], "SAAR": runs["saar"]}, tmp_path / "fig3",
                                     attack_start=3.0)
    _check_files(plot.paths)
    assert [p.name for p in plot.paths] == ["fig3.png", "fig3.pdf"]
    N, n = runs["saar"]["e_c"].shape[1:]
    assert len(plot.lines) == 2 * N * n  # N*3 curves per panel
    s = F._stride(len(runs["saar"]["t"]))
    for name, traj in (("standard", runs["standard"]), ("SAAR", runs["saar"])):
        for i in range(N):
            for k, c in enumerate("xyz"):
                ln = plot.lines[f"{name}/e_{i + 1}{c}"]
                assert np.array_equal(ln.get_xdata(), traj["t"][::s])
                assert np.array_equal(ln.get_ydata(), traj["e_c"][::s, i, k])
    # a different run (e_c scaled) gives different curves and a different image
    scaled = dict(runs["saar"], e_c=2.0 * runs["saar"]["e_c"])
    plot2 = F.plot_containment_errors({"standard": runs["standard"], "SAAR": scaled}, tmp_path / "fig3b",
                                      attack_start=3.0)
    assert np.allclose(plot2.lines["SAAR/e_2z"].get_ydata(), 2.0 * plot.lines["SAAR/e_2z"].get_ydata())
    assert np.array_equal(plot2.lines["standard/e_2z"].get_ydata(), plot.lines["standard/e_2z"].get_ydata())
    assert plot2.paths[0].read_bytes() != plot.paths[0].read_bytes()


def test_pair_distance_curves_and_the_safety_line(tmp_path, paper_runs):
    traj = paper_runs["saar"].trajectory
    plot = F.plot_pair_distances(traj, tmp_path / "fig4", attack_start=3.0)
    _check_files(plot.paths)
    assert sorted(k for k in plot.lines if k.startswith("d")) == ["d12", "d13", "d14", "d23", "d24", "d34", "d_s"]
    s = F._stride(len(traj["t"]))
    d = pair_distances(traj["x"])
    assert np.array_equal(plot.lines["d34"].get_ydata(), d[::s, 5])
    assert np.allclose(plot.lines["d_s"].get_ydata(), traj["d_s"])
    assert plot.extra["min_distance"] == pytest.approx(paper_runs["saar"].summary["min_pair_distance"])
    moved = dict(traj, x=traj["x"] + np.array([0.5, 0, 0]) * (np.arange(4) == 0)[None, :, None])
    plot2 = F.plot_pair_distances(moved, tmp_path / "fig4b")
    assert not np.allclose(plot2.lines["d12"].get_ydata(), plot.lines["d12"].get_ydata())
    assert np.array_equal(plot2.lines["d34"].get_ydata(), plot.lines["d34"].get_ydata())  # pair without 1
    # with bodies, their centre distances are drawn too
    bodies = dict(traj, body_pos=traj["origin"] + traj["x"] + 0.01)
    plot3 = F.plot_pair_distances(bodies, tmp_path / "fig4c")
    assert np.allclose(plot3.lines["body/d12"].get_ydata(), plot.lines["d12"].get_ydata())


def test_topology_draws_every_edge_of_the_scene(tmp_path, paper_runs):
    traj = paper_runs["saar"].trajectory
    plot = F.plot_topology(traj["adjacency"], traj["pinning"], tmp_path / "fig1")
    _check_files(plot.paths)
    A, G = traj["adjacency"], traj["pinning"]
    N = A.shape[0]
    want = {(j + 1, i + 1, "a") for i, j in zip(*np.nonzero(A))}
    want |= {(N + r + 1, i + 1, "g") for i, r in zip(*np.nonzero(G))}
    assert set(plot.extra["edges"]) == want and len(plot.extra["arrows"]) == len(want) == 8
    # another digraph gives other arrows
    A2 = A.copy()
    A2[0, 2] = 1
    plot2 = F.plot_topology(A2, G, tmp_path / "fig1b")
    assert (3, 1, "a") in plot2.extra["edges"] and len(plot2.extra["edges"]) == 9


def test_snapshots_3d_mark_the_followers_at_the_snapshot_time(tmp_path, paper_runs):
    runs = _runs(paper_runs)
    plot = F.plot_snapshots_3d([("initial", runs["saar"], 0.0), ("standard", runs["standard"], 15.08),
                                ("SAAR", runs["saar"], 15.08)], tmp_path / "fig2_3d")
    _check_files(plot.paths)
    for p, (traj, t) in enumerate(((runs["saar"], 0.0), (runs["standard"], 15.08), (runs["saar"], 15.08))):
        k = int(np.argmin(np.abs(traj["t"] - t)))
        for i in range(4):
            x, y, z = plot.lines[f"{p}/follower{i + 1}"].get_data_3d()
            assert np.allclose([x[0], y[0], z[0]], traj["origin"] + traj["x"][k, i])


def test_write_figures_from_the_paper_runs(tmp_path, sc_paper_runs):
    sc, runs = sc_paper_runs
    lines = []
    paths = F.write_figures(tmp_path, sc, runs, body="none", video=True, progress=lines.append, video_fps=2,
                            video_size=(160, 120), snapshot_size=(320, 240))
    names = {p.name for p in paths}
    for stem in ("fig1_topology", "fig2_snapshots", "fig2_snapshots_3d", "fig3_containment_errors",
                 "fig4_pair_distances"):
        assert {f"{stem}.png", f"{stem}.pdf"} <= names
    assert {"fig2a_t0.png", "fig2b_standard_t15.08.png", "fig2c_saar_t15.08.png", "video_standard.mp4",
            "video_saar.mp4"} <= names
    _check_files([p for p in paths if p.suffix != ".mp4"])
    assert imageio.imread(tmp_path / "fig2c_saar_t15.08.png").shape == (240, 320, 3)
    assert any("Fig. 3" in m for m in lines) and any("video_saar.mp4" in m for m in lines)
    # the standard run has diverged by 15.08 s and SAAR has not: the snapshots differ
    b = imageio.imread(tmp_path / "fig2b_standard_t15.08.png").astype(int)
    c = imageio.imread(tmp_path / "fig2c_saar_t15.08.png").astype(int)
    assert np.abs(b - c).mean() > 5


@pytest.fixture(scope="module")
def sc_paper_runs(paper_runs):
    return paper_runs["saar"].scenario, _runs(paper_runs)


def test_make_figures_runs_the_scene_and_writes_everything(tmp_path):
    """End to end on point masses, shortened to 4 s (snapshots clipped to the end)."""
    lines = []
    paths = F.make_figures(tmp_path / "figs", body="pointmass", duration=4.0, progress=lines.append, video=True,
                           video_fps=5, video_size=(160, 120), snapshot_size=(320, 240))
    names = {p.name for p in paths}
    assert {"fig1_topology.png", "fig3_containment_errors.pdf", "fig4_pair_distances.png", "fig2a_t0.png",
            "fig2b_standard_t4.png", "fig2c_saar_t4.png", "video_saar.mp4", "manifest.json"} <= names
    manifest = json.loads((tmp_path / "figs" / "manifest.json").read_text())
    assert manifest["body"] == "pointmass" and set(manifest["runs"]) == {"standard", "saar"}
    run_dir = tmp_path / "figs" / "runs" / "paper-saar-pointmass"
    assert (run_dir / "trajectory.npz").is_file() and (run_dir / "summary.json").is_file()
    assert any(m.startswith("running paper under standard") for m in lines)
    with imageio.get_reader(tmp_path / "figs" / "video_saar.mp4", format="FFMPEG") as r:
        assert sum(1 for _ in r) == 21  # 4 s at 5 fps


def test_missing_matplotlib_is_a_clear_input_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(InputError, match=r"pip install 'saar-mj\[figures\]'"):
        F.make_figures(tmp_path / "figs", progress=False)
    assert not (tmp_path / "figs").exists()
