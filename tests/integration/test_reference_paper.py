"""End to end on the paper's scene, 20 s, reference layer only (body none)."""

import json

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.metrics import ec_norm, pair_distances
from saar_mj.record.outputs import load_trajectory
from saar_mj.runner import run_scene
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, ReferenceSystem, integrate
from saar_mj.scenario import PAPER_SCENE, load_scene, scenario_from_arrays

# Measured on the paper scene (README "Results"): tail max of ||e_c|| 0.142, min distance 0.3546 m.
SAAR_TAIL_BOUND = 0.3  # what this test accepts for ||e_c|| over the last quarter of the run
DISTANCE_TOL = 1e-4  # m, integration tolerance on the CBF guarantee ||x_i - x_j|| >= d_s

CONTRACT_SUMMARY = {"scene", "controller", "body", "duration_s", "wall_s", "real_time_factor", "ec_norm_final",
                    "ec_norm_tail_max", "min_pair_distance", "min_pair_distance_body", "contacts_pairs",
                    "contacts_floor", "max_tracking_error", "d_s", "d_s_reference", "cbf", "observer",
                    "compensation", "status", "stopped_at", "qp_infeasible"}
CONTRACT_NPZ = {"t", "x", "leaders", "zeta", "theta", "rhohat", "u", "ubar", "e_c", "origin", "A", "B", "S",
                "adjacency", "pinning", "Q", "U", "d_s", "q", "alpha", "c", "delta", "c0", "attack_a_amp",
                "attack_a_rate", "attack_ol_amp", "attack_ol_rate", "attack_start", "attack_exponent", "gammahat",
                "cbf_active"}


def test_saar_contains_and_keeps_distance(paper_runs):
    s = paper_runs["saar"].summary
    assert s["status"] == "completed"
    traj = paper_runs["saar"].trajectory
    assert np.all(np.isfinite(ec_norm(traj["e_c"])))
    assert s["ec_norm_tail_max"] < SAAR_TAIL_BOUND
    assert s["min_pair_distance"] >= s["d_s"] - DISTANCE_TOL
    assert s["qp_infeasible"] == 0
    assert traj["cbf_active"].any()  # the filter really acted


def _tail_growth(run) -> tuple[float, list[float]]:
    """Over the last quarter of the run: the slope of log ||e_c|| (1/s, least squares) and the
    maxima of ||e_c|| over the tail's four successive quarters."""
    t, e = run.trajectory["t"], ec_norm(run.trajectory["e_c"])
    tail = t >= 0.75 * t[-1]
    t, e = t[tail], e[tail]
    q = len(t) // 4
    return float(np.polyfit(t, np.log(e), 1)[0]), [float(e[k * q:(k + 1) * q].max()) for k in range(4)]


def test_standard_diverges(paper_runs):
    """The standard controller's error keeps growing through the tail at about the attacks' own
    exponential rates (0.04 to 0.17 1/s in the scene): each quarter of the tail peaks higher
    than the last, 30 % and more from the first to the last.  An error that stayed bounded at
    an offset, however large, fails this; SAAR's own error over the same tail does not grow."""
    assert paper_runs["standard"].summary["ec_norm_final"] > 10 * paper_runs["saar"].summary["ec_norm_tail_max"]
    rate, peaks = _tail_growth(paper_runs["standard"])
    assert 0.03 < rate < 0.2
    assert all(b > a for a, b in zip(peaks, peaks[1:])) and peaks[-1] > 1.3 * peaks[0]
    rate, peaks = _tail_growth(paper_runs["saar"])
    assert rate < 0.01 and peaks[-1] <= peaks[0]


def test_cbf_is_needed(paper_runs):
    s = paper_runs["no_cbf"].summary
    assert s["cbf"] is False
    assert s["min_pair_distance"] < s["d_s"]


def test_no_compensation_and_fixed_observer_lose_containment(paper_runs):
    bound = paper_runs["saar"].summary["ec_norm_tail_max"]
    for flags in (dict(no_compensation=True), dict(observer="fixed")):
        r = run_scene(None, ControllerOptions.from_flags(**flags), body="none", progress=False)
        assert r.summary["ec_norm_tail_max"] > 3 * bound, flags


def test_outputs_follow_the_contract(paper_runs):
    out = paper_runs["saar"].out_dir
    summary = json.loads((out / "summary.json").read_text())
    assert CONTRACT_SUMMARY <= set(summary)
    traj = load_trajectory(out)
    assert CONTRACT_NPZ <= set(traj)
    T, N, n = traj["x"].shape
    assert traj["leaders"].shape == (T, 4, n) and traj["u"].shape == (T, N, 3)
    assert traj["cbf_active"].shape == (T, N, N) and traj["theta"].shape == (T, N)
    np.testing.assert_allclose(np.diff(traj["t"]), 1e-3, atol=1e-12)
    assert traj["t"][-1] == pytest.approx(20.0)
    assert "body_pos" not in traj
    np.testing.assert_allclose(ec_norm(traj["e_c"])[-1], summary["ec_norm_final"])
    assert pair_distances(traj["x"]).min() == pytest.approx(summary["min_pair_distance"])


