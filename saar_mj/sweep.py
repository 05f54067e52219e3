"""Monte Carlo sweeps: ``saar-mj sweep SPEC``.

A sweep SPEC (TOML) names a base scene, a number of runs, a seed, the follower body, the
controller flags and ranges of perturbations.  Every run draws its own perturbation of the base
scene from its own seed, runs it (a local process pool, or Ray with ``--ray``) and becomes one row
of ``DIR/runs.csv``; ``DIR/sweep.json`` holds the resolved spec and the aggregate, and
``DIR/sweep.png`` plots the containment-error tail bound and the minimum pair distance against
the attack growth rate kappa.

SPEC layout (every key but ``sweep.runs`` is optional; unknown keys are rejected)::

    [sweep]
    name = "paper"            # default: the file's stem
    scene = "paper.toml"      # base scene, relative to the SPEC's folder; default scenes/paper.toml
    runs = 200
    seed = 2024               # default 0
    body = "pointmass"        # none | pointmass | quadrotor
    body_filter = true        # the body certificate ([physics] body_filter); default: the scene's
    duration = 20.0           # s; default: the scene's
    ec_tail_bound = 1.0       # optional: runs whose ec_norm_tail_max exceeds it are counted

    [controller]              # the flags of ``saar-mj run``
    controller = "saar"       # saar | standard
    no_cbf = false
    observer = "resilient"    # resilient | fixed (default: the controller's)
    no_compensation = false

    [perturb]                 # a range is [low, high] (uniform) or one number (fixed)
    x0_jitter = 0.2           # m: each follower's x0 moves uniformly inside a ball of this radius
    attack_amp_scale = [0.5, 1.5]     # multiplies every attack amplitude (both layers)
    attack_rate_scale = [0.8, 1.2]    # multiplies every exponential attack rate
    attack_rate_offset = [0.0, 0.05]  # 1/s, added to every exponential attack rate (after the scale)
    q = [5.0, 20.0]           # observer adaptation gain, every follower
    alpha = [0.5, 2.0]        # compensator adaptation gain, every follower
    c = [0.005, 0.02]         # boundary-layer decay, every follower
    delta = [3.0, 8.0]        # CBF class-K gain delta_ij, every pair

A gain range sets the one value that every follower (every pair for ``delta``) gets in that run.
A perturbation without a range keeps the scene's value.  The attack scale and offset apply to
every follower and component (a rate scale and offset only to attacks of the exponential kind).
Per run, ``kappa`` is the largest exponential rate over all non-zero attack components after the
perturbation: the attacks then satisfy ||gamma(t)|| <= c e^(kappa t) (Assumption 4).

Seeds: run i draws from ``seed_i``, an integer taken from child i of
``numpy.random.SeedSequence(seed).spawn(runs)``, so that the sweep is reproducible, a row does
not depend on the number of workers or the order in which runs finish, and run i is the same run
whatever ``runs`` is.  Each perturbation has its own stream spawned from ``seed_i``, so adding a
range for one quantity leaves the draws of the others unchanged.  Initial positions closer than
d_s are redrawn (from the same stream, so deterministically).

Outputs: ``runs.csv`` (one row per run, sorted by run index: ``run``, ``seed``, ``kappa``, the
drawn values, ``x0_shift_max``/``x0_min_separation``/``x0_redraws`` and the per-follower offsets
``dx0_<follower>_<axis>``, then the run's summary fields, ``speed_bound_violations``, the
integrator's counters ``steps``, ``rejected_steps``, ``steps_at_min``, ``qp_switch_steps``,
``newton_misses`` and ``newton_unresolved``, ``stopped_at``, ``max_theta``, ``max_rhohat``, ``max_input_norm`` and
``error``; ``status`` is ``error`` when the run raised); ``sweep.json`` (``spec``, ``backend``,
``aggregate``); ``sweep.png``.  Files are written to a temporary name and renamed, and
``runs.csv`` is checkpointed every 30 s during a long sweep.  The aggregate counts runs by status
(``inaccurate`` among them), runs with follower-follower contacts (``runs_with_contacts``) and
floor contacts, runs below d_s (reference and bodies), runs with a relaxed QP, runs with each
integrator counter above zero and the rejected steps of all runs.  ``ec_norm_tail_max`` holds the
max and percentiles (values of actual runs) of the tail bound over every run, a run that did not
complete entering as unbounded (+inf, written null: a percentile is null once that share of the
runs did not complete); ``ec_norm_tail_max_completed`` the same over completed runs alone.  The
minimum of the minimum distances is over every run (up to its stop); with ``ec_tail_bound`` the
aggregate counts the runs not shown to be under it (``runs_over_ec_tail_bound``: every run that did
not complete, and completed runs above it) and the completed runs above it.  ``wall_s`` is the only
column that differs between two identical sweeps.

Exit status: 0 every run completed; 2 bad SPEC or option (nothing run); 3 some run stopped by a
numerical guard, inaccurate or failed (its row says why; all outputs written); 130 interrupted
(the rows done so far are written).  Contacts do not change the exit status: they are a result.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .errors import InputError, SaarError, SceneError
from .scenario import BODY_TYPES, PAPER_SCENE, Scenario, TomlTable, parse_scene, read_toml

# Perturbations in the fixed order of their random streams (never reorder: it changes the draws).
PERTURBATIONS = ("x0_jitter", "attack_amp_scale", "attack_rate_scale", "attack_rate_offset", "q", "alpha", "c",
                 "delta")
RANGES = PERTURBATIONS[1:]  # every perturbation but x0_jitter is a range
SCALES = ("attack_amp_scale", "attack_rate_scale")  # ranges >= 0 (the gains' ranges are > 0)
GAINS = ("q", "alpha", "c", "delta")
MAX_REDRAWS = 1000  # attempts at initial positions at least d_s apart

SUMMARY_COLUMNS = ("status", "ec_norm_final", "ec_norm_tail_max", "min_pair_distance", "min_pair_distance_body",
                   "contacts_pairs", "contacts_floor", "max_tracking_error", "qp_infeasible", "wall_s")
# the integrator's counters (summary.json "integrator") and the neighbourhood scheme's speed-bound checks
COUNTER_COLUMNS = ("steps", "rejected_steps", "steps_at_min", "qp_switch_steps", "newton_misses", "newton_unresolved")
EXTRA_COLUMNS = ("speed_bound_violations", *COUNTER_COLUMNS, "stopped_at", "max_theta", "max_rhohat",
                 "max_input_norm", "body_filter", "body_filter_active_s", "body_filter_backup_steps",
                 "max_accel_error", "error")
NOT_REPRODUCIBLE = ("wall_s",)  # columns that differ between two identical sweeps

# Every worker runs single-threaded BLAS: one run per core, and the rows do not depend on the back
# end (Ray sets OMP_NUM_THREADS=1 in its workers; a multi-threaded BLAS changes results at ~1e-8).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

EXIT_OK, EXIT_BAD_INPUT, EXIT_FAILED_RUNS, EXIT_INTERRUPTED = 0, 2, 3, 130


# --------------------------------------------------------------------------------------------
# The SPEC


@dataclass(frozen=True)
class Range:
    """A uniform range [low, high]; low == high is a fixed value."""

    low: float
    high: float

    def draw(self, rng: np.random.Generator) -> float:
        return self.low if self.low == self.high else float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class SweepSpec:
    path: Path | None
    name: str
    scene: Path
    runs: int
    seed: int
    body: str = "pointmass"
    duration: float | None = None
    ec_tail_bound: float | None = None
    body_filter: bool | None = None  # None: the base scene's physics.body_filter
    controller: str = "saar"
    no_cbf: bool = False
    observer: str | None = None
    no_compensation: bool = False
    x0_jitter: float = 0.0
    ranges: dict[str, Range] = field(default_factory=dict)  # attack_* and gains

    def with_(self, **changes: Any) -> "SweepSpec":
        return replace(self, **changes)

    def options(self):
        from .saar.reference import ControllerOptions

        return ControllerOptions.from_flags(self.controller, self.no_cbf, self.observer, self.no_compensation)

    def to_json(self) -> dict[str, Any]:
        """The resolved spec (as written to sweep.json)."""
        return {"path": str(self.path) if self.path else None, "name": self.name, "scene": str(self.scene),
                "runs": self.runs, "seed": self.seed, "body": self.body, "duration": self.duration,
                "ec_tail_bound": self.ec_tail_bound, "body_filter": self.body_filter,
                "controller": {"controller": self.controller, "no_cbf": self.no_cbf, "observer": self.observer,
                               "no_compensation": self.no_compensation},
                "perturb": {"x0_jitter": self.x0_jitter, **{k: [r.low, r.high] for k, r in self.ranges.items()}}}


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep SPEC; raises SceneError naming the file and the field."""
    path = Path(path)
    return parse_spec(read_toml(path, "sweep spec"), path)


