"""Where a first run's compile goes: numba's compile events of ``saar-mj`` commands run in turn in
this process, per compiled function, each figure including the callees it compiles first.

Usage: python scripts/compile_times.py "run --body none --duration 0.02" "run --duration 0.02" ...

Point NUMBA_CACHE_DIR at an empty folder to see an empty cache's compile (with the install's cache
only what is not cached yet is compiled).  A command compiles only what the commands before it
left uncompiled, so each function is charged once, to the first command that calls it.  Times are
CPU seconds of this process (the machine's other jobs do not count) and wall seconds.
"""
from __future__ import annotations

import shlex
import sys
import tempfile
import time

from saar_mj.cli import main
from numba.core import event


class CompileTimes(event.Listener):
    """Every compile as (depth, name, argument types, CPU s, wall s), in the order they end."""

    def __init__(self):
        self.open: list[tuple[float, float]] = []
        self.done: list[tuple[int, str, str, float, float]] = []

    def on_start(self, ev):
        self.open.append((time.process_time(), time.perf_counter()))

    def on_end(self, ev):
        cpu0, wall0 = self.open.pop()
        fn = ev.data["dispatcher"].py_func
        name = f"{fn.__module__.removeprefix('saar_mj.')}.{fn.__qualname__}"
        self.done.append((len(self.open), name, str(ev.data["args"]), time.process_time() - cpu0,
                          time.perf_counter() - wall0))


def report(times: list[tuple[int, str, str, float, float]], depth: int) -> None:
    """The compiles of one command, callees under their callers, to ``depth`` levels."""
    stack: list[list] = [[]]
    for d, name, args, cpu, wall in times:  # an event ends after its callees: rebuild the tree
        while len(stack) <= d + 1:
            stack.append([])
        node = (name, args, cpu, wall, stack[d + 1])
        stack[d + 1] = []
        stack[d].append(node)

    def show(nodes, level):
        for name, args, cpu, wall, children in sorted(nodes, key=lambda n: -n[2]):
            literal = "  (a Literal argument)" if "Literal" in args else ""
            print(f"{'  ' * level}{name:<{60 - 2 * level}} {cpu:8.2f} {wall:8.2f}{literal}")
            if level + 1 < depth:
                show(children, level + 1)

    show(stack[0], 0)


if __name__ == "__main__":
    listener = CompileTimes()
    with tempfile.TemporaryDirectory() as tmp, event.install_listener("numba:compile", listener):
        for k, command in enumerate(sys.argv[1:]):
            argv = shlex.split(command)
            if argv[0] == "run":
                argv += ["--quiet", "--out", f"{tmp}/run-{k}"]
            start = len(listener.done)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            status = main(argv)
            print(f"\n## saar-mj {command}: exit {status}, {time.process_time() - cpu0:.1f} s CPU, "
                  f"{time.perf_counter() - wall0:.1f} s wall in all")
            print(f"{'compiled function (callees indented)':<60} {'CPU s':>8} {'wall s':>8}")
            report(listener.done[start:], depth=4)
