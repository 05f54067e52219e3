"""Bodies tracking the paper's SAAR reference in MuJoCo: contacts, margins, tilt, time step.

The reference runs (a few seconds of wall time each) are integrated once per module.
"""

from __future__ import annotations

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.errors import InputError
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, integrate
from saar_mj.scenario import PAPER_SCENE, PhysicsSettings, load_scene
from saar_mj.sim.physics import simulate_bodies
from saar_mj.sim.scene import build_spec, resolve

TILT_LIMIT_DEG = 65.0  # the controller's 60 degree command limit plus overshoot
NO_CBF_SECONDS = 3.0  # without the CBF a pair comes closer than d_s at about 0.5 s


@pytest.fixture(scope="module")
def sc():
    return load_scene(PAPER_SCENE)


@pytest.fixture(scope="module")
def references(sc):
    """Reference runs, integrated on first use: key "pointmass"/"quadrotor" (with that body's
    margin) or "no-cbf" (the first NO_CBF_SECONDS without the CBF)."""
    dz, cache = design(sc), {}

    def get(key: str):
        if key not in cache:
            if key == "no-cbf":
                system = build_reference(sc, dz, ControllerOptions.from_flags(no_cbf=True))
                cache[key] = integrate(system, NO_CBF_SECONDS, sc.physics.control_period)
            else:
                system = build_reference(sc, dz, ControllerOptions(), d_s_reference=sc.d_s + sc.margin_for(key))
                cache[key] = integrate(system, sc.duration, sc.physics.control_period)
            assert cache[key].status == "completed"
        return cache[key]

    return get


@pytest.fixture(scope="module")
def runs(sc, references):
    cache = {}

    def get(body: str):
        if body not in cache:
            cache[body] = simulate_bodies(sc, references(body), body)
        return cache[body]

    return get


@pytest.mark.slow
def test_point_masses_keep_the_promise(sc, runs):
    run = runs("pointmass")
    margin = sc.margin_for("pointmass")
    assert run.status == "completed" and len(run.t) == round(sc.duration / sc.physics.control_period) + 1
    assert margin > 0
    assert 2 * run.max_tracking_error < margin
    assert run.contacts_pairs == 0 and run.contacts_floor == 0
    assert run.contact_steps_per_pair.sum() == 0 and run.contacts_pair_steps.sum() == 0
    assert run.min_pair_distance_body > sc.d_s
    assert run.max_tilt_deg == 0.0 and run.saturated_s == 0.0


@pytest.mark.slow
def test_quadrotors_stay_airborne_and_upright(sc, runs):
    run = runs("quadrotor")
    assert run.status == "completed"
    assert run.contacts_floor == 0
    assert run.body_pos[:, :, 2].min() > 1.0
    assert run.max_tilt_deg < TILT_LIMIT_DEG
    norm = np.linalg.norm(run.body_quat, axis=2)
    np.testing.assert_allclose(norm, 1.0, atol=1e-9)
    tail = run.t >= 10.0  # long after the attack-onset transient, on the leaders' rotation
    assert run.tracking_error[tail].max() < 0.1
    assert 0 < run.saturated_s < sc.duration


@pytest.mark.slow
def test_quadrotors_keep_the_promise(sc, references, runs):
    """No reference-level margin exists for quadrotors on this scene (after the attack onset the
    reference jumps by about 13 m/s and reverses vertically faster than g; the bodies lag it by about
    4 m); the body certificate keeps them apart, and without it the same run has contacts."""
    run = runs("quadrotor")
    assert run.body_filter
    assert run.contacts_pairs == 0 and run.contacts_floor == 0
    assert run.min_pair_distance_body >= sc.d_s
    bare = simulate_bodies(sc, references("quadrotor"), "quadrotor", body_filter=False)
    assert bare.contacts_pairs > 0 and bare.min_pair_distance_body < sc.d_s


