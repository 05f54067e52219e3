"""The body certificate's pieces: the realisable set, the barrier rows, the exact QP, the delay
model's prediction, the backup, the bounds read from the models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from saar_mj.scenario import PAPER_SCENE, load_scene
from saar_mj.sim.certificate import BodyBounds, BodyCertificate, body_bounds
from saar_mj.sim.projection import _most_violated, _project, _qp_work
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import make_tracker


def _box(lo, hi, lag=0.0, dt=1e-3, floor_z=-100.0):
    """A box-shaped realisable set lo <= a <= hi (per axis), direction-dependent when off-centre."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    G = np.vstack([np.eye(3), -np.eye(3)])
    V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return BodyBounds(G=G, b=np.concatenate([hi, -lo]), V=V, lag=lag, dt=dt, floor_z=floor_z)


BOX = _box([-5.0, -6.0, -4.0], [7.0, 5.0, 9.0])


@pytest.fixture(scope="module")
def sc():
    return load_scene(PAPER_SCENE)


def _h(bounds, p, v, D):
    dp, dv = p[0] - p[1], v[0] - v[1]
    r = np.linalg.norm(dp)
    n = dp / r
    A = bounds.support(n) + bounds.support(-n)
    return math.sqrt(2 * A * (r - D)) + n @ dv


def test_pair_rows_are_the_barrier_condition():
    """The two rows the kernel builds for a pair, met with equality, make h' = -gamma h^3 along the
    double integrator (a finite difference of h with the direction-dependent A(n), whose rotation
    term the rows carry), and the shares are s_i(n) / A and s_j(-n) / A."""
    rng = np.random.default_rng(3)
    cert = BodyCertificate(BOX, 0.3, 2)
    checked = left_out = 0
    for _ in range(60):  # pairs near D, where rows bind
        p = np.array([[0.0, 0.0, 0.0], rng.normal(size=3)])
        p[1] *= (cert.D + rng.uniform(0.01, 0.3)) / np.linalg.norm(p[1])
        v = 0.5 * rng.normal(size=(2, 3))
        cert(p, v, np.full((2, 3), 1e3))  # nominal accelerations far outside U: every row that can bind is built
        if cert._j[0, 0] != 1 or cert._j[1, 0] != 0:  # a row left out holds over all of U (see the last test)
            left_out += 1
            continue
        G, b = cert._G[:, 0], cert._b[:, 0]
        n = (p[0] - p[1]) / np.linalg.norm(p[0] - p[1])
        np.testing.assert_allclose(G, [-n, n], atol=1e-12)
        si, sj = BOX.support(n), BOX.support(-n)
        assert b[0] / b[1] == pytest.approx(si / sj)
        acc = b[:, None] * G  # G . acc = b, each row with equality
        h = _h(BOX, p, v, cert.D)
        eps = 1e-7
        h1 = _h(BOX, p + eps * v + 0.5 * eps**2 * acc, v + eps * acc, cert.D)
        h_1 = _h(BOX, p - eps * v + 0.5 * eps**2 * acc, v - eps * acc, cert.D)
        vertex = lambda d: int(np.argmax(BOX.V @ d))  # noqa: E731
        if vertex(n) != vertex(n + 1e-5 * v[0]) or vertex(-n) != vertex(-n - 1e-5 * v[0]):
            continue  # on a switch of the support's vertex: no derivative
        assert (h1 - h_1) / (2 * eps) == pytest.approx(-cert.gamma * h**3, abs=1e-4 * (1 + abs(h) ** 3 + abs(b[0])))
        checked += 1
    assert checked > 30


def test_a_free_agent_inside_U_keeps_its_nominal_acceleration_exactly():
    cert = BodyCertificate(BOX, 0.3, 3)
    p = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0]])
    v = np.zeros((3, 3))
    a_nom = np.array([[1.0, 2.0, 3.0], [0.1, 0.2, 0.3], [-1.0, 0.0, 2.0]])
    out = cert(p, v, a_nom)
    assert not out.rows.any() and not out.backup and (out.code == 0).all()
    assert np.array_equal(out.acc, a_nom) and (out.override == 0).all()


def test_every_command_is_brought_into_U_whether_or_not_a_barrier_binds():
    """A nominal outside U is projected onto U (the nearest realisable command), code 1."""
    cert = BodyCertificate(BOX, 0.3, 2)
    p = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0]])
    out = cert(p, np.zeros((2, 3)), np.array([[30.0, -1.0, 2.0], [1.0, 1.0, -40.0]]))
    np.testing.assert_allclose(out.acc, [[7.0, -1.0, 2.0], [1.0, 1.0, -4.0]], atol=1e-9)
    assert out.code.tolist() == [1, 1] and out.rows.all() and not out.backup


def _unit_normals(rng, K):
    """K random unit row normals [K, 3]."""
    G = rng.normal(size=(K, 3))
    return G / np.linalg.norm(G, axis=1, keepdims=True)


def test_projection_is_exact():
    """_project against the characterisation of a projection onto a convex set: feasible, and
    (a0 - a) . (y - a) <= 0 for every feasible y (sampled)."""
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(300):
        K = rng.integers(1, 9)
        G = _unit_normals(rng, K)
        centre = rng.normal(size=3)
        b = G @ centre + rng.uniform(0.0, 1.0, size=K)  # centre is inside
        a0 = centre + 3 * rng.normal(size=3)
        out, again, work = np.empty(3), np.empty(3), _qp_work()
        assert _project(a0, G, b, K, out, work)
        for a in work:
            a.fill(-1 if a.dtype.kind == "i" else np.nan)  # what an earlier call left there does not count
        assert _project(a0, G, b, K, again, work) and np.array_equal(out, again)
        assert (G @ out <= b + 1e-8).all()
        y = centre + rng.normal(size=(2000, 3))
        y = y[(y @ G.T <= b).all(axis=1)]
        assert ((y - out) @ (a0 - out) <= 1e-8).all()
        checked += len(y)
    assert checked > 10000
    # an empty set is reported, not answered
    G = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    assert not _project(np.zeros(3), G, np.array([-1.0, -1.0]), 2, np.empty(3), _qp_work())


