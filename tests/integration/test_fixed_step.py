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
from saar_mj.scenario import IntegrationSettings, parse_scene


def run(sc, duration, options=ControllerOptions(), **integration):
    """The reference layer alone; without a companion run unless ``companion`` is given (the tests
    below check one mechanism each, the companion's own have their own)."""
    integration.setdefault("companion", False)
    sc = sc.with_(duration=duration, integration=replace(sc.integration, **integration))
    dz = design(sc)
    return integrate(build_reference(sc, dz, options), duration, 1e-3), dz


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
    per step, the extrapolated implicit Euler three, and each solve is checked by one closed-loop
    evaluation at its answer."""
    sc = resolve_scene(None)
    for method, solves in (("implicit-euler", 3.0), ("bdf2", 1.0)):
        r, _ = run(sc, 3.5, method=method, step=1e-3, step_tol=1e-5)
        assert r.status == "completed" and r.rejected_steps > 0, method
        per_step = r.n_rhs / (r.n_steps + r.rejected_steps)
        assert 2 * solves <= per_step < 2 * solves + 0.4, (method, per_step)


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
    onset: the fixed-grid methods complete, stay safe, and their tolerance tightened tenfold agrees
    (that run's status is test_packed_swarm_tightened_completes's)."""
    sc = packed_n10
    a, dz = run(sc, 6.0, method=method, step=1e-3, step_tol=1e-3)
    b, _ = run(sc, 6.0, method=method, step=1e-4, step_tol=1e-4)
    assert a.status == "completed" and b.status in ("completed", "inaccurate")
    assert min_pair_distance(a.x) > sc.d_s
    assert abs(min_pair_distance(a.x) - min_pair_distance(b.x)) < 1e-3
    assert abs(ec_tail(a, dz) - ec_tail(b, dz)) < 0.02 * ec_tail(b, dz)


@pytest.mark.parametrize("method", METHODS)
def test_packed_swarm_tightened_completes(method, packed_n10, monkeypatch):
    """At step 1e-4 the QP switch at t = 3.0000943 s starts a transient in one follower that decays
    about threefold per smallest step (step / 1024 = 9.8e-8 s), and implicit-euler keeps the steps
    after the switch above the tolerance although their QPs keep their active rows.  Counted with
    the switch as its decaying aftermath, both methods complete; counted as steps above the
    tolerance (aftermath_decay 0), implicit-euler's run says "inaccurate" there."""
    b, _ = run(packed_n10, 6.0, method=method, step=1e-4, step_tol=1e-4)
    assert b.status == "completed", b.stop_reason
    if method == "implicit-euler":
        monkeypatch.setattr(stepper.FixedGrid, "aftermath_decay", 0.0)
        bad, _ = run(packed_n10, 3.01, method=method, step=1e-4, step_tol=1e-4)
        assert bad.status == "inaccurate" and bad.steps_at_min > 0, bad.stop_reason
        assert "first at t = 3.0001" in bad.stop_reason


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


def test_implicit_euler_frozen_defects_do_not_cancel():
    """The extrapolated implicit Euler's frozen indicator adds the defects of the whole step (r_h)
    and of the two halves (r_1 + r_2) instead of combining them as the step combines its solves:
    defects with 2 (r_1 + r_2) = r_h, which that combination cancels exactly, still reject the
    step (ratio 2 (|r_1 + r_2|) + |r_h| over the tolerance), ten times smaller ones do not; BDF2's
    single defect enters as it is."""
    y, tol = np.zeros(6), 1e-4
    r_h, r_half = np.full(6, 1e-4), np.full(6, 0.25e-4)
    assert 2.0 * (2 * r_half) - r_h == pytest.approx(np.zeros(6))  # what the combination would see
    ratio = stepper._error_ratio(y, y.copy(), r_h, r_half, r_half, False, 1e-3, 1e-3, tol)
    assert ratio == pytest.approx(2.0)
    assert stepper._error_ratio(y, y.copy(), r_h / 10, r_half / 10, r_half / 10, False, 1e-3, 1e-3, tol) < 1.0
    assert stepper._error_ratio(y, y.copy(), r_h, r_half, r_half, True, 1e-3, 1e-3, tol) == pytest.approx(1.0)


