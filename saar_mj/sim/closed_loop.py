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
   physics steps below are those of the reference loop.  Anti-windup: where the body
   certificate changed a follower's command in the period (brought it into the realisable set,
   a barrier, a backup), the body did not follow x_cmd, so its integral restarts from the
   measurement, x_cmd(t_{k+1}) = x_k + T v_k (conditional integration; without it a body held back
   by the certificate winds its target up, and the tracking law then commands ever more).

The first period's command is computed from the scene's initial states, where the bodies are
placed (with that command's velocity), so the run starts on the controller's own command.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..errors import InputError
from ..saar.attacks import EXP_CAP
from ..saar.compiled_reference import FastReferenceSystem
from ..saar.kernel import AVAILABLE, out_views
from ..saar.reference import ReferenceRun
from ..saar.stepper import EXP_CAPPED, NON_FINITE, STATUS_REASONS, topological_order
from ..scenario import Scenario
from .physics import PROGRESS_EVERY, BodyLoop, BodyRun, PhysicsFault, ProgressFn

NEWTON_TOL = 1e-10  # the follower Newton solves' residual, relative to max(1, |x_i|)
NEWTON_ITERATIONS = 50

if AVAILABLE:
    from ..saar.jit import njit_with
    from ..saar.stepper import _implicit_step

    @njit_with(cache=True, fastmath=False, error_model="numpy")
    def _control_period(t, T, x, y, fp, off, dims, seg, order, out, hint, stats, BtP, alpha, B_pinv, A, comp, v, u):
        """One controller period from the measured states x [N, n]: y = [x, zeta, theta, rhohat]
        advanced over [t, t + T] (steps 2 and 3 of the module docstring), the commanded velocity
        into v and its input into u (least squares through B_pinv = B_i^+).  Returns the number of
        infeasible QPs, or a negative stepper status."""
        N, n, m = dims[0], dims[1], dims[2]
        Nn = N * n
        rho0 = y[2 * Nn + N:].copy()
        for i in range(N):
            for a in range(n):
                y[i * n + a] = x[i, a]
        Jf = np.empty((N, n, n))  # the follower Newton matrices (unused here)
        status = _implicit_step(t + T, T, y, y, fp, off, dims, seg, order, out, hint, stats,
                                np.array([NEWTON_TOL, float(NEWTON_ITERATIONS)]), Jf,
                                np.zeros(1, dtype=np.int64))
        if status < 0:
            return status
        status = 0  # (a non-negative return counts Newton misses, which stats[1] holds already)
        for i in range(N):
            for a in range(n):
                v[i, a] = (y[i * n + a] - x[i, a]) / T
            if comp:  # (eq: adaptively tuned parameter) with x held at the measurement
                wn2 = 0.0
                for k in range(m):
                    acc = 0.0
                    for a in range(n):
                        acc += BtP[i, k, a] * (x[i, a] - y[Nn + i * n + a])
                    wn2 += acc * acc
                y[2 * Nn + N + i] = rho0[i] + T * alpha[i] * np.sqrt(wn2)
            for k in range(m):
                acc = 0.0
                for a in range(n):
                    r = v[i, a]
                    for b in range(n):
                        r -= A[i, a, b] * x[i, b]
                    acc += B_pinv[i, k, a] * r
                u[i, k] = acc
        for j in range(len(y)):
            if not np.isfinite(y[j]):
                return NON_FINITE
        for i in range(N):
            for a in range(n):
                if not np.isfinite(v[i, a]):
                    return NON_FINITE
        for j in range(2 * Nn, len(y)):
            if y[j] >= EXP_CAP:
                return EXP_CAPPED
        return status


class SampledController:
    """The SAAR controller of a compiled reference system as a sampled-data controller of period T."""

    def __init__(self, system: FastReferenceSystem, period: float):
        if not AVAILABLE or not isinstance(system, FastReferenceSystem):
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
        self.B_pinv = np.ascontiguousarray(np.linalg.pinv(sc.B))  # [N, m, n]
        self.A = np.ascontiguousarray(sc.A, dtype=float)
        self.BtP = np.ascontiguousarray(system.dz.BtP, dtype=float)
        self.alpha = np.ascontiguousarray(sc.alpha, dtype=float)
        self.compensation = bool(system.options.compensation)
        self.v = np.empty((self.N, self.n))
        self.u = np.empty((self.N, self.m))
        self._orders: dict[bytes, np.ndarray] = {}
        self._seg = self._order = None

    def step(self, t: float, x: np.ndarray, new_segment: bool) -> int:
        """Advance the controller over [t, t + T] from the measured states ``x`` [N, n] into
        ``self.v`` (commanded velocity) and ``self.u``; returns the number of infeasible QPs.
        ``new_segment``: the switches (attack onsets, digraph, CBF pairs) may have changed since
        the last call.  Raises _Stop on a failure."""
        sysm = self.system
        if new_segment or self._seg is None:
            N = self.N
            self.y[:N * self.n] = x.ravel()  # the neighbourhood scheme lists pairs from x
            sysm.start_segment(t, self.y)
            self._seg = sysm._segment_seg
            key = self._seg[2 * N:2 * N + N * N].tobytes()
            if key not in self._orders:
                self._orders[key] = topological_order(self._seg[2 * N:2 * N + N * N].reshape(N, N))
            self._order = self._orders[key]
        status = _control_period(t, self.T, x, self.y, sysm.fp, sysm.off, sysm.dims, self._seg, self._order,
                                 self.out, self.hint, self.stats, self.BtP, self.alpha, self.B_pinv, self.A,
                                 self.compensation, self.v, self.u)
        if status < 0:
            raise _Stop(t, STATUS_REASONS[status])
        return status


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
    n_samples = int(math.floor(sc.duration / T_c + 1e-9)) + 1
    sampler = _Sampler(sc, system, n_samples)
    bodies = BodyLoop(sc, body, n_samples)
    wall0 = time.perf_counter()
    status, stopped_at, reason, kept = _drive(sc, sampler, bodies, progress)
    wall = time.perf_counter() - wall0
    kept = max(kept, 1)
    rec, t = sampler.rec, sampler.t
    run = ReferenceRun(t=t[:kept], **{key: val[:kept] for key, val in rec.items() if key != "x_cmd"}, status=status,
                       stopped_at=stopped_at, stop_reason=reason, n_rhs=kept, n_steps=kept,
                       newton_misses=int(sampler.ctrl.stats[1]), wall_s=wall)
    followed = sc.origin + rec["x_cmd"][:bodies.kept]  # the bodies may hold one sample more than the controller
    body_run = bodies.result(t, followed, "completed" if status == "non-finite" else status,
                             reason if status == "physics-fault" else None)
    return run, body_run, rec["x_cmd"][:kept]


class _Sampler:
    """The sampled controller and its record, one sample per control period."""

    def __init__(self, sc: Scenario, system: FastReferenceSystem, n_samples: int):
        T_c = sc.physics.control_period
        self.system, self.ctrl = system, SampledController(system, T_c)
        self.n_samples, self.t = n_samples, np.arange(n_samples) * T_c
        N, n, m, M = sc.N, sc.n, sc.m, sc.M
        T = n_samples
        self.rec = {"x": np.empty((T, N, n)), "x_cmd": np.empty((T, N, n)), "v": np.empty((T, N, n)),
                    "leaders": np.empty((T, M, n)), "zeta": np.empty((T, N, n)), "theta": np.empty((T, N)),
                    "rhohat": np.empty((T, N)), "u": np.empty((T, N, m)), "ubar": np.empty((T, N, m)),
                    "gammahat": np.empty((T, N, m)), "gamma_a": np.empty((T, N, m)), "gamma_ol": np.empty((T, N, n)),
                    "cbf_active": np.empty((T, N, N), bool), "infeasible": np.empty(T, int)}
        # periods at whose start the switches may change (attack onsets, link changes, neighbour lists)
        self.breaks = {int(math.ceil(b / T_c - 1e-9)) for b in system.breakpoints(0.0, sc.duration)}
        self.rec["leaders"][0] = system.leaders(0.0)

    def __call__(self, k: int, x: np.ndarray, x_cmd: np.ndarray) -> np.ndarray:
        """One controller period from the measurement x (the trackers following x_cmd); records
        sample k (and the leaders of k + 1, which the step evaluated) and returns v_k."""
        rec, ctrl = self.rec, self.ctrl
        _, _, _, _, leaders_v, _, ubar_v, gammahat_v, gamma_a_v, gamma_ol_v, active_v, _ = ctrl.views
        _, zeta, theta, rho = self.system.unpack(ctrl.y)
        rec["x"][k], rec["x_cmd"][k] = x, x_cmd
        rec["zeta"][k], rec["theta"][k], rec["rhohat"][k] = zeta, theta, rho
        rec["infeasible"][k] = ctrl.step(float(self.t[k]), x, k == 0 or k in self.breaks)
        rec["v"][k], rec["u"][k] = ctrl.v, ctrl.u
        rec["ubar"][k], rec["gammahat"][k], rec["gamma_a"][k] = ubar_v, gammahat_v, gamma_a_v
        rec["gamma_ol"][k], rec["cbf_active"][k] = gamma_ol_v, active_v > 0.5
        if k + 1 < self.n_samples:
            rec["leaders"][k + 1] = leaders_v  # x_r(t_k + T)
        return ctrl.v.copy()


def _drive(sc: Scenario, control: _Sampler, bodies: BodyLoop, progress: ProgressFn | None):
    """The periods of the closed loop (module docstring, steps 1-4); returns (status, stopped_at,
    reason, samples kept)."""
    T_c, n_samples, t, leaders = sc.physics.control_period, control.n_samples, control.t, control.rec["leaders"]
    tau = bodies.tracker.accel_tau
    a = np.zeros((sc.N, sc.n))
    x_cmd = np.array(sc.x0, dtype=float)
    every = max(1, round(PROGRESS_EVERY / T_c))
    kept = 0
    try:
        v = control(0, np.array(sc.x0, dtype=float), x_cmd)
        bodies.place(sc.origin + sc.x0, v, None)
        for k in range(n_samples):
            bodies.sense(k, sc.origin + leaders[k])
            if k > 0:
                pos, _ = bodies.measured()
                v_prev = v
                v = control(k, pos - sc.origin, x_cmd)
                a += T_c / (tau + T_c) * ((v - v_prev) / T_c - a)
            kept = k + 1
            if k == n_samples - 1:
                break
            bodies.act(sc.origin + x_cmd, v, a)
            x_cmd = x_cmd + T_c * v
            held = bodies.changed  # anti-windup: a body whose command the certificate changed restarts
            if held.any():        # its target from where it was measured
                x_cmd[held] = bodies.tracker.pos[held] - sc.origin + T_c * v[held]
            if progress is not None and k % every == 0:
                progress(float(t[k]))
    except _Stop as stop:
        return "non-finite", float(stop.t), stop.reason, kept
    except KeyboardInterrupt:
        return "interrupted", float(t[max(kept - 1, 0)]), "interrupted by the user", kept
    except PhysicsFault as fault:  # a MuJoCo warning: the states before it are kept
        return "physics-fault", float(t[max(kept - 1, 0)]), fault.reason, kept
    finally:
        bodies.restore()
    return "completed", None, None, kept
