"""One control period of the bodies as one compiled call: measurement, tracking law, body certificate
and actuator commands.

Written out in Python the period is three compiled calls and a dozen small array operations
(``tracker.command``, ``BodyCertificate.__call__``, ``tracker.apply``), each paying numba's dispatch;
here :func:`control_period` makes one call per period, with the certificate or without it.  The
numbers are those of the three calls bit for bit: the same compiled laws
(:func:`~saar_mj.sim.tracking._point_mass_accel`, :func:`~saar_mj.sim.tracking._se3_force`,
:func:`~saar_mj.sim.tracking._se3_commands`, :func:`~saar_mj.sim.certificate._certify_packed`,
:func:`~saar_mj.sim.certificate._certify_attitude`) on the same inputs, and the point mass's
controls written as the loop of :meth:`PointMassTracker.apply <saar_mj.sim.tracking.PointMassTracker.apply>`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..saar.jit import njit_with
from .certificate import BodyCertificate, _attitude_answer, _packed_answer, _views
from .certificate_threads import ThreadRows, _attitude_answer_threads
from .tracking import PointMassTracker, QuadrotorTracker, _point_mass_accel, _se3_commands, _se3_force

_NO_CERT = (np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.bool_))  # the buffers passed without it
CUT = 8  # the bit of control_period's answer set when a tracker's request was cut (above the certificate's)


def control_period(tracker, cert: BodyCertificate | None, data: mujoco.MjData, x: np.ndarray, v: np.ndarray,
                   a: np.ndarray, threads: ThreadRows | None = None) -> tuple[bool, np.ndarray]:
    """Track references ``x, v, a`` [N, 3] (world) for one control period: measure (noise included, kept in
    ``tracker.pos`` and ``tracker.vel``), form the commanded accelerations (``tracker.acc``), filter them
    through ``cert`` when given (its bits, tally and log then in its buffers; quadrotors: on the threads of
    ``threads`` where given, :mod:`~saar_mj.sim.certificate_threads`) and write the actuator commands to
    ``data.ctrl``.  Returns whether a request was cut and the accelerations the actuators were given."""
    if tracker.noise is not None:
        dp, dv = tracker._noise()
    else:
        dp = dv = tracker._zero_noise
    on = cert is not None
    F, I, B = cert.buffers if on else _NO_CERT
    if isinstance(tracker, PointMassTracker):
        bits = _pointmass_period(data.xpos.reshape(-1), data.qvel, data.ctrl, tracker._xpos, tracker._vel,
                                 tracker._ctrl, dp, dv, x, v, a, tracker._law, tracker.pos, tracker.vel,
                                 tracker.acc, tracker.ctrl, F, I, B, on)
    else:
        assert isinstance(tracker, QuadrotorTracker)
        tracker._R = tracker._R_buf
        tracker._qv = tracker._qv_buf
        period, extra = (_quadrotor_period, (on,)) if threads is None or not on else (
            _quadrotor_period_threads, (*threads.buffers, threads.split))
        bits = period(data.xpos.reshape(-1), data.qvel, data.xmat.reshape(-1), data.act, data.ctrl, tracker._xpos,
                      tracker._qvel, tracker._xmat, tracker._ctrl, dp, dv, x, v, a, tracker._params, tracker.gravity,
                      tracker.mix, tracker._mix_t, tracker._heading, tracker._F, tracker.pos, tracker.vel, tracker.acc,
                      tracker._qv, tracker._R, tracker.ctrl, F, I, B, *extra)
    return bool(bits & CUT), cert._acc if on else tracker.acc


@njit_with(cache=True)
def _pointmass_period(xpos, qvel, ctrl_out, ix, iv, ic, dp, dv, x, v, a, law, pos, vel, acc, ctrl, F, I, B, on):
    """The point masses' period: law = (w^2, 2 zeta w, g, kg per unit of control [3], control range low [3],
    high [3]); returns the certificate's bits, with CUT where a control was cut to its range."""
    _point_mass_accel(xpos, qvel, ix, iv, dp, dv, x, v, a, law[0], law[1], pos, vel, acc)
    bits = 0
    safe = acc
    if on:
        bits, safe, _ = _packed_answer(pos, vel, acc, F, I, B)
    for i in range(acc.shape[0]):
        for k in range(3):
            u = safe[i, k] + law[2] if k == 2 else safe[i, k]
            u *= law[3 + k]
            lo, hi = law[6 + k], law[9 + k]
            if u < lo or u > hi:
                bits |= CUT
            u = min(max(u, lo), hi)
            ctrl[i, k] = u
            ctrl_out[ic[i, k]] = u
    return bits


