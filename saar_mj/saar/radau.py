# Derived from scipy/integrate/_ivp/radau.py (SciPy 1.17.1), under SciPy's licence:
#
# Copyright (c) 2001-2002 Enthought, Inc. 2003, SciPy Developers.
# All rights reserved.
#
# Redistribution and use in source and binary forms, with or without
# modification, are permitted provided that the following conditions
# are met:
#
# 1. Redistributions of source code must retain the above copyright
#    notice, this list of conditions and the following disclaimer.
#
# 2. Redistributions in binary form must reproduce the above
#    copyright notice, this list of conditions and the following
#    disclaimer in the documentation and/or other materials provided
#    with the distribution.
#
# 3. Neither the name of the copyright holder nor the names of its
#    contributors may be used to endorse or promote products derived
#    from this software without specific prior written permission.
#
# THIS SOFTWARE IS PROVIDED BY THE COPYRIGHT HOLDERS AND CONTRIBUTORS
# "AS IS" AND ANY EXPRESS OR IMPLIED WARRANTIES, INCLUDING, BUT NOT
# LIMITED TO, THE IMPLIED WARRANTIES OF MERCHANTABILITY AND FITNESS FOR
# A PARTICULAR PURPOSE ARE DISCLAIMED. IN NO EVENT SHALL THE COPYRIGHT
# OWNER OR CONTRIBUTORS BE LIABLE FOR ANY DIRECT, INDIRECT, INCIDENTAL,
# SPECIAL, EXEMPLARY, OR CONSEQUENTIAL DAMAGES (INCLUDING, BUT NOT
# LIMITED TO, PROCUREMENT OF SUBSTITUTE GOODS OR SERVICES; LOSS OF USE,
# DATA, OR PROFITS; OR BUSINESS INTERRUPTION) HOWEVER CAUSED AND ON ANY
# THEORY OF LIABILITY, WHETHER IN CONTRACT, STRICT LIABILITY, OR TORT
# (INCLUDING NEGLIGENCE OR OTHERWISE) ARISING IN ANY WAY OUT OF THE USE
# OF THIS SOFTWARE, EVEN IF ADVISED OF THE POSSIBILITY OF SUCH DAMAGE.

"""The Radau IIA method of order 5 with its dense output, as ``scipy.integrate.Radau`` (SciPy 1.17)
computes it for a dense, finite-difference Jacobian: the same operations in the same order, so a
run's numbers are bit for bit those of SciPy's solver (tests/unit/test_radau.py).

The reference layer integrates with it so that a run does not import ``scipy.integrate``, which
brings scipy.optimize and scipy.special with it and costs a ``saar-mj run`` more start-up time than
the paper scene's whole reference integration.  What SciPy's class offers beyond this use (sparse
and user-supplied Jacobians, vectorized or complex right-hand sides, a first step) is left out;
the other methods of ``integration.method`` (BDF, LSODA) come from scipy.integrate.

Method: E. Hairer and G. Wanner, "Solving Ordinary Differential Equations II", Sec. IV.8.  The
code follows SciPy's (BSD-3-Clause, Copyright (c) 2001-2002 Enthought, Inc. 2003, SciPy Developers).
"""

from __future__ import annotations

import warnings

import numpy as np
from .lapack import lu_factor, lu_solve

EPS = np.finfo(float).eps
S6 = 6 ** 0.5
C = np.array([(4 - S6) / 10, (4 + S6) / 10, 1])  # the collocation nodes
E = np.array([-13 - 7 * S6, -13 + 7 * S6, -1]) / 3  # the error estimator
# A = T diag(MU_REAL, MU_COMPLEX, conj(MU_COMPLEX)) T^-1 for the Butcher matrix A
MU_REAL = 3 + 3 ** (2 / 3) - 3 ** (1 / 3)
MU_COMPLEX = (3 + 0.5 * (3 ** (1 / 3) - 3 ** (2 / 3)) - 0.5j * (3 ** (5 / 6) + 3 ** (7 / 6)))
T = np.array([
    [0.09443876248897524, -0.14125529502095421, 0.03002919410514742],
    [0.25021312296533332, 0.20412935229379994, -0.38294211275726192],
    [1, 1, 0]])
TI = np.array([
    [4.17871859155190428, 0.32768282076106237, 0.52337644549944951],
    [-4.17871859155190428, -0.32768282076106237, 0.47662355450055044],
    [0.50287263494578682, -2.57192694985560522, 0.59603920482822492]])
