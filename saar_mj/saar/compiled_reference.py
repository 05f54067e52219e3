"""The reference system on the compiled kernel: :class:`FastReferenceSystem` packs the scene into the
kernel's layout and unpacks its right-hand side and signals; :func:`build_reference` chooses it or
the plain numpy :class:`ReferenceSystem` for a scene."""

from __future__ import annotations

import numpy as np

from .kernel import AVAILABLE, closed_loop_batch, closed_loop_batch_joint
from .layout import NOT_EVALUATED, pack, param_offsets
from .reference import ReferenceSystem, Signals


class FastReferenceSystem(ReferenceSystem):
    """ReferenceSystem whose right-hand side and signals come from the compiled kernel."""

    def __init__(self, *args, **kwargs):
        if not AVAILABLE:
            raise ImportError("the compiled kernel needs numba (pip install numba)")
        super().__init__(*args, **kwargs)
        sc, dz, opt = self.sc, self.dz, self.options
        N, n, m, M = self.N, self.n, self.m, sc.M
        self.dims = np.array([N, n, m, M], dtype=np.int64)
        lam, V = np.linalg.eig(sc.S)
        cL = np.linalg.solve(V, sc.leaders_x0.T)
        values = {"S": sc.S, "lam_re": lam.real, "lam_im": lam.imag, "V_re": V.real, "V_im": V.imag,
                  "c_re": cL.real, "c_im": cL.imag, "A": sc.A, "B": sc.B, "K": dz.K, "H": dz.H, "BtP": dz.BtP,
                  "q": sc.q, "alpha": sc.alpha, "c": sc.c, "delta": sc.delta,
                  "scalars": [sc.layer_floor, sc.c0, opt.observer == "resilient", opt.compensation, opt.cbf,
                              self.d_s_reference,
                              np.inf if sc.safety.input_bound is None else sc.safety.input_bound,
                              sc.safety.joint]}
        for layer, att in (("a", self.attacks.a), ("ol", self.attacks.ol)):
            values.update({f"{layer}_kind": att.kind[:, 0], f"{layer}_amp": att.amp, f"{layer}_rate": att.rate,
                           f"{layer}_omega": att.omega, f"{layer}_phase": att.phase, f"{layer}_start": att.start,
                           f"{layer}_offset": att.exp_offset[:, 0]})
        self.fp = pack(values, (N, n, m, M))
        self.off = param_offsets((N, n, m, M))
        self.ny = 2 * N * n + 2 * N
        self.n_out = self.ny + M * n + 4 * N * m + N * n + N * N + N * n
        self.out = np.empty(self.n_out)
        # The scheme's own entry point, for the right-hand side too (on one-sample views): a process
        # loads one compiled library for the reference layer, and compiles one scheme's QP code.
        self.batch = closed_loop_batch_joint if sc.safety.joint else closed_loop_batch
        self._t1, self._out1 = np.empty(1), self.out.reshape(1, -1)
        self._seg_cache: dict = {}
        self._seg_pairs: dict = {}  # id -> the pair mask the cache entries were built with
        self._all_pairs = np.triu(np.ones((N, N), dtype=bool), 1)
        self.hint = np.zeros((N, N + 2 * m))  # the QP active rows of the last evaluation (a warm start)

    def _seg(self, segment) -> np.ndarray:
        on, adjacency, pinning = segment
        pairs = self._all_pairs if self.pairs is None else self.pairs
        # the nominal digraph is keyed by identity (GraphSchedule.at returns it unchanged), the
        # neighbour list by the array the current segment holds
        graph = "nominal" if adjacency is self.graph.adjacency and pinning is self.graph.pinning else \
            (adjacency.tobytes(), pinning.tobytes())
        key = (on[0].tobytes(), on[1].tobytes(), graph, id(pairs))
        if self._seg_pairs.get(id(pairs)) is not pairs:  # a new neighbour list: the old entries go
            self._seg_cache.clear()
            self._seg_pairs = {id(pairs): pairs}
        seg = self._seg_cache.get(key)
        if seg is None:
            if len(self._seg_cache) > 64:
                self._seg_cache.clear()
            seg = np.concatenate([on[0], on[1], adjacency.ravel(), pinning.ravel(), pairs.ravel()]).astype(float)
            self._seg_cache[key] = seg
        return seg

    def start_segment(self, t: float, y: np.ndarray) -> None:
        super().start_segment(t, y)
        self._segment_seg = self._seg(self.segment)

    def _eval(self, t: float, y: np.ndarray, segment) -> int:
        if segment is None:
            seg = self._seg((self.attacks.onsets(t), *self.graph.at(t)))
        else:
            seg = self._segment_seg if segment is self.segment else self._seg(segment)
        self._t1[0] = t
        status = int(self.batch(self._t1, np.ascontiguousarray(y, dtype=float).reshape(1, -1), self.fp,
                                self.off, self.dims, seg, self._out1, self.hint)[0])
        if status < 0:
            from .barrier import QPFailure

            raise QPFailure("the slack relaxation of a CBF QP could not be solved")
        return status

    def _evaluate_rows(self, ts, Y, out, status) -> None:
        K = len(ts)
        # samples share the switches of their time; group runs of equal switch state (a step
        # ends at a breakpoint at most, so usually the first and last sample agree)
        first, last = (self._seg((self.attacks.onsets(t), *self.graph.at(t))) for t in (ts[0], ts[-1]))
        keys = [first] * K if first is last else [self._seg((self.attacks.onsets(t), *self.graph.at(t)))
                                                  for t in ts]
        start = 0
        for k in range(1, K + 1):
            if k == K or keys[k] is not keys[start]:
                status[start:k] = self.batch(np.ascontiguousarray(ts[start:k], dtype=float),
                                             np.ascontiguousarray(Y[start:k], dtype=float), self.fp, self.off,
                                             self.dims, keys[start], out[start:k], self.hint)
                start = k

    def signals_batch(self, ts: np.ndarray, Y: np.ndarray, out: np.ndarray | None = None,
                      status: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Signals at the samples (ts[k], Y[k]).  ``out`` [K, n_out] and ``status`` [K] may bring rows
        the integrator evaluated already; rows with status NOT_EVALUATED are computed here."""
        N, n, m, M = (int(v) for v in self.dims)
        K = len(ts)
        if out is None:
            out = np.empty((K, self.n_out))
            status = np.full(K, NOT_EVALUATED, dtype=np.int64)
        todo = np.flatnonzero(status == NOT_EVALUATED)
        for run in np.split(todo, np.flatnonzero(np.diff(todo) > 1) + 1) if len(todo) else ():
            self._evaluate_rows(ts[run[0]:run[-1] + 1], Y[run[0]:run[-1] + 1], out[run[0]:run[-1] + 1],
                                status[run[0]:run[-1] + 1])
        if np.any(status < 0):
            from .barrier import QPFailure

            raise QPFailure("the slack relaxation of a CBF QP could not be solved")
        res = {"dx": out[:, :N * n].reshape(K, N, n)}
        p = self.ny
        for name, size, shape in (("leaders", M * n, (M, n)), ("u", N * m, (N, m)), ("ubar", N * m, (N, m)),
                                  ("gammahat", N * m, (N, m)), ("gamma_a", N * m, (N, m)),
                                  ("gamma_ol", N * n, (N, n)), ("active", N * N, (N, N))):
            res[name] = out[:, p:p + size].reshape(K, *shape)
            p += size
        res["active"] = res["active"].astype(bool)
        res["infeasible"] = status
        return res

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        self.n_rhs += 1
        if not np.all(np.isfinite(y)):
            from .barrier import QPFailure

            raise QPFailure("the CBF QP received a non-finite state or input")
        self._eval(t, y, self.segment)
        return self.out[:self.ny].copy()

    def signals(self, t: float, y: np.ndarray, segment: tuple | None = None) -> Signals:
        infeasible = self._eval(t, y, segment)
        N, n, m, M = (int(v) for v in self.dims)
        o = self.out
        p = 0

        def take(size, shape):
            nonlocal p
            arr = o[p:p + size].reshape(shape).copy()
            p += size
            return arr

        dx, dzeta = take(N * n, (N, n)), take(N * n, (N, n))
        dtheta, drho = take(N, (N,)), take(N, (N,))
        leaders = take(M * n, (M, n))
        u, ubar, gammahat, gamma_a = (take(N * m, (N, m)) for _ in range(4))
        gamma_ol = take(N * n, (N, n))
        active = take(N * N, (N, N)).astype(bool)
        xi = take(N * n, (N, n))
        return Signals(leaders, xi, u, ubar, gammahat, gamma_a, gamma_ol, active, infeasible, dx, dzeta, dtheta,
                       drho)


def build_reference(sc, dz, options, d_s_reference: float | None = None) -> ReferenceSystem:
    """The reference system of the scene's ``integration.kernel``: "numba" (compiled) or "numpy".

    The compiled kernel answers the CBF QPs with the exact path only; ``qp_solver = "osqp"``
    therefore selects the numpy implementation."""
    if sc.integration.kernel == "numba" and sc.integration.qp_solver == "exact" and AVAILABLE:
        return FastReferenceSystem(sc, dz, options, d_s_reference)
    return ReferenceSystem(sc, dz, options, d_s_reference)
