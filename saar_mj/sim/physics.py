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

After every ``mj_step1`` MuJoCo's warning counters are read; an instability, a bad control or
a full contact buffer (``FAULT_WARNINGS``) stops the run with status "physics-fault" and the
states before it (see :class:`BodyLoop`).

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
* ``wind``: a gust, an external force (N, world frame) on the listed followers' bodies through
  ``mjData.xfrc_applied`` from the first control sample at or after ``start`` to the first at or
  after ``end``.  Neither the trackers nor the body certificate are told; they see its effect in
  the measured states (and the certificate in the measured acceleration).

The body certificate (:mod:`saar_mj.sim.certificate`, ``[physics] body_filter``, on by default):
each control period the tracker forms its commanded accelerations from the measured states
(``tracker.command``), the certificate brings them into the body's realisable set and replaces
those of the agents whose braking barriers bind (``BodyCertificate.__call__``), and the tracker
turns them into actuator commands (``tracker.apply``): one compiled call,
:func:`~saar_mj.sim.control_step.control_period`, made in one place, :meth:`BodyLoop.act`, so the
closed loop of :mod:`saar_mj.sim.closed_loop` gets it too.  Off, the same call runs
``apply(command(...))``, the tracking law exactly as without a certificate.  Either way the
realised acceleration of every control period, ``(v(t + dt) - v(t)) / dt`` of the true body
velocities, is compared with the commanded one (``max_accel_error``); with the certificate on,
its prediction of every body's position one lag ahead is compared with where the body was then
(``body_filter_prediction_error``), and with the error per body its ``D`` allows
(``body_filter_lag_error``): ``body_filter_condition_held`` says whether the quadrotor guarantee's
condition held over the run.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

from ..errors import InputError
from ..saar.reference import ReferenceRun
from ..scenario import Scenario
from .certificate import BodyCertificate, body_bounds
from .certificate_threads import ThreadRows, certificate_threads
from .control_step import control_period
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
    contacts_pairs: int  # physics steps with any follower-follower contact (shells or body geoms)
    contacts_floor: int  # physics steps with any follower-floor contact
    contact_steps_per_pair: np.ndarray  # [N, N] physics steps with contact, per pair (symmetric)
    contacts_pair_steps: np.ndarray  # [T] pairs in contact, most in any physics step of sample k's period
    contacts_floor_steps: np.ndarray  # [T] followers on the floor, likewise
    min_pair_distance_body: float  # m, smallest body-centre distance over all physics steps
    max_tracking_error: float  # m
    max_tilt_deg: float  # largest angle of a body z axis from the vertical (0 for point masses)
    saturated_s: float  # s of control periods with any motor saturated (0 for point masses)
    status: str  # "completed", "interrupted" or "physics-fault" (a MuJoCo warning stopped the run)
    physics_wall_s: float  # s of wall time in the stepping loop
    physics_steps: int  # physics states checked: the steps taken plus the final state
    contact_check: str = "sensors"  # how contacts were counted: "sensors" or "contact-list"
    body_filter: bool = False  # the body certificate was on
    body_filter_override: np.ndarray | None = None  # [T, N] ||a - a_nominal|| of the period from sample k, m/s^2
    body_filter_active_s: float = 0.0  # s of control periods in which a barrier bound or a backup braked
    body_filter_max_override: float = 0.0  # m/s^2, largest ||a - a_nominal||
    body_filter_backup_steps: int = 0  # control periods with a backup brake
    body_filter_distance: float | None = None  # m, the certificate's pair distance D
    body_filter_alpha: float | None = None  # m/s^2, the bodies' smallest braking bound over all directions
    body_filter_lag: float | None = None  # s, the lag the certificate predicts over
    max_accel_error: float = 0.0  # m/s^2, largest ||realised - commanded acceleration|| over control periods
    max_accel_change_lag: float | None = None  # m/s^2, largest change of the realised acceleration within one lag
    body_filter_wall_s: float = 0.0  # s of wall time in the compiled control periods with the certificate (law and commands included)
    control_wall_s: np.ndarray | None = None  # [periods] s of wall time in each compiled control period, certificate on or off
    mujoco_wall_s: np.ndarray | None = None  # [periods] s in mj_step1 and mj_step2 of each (the certificate is set against it)
    body_filter_projected_s: float = 0.0  # s of control periods in which it only brought commands into U
    body_filter_start_outside: int | None = None  # pairs and floors outside the safe set at the first period
    body_filter_prediction_error: float | None = None  # m, largest ||p(t + lag) - p^|| (None: no lag or off)
    body_filter_lag_error: float | None = None  # m, the prediction error per body that D allows
    body_filter_condition_held: bool | None = None  # prediction error <= lag error: the quadrotor guarantee's condition
    stop_reason: str | None = None  # why the run stopped early (None when completed)


