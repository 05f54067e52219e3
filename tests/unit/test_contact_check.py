"""The two ways of counting shell contacts (pair sensors, MuJoCo's contact list) and the
per-step minimum body distance: same counts, the dependence on the shells' collision bits,
the automatic choice, and the exact pruned distance search."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from saar_mj.design import design
from saar_mj.errors import InputError, SceneError
from saar_mj.saar.compiled_reference import build_reference
from saar_mj.saar.reference import ControllerOptions, ReferenceRun, integrate
from saar_mj.scenario import PAPER_SCENE, load_scene, parse_scene
from saar_mj.sim.physics import _SENSOR_BUFFER, _StepLog, min_distance2, simulate_bodies
from saar_mj.sim.scene import AUTO_SENSORS_MAX_N, build_model, build_spec, contact_counts, contact_mode, resolve

NO_CBF_SECONDS = 3.0  # without the CBF followers 1 and 2 come closer than d_s at about 0.5 s


@pytest.fixture(scope="module")
def sc():
    return load_scene(PAPER_SCENE)


def _many(sc, N: int, spacing: float = 0.66):
    """The paper scene with N followers (copies of follower 1) on a cubic lattice of ``spacing`` m."""
    side = math.ceil(N ** (1 / 3))
    g = np.arange(side) * spacing
    lattice = np.array([(x, y, z) for x in g for y in g for z in g])[:N]
    rep = lambda a: np.repeat(a[:1], N, axis=0)  # noqa: E731
    return sc.with_(A=rep(sc.A), B=rep(sc.B), x0=lattice - lattice.mean(axis=0),
                    follower_names=tuple(str(i + 1) for i in range(N)))


_hold = ReferenceRun.hold


def _place(scene, data, i: int, pos) -> None:
    data.qpos[scene.qpos_adr[i]:scene.qpos_adr[i] + 3] = pos


def _strip_shell_bits(spec) -> None:
    for g in spec.geoms:
        if g.name.endswith("/shell"):
            g.contype = g.conaffinity = 0


# ----------------------------------------------------------------------------------------
# The mode


def test_auto_takes_the_sensors_up_to_ten_followers_and_the_contact_list_above(sc):
    assert AUTO_SENSORS_MAX_N == 10
    assert contact_mode(sc) == "sensors"
    assert contact_mode(_many(sc, 10)) == "sensors"
    big = _many(sc, 12)
    assert contact_mode(big) == "contact-list"
    assert contact_mode(big, "sensors") == "sensors" and contact_mode(sc, "contact-list") == "contact-list"
    forced = big.with_(physics=replace(big.physics, contact_check="sensors"))
    assert contact_mode(forced) == "sensors"
    with pytest.raises(InputError, match="auto, sensors, contact-list"):
        contact_mode(sc, "both")

    scene = build_model(big, "pointmass")
    assert scene.contact_check == "contact-list" and scene.model.nsensor == 0
    assert len(scene.pair_sensor_adr) == 0 and len(scene.floor_sensor_adr) == 0
    scene = build_model(big, "pointmass", contact_check="sensors")
    assert scene.contact_check == "sensors" and scene.model.nsensor == 66 + 12


def test_lookup_tables_map_geoms_to_followers(sc):
    big = _many(sc, 12)
    scene = build_model(big, "quadrotor")
    model = scene.model
    for i in range(big.N):
        shell = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"f{i + 1}/shell")
        assert scene.shell_owner[shell] == i
        assert set(np.flatnonzero(scene.body_owner[:-1] == i)) == set(
            np.flatnonzero(model.geom_bodyid == scene.follower_body[i]))
    assert (scene.shell_owner >= 0).sum() == big.N and scene.shell_owner[-1] == scene.body_owner[-1] == -1
    assert scene.body_owner[scene.floor_geom] == -1
    for k, (i, j) in enumerate(scene.pairs):
        assert scene.pair_index[i, j] == scene.pair_index[j, i] == k
    assert np.all(np.diag(scene.pair_index) == -1)


def test_contact_check_is_a_scene_key():
    data = tomllib.loads(PAPER_SCENE.read_text())
    data["physics"]["contact_check"] = "contact-list"
    assert parse_scene(data, PAPER_SCENE).physics.contact_check == "contact-list"
    data["physics"]["contact_check"] = "pairs"
    with pytest.raises(SceneError, match=r"physics\.contact_check.*auto, sensors, contact-list") as err:
        parse_scene(data, PAPER_SCENE)
    assert err.value.path == PAPER_SCENE
    del data["physics"]["contact_check"]
    assert parse_scene(data, PAPER_SCENE).physics.contact_check == "auto"


# ----------------------------------------------------------------------------------------
# Same counts


@pytest.fixture(scope="module")
def no_cbf_reference(sc):
    ref = integrate(build_reference(sc, design(sc), ControllerOptions.from_flags(no_cbf=True)), NO_CBF_SECONDS,
                    sc.physics.control_period)
    assert ref.status == "completed"
    return ref


@pytest.mark.parametrize("body", ["pointmass", "quadrotor"])
def test_both_modes_count_the_same_contacts_on_the_paper_scene_without_the_cbf(sc, no_cbf_reference, body):
    runs = {mode: simulate_bodies(sc.with_(physics=replace(sc.physics, contact_check=mode)), no_cbf_reference, body,
                                  body_filter=False)
            for mode in ("sensors", "contact-list")}
    s, c = runs["sensors"], runs["contact-list"]
    assert s.contact_check == "sensors" and c.contact_check == "contact-list"
    assert s.contacts_pairs > 0  # the check has something to find
    np.testing.assert_array_equal(s.body_pos, c.body_pos)  # the sensors are passive
    assert (s.contacts_pairs, s.contacts_floor) == (c.contacts_pairs, c.contacts_floor)
    np.testing.assert_array_equal(s.contacts_pair_steps, c.contacts_pair_steps)
    np.testing.assert_array_equal(s.contacts_floor_steps, c.contacts_floor_steps)
    np.testing.assert_array_equal(s.contact_steps_per_pair, c.contact_steps_per_pair)
    assert s.min_pair_distance_body == c.min_pair_distance_body < sc.d_s


def test_both_modes_agree_on_a_dense_cluster_with_floor_contacts(sc):
    """Twelve quadrotors 0.25 m apart (every lattice neighbour touches), one on the floor."""
    big = _many(sc, 12, spacing=0.25)
    scenes = {mode: build_model(big, "quadrotor", contact_check=mode) for mode in ("sensors", "contact-list")}
    counts = {}
    for mode, scene in scenes.items():
        data = mujoco.MjData(scene.model)
        _place(scene, data, 5, [3.0, 3.0, 0.05])
        mujoco.mj_forward(scene.model, data)
        counts[mode] = [c > 0 for c in contact_counts(scene, data)]
        if mode == "sensors":  # the contact list of the sensor model says the same
            for listed, sensed in zip(contact_counts(scene, data, mode="contact-list"), counts[mode]):
                np.testing.assert_array_equal(listed > 0, sensed)
    pairs, floor = counts["contact-list"]
    np.testing.assert_array_equal(pairs, counts["sensors"][0])
    np.testing.assert_array_equal(floor, counts["sensors"][1])
    assert pairs.sum() >= 12 and floor.tolist() == [i == 5 for i in range(12)]
    with pytest.raises(InputError, match="without contact sensors"):
        contact_counts(scenes["contact-list"], mujoco.MjData(scenes["contact-list"].model), mode="sensors")


# ----------------------------------------------------------------------------------------
# Twelve followers, two shells overlapping


@pytest.fixture(scope="module")
def twelve(sc):
    """Twelve followers on a 0.66 m lattice, follower 8 moved 0.9 d_s from follower 3."""
    big = _many(sc, 12)
    x0 = big.x0.copy()
    x0[7] = x0[2] + [0.0, 0.0, 0.9 * big.d_s]
    big = big.with_(x0=x0)
    assert contact_mode(big) == "contact-list"
    return big


def test_the_contact_list_catches_two_overlapping_shells(twelve):
    scene = build_model(twelve, "pointmass")
    data = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, data)
    pairs, floor = contact_counts(scene, data)
    assert np.flatnonzero(pairs).tolist() == [scene.pair_index[2, 7]] and floor.sum() == 0

    run = simulate_bodies(twelve, _hold(twelve, 0.2), "pointmass", scene=scene, body_filter=False)
    assert run.contact_check == "contact-list"
    assert run.contacts_pairs == run.physics_steps  # touching in every step
    expected = np.zeros((12, 12), dtype=int)
    expected[2, 7] = expected[7, 2] = run.physics_steps
    np.testing.assert_array_equal(run.contact_steps_per_pair, expected)
    assert np.all(run.contacts_pair_steps == 1) and run.contacts_floor == 0
    assert run.min_pair_distance_body == pytest.approx(0.9 * twelve.d_s, abs=1e-6)


def test_without_shell_bits_the_contact_list_catches_nothing(twelve):
    spec = build_spec(twelve, "pointmass")
    _strip_shell_bits(spec)
    scene = resolve(spec.compile(), twelve, "pointmass")
    assert scene.contact_check == "contact-list"
    data = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, data)
    assert contact_counts(scene, data)[0].sum() == 0
    run = simulate_bodies(twelve, _hold(twelve, 0.2), "pointmass", scene=scene, body_filter=False)
    assert run.min_pair_distance_body < twelve.d_s  # the bodies are too close ...
    assert run.contacts_pairs == 0 and run.contact_steps_per_pair.sum() == 0  # ... and the blind check passes


# ----------------------------------------------------------------------------------------
# Scaling of the per-step log


def test_sensor_buffer_is_bounded_at_a_hundred_followers(sc):
    big = _many(sc, 100)
    scene = build_model(big, "pointmass", contact_check="sensors")
    log = _StepLog(scene, 10, 1)
    P = len(scene.pairs)
    assert P == 4950 and log.chunk * (P + big.N) <= _SENSOR_BUFFER
    assert _StepLog(build_model(big, "pointmass"), 10, 1).chunk == 1024  # contact list: no sensor buffer


def _brute(pos: np.ndarray) -> float:
    i, j = np.triu_indices(pos.shape[1], 1)
    d = pos[:, i] - pos[:, j]
    return float(np.einsum("tpi,tpi->tp", d, d).min())


@pytest.mark.parametrize("N", [2, 4, 12, 40])
def test_min_distance_is_exact(N):
    rng = np.random.default_rng(N)
    for _ in range(25):
        n = int(rng.integers(1, 700))
        step = rng.choice([1e-4, 1e-3, 1e-2, 0.1])  # m per step: from hover to a 100 m/s scatter
        pos = rng.uniform(-2, 2, (N, 3)) + np.cumsum(rng.normal(0, step, (n, N, 3)), axis=0)
        assert min_distance2(pos) == pytest.approx(_brute(pos), rel=1e-12, abs=1e-15)
    pos = np.zeros((5, N, 3))
    pos[:, :, 0] = np.arange(N)
    pos[3, 1] = pos[3, 0]  # two bodies meet in one step
    assert min_distance2(pos) == 0.0
    assert min_distance2(pos[:, :1]) == math.inf and min_distance2(pos[:0]) == math.inf
    assert min_distance2(np.ones((3, N, 3)) * np.arange(N)[:, None], best=0.25) == 0.25  # a running minimum


# ----------------------------------------------------------------------------------------
# The engine's contact rule, checked when a scene is built


def test_the_installed_mujoco_creates_report_only_shell_contacts():
    from saar_mj.sim.scene import check_shells_report_only

    check_shells_report_only(0.3)  # passes here: the pinned range has the rule


@pytest.mark.parametrize("margin, gap, what", [
    (-0.6, 0.0, "a release before 3.9: contacts only for dist < margin, so shells never report"),
    (0.0, 0.0, "shells that push: every contact has constraint rows"),
])
def test_a_different_contact_rule_stops_the_build_naming_the_mujoco_version(margin, gap, what):
    from saar_mj.errors import EngineError
    from saar_mj.sim.scene import check_shells_report_only

    with pytest.raises(EngineError, match=f"MuJoCo {mujoco.__version__.replace('.', '[.]')} does not create"):
        check_shells_report_only(0.3, margin, gap)
