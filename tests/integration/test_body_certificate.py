"""The body certificate in the physics loop, both ways: on, the bodies keep zero contacts; off, the
same harness sees them.  Paper scene, constructed encounters, the standard controller, faults."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, ReferenceRun, integrate
from saar_mj.scenario import PAPER_SCENE, MeasurementNoise, WeakMotor, Wind, load_scene
from saar_mj.sim import physics
from saar_mj.sim.physics import simulate_bodies

PAPER_SECONDS = 6.0  # past the attack onset (3 s) and the quadrotors' contacts without the filter (5.3 s)


@pytest.fixture(scope="module")
def sc():
    return load_scene(PAPER_SCENE)


def _with(sc, **physics_fields):
    return sc.with_(physics=replace(sc.physics, **physics_fields))


@pytest.fixture(scope="module")
def references(sc):
    dz, cache = design(sc), {}

    def get(key: str, body: str = "quadrotor", seconds: float = PAPER_SECONDS):
        if (key, body, seconds) not in cache:
            options = {"saar": ControllerOptions(), "standard": ControllerOptions.from_flags("standard"),
                       "no-cbf": ControllerOptions.from_flags(no_cbf=True)}[key]
            system = build_reference(sc, dz, options, d_s_reference=sc.d_s + sc.margin_for(body))
            cache[key, body, seconds] = integrate(system, seconds, sc.physics.control_period)
        return cache[key, body, seconds]

    return get


def _both(sc, ref, body, **kw):
    return (simulate_bodies(sc, ref, body, body_filter=True, **kw),
            simulate_bodies(sc, ref, body, body_filter=False, **kw))


# ----------------------------------------------------------------------------------------
# The paper scene


@pytest.mark.slow
def test_paper_scene_quadrotors_keep_zero_contacts_with_the_certificate_only(sc, references):
    on, off = _both(sc, references("saar"), "quadrotor")
    assert off.contacts_pairs > 0 and off.min_pair_distance_body < sc.d_s  # the lag alone makes them touch
    assert on.contacts_pairs == 0 and on.contacts_floor == 0
    assert on.min_pair_distance_body >= sc.d_s
    assert on.body_filter and not off.body_filter and on.body_filter_active_s > 0
    assert off.body_filter_active_s == 0 and off.body_filter_override.max() == 0
    assert on.body_filter_override.shape == (len(on.t), sc.N)
    assert on.max_accel_error > 0 and on.max_accel_change_lag > 0  # measured and reported
    assert on.body_filter_start_outside == 0 and on.body_filter_prediction_error > 0
    assert off.body_filter_start_outside is None and off.body_filter_prediction_error is None
    # the guarantee's condition, checked by the run: met with the slew box and the slewed barrier
    assert on.body_filter_condition_held == (on.body_filter_prediction_error <= on.body_filter_lag_error)
    assert on.body_filter_condition_held is True and off.body_filter_condition_held is None


def test_paper_scene_point_masses_keep_zero_contacts_and_the_certificate_barely_acts(sc, references):
    on, off = _both(sc, references("saar", "pointmass"), "pointmass")
    assert on.contacts_pairs == off.contacts_pairs == 0 and on.contacts_floor == off.contacts_floor == 0
    # measured: 0 s of the 6 s (the paper's CBF and the measured margin do the work)
    assert on.body_filter_active_s <= 0.01 * PAPER_SECONDS
    np.testing.assert_array_equal(on.body_pos, off.body_pos) if on.body_filter_active_s == 0 else None


def test_off_is_the_tracking_law_alone(sc, references, monkeypatch):
    """Off, the loop (one compiled call per period) is the run in which the tracker's command and apply
    are called from Python and the certificate is consulted between them with its answer ignored, so
    no number depends on it (the tracker's split into command and apply is exact: apply of the
    unchanged command is the tracking law)."""
    ref = references("no-cbf", "quadrotor", 1.0)
    off = simulate_bodies(sc, ref, "quadrotor", body_filter=False)
    calls = []

    def ignored(tracker, cert, data, x, v, a, threads=None):
        acc = tracker.command(data, x, v, a)
        calls.append(cert(tracker.pos, tracker.vel, acc, tracker.attitude(data)))
        return tracker.apply(data, acc), acc

    monkeypatch.setattr(physics, "control_period", ignored)
    consulted = simulate_bodies(sc, ref, "quadrotor", body_filter=True)
    assert len(calls) == len(ref.t) - 1
    np.testing.assert_array_equal(off.body_pos, consulted.body_pos)
    np.testing.assert_array_equal(off.body_quat, consulted.body_quat)


# ----------------------------------------------------------------------------------------
# Constructed encounters (references that drive bodies into each other)


def _encounter(sc, seconds: float, starts: dict[int, tuple], speeds: dict[int, tuple]) -> ReferenceRun:
    """A reference holding every follower still except those in ``starts``/``speeds``, which move from
    their start (state frame) at a constant velocity; the bodies start on it (same velocity)."""
    ref = ReferenceRun.hold(sc, seconds)
    for i, x0 in starts.items():
        v = np.asarray(speeds.get(i, (0.0, 0.0, 0.0)))
        ref.x[:, i] = np.asarray(x0) + ref.t[:, None] * v
        ref.v[:, i] = v
    return ref


@pytest.mark.parametrize("body, speed", [("pointmass", 15.0), ("quadrotor", 3.0)])
def test_a_head_on_pair_at_high_closing_speed_stops_at_or_beyond_d_s(sc, body, speed):
    """Followers 1 and 3 fly at each other along x (closing at twice ``speed``, m/s) through the
    place of the other; 2 and 4 hover far away."""
    gap = 4.0 if body == "quadrotor" else 2.0
    ref = _encounter(sc, gap / speed, {0: (gap / 2, 0.0, 0.0), 2: (-gap / 2, 0.0, 0.0), 1: (0, 6, 0), 3: (0, -6, 0)},
                     {0: (-speed, 0.0, 0.0), 2: (speed, 0.0, 0.0)})
    on, off = _both(sc, ref, body)
    assert off.contacts_pairs > 0
    assert on.contacts_pairs == 0 and on.min_pair_distance_body >= sc.d_s
    if body == "pointmass":  # exact up to the discretisation term: the QP alone stops it
        assert on.body_filter_backup_steps == 0


@pytest.mark.parametrize("body, speed", [("pointmass", 10.0), ("quadrotor", 2.5)])
def test_a_three_body_squeeze_uses_the_backup_and_keeps_zero_contacts(sc, body, speed):
    """Followers 1 and 3 close in from both sides on follower 4, which holds the middle: its QP has
    no answer (it cannot move away from both), so the backup brakes, and it is counted."""
    gap = 2.0 if body == "quadrotor" else 1.0
    ref = _encounter(sc, 2 * gap / speed, {0: (gap, 0.0, 0.0), 2: (-gap, 0.0, 0.0), 3: (0.0, 0.0, 0.0),
                                           1: (0, 6, 0)}, {0: (-speed, 0.0, 0.0), 2: (speed, 0.0, 0.0)})
    on, off = _both(sc, ref, body)
    assert off.contacts_pairs > 0
    assert on.body_filter_backup_steps > 0
    assert on.contacts_pairs == 0 and on.min_pair_distance_body >= sc.d_s


# ----------------------------------------------------------------------------------------
# Independent of the reference: the standard controller loses containment, the bodies stay apart


@pytest.mark.slow
@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_standard_controller_bodies_keep_zero_pair_contacts(sc, references, body):
    ref = references("standard", body)
    on, off = _both(sc, ref, body)
    assert off.contacts_pairs > 0
    assert on.contacts_pairs == 0
    assert on.max_tracking_error > 1.0  # the reference runs away; the bodies do not follow it into each other


# ----------------------------------------------------------------------------------------
# Faults on quadrotors


def test_wind_pushes_the_bodies(sc):
    """A 0.1 N gust (0.38 g on 27 g) along +x on follower "2" from 0.5 s to 1.5 s, hovering, filter off:
    that body drifts downwind and comes back; the others do not move."""
    ref = ReferenceRun.hold(sc, 2.5)
    calm = simulate_bodies(sc, ref, "quadrotor", body_filter=False)
    windy_sc = _with(sc, wind=Wind(force=(0.1, 0.0, 0.0), start=0.5, end=1.5, followers=("2",)))
    windy = simulate_bodies(windy_sc, ref, "quadrotor", body_filter=False)
    np.testing.assert_array_equal(windy.body_pos[:, [0, 2, 3]], calm.body_pos[:, [0, 2, 3]])
    before = windy.t < 0.5
    np.testing.assert_array_equal(windy.body_pos[before], calm.body_pos[before])
    drift = windy.body_pos[:, 1, 0] - calm.body_pos[:, 1, 0]
    assert drift.max() > 0.05 and drift[windy.t < 1.5].argmax() > 0
    assert abs(drift[-1]) < 0.5 * drift.max()  # the gust is over; the tracker brings it back
    assert windy.max_accel_error > 3.0  # the gust is an acceleration nobody commanded (0.1 / 0.027 m/s^2)


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["wind", "weak_motor", "noise"])
def test_faults_on_quadrotors_keep_zero_contacts_with_the_certificate(sc, references, fault):
    changes = {"wind": dict(wind=Wind(force=(0.0, -0.08, 0.0), start=3.0, end=4.5)),
               "weak_motor": dict(weak_motor=(WeakMotor("2", 2, 0.9, 1.0),)),
               "noise": dict(noise=MeasurementNoise(position=0.01, velocity=0.05, seed=1))}[fault]
    run = simulate_bodies(_with(sc, **changes), references("saar"), "quadrotor", body_filter=True)
    assert run.contacts_pairs == 0 and run.contacts_floor == 0
    assert run.min_pair_distance_body >= sc.d_s


# ----------------------------------------------------------------------------------------
# SAAR in the loop and a generated swarm, quadrotors


def test_closed_loop_quadrotors_keep_zero_contacts_and_the_target_does_not_wind_up(sc):
    """SAAR on the measured quadrotors (physics.loop = "closed"), 1.2 s: without the certificate the
    lag makes the shells touch; with it none do.  Where it changed a command, the tracker's target
    restarts from the measurement (anti-windup), elsewhere it is the integral of the command."""
    from saar_mj.runner import run_scene

    closed = _with(sc, loop="closed").with_(duration=1.2)
    on = run_scene(closed, body="quadrotor", body_filter=True, progress=False)
    off = run_scene(closed, body="quadrotor", body_filter=False, progress=False)
    assert off.summary["contacts_pairs"] > 0
    assert on.summary["contacts_pairs"] == 0 and on.summary["contacts_floor"] == 0
    assert on.summary["min_pair_distance_body"] >= sc.d_s and on.summary["body_filter_start_outside"] == 0
    traj, dt = on.trajectory, sc.physics.control_period
    changed = traj["body_filter_override"][:-1] > 0
    assert changed.any() and (~changed).any()
    step = traj["x_cmd"][1:] - traj["x_cmd"][:-1] - dt * traj["v"][:-1]
    np.testing.assert_allclose(step[~changed], 0.0, atol=1e-12)
    restart = traj["x_cmd"][1:] - traj["x"][:-1] - dt * traj["v"][:-1]
    np.testing.assert_allclose(restart[changed], 0.0, atol=1e-12)


def _generated(case: str, seconds: float, **physics_fields):
    from saar_mj.bench import _scene_for

    gen = _scene_for(case, seconds)
    gen = _with(gen, **physics_fields) if physics_fields else gen
    system = build_reference(gen, design(gen), ControllerOptions(), d_s_reference=gen.d_s + gen.margin_for("quadrotor"))
    return gen, integrate(system, gen.duration, gen.physics.control_period)


@pytest.mark.slow
def test_a_generated_swarm_of_30_quadrotors_keeps_zero_contacts():
    """A generated scene of 30 followers (targets 2.2 d_s apart) with quadrotors, 2 s: the bodies start as
    the generated scene says (physics.start = "hover": at rest, inside the safe set) and converge from a
    shell; they touch without the certificate and not with it."""
    gen, ref = _generated("N30", 2.0)
    assert gen.physics.start == "hover"
    on, off = _both(gen, ref, "quadrotor")
    assert off.contacts_pairs > 0
    assert on.contacts_pairs == 0 and on.contacts_floor == 0 and on.min_pair_distance_body >= gen.d_s
    assert on.body_filter_start_outside == 0 and off.body_filter_start_outside is None


def test_a_start_outside_the_safe_set_is_counted_and_said_at_the_first_period(capsys):
    """Generated followers on the reference's own velocity (physics.start = "reference": bodies on opposite
    sides of the shell close faster than they can brake) start outside the safe set: the run counts the
    pairs and prints one warning line at once; the generated scene's own start (at rest) has neither."""
    for start, outside in (("reference", True), ("hover", False)):
        gen, ref = _generated("N30", 0.01, start=start)
        run = simulate_bodies(gen, ref, "quadrotor", body_filter=True)
        err = capsys.readouterr().err
        assert (run.body_filter_start_outside > 0) == outside
        assert err.count("outside the body certificate's safe set") == (1 if outside else 0)
        if outside:
            assert f"{run.body_filter_start_outside} pair(s)" in err


