"""Scene validation: one test per rule; each message names the file and the field."""

import copy
import subprocess
import sys
import tomllib

import pytest

from saar_mj.errors import SceneError
from saar_mj.scenario import PAPER_SCENE, load_scene

with open(PAPER_SCENE, "rb") as fh:
    BASE = tomllib.load(fh)


def dump(data) -> str:
    import tomli_w

    return tomli_w.dumps(data)


def broken(tmp_path, mutate, name="bad.toml"):
    data = copy.deepcopy(BASE)
    mutate(data)
    path = tmp_path / name
    path.write_text(dump(data))
    return path


def expect_error(tmp_path, mutate, field, words=()):
    path = broken(tmp_path, mutate)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    msg = str(info.value)
    assert info.value.field == field, msg
    assert str(path) in msg and f"'{field}'" in msg
    for w in words:
        assert w in msg, msg
    return msg


def f(k):
    return lambda d: d["followers"][k]


def test_paper_scene_is_valid():
    sc = load_scene(PAPER_SCENE)
    assert (sc.N, sc.M, sc.n, sc.m) == (4, 4, 3, 3)


def test_missing_key(tmp_path):
    expect_error(tmp_path, lambda d: d["scene"].pop("d_s"), "scene.d_s", ["missing"])


def test_unknown_key(tmp_path):
    expect_error(tmp_path, lambda d: d["scene"].update(speed=3), "scene.speed", ["unknown key"])


def test_unknown_top_level_table(tmp_path):
    expect_error(tmp_path, lambda d: d.update(extra={"a": 1}), "extra", ["unknown key"])


def test_wrong_shape(tmp_path):
    expect_error(tmp_path, lambda d: f(1)(d).update(A=[[1.0, 0.0], [0.0, 1.0]]), "followers[1].A", ["shape 3x3"])


def test_ragged_rows(tmp_path):
    expect_error(tmp_path, lambda d: d["leaders"].update(x0=[[1.0, 0.0, 0.0], [1.0, 2.0]]), "leaders.x0")


def test_not_a_number(tmp_path):
    expect_error(tmp_path, lambda d: d["scene"].update(duration="long"), "scene.duration", ["number"])


def test_non_finite(tmp_path):
    expect_error(tmp_path, lambda d: f(0)(d).update(x0=[float("nan"), 0.0, 0.0]), "followers[0].x0", ["finite"])
    expect_error(tmp_path, lambda d: d["controller"].update(c0=float("inf")), "controller.c0", ["finite"])


def test_negative_safety_distance(tmp_path):
    expect_error(tmp_path, lambda d: d["scene"].update(d_s=-0.3), "scene.d_s", ["positive"])


def test_gain_positive(tmp_path):
    expect_error(tmp_path, lambda d: f(2)(d).update(q=0.0), "followers[2].q", ["positive"])
    expect_error(tmp_path, lambda d: f(2)(d).update(alpha=-1.0), "followers[2].alpha", ["positive"])


def test_uncontrollable_pair(tmp_path):
    def mutate(d):
        f(0)(d).update(A=[[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
                       B=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    expect_error(tmp_path, mutate, "followers[0].B", ["not controllable"])


def test_unsolvable_regulator_equation(tmp_path):
    def mutate(d):  # controllable with a single input, but S - A is not in the range of B
        f(3)(d).update(A=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -3.0]], B=[[0.0], [0.0], [1.0]],
                       U=[[1.0]])
        for k in range(4):
            if k != 3:
                f(k)(d).update(B=[[0.0], [0.0], [1.0]], U=[[1.0]],
                               A=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -3.0]])
            f(k)(d).pop("attack_a")
    expect_error(tmp_path, mutate, "followers[0].B", ["regulator equation"])


