"""The runs of a sweep: one seed per run, the perturbation it draws of the base scene, and one run
executed in a worker, which always gives a row."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..errors import SceneError
from ..scenario import Scenario, parse_scene
from .spec import GAINS, PERTURBATIONS, SweepSpec, base_scene_dict


MAX_REDRAWS = 1000  # attempts at initial positions at least d_s apart
SUMMARY_COLUMNS = ("status", "ec_norm_final", "ec_norm_tail_max", "min_pair_distance", "min_pair_distance_body",
                   "contacts_pairs", "contacts_floor", "max_tracking_error", "qp_infeasible", "wall_s")
# the integrator's counters (summary.json "integrator") and the neighbourhood scheme's speed-bound checks
COUNTER_COLUMNS = ("steps", "rejected_steps", "steps_at_min", "qp_switch_steps", "newton_misses", "newton_unresolved")
# the companion run's numbers (summary.json "integrator"."companion"; empty where none ran)
COMPANION_COLUMNS = ("companion_status", "companion_ec_norm_tail_max", "companion_min_pair_distance")
EXTRA_COLUMNS = ("speed_bound_violations", *COUNTER_COLUMNS, *COMPANION_COLUMNS, "stopped_at", "max_theta",
                 "max_rhohat", "max_input_norm", "body_filter", "body_filter_active_s", "body_filter_backup_steps",
                 "max_accel_error", "body_filter_prediction_error", "body_filter_condition_held", "error")


def run_seeds(seed: int, runs: int) -> list[int]:
    """One integer seed per run: child i of SeedSequence(seed).spawn(runs) (independent of ``runs``)."""
    return [int(child.generate_state(1, np.uint64)[0]) for child in np.random.SeedSequence(seed).spawn(runs)]


@dataclass
class RunTask:
    """One run of a sweep: everything a worker needs (picklable)."""

    index: int
    seed: int
    scenario: Scenario
    options: Any  # ControllerOptions
    body: str
    duration: float | None
    values: dict[str, Any]  # the perturbation values and kappa (CSV columns)


def _uniform_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """A point drawn uniformly inside the n-ball of ``radius`` (the origin for radius 0)."""
    if radius == 0:
        return np.zeros(n)
    direction = rng.standard_normal(n)
    direction /= np.linalg.norm(direction)
    return direction * radius * rng.uniform() ** (1.0 / n)


def _component_names(n: int) -> tuple[str, ...]:
    return ("x", "y", "z")[:n] if n <= 3 else tuple(str(k) for k in range(n))


def perturb_scene(spec: SweepSpec, base: dict, seed: int) -> tuple[Scenario, dict[str, Any]]:
    """Draw run ``seed``'s perturbation of the base scene dict; returns the validated Scenario and the
    CSV values (perturbation values, per-follower x0 offsets, kappa)."""
    streams = {name: np.random.default_rng(child)
               for name, child in zip(PERTURBATIONS, np.random.SeedSequence(seed).spawn(len(PERTURBATIONS)))}
    data = copy.deepcopy(base)
    draws = {key: r.draw(streams[key]) for key, r in spec.ranges.items()}
    values = _scale_attacks(data["followers"], draws)
    values.update(_set_gains(data, draws))
    values.update(_jitter_x0(data["followers"], float(data["scene"]["d_s"]), spec, streams["x0_jitter"], seed))
    try:
        scenario = parse_scene(data, spec.scene)
    except SceneError as exc:
        raise SceneError(spec.path, "perturb",
                         f"run seed {seed}: the perturbed scene is invalid ({exc})") from None
    return scenario, values


def _scale_attacks(followers: list[dict], draws: dict[str, float]) -> dict[str, float]:
    """Scale every attack amplitude, scale and offset the exponential rates (in place); returns the
    three values and kappa, the largest exponential rate of a non-zero attack component."""
    amp_scale = draws.get("attack_amp_scale", 1.0)
    rate_scale = draws.get("attack_rate_scale", 1.0)
    rate_offset = draws.get("attack_rate_offset", 0.0)
    kappa = 0.0
    for f in followers:
        for layer in ("attack_a", "attack_ol"):
            at = f.get(layer)
            if at is None:
                continue
            amp = np.asarray(at["amp"], dtype=float) * amp_scale
            at["amp"] = amp.tolist()
            if at.get("kind", "exponential") == "exponential":
                rate = np.asarray(at["rate"], dtype=float) * rate_scale + rate_offset
                at["rate"] = rate.tolist()
                if np.any(amp != 0):
                    kappa = max(kappa, float(rate[amp != 0].max()))
    return {"attack_amp_scale": amp_scale, "attack_rate_scale": rate_scale, "attack_rate_offset": rate_offset,
            "kappa": kappa}


def _set_gains(data: dict, draws: dict[str, float]) -> dict[str, float | None]:
    """Give every follower (every pair for delta) the drawn gains (in place); returns them (None: not drawn)."""
    for gain in ("q", "alpha", "c"):
        if gain in draws:
            for f in data["followers"]:
                f[gain] = draws[gain]
    if "delta" in draws:
        data["controller"]["delta"] = draws["delta"]
    return {gain: draws.get(gain) for gain in GAINS}


def _jitter_x0(followers: list[dict], d_s: float, spec: SweepSpec, rng: np.random.Generator,
               seed: int) -> dict[str, Any]:
    """Move each follower's x0 inside the jitter ball (in place), redrawn until every pair is at least
    d_s apart; returns the shift statistics and the per-follower offsets."""
    x0 = np.array([f["x0"] for f in followers], dtype=float)
    N, n = x0.shape
    for attempt in range(MAX_REDRAWS):
        offsets = np.array([_uniform_ball(rng, n, spec.x0_jitter) for _ in range(N)])
        new = x0 + offsets
        sep = min((float(np.linalg.norm(new[i] - new[j])) for i in range(N) for j in range(i + 1, N)),
                  default=math.inf)
        if sep >= d_s:
            break
    else:
        raise SceneError(spec.path, "perturb.x0_jitter",
                         f"{MAX_REDRAWS} draws of the initial positions (run seed {seed}) all put two followers "
                         f"closer than d_s = {d_s} m: reduce the jitter radius {spec.x0_jitter} m")
    for f, x in zip(followers, new):
        f["x0"] = x.tolist()
    values: dict[str, Any] = {"x0_shift_max": float(np.linalg.norm(offsets, axis=1).max()),
                              "x0_min_separation": sep, "x0_redraws": attempt}
    for k, (f, off) in enumerate(zip(followers, offsets)):
        for comp, v in zip(_component_names(n), off):
            values[f"dx0_{f.get('name', k + 1)}_{comp}"] = float(v)
    return values


def build_tasks(spec: SweepSpec, indices: Iterable[int] | None = None) -> list[RunTask]:
    """The runs of a sweep (all, or those with the given indices), perturbations drawn and validated."""
    base = base_scene_dict(spec)
    seeds = run_seeds(spec.seed, spec.runs)
    options = spec.options()
    tasks = []
    for i in (range(spec.runs) if indices is None else indices):
        scenario, values = perturb_scene(spec, base, seeds[i])
        if spec.body_filter is not None:
            scenario = scenario.with_(physics=replace(scenario.physics, body_filter=spec.body_filter))
        tasks.append(RunTask(i, seeds[i], scenario, options, spec.body, spec.duration, values))
    return tasks


def _row_base(task: RunTask) -> dict[str, Any]:
    return {"run": task.index, "seed": task.seed, **task.values}


def error_row(task: RunTask, message: str, wall_s: float | None = None) -> dict[str, Any]:
    row = _row_base(task)
    row.update({k: None for k in SUMMARY_COLUMNS + EXTRA_COLUMNS})
    row.update(status="error", error=message, wall_s=wall_s)
    return row


def execute(task: RunTask) -> dict[str, Any]:
    """Run one task; always returns a row (status "error" with the message when the run raised)."""
    t0 = time.perf_counter()
    try:
        from ..runner import run_scene

        summary = run_scene(task.scenario, task.options, body=task.body, duration=task.duration,
                            progress=False).summary
    except Exception as exc:  # a failed run is a row, not the end of the sweep
        return error_row(task, f"{type(exc).__name__}: {exc}{_where(exc)}", time.perf_counter() - t0)
    row = _row_base(task)
    row.update({k: summary.get(k) for k in SUMMARY_COLUMNS + EXTRA_COLUMNS if k != "error"})
    row.update({k: summary["integrator"].get(k) for k in COUNTER_COLUMNS})
    companion = summary["integrator"].get("companion") or {}
    row.update({k: companion.get(k.removeprefix("companion_")) for k in COMPANION_COLUMNS})
    finite = all(v is None or math.isfinite(v) for k, v in row.items() if isinstance(v, float))
    if row["status"] == "completed" and not finite:
        row["status"] = "non-finite"
        summary["stop_reason"] = "a summary value is not finite"
    row["error"] = None if row["status"] == "completed" else summary.get("stop_reason")
    return row


def _where(exc: BaseException) -> str:
    """' (at saar_mj/...py:LINE in FUNC)': the innermost frame of the package in the traceback."""
    import traceback

    root = Path(__file__).resolve().parents[1]
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename).resolve().is_relative_to(root)]
    if not frames:
        return ""
    f = frames[-1]
    return f" (at {Path(f.filename).resolve().relative_to(root.parent)}:{f.lineno} in {f.name})"