def parse_spec(data: dict, path: Path | None = None) -> SweepSpec:
    """Validate a SPEC given as a TOML-shaped dict (``path``: for messages and relative scenes)."""
    root = TomlTable(path, "", data)
    root.check_keys({"sweep", "controller", "perturb"})
    spec = SweepSpec(path=path, **_sweep_fields(root.table("sweep", required=False)),
                     **_controller_fields(root.table("controller", required=False)),
                     **_perturb_fields(root.table("perturb", required=False)))
    base_scene_dict(spec)  # the base scene must load
    return spec


def _sweep_fields(sw: TomlTable) -> dict[str, Any]:
    """The ``[sweep]`` table: name, base scene, runs, seed, body, duration, ec_tail_bound."""
    sw.check_keys({"name", "description", "scene", "runs", "seed", "body", "duration", "ec_tail_bound", "body_filter"})
    if not sw.has("runs"):
        raise sw.error("runs", "missing required key (the number of runs)")
    name = sw.string("name", sw.path.stem if sw.path else "sweep")
    sw.string("description", "")
    if sw.has("scene"):
        scene = Path(sw.string("scene"))
        if not scene.is_absolute() and sw.path is not None:
            scene = sw.path.parent / scene
        if not scene.is_file():
            raise sw.error("scene", f"no such scene file: {scene}")
    else:
        scene = PAPER_SCENE
    return {"name": name, "scene": scene, "runs": sw.integer("runs", minimum=1),
            "seed": sw.integer("seed", 0, minimum=0), "body": sw.string("body", "pointmass", BODY_TYPES),
            "duration": sw.number("duration", positive=True) if sw.has("duration") else None,
            "ec_tail_bound": sw.number("ec_tail_bound", positive=True) if sw.has("ec_tail_bound") else None,
            "body_filter": sw.boolean("body_filter") if sw.has("body_filter") else None}


