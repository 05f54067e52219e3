"""Faults beyond the paper (scene options): each one changes the run in the way it should."""

import copy
import tomllib

import numpy as np
import pytest

from saar_mj.metrics import ec_norm
from saar_mj.runner import run_scene
from saar_mj.saar.reference import ControllerOptions
from saar_mj.scenario import PAPER_SCENE, parse_scene

BASE = tomllib.loads(PAPER_SCENE.read_text())
SAAR, STANDARD = ControllerOptions(), ControllerOptions.from_flags("standard")


def scene(mutate=None, duration=12.0):
    data = copy.deepcopy(BASE)
    data["scene"]["duration"] = duration
    if mutate:
        mutate(data)
    return parse_scene(data)


def run(sc, opts=SAAR):
    r = run_scene(sc, opts, body="none", progress=False)
    assert r.summary["status"] == "completed"
    return r


def set_attacks(kind, **fields):
    def mutate(d):
        for f in d["followers"]:
            for layer in ("attack_a", "attack_ol"):
                f[layer] = {"kind": kind, "amp": f[layer]["amp"], **fields}
    return mutate


@pytest.fixture(scope="module")
def nominal():
    return {"saar": run(scene()), "standard": run(scene(), STANDARD)}


def test_bounded_attacks_leave_the_standard_controller_bounded_but_off(nominal):
    sc = scene(set_attacks("constant"))
    std, saar = run(sc, STANDARD), run(sc)
    e = ec_norm(std.trajectory["e_c"])
    t = std.trajectory["t"]
    late = e[t > 8]
    assert late.max() < 0.6 * nominal["standard"].summary["ec_norm_final"]
    assert (late.max() - late.min()) < 0.01 * late.max()  # settled: no growth ...
    assert late.min() > 1.0  # ... but a persistent offset
    assert saar.summary["ec_norm_tail_max"] < 0.5 and saar.summary["min_pair_distance"] >= 0.3 - 1e-4


def test_sinusoidal_attacks_make_the_standard_error_oscillate():
    sc = scene(set_attacks("sinusoid", omega=[2.0, 2.0, 2.0]))
    e = ec_norm(run(sc, STANDARD).trajectory["e_c"])[6000:]
    assert e.max() - e.min() > 0.3  # it swings ...
    assert e.max() < 20.0  # ... without diverging
    saar = run(sc)
    assert saar.summary["ec_norm_tail_max"] < 0.5


def test_ramp_attacks_grow_the_standard_error_linearly_and_saar_contains_them():
    sc = scene(set_attacks("ramp", rate=[1.0, -1.0, 0.5]))
    r = run(sc, STANDARD)
    e, t = ec_norm(r.trajectory["e_c"]), r.trajectory["t"]
    e7, e95, e12 = (e[np.searchsorted(t, s)] for s in (7.0, 9.5, 11.999))
    assert e12 > e7 + 3.0  # growing ...
    assert abs((e12 - e95) - (e95 - e7)) < 0.2 * (e12 - e7)  # ... at a steady rate
    assert run(sc).summary["ec_norm_tail_max"] < 0.5


def test_attacks_on_a_subset_of_followers(nominal):
    def only_first(d):
        for f in d["followers"][1:]:
            f.pop("attack_a")
            f.pop("attack_ol")
    r = run(scene(only_first), STANDARD)
    err = np.linalg.norm(r.trajectory["e_c"][-1], axis=1)
    assert np.argmax(err) == 0  # the attacked follower is the one thrown off
    assert r.summary["ec_norm_final"] < nominal["standard"].summary["ec_norm_final"]
    assert not r.trajectory["gamma_a"][:, 1:].any() and r.trajectory["gamma_a"][-1, 0].any()


def test_a_lost_link_moves_the_observer_and_it_recovers(nominal):
    def lose(d):
        d["graph"]["link_loss"] = [{"receiver": "1", "leader": 1, "start": 4.0, "end": 8.0}]
    r = run(scene(lose))
    t = r.trajectory["t"]
    gap = np.linalg.norm(r.trajectory["zeta"][:, 0] - nominal["saar"].trajectory["zeta"][:, 0], axis=1)
    assert gap[t < 4.0].max() < 1e-6  # the same before the loss (up to the integrator restarting at 4 s)
    assert gap[(t > 4.5) & (t < 8.0)].max() > 0.05  # follower 1 loses its leader: its estimate drifts
    assert gap[t > 11.0].max() < 0.5 * gap[(t > 4.5) & (t < 8.0)].max()  # and comes back after the link returns
    assert r.summary["min_pair_distance"] >= 0.3 - 1e-4
