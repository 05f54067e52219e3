"""``saar-mj bench``: speed, memory and accuracy, each case in a separate process.

For every case the benchmark prints the wall time and real-time factor of the whole loop (after a
warm-up that loads the compiled kernel), the peak resident memory of its process (``ru_maxrss``,
C allocations included) and an accuracy check against the same case integrated with rtol, atol
and max_step (or, for the fixed-grid methods, step and step_tol) tightened tenfold: the tail bound
of ||e_c|| must agree within 2 % and the minimum pair distance within 1 mm; max_t ||x - x_tight||
is printed.  It also sizes and times the rerun recording at N = 4, 30 and 100
(``RERUN_CASES``), times the safety filter alone on single integrators and prints the reference
layer's convergence table.

For the cases with bodies it prints the body certificate's cost per control step: the wall time it
adds (:func:`certificate_cost_us`: the case's compiled control periods less those of the same scene
run again without it, in the same process) against MuJoCo's step in the same run, as
``scripts/certificate_cost.py`` measures it; and for the paper scene's ``pointmass``/``quadrotor``
cases against their ``+off`` twins (body certificate off) the ratio of their in-process wall times
and of whole ``saar-mj run`` processes.

In-process runs write their outputs, as ``saar-mj run`` does.  The whole-process table times
``saar-mj`` commands from outside: warm (the install's kernel cache folder), cold (an empty one:
no compiled code at all, so the run builds its code ahead of time first) and with a new folder
that holds the modules built ahead of time only (no numba cache); the start-up table below it
times each phase a fresh run process goes through before its run (``bench_startup.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import compiled
from .design import design
from .metrics import containment_error, ec_norm, min_pair_distance, tail_max
from .runner import resolve_scene, run_scene
from .saar.compiled_reference import build_reference
from .saar.reference import ControllerOptions, integrate
from .bench_cases import DEFAULT_CASES, check_cases
from .scenario import FIXED_STEP_METHODS


# ------------------------------------------------------------------------------------------------
# one case, run inside its own process


# Simulated seconds of the scaled cases: each runs past the attack onset at 3 s.
SCALED_DURATION = {10: 20.0, 30: 10.0, 100: 5.0}
# The neighbourhood scheme of the "+nb" cases: follower speeds reach about 90 m/s under the input
# bound, so the speed bound is 100 m/s and the lists are refreshed every 4 ms (radius d_s + 0.8 m).
NEIGHBOURHOOD = dict(scheme="neighbourhood", speed_bound=100.0, refresh_period=0.004)
# Target spacing of the scaled scenes, in d_s: at 100 followers the attack onset makes many CBF QPs
# infeasible at once, and with 2.2 d_s the neighbourhood scheme then lets pairs closer than d_s
# (measured: 0.069 m at 2.2 d_s, 0.234 m at 3 d_s, none below d_s at 4 d_s).
SPACING = {100: 4.0}


def _scene_for(case: str, duration: float | None):
    """``N<k>[@<spacing>][+nb][+joint]``: k generated followers (targets ``spacing`` d_s apart),
    the neighbourhood filter, the joint QP (both: the joint QP over the neighbour list); else the paper scene
    (:data:`~saar_mj.bench_cases.CASE`: a ValueError names a case that is none)."""
    check_cases(case)
    if case.startswith("N"):
        from .generate import generate_scene
        from .scenario import parse_scene

        head = case[1:].split("+")[0]
        N = int(head.split("@")[0])
        spacing = float(head.split("@")[1]) if "@" in head else SPACING.get(N)
        options = {} if spacing is None else {"spacing_factor": spacing}
        sc = parse_scene(generate_scene(N, max(4, N // 5), seed=1, **options))
        if "+nb" in case:
            sc = sc.with_(safety=replace(sc.safety, **NEIGHBOURHOOD))
        if "+joint" in case:
            sc = sc.with_(safety=replace(sc.safety, scheme="joint-neighbourhood" if "+nb" in case else "joint"))
        if duration is None:
            duration = SCALED_DURATION.get(N, 5.0)
        # one integration timed: the companion run that checks it is left out (README "Numerics")
        sc = sc.with_(integration=replace(sc.integration, companion=False))
    else:
        sc = resolve_scene(None)
    return sc if duration is None else sc.with_(duration=duration)


def _tight(sc):
    """The same scene with its integrator's tolerances and step limits divided by ten."""
    ig = sc.integration
    if ig.method in FIXED_STEP_METHODS:
        return sc.with_(integration=replace(ig, step=ig.step / 10, step_tol=ig.step_tol / 10))
    return sc.with_(integration=replace(ig, rtol=ig.rtol / 10, atol=ig.atol / 10, max_step=ig.max_step / 10))


def run_scheme_case(case: str) -> dict:
    """One case of the scheme table: the reference layer alone, after a warm-up."""
    sc = _scene_for(case, None)
    run_scene(sc, body="none", duration=0.05, progress=False)
    return _timed_scheme_run(case, sc)


def _timed_scheme_run(case: str, sc) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    result = run_scene(sc, body="none", progress=False)
    wall = time.perf_counter() - t0
    s, traj = result.summary, result.trajectory
    ig = s["integrator"]
    return {"case": case, "N": sc.N, "scheme": sc.safety.scheme, "status": s["status"], "simulated_s": s["simulated_s"],
            "wall_s": wall, "real_time_factor": s["simulated_s"] / wall, "min_d": s["min_pair_distance"],
            "d_s": sc.d_s, "qp_infeasible": s["qp_infeasible"],
            "infeasible_max": int(np.max(traj["qp_infeasible_samples"])), "ec_tail": s["ec_norm_tail_max"],
            "steps": ig.get("steps"), "rejected_steps": ig.get("rejected_steps"),
            "rhs_evaluations": ig.get("rhs_evaluations"), "load_before": load, "load_after": os.getloadavg()[0]}


