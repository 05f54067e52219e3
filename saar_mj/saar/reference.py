"""The SAAR reference layer: the paper's closed loop as one ODE, and its converged integration.

State y = [x (N n), zeta (N n), theta (N), rhohat (N)].  Leaders are exact: x_r(t) = e^{S t} x_r(0)
(eq: leader dynamics).  Followers obey dx_i = A_i x_i + B_i u_i (eq: follower dynamics), where
u_i is the CBF-filtered version of the corrupted input ubar_i = u^r_i + gamma^a_i, and
u^r_i = u^c_i - gammahat_i (eq: control input) with u^c_i = K_i x_i + H_i zeta_i
(eq: conventional control input).

The system is stiff (the compensator's boundary layer has a gain of order 1e4 1/s by t = 20 s),
so it is integrated with an implicit scipy solver, the QP evaluated inside the right-hand side,
restarted at the attack onset, and sampled through the solver's dense output.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..design import Design
from ..errors import InputError
from ..graph import GraphSchedule
from ..scenario import FIXED_STEP_METHODS, Scenario
from .attacks import EXP_CAP, Attacks
from .barrier import QPFailure, SafetyFilter, neighbour_pairs
from .compensator import compensation
from .jit import AVAILABLE, forget, when_loaded
from .observer import containment_information, observer_rates

CONTROLLERS = ("saar", "standard")
OBSERVERS = ("resilient", "fixed")


@dataclass(frozen=True)
class ControllerOptions:
    """Which parts of the SAAR controller are on (each switch is one ablation)."""

    controller: str = "saar"
    cbf: bool = True
    observer: str = "resilient"
    compensation: bool = True

    @classmethod
    def from_flags(cls, controller: str = "saar", no_cbf: bool = False, observer: str | None = None,
                   no_compensation: bool = False) -> "ControllerOptions":
        """Options from command-line style flags; ``standard`` fixes the other three parts."""
        if controller not in CONTROLLERS:
            raise InputError(f"--controller: must be one of {', '.join(CONTROLLERS)}; got {controller!r}")
        if observer is not None and observer not in OBSERVERS:
            raise InputError(f"--observer: must be one of {', '.join(OBSERVERS)}; got {observer!r}")
        if controller == "standard":
            if observer == "resilient":
                raise InputError("--observer resilient: the standard controller uses the fixed-gain observer")
            return cls("standard", cbf=False, observer="fixed", compensation=False)
        return cls("saar", cbf=not no_cbf, observer=observer or "resilient", compensation=not no_compensation)


class LeaderGenerator:
    """x_r(t) = e^{S t} x_r(0), through an eigendecomposition when S is well diagonalisable."""

    def __init__(self, S: np.ndarray, x0: np.ndarray):
        self.S, self.x0 = S, x0
        lam, V = np.linalg.eig(S)
        self._eig = None
        if np.linalg.cond(V) < 1e6:
            self._eig = (lam, V, np.linalg.solve(V, x0.T))

    def __call__(self, t: float) -> np.ndarray:
        if self._eig is not None:
            lam, V, c = self._eig
            return (V @ (np.exp(lam * t)[:, None] * c)).real.T
        import scipy.linalg  # here: only an S without a well-conditioned eigenbasis needs it

        return (scipy.linalg.expm(self.S * t) @ self.x0.T).T


@dataclass
class Signals:
    """Everything the closed loop computes at one instant."""

    leaders: np.ndarray  # [M, n]
    xi: np.ndarray  # [N, n]
    u: np.ndarray  # [N, m] applied input
    ubar: np.ndarray  # [N, m] corrupted input u^r + gamma^a
    gammahat: np.ndarray  # [N, m]
    gamma_a: np.ndarray  # [N, m]
    gamma_ol: np.ndarray  # [N, n]
    active: np.ndarray  # [N, N] bool
    infeasible: int
    dx: np.ndarray  # [N, n] follower velocity A x + B u
    dzeta: np.ndarray
    dtheta: np.ndarray
    drhohat: np.ndarray


class ReferenceSystem:
    """The closed-loop ODE for one scenario, controller choice and reference safety distance."""

    def __init__(self, sc: Scenario, dz: Design, options: ControllerOptions, d_s_reference: float | None = None):
        self.sc, self.dz, self.options = sc, dz, options
        self.d_s_reference = sc.d_s if d_s_reference is None else float(d_s_reference)
        self.N, self.n, self.m = sc.N, sc.n, sc.m
        self.leaders = LeaderGenerator(sc.S, sc.leaders_x0)
        self.attacks = Attacks(sc.attacks)
        self.graph = GraphSchedule(sc.adjacency, sc.pinning, sc.link_loss)
        self.filter = SafetyFilter(sc.A, sc.B, self.d_s_reference, sc.delta, sc.integration.qp_solver,
                                   sc.safety.input_bound, "joint" if sc.safety.joint else "sequential") \
            if options.cbf else None
        self.n_rhs = 0
        self.segment: tuple | None = None  # (attack switches, adjacency, pinning) held over a segment
        self.neighbourhood = options.cbf and sc.safety.neighbourhood
        self.radius = sc.safety.radius(self.d_s_reference)
        self.pairs: np.ndarray | None = None  # CBF pairs of the neighbourhood scheme (None: all pairs)
        self.speed_bound_violations = 0

    # state packing ------------------------------------------------------------------------
    def pack(self, x, zeta, theta, rhohat) -> np.ndarray:
        return np.concatenate([x.ravel(), zeta.ravel(), theta, rhohat])

    def unpack(self, y: np.ndarray):
        N, n = self.N, self.n
        x = y[: N * n].reshape(N, n)
        zeta = y[N * n: 2 * N * n].reshape(N, n)
        return x, zeta, y[2 * N * n: 2 * N * n + N], y[2 * N * n + N:]

    def initial_state(self) -> np.ndarray:
        sc = self.sc
        return self.pack(sc.x0, sc.zeta0, sc.theta0, sc.rhohat0)

    # closed loop --------------------------------------------------------------------------
    def start_segment(self, t: float, y: np.ndarray) -> None:
        """Hold the attack switches, the digraph and the CBF pair list of (t, y) until the next
        discontinuity."""
        self.segment = (self.attacks.onsets(t), *self.graph.at(t))
        if self.neighbourhood:
            x = self.unpack(y)[0]
            self.pairs = neighbour_pairs(x, self.radius)

    def breakpoints(self, t0: float, t1: float) -> list[float]:
        """Times in (t0, t1) where the right-hand side may jump (attack onsets, link changes and
        the neighbour-list refreshes)."""
        times = set(self.attacks.switch_times(t0, t1)) | set(self.graph.switch_times(t0, t1))
        if self.neighbourhood:
            T = self.sc.safety.refresh_period
            times |= {k * T for k in range(1, int(np.ceil(t1 / T))) if t0 < k * T < t1}
        return sorted(times)

    def signals(self, t: float, y: np.ndarray, segment: tuple | None = None) -> Signals:
        """All closed-loop signals at (t, y); ``segment`` holds the switches (else taken at t)."""
        sc, dz, opt = self.sc, self.dz, self.options
        x, zeta, theta, rhohat = self.unpack(y)
        leaders = self.leaders(t)
        on, adjacency, pinning = segment if segment is not None else (None, *self.graph.at(t))
        gamma_a, gamma_ol = self.attacks(t, on)
        xi = containment_information(zeta, leaders, adjacency, pinning)
        dzeta, dtheta = observer_rates(zeta, theta, xi, sc.S, sc.q, gamma_ol, opt.observer == "resilient", sc.c0)
        u_c = np.einsum("nij,nj->ni", dz.K, x) + np.einsum("nij,nj->ni", dz.H, zeta)
        if opt.compensation:
            gammahat, drhohat = compensation(t, x - zeta, rhohat, dz.BtP, sc.c, sc.alpha, sc.layer_floor)
        else:
            gammahat, drhohat = np.zeros_like(u_c), np.zeros(self.N)
        ubar = u_c - gammahat + gamma_a
        if self.filter is not None:
            u, active, infeasible = self.filter(x, ubar, self.pairs)
        else:
            u, active, infeasible = ubar, np.zeros((self.N, self.N), bool), 0
        dx = np.einsum("nij,nj->ni", sc.A, x) + np.einsum("nij,nj->ni", sc.B, u)
        return Signals(leaders, xi, u, ubar, gammahat, gamma_a, gamma_ol, active, infeasible, dx, dzeta, dtheta,
                       drhohat)

    def signals_batch(self, ts: np.ndarray, Y: np.ndarray) -> dict[str, np.ndarray]:
        """Signals at several samples (t_k, y_k), stacked along a first axis."""
        rows = [self.signals(float(t), y) for t, y in zip(ts, Y)]
        return {f: np.array([getattr(r, f) for r in rows]) for f in
                ("leaders", "u", "ubar", "gammahat", "gamma_a", "gamma_ol", "active", "infeasible", "dx")}

    def diagnose(self, t: float, y: np.ndarray) -> str:
        """The stiffness drivers at (t, y), for stop messages."""
        _, _, theta, rhohat = self.unpack(y)
        layer = np.maximum(np.exp(-self.sc.c * t * t), self.sc.layer_floor).min()
        return (f"boundary layer exp(-c_i t^2) = {layer:.2g}, max exp(rhohat_i) = {np.exp(min(rhohat.max(), 700)):.3g}, "
                f"max exp(theta_i) = {np.exp(min(theta.max(), 700)):.3g}")

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        self.n_rhs += 1
        s = self.signals(t, y, self.segment)
        return np.concatenate([s.dx.ravel(), s.dzeta.ravel(), s.dtheta, s.drhohat])


# ------------------------------------------------------------------------------------------
# Integration


@dataclass
class ReferenceRun:
    """Samples of the reference layer at the times ``t`` (uniform, period ``dt``)."""

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray  # dx/dt of the reference, used as velocity feed-forward
    leaders: np.ndarray
    zeta: np.ndarray
    theta: np.ndarray
    rhohat: np.ndarray
    u: np.ndarray
    ubar: np.ndarray
    gammahat: np.ndarray
    gamma_a: np.ndarray
    gamma_ol: np.ndarray
    cbf_active: np.ndarray
    infeasible: np.ndarray  # [T] number of infeasible QPs at each sample
    status: str  # completed | inaccurate (reached the end, see stop_reason) | interrupted | non-finite | timed-out
    stopped_at: float | None
    stop_reason: str | None
    n_rhs: int
    n_steps: int
    wall_s: float
    speed_bound_violations: int = 0  # samples (and fixed-grid steps) faster than the neighbourhood speed bound
    newton_misses: int = 0  # fixed grid: follower Newton solves that missed their tolerance (the step is halved)
    newton_unresolved: int = 0  # fixed grid: steps kept at the smallest size with a Newton miss
    rejected_steps: int = 0  # fixed grid: steps rejected by the error indicators or a Newton miss, and halved
    steps_at_min: int = 0  # fixed grid: steps accepted at the smallest size above the tolerance, not at a QP switch
    qp_switch_steps: int = 0  # fixed grid: steps accepted at the smallest size above the tolerance across a QP switch
    qp_switch_worst: float = 0.0  # the largest error indicator / step_tol of those steps
    companion: dict | None = None  # fixed grid: the companion run's numbers (integration.companion)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else float("nan")

    @classmethod
    def hold(cls, sc: Scenario, seconds: float) -> "ReferenceRun":
        """A reference that keeps every follower at its initial state and the leaders still, sampled
        every control period for ``seconds`` (hover and fault experiments on the bodies)."""
        T = round(seconds / sc.physics.control_period) + 1
        x = np.broadcast_to(sc.x0, (T, sc.N, sc.n)).copy()

        def zeros(*shape):
            return np.zeros((T, *shape))

        return cls(t=np.arange(T) * sc.physics.control_period, x=x, v=np.zeros_like(x),
                   leaders=np.broadcast_to(sc.leaders_x0, (T, sc.M, sc.n)).copy(), zeta=zeros(sc.N, sc.n),
                   theta=zeros(sc.N), rhohat=zeros(sc.N), u=zeros(sc.N, sc.m), ubar=zeros(sc.N, sc.m),
                   gammahat=zeros(sc.N, sc.m), gamma_a=zeros(sc.N, sc.m), gamma_ol=zeros(sc.N, sc.n),
                   cbf_active=np.zeros((T, sc.N, sc.N), bool), infeasible=np.zeros(T, int), status="completed",
                   stopped_at=None, stop_reason=None, n_rhs=0, n_steps=0, wall_s=0.0)


ProgressFn = Callable[[float], None]


class _Samples:
    """The output arrays of a run, filled sample by sample (k_next: the next to fill)."""

    FIELDS = ("x", "v", "leaders", "zeta", "theta", "rhohat", "u", "ubar", "gammahat", "gamma_a", "gamma_ol",
              "cbf_active", "infeasible")

    def __init__(self, system: ReferenceSystem, duration: float, sample_period: float):
        n_samples = int(math.floor(duration / sample_period + 1e-9)) + 1
        self.system, self.period = system, sample_period
        self.t = np.arange(n_samples) * sample_period
        N, n, m, M = system.N, system.n, system.m, system.sc.M
        shapes = {"x": (N, n), "v": (N, n), "leaders": (M, n), "zeta": (N, n), "theta": (N,), "rhohat": (N,),
                  "u": (N, m), "ubar": (N, m), "gammahat": (N, m), "gamma_a": (N, m), "gamma_ol": (N, n),
                  "cbf_active": (N, N), "infeasible": ()}
        self.out = {k: np.empty((n_samples, *shapes[k]), bool if k == "cbf_active" else
                                int if k == "infeasible" else float) for k in self.FIELDS}
        self.k_next = 0
        self.speed_first = math.nan  # first sample time faster than the neighbourhood speed bound

    def record(self, Y: np.ndarray, *evaluated) -> None:
        """Store the states Y [K, ny] as the next samples (with the closed-loop rows the fixed-grid
        integrator evaluated already)."""
        system, out = self.system, self.out
        ks = slice(self.k_next, self.k_next + len(Y))
        s = system.signals_batch(self.t[ks], Y, *evaluated)
        if system.neighbourhood:  # the neighbourhood radius argument needs the speed bound
            speed2 = np.einsum("kni,kni->kn", s["dx"], s["dx"]).max(axis=1)
            fast = np.flatnonzero(speed2 > system.sc.safety.speed_bound ** 2)
            system.speed_bound_violations += len(fast)
            if len(fast) and math.isnan(self.speed_first):
                self.speed_first = float(self.t[self.k_next + fast[0]])
        N, n = system.N, system.n
        x, zeta, theta, rhohat = np.split(Y, [N * n, 2 * N * n, 2 * N * n + N], axis=1)
        out["x"][ks], out["zeta"][ks] = x.reshape(-1, N, n), zeta.reshape(-1, N, n)
        out["theta"][ks], out["rhohat"][ks] = theta, rhohat
        for key, name in (("v", "dx"), ("leaders", "leaders"), ("u", "u"), ("ubar", "ubar"),
                          ("gammahat", "gammahat"), ("gamma_a", "gamma_a"), ("gamma_ol", "gamma_ol"),
                          ("cbf_active", "active"), ("infeasible", "infeasible")):
            out[key][ks] = s[name]
        self.k_next += len(Y)

    def record_or_stop(self, Y: np.ndarray, *evaluated) -> None:
        """record, a QP failure at a sample stopping the run there."""
        try:
            self.record(Y, *evaluated)
        except QPFailure as exc:
            raise _Stop(self.t[self.k_next], str(exc)) from None

    def trimmed(self) -> dict[str, np.ndarray]:
        """The samples filled so far (no copy of a complete run)."""
        kept = self.k_next
        def trim(v):
            return v if kept == len(v) else v[:kept].copy()
        return {"t": trim(self.t), **{k: trim(v) for k, v in self.out.items()}}


def _unhealthy(system: ReferenceSystem, y: np.ndarray) -> str | None:
    """Why the state y cannot be continued from (None: it can)."""
    if not np.all(np.isfinite(y)):
        return "the state became non-finite"
    _, _, theta, rhohat = system.unpack(y)
    if theta.max() >= EXP_CAP or rhohat.max() >= EXP_CAP:
        return "an adaptive gain exponent (theta_i or rhohat_i) reached the overflow cap"
    return None


def _fixed_grid_segment(fixed, y, t_a, t_b, step, samples: _Samples, progress, deadline) -> np.ndarray:
    """Step y over the segment [t_a, t_b] on the fixed grid, in chunks of at most 0.05 s (for the
    progress report and the guards).  Returns the new state."""
    from .stepper import step_grid

    fixed.restart()
    ts_all, keep_all = step_grid(t_a, t_b, step, samples.period)
    chunk = max(1, int(round(0.05 / step)))
    for j0 in range(0, len(ts_all) - 1, chunk):
        ts, keep = ts_all[j0:j0 + chunk + 1], keep_all[j0:j0 + chunk + 1]
        Y, rows, row_status, y, t_reached, bad = fixed.advance(ts, keep, y, t_b)
        if len(Y):
            samples.record_or_stop(Y, rows, row_status)
            if progress is not None:
                progress(t_reached)
        if bad:
            raise _Stop(t_reached, bad)
        deadline.check(t_reached)
    return y


def _adaptive_segment(system, solver_cls, method, y, t_a, t_b, samples: _Samples, progress, deadline,
                      rtol, atol, max_step, min_step, steps: list[int]) -> np.ndarray:
    """Integrate the segment [t_a, t_b] with a scipy solver, sampling through its dense output.
    Returns the new state; steps[0] counts the steps taken."""
    solver = solver_cls(system.rhs, t_a, y, t_b, rtol=rtol, atol=atol, max_step=max_step)
    t_samples = samples.t
    while solver.status == "running":
        try:
            msg = solver.step()
        except QPFailure as exc:
            raise _Stop(solver.t, str(exc)) from None
        steps[0] += 1
        if solver.status == "failed":
            raise _Stop(solver.t, f"the {method} solver failed: {msg}")
        bad = _unhealthy(system, solver.y)
        if bad:
            raise _Stop(solver.t, bad)
        if solver.step_size is not None and solver.step_size < min_step and t_b - solver.t > 1e-6:
            raise _Stop(solver.t, f"the step size collapsed to {solver.step_size:.3g} s "
                                  f"({system.diagnose(solver.t, solver.y)})")
        deadline.check(solver.t)
        k0 = k_end = samples.k_next
        while k_end < len(t_samples) and t_samples[k_end] <= solver.t + 1e-12:
            k_end += 1
        if k_end > k0:
            ts = t_samples[k0:k_end]
            Y = solver.dense_output()(ts).T
            Y[np.abs(ts - solver.t) <= 1e-12] = solver.y  # a sample on the step's end takes the accepted state
            samples.record_or_stop(Y)
            if progress is not None:
                progress(solver.t)
    return solver.y


class _CompileClock:
    """Seconds spent in numba's compiler (its "numba:compile" events, nested ones counted once)
    since the clock was made; 0 without numba."""

    def __init__(self):
        self.seconds, self._depth, self._since = 0.0, 0, 0.0
        if AVAILABLE:
            when_loaded(self._listen)  # numba is imported by the first kernel that compiles, if any

    def _listen(self, numba) -> None:
        from numba.core import event

        clock = self

        class _Listener(event.Listener):
            def on_start(self, ev):
                if clock._depth == 0:
                    clock._since = time.perf_counter()
                clock._depth += 1

            def on_end(self, ev):
                clock._depth -= 1
                if clock._depth == 0:
                    clock.seconds += time.perf_counter() - clock._since

        self._event, self._listener = event, _Listener()
        event.register("numba:compile", self._listener)

    def close(self) -> None:
        forget(self._listen)
        if hasattr(self, "_listener"):
            self._event.unregister("numba:compile", self._listener)
            del self._listener


class _Deadline:
    """The wall-time limit of a run, on the time spent integrating: the kernels' compile time (a
    first run on an empty cache) does not count."""

    def __init__(self, seconds: float):
        self.seconds, self.start = seconds, time.perf_counter()
        self.compiling = _CompileClock()

    def __enter__(self) -> "_Deadline":
        return self

    def __exit__(self, *exc) -> None:
        self.compiling.close()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def check(self, t: float) -> None:
        if self.elapsed() - self.compiling.seconds > self.seconds:
            raise _Stop(t, f"the wall-time limit of {self.seconds:g} s (integration.wall_timeout, compile time "
                           f"not counted) was reached", "timed-out")


def _fixed_grid_counters(system: ReferenceSystem, fixed, samples: _Samples) -> tuple[dict, dict]:
    """The fixed-grid integrator's counters for the ReferenceRun, and its events (count, first
    time) by kind; the steps faster than the speed bound join the samples' count."""
    counters = dict(newton_misses=0, newton_unresolved=0, rejected_steps=0, steps_at_min=0, qp_switch_steps=0,
                    qp_switch_worst=0.0)
    if fixed is None:
        return counters, {}
    from .stepper import ABOVE_TOL, EVENT_COUNTS, NEWTON_UNRESOLVED, QP_SWITCH, REJECTED, SPEED_BOUND  # fixed grid only
    counters = dict(newton_misses=int(fixed.stats[:, 1].sum()), newton_unresolved=int(fixed.counts[NEWTON_UNRESOLVED]),
                    rejected_steps=int(fixed.counts[REJECTED]), steps_at_min=int(fixed.counts[ABOVE_TOL]),
                    qp_switch_steps=int(fixed.counts[QP_SWITCH]), qp_switch_worst=float(fixed.switch_worst[0]))
    events = {k: (int(fixed.counts[k]), float(fixed.events[e])) for e, k in enumerate(EVENT_COUNTS) if fixed.counts[k]}
    if SPEED_BOUND in events:
        system.speed_bound_violations += events[SPEED_BOUND][0]
        samples.speed_first = float(np.fmin(samples.speed_first, events[SPEED_BOUND][1]))
    return counters, events


