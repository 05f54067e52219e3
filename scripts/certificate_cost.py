"""The body certificate's cost, in one process after a warm-up, with the certificate on and off alternated
REPEATS times each (default 7), medians.

For every case: the certificate's added wall time per control step against MuJoCo's step, measured as
``saar-mj bench`` measures it (:func:`saar_mj.bench.certificate_cost_us`: the compiled control periods of
the run with it less those of the run without it, against mj_step1 and mj_step2 of the run with it; medians
over the periods, and means, which keep the periods in which another process held the core), with one
``mj_step`` timed alone on the case's scene beside it; and the wall and CPU time
of whole ``run_scene`` calls on / off, their ratio and the ratios of the single pairs.  The paper scene (20
s) with point masses and quadrotors always, then each CASE (``N<k>[+hover|+safe]:SECONDS`` as in
``certificate_check.py``, quadrotors).  The load average is printed before and after (the figures are only
as quiet as the machine).  Usage: python scripts/certificate_cost.py [REPEATS] [CASE ...]"""
import os
import statistics
import sys
import time
from pathlib import Path

from saar_mj.bench import certificate_cost_us, mj_step_us
from saar_mj.runner import resolve_scene, run_scene

sys.path.insert(0, str(Path(__file__).parent))
from certificate_check import scene  # noqa: E402


def alternated(sc, body: str, repeats: int) -> dict:
    """Medians over ``repeats`` alternated pairs of runs, on then off: run_scene wall and CPU time (the
    process's, less disturbed than the wall time by other work on a shared machine), the certificate's added
    time and MuJoCo's step per control step (us)."""
    for on in (True, False):  # warm-up
        run_scene(sc.with_(duration=min(1.0, sc.duration)), body=body, body_filter=on, progress=False)
    walls, cpus, costs = {True: [], False: []}, {True: [], False: []}, []
    for _ in range(repeats):
        runs = {}
        for on in (True, False):
            t0, c0 = time.perf_counter(), time.process_time()
            runs[on] = run_scene(sc, body=body, body_filter=on, progress=False)
            walls[on].append(time.perf_counter() - t0)
            cpus[on].append(time.process_time() - c0)
        costs.append(certificate_cost_us(runs[True], runs[False]))
    return {"wall": {on: statistics.median(w) for on, w in walls.items()},
            "cpu": {on: statistics.median(c) for on, c in cpus.items()},
            "cost": {k: statistics.median(c[k] for c in costs) for k in costs[0]},
            "single": [a / b for a, b in zip(walls[True], walls[False])]}


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def report(name: str, sc, body: str, repeats: int) -> None:
    m = alternated(sc, body, repeats)
    w, c, k = m["wall"], m["cpu"], m["cost"]
    print(f"{name} {body}: run_scene wall on {w[True]:.2f} s / off {w[False]:.2f} s = {w[True] / w[False]:.3f} "
          f"(single pairs {', '.join(f'{r:.3f}' for r in m['single'])}), CPU {c[True]:.2f} / {c[False]:.2f} s = "
          f"{c[True] / c[False]:.3f}; per control step the certificate adds {k['added']:.1f} us against mj_step "
          f"{k['step']:.1f} us in the run ({k['added'] / k['step']:.2f}; means {k['added_mean']:.1f} / "
          f"{k['step_mean']:.1f} us = {k['added_mean'] / k['step_mean']:.2f}), mj_step alone "
          f"{mj_step_us(sc, body):.1f} us (medians of {repeats} runs)", flush=True)


def main(repeats: int, cases: list[str]) -> None:
    print(f"before: {load()}", flush=True)
    for body in ("pointmass", "quadrotor"):
        report("paper", resolve_scene(None), body, repeats)
    for case in cases:
        report(case, scene(case), "quadrotor", repeats)
    print(f"after: {load()}", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7, sys.argv[2:])