def test_taking_some_rows_first_gives_the_same_projection():
    """_project_first with any rows taken first gives _project's answer (up to rounding) and its verdict on an
    empty set, on polytopes of up to 40 rows; with the rows after the first few taken first it often reaches it
    by another path (answers not bit-identical), so the comparison is not of one computation with itself."""
    from saar_mj.sim.projection import _project_first

    rng = np.random.default_rng(3)
    other = 0
    for _ in range(400):
        K = int(rng.integers(2, 41))
        G = _unit_normals(rng, K)
        centre = rng.normal(size=3)
        b = G @ centre + rng.uniform(-0.3, 1.0, size=K)  # sometimes empty
        a0 = centre + 3 * rng.normal(size=3)
        want, out = np.empty(3), np.empty(3)
        ok = _project(a0, G, b, K, want, _qp_work())
        for first in (1, K // 2, K - 1):
            assert _project_first(a0, G, b, K, first, out, _qp_work()) == ok
            if ok:
                np.testing.assert_allclose(out, want, rtol=0, atol=1e-12)
                other += not np.array_equal(out, want)
    assert other > 20


def test_the_most_violated_row_is_the_one_a_scan_in_order_finds():
    """_most_violated keeps four running maxima; its row is the first of the most violated ones, as one scan
    in order finds it, with rows repeated (equal violations), rows within their tolerance and none violated."""
    from saar_mj.sim.projection import _tol

    rng = np.random.default_rng(5)
    found = 0
    for _ in range(2000):
        K = int(rng.integers(1, 41))
        G = _unit_normals(rng, K)
        b = rng.uniform(-1.0, 3.0, size=K)
        into, reps = rng.integers(0, K, size=K // 2), rng.integers(0, K, size=K // 2)
        G[into], b[into] = G[reps], b[reps]  # rows repeated: equal violations
        x = rng.normal(size=3) * rng.choice([0.0, 1.0, 3.0])
        p, worst = -1, 0.0
        for k in range(K):
            e = G[k, 0] * x[0] + G[k, 1] * x[1] + G[k, 2] * x[2] - b[k]
            if e > _tol.py_func(b[k]) and e > worst:
                worst, p = e, k
        assert _most_violated(G, b, K, x) == p
        found += p >= 0
    assert 500 < found < 2000  # both outcomes met


@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_U_comes_from_the_model_and_is_realised_uncut(sc, body):
    """U lies inside what the tracker realises uncut, and its supports along the axes are the
    tracker's own limits (the thrust cap, the minimum lift, the tilt at the cap)."""
    scene = build_model(sc, body)
    tracker = make_tracker(scene)
    b = body_bounds(tracker, sc.physics.control_period)
    m, g = tracker.mass, tracker.gravity
    rng = np.random.default_rng(1)
    scale = 2 * b.a_max
    pts = rng.uniform(-scale, scale, size=(200000, 3))
    inside = np.vstack([pts[b.contains(pts)], b.V])
    assert len(inside) > 1000
    F = m * inside
    F[:, 2] += m * g
    if body == "pointmass":
        fa = tracker.f_max / m
        assert (np.abs(F) <= tracker.f_max * (1 + 1e-12)).all() and b.lag == 0.0
        assert b.support([1, 0, 0]) == pytest.approx(fa) and b.support([0, 0, 1]) == pytest.approx(fa - g)
        assert b.support([0, 0, -1]) == pytest.approx(fa + g)
        return
    limited = F.copy()
    tracker._limit_force(limited)
    np.testing.assert_array_equal(limited, F)  # nothing in U is cut
    c, lift, tilt = tracker.thrust_cap / m, tracker._lift_min / m, tracker.TILT_MAX
    assert b.support([1, 0, 0]) == pytest.approx(c * math.sin(tilt))
    assert b.support([0, 0, 1]) == pytest.approx(c - g) and b.support([0, 0, -1]) == pytest.approx(g - lift)
    assert tracker.motors.tau == pytest.approx(0.02)
    assert b.lag == pytest.approx(round(2 * 0.9 / 12 / sc.physics.control_period) * sc.physics.control_period)
    # just outside the tilt cone along x (at hover's vertical thrust) the tracker cuts
    out = np.array([[1.01 * g * math.tan(tilt), 0.0, m * g]]) * [[m, 1, 1]]
    cut = out.copy()
    tracker._limit_force(cut)
    assert cut[0, 0] < out[0, 0] and not b.contains(out[:, :] / [[m, 1, m]] - [[0, 0, g]]).any()


def test_distance_terms():
    b = _box([-5.0, -5.0, -5.0], [5.0, 5.0, 5.0], lag=0.15)
    b = BodyBounds(G=b.G, b=b.b, V=b.V, lag=0.15, dt=1e-3, lag_error=0.05)
    a_max = 5 * math.sqrt(3)
    assert b.distance(0.3) == pytest.approx(0.3 + 4 * a_max * 1e-6 / 2 + 2 * 0.05)
    assert b.floor_distance(0.3) == pytest.approx(0.15 + (5 + a_max) * 1e-6 / 2 + 0.05)


def test_the_prediction_is_the_delay_model_with_the_pending_commands():
    """Commands realised M periods after they were issued: after feeding the certificate a
    sequence of commands, its prediction of the state one lag ahead is the exact double
    integrator of the pending ones."""
    M, dt = 5, 0.01
    b = _box([-50.0] * 3, [50.0] * 3, lag=M * dt, dt=dt)
    cert = BodyCertificate(b, 0.3, 1)
    cert.reset(np.zeros((1, 3)))
    rng = np.random.default_rng(2)
    issued = [rng.uniform(-3, 3, size=(1, 3)) for _ in range(8)]
    far = np.array([[0.0, 0.0, 50.0]])
    for c in issued:
        out = cert(far, np.zeros((1, 3)), c)
        np.testing.assert_array_equal(out.acc, c)
    p0, v0 = np.array([[1.0, 2.0, 3.0]]), np.array([[0.5, -0.2, 0.1]])
    pred_p, pred_v = cert.predict(p0, v0)
    p, v = p0.copy(), v0.copy()
    for c in issued[-M:]:  # oldest pending first, each held for one period
        p += v * dt + 0.5 * c * dt**2
        v += c * dt
    np.testing.assert_allclose(pred_p, p, atol=1e-12)
    np.testing.assert_allclose(pred_v, v, atol=1e-12)
    cert(p0, v0, issued[0])  # the kernel predicts the same
    np.testing.assert_allclose(cert._p, p, atol=1e-12)


def _held_command_run(sc, tilt_deg: float, rates, c, lag_steps=None):
    """Quadrotors of the paper scene's model started tilted, turning and with unequal motor states, then
    driven by their tracker holding the command c [3] for one lag: (their attitude state at the start,
    their positions and velocities at the start and one lag later)."""
    import mujoco

    scene = build_model(sc, "quadrotor")
    tracker = make_tracker(scene)
    model, data = scene.model, mujoco.MjData(scene.model)
    N, dt = scene.N, sc.physics.control_period
    for i in range(N):
        a = scene.qpos_adr[i]
        data.qpos[a:a + 3] = [3.0 * i, 0.0, 5.0]
        axis = np.array([math.cos(i), math.sin(i), 0.0])
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, axis, math.radians(tilt_deg))
        data.qpos[a + 3:a + 7] = q
        data.qvel[scene.qvel_adr[i]:scene.qvel_adr[i] + 6] = [0.5, -0.3, 0.2, *rates]
    data.act[model.actuator_actadr[scene.actuators]] = np.linspace(0.03, 0.12, 4 * N).reshape(N, 4)
    acc = np.tile(c, (N, 1))
    mujoco.mj_forward(model, data)
    steps = lag_steps or int(round(body_bounds(tracker, dt).lag / dt))
    start = None
    for k in range(steps):
        mujoco.mj_step1(model, data)
        tracker.command(data, data.xpos[scene.follower_body], np.zeros((N, 3)), np.zeros((N, 3)))
        if k == 0:
            R, qv, act = (x.copy() for x in tracker.attitude(data))
            start = (tracker.pos.copy(), tracker.vel.copy())
        tracker.apply(data, acc, np.ones(N, dtype=bool))
        mujoco.mj_step2(model, data)
    mujoco.mj_forward(model, data)
    return tracker, (R, qv, act), start, (data.xpos[scene.follower_body].copy(), data.qvel[scene.qvel_adr[:, None] + np.arange(3)].copy())


@pytest.mark.parametrize("tilt_deg, rates", [(25.0, (2.0, -1.0, 0.5)), (50.0, (-4.0, 3.0, 0.0))])
def test_the_quadrotor_prediction_is_its_attitude_loop_run_ahead(sc, tilt_deg, rates):
    """From a tilted, turning body with unequal motors, holding a command for one lag: the prediction
    from the attitude loop's state lands within a few millimetres of where MuJoCo takes the bodies; the
    delay model (no attitude state, the buffer of issued commands) misses by decimetres."""
    from dataclasses import replace

    c = np.array([4.0, -3.0, 1.0])
    tracker, attitude, (p0, v0), (p1, v1) = _held_command_run(sc, tilt_deg, rates, c)
    bounds = body_bounds(tracker, sc.physics.control_period)
    N = len(p0)
    cert = BodyCertificate(bounds, sc.d_s, N)
    cert.reset(np.tile(c, (N, 1)))
    cert(p0, v0, np.tile(c, (N, 1)), attitude)
    miss = np.linalg.norm(cert._p - p1, axis=1).max()
    # measured 1.2 to 1.4 mm and 16 to 19 mm/s; the first-order prediction of 6 substeps missed by 3.2 to 3.4 mm
    # and 30 to 64 mm/s
    assert miss < 0.0025 and np.abs(cert._v - v1).max() < 0.03
    delay = BodyCertificate(replace(bounds, plant=None), sc.d_s, N)
    delay.reset(np.tile(c, (N, 1)))
    delay(p0, v0, np.tile(c, (N, 1)))
    assert np.linalg.norm(delay._p - p1, axis=1).max() > 10 * max(miss, 1e-3)


@pytest.mark.parametrize("angle", [1e-6, 0.01, 0.1, 0.2499, 0.2501, 0.6])
def test_the_prediction_rotates_by_rodrigues_formula_on_both_sides_of_the_series(angle):
    """_rotate's coefficients by their series below SERIES and by sine and cosine above it give the same
    exponential of the rotation vector (to rounding), composed onto the attitude it starts from."""
    from saar_mj.sim.certificate import SERIES, _rotate

    assert (angle * angle < SERIES) == (angle < 0.25)
    rng = np.random.default_rng(3)
    x = rng.normal(size=3)
    x *= angle / np.linalg.norm(x)
    n = x / angle
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    E = np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K
    Rs, Rn = np.linalg.qr(rng.normal(size=(3, 3)))[0], np.zeros((3, 3))
    _rotate(Rs, Rn, *x)
    np.testing.assert_allclose(Rn, Rs @ E, rtol=0, atol=4e-16)
    np.testing.assert_allclose(Rn.T @ Rn, np.eye(3), rtol=0, atol=1e-15)


def test_inside_D_or_squeezed_the_agents_brake_inside_U_and_it_is_counted():
    cert = BodyCertificate(BOX, 0.3, 3)
    # a pair inside D: each stops and parts along the separating normal, as hard as U allows
    p = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [9.0, 9.0, 0.0]])
    v = np.array([[1.0, 0.0, 0.0], [-0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = cert(p, v, np.zeros((3, 3)))
    assert out.backup and out.rows.tolist() == [True, True, False] and out.code.tolist() == [3, 3, 0]
    assert cert.start_outside == 1  # that pair started outside the safe set, and it is reported
    np.testing.assert_allclose(out.acc[:2], [[-5.0, 0.0, 0.0], [7.0, 0.0, 0.0]])  # U's extent along -x and +x
    # the middle one of three on a line, squeezed from both sides faster than it can dodge
    p = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    out = cert(p, v, np.zeros((3, 3)))
    assert out.backup and out.rows.all()
    np.testing.assert_allclose(out.acc[[0, 2], 0], [-5.0, 7.0])  # the outer ones brake their closing speed
    assert BOX.contains(out.acc).all()


@pytest.mark.parametrize("body", ["pointmass"])
def test_beyond_the_pair_radius_every_row_is_redundant(sc, body):
    """The pair radius is sound for the plain barrier's rows as they are built (point masses; the slewed
    barrier of quadrotors forms every pair): with no screening at all, a pair placed just beyond its own
    radius (for its closing speed; the swarm's radius is larger) forms no row that can bind (every
    right-hand side at least max ||V_U||), while a pair just outside D does form rows, so the check can fail."""
    from saar_mj.sim.certificate import _pair_radius, _pair_rows, _screen_bounds

    tracker = make_tracker(build_model(sc, body))
    bounds = body_bounds(tracker, sc.physics.control_period)
    N = sc.N
    cert = BodyCertificate(bounds, sc.d_s, N)
    predicted = cert.plant is not None
    rng = np.random.default_rng(5)
    radii, formed_near = [], 0
    for _ in range(60):
        v = rng.uniform(-4.0, 4.0, size=(N, 3))
        weights = rng.dirichlet(np.ones(len(bounds.V)), size=N)
        last = weights @ bounds.V  # commands inside U
        ahold = rng.uniform(-15.0, 15.0, size=(N, 3))
        a_nom = weights[::-1] @ bounds.V
        w = _screen_bounds(v)
        R = _pair_radius(np.linalg.norm(v[0] - v[1]), cert._prm, np.inf)  # the pair's own radius
        R_all = _pair_radius(w, cert._prm, np.inf)
        assert cert.D < R <= R_all < np.inf
        # not searched where no pair can be beyond it (the bound fails at the swarm's extent), searched otherwise
        assert _pair_radius(w, cert._prm, cert.D + (R_all - cert.D) / 1.5) == np.inf
        assert _pair_radius(w, cert._prm, 2 * R_all) == R_all
        radii.append(R)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        for r, near in ((R * (1 + 1e-6), False), (cert.D + 0.02, True)):
            p = np.array([[0.0, 0.0, 0.0], r * n] + [[1e4 * (k + 1), 0.0, 0.0] for k in range(N - 2)])
            nrow = np.zeros(N, dtype=np.int64)
            flags, push, counts = np.zeros((2, N), dtype=bool), np.zeros((N, 3)), np.zeros(2, dtype=np.int64)
            _pair_rows(p, v, a_nom, cert.UV, cert._prm, last, ahold, predicted, np.inf, np.ones((N, len(bounds.V))),
                       np.tile(np.eye(3), (N, 1, 1)), cert._G, cert._b, cert._j, nrow, flags[0], flags[1], push, counts,
                       0, N - 1, *_block_scratch())
            if near:
                formed_near += nrow[:2].sum() > 0
            else:
                assert nrow.sum() == 0
    assert formed_near >= 20
    print(f"{body}: pair radius {min(radii):.2f} to {max(radii):.2f} m")


def _block_scratch(block=None):
    """The pair rows' scratch S and K for blocks of ``block`` pairs (default: the kernel's)."""
    from saar_mj.sim.certificate import _BLOCK, _FIELDS, _KEEP

    block = block or _BLOCK
    return np.empty((_FIELDS, block)), np.zeros((_KEEP + 2, block), dtype=np.int64)


def _pair_rows_per_pair(p, v, a_nom, UV, prm, last, ahold, predicted, R, Tv, frame, K):
    """The rows of every pair as the formulas of the module docstring, one pair after another in plain Python
    (the kernel's own operations in its order, so its numbers are these bit for bit; the slewed barrier's
    closing distance from ``_ramp_stop``'s Python form, tested on its own), a row left out where it holds over U
    or, with a lag, over the slew box along the columns of ``frame``; returns (G, b, J, nrow, bad, brake, push,
    counts)."""
    from saar_mj.sim.certificate import _ramp_stop

    N = len(p)
    G, b, J = np.zeros((N, K, 3)), np.zeros((N, K)), np.zeros((N, K), dtype=np.int64)
    nrow, bad, brake = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)
    push, counts = np.zeros((N, 3)), np.zeros(2, dtype=np.int64)
    D, gamma, dt, s_max, Y, Yv = prm[1], prm[3], prm[4], prm[7], prm[10:13], prm[13:16]

    def add(i, g, rhs, j):
        G[i, nrow[i]], b[i, nrow[i]], J[i, nrow[i]] = g, rhs, j
        nrow[i] += 1

    def binds(i, g, rhs):  # below s_max, and with a lag below the row's largest value over the slew box
        if rhs >= s_max:
            return False
        if prm[5] == 0:
            return True
        top = g[0] * last[i, 0] + g[1] * last[i, 1] + g[2] * last[i, 2]
        for k in range(3):
            top += prm[16 + k] * abs(g[0] * frame[i, 0, k] + g[1] * frame[i, 1, k] + g[2] * frame[i, 2, k])
        return rhs < top

    for i in range(N):
        for j in range(i + 1, N):
            d = [p[i, ax] - p[j, ax] for ax in range(3)]
            r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            if r2 >= R * R:
                continue
            r = math.sqrt(r2)
            if r <= D:
                counts[0] += 1
                brake[i] = brake[j] = True
                if r > 0:
                    push[i] += [x / r for x in d]
                    push[j] -= [x / r for x in d]
                continue
            w = [v[i, ax] - v[j, ax] for ax in range(3)]
            ir = 1.0 / r
            n = [x * ir for x in d]
            nv = n[0] * w[0] + n[1] * w[1] + n[2] * w[2]
            s = [UV[k, 0] * n[0] + UV[k, 1] * n[1] + UV[k, 2] * n[2] for k in range(len(UV))]
            ki, kj = int(np.argmax(s)), int(np.argmin(s))  # the first vertex of the largest, of the smallest
            si, sj = s[ki], -s[kj]
            A = si + sj
            root = math.sqrt(2 * A * (r - D))
            h = root + nv
            t = [(w[ax] - nv * n[ax]) / r for ax in range(3)]
            e = [UV[ki, ax] - UV[kj, ax] for ax in range(3)]
            c = (gamma * (h * (h * h)) + (w[0] * w[0] + w[1] * w[1] + w[2] * w[2] - nv * nv) / r + A * nv / root
                 + (e[0] * t[0] + e[1] * t[1] + e[2] * t[2]) * root / (2 * A))
            q, bi, bj = n, si / A * c, sj / A * c
            if predicted:  # the slewed barrier
                cr = [last[i, ax] - last[j, ax] for ax in range(3)]
                a0 = n[0] * cr[0] + n[1] * cr[1] + n[2] * cr[2]
                hs, ts, ha = _ramp_stop.py_func(r - D, nv, a0, A, max(Tv[i, ki], Tv[j, kj]))
                h = hs  # the barrier that is counted
                en = n[0] * (ahold[i, 0] - ahold[j, 0]) + n[1] * (ahold[i, 1] - ahold[j, 1]) + n[2] * (
                    ahold[i, 2] - ahold[j, 2])
                pp = [w[ax] - nv * n[ax] for ax in range(3)]
                kk = [cr[ax] - a0 * n[ax] for ax in range(3)]
                flow = (nv + ts * (en + (pp[0] * w[0] + pp[1] * w[1] + pp[2] * w[2]) * ir)
                        + ha * (pp[0] * cr[0] + pp[1] * cr[1] + pp[2] * cr[2]) * ir)
                B = dt * (flow + hs * (1.0 / prm[0]))
                q = [ha * n[ax] + Y[ax] * (n[ax] + (ts * pp[ax] + ha * kk[ax]) * ir) + ts * Yv[ax] * n[ax]
                     for ax in range(3)]
                iq, iA = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), 1.0 / A
                bi = (si * iA * B - (q[0] * last[i, 0] + q[1] * last[i, 1] + q[2] * last[i, 2])) * iq
                bj = (sj * iA * B + (q[0] * last[j, 0] + q[1] * last[j, 1] + q[2] * last[j, 2])) * iq
                q = [x * iq for x in q]
            counts[0] += h < 0
            qa = [q[0] * a_nom[k, 0] + q[1] * a_nom[k, 1] + q[2] * a_nom[k, 2] for k in (i, j)]
            if binds(i, [-x for x in q], bi):
                add(i, [-x for x in q], bi, j)
                bad[i] |= -qa[0] > bi
            if binds(j, q, bj):
                add(j, q, bj, i)
                bad[j] |= qa[1] > bj
    return G, b, J, nrow, bad, brake, push, counts


@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_the_rows_formed_in_blocks_are_those_of_each_pair_bit_for_bit(sc, body):
    """The kernel forms the pairs' rows in blocks of pairs, step by step over arrays; its rows (each agent's in
    the pairs' order), flags, pushes and counts equal those of the formulas applied pair by pair, bit for bit,
    for swarms of more than one block (of the kernel's size, and of 7 pairs, so that blocks end inside an
    agent's run of pairs), with pairs near D, inside D, on top of each other and beyond the pair radius."""
    from saar_mj.sim.certificate import _BLOCK, _pair_rows

    tracker = make_tracker(build_model(sc, body))
    bounds = body_bounds(tracker, sc.physics.control_period)
    N = 24  # 276 pairs: three blocks
    assert N * (N - 1) // 2 > 2 * _BLOCK
    cert = BodyCertificate(bounds, sc.d_s, sc.N)  # its U, D and the prediction's gains
    K = N + 7 + len(bounds.b)
    predicted = cert.plant is not None
    rng = np.random.default_rng(11)
    kept = inside = 0
    for scale, R in ((0.6, np.inf), (1.5, np.inf), (3.0, 2.0)):
        p = rng.uniform(-scale, scale, size=(N, 3))
        p[1] = p[0]  # a pair on top of each other
        v = rng.uniform(-3.0, 3.0, size=(N, 3))
        weights = rng.dirichlet(np.ones(len(bounds.V)), size=N)
        last, a_nom = weights @ bounds.V, weights[::-1] @ bounds.V
        ahold = rng.uniform(-15.0, 15.0, size=(N, 3))
        Tv = rng.uniform(2e-3, 0.3, size=(N, len(bounds.V)))  # ramp times per agent and vertex
        frame = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(N)])  # the slew boxes' axes
        want = _pair_rows_per_pair(p, v, a_nom, cert.UV, cert._prm, last, ahold, predicted, R, Tv, frame, K)
        for block in (None, 7):
            G, b, J = np.zeros((N, K, 3)), np.zeros((N, K)), np.zeros((N, K), dtype=np.int64)
            nrow, flags = np.zeros(N, dtype=np.int64), np.zeros((2, N), dtype=bool)
            push, counts = np.zeros((N, 3)), np.zeros(2, dtype=np.int64)
            _pair_rows(p, v, a_nom, cert.UV, cert._prm, last, ahold, predicted, R, Tv, frame, G, b, J, nrow, flags[0],
                       flags[1], push, counts, 0, N - 1,
                       *_block_scratch(block))
            for name, x, y in zip(("G", "b", "J", "nrow", "bad", "brake", "push", "counts"), want,
                                  (G, b, J, nrow, flags[0], flags[1], push, counts)):
                assert np.array_equal(x, y), (name, block)
        kept += int(nrow.sum())
        inside += int(flags[1].sum())
    print(f"{body}: {kept} rows kept, {inside} agents inside D")
    assert kept >= 5 and inside >= 2  # rows were formed and pairs inside D met