def _controller_fields(ct: TomlTable) -> dict[str, Any]:
    """The ``[controller]`` table: the flags of ``saar-mj run``."""
    ct.check_keys({"controller", "no_cbf", "observer", "no_compensation"})
    controller = ct.string("controller", "saar", ("saar", "standard"))
    no_cbf = ct.boolean("no_cbf", False)
    observer = ct.string("observer", choices=("resilient", "fixed")) if ct.has("observer") else None
    no_compensation = ct.boolean("no_compensation", False)
    if controller == "standard" and observer == "resilient":
        raise ct.error("observer", "the standard controller uses the fixed-gain observer")
    return {"controller": controller, "no_cbf": no_cbf, "observer": observer, "no_compensation": no_compensation}


def _perturb_fields(pt: TomlTable) -> dict[str, Any]:
    """The ``[perturb]`` table: the jitter radius and the ranges (scales >= 0, gains > 0)."""
    pt.check_keys(set(PERTURBATIONS))
    jitter = pt.number("x0_jitter", 0.0, nonneg=True)
    ranges = {key: Range(*pt.interval(key, positive=key in GAINS, nonneg=key in SCALES))
              for key in RANGES if pt.has(key)}
    return {"x0_jitter": jitter, "ranges": ranges}


def base_scene_dict(spec: SweepSpec) -> dict:
    """The base scene as its TOML dict, validated once (SceneError names the scene file)."""
    data = read_toml(spec.scene, "scene")
    parse_scene(data, spec.scene)
    return data


# --------------------------------------------------------------------------------------------
# Seeds and perturbations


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


# --------------------------------------------------------------------------------------------
# One run (executed in a worker)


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
        from .runner import run_scene

        summary = run_scene(task.scenario, task.options, body=task.body, duration=task.duration,
                            progress=False).summary
    except Exception as exc:  # a failed run is a row, not the end of the sweep
        return error_row(task, f"{type(exc).__name__}: {exc}{_where(exc)}", time.perf_counter() - t0)
    row = _row_base(task)
    row.update({k: summary.get(k) for k in SUMMARY_COLUMNS + EXTRA_COLUMNS if k != "error"})
    row.update({k: summary["integrator"].get(k) for k in COUNTER_COLUMNS})
    finite = all(v is None or math.isfinite(v) for k, v in row.items() if isinstance(v, float))
    if row["status"] == "completed" and not finite:
        row["status"] = "non-finite"
        summary["stop_reason"] = "a summary value is not finite"
    row["error"] = None if row["status"] == "completed" else summary.get("stop_reason")
    return row


