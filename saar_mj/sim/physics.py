"""The physics layer: MuJoCo bodies tracking a computed SAAR reference, and the contact check.

Data flows one way: the reference layer is integrated first (:mod:`saar_mj.saar.reference`),
then :func:`simulate_bodies` steps MuJoCo at ``sc.physics.timestep``, updates every follower's
tracking loop every ``sc.physics.control_period`` from the reference sample of that instant
(held constant in between), moves the leaders' mocap bodies to ``x_r`` and, at every physics
step, reads the shells' contact sensors and the body-centre distances.

Each physics step is ``mj_step1`` (kinematics, collisions, sensors of the current state),
then the control update when one is due, the per-step log, and ``mj_step2`` (actuation and
integration), so the contacts and the distances of a step describe the same state the
controller sees.  The final state is checked too.

Contacts are counted from the pair sensors or from MuJoCo's contact list, as the scene model
was built (:mod:`saar_mj.sim.scene`, ``[physics] contact_check``); both read the same list
and give the same counts.  The smallest body-centre distance over all steps is exact and
found without forming every pair's distance at every step for large N (:func:`min_distance2`).

Faults of the physics layer (beyond the paper), from ``sc.physics``:

* ``noise``: the trackers measure positions and velocities through white Gaussian noise
  (:class:`~saar_mj.sim.tracking.MeasurementNoise`); the physics and ``body_pos`` stay true.
* ``weak_motor``: from its ``start`` a weakened actuator delivers ``factor`` times the force
  it is commanded.  It is applied where the fault lives, in the plant: the actuator's gain
  (``actuator_gainprm[0]``, thrust = gain x motor state) is scaled in the model, while the
  command range and the tracker's model of the motors stay as built, so the tracker keeps
  mixing as if every motor were healthy and ``data.ctrl`` keeps what it asked for.  (Cutting
  ``ctrlrange`` instead would model a thrust *limit*, full thrust below it; scaling
  ``data.ctrl`` would put the fault into the command signal.)  The quadrotor's rotor reaction
  torque rides on the same force through the gear, so it weakens with the thrust, as a slower
  propeller's drag torque does.  The model's gains are restored when the run ends.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

from ..errors import InputError
from ..saar.reference import ReferenceRun
from ..scenario import Scenario
from .scene import SceneModel, build_model, listed_contacts
from .tracking import MeasurementNoise, filtered_acceleration, make_tracker

PROGRESS_EVERY = 0.1  # s of simulated time between progress callbacks
_CHUNK = 1024  # physics steps buffered (at most) before the per-step log is reduced
_SENSOR_BUFFER = 1 << 20  # sensor values buffered at most (8 MB): fewer steps per chunk at large N
_DIST_BLOCK = 64  # physics steps per block of the pruned minimum-distance search (min_distance2)
_BRUTE_MAX_PAIRS = 64  # up to this many follower pairs min_distance2 simply forms every distance


@dataclass
class BodyRun:
    """What the bodies did; arrays hold one row per control sample (the reference's ``t``).

    ``tracking_error[k, i] = ||body_pos[k, i] - (origin + x_ref[k, i])||``.  The scalar
    statistics cover every physics step that was computed (and the final state); the
    per-sample contact counts cover the physics steps from sample k to sample k + 1.
    """

    t: np.ndarray  # [T] s
    body_pos: np.ndarray  # [T, N, 3] body centres, world frame, m
    body_quat: np.ndarray  # [T, N, 4] orientation (w, x, y, z)
    tracking_error: np.ndarray  # [T, N] m
    contacts_pairs: int  # physics steps with any follower-follower shell contact
    contacts_floor: int  # physics steps with any follower-floor contact
    contact_steps_per_pair: np.ndarray  # [N, N] physics steps with contact, per pair (symmetric)
    contacts_pair_steps: np.ndarray  # [T] pairs in contact, most in any physics step of sample k's period
    contacts_floor_steps: np.ndarray  # [T] followers on the floor, likewise
    min_pair_distance_body: float  # m, smallest body-centre distance over all physics steps
    max_tracking_error: float  # m
    max_tilt_deg: float  # largest angle of a body z axis from the vertical (0 for point masses)
    saturated_s: float  # s of control periods with any motor saturated (0 for point masses)
    status: str  # "completed" or "interrupted"
    physics_wall_s: float  # s of wall time in the stepping loop
    physics_steps: int  # physics states checked: the steps taken plus the final state
    contact_check: str = "sensors"  # how contacts were counted: "sensors" or "contact-list"


ProgressFn = Callable[[float], None]


def substeps_per_control(sc: Scenario) -> int:
    """Physics steps per control period; InputError unless it is a positive whole number."""
    ratio = sc.physics.control_period / sc.physics.timestep
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise InputError(f"physics.control_period ({sc.physics.control_period:g} s) must be a whole multiple "
                         f"of physics.timestep ({sc.physics.timestep:g} s), got a ratio of {ratio:.6g}")
    return int(round(ratio))


def simulate_bodies(sc: Scenario, ref: ReferenceRun, body: str, progress: ProgressFn | None = None,
                    scene: SceneModel | None = None) -> BodyRun:
    """Let bodies of type ``body`` track the reference ``ref`` and count their shells' contacts.

    ``ref`` must be sampled every ``sc.physics.control_period`` (InputError otherwise).  The
    followers start on the reference: position ``origin + x[0]``, velocity ``v[0]``, and
    quadrotors turned and spinning for the reference's initial acceleration (see
    :meth:`QuadrotorTracker.reset <saar_mj.sim.tracking.QuadrotorTracker.reset>`).  ``scene`` is a prebuilt
    :class:`SceneModel` of ``sc`` and ``body`` (built here when None; tests pass edited
    ones; it is left as it was given).  ``progress(t)`` is called every ``PROGRESS_EVERY`` s of
    simulated time.  Ctrl-C stops the run with status "interrupted" and the samples computed so
    far.  The faults in ``sc.physics`` (measurement noise, weakened motors; see the module
    docstring) are applied; a weak motor is switched on at the first control sample at or
    after its ``start``.
    """
    substeps_per_control(sc)
    T = len(ref.t)
    if T < 1:
        raise InputError("the reference run has no samples")
    if T > 1 and not math.isclose(ref.dt, sc.physics.control_period, rel_tol=1e-9):
        raise InputError(f"the reference is sampled every {ref.dt:g} s; the physics needs one sample per "
                         f"control period ({sc.physics.control_period:g} s)")
    bodies = BodyLoop(sc, body, T, scene)
    x_ref = sc.origin + ref.x  # [T, N, 3] world frame
    a_ref = filtered_acceleration(ref.v, sc.physics.control_period, bodies.tracker.accel_tau)
    leaders = sc.origin + ref.leaders
    bodies.place(x_ref[0], ref.v[0], a_ref[0])
    every = max(1, round(PROGRESS_EVERY / sc.physics.control_period))
    status = "completed"
    try:
        for k in range(T):
            bodies.sense(k, leaders[k])
            if k == T - 1:
                break
            bodies.act(x_ref[k], ref.v[k], a_ref[k])
            if progress is not None and k % every == 0:
                progress(float(ref.t[k]))
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        bodies.restore()
    return bodies.result(ref.t, x_ref, status)


class BodyLoop:
    """The followers' bodies, their trackers and the contact log, advanced one control period at a time.

    One period k is :meth:`sense` (the weak-motor switches due at k, the leaders' mocap bodies
    moved to ``leaders`` [M, 3] (world), ``mj_step1`` and the record of sample k), then,
    optionally, :meth:`measured` (what the trackers measure of the bodies this period), then
    :meth:`act` (the trackers' update for the targets to follow, held over the period, and the
    period's physics steps).  :func:`simulate_bodies` drives it from a precomputed reference;
    :mod:`saar_mj.sim.closed_loop` from the SAAR controller running on the measurements.  Call
    :meth:`restore` when the run ends (it gives the model its healthy actuator gains back), then
    :meth:`result`.
    """

    def __init__(self, sc: Scenario, body: str, T: int, scene: SceneModel | None = None):
        self.sc = sc
        self.substeps = substeps_per_control(sc)
        scene = scene if scene is not None else build_model(sc, body)
        if scene.body != body:
            raise InputError(f"the scene model has {scene.body} followers, not {body}")
        self.scene, self.model = scene, scene.model
        self.data = mujoco.MjData(self.model)
        N = sc.N
        self.tracker = make_tracker(scene, MeasurementNoise.from_settings(sc.physics.noise, N))
        self.faults = weak_motor_schedule(sc, scene)  # [(control sample, actuator id, factor)], by sample
        self.fault_next = self.faults[0][0] if self.faults else T  # next sample at which a fault switches on
        self.fault_acts = [a for _, a, _ in self.faults]
        self.healthy_gain = self.model.actuator_gainprm[self.fault_acts].copy()
        self.pos_idx = scene.qpos_adr[:, None] + np.arange(3)
        self.quat_idx = scene.qpos_adr[:, None] + 3 + np.arange(4)
        self.body_pos = np.empty((T, N, 3))
        self.body_quat = np.empty((T, N, 4))
        self.log = _StepLog(scene, T, self.substeps)
        self.saturated = 0  # control periods with any motor saturated
        self.kept = 0  # control samples recorded
        self.wall = 0.0  # s in sense and act

    def place(self, x: np.ndarray, v: np.ndarray, a: np.ndarray | None) -> None:
        """Put the followers at positions ``x`` [N, 3] (world) with velocities ``v``, upright, and
        trim the trackers for the acceleration ``a`` (see the trackers' ``reset``)."""
        data = self.data
        data.qpos[self.pos_idx] = x
        data.qpos[self.quat_idx] = (1.0, 0.0, 0.0, 0.0)
        data.qvel[self.scene.qvel_adr[:, None] + np.arange(3)] = v
        self.tracker.reset(data, a)

    def sense(self, k: int, leaders: np.ndarray) -> None:
        """Start control period k: faults due, leaders at ``leaders`` [M, 3], kinematics, sample k."""
        wall0 = time.perf_counter()
        model, data = self.model, self.data
        if k >= self.fault_next:
            for kf, a, factor in self.faults:
                if kf == k:
                    model.actuator_gainprm[a, 0] *= factor
            self.fault_next = next((kf for kf, _, _ in self.faults if kf > k), len(self.body_pos))
        data.mocap_pos[self.scene.leader_mocap] = leaders
        mujoco.mj_step1(model, data)
        data.qpos.take(self.pos_idx, out=self.body_pos[k])
        data.qpos.take(self.quat_idx, out=self.body_quat[k])
        self.log.push(data)
        self.kept = k + 1
        self.wall += time.perf_counter() - wall0

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions and linear velocities [N, 3] (world) as the trackers measure them this period
        (measurement noise included); the next :meth:`act` uses the same measurement."""
        return self.tracker.measure(self.data)

    def act(self, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Track position ``x``, velocity ``v`` and acceleration ``a`` [N, 3] (world) over the period."""
        wall0 = time.perf_counter()
        model, data = self.model, self.data
        self.saturated += self.tracker.update(data, x, v, a)
        mujoco.mj_step2(model, data)
        for _ in range(self.substeps - 1):
            mujoco.mj_step1(model, data)
            self.log.push(data)
            mujoco.mj_step2(model, data)
        self.wall += time.perf_counter() - wall0

    def restore(self) -> None:
        self.model.actuator_gainprm[self.fault_acts] = self.healthy_gain

    def result(self, t: np.ndarray, x_followed: np.ndarray, status: str) -> BodyRun:
        """The run so far; ``x_followed`` [>= kept, N, 3] the positions the trackers were handed (world)."""
        self.log.flush()
        log, scene, kept, N = self.log, self.scene, self.kept, self.sc.N
        body_pos, body_quat = self.body_pos[:kept], self.body_quat[:kept]
        err = np.linalg.norm(body_pos - x_followed[:kept], axis=2)
        per_pair = np.zeros((N, N), dtype=int)
        per_pair[scene.pairs[:, 0], scene.pairs[:, 1]] = log.pair_steps
        per_pair += per_pair.T
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, log.min_cos_tilt)))) if scene.body == "quadrotor" else 0.0
        return BodyRun(
            t=t[:kept].copy(), body_pos=body_pos, body_quat=body_quat, tracking_error=err,
            contacts_pairs=log.any_pair_steps, contacts_floor=log.floor_steps, contact_steps_per_pair=per_pair,
            contacts_pair_steps=log.sample_pairs[:kept], contacts_floor_steps=log.sample_floor[:kept],
            min_pair_distance_body=math.sqrt(log.min_d2) if N > 1 else math.inf,
            max_tracking_error=float(err.max()) if err.size else 0.0,
            max_tilt_deg=tilt,
            saturated_s=self.saturated * self.sc.physics.control_period, status=status, physics_wall_s=self.wall,
            physics_steps=log.steps, contact_check=scene.contact_check,
        )