def _inaccuracies(system: ReferenceSystem, method: str, events: dict, speed_first: float) -> list[str]:
    """What keeps a run that reached its end from being accurate (empty: nothing)."""
    problems = []
    if events:  # the fixed-grid integrator's events (an adaptive run has none)
        from .stepper import ABOVE_TOL, MAX_HALVINGS, NEWTON_UNRESOLVED

        if ABOVE_TOL in events:
            n, t = events[ABOVE_TOL]
            problems.append(f"the {method} integrator kept {n} step(s) at its smallest size "
                            f"(step / 2^{MAX_HALVINGS}) with an error indicator above step_tol = "
                            f"{system.sc.integration.step_tol:g} (first at t = {t:.4f} s)")
        if NEWTON_UNRESOLVED in events:
            n, t = events[NEWTON_UNRESOLVED]
            problems.append(f"{n} step(s) at the smallest size kept a follower Newton solve that missed its "
                            f"tolerance (first at t = {t:.4f} s)")
    if system.speed_bound_violations:
        problems.append(f"a follower moved faster than the neighbourhood scheme's speed_bound = "
                        f"{system.sc.safety.speed_bound:g} m/s at {system.speed_bound_violations} check(s) "
                        f"(first at t = {speed_first:.4f} s), so the pair lists do not certify the run")
    return problems


