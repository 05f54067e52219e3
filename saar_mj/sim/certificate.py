"""The body certificate: a braking-distance safety filter on the measured body states.

The paper's CBF certifies the *reference*; nothing in it sees the bodies.  This module certifies
the bodies themselves.  Every control period it takes the measured positions ``p`` and
velocities ``v`` of the followers (noise included) and the accelerations their tracking laws
command, ``a_nom``, and returns the nearest accelerations that keep every pair and every body and
the floor outside their braking distance.  It never reads the reference, so it holds whatever
the reference does (the SAAR reference, ``--no-cbf``, the standard controller, faults).

Construction (after Wang, Ames and Egerstedt, "Safety barrier certificates for collisions-free
multirobot systems", IEEE Transactions on Robotics 33(3), 2017, written out here for this use)
--------------------------------------------------------------------------------------------

Treat follower i as a double integrator ``p_i'' = a_i`` that can accelerate at ``alpha_i`` in
every direction (every ``a`` with ``|a_k| <= alpha_i`` per axis is realised without being cut,
so in any direction it can brake at ``alpha_i`` or more).  For a pair let ``dp = p_i - p_j``,
``dv = v_i - v_j``, ``r = ||dp||``, ``n = dp / r`` and ``A = alpha_i + alpha_j``.  The pair closes at
the normal speed ``s = -n . dv``; braking together at their bounds, the two stop closing after
``s^2 / (2 A)`` of distance.  So the pair can still keep ``r >= D`` exactly when
``s <= sqrt(2 A (r - D))``:

    h_ij = sqrt(2 A (r - D)) + n . dv >= 0                                  (braking barrier)

Along a trajectory, with ``r' = n . dv`` and ``(n . dv)' = n . (a_i - a_j) + (||dv||^2 - (n . dv)^2) / r``,

    h_ij' = n . (a_i - a_j) + (||dv||^2 - (n . dv)^2) / r + A (n . dv) / sqrt(2 A (r - D)).

The certificate asks ``h_ij' >= -gamma h_ij^3`` (the cubic class-K function of the paper,
``gamma = GAMMA``), i.e. ``n . (a_j - a_i) <= c_ij`` with

    c_ij = gamma h_ij^3 + (||dv||^2 - (n . dv)^2) / r + A (n . dv) / sqrt(2 A (r - D)),

and splits it between the two agents in proportion to their bounds: agent i takes
``-n . a_i <= alpha_i / A c_ij`` and agent j ``n . a_j <= alpha_j / A c_ij`` (together they give
the pair's row).  At ``h_ij = 0`` both agents braking at their bounds along ``n`` satisfies the
rows (the last term of ``c_ij`` is then ``-A`` and the middle one non-negative), so a single pair
is always feasible.  The floor is one more barrier per body, with ``z`` the height above the
floor and ``alpha_i`` alone: ``h_i = sqrt(2 alpha_i (z - D_floor)) + v_z``, giving the row
``-a_z <= gamma h_i^3 + alpha_i v_z / sqrt(2 alpha_i (z - D_floor))``.

Each agent solves its own small QP, ``min ||a - a_nom,i||^2`` over its rows, and, once any barrier
row binds, also ``|a_k| <= alpha_i`` (so that the body realises the safe acceleration unclipped);
an agent whose rows all hold at ``a_nom`` keeps ``a_nom`` untouched.  The QP is solved exactly
(:func:`_project`, the dual active-set method of Goldfarb and Idnani: the projection onto a
polytope in R^3 has at most three active rows).  Where it is infeasible,
or a pair is already inside ``D``, no slack is used: the agent and the partners of its violated
rows *brake*, each axis at ``alpha`` (``a = -clip(v / dt, -alpha, alpha)``), and the control
period is counted (``backup``).

Where the numbers come from (:func:`body_bounds`, from the compiled model)
-------------------------------------------------------------------------

* ``alpha``: point mass, its force limit over its mass, less gravity on the z axis
  (``f_max / m - g``).  Quadrotor: the half-width of the largest cube of accelerations around
  hover that the tracker's force limits leave (thrust between ``MIN_LIFT m g`` and the cap, tilt
  at most ``TILT_MAX``): ``min(g - f_min/m, f_cap/m - g, g tan(tilt) / (sqrt 2 + tan(tilt)),
  the cube corner on the cap sphere)``.
* ``a_max``: the largest acceleration the body can realise at all (point mass
  ``sqrt(2 (f/m)^2 + (f/m + g)^2)``; quadrotor ``f_cap / m + g``).
* ``lag``: the quadrotor realises a commanded acceleration late: its thrust direction follows
  through the attitude loop, whose closed-loop polynomial ``tau s^3 + s^2 + 2 zeta w s + w^2``
  has the mean delay ``2 zeta / w`` (0.15 s), and its thrust magnitude through the motors' lag
  ``tau`` (``dynprm``).  ``lag = max(2 zeta / w, tau) + dt / 2`` (the hold adds half a period).
  The point mass's forces act at once: ``lag = dt / 2`` is covered by the term below, so 0.

The distance ``D``, and what is guaranteed
-----------------------------------------

* Discretisation.  The command is held for one control period ``dt``.  If ``h_ij >= 0`` at a
  sample, the closing speed is at most ``sqrt(2 A (r - D))``; within the period the pair can close
  by at most that times ``dt`` plus ``(a_max,i + a_max,j) dt^2 / 2``.  The smallest distance this
  leaves over all ``r >= D`` is ``D - (A + a_max,i + a_max,j) dt^2 / 2``.  So
  ``D = d_s + (alpha_i + alpha_j + a_max,i + a_max,j) dt^2 / 2`` (1e-2 m for point masses, whose
  bound is large; 4e-5 m for quadrotors).
* Lag.  The barrier is posed on the state one lag ahead, predicted with the measured
  (realised) acceleration ``a_r``: ``p^ = p + lag v + lag^2 a_r / 2``, ``v^ = v + lag a_r``; an
  acceleration commanded now acts from then on.  The body's position one lag ahead differs
  from ``p^`` by at most ``lag^2 / 2`` times the largest change of the realised acceleration
  within the lag.  Taking that change to be at most ``alpha_i`` adds ``(alpha_i + alpha_j) lag^2 / 2``
  to ``D`` (0.12 m for the Crazyflie-scale quadrotor).

So for point masses the guarantee is exact up to the stated discretisation term (the command
is what acts; the realised acceleration equals it unless a force is cut at ``f_max``): the body
centres stay at least ``d_s`` apart and ``d_s / 2`` above the floor whenever the QPs are feasible
and the pairs start outside ``D``.  For quadrotors it is conditional on the realised
acceleration following the prediction (changing by at most ``alpha`` within one lag); the
physics loop measures it (``max_accel_error``: the largest ``||a_realised - a_commanded||``,
``max_accel_change_lag``: the largest change of the realised acceleration within one lag) and
reports both.  The backup brake is safe by construction only in the sense of the stopping
distance; its periods are counted (``body_filter_backup_steps``) so that no silent slack hides.

Interface: ``cert = BodyCertificate(bounds, d_s, N)``, then every control period
``safe = cert(p, v, a_nom, a_real)`` (arrays [N, 3], world frame; ``a_real`` the measured
realised accelerations, used for the lag prediction) returns a :class:`Certified`: the safe
accelerations, the rows it changed, ``||a - a_nom||`` per agent and whether a backup was used.
It holds no reference to MuJoCo, so any loop (the physics layer, a closed loop on measured
states) can call it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GAMMA = 1.0  # s/m^2: class-K function kappa(h) = GAMMA h^3 of the barrier condition h' >= -kappa(h)


@dataclass(frozen=True)
class BodyBounds:
    """What the certificate needs to know of a body type (SI units); see the module docstring."""

    alpha: float  # m/s^2, acceleration the body realises in every direction (cube half-width)
    a_max: float  # m/s^2, largest acceleration it can realise at all
    lag: float  # s, delay from commanded to realised acceleration (0: none)
    dt: float  # s, control period
    floor_z: float = 0.0  # m, world height of the floor

    def distance(self, d_s: float) -> float:
        """``D`` of a pair of such bodies: ``d_s`` plus the discretisation and lag terms (m)."""
        return d_s + (2 * self.alpha + 2 * self.a_max) * self.dt**2 / 2 + 2 * self.alpha * self.lag**2 / 2

    def floor_distance(self, d_s: float) -> float:
        """``D_floor``: the lowest certified centre height above the floor, ``d_s / 2`` plus the same terms for one body."""
        return d_s / 2 + (self.alpha + self.a_max) * self.dt**2 / 2 + self.alpha * self.lag**2 / 2


def body_bounds(tracker, control_period: float) -> BodyBounds:
    """The :class:`BodyBounds` of a tracker's body, from the numbers it read from the compiled model."""
    g, m = tracker.gravity, tracker.mass
    floor_z = float(tracker.scene.model.geom_pos[tracker.scene.floor_geom, 2]) if tracker.scene.floor_geom >= 0 else 0.0
    if tracker.scene.body == "pointmass":
        fa = tracker.f_max / m
        return BodyBounds(alpha=fa - g, a_max=math.sqrt(2 * fa**2 + (fa + g) ** 2), lag=0.0, dt=control_period,
                          floor_z=floor_z)
    cap, lift = tracker.thrust_cap / m, tracker._lift_min / m
    tan = math.tan(tracker.TILT_MAX)
    # Cube corner (beta, beta, g + beta) on the cap sphere: 3 beta^2 + 2 g beta + g^2 - cap^2 = 0.
    corner = (-2 * g + math.sqrt(4 * g * g - 12 * (g * g - cap * cap))) / 6
    alpha = min(g - lift, cap - g, g * tan / (math.sqrt(2.0) + tan), corner) * (1 - 1e-9)
    lag = max(2 * tracker.zeta_att / tracker.omega_att, tracker.motors.tau) + control_period / 2
    return BodyBounds(alpha=alpha, a_max=cap + g, lag=lag, dt=control_period, floor_z=floor_z)