def weak_motor_schedule(sc: Scenario, scene: SceneModel) -> list[tuple[int, int, float]]:
    """``sc.physics.weak_motor`` as ``(control sample, actuator id, factor)``, sorted by sample.

    The sample is the first one at or after the fault's ``start``.  InputError when a follower
    name is unknown, a motor number exceeds the body's actuators, or an actuator's gain is not
    a fixed one (then force = gain x control or motor state, and scaling the gain scales it).
    """
    out = []
    for w in sc.physics.weak_motor:
        if w.follower not in sc.follower_names:
            raise InputError(f"physics.weak_motor.follower: no follower named {w.follower!r}; "
                             f"followers: {list(sc.follower_names)}")
        i = sc.follower_names.index(w.follower)
        nu = scene.actuators.shape[1]
        if not 1 <= w.motor <= nu:
            raise InputError(f"physics.weak_motor.motor: a {scene.body} has actuators 1..{nu}, got {w.motor}")
        a = int(scene.actuators[i, w.motor - 1])
        if scene.model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED:
            raise InputError(f"physics.weak_motor: actuator {scene.model.actuator(a).name!r} has no fixed gain")
        k = max(0, math.ceil(w.start / sc.physics.control_period - 1e-9))
        out.append((k, a, float(w.factor)))
    return sorted(out)


