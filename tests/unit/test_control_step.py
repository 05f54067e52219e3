"""The compiled control period is the three calls it replaces, bit for bit: tracker.command, the body
certificate and tracker.apply, for both bodies, with the certificate on and off, with measurement noise."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from saar_mj.scenario import PAPER_SCENE, load_scene
from saar_mj.sim.certificate import BodyCertificate, body_bounds
from saar_mj.sim.control_step import control_period
from saar_mj.sim.scene import build_model
from saar_mj.sim.tracking import MeasurementNoise, make_tracker


@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
@pytest.mark.parametrize("on", [True, False])
def test_one_call_is_the_three_calls(body, on):
    sc = load_scene(PAPER_SCENE)
    scene = build_model(sc, body)
    data = {k: mujoco.MjData(scene.model) for k in ("one", "three")}
    tracker = {k: make_tracker(scene, MeasurementNoise(sc.N, 0.01, 0.05, seed=3)) for k in data}
    bounds = body_bounds(tracker["one"], sc.physics.control_period)
    cert = {k: BodyCertificate(bounds, sc.d_s, sc.N) if on else None for k in data}
    for k in data:
        tracker[k].reset(data[k])
        if on:
            cert[k].reset()
    rng = np.random.default_rng(2)
    x0 = data["one"].xpos[scene.follower_body].copy()
    changed = cut_seen = 0
    for _ in range(40):
        qpos = data["one"].qpos.copy()
        qpos[scene.qpos_adr[:, None] + np.arange(3)] = x0 + rng.normal(scale=0.2, size=x0.shape)
        qvel = rng.normal(scale=2.0, size=data["one"].qvel.shape)
        x, v, a = (rng.normal(scale=s, size=(sc.N, 3)) for s in (1.0, 3.0, 30.0))
        for k in data:
            data[k].qpos[:], data[k].qvel[:] = qpos, qvel
            mujoco.mj_forward(scene.model, data[k])
        cut, applied = control_period(tracker["one"], cert["one"], data["one"], x, v, a)
        t = tracker["three"]
        acc = t.command(data["three"], x, v, a)
        if on:
            safe = cert["three"](t.pos, t.vel, acc, t.attitude(data["three"]))
            cut3, acc3 = t.apply(data["three"], safe.acc, safe.rows), safe.acc
            assert cert["one"].flags == cert["three"].flags
            np.testing.assert_array_equal(cert["one"]._out.override, safe.override)
            changed += int(safe.rows.any())
        else:
            cut3, acc3 = t.apply(data["three"], acc), acc
        assert cut == cut3
        cut_seen += cut
        np.testing.assert_array_equal(applied, acc3)
        np.testing.assert_array_equal(data["one"].ctrl, data["three"].ctrl)
        np.testing.assert_array_equal(tracker["one"].pos, t.pos)
        np.testing.assert_array_equal(tracker["one"].vel, t.vel)
    assert cut_seen > 0  # the random states ask for more than the actuators give
    if on:
        assert changed > 0  # and the certificate changed commands
