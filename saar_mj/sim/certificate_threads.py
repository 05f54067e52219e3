"""The quadrotors' body certificate on several threads: the serial kernel's answer, split across cores.

At N = 100 one control period of :func:`~saar_mj.sim.certificate._certify` forms some 5000 pairs' rows, solves
100 small QPs and predicts 100 bodies one lag ahead; each of the three is independent across pairs or agents
except where rows meet in an agent's QP.  :func:`_attitude_answer_threads` (numba's ``parallel``; compiled just
in time, never ahead of time: a paper scene keeps its serial code built ahead of time) does one period on
``T`` threads:

1. per agent, in T contiguous ranges of agents: the prediction (:func:`~saar_mj.sim.certificate._predict_attitude`)
   and the ramp times;
2. the pair rows (:func:`~saar_mj.sim.certificate._pair_rows`) of the pairs (i, j > i) whose first agent lies in
   ``split[t] <= i < split[t + 1]``, ranges with about as many pairs each (:func:`pair_split`): thread 0 appends
   to the certificate's own rows and flags, thread t > 0 to its own (:class:`ThreadRows`);
3. per agent, in T contiguous ranges: the rows of threads 1 .. T - 1 appended after thread 0's, in thread order,
   which is the serial pass's order (an agent's rows from pairs with a lower first agent come first), its flags
   and parting directions added; its floor row; its QP (:func:`~saar_mj.sim.certificate._agent_qp`);
4. in one thread, in agent order: an agent whose QP has no answer, unless an earlier one marked it already,
   brakes with its partners (:func:`~saar_mj.sim.certificate._part`), as in the serial loop, where a marked
   agent skips its QP (its answer here is overwritten by the backup); then the backup, the buffer of issued
   commands and the log.

So every agent's QP has the serial kernel's rows in the serial order, and the answers, codes, backups and counts
are the serial ones; only a braking agent's parting direction is summed in another order (rounding).

Between the three parallel steps of a period the threads wait for each other, and between periods (MuJoCo's
step) the other threads have nothing to do: ``import saar_mj`` has them spin briefly and then sleep
(``GOMP_SPINCOUNT=30000`` unless the environment chose), so that the steps of one period find them awake and
MuJoCo's step keeps its core.  Where other processes keep every core busy the threads wait for one at every step,
and the threaded period is no faster than the serial one: ``certificate_threads = 1`` keeps the serial kernel.
"""

from __future__ import annotations

import os

import numpy as np

from ..saar import jit
from ..saar.jit import borrowed, njit_with, prange, shaped
from .certificate import (_FIELDS, _KEEP, EVERY_ROW, PREDICTION_ROWS, _agent_qp, _backup, _extent, _floor_rows, _log,
                          _pair_rows, _part, _predict_attitude, _ramp_times, _slewed_radius, _views, pair_block)
from .projection import _qp_work

THREADS_FROM_N = 30  # auto: quadrotor swarms from this size on use every thread (measured to pay at 30 and 100)


