"""Measure the reference-level safety margin a body type needs.

The CBF lets an active pair of *reference* states sit exactly at the distance it enforces,
``d_s_reference``; the bodies lag their references by up to ``e`` (the largest tracking
error), so two bodies can come ``2 e`` closer than their references.  With
``d_s_reference = d_s + margin`` and ``margin >= 2 e`` the bodies' centres stay at least
``d_s`` apart, and their shells never touch.  The tracking error itself depends on the
reference, hence on the margin, so :func:`measure_margin` iterates

    margin_0 -> reference with d_s + margin_k -> bodies -> e_k
    margin_{k+1} = ceil_mm(2 e_k * safety)

until two successive margins differ by less than ``tol`` and the last run kept
``2 e < margin`` (converged: that run's margin is the answer, verified by a run with it), or
``max_iter`` runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from ..compiled import prepare_run
from ..design import design
from ..saar.compiled_reference import build_reference
from ..saar.reference import ControllerOptions, integrate
from ..scenario import Scenario
from .physics import simulate_bodies

SAFETY = 1.25


@dataclass(frozen=True)
class MarginStep:
    """One iteration: the margin tried and what the bodies did with it."""

    margin: float  # m, the margin this reference was integrated with (d_s + margin)
    reference_status: str  # the reference run's status ("completed" unless it broke down)
    max_tracking_error: float  # m, over all followers and control samples
    next_margin: float  # m, ceil_mm(2 * max_tracking_error * safety)
    contacts_pairs: int  # physics steps with a shell-shell contact
    min_pair_distance_body: float  # m
    saturated_s: float  # s


@dataclass(frozen=True)
class MarginResult:
    body: str
    margin: float  # m: converged, the last run's margin (2 e < margin held); else the next one to try
    converged: bool
    history: list[MarginStep] = field(default_factory=list)


def ceil_mm(x: float) -> float:
    """``x`` rounded up to a whole millimetre (m)."""
    return math.ceil(x * 1000.0 - 1e-9) / 1000.0


def measure_margin(sc: Scenario, body: str, margin0: float = 0.0, safety: float = SAFETY, tol: float = 0.001,
                   max_iter: int = 6, options: ControllerOptions | None = None,
                   progress: Callable[[MarginStep], None] | None = None) -> MarginResult:
    """Iterate the margin of ``body`` on scenario ``sc`` (SAAR controller unless ``options``).

    Each step integrates the reference (the scene's kernel, as the runner does) for the whole
    ``sc.duration`` with ``d_s_reference = sc.d_s + margin`` and simulates the bodies on it.  Stops early, not
    converged, when a reference run does not complete.  ``progress`` receives every step.
    """
    options = options or ControllerOptions()
    dz = design(sc)
    prepare_run(build_reference(sc, dz, options), sc, body)
    history: list[MarginStep] = []
    margin, converged = ceil_mm(margin0), False
    for _ in range(max_iter):
        ref = integrate(build_reference(sc, dz, options, d_s_reference=sc.d_s + margin), sc.duration,
                        sc.physics.control_period)
        run = simulate_bodies(sc, ref, body)
        step = MarginStep(margin=margin, reference_status=ref.status, max_tracking_error=run.max_tracking_error,
                          next_margin=ceil_mm(2.0 * run.max_tracking_error * safety),
                          contacts_pairs=run.contacts_pairs, min_pair_distance_body=run.min_pair_distance_body,
                          saturated_s=run.saturated_s)
        history.append(step)
        if progress is not None:
            progress(step)
        if ref.status != "completed":
            break
        if abs(step.next_margin - margin) < tol and 2.0 * step.max_tracking_error < margin:
            converged = True
            break
        margin = step.next_margin
    last = history[-1]
    return MarginResult(body=body, margin=last.margin if converged else last.next_margin, converged=converged,
                        history=history)