# MuJoCo's warnings that stop a run (mjData.warning): each means the physics can no longer be
# trusted.  A bad qpos, qvel or qacc makes MuJoCo reset mjData (every body back at its start,
# time 0); a bad control zeroes every control of that step; a full contact or constraint buffer
# drops contacts, so the check would miss some.  mjWARN_INERTIA (a singular mass matrix) is
# an instability too.  Only mjWARN_VGEOMFULL (visualisation) is left out.
FAULT_WARNINGS = {
    mujoco.mjtWarning.mjWARN_BADQPOS: "instability (bad qpos; MuJoCo reset the state)",
    mujoco.mjtWarning.mjWARN_BADQVEL: "instability (bad qvel; MuJoCo reset the state)",
    mujoco.mjtWarning.mjWARN_BADQACC: "instability (bad qacc; MuJoCo reset the state)",
    mujoco.mjtWarning.mjWARN_BADCTRL: "bad control (MuJoCo zeroed every control of the step)",
    mujoco.mjtWarning.mjWARN_CONTACTFULL: "contact buffer full (contacts were dropped)",
    mujoco.mjtWarning.mjWARN_CNSTRFULL: "constraint buffer full",
    mujoco.mjtWarning.mjWARN_INERTIA: "singular mass matrix",
}


class PhysicsFault(Exception):
    """A MuJoCo warning in ``FAULT_WARNINGS`` was raised; the state it concerns is not recorded.

    ``reason`` names the warning, MuJoCo's own text and the follower concerned where the
    warning's index points to one; ``t`` is the simulated time of the last recorded state.
    """

    def __init__(self, reason: str, t: float):
        super().__init__(reason)
        self.reason, self.t = reason, t


ProgressFn = Callable[[float], None]


def substeps_per_control(sc: Scenario) -> int:
    """Physics steps per control period; InputError unless it is a positive whole number."""
    ratio = sc.physics.control_period / sc.physics.timestep
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise InputError(f"physics.control_period ({sc.physics.control_period:g} s) must be a whole multiple "
                         f"of physics.timestep ({sc.physics.timestep:g} s), got a ratio of {ratio:.6g}")
    return int(round(ratio))