def run_scheme_alternating(cases: list[str], runs: int = 2) -> list[dict]:
    """Cases of the scheme table in this one process, each warmed up, then the list run ``runs``
    times in turn, so that their wall times compare as ratios under the same load."""
    scenes = {case: _scene_for(case, None) for case in cases}
    for sc in scenes.values():
        run_scene(sc, body="none", duration=0.05, progress=False)
    return [_timed_scheme_run(case, scenes[case]) for _ in range(runs) for case in cases]


def _body_of(case: str) -> str:
    if case == "reference":
        return "none"
    return "quadrotor" if case.startswith("quadrotor") or "+quadrotor" in case else "pointmass"


def mj_step_us(sc, body: str, steps: int = 500) -> float:
    """Wall time of one MuJoCo physics step (mj_step) of the case's scene, bodies hovering apart, us."""
    import mujoco

    from .sim.scene import build_model
    from .sim.tracking import make_tracker

    scene = build_model(sc, body)
    data = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, data)
    make_tracker(scene).reset(data)
    for _ in range(20):
        mujoco.mj_step(scene.model, data)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(scene.model, data)
    return (time.perf_counter() - t0) / steps * 1e6


def certificate_cost_us(on, off) -> dict:
    """The body certificate's cost per control step, us: the wall time it adds (the compiled control periods
    of run ``on`` with it less those of run ``off`` of the same scene without it; the tracking law and the
    actuator commands are in both) and MuJoCo's step in run ``on`` (mj_step1 and mj_step2, every physics
    step of a period), which it is set against; as medians over the periods (``added``, ``step``: a period
    in which another process held the core is left out) and as means (``added_mean``, ``step_mean``: every
    period, waits included)."""
    c_on, c_off, m_on = on.bodies.control_wall_s, off.bodies.control_wall_s, on.bodies.mujoco_wall_s
    return {"added": (np.median(c_on) - np.median(c_off)) * 1e6, "step": float(np.median(m_on)) * 1e6,
            "added_mean": (c_on.mean() - c_off.mean()) * 1e6, "step_mean": float(m_on.mean()) * 1e6}


def _timed(sc, body: str, on: bool):
    t0, c0 = time.perf_counter(), time.process_time()
    run = run_scene(sc, body=body, body_filter=on, progress=False)
    return run, time.perf_counter() - t0, time.process_time() - c0


def alternated(sc, body: str, repeats: int, kernels: dict | None = None) -> dict:
    """Medians over ``repeats`` alternated rounds of run_scene calls in this process (one per kernel of
    ``kernels`` with the body certificate on, then one off), after a warm-up of each: wall and CPU time (the
    process's, every thread), the certificate's cost per control step (:func:`certificate_cost_us`, with
    ``cpu``: the added CPU time per control step, us) and the ratio on / off of each round (``single``), per
    kernel (physics.certificate_threads); without ``kernels`` the scene's own, under the key ""."""
    kernels = kernels or {"": sc.physics.certificate_threads}
    scenes = {k: sc.with_(physics=replace(sc.physics, certificate_threads=t)) for k, t in kernels.items()}
    for k in [*kernels, None]:  # warm-up
        short = (scenes[k] if k is not None else sc).with_(duration=min(1.0, sc.duration))
        run_scene(short, body=body, body_filter=k is not None, progress=False)
    walls, cpus, costs = {k: [] for k in [*kernels, None]}, {k: [] for k in [*kernels, None]}, {k: [] for k in kernels}
    for _ in range(repeats):
        runs = {}
        for k in [*kernels, None]:
            runs[k], wall, cpu = _timed(scenes[k] if k is not None else sc, body, k is not None)
            walls[k].append(wall)
            cpus[k].append(cpu)
        periods = len(runs[None].bodies.control_wall_s)
        for k in kernels:
            cost = certificate_cost_us(runs[k], runs[None])
            cost["cpu"] = (cpus[k][-1] - cpus[None][-1]) / periods * 1e6
            costs[k].append(cost)
    return {k: {"wall": statistics.median(walls[k]), "off": statistics.median(walls[None]),
                "cpu": statistics.median(cpus[k]), "cpu_off": statistics.median(cpus[None]),
                "cost": {q: float(statistics.median(c[q] for c in costs[k])) for q in costs[k][0]},
                "single": [a / b for a, b in zip(walls[k], walls[None])]} for k in kernels}


def _body_figures(result, body: str) -> dict:
    """A body case's certificate figures: with it on, what it adds per control step (the same scene run again
    without it, in this process) against mj_step in the run; mj_step timed alone; its activity."""
    s, sc = result.summary, result.scenario
    if s["body_filter"]:
        cost = certificate_cost_us(result, run_scene(sc, body=body, progress=False, body_filter=False))
    else:
        cost = {"added": None, "step": float(np.median(result.bodies.mujoco_wall_s)) * 1e6}
    from .sim.certificate_threads import certificate_threads

    threads = certificate_threads(sc.physics.certificate_threads, sc.N, body) if s["body_filter"] else None
    return dict(filter_us=cost["added"], mj_step_us=cost["step"], mj_step_alone_us=mj_step_us(sc, body),
                threads=threads, substeps=round(sc.physics.control_period / sc.physics.timestep), body_filter=s["body_filter"],
                contacts_floor=s["contacts_floor"], body_filter_active_s=s["body_filter_active_s"])


