"""The joint CBF scheme in the reference layer: the compiled closed loop against the numpy one,
and all three integrators (Radau, implicit-euler, bdf2) through the attack onset."""

import tomllib
from dataclasses import replace

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.metrics import containment_error, ec_norm, min_pair_distance, tail_max
from saar_mj.runner import resolve_scene
from saar_mj.saar.compiled_reference import FastReferenceSystem, build_reference
from saar_mj.saar.reference import ControllerOptions, ReferenceSystem, integrate
from saar_mj.scenario import PAPER_SCENE, parse_scene


def joint_scene(bound=None):
    data = tomllib.loads(PAPER_SCENE.read_text())
    data["controller"]["cbf_scheme"] = "joint"
    if bound is not None:
        data["controller"]["input_bound"] = bound
    return parse_scene(data)


@pytest.mark.parametrize("bound", [None, 3.0])
def test_compiled_joint_loop_matches_the_plain_definition(bound):
    sc = joint_scene(bound)
    assert sc.safety.joint
    dz = design(sc)
    plain, fast = ReferenceSystem(sc, dz, ControllerOptions(), 0.35), FastReferenceSystem(sc, dz, ControllerOptions(), 0.35)
    rng = np.random.default_rng(1)
    y0 = plain.initial_state()
    saw_active = 0
    for _ in range(60):
        y = y0 + rng.normal(size=y0.shape) * 0.7
        t = float(rng.uniform(0, 20))
        a, b = plain.signals(t, y), fast.signals(t, y)
        for f in ("u", "ubar", "dx", "dzeta", "drhohat"):
            np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-8, atol=1e-9, err_msg=f)
        assert np.array_equal(a.active, b.active) and a.infeasible == b.infeasible
        saw_active += a.active.any()
    assert saw_active > 5


def run(sc, duration, **integration):
    sc = sc.with_(duration=duration, integration=replace(sc.integration, **integration))
    dz = design(sc)
    ref = integrate(build_reference(sc, dz, ControllerOptions()), duration, 1e-3)
    return ref, tail_max(ec_norm(containment_error(ref.x, ref.leaders, dz.W)), ref.t)


def test_joint_scheme_with_every_integrator():
    """Paper scene, 6 s (through the onset at 3 s): Radau, implicit-euler and bdf2 complete with the
    joint scheme, keep d_s without an infeasible QP and agree with a tight Radau run."""
    sc = joint_scene()
    tight, tail_tight = run(sc, 6.0, method="Radau", rtol=1e-9, atol=1e-11)
    assert tight.status == "completed"
    for method, opts in (("Radau", {}), ("implicit-euler", dict(step=1e-3, step_tol=1e-4)),
                         ("bdf2", dict(step=1e-3, step_tol=1e-4))):
        ref, tail = run(sc, 6.0, method=method, **opts)
        assert ref.status == "completed", method
        assert ref.infeasible.sum() == 0
        assert min_pair_distance(ref.x) >= sc.d_s - 1e-6, method
        assert np.abs(ref.x - tight.x).max() < 1e-3, method
        assert abs(tail - tail_tight) < 0.02 * tail_tight, method
        assert ref.cbf_active.any()


def test_joint_and_sequential_differ():
    """The scheme switch reaches the filter: both keep d_s, their trajectories part."""
    seq, _ = run(resolve_scene(None), 5.0, method="bdf2", step=1e-3, step_tol=1e-4)
    joint, _ = run(joint_scene(), 5.0, method="bdf2", step=1e-3, step_tol=1e-4)
    assert np.abs(seq.x - joint.x).max() > 1e-2
    assert min(min_pair_distance(seq.x), min_pair_distance(joint.x)) >= 0.3 - 1e-6
