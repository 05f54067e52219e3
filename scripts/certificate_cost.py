"""The body certificate's cost on the paper scene (20 s), in one process after a warm-up: the wall time of
run_scene with the certificate on over off (best of two each, alternated), the physics loops' wall times and
the certificate's own time per control period.  Usage: python scripts/certificate_cost.py"""
import time
from saar_mj.runner import resolve_scene, run_scene
sc = resolve_scene(None)
for body in ("pointmass", "quadrotor"):
    run_scene(sc.with_(duration=1.0), body=body, body_filter=True, progress=False)  # warm-up: loads the kernels
    walls = {True: [], False: []}; phys = {True: [], False: []}; filt = []
    for _ in range(2):
        for on in (True, False):
            t0 = time.perf_counter(); r = run_scene(sc, body=body, body_filter=on, progress=False)
            walls[on].append(time.perf_counter() - t0); phys[on].append(r.summary["physics_wall_s"])
            if on: filt.append(r.summary["body_filter_wall_s"])
    print(f"{body}: run_scene wall on {min(walls[True]):.2f} s / off {min(walls[False]):.2f} s = {min(walls[True]) / min(walls[False]):.3f}; "
          f"physics on {min(phys[True]):.2f} / off {min(phys[False]):.2f} s; filter {min(filt):.3f} s = {min(filt) / 20000 * 1e6:.1f} us per period", flush=True)
