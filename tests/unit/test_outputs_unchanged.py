"""The outputs of short runs through every layer match the committed fingerprint.

``scripts/output_digest.py`` runs the cases and writes the fingerprint (sums, extremes and end
values of every trajectory array, every summary value); floats agree within its RTOL relative to
the array's magnitude, so another CPU's last bits pass and a change of behaviour does not.  A
change that means to change the outputs writes the fingerprint again:
``python scripts/output_digest.py --fingerprint --write tests/data/output_fingerprint.json``
(it sits with the unit tests so that every change runs it before it is merged).
"""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from saar_mj.record.outputs import load_trajectory, record_run
from saar_mj.runner import run_scene, simulate
from saar_mj.saar.reference import ControllerOptions

ROOT = Path(__file__).resolve().parents[2]
FINGERPRINT = ROOT / "tests" / "data" / "output_fingerprint.json"


def _digest_module():
    spec = importlib.util.spec_from_file_location("output_digest", ROOT / "scripts" / "output_digest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def digest():
    return _digest_module()


@pytest.fixture(scope="module")
def committed():
    return json.loads(FINGERPRINT.read_text())


def test_every_case_matches_the_committed_fingerprint(digest, committed):
    now = digest.run_all("fingerprint")
    assert sorted(now) == sorted(committed)
    changed = digest.differences(committed, now)
    assert changed == [], (f"{len(changed)} outputs changed (first: {changed[:3]}); where the change is meant, write "
                           "the fingerprint again: python scripts/output_digest.py --fingerprint --write "
                           "tests/data/output_fingerprint.json")


def test_a_small_change_of_the_scene_is_seen(digest, committed):
    """The same comparison fails when the leaders start 10 micrometres elsewhere."""
    name, sc, body, duration = next(digest.cases(short=True))
    moved = sc.with_(leaders_x0=sc.leaders_x0 + 1e-5)
    run = run_scene(moved, body=body, duration=duration, progress=False)
    changed = digest.differences(committed[name], digest.fingerprint(run.summary, run.trajectory))
    assert any(line.startswith("trajectory.x.") for line in changed), changed


def test_simulate_writes_nothing_and_record_run_writes_the_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sc = next(_digest_module().cases(short=True))[1].with_(duration=0.2)
    run = simulate(sc, ControllerOptions(), "none")
    assert run.out_dir is None and list(tmp_path.iterdir()) == []
    out = record_run(run, tmp_path / "run")
    assert out == run.out_dir and sorted(p.name for p in out.iterdir()) == ["summary.json", "trajectory.npz"]
    saved = load_trajectory(out)
    assert sorted(saved) == sorted(run.trajectory)
    np.testing.assert_array_equal(saved["x"], run.trajectory["x"])
    assert json.loads((out / "summary.json").read_text())["status"] == run.summary["status"]