def test_inconsistent_input_dimension(tmp_path):
    expect_error(tmp_path, lambda d: f(1)(d).update(B=[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), "followers[1].B",
                 ["input dimension"])


def test_unreachable_follower(tmp_path):
    def mutate(d):
        d["graph"]["pinning"] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
        d["graph"]["adjacency"] = [[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]
    expect_error(tmp_path, mutate, "graph.pinning", ["Assumption 1", "'3'", "'4'"])


def test_negative_weight_and_self_loop(tmp_path):
    expect_error(tmp_path, lambda d: d["graph"].update(adjacency=[[0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
                                                                   [1, 0, 0, 0]]), "graph.adjacency")
    expect_error(tmp_path, lambda d: d["graph"].update(adjacency=[[1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
                                                                   [1, 0, 0, 0]]), "graph.adjacency", ["self-loop"])


def test_assumption_2(tmp_path):
    expect_error(tmp_path, lambda d: d["leaders"].update(S=[[0.1, 0, 0], [0, 0, 0], [0, 0, -1.0]]), "leaders.S",
                 ["Assumption 2", "positive real part"])
    expect_error(tmp_path, lambda d: d["leaders"].update(S=[[0.0, 0, 0], [0, 0, 0], [0, 0, -1.0]]), "leaders.S",
                 ["repeated"])


def test_definite_weights(tmp_path):
    expect_error(tmp_path, lambda d: f(0)(d).update(Q=[[3.0, 0, 0], [0, 0, 0], [0, 0, 3.0]]), "followers[0].Q",
                 ["positive definite"])
    expect_error(tmp_path, lambda d: f(0)(d).update(U=[[1.0, 2.0, 0], [0, 1, 0], [0, 0, 1.0]]), "followers[0].U",
                 ["symmetric"])


def test_followers_closer_than_safety_distance(tmp_path):
    expect_error(tmp_path, lambda d: f(1)(d).update(x0=[1.9, 0.1, 0.0]), "followers[1].x0", ["closer than d_s"])


def test_control_period_multiple(tmp_path):
    expect_error(tmp_path, lambda d: d.update(physics={"timestep": 0.001, "control_period": 0.0025}),
                 "physics.control_period", ["whole number"])


def test_bad_choice(tmp_path):
    expect_error(tmp_path, lambda d: d["integration"].update(method="Euler"), "integration.method", ["Radau"])


def test_not_toml(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text("this is [not toml")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(path)


def test_cli_reports_bad_scene_in_two_lines(tmp_path):
    path = broken(tmp_path, lambda d: d["scene"].update(d_s=-1.0))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "saar_mj", "run", str(path), "--body", "none", "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert 1 <= len(lines) <= 2 and "scene.d_s" in lines[0] and str(path) in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("method", ["implicit-euler", "bdf2"])
def test_fixed_step_needs_a_divisor_and_the_kernel(tmp_path, method):
    expect_error(tmp_path, lambda d: d["integration"].update(method=method, step=3e-4),
                 "integration.step", ["whole number"])
    expect_error(tmp_path, lambda d: d["integration"].update(method=method, kernel="numpy"),
                 "integration.method", ["compiled kernel", method])


def test_input_bound_must_be_positive(tmp_path):
    expect_error(tmp_path, lambda d: d["controller"].update(input_bound=0.0), "controller.input_bound")


def test_link_loss_that_cuts_a_follower_off(tmp_path):
    """Assumption 1 on every interval of the schedule: follower 1 hears only follower 2 and leader 1
    (the paper's ring); losing both at once cuts it off, losing them at different times does not."""
    def both(d):
        d["graph"]["link_loss"] = [{"receiver": "1", "leader": 1, "start": 4.0, "end": 8.0},
                                   {"receiver": "1", "sender": "2", "start": 6.0, "end": 9.0}]
    expect_error(tmp_path, both, "graph.link_loss", ["Assumption 1", "'1'", "[6, 8)", "[0, 1]"])

    def apart(d):
        d["graph"]["link_loss"] = [{"receiver": "1", "leader": 1, "start": 4.0, "end": 6.0},
                                   {"receiver": "1", "sender": "2", "start": 6.0, "end": 9.0}]
    assert len(load_scene(broken(tmp_path, apart)).link_loss) == 2


@pytest.mark.parametrize("method", ["implicit-euler", "bdf2"])
def test_fixed_step_must_divide_the_control_period_with_bodies(tmp_path, method):
    """step 0.002 divides the output period 0.002 (fine for --body none) but not the control
    period 0.001 at which bodies sample the reference: exit 2 naming both fields, nothing written."""
    from saar_mj.runner import run_scene

    def mutate(d):
        d["integration"].update(method=method, step=0.002, step_tol=1e-3, output_rate=500.0)
    path = broken(tmp_path, mutate)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "saar_mj", "run", str(path), "--body", "pointmass", "--duration",
                           "0.01", "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    for words in ("integration.step", "physics.control_period", str(path), method):
        assert words in proc.stderr, proc.stderr
    assert not out.exists()
    assert run_scene(path, body="none", duration=0.01, progress=False).summary["status"] == "completed"