@pytest.mark.parametrize("method", METHODS)
def test_a_step_kept_above_tolerance_is_not_completed(method):
    """With the CBF off there is no QP to switch, and at step_tol 1e-15 no step meets the
    tolerance: every step is halved down to the smallest size and kept there above it (the
    follower Newton solves still converge).  The run reaches its end but says "inaccurate", with
    the count and the first time in its reason; the same run at step_tol 1e-4 is "completed"."""
    sc = resolve_scene(None)
    no_cbf = ControllerOptions(cbf=False)
    bad, _ = run(sc, 0.002, no_cbf, method=method, step=1e-3, step_tol=1e-15)
    assert bad.status == "inaccurate" and bad.stopped_at is None and len(bad.t) == 3
    assert bad.steps_at_min > 0 and bad.qp_switch_steps == 0 and bad.newton_unresolved == 0
    assert bad.rejected_steps >= stepper.MAX_HALVINGS
    assert "step_tol = 1e-15" in bad.stop_reason and "first at t =" in bad.stop_reason
    assert "Newton" not in bad.stop_reason
    good, _ = run(sc, 0.002, no_cbf, method=method, step=1e-3, step_tol=1e-4)
    assert good.status == "completed" and good.stop_reason is None
    assert good.steps_at_min == good.newton_unresolved == 0


@pytest.mark.parametrize("method", METHODS)
def test_an_unresolved_newton_miss_is_not_completed(method, monkeypatch):
    """A follower Newton solve allowed no iteration misses its tolerance at every size down to the
    smallest, where the step is kept with the miss: "inaccurate", the reason naming the Newton
    solve.  At the default limit the same run converges and completes."""
    sc = resolve_scene(None)
    good, _ = run(sc, 0.002, method=method, step=1e-3, step_tol=1e-4)
    assert good.status == "completed" and good.newton_misses == good.newton_unresolved == 0
    monkeypatch.setattr(stepper.FixedGrid, "newton_iterations", 0)
    bad, _ = run(sc, 0.002, method=method, step=1e-3, step_tol=1e-4)
    assert bad.status == "inaccurate" and bad.stopped_at is None
    assert bad.newton_unresolved > 0 and bad.newton_misses >= bad.newton_unresolved
    assert "Newton solve that missed its tolerance" in bad.stop_reason and "first at t =" in bad.stop_reason


@pytest.mark.parametrize("method", METHODS)
def test_a_qp_switch_is_located_and_not_an_inaccuracy(method, packed_n10, monkeypatch):
    """On the packed swarm the attack onset makes CBF QPs switch between infeasible and feasible
    within a step: the defect of a step across the jump only halves per halving, so the step is
    bisected down to the smallest size and kept there above the tolerance.  Counted as a QP switch
    the run completes (and agrees with its tightened run, test_packed_swarm_where_radau_stalls);
    with switches not told apart the same steps make it "inaccurate" at the onset."""
    r, _ = run(packed_n10, 3.2, method=method, step=1e-3, step_tol=1e-3)
    assert r.status == "completed", r.stop_reason
    assert r.qp_switch_steps > 0 and r.qp_switch_worst > 1.0 and r.steps_at_min == 0
    monkeypatch.setattr(stepper.FixedGrid, "switch_events", False)
    bad, _ = run(packed_n10, 3.2, method=method, step=1e-3, step_tol=1e-3)
    assert bad.status == "inaccurate" and bad.qp_switch_steps == 0 and bad.steps_at_min > 0
    assert "first at t = 3.0" in bad.stop_reason


@pytest.mark.parametrize("method", ["Radau", "bdf2"])
def test_speed_bound_broken_is_not_completed(method):
    """The neighbourhood scheme's pair lists certify a run only while every follower stays under
    speed_bound: at 1 m/s the paper scene's followers break it within 0.2 s (checked at the samples
    and, for the fixed-grid methods, at every step); at the default 20 m/s they do not."""
    sc = resolve_scene(None)
    for bound, status in ((1.0, "inaccurate"), (20.0, "completed")):
        s = sc.with_(safety=replace(sc.safety, scheme="neighbourhood", speed_bound=bound))
        r, _ = run(s, 0.2, method=method)
        assert r.status == status, (bound, r.stop_reason)
        assert (r.speed_bound_violations > 0) == (status == "inaccurate")
        assert status == "completed" or "speed_bound = 1 m/s" in r.stop_reason


def test_cli_inaccurate_run_exits_3_with_its_outputs(tmp_path, capsys):
    """The command line: exit 3, summary.json and trajectory.npz written, the reason on stderr and
    the integrator's counters in the printed summary."""
    import json
    import tomllib

    import tomli_w

    from saar_mj.cli import main
    from saar_mj.scenario import PAPER_SCENE

    data = tomllib.loads(PAPER_SCENE.read_text())
    data["integration"].update(method="bdf2", step=1e-3, step_tol=1e-15)
    path = tmp_path / "tight.toml"
    path.write_text(tomli_w.dumps(data))
    out = tmp_path / "out"
    assert main(["run", str(path), "--body", "none", "--no-cbf", "--duration", "0.002", "--out", str(out)]) == 3
    captured = capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "inaccurate" and (out / "trajectory.npz").exists()
    assert summary["integrator"]["steps_at_min"] > 0 and summary["stop_reason"] in captured.err
    shown = json.loads(captured.out[:captured.out.rindex("}") + 1])
    assert shown["integrator"]["steps_at_min"] == summary["integrator"]["steps_at_min"]
    for key in ("qp_switch_steps", "newton_unresolved", "newton_misses"):
        assert shown["integrator"][key] == summary["integrator"][key] == 0