def _where(exc: BaseException) -> str:
    """' (at saar_mj/...py:LINE in FUNC)': the innermost frame of the package in the traceback."""
    import traceback

    root = Path(__file__).resolve().parent
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename).resolve().is_relative_to(root)]
    if not frames:
        return ""
    f = frames[-1]
    return f" (at {Path(f.filename).resolve().relative_to(root.parent)}:{f.lineno} in {f.name})"


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is handled by the parent


# --------------------------------------------------------------------------------------------
# Back ends


class _Reporter:
    """Runs done / total on stderr: one updating line on a terminal, else a line every 5 %."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.stream = stream or sys.stderr
        self.total, self.enabled = total, enabled
        self.tty = self.stream.isatty()
        self.done = self.failed = 0
        self.t0 = time.perf_counter()
        self.every = max(1, total // 20)

    def __call__(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] != "completed"
        if not self.enabled or (not self.tty and self.done % self.every and self.done != self.total):
            return
        elapsed = time.perf_counter() - self.t0
        left = elapsed / self.done * (self.total - self.done)
        text = (f"sweep: {self.done}/{self.total} runs done ({self.failed} not completed), "
                f"{elapsed:.0f} s elapsed, ~{left:.0f} s left")
        self.stream.write(f"\r{text}\033[K" if self.tty else text + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self.done != self.total:
            self.stream.write("\n")


def run_pool(tasks: list[RunTask], workers: int, on_row: Callable[[dict], None]) -> list[dict]:
    """Run the tasks on a local process pool (spawned workers); rows in completion order."""
    import concurrent.futures as cf
    import multiprocessing

    rows: list[dict] = []
    ctx = multiprocessing.get_context("spawn")
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)  # inherited by the workers, which are spawned during submit()
    try:
        pool = cf.ProcessPoolExecutor(max_workers=max(1, min(workers, len(tasks))), mp_context=ctx,
                                      initializer=_worker_init)
        futures = {pool.submit(execute, t): t for t in tasks}
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        for fut in cf.as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:  # the worker process died (BrokenProcessPool) or the row did not pickle
                row = error_row(futures[fut], f"worker failed: {type(exc).__name__}: {exc}")
            rows.append(row)
            on_row(row)
    except KeyboardInterrupt:
        # Stop now: cancel what has not started and end the workers (the runs in flight are lost;
        # a 20 s run can take many seconds).  ProcessPoolExecutor has no public way to end its
        # workers before Python 3.14, hence _processes.
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
        for proc in processes:
            proc.join(10)
        seen = {r["run"] for r in rows}
        for fut, task in futures.items():
            if task.index not in seen and fut.done() and not fut.cancelled() and fut.exception() is None:
                rows.append(fut.result())
        raise _Interrupted(rows) from None
    pool.shutdown(wait=True)
    return rows


class _Interrupted(Exception):
    def __init__(self, rows: list[dict]):
        super().__init__("interrupted")
        self.rows = rows


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("--ray: Ray is not installed; install it with: pip install 'saar-mj[ray]'") from None
    return ray


def _probe(address: str, timeout: float = 5.0) -> None:
    """Fail fast (InputError) when nothing listens at a HOST:PORT address (ray.init would retry for
    minutes); other forms ("auto", "ray://...") are left to Ray."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise InputError(f"--ray {address}: no Ray head node answers there ({exc}); start one with "
                         f"`ray start --head --port={port}` or omit ADDRESS for a local instance") from None


def run_ray(tasks: list[RunTask], address: str | None, workers: int | None,
            on_row: Callable[[dict], None]) -> list[dict]:
    """Run the tasks as Ray tasks (one CPU each) on the cluster at ``address``, or on a new local Ray
    instance started for the sweep (``address`` None: ``ray.init(address="local")``, ``workers``
    CPUs).  The cluster's nodes need saar-mj installed (same version) in the Python that runs their
    workers."""
    ray = _import_ray()
    if address is not None:
        _probe(address)
    started_here = not ray.is_initialized()  # else: use the caller's connection as it is
    if started_here:
        try:
            if address is None:  # a fresh local instance, even where a cluster runs on this machine
                ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except Exception as exc:  # ConnectionError, ValueError, ...
            where = f"--ray {address}" if address else "--ray"
            raise InputError(f"{where}: cannot start or reach a Ray cluster: {exc}") from None
    rows: list[dict] = []
    try:
        remote = ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": WORKER_ENV})(execute)
        pending = {remote.remote(t): t for t in tasks}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        row = ray.get(ref)
                    except Exception as exc:  # RayTaskError, WorkerCrashedError, ...
                        row = error_row(task, f"ray task failed: {type(exc).__name__}: {exc}"[:2000])
                    rows.append(row)
                    on_row(row)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise _Interrupted(rows) from None
    finally:
        if started_here:
            ray.shutdown()
    return rows