def integrate(system: ReferenceSystem, duration: float, sample_period: float,
              progress: ProgressFn | None = None, rtol: float | None = None, atol: float | None = None,
              method: str | None = None, max_step: float | None = None,
              wall_timeout: float | None = None, min_step: float = 1e-10, step: float | None = None) -> ReferenceRun:
    """Integrate ``system`` on [0, duration] and sample it every ``sample_period`` seconds.

    The solver restarts at every attack switch (the right-hand side jumps there).  The run stops
    early, keeping the samples computed so far, when the state turns non-finite or an adaptive
    exponent reaches the overflow cap (status "non-finite"), when the step size collapses below
    ``min_step`` (status "non-finite" with the reason), when the wall time spent integrating
    exceeds ``wall_timeout`` (status "timed-out"; numba's compile time does not count), or on
    Ctrl-C (status "interrupted").  A run that reaches the end is "inaccurate" rather than
    "completed" when a fixed-grid integrator kept a step at its smallest size above its tolerance
    or with a follower Newton solve that missed, when a follower broke the neighbourhood
    scheme's speed bound (at a sample, or at a fixed-grid step), or when its companion run
    (integration.companion, on by default) disagrees with it; ``stop_reason`` says which, how
    often and when first.
    """
    settings = system.sc.integration
    method = method or settings.method
    step = step or settings.step
    with _Deadline(wall_timeout or settings.wall_timeout) as deadline:
        if method not in FIXED_STEP_METHODS:
            adaptive = (_scipy_solver(method), rtol or settings.rtol, atol or settings.atol,
                        max_step or settings.max_step, min_step)
            return _integrate_with(system, method, None, None, adaptive, duration, sample_period, progress, deadline)
        from .stepper import FixedGrid

        run = _integrate_with(system, method, FixedGrid(system, method), step, None, duration, sample_period,
                              progress, deadline)
        if settings.companion_on(method) and run.status == "completed":
            _check_companion(system, method, run, duration, sample_period, step, deadline)
            run.wall_s = deadline.elapsed()
        return run


