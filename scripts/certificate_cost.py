"""The body certificate's cost, in one process after a warm-up, with the certificate on and off alternated
REPEATS times each (default 3), medians.

Paper scene (20 s, point masses and quadrotors): the wall and CPU time of run_scene, the physics loop, their
ratios on / off, what the certificate adds per control period (physics loop on less off) and the time of the
compiled control period that runs it (tracking law and actuator commands included).  Each further CASE
(``N<k>[+hover|+safe]:SECONDS`` as in ``certificate_check.py``, quadrotors): the physics loop per control
period on and off, its added time and the compiled period's, against one ``mj_step`` of the case's scene
timed in the same process.  The load average is printed before and after (the figures are only as quiet as
the machine).  Usage: python scripts/certificate_cost.py [REPEATS] [CASE ...]"""
import os
import statistics
import sys
import time
from pathlib import Path

from saar_mj.bench import mj_step_us
from saar_mj.runner import resolve_scene, run_scene

sys.path.insert(0, str(Path(__file__).parent))
from certificate_check import scene  # noqa: E402


def alternated(sc, body: str, repeats: int) -> dict:
    """Medians over ``repeats`` alternated runs on / off: run_scene wall and CPU time (the process's, less
    disturbed than the wall time by other work on a shared machine), physics loop, compiled periods."""
    run_scene(sc.with_(duration=min(1.0, sc.duration)), body=body, body_filter=True, progress=False)  # warm-up
    run_scene(sc.with_(duration=min(1.0, sc.duration)), body=body, body_filter=False, progress=False)
    walls, cpus, phys, step = {True: [], False: []}, {True: [], False: []}, {True: [], False: []}, []
    for _ in range(repeats):
        for on in (True, False):
            t0, c0 = time.perf_counter(), time.process_time()
            r = run_scene(sc, body=body, body_filter=on, progress=False)
            walls[on].append(time.perf_counter() - t0)
            cpus[on].append(time.process_time() - c0)
            phys[on].append(r.summary["physics_wall_s"])
            if on:
                step.append(r.summary["body_filter_wall_s"])
    return {"wall": {on: statistics.median(w) for on, w in walls.items()},
            "cpu": {on: statistics.median(c) for on, c in cpus.items()},
            "phys": {on: statistics.median(p) for on, p in phys.items()}, "step": statistics.median(step),
            "single": [a / b for a, b in zip(walls[True], walls[False])],
            "periods": round(sc.duration / sc.physics.control_period)}


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(repeats: int, cases: list[str]) -> None:
    print(f"before: {load()}", flush=True)
    sc = resolve_scene(None)
    for body in ("pointmass", "quadrotor"):
        m = alternated(sc, body, repeats)
        w, c, p, n = m["wall"], m["cpu"], m["phys"], m["periods"]
        print(f"{body}: run_scene wall on {w[True]:.2f} s / off {w[False]:.2f} s = {w[True] / w[False]:.3f}, "
              f"CPU {c[True]:.2f} / {c[False]:.2f} s = {c[True] / c[False]:.3f}; "
              f"physics loop on {p[True]:.2f} / off {p[False]:.2f} s = {p[True] / p[False]:.3f}, "
              f"+{(p[True] - p[False]) / n * 1e6:.1f} us per period; compiled period with the certificate "
              f"{m['step'] / n * 1e6:.1f} us (medians of {repeats}; ratios of the single runs "
              f"{', '.join(f'{r:.3f}' for r in m['single'])})", flush=True)
    for case in cases:
        sc = scene(case)
        m = alternated(sc, "quadrotor", repeats)
        p, n = m["phys"], m["periods"]
        step = mj_step_us(sc, "quadrotor")
        added = (p[True] - p[False]) / n * 1e6
        print(f"{case} quadrotor: physics loop per period on {p[True] / n * 1e6:.1f} / off {p[False] / n * 1e6:.1f} us, "
              f"added {added:.1f} us; compiled period with the certificate {m['step'] / n * 1e6:.1f} us; "
              f"mj_step {step:.1f} us; added / mj_step = {added / step:.2f} (medians of {repeats})", flush=True)
    print(f"after: {load()}", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3, sys.argv[2:])