@pytest.mark.parametrize("in_compiler, status", [(True, "completed"), (False, "timed-out")])
def test_wall_timeout_has_its_own_status_and_leaves_compile_time_out(in_compiler, status):
    """The guard stops a run that spends more than integration.wall_timeout integrating with status
    "timed-out" (not "non-finite"), keeping its samples; seconds inside numba's compiler (its
    "numba:compile" events: a first run on an empty cache) do not count.  Here 0.8 s are spent at the
    first segment's start, once inside such an event and once outside, against a 0.5 s limit (the
    kernels loaded from the cache beforehand, so that the rest of the run takes a few milliseconds)."""
    import time

    from numba.core import event

    sc = resolve_scene(None).with_(duration=0.2)
    sc = sc.with_(integration=replace(sc.integration, method="bdf2", wall_timeout=0.5, companion=False))
    system = build_reference(sc, design(sc), ControllerOptions())
    assert integrate(system, 0.2, 1e-3, wall_timeout=600.0).status == "completed"
    start_segment = system.start_segment

    def slow_start(t, y):
        if in_compiler:
            with event.trigger_event("numba:compile", data={}):
                time.sleep(0.8)
        else:
            time.sleep(0.8)
        start_segment(t, y)

    system.start_segment = slow_start
    r = integrate(system, 0.2, 1e-3)
    assert r.status == status, r.stop_reason
    if status == "timed-out":
        assert "wall-time limit of 0.5 s" in r.stop_reason and r.stopped_at < 0.2 and len(r.t) > 1


def test_companion_is_on_by_default_for_both_fixed_grid_methods():
    """A scene that leaves integration.companion out checks every fixed-grid run with a companion
    run (bdf2's too: on the paper scene over 36 s its run kept every step within step_tol and ended
    24 % above Radau's tail bound); ``companion = false`` turns it off, and Radau never has one."""
    sc = resolve_scene(None)  # scenes/paper.toml leaves companion out
    assert IntegrationSettings().companion and sc.integration.companion
    for method in METHODS:
        unset = sc.with_(duration=0.05, integration=replace(sc.integration, method=method, step=1e-3,
                                                               step_tol=1e-6))
        r = integrate(build_reference(unset, design(unset), ControllerOptions()), 0.05, 1e-3)
        assert r.status == "completed" and r.companion is not None and r.companion["status"] == "completed"
        off, _ = run(sc, 0.05, method=method, step=1e-3, step_tol=1e-6, companion=False)
        assert off.status == "completed" and off.companion is None
    assert not replace(sc.integration, method="Radau", companion=True).companion_on()


@pytest.mark.parametrize("method", METHODS)
def test_companion_run_checks_the_outputs_that_matter(method, monkeypatch):
    """integration.companion integrates the run again at a quarter of step_tol and compares the tail
    bound of ||e_c|| (2 %) and the minimum pair distance (1 mm).  A 1 s paper-scene run at step_tol
    1e-6 (steps bound by the tolerance where the CBF first acts) agrees with its companion and
    completes, with the companion's numbers in run.companion; with the agreement bounds at zero the
    same two runs part in the last digits and the run says "inaccurate", its outputs those of the
    run without the check."""
    from saar_mj.saar import reference

    sc = resolve_scene(None)
    plain, dz = run(sc, 1.0, method=method, step=1e-3, step_tol=1e-6)
    good, _ = run(sc, 1.0, method=method, step=1e-3, step_tol=1e-6, companion=True)
    assert plain.companion is None and good.status == plain.status == "completed", good.stop_reason
    assert good.companion["step_tol"] == pytest.approx(2.5e-7) and good.companion["status"] == "completed"
    assert good.companion["steps"] > good.n_steps
    assert abs(good.companion["ec_norm_tail_max"] - ec_tail(good, dz)) <= 0.02 * good.companion["ec_norm_tail_max"]
    monkeypatch.setattr(reference, "COMPANION_TAIL_RTOL", 0.0)
    monkeypatch.setattr(reference, "COMPANION_DISTANCE_ATOL", 0.0)
    bad, _ = run(sc, 1.0, method=method, step=1e-3, step_tol=1e-6, companion=True)
    assert bad.status == "inaccurate" and "companion run at step_tol = 2.5e-07" in bad.stop_reason
    assert np.array_equal(bad.x, plain.x) and bad.stopped_at is None