def min_distance2(pos: np.ndarray, best: float = math.inf, block: int = _DIST_BLOCK) -> float:
    """Smallest squared distance between any two bodies over n steps: ``min(best, min_t,i<j |pos[t,i] - pos[t,j]|^2)``.

    ``pos`` [n, N, 3] holds the body centres of n steps.  Exact.  For at most
    ``_BRUTE_MAX_PAIRS`` pairs every pair's distance is formed at every step (one vectorised
    pass).  Above, the steps are cut into blocks of ``block``, and in each block the distance
    of pair (i, j) is bounded from below by ``d0_ij - r_i - r_j``: ``d0`` is the distance at the
    block's first step and ``r_i`` body i's largest excursion from it within the block.  A k-d
    tree of the first step gives its closest pair (which updates ``best``) and the pairs within
    ``sqrt(best) + 2 max r``, the only ones whose bound can be below ``best``; the pairs whose
    own bound is below it are evaluated step by step.  The cost is about N log N per block plus
    N per step instead of P = N (N - 1) / 2 per step, and the memory a few [block, N, 3] arrays
    (forming all pairs of a 1024-step chunk at N = 100 takes 120 MB).
    """
    n, N = pos.shape[:2]
    if n == 0 or N < 2:
        return best
    if N * (N - 1) // 2 <= _BRUTE_MAX_PAIRS:
        first, second = np.triu_indices(N, 1)
        d = pos[:, first] - pos[:, second]
        return min(best, float(np.einsum("tpi,tpi->tp", d, d).min()))
    nb = -(-n // block)
    if nb * block != n:  # pad with copies of the last step: it changes no minimum
        pos = np.concatenate([pos, np.repeat(pos[-1:], nb * block - n, axis=0)])
    pos = pos.reshape(nb, block, N, 3)
    excursion = pos - pos[:, :1]
    reach = np.sqrt(np.einsum("bsni,bsni->bsn", excursion, excursion).max(axis=1))  # [nb, N]
    import scipy.spatial  # here: only large swarms take this path

    for b in range(nb):
        p, r = pos[b], reach[b]
        tree = scipy.spatial.cKDTree(p[0])
        _, nearest = tree.query(p[0], k=2)
        d = p[0] - p[0, nearest[:, 1]]
        best = min(best, float(np.einsum("ni,ni->n", d, d).min()))
        # 1e-9 m of slack keeps rounding in the bounds from dropping a pair that reaches the minimum.
        limit = math.sqrt(best) + 1e-9
        near = tree.query_pairs(limit + 2.0 * float(r.max()), output_type="ndarray")
        if len(near) == 0:
            continue
        i, j = near[:, 0], near[:, 1]
        d = p[0, i] - p[0, j]
        keep = np.sqrt(np.einsum("ki,ki->k", d, d)) - r[i] - r[j] < limit
        if keep.any():
            d = p[:, i[keep]] - p[:, j[keep]]  # [block, K, 3]
            best = min(best, float(np.einsum("tki,tki->tk", d, d).min()))
    return best


class _StepLog:
    """Per-physics-step contacts and body poses, buffered and reduced in chunks.

    ``push`` records the current state into preallocated buffers: the body centres and, for
    quadrotors, the z-axis tilt cosines (one ``take`` call each), and the contacts.  With the
    sensors (scene mode "sensors") it copies their ``found`` values (one more ``take``); with the
    contact list it reads ``mjData.ncon`` and, only when MuJoCo found contacts, maps them to pairs
    and followers (:func:`~saar_mj.sim.scene.listed_contacts`).  A chunk holds at most ``_CHUNK``
    steps, fewer when the sensor values would exceed ``_SENSOR_BUFFER`` (large N).  Physics
    state number s belongs to control sample ``s // substeps`` (T samples).
    """

    def __init__(self, scene: SceneModel, T: int, substeps: int):
        N, P = scene.N, len(scene.pairs)
        self.scene = scene
        self.substeps = substeps
        self.sample_pairs = np.zeros(T, dtype=int)
        self.sample_floor = np.zeros(T, dtype=int)
        self._xpos = (scene.follower_body[:, None] * 3 + np.arange(3)).ravel()
        self._cos_tilt = scene.follower_body * 9 + 8  # R_zz in data.xmat
        self.tilt = scene.body == "quadrotor"  # a point mass is never turned
        self.sensors = scene.contact_check == "sensors"
        if self.sensors:
            self.chunk = max(16, min(_CHUNK, _SENSOR_BUFFER // max(1, P + N)))
            self._found = np.concatenate([scene.pair_sensor_adr, scene.floor_sensor_adr])
            self.found = np.empty((self.chunk, P + N))
            self.push = self._push_sensors
        else:
            self.chunk = _CHUNK
            self.step_pairs = np.zeros(self.chunk, dtype=int)  # pairs in contact, per buffered step
            self.step_floor = np.zeros(self.chunk, dtype=int)
            self.push = self._push_list
        self.pos = np.empty((self.chunk, N, 3))
        self.cos_tilt = np.empty((self.chunk, N))
        self.P, self.n = P, 0
        self.steps = 0
        self.pair_steps = np.zeros(P, dtype=int)
        self.any_pair_steps = 0
        self.floor_steps = 0
        self.min_d2 = math.inf
        self.min_cos_tilt = 1.0

    def _push_sensors(self, data: mujoco.MjData) -> None:
        n = self.n
        data.sensordata.take(self._found, out=self.found[n])
        data.xpos.take(self._xpos, out=self.pos[n].reshape(-1))
        if self.tilt:
            data.xmat.take(self._cos_tilt, out=self.cos_tilt[n])
        self.n = n + 1
        if self.n == self.chunk:
            self.flush()

    def _push_list(self, data: mujoco.MjData) -> None:
        n = self.n
        if data.ncon:
            pairs, floor = listed_contacts(self.scene, data.contact.geom)
            self.step_pairs[n], self.step_floor[n] = len(pairs), len(floor)
            self.pair_steps[pairs] += 1
        data.xpos.take(self._xpos, out=self.pos[n].reshape(-1))
        if self.tilt:
            data.xmat.take(self._cos_tilt, out=self.cos_tilt[n])
        self.n = n + 1
        if self.n == self.chunk:
            self.flush()

    def flush(self) -> None:
        n, P = self.n, self.P
        if n == 0:
            return
        if self.sensors:
            touching = self.found[:n] > 0
            pairs, floor = touching[:, :P].sum(axis=1), touching[:, P:].sum(axis=1)
            self.pair_steps += touching[:, :P].sum(axis=0)
        else:
            pairs, floor = self.step_pairs[:n].copy(), self.step_floor[:n].copy()
            self.step_pairs[:n] = 0
            self.step_floor[:n] = 0
        sample = (self.steps + np.arange(n)) // self.substeps
        np.maximum.at(self.sample_pairs, sample, pairs)
        np.maximum.at(self.sample_floor, sample, floor)
        self.any_pair_steps += int((pairs > 0).sum())
        self.floor_steps += int((floor > 0).sum())
        self.min_d2 = min_distance2(self.pos[:n], self.min_d2)
        if self.tilt:
            self.min_cos_tilt = min(self.min_cos_tilt, float(self.cos_tilt[:n].min()))
        self.steps += n
        self.n = 0