TI_REAL = TI[0]
TI_COMPLEX = TI[1] + 1j * TI[2]
P = np.array([  # the dense output's coefficients
    [13/3 + 7*S6/3, -23/3 - 22*S6/3, 10/3 + 5 * S6],
    [13/3 - 7*S6/3, -23/3 + 22*S6/3, 10/3 - 5 * S6],
    [1/3, -8/3, 10/3]])
NEWTON_MAXITER = 6
MIN_FACTOR = 0.2  # smallest and largest change of the step size
MAX_FACTOR = 10
# the finite-difference Jacobian's step control
NUM_JAC_DIFF_REJECT = EPS ** 0.875
NUM_JAC_DIFF_SMALL = EPS ** 0.75
NUM_JAC_DIFF_BIG = EPS ** 0.25
NUM_JAC_MIN_FACTOR = 1e3 * EPS
NUM_JAC_FACTOR_INCREASE = 10
NUM_JAC_FACTOR_DECREASE = 0.1
TOO_SMALL_STEP = "Required step size is less than spacing between numbers."


def norm(x: np.ndarray) -> float:
    """The RMS norm."""
    return np.linalg.norm(x) / x.size ** 0.5


def select_initial_step(fun, t0, y0, t_bound, max_step, f0, direction, order, rtol, atol) -> float:
    """The first step size (Hairer, Norsett and Wanner, "Solving Ordinary Differential Equations I",
    Sec. II.4)."""
    if y0.size == 0:
        return np.inf
    interval_length = abs(t_bound - t0)
    if interval_length == 0.0:
        return 0.0
    scale = atol + np.abs(y0) * rtol
    d0 = norm(y0 / scale)
    d1 = norm(f0 / scale)
    if d0 < 1e-5 or d1 < 1e-5:
        h0 = 1e-6
    else:
        h0 = 0.01 * d0 / d1
    h0 = min(h0, interval_length)
    y1 = y0 + h0 * direction * f0
    f1 = fun(t0 + h0 * direction, y1)
    d2 = norm((f1 - f0) / scale) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1 / (order + 1))
    return min(100 * h0, h1, interval_length, max_step)


def num_jac(fun, t, y, f, threshold, factor):
    """The forward-difference Jacobian of ``fun`` (called on a matrix of states, one per column) and
    the step factors for its next evaluation (``factor`` None: the first)."""
    n = y.shape[0]
    if n == 0:
        return np.empty((0, 0)), factor
    factor = np.full(n, EPS ** 0.5) if factor is None else factor.copy()
    f_sign = 2 * (np.real(f) >= 0).astype(float) - 1
    y_scale = f_sign * np.maximum(threshold, np.abs(y))
    h = (y + factor * y_scale) - y
    for i in np.nonzero(h == 0)[0]:
        while h[i] == 0:
            factor[i] *= 10
            h[i] = (y[i] + factor[i] * y_scale[i]) - y[i]
    h_vecs = np.diag(h)
    f_new = fun(t, y[:, None] + h_vecs)
    diff = f_new - f[:, None]
    max_ind = np.argmax(np.abs(diff), axis=0)
    r = np.arange(n)
    max_diff = np.abs(diff[max_ind, r])
    scale = np.maximum(np.abs(f[max_ind]), np.abs(f_new[max_ind, r]))
    diff_too_small = max_diff < NUM_JAC_DIFF_REJECT * scale
    if np.any(diff_too_small):
        _retry_small(fun, t, y, f, h, h_vecs, factor, y_scale, diff, max_diff, scale, diff_too_small)
    diff /= h
    factor[max_diff < NUM_JAC_DIFF_SMALL * scale] *= NUM_JAC_FACTOR_INCREASE
    factor[max_diff > NUM_JAC_DIFF_BIG * scale] *= NUM_JAC_FACTOR_DECREASE
    factor = np.maximum(factor, NUM_JAC_MIN_FACTOR)
    return diff, factor


def _retry_small(fun, t, y, f, h, h_vecs, factor, y_scale, diff, max_diff, scale, diff_too_small) -> None:
    """Columns whose difference drowned in round-off, tried again with a tenfold step; a column
    takes the new one where it is better separated (updates the arrays in place)."""
    ind, = np.nonzero(diff_too_small)
    new_factor = NUM_JAC_FACTOR_INCREASE * factor[ind]
    h_new = (y[ind] + new_factor * y_scale[ind]) - y[ind]
    h_vecs[ind, ind] = h_new
    f_new = fun(t, y[:, None] + h_vecs[:, ind])
    diff_new = f_new - f[:, None]
    max_ind = np.argmax(np.abs(diff_new), axis=0)
    r = np.arange(ind.shape[0])
    max_diff_new = np.abs(diff_new[max_ind, r])
    scale_new = np.maximum(np.abs(f[max_ind]), np.abs(f_new[max_ind, r]))
    update = max_diff[ind] * scale_new < max_diff_new * scale[ind]
    if np.any(update):
        update, = np.nonzero(update)
        update_ind = ind[update]
        factor[update_ind] = new_factor[update]
        h[update_ind] = h_new[update]
        diff[:, update_ind] = diff_new[:, update]
        scale[update_ind] = scale_new[update]
        max_diff[update_ind] = max_diff_new[update]


