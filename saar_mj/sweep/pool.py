"""The local back end: the runs on a pool of spawned worker processes, rows as they finish."""

from __future__ import annotations

import os
from typing import Callable

from .tasks import RunTask, error_row, execute


# Every worker runs single-threaded BLAS: one run per core, and the rows do not depend on the back
# end (Ray sets OMP_NUM_THREADS=1 in its workers; a multi-threaded BLAS changes results at ~1e-8).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is handled by the parent


def run_pool(tasks: list[RunTask], workers: int, on_row: Callable[[dict], None]) -> list[dict]:
    """Run the tasks on a local process pool (spawned workers); rows in completion order."""
    import concurrent.futures as cf
    import multiprocessing

    rows: list[dict] = []
    ctx = multiprocessing.get_context("spawn")
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)  # inherited by the workers, which are spawned during submit()
    try:
        pool = cf.ProcessPoolExecutor(max_workers=max(1, min(workers, len(tasks))), mp_context=ctx,
                                      initializer=_worker_init)
        futures = {pool.submit(execute, t): t for t in tasks}
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        for fut in cf.as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:  # the worker process died (BrokenProcessPool) or the row did not pickle
                row = error_row(futures[fut], f"worker failed: {type(exc).__name__}: {exc}")
            rows.append(row)
            on_row(row)
    except KeyboardInterrupt:
        # Stop now: cancel what has not started and end the workers (the runs in flight are lost;
        # a 20 s run can take many seconds).  ProcessPoolExecutor has no public way to end its
        # workers before Python 3.14, hence _processes.
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
        for proc in processes:
            proc.join(10)
        seen = {r["run"] for r in rows}
        for fut, task in futures.items():
            if task.index not in seen and fut.done() and not fut.cancelled() and fut.exception() is None:
                rows.append(fut.result())
        raise _Interrupted(rows) from None
    pool.shutdown(wait=True)
    return rows


class _Interrupted(Exception):
    def __init__(self, rows: list[dict]):
        super().__init__("interrupted")
        self.rows = rows
