"""The compiled kernel against the plain numpy definition of the closed loop."""

import tomllib

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.saar.compiled_reference import FastReferenceSystem
from saar_mj.saar.reference import ControllerOptions, ReferenceSystem, integrate
from saar_mj.scenario import PAPER_SCENE, load_scene, parse_scene

FIELDS = ("u", "ubar", "gammahat", "gamma_a", "gamma_ol", "dx", "dzeta", "dtheta", "drhohat", "leaders", "xi")


def faulty_scene():
    data = tomllib.loads(PAPER_SCENE.read_text())
    f = data["followers"]
    f[0]["attack_a"] = {"kind": "sinusoid", "amp": [1.0, 2.0, 0.5], "omega": [3.0, 1.0, 2.0], "phase": [0, 1, 2]}
    f[1]["attack_ol"] = {"kind": "ramp", "amp": [0.1, 0.0, 0.0], "rate": [1.0, -0.5, 0.2], "start": 5.0}
    f[2]["attack_a"] = {"kind": "constant", "amp": [2.0, -1.0, 0.0]}
    f[3].pop("attack_a")
    data["graph"]["link_loss"] = [{"receiver": "1", "sender": "2", "start": 4.0, "end": 6.0},
                                  {"receiver": "3", "leader": 3, "start": 5.0, "end": 9.0}]
    data["controller"]["layer_floor"] = 1e-3
    return parse_scene(data)


def bounded_scene():
    data = tomllib.loads(PAPER_SCENE.read_text())
    data["controller"]["input_bound"] = 3.0  # binds often at these random states
    return parse_scene(data)


@pytest.mark.parametrize("scene", ["paper", "faults", "bounded"])
@pytest.mark.parametrize("flags", [{}, {"controller": "standard"}, {"no_cbf": True}, {"observer": "fixed"}])
def test_signals_match_the_plain_definition(scene, flags):
    sc = {"paper": lambda: load_scene(PAPER_SCENE), "faults": faulty_scene, "bounded": bounded_scene}[scene]()
    dz = design(sc)
    opts = ControllerOptions.from_flags(**flags)
    plain, fast = ReferenceSystem(sc, dz, opts, 0.35), FastReferenceSystem(sc, dz, opts, 0.35)
    rng = np.random.default_rng(0)
    y0 = plain.initial_state()
    saw_active = saw_bound = False
    for _ in range(200):
        y = y0 + rng.normal(size=y0.shape) * 0.7
        t = float(rng.uniform(0, 20))
        a, b = plain.signals(t, y), fast.signals(t, y)
        for f in FIELDS:  # the kernel's NNLS solves its least squares by QR, scipy's by SVD: rounding
            np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-8, atol=1e-9, err_msg=f)
        assert np.array_equal(a.active, b.active) and a.infeasible == b.infeasible
        saw_active |= a.active.any()
        saw_bound |= bool(np.abs(a.u).max() >= 3.0 - 1e-9)
        np.testing.assert_allclose(fast.rhs(t, y), plain.rhs(t, y), rtol=1e-8, atol=1e-9)
    assert saw_active == opts.cbf
    if scene == "bounded" and opts.cbf:
        assert saw_bound


def test_trajectories_agree():
    sc = faulty_scene()
    dz = design(sc)
    runs = [integrate(cls(sc, dz, ControllerOptions()), 10.0, 1e-3) for cls in (ReferenceSystem, FastReferenceSystem)]
    assert runs[0].status == runs[1].status == "completed"
    np.testing.assert_allclose(runs[0].x, runs[1].x, atol=1e-5)


def test_osqp_choice_selects_the_numpy_path():
    from dataclasses import replace

    from saar_mj.saar.compiled_reference import build_reference

    sc = load_scene(PAPER_SCENE)
    assert type(build_reference(sc, design(sc), ControllerOptions())) is FastReferenceSystem
    sc = sc.with_(integration=replace(sc.integration, qp_solver="osqp"))
    system = build_reference(sc, design(sc), ControllerOptions())
    assert type(system) is ReferenceSystem and system.filter.solver == "osqp"
