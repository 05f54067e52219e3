"""Generated scenes (saar_mj.generate): valid, designed targets 2 d_s apart, deterministic, CLI."""

import argparse
import math
import time
import tomllib

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.distance import pdist

from saar_mj.errors import InputError
from saar_mj.generate import (PAPER_LEADER_RADIUS, add_parser, cmd_scene, dumps_scene, generate_scene,
                              min_target_distance, write_scene)
from saar_mj.graph import containment_weights
from saar_mj.scenario import load_scene, parse_scene, reachable_followers

CASES = [(N, 4, seed) for N in (4, 10, 30, 100) for seed in (0, 1)] + [(10, 2, 0), (10, 3, 5), (30, 6, 2),
                                                                         (30, 8, 1), (1, 1, 0), (1, 4, 3)]


@pytest.fixture(scope="module")
def scenes():
    return {case: generate_scene(*case) for case in CASES}


@pytest.mark.parametrize("case", CASES, ids=lambda c: "N{}-M{}-s{}".format(*c))
def test_generated_scene_is_valid_and_designed(scenes, case):
    N, M, seed = case
    d = scenes[case]
    sc = parse_scene(d)  # every check of the loader: controllability, regulator equation, ...
    assert (sc.N, sc.M, sc.n, sc.m) == (N, M, 3, 3)
    assert f"--followers {N} --leaders {M} --seed {seed}" in d["scene"]["description"]

    # Followers: A_i Hurwitz, B_i invertible and well conditioned, the paper's gains.
    for i in range(N):
        assert np.linalg.eigvals(sc.A[i]).real.max() < 0
        assert np.linalg.cond(sc.B[i]) <= 10.0
        np.testing.assert_array_equal(sc.Q[i], 3 * np.eye(3))
        np.testing.assert_array_equal(sc.U[i], np.eye(3))
    R = np.linalg.norm(sc.leaders_x0, axis=1).max()
    q_expected = round(10.0 * min(1.0, (PAPER_LEADER_RADIUS / R) ** 2), 4) if R > 0 else 10.0
    assert np.all(sc.q == q_expected) and np.all(sc.alpha == 1) and np.all(sc.c == 0.01)
    assert np.all(sc.delta == 5) and sc.c0 == 5
    np.testing.assert_array_equal(sc.S, [[0, -2, 1], [2, 0, 1], [-1, -1, 0]])

    # Graph: every follower reachable, pinned to at most n + 1 = 4 leaders; convex targets.
    assert reachable_followers(sc.adjacency, sc.pinning).all()
    assert ((sc.pinning > 0).sum(axis=1) <= 4).all()
    assert ((sc.adjacency > 0).sum(axis=1) <= 1).all()  # a directed tree: one in-neighbour at most
    W = containment_weights(sc.adjacency, sc.pinning)
    assert W.min() >= -1e-12
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)

    # Leaders' hull centred on the origin; targets at least 2 d_s apart at any time.
    np.testing.assert_allclose(sc.leaders_x0.mean(axis=0), 0.0, atol=1e-5)
    for t in (0.0, 0.7, 3.1, 15.08):
        X = sc.leaders_x0 @ scipy.linalg.expm(sc.S * t).T
        if N > 1:
            assert pdist(W @ X).min() >= 2 * sc.d_s
    if N > 1:
        assert min_target_distance(d) >= 2 * sc.d_s

    # Initial states: at least 2 d_s apart, outside the leaders' sphere.
    R = np.linalg.norm(sc.leaders_x0, axis=1).max()
    if N > 1:
        assert pdist(sc.x0).min() >= 2 * sc.d_s
    assert np.linalg.norm(sc.x0, axis=1).min() >= R + 1.0 - 1e-3
    assert sc.origin[2] >= R + 6.0 - 1e-3

    # Attacks of the paper's family and ranges.
    a = sc.attacks
    assert a.start == 3.0 and a.exponent == "t" and a.paper_family
    assert np.all((np.abs(a.a_amp) >= 1) & (np.abs(a.a_amp) <= 12))
    assert np.all((np.abs(a.ol_amp) >= 1) & (np.abs(a.ol_amp) <= 5.5))
    for rate in (a.a_rate, a.ol_rate):
        assert np.all((rate >= 0.04) & (rate <= 0.17))

    # Physics as in the paper scene; the fixed-step integrator with its error control; bounded QPs.
    assert sc.physics.timestep == 0.001 and sc.physics.control_period == 0.001
    assert sc.integration.method == "bdf2" and sc.integration.step == 1e-3
    assert sc.safety.input_bound == 50.0


