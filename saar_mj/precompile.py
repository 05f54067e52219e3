"""Compiling the kernels before the runs that call them, in several processes where there are cores.

``saar-mj compile`` (:func:`compile_all`) runs each kind of run of
:func:`saar_mj.runner.compile_runs` for a moment.  The kinds fall into groups (:func:`compile_groups`)
that each compile in one worker process, in turn, as many workers at a time as this process may
use cores (:func:`saar_mj.compiled.usable_cores`); one core, or ``--workers 1``, compiles every kind
in turn in this process.  A first run with bodies on an empty cache starts one helper
(:func:`saar_mj.compiled.start_body_compile`, running :func:`compile_bodies`) that compiles the
bodies' control period while the run compiles its reference layer.

The processes share one cache folder.  numba writes each of its files whole (a temporary file
renamed into place), so two processes that compile a function for the same argument types write
the same entry.  Two processes that compiled it for two sets of types at once could each keep the
index file without the other's entry: the functions cached in two variants are the body
certificate's (one per body type), and every kind with bodies is in one group
(``tests/unit/test_precompile.py`` reads the cache's index files for it).  A kind that its worker
still left uncached is compiled again in this process.

Each part of the code built ahead of time (:mod:`saar_mj.aot`) not built yet for these sources
is built by one more worker (``python -m saar_mj.aot``), queued after the kinds' groups so that it
takes a core the longest group leaves free.

``python -m saar_mj.precompile run K ...`` is a worker (kinds K, ...), ``python -m
saar_mj.precompile bodies BODY [SCENE]`` the helper.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time


def _describe(sc, body: str) -> str:
    return f"{sc.integration.method}, {sc.safety.scheme} scheme, {sc.physics.loop} loop, body {body}"


def compile_groups(runs: list) -> list[list[int]]:
    """The kinds of ``runs`` ((scene, body) pairs) that one worker compiles in turn, in the order of
    their first kinds: those without bodies by CBF scheme (Radau and bdf2 call the same right-hand
    side), and every kind with bodies in one group."""
    groups: dict[str, list[int]] = {}
    for k, (sc, body) in enumerate(runs):
        groups.setdefault("bodies" if body != "none" else sc.safety.scheme, []).append(k)
    return list(groups.values())


def worker_count(runs: list, workers: int | None = None) -> int:
    """How many worker processes compile ``runs`` at once: ``workers`` (default: the cores this
    process may use, :func:`saar_mj.compiled.usable_cores`), at most one per group of kinds."""
    from .compiled import usable_cores

    return min(len(compile_groups(runs)), usable_cores() if workers is None else workers)


def compile_all(workers: int | None = None) -> list[str]:
    """Compile the kernels of every kind of run of :func:`saar_mj.runner.compile_runs`, a group of
    kinds per worker process, and build every part of :mod:`saar_mj.aot` not built yet, a part per
    worker process, ``workers`` at a time (default: :func:`saar_mj.compiled.usable_cores`), one line
    on stderr as each kind or part ends; returns the kinds compiled again in this process because
    their worker left them uncached.  RuntimeError where a kind's worker fails; a part that fails
    to build is said on stderr (its runs take numba's path)."""
    from .runner import compile_runs

    runs = compile_runs()
    workers = worker_count(runs, workers)
    builds = _ahead_of_time_jobs()
    if workers <= 1:
        compile_kinds(list(range(len(runs))))
        _pool([], 1, builds)
        return []
    _pool(compile_groups(runs), workers, builds)
    again = [k for k, (sc, body) in enumerate(runs) if not _kind_cached(sc, body)]
    compile_kinds(again, " (again, in this process: its worker left it uncached)")
    return [_describe(*runs[k]) for k in again]


def _ahead_of_time_jobs() -> list[list[str]]:
    """The command of each :mod:`saar_mj.aot` part not built yet for these sources, or none (with
    a line on stderr) where nothing can be built here."""
    from . import aot
    from .compiled import aot_place

    place = aot_place()
    reason = "no kernel cache folder" if place is None else aot.cannot_build()
    if reason is not None:
        print(f"saar-mj compile: nothing built ahead of time ({reason}); runs load numba's kernels", file=sys.stderr)
        return []
    folder, digest = place
    return [[sys.executable, "-m", aot.__name__, str(folder), digest, part]
            for part in aot.PARTS if aot.load(folder, part, digest) is None]


def _pool(groups: list[list[int]], workers: int, builds: list[list[str]] = ()) -> None:
    """Each group of kinds in a worker process, then each command of ``builds``, ``workers`` at a
    time, in order (the workers print their own lines); RuntimeError where a kinds' worker fails
    (a build that fails says so itself, and its runs take numba's path)."""
    waiting = [([sys.executable, "-m", __name__, "run", *map(str, kinds)], kinds) for kinds in groups]
    waiting += [(argv, None) for argv in builds]
    running: list[tuple[subprocess.Popen, list[int] | None]] = []
    while waiting or running:
        while waiting and len(running) < workers:
            argv, kinds = waiting.pop(0)
            running.append((subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL), kinds))
        ended = [entry for entry in running if entry[0].poll() is not None]
        for proc, kinds in ended:
            running.remove((proc, kinds))
            if proc.returncode != 0 and kinds is not None:
                for other, _ in running:
                    other.kill()
                raise RuntimeError(f"the worker compiling kinds {', '.join(str(k + 1) for k in kinds)} failed "
                                   f"(exit {proc.returncode}; its messages are above)")
        time.sleep(0.05)


