"""Low-level tracking loops: reference position, velocity and acceleration in, actuator commands out.

Both trackers work on all N followers at once (arrays [N, 3], world frame, SI units) and read
the physical parameters they need (mass, inertia, rotor layout, thrust range, the actuators'
gain and the motors' lag, see :func:`motor_model`) from the compiled model, so the model files
in ``assets/`` are their only source.  The interface::

    tracker = make_tracker(scene)
    tracker.reset(data, a0)                   # initial attitude and actuator states
    saturated = tracker.update(data, x, v, a)  # writes data.ctrl; True if the request was cut

``update`` expects the kinematics of the current state in ``data`` (call it between
``mj_step1`` and ``mj_step2``, or after ``mj_forward``).  It is the two halves of the law::

    acc = tracker.command(data, x, v, a)       # commanded accelerations [N, 3], m/s^2 (no gravity)
    saturated = tracker.apply(data, acc, rows)  # forces / rotor thrusts for them

``command`` measures (noise included; the measurement is kept in ``tracker.pos`` and
``tracker.vel``) and forms the commanded acceleration; ``apply`` turns it into actuator
commands.  Between the two the body certificate (:mod:`saar_mj.sim.certificate`) may replace
the rows ``rows`` (a boolean mask) of ``acc``; the other rows are applied from the tracking
law's own numbers, so ``apply(data, command(...), None)`` is ``update`` exactly.

Measurement noise (``make_tracker(scene, noise)``, a :class:`MeasurementNoise`): what a tracker
*measures* of each follower, its position and linear velocity, gets white Gaussian noise at
every update; the attitude and angular velocity of the quadrotor stay exact (an onboard IMU
is far better than external position sensing).  The state in ``data`` is never touched.

The reference acceleration is not differentiated inside the trackers: the caller passes the
derivative of the reference velocity through a first-order low-pass of time constant
``accel_tau`` (see :func:`filtered_acceleration`), because the SAAR reference contains the
derivative of a QP output with a high-gain boundary layer, which finite differences amplify.
The point mass uses 5 ms (its forces are unbounded, so a short filter keeps the feed-forward
in step with the reference), the quadrotor its motors' time constant (20 ms in
``assets/quadrotor.xml``: anything faster only feeds single-sample spikes into a saturated mixer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from ..errors import InputError
from ..saar.jit import AVAILABLE, njit_with
from .scene import SceneModel

_LAGS = (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))  # first-order lags, tau = dynprm[0]


@dataclass(frozen=True)
class MotorModel:
    """One follower's actuators as the compiled model states them.

    Actuator k applies the force ``gain[k] * s_k`` along its transmission (the gear), where
    ``s_k`` is its control ``ctrl_k`` itself, or, for a motor with a first-order lag (dyntype
    ``filter`` or ``filterexact``), its state ``tau ds_k/dt = ctrl_k - s_k``.  The controls are
    limited to ``[ctrl_min[k], ctrl_max[k]]`` (+-inf where not limited).  Every follower's
    actuators are the same (checked by :func:`motor_model`).
    """

    gain: np.ndarray  # [nu] force per unit of control (actuator_gainprm[:, 0]), N (or N m) per unit
    tau: float  # s, the motors' common time constant (actuator_dynprm[:, 0]); 0 without dynamics
    ctrl_min: np.ndarray  # [nu] lower end of each control's range
    ctrl_max: np.ndarray  # [nu] upper end


def motor_model(scene: SceneModel) -> MotorModel:
    """Read the actuators' gain, lag and control range from ``scene.model`` (see :class:`MotorModel`).

    InputError, naming the actuator and the model field, where an actuator is not of the form
    the trackers invert (a fixed gain, no bias, no dynamics or a first-order lag), the motors'
    lags differ, or one follower's actuators differ from another's.  The trackers, and anything
    else that needs the motors' figures, read them here, so the model file is their only source.
    """
    model = scene.model
    acts = scene.actuators

    def bad(a: int, field: str, what: str) -> InputError:
        return InputError(f"the {scene.body} model ({scene.body}.xml in assets/): actuator "
                          f"{model.actuator(int(a)).name!r}, field {field}: {what}")

    for a in acts.ravel():
        if int(model.actuator_gaintype[a]) != int(mujoco.mjtGain.mjGAIN_FIXED):
            raise bad(a, "gaintype", "must be fixed (force = gain x control)")
        if int(model.actuator_biastype[a]) != int(mujoco.mjtBias.mjBIAS_NONE):
            raise bad(a, "biastype", "must be none")
        if int(model.actuator_dyntype[a]) not in (int(mujoco.mjtDyn.mjDYN_NONE), *_LAGS):
            raise bad(a, "dyntype", "must be none, filter or filterexact")
        if model.actuator_gainprm[a, 0] == 0:
            raise bad(a, "gainprm", "a zero gain cannot be inverted")
    first = acts[0]
    lag = np.isin(model.actuator_dyntype[first], _LAGS)
    taus = np.where(lag, model.actuator_dynprm[first, 0], 0.0)
    if np.ptp(taus) > 0:
        raise bad(first[int(np.argmax(taus))], "dynprm", f"the motors' time constants differ: {taus.tolist()} s")
    limited = model.actuator_ctrllimited[first].astype(bool)
    lo = np.where(limited, model.actuator_ctrlrange[first, 0], -np.inf)
    hi = np.where(limited, model.actuator_ctrlrange[first, 1], np.inf)
    for row in acts[1:]:
        for field, value in (("gainprm", model.actuator_gainprm[:, 0]), ("dynprm", model.actuator_dynprm[:, 0]),
                             ("dyntype", model.actuator_dyntype), ("ctrlrange", model.actuator_ctrlrange),
                             ("ctrllimited", model.actuator_ctrllimited)):
            if not np.array_equal(value[row], value[first]):
                k = int(np.flatnonzero(np.any((value[row] != value[first]).reshape(len(row), -1), axis=1))[0])
                raise bad(row[k], field, f"differs from {model.actuator(int(first[k])).name!r} (followers must be alike)")
    return MotorModel(gain=model.actuator_gainprm[first, 0].copy(), tau=float(taus[0]), ctrl_min=lo, ctrl_max=hi)


def filtered_acceleration(v: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """Low-passed derivative of sampled velocities ``v`` [T, ...] (period ``dt`` s), m/s^2.

    ``a[k] = a[k-1] + dt / (tau + dt) * ((v[k] - v[k-1]) / dt - a[k-1])`` (backward-Euler
    first-order filter of time constant ``tau`` s), started at the first difference so that a
    smooth reference has no start-up transient.  Causal: ``a[k]`` uses samples up to ``k``.
    """
    if len(v) < 2:
        return np.zeros_like(v)
    u = np.empty_like(v)
    u[1:] = np.diff(v, axis=0) / dt
    u[0] = u[1]
    alpha = dt / (tau + dt)
    keep = 1.0 - alpha
    a = np.empty_like(u)
    a[0] = alpha * u[0] + keep * u[0]
    scaled = alpha * u  # a[k] = alpha u[k] + (1 - alpha) a[k-1], in the order lfilter rounds it
    for k in range(1, len(u)):
        np.multiply(a[k - 1], keep, out=a[k])
        a[k] += scaled[k]
    return a


class MeasurementNoise:
    """White Gaussian noise on measured positions (std ``position`` m) and velocities (``velocity`` m/s).

    :meth:`draw` returns the next ``(dp, dv)`` pair, arrays [N, 3], independent across
    followers, axes and calls.  The draws come from ``numpy.random.default_rng(seed)`` in
    blocks of ``BLOCK`` calls (one generator call per block, so the per-update cost is an
    index), always in the same order: the same seed gives the same sequence.
    """

    BLOCK = 1024

    def __init__(self, N: int, position: float, velocity: float, seed: int):
        if position < 0 or velocity < 0:
            raise ValueError(f"noise standard deviations must be non-negative, got {position}, {velocity}")
        self.N = N
        self.rng = np.random.default_rng(seed)
        self._std = np.array([position, velocity]).reshape(1, 2, 1, 1)
        self._buf = np.empty((0, 2, N, 3))
        self._k = 0

    @classmethod
    def from_settings(cls, settings, N: int) -> "MeasurementNoise | None":
        """From a :class:`saar_mj.scenario.MeasurementNoise`; None when it adds no noise."""
        if not settings.active:
            return None
        return cls(N, settings.position, settings.velocity, settings.seed)

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        if self._k == len(self._buf):
            self._buf = self.rng.standard_normal((self.BLOCK, 2, self.N, 3)) * self._std
            self._k = 0
        b = self._buf[self._k]
        self._k += 1
        return b[0], b[1]


class _Tracker:
    """State access shared by the trackers (index arrays into qpos, qvel, xpos, xmat, ctrl)."""

    accel_tau: float  # s, time constant of the acceleration feed-forward filter
    motors: MotorModel  # the actuators' gain, lag and control range, from the model

    def __init__(self, scene: SceneModel, noise: MeasurementNoise | None = None, motors: MotorModel | None = None):
        self.scene = scene
        self.noise = noise  # added to the measured position and linear velocity at every update
        self.motors = motor_model(scene) if motors is None else motors  # what the law inverts
        model = scene.model
        self.N = scene.N
        self.gravity = float(-model.opt.gravity[2])  # m/s^2
        self.mass = float(model.body_mass[scene.follower_body[0]])  # kg
        self._xpos = scene.follower_body[:, None] * 3 + np.arange(3)  # flat indices into data.xpos
        self._xmat = scene.follower_body[:, None] * 9 + np.arange(9)
        self._vel = scene.qvel_adr[:, None] + np.arange(3)  # world-frame linear velocity
        self._ctrl = scene.actuators
        self.ctrl = np.zeros(scene.actuators.shape)
        self._drawn = None  # the noise draw measure() took for the next update
        self.pos = np.zeros((self.N, 3))  # measured positions of the last command, world, m
        self.vel = np.zeros((self.N, 3))  # measured linear velocities, world, m/s
        self.acc = np.zeros((self.N, 3))  # the last commanded accelerations, m/s^2 (gravity not included)
        self._zero_noise = np.zeros((self.N, 3))  # the measurement error without noise

    def _noise(self) -> tuple[np.ndarray, np.ndarray]:
        """This update's measurement error (dp, dv) [N, 3]: the draw :meth:`measure` took, else a new one."""
        drawn, self._drawn = self._drawn, None
        return drawn if drawn is not None else self.noise.draw()

    def measure(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Positions and linear velocities [N, 3] (world) as the tracker measures them, noise
        included; the next :meth:`update` measures through the same noise draw (one measurement
        per control period, shared by the caller and the tracker)."""
        pos, vel = data.xpos.take(self._xpos), data.qvel.take(self._vel)
        if self.noise is not None:
            self._drawn = self._noise()
            pos += self._drawn[0]
            vel += self._drawn[1]
        return pos, vel

    def _write(self, data: mujoco.MjData) -> None:
        data.ctrl[self._ctrl] = self.ctrl

    def update(self, data: mujoco.MjData, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> bool:
        """Actuator commands for references ``x, v, a`` [N, 3]: ``apply(command(...))``; True if any were cut."""
        return self.apply(data, self.command(data, x, v, a))

    def reset(self, data: mujoco.MjData, a: np.ndarray | None = None) -> None:
        """Prepare the initial state for the reference acceleration ``a`` [N, 3] (nothing here)."""

    def attitude(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The attitude state of the last :meth:`command` (R [N, 3, 3], qv [N, 6], mjData.act); None here."""
        return None


class PointMassTracker(_Tracker):
    """PD plus feed-forward on a point mass, gravity compensated.

    Commanded acceleration ``acc = a_ref + w^2 (x_ref - x) + 2 zeta w (v_ref - v)`` (a critically
    damped error of natural frequency ``w``, rad/s), force ``F = m (acc + g e_z)``.  The control
    of axis k is ``F_k / (gain_k gear_k)``, the model's force per unit of control, cut to the
    control range (``assets/pointmass.xml``: +-100 N per axis, ``f_max``).  The range is far
    above what tracking the paper's scene asks for: the point mass measures how well tracking
    *can* go, the quadrotor how well it does.
    """

    accel_tau = 0.005  # s
    omega = 40.0  # rad/s, error natural frequency
    zeta = 1.0

    def __init__(self, scene: SceneModel, noise: MeasurementNoise | None = None, motors: MotorModel | None = None):
        super().__init__(scene, noise, motors)
        gear = scene.model.actuator_gear[scene.actuators[0], np.arange(3)]  # force_k on world axis k
        self._m_per_ctrl = self.mass / (self.motors.gain * gear)  # [3] kg per unit of control
        m = self.motors
        force = np.abs(m.gain * gear) * m.ctrl_max
        if not (np.all(np.isfinite(m.ctrl_max)) and np.array_equal(m.ctrl_min, -m.ctrl_max) and np.ptp(force) == 0):
            raise InputError("the pointmass model (pointmass.xml in assets/): field ctrlrange: the force motors need "
                             f"one symmetric, finite force limit on every axis, got {np.c_[m.ctrl_min, m.ctrl_max].tolist()}")
        self.f_max = float(force[0])  # N per axis
        # the law as the compiled control period reads it: w^2, 2 zeta w, g, kg per unit of control, control range
        self._law = np.concatenate([[self.omega**2, 2 * self.zeta * self.omega, self.gravity], self._m_per_ctrl,
                                    m.ctrl_min, m.ctrl_max])

    def command(self, data: mujoco.MjData, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Commanded accelerations [N, 3] for references ``x, v, a`` [N, 3] (also kept in ``self.acc``).

        Runs the compiled :func:`_point_mass_accel` when numba is available (one call instead
        of a dozen small array operations per control step); :meth:`command_numpy` is the same
        law in numpy, the definition the compiled one is tested against.
        """
        if _point_mass_accel is None:
            return self.command_numpy(data, x, v, a)
        dp, dv = self._noise() if self.noise is not None else (self._zero_noise, self._zero_noise)
        _point_mass_accel(data.xpos.reshape(-1), data.qvel, self._xpos, self._vel, dp, dv, x, v, a,
                          self.omega**2, 2 * self.zeta * self.omega, self.pos, self.vel, self.acc)
        return self.acc

    def command_numpy(self, data: mujoco.MjData, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """:meth:`command` written with numpy array operations (the plain definition)."""
        pos = data.xpos.take(self._xpos)
        vel = data.qvel.take(self._vel)
        if self.noise is not None:
            dp, dv = self._noise()
            pos += dp
            vel += dv
        self.pos[:], self.vel[:] = pos, vel
        self.acc[:] = a + self.omega**2 * (x - pos) + 2 * self.zeta * self.omega * (v - vel)
        return self.acc

    def apply(self, data: mujoco.MjData, acc: np.ndarray, rows: np.ndarray | None = None) -> bool:
        """Controls for the forces ``m (acc + g e_z)``, cut to the control range; True if any was cut.

        ``rows`` is not needed here (the force is the same function of every row)."""
        ctrl = self.ctrl
        np.copyto(ctrl, acc)
        ctrl[:, 2] += self.gravity
        ctrl *= self._m_per_ctrl
        lo, hi = self.motors.ctrl_min, self.motors.ctrl_max
        cut = bool((ctrl < lo).any() or (ctrl > hi).any())
        if cut:
            np.clip(ctrl, lo, hi, out=ctrl)
        self._write(data)
        return cut

    def update_numpy(self, data: mujoco.MjData, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> bool:
        """:meth:`update` with the numpy law (the plain definition)."""
        return self.apply(data, self.command_numpy(data, x, v, a))


class QuadrotorTracker(_Tracker):
    """Geometric tracking controller on SE(3) (Lee, Leok and McClamroch, CDC 2010) and a mixer.

    Position loop: desired force ``F = m (a_ref + kx (x_ref - x) + kv (v_ref - v) + g e_z)``,
    limited so that weight support comes first: the vertical component stays within
    ``[MIN_LIFT m g, cap]``, and the horizontal component is cut to the tilt limit
    ``TILT_MAX`` and to what the collective-thrust cap leaves.  The cap is ``THRUST_SHARE`` of
    the four motors' maximum, so some thrust range always remains for the attitude moments.
    Attitude loop: ``b3_d = F / |F|``, ``b1_d`` the heading ``(cos yaw, sin yaw, 0)``
    projected normal to ``b3_d``, ``e_R = vee(R_d^T R - R^T R_d) / 2``,
    ``M = -kR e_R - kW W + W x J W`` (the desired angular velocity is taken as zero), and
    collective thrust ``f = F . R e_z``.

    Gains: the attitude loop is a PD on a plant with the motors' first-order lag tau (read from
    the model, :func:`motor_model`), with closed-loop polynomial ``tau s^3 + s^2 + 2 zeta w s +
    w^2``.  In ``s tau`` it reads ``(s tau)^3 + (s tau)^2 + 2 zeta (w tau) (s tau) + (w tau)^2``:
    the product ``w tau`` alone sets the pole pattern.  ``w tau = ATT_BANDWIDTH = 0.24`` and
    ``zeta = 0.9`` give poles near -11 and -19 +- 16j rad/s for tau = 0.02 s (w = 12 rad/s; a
    faster ``w`` loses damping quickly: 0.5 at 20 rad/s, and the loop is unstable beyond
    ``w = 2 zeta / tau``).  Slower motors get a proportionally slower loop with the same pattern;
    faster ones keep ``OMEGA_ATT_MAX``.  Yaw runs at half, the position loop at a third of ``w``,
    and the acceleration feed-forward is filtered with the motors' time constant.

    Mixer: ``(f, M)`` map to the four motor controls by the inverse of the allocation matrix
    built from the rotor sites, the gears and the actuators' gain (thrust = gain x control).
    Where a control would leave ``[0, ctrl_max]``, the roll-pitch moments are scaled down first
    around the collective thrust, then the yaw moment: collective thrust keeps priority, then
    roll-pitch (its direction kept), then yaw.
    """

    ATT_BANDWIDTH = 0.24  # w_att tau of the attitude loop (see the class docstring)
    OMEGA_ATT_MAX = 12.0  # rad/s, roll-pitch loop for motors of 20 ms or faster
    zeta_pos, zeta_att, zeta_yaw = 0.9, 0.9, 1.0
    TILT_MAX = math.radians(60.0)
    THRUST_SHARE = 0.9
    MIN_LIFT = 0.3
    THRUST_FLOOR = 0.3  # share of the weight: the collective thrust never falls below it (see apply_numpy)

    def __init__(self, scene: SceneModel, noise: MeasurementNoise | None = None, motors: MotorModel | None = None):
        super().__init__(scene, noise, motors)
        model = scene.model
        acts = scene.actuators[0]
        if len(acts) != 4:
            raise ValueError(f"a quadrotor needs 4 actuators per follower, got {len(acts)}")
        m = self.motors
        if not (np.all(m.ctrl_min == 0.0) and np.all(np.isfinite(m.ctrl_max)) and np.all(m.ctrl_max > 0)):
            raise InputError(f"the quadrotor model (quadrotor.xml in assets/): field ctrlrange: the mixer needs "
                             f"motor controls limited to [0, ctrl_max], got {np.c_[m.ctrl_min, m.ctrl_max].tolist()}")
        tau = m.tau
        self.omega_att = min(self.OMEGA_ATT_MAX, self.ATT_BANDWIDTH / tau) if tau > 0 else self.OMEGA_ATT_MAX
        self.omega_yaw = self.omega_att / 2
        self.omega_pos = self.omega_att / 3
        self.accel_tau = tau if tau > 0 else PointMassTracker.accel_tau
        J = model.body_inertia[scene.follower_body[0]].copy()  # kg m^2, principal axes = body axes
        rotor = model.site_pos[model.actuator_trnid[acts, 0]]  # [4, 3] rotor positions, body frame
        gear = model.actuator_gear[acts] * m.gain[:, None]  # wrench per unit of control
        self.ctrl_max = float(m.ctrl_max.min())  # per-motor control limit, the mixer's bound
        self.f_max = float((gear[:, 2] * m.ctrl_max).min())  # N, the weakest motor's largest thrust
        # (f, Mx, My, Mz) = alloc @ motor controls, each thrust along the body z axis.
        self.alloc = np.stack([gear[:, 2], rotor[:, 1] * gear[:, 2], -rotor[:, 0] * gear[:, 2], gear[:, 5]])
        self.mix = np.linalg.inv(self.alloc)  # [4 motors, (f, Mx, My, Mz)]
        self._mix_t = self.mix.T.copy()
        self.kx = self.mass * self.omega_pos**2
        self.kv = self.mass * 2 * self.zeta_pos * self.omega_pos
        w = np.array([self.omega_att, self.omega_att, self.omega_yaw])
        z = np.array([self.zeta_att, self.zeta_att, self.zeta_yaw])
        self.kR = J * w**2
        self.kW = J * 2 * z * w
        self._gyro = J[_Q] - J[_P]  # (W x J W)_k = W_P W_Q (J_Q - J_P) for diagonal J
        self.weight = self.mass * self.gravity
        self.thrust_cap = self.THRUST_SHARE * 4 * self.f_max
        self._lift_min = self.MIN_LIFT * self.weight
        self.thrust_floor = self.THRUST_FLOOR * self.weight  # N, the least collective thrust the mixer is given
        self._cap2 = self.thrust_cap**2
        self._tan2_tilt = math.tan(self.TILT_MAX) ** 2
        self._sec2_tilt = 1.0 + self._tan2_tilt  # |F|^2 <= sec^2 * Fz^2  <=>  tilt <= TILT_MAX
        self._qvel = scene.qvel_adr[:, None] + np.arange(6)  # linear (world), angular (body)
        self._heading = np.tile([1.0, 0.0, 0.0], (self.N, 1))
        self._Rd = np.empty((self.N, 3, 3))
        self._wrench = np.empty((self.N, 4))
        self._F = np.zeros((self.N, 3))  # desired force of the position loop, before its limits, N
        self._F_rows = np.zeros((self.N, 3))  # work buffer of _override
        self._no_rows = np.zeros(self.N, dtype=bool)  # the mask apply passes without one
        self._qv, self._R = np.zeros((self.N, 6)), np.tile(np.eye(3), (self.N, 1, 1))
        self._qv_buf, self._R_buf = self._qv, self._R  # what the compiled control period measures into
        self._params = np.array([self.mass, self.kx, self.kv, self.weight, self._lift_min, self.thrust_cap,
                                 self._cap2, self._tan2_tilt, self._sec2_tilt, self.ctrl_max, *self.kR, *self.kW,
                                 *self._gyro, self.thrust_floor])

    @property
    def hover_thrust(self) -> float:
        """Per-motor thrust that holds the weight, N."""
        return self.weight / 4

    def set_yaw(self, yaw: np.ndarray | float) -> None:
        """Desired heading of each follower, rad about the world z axis (default 0)."""
        yaw = np.broadcast_to(np.asarray(yaw, dtype=float), (self.N,))
        self._heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(self.N)], axis=1)

    def reset(self, data: mujoco.MjData, a: np.ndarray | None = None) -> None:
        """Start trimmed for the reference acceleration ``a`` [N, 3] (hover when None).

        Each body is turned so that its thrust axis is the desired one for ``m (a + g e_z)``
        (after the limits), with the motors already spinning at a quarter of that thrust: the
        body starts on the reference's position, velocity and acceleration.
        """
        F = np.zeros((self.N, 3)) if a is None else self.mass * np.asarray(a, dtype=float)
        F[:, 2] += self.weight
        self._limit_force(F)
        Rd = self._desired_rotation(F, np.einsum("ni,ni->n", F, F))
        for i in range(self.N):
            mujoco.mju_mat2Quat(data.qpos[self.scene.qpos_adr[i] + 3:self.scene.qpos_adr[i] + 7], Rd[i].ravel())
        self.ctrl[:] = np.linalg.norm(F, axis=1)[:, None] * self.mix[:, 0]
        data.act[self.scene.model.actuator_actadr[self._ctrl]] = self.ctrl
        self._write(data)

    def attitude(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the last :meth:`command` read of the bodies' attitude loops: attitudes R [N, 3, 3] (exact),
        velocities qv [N, 6] (body rates in 3:6, exact) and the motors' states (``data.act``)."""
        return self._R, self._qv, data.act

    def _desired_rotation(self, F: np.ndarray, F2: np.ndarray) -> np.ndarray:
        """R_d [N, 3, 3]: columns b1_d (heading projected normal to b3_d), b3_d x b1_d, b3_d = F / |F|."""
        b3 = F / np.sqrt(F2)[:, None]
        b1 = self._heading - np.einsum("ni,ni->n", self._heading, b3)[:, None] * b3
        b1 /= np.sqrt(np.einsum("ni,ni->n", b1, b1))[:, None]
        Rd = self._Rd
        Rd[:, :, 0] = b1
        Rd[:, :, 1] = b3[:, _P] * b1[:, _Q] - b3[:, _Q] * b1[:, _P]
        Rd[:, :, 2] = b3
        return Rd

    def _measure(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the controller measures: positions [N, 3] and velocities [N, 6] (linear, world;
        angular, body), with the measurement noise, and the exact attitudes R [N, 3, 3]."""
        pos = data.xpos.take(self._xpos)
        qv = data.qvel.take(self._qvel)
        if self.noise is not None:
            dp, dv = self._noise()
            pos += dp
            qv[:, :3] += dv
        return pos, qv, data.xmat.take(self._xmat).reshape(self.N, 3, 3)

    def command(self, data: mujoco.MjData, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Commanded accelerations [N, 3] for references ``x, v, a`` [N, 3] (also in ``self.acc``).

        The position loop's desired force ``F = m (a + kx/m (x - pos) + kv/m (v - vel) + g e_z)``
        before its limits, as an acceleration ``F / m - g e_z``; ``F`` itself is kept for
        :meth:`apply`.  Runs the compiled :func:`_se3_force` when numba is available.
        """
        pos, qv, R = self._measure(data)
        self.pos[:], self.vel[:] = pos, qv[:, :3]
        self._qv, self._R = qv, R
        F = self._F
        if _se3_force is None:
            np.multiply(self.kx, x - pos, out=F)
            F += self.kv * (v - qv[:, :3])
            F += self.mass * a
            F[:, 2] += self.weight
        else:
            _se3_force(pos, qv, x, v, a, self._params, F)
        np.divide(F, self.mass, out=self.acc)
        self.acc[:, 2] -= self.gravity
        return self.acc

    def apply(self, data: mujoco.MjData, acc: np.ndarray, rows: np.ndarray | None = None) -> bool:
        """Motor controls for the commanded accelerations ``acc`` [N, 3]; True if any request was cut.

        Rows in the mask ``rows`` get the force ``m (acc + g e_z)``; the others keep the force
        :meth:`command` formed (the same numbers, not a round trip through ``acc``).  Then the
        force limits, the attitude loop and the mixer, compiled (:func:`_se3_commands`) when
        numba is available; :meth:`apply_numpy` is the same law in numpy, the definition the
        compiled one is tested against.
        """
        if _se3_commands is None:
            return self.apply_numpy(data, acc, rows)
        cut = _se3_commands(self._F, acc, self._no_rows if rows is None else rows, self._qv, self._R, self._heading,
                            self._params, self.mix, self._mix_t, self.ctrl)
        self._write(data)
        return bool(cut)

    def _override(self, acc: np.ndarray | None, rows: np.ndarray | None) -> None:
        if rows is not None and rows.any():
            F = np.multiply(acc, self.mass, out=self._F_rows)  # every row into a buffer, then the masked ones
            F[:, 2] += self.weight
            np.copyto(self._F, F, where=rows[:, None])

    def update_numpy(self, data: mujoco.MjData, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> bool:
        """:meth:`update` written with numpy array operations (the plain definition)."""
        pos, qv, R = self._measure(data)
        self.pos[:], self.vel[:] = pos, qv[:, :3]
        self._qv, self._R = qv, R
        F = self._F
        np.multiply(self.kx, x - pos, out=F)
        F += self.kv * (v - qv[:, :3])
        F += self.mass * a
        F[:, 2] += self.weight
        return self.apply_numpy(data, None, None)

    def apply_numpy(self, data: mujoco.MjData, acc: np.ndarray | None, rows: np.ndarray | None = None) -> bool:
        """:meth:`apply` written with numpy array operations."""
        self._override(acc, rows)
        F, qv, R = self._F.copy(), self._qv, self._R
        F2 = np.einsum("ni,ni->n", F, F)
        Fz = F[:, 2]
        # Inside the limits (Fz >= MIN_LIFT m g, |F| <= cap, tilt <= TILT_MAX) nothing is cut.
        cut = bool(Fz.min() < self._lift_min or (F2 > np.minimum(self._cap2, Fz * Fz * self._sec2_tilt)).any())
        if cut:
            self._limit_force(F)
            F2 = np.einsum("ni,ni->n", F, F)
        Rd = self._desired_rotation(F, F2)
        E = np.matmul(Rd.transpose(0, 2, 1), R).reshape(self.N, 9)  # Rd^T R, row-major
        W = qv[:, 3:]
        wrench = self._wrench
        e_R = 0.5 * (E[:, _VEE_A] - E[:, _VEE_B])
        wrench[:, 1:] = -self.kR * e_R - self.kW * W + W[:, _P] * W[:, _Q] * self._gyro
        wrench[:, 0] = np.einsum("ni,ni->n", F, R[:, :, 2])
        # at most the cap (F was limited) and at least the floor: a body turned far from F (F . R e_z near
        # zero) keeps thrust for its attitude moments; at zero the mixer leaves it no moment and it falls
        np.maximum(wrench[:, 0], self.thrust_floor, out=wrench[:, 0])
        u = wrench @ self._mix_t
        if u.min() < 0.0 or u.max() > self.ctrl_max:
            # Only the rows that leave [0, ctrl_max]: the others keep the exact same numbers, so
            # one follower's saturation never touches another's commands, not even in rounding.
            bad = (u.min(axis=1) < 0.0) | (u.max(axis=1) > self.ctrl_max)
            u[bad] = self._desaturate(wrench[bad])
            cut = True
        self.ctrl[:] = u
        self._write(data)
        return cut

    def _desaturate(self, wrench: np.ndarray) -> np.ndarray:
        """Motor controls in [0, ctrl_max]: roll-pitch moments scaled first, then yaw."""
        base = wrench[:, :1] * self.mix[:, 0]
        rp = wrench[:, 1:3] @ self._mix_t[1:3]
        base += _fit(base, rp, self.ctrl_max)[:, None] * rp
        yaw = wrench[:, 3:] * self.mix[:, 3]
        base += _fit(base, yaw, self.ctrl_max)[:, None] * yaw
        return np.clip(base, 0.0, self.ctrl_max, out=base)

    def _limit_force(self, F: np.ndarray) -> None:
        """Weight support first, then the tilt and thrust-cap limits on the horizontal part."""
        Fz = F[:, 2]
        np.clip(Fz, self._lift_min, self.thrust_cap, out=Fz)
        h2 = F[:, 0] ** 2 + F[:, 1] ** 2
        h2_max = np.minimum(Fz**2 * self._tan2_tilt, self._cap2 - Fz**2)
        over = h2 > h2_max
        F[over, :2] *= np.sqrt(h2_max[over] / h2[over])[:, None]


_P, _Q = np.array([1, 2, 0]), np.array([2, 0, 1])  # a x b = a[_P] b[_Q] - a[_Q] b[_P]
# vee(E - E^T) = (E21 - E12, E02 - E20, E10 - E01) = E[_VEE_A] - E[_VEE_B] for E flattened row-major
_VEE_A, _VEE_B = np.array([7, 2, 3]), np.array([5, 6, 1])


def _fit(base: np.ndarray, delta: np.ndarray, u_max: float) -> np.ndarray:
    """Largest ``lam`` in [0, 1] per row with ``base + lam * delta`` inside ``[0, u_max]``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(delta > 0, (u_max - base) / delta, np.where(delta < 0, -base / delta, np.inf))
    return np.clip(room.min(axis=1), 0.0, 1.0)


_point_mass_accel = _se3_force = _se3_commands = None
if AVAILABLE:

    @njit_with(cache=True)
    def _point_mass_accel(xpos, qvel, ix, iv, dp, dv, x, v, a, w2, c, pos, vel, acc):
        """PointMassTracker.command_numpy's law: acc = a + w2 (x - pos) + c (v - vel) with the measured
        pos = xpos[ix] + dp and vel = qvel[iv] + dv (written to pos and vel)."""
        for i in range(x.shape[0]):
            for k in range(3):
                pos[i, k] = xpos[ix[i, k]] + dp[i, k]
                vel[i, k] = qvel[iv[i, k]] + dv[i, k]
                acc[i, k] = a[i, k] + w2 * (x[i, k] - pos[i, k]) + c * (v[i, k] - vel[i, k])

    @njit_with(cache=True)
    def _se3_force(pos, qv, x, v, a, prm, F):
        """The position loop's desired force F = kx (x - pos) + kv (v - vel) + m a + m g e_z, before its limits."""
        mass, kx, kv, weight = prm[0], prm[1], prm[2], prm[3]
        for i in range(pos.shape[0]):
            for k in range(3):
                F[i, k] = kx * (x[i, k] - pos[i, k]) + kv * (v[i, k] - qv[i, k]) + mass * a[i, k]
            F[i, 2] += weight

    @njit_with(cache=True)
    def _se3_body(F, R, W, heading, prm, mix, mix_t, u):
        """QuadrotorTracker.apply_numpy's control law for one follower: desired force F [3] (limited in
        place), attitude R [3, 3], body rates W [3], heading [3]; motor controls into u [4].  Returns
        cut.  No arrays are allocated (the body certificate's prediction runs it many times a period)."""
        cut, Rd = _se3_desired(F, heading, prm)
        return _se3_attitude(F, Rd, R, W, prm, mix, mix_t, u) or cut

    @njit_with(cache=True)
    def _se3_desired(F, heading, prm):
        """The law's first half: the desired force F [3] limited in place and the desired attitude Rd = [b1 b2 b3]
        (b3 along F, b1 the heading across it); returns (cut, Rd as the tuple b1, b2, b3)."""
        lift_min, cap, cap2, tan2, sec2 = prm[4], prm[5], prm[6], prm[7], prm[8]
        cut = False
        F2 = F[0] ** 2 + F[1] ** 2 + F[2] ** 2
        if F[2] < lift_min or F2 > min(cap2, F[2] ** 2 * sec2):  # _limit_force: weight first, then tilt and cap
            cut = True
            Fz = min(max(F[2], lift_min), cap)
            F[2] = Fz
            h2 = F[0] ** 2 + F[1] ** 2
            h2_max = min(Fz * Fz * tan2, cap2 - Fz * Fz)
            if h2 > h2_max:
                scale = np.sqrt(h2_max / h2)
                F[0] *= scale
                F[1] *= scale
        Fn = np.sqrt(F[0] ** 2 + F[1] ** 2 + F[2] ** 2)
        b30, b31, b32 = F[0] / Fn, F[1] / Fn, F[2] / Fn
        hb = heading[0] * b30 + heading[1] * b31 + heading[2] * b32
        b10, b11, b12 = heading[0] - hb * b30, heading[1] - hb * b31, heading[2] - hb * b32
        nb = np.sqrt(b10**2 + b11**2 + b12**2)
        b10, b11, b12 = b10 / nb, b11 / nb, b12 / nb
        b20, b21, b22 = b31 * b12 - b32 * b11, b32 * b10 - b30 * b12, b30 * b11 - b31 * b10
        return cut, (b10, b11, b12, b20, b21, b22, b30, b31, b32)

    @njit_with(cache=True, inline="always")  # inlined: the prediction calls it six times per body and period
    def _se3_attitude(F, Rd, R, W, prm, mix, mix_t, u):
        """The law's second half: motor controls into u [4] from the limited force F [3], the desired attitude Rd
        (:func:`_se3_desired`), the attitude R [3, 3] and body rates W [3]; returns cut (desaturated)."""
        u_max, f_floor = prm[9], prm[19]
        b10, b11, b12, b20, b21, b22, b30, b31, b32 = Rd
        cut = False
        # E = Rd^T R with Rd = [b1 b2 b3]; e_R = vee(E - E^T) / 2
        E21 = b30 * R[0, 1] + b31 * R[1, 1] + b32 * R[2, 1]
        E02 = b10 * R[0, 2] + b11 * R[1, 2] + b12 * R[2, 2]
        E12 = b20 * R[0, 2] + b21 * R[1, 2] + b22 * R[2, 2]
        E20 = b30 * R[0, 0] + b31 * R[1, 0] + b32 * R[2, 0]
        E10 = b20 * R[0, 0] + b21 * R[1, 0] + b22 * R[2, 0]
        E01 = b10 * R[0, 1] + b11 * R[1, 1] + b12 * R[2, 1]
        e0, e1, e2 = 0.5 * (E21 - E12), 0.5 * (E02 - E20), 0.5 * (E10 - E01)
        w1 = -prm[10] * e0 - prm[13] * W[0] + W[1] * W[2] * prm[16]
        w2 = -prm[11] * e1 - prm[14] * W[1] + W[2] * W[0] * prm[17]
        w3 = -prm[12] * e2 - prm[15] * W[2] + W[0] * W[1] * prm[18]
        # collective thrust F . R e_z, at least f_floor: a body turned far from F keeps the thrust its
        # attitude moments need (at zero thrust the mixer leaves it no moment, and it falls)
        w0 = max(F[0] * R[0, 2] + F[1] * R[1, 2] + F[2] * R[2, 2], f_floor)
        lo, hi = np.inf, -np.inf
        for m in range(4):
            u[m] = w0 * mix_t[0, m] + w1 * mix_t[1, m] + w2 * mix_t[2, m] + w3 * mix_t[3, m]
            lo, hi = min(lo, u[m]), max(hi, u[m])
        if lo < 0.0 or hi > u_max:  # _desaturate: roll-pitch first, then yaw
            cut = True
            lam = np.inf
            for m in range(4):
                base, rp = w0 * mix[m, 0], w1 * mix_t[1, m] + w2 * mix_t[2, m]
                if rp > 0:
                    lam = min(lam, (u_max - base) / rp)
                elif rp < 0:
                    lam = min(lam, -base / rp)
            lam = min(max(lam, 0.0), 1.0)
            lam_y = np.inf
            for m in range(4):
                base = w0 * mix[m, 0] + lam * (w1 * mix_t[1, m] + w2 * mix_t[2, m])
                yaw = w3 * mix[m, 3]
                if yaw > 0:
                    lam_y = min(lam_y, (u_max - base) / yaw)
                elif yaw < 0:
                    lam_y = min(lam_y, -base / yaw)
            lam_y = min(max(lam_y, 0.0), 1.0)
            for m in range(4):
                base = w0 * mix[m, 0] + lam * (w1 * mix_t[1, m] + w2 * mix_t[2, m]) + lam_y * w3 * mix[m, 3]
                u[m] = min(max(base, 0.0), u_max)
        return cut

    @njit_with(cache=True)
    def _se3_commands(F_in, acc, rows, qv, R, heading, prm, mix, mix_t, u_out):
        """QuadrotorTracker.apply_numpy's control law on the desired forces F_in, one follower at a time
        (:func:`_se3_body`), the followers in the mask ``rows`` first given F_in = m acc + m g e_z; returns cut."""
        mass, weight = prm[0], prm[3]
        F = np.empty(3)
        cut = False
        for i in range(F_in.shape[0]):
            if rows[i]:
                for k in range(3):
                    F_in[i, k] = acc[i, k] * mass
                F_in[i, 2] += weight
            for k in range(3):  # a loop, not a slice copy (which compiles a formatted shape-mismatch message)
                F[k] = F_in[i, k]
            cut |= _se3_body(F, R[i], qv[i, 3:6], heading[i], prm, mix, mix_t, u_out[i])
        return cut


def make_tracker(scene: SceneModel, noise: MeasurementNoise | None = None,
                 motors: MotorModel | None = None) -> PointMassTracker | QuadrotorTracker:
    """The tracking loop of the scene's body type, measuring through ``noise`` when given.

    ``motors`` (default: :func:`motor_model` of ``scene``) is what the law assumes of the
    actuators; tests pass another model's figures to show what a mismatch does.
    """
    return {"pointmass": PointMassTracker, "quadrotor": QuadrotorTracker}[scene.body](scene, noise, motors)