def simulate_bodies(sc: Scenario, ref: ReferenceRun, body: str, progress: ProgressFn | None = None,
                    scene: SceneModel | None = None, body_filter: bool | None = None) -> BodyRun:
    """Let bodies of type ``body`` track the reference ``ref`` and count their shells' contacts.

    ``ref`` must be sampled every ``sc.physics.control_period`` (InputError otherwise).  The
    followers start on the reference: position ``origin + x[0]``, velocity ``v[0]``, and
    quadrotors turned and spinning for the reference's initial acceleration (see
    :meth:`QuadrotorTracker.reset <saar_mj.sim.tracking.QuadrotorTracker.reset>`).  ``scene`` is a prebuilt
    :class:`SceneModel` of ``sc`` and ``body`` (built here when None; tests pass edited
    ones; it is left as it was given).  ``progress(t)`` is called every ``PROGRESS_EVERY`` s of
    simulated time.  Ctrl-C stops the run with status "interrupted" and the samples computed so
    far; a MuJoCo warning of ``FAULT_WARNINGS`` (or a MuJoCo error) with status "physics-fault",
    the samples before it and the reason in ``stop_reason``.  The faults in ``sc.physics``
    (measurement noise, weakened motors; see the module docstring) are applied; a weak motor is
    switched on at the first control sample at or after its ``start``.  ``body_filter`` (default: the scene's
    ``physics.body_filter``) switches the body certificate.
    """
    substeps_per_control(sc)
    T = len(ref.t)
    if T < 1:
        raise InputError("the reference run has no samples")
    if T > 1 and not math.isclose(ref.dt, sc.physics.control_period, rel_tol=1e-9):
        raise InputError(f"the reference is sampled every {ref.dt:g} s; the physics needs one sample per "
                         f"control period ({sc.physics.control_period:g} s)")
    bodies = BodyLoop(sc, body, T, scene, body_filter)
    x_ref = sc.origin + ref.x  # [T, N, 3] world frame
    a_ref = filtered_acceleration(ref.v, sc.physics.control_period, bodies.tracker.accel_tau)
    leaders = sc.origin + ref.leaders
    bodies.place(x_ref[0], ref.v[0], a_ref[0])
    every = max(1, round(PROGRESS_EVERY / sc.physics.control_period))
    status, reason = "completed", None
    try:
        for k in range(T):
            bodies.sense(k, leaders[k])
            if k == T - 1:
                break
            bodies.act(x_ref[k], ref.v[k], a_ref[k])
            if progress is not None and k % every == 0:
                progress(float(ref.t[k]))
    except KeyboardInterrupt:
        status, reason = "interrupted", "interrupted by the user"
    except PhysicsFault as fault:
        status, reason = "physics-fault", fault.reason
    finally:
        bodies.restore()
    return bodies.result(ref.t, x_ref, status, reason)