def run_case(case: str, duration: float | None = None) -> dict:
    """Run one benchmark case in this process and return its figures ("+closed": SAAR in the
    loop, timed only: its accuracy is the closed-loop study's, scripts/closed_loop_study.py;
    "scheme:CASE": a row of the CBF scheme table; "schemes:CASE,CASE,...": such rows alternating in
    this process, twice)."""
    if case.startswith("scheme:"):
        return run_scheme_case(case[len("scheme:"):])
    if case.startswith("schemes:"):
        return {"rows": run_scheme_alternating(case[len("schemes:"):].split(","))}
    sc = _scene_for(case, duration)
    body = _body_of(case)
    body_filter = None if body == "none" else "+off" not in case
    if case.endswith("+closed"):
        sc = sc.with_(physics=replace(sc.physics, loop="closed"))
    # The same work as `saar-mj run`: summary.json and trajectory.npz are written (uncompressed).
    with tempfile.TemporaryDirectory() as tmp:
        run_scene(sc, body=body, duration=0.05, progress=False, body_filter=body_filter,
                  out_dir=Path(tmp) / "warm-up")  # warm-up: compiled kernels, the writer
        t0 = time.perf_counter()
        result = run_scene(sc, body=body, progress=False, body_filter=body_filter, out_dir=Path(tmp) / "run")
        run_wall = time.perf_counter() - t0
    if case.endswith("+closed"):
        return {"case": case, "body": body, "status": result.summary["status"], "run_wall_s": run_wall,
                "simulated_s": result.summary["simulated_s"]}
    extra = {}
    if case.endswith("+rerun"):
        from .record.rerun_rec import record_rerun

        with tempfile.TemporaryDirectory() as tmp:
            t1 = time.perf_counter()
            record_rerun(result.trajectory, result.summary, rrd_path=Path(tmp) / "run.rrd")
            extra["rerun_s"] = time.perf_counter() - t1
    if case.endswith("+video"):
        from .record.video import render_video

        with tempfile.TemporaryDirectory() as tmp:
            t1 = time.perf_counter()
            info = render_video(result.scenario, result.trajectory, Path(tmp) / "run.mp4", body=body)
            extra["video_s"] = time.perf_counter() - t1
            extra["frames"] = info["frames"]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    s = result.summary
    tight = _tight(result.scenario)
    dz = design(tight)
    ref = integrate(build_reference(tight, dz, result.options, s["d_s_reference"]), tight.duration,
                    1.0 / tight.integration.output_rate)
    n = min(len(ref.t), len(result.trajectory["t"]))
    ec_tight = tail_max(ec_norm(containment_error(ref.x, ref.leaders, dz.W)), ref.t)
    dmin_tight = min_pair_distance(ref.x)
    total = run_wall + sum(v for k, v in extra.items() if k.endswith("_s"))
    if body != "none":
        extra.update(_body_figures(result, body))
    return {
        "case": case, "N": result.scenario.N, "body": body, "status": s["status"], "simulated_s": s["simulated_s"],
        "tight_status": ref.status,
        "run_wall_s": run_wall, "wall_s": total, "real_time_factor": s["simulated_s"] / total,
        "physics_wall_s": s.get("physics_wall_s"), "peak_rss_mb": peak_mb,
        "ec_tail": s["ec_norm_tail_max"], "ec_tail_tight": ec_tight, "min_d": s["min_pair_distance"],
        "min_d_tight": dmin_tight, "contacts_pairs": s["contacts_pairs"],
        "max_dx_tight": float(np.linalg.norm(result.trajectory["x"][:n] - ref.x[:n], axis=-1).max()),
        "converged": bool(s["status"] == ref.status == "completed"
                          and abs(s["ec_norm_tail_max"] - ec_tight) <= 0.02 * ec_tight
                          and abs(s["min_pair_distance"] - dmin_tight) <= 1e-3),
        **extra,
    }


RERUN_CASES = ("pointmass", "N30", "N100+nb")  # the recording's size and time at N = 4, 30, 100


