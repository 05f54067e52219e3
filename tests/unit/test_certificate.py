"""The body certificate's pieces: the barrier rows, the exact QP, the bounds read from the models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from saar_mj.scenario import PAPER_SCENE, load_scene
from saar_mj.sim.certificate import BodyBounds, BodyCertificate, _project, body_bounds
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import make_tracker

BOUNDS = BodyBounds(alpha=5.0, a_max=30.0, lag=0.0, dt=1e-3, floor_z=-100.0)


def _h(p, v, alpha, D):
    dp, dv = p[0] - p[1], v[0] - v[1]
    r = np.linalg.norm(dp)
    return math.sqrt(2 * 2 * alpha * (r - D)) + dp @ dv / r


def test_pair_rows_are_the_barrier_condition():
    """The two rows the kernel builds for a pair, met with equality, make h' = -gamma h^3 along the
    double integrator (a finite difference of h), and the shares are alpha_i / (alpha_i + alpha_j)."""
    rng = np.random.default_rng(3)
    for alpha in (5.0, 50.0):
        cert = BodyCertificate(BodyBounds(alpha=alpha, a_max=30.0, lag=0.0, dt=1e-3, floor_z=-100.0), 0.3, 2)
        for _ in range(20):
            p = np.array([[0.0, 0.0, 0.0], rng.normal(size=3)])
            p[1] *= rng.uniform(0.4, 1.0) / np.linalg.norm(p[1])
            v = rng.normal(size=(2, 3))
            cert(p, v, np.full((2, 3), 1e3))  # large nominal accelerations: no pair is screened out
            assert cert._j[0, 0] == 1 and cert._j[1, 0] == 0  # each agent holds the pair's row
            G, b = cert._G[:, 0], cert._b[:, 0]
            n = (p[0] - p[1]) / np.linalg.norm(p[0] - p[1])
            np.testing.assert_allclose(G, [-n, n], atol=1e-12)
            assert b[0] == pytest.approx(b[1])  # equal bounds: equal shares
            acc = b[:, None] * G  # G . acc = b, each row with equality
            h = _h(p, v, alpha, cert.D)
            eps = 1e-6
            h1 = _h(p + eps * v + 0.5 * eps**2 * acc, v + eps * acc, alpha, cert.D)
            assert (h1 - h) / eps == pytest.approx(-cert.gamma * h**3, abs=1e-4 * (1 + abs(h) ** 3 + abs(b[0])))


def test_a_free_agent_keeps_its_nominal_acceleration_exactly():
    cert = BodyCertificate(BOUNDS, 0.3, 3)
    p = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    v = np.zeros((3, 3))
    a_nom = np.array([[1.0, 2.0, 3.0], [0.1, 0.2, 0.3], [-1.0, 0.0, 2.0]])
    out = cert(p, v, a_nom)
    assert not out.rows.any() and not out.backup
    assert np.array_equal(out.acc, a_nom) and (out.override == 0).all()


def test_projection_is_exact():
    """_project against the characterisation of a projection onto a convex set: feasible, and
    (a0 - a) . (y - a) <= 0 for every feasible y (sampled)."""
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(300):
        K = rng.integers(1, 9)
        G = rng.normal(size=(K, 3))
        G /= np.linalg.norm(G, axis=1, keepdims=True)
        centre = rng.normal(size=3)
        b = G @ centre + rng.uniform(0.0, 1.0, size=K)  # centre is inside
        a0 = centre + 3 * rng.normal(size=3)
        out = np.empty(3)
        assert _project(a0, G, b, K, out)
        assert (G @ out <= b + 1e-8).all()
        y = centre + rng.normal(size=(2000, 3))
        y = y[(y @ G.T <= b).all(axis=1)]
        assert ((y - out) @ (a0 - out) <= 1e-8).all()
        checked += len(y)
    assert checked > 10000
    # an empty set is reported, not answered
    G = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    assert not _project(np.zeros(3), G, np.array([-1.0, -1.0]), 2, np.empty(3))


@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_bounds_come_from_the_model_and_the_cube_is_realised_uncut(body):
    sc = load_scene(PAPER_SCENE)
    scene = build_model(sc, body)
    tracker = make_tracker(scene)
    b = body_bounds(tracker, sc.physics.control_period)
    m, g = tracker.mass, tracker.gravity
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    if body == "pointmass":
        assert b.alpha == pytest.approx(100.0 / 0.027 - 9.81, rel=1e-3) and b.lag == 0.0
        assert tracker.f_max == pytest.approx(100.0)
        F = m * (b.alpha * corners + [0, 0, g])
        assert (np.abs(F) <= tracker.f_max + 1e-9).all()
        assert (np.abs(m * (1.01 * b.alpha * corners + [0, 0, g])) > tracker.f_max).any()
        return
    assert tracker.motors.tau == pytest.approx(0.02)
    assert b.lag == pytest.approx(2 * 0.9 / 12 + sc.physics.control_period / 2)
    for scale, cut in ((1.0, False), (1.01, True)):
        F = m * (scale * b.alpha * corners + [0, 0, g])
        limited = F.copy()
        tracker._limit_force(limited)
        assert (not np.allclose(limited, F, rtol=0, atol=1e-12)) == cut
    assert 5.0 < b.alpha < 6.0  # the tilt limit at the cube's lower corners binds (g tan60 / (sqrt2 + tan60))


def test_distance_terms():
    b = BodyBounds(alpha=5.0, a_max=30.0, lag=0.15, dt=1e-3)
    assert b.distance(0.3) == pytest.approx(0.3 + (10 + 60) * 1e-6 / 2 + 10 * 0.15**2 / 2)
    assert b.floor_distance(0.3) == pytest.approx(0.15 + (5 + 30) * 1e-6 / 2 + 5 * 0.15**2 / 2)


def test_inside_D_or_squeezed_the_agents_brake_and_it_is_counted():
    cert = BodyCertificate(BOUNDS, 0.3, 3)
    # a pair inside D: both brake as hard as they can (-v / max(dt, lag), at most a_max in norm) and part at alpha
    p = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [9.0, 9.0, 0.0]])
    v = np.array([[1.0, 0.0, 0.0], [-0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = cert(p, v, np.zeros((3, 3)))
    assert out.backup and out.rows.tolist() == [True, True, False]
    np.testing.assert_allclose(out.acc[:2], [[-30.0, 0.0, 0.0], [10.0 + 5.0, 0.0, 0.0]])
    # the middle one of three on a line, squeezed from both sides faster than it can dodge
    p = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    out = cert(p, v, np.zeros((3, 3)))
    assert out.backup and out.rows.all()
    np.testing.assert_allclose(out.acc[[0, 2], 0], [-30.0, 30.0])
