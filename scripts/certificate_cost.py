"""The body certificate's cost, in one process after a warm-up, with the certificate on and off alternated
REPEATS times each (default 7), medians (:func:`saar_mj.bench.alternated`).

For every case: the certificate's added wall time per control step against MuJoCo's step, measured as
``saar-mj bench`` measures it (:func:`saar_mj.bench.certificate_cost_us`: the compiled control periods of
the run with it less those of the run without it, against mj_step1 and mj_step2 of the run with it; medians
over the periods, and means, which keep the periods in which another process held the core), with one
``mj_step`` timed alone on the case's scene beside it; and the wall and CPU time
of whole ``run_scene`` calls on / off, their ratio and the ratios of the single pairs.  The paper scene (20
s) with point masses and quadrotors always, then each CASE (``N<k>[+hover|+safe]:SECONDS`` as in
``certificate_check.py``, quadrotors), there with the certificate's serial kernel and its threaded one
(``physics.certificate_threads`` 1 and the cores available, at least 2, :mod:`saar_mj.sim.certificate_threads`) in turn: besides the
added wall time per control step, the added CPU time per control step (the process's, every thread of it, of
whole run_scene calls on less off, over the control periods), so that what the second core costs shows; and
whole ``saar-mj run`` processes of the case's scene (serial, threaded, off), which include the threaded run's
import of numba.  The load average is printed before and after (the figures are only as quiet as the
machine).  Usage: python scripts/certificate_cost.py [REPEATS] [CASE ...]"""
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from saar_mj.bench import alternated, mj_step_us
from saar_mj.runner import resolve_scene
from saar_mj.sim.certificate_threads import available_threads

sys.path.insert(0, str(Path(__file__).parent))
from certificate_check import scene  # noqa: E402

KERNELS = {"serial": 1, "threaded": max(2, available_threads())}  # physics.certificate_threads of the two kernels


def whole_processes(case: str, body: str, runs: int) -> dict:
    """Median wall and CPU time (s) of ``runs`` whole ``saar-mj run`` processes of the case's scene (written to a
    scene file) per kernel and off, in turn after one warm-up each (the install's kernel cache)."""
    import tomli_w

    from saar_mj.bench import SPACING
    from saar_mj.generate import generate_scene

    name, seconds = case.split(":")
    start = next((s for s in ("hover", "safe", "reference") if name.endswith("+" + s)), None)
    N = int(name.removesuffix(f"+{start}")[1:])
    data = generate_scene(N, max(4, N // 5), seed=1, **({"spacing_factor": SPACING[N]} if N in SPACING else {}))
    data["scene"]["duration"] = float(seconds)
    data.setdefault("integration", {})["companion"] = False
    if start is not None:
        data["physics"]["start"] = start
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        cmds = {}
        for k, threads in [*KERNELS.items(), ("off", 1)]:
            data["physics"]["certificate_threads"] = threads
            path = Path(tmp) / f"{k}.toml"
            path.write_text(tomli_w.dumps(data))
            cmds[k] = [sys.executable, "-m", "saar_mj", "run", str(path), "--body", body, "--quiet", "--out",
                       str(Path(tmp) / "run")] + (["--body-filter", "off"] if k == "off" else [])
        times = {k: [] for k in cmds}
        for r in range(runs + 1):
            for k, cmd in cmds.items():
                t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
                proc = subprocess.run(cmd, capture_output=True, text=True)
                c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                if proc.returncode not in (0, 3):
                    raise RuntimeError(f"{' '.join(cmd)}: {proc.stderr[-400:]}")
                if r > 0:
                    times[k].append((time.perf_counter() - t0, c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime))
        for k, t in times.items():
            out[k] = (statistics.median(x for x, _ in t), statistics.median(c for _, c in t))
    return out


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def report(name: str, sc, body: str, repeats: int) -> None:
    m = alternated(sc, body, repeats)[""]
    w, c, k = m["wall"], m["cpu"], m["cost"]
    print(f"{name} {body}: run_scene wall on {w:.2f} s / off {m['off']:.2f} s = {w / m['off']:.3f} "
          f"(single pairs {', '.join(f'{r:.3f}' for r in m['single'])}), CPU {c:.2f} / {m['cpu_off']:.2f} s = "
          f"{c / m['cpu_off']:.3f}; per control step the certificate adds {k['added']:.1f} us against mj_step "
          f"{k['step']:.1f} us in the run ({k['added'] / k['step']:.2f}; means {k['added_mean']:.1f} / "
          f"{k['step_mean']:.1f} us = {k['added_mean'] / k['step_mean']:.2f}), mj_step alone "
          f"{mj_step_us(sc, body):.1f} us (medians of {repeats} runs)", flush=True)


def report_kernels(name: str, sc, body: str, repeats: int) -> None:
    """A case with the serial and the threaded kernel: added wall and CPU per control step, whole processes."""
    print(f"{name} {body} (N = {sc.N}; the threaded kernel on {KERNELS['threaded']} threads):", flush=True)
    for kernel, m in alternated(sc, body, repeats, KERNELS).items():
        k = m["cost"]
        print(f"  {kernel:>8}: per control step the certificate adds {k['added']:.1f} us of wall time (means "
              f"{k['added_mean']:.1f}) and {k['cpu']:.1f} us of CPU time against mj_step {k['step']:.1f} us in the run "
              f"(wall {k['added'] / k['step']:.2f}, CPU {k['cpu'] / k['step']:.2f}); run_scene wall on / off "
              f"{m['wall']:.2f} / {m['off']:.2f} s = {m['wall'] / m['off']:.3f}, CPU {m['cpu']:.2f} / "
              f"{m['cpu_off']:.2f} s (medians of {repeats} runs)", flush=True)
    whole = whole_processes(name, body, max(1, repeats // 2))
    print("  whole `saar-mj run` processes (medians of %d): " % max(1, repeats // 2)
          + ", ".join(f"{k} {w:.2f} s wall / {c:.2f} s CPU" for k, (w, c) in whole.items()), flush=True)


def main(repeats: int, cases: list[str]) -> None:
    print(f"before: {load()}", flush=True)
    for body in ("pointmass", "quadrotor"):
        report("paper", resolve_scene(None), body, repeats)
    for case in cases:
        report_kernels(case, scene(case), "quadrotor", repeats)
    print(f"after: {load()}", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7, sys.argv[2:])
