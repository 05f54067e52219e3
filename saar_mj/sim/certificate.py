"""The body certificate: a braking-distance safety filter on the measured body states.

The paper's CBF certifies the *reference*; nothing in it sees the bodies.  This module certifies
the bodies themselves.  Every control period it takes the measured positions ``p`` and
velocities ``v`` of the followers (noise included) and the accelerations their tracking laws
command, ``a_nom``, and returns the nearest accelerations that the bodies can realise and that
keep every pair, and every body and the floor, outside their braking distance.  It never reads
the reference, so it holds whatever the reference does (the SAAR reference, ``--no-cbf``, the
standard controller, faults).

Construction (after Wang, Ames and Egerstedt, "Safety barrier certificates for collisions-free
multirobot systems", IEEE Transactions on Robotics 33(3), 2017, written out here for this use)
--------------------------------------------------------------------------------------------

**The realisable set U.**  Each follower is a double integrator ``p'' = a`` whose acceleration
is confined to a convex polytope ``U = {a : G_U a <= b_U}`` (unit normals; vertices ``V_U``) inside
the set its tracker realises uncut (:func:`realisable_set`):

* point mass: the force box ``|m (a + g e_z)_k| <= f_max`` (exactly what its motors give);
* quadrotor, with ``f = a + g e_z`` the thrust per mass: the tracker's limits are
  ``MIN_LIFT g <= f_z <= c`` (``c`` the collective-thrust cap over the mass), the tilt
  ``|f_h| <= f_z tan(theta)`` and the cap ``|f| <= c``.  U keeps the slab, replaces the tilt cone by
  the inscribed K-sided pyramid (``K = 12``, facets at ``cos(pi / K)`` of the cone's radius) and the
  cap's spherical part by the inscribed pyramid on its chord from the cone's rim
  ``(f_z, |f_h|) = (c cos(theta), c sin(theta))`` to ``(c, 0)``.  U lies inside the tracker's set, so a
  command in U reaches the mixer uncut (no weight-first cut of the horizontal brake).

Every command the certificate returns lies in U, every period, whether or not a barrier binds.
Where the body has a lag (the quadrotor) it also lies in the slew box around the last one (below): a
thrust direction that jumps across U from one period to the next is not what an attitude loop
realises (it can turn the body past 90 degrees, where the collective thrust along the body axis
vanishes and the body falls), and the box is what bounds the prediction's error.

**Direction-dependent braking.**  Along a unit direction ``n`` a body can accelerate at most
at the support ``s(n) = max_{a in U} n . a`` (attained at a vertex ``w(n)`` of U).  For a pair let
``dp = p_i - p_j``, ``dv = v_i - v_j``, ``r = ||dp||``, ``n = dp / r``.  Braking apart along ``n``, agent i
can push at ``s_i(n)`` and agent j at ``s_j(-n)``, so the pair's relative normal deceleration is
``A(n) = s_i(n) + s_j(-n)`` and a pair closing at ``-n . dv`` stops after ``(n . dv)^2 / (2 A)``.  The
pair can still keep ``r >= D`` while

    h_ij = sqrt(2 A(n) (r - D)) + n . dv >= 0.                               (braking barrier)

Along a trajectory, ``r' = n . dv``, ``n' = (dv - (n . dv) n) / r`` and ``(n . dv)' = n . (a_i - a_j) +
(||dv||^2 - (n . dv)^2) / r``; the support is piecewise linear in ``n`` with gradient the active
vertex, so ``A' = (w_i(n) - w_j(-n)) . n'``.  Hence

    h_ij' = n . (a_i - a_j) + (||dv||^2 - (n . dv)^2) / r + A (n . dv) / sqrt(2 A (r - D))
            + A' sqrt(2 A (r - D)) / (2 A).

The certificate asks ``h_ij' >= -gamma h_ij^3`` (the cubic class-K function of the paper,
``gamma = GAMMA``), i.e. ``n . (a_j - a_i) <= c_ij`` with ``c_ij`` the last three terms plus
``gamma h_ij^3``, and splits it by the agents' braking shares: agent i takes
``-n . a_i <= s_i(n) / A c_ij`` and agent j ``n . a_j <= s_j(-n) / A c_ij`` (their sum is the pair's row).
With A constant (U a ball) this is Wang, Ames and Egerstedt's construction with the shares
``alpha_i / (alpha_i + alpha_j)``.  At ``h_ij = 0`` both agents braking at their supports meet the
rows up to the rotation terms; where a QP has no answer the backup below acts.  The floor is one
more barrier per body with the upward support ``s(e_z)``: ``h_i = sqrt(2 s(e_z) (z - D_floor)) + v_z``,
row ``-a_z <= gamma h_i^3 + s(e_z) v_z / sqrt(2 s(e_z) (z - D_floor))``.

Each agent solves its own small QP, ``min ||a - a_nom,i||^2`` over its barrier rows, the facets
of U and (with a lag) the slew box; an agent whose rows all hold at an ``a_nom`` inside U and the box
keeps ``a_nom`` untouched.  The QP is
solved exactly (:func:`~saar_mj.sim.projection._project`, the dual active-set method of Goldfarb and Idnani: the projection
onto a polytope in R^3 has at most three active rows).

**The slew box and the slewed barrier.**  Where the body has a lag (the quadrotor), every QP and the backup
keep the command in the *slew box* around the last one, ``|b_k . (a - c_last)| <= sigma_k`` along the axes
``b_k`` of the body's measured attitude (``b_3`` its thrust axis), ``sigma_k = (max_U a_k - min_U a_k) dt / lag``
(U's extent along world axis k crossed in one lag).  The change of the command inside one lag window is then
bounded, and that bound is what the prediction term of ``D`` rests on (below).  A command that may move only by
``sigma`` per period reaches the brake late, so the braking barrier is posed for such a command.  Agent i's
command can slew in a straight line from ``c_last,i`` to any vertex ``w`` of U inside the box in at most
``T_i(w) = dt (1 + max_k |b_k . (w - c_last,i)| / sigma_k)``; along a pair's normal its share of the separating
acceleration then grows from ``n . c_last,i`` to ``s_i(n)`` over ``T_i(w_i(n))``, concave in time, so the pair's
``n . (a_i - a_j)`` is at least the chord from ``a0 = n . (c_last,i - c_last,j)`` to ``A(n)`` over
``T = max(T_i, T_j)``, and ``A`` after it.  With gap ``x = r - D`` and normal speed ``nv`` the largest closing
distance under that chord, ``X*`` (at the time ``t*`` the normal speed turns positive for good; closed form in
:func:`_ramp_stop`), gives the *slewed barrier*

    h_s = x - X*(nv, a0, A, T) >= 0,          dh_s/dnv = t*,   dh_s/da0 = h_a >= 0.

Each period the pair asks ``h_s(next) - h_s >= -dt h_s / lag``, to first order
``dt (d/dt h_s) + q . (Delta_i - Delta_j) >= -dt h_s / lag``: ``d/dt h_s`` the flow of the predicted state with the
commands held (``nv + t* (n . (a_end,i - a_end,j) + |dv_perp|^2 / r) + h_a n' . c``), ``q`` the gradient of h_s
in the commands' change (the change moves ``a0`` and shifts ``(p^, v^)`` by ``(Y, Yv)``).  At ``h_s = 0`` the
commands ramping to their vertices at the box's rate keep ``h_s`` from falling (the chord from the next period on
lies above this one's), so the condition can be met inside the box, up to the rotation of n and of the bodies'
axes over the ramp (not bounded here).  The floor's barrier is the same with ``A = s(e_z)``, ``a0 = c_last,z``.

**Rows that cannot bind, and the pair radius.**  A row ``g . a <= beta`` (unit ``g``) with ``beta >= s_max =
max ||V_U||`` holds for every ``a`` in U, so it is left out of the QP (the floor's row ``-a_z <= beta`` where
``beta >= s(-e_z)``); an answer is the same with or without it.  Pairs far enough apart have only such rows,
and the kernel does not form them: with ``w = 2 max ||v^||`` and ``r = D + u``, the terms of ``c_ij`` are bounded
below by ``C_lo = gamma (sqrt(2 A_lo u) - w)^3 - w sqrt(A_hi / (2 u)) - w k`` (``A_lo = 2 s_min``, ``A_hi = 2 s_max``,
``k = diam(U) / (2 sqrt(2 A_lo D))`` bounding the rotation term); each row's right-hand side is at least
``sigma c_ij`` with the smallest share ``sigma = s_min / (s_min + s_max)``.  So every row of a pair beyond
``D + u`` is redundant once ``sigma C_lo >= s_max``; the bound is monotone in ``u``, and :func:`_pair_radius` finds the smallest such
``u`` per call to within a factor 1 + 0.5 / 2^6, unless it fails at ``u = e - D`` (``e`` the diagonal of the
swarm's bounding box, which no pair exceeds): then no pair lies beyond the radius, and it is not searched.
The rows are formed for blocks of pairs, step by step (the pairs' directions, supports, right-hand sides,
which rows can bind), each step one loop over the block's arrays without branches that the compiler runs on
several pairs at once, and then the rows kept are appended, each agent's in the pairs' order: the same
operations on the same numbers as pair by pair.
That radius is the plain barrier's (point masses, the delay model).

With a lag the QP also keeps ``a`` in the slew box, ``a = c_last + sum_k delta_k b_k``, ``|delta_k| <= sigma_k``, so a
row ``g . a <= beta`` can bind only where ``beta < g . c_last + sum_k sigma_k |g . b_k|``, its largest value over the box;
a row at or above it is left out too, and so is a facet of U whose largest value over the box is at most its offset
(the box lies inside it); the QP's feasible set, hence its answer, is the same (up to rounding: the
active-set path may differ).  Code 2 (a barrier acted) counts only the rows kept: an ``a_nom`` that violates a row
left out lies outside the box, and its projection onto the box is code 1.  Nor is a pair's row that cannot bind
one of the failing rows of a backup (below): every command in the box, the backup's too, meets it, so it gives
no partner a reason to brake.  For the slewed barrier the two rows
``-q^ . a_i <= (s_i / A B - q . c_last,i) / |q|`` and ``q^ . a_j <= (s_j / A B + q . c_last,j) / |q|`` (``q^ = q / |q|``)
reach that value where ``(s_i / A) B >= sum_k sigma_k |q . b_k|``: the last commands cancel, and since the ``b_k``
are orthonormal both rows are redundant once ``sh B >= ||sigma|| |q|`` (``sh`` the smallest share, as above).
This call's bounds give that for every pair beyond one radius: with ``w = 2 max ||v^||``, ``e = 2 max ||a_end||``, the
longest ramp ``T_m`` (every ``T <= T_m``), ``|c| <= c_d = min(diam U, 2 max ||c_last||)`` and ``A >= A_lo``, the chord
of any pair lies above the one from ``-c_d`` to ``A_lo`` over ``T_m`` at every time, so its normal speed does too and
``X* <= X_m``, ``t* <= t_m`` (:func:`_ramp_stop` of that chord at ``nv = -w``); in either of its cases
``h_a <= T_m^2 / 3 + (w + T_m c_d / 2) T_m / (2 A_lo)``.  So ``h_s >= r - D - X_m``,

    B >= dt (-w - t_m e - h_a w c_d / r + (r - D - X_m) / lag),   |q| <= h_a + Y_m (1 + (t_m w + h_a c_d) / r) + t_m Yv_m

(``Y_m``, ``Yv_m`` the largest gains), and ``r (sh B - ||sigma|| |q|) >= 0`` is a quadratic ``a r^2 + b r + c`` with
``a > 0 >= c``: every pair beyond its positive root (:func:`_slewed_radius`, in closed form) has only rows that cannot
bind, ``h_s > 0`` (it is not counted) and ``r > D`` (it does not brake), so it is not formed.  The bound is crude
once a swarm moves.  Replayed on the states of the generated N = 100 swarm (``scripts/certificate_check.py``'s
N100 case, 2 s from hover, every 8th period): 3.5 m at rest, where pairs lie up to 11.1 m apart, then 47 to 209 m,
so that 0.9 % of the pairs over the run lie beyond it; the box's test keeps a median of 30 (mean 38) of the 99
rows of each agent's pairs.

**Never a silent slack.**  Where an agent's QP has no answer, or a pair is already inside ``D``,
that agent and the partners of its failing rows brake: each parts along ``u``, the unit sum of the
separating normals of its failing pairs (already inside ``D``, or a row its QP cannot meet;
``e_z`` for the floor), and stops its motion across ``u`` within ``t_brake = max(dt, lag)``: it
commands ``4 s_max u - (v^ - (v^ . u) u) / t_brake`` projected onto U and the slew box (``s_max = max ||V_U||``, so
the parting saturates at U's boundary and the stop takes what room is left; the projection onto a
convex set is continuous in the state, and unlike a scaling along the command's direction it
does not let U's smallest facet, 6.9 m/s^2 down, shrink the horizontal parting).  The control
period is counted (``backup``).
Pairs (and bodies above the floor) that start with ``h < 0`` are counted at the first call
(``start_outside``): the guarantee below needs them inside the safe set.

Where the numbers come from (:func:`body_bounds`, from the compiled model)
-------------------------------------------------------------------------

* U, as above, from the force limit and mass (point mass) or the thrust cap, the minimum lift
  and the tilt limit of the tracker (quadrotor).  ``alpha`` (reported) is the smallest braking
  bound over all directions, ``min(b_U)`` (the distance from hover to the nearest facet);
  ``a_max`` the largest realisable acceleration, ``max ||V_U||``.
* ``lag``: the quadrotor realises a command late.  Its thrust direction follows through the
  attitude loop, whose closed-loop polynomial ``tau s^3 + s^2 + 2 zeta w s + w^2`` has the mean
  delay ``2 zeta / w`` (0.15 s), its thrust magnitude through the motors' lag ``tau``
  (``dynprm``); ``lag = M dt`` with ``M = round(max(2 zeta / w, tau) / dt)`` control periods.  The
  point mass's forces act at once: ``M = 0``.

Prediction over the lag window
------------------------------

The barriers are posed on the state one lag ahead, ``(p^, v^)``, and the command issued now is
taken as the acceleration of that state: the delay-free problem, whose invariance keeps the
predicted pair distance at or above ``D``.

*Quadrotors* (:class:`AttitudePlant`): ``(p^, v^)`` is the body run forward from what it is now,
its measured position and velocity, its attitude, body rates and motor states, under its own
tracker's law (:func:`saar_mj.sim.tracking._se3_body`) holding the last issued command for one
lag (:func:`_predict_attitude`, substeps of at most 50 ms, second order in their length: the law's
control linear through its values at each substep's start and midpoint, the motors exactly, Euler's
equations, the attitude by the exponential map, the acceleration by Simpson's rule).  That prediction
knows where the attitude loop is, so the commands already issued cost nothing; what it cannot know is
the commands still to come inside the window.  The slewed barrier's rows (:func:`_predicted_rows`) account for them: the predicted
state flows with the acceleration at the window's end, ``a_end``, and a change ``Delta`` of the command
moves ``(p^, v^)`` at once by ``(Y Delta, Yv Delta)``, the prediction's own step response over the lag per
axis (from hover, :meth:`BodyCertificate._jump_gains`: 1.4e-3 s^2 and 0.034 s horizontally, 8.6e-3 s^2 and
0.130 s vertically), besides moving the ramp's start ``a0``.  So a command moves towards a closing pair
only as fast as the barrier allows, and away from it freely.

The body still differs from the prediction by what the commands issued inside the window do
before its end: its position at ``t + lag`` misses ``p^`` by the *prediction error*, which every
run measures (``body_filter_prediction_error``, the largest ``||p(t + lag) - p^||``).  A change
that parts a pair errs on the safe side; one towards it is what the rows slow down.

*Without an attitude model* (``BodyBounds.plant`` None, a body with a pure delay) the body is
modelled as realising each command ``M`` periods after it was issued; the last ``M`` commands
``c_1 .. c_M`` (oldest first) give

    p^ = p + lag v + sum_m c_m dt (lag - (m - 1/2) dt),    v^ = v + dt sum_m c_m.

The distance ``D``, and what is guaranteed
-----------------------------------------

* Discretisation.  The command is held for one control period ``dt``.  If ``h_ij >= 0`` at a
  sample the closing speed is at most ``sqrt(2 A (r - D))``; within the period the pair closes by at
  most that times ``dt`` plus ``(a_max,i + a_max,j) dt^2 / 2``, which leaves at least
  ``D - (A + a_max,i + a_max,j) dt^2 / 2`` over all ``r >= D``.  So ``D`` carries
  ``(A_max + 2 a_max) dt^2 / 2 <= 4 a_max dt^2 / 2`` (``A_max <= 2 a_max``): 0.013 m for point masses,
  4e-5 m for quadrotors.
* Prediction.  ``D`` carries ``2 e_lag`` (pairs) and ``D_floor`` ``e_lag``, ``e_lag = e_model + e_win``
  the position prediction error per body the certificate allows (0 for point masses):

  - the window term ``e_win``.  The prediction ``p^`` of period k holds the last command ``c_{k-1}``;
    the body receives ``c_k .. c_{k+M-1}`` before ``t_k + lag``.  With ``Y(tau)`` the prediction's own
    step response per axis from hover (:meth:`AttitudePlant.step_response`), to first order
    ``p(t_k + lag) - p^ = sum_{m=0}^{M-1} Y((M - m) dt) (c_{k+m} - c_{k+m-1})``, each change taken along
    the body axes it was bounded along (the tracking law is geometric, the same in every attitude: a
    change along ``b_3`` acts through the motors, one across it through the attitude loop).  The slew
    box bounds each change by ``sigma_k`` along ``b_k`` in every QP and in the backup, so the miss per
    channel is at most ``sigma_k S_k``, ``S_k = sum_{m=1}^{M} |Y_k(m dt)|``, and ``e_win = ||sigma o S||``;
  - the model term ``e_model = MODEL_ERROR``, an allowance for what the prediction itself misses with
    the held command (its substeps, the attitude loop away from hover, the mixer's saturation), measured
    by ``scripts/prediction_error.py`` with MuJoCo run forward under the held command, not derived.

  For the Crazyflie-scale quadrotor ``sigma`` = (0.28, 0.28, 0.14) m/s^2 per period and ``S`` = (0.044,
  0.044, 0.392) s^2: ``e_win`` = 0.058 m, ``e_lag`` = 0.083 m, D = 0.465 m.

So for point masses the guarantee is exact up to the stated discretisation term: the command is
what acts (it lies in the force box), so the body centres stay at least ``d_s`` apart and
``d_s / 2`` above the floor whenever the QPs have answers and the bodies start inside the safe
set.  For quadrotors it holds in addition while the prediction error stays within ``e_lag``: the box
bounds the window term in every period, the slewed barrier is posed for a command held to it, and what
is left unproven is the linearisation about hover, the rotation of the pair normals and body axes over
a ramp and the model term's allowance.  Every run measures the error and says whether the condition
held (``body_filter_prediction_error <= body_filter_lag_error``, ``body_filter_condition_held``).

Interface: ``cert = BodyCertificate(bounds, d_s, N)``, then every control period
``safe = cert(p, v, a_nom, attitude)`` (arrays [N, 3], world frame; ``attitude`` the quadrotors'
``(R, qv, mjData.act)``, see :meth:`BodyCertificate.__call__`) returns a :class:`Certified`: the safe
accelerations, the rows it changed, ``||a - a_nom||`` per agent, per agent what it did
(``code``: 0 kept, 1 brought into U, 2 barrier QP, 3 backup) and whether a backup was used.  The
buffer of issued commands is the certificate's own: each call appends its answer.  It also keeps the
record a run reports, in the same buffers: with ``periods = T`` the ``p^`` and override of its first T
calls (``log_p``, ``log_override``), and since :meth:`~BodyCertificate.reset` the bits of the last call
(``flags``), the pairs and floors outside the safe set at the first (``start_outside``) and the calls in
which it acted (``acted``), so that a compiled caller leaves no bookkeeping to Python.  It holds no
reference to MuJoCo, so any loop (the physics layer, a closed loop on measured states) can call it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


GAMMA = 1.0  # s/m^2: class-K function kappa(h) = GAMMA h^3 of the barrier condition h' >= -kappa(h)
CHANGED, BARRIER, BACKUP = 1, 2, 4  # the bits of BodyCertificate.flags: any command changed, a barrier or backup acted, a backup
EVERY_ROW = 9  # the kernel parameter that, set to 1, forms every pair and keeps every row (the screens' comparison)
SIDES = 12  # facets of the pyramids that approximate the quadrotor's tilt cone and thrust cap from inside
MODEL_ERROR = 0.025  # m, e_model: the allowance for what the prediction misses with the held command (measured at
# most 0.021 m by scripts/prediction_error.py on the generated N = 100 swarm started at rest)


@dataclass(frozen=True)
class BodyBounds:
    """What the certificate needs to know of a body type (SI units); see the module docstring."""

    G: np.ndarray  # [K, 3] unit outward normals of the realisable set U (accelerations, gravity removed)
    b: np.ndarray  # [K] offsets: U = {a : G a <= b}
    V: np.ndarray  # [nv, 3] vertices of U
    lag: float  # s, delay from command to realised acceleration, a whole number of control periods
    dt: float  # s, control period
    lag_error: float = 0.0  # m, e_lag = e_model + e_win: the position prediction error per body that D allows
    slew: np.ndarray | None = None  # [3] sigma, m/s^2 per control period along each body axis: the slew box (None: no lag)
    floor_z: float = 0.0  # m, world height of the floor
    plant: "AttitudePlant | None" = None  # the quadrotor's attitude loop, for the prediction (None: delay model)

    @property
    def alpha(self) -> float:
        """m/s^2: the smallest braking bound over all directions (hover's distance to U's nearest facet)."""
        return float(self.b.min())

    @property
    def a_max(self) -> float:
        """m/s^2: the largest acceleration in U."""
        return float(np.sqrt((self.V**2).sum(axis=1)).max())

    @property
    def up(self) -> float:
        """m/s^2: the largest upward acceleration in U (the floor barrier's bound)."""
        return float(self.V[:, 2].max())

    @property
    def steps(self) -> int:
        """Control periods between a command and its realisation in the delay model."""
        return int(round(self.lag / self.dt))

    def support(self, n: np.ndarray) -> float:
        """``max_{a in U} n . a`` (m/s^2 for a unit ``n``)."""
        return float((self.V @ np.asarray(n, dtype=float)).max())

    def distance(self, d_s: float) -> float:
        """``D`` of a pair of such bodies: ``d_s`` plus the discretisation and prediction terms (m)."""
        return d_s + 4 * self.a_max * self.dt**2 / 2 + 2 * self.lag_error

    def floor_distance(self, d_s: float) -> float:
        """``D_floor``: the lowest certified centre height above the floor, ``d_s / 2`` plus the same terms for one body."""
        return d_s / 2 + (self.up + self.a_max) * self.dt**2 / 2 + self.lag_error

    def contains(self, a: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Whether each row of ``a`` [..., 3] lies in U."""
        return (np.asarray(a) @ self.G.T <= self.b + tol).all(axis=-1)


def _unit_rows(G: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.linalg.norm(G, axis=1)
    return G / s[:, None], b / s


def realisable_set(tracker) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(G, b, V)`` of U for a tracker's body (accelerations, gravity removed; module docstring)."""
    g, m = tracker.gravity, tracker.mass
    if tracker.scene.body == "pointmass":
        fa = tracker.f_max / m
        G = np.vstack([np.eye(3), -np.eye(3)])
        b = np.array([fa, fa, fa - g, fa, fa, fa + g])
        V = np.array([[sx * fa, sy * fa, sz * fa - g] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return G, b, V
    c, lift = tracker.thrust_cap / m, tracker._lift_min / m
    th = tracker.TILT_MAX
    kappa = math.cos(math.pi / SIDES)
    psi = 2 * math.pi * (np.arange(SIDES) + 0.5) / SIDES  # facet normals, between the vertices
    phi = 2 * math.pi * np.arange(SIDES) / SIDES  # vertex directions
    e = np.c_[np.cos(psi), np.sin(psi)]
    t_cone, t_cap = kappa * math.tan(th), kappa / math.tan(th / 2)
    # cone facet: e . f_h <= t_cone f_z; cap facet: e . f_h <= t_cap (c - f_z); f = a + g e_z
    cone = np.c_[e, np.full(SIDES, -t_cone)], np.full(SIDES, t_cone * g)
    cap = np.c_[e, np.full(SIDES, t_cap)], np.full(SIDES, t_cap * (c - g))
    slab = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), np.array([c - g, g - lift])
    G, b = _unit_rows(np.vstack([cone[0], cap[0], slab[0]]), np.concatenate([cone[1], cap[1], slab[1]]))
    ring = lambda fz, R: np.c_[R * np.cos(phi), R * np.sin(phi), np.full(SIDES, fz - g)]  # noqa: E731
    V = np.vstack([ring(lift, lift * math.tan(th)), ring(c * math.cos(th), c * math.sin(th)), [[0.0, 0.0, c - g]]])
    shrink = 1 - 1e-9  # strictly inside the tracker's limits, whatever the rounding
    return G, b * shrink, V * shrink


def body_bounds(tracker, control_period: float) -> BodyBounds:
    """The :class:`BodyBounds` of a tracker's body, from the numbers it read from the compiled model."""
    floor_z = float(tracker.scene.model.geom_pos[tracker.scene.floor_geom, 2]) if tracker.scene.floor_geom >= 0 else 0.0
    G, b, V = realisable_set(tracker)
    if tracker.scene.body == "pointmass":
        return BodyBounds(G=G, b=b, V=V, lag=0.0, dt=control_period, floor_z=floor_z)
    M = int(round(max(2 * tracker.zeta_att / tracker.omega_att, tracker.motors.tau) / control_period))
    lag = M * control_period
    plant = AttitudePlant.of(tracker, lag)
    sigma = (V.max(axis=0) - V.min(axis=0)) / M  # the slew box: U's extent per axis crossed in one lag
    return BodyBounds(G=G, b=b, V=V, lag=lag, dt=control_period, floor_z=floor_z, plant=plant, slew=sigma,
                      lag_error=MODEL_ERROR + window_error(plant, sigma, M, control_period))


def window_error(plant: "AttitudePlant", sigma: np.ndarray, M: int, dt: float) -> float:
    """``e_win = ||sigma o S||``, ``S_k = sum_{m=1}^{M} |Y_k(m dt)|``: the largest distance the commands of one lag
    window, each within ``sigma`` [3] of the one before, move the body from its prediction (module docstring)."""
    S = np.zeros(3)
    for m in range(1, M + 1):
        S += np.abs(plant.step_response(m * dt))
    return float(np.linalg.norm(sigma * S))


@dataclass(frozen=True)
class AttitudePlant:
    """What the prediction needs of a quadrotor's attitude loop, motors and rigid body (from its tracker).

    ``prm`` is the tracker's own parameter vector (its gains, limits and thrust floor), ``mix`` and
    ``mix_t`` its mixer, ``alloc`` the map from motor states to (collective thrust, body moments),
    ``J`` the principal inertia, ``tau`` the motors' lag; ``steps`` substeps of ``lag / steps`` s."""

    prm: np.ndarray
    mix: np.ndarray
    mix_t: np.ndarray
    alloc: np.ndarray
    J: np.ndarray
    mass: float
    gravity: float
    tau: float
    steps: int
    act: np.ndarray  # [N, 4] indices of the motors' states in mjData.act

    SUBSTEP = 0.05  # s, at most: the paper scene's lag of 0.15 s in 3 substeps (_substep, second order); on recorded
    # paper-scene states p^ within 2.6 mm of its limit of many substeps, where 6 first-order ones of 25 ms missed it by 10.6

    @classmethod
    def of(cls, tracker, lag: float) -> "AttitudePlant":
        model = tracker.scene.model
        return cls(prm=tracker._params.copy(), mix=tracker.mix.copy(), mix_t=tracker._mix_t.copy(),
                   alloc=tracker.alloc.copy(), J=model.body_inertia[tracker.scene.follower_body[0]].copy(),
                   mass=tracker.mass, gravity=tracker.gravity, tau=tracker.motors.tau,
                   steps=max(1, int(math.ceil(lag / cls.SUBSTEP - 1e-9))),
                   act=model.actuator_actadr[tracker.scene.actuators].astype(np.int64))

    def step_response(self, tau: float, step: float = 0.1) -> np.ndarray:
        """``Y(tau)`` per axis (s^2): how far the prediction over ``tau`` moves the position of a body hovering
        trimmed per unit step of the held command (a small ``step`` along each axis, less the prediction
        holding hover), in substeps of at most SUBSTEP."""
        steps = max(1, int(math.ceil(tau / self.SUBSTEP - 1e-9)))
        plant = AttitudePlant(self.prm, self.mix, self.mix_t, self.alloc, self.J, self.mass, self.gravity, self.tau,
                              steps, self.act)
        prm = plant.vector(tau)
        R, act = np.eye(3)[None], np.zeros(int(self.act[0].max()) + 1)
        act[self.act[0]] = self.mass * self.gravity * self.mix[:, 0]
        out = np.zeros((4, 3))
        for ax in range(4):
            c = np.zeros((1, 3))
            if ax < 3:
                c[0, ax] = step
            p, v, a = np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))
            _predict_attitude(np.zeros((1, 3)), np.zeros((1, 3)), R, np.zeros((1, 6)), act, self.act[:1], c, prm, p, v, a,
                              *_prediction_scratch())
            out[ax] = p[0]
        return np.diag(out[:3] - out[3]) / step

    def vector(self, lag: float) -> np.ndarray:
        """The flat parameters of :func:`_predict_attitude`: mass, g, substep h, the motors' decay over it and its
        mean factor, steps, Euler's coefficients ((J_z - J_y) / J_x, (J_x - J_z) / J_y, (J_y - J_x) / J_z), prm,
        mix, mix_t, alloc with its rows over (mass, J) (motors to thrust per mass and moments per inertia), the
        mean factor and the decay over h / 2 and 2 tau / h."""
        h = lag / self.steps
        decay, mean = _lag_factors(h, self.tau)
        decay_half, mean_half = _lag_factors(0.5 * h, self.tau)
        J = self.J
        euler = [(J[2] - J[1]) / J[0], (J[0] - J[2]) / J[1], (J[1] - J[0]) / J[2]]
        scaled = self.alloc / np.array([self.mass, J[0], J[1], J[2]])[:, None]
        return np.concatenate([[self.mass, self.gravity, h, decay, mean, self.steps], euler, self.prm,
                               self.mix.ravel(), self.mix_t.ravel(), scaled.ravel(),
                               [mean_half, decay_half, 2 * self.tau / h]])


def _lag_factors(h: float, tau: float) -> tuple[float, float]:
    """A first-order lag tau over h: the decay e^(-h / tau) and the mean of e^(-s / tau) over [0, h] (0, 0 at tau 0)."""
    if tau <= 0:
        return 0.0, 0.0
    decay = math.exp(-h / tau)
    return decay, tau / h * (1 - decay)


@dataclass
class Certified:
    """One control period's answer of :class:`BodyCertificate` (arrays are the certificate's buffers)."""

    acc: np.ndarray  # [N, 3] safe accelerations, m/s^2
    rows: np.ndarray  # [N] bool: agents whose acceleration was changed (brought into U, QP or backup)
    override: np.ndarray  # [N] ||acc - a_nom||, m/s^2
    code: np.ndarray  # [N] 0 kept, 1 brought into U (or slowed), 2 barrier QP, 3 backup
    tally: np.ndarray  # the certificate's tally (see _views): tally[2] holds the period's bits

    @property
    def backup(self) -> bool:
        """Whether any agent braked on the backup in this period."""
        return bool(self.tally[2] & BACKUP)


class BodyCertificate:
    """The braking-distance filter of the module docstring for N bodies of one type."""

    def __init__(self, bounds: BodyBounds, d_s: float, N: int, gamma: float = GAMMA, periods: int = 0):
        self.bounds, self.d_s, self.N, self.gamma = bounds, d_s, N, gamma
        self.D = bounds.distance(d_s)
        self.D_floor = bounds.floor_z + bounds.floor_distance(d_s)
        self.M = bounds.steps
        self.UG = np.ascontiguousarray(bounds.G, dtype=float)
        self.Ub = np.ascontiguousarray(bounds.b, dtype=float)
        self.UV = np.ascontiguousarray(bounds.V, dtype=float)
        self.U_diam = float(np.sqrt(((self.UV[:, None] - self.UV[None]) ** 2).sum(axis=2)).max())
        K = N + 7 + len(self.Ub)  # rows per agent at most: N - 1 pairs, the floor, the facets of U, the slew box
        m = np.arange(1, self.M + 1)
        # the slew box sigma per body axis and period (module docstring); none without a lag
        self.slew = bounds.slew if self.M > 0 and bounds.slew is not None else np.full(3, np.inf)
        # Every array the kernel reads or writes, its scratch included, lives in three flat buffers (one float,
        # one integer, one boolean), so that a call passes six arrays (numba's dispatch costs per argument) and
        # allocates none; the log keeps p^ and the override of the first ``periods`` calls.
        dims = np.array([N, self.M, K, len(self.Ub), len(self.UV), periods], dtype=np.int64)
        nF, nI, nB = _sizes(dims)
        self._F, self._I, self._B = np.zeros(nF), np.zeros(nI, dtype=np.int64), np.zeros(nB, dtype=np.bool_)
        self._I[:6] = dims
        self.buffers = self._F, self._I, self._B  # what a compiled caller passes to _certify_packed or _certify_attitude
        (self.pending, self._w, self._prm, UG, Ub, UV, self._pv, self._G, self._b, self._acc, self._override,
         self._work, plant, self._a_end, self._head, self._j, act_i, self._code, self._counts, self._rows, self._flags,
         self._scratch, self._tally, log) = _views.py_func(self._F, self._I, self._B)  # owned views
        UG[:], Ub[:], UV[:] = self.UG, self.Ub, self.UV
        self._scratch[1][:] = 1.0  # Tv: ones where the slewed barrier's ramps do not set it
        self.plant, self._plant = (bounds.plant if self.M > 0 else None), plant
        if self.plant is not None:  # the prediction from the attitude loop's state (else: the delay model)
            plant[:] = self.plant.vector(self.M * bounds.dt)
            act_i[:] = self.plant.act
        self._w[:self.M] = bounds.dt * (self.M * bounds.dt - (m - 0.5) * bounds.dt)  # weight of c_m in p^
        self._prm[:] = [self.M * bounds.dt, self.D, self.D_floor, gamma, bounds.dt, float(self.M), self.Ub.min(),
                        float(np.sqrt((self.UV**2).sum(axis=1)).max()), self.U_diam, 0, 0, 0, 0, 0, 0, 0,
                        *self.slew, bounds.lag_error, float(self.plant is not None)]
        if self.plant is not None:
            self._prm[10:16] = self._jump_gains()
        self._p, self._v = self._pv[0], self._pv[1]
        self.log_p = log[:periods * N * 3].reshape((periods, N, 3))  # p^ of call k (the first ``periods``)
        self.log_override = log[periods * N * 3:].reshape((periods, N))  # ||a - a_nom|| of call k
        self._out = Certified(self._acc, self._rows, self._override, self._code, self._tally)
        self.reset()

    @property
    def flags(self) -> int:
        """The last call's CHANGED | BARRIER | BACKUP bits."""
        return int(self._tally[2])

    @property
    def start_outside(self) -> int | None:
        """Pairs and floors with h < 0 at the first call since :meth:`reset` (None before it)."""
        return int(self._tally[1]) if self._tally[0] > 0 else None

    @property
    def acted(self) -> tuple[int, int, int]:
        """Calls since :meth:`reset` in which a barrier or backup acted, in which the only change was bringing
        commands into U, and in which a backup braked."""
        return int(self._tally[3]), int(self._tally[4]), int(self._tally[5])

    def reset(self, a: np.ndarray | None = None) -> None:
        """Fill the buffer of issued commands with ``a`` [N, 3] (the bodies are trimmed for it; None: hover);
        the tally and the log start again."""
        self.pending[:] = 0.0 if a is None else a
        self._head[0] = 0
        self._tally[:] = 0
        self.log_p[:] = np.nan
        self.log_override[:] = 0.0

    def predict(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The delay model's state one lag ahead with the buffered commands (``p^, v^`` of the module
        docstring, for bounds without an attitude plant; with one, the kernel predicts from the attitude)."""
        M, dt = self.M, self.bounds.dt
        if M == 0:
            return p.copy(), v.copy()
        order = (self._head[0] + np.arange(M)) % M  # oldest first
        c = self.pending[order]
        return p + M * dt * v + np.einsum("m,mni->ni", self._w, c), v + dt * c.sum(axis=0)

    def __call__(self, p: np.ndarray, v: np.ndarray, a_nom: np.ndarray,
                 attitude: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> Certified:
        """Safe accelerations for measured positions ``p``, velocities ``v`` and commanded ``a_nom`` [N, 3]
        (float64, C order); the answer is appended to the buffer of issued commands and lives in the
        certificate's buffers until the next call.  ``attitude`` = (R [N, 3, 3], qv [N, 6], mjData.act) is
        the quadrotors' attitude, body rates (qv[:, 3:6]) and motor states, which the prediction starts
        from; without it a quadrotor is taken as trimmed for its last command (:meth:`trimmed`)."""
        if self.plant is None:
            self.check_shapes(p, v, a_nom)
            _certify_packed(p, v, a_nom, self._F, self._I, self._B)
            return self._out
        if attitude is None:
            attitude = self.trimmed()
        self.check_shapes(p, v, a_nom, attitude)
        _certify_attitude(p, v, a_nom, *attitude, self._F, self._I, self._B)
        return self._out

    def check_shapes(self, p: np.ndarray, v: np.ndarray, a_nom: np.ndarray, attitude=None) -> None:
        """A ValueError unless ``p``, ``v`` and ``a_nom`` are [N, 3] and the ``attitude`` (R, qv, act) [N, 3, 3],
        [N, 6] and long enough for the motors' indices, all float64 in C order: the compiled kernel reads them
        without a bounds check."""
        R, qv, act = attitude if attitude is not None else (None, None, None)
        shapes = {"p": (p, (self.N, 3)), "v": (v, (self.N, 3)), "a_nom": (a_nom, (self.N, 3)),
                  "R": (R, (self.N, 3, 3)), "qv": (qv, (self.N, 6))}
        for name, (a, shape) in shapes.items():
            if a is not None and (a.shape != shape or a.dtype != np.float64 or not a.flags.c_contiguous):
                raise ValueError(f"certificate input {name}: expected a C-ordered float64 array of shape {shape}, "
                                 f"got {a.dtype} {a.shape}")
        if act is not None and self.plant is not None and act.shape[0] <= int(self.plant.act.max()):
            raise ValueError(f"certificate input act: {act.shape[0]} motor states, the motors' indices reach "
                             f"{int(self.plant.act.max())}")

    def _jump_gains(self, step: float = 0.1) -> np.ndarray:
        """Per axis, how far p^ and v^ move per unit change of the held command (s^2, s): the prediction
        from hover trimmed, with a small step of the command along each axis, less the one without."""
        pl, N = self.plant, self.N
        out = np.zeros(6)
        for ax in range(4):
            c = np.zeros((N, 3))
            if ax < 3:
                c[:, ax] = step
            self.pending[:] = c
            R, qv, act = self._trim_for(np.zeros((N, 3)))
            p, v, a = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((N, 3))
            _predict_attitude(np.zeros((N, 3)), np.zeros((N, 3)), R, qv, act, pl.act, c, self._plant, p, v, a,
                              *_prediction_scratch())
            if ax == 3:
                base = p[0], v[0]
            else:
                out[ax], out[3 + ax] = p[0, ax], v[0, ax]
        self.pending[:] = 0.0
        out[:3] = (out[:3] - base[0]) / step
        out[3:] = (out[3:] - base[1]) / step
        return out

    def trimmed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The attitude state of quadrotors trimmed for their last issued commands: thrust axis along
        ``c + g e_z``, body x axis towards world x projected off it, no rotation, motors at the share of
        the thrust the mixer gives each (the argument :meth:`__call__` takes)."""
        return self._trim_for(self.pending[(self._head[0] + self.M - 1) % self.M])

    def _trim_for(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pl, N = self.plant, self.N
        F = pl.mass * (c + np.array([0.0, 0.0, pl.gravity]))
        b3 = F / np.linalg.norm(F, axis=1)[:, None]
        b1 = np.array([1.0, 0.0, 0.0]) - b3[:, :1] * b3
        b1 /= np.linalg.norm(b1, axis=1)[:, None]
        R = np.stack([b1, np.cross(b3, b1), b3], axis=2)
        act = np.zeros(int(pl.act.max()) + 1)
        act[pl.act] = np.linalg.norm(F, axis=1)[:, None] * pl.mix[:, 0]
        return R, np.zeros((N, 6)), act


# ------------------------------------------------------------------------------------------------
# compiled kernels (numba is a dependency; the definitions are plain loops)

from ..saar.jit import borrowed, njit_with, shaped  # noqa: E402

from .projection import _project_boxed, _project_first, _qp_work, _tol  # noqa: E402
from .tracking import _se3_attitude, _se3_desired  # noqa: E402


@njit_with(cache=True)
def _screen_bounds(v):
    """``w`` of the pair radius: twice the largest speed in ``v``."""
    vmax = 0.0
    for i in range(v.shape[0]):
        vmax = max(vmax, math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2))
    return 2 * vmax


@njit_with(cache=True)
def _extent(p):
    """The diagonal of the bounding box of the positions p [N, 3]: no pair is farther apart."""
    e2 = 0.0
    for ax in range(3):
        lo = hi = p[0, ax]
        for i in range(1, p.shape[0]):
            lo, hi = min(lo, p[i, ax]), max(hi, p[i, ax])
        e2 += (hi - lo) ** 2
    return math.sqrt(e2)


@njit_with(cache=True)
def _pair_radius(w, prm, extent):
    """Centre distance ``D + u`` beyond which every row of a pair closing at most at ``w`` is redundant over U
    (module docstring, "Rows that cannot bind, and the pair radius"); inf where no u is found, and where no
    pair is farther apart than ``extent`` is beyond it (the bound is monotone in u: if it fails at
    u = extent - D the radius lies beyond every pair and screens none out, so it is not searched)."""
    if extent <= prm[1] or not _redundant_beyond(extent - prm[1], w, prm):
        return np.inf
    u = max(1e-4, w * w / (4 * prm[6]))  # sqrt(2 A_lo u) = w: the bound needs more
    for it in range(200):
        if _redundant_beyond(u, w, prm):
            lo = u / 1.5 if it > 0 else 0.0
            for _ in range(6):  # bisect: the bound is monotone in u
                mid = 0.5 * (lo + u)
                if _redundant_beyond(mid, w, prm):
                    u = mid
                else:
                    lo = mid
            return prm[1] + u
        u *= 1.5
    return np.inf


@njit_with(cache=True)
def _redundant_beyond(u, w, prm):
    """Whether every row of the plain barrier of a pair at r >= D + u closing at most at w is redundant:
    sigma C_lo >= s_max (monotone in u; module docstring)."""
    D, gamma, s_min, s_max, diam = prm[1], prm[3], prm[6], prm[7], prm[8]
    A_lo, A_hi = 2 * s_min, 2 * s_max
    rl = math.sqrt(2 * A_lo * u) if u > 0.0 else 0.0
    if rl <= w:
        return False
    kd = diam / (2 * math.sqrt(2 * A_lo * D))  # bounds diam sqrt(u / (2 A)) / r over r >= D + u
    C = gamma * (rl - w) ** 3 - w * math.sqrt(A_hi / (2 * u)) - w * kd
    sigma = s_min / (s_min + s_max)  # the smallest share s_i / A
    return sigma * C >= s_max

@njit_with(cache=True)
def _slewed_radius(v, ahold, last, Tv, prm, extent):
    """Centre distance beyond which both rows of every pair of the slewed barrier are redundant inside the
    slew box (module docstring, "Rows that cannot bind, and the pair radius"), from this call's bounds: w = 2
    max ||v^||, e = 2 max ||a_end||, the longest ramp T, |c| <= c_d = min(diam U, 2 max ||c_last||); the
    positive root of the quadratic that the condition sh B >= ||sigma|| |q| becomes, times r; inf where no pair is
    farther apart than ``extent`` is beyond it."""
    D, dt, lag, s_min, s_max = prm[1], prm[4], prm[0], prm[6], prm[7]
    w = e = c_d = T = 0.0
    for i in range(v.shape[0]):
        w = max(w, math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2))
        e = max(e, math.sqrt(ahold[i, 0] ** 2 + ahold[i, 1] ** 2 + ahold[i, 2] ** 2))
        c_d = max(c_d, math.sqrt(last[i, 0] ** 2 + last[i, 1] ** 2 + last[i, 2] ** 2))
        for q in range(Tv.shape[1]):
            T = max(T, Tv[i, q])
    w, e, c_d = 2 * w, 2 * e, min(prm[8], 2 * c_d)
    A_lo, share = 2 * s_min, s_min / (s_min + s_max)  # A >= 2 s_min; the smallest share s_i / A
    Y = max(abs(prm[10]), abs(prm[11]), abs(prm[12]))
    Yv = max(abs(prm[13]), abs(prm[14]), abs(prm[15]))
    sig = math.sqrt(prm[16] ** 2 + prm[17] ** 2 + prm[18] ** 2)
    h, t_max, _ = _ramp_stop(0.0, -w, -c_d, A_lo, T)  # the slowest ramp of the fastest closing: X* <= -h
    X = -h
    h_a = T * T / 3 + (w + T * c_d / 2) * T / (2 * A_lo)  # h_a of either case of _ramp_stop, at most
    # r (sh B - ||sigma|| |q|) >= 0 with B >= dt (-w - t* e - h_a w c_d / r + (r - D - X*) / lag),
    # |q| <= h_a + Y (1 + (t* w + h_a c_d) / r) + t* Yv: a r^2 + b r + c >= 0, a > 0 >= c
    qa = share * dt / lag
    qb = share * dt * (-w - t_max * e - (D + X) / lag) - sig * (h_a + Y + t_max * Yv)
    qc = -share * dt * h_a * w * c_d - sig * Y * (t_max * w + h_a * c_d)
    root = math.sqrt(qb * qb - 4 * qa * qc)
    r = -2 * qc / (qb + root) if qb > 0 else (root - qb) / (2 * qa)
    r = max(r, D + X) * (1 + 1e-9)
    return r if r < extent else np.inf