def test_the_quadrotors_supports_from_U_s_structure_are_those_of_the_full_scan(sc):
    """The supports s(n) and s(-n) of a block of pairs, taken for the quadrotor's U from the azimuth's sector
    (three vertices each), equal the largest values of a scan of every vertex to 1e-12, and the vertices given
    attain them, on random directions, on the sectors' bounds, on the rings' vertices and along the axes; a
    direction put in the wrong sector would miss by at least the gap between neighbouring vertices."""
    from saar_mj.sim.certificate import _BLOCK, _FIELDS, _N0, _SI, _SJ, SIDES, _supports

    V = body_bounds(make_tracker(build_model(sc, "quadrotor")), sc.physics.control_period).V
    assert len(V) == 2 * SIDES + 1
    rng = np.random.default_rng(13)
    n = [rng.normal(size=(4 * _BLOCK, 3))]
    for phi in np.pi * np.arange(4 * SIDES) / (2 * SIDES):  # the vertices' azimuths and the sectors' bounds
        n.append(np.c_[np.cos(phi) * np.array([1.0, 0.8, 0.1]), np.sin(phi) * np.array([1.0, 0.8, 0.1]), [0.0, 0.6, 1.0]])
    n.append(np.vstack([np.eye(3), -np.eye(3)]))
    n = np.vstack(n)
    n /= np.linalg.norm(n, axis=1)[:, None]
    s = n @ V.T
    worst = 0.0
    for start in range(0, len(n), _BLOCK):
        m = min(_BLOCK, len(n) - start)
        S, K = np.zeros((_FIELDS, _BLOCK)), np.zeros((4, _BLOCK), dtype=np.int64)
        S[_N0:_N0 + 3, :m] = n[start:start + m].T
        _supports(V, S, K, m)
        block = s[start:start + m]
        for got, want, k, sign in ((S[_SI, :m], block.max(axis=1), K[2, :m], 1), (S[_SJ, :m], -block.min(axis=1), K[3, :m], -1)):
            worst = max(worst, np.abs(got - want).max(), np.abs(sign * block[np.arange(m), k] - want).max())
    assert worst <= 1e-12, worst


