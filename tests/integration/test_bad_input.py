"""The bad-input matrix: every malformed scene or command line gets exit status 2, a one- or
two-line message naming the file (or flag) and the field, and no output at all."""

import copy
import os
import tomllib

import pytest
import tomli_w

from saar_mj.cli import main
from saar_mj.scenario import PAPER_SCENE

BASE = tomllib.loads(PAPER_SCENE.read_text())


def f(k):
    return lambda d: d["followers"][k]


SCENE_CASES = {
    "missing key": (lambda d: d["leaders"].pop("S"), "leaders.S"),
    "unknown key": (lambda d: f(0)(d).update(gain=1.0), "followers[0].gain"),
    "wrong shape": (lambda d: f(2)(d).update(B=[[1.0, 0.0, 0.0]]), "followers[2].B"),
    "not a number": (lambda d: d["scene"].update(d_s="wide"), "scene.d_s"),
    "NaN": (lambda d: f(1)(d).update(q=float("nan")), "followers[1].q"),
    "inf": (lambda d: d["leaders"]["x0"][0].__setitem__(0, float("inf")), "leaders.x0"),
    "negative d_s": (lambda d: d["scene"].update(d_s=-0.3), "scene.d_s"),
    "uncontrollable pair": (lambda d: f(0)(d).update(B=[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0]]), "followers[0].B"),
    "unsolvable regulator equation": (
        lambda d: f(0)(d).update(B=[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], U=[[1.0, 0.0], [0.0, 1.0]],
                                 A=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -3.0]]), "followers[0].B"),
    "unreachable follower": (lambda d: d["graph"].update(pinning=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                   [0, 0, 0, 0]],
                                                          adjacency=[[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0],
                                                                     [0, 0, 0, 0]]), "graph.pinning"),
    "S against Assumption 2": (lambda d: d["leaders"].update(S=[[0.5, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]),
                               "leaders.S"),
    "followers closer than d_s": (lambda d: f(3)(d).update(x0=[1.9, 0.1, 0.0]), "followers[3].x0"),
    "control period not a multiple": (lambda d: d.update(physics={"timestep": 0.001, "control_period": 0.0015}),
                                      "physics.control_period"),
    "Q not definite": (lambda d: f(0)(d).update(Q=[[-3.0, 0, 0], [0, 3.0, 0], [0, 0, 3.0]]), "followers[0].Q"),
    "unknown attack kind": (lambda d: f(0)(d)["attack_a"].update(kind="laser"), "followers[0].attack_a.kind"),
    "bad link loss": (lambda d: d["graph"].update(link_loss=[{"receiver": "9", "sender": "1", "start": 1.0,
                                                              "end": 2.0}]), "graph.link_loss[0].receiver"),
}


@pytest.mark.parametrize("case", sorted(SCENE_CASES))
def test_bad_scene(case, tmp_path, capsys):
    mutate, field = SCENE_CASES[case]
    data = copy.deepcopy(BASE)
    mutate(data)
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    out = tmp_path / "out"
    assert main(["run", str(path), "--body", "none", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert 1 <= len(err) <= 2 and str(path) in err[0] and f"'{field}'" in err[0], err
    assert not out.exists() and os.listdir(tmp_path) == ["bad.toml"]


CLI_CASES = {
    "unknown body type": (["--body", "blimp"], "--body"),
    "negative duration": (["--duration", "-2"], "--duration"),
    "non-number duration": (["--duration", "soon"], "--duration"),
    "bad resolution": (["--video", "v.mp4", "--resolution", "wide"], "--resolution"),
    "video not mp4": (["--video", "v.avi"], "mp4"),
    "conflicting observer": (["--controller", "standard", "--observer", "resilient"], "--observer"),
    "missing scene file": (["nowhere.toml"], "nowhere.toml"),
}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_bad_command_line(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args, needle = CLI_CASES[case]
    with pytest.raises(SystemExit) as exc:  # argparse exits for flag errors
        code = main(["run", *args, "--body" if "--body" not in args else "--quiet", "none" if "--body" not in args
                     else "--quiet", "--out", "out"])
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert needle in err[-1] and len([line for line in err if "error" in line]) == 1, err
    assert not (tmp_path / "out").exists()


def test_osqp_with_a_fixed_grid_scene(tmp_path, capsys):
    """The fixed-grid integrators solve their QPs on the compiled kernel: --qp osqp is refused
    before anything runs, naming the scene and its method; the scipy methods take it."""
    from saar_mj.generate import dumps_scene, generate_scene

    path = tmp_path / "gen.toml"
    path.write_text(dumps_scene(generate_scene(4, 4, seed=0)))
    out = tmp_path / "out"
    assert main(["run", str(path), "--qp", "osqp", "--body", "none", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--qp osqp" in err[0] and str(path) in err[0] and '"bdf2"' in err[0], err
    assert not out.exists()
    assert main(["run", "--qp", "osqp", "--body", "none", "--duration", "0.2", "--out", str(out), "--quiet"]) == 0


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert main(["run", "--body", "none", "--out", str(blocker / "run"), "--quiet"]) == 2
    assert "not a writable folder" in capsys.readouterr().err


def test_read_only_output_folder(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user that can write anywhere")
        assert main(["run", "--body", "none", "--out", str(locked / "run"), "--quiet"]) == 2
        assert "not a writable folder" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_existing_output_survives_a_bad_run(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    data = copy.deepcopy(BASE)
    data["scene"]["d_s"] = 0.0
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    assert main(["run", str(path), "--body", "none", "--out", str(out), "--quiet"]) == 2
    assert (out / "summary.json").read_text() == "{}"
