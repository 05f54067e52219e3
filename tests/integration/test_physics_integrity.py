"""Integrity of the contact check and of the physics: MuJoCo's warnings stop a run, shells never
push however deep a body goes, body-body collisions count, and decimated outputs keep every
contact."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from saar_mj.runner import EXIT_STATUS, run_scene
from saar_mj.saar.reference import ReferenceRun
from saar_mj.scenario import PAPER_SCENE, WeakMotor, load_scene
from saar_mj.sim import physics
from saar_mj.sim.physics import BodyLoop, simulate_bodies
from saar_mj.sim.scene import build_model, build_spec, contact_counts, resolve


@pytest.fixture(scope="module")
def sc():
    """The paper scene without the body certificate: it bounds every commanded acceleration,
    so the runaway commands below (and the dive below the floor) would never reach MuJoCo.  What
    is tested here is the physics and its check, whatever the commands."""
    paper = load_scene(PAPER_SCENE)
    return paper.with_(physics=replace(paper.physics, body_filter=False))


def _hold(sc, seconds: float) -> ReferenceRun:
    return ReferenceRun.hold(sc, seconds)


def _fault(sc, kind: str):
    """(scene, reference) whose physics fails at t = 0.2 s in follower 2.  "qacc": its z motor's
    gain multiplied by 1e12 at 0.2 s (a weak-motor fault used the other way; the tracker does
    not know), so the force it applies gives a qacc beyond MuJoCo's limit (1e10): MuJoCo resets
    the state, every body back at its start, time 0.  "ctrl": its reference turns NaN at 0.2 s,
    and so its control: MuJoCo zeroes every control of the step."""
    if kind == "qacc":
        sc = sc.with_(physics=replace(sc.physics, weak_motor=(WeakMotor("2", 3, 1e12, 0.2),)))
    ref = _hold(sc, 0.5)
    if kind == "ctrl":
        ref.x[200:, 1, 0] = np.nan
    return sc, ref


@pytest.mark.parametrize("kind, words", [("qacc", "bad qacc"), ("ctrl", "bad control")])
def test_a_mujoco_warning_stops_the_run_with_the_samples_before_it(sc, kind, words):
    """Either fault stops the run at the first state after it, and every recorded state is from
    before it (the bodies held still)."""
    scn, ref = _fault(sc, kind)
    run = simulate_bodies(scn, ref, "pointmass")
    assert run.status == "physics-fault"
    assert words in run.stop_reason and "follower f2" in run.stop_reason
    assert mujoco.__version__ in run.stop_reason
    assert len(run.t) == 201  # sample 200 (t = 0.2 s) is the last state before the step that failed
    assert np.abs(run.body_pos - run.body_pos[0]).max() < 1e-6  # held still: nothing after the fault


def test_a_reset_goes_unnoticed_without_the_warning_check(sc, monkeypatch):
    """The same fault with the check switched off: MuJoCo resets the state and the run
    'completes' (what the check prevents)."""
    monkeypatch.setattr(BodyLoop, "_fault", lambda self, error=None: setattr(self, "_no_warnings",
                                                                             self._warnings.tobytes()))
    run = simulate_bodies(*_fault(sc, "qacc"), "pointmass")
    assert run.status == "completed" and run.stop_reason is None


def test_a_full_contact_buffer_stops_the_run(sc):
    """Forty followers 1 mm apart (780 shell contacts; the bodies' own collision geoms switched
    off) in a model with 100 kB of arena memory."""
    N = 40
    rep = lambda a: np.repeat(a[:1], N, axis=0)  # noqa: E731
    x0 = np.stack([np.arange(N) * 1e-3, np.zeros(N), np.zeros(N)], axis=1)
    big = sc.with_(A=rep(sc.A), B=rep(sc.B), x0=x0, follower_names=tuple(str(i + 1) for i in range(N)))
    spec = build_spec(big, "pointmass")
    for g in spec.geoms:
        if g.name.endswith("/collision"):
            g.contype = g.conaffinity = 0
    spec.memory = 100 * 1024
    run = simulate_bodies(big, _hold(big, 0.05), "pointmass", scene=resolve(spec.compile(), big, "pointmass"))
    assert run.status == "physics-fault" and "contact buffer full" in run.stop_reason
    assert len(run.t) == 0
    spec.memory = 4 * 1024 * 1024  # enough: the same cluster completes, every pair in contact
    run = simulate_bodies(big, _hold(big, 0.05), "pointmass", scene=resolve(spec.compile(), big, "pointmass"))
    assert run.status == "completed" and np.all(run.contacts_pair_steps == N * (N - 1) // 2)


def test_run_scene_maps_a_physics_fault_to_exit_3_with_the_outputs_kept(sc, tmp_path):
    """End to end: the physics stops at 0.2 s; summary.json says why and trajectory.npz holds
    the samples up to then."""
    scn, _ = _fault(sc, "qacc")
    result = run_scene(scn, body="pointmass", duration=0.5, out_dir=tmp_path / "out", progress=False)
    assert result.exit_status == EXIT_STATUS["physics-fault"] == 3
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["status"] == "physics-fault" and "bad qacc" in summary["stop_reason"]
    assert summary["stopped_at"] == pytest.approx(0.2)
    with np.load(tmp_path / "out" / "trajectory.npz") as npz:
        assert npz["t"][-1] == pytest.approx(0.2) and len(npz["body_pos"]) == len(npz["t"]) == len(npz["x"])


# ----------------------------------------------------------------------------------------
# Shells never push


def _shell_contacts(scene, data):
    """(geom names, active) of the contacts that involve a shell; active = has constraint rows."""
    out = []
    for c in range(data.ncon):
        g = data.contact.geom[c]
        names = [scene.model.geom(int(x)).name for x in g]
        if any(n.endswith("/shell") for n in names):
            out.append((tuple(sorted(names)), int(data.contact.efc_address[c]) >= 0))
    return out


@pytest.mark.parametrize("depth", [30.0, 1e4])
def test_a_shell_below_the_floor_reports_without_pushing(sc, depth):
    scene = build_model(sc, "pointmass")
    data = mujoco.MjData(scene.model)
    data.qpos[scene.qpos_adr[0] + 2] = -depth
    mujoco.mj_forward(scene.model, data)
    assert _shell_contacts(scene, data) == [(("f1/shell", "floor"), False)]  # sorted names


def test_a_point_mass_driven_far_below_the_floor_never_makes_its_shell_push(sc):
    """The tracker drives follower 1 towards z = -30 m, its own collision sphere switched off so
    that nothing but the shell meets the floor (the body's 100 N force limit would otherwise
    keep it near the surface): it sinks through the floor, its shell reports the floor contact
    every step and never has a constraint row.  The same run with the old shell-floor margins
    (-2 d_s, summed over shell and floor) shows the shell's contact turning active once the
    centre is 1.5 d_s below the floor: from then on it pushes."""

    def sink(spec) -> tuple[list[bool], float]:
        spec.geom("f1/collision").contype = spec.geom("f1/collision").conaffinity = 0
        scene = resolve(spec.compile(), sc, "pointmass")
        T = 1001
        bodies = BodyLoop(sc, "pointmass", T, scene)
        x = np.broadcast_to(sc.origin + sc.x0, (T, sc.N, 3)).copy()
        x[:, 0, 2] = -30.0
        bodies.place(sc.origin + sc.x0, np.zeros((sc.N, 3)), None)
        active = []
        for k in range(T - 1):
            bodies.sense(k, sc.origin + sc.leaders_x0)
            active += [a for names, a in _shell_contacts(scene, bodies.data) if "floor" in names]
            bodies.act(x[k], np.zeros((sc.N, 3)), np.zeros((sc.N, 3)))
        return active, float(bodies.data.xpos[scene.follower_body[0], 2])

    active, z = sink(build_spec(sc, "pointmass"))
    assert z < -5.0  # far deeper than the old margins allowed without pushing (1.5 d_s)
    assert len(active) > 100 and not any(active)
    spec = build_spec(sc, "pointmass")
    spec.pair("shell_floor_1").margin, spec.pair("shell_floor_1").gap = -2 * sc.d_s, 2 * sc.d_s
    active, _ = sink(spec)
    assert any(active)


# ----------------------------------------------------------------------------------------
# Body-body collisions count


@pytest.mark.parametrize("mode", ["sensors", "contact-list"])
def test_touching_bodies_count_even_where_their_shells_do_not(sc, mode):
    """d_s = 0.04 m, below the point masses' collision spheres (radius 0.03 m): two bodies 0.05 m
    apart touch (with force) while their shells do not; the pair is counted."""
    small = sc.with_(d_s=0.04)
    scene = build_model(small, "pointmass", contact_check=mode)
    data = mujoco.MjData(scene.model)
    p0 = data.qpos[scene.qpos_adr[0]:scene.qpos_adr[0] + 3].copy()
    data.qpos[scene.qpos_adr[1]:scene.qpos_adr[1] + 3] = p0 + [0.05, 0.0, 0.0]
    mujoco.mj_forward(scene.model, data)
    assert not any("/shell" in scene.model.geom(int(g)).name for c in data.contact.geom[:data.ncon] for g in c)
    pairs, floor = contact_counts(scene, data)
    assert pairs[scene.pair_index[0, 1]] > 0 and (pairs > 0).sum() == 1 and floor.sum() == 0


# ----------------------------------------------------------------------------------------
# Decimated outputs keep every contact


def test_output_samples_carry_the_most_contacts_of_their_window(sc, monkeypatch):
    """Output at 100 Hz from 1 kHz control samples: a contact in a single control sample between
    two output samples is in trajectory.npz (the most over each window), as in summary.json."""
    sc100 = sc.with_(integration=replace(sc.integration, output_rate=100.0))

    def fake(scn, ref, body, progress=None, scene=None):
        run = simulate_bodies(scn, ref, body, progress=progress, scene=scene)
        counts = np.zeros_like(run.contacts_pair_steps)
        counts[[13, 57, 58, 143]] = [1, 2, 1, 3]  # between output samples (every 10th)
        floor = np.zeros_like(counts)
        floor[[199]] = 1
        run.contacts_pair_steps, run.contacts_floor_steps = counts, floor
        return run

    monkeypatch.setattr(physics, "simulate_bodies", fake)
    traj = run_scene(sc100, body="pointmass", duration=0.2, progress=False).trajectory
    assert math.isclose(traj["t"][1] - traj["t"][0], 0.01)
    expected = np.zeros(len(traj["t"]), dtype=int)
    expected[[1, 5, 14]] = [1, 2, 3]
    np.testing.assert_array_equal(traj["contacts_pair_steps"], expected)
    assert traj["contacts_floor_steps"][19] == 1 and traj["contacts_floor_steps"].sum() == 1
    # What a plain slice keeps (the old outputs): none of them.
    assert fake(sc100, _hold(sc100, 0.2), "pointmass").contacts_pair_steps[::10].sum() == 0


def test_a_mujoco_error_stops_the_run_as_a_physics_fault(sc):
    """MuJoCo's own errors (here its stack running out of a 20 kB arena) end the run the same way."""
    spec = build_spec(sc, "pointmass")
    spec.memory = 20 * 1024
    x0 = sc.x0[:1] + 0.01 * np.arange(4)[:, None]  # four bodies overlapping: contacts with constraint rows
    close = sc.with_(x0=x0)
    run = simulate_bodies(close, _hold(close, 0.05), "pointmass", scene=resolve(spec.compile(), close, "pointmass"))
    assert run.status == "physics-fault" and "out of memory" in run.stop_reason
    assert len(run.t) == 1  # the first state was sensed; the solver of the first step failed


