"""Faults of the physics layer beyond the paper: noisy state measurements in the tracking loop,
and a weakened motor the tracker does not know about.  Scene keys, effects, determinism.

The effects are measured on the tracking loop alone (body certificate off); the certificate
under the same faults is tested in test_body_certificate.py."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.errors import InputError, SceneError
from saar_mj.runner import run_scene
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, ReferenceRun, integrate
from saar_mj.scenario import (PAPER_SCENE, MeasurementNoise, PhysicsSettings, WeakMotor, Wind, load_scene,
                              parse_scene, scenario_arrays)
from saar_mj.sim.physics import simulate_bodies
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import MeasurementNoise as Noise, make_tracker

NOISE = {"position": 0.01, "velocity": 0.05, "seed": 0}  # m, m/s


@pytest.fixture(scope="module")
def sc():
    paper = load_scene(PAPER_SCENE)
    return paper.with_(physics=replace(paper.physics, body_filter=False))


def _toml(**physics) -> dict:
    data = tomllib.loads(PAPER_SCENE.read_text())
    data["physics"].update({"body_filter": False, **physics})
    return data


def _with(sc, **physics):
    return sc.with_(physics=replace(sc.physics, **physics))


_hold = ReferenceRun.hold


def _yaw_deg(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _tilt_deg(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.degrees(np.arccos(np.clip(1 - 2 * (x * x + y * y), -1.0, 1.0)))


# ----------------------------------------------------------------------------------------
# Scene keys


def test_fault_keys_parse_and_survive_the_trajectory_file():
    data = _toml(noise=dict(NOISE, seed=7),
                 weak_motor=[{"follower": "2", "motor": 3, "factor": 0.6, "start": 5.0},
                             {"follower": "4", "motor": 1, "factor": 0.0}])
    phys = parse_scene(data, PAPER_SCENE).physics
    assert phys.noise == MeasurementNoise(position=0.01, velocity=0.05, seed=7) and phys.noise.active
    assert phys.weak_motor == (WeakMotor("2", 3, 0.6, 5.0), WeakMotor("4", 1, 0.0, 0.0))
    stored = PhysicsSettings(**json.loads(scenario_arrays(parse_scene(data, PAPER_SCENE))["physics_json"]))
    assert stored == phys
    one = parse_scene(_toml(weak_motor={"follower": "1", "motor": 2, "factor": 0.5, "start": 5.0}), PAPER_SCENE)
    assert one.physics.weak_motor == (WeakMotor("1", 2, 0.5, 5.0),)
    plain = load_scene(PAPER_SCENE).physics
    assert not plain.noise.active and plain.weak_motor == ()
    assert plain.body_filter and not plain.wind.active
    windy = parse_scene(_toml(wind={"force": [0.0, 0.1, 0.0], "start": 1.0, "followers": ["2"]}), PAPER_SCENE)
    assert windy.physics.wind == Wind(force=(0.0, 0.1, 0.0), start=1.0, end=math.inf, followers=("2",))
    assert windy.physics.wind.active and not windy.physics.body_filter  # _toml switches the certificate off
    stored = PhysicsSettings(**json.loads(scenario_arrays(windy)["physics_json"]))
    assert stored == windy.physics


@pytest.mark.parametrize("physics, field, words", [
    ({"noise": {"position": 0.01, "bias": 0.1}}, "physics.noise.bias", ["unknown key", "position, seed, velocity"]),
    ({"noise": {"velocity": -0.1}}, "physics.noise.velocity", ["non-negative"]),
    ({"noise": {"seed": 1.5}}, "physics.noise.seed", ["whole number"]),
    ({"weak_motor": {"follower": "9", "motor": 1, "factor": 0.5}}, "physics.weak_motor.follower",
     ["no follower named '9'"]),
    ({"weak_motor": {"follower": "1", "motor": 5, "factor": 0.5}}, "physics.weak_motor.motor", ["1..4"]),
    ({"weak_motor": {"follower": "1", "motor": 1, "factor": 1.5}}, "physics.weak_motor.factor", ["[0, 1]"]),
    ({"weak_motor": {"follower": "1", "motor": 1}}, "physics.weak_motor.factor", ["missing"]),
    ({"weak_motor": {"follower": "1", "motor": 1, "factor": 0.5, "when": 2}}, "physics.weak_motor.when",
     ["unknown key"]),
    ({"weak_motor": [{"follower": "1", "motor": 1, "factor": 0.5}, {"follower": "1", "motor": 1, "factor": 0.2}]},
     "physics.weak_motor[1].motor", ["weakened twice"]),
    ({"weak_motor": [3]}, "physics.weak_motor[0]", ["must be a table"]),
    ({"wind": {"force": [0.1, 0.0, 0.0], "start": 2.0, "end": 1.0}}, "physics.wind.end", ["must come after start"]),
    ({"wind": {"force": [0.1, 0.0, 0.0], "followers": ["7"]}}, "physics.wind.followers", ["no follower named '7'"]),
    ({"wind": {"force": [0.1, 0.0]}}, "physics.wind.force", ["3"]),
    ({"wind": {"force": [0.1, 0.0, 0.0], "gust": 1}}, "physics.wind.gust", ["unknown key"]),
    ({"body_filter": "on"}, "physics.body_filter", ["true or false"]),
])
def test_bad_fault_keys_name_the_file_and_field(physics, field, words):
    with pytest.raises(SceneError) as err:
        parse_scene(_toml(**physics), PAPER_SCENE)
    assert err.value.field == field and err.value.path == PAPER_SCENE
    for word in words:
        assert word in err.value.message


# ----------------------------------------------------------------------------------------
# Measurement noise


def test_noise_draws_are_seeded_gaussian_and_leave_the_state_alone(sc):
    a, b, c = Noise(4, 0.01, 0.05, 0), Noise(4, 0.01, 0.05, 0), Noise(4, 0.01, 0.05, 1)
    draws = [np.array([np.concatenate(n.draw()) for _ in range(3000)]) for n in (a, b, c)]
    np.testing.assert_array_equal(draws[0], draws[1])
    assert not np.array_equal(draws[0], draws[2])
    dp, dv = draws[0][:, :4], draws[0][:, 4:]
    assert dp.std() == pytest.approx(0.01, rel=0.03) and dv.std() == pytest.approx(0.05, rel=0.03)
    assert abs(dp.mean()) < 1e-3 and abs(np.corrcoef(dp[:-1].ravel(), dp[1:].ravel())[0, 1]) < 0.03  # white
    assert Noise.from_settings(MeasurementNoise(), 4) is None

    for body in ("pointmass", "quadrotor"):
        scene = build_model(sc, body)
        data = mujoco.MjData(scene.model)
        mujoco.mj_forward(scene.model, data)
        before = data.qpos.copy(), data.qvel.copy(), data.xpos.copy()
        tracker = make_tracker(scene, Noise(sc.N, 0.01, 0.05, 0))
        x = np.take(data.xpos, tracker._xpos).copy()
        tracker.update(data, x, np.zeros_like(x), np.zeros_like(x))
        for kept, now in zip(before, (data.qpos, data.qvel, data.xpos)):
            np.testing.assert_array_equal(kept, now)  # only the measurement is noisy
        assert np.any(tracker.ctrl != make_tracker(scene).ctrl)


@pytest.fixture(scope="module")
def noisy_runs(sc):
    """The paper scene with point masses: clean, and with NOISE (through the scene file)."""
    clean = run_scene(sc, body="pointmass", progress=False)
    noisy = run_scene(parse_scene(_toml(noise=NOISE), PAPER_SCENE), body="pointmass", progress=False)
    assert clean.summary["status"] == noisy.summary["status"] == "completed"
    return clean, noisy


def test_measurement_noise_raises_the_tracking_error(sc, noisy_runs):
    clean, noisy = (r.bodies for r in noisy_runs)
    np.testing.assert_array_equal(clean.t, noisy.t)
    np.testing.assert_array_equal(clean.body_pos[0], noisy.body_pos[0])
    # Measured: the mean error over the run grows from 0.21 mm to 1.7 mm; in the tail (t >= 10 s,
    # on the leaders' steady rotation) the largest error from 0.08 mm to 4.2 mm.
    assert noisy.tracking_error.mean() > 5 * clean.tracking_error.mean()
    tail = clean.t >= 10.0
    assert noisy.tracking_error[tail].max() > 20 * clean.tracking_error[tail].max()
    assert 2e-3 < noisy.tracking_error[tail].max() < 0.01
    # The largest error over the run sits in the transient (about 31 mm), where the noise adds
    # around a millimetre; the measured margin still covers it.
    assert noisy.max_tracking_error != clean.max_tracking_error
    assert abs(noisy.max_tracking_error - clean.max_tracking_error) < 0.005
    assert 2 * noisy.max_tracking_error < sc.margin_for("pointmass") and noisy.contacts_pairs == 0
    assert noisy_runs[1].summary["max_tracking_error"] == noisy.max_tracking_error


def test_measurement_noise_is_deterministic_for_a_seed(sc, noisy_runs):
    ref, noisy = noisy_runs[1].reference, noisy_runs[1].bodies
    again = simulate_bodies(_with(sc, noise=MeasurementNoise(**NOISE)), ref, "pointmass")
    np.testing.assert_array_equal(again.body_pos, noisy.body_pos)
    other = simulate_bodies(_with(sc, noise=MeasurementNoise(**dict(NOISE, seed=1))), ref, "pointmass")
    assert not np.array_equal(other.body_pos, noisy.body_pos)
    assert np.abs(other.body_pos - noisy.body_pos).max() < 0.05  # same noise level, other draws
    silent = simulate_bodies(_with(sc, noise=MeasurementNoise(seed=3)), ref, "pointmass")  # zero std: no noise
    np.testing.assert_array_equal(silent.body_pos, noisy_runs[0].bodies.body_pos)


# ----------------------------------------------------------------------------------------
# A weakened motor


@pytest.fixture(scope="module")
def hover(sc):
    ref = _hold(sc, 4.0)
    return ref, simulate_bodies(sc, ref, "quadrotor")


@pytest.mark.parametrize("motor, sign", [(1, 1.0), (2, -1.0)])
def test_a_weak_motor_tilts_yaws_and_drifts_its_quadrotor_only(sc, hover, motor, sign):
    """Hover; from 1 s rotor ``motor`` of follower "2" gives 70 % of its thrust.

    Rotor 1 sits front right and spins counter-clockwise (reaction torque -z), rotor 2 back
    right, clockwise (+z).  The PD loops have no integral action, so the quadrotor settles
    with an offset: it sinks, leans towards the weak rotor's side (drifts to -y and to +x for
    the front rotor, -x for the back one) and turns by the missing reaction torque (yaw +
    for rotor 1, - for rotor 2).
    """
    ref, healthy = hover
    weak = simulate_bodies(_with(sc, weak_motor=(WeakMotor("2", motor, 0.7, 1.0),)), ref, "quadrotor")
    before = weak.t < 1.0
    np.testing.assert_array_equal(weak.body_pos[before], healthy.body_pos[before])
    others = [0, 2, 3]
    np.testing.assert_array_equal(weak.body_pos[:, others], healthy.body_pos[:, others])
    np.testing.assert_array_equal(weak.body_quat[:, others], healthy.body_quat[:, others])

    assert healthy.tracking_error.max() < 1e-6 and np.abs(_yaw_deg(healthy.body_quat)).max() < 1e-6
    err = weak.body_pos[-1, 1] - healthy.body_pos[-1, 1]
    assert weak.tracking_error[:, 1].max() > 0.2 and weak.tracking_error[-1, 1] > 0.1
    assert sign * err[0] > 0.05 and err[1] < -0.05 and err[2] < -0.02
    yaw = _yaw_deg(weak.body_quat[:, 1])
    assert sign * yaw[-1] > 5.0 and _tilt_deg(weak.body_quat[:, 1]).max() > 5.0
    assert weak.saturated_s == healthy.saturated_s == 0.0  # the tracker never knew


def test_a_weak_motor_on_the_paper_scene(sc):
    """The paper scene for 6 s with quadrotors; rotor 2 of follower "2" at half thrust from 1 s:
    without integral action the tracker loses it, the other three fly exactly as before."""
    system = build_reference(sc, design(sc), ControllerOptions(), d_s_reference=sc.d_s + sc.margin_for("quadrotor"))
    ref = integrate(system, 6.0, sc.physics.control_period)
    healthy = simulate_bodies(sc, ref, "quadrotor")
    weak = simulate_bodies(_with(sc, weak_motor=(WeakMotor("2", 2, 0.5, 1.0),)), ref, "quadrotor")
    others = [0, 2, 3]
    np.testing.assert_array_equal(weak.body_pos[:, others], healthy.body_pos[:, others])
    before, after = weak.t < 1.0, (weak.t >= 1.0) & (weak.t < 3.0)  # up to the attack onset
    np.testing.assert_array_equal(weak.body_pos[before], healthy.body_pos[before])
    assert weak.tracking_error[after, 1].max() > 10 * healthy.tracking_error[after, 1].max()
    assert np.abs(_yaw_deg(weak.body_quat[after, 1])).max() > 5 * np.abs(_yaw_deg(healthy.body_quat[after, 1])).max()


def test_a_dead_point_mass_thruster_lets_it_fall_freely_and_the_model_is_restored(sc):
    """Factor 0 on the vertical force of follower "3" from 0.5 s: free fall, exactly g t^2 / 2."""
    scene = build_model(sc, "pointmass")
    gains = scene.model.actuator_gainprm.copy()
    run = simulate_bodies(_with(sc, weak_motor=(WeakMotor("3", 3, 0.0, 0.5),)), _hold(sc, 1.0), "pointmass",
                          scene=scene)
    np.testing.assert_array_equal(scene.model.actuator_gainprm, gains)
    k = np.arange(int((run.t >= 0.5).sum()))  # steps since the thruster died
    z = run.body_pos[run.t >= 0.5, 2, 2]
    g, dt = -scene.model.opt.gravity[2], scene.model.opt.timestep
    np.testing.assert_allclose(z[0] - z, g * dt**2 * k * (k + 1) / 2, rtol=1e-9, atol=1e-12)  # g t^2 / 2, Euler
    assert run.tracking_error[:, [0, 1, 3]].max() < 1e-9


def test_weak_motor_errors_at_run_time(sc):
    ref = _hold(sc, 0.01)
    with pytest.raises(InputError, match="actuators 1..3"):
        simulate_bodies(_with(sc, weak_motor=(WeakMotor("1", 4, 0.5),)), ref, "pointmass")
    with pytest.raises(InputError, match="no follower named 'x'"):
        simulate_bodies(_with(sc, weak_motor=(WeakMotor("x", 1, 0.5),)), ref, "quadrotor")
    assert math.isfinite(simulate_bodies(_with(sc, weak_motor=(WeakMotor("1", 4, 0.5, 99.0),)), ref,
                                         "quadrotor").max_tracking_error)
