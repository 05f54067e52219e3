"""``saar-mj sweep``: SPEC validation, seeds, rows, reproducibility, the safety claim with and
without the CBF (scenes/sweep_small.toml), failed runs as rows, and Ray against a real local head
node."""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from saar_mj.errors import SceneError
from saar_mj.scenario import SCENES_DIR
from saar_mj.sweep import (NOT_REPRODUCIBLE, add_parser, build_tasks, cmd_sweep, load_spec, parse_spec, run_pool,
                           run_seeds)

SMALL = SCENES_DIR / "sweep_small.toml"
PAPER_SWEEP = SCENES_DIR / "sweep_paper.toml"
D_S = 0.3


def sweep(*argv: str) -> int:
    """Call the subcommand the way the CLI will: its own parser, then cmd_sweep."""
    parser = argparse.ArgumentParser(prog="saar-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return cmd_sweep(parser.parse_args(["sweep", *argv]))


def rows(out: Path) -> list[dict[str, str]]:
    with open(out / "runs.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def without(table: list[dict[str, str]], keys=NOT_REPRODUCIBLE) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in keys} for r in table]


@pytest.fixture(scope="module")
def small_saar(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "saar"
    assert sweep(str(SMALL), "--out", str(out), "--workers", "2", "--quiet") == 0
    return out


# --------------------------------------------------------------------------------------------
# Runs


def test_small_sweep_rows_and_safety(small_saar):
    table = rows(small_saar)
    spec = load_spec(SMALL)
    assert [int(r["run"]) for r in table] == list(range(spec.runs))
    assert [int(r["seed"]) for r in table] == run_seeds(spec.seed, spec.runs)
    for r in table:
        assert r["status"] == "completed", r
        assert int(r["contacts_pairs"]) == 0 and int(r["contacts_floor"]) == 0
        assert float(r["min_pair_distance"]) >= D_S and float(r["min_pair_distance_body"]) >= D_S
        assert 0 < float(r["ec_norm_tail_max"]) < 10
        assert 0.8 <= float(r["attack_amp_scale"]) <= 1.2 and 8 <= float(r["q"]) <= 12
        assert float(r["x0_shift_max"]) <= spec.x0_jitter + 1e-12
        assert float(r["kappa"]) > 0
    meta = json.loads((small_saar / "sweep.json").read_text())
    agg = meta["aggregate"]
    assert agg["runs"] == spec.runs and agg["completed"] == spec.runs
    assert agg["runs_with_contacts"] == 0 and agg["non_finite"] == 0 and agg["errors"] == 0
    assert agg["inaccurate"] == 0 and agg["runs_with_steps_at_min"] == agg["runs_with_newton_unresolved"] == 0
    assert agg["runs_with_companion"] == 0
    assert agg["ec_norm_tail_max"] == {**agg["ec_norm_tail_max_completed"], "runs_not_completed": 0}
    for r in table:  # the integrator's counters are columns (the paper family integrates with Radau)
        assert int(r["steps"]) > 0 and int(r["steps_at_min"]) == int(r["newton_unresolved"]) == 0
        assert r["speed_bound_violations"] == "0"
        assert r["companion_status"] == r["companion_ec_norm_tail_max"] == ""  # no companion ran
    assert agg["min_pair_distance_min"] >= D_S
    assert meta["spec"]["runs"] == spec.runs and meta["backend"]["kind"] == "process-pool"
    assert meta["provenance"]["saar_mj_version"] and meta["provenance"]["started"]
    assert (small_saar / "sweep.png").stat().st_size > 1000
    assert not [p for p in small_saar.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_small_sweep_is_reproducible_across_worker_counts(small_saar, tmp_path):
    out = tmp_path / "again"
    assert sweep(str(SMALL), "--out", str(out), "--workers", "1", "--quiet") == 0
    assert without(rows(out)) == without(rows(small_saar))


def test_small_sweep_without_cbf_breaks_d_s(tmp_path):
    out = tmp_path / "nocbf"
    assert sweep(str(SMALL), "--no-cbf", "--out", str(out), "--quiet") == 0
    table = rows(out)
    assert len(table) == load_spec(SMALL).runs
    assert any(float(r["min_pair_distance"]) < D_S for r in table)
    assert any(int(r["contacts_pairs"]) > 0 for r in table)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["spec"]["controller"]["no_cbf"] is True
    assert meta["aggregate"]["runs_with_contacts"] >= 1


def test_failed_and_non_finite_runs_are_rows():
    spec = load_spec(SMALL).with_(runs=2, duration=1.0)
    bad_body, guarded = build_tasks(spec)
    bad_body.body = "submarine"  # run_scene raises InputError
    sc = guarded.scenario
    guarded.scenario = sc.with_(integration=replace(sc.integration, wall_timeout=1e-6))  # the guard stops it
    got = sorted(run_pool([bad_body, guarded], workers=1, on_row=lambda r: None), key=lambda r: r["run"])
    assert [r["run"] for r in got] == [0, 1]
    assert got[0]["status"] == "error" and "InputError" in got[0]["error"] and "--body" in got[0]["error"]
    assert got[0]["seed"] == bad_body.seed and got[0]["kappa"] == bad_body.values["kappa"]
    assert got[1]["status"] == "timed-out" and "wall-time limit" in got[1]["error"]


def test_exit_status_3_when_a_run_fails(tmp_path, monkeypatch):
    import saar_mj.sweep as sw
    import saar_mj.sweep.command as command

    def fake_pool(tasks, workers, on_row):  # run 1 fails, run 0 "completes" without simulating
        out = []
        for t in tasks:
            row = sw.error_row(t, "RuntimeError: boom")
            if t.index == 0:
                row.update(status="completed", error=None)
            on_row(row)
            out.append(row)
        return out

    monkeypatch.setattr(command, "run_pool", fake_pool)
    out = tmp_path / "fail"
    assert sweep(str(SMALL), "--runs", "2", "--out", str(out), "--quiet") == 3
    table = rows(out)
    assert [r["status"] for r in table] == ["completed", "error"]
    assert table[1]["error"] == "RuntimeError: boom"
    agg = json.loads((out / "sweep.json").read_text())["aggregate"]
    assert agg["errors"] == 1 and agg["not_completed"][0]["run"] == 1


# --------------------------------------------------------------------------------------------
# Seeds and perturbations (no simulation)


def test_run_seeds_do_not_depend_on_the_number_of_runs():
    assert run_seeds(5, 3) == run_seeds(5, 10)[:3]
    assert len(set(run_seeds(5, 100))) == 100
    spec = load_spec(PAPER_SWEEP)
    few = build_tasks(spec.with_(runs=3))
    more = build_tasks(spec, indices=[0, 1, 2])
    for a, b in zip(few, more):
        assert a.seed == b.seed and a.values == b.values
        assert (a.scenario.x0 == b.scenario.x0).all()


def test_perturbations_are_applied_to_the_scene():
    spec = load_spec(PAPER_SWEEP)
    base = build_tasks(parse_spec({"sweep": {"runs": 1}}, None))[0].scenario
    for t in build_tasks(spec.with_(runs=5)):
        sc, v = t.scenario, t.values
        assert (sc.q == v["q"]).all() and (sc.alpha == v["alpha"]).all() and (sc.c == v["c"]).all()
        assert sc.delta[0, 1] == v["delta"]
        assert sc.attacks.a_amp == pytest.approx(base.attacks.a_amp * v["attack_amp_scale"])
        assert sc.attacks.ol_rate == pytest.approx(base.attacks.ol_rate * v["attack_rate_scale"])
        assert v["kappa"] == pytest.approx(max(sc.attacks.a_rate.max(), sc.attacks.ol_rate.max()))
        shift = ((sc.x0 - base.x0) ** 2).sum(axis=1) ** 0.5
        assert shift.max() == pytest.approx(v["x0_shift_max"]) and shift.max() <= 0.25
        assert v["dx0_1_x"] == pytest.approx(sc.x0[0, 0] - base.x0[0, 0])


def test_paper_sweep_spec_is_valid():
    spec = load_spec(PAPER_SWEEP)
    assert spec.runs == 200 and spec.body == "pointmass" and not spec.no_cbf
    assert set(spec.ranges) == {"attack_amp_scale", "attack_rate_scale", "q", "alpha", "c", "delta"}


def _close_start_scene(tmp_path) -> Path:
    """The paper scene with followers 1 and 2 starting 0.31 m apart (just above d_s)."""
    text = (SCENES_DIR / "paper.toml").read_text().replace("x0 = [0.0, 2.0, 0.0]", "x0 = [2.0, 0.31, 0.0]")
    path = tmp_path / "close.toml"
    path.write_text(text)
    return path


def test_initial_positions_closer_than_d_s_are_redrawn(tmp_path):
    scene = _close_start_scene(tmp_path)
    spec = parse_spec({"sweep": {"runs": 20, "scene": str(scene)}, "perturb": {"x0_jitter": 0.2}}, None)
    tasks = build_tasks(spec)
    assert any(t.values["x0_redraws"] > 0 for t in tasks)
    assert all(t.values["x0_min_separation"] >= D_S for t in tasks)
    assert [t.values for t in tasks] == [t.values for t in build_tasks(spec)]  # redraws are deterministic


def test_jitter_that_cannot_keep_d_s_is_reported(tmp_path, monkeypatch):
    import saar_mj.sweep.tasks as tasks

    monkeypatch.setattr(tasks, "MAX_REDRAWS", 1)
    spec = parse_spec({"sweep": {"runs": 50, "scene": str(_close_start_scene(tmp_path))},
                       "perturb": {"x0_jitter": 0.2}}, tmp_path / "spec.toml")
    with pytest.raises(SceneError) as err:
        build_tasks(spec)
    assert err.value.field == "perturb.x0_jitter" and "reduce the jitter radius" in err.value.message


# --------------------------------------------------------------------------------------------
# Bad SPECs


def _write(tmp_path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, field, words", [
    ("[sweep]\nruns = 2\n[perturb]\ngain_q = [1, 2]\n", "perturb.gain_q", "unknown key"),
    ("[sweep]\nruns = 2\nworkers = 3\n", "sweep.workers", "unknown key"),
    ("[sweep]\nruns = 2\n[ray]\naddress = 'x'\n", "ray", "unknown key"),
    ("[sweep]\nruns = 2\n[perturb]\nq = [20.0, 5.0]\n", "perturb.q", "low must not exceed high"),
    ("[sweep]\nruns = 2\n[perturb]\nc = [0.0, 0.01]\n", "perturb.c", "> 0"),
    ("[sweep]\nruns = 2\n[perturb]\nalpha = [1, 2, 3]\n", "perturb.alpha", "[low, high]"),
    ("[sweep]\nruns = 2\n[perturb]\nattack_amp_scale = 'big'\n", "perturb.attack_amp_scale", "number"),
    ("[sweep]\nruns = 2\n[perturb]\nx0_jitter = -0.1\n", "perturb.x0_jitter", "non-negative"),
    ("[sweep]\nruns = 0\n", "sweep.runs", "at least 1"),
    ("[sweep]\nruns = 2.5\n", "sweep.runs", "integer"),
    ("[sweep]\nseed = 1\n", "sweep.runs", "missing"),
    ("[sweep]\nruns = 2\nbody = 'drone'\n", "sweep.body", "none, pointmass, quadrotor"),
    ("[sweep]\nruns = 2\nscene = 'nowhere.toml'\n", "sweep.scene", "no such scene"),
    ("[sweep]\nruns = 2\n[controller]\nno_cbf = 'yes'\n", "controller.no_cbf", "true or false"),
    ("[sweep]\nruns = 2\n[controller]\ncontroller = 'standard'\nobserver = 'resilient'\n", "controller.observer",
     "fixed-gain"),
    ("[sweep\nruns = 2\n", "<file>", "not valid TOML"),
])
def test_bad_spec_names_the_field(tmp_path, text, field, words):
    path = _write(tmp_path, text)
    with pytest.raises(SceneError) as err:
        load_spec(path)
    assert err.value.field == field
    assert err.value.path == path and str(path) in str(err.value)
    assert words in err.value.message
    assert err.value.exit_status == 2


def test_bad_spec_exit_status_2_and_nothing_written(tmp_path, capsys):
    from saar_mj.sweep import main

    path = _write(tmp_path, "[sweep]\nruns = 2\n[perturb]\nq = [20.0, 5.0]\n")
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 2
    assert "field 'perturb.q'" in capsys.readouterr().err
    assert not out.exists()


def test_bad_base_scene_names_the_scene_file(tmp_path):
    bad = tmp_path / "scene.toml"
    bad.write_text((SCENES_DIR / "paper.toml").read_text().replace("d_s = 0.3", "d_s = -0.3"))
    path = _write(tmp_path, f"[sweep]\nruns = 2\nscene = '{bad.name}'\n")
    with pytest.raises(SceneError) as err:
        load_spec(path)
    assert err.value.path == bad and err.value.field == "scene.d_s"


def test_ray_missing_gives_install_hint(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    from saar_mj.errors import InputError

    with pytest.raises(InputError, match=r"pip install 'saar-mj\[ray\]'"):
        sweep(str(SMALL), "--ray", "--out", str(tmp_path / "o"), "--quiet")
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------------------------
# Ray


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_head(tmp_path, monkeypatch):
    """A real local Ray head node (its own process group, stopped by terminating it; ``ray stop``
    would also stop every other Ray node of this user on the machine).  Token authentication is
    off for the head and the sweep process, so that the machine-wide token file (~/.ray, which a local
    ``ray.init()`` creates and other Ray users may rewrite) does not matter."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'saar-mj[ray]')")
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.exists():
        pytest.skip(f"the ray command is not installed next to {sys.executable}")
    port = _free_port()
    log = tmp_path / "ray_head.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [str(ray_bin), "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
             "--disable-usage-stats", "--block"],
            stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while not (found := re.search(r"ray start --address='([^']+)'", log.read_text())):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"ray start --head did not come up:\n{log.read_text()[-3000:]}")
            time.sleep(0.2)
        yield found.group(1)  # NODE_IP:PORT as printed by ray start
    finally:
        proc.send_signal(signal.SIGTERM)  # --block: the command stops the node's processes on exit
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def test_ray_sweep_against_a_head_node(ray_head, tmp_path, small_saar):
    """The sweep command in its own process, as a user runs it: Ray reads RAY_AUTH_MODE once per
    process (Ray 2.61), and this test process may have imported Ray before the fixture set it."""
    out = tmp_path / "ray"
    proc = subprocess.run([sys.executable, "-m", "saar_mj", "sweep", str(SMALL), "--runs", "2", "--ray", ray_head,
                           "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = rows(out)
    assert [int(r["run"]) for r in table] == [0, 1]
    assert all(r["status"] == "completed" and int(r["contacts_pairs"]) == 0 for r in table)
    # the same rows as the process pool: rows depend on the seed only, not on the back end
    assert without(table) == without(rows(small_saar))[:2]
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["backend"] == {"kind": "ray", "address": ray_head}


def test_ray_address_without_a_head_node_fails_fast(tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'saar-mj[ray]')")
    from saar_mj.errors import InputError

    t0 = time.monotonic()
    with pytest.raises(InputError, match="no Ray head node answers"):
        sweep(str(SMALL), "--ray", f"127.0.0.1:{_free_port()}", "--out", str(tmp_path / "o"), "--quiet")
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "o").exists()


def test_aggregate_counts_every_run():
    """Runs that did not complete enter the tail statistics as unbounded: with 1 of 4 runs inaccurate
    the p50 is a completed run's value and the max is unbounded (null in JSON); the counters of
    every row are summed up."""
    from saar_mj.sweep import aggregate

    def row(run, status, tail, **counters):
        base = dict(run=run, seed=run, status=status, ec_norm_tail_max=tail, min_pair_distance=0.4,
                    min_pair_distance_body=None, contacts_pairs=None, contacts_floor=None, max_tracking_error=None,
                    qp_infeasible=0, kappa=0.1, error=None if status == "completed" else "why",
                    steps=10, rejected_steps=0, steps_at_min=0, newton_misses=0, newton_unresolved=0,
                    speed_bound_violations=0)
        return {**base, **counters}

    rows_ = [row(0, "completed", 0.1), row(1, "completed", 0.2, companion_status="completed"),
             row(2, "completed", 0.3, rejected_steps=4),
             row(3, "inaccurate", 0.9, steps_at_min=2, newton_misses=3, newton_unresolved=1, rejected_steps=30),
             row(4, "inaccurate", 0.4, companion_status="completed")]
    agg = aggregate(rows_[:4], 0.3, 4, ec_tail_bound=0.25)
    assert agg["completed"] == 3 and agg["inaccurate"] == 1
    assert agg["runs_with_companion"] == 1 and agg["runs_flagged_by_companion"] == 0
    flagged = aggregate(rows_, 0.3, 5)  # run 4 completed, and its companion run parted from it
    assert flagged["runs_with_companion"] == 2 and flagged["runs_flagged_by_companion"] == 1
    assert agg["runs_with_steps_at_min"] == agg["runs_with_newton_unresolved"] == agg["runs_with_newton_misses"] == 1
    assert agg["rejected_steps_total"] == 34 and agg["runs_with_speed_bound_violations"] == 0
    every, completed = agg["ec_norm_tail_max"], agg["ec_norm_tail_max_completed"]
    assert every["runs_not_completed"] == 1 and every["max"] == float("inf") and every["p50"] == 0.2
    assert every["min"] == completed["min"] == 0.1 and completed["max"] == 0.3
    assert agg["completed_over_ec_tail_bound"] == 1 and agg["runs_over_ec_tail_bound"] == 2
    assert agg["not_completed"] == [{"run": 3, "seed": 3, "status": "inaccurate", "error": "why"}]


def test_small_sweep_without_cbf_keeps_d_s_with_the_body_certificate(tmp_path):
    """The SPEC's body certificate is off; --body-filter on turns it on for every run: the same
    no-CBF runs then keep their shells apart."""
    out = tmp_path / "nocbf-bodyfilter"
    assert sweep(str(SMALL), "--no-cbf", "--body-filter", "on", "--runs", "2", "--out", str(out), "--quiet") == 0
    table = rows(out)
    assert all(r["body_filter"] == "True" and int(r["contacts_pairs"]) == 0 for r in table)
    assert all(float(r["min_pair_distance_body"]) >= D_S for r in table)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["spec"]["body_filter"] is True and meta["aggregate"]["runs_with_contacts"] == 0
    assert load_spec(SMALL).body_filter is False