@dataclass
class Certified:
    """One control period's answer of :class:`BodyCertificate` (arrays are the certificate's buffers)."""

    acc: np.ndarray  # [N, 3] safe accelerations, m/s^2
    rows: np.ndarray  # [N] bool: agents whose acceleration was changed (QP or backup)
    override: np.ndarray  # [N] ||acc - a_nom||, m/s^2
    backup: bool  # any agent braked on the backup in this period


class BodyCertificate:
    """The braking-distance filter of the module docstring for N bodies of one type."""

    def __init__(self, bounds: BodyBounds, d_s: float, N: int, gamma: float = GAMMA):
        self.bounds, self.d_s, self.N, self.gamma = bounds, d_s, N, gamma
        self.D = bounds.distance(d_s)
        self.D_floor = bounds.floor_z + bounds.floor_distance(d_s)
        self.t_brake = max(bounds.dt, bounds.lag)  # s: the backup brakes v / t_brake, at most alpha per axis
        self.alpha = np.full(N, bounds.alpha)
        self.a_max = np.full(N, bounds.a_max)
        K = N + 7  # rows per agent at most: N - 1 pairs, the floor, 6 box faces
        self._G = np.zeros((N, K, 3))
        self._b = np.zeros((N, K))
        self._j = np.zeros((N, K), dtype=np.int64)
        self._acc = np.zeros((N, 3))
        self._rows = np.zeros(N, dtype=np.bool_)
        self._override = np.zeros(N)
        self._pv = np.zeros((2, N, 3))  # the predicted positions and velocities of the last call
        self._p, self._v = self._pv[0], self._pv[1]
        self._prm = np.array([bounds.lag, self.D, self.D_floor, gamma, self.t_brake])
        self._limits = np.stack([np.full(N, bounds.alpha), np.full(N, bounds.a_max)])  # alpha_i, a_max,i
        self._work = np.zeros((N, 3))  # per call: the pushes out of D
        self._flags = np.zeros((2, N), dtype=np.bool_)  # per call: violated at a_nom, braking
        self._zero = np.zeros((N, 3))
        self._out = Certified(self._acc, self._rows, self._override, False)

    def predict(self, p: np.ndarray, v: np.ndarray, a_real: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The state one lag ahead: ``p + lag v + lag^2 a_real / 2``, ``v + lag a_real`` (what the kernel
        computes first; here for inspection)."""
        L = self.bounds.lag
        a_real = self._zero if a_real is None else a_real
        return p + L * v + (0.5 * L * L) * a_real, v + L * a_real

    def __call__(self, p: np.ndarray, v: np.ndarray, a_nom: np.ndarray, a_real: np.ndarray | None = None) -> Certified:
        """Safe accelerations for measured positions ``p``, velocities ``v``, commanded ``a_nom`` and
        measured realised accelerations ``a_real`` [N, 3] (float64, C order; None: zero).  The answer
        lives in the certificate's buffers until the next call."""
        out = self._out
        out.backup = _certify(p, v, a_nom, self._zero if a_real is None else a_real, self._prm, self._limits,
                              self._pv, self._G, self._b, self._j, self._acc, self._rows, self._override,
                              self._work, self._flags)
        return out


# ------------------------------------------------------------------------------------------------
# compiled kernels (numba is a dependency; the definitions are plain loops)

import numba  # noqa: E402


@numba.njit(cache=True)
def _pair_radius(v, a_nom, alpha, D, gamma):
    """Centre distance beyond which no pair row can bind: for r >= R every agent's row holds for any
    acceleration of norm <= amax (the nominal ones and any QP answer, which stays in the cube)."""
    N = v.shape[0]
    vmax = 0.0
    amax = 0.0
    for i in range(N):
        vmax = max(vmax, math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2))
        amax = max(amax, math.sqrt(a_nom[i, 0] ** 2 + a_nom[i, 1] ** 2 + a_nom[i, 2] ** 2))
    a_lo, a_hi = alpha.min(), alpha.max()
    amax = max(amax, math.sqrt(3.0) * a_hi)
    need = 2.0 * amax / (a_lo / (a_lo + a_hi))  # c_ij must exceed this for no row to bind
    A_lo, A_hi = 2 * a_lo, 2 * a_hi
    u = max(1e-3, (2 * vmax) ** 2 / (2 * A_lo))
    for _ in range(200):
        h = math.sqrt(2 * A_lo * u) - 2 * vmax
        if h > 0 and gamma * h**3 - 2 * vmax * math.sqrt(A_hi / (2 * u)) >= need:
            return D + u
        u *= 1.5
    return np.inf