def test_the_safe_start_lets_every_body_brake_to_rest_apart():
    """physics.start = "safe": at the factor each body coasts one lag and brakes at alpha within half the gap
    to its nearest neighbour (exactly, for the body that sets it), bodies closer than D get 0, and a slow
    swarm keeps its velocity (factor 1)."""
    from saar_mj.sim.physics import safe_start_factor

    b = _box([-5.0, -5.0, -5.0], [5.0, 5.0, 5.0], lag=0.15)
    D = b.distance(0.3)
    x = np.array([[0.0, 0.0, 10.0], [2.0, 0.0, 10.0], [10.0, 0.0, 10.0]])
    v = np.array([[8.0, 0.0, 0.0], [-8.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    lam = safe_start_factor(b, 0.3, x, v)
    s = lam * 8.0
    assert 0 < lam < 1 and s * b.lag + s**2 / (2 * b.alpha) == pytest.approx((2.0 - D) / 2)
    assert safe_start_factor(b, 0.3, x, 0.01 * v) == 1.0
    assert safe_start_factor(b, 0.3, x[[0, 0, 2]] + [[0, 0, 0], [0.5 * D, 0, 0], [0, 0, 0]], v) == 0.0


def test_the_slewed_barrier_is_the_closing_distance_of_the_ramp():
    """_ramp_stop: h_s = x - X* with X* the largest closing distance of a pair whose separating acceleration
    ramps linearly from a0 to A over T and is held there (checked against a fine simulation of that motion,
    both where it stops inside the ramp and after it), and its derivatives are t* (in the normal speed) and
    h_a (in a0), checked by differences; a pair at rest with a0 >= 0 keeps its whole gap."""
    from saar_mj.sim.certificate import _ramp_stop

    def simulated(x, nv, a0, A, T, dt=2e-5):
        r = t = closest = 0.0
        v = nv
        while t < 10.0:
            a = a0 + (A - a0) * min(t / T, 1.0)
            r, v, t = r + v * dt + 0.5 * a * dt * dt, v + a * dt, t + dt
            closest = max(closest, -r)
            if v > 0 and t > T:
                break
        return x - closest

    rng = np.random.default_rng(3)
    inside = after = 0
    for _ in range(200):
        A = rng.uniform(10.0, 42.0)
        nv, a0, T = rng.uniform(-15.0, 4.0), rng.uniform(-A, A), rng.uniform(0.01, 0.3)
        h, ts, ha = _ramp_stop(1.0, nv, a0, A, T)
        assert h == pytest.approx(simulated(1.0, nv, a0, A, T), abs=1e-3)
        e = 1e-6
        dn = (_ramp_stop(1.0, nv + e, a0, A, T)[0] - _ramp_stop(1.0, nv - e, a0, A, T)[0]) / (2 * e)
        da = (_ramp_stop(1.0, nv, a0 + e, A, T)[0] - _ramp_stop(1.0, nv, a0 - e, A, T)[0]) / (2 * e)
        assert dn == pytest.approx(ts, abs=1e-5) and da == pytest.approx(ha, abs=1e-5) and ha >= 0
        inside += 0 < ts <= T
        after += ts > T
    assert inside >= 20 and after >= 20
    assert _ramp_stop(0.5, 0.0, 0.0, 20.0, 0.1) == (0.5, 0.0, 0.0)
    # the ramp costs distance: the same closing pair with the brake at once (T -> 0) keeps more of its gap
    assert _ramp_stop(1.0, -5.0, 0.0, 20.0, 0.15)[0] < _ramp_stop(1.0, -5.0, 0.0, 20.0, 1e-6)[0] - 0.3


def test_the_block_ramp_stops_are_ramp_stop_bit_for_bit():
    """_ramp_stops, the slewed barrier of a block of pairs without branches, gives _ramp_stop's (h_s, t*, h_a) of
    each pair bit for bit (compiled and in plain Python), in every one of its cases: closing at the ramp's end,
    stopping within it, never closing (a0 at or above A: kap = 0; no real root), a closing distance that
    is not positive, and a ramp too flat to count (kap <= 1e-12)."""
    from saar_mj.sim.certificate import _A, _A0, _FIELDS, _HA, _NV, _R, _RAMP, _TS, _H, _ramp_stop, _ramp_stops

    rng = np.random.default_rng(5)
    D, m = 0.47, 700
    S = np.full((_FIELDS, m + 9), np.nan)  # columns past m untouched
    A = rng.uniform(10.0, 42.0, m)
    cols = {_R: D + rng.uniform(1e-4, 3.0, m), _NV: rng.uniform(-15.0, 6.0, m), _A: A,
            _A0: rng.uniform(-1.2, 1.2, m) * A, _RAMP: rng.uniform(2e-3, 0.3, m)}
    cols[_A0][:40] = A[:40]  # kap = 0, a0 > 0
    cols[_NV][60:80] = 0.0  # at rest along n
    cols[_A0][80:100] = A[80:100] * (1 - 1e-16)  # a ramp too flat to count
    cols[_RAMP][80:100] = 0.3  # (A - a0) / T below 1e-12
    for k, x in cols.items():
        S[k, :m] = x
    _ramp_stops(D, S, m)
    assert np.isnan(S[[_H, _TS, _HA], m:]).all()
    cases = set()
    for t in range(m):
        args = (S[_R, t] - D, S[_NV, t], S[_A0, t], S[_A, t], S[_RAMP, t])
        want = _ramp_stop(*args)
        assert want == _ramp_stop.py_func(*args)
        got = (S[_H, t], S[_TS, t], S[_HA, t])
        assert got == want, (t, args, got, want)
        cases.add("kept" if want[1] > 0 else "whole gap")
        cases.add("after the ramp" if want[1] > args[4] else "within the ramp" if want[1] > 0 else "open")
    assert cases == {"kept", "whole gap", "after the ramp", "within the ramp", "open"}


def test_every_answer_keeps_the_slew_box_in_the_qps_and_the_backup(sc):
    """Quadrotors: every command the certificate returns lies within sigma_k of the last one along each axis
    b_k of the body's attitude, in the barrier QPs, the projections into U and the backup alike, while the
    nominal commands jump by far more (so the check can fail); the box's sigma is U's extent per lag."""
    tracker = make_tracker(build_model(sc, "quadrotor"))
    bounds = body_bounds(tracker, sc.physics.control_period)
    np.testing.assert_allclose(bounds.slew * bounds.steps, bounds.V.max(axis=0) - bounds.V.min(axis=0))
    N = sc.N  # the scene's bodies (the prediction reads their motors)
    cert = BodyCertificate(bounds, sc.d_s, N)
    rng = np.random.default_rng(8)
    p = np.array([[0.0, 0.0, 3.0], [0.5, 0.0, 3.0], [0.25, 0.4, 3.0], [6.0, 6.0, 0.4]])  # a squeeze, a low body
    v = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, -2.0]])
    last, codes, jumps = np.zeros((N, 3)), set(), 0.0
    for k in range(300):
        R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(N)]) if k % 50 == 0 else R
        R *= np.sign(np.linalg.det(R))[:, None, None]  # proper rotations
        a_nom = rng.uniform(-30.0, 30.0, size=(N, 3))
        out = cert(p, v, a_nom, (R, np.zeros((N, 6)), np.zeros(int(cert.plant.act.max()) + 1)))
        change = np.einsum("nij,ni->nj", R, out.acc - last)  # along the body axes (R's columns)
        assert (np.abs(change) <= bounds.slew + 1e-9).all()
        jumps = max(jumps, float(np.abs(np.einsum("nij,ni->nj", R, a_nom - last)).max()))
        codes |= set(out.code.tolist())
        last = out.acc.copy()
        p, v = p + 1e-3 * v, v + 1e-3 * out.acc
    assert {1, 2, 3} <= codes  # projected, barrier QPs and backups all met
    assert jumps > 100 * bounds.slew.max()


