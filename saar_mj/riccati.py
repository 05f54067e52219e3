"""The stabilising solution P of the CARE A^T P + P A + Q - P B U^-1 B^T P = 0 (eq: Riccati
equation) as scipy.linalg.solve_continuous_are computes it, kept on disk by its inputs.

P depends on the four matrices only, and a scene is run again and again: the first run of a set
of matrices solves the CARE (and imports scipy.linalg, whose package import costs a run more
start-up time than its Radau integration), later ones read back the stored solution, the same
bits.  A stored solution is keyed by the matrices' types, shapes and bytes and by the SciPy solver
file that solved them (its path, size and modification time), so new matrices or another SciPy
solve again.  Solutions live in ``riccati/`` inside the kernel cache's folder (``NUMBA_CACHE_DIR``,
which ``import saar_mj`` sets, so an empty kernel cache is an empty store too); without one, or
where it cannot be written, every call solves.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

KEEP = 256  # stored solutions kept; the oldest go first


def _solver_stamp() -> bytes | None:
    """What identifies the SciPy that solves (found without importing it); None without SciPy."""
    import importlib.util

    spec = importlib.util.find_spec("scipy")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(spec.submodule_search_locations[0]) / "linalg" / "_solvers.py"
    try:
        st = path.stat()
    except OSError:
        return None
    return f"{path}\0{st.st_size}\0{st.st_mtime_ns}".encode()


def store_folder() -> Path | None:
    """``riccati/`` in the kernel cache's folder, created; None where there is none to write."""
    cache = os.environ.get("NUMBA_CACHE_DIR")
    if not cache:
        return None
    folder = Path(cache) / "riccati"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK | os.X_OK) else None


def _key(A, B, Q, U, stamp: bytes) -> str:
    digest = hashlib.sha1(b"care\0" + stamp)
    for M in (A, B, Q, U):
        M = np.ascontiguousarray(M)
        digest.update(f"{M.dtype.str}{M.shape}".encode() + M.tobytes())
    return digest.hexdigest()


def _solve(A, B, Q, U) -> np.ndarray:
    import scipy.linalg  # here: a run of stored matrices does without it

    return scipy.linalg.solve_continuous_are(A, B, Q, U)


def _stored(path: Path, n: int) -> np.ndarray | None:
    try:
        P = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    ok = P.shape == (n, n) and P.dtype == np.float64 and np.isfinite(P).all()
    return P if ok else None


def _store(folder: Path, path: Path, P: np.ndarray) -> None:
    tmp = folder / f".{path.stem}.{os.getpid()}.npy"
    try:
        np.save(tmp, P)
        os.replace(tmp, path)
        kept = sorted(folder.glob("*.npy"), key=lambda p: p.stat().st_mtime_ns)
        for old in kept[:-KEEP]:
            old.unlink(missing_ok=True)
    except OSError:  # another process removed or replaced it: the solution is still returned
        tmp.unlink(missing_ok=True)


def care_solution(A, B, Q, U) -> np.ndarray:
    """P = scipy.linalg.solve_continuous_are(A, B, Q, U), read back where these matrices were solved
    before by this SciPy."""
    stamp = _solver_stamp()
    folder = store_folder() if stamp is not None else None
    if folder is None:
        return _solve(A, B, Q, U)
    path = folder / f"{_key(A, B, Q, U, stamp)}.npy"
    P = _stored(path, len(A))
    if P is None:
        P = _solve(A, B, Q, U)
        _store(folder, path, P)
    return P