class BodyLoop:
    """The followers' bodies, their trackers and the contact log, advanced one control period at a time.

    One period k is :meth:`sense` (the weak-motor switches due at k, the leaders' mocap bodies
    moved to ``leaders`` [M, 3] (world), ``mj_step1`` and the record of sample k), then,
    optionally, :meth:`measured` (what the trackers measure of the bodies this period), then
    :meth:`act` (the trackers' update for the targets to follow, held over the period, and the
    period's physics steps).  :func:`simulate_bodies` drives it from a precomputed reference;
    :mod:`saar_mj.sim.closed_loop` from the SAAR controller running on the measurements.  Call
    :meth:`restore` when the run ends (it gives the model its healthy actuator gains back), then
    :meth:`result`.  With ``body_filter`` (default: the scene's ``physics.body_filter``) the body
    certificate filters the trackers' commanded accelerations in :meth:`act`; the wind fault
    blows from :meth:`sense`.

    After every ``mj_step1`` MuJoCo's warning counters are read (one byte comparison); a warning
    of ``FAULT_WARNINGS`` (or a MuJoCo error) raises :class:`PhysicsFault` from :meth:`sense` or
    :meth:`act` before the state it concerns is recorded, so what was recorded is the run up to
    that time; drivers catch it and end the run with status "physics-fault".
    """

    def __init__(self, sc: Scenario, body: str, T: int, scene: SceneModel | None = None,
                 body_filter: bool | None = None):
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
        self.gust = wind_schedule(sc, scene, T)  # the followers the wind pushes and, per period, whether it blows
        self.gust_bodies = scene.follower_body[self.gust.followers]
        self.gust_force = np.asarray(sc.physics.wind.force, dtype=float)
        self.blowing = False
        self.body_filter = sc.physics.body_filter if body_filter is None else bool(body_filter)
        self.bounds = body_bounds(self.tracker, sc.physics.control_period)
        # the certificate logs p^ and the override of each period and tallies the periods it acted in
        self.cert = BodyCertificate(self.bounds, sc.d_s, N, periods=T) if self.body_filter else None
        threads = certificate_threads(sc.physics.certificate_threads, N, body) if self.cert is not None else 1
        self.threads = ThreadRows(N, threads) if threads > 1 else None  # the certificate's threads (None: serial)
        # followers whose command the certificate changed in the last act (its buffer)
        self.changed = self.cert._rows if self.cert is not None else np.zeros(N, dtype=bool)
        self.control_wall = np.zeros(T)  # s in the compiled control period k, with the certificate or without
        self.mujoco_wall = np.zeros(T)  # s in MuJoCo's mj_step1 and mj_step2 of period k
        self.a_cmd = np.zeros((T, N, 3))  # commanded accelerations of the period from sample k
        self.a_real = np.zeros((T, N, 3))  # realised: the true velocity change over that period / dt
        self.a_last = np.zeros((N, 3))  # the realised acceleration of the last period
        self._vel_idx = scene.qvel_adr[:, None] + np.arange(3)
        self._vel0 = np.empty((N, 3))
        self.k = 0  # the current control period
        self._warnings = self.data.warning.number  # a view of MuJoCo's warning counters
        self._no_warnings = self._warnings.tobytes()

    def place(self, x: np.ndarray, v: np.ndarray, a: np.ndarray | None) -> None:
        """Put the followers at positions ``x`` [N, 3] (world) with velocities ``v``, upright, and
        trim the trackers for the acceleration ``a`` (see the trackers' ``reset``); with ``physics.start =
        "hover"`` at rest and hovering instead."""
        if self.sc.physics.start == "hover":
            v, a = np.zeros_like(v), None
        elif self.sc.physics.start == "safe":
            v, a = safe_start_factor(self.bounds, self.sc.d_s, x, v) * v, None
        data = self.data
        data.qpos[self.pos_idx] = x
        data.qpos[self.quat_idx] = (1.0, 0.0, 0.0, 0.0)
        data.qvel[self.scene.qvel_adr[:, None] + np.arange(3)] = v
        self.tracker.reset(data, a)
        if self.cert is not None:  # the delay model's buffer: the acceleration the trim realises
            self.cert.reset(None if a is None else trimmed_acceleration(self.tracker, a))

    def sense(self, k: int, leaders: np.ndarray) -> None:
        """Start control period k: faults due, leaders at ``leaders`` [M, 3], kinematics, sample k."""
        wall0 = time.perf_counter()
        model, data = self.model, self.data
        if k >= self.fault_next:
            for kf, a, factor in self.faults:
                if kf == k:
                    model.actuator_gainprm[a, 0] *= factor
            self.fault_next = next((kf for kf, _, _ in self.faults if kf > k), len(self.body_pos))
        if self.gust.blows[k] != self.blowing:
            self.blowing = bool(self.gust.blows[k])
            data.xfrc_applied[self.gust_bodies, :3] = self.gust_force if self.blowing else 0.0
        self.k = k
        data.mocap_pos[self.scene.leader_mocap] = leaders
        step0 = time.perf_counter()
        try:
            mujoco.mj_step1(model, data)
        except mujoco.FatalError as err:  # e.g. MuJoCo's stack ran out of arena memory
            self._fault(err)
        self.mujoco_wall[k] = time.perf_counter() - step0
        if self._warnings.tobytes() != self._no_warnings:
            self._fault()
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
        """Track position ``x``, velocity ``v`` and acceleration ``a`` [N, 3] (world) over the period:
        the tracking law's commanded accelerations, filtered by the body certificate when it is on,
        become actuator commands."""
        wall0 = time.perf_counter()
        model, data, k = self.model, self.data, self.k
        cut, applied = control_period(self.tracker, self.cert, data, x, v, a, self.threads)
        spent = time.perf_counter() - wall0
        self.control_wall[k] = spent
        self.saturated += cut
        self.a_cmd[k] = applied
        if k == 0 and self.cert is not None and self.cert.start_outside:
            warn_start_outside(self.cert.start_outside)
        data.qvel.take(self._vel_idx, out=self._vel0)
        step0 = time.perf_counter()
        try:
            mujoco.mj_step2(model, data)
            for _ in range(self.substeps - 1):
                mujoco.mj_step1(model, data)
                if self._warnings.tobytes() != self._no_warnings:
                    self._fault()
                self.mujoco_wall[k] += time.perf_counter() - step0
                self.log.push(data)
                step0 = time.perf_counter()
                mujoco.mj_step2(model, data)
        except mujoco.FatalError as err:
            self._fault(err)
        self.mujoco_wall[k] += time.perf_counter() - step0
        self.a_last = self.a_real[k]
        data.qvel.take(self._vel_idx, out=self.a_last)
        self.a_last -= self._vel0
        self.a_last /= self.sc.physics.control_period
        self.wall += time.perf_counter() - wall0

    def _fault(self, error: Exception | None = None) -> None:
        """Raise :class:`PhysicsFault` for a MuJoCo error, or for the first warning of
        ``FAULT_WARNINGS`` that was counted (other warnings are accepted once)."""
        number = self._warnings
        if error is not None:
            t = self.sc.physics.control_period * max(0, self.kept - 1)
            raise PhysicsFault(f"MuJoCo {mujoco.__version__} error after t = {t:.6g} s: {error}", t) from error
        for kind, what in FAULT_WARNINGS.items():
            if number[int(kind)]:
                info = int(self.data.warning[int(kind)].lastinfo)
                where = self._owner(kind, info)
                t = self.sc.physics.control_period * max(0, self.kept - 1)
                raise PhysicsFault(f"MuJoCo warning after t = {t:.6g} s: {what}{where}; MuJoCo {mujoco.__version__}: "
                                   f"{mujoco.mju_warningText(kind, info)}", t)
        self._no_warnings = number.tobytes()  # only warnings that do not stop the run

    def _owner(self, kind, info: int) -> str:
        """", follower fK" where the warning's index (a dof or an actuator) belongs to follower K."""
        scene = self.scene
        if kind == mujoco.mjtWarning.mjWARN_BADQPOS:  # a qpos index: 7 per free joint
            hit = np.nonzero((scene.qpos_adr <= info) & (info < scene.qpos_adr + 7))[0]
        elif kind in (mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC):  # a dof: 6 per joint
            hit = np.nonzero((scene.qvel_adr <= info) & (info < scene.qvel_adr + 6))[0]
        elif kind == mujoco.mjtWarning.mjWARN_BADCTRL:
            hit = np.nonzero(np.any(scene.actuators == info, axis=1))[0]
        else:
            return ""
        return f", follower f{hit[0] + 1}" if len(hit) else ""

    def restore(self) -> None:
        self.model.actuator_gainprm[self.fault_acts] = self.healthy_gain
        self.data.xfrc_applied[:] = 0.0

    def result(self, t: np.ndarray, x_followed: np.ndarray, status: str, stop_reason: str | None = None) -> BodyRun:
        """The run so far; ``x_followed`` [>= kept, N, 3] the positions the trackers were handed (world)."""
        self.log.flush()
        log, scene, kept, N = self.log, self.scene, self.kept, self.sc.N
        body_pos, body_quat = self.body_pos[:kept], self.body_quat[:kept]
        err = np.linalg.norm(body_pos - x_followed[:kept], axis=2)
        per_pair = np.zeros((N, N), dtype=int)
        per_pair[scene.pairs[:, 0], scene.pairs[:, 1]] = log.pair_steps
        per_pair += per_pair.T
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, log.min_cos_tilt)))) if scene.body == "quadrotor" else 0.0
        periods = max(kept - 1, 0)  # control periods simulated (the last sample has none)
        accel_err = self.a_real[:periods] - self.a_cmd[:periods]
        max_accel_error = float(np.sqrt(np.einsum("tni,tni->tn", accel_err, accel_err)).max()) if accel_err.size else 0.0
        bounds, dt, cert = self.bounds, self.sc.physics.control_period, self.cert
        override = cert.log_override[:kept].copy() if cert is not None else np.zeros((kept, N))
        active, projected, backups = cert.acted if cert is not None else (0, 0, 0)
        prediction_error = lag_error = None
        if cert is not None and cert.M > 0:
            lag_error = bounds.lag_error
            M = cert.M
            miss = body_pos[M:] - cert.log_p[:max(kept - M, 0)]  # p(t_k + lag) - p^ of period k
            prediction_error = float(np.sqrt(np.einsum("tni,tni->tn", miss, miss)).max()) if miss.size else 0.0
        return BodyRun(
            t=t[:kept].copy(), body_pos=body_pos, body_quat=body_quat, tracking_error=err,
            contacts_pairs=log.any_pair_steps, contacts_floor=log.floor_steps, contact_steps_per_pair=per_pair,
            contacts_pair_steps=log.sample_pairs[:kept], contacts_floor_steps=log.sample_floor[:kept],
            min_pair_distance_body=math.sqrt(log.min_d2) if N > 1 else math.inf,
            max_tracking_error=float(err.max()) if err.size else 0.0,
            max_tilt_deg=tilt,
            saturated_s=self.saturated * self.sc.physics.control_period, status=status, physics_wall_s=self.wall,
            physics_steps=log.steps, contact_check=scene.contact_check, stop_reason=stop_reason,
            body_filter=self.body_filter, body_filter_override=override, body_filter_active_s=active * dt,
            body_filter_max_override=float(override.max()) if override.size else 0.0,
            body_filter_backup_steps=backups, body_filter_distance=bounds.distance(self.sc.d_s),
            body_filter_alpha=bounds.alpha, body_filter_lag=bounds.lag, max_accel_error=max_accel_error,
            max_accel_change_lag=max_change_within(self.a_real[:periods], bounds.lag, dt),
            body_filter_wall_s=float(self.control_wall.sum()) if cert is not None else 0.0, control_wall_s=self.control_wall[:periods].copy(),
            mujoco_wall_s=self.mujoco_wall[:periods].copy(),
            body_filter_projected_s=projected * dt,
            body_filter_start_outside=None if self.cert is None else self.cert.start_outside,
            body_filter_prediction_error=prediction_error, body_filter_lag_error=lag_error,
            body_filter_condition_held=None if lag_error is None else bool(prediction_error <= lag_error),
        )