@pytest.mark.slow
def test_a_generated_swarm_of_100_quadrotors_started_at_rest_keeps_zero_contacts():
    """100 generated followers (targets 4 d_s apart), quadrotors starting at rest (physics.start =
    "hover", inside the safe set), 1.5 s of the contraction: contacts without the certificate, none
    with it."""
    gen, ref = _generated("N100", 1.5, start="hover")
    on, off = _both(gen, ref, "quadrotor")
    assert off.contacts_pairs > 0
    assert on.contacts_pairs == 0 and on.contacts_floor == 0 and on.min_pair_distance_body >= gen.d_s
    assert on.body_filter_start_outside == 0


@pytest.mark.slow
def test_a_generated_swarm_of_100_quadrotors_started_safe_keeps_zero_contacts():
    """100 generated followers, quadrotors starting at the reference's positions and along its velocity as
    fast as lets every body still brake to rest apart (physics.start = "safe"): the factor is below 1 (on
    the reference's own velocity hundreds of pairs start outside), nothing starts outside, and 1.5 s of
    the contraction keeps zero contacts with the certificate and not without it."""
    from saar_mj.sim.certificate import body_bounds
    from saar_mj.sim.scene import build_model
    from saar_mj.sim.tracking import make_tracker

    gen, ref = _generated("N100", 1.5, start="safe")
    bounds = body_bounds(make_tracker(build_model(gen, "quadrotor")), gen.physics.control_period)
    lam = physics.safe_start_factor(bounds, gen.d_s, gen.origin + ref.x[0], ref.v[0])
    assert 0.0 < lam < 1.0
    on, off = _both(gen, ref, "quadrotor")
    assert on.body_filter_start_outside == 0
    assert off.contacts_pairs > 0
    assert on.contacts_pairs == 0 and on.contacts_floor == 0 and on.min_pair_distance_body >= gen.d_s
