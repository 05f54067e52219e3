"""Start-up phases of a ``saar-mj run`` process, timed from inside a fresh interpreter, and the
floor of such a process.

``python -m saar_mj.bench_startup BODY`` prints the phases as JSON; ``saar-mj bench`` runs it in
fresh processes and prints where a whole process spends its time before the run begins.  This
module imports nothing heavy itself, so each phase is charged what it imports first.

``python -m saar_mj.bench_startup --floor [--mujoco] MODULE:NAME ...`` is the least a run process
can do: start the interpreter, import numpy (and MuJoCo), the modules that define the run's
kernels (with the cycle collector paused, as a run pauses it), import the run's code built ahead
of time (:mod:`saar_mj.aot`; where it is not built: import numba and load the kernels from its
cache), and end.  ``saar-mj bench`` times it from outside: no run can start and end in less.
"""

from __future__ import annotations

import json
import sys
import time


def startup_phases(body: str) -> dict:
    """What a fresh ``saar-mj run --body BODY`` process spends before its run starts, phase by
    phase in the order the run meets them (seconds; loading the kernels split into numba's
    runtime start, the numba.np modules their environments need and each kernel's load), how many
    compiled variants it loaded, and the time it spent on the run's own set-up (scene, design),
    which is no start-up cost."""
    import importlib

    from . import compiled

    phases: dict[str, float] = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        value = fn()
        phases[name] = time.perf_counter() - t0
        return value

    timed("import numpy", lambda: importlib.import_module("numpy"))
    from .cli import _collector_paused  # numpy is all it imports: a run process has it already

    def modules():
        from .runner import run_scene  # noqa: F401
        if body != "none":
            from .sim import certificate, physics, tracking  # noqa: F401

    with _collector_paused():  # as `saar-mj run` imports them
        if body != "none":
            import os

            os.environ.setdefault("MUJOCO_GL", "disable")  # as saar-mj run without rendering
            timed("import mujoco", lambda: importlib.import_module("mujoco"))
        timed("import saar_mj's run modules", modules)
    from .design import design
    from .runner import resolve_scene
    from .saar.compiled_reference import build_reference
    from .saar.reference import ControllerOptions

    t0 = time.perf_counter()  # part of the run itself (run_scene does it): kept out of the phases
    sc = resolve_scene(None)
    system = build_reference(sc, design(sc), ControllerOptions())
    setup_s = time.perf_counter() - t0
    kernels = compiled.run_kernels(system, sc, body)
    loaded = _load_kernels(kernels, timed, phases)
    timed("import the Radau solver (saar_mj.saar.radau)", lambda: importlib.import_module("saar_mj.saar.radau"))
    return {"phases": phases, "variants": loaded, "setup_s": setup_s}


def _load_kernels(kernels, timed, phases: dict) -> int:
    """The run's kernels made ready as a run does: its modules built ahead of time imported, or
    (where they are not built) numba imported and each kernel loaded from its cache, phase by
    phase; returns how many modules or numba variants it loaded."""
    from . import aot, compiled

    if timed("import the run's code built ahead of time", lambda: compiled.ahead_of_time(kernels, build_missing=False)):
        return len(aot.parts_for(kernels))
    del phases["import the run's code built ahead of time"]
    from .cli import _collector_paused

    with _collector_paused():
        timed("import numba", lambda: __import__("numba"))
    timed(f"index checks: are the run's {len(kernels)} kernels cached", lambda: all(map(compiled.is_cached, kernels)))
    steps: dict[str, float] = {}
    loaded = compiled.load_cached(kernels, steps)  # the runtime's start, then each kernel's load
    phases.update(steps)
    return loaded


def floor(kernels: list[str], mujoco: bool) -> int:
    """Import numpy (and mujoco), then make each of ``kernels`` (``module:name`` of a compiled
    function) ready: its code built ahead of time imported, else numba imported and the kernels
    loaded from its cache; returns how many modules or variants it loaded.  SystemExit where
    neither is there (run saar-mj compile)."""
    import importlib

    import numpy  # noqa: F401

    from . import aot, compiled
    from .cli import _collector_paused

    with _collector_paused():  # as `saar-mj run` imports them
        if mujoco:
            import os

            os.environ.setdefault("MUJOCO_GL", "disable")  # as saar-mj run without rendering
            import mujoco  # noqa: F401
        dispatchers = []
        for entry in kernels:
            module, name = entry.split(":")
            dispatchers.append(getattr(importlib.import_module(module), name))
    if compiled.ahead_of_time(dispatchers, build_missing=False):
        return len(aot.parts_for(dispatchers))
    if not all(compiled.is_cached(d) for d in dispatchers):
        raise SystemExit(f"not all of {kernels} are built or in numba's cache: run saar-mj compile first")
    return compiled.load_cached(dispatchers)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--floor"]:
        args = sys.argv[2:]
        print(json.dumps({"variants": floor([a for a in args if a != "--mujoco"], "--mujoco" in args)}), flush=True)
    else:
        print(json.dumps(startup_phases(sys.argv[1] if len(sys.argv) > 1 else "pointmass")), flush=True)
    import gc

    gc.freeze()  # as saar-mj's main does before the interpreter ends
