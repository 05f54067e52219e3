"""The compiled fixed-grid integrators: extrapolated implicit Euler (integration.method =
"implicit-euler") and BDF2 started by it ("bdf2")."""

from dataclasses import replace

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.generate import generate_scene
from saar_mj.metrics import containment_error, ec_norm, min_pair_distance, tail_max
from saar_mj.runner import resolve_scene
from saar_mj.saar import stepper
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, integrate
from saar_mj.scenario import parse_scene


def run(sc, duration, **integration):
    sc = sc.with_(duration=duration, integration=replace(sc.integration, **integration))
    dz = design(sc)
    return integrate(build_reference(sc, dz, ControllerOptions()), duration, 1e-3), dz


METHODS = ("implicit-euler", "bdf2")


def fixed(sc, duration, h, method="implicit-euler"):
    """Fixed steps of h: an error tolerance that never rejects."""
    return run(sc, duration, method=method, step=h, step_tol=1e9)[0]


def ec_tail(r, dz):
    return tail_max(ec_norm(containment_error(r.x, r.leaders, dz.W)), r.t)


@pytest.mark.parametrize("method", METHODS)
def test_second_order_in_the_step(method):
    """Halving the fixed step divides the error by about four (paper scene, CBF active early)."""
    sc = resolve_scene(None)
    ref = fixed(sc, 2.5, 1.25e-4 / 2, method)
    err = [np.abs(fixed(sc, 2.5, h, method).x - ref.x).max() for h in (1e-3, 5e-4, 2.5e-4)]
    assert err[0] > 1e-6  # the steps do move the state
    for coarse, fine in zip(err, err[1:]):
        assert 3.0 < coarse / fine < 5.0, err


@pytest.fixture(scope="module")
def radau_paper():
    return run(resolve_scene(None), 6.0, method="Radau", rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("method", METHODS)
def test_agrees_with_radau_through_the_attack_onset(method, radau_paper):
    radau, dz = radau_paper
    ie, _ = run(resolve_scene(None), 6.0, method=method, step=1e-3, step_tol=1e-4)
    assert radau.status == ie.status == "completed"
    assert np.abs(ie.x - radau.x).max() < 1e-3
    assert abs(min_pair_distance(ie.x) - min_pair_distance(radau.x)) < 1e-4
    assert abs(ec_tail(ie, dz) - ec_tail(radau, dz)) < 0.02 * ec_tail(radau, dz)


def test_error_control_refines_at_the_onset():
    """Both methods halve steps where the attack switches on; BDF2 then takes one implicit solve
    per step, the extrapolated implicit Euler three."""
    sc = resolve_scene(None)
    for method, solves in (("implicit-euler", 3.0), ("bdf2", 1.0)):
        r, _ = run(sc, 3.5, method=method, step=1e-3, step_tol=1e-5)
        assert r.status == "completed" and r.rejected_steps > 0, method
        per_step = r.n_rhs / (r.n_steps + r.rejected_steps)
        assert solves <= per_step < solves + 0.2, (method, per_step)


@pytest.fixture(scope="module")
def packed_n10():
    sc = parse_scene(generate_scene(10, 4, seed=2))
    return sc.with_(safety=replace(sc.safety, input_bound=None))


def test_radau_stalls_on_the_packed_swarm(packed_n10):
    radau, _ = run(packed_n10, 3.5, method="Radau", rtol=1e-6, atol=1e-8, max_step=0.05)
    assert radau.status == "non-finite" and "step size collapsed" in radau.stop_reason
    assert radau.stopped_at == pytest.approx(3.0, abs=0.01)


@pytest.mark.parametrize("method", METHODS)
def test_packed_swarm_where_radau_stalls(method, packed_n10):
    """A generated 10-follower scene without the input bound, where Radau's step collapses at the
    onset: the fixed-grid methods complete, stay safe, and their tolerance tightened tenfold agrees."""
    sc = packed_n10
    a, dz = run(sc, 6.0, method=method, step=1e-3, step_tol=1e-3)
    b, _ = run(sc, 6.0, method=method, step=1e-4, step_tol=1e-4)
    assert a.status == b.status == "completed"
    assert min_pair_distance(a.x) > sc.d_s
    assert abs(min_pair_distance(a.x) - min_pair_distance(b.x)) < 1e-3
    assert abs(ec_tail(a, dz) - ec_tail(b, dz)) < 0.02 * ec_tail(b, dz)


@pytest.mark.parametrize("method", METHODS)
def test_dense_observer_solve_matches_forward_substitution(method, monkeypatch):
    """The generated digraphs are trees (forward substitution); a digraph with a cycle takes the
    N x N solve.  Both answer the same backward Euler step."""
    sc = parse_scene(generate_scene(6, 4, seed=0))
    tree = fixed(sc, 3.2, 1e-3, method)
    monkeypatch.setattr(stepper, "topological_order", lambda adjacency: np.zeros(0, dtype=np.int64))
    dense = fixed(sc, 3.2, 1e-3, method)
    np.testing.assert_allclose(dense.x, tree.x, rtol=0, atol=1e-11)
    np.testing.assert_allclose(dense.zeta, tree.zeta, rtol=0, atol=1e-11)


def test_topological_order():
    adjacency = np.zeros((4, 4))
    adjacency[1, 0] = adjacency[2, 1] = adjacency[3, 1] = 0.5  # 1 listens to 0, 2 and 3 to 1
    order = list(stepper.topological_order(adjacency))
    assert sorted(order) == [0, 1, 2, 3] and order.index(0) < order.index(1) < min(order.index(2), order.index(3))
    adjacency[0, 3] = 0.5  # 0 -> 3 -> 1 -> 0 is a cycle
    assert len(stepper.topological_order(adjacency)) == 0


def test_step_must_divide_the_sample_period():
    with pytest.raises(ValueError, match="must divide the sample period"):
        stepper.step_grid(0.0, 1.0, 3e-4, 1e-3)
    ts, keep = stepper.step_grid(0.0, 0.01, 2.5e-4, 1e-3)
    assert len(ts) == 41 and keep.sum() == 10 and np.allclose(ts[keep], np.arange(1, 11) * 1e-3)


@pytest.mark.parametrize("method", METHODS)
def test_signals_recorded_by_the_stepper_match_a_recomputation(method):
    """The thread with time to spare evaluates each stored sample's signals; the same rows
    computed afresh from the stored states agree (the warm starts differ, the answers do not)."""
    sc = parse_scene(generate_scene(10, 4, seed=1)).with_(duration=3.5)
    sc = sc.with_(integration=replace(sc.integration, method=method))
    dz = design(sc)
    system = build_reference(sc, dz, ControllerOptions())
    r = integrate(system, 3.5, 1e-3)
    Y = np.concatenate([r.x.reshape(len(r.t), -1), r.zeta.reshape(len(r.t), -1), r.theta, r.rhohat], axis=1)
    fresh = system.signals_batch(r.t, Y)
    for name, field in (("u", "u"), ("ubar", "ubar"), ("gammahat", "gammahat"), ("gamma_a", "gamma_a"),
                        ("dx", "v")):
        np.testing.assert_allclose(getattr(r, field), fresh[name], rtol=1e-9, atol=1e-9, err_msg=name)
    assert np.array_equal(r.cbf_active, fresh["active"]) and r.cbf_active.any()
    assert np.array_equal(r.infeasible, fresh["infeasible"])