@njit_with(cache=True)
def _into(a, UG, Ub):
    """Scale ``a`` towards 0 (which lies inside U) onto U's boundary if it lies outside: its direction is kept."""
    t = 1.0
    for q in range(Ub.shape[0]):
        g = UG[q, 0] * a[0] + UG[q, 1] * a[1] + UG[q, 2] * a[2]
        if g > Ub[q]:
            t = min(t, Ub[q] / g)
    for ax in range(3):
        a[ax] *= t


PLANT = 80  # length of AttitudePlant.vector
PRM = 21  # length of the kernel's parameters (see _certify)
QP_ROWS, PREDICTION_ROWS = 3, 13  # rows of three of _project's scratch and of _predict_attitude's


def pair_block(N: int) -> int:
    """Pairs per block of the pair rows' scratch for N agents: _BLOCK, or all there are."""
    return max(1, min(_BLOCK, N * (N - 1) // 2))


def _sizes(dims):
    """Lengths of the float, integer and boolean buffers for dims = (N, M, K, KU, nv, periods logged); the float
    buffer starts with the arrays of rows of three (see _views)."""
    N, M, K, KU, nv, T = dims
    Mb, block = max(M, 1), pair_block(N)
    rows3 = Mb * N + KU + nv + 2 * N + N * K + 3 * N + QP_ROWS + PREDICTION_ROWS
    flat = Mb + PRM + KU + N * K + N + PLANT + N * nv + 4 + T * N * 4 + _FIELDS * block
    return 3 * rows3 + flat, 6 + 1 + N * K + N + 2 + N * 4 + N + 3 + 6 + (_KEEP + 2) * block, 3 * N


@njit_with(cache=True, inline="always")
def _views(F, I, B):
    """The kernel's arrays as views of the three buffers (the layout of :func:`_sizes`).  The arrays of rows of
    three are slices of one [rows, 3] view of the float buffer's start, the flat ones slices of the buffer, the
    others :func:`~saar_mj.saar.jit.shaped` views (neither costs a call).
    ``scratch`` = (nrow, Tv, _project's work, _predict_attitude's work, the pair rows' S and K), ``tally`` = (calls, pairs and floors outside at the first call, the last call's bits, calls with a
    barrier or backup acting, with only commands brought into U, with a backup), ``log`` p^ [periods, N, 3]
    then the override [periods, N] of the first calls.  The buffers are borrowed (:func:`~saar_mj.saar.jit.borrowed`):
    the caller holds them, so no view of them counts references."""
    F, I, B = borrowed(F), borrowed(I), borrowed(B)
    N, M, K, KU, nv, T = I[0], I[1], I[2], I[3], I[4], I[5]
    Mb = max(M, 1)
    rows3 = Mb * N + KU + nv + 2 * N + N * K + 3 * N + QP_ROWS + PREDICTION_ROWS
    F3 = shaped(F, (rows3, 3))
    pending = shaped(F, (Mb, N, 3))
    o = Mb * N
    UG, UV = F3[o:o + KU], F3[o + KU:o + KU + nv]
    o += KU + nv
    pv = F3[o:o + N], F3[o + N:o + 2 * N]
    o += 2 * N
    G = shaped(F[3 * o:], (N, K, 3))
    o += N * K
    acc, push, ahold = F3[o:o + N], F3[o + N:o + 2 * N], F3[o + 2 * N:o + 3 * N]
    o += 3 * N
    qp = F3[o:o + 3]  # u, r, z
    o += QP_ROWS
    work3 = F3[o:o + PREDICTION_ROWS]
    f = 3 * rows3
    w, prm, Ub = F[f:f + Mb], F[f + Mb:f + Mb + PRM], F[f + Mb + PRM:f + Mb + PRM + KU]
    f += Mb + PRM + KU
    b = shaped(F[f:], (N, K))
    f += N * K
    override, plant = F[f:f + N], F[f + N:f + N + PLANT]
    f += N + PLANT
    Tv = shaped(F[f:], (N, nv))
    f += N * nv
    u4, log = F[f:f + 4], F[f + 4:f + 4 + T * N * 4]
    f += 4 + T * N * 4
    S = shaped(F[f:], (_FIELDS, (F.shape[0] - f) // _FIELDS))  # the pair rows' scratch: the rest of the buffers
    head = I[6:7]
    g = 7
    J = shaped(I[g:], (N, K))
    g += N * K
    code, counts, act = I[g:g + N], I[g + N:g + N + 2], shaped(I[g + N + 2:], (N, 4))
    g += 5 * N + 2
    nrow, qact, tally = I[g:g + N], I[g + N:g + N + 3], I[g + N + 3:g + N + 9]
    g += N + 9
    K = shaped(I[g:], (_KEEP + 2, (I.shape[0] - g) // (_KEEP + 2)))
    rows, flags = B[:N], (B[N:2 * N], B[2 * N:3 * N])
    scratch = nrow, Tv, (qp, qact), (work3, u4), (S, K)
    return (pending, w, prm, UG, Ub, UV, pv, G, b, acc, override, push, plant, ahold, head, J, act, code, counts, rows,
            flags, scratch, tally, log)


@njit_with(cache=True, inline="always")
def _log(bits, counts, p_hat, override, tally, log):
    """The call's bits and its tally (module docstring, ``tally`` of _views), and while the log has room its p^
    and override in row ``tally[0]`` (the calls before it)."""
    k, N = tally[0], override.shape[0]
    if k == 0:
        tally[1] = counts[0]
    tally[2] = bits
    tally[3] += 1 if bits & BARRIER else 0
    tally[4] += 1 if bits == CHANGED else 0
    tally[5] += 1 if bits & BACKUP else 0
    if (k + 1) * N * 4 <= log.shape[0]:
        T = log.shape[0] // (N * 4)
        for i in range(N):
            for ax in range(3):
                log[(k * N + i) * 3 + ax] = p_hat[i, ax]
            log[T * N * 3 + k * N + i] = override[i]
    tally[0] = k + 1


@njit_with(cache=True)
def _certify_packed(p_meas, v_meas, a_nom, F, I, B):
    """:func:`_certify` on the arrays of the three buffers, for bodies without an attitude state (point
    masses; the delay model): the measured positions, velocities and commanded accelerations [N, 3].
    Returns the bits; the answer, the tally and the log are in the buffers."""
    return _packed_answer(p_meas, v_meas, a_nom, F, I, B)[0]


@njit_with(cache=True, inline="always")
def _packed_answer(p_meas, v_meas, a_nom, F, I, B):
    """:func:`_certify_packed` for a compiled caller: the bits and the answer's views (acc [N, 3], rows [N]).  The
    caller holds the arrays for the call: borrowed (:func:`~saar_mj.saar.jit.borrowed`), as the buffers are."""
    p_meas, v_meas, a_nom = borrowed(p_meas), borrowed(v_meas), borrowed(a_nom)
    (pending, w, prm, UG, Ub, UV, pv, G, b, acc, override, push, plant, ahold, head, J, act_i, code, counts, rows,
     flags, scratch, tally, log) = _views(F, I, B)
    frame = np.zeros((p_meas.shape[0], 3, 3))  # the slew box along the world axes
    for i in range(p_meas.shape[0]):
        for ax in range(3):
            frame[i, ax, ax] = 1.0
    bits = _certify(p_meas, v_meas, a_nom, pending, head, w, prm, UG, Ub, UV, pv, G, b, J, acc, rows, code,
                    override, push, flags, counts, False, ahold, frame, scratch)
    _log(bits, counts, pv[0], override, tally, log)
    return bits, acc, rows


@njit_with(cache=True)
def _certify_attitude(p_meas, v_meas, a_nom, R, qv, act, F, I, B):
    """:func:`_certify_packed` for quadrotors, the barriers posed on the state one lag ahead predicted from
    each body's attitude R [N, 3, 3], velocities qv [N, 6] (body rates in 3:6) and motor states (mjData.act).
    A separate entry, so that a point-mass run compiles none of the prediction."""
    return _attitude_answer(p_meas, v_meas, a_nom, R, qv, act, F, I, B)[0]


@njit_with(cache=True, inline="always")
def _attitude_answer(p_meas, v_meas, a_nom, R, qv, act, F, I, B):
    """:func:`_certify_attitude` for a compiled caller: the bits and the answer's views (acc [N, 3], rows [N]).  The
    caller holds the arrays for the call: borrowed (:func:`~saar_mj.saar.jit.borrowed`), as the buffers are."""
    p_meas, v_meas, a_nom = borrowed(p_meas), borrowed(v_meas), borrowed(a_nom)
    R, qv, act = borrowed(R), borrowed(qv), borrowed(act)
    (pending, w, prm, UG, Ub, UV, pv, G, b, acc, override, push, plant, ahold, head, J, act_i, code, counts, rows,
     flags, scratch, tally, log) = _views(F, I, B)
    newest = (head[0] + int(prm[5]) - 1) % int(prm[5])
    work, u = scratch[3]
    _predict_attitude(p_meas, v_meas, R, qv, act, act_i, pending[newest], plant, pv[0], pv[1], ahold, work, u)
    bits = _certify(p_meas, v_meas, a_nom, pending, head, w, prm, UG, Ub, UV, pv, G, b, J, acc, rows, code,
                    override, push, flags, counts, True, ahold, R, scratch)
    _log(bits, counts, pv[0], override, tally, log)
    return bits, acc, rows


@njit_with(cache=True, error_model="numpy", inline="always")
def _predict_attitude(p_meas, v_meas, R, qv, act, act_i, c, pp, p_out, v_out, a_out, work, u):
    """Each quadrotor's position and velocity one lag ahead (into p_out, v_out [N, 3]), simulated from its
    measured state: position and velocity, attitude R, body rates qv[:, 3:6], motor states act[act_i]
    (a_out: the acceleration at the end of the lag), with its tracker's law (:func:`~saar_mj.sim.tracking._se3_body`)
    holding the last issued command c [N, 3] throughout, in ``pp[5]`` substeps (:func:`_substep`).  The motors
    are carried as what they give, thrust per mass and moments per inertia (``pp`` = :meth:`AttitudePlant.vector`).
    The heading is the body's own x axis (yaw is held).  ``work`` [13, 3] (the attitude before and after a
    substep and at its midpoint, the rates, the heading, the force, the midpoint's rates) and ``u`` [4] are its
    scratch.  No divisor here is zero (numpy's error model leaves out the checks)."""
    mass, g, steps = pp[0], pp[1], int(pp[5])
    gyro, prm, mix, mix_t = pp[6:9], pp[9:29], shaped(pp[29:], (4, 4)), shaped(pp[45:], (4, 4))
    A = shaped(pp[61:], (4, 4))
    W, hd, F = work[9], work[10], work[11]
    for i in range(p_meas.shape[0]):
        Rs, Rn = work[0:3], work[3:6]
        for k in range(3):  # copied by loops (see _project)
            W[k] = qv[i, 3 + k]
            for q in range(3):
                Rs[k, q] = R[i, k, q]
            hd[k] = Rs[k, 0]
            p_out[i, k] = p_meas[i, k]
            v_out[i, k] = v_meas[i, k]
        s = _wrench(A, act[act_i[i, 0]], act[act_i[i, 1]], act[act_i[i, 2]], act[act_i[i, 3]])
        F[0], F[1], F[2] = mass * c[i, 0], mass * c[i, 1], mass * (c[i, 2] + g)
        _, Rd = _se3_desired(F, hd, prm)  # the command and the heading are held: one desired attitude
        for _ in range(steps):
            s = _substep(F, Rd, Rs, Rn, W, s, pp, gyro, prm, mix, mix_t, A, work, u, p_out[i], v_out[i], a_out[i])
            Rs, Rn = Rn, Rs


@njit_with(cache=True, error_model="numpy", inline="always")
def _substep(F, Rd, Rs, Rn, W, s, pp, gyro, prm, mix, mix_t, A, work, u, p, v, a_end):
    """One substep of h = pp[2] s from attitude Rs, rates W (in place) and the motors' s (4, as :func:`_wrench`):
    the law's control (prm, mix, mix_t) taken linear in time through its values at the substep's start and at its
    midpoint (the midpoint predicted by half a substep holding the first), second order in h; over it the motors
    exactly, Euler's equations (``gyro``) with the midpoint's rates, the attitude by the exponential of the mean rate
    (into Rn), the acceleration by Simpson's rule over the start, the midpoint and the end.  Advances p, v [3]
    (a_end: the acceleration at the end); returns the motors' s at the end."""
    g, h, decay, mean, mean_half, decay_half, slope = pp[1], pp[2], pp[3], pp[4], pp[77], pp[78], pp[79]
    Rm, Wm = work[6:9], work[12]
    _se3_attitude(F, Rd, Rs, W, prm, mix, mix_t, u)
    a = _wrench(A, u[0], u[1], u[2], u[3])  # the control at the start
    x0, x1, x2 = _euler(W, Wm, W, _mean_held(a, s, mean_half), gyro, 0.5 * h)
    _rotate(Rs, Rm, x0, x1, x2)
    _se3_attitude(F, Rd, Rm, Wm, prm, mix, mix_t, u)
    b = _wrench(A, u[0], u[1], u[2], u[3])  # the control at the midpoint
    f0, r0 = s[0], (b[0] - a[0]) * slope  # thrust per mass at the start, at the midpoint (as _motors) and the end
    fm = b[0] - r0 + (s[0] - a[0] + r0) * decay_half
    wm, s = _motors(a, b, s, slope, mean, decay)
    x0, x1, x2 = _euler(W, W, Wm, wm, gyro, h)
    _rotate(Rs, Rn, x0, x1, x2)
    for q in range(3):
        c0 = f0 * Rs[q, 2] - (g if q == 2 else 0.0)
        cm = fm * Rm[q, 2] - (g if q == 2 else 0.0)
        c1 = s[0] * Rn[q, 2] - (g if q == 2 else 0.0)
        p[q] += h * v[q] + h * h / 6.0 * (c0 + 2.0 * cm)  # Simpson's rule for int_0^h (h - t) a(t) dt
        v[q] += h / 6.0 * (c0 + 4.0 * cm + c1)
        a_end[q] = c1
    return s


@njit_with(cache=True, error_model="numpy", inline="always")
def _wrench(A, m0, m1, m2, m3):
    """What four motor values give through ``A`` (the allocation, rows over mass and inertia): thrust per mass
    and the three moments per inertia."""
    return (A[0, 0] * m0 + A[0, 1] * m1 + A[0, 2] * m2 + A[0, 3] * m3,
            A[1, 0] * m0 + A[1, 1] * m1 + A[1, 2] * m2 + A[1, 3] * m3,
            A[2, 0] * m0 + A[2, 1] * m1 + A[2, 2] * m2 + A[2, 3] * m3,
            A[3, 0] * m0 + A[3, 1] * m1 + A[3, 2] * m2 + A[3, 3] * m3)


@njit_with(cache=True, error_model="numpy", inline="always")
def _mean_held(a, s, mean):
    """The motors' mean (as :func:`_wrench`) from s with the control a held, ``mean`` the lag's mean factor."""
    return (a[0] + (s[0] - a[0]) * mean, a[1] + (s[1] - a[1]) * mean, a[2] + (s[2] - a[2]) * mean,
            a[3] + (s[3] - a[3]) * mean)


@njit_with(cache=True, error_model="numpy", inline="always")
def _motors(a, b, s, slope, mean, decay):
    """The motors' lag tau over a substep h from s towards a control linear in time, a at the start and b at the
    midpoint (4 each, as :func:`_wrench`): their mean over it and their end.  With r = (b - a) 2 tau / h
    (``slope`` = 2 tau / h) the exact solution is s(t) = a(t) - r + (s - a + r) e^(-t / tau)."""
    r = ((b[0] - a[0]) * slope, (b[1] - a[1]) * slope, (b[2] - a[2]) * slope, (b[3] - a[3]) * slope)
    wm = (b[0] - r[0] + (s[0] - a[0] + r[0]) * mean, b[1] - r[1] + (s[1] - a[1] + r[1]) * mean,
          b[2] - r[2] + (s[2] - a[2] + r[2]) * mean, b[3] - r[3] + (s[3] - a[3] + r[3]) * mean)
    end = (2 * b[0] - a[0] - r[0] + (s[0] - a[0] + r[0]) * decay, 2 * b[1] - a[1] - r[1] + (s[1] - a[1] + r[1]) * decay,
           2 * b[2] - a[2] - r[2] + (s[2] - a[2] + r[2]) * decay, 2 * b[3] - a[3] - r[3] + (s[3] - a[3] + r[3]) * decay)
    return wm, end


@njit_with(cache=True, error_model="numpy", inline="always")
def _euler(W, W_out, Wg, wm, k, h):
    """Euler's equations W' = J^-1 M - J^-1 (W x J W) over h: W_out [3] = W + h W' (W_out may be W), the moments
    per inertia wm[1:4], the gyroscopic term at the rates Wg, ``k`` = ((J_z - J_y) / J_x, ...); returns the
    rotation vector h W + h^2 W' / 2 (the mean rate times h)."""
    d0 = wm[1] - Wg[1] * Wg[2] * k[0]
    d1 = wm[2] - Wg[2] * Wg[0] * k[1]
    d2 = wm[3] - Wg[0] * Wg[1] * k[2]
    x0, x1, x2 = h * (W[0] + 0.5 * h * d0), h * (W[1] + 0.5 * h * d1), h * (W[2] + 0.5 * h * d2)
    W_out[0], W_out[1], W_out[2] = W[0] + h * d0, W[1] + h * d1, W[2] + h * d2
    return x0, x1, x2


SERIES = 0.0625  # th^2 below which Rodrigues' coefficients are their series to th^10: exact to rounding there
SIN_C = (-1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800)  # sin(th) / th = 1 + sum SIN_C[n] th^(2n + 2)
COS_C = (-1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600)  # (1 - cos th) / th^2 = 1 / 2 + sum COS_C[n] ...


@njit_with(cache=True, error_model="numpy", inline="always")
def _rotate(Rs, Rn, x0, x1, x2):
    """Rn = Rs exp([x]x) [3, 3], the exponential by Rodrigues' formula I + sa [x]x + ca [x]x^2."""
    t = x0 * x0 + x1 * x1 + x2 * x2
    if t < SERIES:
        sa = 1.0 + t * (SIN_C[0] + t * (SIN_C[1] + t * (SIN_C[2] + t * (SIN_C[3] + t * SIN_C[4]))))
        ca = 0.5 + t * (COS_C[0] + t * (COS_C[1] + t * (COS_C[2] + t * (COS_C[3] + t * COS_C[4]))))
    else:
        th = math.sqrt(t)
        sa, ca = math.sin(th) / th, (1.0 - math.cos(th)) / t
    e00, e01, e02 = 1 - ca * (x1 * x1 + x2 * x2), -sa * x2 + ca * x0 * x1, sa * x1 + ca * x0 * x2
    e10, e11, e12 = sa * x2 + ca * x0 * x1, 1 - ca * (x0 * x0 + x2 * x2), -sa * x0 + ca * x1 * x2
    e20, e21, e22 = -sa * x1 + ca * x0 * x2, sa * x0 + ca * x1 * x2, 1 - ca * (x0 * x0 + x1 * x1)
    for r in range(3):
        s0, s1, s2 = Rs[r, 0], Rs[r, 1], Rs[r, 2]
        Rn[r, 0] = s0 * e00 + s1 * e10 + s2 * e20
        Rn[r, 1] = s0 * e01 + s1 * e11 + s2 * e21
        Rn[r, 2] = s0 * e02 + s1 * e12 + s2 * e22


def _prediction_scratch() -> tuple[np.ndarray, np.ndarray]:
    """Scratch for a call of :func:`_predict_attitude` from Python (``work``, ``u``)."""
    return np.empty((PREDICTION_ROWS, 3)), np.empty(4)


@njit_with(cache=True, inline="always")
def _certify(p_meas, v_meas, a_nom, pending, head, w, prm, UG, Ub, UV, pv, G, b, J, acc, rows, code, override,
             push, flags, counts, predicted, ahold, frame, scratch):
    """The certificate's control period (see the module docstring); returns the bits CHANGED | BARRIER | BACKUP.
    ``prm`` = (lag, D, D_floor, gamma, dt, M, s_min, s_max, diam of U, every row, Y [3], Yv [3], sigma [3], e_lag,
    slewed barrier; "every row" 1 forms every pair and keeps every row, 0 screens and drops); the barriers are posed on the state one lag ahead in ``pv`` (positions, velocities: the attitude
    prediction's when ``predicted``, else the delay model's, written here); the slew box lies along the axes
    of ``frame`` [N, 3, 3] (columns: the bodies' attitudes, or the world axes); the answer is appended to
    ``pending`` (ring buffer, oldest at ``head[0]``); ``flags`` = (bad, brake) and ``scratch`` as :func:`_views`
    returns them."""
    M = int(prm[5])
    h0 = head[0]
    last = pending[(h0 + M - 1) % M] if M > 0 else a_nom  # the last command issued
    p, v = pv[0], pv[1]
    if not predicted:
        _predict_delay(p_meas, v_meas, pending, h0, w, prm[0], prm[4], M, p, v)
    push[:] = 0.0
    bad, brake = flags  # some row of the agent is violated at a_nom; the agent brakes
    bad[:] = False
    brake[:] = False
    counts[:] = 0
    nrow, Tv, work, (S, K) = scratch[0], scratch[1], scratch[2], scratch[4]  # Tv: ones unless the ramps set it
    nrow[:] = 0
    if prm[20] > 0:  # the slewed barrier's ramp times
        _ramp_times(UV, prm, last, frame, Tv)
    if prm[EVERY_ROW] > 0 or (prm[20] > 0 and p.shape[0] * (p.shape[0] - 1) < 2 * _FEW):
        R = np.inf  # every pair formed: what the screens are compared with, and a few pairs' slewed barrier (whose
        # radius is the larger: the paper scene's quadrotors are always within it; point masses' pairs mostly are not)
    elif prm[20] > 0:  # the slewed barrier's own pair radius
        R = _slewed_radius(v, ahold, last, Tv, prm, _extent(p))
    else:
        R = _pair_radius(_screen_bounds(v), prm, _extent(p))
    _pair_rows(p, v, a_nom, UV, prm, last, ahold, predicted, R, Tv, frame, G, b, J, nrow, bad, brake, push, counts,
               0, p.shape[0] - 1, S, K)
    _floor_rows(p, v, a_nom, UV, prm, last, ahold, predicted, Tv, G, b, J, nrow, bad, brake, push, counts)
    _agent_qps(a_nom, UG, Ub, prm, last, frame, G, b, J, nrow, bad, brake, push, acc, code, work)
    bits = _backup(v, a_nom, UG, Ub, prm, last, frame, brake, push, acc, code, rows, override, counts)
    if M > 0:
        for i in range(acc.shape[0]):
            for ax in range(3):
                pending[h0, i, ax] = acc[i, ax]
        head[0] = (h0 + 1) % M
    return bits


@njit_with(cache=True, error_model="numpy")
def _ramp_times(UV, prm, last, frame, Tv):
    """Tv[i, q]: an upper bound of the time agent i's command needs to slew in a straight line from its last
    command to vertex q of U inside the slew box, ``dt (1 + max_k |b_k . (V_q - c_last,i)| / sigma_k)`` (one period
    more: the box of this period's own change)."""
    dt, s0, s1, s2 = prm[4], 1.0 / prm[16], 1.0 / prm[17], 1.0 / prm[18]  # 1 / sigma_k
    for i in range(Tv.shape[0]):
        c0, c1, c2 = last[i, 0], last[i, 1], last[i, 2]  # read once: the compiler cannot tell the stores to Tv
        # leave them and the frame unchanged
        f00, f01, f02 = frame[i, 0, 0], frame[i, 0, 1], frame[i, 0, 2]
        f10, f11, f12 = frame[i, 1, 0], frame[i, 1, 1], frame[i, 1, 2]
        f20, f21, f22 = frame[i, 2, 0], frame[i, 2, 1], frame[i, 2, 2]
        for q in range(UV.shape[0]):
            d0, d1, d2 = UV[q, 0] - c0, UV[q, 1] - c1, UV[q, 2] - c2
            e0 = f00 * d0 + f10 * d1 + f20 * d2
            e1 = f01 * d0 + f11 * d1 + f21 * d2
            e2 = f02 * d0 + f12 * d1 + f22 * d2
            Tv[i, q] = dt * (1.0 + max(abs(e0) * s0, abs(e1) * s1, abs(e2) * s2))


@njit_with(cache=True, error_model="numpy")
def _ramp_stop(x, nv, a0, A, T):
    """The slewed braking barrier of a pair (or a body and the floor) along its normal (module docstring): gap
    x = r - D, normal speed nv (> 0 parting), separating acceleration a0 now, ramping linearly to A over T and
    held there.  Returns h_s = x - X* (X* the largest closing distance from now on, at least 0), the time t* at
    which it is reached and -dX*/da0 (T held); dX*/dnv = -t*."""
    iA, iT = 1.0 / A, 1.0 / T
    kap = (A - a0) * iT if A > a0 else 0.0
    nvT = nv + a0 * T + 0.5 * kap * T * T
    if nvT < 0:  # still closing at the ramp's end: then braking at A
        X = -(nv * T + 0.5 * a0 * T * T + kap * (T * T * T) * _SIXTH) + nvT * nvT * (0.5 * iA)
        ts, ha = T - nvT * iA, T * T * _THIRD - nvT * T * (0.5 * iA)
    else:  # stops within the ramp, at the last root of nv + a0 t + kap t^2 / 2 (or never closes)
        tp = -1.0
        if kap > 1e-12:
            disc = a0 * a0 - 2 * kap * nv
            if disc >= 0:
                tp = (-a0 + math.sqrt(disc)) / kap
        elif a0 > 0:
            tp = -nv / a0
        if tp <= 0:
            return x, 0.0, 0.0
        X = -(nv * tp + 0.5 * a0 * tp * tp + kap * (tp * tp * tp) * _SIXTH)
        ts, ha = tp, 0.5 * tp * tp - (tp * tp * tp) * (_SIXTH * iT)
    if X <= 0:
        return x, 0.0, 0.0
    return x - X, ts, ha


@njit_with(cache=True)
def _predict_delay(p_meas, v_meas, pending, h0, w, lag, dt, M, p, v):
    """The delay model's state one lag ahead: the pending commands realised over the lag window."""
    for i in range(p.shape[0]):
        for ax in range(3):
            p[i, ax] = p_meas[i, ax] + lag * v_meas[i, ax]
            v[i, ax] = v_meas[i, ax]
    for m in range(M):
        q = (h0 + m) % M
        for i in range(p.shape[0]):
            for ax in range(3):
                p[i, ax] += w[m] * pending[q, i, ax]
                v[i, ax] += dt * pending[q, i, ax]


@njit_with(cache=True)
def _add_row(G, b, J, nrow, i, g0, g1, g2, rhs, partner):
    """Append the row ``g . a_i <= rhs`` (of the pair with ``partner``; -1 the floor) to agent i's QP."""
    k = nrow[i]
    G[i, k, 0], G[i, k, 1], G[i, k, 2] = g0, g1, g2
    b[i, k] = rhs
    J[i, k] = partner
    nrow[i] = k + 1


# the pairs of one block, one per column of the scratch array S: what _gather_pairs writes ...
_D0, _W0, _AH0, _CR0, _R2 = 0, 3, 6, 9, 12  # d = p_i - p_j, dv = v_i - v_j, a_end,i - a_end,j, c = c_last,i - c_last,j, ||d||^2
_R, _N0, _NV = 13, 14, 17  # r, n (3 rows), n . dv
_SI, _SJ, _E0, _H, _C, _ROOT, _BI, _BJ, _Q0, _QN = 18, 19, 20, 23, 24, 25, 26, 27, 28, 31  # ... and what the rows need
# (_QN: 1 / |q|)
_A, _SHI, _SHJ, _T1 = 32, 33, 34, 35  # A, the shares s_i / A and s_j / A, a term in the making
_RAMP, _A0, _EN, _P0, _K0, _TS, _HA = 36, 37, 38, 39, 42, 45, 46  # the slewed barrier: ramp time, a0, en, dv_perp, c_perp, t*, h_a
_U0, _IR = 47, 50  # its rows' unit normal q^ (the plain barrier's is n); 1 / r
_FIELDS = 51
_SIXTH, _THIRD = 1.0 / 6.0, 1.0 / 3.0  # a product costs less than a quotient (the rows' passes are bound by them)
# ... and the rows of the integer scratch K: the pair's agents i and j, the vertices of s_i(n) and s_j(-n), then per
# pair whether agent j's row and agent i's row are kept (:func:`_kept_rows`), made the kept pairs' indices in place
_KEEP = 4
_BLOCK = 128  # pairs per block: each pass reads and writes a few of S's rows (1 KB each; all of S, 52 KB, fits
# the second-level cache, not the first)
_FEW = 16  # pairs below which each pair scans the vertices itself


@njit_with(cache=True, error_model="numpy")
def _pair_rows(p, v, a_nom, UV, prm, last, ahold, predicted, R, Tv, frame, G, b, J, nrow, bad, brake, push, counts,
               lo, hi, S, K):
    """The braking barrier of every pair (i, j > i) with lo <= i < hi (pairs closer than R, the pair radius) split
    into its agents' rows, those that can bind (over U, and inside the slew box along the axes of ``frame``); pairs
    already inside D are marked to brake apart, and pairs with h < 0 counted.  The pairs go in blocks of as many as
    S [_FIELDS, block] and K [_KEEP + 2, block] (the scratch) hold, in the order (i, j > i); each step is one pass
    over a block's arrays (a loop without branches, which the compiler runs several pairs at a time), then the rows
    kept are appended, each agent's in the pairs' order."""
    i, j = _first_within(p, R * R, lo, hi)
    u = _U0 if predicted else _N0  # the rows' unit normal
    while i < hi:
        m, i, j = _gather_pairs(p, v, last, ahold, R * R, i, j, hi, S, K)
        _directions(S, m)
        _supports(UV, S, K, m)
        if predicted:
            _predicted_rows(prm, last, Tv, S, K, m)
        else:
            _barriers(prm, UV, S, K, m)
        inside, counted = _kept_rows(prm, last, frame, S, K, u, m)
        counts[0] += counted
        _append_rows(a_nom, prm[1], S, K, u, m, inside, G, b, J, nrow, bad, brake, push)


@njit_with(cache=True)
def _first_within(p, R2, lo, hi):
    """The first pair (i, j > i), lo <= i < hi, closer than the pair radius (squared: R2); (hi, hi + 1) where none is."""
    N = p.shape[0]
    for i in range(lo, hi):
        for j in range(i + 1, N):
            d0, d1, d2 = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 < R2:
                return i, j
    return hi, hi + 1


@njit_with(cache=True, error_model="numpy")
def _gather_pairs(p, v, last, ahold, R2, i, j, hi, S, K):
    """From pair (i, j) on, the next pairs closer than the pair radius (squared: R2) whose first agent is below hi, as
    the columns of S (d, dv, the differences of the accelerations at the lag's end and of the agents' last commands)
    and K; returns their count and the pair to start the next block from.  With no radius (R2 = inf) the rest of
    agent i's pairs, as many as the block holds, in one loop without a test."""
    N, m = p.shape[0], 0
    while i < hi and m < S.shape[1]:
        if R2 == np.inf:
            n = min(N - j, S.shape[1] - m)
            for k in range(n):
                _gather_one(p, v, last, ahold, i, j + k, S, K, m + k)
            m += n
            j += n
        else:
            d0, d1, d2 = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 < R2:
                _gather_one(p, v, last, ahold, i, j, S, K, m)
                m += 1
            j += 1
        if j == N:
            i += 1
            j = i + 1
    return m, i, j


@njit_with(cache=True, error_model="numpy", inline="always")
def _gather_one(p, v, last, ahold, i, j, S, K, m):
    """Pair (i, j) into column m of S and K."""
    d0, d1, d2 = p[i, 0] - p[j, 0], p[i, 1] - p[j, 1], p[i, 2] - p[j, 2]
    S[_R2, m], S[_D0, m], S[_D0 + 1, m], S[_D0 + 2, m] = d0 * d0 + d1 * d1 + d2 * d2, d0, d1, d2
    for ax in range(3):
        S[_W0 + ax, m] = v[i, ax] - v[j, ax]
        S[_AH0 + ax, m] = ahold[i, ax] - ahold[j, ax]
        S[_CR0 + ax, m] = last[i, ax] - last[j, ax]
    K[0, m], K[1, m] = i, j


@njit_with(cache=True, error_model="numpy")
def _directions(S, m):
    """r, 1 / r, the unit normal n = d / r and the normal speed n . dv of a block's m pairs (not finite where
    r = 0: a pair inside D, which _append_rows handles without them)."""
    r2, d0, d1, d2, w0, w1, w2 = S[_R2], S[_D0], S[_D0 + 1], S[_D0 + 2], S[_W0], S[_W0 + 1], S[_W0 + 2]
    rr, ir, n0, n1, n2, nv = S[_R], S[_IR], S[_N0], S[_N0 + 1], S[_N0 + 2], S[_NV]
    for t in range(m):
        r = math.sqrt(r2[t])
        rr[t] = r
        i = 1.0 / r
        ir[t] = i
        a0, a1, a2 = d0[t] * i, d1[t] * i, d2[t] * i
        n0[t], n1[t], n2[t] = a0, a1, a2
        nv[t] = a0 * w0[t] + a1 * w1[t] + a2 * w2[t]


@njit_with(cache=True, error_model="numpy")
def _supports(V, S, K, m):
    """s_i(n) = max_k V_k . n and s_j(-n) = max_k -V_k . n of a block's m pairs and a vertex k attaining each (K[2],
    K[3]): for the quadrotor's U from its structure (:func:`_supports_pyramid`, where a tie may give another vertex
    attaining it), for any other the first, the vertices in order, in the outer loop four at a time (for a few
    pairs each pair's own scan: the vector loops would not pay)."""
    n0, n1, n2, si, sj = S[_N0], S[_N0 + 1], S[_N0 + 2], S[_SI], S[_SJ]
    ki, kj = K[2], K[3]
    if V.shape[0] == 2 * SIDES + 1:  # the quadrotor's U: three candidates per support
        _supports_pyramid(V, n0, n1, n2, si, sj, ki, kj, m)
        return
    for t in range(m if m < _FEW else 0):
        hi, khi, lo, klo = -np.inf, 0, -np.inf, 0
        for q in range(V.shape[0]):
            s = V[q, 0] * n0[t] + V[q, 1] * n1[t] + V[q, 2] * n2[t]
            hi, khi = _better(s, q, hi, khi)
            lo, klo = _better(-s, q, lo, klo)
        si[t], ki[t], sj[t], kj[t] = hi, khi, lo, klo
    k = 0 if m >= _FEW else V.shape[0]
    for t in range(m if m >= _FEW else 0):
        si[t] = sj[t] = -np.inf
        ki[t] = kj[t] = 0
    while k < V.shape[0]:
        step = min(4, V.shape[0] - k)
        if step == 4:
            _supports_4(V, k, n0, n1, n2, si, sj, ki, kj, m)
        else:
            _supports_1(V, k, n0, n1, n2, si, sj, ki, kj, m)
            step = 1
        k += step


# the sector bounds of the first quadrant of azimuths, between the rings' vertices at 2 pi k / SIDES (SIDES % 4 == 0)
_SECTOR_COS = tuple(math.cos((q + 0.5) * 2 * math.pi / SIDES) for q in range(SIDES // 4))
_SECTOR_SIN = tuple(math.sin((q + 0.5) * 2 * math.pi / SIDES) for q in range(SIDES // 4))


@njit_with(cache=True, error_model="numpy")
def _supports_pyramid(V, n0, n1, n2, si, sj, ki, kj, m):
    """The supports of :func:`_supports` for the quadrotor's U (:func:`realisable_set`: two rings of SIDES vertices
    at the azimuths 2 pi k / SIDES, then the apex on the z axis).  On a ring of radius rho at height z,
    ``V_k . n = rho (cos phi_k n_x + sin phi_k n_y) + z n_z`` is largest at the vertex nearest n's azimuth and
    smallest at the opposite one, k + SIDES / 2, so each support is the largest of three vertices' values (the
    same operations as the scan's).  The azimuth's sector: the sector bounds below it in the quadrant of
    (|n_x|, |n_y|), then the quadrant by the signs.  Where two vertices tie, either may be taken."""
    K, Q = SIDES, SIDES // 4
    for t in range(m):
        x0, x1, x2 = n0[t], n1[t], n2[t]
        ax, ay = abs(x0), abs(x1)
        k0 = 0
        for q in range(Q):
            k0 += 1 if ay * _SECTOR_COS[q] >= ax * _SECTOR_SIN[q] else 0
        north = x1 >= 0
        k = ((k0 if north else (K - k0) % K) if x0 >= 0 else (K // 2 - k0 if north else K // 2 + k0))
        o = (k + K // 2) % K
        top = V[2 * K, 0] * x0 + V[2 * K, 1] * x1 + V[2 * K, 2] * x2
        a, b = V[k, 0] * x0 + V[k, 1] * x1 + V[k, 2] * x2, V[K + k, 0] * x0 + V[K + k, 1] * x1 + V[K + k, 2] * x2
        hi, khi = _better(b, K + k, a, k)
        si[t], ki[t] = _better(top, 2 * K, hi, khi)
        a, b = V[o, 0] * x0 + V[o, 1] * x1 + V[o, 2] * x2, V[K + o, 0] * x0 + V[K + o, 1] * x1 + V[K + o, 2] * x2
        lo, klo = _better(-b, K + o, -a, o)
        sj[t], kj[t] = _better(-top, 2 * K, lo, klo)


@njit_with(cache=True, error_model="numpy", inline="always")
def _better(s, k, best, arg):
    """The running maximum and its first index after value s of index k (a later equal value does not
    replace it)."""
    up = s > best
    return (s if up else best), (k if up else arg)


@njit_with(cache=True, error_model="numpy")
def _supports_1(V, k, n0, n1, n2, si, sj, ki, kj, m):
    """Vertex k against every pair's running maxima of V . n and of -V . n."""
    V0, V1, V2 = V[k, 0], V[k, 1], V[k, 2]
    for t in range(m):
        s = V0 * n0[t] + V1 * n1[t] + V2 * n2[t]
        si[t], ki[t] = _better(s, k, si[t], ki[t])
        sj[t], kj[t] = _better(-s, k, sj[t], kj[t])


@njit_with(cache=True, error_model="numpy")
def _supports_4(V, k, n0, n1, n2, si, sj, ki, kj, m):
    """Vertices k to k + 3, in order, against every pair's running maxima (one load and store of them)."""
    a0, a1, a2, b0, b1, b2 = V[k, 0], V[k, 1], V[k, 2], V[k + 1, 0], V[k + 1, 1], V[k + 1, 2]
    c0, c1, c2, e0, e1, e2 = V[k + 2, 0], V[k + 2, 1], V[k + 2, 2], V[k + 3, 0], V[k + 3, 1], V[k + 3, 2]
    for t in range(m):
        x, y, z = n0[t], n1[t], n2[t]
        sa, sb = a0 * x + a1 * y + a2 * z, b0 * x + b1 * y + b2 * z
        sc, se = c0 * x + c1 * y + c2 * z, e0 * x + e1 * y + e2 * z
        hi, khi = _better(sa, k, si[t], ki[t])
        hi, khi = _better(sb, k + 1, hi, khi)
        hi, khi = _better(sc, k + 2, hi, khi)
        si[t], ki[t] = _better(se, k + 3, hi, khi)
        lo, klo = _better(-sa, k, sj[t], kj[t])
        lo, klo = _better(-sb, k + 1, lo, klo)
        lo, klo = _better(-sc, k + 2, lo, klo)
        sj[t], kj[t] = _better(-se, k + 3, lo, klo)


@njit_with(cache=True, error_model="numpy")
def _barriers(prm, V, S, K, m):
    """The plain barrier's right-hand sides b_i, b_j of a block's m pairs' rows (normal n; module docstring) and
    h, for the count.  Each term is its own loop over a few rows of S (a loop that reads and writes many rows is
    left scalar by the compiler), the pair's formulas operation by operation in their order, so the numbers are
    theirs."""
    D, gamma = prm[1], prm[3]
    ki, kj = K[2], K[3]
    for ax in range(3):  # the active vertices' difference w_i(n) - w_j(-n)
        e = S[_E0 + ax]
        for t in range(m):
            e[t] = V[ki[t], ax] - V[kj[t], ax]
    _braking_root(D, S, m)
    for ax in range(3):  # n' = (dv - (n . dv) n) / r, kept in q's rows
        _turn_rate(S, ax, m)
    _curvature(gamma, S, m)  # c = gamma h^3 + (||dv||^2 - (n . dv)^2) / r
    _add_closing(S, m)  # + A (n . dv) / root
    _dot_rows(S, _E0, _Q0, _T1, m)  # A' = (w_i(n) - w_j(-n)) . n'
    _add_rotation(S, m)  # + (w_i - w_j) . n' root / (2 A); the shares s_i / A, s_j / A
    _shared_rows(S, m)


@njit_with(cache=True, error_model="numpy")
def _braking_root(D, S, m):
    """A = s_i(n) + s_j(-n), root = sqrt(2 A (r - D)) and h = root + n . dv of a block's m pairs."""
    si, sj, r, nv, A_, root_, h_ = S[_SI], S[_SJ], S[_R], S[_NV], S[_A], S[_ROOT], S[_H]
    for t in range(m):
        A = si[t] + sj[t]
        root = math.sqrt(2 * A * (r[t] - D))
        A_[t], root_[t], h_[t] = A, root, root + nv[t]


@njit_with(cache=True, error_model="numpy")
def _turn_rate(S, ax, m):
    """Axis ax of n' = (dv - (n . dv) n) / r."""
    w, nv, n, r, out = S[_W0 + ax], S[_NV], S[_N0 + ax], S[_R], S[_Q0 + ax]
    for t in range(m):
        out[t] = (w[t] - nv[t] * n[t]) / r[t]


@njit_with(cache=True, error_model="numpy")
def _curvature(gamma, S, m):
    """c's first two terms: gamma h^3 + (||dv||^2 - (n . dv)^2) / r."""
    h, w0, w1, w2, nv, r, c = S[_H], S[_W0], S[_W0 + 1], S[_W0 + 2], S[_NV], S[_R], S[_C]
    for t in range(m):
        c[t] = gamma * h[t]**3 + (w0[t] * w0[t] + w1[t] * w1[t] + w2[t] * w2[t] - nv[t] * nv[t]) / r[t]


@njit_with(cache=True, error_model="numpy")
def _add_closing(S, m):
    """c += A (n . dv) / root."""
    c, A, nv, root = S[_C], S[_A], S[_NV], S[_ROOT]
    for t in range(m):
        c[t] = c[t] + A[t] * nv[t] / root[t]


@njit_with(cache=True, error_model="numpy")
def _dot_rows(S, f, g, out, m):
    """Row out = the dot product of the three rows from f with the three rows from g, per pair."""
    f0, f1, f2, g0, g1, g2, o = S[f], S[f + 1], S[f + 2], S[g], S[g + 1], S[g + 2], S[out]
    for t in range(m):
        o[t] = f0[t] * g0[t] + f1[t] * g1[t] + f2[t] * g2[t]


@njit_with(cache=True, error_model="numpy")
def _add_rotation(S, m):
    """c += ((w_i - w_j) . n') root / (2 A), the rotation of A with n; the shares s_i / A and s_j / A."""
    c, en, root, A, si, sj, shi, shj = S[_C], S[_T1], S[_ROOT], S[_A], S[_SI], S[_SJ], S[_SHI], S[_SHJ]
    for t in range(m):
        c[t] = c[t] + en[t] * root[t] / (2 * A[t])
        shi[t], shj[t] = si[t] / A[t], sj[t] / A[t]


@njit_with(cache=True, error_model="numpy")
def _shared_rows(S, m):
    """Without the prediction: b_i = s_i / A c and b_j = s_j / A c."""
    c, shi, shj, bi, bj = S[_C], S[_SHI], S[_SHJ], S[_BI], S[_BJ]
    for t in range(m):
        bi[t], bj[t] = shi[t] * c[t], shj[t] * c[t]


@njit_with(cache=True, error_model="numpy")
def _predicted_rows(prm, last, Tv, S, K, m):
    """With the prediction and the slew box, the slewed barrier h_s = r - D - X* of each pair (:func:`_ramp_stop`)
    on the predicted state, its commands ramping from the last ones, c = c_last,i - c_last,j, to the braking
    vertices over the pair's ramp time.  Its change over a period is dt (flow + h_s / lag) + q . (Delta_i - Delta_j)
    with the flow d/dt h_s = nv + t* (n . (a_end,i - a_end,j) + |dv_perp|^2 / r) + h_a n' . c and q = h_a n
    + Y o (n + (t* dv_perp + h_a c_perp) / r) + t* Yv o n (a change of the command moves a0, and p^ and v^ by
    Y and Yv); the pair's condition q . (Delta_i - Delta_j) >= -B, B = dt (flow + h_s / lag), split by the
    braking shares: -q . a_i <= s_i / A B - q . c_last,i, q . a_j <= s_j / A B + q . c_last,j (normalised; q^ =
    q / |q|).  The pair's ramp time is the longer of its agents' (Tv) to their braking vertices.  Step by step
    over the block, as :func:`_barriers`: each pair's operations in their order."""
    ramp, i, j, ki, kj = S[_RAMP], K[0], K[1], K[2], K[3]
    for t in range(m):
        ramp[t] = max(Tv[i[t], ki[t]], Tv[j[t], kj[t]])
    _ramp_start(S, m)
    _ramp_stops(prm[1], S, m)
    for ax in range(3):
        _across(S, ax, m)
    _slewed_flow(prm, S, m)
    for ax in range(3):
        _slewed_normal(prm, S, ax, m)
    _slewed_rows(last, S, K, m)
    iq = S[_QN]
    for ax in range(3):
        q, u = S[_Q0 + ax], S[_U0 + ax]
        for t in range(m):
            u[t] = q[t] * iq[t]


@njit_with(cache=True, error_model="numpy")
def _ramp_start(S, m):
    """A = s_i + s_j, the ramp's start a0 = n . c (c = c_last,i - c_last,j) and en = n . (a_end,i - a_end,j)."""
    si, sj, A, a0, en = S[_SI], S[_SJ], S[_A], S[_A0], S[_EN]
    n0, n1, n2, c0, c1, c2 = S[_N0], S[_N0 + 1], S[_N0 + 2], S[_CR0], S[_CR0 + 1], S[_CR0 + 2]
    e0, e1, e2 = S[_AH0], S[_AH0 + 1], S[_AH0 + 2]
    for t in range(m):
        A[t] = si[t] + sj[t]
        a0[t] = n0[t] * c0[t] + n1[t] * c1[t] + n2[t] * c2[t]
        en[t] = n0[t] * e0[t] + n1[t] * e1[t] + n2[t] * e2[t]


@njit_with(cache=True, error_model="numpy")
def _ramp_stops(D, S, m):
    """:func:`_ramp_stop` of a block's m pairs (h_s, t*, h_a) without branches: both of its cases are computed
    (the one not taken may be inf or nan) and the taken one selected, the same numbers as its own."""
    r, nv_, a0_, A_, T_, hs, ts, ha = S[_R], S[_NV], S[_A0], S[_A], S[_RAMP], S[_H], S[_TS], S[_HA]
    for t in range(m):
        x, nv, a0, A, T = r[t] - D, nv_[t], a0_[t], A_[t], T_[t]
        iA, iT = 1.0 / A, 1.0 / T
        kap = (A - a0) * iT if A > a0 else 0.0
        nvT = nv + a0 * T + 0.5 * kap * T * T
        # still closing at the ramp's end: then braking at A
        X1 = -(nv * T + 0.5 * a0 * T * T + kap * (T * T * T) * _SIXTH) + nvT * nvT * (0.5 * iA)
        ts1, ha1 = T - nvT * iA, T * T * _THIRD - nvT * T * (0.5 * iA)
        # stops within the ramp, at the last root of nv + a0 t + kap t^2 / 2 (tp <= 0: never closes)
        disc = a0 * a0 - 2 * kap * nv
        tq, tl = (-a0 + math.sqrt(disc)) / kap, -nv / a0
        tp = (tq if disc >= 0 else -1.0) if kap > 1e-12 else (tl if a0 > 0 else -1.0)
        X2 = -(nv * tp + 0.5 * a0 * tp * tp + kap * (tp * tp * tp) * _SIXTH)
        ha2 = 0.5 * tp * tp - (tp * tp * tp) * (_SIXTH * iT)
        closing = nvT < 0
        X = X1 if closing else X2
        keep = (closing | (tp > 0)) & (X > 0)
        hs[t] = x - X if keep else x
        ts[t] = (ts1 if closing else tp) if keep else 0.0
        ha[t] = (ha1 if closing else ha2) if keep else 0.0


@njit_with(cache=True, error_model="numpy")
def _across(S, ax, m):
    """Axis ax of dv and of c across n: dv_perp = dv - (n . dv) n, c_perp = c - a0 n."""
    w, nv, n, c, a0, p, k = S[_W0 + ax], S[_NV], S[_N0 + ax], S[_CR0 + ax], S[_A0], S[_P0 + ax], S[_K0 + ax]
    for t in range(m):
        p[t], k[t] = w[t] - nv[t] * n[t], c[t] - a0[t] * n[t]


@njit_with(cache=True, error_model="numpy")
def _slewed_flow(prm, S, m):
    """B = dt (flow + h_s / lag) (kept in the row of c), flow = nv + t* (en + dv_perp . dv / r) + h_a dv_perp . c / r."""
    dt, i_lag = prm[4], 1.0 / prm[0]
    ir, nv, en, ts, ha, hs, B = S[_IR], S[_NV], S[_EN], S[_TS], S[_HA], S[_H], S[_C]
    p0, p1, p2, w0, w1, w2 = S[_P0], S[_P0 + 1], S[_P0 + 2], S[_W0], S[_W0 + 1], S[_W0 + 2]
    c0, c1, c2 = S[_CR0], S[_CR0 + 1], S[_CR0 + 2]
    for t in range(m):
        flow = (nv[t] + ts[t] * (en[t] + (p0[t] * w0[t] + p1[t] * w1[t] + p2[t] * w2[t]) * ir[t])
                + ha[t] * (p0[t] * c0[t] + p1[t] * c1[t] + p2[t] * c2[t]) * ir[t])
        B[t] = dt * (flow + hs[t] * i_lag)


@njit_with(cache=True, error_model="numpy")
def _slewed_normal(prm, S, ax, m):
    """Axis ax of q = h_a n + Y o (n + (t* dv_perp + h_a c_perp) / r) + t* Yv o n."""
    Y, Yv = prm[10 + ax], prm[13 + ax]
    n, p, k, ir, ts, ha, q = S[_N0 + ax], S[_P0 + ax], S[_K0 + ax], S[_IR], S[_TS], S[_HA], S[_Q0 + ax]
    for t in range(m):
        q[t] = ha[t] * n[t] + Y * (n[t] + (ts[t] * p[t] + ha[t] * k[t]) * ir[t]) + ts[t] * Yv * n[t]


@njit_with(cache=True, error_model="numpy")
def _slewed_rows(last, S, K, m):
    """1 / |q| and the split rows b_i = (s_i / A B - q . c_last,i) / |q|, b_j = (s_j / A B + q . c_last,j) / |q|."""
    q0, q1, q2, qn, si, sj, A, B = S[_Q0], S[_Q0 + 1], S[_Q0 + 2], S[_QN], S[_SI], S[_SJ], S[_A], S[_C]
    bi, bj, ii, jj = S[_BI], S[_BJ], K[0], K[1]
    for t in range(m):
        iq, iA = 1.0 / math.sqrt(q0[t] * q0[t] + q1[t] * q1[t] + q2[t] * q2[t]), 1.0 / A[t]
        qn[t] = iq
        i, j = ii[t], jj[t]
        bi[t] = (si[t] * iA * B[t] - (q0[t] * last[i, 0] + q1[t] * last[i, 1] + q2[t] * last[i, 2])) * iq
        bj[t] = (sj[t] * iA * B[t] + (q0[t] * last[j, 0] + q1[t] * last[j, 1] + q2[t] * last[j, 2])) * iq


@njit_with(cache=True, error_model="numpy")
def _kept_rows(prm, last, frame, S, K, u, m):
    """Which rows of a block's m pairs can bind (module docstring, "Rows that cannot bind"), in one loop without
    branches: agent i's row -q^ . a_i <= b_i and agent j's q^ . a_j <= b_j (q^ the rows S[u:u + 3]) are kept where
    the right-hand side is below s_max (else the row holds over U) and, with a lag, below the row's largest value
    over the agent's slew box, g . c_last + sum_k sigma_k |g . e_k| (:func:`_box_top`, e_k the columns of its
    ``frame``); every row where prm[EVERY_ROW] is set; none of a pair inside D.  The flags go to K[_KEEP] (agent
    j) and K[_KEEP + 1] (agent i); returns the pairs inside D and the barriers counted (inside D, or h < 0)."""
    D, s_max, every, boxed = prm[1], prm[7], prm[EVERY_ROW] > 0, int(prm[5]) > 0
    sg0, sg1, sg2 = prm[16], prm[17], prm[18]
    r_, h_, bi_, bj_, u0, u1, u2 = S[_R], S[_H], S[_BI], S[_BJ], S[u], S[u + 1], S[u + 2]
    ii, jj, keep_j, keep_i = K[0], K[1], K[_KEEP], K[_KEEP + 1]
    inside = counted = 0
    for t in range(m):
        i, j, q0, q1, q2, bi, bj = ii[t], jj[t], u0[t], u1[t], u2[t], bi_[t], bj_[t]
        g0, g1, g2 = -q0, -q1, -q2  # agent i's row
        top_i = g0 * last[i, 0] + g1 * last[i, 1] + g2 * last[i, 2]
        top_i += sg0 * abs(g0 * frame[i, 0, 0] + g1 * frame[i, 1, 0] + g2 * frame[i, 2, 0])
        top_i += sg1 * abs(g0 * frame[i, 0, 1] + g1 * frame[i, 1, 1] + g2 * frame[i, 2, 1])
        top_i += sg2 * abs(g0 * frame[i, 0, 2] + g1 * frame[i, 1, 2] + g2 * frame[i, 2, 2])
        top_j = q0 * last[j, 0] + q1 * last[j, 1] + q2 * last[j, 2]
        top_j += sg0 * abs(q0 * frame[j, 0, 0] + q1 * frame[j, 1, 0] + q2 * frame[j, 2, 0])
        top_j += sg1 * abs(q0 * frame[j, 0, 1] + q1 * frame[j, 1, 1] + q2 * frame[j, 2, 1])
        top_j += sg2 * abs(q0 * frame[j, 0, 2] + q1 * frame[j, 1, 2] + q2 * frame[j, 2, 2])
        out = r_[t] > D
        some = (bi < s_max) | (bj < s_max)  # (as the rows' test in turn: not bi >= s_max, also where b is nan)
        keep_i[t] = 1 if out & (every | (some & (not bi >= s_max) & ((not boxed) | (bi < top_i)))) else 0
        keep_j[t] = 1 if out & (every | (some & (not bj >= s_max) & ((not boxed) | (bj < top_j)))) else 0
        inside += 0 if out else 1
        counted += 1 if (not out) | (h_[t] < 0) else 0
    return inside, counted


@njit_with(cache=True, error_model="numpy")
def _append_rows(a_nom, D, S, K, u, m, inside, G, b, J, nrow, bad, brake, push):
    """A block's m pairs' rows kept (:func:`_kept_rows`): agent j's q^ . a_j <= b_j, then agent i's -q^ . a_i <= b_i
    (q^ the rows S[u:u + 3]), which keeps each agent's rows in the pairs' order (an agent's pairs with lower
    partners all come before those with higher ones); a row violated at a_nom marks its agent.  Pairs inside D
    (``inside`` of them) brake both apart, in the pairs' order."""
    if inside > 0:  # already inside the certified distance: no barrier value, both brake apart
        for t in range(m):
            r = S[_R, t]
            if r <= D:
                i, j = K[0, t], K[1, t]
                brake[i] = brake[j] = True
                if r > 0:
                    for ax in range(3):
                        push[i, ax] += S[_D0 + ax, t] / r
                        push[j, ax] -= S[_D0 + ax, t] / r
    u0, u1, u2 = S[u], S[u + 1], S[u + 2]
    for side in range(2):
        keep = K[_KEEP + side]
        n = 0
        for t in range(m):  # the flags become the kept pairs' indices, in place (n <= t)
            f = keep[t]
            keep[n] = t
            n += f
        sgn, rhs = (1.0, S[_BJ]) if side == 0 else (-1.0, S[_BI])
        own, other = (K[1], K[0]) if side == 0 else (K[0], K[1])
        for x in range(n):
            t = keep[x]
            k, g0, g1, g2 = own[t], sgn * u0[t], sgn * u1[t], sgn * u2[t]
            _add_row(G, b, J, nrow, k, g0, g1, g2, rhs[t], other[t])
            bad[k] |= g0 * a_nom[k, 0] + g1 * a_nom[k, 1] + g2 * a_nom[k, 2] > rhs[t]


@njit_with(cache=True)
def _can_bind(E, g0, g1, g2, beta, c0, c1, c2, prm):
    """Whether the row ``g . a <= beta`` can bind: beta < s_max (else it holds over U) and, with a lag, beta below its
    largest value over the slew box ``|e_k . (a - c_last)| <= sigma_k`` (e_k the columns of E, c_last = (c0, c1, c2)),
    ``g . c_last + sum_k sigma_k |g . e_k|``."""
    if beta >= prm[7]:
        return False
    if int(prm[5]) == 0:
        return True
    return beta < _box_top(E, g0, g1, g2, c0, c1, c2, prm)


@njit_with(cache=True, inline="always")
def _box_top(E, g0, g1, g2, c0, c1, c2, prm):
    """The largest value of ``g . a`` over the slew box ``|e_k . (a - c_last)| <= sigma_k`` (e_k the columns of E,
    c_last = (c0, c1, c2)): ``g . c_last + sum_k sigma_k |g . e_k|``."""
    top = g0 * c0 + g1 * c1 + g2 * c2
    for k in range(3):
        top += prm[16 + k] * abs(g0 * E[0, k] + g1 * E[1, k] + g2 * E[2, k])
    return top


@njit_with(cache=True, inline="always")
def _floor_rows(p, v, a_nom, UV, prm, last, ahold, predicted, Tv, G, b, J, nrow, bad, brake, push, counts):
    """The floor's barrier for every body (upward support s(e_z); with the prediction the slewed one, as for the
    pairs, its command's vertical part ramping to the vertex of s(e_z)); bodies already below D_floor brake up."""
    D_floor, gamma, dt = prm[2], prm[3], prm[4]
    Y, Yv = prm[10:13], prm[13:16]
    up, k_up, down = _vertical_supports(UV)  # the row -a_z <= rhs holds over U where rhs >= down
    for i in range(p.shape[0]):
        z = p[i, 2] - D_floor
        if z <= 0.0:
            counts[0] += 1
            brake[i] = True
            push[i, 2] += 1.0
            continue
        if predicted:  # as for the pairs: g (a_z - c_z) >= -B, B = dt (flow + h_s / lag)
            h, ts, ha = _ramp_stop(z, v[i, 2], last[i, 2], up, Tv[i, k_up])
            g = ha + Y[2] + ts * Yv[2]
            rhs = dt * (v[i, 2] + ts * ahold[i, 2] + h / prm[0]) / g - last[i, 2]
        else:
            root = math.sqrt(2 * up * z)
            h = root + v[i, 2]
            rhs = gamma * h**3 + up * v[i, 2] / root
        if h < 0:
            counts[0] += 1
        if rhs < down:
            _add_row(G, b, J, nrow, i, 0.0, 0.0, -1.0, rhs, -1)
            if -a_nom[i, 2] > rhs:
                bad[i] = True


@njit_with(cache=True, inline="always")
def _vertical_supports(V):
    """The supports along e_z and -e_z, ``s(e_z) = max_k V_k . e_z`` with the first vertex attaining it and
    ``s(-e_z)``, in one pass over the vertices."""
    up, k_up, down = -np.inf, 0, -np.inf
    for k in range(V.shape[0]):
        s = V[k, 0] * 0.0 + V[k, 1] * 0.0 + V[k, 2] * 1.0
        if s > up:
            up, k_up = s, k
        s = V[k, 0] * 0.0 + V[k, 1] * 0.0 + V[k, 2] * -1.0
        if s > down:
            down = s
    return up, k_up, down


@njit_with(cache=True, inline="always")
def _agent_qps(a_nom, UG, Ub, prm, last, frame, G, b, J, nrow, bad, brake, push, acc, code, work):
    """Each agent's QP (:func:`_agent_qp`) in turn; an agent whose QP has no answer brakes, with the partners of its
    failing rows (:func:`_part`), so that a later partner skips its own QP."""
    for i in range(a_nom.shape[0]):
        if not _agent_qp(i, a_nom, UG, Ub, prm, last, frame, G, b, J, nrow, bad, brake, acc, code, work):
            _part(i, a_nom, prm, last, frame, G, b, J, nrow, brake, push)


@njit_with(cache=True, inline="always")
def _agent_qp(i, a_nom, UG, Ub, prm, last, frame, G, b, J, nrow, bad, brake, acc, code, work):
    """Agent i's QP: an a_nom inside U and the slew box whose rows hold is kept; else the projection onto its rows,
    U's facets and the slew box (``work``: :func:`_project`'s scratch).  False where it has no answer (an agent
    marked to brake is left to the backup: True); it writes agent i's rows, acc and code only."""
    for ax in range(3):
        acc[i, ax] = a_nom[i, ax]
    code[i] = 0
    if brake[i]:
        return True
    k = _slewed_set(UG, Ub, prm, last[i], frame[i], G[i], b[i], J[i], nrow[i])
    if not bad[i]:
        inside = True
        for q in range(nrow[i], k):
            e = G[i, q, 0] * a_nom[i, 0] + G[i, q, 1] * a_nom[i, 1] + G[i, q, 2] * a_nom[i, 2]
            if e > b[i, q] + _tol(b[i, q]):
                inside = False
                break
        if inside:
            return True
    if _qp(a_nom[i], G[i], b[i], k, nrow[i], prm, acc[i], work):  # U's facets and the box first
        code[i] = 2 if bad[i] else 1
        return True
    return False


@njit_with(cache=True, inline="always")
def _part(i, a_nom, prm, last, frame, G, b, J, nrow, brake, push):
    """Agent i, whose QP has no answer, brakes, and so do the partners of its failing rows (violated at a_nom or
    asking to part; a pair's: and can bind): each parts along its side of the row's normal."""
    brake[i] = True
    for q in range(nrow[i]):
        g, j = G[i, q], J[i, q]
        if (g[0] * a_nom[i, 0] + g[1] * a_nom[i, 1] + g[2] * a_nom[i, 2] > b[i, q] or b[i, q] < 0) and (
                j < 0 or _can_bind(frame[i], g[0], g[1], g[2], b[i, q], last[i, 0], last[i, 1], last[i, 2], prm)):
            for ax in range(3):
                push[i, ax] -= g[ax]  # agent i parts along -g (n for its pair rows, e_z for the floor)
            if j >= 0:
                brake[j] = True
                for ax in range(3):
                    push[j, ax] += g[ax]


@njit_with(cache=True, inline="always")
def _qp(a0, G, b, k, first, prm, x, work):
    """The projection of a0 onto the k rows of :func:`_slewed_set` (those from ``first`` on taken first); with a
    lag started from the slew box's own projection, its last six rows (:func:`_project_boxed`)."""
    if int(prm[5]) > 0:
        return _project_boxed(a0, G, b, k, first, k - 6, x, work)
    return _project_first(a0, G, b, k, first, x, work)


@njit_with(cache=True, inline="always")
def _slewed_set(UG, Ub, prm, last, E, G, b, J, k):
    """Append U's facets and, with a lag, the slew box ``|e_k . (a - last)| <= sigma_k`` along the columns e_k of
    the frame E [3, 3] to the rows ``G[:k], b[:k]`` (partners -2 and -3 in ``J``); returns the number of rows.
    With the box a facet that holds over all of it (its largest value there at most its offset) is left out: the
    box and the facets kept are the same set (every facet kept where ``prm[EVERY_ROW]`` is set).  Most facets are
    left out by the bound ``g . last + ||sigma||`` of that value (Cauchy-Schwarz: unit g, orthonormal e_k), one dot
    product each."""
    boxed = int(prm[5]) > 0 and prm[EVERY_ROW] == 0
    reach = math.sqrt(prm[16] ** 2 + prm[17] ** 2 + prm[18] ** 2) * (1.0 + 1e-9)  # >= sum_k sigma_k |g . e_k|
    for q in range(Ub.shape[0]):
        g0, g1, g2 = UG[q, 0], UG[q, 1], UG[q, 2]
        if boxed and (g0 * last[0] + g1 * last[1] + g2 * last[2] + reach <= Ub[q]
                      or _box_top(E, g0, g1, g2, last[0], last[1], last[2], prm) <= Ub[q]):
            continue
        G[k, 0], G[k, 1], G[k, 2] = UG[q, 0], UG[q, 1], UG[q, 2]
        b[k] = Ub[q]
        J[k] = -2
        k += 1
    if int(prm[5]) > 0:
        for ax in range(3):
            for sgn in (1.0, -1.0):
                G[k, 0], G[k, 1], G[k, 2] = sgn * E[0, ax], sgn * E[1, ax], sgn * E[2, ax]
                b[k] = sgn * (E[0, ax] * last[0] + E[1, ax] * last[1] + E[2, ax] * last[2]) + prm[16 + ax]
                J[k] = -3
                k += 1
    return k


@njit_with(cache=True, inline="always")
def _backup(v, a_nom, UG, Ub, prm, last, frame, brake, push, acc, code, rows, override, counts):
    """The braking agents' commands (part as hard as U allows along the sum u of their failing pairs'
    normals, stop the motion across u within t_brake = max(dt, lag), projected onto U and the slew box);
    then each agent's report (rows changed, override) and the period's bits."""
    bits = 0
    for i in range(v.shape[0]):
        if brake[i]:  # the braking commands' scratch only where some agent brakes
            _brake(v, UG, Ub, prm, last, frame, brake, push, acc, code, counts)
            break
    for i in range(v.shape[0]):
        rows[i] = code[i] > 0
        if code[i] >= 2:
            bits |= BARRIER
        if code[i] == 3:
            bits |= BACKUP
        if rows[i]:
            bits |= CHANGED
            override[i] = math.sqrt((acc[i, 0] - a_nom[i, 0]) ** 2 + (acc[i, 1] - a_nom[i, 1]) ** 2
                                    + (acc[i, 2] - a_nom[i, 2]) ** 2)
        else:
            override[i] = 0.0
    return bits


@njit_with(cache=True)
def _brake(v, UG, Ub, prm, last, frame, brake, push, acc, code, counts):
    """The braking agents' commands of :func:`_backup` (code 3, counted in counts[1])."""
    t_brake, s_max = max(prm[4], prm[0]), prm[7]
    KU = Ub.shape[0]
    want, work = np.empty(3), _qp_work()
    GU, bU, JU = np.empty((KU + 6, 3)), np.empty(KU + 6), np.empty(KU + 6, dtype=np.int64)
    for i in range(v.shape[0]):
        if brake[i]:
            counts[1] += 1
            code[i] = 3
            un = math.sqrt(push[i, 0] ** 2 + push[i, 1] ** 2 + push[i, 2] ** 2)
            vu = (v[i, 0] * push[i, 0] + v[i, 1] * push[i, 1] + v[i, 2] * push[i, 2]) / un if un > 0 else 0.0
            for ax in range(3):
                u_ax = push[i, ax] / un if un > 0 else 0.0
                want[ax] = -(v[i, ax] - vu * u_ax) / t_brake + 4 * s_max * u_ax
            k = _slewed_set(UG, Ub, prm, last[i], frame[i], GU, bU, JU, 0)
            if not _qp(want, GU, bU, k, 0, prm, acc[i], work):
                _into(want, UG, Ub)
                for ax in range(3):
                    acc[i, ax] = want[ax]
