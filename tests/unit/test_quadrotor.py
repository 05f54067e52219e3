"""The quadrotor model and its tracking controller: facts, signs, hover, yaw, mixer, mesh."""

from __future__ import annotations

import importlib.util
import math

import mujoco
import numpy as np
import pytest

from saar_mj.scenario import ASSETS_DIR, PAPER_SCENE, PROJECT_ROOT, load_scene
from saar_mj.errors import InputError
from saar_mj.sim.scene import build_model, build_spec, resolve
from saar_mj.sim.tracking import QuadrotorTracker, filtered_acceleration, make_tracker, motor_model


@pytest.fixture(scope="module")
def scene():
    return build_model(load_scene(PAPER_SCENE), "quadrotor")


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _fly(scene, seconds: float, yaw: float = 0.0, controller: bool = True):
    """Hold every quadrotor at its start position for ``seconds``; returns (data, tracker)."""
    model = scene.model
    data = mujoco.MjData(model)
    tracker = QuadrotorTracker(scene)
    tracker.set_yaw(yaw)
    tracker.reset(data)
    mujoco.mj_forward(model, data)
    x = np.take(data.xpos, tracker._xpos).copy()
    zero = np.zeros_like(x)
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step1(model, data)
        if controller:
            tracker.update(data, x, zero, zero)
        mujoco.mj_step2(model, data)
    mujoco.mj_forward(model, data)
    return data, tracker, x


def test_model_carries_the_crazyflie_figures(scene):
    model = scene.model
    b = scene.follower_body[0]
    assert model.body_mass[b] == pytest.approx(0.027)
    np.testing.assert_allclose(model.body_inertia[b], [2.3951e-5, 2.3951e-5, 3.2347e-5])
    acts = scene.actuators[0]
    rotor = model.site_pos[model.actuator_trnid[acts, 0]]
    np.testing.assert_allclose(np.abs(rotor[:, :2]), 0.0325)
    np.testing.assert_allclose(np.hypot(rotor[:, 0], rotor[:, 1]), 0.046, atol=1e-4)
    gear = model.actuator_gear[acts]
    np.testing.assert_allclose(gear[:, 2], 1.0)
    np.testing.assert_allclose(np.abs(gear[:, 5]), 0.006)
    # Diagonal rotors spin the same way, neighbours opposite: zero net yaw at equal thrust.
    assert gear[0, 5] == gear[2, 5] == -gear[1, 5] == -gear[3, 5]
    assert model.actuator_dyntype[acts[0]] == mujoco.mjtDyn.mjDYN_FILTEREXACT
    assert 0.01 <= model.actuator_dynprm[acts[0], 0] <= 0.05  # motor time constant, s
    f_max = model.actuator_ctrlrange[acts[0], 1]
    assert 0.15 <= f_max <= 0.18
    assert 4 * f_max / (0.027 * 9.81) > 2.2  # thrust-to-weight


def test_hover_thrust_holds_the_weight_without_control(scene):
    data, tracker, x0 = _fly(scene, 1.0, controller=False)
    assert tracker.hover_thrust == pytest.approx(0.027 * 9.81 / 4)
    np.testing.assert_allclose(np.take(data.xpos, tracker._xpos), x0, atol=1e-6)
    quat = data.qpos[scene.qpos_adr[:, None] + 3 + np.arange(4)]
    np.testing.assert_allclose(quat, np.tile([1.0, 0, 0, 0], (scene.N, 1)), atol=1e-9)


def test_controller_hovers_in_place(scene):
    data, tracker, x0 = _fly(scene, 2.0)
    np.testing.assert_allclose(np.take(data.xpos, tracker._xpos), x0, atol=1e-4)
    np.testing.assert_allclose(tracker.ctrl, tracker.hover_thrust, rtol=1e-3)