def compile_kinds(kinds: list[int], note: str = "") -> None:
    """Run each of ``kinds`` of :func:`saar_mj.runner.compile_runs` in turn for 10 ms, which
    compiles what it calls; a line on stderr as each ends."""
    from .compiled import say_no_more
    from .runner import compile_runs, run_scene
    from .saar import jit

    say_no_more()  # saar-mj compile's own lines say what compiles
    jit.load()  # numba's dispatchers: these runs fill numba's cache, not the code built ahead of time
    runs = compile_runs()
    for k in kinds:
        sc, body = runs[k]
        t0 = time.perf_counter()
        run_scene(sc, body=body, duration=0.01, progress=False)
        print(f"  [{k + 1}/{len(runs)}] {_describe(sc, body)}: {time.perf_counter() - t0:.1f} s{note}",
              file=sys.stderr, flush=True)


def _kind_cached(sc, body: str) -> bool:
    """Whether numba's cache holds every kernel a run of this kind calls from Python."""
    from .compiled import is_cached, run_kernels
    from .design import design
    from .saar.compiled_reference import build_reference
    from .saar.reference import ControllerOptions

    return all(is_cached(fn) for fn in run_kernels(build_reference(sc, design(sc), ControllerOptions()), sc, body))


def compile_bodies(body: str, scene: str | None = None) -> None:
    """One control period of ``body`` bodies of ``scene`` (default: the paper scene), certificate
    on, holding their initial positions: this compiles the compiled period for the argument types
    that a run passes it (a run tracks a reference instead, in arrays of the same types)."""
    import numpy as np

    from .runner import checked_scene
    from .sim.physics import BodyLoop

    sc = checked_scene(scene, body, body_filter=True)
    bodies = BodyLoop(sc, body, 2)
    x = sc.origin + np.asarray(sc.x0, dtype=float)
    zero = np.zeros_like(x)
    bodies.place(x, zero, zero)
    try:
        bodies.sense(0, sc.origin + np.asarray(sc.leaders_x0, dtype=float)[:, :3])
        bodies.act(x, zero, np.zeros_like(x))
    finally:
        bodies.restore()


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "disable")  # nothing is rendered
    if sys.argv[1] == "run":
        compile_kinds([int(k) for k in sys.argv[2:]])
    else:
        compile_bodies(sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else None)
    import gc

    gc.freeze()  # as saar-mj's main does before the interpreter ends