def warn_start_outside(count: int) -> None:
    """The one line a run prints at its first control period when ``count`` pairs and bodies above the floor
    start outside the body certificate's safe set (the run's ``body_filter_start_outside``)."""
    print(f"saar-mj: warning: at t = 0 {count} pair(s) or floor barrier(s) start outside the body certificate's "
          f"safe set (h < 0); its guarantee does not cover this run (physics.start = \"safe\" or \"hover\" "
          f"starts inside it)", file=sys.stderr, flush=True)


def safe_start_factor(bounds, d_s: float, x: np.ndarray, v: np.ndarray) -> float:
    """``physics.start = "safe"``: the largest factor lam in [0, 1] such that bodies at positions ``x`` [N, 3]
    moving with ``lam v`` can all come to rest apart: each body coasting for one lag and then braking at
    ``alpha`` (its smallest braking bound over all directions) stops within half the gap ``min_j ||x_i - x_j||
    - D`` to its nearest neighbour and above the floor's ``D_floor``.  Then every pair is at least ``D`` apart
    all the way to rest, an answer for the whole swarm at once.  The same factor with the certificate on
    or off; 0 where some pair starts closer than D."""
    x, v = np.asarray(x, dtype=float), np.asarray(v, dtype=float)
    D, alpha, lag = bounds.distance(d_s), bounds.alpha, bounds.lag
    room = x[:, 2] - (bounds.floor_z + bounds.floor_distance(d_s))  # m each body may travel before it stops
    if len(x) > 1:
        gap = np.sqrt(((x[:, None] - x[None]) ** 2).sum(axis=2))
        np.fill_diagonal(gap, np.inf)
        room = np.minimum(room, (gap.min(axis=1) - D) / 2)
    if (room <= 0).any():
        return 0.0
    # the speed s that coasts lag s and brakes s^2 / (2 alpha) within the room: s^2 / (2 alpha) + lag s = room
    stop_speed = alpha * (np.sqrt(lag**2 + 2 * room / alpha) - lag)
    speed = np.sqrt((v**2).sum(axis=1))
    moving = speed > 0
    return float(min(1.0, (stop_speed[moving] / speed[moving]).min())) if moving.any() else 1.0