def _swarm_certificate(sc, body, N):
    """A certificate for N bodies of the scene's type (quadrotors: the scene's attitude plant, its motor states
    laid out N times over)."""
    from dataclasses import replace

    bounds = body_bounds(make_tracker(build_model(sc, body)), sc.physics.control_period)
    if bounds.plant is not None:
        bounds = replace(bounds, plant=replace(bounds.plant, act=np.arange(4 * N, dtype=np.int64).reshape(N, 4)))
    return BodyCertificate(bounds, sc.d_s, N)


def _twin(cert, p, v, a_nom):
    """From one state: the certificate's answer with every pair formed and every row kept, then (the state
    restored) with its screens, each as (acc, rows, backup, pairs and floors with h < 0); the predicted state and
    the last commands of the call."""
    from saar_mj.sim.certificate import EVERY_ROW

    saved = [x.copy() for x in cert.buffers]
    last = cert.pending[(cert._head[0] + cert.M - 1) % cert.M].copy() if cert.M else None
    frame = cert.trimmed()[0] if cert.plant is not None else None
    cert._prm[EVERY_ROW] = 1.0
    out = cert(p, v, a_nom)
    every = out.acc.copy(), out.rows.copy(), out.backup, int(cert._counts[0])
    for x, y in zip(cert.buffers, saved):
        x[:] = y
    out = cert(p, v, a_nom)
    return every, (out.acc, out.rows, out.backup, int(cert._counts[0])), (cert._p.copy(), cert._v.copy(), last, frame)