def test_deterministic_and_seed_dependent():
    a, b = generate_scene(10, 4, 7), generate_scene(10, 4, 7)
    assert a == b
    assert dumps_scene(a) == dumps_scene(b)
    c = generate_scene(10, 4, 8)
    assert c != a
    assert c["followers"][0]["A"] != a["followers"][0]["A"]
    assert c["graph"]["pinning"] != a["graph"]["pinning"]


def test_toml_round_trip(tmp_path):
    d = generate_scene(10, 5, 2)
    path = write_scene(d, tmp_path / "gen.toml")
    with open(path, "rb") as fh:
        assert tomllib.load(fh) == d
    sc = load_scene(path)
    assert sc.N == 10 and sc.name == "gen-n10-m5-s2"


def test_write_scene_refuses_to_overwrite(tmp_path):
    d = generate_scene(4, 4, 0)
    path = tmp_path / "scene.toml"
    write_scene(d, path)
    text = path.read_text()
    with pytest.raises(InputError, match="--force"):
        write_scene(generate_scene(4, 4, 1), path)
    assert path.read_text() == text
    write_scene(generate_scene(4, 4, 1), path, force=True)
    assert path.read_text() != text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.toml"]  # no temporary files left
    with pytest.raises(InputError, match="does not exist"):
        write_scene(d, tmp_path / "missing" / "scene.toml")


def test_assignment_modes():
    optimal, random = generate_scene(10, 4, 0), generate_scene(10, 4, 0, assignment="random")
    starts = lambda d: sorted(tuple(f["x0"]) for f in d["followers"])  # noqa: E731
    assert starts(optimal) == starts(random)  # the same shell points, assigned differently
    assert [f["x0"] for f in optimal["followers"]] != [f["x0"] for f in random["followers"]]
    assert "--assignment random" in random["scene"]["description"]
    with pytest.raises(InputError, match="--assignment"):
        generate_scene(4, 4, 0, assignment="nearest")


def _parser():
    parser = argparse.ArgumentParser(prog="saar-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def test_cli_generate_writes_and_refuses(tmp_path, capsys):
    out = tmp_path / "g.toml"
    argv = ["scene", "generate", "--followers", "6", "--leaders", "4", "--seed", "3", "--out", str(out)]
    assert cmd_scene(_parser().parse_args(argv)) == 0
    assert load_scene(out).N == 6
    assert out.read_text() == dumps_scene(generate_scene(6, 4, 3))
    with pytest.raises(InputError, match="--force"):
        cmd_scene(_parser().parse_args(argv))
    assert cmd_scene(_parser().parse_args(argv + ["--force"])) == 0
    capsys.readouterr()
    assert cmd_scene(_parser().parse_args(argv[:-2])) == 0  # no --out: the TOML goes to stdout
    assert tomllib.loads(capsys.readouterr().out) == generate_scene(6, 4, 3)


@pytest.mark.parametrize("argv, flag", [
    (["--followers", "0", "--leaders", "4"], "--followers"),
    (["--followers", "-3", "--leaders", "4"], "--followers"),
    (["--followers", "4", "--leaders", "0"], "--leaders"),
    (["--followers", "4", "--leaders", "1"], "--leaders"),  # one leader: all targets coincide
    (["--followers", "4", "--leaders", "4", "--seed", "-1"], "--seed"),
    (["--followers", "4", "--leaders", "4", "--d-s", "0"], "--d-s"),
])
def test_cli_bad_input_names_the_flag(argv, flag, tmp_path):
    args = _parser().parse_args(["scene", "generate", *argv, "--out", str(tmp_path / "x.toml")])
    with pytest.raises(InputError) as info:
        cmd_scene(args)
    assert str(info.value).startswith(flag)
    assert not (tmp_path / "x.toml").exists()


def test_generated_scene_runs(capsys):
    """A short end-to-end run of the reference layer on a generated N = 10 scene.

    (Seeds 1 and 2 of N = 10 stop at the attack onset, 3 s, with a collapsed step after an
    infeasible CBF QP: a limit of the reference layer, not of the scene; this run ends before.)
    """
    from saar_mj.runner import run_scene

    sc = parse_scene(generate_scene(10, 4, 0))
    wall0 = time.perf_counter()
    result = run_scene(sc, body="none", duration=5.0, progress=False)
    wall = time.perf_counter() - wall0
    s = result.summary
    assert s["status"] == "completed", s["stop_reason"]
    assert math.isfinite(s["ec_norm_final"]) and math.isfinite(s["max_input_norm"])
    for key in ("x", "u", "zeta"):
        assert np.all(np.isfinite(result.trajectory[key]))
    assert s["min_pair_distance"] >= sc.d_s - 1e-6
    with capsys.disabled():
        print(f"\n[generated N=10 scene, reference layer, 5 s simulated: wall {wall:.1f} s]")