def _scipy_solver(method: str):
    """The adaptive solver class named ``method``."""
    if method == "Radau":
        from .radau import Radau  # scipy's Radau without importing scipy.integrate

        return Radau
    import scipy.integrate  # here: the fixed-grid methods and Radau run without it (and its scipy.optimize)

    return getattr(scipy.integrate, method)


def _integrate_with(system: ReferenceSystem, method: str, fixed, step: float | None, adaptive: tuple | None,
                    duration: float, sample_period: float, progress: ProgressFn | None,
                    deadline: "_Deadline") -> ReferenceRun:
    """One integration of ``system``: with the fixed-grid integrator ``fixed`` on ``step``, or with
    the scipy solver ``adaptive`` = (class, rtol, atol, max_step, min_step); see :func:`integrate`."""
    samples = _Samples(system, duration, sample_period)
    status, stopped_at, reason = "completed", None, None
    steps = [0]  # the adaptive solver's steps
    system.n_rhs = 0
    system.speed_bound_violations = 0
    y = system.initial_state()
    samples.record(y[None, :])
    t_breaks = [0.0] + system.breakpoints(0.0, duration) + [duration]
    try:
        for t_a, t_b in zip(t_breaks[:-1], t_breaks[1:]):
            system.start_segment(t_a, y)
            if fixed is not None:
                y = _fixed_grid_segment(fixed, y, t_a, t_b, step, samples, progress, deadline)
            else:
                y = _adaptive_segment(system, adaptive[0], method, y, t_a, t_b, samples, progress, deadline,
                                      *adaptive[1:], steps)
    except _Stop as stop:
        status, stopped_at, reason = stop.status, float(stop.t), stop.reason
    except KeyboardInterrupt:
        status, stopped_at, reason = "interrupted", float(samples.t[samples.k_next - 1]), "interrupted by the user"
    system.segment = None
    n_steps = steps[0] if fixed is None else int(fixed.counts[0])
    counters, events = _fixed_grid_counters(system, fixed, samples)
    if status == "completed":
        problems = _inaccuracies(system, method, events, samples.speed_first)
        if problems:
            status, reason = "inaccurate", "; ".join(problems)
    return ReferenceRun(**samples.trimmed(), status=status, stopped_at=stopped_at, stop_reason=reason,
                        n_rhs=system.n_rhs, n_steps=n_steps, speed_bound_violations=system.speed_bound_violations,
                        **counters, wall_s=deadline.elapsed())


