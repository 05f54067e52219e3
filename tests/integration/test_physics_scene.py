"""The MuJoCo scene: agents, ids, contact bits, and the shell sensors in single states."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from saar_mj.errors import InputError
from saar_mj.scenario import PAPER_SCENE, load_scene
from saar_mj.sim.scene import SHELL_BIT, build_model, build_spec, contact_counts, resolve


@pytest.fixture(scope="module")
def sc():
    return load_scene(PAPER_SCENE)


@pytest.mark.parametrize("body, nu", [("pointmass", 3), ("quadrotor", 4)])
def test_scene_has_every_agent_and_resolved_ids(sc, body, nu):
    scene = build_model(sc, body)
    model = scene.model
    assert scene.N == sc.N and scene.actuators.shape == (sc.N, nu)
    assert len(scene.leader_mocap) == sc.M and model.nmocap == sc.M
    assert len(scene.pairs) == sc.N * (sc.N - 1) // 2
    assert model.opt.timestep == sc.physics.timestep
    assert model.vis.global_.offwidth == 1920 and model.vis.global_.offheight == 1080
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "swarm") >= 0
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.xpos[scene.follower_body], sc.origin + sc.x0)
    np.testing.assert_allclose(data.mocap_pos[scene.leader_mocap], sc.origin + sc.leaders_x0)
    for i in range(sc.N):  # names and addresses agree
        assert model.actuator(scene.actuators[i, 0]).name.startswith(f"f{i + 1}/")
        np.testing.assert_allclose(data.qpos[scene.qpos_adr[i]:scene.qpos_adr[i] + 3], sc.origin + sc.x0[i])
        shell = model.geom(f"f{i + 1}/shell")
        assert shell.size[0] == pytest.approx(sc.d_s / 2)
        assert shell.bodyid[0] == scene.follower_body[i]
    for r in range(sc.M):  # leaders never collide
        leader = model.body(f"l{r + 1}/leader")
        geoms = range(leader.geomadr[0], leader.geomadr[0] + leader.geomnum[0])
        assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in geoms)
    assert contact_counts(scene, data.sensordata)[0].sum() == 0  # the scene starts apart


def _place(scene, data, i: int, pos) -> None:
    data.qpos[scene.qpos_adr[i]:scene.qpos_adr[i] + 3] = pos


def test_overlapping_shells_fire_their_pair_sensor_only(sc):
    scene = build_model(sc, "pointmass")
    data = mujoco.MjData(scene.model)
    p0 = sc.origin + sc.x0[0]
    _place(scene, data, 1, p0 + [0.9 * sc.d_s, 0, 0])  # centres closer than d_s
    mujoco.mj_forward(scene.model, data)
    pairs, floor = contact_counts(scene, data.sensordata)
    assert pairs.tolist() == [1, 0, 0, 0, 0, 0] and floor.sum() == 0
    assert data.sensordata[scene.pair_sensor_adr[0] + 1] == pytest.approx(-0.1 * sc.d_s)  # dist
    assert data.nefc == 0  # the shells only report: no constraint, no force
    _place(scene, data, 1, p0 + [1.01 * sc.d_s, 0, 0])  # just apart
    mujoco.mj_forward(scene.model, data)
    assert contact_counts(scene, data.sensordata)[0].sum() == 0


def test_floor_sensor_fires_when_a_follower_reaches_the_floor(sc):
    scene = build_model(sc, "quadrotor")
    data = mujoco.MjData(scene.model)
    _place(scene, data, 2, [5.0, 5.0, 0.1])
    mujoco.mj_forward(scene.model, data)
    pairs, floor = contact_counts(scene, data.sensordata)
    assert floor.tolist() == [0, 0, 1, 0] and pairs.sum() == 0


def test_the_check_depends_on_the_shell_bits(sc):
    """Shells without collision bits are invisible to the sensors: zero contacts, trivially."""
    spec = build_spec(sc, "pointmass")
    for g in spec.geoms:
        if g.name.endswith("/shell"):
            assert g.contype == g.conaffinity == SHELL_BIT
            g.contype = g.conaffinity = 0
    scene = resolve(spec.compile(), sc, "pointmass")
    data = mujoco.MjData(scene.model)
    _place(scene, data, 1, sc.origin + sc.x0[0] + [0.5 * sc.d_s, 0, 0])
    mujoco.mj_forward(scene.model, data)
    assert contact_counts(scene, data.sensordata)[0].sum() == 0


def test_unknown_body_is_an_input_error(sc):
    with pytest.raises(InputError, match="pointmass, quadrotor"):
        build_spec(sc, "blimp")