# --------------------------------------------------------------------------------------------
# Outputs


def columns(rows: list[dict]) -> list[str]:
    """CSV column order: run, seed, perturbation values and kappa, then the summary fields."""
    first = ["run", "seed", "kappa", "attack_amp_scale", "attack_rate_scale", "attack_rate_offset", *GAINS,
             "x0_shift_max", "x0_min_separation", "x0_redraws"]
    dx = [k for k in (rows[0] if rows else {}) if k.startswith("dx0_")]
    return first + dx + list(SUMMARY_COLUMNS) + list(EXTRA_COLUMNS)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # shortest round-trip text (nan, inf included)
    return str(value)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_csv(path: Path, rows: list[dict]) -> None:
    """``runs.csv``: one row per run, sorted by run index, written atomically."""
    rows = sorted(rows, key=lambda r: r["run"])
    cols = columns(rows)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([_cell(r.get(c)) for c in cols])

    _atomic_write(path, write)


def _finite(values: Iterable[Any]) -> np.ndarray:
    arr = np.array([v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)], dtype=float)
    return arr[np.isfinite(arr)]


def aggregate(rows: list[dict], d_s: float, runs_planned: int, ec_tail_bound: float | None = None) -> dict:
    """Counts and statistics over the rows (see ``saar-mj sweep --help``)."""
    status = [r["status"] for r in rows]
    completed = [r for r in rows if r["status"] == "completed"]
    # the tail of a run that did not complete is not a trusted tail of the scene: over every run it
    # counts as unbounded (+inf, so a percentile is null once that share of runs did not complete);
    # the same statistics over completed runs alone are given beside
    tail = _finite(r["ec_norm_tail_max"] for r in completed)
    tail_all = np.concatenate([tail, np.full(len(rows) - len(completed), np.inf)])
    dmin = _finite(r["min_pair_distance"] for r in rows)
    dbody = _finite(r["min_pair_distance_body"] for r in rows)
    kappa = _finite(r["kappa"] for r in rows)

    def stat(arr, fn):
        return float(fn(arr)) if arr.size else None

    def stats(arr):  # percentiles are values of actual runs (the empirical distribution's quantiles)
        return {"max": stat(arr, np.max), **{f"p{q}": stat(arr, lambda a: np.percentile(a, q, method="inverted_cdf"))
                                             for q in (50, 90, 95, 99)}, "min": stat(arr, np.min)}

    def runs_with(key):
        return sum(1 for r in rows if (r.get(key) or 0) > 0)

    agg: dict[str, Any] = {
        "runs": len(rows), "runs_planned": runs_planned,
        "completed": status.count("completed"), "inaccurate": status.count("inaccurate"),
        "non_finite": status.count("non-finite"), "errors": status.count("error"),
        "interrupted": status.count("interrupted"), "physics_fault": status.count("physics-fault"),
        "runs_with_contacts": sum(1 for r in rows if (r["contacts_pairs"] or 0) > 0),
        "runs_with_floor_contacts": sum(1 for r in rows if (r["contacts_floor"] or 0) > 0),
        "runs_below_d_s": sum(1 for r in rows if r["min_pair_distance"] is not None and r["min_pair_distance"] < d_s),
        "runs_below_d_s_body": sum(1 for r in rows if r["min_pair_distance_body"] is not None
                                   and r["min_pair_distance_body"] < d_s),
        "runs_with_qp_infeasible": sum(1 for r in rows if (r["qp_infeasible"] or 0) > 0),
        "runs_with_steps_at_min": runs_with("steps_at_min"),
        "runs_with_qp_switch_steps": runs_with("qp_switch_steps"),
        "runs_with_newton_misses": runs_with("newton_misses"),
        "runs_with_newton_unresolved": runs_with("newton_unresolved"),
        "runs_with_speed_bound_violations": runs_with("speed_bound_violations"),
        "rejected_steps_total": sum(int(r.get("rejected_steps") or 0) for r in rows),
        "d_s": d_s,
        "ec_norm_tail_max": {**stats(tail_all), "runs_not_completed": len(rows) - len(completed)},
        "ec_norm_tail_max_completed": stats(tail),
        "min_pair_distance_min": stat(dmin, np.min),
        "min_pair_distance_body_min": stat(dbody, np.min),
        "max_tracking_error_max": stat(_finite(r["max_tracking_error"] for r in rows), np.max),
        "runs_with_body_filter_backup": sum(1 for r in rows if (r.get("body_filter_backup_steps") or 0) > 0),
        "max_accel_error_max": stat(_finite(r.get("max_accel_error") for r in rows), np.max),
        "kappa_range": [stat(kappa, np.min), stat(kappa, np.max)],
    }
    if ec_tail_bound is not None:
        agg["ec_tail_bound"] = ec_tail_bound
        agg["completed_over_ec_tail_bound"] = sum(1 for r in completed if not r["ec_norm_tail_max"] <= ec_tail_bound)
        agg["runs_over_ec_tail_bound"] = len(rows) - sum(1 for r in completed if r["ec_norm_tail_max"] <= ec_tail_bound)
    failed = [{"run": r["run"], "seed": r["seed"], "status": r["status"], "error": r["error"]}
              for r in sorted(rows, key=lambda r: r["run"]) if r["status"] != "completed"]
    agg["not_completed"] = failed[:20]
    return agg


