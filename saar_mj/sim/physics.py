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
from .scene import SceneModel, build_model
from .tracking import filtered_acceleration, make_tracker

PROGRESS_EVERY = 0.1  # s of simulated time between progress callbacks
_CHUNK = 1024  # physics steps buffered before the per-step log is reduced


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
    ones).  ``progress(t)`` is called every ``PROGRESS_EVERY`` s of simulated time.  Ctrl-C
    stops the run with status "interrupted" and the samples computed so far.
    """
    substeps = substeps_per_control(sc)
    T = len(ref.t)
    if T < 1:
        raise InputError("the reference run has no samples")
    if T > 1 and not math.isclose(ref.dt, sc.physics.control_period, rel_tol=1e-9):
        raise InputError(f"the reference is sampled every {ref.dt:g} s; the physics needs one sample per "
                         f"control period ({sc.physics.control_period:g} s)")
    scene = scene if scene is not None else build_model(sc, body)
    if scene.body != body:
        raise InputError(f"the scene model has {scene.body} followers, not {body}")
    model = scene.model
    data = mujoco.MjData(model)
    tracker = make_tracker(scene)
    N = sc.N

    x_ref = sc.origin + ref.x  # [T, N, 3] world frame
    a_ref = filtered_acceleration(ref.v, sc.physics.control_period, tracker.accel_tau)
    leaders = sc.origin + ref.leaders
    pos_idx = scene.qpos_adr[:, None] + np.arange(3)
    quat_idx = scene.qpos_adr[:, None] + 3 + np.arange(4)
    data.qpos[pos_idx] = x_ref[0]
    data.qpos[quat_idx] = (1.0, 0.0, 0.0, 0.0)
    data.qvel[scene.qvel_adr[:, None] + np.arange(3)] = ref.v[0]
    tracker.reset(data, a_ref[0])

    body_pos = np.empty((T, N, 3))
    body_quat = np.empty((T, N, 4))
    log = _StepLog(scene, T, substeps)
    saturated = 0
    every = max(1, round(PROGRESS_EVERY / sc.physics.control_period))
    status, kept = "completed", 0  # kept: control samples recorded
    wall0 = time.perf_counter()
    try:
        for k in range(T):
            data.mocap_pos[scene.leader_mocap] = leaders[k]
            mujoco.mj_step1(model, data)
            data.qpos.take(pos_idx, out=body_pos[k])
            data.qpos.take(quat_idx, out=body_quat[k])
            log.push(data)
            kept = k + 1
            if kept == T:
                break
            saturated += tracker.update(data, x_ref[k], ref.v[k], a_ref[k])
            mujoco.mj_step2(model, data)
            for _ in range(substeps - 1):
                mujoco.mj_step1(model, data)
                log.push(data)
                mujoco.mj_step2(model, data)
            if progress is not None and k % every == 0:
                progress(float(ref.t[k]))
    except KeyboardInterrupt:
        status = "interrupted"
    wall = time.perf_counter() - wall0
    log.flush()

    body_pos, body_quat = body_pos[:kept], body_quat[:kept]
    err = np.linalg.norm(body_pos - x_ref[:kept], axis=2)
    per_pair = np.zeros((N, N), dtype=int)
    per_pair[scene.pairs[:, 0], scene.pairs[:, 1]] = log.pair_steps
    per_pair += per_pair.T
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, log.min_cos_tilt)))) if scene.body == "quadrotor" else 0.0
    return BodyRun(
        t=ref.t[:kept].copy(), body_pos=body_pos, body_quat=body_quat, tracking_error=err,
        contacts_pairs=log.any_pair_steps, contacts_floor=log.floor_steps, contact_steps_per_pair=per_pair,
        contacts_pair_steps=log.sample_pairs[:kept], contacts_floor_steps=log.sample_floor[:kept],
        min_pair_distance_body=math.sqrt(log.min_d2) if N > 1 else math.inf,
        max_tracking_error=float(err.max()) if err.size else 0.0,
        max_tilt_deg=tilt,
        saturated_s=saturated * sc.physics.control_period, status=status, physics_wall_s=wall,
        physics_steps=log.steps,
    )


class _StepLog:
    """Per-physics-step sensor readings and body poses, buffered and reduced in chunks.

    ``push`` copies the followers' ``found`` values, centres and z-axis tilt cosines of the
    current state into preallocated buffers (three ``take`` calls, no allocation).  Physics
    state number s belongs to control sample ``s // substeps`` (T samples).
    """

    def __init__(self, scene: SceneModel, T: int, substeps: int):
        N, P = scene.N, len(scene.pairs)
        self.substeps = substeps
        self.sample_pairs = np.zeros(T, dtype=int)
        self.sample_floor = np.zeros(T, dtype=int)
        self.pairs = scene.pairs
        self._found = np.concatenate([scene.pair_sensor_adr, scene.floor_sensor_adr])
        self._xpos = (scene.follower_body[:, None] * 3 + np.arange(3)).ravel()
        self._cos_tilt = scene.follower_body * 9 + 8  # R_zz in data.xmat
        self.found = np.empty((_CHUNK, P + N))
        self.pos = np.empty((_CHUNK, N, 3))
        self.cos_tilt = np.empty((_CHUNK, N))
        self.P, self.n = P, 0
        self.steps = 0
        self.pair_steps = np.zeros(P, dtype=int)
        self.any_pair_steps = 0
        self.floor_steps = 0
        self.min_d2 = math.inf
        self.min_cos_tilt = 1.0

    def push(self, data: mujoco.MjData) -> None:
        n = self.n
        data.sensordata.take(self._found, out=self.found[n])
        data.xpos.take(self._xpos, out=self.pos[n].reshape(-1))
        data.xmat.take(self._cos_tilt, out=self.cos_tilt[n])
        self.n = n + 1
        if self.n == _CHUNK:
            self.flush()

    def flush(self) -> None:
        n, P = self.n, self.P
        if n == 0:
            return
        touching = self.found[:n] > 0
        pairs, floor = touching[:, :P].sum(axis=1), touching[:, P:].sum(axis=1)
        sample = (self.steps + np.arange(n)) // self.substeps
        np.maximum.at(self.sample_pairs, sample, pairs)
        np.maximum.at(self.sample_floor, sample, floor)
        self.pair_steps += touching[:, :P].sum(axis=0)
        self.any_pair_steps += int((pairs > 0).sum())
        self.floor_steps += int((floor > 0).sum())
        if P:
            diff = self.pos[:n, self.pairs[:, 0]] - self.pos[:n, self.pairs[:, 1]]
            self.min_d2 = min(self.min_d2, float(np.einsum("tpi,tpi->tp", diff, diff).min()))
        self.min_cos_tilt = min(self.min_cos_tilt, float(self.cos_tilt[:n].min()))
        self.steps += n
        self.n = 0