@dataclass(frozen=True)
class _Gust:
    followers: np.ndarray  # follower indices the wind pushes
    blows: np.ndarray  # [T] bool, per control period


def wind_schedule(sc: Scenario, scene: SceneModel, T: int) -> _Gust:
    """``sc.physics.wind`` as the followers it pushes and, per control sample, whether it blows.

    It blows in the periods from the first sample at or after ``start`` up to (not including) the
    first at or after ``end``.  InputError for an unknown follower name.
    """
    w = sc.physics.wind
    names = w.followers if w.followers else sc.follower_names
    for name in names:
        if name not in sc.follower_names:
            raise InputError(f"physics.wind.followers: no follower named {name!r}; followers: {list(sc.follower_names)}")
    who = np.array([sc.follower_names.index(name) for name in names], dtype=int)
    blows = np.zeros(T, dtype=bool)
    if w.active:
        dt = sc.physics.control_period
        k0 = max(0, math.ceil(w.start / dt - 1e-9))
        k1 = max(0, math.ceil(w.end / dt - 1e-9)) if math.isfinite(w.end) else T
        blows[k0:k1] = True
    return _Gust(who, blows)


def trimmed_acceleration(tracker, a: np.ndarray) -> np.ndarray:
    """The acceleration [N, 3] a body trimmed for ``a`` by ``tracker.reset`` realises: ``a`` after the
    tracker's force limits (the quadrotor's weight-first limit, the point mass's force box)."""
    F = tracker.mass * np.array(a, dtype=float)
    F[:, 2] += tracker.mass * tracker.gravity
    if tracker.scene.body == "quadrotor":
        tracker._limit_force(F)
    else:
        np.clip(F, -tracker.f_max, tracker.f_max, out=F)
    F /= tracker.mass
    F[:, 2] -= tracker.gravity
    return F


def max_change_within(a: np.ndarray, lag: float, dt: float) -> float | None:
    """Largest ``||a[k + s] - a[k]||`` over ``0 < s <= lag / dt`` (``a`` [T, N, 3]); None without a lag."""
    if lag <= 0.0:
        return None
    best = 0.0
    for s in range(1, min(len(a) - 1, int(math.ceil(lag / dt))) + 1):
        d = a[s:] - a[:-s]
        best = max(best, float(np.einsum("tni,tni->tn", d, d).max()))
    return math.sqrt(best)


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
        self._push_poses(data, n)

    def _push_list(self, data: mujoco.MjData) -> None:
        n = self.n
        if data.ncon:
            pairs, floor = listed_contacts(self.scene, data.contact.geom)
            self.step_pairs[n], self.step_floor[n] = len(pairs), len(floor)
            self.pair_steps[pairs] += 1
        self._push_poses(data, n)

    def _push_poses(self, data: mujoco.MjData, n: int) -> None:
        """Sample n's body positions (and tilts); the chunk is flushed when it is full."""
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
