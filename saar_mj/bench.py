"""``saar-mj bench``: wall time, real-time factor and convergence of the reference layer.

Convergence is shown, not assumed: the paper scene is integrated with the scene's settings and
again with rtol, atol and max_step tightened tenfold, and with the other implicit solvers; the
tail bound of ||e_c||, the minimum pair distance and max_t ||x - x_tight|| are printed.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .design import design
from .metrics import containment_error, ec_norm, pair_distances, tail_max
from .runner import resolve_scene, run_scene
from .saar.kernel import build_reference
from .saar.reference import ControllerOptions, integrate


def _reference_case(sc, dz, **settings):
    s = sc.with_(integration=replace(sc.integration, **settings))
    t0 = time.perf_counter()
    ref = integrate(build_reference(s, dz, ControllerOptions()), s.duration, 1.0 / s.integration.output_rate)
    wall = time.perf_counter() - t0
    ec = ec_norm(containment_error(ref.x, ref.leaders, dz.W))
    return ref, wall, tail_max(ec, ref.t), float(pair_distances(ref.x).min())


def convergence_table(sc) -> list[dict]:
    """The scene's integrator against tightened and alternative ones (reference layer, SAAR)."""
    dz = design(sc)
    ig = sc.integration
    cases = {
        f"{ig.method} rtol {ig.rtol:g} (scene)": {},
        f"{ig.method} rtol {ig.rtol / 10:g} (tight)": dict(rtol=ig.rtol / 10, atol=ig.atol / 10,
                                                          max_step=ig.max_step / 10),
    }
    for other in ("Radau", "BDF", "LSODA"):
        if other != ig.method:
            cases[f"{other} rtol {ig.rtol:g}"] = dict(method=other)
    rows, runs = [], {}
    for name, settings in cases.items():
        runs[name] = _reference_case(sc, dz, **settings)
    tight = runs[list(cases)[1]][0]
    for name, (ref, wall, tail, dmin) in runs.items():
        n = min(len(ref.t), len(tight.t))
        rows.append(dict(case=name, status=ref.status, wall_s=wall, real_time_factor=float(ref.t[-1]) / wall,
                         ec_tail_max=tail, min_pair_distance=dmin, rhs_evaluations=ref.n_rhs,
                         max_dx_vs_tight=float(np.linalg.norm(ref.x[:n] - tight.x[:n], axis=-1).max())))
    return rows


def run_bench(scene=None, bodies=("none", "pointmass", "quadrotor"), duration: float | None = None) -> None:
    sc = resolve_scene(scene)
    if duration is not None:
        sc = sc.with_(duration=duration)
    print(f"# saar-mj bench: scene {sc.name}, {sc.duration:g} s simulated, SAAR controller")
    print("\n## Reference-layer convergence (tightened tenfold and other implicit solvers)")
    print(f"{'case':<28} {'wall s':>7} {'RTF':>6} {'tail max |e_c|':>15} {'min d_ij m':>11} {'max|x-x_tight| m':>17}")
    for r in convergence_table(sc):
        print(f"{r['case']:<28} {r['wall_s']:7.2f} {r['real_time_factor']:6.2f} {r['ec_tail_max']:15.6f} "
              f"{r['min_pair_distance']:11.6f} {r['max_dx_vs_tight']:17.3g}")
    print("\n## Whole run per body type")
    print(f"{'body':<10} {'wall s':>7} {'RTF':>6} {'physics s':>9} {'contacts':>8} {'min body d m':>12} "
          f"{'max track err m':>15}")
    for body in bodies:
        r = run_scene(sc, ControllerOptions(), body=body, progress=False)
        s = r.summary
        phys = s.get("physics_wall_s")
        print(f"{body:<10} {s['wall_s']:7.2f} {s['real_time_factor']:6.2f} "
              f"{'-' if phys is None else format(phys, '9.2f'):>9} "
              f"{'-' if s['contacts_pairs'] is None else s['contacts_pairs']:>8} "
              f"{'-' if s['min_pair_distance_body'] is None else format(s['min_pair_distance_body'], '.4f'):>12} "
              f"{'-' if s['max_tracking_error'] is None else format(s['max_tracking_error'], '.4f'):>15}")
