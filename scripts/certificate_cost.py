"""The body certificate's cost on the paper scene (20 s), in one process after a warm-up: run_scene with the
certificate on and off, alternated, REPEATS times each (default 3), medians of the wall time of run_scene and
of the physics loop, their ratios on / off, and what the certificate adds per control period (physics loop on
less off) beside the time of the compiled control period that runs it (tracking law and actuator commands
included).  Usage: python scripts/certificate_cost.py [REPEATS]"""
import statistics
import sys
import time

from saar_mj.runner import resolve_scene, run_scene

repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 3
sc = resolve_scene(None)
periods = round(sc.duration / sc.physics.control_period)
for body in ("pointmass", "quadrotor"):
    run_scene(sc.with_(duration=1.0), body=body, body_filter=True, progress=False)  # warm-up: loads the kernels
    run_scene(sc.with_(duration=1.0), body=body, body_filter=False, progress=False)
    walls = {True: [], False: []}
    phys = {True: [], False: []}
    step = []
    for _ in range(repeats):
        for on in (True, False):
            t0 = time.perf_counter()
            r = run_scene(sc, body=body, body_filter=on, progress=False)
            walls[on].append(time.perf_counter() - t0)
            phys[on].append(r.summary["physics_wall_s"])
            if on:
                step.append(r.summary["body_filter_wall_s"])
    w = {on: statistics.median(walls[on]) for on in walls}
    p = {on: statistics.median(phys[on]) for on in phys}
    print(f"{body}: run_scene wall on {w[True]:.2f} s / off {w[False]:.2f} s = {w[True] / w[False]:.3f}; "
          f"physics loop on {p[True]:.2f} / off {p[False]:.2f} s = {p[True] / p[False]:.3f}, "
          f"+{(p[True] - p[False]) / periods * 1e6:.1f} us per period; compiled period with the certificate "
          f"{statistics.median(step) / periods * 1e6:.1f} us (medians of {repeats}; "
          f"ratios of the single runs {', '.join(f'{a / b:.3f}' for a, b in zip(walls[True], walls[False]))})",
          flush=True)