def test_identical_runs_give_identical_arrays(paper_runs, tmp_path):
    again = run_scene(None, ControllerOptions(), body="none", out_dir=tmp_path / "again", progress=False)
    a, b = load_trajectory(paper_runs["saar"].out_dir), load_trajectory(again.out_dir)
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    s1, s2 = paper_runs["saar"].summary, again.summary
    volatile = {"wall_s", "real_time_factor", "integrator"}
    assert {k: v for k, v in s1.items() if k not in volatile} == {k: v for k, v in s2.items() if k not in volatile}


def test_npz_alone_resimulates_the_run(paper_runs):
    traj = load_trajectory(paper_runs["standard"].out_dir)
    sc = scenario_from_arrays(traj)
    ref = integrate(build_reference(sc, design(sc), ControllerOptions.from_flags("standard")), sc.duration, 1e-3)
    np.testing.assert_array_equal(ref.x, traj["x"])


def test_osqp_and_exact_solvers_give_the_same_trajectory():
    sc = load_scene(PAPER_SCENE).with_(duration=4.0)
    runs = {}
    for solver in ("exact", "osqp"):
        from dataclasses import replace

        s = sc.with_(integration=replace(sc.integration, qp_solver=solver))
        runs[solver] = integrate(ReferenceSystem(s, design(s), ControllerOptions()), 4.0, 1e-3)
    assert runs["exact"].cbf_active.any()
    np.testing.assert_allclose(runs["exact"].x, runs["osqp"].x, atol=1e-5)


def test_observer_alone_converges_to_convex_combinations():
    sc = load_scene(PAPER_SCENE)
    a = sc.attacks
    no_attacks = a.__class__(a.start, a.exponent, 0 * a.a_amp, a.a_rate, 0 * a.ol_amp, a.ol_rate)
    sc = sc.with_(attacks=no_attacks, duration=10.0)
    dz = design(sc)
    for opts in (ControllerOptions(), ControllerOptions.from_flags("standard")):
        ref = integrate(ReferenceSystem(sc, dz, opts), 10.0, 1e-2)
        target = np.einsum("im,tmn->tin", dz.W, ref.leaders)
        err0 = np.linalg.norm(ref.zeta[0] - target[0])
        err = np.linalg.norm(ref.zeta[-1] - target[-1])
        assert err < 1e-4 * err0, (opts, err)


def test_non_finite_state_stops_cleanly(tmp_path):
    import subprocess
    import sys
    import tomllib

    import tomli_w

    data = tomllib.loads(PAPER_SCENE.read_text())
    for f in data["followers"]:
        f["attack_a"]["rate"] = [60.0, 60.0, 60.0]
    data["scene"]["duration"] = 16.0
    path = tmp_path / "runaway.toml"
    path.write_text(tomli_w.dumps(data))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "saar_mj", "run", str(path), "--body", "none", "--controller",
                           "standard", "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert proc.returncode == 3, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "non-finite" and 3.0 <= s["stopped_at"] < 16.0
    traj = load_trajectory(out)
    assert 2.9 < traj["t"][-1] <= s["stopped_at"] and np.all(np.isfinite(traj["x"]))
    assert "stopped" in proc.stderr


def test_neighbourhood_scheme_keeps_the_distance():
    from saar_mj.scenario import SafetySettings

    sc = load_scene(PAPER_SCENE).with_(safety=SafetySettings("neighbourhood", speed_bound=20.0, refresh_period=0.05))
    r = run_scene(sc, ControllerOptions(), body="none", progress=False)
    s = r.summary
    assert s["cbf_scheme"] == "neighbourhood" and s["neighbourhood_radius"] == pytest.approx(0.3 + 2 * 20 * 0.05)
    assert s["speed_bound_violations"] == 0  # the radius argument held at every sample
    assert s["min_pair_distance"] >= s["d_s"] - DISTANCE_TOL
    assert s["ec_norm_tail_max"] < SAAR_TAIL_BOUND
    # a speed bound that is too low is caught, not ignored
    slow = sc.with_(safety=SafetySettings("neighbourhood", speed_bound=5.0, refresh_period=0.05))
    assert run_scene(slow, ControllerOptions(), body="none", duration=4.0, progress=False).summary[
        "speed_bound_violations"] > 0