def solve_collocation_system(fun, t, y, h, Z0, scale, tol, LU_real, LU_complex, solve_lu):
    """The simplified Newton iteration on the collocation system from the guess ``Z0`` (the states at
    ``t + h C`` minus ``y``); returns whether it converged, its iterations, Z and its rate."""
    n = y.shape[0]
    M_real = MU_REAL / h
    M_complex = MU_COMPLEX / h
    W = TI.dot(Z0)
    Z = Z0
    F = np.empty((3, n))
    ch = h * C
    dW_norm_old = None
    dW = np.empty_like(W)
    converged = False
    rate = None
    for k in range(NEWTON_MAXITER):
        for i in range(3):
            F[i] = fun(t + ch[i], y + Z[i])
        if not np.all(np.isfinite(F)):
            break
        f_real = F.T.dot(TI_REAL) - M_real * W[0]
        f_complex = F.T.dot(TI_COMPLEX) - M_complex * (W[1] + 1j * W[2])
        dW_real = solve_lu(LU_real, f_real)
        dW_complex = solve_lu(LU_complex, f_complex)
        dW[0] = dW_real
        dW[1] = dW_complex.real
        dW[2] = dW_complex.imag
        dW_norm = norm(dW / scale)
        if dW_norm_old is not None:
            rate = dW_norm / dW_norm_old
        if rate is not None and (rate >= 1 or rate ** (NEWTON_MAXITER - k) / (1 - rate) * dW_norm > tol):
            break
        W += dW
        Z = T.dot(W)
        if dW_norm == 0 or rate is not None and rate / (1 - rate) * dW_norm < tol:
            converged = True
            break
        dW_norm_old = dW_norm
    return converged, k + 1, Z, rate


def predict_factor(h_abs, h_abs_old, error_norm, error_norm_old) -> float:
    """The factor for the next step size (Hairer and Wanner, Sec. IV.8): two-step when the previous
    step's size and error are known, else one-step."""
    if error_norm_old is None or h_abs_old is None or error_norm == 0:
        multiplier = 1
    else:
        multiplier = h_abs / h_abs_old * (error_norm_old / error_norm) ** 0.25
    with np.errstate(divide='ignore'):
        factor = min(1, multiplier) * error_norm ** -0.25
    return factor


class RadauDenseOutput:
    """The collocation polynomial of the last step, evaluated at one time or a 1-D array of times."""

    def __init__(self, t_old, t, y_old, Q):
        self.t_old, self.t = t_old, t
        self.t_min, self.t_max = min(t, t_old), max(t, t_old)
        self.h = t - t_old
        self.Q = Q
        self.order = Q.shape[1] - 1
        self.y_old = y_old

    def __call__(self, t):
        t = np.asarray(t)
        if t.ndim > 1:
            raise ValueError("`t` must be a float or a 1-D array.")
        x = (t - self.t_old) / self.h
        if t.ndim == 0:
            p = np.tile(x, self.order + 1)
            p = np.cumprod(p)
        else:
            p = np.tile(x, (self.order + 1, 1))
            p = np.cumprod(p, axis=0)
        y = np.dot(self.Q, p)  # not multiplied by h: Q holds it
        if y.ndim == 2:
            y += self.y_old[:, None]
        else:
            y += self.y_old
        return y