def record_case(case: str, duration: float | None = None) -> dict:
    """Run one case in this process (after a warm-up), record it to an .rrd file and return the
    file's size and the recording's wall time (the run is not timed)."""
    from .record.rerun_rec import record_rerun

    sc = _scene_for(case, duration)
    run_scene(sc, body="pointmass", duration=0.05, progress=False)  # warm-up
    result = run_scene(sc, body="pointmass", progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.rrd"
        t0 = time.perf_counter()
        stats = record_rerun(result.trajectory, result.summary, rrd_path=path)
        wall = time.perf_counter() - t0
        size = path.stat().st_size
    simulated = result.summary["simulated_s"]
    return {"case": case, "N": result.scenario.N, "simulated_s": simulated, "samples": stats["samples"],
            "rerun_s": wall, "rrd_mb": size / 1e6, "mb_per_simulated_s": size / 1e6 / simulated,
            "series_points": stats["series_points"], "series_columns": stats["series_columns"],
            "frames_3d": stats["frames_3d"]}


# ------------------------------------------------------------------------------------------------
# tables


def convergence_table(sc) -> list[dict]:
    """The scene's integrator against tightened and alternative ones (reference layer, SAAR)."""
    dz = design(sc)
    ig = sc.integration
    cases = {f"{ig.method} rtol {ig.rtol:g} (scene)": sc, f"{ig.method} rtol {ig.rtol / 10:g} (tight)": _tight(sc)}
    for other in ("Radau", "BDF", "LSODA"):
        if other != ig.method:
            cases[f"{other} rtol {ig.rtol:g}"] = sc.with_(integration=replace(ig, method=other))
    for method in FIXED_STEP_METHODS:
        for tol in (1e-3, 1e-4):
            cases[f"{method} tol {tol:g}"] = sc.with_(integration=replace(ig, method=method, step=1e-3, step_tol=tol))
    runs = {}
    for name, s in cases.items():
        t0 = time.perf_counter()
        ref = integrate(build_reference(s, dz, ControllerOptions()), s.duration, 1.0 / s.integration.output_rate)
        runs[name] = (ref, time.perf_counter() - t0)
    tight = runs[list(cases)[1]][0]
    rows = []
    for name, (ref, wall) in runs.items():
        n = min(len(ref.t), len(tight.t))
        rows.append(dict(case=name, status=ref.status, wall_s=wall, real_time_factor=float(ref.t[-1]) / wall,
                         ec_tail_max=tail_max(ec_norm(containment_error(ref.x, ref.leaders, dz.W)), ref.t),
                         min_pair_distance=min_pair_distance(ref.x),
                         max_dx_vs_tight=float(np.linalg.norm(ref.x[:n] - tight.x[:n], axis=-1).max())))
    return rows


def filter_table(sizes=(4, 10, 30, 100), repeats: int = 50) -> list[dict]:
    """The public safety filter on single integrators (A_i = 0, B_i = I), timed per call on the
    same states for the sequential and the joint scheme (compiled, each call from a cold start),
    and their agreement with OSQP solving the same QPs."""
    from .saar.barrier import SafetyFilter
    from .saar.kernel import compiled_safety_filter

    rows = []
    for N in sizes:
        rng = np.random.default_rng(N)
        x = rng.uniform(-1.0, 1.0, (N, 3)) * 0.6 * N ** (1 / 3)  # about one follower per 0.2 m^3
        ubar = -2.0 * x + rng.normal(size=(N, 3))  # everyone heads for the centre
        A, B = np.zeros((N, 3, 3)), np.tile(np.eye(3), (N, 1, 1))
        row = dict(N=N, pairs=N * (N - 1) // 2)
        for scheme in ("sequential", "joint"):
            compiled_safety_filter(x, ubar, A, B, 0.3, 5.0, scheme=scheme)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                u, active, infeasible = compiled_safety_filter(x, ubar, A, B, 0.3, 5.0, scheme=scheme)
                times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            u_np, _, _ = SafetyFilter(A, B, 0.3, 5.0, "exact", scheme=scheme)(x, ubar)
            t_np = time.perf_counter() - t0
            u_osqp, _, _ = SafetyFilter(A, B, 0.3, 5.0, "osqp", scheme=scheme)(x, ubar)
            row[scheme] = dict(active=int(active.sum()), infeasible=int(infeasible),
                               compiled_us=float(np.median(times)) * 1e6, numpy_us=t_np * 1e6,
                               max_du_osqp=float(np.abs(u - u_osqp).max()), max_du_numpy=float(np.abs(u - u_np).max()))
        row["ratio"] = row["joint"]["compiled_us"] / row["sequential"]["compiled_us"]
        rows.append(row)
    return rows


SCHEME_CASES = tuple(f"N{N}@2.2{suffix}" for N in (30, 100) for suffix in ("", "+nb", "+joint"))


# ------------------------------------------------------------------------------------------------
# whole processes, timed from outside


# name, arguments of `saar-mj`, the in-process case it is compared with
WHOLE_PROCESS = (("saar-mj --help", ("--help",), None),
                 ("saar-mj run", ("run",), "pointmass"),
                 ("saar-mj run --body none", ("run", "--body", "none"), "reference"),
                 ("saar-mj run --body quadrotor", ("run", "--body", "quadrotor"), "quadrotor"))
# modules `saar-mj --help` must not load (it parses arguments only)
HEAVY_MODULES = ("mujoco", "numba", "scipy.linalg", "scipy.integrate", "scipy.optimize", "scipy.signal")


def _saar_mj_command() -> list[str]:
    """The console script beside this interpreter (what a user types), else ``python -m saar_mj``."""
    script = Path(sys.executable).with_name("saar-mj")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "saar_mj"]


def time_process(args, runs: int, cache_dir: Path | None = None, out: Path | None = None,
                 seed: list[Path] = ()) -> list[float]:
    """Wall times of ``runs`` whole ``saar-mj ARGS`` processes (start-up, kernel loading, run and
    outputs); with ``cache_dir`` each run gets a new kernel cache folder of its own under it,
    empty but for copies of the files ``seed``."""
    import shutil

    times = []
    for k in range(runs):
        env = dict(os.environ)
        if cache_dir is not None:
            folder = cache_dir / f"fresh-{k}"
            folder.mkdir(parents=True)
            for path in seed:
                shutil.copy(path, folder / path.name)
            env["NUMBA_CACHE_DIR"] = str(folder)
        cmd = _saar_mj_command() + list(args) + ([] if out is None or args[0] != "run" else
                                                 ["--out", str(out), "--quiet"])
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        times.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return times


def _built_modules() -> list[Path]:
    """The files of the modules built ahead of time for the current sources, with their stamps
    (:mod:`saar_mj.aot`)."""
    from . import aot

    place = compiled.aot_place()
    if place is None:
        return []
    modules = [aot.module_path(place[0], part, place[1]) for part in aot.PARTS]
    return [path for module in modules for path in (module, aot.stamp(module)) if path.is_file()]


def startup_table(body: str, runs: int = 3) -> tuple[dict[str, float], float]:
    """:func:`saar_mj.bench_startup.startup_phases` in ``runs`` fresh processes: the minimum of each phase, and the
    minimum of what the process spent outside them (interpreter start and exit)."""
    best: dict[str, float] = {}
    outside = float("inf")
    for _ in range(runs):
        t0 = time.time()
        proc = subprocess.run([sys.executable, "-m", "saar_mj.bench_startup", body], capture_output=True, text=True)
        wall = time.time() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"start-up phases failed: {proc.stderr.strip()[-500:]}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        for name, value in r["phases"].items():
            best[name] = min(best.get(name, value), value)
        outside = min(outside, wall - sum(r["phases"].values()) - r["setup_s"])
    return best, outside


def floor_time(body: str, runs: int) -> float:
    """The least wall time of ``runs`` floor processes (:func:`saar_mj.bench_startup.floor`) for a
    paper-scene run with bodies ``body``: interpreter, numpy, MuJoCo with bodies, the run's code
    built ahead of time (else numba and the run's kernels loaded from its cache)."""
    sc = resolve_scene(None)
    kernels = compiled.run_kernels(build_reference(sc, design(sc), ControllerOptions()), sc, body)
    cmd = [sys.executable, "-m", "saar_mj.bench_startup", "--floor"] + (["--mujoco"] if body != "none" else []) \
        + [f"{fn.__module__}:{fn.__name__}" for fn in kernels]
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        best = min(best, time.perf_counter() - t0)
        if proc.returncode != 0:
            raise RuntimeError(f"the floor process failed: {proc.stderr.strip()[-500:]}")
    return best


def help_modules() -> list[str]:
    """The heavy modules among those `saar-mj --help` loads."""
    code = ("import sys\nfrom saar_mj.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            f"print('loaded:' + ','.join(m for m in {HEAVY_MODULES!r} if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    line = proc.stdout.strip().splitlines()[-1]
    if proc.returncode != 0 or not line.startswith("loaded:"):
        raise RuntimeError(f"saar-mj --help failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return [m for m in line[len("loaded:"):].split(",") if m]


def whole_process_table(in_process: dict[str, float], warm_runs: int = 5, cold_runs: int = 2):
    """Each command of WHOLE_PROCESS timed as whole processes, warm (the install's kernel cache
    folder), cold (an empty folder each run: no compiled code) and with only the modules built
    ahead of time in a new folder (no numba cache), against the in-process wall time of its case;
    yields one row per command."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, args, case in WHOLE_PROCESS:
            time_process(args, 1, out=tmp / "run")  # the install's cache holds this command's kernels
            warm = time_process(args, warm_runs, out=tmp / "run")
            cold = modules = []
            if case is not None and cold_runs > 0:
                cold = time_process(args, cold_runs, cache_dir=tmp / "cold" / name.replace(" ", "_"), out=tmp / "run")
                modules = time_process(args, cold_runs, cache_dir=tmp / "modules" / name.replace(" ", "_"),
                                       out=tmp / "run", seed=_built_modules())
            inner = in_process.get(case) if case else None
            least = floor_time(_body_of(case), warm_runs) if inner else None
            yield dict(command=name, case=case, warm_min=min(warm), warm_median=statistics.median(warm),
                       cold_min=min(cold) if cold else None, cold_median=statistics.median(cold) if cold else None,
                       modules_min=min(modules) if modules else None,
                       in_process=inner, whole_over_in=min(warm) / inner if inner else None,
                       cold_over_warm=min(cold) / min(warm) if cold else None, floor=least,
                       floor_over_in=(inner + least) / inner if inner else None)


def loop_table(bodies=("pointmass", "quadrotor"), duration: float | None = None) -> list[dict]:
    """Reference loop against SAAR in the loop (paper scene, T = 1 ms), per body: the whole
    ``saar-mj run`` process (cold interpreter, kernels loaded from the cache, outputs written) and
    the run in-process after a warm-up (``run_case``), each in its own process."""
    rows = []
    for body in bodies:
        for loop in ("reference", "closed"):
            with tempfile.TemporaryDirectory() as tmp:
                cmd = [sys.executable, "-m", "saar_mj", "run", "--loop", loop, "--body", body, "--quiet",
                       "--out", str(Path(tmp) / "run")] + ([] if duration is None else ["--duration", str(duration)])
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, capture_output=True, text=True)
                whole = time.perf_counter() - t0
            case = body if loop == "reference" else f"{body}+closed"
            r = _in_process(case, duration)
            r = r if isinstance(r, dict) else {}
            rows.append({"body": body, "loop": loop, "exit": proc.returncode, "whole_s": whole,
                         "in_process_s": r.get("run_wall_s"), "simulated_s": r.get("simulated_s")})
    return rows


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _in_process(case: str, duration: float | None) -> dict | str:
    """One case of the per-case table, in its own process: its figures, or why it failed."""
    return _case_process([case] + ([] if duration is None else [str(duration)]))


def run_bench(scene=None, cases=DEFAULT_CASES, duration: float | None = None, convergence: bool = True,
              whole_process: bool = True, warm_runs: int = 5, cold_runs: int = 2, schemes: bool = True) -> None:
    """Print the benchmark's tables, one section after another (each case in its own process)."""
    sc = resolve_scene(scene)
    print(f"# saar-mj bench (SAAR controller; {sc.duration if duration is None else duration:g} s simulated "
          f"unless noted)", flush=True)
    if convergence:
        print_convergence(sc if duration is None else sc.with_(duration=duration))
    _, results = print_cases(cases, duration)
    print_body_certificate(results, duration)
    print_rerun(duration)
    print_loops(duration)
    if whole_process:
        print_whole_process(duration, warm_runs, cold_runs)
    print_filter()
    if schemes:
        print_schemes()


def _case_process(args: list[str]) -> dict | str:
    """``python -m saar_mj.bench ARGS`` in a fresh process: its figures, or why it failed."""
    proc = subprocess.run([sys.executable, "-m", "saar_mj.bench", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        return proc.stderr.strip().splitlines()[-1] if proc.stderr else str(proc.returncode)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def print_convergence(sc) -> None:
    print("\n## Reference-layer convergence, paper scene (tightened tenfold, other implicit solvers)")
    print(f"{'case':<28} {'wall s':>7} {'RTF':>6} {'tail max |e_c|':>15} {'min d_ij m':>11} "
          f"{'max|x-x_tight| m':>17}")
    for r in convergence_table(sc):
        print(f"{r['case']:<28} {r['wall_s']:7.2f} {r['real_time_factor']:6.2f} {r['ec_tail_max']:15.6f} "
              f"{r['min_pair_distance']:11.6f} {r['max_dx_vs_tight']:17.3g}", flush=True)


def print_cases(cases, duration: float | None) -> tuple[dict[str, float], list[dict]]:
    """The per-case table; returns each case's in-process wall time and its figures."""
    print("\n## Whole loop per case (separate process each; accuracy against the integrator's tolerances / 10)")
    print(f"{'case':<17} {'N':>4} {'sim s':>6} {'wall s':>7} {'RTF':>7} {'phys s':>7} {'extra s':>8} {'peak MB':>8} "
          f"{'tail |e_c|':>10} {'tight':>8} {'min d m':>8} {'tight':>8} {'max dx m':>9} {'ok':>3}")
    in_process, results = {}, []
    for case in cases:
        r = _in_process(case, duration)
        if isinstance(r, str):
            print(f"{case:<17} failed: {r}")
            continue
        in_process[case] = r["run_wall_s"]
        results.append(r)
        extra = r.get("rerun_s", r.get("video_s"))
        print(f"{case:<17} {r['N']:>4} {r['simulated_s']:6.2f} {r['wall_s']:7.2f} {r['real_time_factor']:7.2f} "
              f"{_fmt(r['physics_wall_s'], '7.2f'):>7} {_fmt(extra, '8.2f'):>8} {r['peak_rss_mb']:8.0f} "
              f"{r['ec_tail']:10.4f} {r['ec_tail_tight']:8.4f} {r['min_d']:8.4f} {r['min_d_tight']:8.4f} "
              f"{r['max_dx_tight']:9.2g} {'yes' if r['converged'] else 'NO':>3}", flush=True)
        if r["status"] != "completed" or r["tight_status"] != "completed":
            print(f"{'':<17} stopped early: run {r['status']}, tightened run {r['tight_status']}")
        if "rerun_s" in r:
            print(f"{'':<17} recording overhead {100 * r['rerun_s'] / r['run_wall_s']:.1f} % of the run's wall time")
    return in_process, results


def print_rerun(duration: float | None) -> None:
    print("\n## Rerun recording of a point-mass run (separate process each; the recording alone is timed)")
    print(f"{'case':<17} {'N':>4} {'sim s':>6} {'samples':>8} {'series pts':>10} {'columns':>8} {'record s':>9} "
          f"{'rrd MB':>8} {'MB per sim s':>13}")
    for case in RERUN_CASES:
        r = _case_process(["--record", case] + ([] if duration is None else [str(duration)]))
        if isinstance(r, str):
            print(f"{case:<17} failed: {r}")
            continue
        print(f"{case:<17} {r['N']:>4} {r['simulated_s']:6.2f} {r['samples']:>8} {r['series_points']:>10} "
              f"{r['series_columns']:>8} {r['rerun_s']:9.2f} {r['rrd_mb']:8.2f} {r['mb_per_simulated_s']:13.3f}",
              flush=True)


def print_loops(duration: float | None) -> None:
    print("\n## SAAR in the loop against the reference loop (paper scene, T = 1 ms; whole process `saar-mj run`, "
          "and in-process after a warm-up)")
    print(f"{'body':<10} {'loop':<10} {'sim s':>6} {'whole s':>8} {'ratio':>6} {'in-proc s':>10} {'ratio':>6} "
          f"{'per sim s':>9}")
    base: dict = {}
    for r in loop_table(duration=duration):
        if r["loop"] == "reference":
            base = r
        ratio = r["whole_s"] / base["whole_s"]
        ok = r["in_process_s"] and base["in_process_s"]
        ratio_in = r["in_process_s"] / base["in_process_s"] if ok else None
        # a run that stopped early is compared per simulated second too
        per_sim = (r["in_process_s"] / r["simulated_s"]) / (base["in_process_s"] / base["simulated_s"]) if ok else None
        print(f"{r['body']:<10} {r['loop']:<10} {_fmt(r['simulated_s'], '6.2f')} {r['whole_s']:8.2f} {ratio:6.2f} "
              f"{_fmt(r['in_process_s'], '10.2f')} {_fmt(ratio_in, '6.2f')} {_fmt(per_sim, '9.2f')}"
              + ("" if r["exit"] == 0 else f"  (exit status {r['exit']})"), flush=True)


def print_filter() -> None:
    print("\n## Safety filter alone: single integrators, d_s = 0.3 m, delta = 5 (median per call, same states)")
    print(f"{'N':>4} {'pairs':>6} {'scheme':>10} {'active':>6} {'infeas':>6} {'compiled us':>12} {'numpy us':>10} "
          f"{'max|u-u_osqp|':>14} {'joint/seq':>9}")
    for r in filter_table():
        for scheme in ("sequential", "joint"):
            f = r[scheme]
            print(f"{r['N']:>4} {r['pairs']:>6} {scheme:>10} {f['active']:>6} {f['infeasible']:>6} "
                  f"{f['compiled_us']:12.1f} {f['numpy_us']:10.1f} {f['max_du_osqp']:14.2g} "
                  f"{(format(r['ratio'], '9.2f') if scheme == 'joint' else ''):>9}", flush=True)


def print_schemes() -> None:
    print("\n## CBF schemes on generated scenes at 2.2 d_s (reference layer alone, separate process each, "
          "after a warm-up; +nb: neighbourhood, +joint: the joint QP)")
    print(f"{'case':<16} {'N':>4} {'scheme':>20} {'sim s':>6} {'wall s':>7} {'RTF':>6} {'min d m':>8} {'d_s':>5} "
          f"{'infeasible samples':>18} {'max at once':>11} {'status':>10}")
    for case in SCHEME_CASES:
        r = _case_process(["scheme:" + case])
        if isinstance(r, str):
            print(f"{case:<16} failed: {r}")
            continue
        print(f"{case:<16} {r['N']:>4} {r['scheme']:>20} {r['simulated_s']:6.2f} {r['wall_s']:7.2f} "
              f"{r['real_time_factor']:6.2f} {r['min_d']:8.4f} {r['d_s']:5.2f} {r['qp_infeasible']:>18} "
              f"{r['infeasible_max']:>11} {r['status']:>10}", flush=True)


def print_body_certificate(results: list[dict], duration: float | None = None) -> None:
    """The body certificate's table: its cost per control step beside one MuJoCo step, and the
    paper scene's wall times with it on and off (in-process, and whole ``saar-mj run`` processes)."""
    body_rows = [r for r in results if "filter_us" in r]
    if body_rows:
        print("\n## Body certificate per control step (in-process, after warm-up): the wall time it adds (medians over "
              "the periods: compiled control periods with it less without, the same scene run again without it) "
              "against mj_step in the run (every physics step of the period), and mj_step timed alone on the case's "
              "scene; threads: the certificate's (physics.certificate_threads, 1 the serial kernel)")
        print(f"{'case':<17} {'N':>4} {'filter':>6} {'threads':>7} {'added us':>9} {'mj_step us':>11} {'added/step':>11} "
              f"{'alone us':>9} {'active s':>9} {'contacts':>9}")
        for r in body_rows:
            added = "-" if r["filter_us"] is None else f"{r['filter_us']:.1f}"
            ratio = "-" if r["filter_us"] is None else f"{r['filter_us'] / r['mj_step_us']:.2f}"
            print(f"{r['case']:<17} {r['N']:>4} {'on' if r['body_filter'] else 'off':>6} {r.get('threads') or '-':>7} "
                  f"{added:>9} "
                  f"{r['mj_step_us']:11.1f} {ratio:>11} {r['mj_step_alone_us'] * r['substeps']:9.1f} "
                  f"{r['body_filter_active_s']:9.3f} {r['contacts_pairs']:>4}/{r['contacts_floor']:<4}", flush=True)
        print_paper_on_off({r["case"]: r for r in body_rows}, duration)


def print_paper_on_off(by_case: dict, duration: float | None, repeats: int = 5, processes: int = 3) -> None:
    """The paper scene's wall time with the body certificate against without it, per body whose case and its
    ``+off`` twin are in ``by_case``: whole run_scene calls alternated in one process (:func:`alternated`, the
    median of ``repeats`` rounds and the ratio of each round), and whole ``saar-mj run`` processes alternated
    on / off (medians of ``processes`` each, after one of each); with ``duration``, runs of that many seconds."""
    bodies = [b for b in ("pointmass", "quadrotor") if b in by_case and f"{b}+off" in by_case]
    for body in bodies:
        r = _case_process(["--alternate", str(repeats), body] + ([] if duration is None else [str(duration)]))
        if isinstance(r, str):
            print(f"paper scene, {body}: the alternated runs failed: {r}")
            continue
        print(f"paper scene, {body}: run_scene wall with the body certificate / without = {r['wall'] / r['off']:.3f} "
              f"(in-process, medians of {repeats} alternated runs {r['wall']:.2f} / {r['off']:.2f} s; single pairs "
              f"{', '.join(f'{x:.3f}' for x in r['single'])})", flush=True)
    for body in bodies:
        with tempfile.TemporaryDirectory() as tmp:
            walls = {"on": [], "off": []}
            for k in range(processes + 1):
                for f in walls:
                    args = ("run", "--body", body, "--body-filter", f) + (() if duration is None else
                                                                           ("--duration", str(duration)))
                    t = time_process(args, 1, out=Path(tmp) / "run")[0]
                    if k > 0:  # the first of each warms the disk cache
                        walls[f].append(t)
        on, off = statistics.median(walls["on"]), statistics.median(walls["off"])
        print(f"paper scene, {body}: whole process `saar-mj run --body {body} --body-filter on|off` "
              f"{on:.2f} s / {off:.2f} s = {on / off:.3f} (medians of {processes}, alternated)", flush=True)


def repeat_case(case: str, runs: int) -> dict:
    """The fastest of ``runs`` in-process runs of ``case`` after a warm-up (the scene's duration,
    outputs written, as in :func:`run_case`): the whole-process table's in-process side, a minimum
    over as many runs as its warm side."""
    sc = _scene_for(case, None)
    body = _body_of(case)
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        run_scene(sc, body=body, duration=0.05, progress=False, out_dir=Path(tmp) / "warm-up")
        for _ in range(runs):
            t0 = time.perf_counter()
            run_scene(sc, body=body, progress=False, out_dir=Path(tmp) / "run")
            walls.append(time.perf_counter() - t0)
    return {"case": case, "run_wall_s": min(walls), "runs": runs}


def print_whole_process(duration: float | None, warm_runs: int, cold_runs: int) -> None:
    """The whole-process table: what a user waits for, against the same cases in-process (the
    minimum of as many runs in one process after a warm-up as the warm whole processes)."""
    in_process = {}
    for _, _, case in WHOLE_PROCESS:
        if case:
            r = _case_process(["--repeat", str(warm_runs), case])
            if not isinstance(r, str):
                in_process[case] = r["run_wall_s"]
    if duration is not None:
        print(f"\n(the whole-process runs take the scene's own duration, not --duration {duration:g})")
    print(f"\n## Whole process, timed from outside ({warm_runs} runs warm: the install's kernel cache folder; "
          f"{cold_runs} cold: an empty NUMBA_CACHE_DIR each, no compiled code, the run builds its code ahead of time; "
          f"modules: a new NUMBA_CACHE_DIR holding the modules built ahead of time only, minimum of {cold_runs}; "
          f"paper scene, outputs written; in-process: the minimum of {warm_runs} runs in one process after a warm-up; "
          f"floor: the least of {warm_runs} processes that only import numpy (MuJoCo with bodies) and the run's code "
          f"built ahead of time, and floor/in = (in-process + floor) / in-process, the whole/in no run process can beat)")
    print(f"{'command':<29} {'warm min s':>10} {'median':>7} {'cold min s':>10} {'median':>7} {'modules s':>9} "
          f"{'in-process s':>12} {'whole/in':>8} {'cold/warm':>9} {'floor s':>7} {'floor/in':>8}")
    beyond = {}  # body -> warm whole process minus in-process run
    for r in whole_process_table(in_process, warm_runs, cold_runs):
        print(f"{r['command']:<29} {r['warm_min']:10.2f} {r['warm_median']:7.2f} {_fmt(r['cold_min'], '10.2f'):>10} "
              f"{_fmt(r['cold_median'], '7.2f'):>7} {_fmt(r['modules_min'], '9.2f'):>9} {_fmt(r['in_process'], '12.2f'):>12} "
              f"{_fmt(r['whole_over_in'], '8.2f'):>8} {_fmt(r['cold_over_warm'], '9.2f'):>9} "
              f"{_fmt(r['floor'], '7.2f'):>7} {_fmt(r['floor_over_in'], '8.2f'):>8}", flush=True)
        if r["in_process"]:
            beyond[_body_of(r["case"])] = r["warm_min"] - r["in_process"]
    print_startup_phases(beyond)
    heavy = help_modules()
    print(f"heavy modules `saar-mj --help` loads: {', '.join(heavy) if heavy else 'none'} "
          f"(checked: {', '.join(HEAVY_MODULES)})")


def print_startup_phases(beyond: dict[str, float]) -> None:
    """Where a warm whole process spends its time beyond the in-process run, per body: the start-up
    phases (:func:`startup_table`), their sum, and what the whole-process table's difference leaves
    unexplained (``beyond``: warm whole-process minimum minus in-process run, per body)."""
    bodies = (("none", 7), ("pointmass", 12), ("quadrotor", 12))
    print("\nWhere a warm whole process spends its time beyond the in-process run (fresh processes, minimum of 3 "
          "each; interpreter start and exit measured from outside; writing the outputs is inside both):")
    print(f"{'phase':<64} {'none s':>7} {'pointmass s':>12} {'quadrotor s':>12}")
    tables = {body: startup_table(body) for body, _ in bodies}
    names = list(dict.fromkeys(n for phases, _ in tables.values() for n in phases))
    for name in names:
        print(f"{name:<64} " + " ".join(f"{_fmt(tables[b][0].get(name), '.3f'):>{w}}" for b, w in bodies))
    print(f"{'interpreter start and exit':<64} " + " ".join(f"{tables[b][1]:>{w}.3f}" for b, w in bodies))
    sums = {b: sum(tables[b][0].values()) + tables[b][1] for b, _ in bodies}
    print(f"{'sum':<64} " + " ".join(f"{sums[b]:>{w}.3f}" for b, w in bodies))
    print(f"{'whole minus in-process (the table above)':<64} "
          + " ".join(f"{_fmt(beyond.get(b), '.3f'):>{w}}" for b, w in bodies))
    print(f"{'not in the phases (first calls, run-to-run spread)':<64} "
          + " ".join(f"{_fmt(beyond[b] - sums[b] if b in beyond else None, '.3f'):>{w}}" for b, w in bodies),
          flush=True)

if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m saar_mj.bench", description="run one benchmark case")
    p.add_argument("--record", action="store_true", help="time and size the rerun recording of the case")
    p.add_argument("--repeat", type=int, default=0, metavar="K", help="the fastest of K in-process runs only")
    p.add_argument("--alternate", type=int, default=0, metavar="K",
                   help="the case's body with the certificate on and off, K alternated runs in this process")
    p.add_argument("case")
    p.add_argument("duration", nargs="?", type=float, default=None)
    a = p.parse_args()
    if a.repeat:
        print(json.dumps(repeat_case(a.case, a.repeat)))
    elif a.alternate:
        print(json.dumps(alternated(_scene_for(a.case, a.duration), _body_of(a.case), a.alternate)[""]))
    else:
        print(json.dumps((record_case if a.record else run_case)(a.case, a.duration)))