@numba.njit(cache=True)
def _tol(b):
    """Feasibility tolerance of a row with right-hand side b (m/s^2; the rows' normals are unit vectors)."""
    return 1e-9 * (1.0 + abs(b))


@numba.njit(cache=True)
def _solve_small(M, rhs, m, out):
    """out[:m] = M[:m, :m]^-1 rhs[:m] by Gaussian elimination with partial pivoting; False if singular."""
    A = M[:m, :m].copy()
    y = rhs[:m].copy()
    for c in range(m):
        piv = c
        for r in range(c + 1, m):
            if abs(A[r, c]) > abs(A[piv, c]):
                piv = r
        if abs(A[piv, c]) < 1e-12:
            return False
        if piv != c:
            for k in range(m):
                A[c, k], A[piv, k] = A[piv, k], A[c, k]
            y[c], y[piv] = y[piv], y[c]
        for r in range(c + 1, m):
            f = A[r, c] / A[c, c]
            for k in range(c, m):
                A[r, k] -= f * A[c, k]
            y[r] -= f * y[c]
    for c in range(m - 1, -1, -1):
        acc = y[c]
        for k in range(c + 1, m):
            acc -= A[c, k] * out[k]
        out[c] = acc / A[c, c]
    return True


@numba.njit(cache=True)
def _project(a0, G, b, K, out):
    """Exact projection of a0 onto {a : G[:K] a <= b[:K]} in R^3 (unit row normals); False when the set
    is empty.  The dual active-set method of Goldfarb and Idnani (Math. Programming 27, 1983) with the
    identity Hessian: start at a0, add the most violated row, take primal and dual steps (dropping rows
    whose multiplier reaches zero) until it holds; at most three rows are active in R^3."""
    x = out
    x[:] = a0
    act = np.empty(3, dtype=np.int64)
    u = np.zeros(3)
    m = 0
    M = np.zeros((3, 3))
    rhs = np.zeros(3)
    r = np.zeros(3)
    z = np.empty(3)
    for _ in range(4 * K + 16):
        # the most violated row (slack b - g . x < 0); none: x is the answer
        p, worst = -1, 0.0
        for k in range(K):
            e = G[k, 0] * x[0] + G[k, 1] * x[1] + G[k, 2] * x[2] - b[k]
            if e > _tol(b[k]) and e > worst:
                worst, p = e, k
        if p < 0:
            return True
        for w in range(m):
            if act[w] == p:
                return False  # numerically stuck on an active row
        up = 0.0
        added = False
        for _inner in range(16):
            # with n = -g: r = (N^T N)^-1 N^T n_p, z = n_p - N r (n_p projected off the active normals)
            for x1 in range(m):
                rhs[x1] = G[act[x1], 0] * G[p, 0] + G[act[x1], 1] * G[p, 1] + G[act[x1], 2] * G[p, 2]
                for y1 in range(m):
                    M[x1, y1] = (G[act[x1], 0] * G[act[y1], 0] + G[act[x1], 1] * G[act[y1], 1]
                                 + G[act[x1], 2] * G[act[y1], 2])
            if m > 0 and not _solve_small(M, rhs, m, r):
                return False
            for k in range(3):
                z[k] = -G[p, k]
                for w in range(m):
                    z[k] += r[w] * G[act[w], k]
            zz = z[0] * z[0] + z[1] * z[1] + z[2] * z[2]
            t1, kdrop = np.inf, -1  # dual step: the largest t keeping every multiplier >= 0
            for w in range(m):
                if r[w] > 0 and u[w] / r[w] < t1:
                    t1, kdrop = u[w] / r[w], w
            slack = b[p] - (G[p, 0] * x[0] + G[p, 1] * x[1] + G[p, 2] * x[2])  # < 0 while p is violated
            t2 = -slack / zz if zz > 1e-14 else np.inf
            t = min(t1, t2)
            if t == np.inf:
                return False  # the rows cannot all hold
            if t2 < np.inf:
                for k in range(3):
                    x[k] += t * z[k]
            for w in range(m):
                u[w] -= t * r[w]
            up += t
            if t == t2:
                if m == 3:
                    return False
                act[m], u[m] = p, up
                m += 1
                added = True
                break
            for w in range(kdrop, m - 1):  # drop the row whose multiplier reached zero
                act[w], u[w] = act[w + 1], u[w + 1]
            m -= 1
        if not added:
            return False
    return False