@pytest.mark.slow
@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_half_physics_step_changes_the_minimum_distance_by_under_a_millimetre(sc, references, runs, body):
    half = sc.with_(physics=PhysicsSettings(timestep=sc.physics.timestep / 2, control_period=sc.physics.control_period,
                                            margin=sc.physics.margin))
    fine, coarse = simulate_bodies(half, references(body), body), runs(body)
    assert fine.physics_steps == 2 * coarse.physics_steps - 1
    assert abs(fine.min_pair_distance_body - coarse.min_pair_distance_body) < 1e-3
    # The largest error sits at the attack onset, where the reference velocity jumps by about
    # 13 m/s and the point mass accelerates at several thousand m/s^2: there the Euler step
    # itself (a dt^2 / 2) differs by a few millimetres, well inside the margin's safety factor.
    assert abs(fine.max_tracking_error - coarse.max_tracking_error) < 0.005


def test_without_the_cbf_the_sensors_report_contacts(sc, references):
    run = simulate_bodies(sc, references("no-cbf"), "pointmass", body_filter=False)  # nothing keeps them apart
    assert run.min_pair_distance_body < sc.d_s
    assert run.contacts_pairs > 0
    assert run.contact_steps_per_pair.sum() >= run.contacts_pairs
    assert run.contacts_pair_steps.shape == run.t.shape
    assert (run.contacts_pair_steps > 0).sum() == run.contacts_pairs  # one physics step per sample here
    assert run.contacts_pair_steps.max() <= len(run.contact_steps_per_pair) * (sc.N - 1) // 2
    np.testing.assert_array_equal(run.contact_steps_per_pair, run.contact_steps_per_pair.T)
    # Matched step by step (one physics step per sample, body_pos the state the check saw): the
    # pairs in contact are exactly the pairs whose body centres are closer than d_s.
    i, j = np.triu_indices(sc.N, 1)
    d = np.linalg.norm(run.body_pos[:, i] - run.body_pos[:, j], axis=-1)  # [T, P]
    clear = np.abs(d - sc.d_s).min(axis=1) > 1e-9  # no pair within rounding of the boundary
    assert clear.mean() > 0.99
    close = d < sc.d_s
    assert close.any(axis=1).sum() > 10
    np.testing.assert_array_equal(run.contacts_pair_steps[clear], close[clear].sum(axis=1))
    np.testing.assert_array_equal(run.contact_steps_per_pair[i, j], close.sum(axis=0))


def test_without_shell_bits_the_same_run_reports_none(sc, references):
    spec = build_spec(sc, "pointmass")
    for g in spec.geoms:
        if g.name.endswith("/shell"):
            g.contype = g.conaffinity = 0
    scene = resolve(spec.compile(), sc, "pointmass")
    run = simulate_bodies(sc, references("no-cbf"), "pointmass", scene=scene, body_filter=False)
    assert run.min_pair_distance_body < sc.d_s  # the bodies do come too close ...
    assert run.contacts_pairs == 0  # ... and the check, blind, passes


def test_interrupt_keeps_what_was_computed(sc, references):
    def progress(t: float) -> None:
        if t >= 1.0:
            raise KeyboardInterrupt

    run = simulate_bodies(sc, references("no-cbf"), "pointmass", progress=progress)
    assert run.status == "interrupted"
    assert 1.0 <= run.t[-1] < 1.2
    assert run.body_pos.shape == (len(run.t), sc.N, 3) and run.tracking_error.shape == (len(run.t), sc.N)
    assert run.contacts_pair_steps.shape == run.contacts_floor_steps.shape == run.t.shape


def test_timing_must_divide(sc, references):
    ref = references("no-cbf")
    odd = sc.with_(physics=PhysicsSettings(timestep=0.001, control_period=0.0015))
    with pytest.raises(InputError, match="whole multiple"):
        simulate_bodies(odd, ref, "pointmass")
    coarse = sc.with_(physics=PhysicsSettings(timestep=0.001, control_period=0.002))
    with pytest.raises(InputError, match="one sample per control period"):
        simulate_bodies(coarse, ref, "pointmass")
