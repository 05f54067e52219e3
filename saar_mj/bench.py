"""``saar-mj bench``: speed, memory and accuracy, each case in a separate process.

For every case the benchmark prints the wall time and real-time factor of the whole loop (after a
warm-up that loads the compiled kernel), the peak resident memory of its process (``ru_maxrss``,
C allocations included) and an accuracy check against the same case integrated with rtol, atol
and max_step (or, for the fixed-grid methods, step and step_tol) tightened tenfold: the tail bound
of ||e_c|| must agree within 2 % and the minimum pair distance within 1 mm; max_t ||x - x_tight||
is printed.  It also times the safety filter
alone on single integrators and prints the reference layer's convergence table.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .design import design
from .metrics import containment_error, ec_norm, min_pair_distance, tail_max
from .runner import resolve_scene, run_scene
from .saar.kernel import build_reference
from .saar.reference import ControllerOptions, integrate
from .scenario import FIXED_STEP_METHODS

from .cli import DEFAULT_CASES  # noqa: E402  (one list of cases for the CLI and this module)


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
    the neighbourhood filter, the joint QP (both: the joint QP over the neighbour list)."""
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
    t0 = time.perf_counter()
    result = run_scene(sc, body="none", progress=False)
    wall = time.perf_counter() - t0
    s, traj = result.summary, result.trajectory
    return {"case": case, "N": sc.N, "scheme": sc.safety.scheme, "status": s["status"], "simulated_s": s["simulated_s"],
            "wall_s": wall, "real_time_factor": s["simulated_s"] / wall, "min_d": s["min_pair_distance"],
            "d_s": sc.d_s, "qp_infeasible": s["qp_infeasible"],
            "infeasible_max": int(np.max(traj["qp_infeasible_samples"])), "ec_tail": s["ec_norm_tail_max"]}


def run_case(case: str, duration: float | None = None) -> dict:
    """Run one benchmark case in this process and return its figures."""
    if case.startswith("scheme:"):
        return run_scheme_case(case[len("scheme:"):])
    sc = _scene_for(case, duration)
    body = "none" if case == "reference" else ("quadrotor" if case.startswith("quadrotor") else "pointmass")
    run_scene(sc, body=body, duration=0.05, progress=False)  # warm-up: load the compiled kernel
    t0 = time.perf_counter()
    result = run_scene(sc, body=body, progress=False)
    run_wall = time.perf_counter() - t0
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


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def run_bench(scene=None, cases=DEFAULT_CASES, duration: float | None = None, convergence: bool = True,
              schemes: bool = True) -> None:
    sc = resolve_scene(scene)
    print(f"# saar-mj bench (SAAR controller; {sc.duration if duration is None else duration:g} s simulated "
          f"unless noted)", flush=True)
    if convergence:
        print("\n## Reference-layer convergence, paper scene (tightened tenfold, other implicit solvers)")
        print(f"{'case':<28} {'wall s':>7} {'RTF':>6} {'tail max |e_c|':>15} {'min d_ij m':>11} "
              f"{'max|x-x_tight| m':>17}")
        for r in convergence_table(sc if duration is None else sc.with_(duration=duration)):
            print(f"{r['case']:<28} {r['wall_s']:7.2f} {r['real_time_factor']:6.2f} {r['ec_tail_max']:15.6f} "
                  f"{r['min_pair_distance']:11.6f} {r['max_dx_vs_tight']:17.3g}", flush=True)
    print("\n## Whole loop per case (separate process each; accuracy against the integrator's tolerances / 10)")
    print(f"{'case':<17} {'N':>4} {'sim s':>6} {'wall s':>7} {'RTF':>7} {'phys s':>7} {'extra s':>8} {'peak MB':>8} "
          f"{'tail |e_c|':>10} {'tight':>8} {'min d m':>8} {'tight':>8} {'max dx m':>9} {'ok':>3}")
    for case in cases:
        cmd = [sys.executable, "-m", "saar_mj.bench", case] + ([] if duration is None else [str(duration)])
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{case:<17} failed: {proc.stderr.strip().splitlines()[-1] if proc.stderr else proc.returncode}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        extra = r.get("rerun_s", r.get("video_s"))
        print(f"{case:<17} {r['N']:>4} {r['simulated_s']:6.2f} {r['wall_s']:7.2f} {r['real_time_factor']:7.2f} "
              f"{_fmt(r['physics_wall_s'], '7.2f'):>7} {_fmt(extra, '8.2f'):>8} {r['peak_rss_mb']:8.0f} "
              f"{r['ec_tail']:10.4f} {r['ec_tail_tight']:8.4f} {r['min_d']:8.4f} {r['min_d_tight']:8.4f} "
              f"{r['max_dx_tight']:9.2g} {'yes' if r['converged'] else 'NO':>3}", flush=True)
        if r["status"] != "completed" or r["tight_status"] != "completed":
            print(f"{'':<17} stopped early: run {r['status']}, tightened run {r['tight_status']}")
        if "rerun_s" in r:
            print(f"{'':<17} recording overhead {100 * r['rerun_s'] / r['run_wall_s']:.1f} % of the run's wall time")
    print("\n## Safety filter alone: single integrators, d_s = 0.3 m, delta = 5 (median per call, same states)")
    print(f"{'N':>4} {'pairs':>6} {'scheme':>10} {'active':>6} {'infeas':>6} {'compiled us':>12} {'numpy us':>10} "
          f"{'max|u-u_osqp|':>14} {'joint/seq':>9}")
    for r in filter_table():
        for scheme in ("sequential", "joint"):
            f = r[scheme]
            print(f"{r['N']:>4} {r['pairs']:>6} {scheme:>10} {f['active']:>6} {f['infeasible']:>6} "
                  f"{f['compiled_us']:12.1f} {f['numpy_us']:10.1f} {f['max_du_osqp']:14.2g} "
                  f"{(format(r['ratio'], '9.2f') if scheme == 'joint' else ''):>9}", flush=True)
    if schemes:
        print("\n## CBF schemes on generated scenes at 2.2 d_s (reference layer alone, separate process each, "
              "after a warm-up; +nb: neighbourhood, +joint: the joint QP)")
        print(f"{'case':<16} {'N':>4} {'scheme':>20} {'sim s':>6} {'wall s':>7} {'RTF':>6} {'min d m':>8} {'d_s':>5} "
              f"{'infeasible samples':>18} {'max at once':>11} {'status':>10}")
        for case in SCHEME_CASES:
            proc = subprocess.run([sys.executable, "-m", "saar_mj.bench", "scheme:" + case], capture_output=True,
                                  text=True)
            if proc.returncode != 0:
                print(f"{case:<16} failed: {proc.stderr.strip().splitlines()[-1] if proc.stderr else proc.returncode}")
                continue
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            print(f"{case:<16} {r['N']:>4} {r['scheme']:>20} {r['simulated_s']:6.2f} {r['wall_s']:7.2f} "
                  f"{r['real_time_factor']:6.2f} {r['min_d']:8.4f} {r['d_s']:5.2f} {r['qp_infeasible']:>18} "
                  f"{r['infeasible_max']:>11} {r['status']:>10}", flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m saar_mj.bench", description="run one benchmark case")
    p.add_argument("case")
    p.add_argument("duration", nargs="?", type=float, default=None)
    a = p.parse_args()
    print(json.dumps(run_case(a.case, a.duration)))
