"""The Ray back end: the runs as Ray tasks on a cluster, or on a local Ray instance started for the sweep."""

from __future__ import annotations

from typing import Callable

from ..errors import InputError
from .pool import WORKER_ENV, _Interrupted
from .tasks import RunTask, error_row, execute


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("--ray: Ray is not installed; install it with: pip install 'saar-mj[ray]'") from None
    return ray


def _probe(address: str, timeout: float = 5.0) -> None:
    """Fail fast (InputError) when nothing listens at a HOST:PORT address (ray.init would retry for
    minutes); other forms ("auto", "ray://...") are left to Ray."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise InputError(f"--ray {address}: no Ray head node answers there ({exc}); start one with "
                         f"`ray start --head --port={port}` or omit ADDRESS for a local instance") from None


def run_ray(tasks: list[RunTask], address: str | None, workers: int | None,
            on_row: Callable[[dict], None]) -> list[dict]:
    """Run the tasks as Ray tasks (one CPU each) on the cluster at ``address``, or on a new local Ray
    instance started for the sweep (``address`` None: ``ray.init(address="local")``, ``workers``
    CPUs).  The cluster's nodes need saar-mj installed (same version) in the Python that runs their
    workers."""
    ray = _import_ray()
    if address is not None:
        _probe(address)
    started_here = not ray.is_initialized()  # else: use the caller's connection as it is
    if started_here:
        try:
            if address is None:  # a fresh local instance, even where a cluster runs on this machine
                ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except Exception as exc:  # ConnectionError, ValueError, ...
            where = f"--ray {address}" if address else "--ray"
            raise InputError(f"{where}: cannot start or reach a Ray cluster: {exc}") from None
    rows: list[dict] = []
    try:
        remote = ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": WORKER_ENV})(execute)
        pending = {remote.remote(t): t for t in tasks}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        row = ray.get(ref)
                    except Exception as exc:  # RayTaskError, WorkerCrashedError, ...
                        row = error_row(task, f"ray task failed: {type(exc).__name__}: {exc}"[:2000])
                    rows.append(row)
                    on_row(row)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise _Interrupted(rows) from None
    finally:
        if started_here:
            ray.shutdown()
    return rows
