"""summary.json and trajectory.npz, written atomically (see README "Outputs").

The files are first written into a hidden temporary folder beside ``out_dir`` and then moved into
place, so a reader never sees a half-written run, and an existing folder is replaced only once the
new run has been written completely.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import InputError


def check_output_dir(out_dir: str | Path) -> Path:
    """Fail early (InputError) when ``out_dir`` cannot be created or written."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: exists and is not a folder")
    parent = out_dir.parent if not out_dir.exists() else out_dir
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"--out {out_dir}: {probe} is not a writable folder")
    return out_dir


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    return value


def write_outputs(out_dir: str | Path, summary: Mapping[str, Any], trajectory: Mapping[str, Any],
                  extra_files: Mapping[str, Path] | None = None, compress: bool = False) -> Path:
    """Write ``summary.json`` and ``trajectory.npz`` into ``out_dir`` atomically.

    The arrays are stored uncompressed unless ``compress``: the trajectory is mostly floats that
    deflate saves about a sixth of, at more time than the run itself took (both read with
    ``numpy.load``)."""
    out_dir = check_output_dir(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    try:
        with open(tmp / "summary.json", "w") as fh:
            json.dump(_jsonable(dict(summary)), fh, indent=2)
            fh.write("\n")
        save = np.savez_compressed if compress else np.savez
        save(tmp / "trajectory.npz", **{k: np.asarray(v) for k, v in trajectory.items()})
        for name, src in (extra_files or {}).items():
            shutil.move(str(src), tmp / name)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old")
            if old.exists():
                shutil.rmtree(old)
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def record_run(result: Any, out_dir: str | Path, compress: bool = False) -> Path:
    """Write a run (:class:`saar_mj.runner.RunResult`) into ``out_dir``: its summary.json and
    trajectory.npz (:func:`write_outputs`); sets and returns ``result.out_dir``."""
    result.out_dir = write_outputs(out_dir, result.summary, result.trajectory, compress=compress)
    return result.out_dir


def load_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """trajectory.npz (or a run folder holding it) as a dict of arrays."""
    path = Path(path)
    if path.is_dir():
        path = path / "trajectory.npz"
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}
