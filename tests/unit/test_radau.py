"""saar_mj.saar.radau computes what scipy.integrate.Radau computes, bit for bit: every step's time
and state, the dense output between steps and the counts of evaluations, Jacobians and LU
factorisations, on a stiff problem that rejects steps and evaluates the Jacobian again, and on the
paper scene's reference layer."""

from __future__ import annotations

from saar_mj.saar import radau  # first: importing saar_mj sets one BLAS thread before scipy loads OpenBLAS

import numpy as np
import pytest
import scipy.integrate


def van_der_pol(t, y, mu=1000.0):
    return np.array([y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]])


def trace(solver_cls, fun, y0, t_bound, **opts):
    """Every step of a solver: (t, y, its dense output at three inner points), and its counters."""
    solver = solver_cls(fun, 0.0, y0, t_bound, **opts)
    steps = []
    while solver.status == "running":
        message = solver.step()
        if solver.status == "failed":
            break
        t_old = solver.t - solver.step_size
        inner = t_old + np.array([0.25, 0.5, 0.9]) * solver.step_size
        steps.append((solver.t, solver.y.copy(), solver.dense_output()(inner), solver.dense_output()(inner[1])))
    return steps, (solver.status, message, solver.nfev, solver.njev, solver.nlu)


def same(a, b) -> bool:
    return np.asarray(a).tobytes() == np.asarray(b).tobytes()


def counting(monkeypatch, name: str, calls: list) -> None:
    """Record the results of radau's function ``name`` in ``calls``."""
    fn = getattr(radau, name)

    def counted(*args):
        calls.append(fn(*args))
        return calls[-1]

    monkeypatch.setattr(radau, name, counted)


@pytest.mark.parametrize("opts", [dict(rtol=1e-6, atol=1e-9), dict(rtol=1e-3, atol=1e-6, max_step=50.0)])
def test_radau_matches_scipy_bit_for_bit_on_a_stiff_problem(opts, monkeypatch):
    factors, newton = [], []
    counting(monkeypatch, "predict_factor", factors)
    counting(monkeypatch, "solve_collocation_system", newton)
    ours, counts = trace(radau.Radau, van_der_pol, np.array([2.0, 0.0]), 3000.0, **opts)
    theirs, scipy_counts = trace(scipy.integrate.Radau, van_der_pol, np.array([2.0, 0.0]), 3000.0, **opts)
    assert counts == scipy_counts
    assert counts[0] == "finished" and counts[3] > 1  # the Jacobian was evaluated again
    # every branch of a step ran: rejected errors (a factor per rejection and per accepted step)
    # and Newton iterations that did not converge
    assert len(factors) > len(ours) and not all(c[0] for c in newton)
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert all(same(x, y) for x, y in zip(a, b))


def test_radau_reports_a_collapsed_step_as_scipy_does():
    def blow_up(t, y):
        return np.array([y[0] ** 3 * 1e3])

    ours, counts = trace(radau.Radau, blow_up, np.array([1.0]), 10.0)
    theirs, scipy_counts = trace(scipy.integrate.Radau, blow_up, np.array([1.0]), 10.0)
    assert counts == scipy_counts and counts[0] == "failed"
    assert all(same(x, y) for a, b in zip(ours, theirs) for x, y in zip(a, b))


def test_the_paper_scene_reference_is_that_of_scipys_radau(monkeypatch):
    from saar_mj.runner import run_scene

    ours = run_scene(None, body="none", duration=3.5, progress=False)
    monkeypatch.setattr(radau, "Radau", scipy.integrate.Radau)
    theirs = run_scene(None, body="none", duration=3.5, progress=False)
    assert ours.summary["integrator"]["steps"] == theirs.summary["integrator"]["steps"] > 50
    assert set(ours.trajectory) == set(theirs.trajectory)
    assert [k for k in ours.trajectory if not same(ours.trajectory[k], theirs.trajectory[k])] == []