COMPANION_TOL = 0.25  # the companion run's step_tol relative to the run's
COMPANION_TAIL_RTOL = 0.02  # agreement: the tail bounds of ||e_c|| within 2 % of the companion's,
COMPANION_DISTANCE_ATOL = 1e-3  # m, and the minimum pair distances within 1 mm


def _outputs_that_matter(system: ReferenceSystem, run: ReferenceRun) -> tuple[float, float]:
    """(tail bound of ||e_c||, minimum pair distance) of a run of ``system``."""
    from ..metrics import containment_error, ec_norm, min_pair_distance, tail_max

    return (tail_max(ec_norm(containment_error(run.x, run.leaders, system.dz.W)), run.t), min_pair_distance(run.x))


def _check_companion(system: ReferenceSystem, method: str, run: ReferenceRun, duration: float, sample_period: float,
                     step: float, deadline: "_Deadline") -> None:
    """Integrate the run again at step_tol * COMPANION_TOL and compare the outputs that matter: a run
    whose local errors each stay within the tolerance can still end far from the solution where the
    compensator's boundary layer amplifies them, and a run within COMPANION_TAIL_RTOL of its
    companion's tail bound and COMPANION_DISTANCE_ATOL of its minimum distance is converged in them.
    ``run`` becomes "inaccurate" where they part, or where the companion stops before the end;
    run.companion holds the companion's numbers."""
    from .stepper import FixedGrid

    fixed = FixedGrid(system, method)
    fixed.tol *= COMPANION_TOL
    twin = _integrate_with(system, method, fixed, step, None, duration, sample_period, None, deadline)
    tail, dmin = _outputs_that_matter(system, run)
    run.companion = {"step_tol": fixed.tol, "status": twin.status, "steps": twin.n_steps,
                     "rejected_steps": twin.rejected_steps, "rhs_evaluations": twin.n_rhs}
    if twin.status not in ("completed", "inaccurate"):
        run.status = "interrupted" if twin.status == "interrupted" else "inaccurate"
        run.stop_reason = (f"its companion run at step_tol = {fixed.tol:g} stopped at t = {twin.stopped_at:.4f} s "
                           f"({twin.stop_reason}), so the run is unchecked")
        return
    twin_tail, twin_dmin = _outputs_that_matter(system, twin)
    run.companion.update(ec_norm_tail_max=twin_tail, min_pair_distance=twin_dmin)
    parts = []
    if not abs(tail - twin_tail) <= COMPANION_TAIL_RTOL * twin_tail:
        parts.append(f"a tail bound of ||e_c|| of {tail:.4g} against the companion's {twin_tail:.4g}")
    if not abs(dmin - twin_dmin) <= COMPANION_DISTANCE_ATOL:
        parts.append(f"a minimum pair distance of {dmin:.5f} m against the companion's {twin_dmin:.5f} m")
    if parts:
        run.status = "inaccurate"
        run.stop_reason = (f"the {method} run is not converged: it ends with {' and '.join(parts)} "
                           f"(its companion run at step_tol = {fixed.tol:g})")


class _Stop(Exception):
    def __init__(self, t: float, reason: str, status: str = "non-finite"):
        self.t, self.reason, self.status = t, reason, status