def test_the_closed_loop_stops_on_a_physics_fault_too(sc, tmp_path):
    """SAAR in the loop (physics.loop = "closed"), the same motor fault at 0.2 s: the run stops
    there with exit 3 and the samples before it."""
    scn, _ = _fault(sc, "qacc")
    closed = scn.with_(physics=replace(scn.physics, loop="closed"))
    result = run_scene(closed, body="pointmass", duration=0.5, out_dir=tmp_path / "closed", progress=False)
    assert result.exit_status == 3 and result.summary["status"] == "physics-fault"
    assert "bad qacc" in result.summary["stop_reason"]
    assert result.summary["stopped_at"] == pytest.approx(0.2) and len(result.trajectory["t"]) == 201


def test_the_closed_loop_keeps_the_bodies_when_its_controller_stops(sc, tmp_path, monkeypatch):
    """A controller failure in the period after the bodies were sensed (the sample the bodies
    recorded but the controller did not finish): the run ends "non-finite" with exit 3 and
    outputs, not with a traceback."""
    from saar_mj.sim import closed_loop

    real = closed_loop.SampledController.step

    def step(self, t, x, new_segment):
        if t >= 0.1 - 1e-9:
            raise closed_loop._Stop(t, "a test stop")
        return real(self, t, x, new_segment)

    monkeypatch.setattr(closed_loop.SampledController, "step", step)
    closed = sc.with_(physics=replace(sc.physics, loop="closed"))
    result = run_scene(closed, body="pointmass", duration=0.3, out_dir=tmp_path / "stop", progress=False)
    assert result.exit_status == 3 and result.summary["stop_reason"] == "a test stop"
    assert result.summary["stopped_at"] == pytest.approx(0.1)