@pytest.mark.parametrize("target", [0.5, -0.5])
def test_yaw_step_turns_the_commanded_way(scene, target):
    data, tracker, x0 = _fly(scene, 3.0, yaw=target)
    for i in range(scene.N):
        quat = data.qpos[scene.qpos_adr[i] + 3:scene.qpos_adr[i] + 7]
        assert _yaw(quat) == pytest.approx(target, abs=0.02)
    np.testing.assert_allclose(np.take(data.xpos, tracker._xpos), x0, atol=0.01)


def test_mixer_inverts_the_allocation_and_signs(scene):
    tracker = QuadrotorTracker(scene)
    hover = np.array([4 * tracker.hover_thrust, 0, 0, 0])
    np.testing.assert_allclose(tracker.mix @ hover, tracker.hover_thrust)
    # A positive roll moment (about +x) lifts the +y (left) rotors 3 and 4.
    u = tracker.mix @ (hover + [0, 1e-4, 0, 0])
    assert u[2] > u[1] and u[3] > u[0]
    # A positive pitch moment (about +y) lifts the -x (back) rotors 2 and 3.
    u = tracker.mix @ (hover + [0, 0, 1e-4, 0])
    assert u[1] > u[0] and u[2] > u[3]
    # A positive yaw moment speeds up the rotors whose reaction torque is +z.
    u = tracker.mix @ (hover + [0, 0, 0, 1e-5])
    gear = scene.model.actuator_gear[scene.actuators[0], 5]
    assert np.all((u > tracker.hover_thrust) == (gear > 0))


def test_desaturation_keeps_thrust_and_bounds(scene):
    tracker = QuadrotorTracker(scene)
    collective = 2.0 * tracker.weight
    wrench = np.tile([collective, 5e-3, -4e-3, 2e-3], (scene.N, 1))  # far beyond the motors
    u = tracker._desaturate(wrench)
    assert u.min() >= 0.0 and u.max() <= tracker.ctrl_max
    np.testing.assert_allclose(u.sum(axis=1), collective, rtol=1e-9)


def test_filtered_acceleration():
    dt, tau = 0.001, 0.02
    t = np.arange(0, 2, dt)
    a = filtered_acceleration(np.sin(t)[:, None], dt, tau)[:, 0]
    # A first-order low-pass of cos t: lag tau, gain 1/sqrt(1 + tau^2) ~ 1.
    np.testing.assert_allclose(a[500:], np.cos(t[500:] - tau), atol=2e-3)
    step = filtered_acceleration(np.where(t < 1, 0.0, 3.0)[:, None], dt, tau)[:, 0]
    assert step.sum() * dt == pytest.approx(3.0, rel=1e-6)  # the velocity step is delivered whole
    assert step.max() < 3.0 / tau


def test_filtered_acceleration_is_the_first_order_filter_of_lfilter():
    """The recursion reproduces scipy.signal.lfilter's filter (and its rounding) bit for bit."""
    import scipy.signal

    dt, tau = 0.001, 0.005
    v = np.random.default_rng(3).normal(size=(400, 4, 3)).cumsum(axis=0)
    u = np.empty_like(v)
    u[1:] = np.diff(v, axis=0) / dt
    u[0] = u[1]
    alpha = dt / (tau + dt)
    expected = scipy.signal.lfilter([alpha], [1.0, alpha - 1.0], u, axis=0, zi=(1.0 - alpha) * u[:1])[0]
    np.testing.assert_array_equal(filtered_acceleration(v, dt, tau), expected)
    assert not np.array_equal(filtered_acceleration(v, dt, 2 * tau), expected)  # the test sees tau