def available_threads() -> int:
    """The cores this process may run on, at most numba's thread count where NUMBA_NUM_THREADS sets it."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    limit = os.environ.get("NUMBA_NUM_THREADS", "")
    return min(cores, int(limit)) if limit.isdigit() and int(limit) > 0 else cores


def certificate_threads(setting: int | str, N: int, body: str) -> int:
    """Threads of the body certificate's period (``[physics] certificate_threads``): 1 runs the serial kernel.
    Only quadrotors have the threaded one.  "auto": every available thread from THREADS_FROM_N followers on,
    else 1; a number K: K threads (at most N - 1, the ranges of first agents)."""
    if body != "quadrotor" or N < 3:
        return 1
    if setting == "auto":
        return available_threads() if N >= THREADS_FROM_N else 1
    return max(1, min(int(setting), N - 1))


def pair_split(N: int, T: int) -> np.ndarray:
    """Bounds [T + 1] of T contiguous ranges of first agents i of the pairs (i, j > i), each with about
    N (N - 1) / (2 T) pairs (agent i is first in N - 1 - i of them)."""
    first = np.cumsum(np.arange(N - 1, 0, -1))  # pairs whose first agent is below i + 1
    cuts = [int(np.searchsorted(first, t * first[-1] / T, side="right")) for t in range(1, T)]
    return np.array([0, *cuts, N - 1], dtype=np.int64)


def launch_threads() -> None:
    """numba's thread pool, before a threaded kernel is loaded or called.  numba starts it (and gives the compiled
    code its scheduler's symbols) when it compiles a parallel function or loads one from its cache, but not when it
    loads a serial function that calls one (the control period :func:`~saar_mj.sim.control_step._quadrotor_period_threads`,
    :func:`_certify_threads`; numba issue 9938): its first call then crashes ("Symbol not found: allocate_sched", or a
    segmentation fault).  Once per process; some 17 ms."""
    jit.load()
    from numba.np.ufunc.parallel import _launch_threads

    _launch_threads()


class ThreadRows:
    """The rows of threads 1 .. T - 1 (each thread's pair rows, before they are merged) and their scratch, for N
    agents: three flat buffers (float: G [T - 1, N, N, 3], b [T - 1, N, N], push [T - 1, N, 3], the pair rows' S
    [T - 1, _FIELDS, block]; integer: partners [T - 1, N, N], rows [T - 1, N], counts [T, 2], the pair rows' K
    [T - 1, _KEEP + 2, block]; boolean: bad, brake [T - 1, N], answered [N]) and the ranges of first agents."""

    def __init__(self, N: int, T: int):
        launch_threads()
        self.N, self.T = N, T
        self.split = pair_split(N, T)
        S, block = T - 1, pair_block(N)
        self.buffers = (np.zeros(S * N * N * 4 + S * N * 3 + S * _FIELDS * block),
                        np.zeros(S * N * N + S * N + 2 * T + S * (_KEEP + 2) * block, dtype=np.int64),
                        np.zeros(2 * S * N + N, dtype=np.bool_))


def certify(cert, threads: ThreadRows, p: np.ndarray, v: np.ndarray, a_nom: np.ndarray,
            attitude: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None):
    """``cert(p, v, a_nom, attitude)`` (:meth:`~saar_mj.sim.certificate.BodyCertificate.__call__`) on the threads
    of ``threads``; the answer is the certificate's."""
    if threads.N != cert.N:
        raise ValueError(f"threads: rows for {threads.N} agents, the certificate has {cert.N}")
    if attitude is None:
        attitude = cert.trimmed()
    cert.check_shapes(p, v, a_nom, attitude)
    _certify_threads(p, v, a_nom, *attitude, *cert.buffers, *threads.buffers, threads.split)
    return cert._out


@njit_with(cache=True)
def _certify_threads(p_meas, v_meas, a_nom, R, qv, act, F, I, B, Fx, Ix, Bx, split):
    """:func:`_attitude_answer_threads` for a call from Python: the bits."""
    return _attitude_answer_threads(p_meas, v_meas, a_nom, R, qv, act, F, I, B, Fx, Ix, Bx, split)


@njit_with(cache=True, inline="always")
def _thread_views(Fx, Ix, Bx, N, T, block):
    """The arrays of :class:`ThreadRows`' buffers (``block`` pairs per block of the pair rows' scratch), borrowed
    (:func:`~saar_mj.saar.jit.borrowed`) as the certificate's are."""
    Fx, Ix, Bx, S = borrowed(Fx), borrowed(Ix), borrowed(Bx), T - 1
    f, g = S * N * N * 4 + S * N * 3, S * N * N + S * N + 2 * T  # the pair rows' scratch starts
    G, b, push = shaped(Fx, (S, N, N, 3)), shaped(Fx[S * N * N * 3:], (S, N, N)), shaped(Fx[S * N * N * 4:], (S, N, 3))
    J, nrow, counts = shaped(Ix, (S, N, N)), shaped(Ix[S * N * N:], (S, N)), shaped(Ix[S * N * N + S * N:], (T, 2))
    SK = shaped(Fx[f:], (S, _FIELDS, block)), shaped(Ix[g:], (S, _KEEP + 2, block))
    bad, brake, answered = shaped(Bx, (S, N)), shaped(Bx[S * N:], (S, N)), Bx[2 * S * N:]
    return G, b, push, J, nrow, counts, bad, brake, answered, SK


@njit_with(cache=True, parallel=True)
def _attitude_answer_threads(p_meas, v_meas, a_nom, R, qv, act, F, I, B, Fx, Ix, Bx, split):
    """:func:`~saar_mj.sim.certificate._attitude_answer` on T = len(split) - 1 threads (module docstring): the bits
    (the answer, the rows it changed, the tally and the log in the certificate's buffers).  The arrays are borrowed
    as in the serial kernel, and, since this is a call of its own, no view of them is returned."""
    p_meas, v_meas, a_nom = borrowed(p_meas), borrowed(v_meas), borrowed(a_nom)
    R, qv, act = borrowed(R), borrowed(qv), borrowed(act)
    (pending, w, prm, UG, Ub, UV, pv, G, b, acc, override, push, plant, ahold, head, J, act_i, code, counts, rows,
     flags, scratch, tally, log) = _views(F, I, B)
    N, T, M, h0 = p_meas.shape[0], split.shape[0] - 1, int(prm[5]), head[0]
    last = pending[(h0 + M - 1) % M]
    p, v, (nrow, Tv), (bad, brake) = pv[0], pv[1], (scratch[0], scratch[1]), flags
    S0, K0 = scratch[4]  # the pair rows' scratch of thread 0
    Gx, bx, px, Jx, nx, cx, badx, brakex, answered, (Sx, Kx) = _thread_views(Fx, Ix, Bx, N, T, S0.shape[1])
    for t in prange(T):  # 1. the prediction and the ramp times, per agent
        _predicted(p_meas, v_meas, R, qv, act, act_i, last, plant, p, v, ahold, UV, prm, Tv, t * N // T,
                   (t + 1) * N // T)
    radius = np.inf if prm[EVERY_ROW] > 0 else _slewed_radius(v, ahold, last, Tv, prm, _extent(p))
    for t in prange(T):  # 2. the pair rows, by ranges of first agents
        if t == 0:
            _clear(nrow, bad, brake, push, counts[0:1])
            _pair_rows(p, v, a_nom, UV, prm, last, ahold, True, radius, Tv, R, G, b, J, nrow, bad, brake, push,
                       counts, split[0], split[1], S0, K0)
        else:
            s = t - 1
            _clear(nx[s], badx[s], brakex[s], px[s], cx[t])
            _pair_rows(p, v, a_nom, UV, prm, last, ahold, True, radius, Tv, R, Gx[s], bx[s], Jx[s], nx[s], badx[s],
                       brakex[s], px[s], cx[t], split[t], split[t + 1], Sx[s], Kx[s])  # its own scratch
    for t in prange(T):  # 3. per agent: the rows merged in thread order, the floor row, the QP
        lo, hi = t * N // T, (t + 1) * N // T
        _merged(Gx, bx, px, Jx, nx, badx, brakex, G, b, J, nrow, bad, brake, push, lo, hi)
        _agents(p, v, a_nom, UG, Ub, UV, prm, last, ahold, Tv, R, G, b, J, nrow, bad, brake, push, acc, code,
                answered, cx[t], _qp_work(), lo, hi)
    counts[1] = 0
    for t in range(T):
        counts[0] += cx[t, 1] + (cx[t, 0] if t > 0 else 0)
    for i in range(N):  # 4. the agents without an answer brake with their partners, in the serial order
        if not answered[i] and not brake[i]:
            _part(i, a_nom, prm, last, R, G, b, J, nrow, brake, push)
    bits = _backup(v, a_nom, UG, Ub, prm, last, R, brake, push, acc, code, rows, override, counts)
    for i in range(N):
        for ax in range(3):
            pending[h0, i, ax] = acc[i, ax]
    head[0] = (h0 + 1) % M
    _log(bits, counts, p, override, tally, log)
    return bits


@njit_with(cache=True)
def _predicted(p_meas, v_meas, R, qv, act, act_i, last, plant, p, v, ahold, UV, prm, Tv, lo, hi):
    """Step 1 for agents lo .. hi - 1 (with their own scratch)."""
    work, u = np.empty((PREDICTION_ROWS, 3)), np.empty(4)
    _predict_attitude(p_meas[lo:hi], v_meas[lo:hi], R[lo:hi], qv[lo:hi], act, act_i[lo:hi], last[lo:hi], plant,
                      p[lo:hi], v[lo:hi], ahold[lo:hi], work, u)
    if prm[20] > 0:
        _ramp_times(UV, prm, last[lo:hi], R[lo:hi], Tv[lo:hi])


@njit_with(cache=True)
def _clear(nrow, bad, brake, push, counts):
    """A thread's rows and flags before its pairs."""
    for i in range(nrow.shape[0]):
        nrow[i] = 0
        bad[i] = brake[i] = False
        for ax in range(3):
            push[i, ax] = 0.0
    for k in range(counts.shape[0]):
        counts[k] = 0


@njit_with(cache=True)
def _merged(Gx, bx, px, Jx, nx, badx, brakex, G, b, J, nrow, bad, brake, push, lo, hi):
    """Step 3's merge for agents lo .. hi - 1: the rows of threads 1 .. T - 1 after thread 0's, in thread order."""
    for i in range(lo, hi):
        k = nrow[i]
        for s in range(nx.shape[0]):
            for q in range(nx[s, i]):
                for ax in range(3):
                    G[i, k, ax] = Gx[s, i, q, ax]
                b[i, k], J[i, k] = bx[s, i, q], Jx[s, i, q]
                k += 1
            bad[i] = bad[i] or badx[s, i]
            brake[i] = brake[i] or brakex[s, i]
            for ax in range(3):
                push[i, ax] += px[s, i, ax]
        nrow[i] = k


@njit_with(cache=True)
def _agents(p, v, a_nom, UG, Ub, UV, prm, last, ahold, Tv, R, G, b, J, nrow, bad, brake, push, acc, code, answered,
            counts, work, lo, hi):
    """Step 3's floor rows and QPs for agents lo .. hi - 1 (floors outside counted in counts[1])."""
    floors = np.zeros(2, dtype=np.int64)
    _floor_rows(p[lo:hi], v[lo:hi], a_nom[lo:hi], UV, prm, last[lo:hi], ahold[lo:hi], True, Tv[lo:hi], G[lo:hi],
                b[lo:hi], J[lo:hi], nrow[lo:hi], bad[lo:hi], brake[lo:hi], push[lo:hi], floors)
    counts[1] = floors[0]
    for i in range(lo, hi):
        answered[i] = _agent_qp(i, a_nom, UG, Ub, prm, last, R, G, b, J, nrow, bad, brake, acc, code, work)