@numba.njit(cache=True)
def _certify(p_meas, v_meas, a_nom, a_real, prm, limits, pv, G, b, J, acc, rows, override, work, flags):
    """The certificate's control period (see the module docstring); returns True if a backup braked.
    ``prm`` = (lag, D, D_floor, gamma, t_brake), ``limits`` = (alpha, a_max) per agent; the barriers are
    posed on the state one lag ahead, written to ``pv`` (positions, velocities)."""
    lag, D, D_floor, gamma, t_brake = prm[0], prm[1], prm[2], prm[3], prm[4]
    alpha, a_max = limits[0], limits[1]
    p, v = pv[0], pv[1]
    N = p.shape[0]
    for i in range(N):
        for ax in range(3):
            p[i, ax] = p_meas[i, ax] + lag * v_meas[i, ax] + 0.5 * lag * lag * a_real[i, ax]
            v[i, ax] = v_meas[i, ax] + lag * a_real[i, ax]
    work[:] = 0.0
    flags[:] = False
    push = work  # unit directions out of D (pairs inside D, the floor), summed per agent
    nrow = np.zeros(N, dtype=np.int64)
    bad, brake = flags[0], flags[1]  # some row of the agent is violated at a_nom; the agent brakes
    R = _pair_radius(v, a_nom, alpha, D, gamma)
    R2 = R * R
    for i in range(N):
        for j in range(i + 1, N):
            d0, d1, d2 = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2]
            r2 = d0 * d0 + d1 * d1 + d2 * d2
            if r2 >= R2:
                continue
            r = math.sqrt(r2)
            if r <= D:  # already inside the certified distance: no barrier value, both brake and part
                brake[i] = brake[j] = True
                if r > 0:
                    for ax in range(3):
                        push[i, ax] += (p[i, ax] - p[j, ax]) / r
                        push[j, ax] -= (p[i, ax] - p[j, ax]) / r
                continue
            n0, n1, n2 = d0 / r, d1 / r, d2 / r
            w0, w1, w2 = v[i, 0] - v[j, 0], v[i, 1] - v[j, 1], v[i, 2] - v[j, 2]
            nv = n0 * w0 + n1 * w1 + n2 * w2
            A = alpha[i] + alpha[j]
            root = math.sqrt(2 * A * (r - D))
            h = root + nv
            c = gamma * h**3 + (w0 * w0 + w1 * w1 + w2 * w2 - nv * nv) / r + A * nv / root
            # agent i: -n . a_i <= alpha_i / A c;  agent j: n . a_j <= alpha_j / A c
            k = nrow[i]
            G[i, k, 0], G[i, k, 1], G[i, k, 2] = -n0, -n1, -n2
            b[i, k] = alpha[i] / A * c
            J[i, k] = j
            nrow[i] = k + 1
            if -(n0 * a_nom[i, 0] + n1 * a_nom[i, 1] + n2 * a_nom[i, 2]) > b[i, k]:
                bad[i] = True
            k = nrow[j]
            G[j, k, 0], G[j, k, 1], G[j, k, 2] = n0, n1, n2
            b[j, k] = alpha[j] / A * c
            J[j, k] = i
            nrow[j] = k + 1
            if n0 * a_nom[j, 0] + n1 * a_nom[j, 1] + n2 * a_nom[j, 2] > b[j, k]:
                bad[j] = True
    for i in range(N):
        z = p[i, 2] - D_floor
        if z <= 0.0:
            brake[i] = True
            push[i, 2] += 1.0
        else:
            root = math.sqrt(2 * alpha[i] * z)
            h = root + v[i, 2]
            k = nrow[i]
            G[i, k, 0], G[i, k, 1], G[i, k, 2] = 0.0, 0.0, -1.0
            b[i, k] = gamma * h**3 + alpha[i] * v[i, 2] / root
            J[i, k] = -1
            nrow[i] = k + 1
            if -a_nom[i, 2] > b[i, k]:
                bad[i] = True
    any_backup = False
    for i in range(N):
        acc[i] = a_nom[i]
        rows[i] = False
        if bad[i] and not brake[i]:
            k = nrow[i]
            for ax in range(3):  # the box |a_ax| <= alpha_i, once a barrier row binds
                for sgn in (1.0, -1.0):
                    G[i, k, 0], G[i, k, 1], G[i, k, 2] = 0.0, 0.0, 0.0
                    G[i, k, ax] = sgn
                    b[i, k] = alpha[i]
                    J[i, k] = -2
                    k += 1
            if _project(a_nom[i], G[i], b[i], k, acc[i]):
                rows[i] = True
            else:
                brake[i] = True
                for q in range(nrow[i]):  # the partners of its violated pair rows brake too
                    j = J[i, q]
                    if j >= 0:
                        g = G[i, q]
                        if g[0] * a_nom[i, 0] + g[1] * a_nom[i, 1] + g[2] * a_nom[i, 2] > b[i, q]:
                            brake[j] = True
    for i in range(N):
        if brake[i]:  # stop (-v / t_brake) and leave D at alpha; at most a_max in norm (the tracker cuts the rest)
            any_backup = True
            rows[i] = True
            out = math.sqrt(push[i, 0] ** 2 + push[i, 1] ** 2 + push[i, 2] ** 2)
            for ax in range(3):
                acc[i, ax] = -v[i, ax] / t_brake + (alpha[i] * push[i, ax] / out if out > 0 else 0.0)
            norm = math.sqrt(acc[i, 0] ** 2 + acc[i, 1] ** 2 + acc[i, 2] ** 2)
            if norm > a_max[i]:
                for ax in range(3):
                    acc[i, ax] *= a_max[i] / norm
        if rows[i]:
            override[i] = math.sqrt((acc[i, 0] - a_nom[i, 0]) ** 2 + (acc[i, 1] - a_nom[i, 1]) ** 2
                                    + (acc[i, 2] - a_nom[i, 2]) ** 2)
        else:
            override[i] = 0.0
    return any_backup
