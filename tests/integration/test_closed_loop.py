"""SAAR in the loop (physics.loop = "closed"): the controller runs on the measured body states.

Point masses on the paper scene, 8 s at T = 1 ms (the attacks switch on at 3 s, the tail is
[6, 8] s).  Measured when written: SAAR tail max ||e_c|| 0.760 m with 0 contacts, with the body
certificate on and off; the standard controller 13.9 m and growing; without the CBF and without
the certificate 470 physics steps with shells touching, none with the certificate (closest
0.310 m, the certificate acting 0.47 s).
"""

from dataclasses import replace

import numpy as np
import pytest

from saar_mj.errors import InputError, SceneError
from saar_mj.runner import run_scene
from saar_mj.saar.reference import ControllerOptions, LeaderGenerator
from saar_mj.scenario import PAPER_SCENE, MeasurementNoise, load_scene

DURATION = 8.0
EC_TAIL_BOUND = 1.0  # m; measured 0.760 (the reference loop: 0.761)


def _closed(sc, **physics):
    return sc.with_(physics=replace(sc.physics, loop="closed", **physics))


@pytest.fixture(scope="module")
def paper():
    return load_scene(PAPER_SCENE).with_(duration=DURATION)


@pytest.fixture(scope="module")
def closed_runs(paper, tmp_path_factory):
    out = tmp_path_factory.mktemp("closed")
    sc = _closed(paper)
    no_cbf = ControllerOptions.from_flags(no_cbf=True)
    return {name: run_scene(sc, opts, body="pointmass", out_dir=out / name, progress=False, body_filter=cert)
            for name, opts, cert in (("saar", ControllerOptions(), True), ("saar_no_cert", ControllerOptions(), False),
                                     ("standard", ControllerOptions.from_flags("standard"), True),
                                     ("no_cbf", no_cbf, False), ("no_cbf_cert", no_cbf, True))}


@pytest.mark.parametrize("run", ["saar", "saar_no_cert"])
def test_saar_in_the_loop_keeps_containment_and_safety(closed_runs, run):
    """With the body certificate on and off: the paper's CBF on the measured bodies suffices."""
    s = closed_runs[run].summary
    assert s["loop"] == "closed" and s["status"] == "completed" and s["body_filter"] == (run == "saar")
    assert s["ec_norm_tail_max"] < EC_TAIL_BOUND
    assert s["contacts_pairs"] == 0 and s["contacts_floor"] == 0
    assert s["min_pair_distance_body"] > s["d_s"]
    assert s["max_rhohat"] < 8.0 and s["max_input_norm"] < 50.0  # healthy: no runaway of the adaptive gain


def test_standard_controller_in_the_loop_diverges(closed_runs):
    s, traj = closed_runs["standard"].summary, closed_runs["standard"].trajectory
    assert s["loop"] == "closed"
    assert s["ec_norm_tail_max"] > 10 * EC_TAIL_BOUND
    ec = np.linalg.norm(traj["e_c"].reshape(len(traj["t"]), -1), axis=1)
    tail = traj["t"] >= 0.75 * traj["t"][-1]
    assert ec[-1] == pytest.approx(ec[tail].max()) and ec[-1] > 1.05 * ec[tail][0]  # still growing over the tail


def test_without_the_cbf_the_sensors_see_contacts(closed_runs):
    """The same harness with the paper's CBF and the body certificate off: the shells touch (the
    scene is placed so); with the certificate on below the loop they do not."""
    s = closed_runs["no_cbf"].summary
    assert s["loop"] == "closed" and not s["cbf"] and not s["body_filter"]
    assert s["contacts_pairs"] > 0 and s["min_pair_distance_body"] < s["d_s"]
    s = closed_runs["no_cbf_cert"].summary
    assert not s["cbf"] and s["body_filter"] and s["body_filter_active_s"] > 0
    assert s["contacts_pairs"] == 0 and s["min_pair_distance_body"] > s["d_s"]