@njit_with(cache=True)
def _quadrotor_period(xpos, qvel, xmat, act, ctrl_out, ixpos, iqv, ixmat, ic, dp, dv, x, v, a, prm, g, mix, mix_t,
                      heading, F_des, pos, vel, acc, qv, R, ctrl, F, I, B, on):
    """The quadrotors' period (the measurement of QuadrotorTracker._measure, then command, the certificate
    and apply; g the gravity); returns the certificate's bits, with CUT where the mixer cut a request."""
    _quadrotor_command(xpos, qvel, xmat, ixpos, iqv, ixmat, dp, dv, x, v, a, prm, g, F_des, pos, vel, acc, qv, R)
    if on:
        bits, safe, rows = _attitude_answer(pos, vel, acc, R, qv, act, F, I, B)  # the answer and the rows it changed
    else:
        bits, safe, rows = 0, acc, np.zeros(pos.shape[0], dtype=np.bool_)
    return bits | _quadrotor_apply(F_des, safe, rows, qv, R, heading, prm, mix, mix_t, ctrl, ctrl_out, ic)


@njit_with(cache=True)
def _quadrotor_period_threads(xpos, qvel, xmat, act, ctrl_out, ixpos, iqv, ixmat, ic, dp, dv, x, v, a, prm, g, mix,
                              mix_t, heading, F_des, pos, vel, acc, qv, R, ctrl, F, I, B, Fx, Ix, Bx, split):
    """:func:`_quadrotor_period` with the certificate on the threads of a
    :class:`~saar_mj.sim.certificate_threads.ThreadRows` (its buffers Fx, Ix, Bx and split)."""
    _quadrotor_command(xpos, qvel, xmat, ixpos, iqv, ixmat, dp, dv, x, v, a, prm, g, F_des, pos, vel, acc, qv, R)
    bits = _attitude_answer_threads(pos, vel, acc, R, qv, act, F, I, B, Fx, Ix, Bx, split)
    views = _views(F, I, B)
    safe, rows = views[9], views[19]  # the answer and the rows it changed
    return bits | _quadrotor_apply(F_des, safe, rows, qv, R, heading, prm, mix, mix_t, ctrl, ctrl_out, ic)


@njit_with(cache=True, inline="always")
def _quadrotor_command(xpos, qvel, xmat, ixpos, iqv, ixmat, dp, dv, x, v, a, prm, g, F_des, pos, vel, acc, qv, R):
    """The measurement (positions, attitudes, velocities, noise added) and the tracking law's accelerations."""
    mass = prm[0]
    for i in range(pos.shape[0]):
        for k in range(3):
            pos[i, k] = xpos[ixpos[i, k]] + dp[i, k]
            for q in range(3):
                R[i, k, q] = xmat[ixmat[i, 3 * k + q]]
        for k in range(6):
            qv[i, k] = qvel[iqv[i, k]] + dv[i, k] if k < 3 else qvel[iqv[i, k]]
        for k in range(3):
            vel[i, k] = qv[i, k]
    _se3_force(pos, qv, x, v, a, prm, F_des)
    for i in range(pos.shape[0]):
        for k in range(3):
            acc[i, k] = F_des[i, k] / mass
        acc[i, 2] -= g


@njit_with(cache=True, inline="always")
def _quadrotor_apply(F_des, safe, rows, qv, R, heading, prm, mix, mix_t, ctrl, ctrl_out, ic):
    """The rotor commands for the accelerations ``safe`` (the rows it changed: ``rows``) into ``data.ctrl``; CUT
    where the mixer cut a request, else 0."""
    bits = CUT if _se3_commands(F_des, safe, rows, qv, R, heading, prm, mix, mix_t, ctrl) else 0
    for i in range(ctrl.shape[0]):
        for m in range(ctrl.shape[1]):
            ctrl_out[ic[i, m]] = ctrl[i, m]
    return bits