def write_json(path: Path, payload: dict) -> None:
    from .record.outputs import _jsonable

    def write(tmp: Path) -> None:
        with open(tmp, "w") as fh:
            json.dump(_jsonable(payload), fh, indent=2)
            fh.write("\n")

    _atomic_write(path, write)


def plot(path: Path, rows: list[dict], d_s: float, d_s_reference: float | None, title: str) -> bool:
    """``sweep.png``: the tail bound of ||e_c|| and the minimum distance against kappa.  Returns False
    (with a message on stderr) when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("saar-mj sweep: sweep.png skipped: matplotlib is not installed "
              "(pip install 'saar-mj[figures]')", file=sys.stderr)
        return False

    def col(key, subset):
        return np.array([np.nan if r[key] is None else float(r[key]) for r in subset], dtype=float)

    ok = [r for r in rows if r["status"] == "completed"]
    bad = [r for r in rows if r["status"] != "completed"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True, constrained_layout=True)
    ax1.scatter(col("kappa", ok), col("ec_norm_tail_max", ok), s=14, color="tab:blue",
                label=f"completed ({len(ok)})")
    for k, kap in enumerate(col("kappa", bad)):  # a stopped run has no tail: mark its kappa
        ax1.axvline(kap, color="tab:red", lw=0.8, ls=":",
                    label=f"not completed ({len(bad)})" if k == 0 else None)
    tail = col("ec_norm_tail_max", ok)
    if np.isfinite(tail).any() and np.nanmax(tail) > 20 * max(np.nanmin(tail), 1e-12):
        ax1.set_yscale("log")
    ax1.set_ylabel("tail max of ||e_c|| (m)")
    ax1.set_title(title, fontsize=10)
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)

    contact = np.array([(r["contacts_pairs"] or 0) > 0 for r in rows], dtype=bool)
    done = np.array([r["status"] == "completed" for r in rows], dtype=bool)
    kap = col("kappa", rows)
    dref = col("min_pair_distance", rows)
    ax2.scatter(kap[~contact & done], dref[~contact & done], s=14, color="tab:blue", label="reference")
    if contact.any():
        ax2.scatter(kap[contact], dref[contact], s=22, color="tab:red",
                    label=f"reference, run with pair contacts ({int(contact.sum())})")
    body = col("min_pair_distance_body", rows)
    if np.isfinite(body).any():
        ax2.scatter(kap[done], body[done], s=14, marker="+", color="tab:green", label="bodies (MuJoCo)")
    if (~done).any() and np.isfinite(dref[~done]).any():
        ax2.scatter(kap[~done], dref[~done], s=24, marker="x", color="tab:red",
                    label="reference, up to the stop (not completed)")
    ax2.axhline(d_s, color="k", lw=1, label=f"d_s = {d_s:g} m")
    if d_s_reference is not None and d_s_reference != d_s:
        ax2.axhline(d_s_reference, color="k", lw=1, ls="--", label=f"d_s + margin = {d_s_reference:g} m")
    ax2.set_xlabel("attack growth rate kappa = max rate (1/s)")
    ax2.set_ylabel("min pair distance (m)")
    ax2.legend(loc="best", fontsize=8)
    ax2.grid(alpha=0.3)

    def save(tmp: Path) -> None:
        fig.savefig(tmp, dpi=120, format="png")

    try:
        _atomic_write(path, save)
    finally:
        plt.close(fig)
    return True


# --------------------------------------------------------------------------------------------
# The sweep


@dataclass
class SweepResult:
    spec: SweepSpec
    rows: list[dict]
    aggregate: dict
    out_dir: Path
    interrupted: bool = False

    @property
    def exit_status(self) -> int:
        if self.interrupted:
            return EXIT_INTERRUPTED
        return EXIT_OK if all(r["status"] == "completed" for r in self.rows) else EXIT_FAILED_RUNS


def provenance() -> dict[str, Any]:
    """Package version, start time and (in a git checkout) the commit and whether tracked files
    differ from it: the code that the workers of this sweep imported."""
    import subprocess
    from datetime import datetime, timezone

    from . import __version__

    info: dict[str, Any] = {"saar_mj_version": __version__,
                            "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode == 0:
            info["git_commit"] = head.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)
            info["git_dirty"] = bool(dirty.stdout.strip()) if dirty.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def default_out_dir(spec: SweepSpec) -> Path:
    tag = spec.controller
    if spec.controller == "saar":
        tag += "-nocbf" if spec.no_cbf else ""
        tag += "-fixedobs" if spec.observer == "fixed" else ""
        tag += "-nocomp" if spec.no_compensation else ""
    tag += "-nobodyfilter" if spec.body_filter is False else ""
    return Path("runs") / f"sweep-{spec.name}-{tag}-{spec.body}"


def run_sweep(spec: SweepSpec, out_dir: str | Path | None = None, workers: int | None = None,
              ray: bool = False, ray_address: str | None = None, progress: bool = True) -> SweepResult:
    """Run a sweep and write runs.csv, sweep.json and sweep.png into ``out_dir``."""
    from .record.outputs import check_output_dir

    out_dir = check_output_dir(Path(out_dir) if out_dir is not None else default_out_dir(spec))
    if workers is not None and workers < 1:
        raise InputError(f"--workers: must be at least 1, got {workers}")
    if ray:
        _import_ray()
        if ray_address is not None:
            _probe(ray_address)
    tasks = build_tasks(spec)
    out_dir.mkdir(parents=True, exist_ok=True)
    d_s = tasks[0].scenario.d_s
    d_s_reference = d_s + tasks[0].scenario.margin_for(spec.body)

    reporter = _Reporter(len(tasks), enabled=progress)
    csv_path = out_dir / "runs.csv"
    done_rows: list[dict] = []
    last_write = time.perf_counter()

    def on_row(row: dict) -> None:
        nonlocal last_write
        done_rows.append(row)
        reporter(row)
        if time.perf_counter() - last_write > 30:  # checkpoint long sweeps
            write_csv(csv_path, done_rows)
            last_write = time.perf_counter()

    origin = provenance()
    t0 = time.perf_counter()
    interrupted = False
    pool_workers = workers or os.cpu_count() or 1
    backend = {"kind": "ray", "address": ray_address} if ray else {"kind": "process-pool", "workers": pool_workers}
    try:
        if ray:
            rows = run_ray(tasks, ray_address, workers, on_row)
        else:
            rows = run_pool(tasks, pool_workers, on_row)
    except _Interrupted as exc:
        rows, interrupted = exc.rows, True
    finally:
        reporter.close()
    wall_s = time.perf_counter() - t0

    agg = aggregate(rows, d_s, spec.runs, spec.ec_tail_bound)
    write_csv(csv_path, rows)
    write_json(out_dir / "sweep.json", {
        "spec": spec.to_json(), "backend": backend, "provenance": origin, "interrupted": interrupted, "wall_s": wall_s,
        "d_s_reference": d_s_reference, "aggregate": agg, "runs_csv": "runs.csv",
        "columns": columns(rows), "not_reproducible_columns": list(NOT_REPRODUCIBLE)})
    options = spec.options()
    title = (f"sweep {spec.name}: {len(rows)} runs, {options.controller}"
             f"{' no CBF' if spec.no_cbf else ''}, body {spec.body}")
    plot(out_dir / "sweep.png", rows, d_s, d_s_reference if options.cbf and spec.body != "none" else None, title)
    return SweepResult(spec, rows, agg, out_dir, interrupted)


# --------------------------------------------------------------------------------------------
# Command line


def _int_arg(minimum: int, rule: str) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``minimum`` (``rule`` says so in the message)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{rule}, got {text!r}")
        return value

    return parse


_positive_int = _int_arg(1, "must be at least 1")
_nonneg_int = _int_arg(0, "must be non-negative")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


_RAY_LOCAL = "local"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p = subparsers.add_parser(
        "sweep", help="Monte Carlo sweep of perturbed scenes (local process pool or Ray)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run a Monte Carlo sweep described by SPEC (TOML: [sweep] scene, runs, seed, body, duration;\n"
            "[controller] the run flags; [perturb] x0_jitter (m), attack_amp_scale, attack_rate_scale,\n"
            "attack_rate_offset, q, alpha, c, delta as [low, high]; see scenes/sweep_paper.toml).\n"
            "Writes DIR/runs.csv (one row per run: index, seed, perturbation, kappa = max attack rate,\n"
            "summary fields), DIR/sweep.json (spec and aggregate) and DIR/sweep.png, and prints the\n"
            "aggregate.  Every run has its own seed from the sweep seed (numpy SeedSequence), so rows\n"
            "do not depend on --workers or on the back end."),
        epilog=("exit status: 0 every run completed; 2 bad SPEC or option; 3 some run non-finite, inaccurate\n"
                "or failed "
                "(rows written); 130 interrupted (rows done so far written)."))
    p.add_argument("spec", type=Path, help="sweep spec file (TOML), e.g. scenes/sweep_paper.toml")
    p.add_argument("--runs", type=_positive_int, default=None, help="number of runs (default: the SPEC's sweep.runs)")
    p.add_argument("--seed", type=_nonneg_int, default=None, help="sweep seed (default: the SPEC's sweep.seed)")
    p.add_argument("--duration", type=_positive_float, default=None,
                   help="simulated seconds per run (default: the SPEC's, else the scene's)")
    p.add_argument("--no-cbf", action="store_true", help="turn the CBF safety filter off (overrides the SPEC)")
    p.add_argument("--body-filter", choices=("on", "off"), default=None,
                   help="the body certificate on the bodies (overrides the SPEC's sweep.body_filter and the scene's)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default runs/sweep-<name>-<controller>-<body>)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="local worker processes (default: os.cpu_count()); with --ray and no ADDRESS, the CPUs "
                        "of the local Ray instance")
    p.add_argument("--ray", nargs="?", const=_RAY_LOCAL, default=None, metavar="ADDRESS",
                   help="run on Ray (pip install 'saar-mj[ray]'): without ADDRESS a new local Ray instance "
                        "for the sweep (--workers CPUs), else the cluster at ADDRESS (HOST:PORT of a head node "
                        "started with `ray start --head`, or 'auto' for the one running here); its nodes need "
                        "saar-mj installed")
    p.add_argument("--quiet", action="store_true", help="no progress display and no aggregate print")
    return p


def cmd_sweep(args) -> int:
    """``saar-mj sweep``: returns the exit status (SaarError propagates to the CLI's handler)."""
    spec = load_spec(args.spec)
    changes: dict[str, Any] = {}
    if args.runs is not None:
        changes["runs"] = args.runs
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.duration is not None:
        changes["duration"] = args.duration
    if args.no_cbf:
        if spec.controller == "standard":
            raise InputError("--no-cbf: the SPEC's standard controller has no CBF")
        changes["no_cbf"] = True
    if args.body_filter is not None:
        changes["body_filter"] = args.body_filter == "on"
    spec = spec.with_(**changes)
    address = None if args.ray in (None, _RAY_LOCAL) else args.ray
    result = run_sweep(spec, out_dir=args.out, workers=args.workers, ray=args.ray is not None,
                       ray_address=address, progress=not args.quiet)
    if not args.quiet:
        print(json.dumps(result.aggregate, indent=1))
        print(f"wrote {result.out_dir}/runs.csv, sweep.json and sweep.png")
    if result.interrupted:
        print(f"saar-mj sweep: interrupted after {len(result.rows)} of {spec.runs} runs", file=sys.stderr)
    elif result.exit_status:
        bad = [r["run"] for r in result.rows if r["status"] != "completed"]
        print(f"saar-mj sweep: {len(bad)} run(s) did not complete: {bad[:20]} (see the status and error columns "
              f"of runs.csv)", file=sys.stderr)
    return result.exit_status


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry ``python -m saar_mj.sweep SPEC ...`` (the same as ``saar-mj sweep``)."""
    parser = argparse.ArgumentParser(prog="saar-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    try:
        return cmd_sweep(args)
    except SaarError as err:
        print(f"saar-mj: error: {err}", file=sys.stderr)
        return err.exit_status


if __name__ == "__main__":
    sys.exit(main())