def _states(cert, rng, N):
    """Swarms of N bodies: random ones sparse and slow (the radius screens pairs out), dense and fast (the box
    leaves rows out), and the states of a run of the certificate on double integrators drawn to one point."""
    V = cert.bounds.V
    for spread, speed in ((60.0, 0.3), (40.0, 1.0), (6.0, 4.0), (3.0, 8.0)):
        p = rng.uniform(0.0, spread, size=(N, 3)) + [0.0, 0.0, 5.0]
        v = rng.uniform(-speed, speed, size=(N, 3))
        cert.reset(0.5 * rng.dirichlet(np.ones(len(V)), size=N) @ V)  # last commands inside U
        yield p, v, rng.dirichlet(np.ones(len(V)), size=N) @ V * 1.5  # nominal commands partly outside U
    g = np.arange(N)
    p = 1.5 * np.c_[g % 4, (g // 4) % 4, g // 16] + [0.0, 0.0, 5.0]
    v = np.zeros((N, 3))
    cert.reset()
    centre = p.mean(axis=0)
    for k in range(400):
        a_nom = 8.0 * (centre - p) - 1.0 * v
        yield p, v, a_nom
        p, v = p + 1e-3 * v + 0.5e-6 * cert._acc, v + 1e-3 * cert._acc


@pytest.mark.parametrize("body, N", [("quadrotor", 30), ("quadrotor", 100), ("pointmass", 30)])
def test_the_screens_leave_every_answer_as_with_every_pair_and_row(sc, body, N):
    """The pair radius and the rows left out (over U, and over the slew box) change no answer: from the same
    state, the certificate that forms every pair and keeps every row gives the same accelerations (up to the
    QP's rounding), the same agents changed, the same backup and the same count of h < 0, on random swarms and
    along a run; and the radius screened pairs out and the box rows (so the comparison is not empty)."""
    from saar_mj.sim.certificate import _extent, _pair_radius, _screen_bounds, _slewed_radius

    cert = _swarm_certificate(sc, body, N)
    rng = np.random.default_rng(12)
    screened = compared = 0
    for k, (p, v, a_nom) in enumerate(_states(cert, rng, N)):
        if k >= 4 and k % 20:
            cert(p, v, a_nom)  # the run goes on; every 20th of its states is compared
            continue
        every, screens, (ph, vh, last, frame) = _twin(cert, p, v, a_nom)
        np.testing.assert_allclose(screens[0], every[0], rtol=0, atol=1e-9)
        assert np.array_equal(screens[1], every[1]) and screens[2:] == every[2:]
        compared += 1
        if cert.plant is None:
            R = _pair_radius(_screen_bounds(vh), cert._prm, _extent(ph))
        else:
            from saar_mj.sim.certificate import _ramp_times

            Tv = np.ones((N, len(cert.UV)))
            _ramp_times(cert.UV, cert._prm, last, frame, Tv)
            R = _slewed_radius(vh, cert._a_end, last, Tv, cert._prm, np.inf)
        d = np.linalg.norm(ph[:, None] - ph[None], axis=2)[np.triu_indices(N, 1)]
        screened += int((d >= R).sum())
    print(f"{body} N = {N}: {compared} states compared, {screened} pairs beyond the radius")
    assert compared >= 20 and screened > 0


def _qp_answers(cert, p, v, a_nom, last, frame, R, prm_rows):
    """The agents' QP answers (acc, braking agents) with the pairs closer than R formed by the rows' parameters
    ``prm_rows`` (the QPs and the floor take the certificate's own), on the predicted state of the last call."""
    from saar_mj.sim.certificate import _agent_qps, _floor_rows, _pair_rows, _ramp_times

    N, prm, UV = len(p), cert._prm, cert.UV
    Tv = np.ones((N, len(UV)))
    _ramp_times(UV, prm, last, frame, Tv)
    K = cert._G.shape[1]
    G, b, J = np.zeros((N, K, 3)), np.zeros((N, K)), np.zeros((N, K), dtype=np.int64)
    nrow, flags, push, counts = np.zeros(N, dtype=np.int64), np.zeros((2, N), dtype=bool), np.zeros((N, 3)), np.zeros(2, dtype=np.int64)
    ph, vh, ah = cert._p.copy(), cert._v.copy(), cert._a_end.copy()
    _pair_rows(ph, vh, a_nom, UV, prm_rows, last, ah, True, R, Tv, frame, G, b, J, nrow, flags[0], flags[1], push, counts,
               0, N - 1, *_block_scratch())
    _floor_rows(ph, vh, a_nom, UV, prm, last, ah, True, Tv, G, b, J, nrow, flags[0], flags[1], push, counts)
    acc, code = np.zeros((N, 3)), np.zeros(N, dtype=np.int64)
    _agent_qps(a_nom, cert.UG, cert.Ub, prm, last, frame, G, b, J, nrow, flags[0], flags[1], push, acc, code,
               _qp_work())
    return acc, flags[1].copy()


def test_a_radius_too_small_or_a_box_too_small_changes_the_answers(sc):
    """The comparison of the screens can fail: along the same run of 30 quadrotors, the QPs' answers with the
    pairs beyond D + 0.5 m left out, or with rows left out by a box a tenth of the QPs' own, differ from those
    with every pair and row, while those with the certificate's own radius and box do not."""
    from saar_mj.sim.certificate import EVERY_ROW, _slewed_radius

    N = 30
    cert = _swarm_certificate(sc, "quadrotor", N)
    every_prm, small_box = cert._prm.copy(), cert._prm.copy()
    every_prm[EVERY_ROW] = 1.0
    small_box[16:19] /= 10
    rng = np.random.default_rng(12)
    differ = {"radius": 0, "box": 0}
    for k, (p, v, a_nom) in enumerate(_states(cert, rng, N)):
        if k < 4 or k % 20:
            cert(p, v, a_nom)
            continue
        last = cert.pending[(cert._head[0] + cert.M - 1) % cert.M].copy()
        frame = cert.trimmed()[0]
        cert(p, v, a_nom)
        ref = _qp_answers(cert, p, v, a_nom, last, frame, np.inf, every_prm)
        Tv = np.ones((N, len(cert.UV)))
        from saar_mj.sim.certificate import _ramp_times

        _ramp_times(cert.UV, cert._prm, last, frame, Tv)
        own = _qp_answers(cert, p, v, a_nom, last, frame, _slewed_radius(cert._v, cert._a_end, last, Tv, cert._prm, np.inf),
                          cert._prm)
        np.testing.assert_allclose(own[0], ref[0], rtol=0, atol=1e-9)
        for name, R, prm in (("radius", cert.D + 0.5, cert._prm), ("box", np.inf, small_box)):
            acc, brake = _qp_answers(cert, p, v, a_nom, last, frame, R, prm)
            free = ~(brake | ref[1])
            differ[name] += int((np.abs(acc - ref[0])[free] > 1e-6).any())
    print(f"states whose answers the too small radius / box changed: {differ}")
    assert differ["radius"] >= 3 and differ["box"] >= 3