class Radau:
    """Radau IIA of order 5 on dy/dt = fun(t, y) from (t0, y0) to t_bound, one ``step()`` at a time
    (the interface of scipy.integrate.OdeSolver that the reference layer uses: ``status``, ``t``,
    ``y``, ``step_size``, ``dense_output()``, ``nfev``, ``njev``, ``nlu``)."""

    TOO_SMALL_STEP = TOO_SMALL_STEP

    def __init__(self, fun, t0, y0, t_bound, max_step=np.inf, rtol=1e-3, atol=1e-6):
        self._init_problem(fun, t0, y0, t_bound)
        self.y_old = None
        if max_step <= 0:
            raise ValueError("`max_step` must be positive.")
        self.max_step = max_step
        self.rtol, self.atol = _validate_tol(rtol, atol, self.n)
        self.f = self.fun(self.t, self.y)
        self.h_abs = select_initial_step(self.fun, self.t, self.y, t_bound, max_step, self.f, self.direction, 3,
                                         self.rtol, self.atol)
        self.h_abs_old = None
        self.error_norm_old = None
        self.newton_tol = max(10 * EPS / rtol, min(0.03, rtol ** 0.5))
        self.sol = None
        self.jac_factor = None
        self.J = self.jac(self.t, self.y, self.f)
        self.I = np.identity(self.n)
        self.current_jac = True
        self.LU_real = None
        self.LU_complex = None
        self.Z = None

    def _init_problem(self, fun, t0, y0, t_bound) -> None:
        """The problem and the counters (OdeSolver.__init__ for a real, not vectorized ``fun``)."""
        y0 = np.asarray(y0)
        if np.issubdtype(y0.dtype, np.complexfloating):
            raise ValueError("`y0` is complex, but the chosen solver does not support integration in a "
                             "complex domain.")
        y0 = y0.astype(float, copy=False)
        if y0.ndim != 1:
            raise ValueError("`y0` must be 1-dimensional.")
        if not np.isfinite(y0).all():
            raise ValueError("All components of the initial state `y0` must be finite.")
        self._fun = lambda t, y: np.asarray(fun(t, y), dtype=float)
        self.t_old = None
        self.t = t0
        self.y = y0
        self.t_bound = t_bound
        self.direction = np.sign(t_bound - t0) if t_bound != t0 else 1
        self.n = self.y.size
        self.status = 'running'
        self.nfev = self.njev = self.nlu = 0

    def fun(self, t, y):
        self.nfev += 1
        return self._fun(t, y)

    def fun_vectorized(self, t, y):
        f = np.empty_like(y)
        for i, yi in enumerate(y.T):
            f[:, i] = self._fun(t, yi)
        return f

    def jac(self, t, y, f):
        self.njev += 1
        J, self.jac_factor = num_jac(self.fun_vectorized, t, y, f, self.atol, self.jac_factor)
        return J

    def lu(self, A):
        self.nlu += 1
        return lu_factor(A, overwrite_a=True)

    @staticmethod
    def solve_lu(LU, b):
        return lu_solve(LU, b, overwrite_b=True)

    @property
    def step_size(self):
        return None if self.t_old is None else np.abs(self.t - self.t_old)

    def step(self):
        """One step; returns None, or the reason when ``status`` turned 'failed'."""
        if self.status != 'running':
            raise RuntimeError("Attempt to step on a failed or finished solver.")
        if self.n == 0 or self.t == self.t_bound:
            self.t_old = self.t
            self.t = self.t_bound
            self.status = 'finished'
            return None
        t = self.t
        success, message = self._step_impl()
        if not success:
            self.status = 'failed'
        else:
            self.t_old = t
            if self.direction * (self.t - self.t_bound) >= 0:
                self.status = 'finished'
        return message

    def dense_output(self) -> RadauDenseOutput:
        """The interpolant over the last step (a step has length >= 10 ulp of t)."""
        if self.t_old is None:
            raise RuntimeError("Dense output is available after a successful step was made.")
        return self.sol

    def _step_impl(self):
        t = self.t
        y = self.y
        min_step = 10 * np.abs(np.nextafter(t, self.direction * np.inf) - t)
        if self.h_abs > self.max_step:
            h_abs, h_abs_old, error_norm_old = self.max_step, None, None
        elif self.h_abs < min_step:
            h_abs, h_abs_old, error_norm_old = min_step, None, None
        else:
            h_abs, h_abs_old, error_norm_old = self.h_abs, self.h_abs_old, self.error_norm_old
        s = _Attempt(self.J, self.LU_real, self.LU_complex, self.current_jac, h_abs)
        rejected = False
        while True:
            if s.h_abs < min_step:
                return False, self.TOO_SMALL_STEP
            if not self._collocate(t, y, s):
                s.h_abs *= 0.5
                s.LU_real = s.LU_complex = None
                continue
            error_norm, safety = self._error(t, y, s, rejected)
            if not error_norm > 1:  # a NaN norm is accepted, as by scipy
                break
            factor = predict_factor(s.h_abs, h_abs_old, error_norm, error_norm_old)
            s.h_abs *= max(MIN_FACTOR, safety * factor)
            s.LU_real = s.LU_complex = None
            rejected = True
        self._accept(t, y, s, h_abs_old, error_norm, error_norm_old, safety)
        return True, None

    def _collocate(self, t, y, s: "_Attempt") -> bool:
        """Step size ``s.h_abs`` from (t, y): the collocation solve, with the Jacobian evaluated
        again once when the iteration does not converge on an old one."""
        h = s.h_abs * self.direction
        s.t_new = t + h
        if self.direction * (s.t_new - self.t_bound) > 0:
            s.t_new = self.t_bound
        s.h = s.t_new - t
        s.h_abs = np.abs(s.h)
        Z0 = np.zeros((3, y.shape[0])) if self.sol is None else self.sol(t + s.h * C).T - y
        scale = self.atol + np.abs(y) * self.rtol
        converged = False
        while not converged:
            if s.LU_real is None or s.LU_complex is None:
                s.LU_real = self.lu(MU_REAL / s.h * self.I - s.J)
                s.LU_complex = self.lu(MU_COMPLEX / s.h * self.I - s.J)
            converged, s.n_iter, s.Z, s.rate = solve_collocation_system(
                self.fun, t, y, s.h, Z0, scale, self.newton_tol, s.LU_real, s.LU_complex, self.solve_lu)
            if not converged:
                if s.current_jac:
                    break
                s.J = self.jac(t, y, self.f)
                s.current_jac = True
                s.LU_real = s.LU_complex = None
        return converged

    def _error(self, t, y, s: "_Attempt", rejected: bool) -> tuple[float, float]:
        """The error norm of a converged step (estimated once more after a rejection) and the
        safety factor of its step-size change."""
        s.y_new = y + s.Z[-1]
        ZE = s.Z.T.dot(E) / s.h
        error = self.solve_lu(s.LU_real, self.f + ZE)
        scale = self.atol + np.maximum(np.abs(y), np.abs(s.y_new)) * self.rtol
        error_norm = norm(error / scale)
        safety = 0.9 * (2 * NEWTON_MAXITER + 1) / (2 * NEWTON_MAXITER + s.n_iter)
        if rejected and error_norm > 1:
            error = self.solve_lu(s.LU_real, self.fun(t, y + error) + ZE)
            error_norm = norm(error / scale)
        return error_norm, safety

    def _accept(self, t, y, s: "_Attempt", h_abs_old, error_norm, error_norm_old, safety) -> None:
        """The accepted step: the next step size, the Jacobian's reuse and the dense output."""
        recompute_jac = s.n_iter > 2 and s.rate > 1e-3
        factor = predict_factor(s.h_abs, h_abs_old, error_norm, error_norm_old)
        factor = min(MAX_FACTOR, safety * factor)
        if not recompute_jac and factor < 1.2:
            factor = 1
        else:
            s.LU_real = s.LU_complex = None
        f_new = self.fun(s.t_new, s.y_new)
        if recompute_jac:
            s.J = self.jac(s.t_new, s.y_new, f_new)
            s.current_jac = True
        else:
            s.current_jac = False
        self.h_abs_old = self.h_abs
        self.error_norm_old = error_norm
        self.h_abs = s.h_abs * factor
        self.y_old = y
        self.t, self.y, self.f = s.t_new, s.y_new, f_new
        self.Z = s.Z
        self.LU_real, self.LU_complex = s.LU_real, s.LU_complex
        self.current_jac = s.current_jac
        self.J = s.J
        self.t_old = t
        self.sol = RadauDenseOutput(self.t_old, self.t, self.y_old, np.dot(self.Z.T, P))


class _Attempt:
    """What one call of Radau._step_impl changes while it tries step sizes."""

    def __init__(self, J, LU_real, LU_complex, current_jac, h_abs):
        self.J, self.LU_real, self.LU_complex, self.current_jac, self.h_abs = J, LU_real, LU_complex, current_jac, h_abs
        self.h = self.t_new = self.y_new = self.Z = self.rate = None
        self.n_iter = 0


def _validate_tol(rtol, atol, n):
    if np.any(rtol < 100 * EPS):
        warnings.warn(f"At least one element of `rtol` is too small. Setting `rtol = np.maximum(rtol, {100 * EPS})`.",
                      stacklevel=3)
        rtol = np.maximum(rtol, 100 * EPS)
    atol = np.asarray(atol)
    if atol.ndim > 0 and atol.shape != (n,):
        raise ValueError("`atol` has wrong shape.")
    if np.any(atol < 0):
        raise ValueError("`atol` must be positive.")
    return rtol, atol
