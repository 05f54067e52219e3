"""60 s of the paper scene, and Ctrl-C in the middle of a run."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from saar_mj.record.outputs import load_trajectory


def run_cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "saar_mj", "run", *args], capture_output=True, text=True, **kw)


def test_sixty_seconds_stop_cleanly_or_hold(tmp_path):
    # The paper's boundary layer exp(-c t^2) shrinks to ~1e-9 by 45 s: the run must stop with the
    # cause and the time, keeping what it computed, not crawl.
    proc = run_cli("--body", "none", "--duration", "60", "--out", str(tmp_path / "paper"), "--quiet")
    assert proc.returncode == 3, proc.stderr
    s = json.loads((tmp_path / "paper" / "summary.json").read_text())
    assert s["status"] == "non-finite" and 40.0 < s["stopped_at"] < 60.0
    assert "step size collapsed" in s["stop_reason"] and "boundary layer" in s["stop_reason"]
    assert f"{s['stopped_at']:.3f}" in proc.stderr
    traj = load_trajectory(tmp_path / "paper")
    assert np.all(np.isfinite(traj["x"])) and traj["t"][-1] > 40.0
    assert s["min_pair_distance"] >= 0.3 - 1e-4
    # With the labelled deviation (a floor on the layer width) the 60 s run holds.
    proc = run_cli("--body", "none", "--duration", "60", "--layer-floor", "1e-3", "--out", str(tmp_path / "floor"),
                   "--quiet")
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "floor" / "summary.json").read_text())
    assert s["status"] == "completed" and s["ec_norm_tail_max"] < 0.5 and s["min_pair_distance"] >= 0.3 - 1e-4


def test_ctrl_c_leaves_complete_outputs(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, SAAR_MJ_PROGRESS="1")
    proc = subprocess.Popen([sys.executable, "-m", "saar_mj", "run", "--body", "pointmass", "--duration", "40",
                             "--layer-floor", "1e-3", "--out", str(out)],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
    # wait until the reference layer is well under way, then press Ctrl-C
    buf = b""
    deadline = time.time() + 120
    while time.time() < deadline:
        chunk = os.read(proc.stderr.fileno(), 4096)
        if not chunk:
            break
        buf += chunk
        if b"reference" in buf and b"/40.00" in buf.split(b"\r")[-1]:
            value = float(buf.split(b"\r")[-1].split(b"]")[1].split(b"/")[0])
            if value > 5.0:
                break
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and 5.0 < s["stopped_at"] < 40.0
    traj = load_trajectory(out)
    assert abs(traj["t"][-1] - s["stopped_at"]) < 0.01
    assert traj["body_pos"].shape[0] == traj["t"].shape[0]
    assert np.all(np.isfinite(traj["x"]))