def test_x_is_the_measured_state_and_x_cmd_what_the_bodies_followed(closed_runs):
    traj = closed_runs["saar"].trajectory
    origin = traj["origin"]
    np.testing.assert_allclose(traj["x"], traj["body_pos"] - origin, atol=1e-12)  # no noise: the body itself
    np.testing.assert_allclose(traj["tracking_error"], np.linalg.norm(traj["body_pos"] - origin - traj["x_cmd"],
                                                                      axis=2), atol=1e-12)
    dt = traj["t"][1] - traj["t"][0]  # 1 ms: one output sample per control period here
    np.testing.assert_allclose(np.diff(traj["x_cmd"], axis=0), dt * traj["v"][:-1], atol=1e-12)
    # the commanded velocity is A_i x_i + B_i u_i on the measured state (eq: follower dynamics)
    v = np.einsum("iab,kib->kia", traj["A"], traj["x"]) + np.einsum("iab,kib->kia", traj["B"], traj["u"])
    np.testing.assert_allclose(v, traj["v"], atol=1e-9)
    leaders = LeaderGenerator(traj["S"], traj["leaders"][0])
    np.testing.assert_allclose(traj["leaders"][::997], [leaders(t) for t in traj["t"][::997]], atol=1e-12)


def test_the_closed_loop_departs_from_the_reference_loop(closed_runs, paper):
    """Same scene in the reference loop: close (the point masses follow well), yet not the same run."""
    ref = run_scene(paper.with_(duration=2.0), body="pointmass", progress=False)
    closed = closed_runs["saar"].trajectory
    assert ref.summary["loop"] == "reference" and "x_cmd" not in ref.trajectory
    k = len(ref.trajectory["t"])
    gap = np.abs(closed["x"][:k] - ref.trajectory["x"]).max()
    assert 0.0 < gap < 0.05


def test_measurement_noise_reaches_the_controller(paper):
    noise = MeasurementNoise(position=0.005, velocity=0.0, seed=4)
    r = run_scene(_closed(paper.with_(duration=0.5), noise=noise), body="pointmass", progress=False)
    err = (r.trajectory["x"] - (r.trajectory["body_pos"] - r.trajectory["origin"]))[1:]
    assert np.std(err) == pytest.approx(0.005, rel=0.1) and abs(np.mean(err)) < 1e-3


def test_reference_loop_is_the_default_and_unchanged(paper, tmp_path):
    """``loop = "reference"`` spelt out in the scene file gives the run of a scene without the field."""
    text = PAPER_SCENE.read_text()
    assert "loop =" not in text
    spelt = tmp_path / "paper_reference.toml"
    spelt.write_text(text.replace("[physics]\n", '[physics]\nloop = "reference"\n', 1))
    a = run_scene(load_scene(PAPER_SCENE).with_(duration=1.0), body="pointmass", progress=False)
    b = run_scene(load_scene(spelt).with_(duration=1.0), body="pointmass", progress=False)
    assert a.summary["loop"] == b.summary["loop"] == "reference"
    for key, val in a.trajectory.items():
        if isinstance(val, np.ndarray) and val.dtype.kind in "fbi":
            assert np.array_equal(val, b.trajectory[key]), key


def test_bad_loop_input(paper, tmp_path):
    bad = tmp_path / "bad_loop.toml"
    bad.write_text(PAPER_SCENE.read_text().replace("[physics]\n", '[physics]\nloop = "open"\n', 1))
    with pytest.raises(SceneError, match=r"physics\.loop.*reference, closed"):
        load_scene(bad)
    with pytest.raises(InputError, match="--body pointmass or quadrotor"):
        run_scene(_closed(paper), body="none", out_dir=tmp_path / "none", progress=False)
    assert not (tmp_path / "none").exists()


def test_rerun_view_and_figures_of_the_closed_loop(closed_runs, tmp_path):
    from rerun.chunk import RrdReader

    from saar_mj.record import figures as F
    from saar_mj.record.rerun_rec import record_rerun

    saar = closed_runs["saar"]
    stats = record_rerun(saar.trajectory, saar.summary, rrd_path=tmp_path / "closed.rrd")
    entities = {c.entity_path.lstrip("/") for c in RrdReader(tmp_path / "closed.rrd").stream().to_chunks()}
    assert stats["entities"] > 0 and {"world/followers/shells", "series/tracking/error"} <= entities
    runs = {name: closed_runs[name].trajectory for name in ("standard", "saar")}
    paths = F.write_figures(tmp_path / "figs", saar.scenario, runs, body="pointmass", video=False, progress=False,
                            snapshot_size=(160, 120))
    names = {p.name for p in paths}
    assert {"fig3_containment_errors.png", "fig4_pair_distances.png", "fig2c_saar_t8.png"} <= names
    assert all(p.stat().st_size > 1000 for p in paths)
