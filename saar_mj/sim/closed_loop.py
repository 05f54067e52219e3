"""SAAR in the loop: the controller runs on the measured body states, once every control period.

In the reference loop (:func:`saar_mj.sim.physics.simulate_bodies`) the paper's closed loop is
integrated first and the bodies follow it.  Here the state x_i of each follower *is* its body's
measured position (world minus the scene origin, measurement noise included where the scene has
it), and the SAAR controller is a sampled-data controller of period T = ``physics.control_period``.
At every t_k = k T:

1. x_k is measured (the trackers' own measurement of that period, :meth:`BodyLoop.measured
   <saar_mj.sim.physics.BodyLoop.measured>`);
2. one step of the fixed-grid steppers' implicit solve (:func:`saar_mj.saar.stepper._implicit_step`)
   advances the controller over [t_k, t_k + T] from (x_k, zeta_k, theta_k, rhohat_k): the
   observer's consensus term implicit in zeta (eq: single agent observer dynamics), theta_i from
   the new zeta (eq: adaptive gain theta_i dynamics), the attacks and ubar_i at the measurement,
   the paper's CBF on the measured positions (sequential scheme, distance ``d_s_reference``; eq:
   optimization problem to get u_i), and the compensator's boundary layer implicit in the
   follower's own state (eq: compensational signal), the filter linearised on its active rows.
   That step yields the state x_hat the controller expects at t_k + T; its secant
   v_k = (x_hat - x_k) / T is the commanded velocity, and u_k the input with
   v_k = A_i x_k + B_i u_k (eq: follower dynamics).  Taking the boundary layer implicitly is the
   backward-Euler implementation of a high-gain / sliding-mode law (Acary and Brogliato,
   "Implicit Euler numerical scheme and chattering-free implementation of sliding mode
   systems", Systems & Control Letters 59, 2010): an explicit step of length T of a gain of
   order 1e4 1/s is unstable at T = 1 ms;
3. rhohat_i advances with x held at the measurement,
   rhohat_{k+1} = rhohat_k + T alpha_i ||B_i^T P_i (x_k - zeta_{k+1})|| (eq: adaptively tuned parameter);
4. the trackers are handed the commanded velocity v_k, its integral x_cmd (x_cmd(0) = x(0),
   x_cmd(t_{k+1}) = x_cmd(t_k) + T v_k) as the position to follow and the low-passed difference
   of v as the acceleration feed-forward, held over the period; the body certificate and the
   physics steps below are those of the reference loop.

The first period's command is computed from the scene's initial states, where the bodies are
placed (with that command's velocity), so the run starts on the controller's own command.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..errors import InputError
from ..saar.attacks import EXP_CAP
from ..saar.kernel import FastReferenceSystem, out_views
from ..saar.reference import ReferenceRun
from ..saar.stepper import QP_FAILED, STATUS_REASONS, _implicit_step, topological_order
from ..scenario import Scenario
from .physics import PROGRESS_EVERY, BodyLoop, BodyRun, ProgressFn

NEWTON_TOL = 1e-10  # the follower Newton solves' residual, relative to max(1, |x_i|)


class SampledController:
    """The SAAR controller of a compiled reference system as a sampled-data controller of period T."""

    def __init__(self, system: FastReferenceSystem, period: float):
        if not isinstance(system, FastReferenceSystem):
            raise InputError('physics.loop = "closed" runs the controller on the compiled kernel: it needs numba, '
                             'integration.kernel = "numba" and integration.qp_solver = "exact"')
        self.system, self.T = system, float(period)
        sc = system.sc
        self.N, self.n, self.m = system.N, system.n, system.m
        self.y = system.initial_state()
        self.out = np.empty(system.n_out)
        self.views = out_views(self.out, system.dims)
        self.hint = np.zeros_like(system.hint)
        self.stats = np.zeros(2, dtype=np.int64)  # Newton residual evaluations, Newton misses
        self.B_pinv = np.linalg.pinv(sc.B)  # [N, m, n]
        self.BtP = system.dz.BtP
        self.alpha = np.asarray(sc.alpha, float)
        self.compensation = system.options.compensation
        self._orders: dict[bytes, np.ndarray] = {}
        self._seg_at: float | None = None

    def _segment(self, t: float):
        """The switches (attack onsets, digraph, CBF pairs) in force over the period from ``t``."""
        sysm = self.system
        sysm.start_segment(t, self.y)
        seg = sysm._segment_seg
        N = self.N
        key = seg[2 * N:2 * N + N * N].tobytes()
        if key not in self._orders:
            self._orders[key] = topological_order(seg[2 * N:2 * N + N * N].reshape(N, N))
        return seg, self._orders[key]

    def step(self, t: float, x: np.ndarray, new_segment: bool) -> tuple[np.ndarray, int]:
        """Advance the controller over [t, t + T] from the measured states ``x`` [N, n]; returns the
        commanded velocity [N, n] and the number of infeasible QPs.  ``new_segment``: the switches
        may have changed since the last call.  Raises _Stop on a failure."""
        N, n = self.N, self.n
        y = self.y
        Nn = N * n
        y[:Nn] = x.ravel()
        if new_segment or self._seg_at is None:
            self._seg, self._order = self._segment(t)
            self._seg_at = t
        rho = y[2 * Nn + N:].copy()
        status = _implicit_step(t + self.T, self.T, y, y, self.system.fp, self.system.off, self.system.dims,
                                self._seg, self._order, self.out, self.hint, self.stats, NEWTON_TOL)
        if status == QP_FAILED:
            raise _Stop(t, STATUS_REASONS[QP_FAILED])
        v = (y[:Nn].reshape(N, n) - x) / self.T
        zeta = y[Nn:2 * Nn].reshape(N, n)
        if self.compensation:  # (eq: adaptively tuned parameter) with x held at the measurement
            w = np.einsum("imn,in->im", self.BtP, x - zeta)
            y[2 * Nn + N:] = rho + self.T * self.alpha * np.sqrt(np.einsum("im,im->i", w, w))
        if not np.all(np.isfinite(y)) or not np.all(np.isfinite(v)):
            raise _Stop(t, STATUS_REASONS[-2])
        if y[2 * Nn:].max() >= EXP_CAP:
            raise _Stop(t, STATUS_REASONS[-3])
        return v, int(status)

    def applied_input(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """u_k with A_i x_i + B_i u_i = v_i (least squares where B_i is not square)."""
        sc = self.system.sc
        return np.einsum("imn,in->im", self.B_pinv, v - np.einsum("iab,ib->ia", sc.A, x))


class _Stop(Exception):
    def __init__(self, t: float, reason: str):
        self.t, self.reason = t, reason


def simulate_closed_loop(sc: Scenario, system: FastReferenceSystem, body: str,
                         progress: ProgressFn | None = None) -> tuple[ReferenceRun, BodyRun, np.ndarray]:
    """Run the SAAR controller of ``system`` on the measured states of bodies of type ``body``.

    Returns the controller's record as a :class:`ReferenceRun` sampled every control period
    (``x``: the measured states, ``v``: the commanded velocities, ``u``: the input of the
    commanded velocity; the other signals as the controller computed them for the period starting
    at each sample), the bodies' :class:`BodyRun` and ``x_cmd`` [T, N, n], the positions the
    trackers followed (the integral of v, state frame).  A failure of the controller (a QP that could not be
    solved, a non-finite state, an adaptive exponent at its cap) stops the run with status
    "non-finite"; Ctrl-C with "interrupted"; both keep the samples computed so far.
    """
    if body == "none":
        raise InputError('physics.loop = "closed": the controller runs on measured bodies; choose --body '
                         'pointmass or quadrotor')
    T_c = sc.physics.control_period
    ctrl = SampledController(system, T_c)
    n_samples = int(math.floor(sc.duration / T_c + 1e-9)) + 1
    t = np.arange(n_samples) * T_c
    N, n, m, M = sc.N, sc.n, sc.m, sc.M
    rec = {"x": np.empty((n_samples, N, n)), "x_cmd": np.empty((n_samples, N, n)), "v": np.empty((n_samples, N, n)),
           "leaders": np.empty((n_samples, M, n)), "zeta": np.empty((n_samples, N, n)),
           "theta": np.empty((n_samples, N)), "rhohat": np.empty((n_samples, N)), "u": np.empty((n_samples, N, m)),
           "ubar": np.empty((n_samples, N, m)), "gammahat": np.empty((n_samples, N, m)),
           "gamma_a": np.empty((n_samples, N, m)), "gamma_ol": np.empty((n_samples, N, n)),
           "cbf_active": np.empty((n_samples, N, N), bool), "infeasible": np.empty(n_samples, int)}
    # periods at whose start the switches may change (attack onsets, link changes, neighbour lists)
    breaks = {int(math.ceil(b / T_c - 1e-9)) for b in system.breakpoints(0.0, sc.duration)}
    views = ctrl.views
    _, _, _, _, _, _, ubar_v, gammahat_v, gamma_a_v, gamma_ol_v, active_v, _ = views

    bodies = BodyLoop(sc, body, n_samples)
    tau = bodies.tracker.accel_tau
    a = np.zeros((N, n))
    x_cmd = np.array(sc.x0, dtype=float)
    every = max(1, round(PROGRESS_EVERY / T_c))
    status, stopped_at, reason, kept = "completed", None, None, 0

    def control(k: int, x: np.ndarray, leaders: np.ndarray) -> np.ndarray:
        """One controller period from the measurement x; records sample k and returns v_k."""
        _, zeta, theta, rho = system.unpack(ctrl.y)
        rec["x"][k], rec["x_cmd"][k], rec["leaders"][k] = x, x_cmd, leaders
        rec["zeta"][k], rec["theta"][k], rec["rhohat"][k] = zeta, theta, rho
        v, infeasible = ctrl.step(float(t[k]), x, k == 0 or k in breaks)
        rec["v"][k], rec["u"][k], rec["infeasible"][k] = v, ctrl.applied_input(x, v), infeasible
        rec["ubar"][k], rec["gammahat"][k], rec["gamma_a"][k] = ubar_v, gammahat_v, gamma_a_v
        rec["gamma_ol"][k], rec["cbf_active"][k] = gamma_ol_v, active_v > 0.5
        return v

    wall0 = time.perf_counter()
    try:
        leaders = system.leaders(0.0)
        v = control(0, np.array(sc.x0, dtype=float), leaders)
        bodies.place(sc.origin + sc.x0, v, None)
        for k in range(n_samples):
            if k > 0:
                leaders = system.leaders(float(t[k]))
            bodies.sense(k, sc.origin + leaders)
            if k > 0:
                pos, _ = bodies.measured()
                v_prev = v
                v = control(k, pos - sc.origin, leaders)
                a += T_c / (tau + T_c) * ((v - v_prev) / T_c - a)
            kept = k + 1
            if k == n_samples - 1:
                break
            bodies.act(sc.origin + x_cmd, v, a)
            x_cmd = x_cmd + T_c * v
            if progress is not None and k % every == 0:
                progress(float(t[k]))
    except _Stop as stop:
        status, stopped_at, reason = "non-finite", float(stop.t), stop.reason
    except KeyboardInterrupt:
        status, stopped_at, reason = "interrupted", float(t[max(kept - 1, 0)]), "interrupted by the user"
    finally:
        bodies.restore()
    wall = time.perf_counter() - wall0
    kept = max(kept, 1)
    run = ReferenceRun(t=t[:kept], **{key: val[:kept] for key, val in rec.items() if key != "x_cmd"}, status=status,
                       stopped_at=stopped_at, stop_reason=reason, n_rhs=kept, n_steps=kept,
                       newton_misses=int(ctrl.stats[1]), wall_s=wall)
    body_run = bodies.result(t, sc.origin + rec["x_cmd"], "completed" if status == "non-finite" else status)
    return run, body_run, rec["x_cmd"][:kept]