def test_mesh_script_regenerates_the_identical_file(tmp_path):
    spec = importlib.util.spec_from_file_location("make_mesh", PROJECT_ROOT / "scripts" / "make_quadrotor_mesh.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "quadrotor.obj"
    assert module.main([str(out)]) == 0
    assert out.read_bytes() == (ASSETS_DIR / "quadrotor.obj").read_bytes()


def test_compiled_control_law_matches_the_numpy_definition():
    import mujoco

    from saar_mj.scenario import PAPER_SCENE, load_scene
    from saar_mj.sim.scene import build_model
    from saar_mj.sim.tracking import make_tracker

    scene = build_model(load_scene(PAPER_SCENE), "quadrotor")
    data = mujoco.MjData(scene.model)
    tracker = make_tracker(scene)
    tracker.reset(data, None)
    rng = np.random.default_rng(0)
    seen = set()
    for k in range(600):
        size = (0.02, 0.02, 0.0) if k % 2 else (3.0, 2.0, 1.0)  # inside the limits, or far outside
        data.qvel[:] = rng.normal(size=data.qvel.shape) * size[2]
        q = rng.normal(size=(4, 4)) * size[2] + [1.0, 0.0, 0.0, 0.0]
        q /= np.linalg.norm(q, axis=1)[:, None]
        for i in range(4):
            data.qpos[scene.qpos_adr[i] + 3:scene.qpos_adr[i] + 7] = q[i]
        mujoco.mj_forward(scene.model, data)
        x = data.xpos[scene.follower_body] + rng.normal(size=(4, 3)) * size[0]
        v, a = rng.normal(size=(4, 3)) * size[1], rng.normal(size=(4, 3)) * size[1] * 5
        cut = tracker.update(data, x, v, a)
        u = tracker.ctrl.copy()
        assert tracker.update_numpy(data, x, v, a) == cut
        np.testing.assert_allclose(u, tracker.ctrl, rtol=0, atol=1e-12)
        seen.add(cut)
    assert seen == {True, False}


@pytest.mark.parametrize("noisy", [False, True])
def test_compiled_point_mass_law_matches_the_numpy_definition(noisy):
    """The point mass's compiled PD law and its numpy definition write the same forces, with the
    measurement noise drawn in the same order (two trackers on the same seed)."""
    import mujoco

    from saar_mj.scenario import PAPER_SCENE, load_scene
    from saar_mj.sim.scene import build_model
    from saar_mj.sim.tracking import MeasurementNoise, make_tracker

    scene = build_model(load_scene(PAPER_SCENE), "pointmass")
    data = mujoco.MjData(scene.model)
    fast, plain = (make_tracker(scene, MeasurementNoise(4, 0.01, 0.05, seed=3) if noisy else None) for _ in range(2))
    rng = np.random.default_rng(1)
    seen = set()
    for _ in range(50):
        data.qpos[:] = rng.normal(size=data.qpos.shape)
        data.qvel[:] = rng.normal(size=data.qvel.shape)
        mujoco.mj_forward(scene.model, data)
        x, v, a = (rng.normal(size=(4, 3)) for _ in range(3))
        cut = fast.update(data, x, v, a)
        assert cut == bool((np.abs(fast.ctrl) == fast.f_max).any())  # cut exactly where a force hit its limit
        seen.add(cut)
        got = data.ctrl[scene.actuators].copy()
        np.testing.assert_array_equal(got, fast.ctrl)
        plain.update_numpy(data, x, v, a)
        np.testing.assert_allclose(fast.ctrl, plain.ctrl, rtol=1e-13, atol=1e-12)
        assert np.abs(fast.ctrl).max() > 0.1
    assert seen == {True, False}


def _edited(body: str, tau: float | None = None, gain: float = 1.0):
    """The paper scene's model with every actuator's gain (and motor time constant) edited; the
    control range shrinks with the gain so that the largest force stays the same."""
    sc = load_scene(PAPER_SCENE)
    spec = build_spec(sc, body)
    for act in spec.actuators:
        act.gainprm[0] = gain
        if tau is not None:
            act.dynprm[0] = tau
        if act.ctrllimited:
            act.ctrlrange = [act.ctrlrange[0] / gain, act.ctrlrange[1] / gain]
    return resolve(spec.compile(), sc, body)


def _step(scene, motors=None, seconds: float = 6.0, dx=(0.3, 0.0, 0.0)) -> np.ndarray:
    """Command every follower ``dx`` away from its start; the largest position error per step, m."""
    model = scene.model
    data = mujoco.MjData(model)
    tracker = make_tracker(scene, motors=motors)
    tracker.reset(data)
    mujoco.mj_forward(model, data)
    x = data.xpos[scene.follower_body] + dx
    zero = np.zeros_like(x)
    err = np.empty(round(seconds / model.opt.timestep))
    for k in range(len(err)):
        mujoco.mj_step1(model, data)
        tracker.update(data, x, zero, zero)
        mujoco.mj_step2(model, data)
        err[k] = np.linalg.norm(data.xpos[scene.follower_body] - x, axis=1).max()
    return err


def test_motor_model_reads_the_model_file(scene):
    motors = motor_model(scene)
    np.testing.assert_array_equal(motors.gain, 1.0)
    assert motors.tau == pytest.approx(0.02)
    np.testing.assert_array_equal(motors.ctrl_max, 0.18)
    edited = _edited("quadrotor", tau=0.05, gain=2.0)
    motors = motor_model(edited)
    assert motors.tau == pytest.approx(0.05) and np.all(motors.gain == 2.0)
    tracker = make_tracker(edited)
    assert tracker.accel_tau == pytest.approx(0.05)
    assert tracker.omega_att * 0.05 == pytest.approx(QuadrotorTracker.ATT_BANDWIDTH)
    assert tracker.f_max == pytest.approx(0.18)  # N: gain 2 times the halved range


@pytest.mark.parametrize("tau, gain", [(None, 2.0), (0.15, 1.0)], ids=["gain", "lag"])
def test_quadrotor_tracker_follows_an_edited_motor_model(tau, gain):
    """A 0.3 m position step on a model whose actuator gain (or motor lag) was edited: the tracker
    built from that model settles; the same law with the stock model's figures is off by 0.3 m
    (it commands twice the thrust it means) or goes unstable (gains tuned for 20 ms motors on
    150 ms ones)."""
    edited = _edited("quadrotor", tau=tau, gain=gain)
    err = _step(edited)
    assert err[-1] < 0.01 and err.max() < 0.5
    stock = motor_model(build_model(load_scene(PAPER_SCENE), "quadrotor"))
    assert _step(edited, motors=stock)[-1] > 0.25


def test_point_mass_tracker_divides_by_the_actuator_gain():
    edited = _edited("pointmass", gain=4.0)
    err = _step(edited, seconds=1.0, dx=(0.0, 0.0, 0.0))
    assert err.max() < 1e-6
    stock = motor_model(build_model(load_scene(PAPER_SCENE), "pointmass"))
    # Four times the force: the PD settles where 4 m (w^2 e + g) = m g, e = -3 g / (4 w^2).
    expected = 3 * 9.81 / (4 * 40.0**2)
    assert _step(edited, motors=stock, seconds=1.0, dx=(0.0, 0.0, 0.0))[-1] == pytest.approx(expected, rel=0.05)


def test_motor_model_refuses_what_the_trackers_cannot_invert():
    sc = load_scene(PAPER_SCENE)
    spec = build_spec(sc, "quadrotor")
    spec.actuators[1].dynprm[0] = 0.05  # one motor of follower 1 slower than the others
    with pytest.raises(InputError, match="f1/motor2.*dynprm.*differ"):
        motor_model(resolve(spec.compile(), sc, "quadrotor"))
    spec = build_spec(sc, "quadrotor")
    spec.actuators[4].gainprm[0] = 2.0  # follower 2's first motor unlike follower 1's
    with pytest.raises(InputError, match="f2/motor1.*gainprm.*differs"):
        motor_model(resolve(spec.compile(), sc, "quadrotor"))


@pytest.mark.parametrize("dx", [(0.3, 0.0, 0.0), (0.0, -0.3, 0.0), (0.2, 0.2, 0.1)], ids=["x", "y", "xyz"])
def test_position_step_settles(scene, dx):
    """A 0.3 m step needs the attitude loop: an x step pitches, a y step rolls the body.  The
    body reaches the target within 1 cm in 4 s, overshooting by less than 10 %; a flipped roll
    or pitch sign in the attitude error or the moment (which hover and yaw tests do not see)
    makes it diverge."""
    err = _step(scene, seconds=4.0, dx=dx)
    size = float(np.linalg.norm(dx))
    assert err[-1] < 0.01
    assert err.max() <= size + 1e-3  # it never moves away from the target ...
    settled = err[np.argmax(err < 0.02 * size):]
    assert settled.max() < 0.1 * size  # ... and once there stays close


def test_mixer_saturation_priority(scene):
    """Collective thrust first, then roll-pitch with its direction kept, then yaw.  A request whose
    roll-pitch part fits but whose yaw does not gets its roll-pitch moment exactly and a smaller
    yaw moment of the same sign; one whose roll-pitch part does not fit gets that moment scaled
    down along its own direction.  (Scaling all moments together, or clipping the motors, fails
    the first or the second.)"""
    tracker = QuadrotorTracker(scene)
    alloc = np.linalg.inv(tracker.mix)  # (f, Mx, My, Mz) from the four motor controls
    f = 2.0 * tracker.weight
    fits = np.array([f, 2.0e-3, -1.5e-3, 0.0])
    assert tracker.mix @ fits == pytest.approx(np.clip(tracker.mix @ fits, 0.0, tracker.ctrl_max))  # roll-pitch fits
    requests = np.array([fits + [0, 0, 0, 5e-3], [f, 2.0e-2, -1.5e-2, 1e-3]])
    u = tracker._desaturate(requests)
    assert u.min() >= 0.0 and u.max() <= tracker.ctrl_max + 1e-12
    got = u @ alloc.T
    np.testing.assert_allclose(got[:, 0], f, rtol=1e-9)  # collective thrust kept
    np.testing.assert_allclose(got[0, 1:3], requests[0, 1:3], rtol=1e-9)  # roll-pitch in full ...
    assert 0.0 < got[0, 3] < requests[0, 3]  # ... yaw cut, same sign
    scale = got[1, 1:3] / requests[1, 1:3]
    assert 0.0 < scale[0] < 1.0 and scale[0] == pytest.approx(scale[1], rel=1e-9)  # direction kept
    assert 0.0 <= got[1, 3] <= requests[1, 3]
    # (the compiled control law's desaturation is checked against this one in
    # test_compiled_control_law_matches_the_numpy_definition, which reaches saturation)


@pytest.mark.parametrize("floor", [True, False])
def test_a_body_turned_upside_down_rights_itself_on_the_thrust_floor(floor):
    """A quadrotor turned 150 degrees from the commanded thrust direction: F . R e_z is negative, so
    without a floor on the collective thrust every motor stops, the mixer has no room for a moment and
    the body falls like a stone; with the floor (a share of the weight) it turns back and holds."""
    sc = load_scene(PAPER_SCENE)
    scene = build_model(sc, "quadrotor")
    tracker = make_tracker(scene)
    if not floor:
        tracker._params[19] = 0.0  # the law as it was: thrust F . R e_z, cut at zero
    model, data = scene.model, mujoco.MjData(scene.model)
    N = scene.N
    start = np.array([[3.0 * i, 0.0, 3.0] for i in range(N)])
    for i in range(N):
        a = scene.qpos_adr[i]
        data.qpos[a:a + 3] = start[i]
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, np.array([1.0, 0.0, 0.0]), math.radians(150.0))
        data.qpos[a + 3:a + 7] = q
    zero = np.zeros((N, 3))
    lowest, upright = np.inf, None
    for k in range(1500):  # 1.5 s of hover commands at the start position
        mujoco.mj_step1(model, data)
        tracker.update(data, start, zero, zero)
        mujoco.mj_step2(model, data)
        lowest = min(lowest, data.xpos[scene.follower_body, 2].min())
        if k == 750:
            upright = data.xmat[scene.follower_body, 8].copy()
    if floor:
        assert lowest > 1.0 and (upright > 0.9).all()  # upright again within 0.75 s, having lost < 2 m
    else:
        assert data.xpos[scene.follower_body, 2].max() < 0.3  # fell to the floor
